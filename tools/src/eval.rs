//! `crossroom eval`: fly a student policy through rooms and score it with the paper's
//! metrics — success, imitation loss (the 2-norm of student − expert control, the expert
//! annotating every frame the student flies, as a running average over the last 100 frames)
//! and the largest y reached.
//!
//! Two paths give the same trajectories in lockstep:
//! * in process: the simulator and the firmware as libraries: the frame → control path
//!   `crossroom-fw` flies ([`FramePolicy`]) and the firmware's [`Pilot`], whose setpoints are
//!   flown as the SITL server flies them;
//! * full stack: the SITL server (the code of `crossroom-sitl serve`) answers over MAVLink/UDP
//!   to a `crossroom-fw` process, and the expert annotates by replaying the recorded controls.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Duration;

use crossroom_firmware::frame_policy::{Frame, FrameError, FramePolicy, Int8Net, NetError, StepNet};
use crossroom_firmware::link::messages::{AUTOPILOT_COMPONENT, PX4_OFFBOARD_CUSTOM_MODE};
use crossroom_firmware::mavlink::dialects::common::{
    ATTITUDE_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, MavAutopilot, MavLandedState, MavMessage, MavModeFlag,
};
use crossroom_firmware::pilot::{Pilot, PilotConfig, PilotState};
use crossroom_firmware::policy::float::FloatEncoder;
use crossroom_firmware::policy::{CONTROLS, Policy, PolicyInput};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::expert::ExpertParams;
use crossroom_sitl::plot::{FlightPlot, RoomPanel, plot_room_grid, ramp};
use crossroom_sitl::room::{Room, Start, resolve_room};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server, body_setpoint, normalised, stamp};
use crossroom_sitl::sim::fly_expert;
use crossroom_sitl::sim::{
    BatchCommand, FlightStatus, Observation, Sim, SimBatch, SimConfig, Trajectory, TrajectoryRow,
};
use crossroom_sitl::vehicle::{Control, Setpoint};
use crossroom_train::runtime::OnnxPolicy;
use plotters::style::RGBColor;

use crate::card::{FlightRecord, ModelCard, finite};
use crate::rooms::room_list;

/// Frames of the running imitation-loss average (the paper's 100).
pub const LOSS_WINDOW: usize = 100;

/// Why an evaluation failed.
#[derive(Debug, Clone, thiserror::Error)]
pub enum EvalError {
    /// A file could not be read.
    #[error("{path}: {message}")]
    File {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The policy does not load or does not fit the backbone.
    #[error("policy {path}: {message}")]
    Policy {
        /// The file.
        path: String,
        /// What went wrong.
        message: String,
    },
    /// The simulator or renderer failed.
    #[error("simulation: {0}")]
    Sim(String),
    /// The full-stack flight failed.
    #[error("full stack, room {room}: {message}")]
    Stack {
        /// Room.
        room: String,
        /// What went wrong.
        message: String,
    },
}

/// The student: the int8 blob the firmware flies, or the float ONNX export (on tract).
#[derive(Debug, Clone)]
pub enum StudentModel {
    /// An int8 blob (`.q8`).
    Int8(Vec<u8>),
    /// An ONNX export.
    Onnx(Vec<u8>),
}

impl StudentModel {
    /// Load by extension: `.q8` is int8, anything else ONNX.
    pub fn load(path: &Path) -> Result<Self, EvalError> {
        let bytes = crate::export::read_model_file(path)
            .map_err(|e| EvalError::File { path: path.display().to_string(), message: e.to_string() })?;
        let perr = |m: String| EvalError::Policy { path: path.display().to_string(), message: m };
        let m = if path.extension().is_some_and(|e| e == "q8") {
            Policy::load(&bytes).map_err(|e| perr(e.to_string()))?;
            StudentModel::Int8(bytes)
        } else {
            OnnxPolicy::load(&bytes, 1, 1).map_err(|e| perr(e.to_string()))?;
            StudentModel::Onnx(bytes)
        };
        Ok(m)
    }

    /// The network, ready to step one frame at a time.
    pub fn net(&self) -> Result<Box<dyn StepNet + '_>, EvalError> {
        let perr = |m: String| EvalError::Policy { path: "student".into(), message: m };
        Ok(match self {
            StudentModel::Int8(b) => Box::new(Int8Net::load(b).map_err(|e| perr(e.to_string()))?),
            StudentModel::Onnx(b) => Box::new(OnnxNet::load(b).map_err(|e| perr(e.to_string()))?),
        })
    }
}

/// An ONNX policy on tract, stepped one frame at a time as the firmware steps its int8
/// blob (the five-frame ring of an fc5 starts full of the first frame, as the firmware's).
pub struct OnnxNet {
    plan: OnnxPolicy,
    h: Vec<f32>,
    c: Vec<f32>,
    ring: Vec<Vec<f32>>,
}

impl OnnxNet {
    /// Load an export for single steps.
    pub fn load(bytes: &[u8]) -> Result<Self, crossroom_train::TrainError> {
        let plan = OnnxPolicy::load(bytes, 1, 1)?;
        let n = plan.layers * plan.hidden;
        Ok(OnnxNet { plan, h: vec![0.0; n], c: vec![0.0; n], ring: Vec::new() })
    }
}

impl StepNet for OnnxNet {
    fn input(&self) -> PolicyInput {
        self.plan.input
    }

    fn reset(&mut self) {
        self.h.iter_mut().for_each(|v| *v = 0.0);
        self.c.iter_mut().for_each(|v| *v = 0.0);
        self.ring.clear();
    }

    fn step(&mut self, x: &[f32]) -> Result<[f32; CONTROLS], NetError> {
        let frames = self.plan.kind.frames();
        if self.ring.is_empty() {
            self.ring = vec![x.to_vec(); frames];
        } else {
            self.ring.remove(0);
            self.ring.push(x.to_vec());
        }
        let o = self.plan.run(&self.ring.concat(), &self.h, &self.c)?;
        let mut out = [0.0; CONTROLS];
        let y = o.y.get(..CONTROLS).ok_or("the policy returned fewer than 6 controls")?;
        out.copy_from_slice(y);
        if !o.hn.is_empty() {
            self.h = o.hn;
            self.c = o.cn;
        }
        Ok(out)
    }

    fn step_image(&mut self, rgb: &[u8]) -> Result<[f32; CONTROLS], NetError> {
        let (w, h) = self.plan.image().ok_or("this policy takes a vector, not an image")?;
        self.step(&FloatEncoder::image_input(rgb, w, h))
    }
}

/// What to evaluate.
#[derive(Debug, Clone)]
pub struct EvalOptions {
    /// Room ids (`rc1:N`, `rc2:N`, spec files).
    pub rooms: Vec<String>,
    /// Start of every flight.
    pub start: Start,
    /// Per-room starts instead (DAgger's random starts); empty: `start` everywhere.
    pub starts: Vec<Start>,
    /// The backbone ONNX.
    pub backbone: PathBuf,
    /// The camera the policy was trained with.
    pub camera: CameraConfig,
    /// Pilot shaping (rate limit, saturation), as the firmware's defaults.
    pub pilot: PilotConfig,
    /// Worker threads (rooms in parallel, in-process path).
    pub workers: usize,
    /// Rooms each worker flies at once in one [`SimBatch`] (in-process path): their
    /// cameras render in one submit. The flights do not depend on it.
    pub batch: usize,
    /// The expert that labels every frame the student flies (the imitation loss, and
    /// DAgger's labels): the one the student's data were recorded with.
    pub expert: ExpertParams,
}

/// Rooms a worker flies at once by default: one. On the 2-core CPU machine the students
/// cost 5–10× the rendering, and 18 RC1 rooms took 34.7–38.6 s at 1, 36.4 s at 2 and
/// 41.8–44.7 s at 4 (`docs/benchmarks.md`); larger batches pay where rendering dominates.
pub const DEFAULT_EVAL_BATCH: usize = 1;

impl EvalOptions {
    /// The paper's test: every room from the test start, default camera and pilot.
    pub fn new(rooms: Vec<String>, backbone: PathBuf) -> Self {
        EvalOptions {
            rooms,
            start: Start::TEST,
            starts: Vec::new(),
            backbone,
            camera: CameraConfig::default(),
            pilot: PilotConfig::default(),
            workers: crate::progress::all_cores(),
            batch: DEFAULT_EVAL_BATCH,
            expert: ExpertParams::default(),
        }
    }
}

/// One evaluated flight.
#[derive(Debug, Clone)]
pub struct FlightEval {
    /// Room id.
    pub room: String,
    /// The student's flight.
    pub trajectory: Trajectory,
    /// The expert's control at every frame the student flew.
    pub expert: Vec<[f32; CONTROLS]>,
    /// The student's raw policy output at every frame.
    pub student: Vec<[f32; CONTROLS]>,
}

impl FlightEval {
    /// How it ended.
    pub fn outcome(&self) -> FlightStatus {
        self.trajectory.outcome()
    }

    /// Crossed the room without collision.
    pub fn success(&self) -> bool {
        self.outcome() == FlightStatus::Crossed
    }

    /// The largest y reached.
    pub fn max_y(&self) -> f32 {
        self.trajectory.max_y()
    }

    /// The imitation loss: the mean over the last [`LOSS_WINDOW`] frames of ‖student − expert‖.
    pub fn imitation_loss(&self) -> f64 {
        let n = self.student.len().min(self.expert.len());
        let from = n.saturating_sub(LOSS_WINDOW);
        let d: Vec<f64> = (from..n).map(|i| dist(&self.student[i], &self.expert[i])).collect();
        if d.is_empty() { f64::NAN } else { d.iter().sum::<f64>() / d.len() as f64 }
    }
}

fn dist(a: &[f32; CONTROLS], b: &[f32; CONTROLS]) -> f64 {
    a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum::<f64>().sqrt()
}

fn sim_err(e: impl std::fmt::Display) -> EvalError {
    EvalError::Sim(e.to_string())
}

/// The firmware's [`Pilot`] in process, between the policy and the simulator. This struct is
/// the autopilot's side of the link: its heartbeat says armed and OFFBOARD, its telemetry
/// stamps each frame, and the setpoint the pilot sends is read from its outbox and flown as
/// the SITL server flies one ([`body_setpoint`]). So the pilot's shaping and hold rules are
/// the firmware's own, and an in-process flight is the full stack's, frame for frame.
struct InProcessPilot {
    pilot: Pilot,
}

/// The autopilot's system id, as the pilot's default configuration expects it.
const AUTOPILOT_SYS: u32 = crossroom_firmware::link::messages::AUTOPILOT_SYSTEM as u32;

impl InProcessPilot {
    fn autopilot_heartbeat() -> MavMessage {
        MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode: PX4_OFFBOARD_CUSTOM_MODE,
            base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
            autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
            ..Default::default()
        })
    }

    /// A pilot brought to its crossing, as an armed autopilot in OFFBOARD brings it.
    fn crossing(cfg: PilotConfig) -> Result<Self, EvalError> {
        let mut pilot = Pilot::new(cfg);
        // In the air (the paper's flights begin after take-off), so no take-off is flown.
        let in_air = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
            landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
            ..Default::default()
        });
        pilot.on_message(0, AUTOPILOT_SYS, AUTOPILOT_COMPONENT, &in_air);
        // Waiting → arming → offboard → crossing, one heartbeat each.
        for _ in 0..3 {
            pilot.on_message(0, AUTOPILOT_SYS, AUTOPILOT_COMPONENT, &Self::autopilot_heartbeat());
        }
        pilot.drain().for_each(drop);
        if pilot.state() != PilotState::Crossing {
            return Err(EvalError::Sim(format!("the pilot did not reach its crossing: {:?}", pilot.state())));
        }
        Ok(InProcessPilot { pilot })
    }

    /// One camera frame at `now_ms` (its telemetry stamp): the policy's `control`, if the
    /// pilot wants one, goes in; the setpoint the pilot sends comes out (zero velocity if
    /// it sent none).
    fn frame(&mut self, now_ms: u32, yaw: f32, control: &[f32; CONTROLS]) -> Setpoint {
        let now = u64::from(now_ms);
        let p = &mut self.pilot;
        p.on_message(now, AUTOPILOT_SYS, AUTOPILOT_COMPONENT, &Self::autopilot_heartbeat());
        p.on_message(
            now,
            AUTOPILOT_SYS,
            AUTOPILOT_COMPONENT,
            &MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: now_ms, ..Default::default() }),
        );
        p.on_frame(now);
        if p.wants_control() {
            p.on_control(now, control);
        }
        p.tick(now);
        let mut sp = None;
        for m in p.drain() {
            if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(t) = m {
                sp = body_setpoint(&t, yaw).or(sp);
            }
        }
        sp.unwrap_or_default()
    }
}

/// A student policy as the firmware runs it on camera frames.
type Student<'a> = FramePolicy<Box<dyn StepNet + 'a>>;

/// One room's crossing in process (lockstep), the expert annotating each frame: the pilot
/// and what was flown so far.
struct Crossing {
    /// Its position in the evaluation's rooms.
    index: usize,
    id: String,
    start: Start,
    pilot: InProcessPilot,
    rows: Vec<TrajectoryRow>,
    expert: Vec<[f32; CONTROLS]>,
    outputs: Vec<[f32; CONTROLS]>,
}

impl Crossing {
    fn new(index: usize, id: &str, start: Start, opts: &EvalOptions) -> Result<Self, EvalError> {
        Ok(Crossing {
            index,
            id: id.into(),
            start,
            pilot: InProcessPilot::crossing(opts.pilot)?,
            rows: Vec::new(),
            expert: Vec::new(),
            outputs: Vec::new(),
        })
    }

    /// The frame `obs`, with the expert's control `e` for it: the setpoint to hold until
    /// the next frame, or `None` when the flight is over.
    fn frame(
        &mut self,
        student: &mut Student<'_>,
        vehicle: &crossroom_sitl::VehicleParams,
        obs: &Observation,
        e: Control,
    ) -> Result<Option<Setpoint>, EvalError> {
        if obs.status.is_over() {
            self.rows.push(TrajectoryRow::of(obs, Control::default()));
            return Ok(None);
        }
        let img = obs.rgb.first().ok_or_else(|| EvalError::Sim("the simulator rendered no camera image".into()))?;
        let frame = Frame {
            rgb: &img.data,
            width: img.width as usize,
            height: img.height as usize,
            depth: Some(&obs.depth.data),
        };
        // The student runs every frame, so that the imitation loss covers a held flight too.
        let out =
            student.control(&frame).map_err(|m| EvalError::Policy { path: self.id.clone(), message: m.to_string() })?;
        self.expert.push(e.to_array());
        self.outputs.push(out);
        let sp = self.pilot.frame(stamp(obs), obs.pose.yaw, &out);
        self.rows.push(TrajectoryRow::of(obs, normalised(vehicle, sp)));
        Ok(Some(sp))
    }

    fn finish(self) -> FlightEval {
        FlightEval {
            room: self.id.clone(),
            trajectory: Trajectory { room: self.id, start: self.start, seed: 0, rows: self.rows },
            expert: self.expert,
            student: self.outputs,
        }
    }
}

/// Evaluate in process, rooms spread over `opts.workers` threads, each flying `opts.batch`
/// rooms at once in a [`SimBatch`]; `progress(done)` after each room. Results are in the
/// order of `opts.rooms`, and the same whatever the workers and the batch.
pub fn eval_in_process(
    model: &StudentModel,
    opts: &EvalOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<FlightEval>, EvalError> {
    let rooms: Vec<(String, Room)> = opts
        .rooms
        .iter()
        .map(|id| resolve_room(id, 0).map(|r| (id.clone(), r)).map_err(sim_err))
        .collect::<Result<_, _>>()?;
    let next = Mutex::new(0usize);
    let results: Mutex<Vec<Option<Result<FlightEval, EvalError>>>> =
        Mutex::new((0..rooms.len()).map(|_| None).collect());
    let done = Mutex::new(0usize);
    let workers = opts.workers.clamp(1, rooms.len().max(1));
    // No more rooms at once than there are rooms for every worker.
    let batch = opts.batch.clamp(1, rooms.len().div_ceil(workers).max(1));
    std::thread::scope(|s| {
        for _ in 0..workers {
            s.spawn(|| {
                let put = |i: usize, r: Result<FlightEval, EvalError>| {
                    if let Ok(mut v) = results.lock() {
                        v[i] = Some(r);
                    }
                    if let Ok(mut d) = done.lock() {
                        *d += 1;
                        progress(*d);
                    }
                };
                let take = || -> Option<usize> {
                    let mut n = next.lock().ok()?;
                    *n += 1;
                    (*n - 1 < rooms.len()).then_some(*n - 1)
                };
                let setup = || -> Result<(SimBatch, Vec<Student<'_>>), EvalError> {
                    let config = SimConfig { camera: Some(opts.camera), expert: opts.expert, ..SimConfig::default() };
                    let sim = SimBatch::new(config, batch).map_err(sim_err)?;
                    let frame = (opts.camera.width as usize, opts.camera.height as usize);
                    let students = (0..batch)
                        .map(|_| {
                            FramePolicy::new(model.net()?, &opts.backbone, frame).map_err(|e| match e {
                                FrameError::Backbone(e) => EvalError::File {
                                    path: opts.backbone.display().to_string(),
                                    message: e.to_string(),
                                },
                                e => EvalError::Policy { path: "student".into(), message: e.to_string() },
                            })
                        })
                        .collect::<Result<_, _>>()?;
                    Ok((sim, students))
                };
                let mut first = match take() {
                    Some(i) => Some(i),
                    None => return,
                };
                let (mut sim, mut students) = match setup() {
                    Ok(c) => c,
                    Err(e) => return first.into_iter().for_each(|i| put(i, Err(e.clone()))),
                };
                let vehicle = sim.config().vehicle;
                let mut slots: Vec<Option<Crossing>> = (0..batch).map(|_| None).collect();
                let mut commands: Vec<BatchCommand> = vec![BatchCommand::Idle; batch];
                loop {
                    // Free slots take the next rooms.
                    for (k, slot) in slots.iter_mut().enumerate() {
                        while slot.is_none() {
                            let Some(i) = first.take().or_else(take) else { break };
                            let (id, room) = &rooms[i];
                            let start = opts.starts.get(i).copied().unwrap_or(opts.start);
                            match Crossing::new(i, id, start, opts) {
                                Ok(c) => {
                                    students[k].reset();
                                    commands[k] = BatchCommand::Reset { room: room.clone(), start, seed: 0 };
                                    *slot = Some(c);
                                }
                                Err(e) => put(i, Err(e)),
                            }
                        }
                    }
                    if slots.iter().all(Option::is_none) {
                        return;
                    }
                    let observed = match sim.step(std::mem::replace(&mut commands, vec![BatchCommand::Idle; batch])) {
                        Ok(o) => o,
                        Err(e) => {
                            // The whole batch failed: every room in it fails with the error.
                            let e = sim_err(e);
                            for c in slots.iter_mut().filter_map(Option::take) {
                                put(c.index, Err(e.clone()));
                            }
                            continue;
                        }
                    };
                    for (k, obs) in observed.into_iter().enumerate() {
                        let (Some(obs), Some(c)) = (obs, slots[k].as_mut()) else { continue };
                        let step =
                            sim.expert(k).map_err(sim_err).and_then(|e| c.frame(&mut students[k], &vehicle, &obs, e));
                        match step {
                            Ok(Some(sp)) => commands[k] = BatchCommand::Setpoint(sp),
                            Ok(None) => {
                                if let Some(c) = slots[k].take() {
                                    put(c.index, Ok(c.finish()));
                                }
                            }
                            Err(e) => {
                                if let Some(c) = slots[k].take() {
                                    put(c.index, Err(e));
                                }
                            }
                        }
                    }
                }
            });
        }
    });
    let results = results.into_inner().map_err(|_| EvalError::Sim("a worker panicked".into()))?;
    results.into_iter().map(|r| r.unwrap_or_else(|| Err(EvalError::Sim("a room was not flown".into())))).collect()
}

/// Replay a flight's controls in process with the expert annotating every frame (the full
/// stack's annotation: the simulator is deterministic, so the replay is the same flight).
fn annotate(id: &str, room: Room, traj: &Trajectory, expert: ExpertParams) -> Result<Vec<[f32; CONTROLS]>, EvalError> {
    let mut sim = Sim::new(SimConfig { expert, ..SimConfig::default() }).map_err(sim_err)?;
    let mut obs = sim.reset(room, traj.start, 0).map_err(sim_err)?;
    let mut expert = Vec::new();
    for row in &traj.rows {
        let e = sim.expert().map_err(sim_err)?;
        if obs.status.is_over() {
            break;
        }
        if obs.pose != row.pose {
            return Err(EvalError::Stack {
                room: id.into(),
                message: format!("replay diverged from the served flight at frame {}", row.frame),
            });
        }
        expert.push(e.to_array());
        obs = sim.step(row.control).map_err(sim_err)?;
    }
    Ok(expert)
}

/// Evaluate through the full stack: for each room, the SITL server on a free UDP port and a
/// `crossroom-fw` process (`fw`, flying `policy` with `backbone`) over MAVLink, in lockstep.
pub fn eval_full_stack(
    fw: &Path,
    policy: &Path,
    opts: &EvalOptions,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<Vec<FlightEval>, EvalError> {
    let mut out = Vec::new();
    for (k, id) in opts.rooms.iter().enumerate() {
        let room = resolve_room(id, 0).map_err(sim_err)?;
        let stack = |m: String| EvalError::Stack { room: id.clone(), message: m };
        let port = std::net::UdpSocket::bind("127.0.0.1:0")
            .and_then(|s| s.local_addr())
            .map(|a| a.port())
            .map_err(|e| stack(e.to_string()))?;
        let sim = Sim::new(SimConfig { camera: Some(opts.camera), ..SimConfig::default() }).map_err(sim_err)?;
        let config = ServeConfig {
            api: ([127, 0, 0, 1], port).into(),
            gcs: None,
            clock: ClockMode::Lockstep { timeout: Duration::from_secs(10) },
            linger_after_end: Some(Duration::from_millis(300)),
            max_wall: Some(Duration::from_secs(900)),
            ..ServeConfig::default()
        };
        let mut server = Server::bind(sim, config).map_err(|e| stack(e.to_string()))?;
        let child = Command::new(fw)
            .args(["--link", &format!("udp:127.0.0.1:{port}")])
            .arg("--policy")
            .arg(policy)
            .arg("--backbone")
            .arg(&opts.backbone)
            .args(["--input", &format!("{}x{}", opts.camera.width, opts.camera.height), "--max-wall-s", "900"])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .map_err(|e| stack(format!("cannot start {}: {e}", fw.display())))?;
        let served = server.run(room.clone(), opts.starts.get(k).copied().unwrap_or(opts.start), 0);
        let fw_out = child.wait_with_output().map_err(|e| stack(e.to_string()))?;
        let served = served.map_err(|e| {
            stack(format!("{e}; crossroom-fw said: {}", String::from_utf8_lossy(&fw_out.stderr).trim()))
        })?;
        if served.stats.lockstep_timeouts > 0 {
            return Err(stack(format!(
                "{} frames were not answered in time; crossroom-fw said: {}",
                served.stats.lockstep_timeouts,
                String::from_utf8_lossy(&fw_out.stderr).trim()
            )));
        }
        let mut trajectory = served.trajectory;
        trajectory.room = id.clone();
        let expert = annotate(id, room, &trajectory, opts.expert)?;
        // The firmware does not report its raw outputs; score the shaped control it sent.
        let student =
            trajectory.rows.iter().take(expert.len()).map(|r| r.control.to_array()).collect::<Vec<[f32; CONTROLS]>>();
        out.push(FlightEval { room: id.clone(), trajectory, expert, student });
        progress(k + 1);
    }
    Ok(out)
}

/// The metrics table (markdown) of a set of flights, per room and overall.
pub fn metrics_table(name: &str, flights: &[FlightEval]) -> String {
    let mut s = format!("| {name} room | outcome | imitation loss | max y |\n|---|---|---|---|\n");
    for f in flights {
        let outcome = match f.outcome() {
            FlightStatus::Crossed => "crossed".to_string(),
            FlightStatus::Crashed(w) => format!("crashed ({w:?})").to_lowercase(),
            FlightStatus::TimedOut => "timed out".into(),
            FlightStatus::Flying => "flying".into(),
        };
        s += &format!("| {} | {outcome} | {:.3} | {:.1} |\n", f.room, f.imitation_loss(), f.max_y());
    }
    let t = Summary::of(flights);
    s += &format!("| **all** | **{}/{}** | **{:.3}** | **{:.1}** |\n", t.crossed, t.flights, t.imitation_loss, t.max_y);
    s
}

/// A set of flights in four numbers.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Summary {
    /// Flights that crossed.
    pub crossed: usize,
    /// Flights.
    pub flights: usize,
    /// Mean imitation loss (flights without one count as 0).
    pub imitation_loss: f64,
    /// Mean largest y.
    pub max_y: f64,
}

impl Summary {
    /// Of `f`.
    pub fn of(f: &[FlightEval]) -> Self {
        let n = f.len().max(1) as f64;
        Summary {
            crossed: f.iter().filter(|x| x.success()).count(),
            flights: f.len(),
            imitation_loss: f.iter().map(FlightEval::imitation_loss).filter(|v| v.is_finite()).sum::<f64>() / n,
            max_y: f.iter().map(|x| x.max_y() as f64).sum::<f64>() / n,
        }
    }

    /// `crossed/flights`.
    pub fn success(&self) -> String {
        format!("{}/{}", self.crossed, self.flights)
    }
}

/// Write flights as one CSV per room into `dir` (the student's trajectory with the expert's
/// control beside it).
pub fn write_flights(dir: &Path, flights: &[FlightEval]) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| EvalError::File { path: dir.display().to_string(), message: e.to_string() })?;
    for f in flights {
        let name = f.room.replace([':', '/', '\\'], "_");
        let p = dir.join(format!("{name}.csv"));
        crossroom_io::write_atomic(&p, f.trajectory.to_csv().as_bytes())
            .map_err(|e| EvalError::File { path: p.display().to_string(), message: e.to_string() })?;
    }
    Ok(())
}

/// Top views of every room: the expert's flight from the same start in black, then each
/// policy in its colour (blue → red).
pub fn plot_flights(
    title: &str,
    rooms: &[String],
    start: Start,
    policies: &[(String, Vec<FlightEval>)],
    path: &Path,
) -> Result<(), EvalError> {
    let mut sim = Sim::new(SimConfig::default()).map_err(sim_err)?;
    let resolved: Vec<_> = rooms.iter().map(|id| resolve_room(id, 0)).collect::<Result<_, _>>().map_err(sim_err)?;
    let experts = resolved
        .iter()
        .map(|r| fly_expert(&mut sim, r.clone(), start, 0, None))
        .collect::<Result<Vec<_>, _>>()
        .map_err(sim_err)?;
    let n = policies.len();
    let panels: Vec<RoomPanel<'_>> = resolved
        .iter()
        .enumerate()
        .map(|(i, room)| {
            let mut flights =
                vec![FlightPlot { trajectory: &experts[i], color: RGBColor(0, 0, 0), label: "expert".into() }];
            for (k, (name, fl)) in policies.iter().enumerate() {
                if let Some(f) = fl.get(i) {
                    let t = if n > 1 { k as f32 / (n - 1) as f32 } else { 0.0 };
                    flights.push(FlightPlot { trajectory: &f.trajectory, color: ramp(t), label: name.clone() });
                }
            }
            RoomPanel { room, flights }
        })
        .collect();
    plot_room_grid(title, &panels, 3, path)
        .map_err(|e| EvalError::File { path: path.display().to_string(), message: e.to_string() })
}

/// Evaluate a model in process on a room list (`rc1`, `rc2-unknown`, `rc1:3,rc2:12`, …)
/// from the test start, on every core.
pub fn eval_rooms(
    model: &Path,
    rooms: &str,
    backbone: &Path,
    expert: &ExpertParams,
) -> anyhow::Result<Vec<FlightEval>> {
    let opts = EvalOptions { expert: *expert, ..EvalOptions::new(room_list(rooms)?, backbone.to_path_buf()) };
    Ok(eval_in_process(&StudentModel::load(model)?, &opts, &|_| {})?)
}

/// A model's flights in some room sets, as [`eval_rooms_cached`] keeps them.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
struct Scores {
    kind: String,
    schema: u32,
    model_sha256: String,
    /// sha256 of the backbone the flights ran.
    backbone_sha256: String,
    /// The crossroom version that flew them (a simulator change flies them again).
    version: String,
    /// The expert that labelled them (absent in files of before the option: the default).
    #[serde(default)]
    expert: ExpertParams,
    /// Each set's rooms, resolved.
    rooms: Vec<Vec<String>>,
    /// Each set's flights.
    flights: Vec<Vec<crate::shard::PartFlight>>,
}

const SCORES_KIND: &str = "crossroom scores";
const SCORES_SCHEMA: u32 = 1;

/// [`eval_rooms`] of `model` on each of `sets`, kept in `dir/scores.json`: read back when
/// the same model (by sha256) flew the same rooms with the same backbone, labelling expert
/// and crossroom version, else flown and kept (atomically). A DAgger iteration's and a reproduced row's
/// scores, so that a later job of a chain does not fly them again.
pub fn eval_rooms_cached(
    dir: &Path,
    model: &Path,
    sets: &[&str],
    backbone: &Path,
    expert: &ExpertParams,
) -> anyhow::Result<Vec<Vec<FlightEval>>> {
    use crate::dataset::{sha256_file, sha256_hex};
    let path = dir.join("scores.json");
    let sha = sha256_file(model)?;
    let backbone_sha = std::fs::read(backbone).map(|b| sha256_hex(&b)).unwrap_or_default();
    let version = env!("CARGO_PKG_VERSION").to_string();
    let rooms: Vec<Vec<String>> = sets.iter().map(|s| room_list(s)).collect::<Result<_, _>>()?;
    if let Ok(bytes) = std::fs::read(&path)
        && let Ok(s) = serde_json::from_slice::<Scores>(&bytes)
        && (s.kind.as_str(), s.schema) == (SCORES_KIND, SCORES_SCHEMA)
        && (&s.model_sha256, &s.backbone_sha256, &s.version) == (&sha, &backbone_sha, &version)
        && s.expert == *expert
        && s.rooms == rooms
        && s.flights.len() == rooms.len()
    {
        return Ok(s.flights.iter().map(|f| f.iter().map(crate::shard::PartFlight::to_flight).collect()).collect());
    }
    let flown: Vec<Vec<FlightEval>> =
        sets.iter().map(|set| eval_rooms(model, set, backbone, expert)).collect::<Result<_, _>>()?;
    let all = |f: &[FlightEval]| crate::shard::EvalPart::flights(f, &(0..f.len()).collect::<Vec<_>>());
    let s = Scores {
        kind: SCORES_KIND.into(),
        schema: SCORES_SCHEMA,
        model_sha256: sha,
        backbone_sha256: backbone_sha,
        version,
        expert: *expert,
        rooms,
        flights: flown.iter().map(|f| all(f)).collect(),
    };
    std::fs::create_dir_all(dir)?;
    crossroom_io::write_atomic(&path, serde_json::to_string(&s)?.as_bytes())?;
    Ok(flown)
}

/// What `crossroom eval` does.
#[derive(Debug, Clone)]
pub struct EvalRun {
    /// Policies to fly (`.q8` int8 blobs or `.onnx`); each gets its colour in the figure.
    pub policies: Vec<PathBuf>,
    /// Rooms, as [`room_list`] reads them (rc1).
    pub rooms: String,
    /// Start of every flight (the test start x = 0, z = 1.5).
    pub start: Start,
    /// Backbone ONNX.
    pub backbone: PathBuf,
    /// Fly through the full stack (the SITL server and a `crossroom-fw` process over
    /// MAVLink/UDP) instead of in process; int8 blobs only.
    pub full_stack: bool,
    /// The `crossroom-fw` binary for the full stack (default: beside the running program).
    pub fw: Option<PathBuf>,
    /// Worker threads in process (every core).
    pub workers: Option<usize>,
    /// Rooms each worker flies at once ([`EvalOptions::batch`]).
    pub batch: usize,
    /// Output directory: `metrics.md`, `trajectories.png`, `flights/`.
    pub out: PathBuf,
    /// Record the results in each policy's model card.
    pub update_card: bool,
    /// Fly only this shard's rooms and write them as a part (`out/parts/`), for
    /// [`merge_eval`] to join; no metrics, figure or card.
    pub shard: Option<crate::shard::Shard>,
    /// The turn horizon of the expert whose labels the imitation loss compares with
    /// ([`ExpertParams::turn_horizon`]; `None`: the paper's expert). Crossings do not depend
    /// on it.
    pub expert_turn_horizon: Option<f32>,
}

impl EvalRun {
    /// `policies` in `rooms` from the test start, in process, into `out/eval`.
    pub fn new(policies: Vec<PathBuf>, rooms: &str, backbone: PathBuf) -> Self {
        EvalRun {
            policies,
            rooms: rooms.into(),
            start: Start::TEST,
            backbone,
            full_stack: false,
            fw: None,
            workers: None,
            batch: DEFAULT_EVAL_BATCH,
            out: PathBuf::from("out/eval"),
            update_card: false,
            expert_turn_horizon: None,
            shard: None,
        }
    }
}

/// One policy's evaluation.
#[derive(Debug, Clone)]
pub struct PolicyFlights {
    /// The name it goes by: its file name, with directories where two are alike
    /// ([`policy_names`]).
    pub name: String,
    /// Its flights, in the order of the rooms.
    pub flights: Vec<FlightEval>,
    /// The metrics table (markdown).
    pub table: String,
    /// Wall time (s).
    pub wall_s: f64,
}

/// The names policies go by in an evaluation's tables, figure and `flights/` directories:
/// their file names, with as many parent directories as it takes to tell apart policies
/// whose file names are the same (`runs/a/model.q8` and `runs/b/model.q8` become
/// `a/model.q8` and `b/model.q8`), so that no flight is written over another's.
pub fn policy_names(paths: &[PathBuf]) -> Vec<String> {
    let parts: Vec<Vec<String>> = paths
        .iter()
        .map(|p| p.components().rev().map(|c| c.as_os_str().to_string_lossy().to_string()).collect())
        .collect();
    let name = |k: usize, depth: usize| {
        let mut v: Vec<&str> = parts[k].iter().take(depth).map(String::as_str).collect();
        v.reverse();
        v.join("/")
    };
    (0..paths.len())
        .map(|k| {
            let most = parts[k].len().max(1);
            let depth = (1..=most)
                .find(|&d| (0..paths.len()).all(|j| j == k || paths[j] == paths[k] || name(j, d) != name(k, d)))
                .unwrap_or(most);
            name(k, depth)
        })
        .collect()
}

/// One `flights/` directory name per policy name: file-name-safe characters only (others
/// become `_`, so `policy_fc.q8` → `policy_fc_q8`), and a `-2`, `-3`… where two names would
/// still meet, so that no policy's flights are written over another's.
pub fn flight_dirs<'a>(names: impl IntoIterator<Item = &'a str>) -> Vec<String> {
    let mut taken = std::collections::BTreeSet::new();
    names
        .into_iter()
        .map(|n| {
            let base: String = n.chars().map(|c| if c.is_ascii_alphanumeric() || c == '-' { c } else { '_' }).collect();
            let (mut dir, mut k) = (base.clone(), 1);
            while !taken.insert(dir.clone()) {
                k += 1;
                dir = format!("{base}-{k}");
            }
            dir
        })
        .collect()
}

/// `crossroom eval`: fly every policy, write `metrics.md`, one CSV per flight, the figure
/// and (with `update_card`) the cards. `report(line)` sees each policy's table as it is done.
pub fn evaluate(o: &EvalRun, report: &dyn Fn(&str)) -> anyhow::Result<Vec<PolicyFlights>> {
    use anyhow::{Context, bail};
    let all_rooms = room_list(&o.rooms)?;
    let positions = crate::shard::Shard::positions_of(o.shard, all_rooms.len());
    let rooms: Vec<String> = positions.iter().map(|&i| all_rooms[i].clone()).collect();
    if o.update_card && o.shard.is_some() {
        bail!("--update-card records a whole evaluation: give it to `crossroom merge`'s run, not to a shard");
    }
    let mut opts = EvalOptions::new(rooms.clone(), o.backbone.clone());
    opts.start = o.start;
    if let Some(j) = o.workers {
        opts.workers = j.max(1);
    }
    opts.batch = o.batch.max(1);
    opts.expert.turn_horizon = o.expert_turn_horizon;
    let path = if o.full_stack { "full stack" } else { "in process" };
    let mut all = Vec::new();
    let mut part_policies = Vec::new();
    for (p, name) in o.policies.iter().zip(policy_names(&o.policies)) {
        let model = StudentModel::load(p)?;
        let t0 = std::time::Instant::now();
        let pb = crate::progress::bar(rooms.len(), "rooms");
        let flights = if o.full_stack {
            if !matches!(model, StudentModel::Int8(_)) {
                bail!("--full-stack flies the firmware, which takes int8 blobs (.q8); {} is not one", p.display());
            }
            let fw = match &o.fw {
                Some(f) => f.clone(),
                None => std::env::current_exe()?.with_file_name("crossroom-fw"),
            };
            if !fw.exists() {
                bail!(
                    "{} not found: build it (cargo build --release -p crossroom-firmware --features host,backbone) or pass --fw",
                    fw.display()
                );
            }
            eval_full_stack(&fw, p, &opts, &|d| pb.set_position(d as u64))?
        } else {
            eval_in_process(&model, &opts, &|d| pb.set_position(d as u64))?
        };
        pb.finish_and_clear();
        let wall_s = t0.elapsed().as_secs_f64();
        let table = metrics_table(&name, &flights);
        report(&format!("{name} ({path}, {} rooms in {wall_s:.1} s):\n{table}", rooms.len()));
        if o.shard.is_some() {
            part_policies.push(crate::shard::PartPolicy {
                name: name.clone(),
                path: p.clone(),
                flights: crate::shard::EvalPart::flights(&flights, &positions),
                wall_s,
            });
        } else if o.update_card {
            let card_path = ModelCard::path_of(p);
            let mut card =
                ModelCard::load(&card_path).with_context(|| format!("--update-card: {}", card_path.display()))?;
            let t = Summary::of(&flights);
            let kind = if matches!(model, StudentModel::Int8(_)) { "int8" } else { "float" };
            card.metrics.flights.insert(
                format!("{} {kind} {path}", o.rooms),
                FlightRecord {
                    success: t.success(),
                    imitation_loss: finite(t.imitation_loss),
                    max_y: finite(t.max_y),
                    start: [opts.start.x, opts.start.z],
                    wall_s,
                    machine: crate::progress::machine(),
                },
            );
            card.save(&card_path)?;
        }
        all.push(PolicyFlights { name, flights, table, wall_s });
    }
    if let Some(shard) = o.shard {
        let part = crate::shard::EvalPart {
            kind: crate::shard::EVAL_PART_KIND.into(),
            schema: crate::shard::EVAL_PART_SCHEMA,
            shard,
            rooms: all_rooms,
            rooms_spec: o.rooms.clone(),
            start: [o.start.x, o.start.z],
            full_stack: o.full_stack,
            policies: part_policies,
            machine: crate::progress::machine(),
        };
        crate::shard::Part::save(&part, &o.out)?;
    } else {
        write_results(&o.out, &o.rooms, &rooms, opts.start, path, &all, None)?;
    }
    Ok(all)
}

/// What an evaluation leaves in `out`: `metrics.md` (each policy's table and wall time),
/// one CSV per flight under `flights/`, and `trajectories.png`. `shards`: the wall times are
/// sums over that many shards.
fn write_results(
    out: &Path,
    rooms_spec: &str,
    rooms: &[String],
    start: Start,
    path: &str,
    all: &[PolicyFlights],
    shards: Option<usize>,
) -> anyhow::Result<()> {
    use anyhow::Context;
    let mut md = String::new();
    let dirs = flight_dirs(all.iter().map(|p| p.name.as_str()));
    for (p, dir) in all.iter().zip(dirs) {
        let over = shards.map(|n| format!(" summed over {n} shards")).unwrap_or_default();
        md += &format!(
            "## {} ({path})\n\n{}\nwall time {:.1} s{over} on {}\n\n",
            p.name,
            p.table,
            p.wall_s,
            crate::progress::machine()
        );
        write_flights(&out.join("flights").join(dir), &p.flights)?;
    }
    std::fs::create_dir_all(out).with_context(|| format!("creating {}", out.display()))?;
    crossroom_io::write_atomic(&out.join("metrics.md"), md.as_bytes())?;
    let policies: Vec<(String, Vec<FlightEval>)> = all.iter().map(|p| (p.name.clone(), p.flights.clone())).collect();
    let title = format!("{rooms_spec} from x={}, z={}", start.x, start.z);
    plot_flights(&title, rooms, start, &policies, &out.join("trajectories.png"))?;
    Ok(())
}

/// `crossroom merge DIR`: join the eval parts under `DIR/parts/` (from `--shard K/N` runs
/// with `--out DIR`) into what one `crossroom eval` would have written in `DIR` (the wall
/// times summed over the shards). Refuses an incomplete set, naming the missing shards.
pub fn merge_eval(dir: &Path) -> anyhow::Result<Vec<PolicyFlights>> {
    let (head, joined) = crate::shard::join_eval_parts(dir)?;
    let start = crate::shard::start_of(&head);
    let path = if head.full_stack { "full stack" } else { "in process" };
    let all: Vec<PolicyFlights> = joined
        .into_iter()
        .map(|(p, flights)| PolicyFlights {
            table: metrics_table(&p.name, &flights),
            name: p.name,
            flights,
            wall_s: p.wall_s,
        })
        .collect();
    write_results(dir, &head.rooms_spec, &head.rooms, start, path, &all, Some(head.shard.count))?;
    Ok(all)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn policies_with_the_same_file_name_are_told_apart_by_their_directories() {
        let names = |ps: &[&str]| policy_names(&ps.iter().map(PathBuf::from).collect::<Vec<_>>());
        assert_eq!(names(&["models/policy_fc.q8", "models/policy_lstm.q8"]), ["policy_fc.q8", "policy_lstm.q8"]);
        assert_eq!(
            names(&["runs/fc25/model.q8", "runs/fc50/model.q8", "models/policy_fc.q8"]),
            ["fc25/model.q8", "fc50/model.q8", "policy_fc.q8"]
        );
        assert_eq!(names(&["a/x/model.q8", "b/x/model.q8"]), ["a/x/model.q8", "b/x/model.q8"]);
        // The same file twice is one name (its flights are the same flights).
        assert_eq!(names(&["m/p.q8", "m/p.q8"]), ["p.q8", "p.q8"]);
    }

    #[test]
    fn flight_directories_never_meet() {
        let dirs = flight_dirs(["a/model.q8", "b/model.q8", "a_model.q8", "é.q8", "è.q8", "policy_fc.q8"]);
        assert_eq!(dirs, ["a_model_q8", "b_model_q8", "a_model_q8-2", "__q8", "__q8-2", "policy_fc_q8"]);
    }
}
