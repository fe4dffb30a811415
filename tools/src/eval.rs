//! `crossroom eval`: fly a student policy through rooms and score it with the paper's
//! metrics — success, imitation loss (the 2-norm of student − expert control, the expert
//! annotating every frame the student flies, as a running average over the last 100 frames)
//! and the largest y reached.
//!
//! Two paths give the same trajectories in lockstep:
//! * in process: the simulator and the firmware's policy code as libraries, the camera frame
//!   through the same backbone and the same pilot shaping ([`shape_control`]);
//! * full stack: the SITL server (the code of `crossroom-sitl serve`) answers over MAVLink/UDP
//!   to a `crossroom-fw` process, and the expert annotates by replaying the recorded controls.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::Mutex;
use std::time::Duration;

use crossroom_firmware::backbone::{Backbone, load_policy, strips_of};
use crossroom_firmware::pilot::{PilotConfig, shape_control};
use crossroom_firmware::policy::float::FloatEncoder;
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{Room, Start, resolve_room};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig, Trajectory, TrajectoryRow};
use crossroom_sitl::vehicle::Control;
use crossroom_train::runtime::OnnxPolicy;

/// Frames of the running imitation-loss average (the paper's 100).
pub const LOSS_WINDOW: usize = 100;

/// Why an evaluation failed.
#[derive(Debug, thiserror::Error)]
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
    /// Load by extension: `.q8` is int8, anything else ONNX; checked against the backbone.
    pub fn load(path: &Path) -> Result<Self, EvalError> {
        let bytes = std::fs::read(path)
            .map_err(|e| EvalError::File { path: path.display().to_string(), message: e.to_string() })?;
        let perr = |m: String| EvalError::Policy { path: path.display().to_string(), message: m };
        let m = if path.extension().is_some_and(|e| e == "q8") {
            load_policy(&bytes).map_err(|e| perr(e.to_string()))?;
            StudentModel::Int8(bytes)
        } else {
            let p = OnnxPolicy::load(&bytes, 1, 1).map_err(|e| perr(e.to_string()))?;
            if p.image.is_none() && strips_of(p.input_dim).is_none() && p.input_dim != DEPTH_DIM {
                return Err(perr(format!(
                    "takes {} inputs per frame; flights provide backbone features (1280 for each strip of the image) or the depth image ({DEPTH_DIM})",
                    p.input_dim
                )));
            }
            StudentModel::Onnx(bytes)
        };
        Ok(m)
    }
}

/// Inputs of a depth network: the expert's clean 32 × 24 depth image.
pub const DEPTH_DIM: usize = crate::training::DEPTH_INPUTS;

/// A student ready to fly one flight at a time.
enum Student<'a> {
    Int8(Box<Policy<'a>>, Option<Box<ConvScratch>>),
    Onnx { plan: OnnxPolicy, h: Vec<f32>, c: Vec<f32>, ring: Vec<Vec<f32>> },
}

impl<'a> Student<'a> {
    fn new(model: &'a StudentModel) -> Result<Self, String> {
        Ok(match model {
            StudentModel::Int8(b) => {
                let p = Box::new(load_policy(b).map_err(|e| e.to_string())?.0);
                let scratch = p.image_size().map(|_| Box::new(ConvScratch::new()));
                Student::Int8(p, scratch)
            }
            StudentModel::Onnx(b) => {
                let plan = OnnxPolicy::load(b, 1, 1).map_err(|e| e.to_string())?;
                let n = plan.layers * plan.hidden;
                Student::Onnx { plan, h: vec![0.0; n], c: vec![0.0; n], ring: Vec::new() }
            }
        })
    }

    /// Vertical strips of the camera image whose backbone features the student takes
    /// (`crossroom features --strips`): 1 for the paper's features (and for image or depth
    /// students, which do not use the backbone).
    fn strips(&self) -> usize {
        let d = self.input_dim();
        if self.image_size().is_none() && d != DEPTH_DIM { strips_of(d).unwrap_or(1) } else { 1 }
    }

    fn input_dim(&self) -> usize {
        match self {
            Student::Int8(p, _) => p.input_dim(),
            Student::Onnx { plan, .. } => plan.input_dim,
        }
    }

    /// The camera image (width, height) an end-to-end student takes.
    fn image_size(&self) -> Option<(usize, usize)> {
        match self {
            Student::Int8(p, _) => p.image_size(),
            Student::Onnx { plan, .. } => plan.image,
        }
    }

    /// One frame of an end-to-end student: the camera image, resized to its input.
    fn step_image(&mut self, img: &crossroom_sitl::camera::render::RgbImage) -> Result<[f32; CONTROLS], String> {
        let Some((w, h)) = self.image_size() else { return Err("not an end-to-end policy".into()) };
        let small = crossroom_firmware::backbone::resize_rgb(&img.data, img.width as usize, img.height as usize, w, h)
            .map_err(|e| e.to_string())?;
        match self {
            Student::Int8(p, Some(s)) => {
                let mut out = [0.0; CONTROLS];
                p.step_image(&small, w, h, s, &mut out).map_err(|e| e.to_string())?;
                Ok(out)
            }
            _ => self.step(&FloatEncoder::image_input(&small, w, h)),
        }
    }

    fn reset(&mut self) {
        match self {
            Student::Int8(p, _) => p.reset(),
            Student::Onnx { h, c, ring, .. } => {
                h.iter_mut().for_each(|v| *v = 0.0);
                c.iter_mut().for_each(|v| *v = 0.0);
                ring.clear();
            }
        }
    }

    fn step(&mut self, features: &[f32]) -> Result<[f32; CONTROLS], String> {
        let mut out = [0.0; CONTROLS];
        match self {
            Student::Int8(p, _) => p.step(features, &mut out).map_err(|e| e.to_string())?,
            Student::Onnx { plan, h, c, ring } => {
                let frames = plan.kind.frames();
                // The five-frame ring starts full of the first frame, as the firmware's does.
                if ring.is_empty() {
                    *ring = vec![features.to_vec(); frames];
                } else {
                    ring.remove(0);
                    ring.push(features.to_vec());
                }
                let o = plan.run(&ring.concat(), h, c).map_err(|e| e.to_string())?;
                out.copy_from_slice(&o.y[..CONTROLS]);
                if !o.hn.is_empty() {
                    *h = o.hn;
                    *c = o.cn;
                }
            }
        }
        Ok(out)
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
}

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
            workers: std::thread::available_parallelism().map_or(1, |n| n.get()),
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

/// Fly `student` through `room` in process (lockstep), the expert annotating each frame.
#[allow(clippy::too_many_arguments)]
fn fly_one(
    sim: &mut Sim,
    backbone: &Backbone,
    student: &mut Student<'_>,
    id: &str,
    room: Room,
    start: Start,
    opts: &EvalOptions,
) -> Result<FlightEval, EvalError> {
    student.reset();
    let mut obs = sim.reset(room, start, 0).map_err(sim_err)?;
    let mut rows = Vec::new();
    let (mut expert, mut outputs) = (Vec::new(), Vec::new());
    let mut current = [0.0f32; 3];
    let mut held = false;
    loop {
        let e = sim.expert().map_err(sim_err)?;
        if obs.status.is_over() {
            rows.push(TrajectoryRow::of(&obs, Control::default()));
            break;
        }
        let out = if student.image_size().is_some() {
            // An end-to-end network sees the centre camera's image itself.
            student.step_image(&obs.rgb[0])
        } else if student.input_dim() == obs.depth.data.len() {
            // A depth network sees the clean depth image (the paper's depth baselines).
            student.step(&obs.depth.data)
        } else {
            let img = &obs.rgb[0];
            let f = backbone
                .strip_features(&img.data, img.width as usize, img.height as usize, student.strips())
                .map_err(sim_err)?;
            student.step(&f)
        }
        .map_err(|m| EvalError::Policy { path: id.into(), message: m })?;
        expert.push(e.to_array());
        outputs.push(out);
        // The firmware's pilot: a bad output holds (zero velocity) for the rest of the flight.
        if !held && shape_control(&mut current, &out, opts.pilot.max_step, opts.pilot.saturation).is_err() {
            held = true;
        }
        let c = if held {
            Control::default()
        } else {
            Control { vx: current[0], vz: current[1], yaw_rate: current[2], ..Control::default() }
        };
        rows.push(TrajectoryRow::of(&obs, c));
        obs = sim.step(c).map_err(sim_err)?;
    }
    Ok(FlightEval {
        room: id.into(),
        trajectory: Trajectory { room: id.into(), start, seed: 0, rows },
        expert,
        student: outputs,
    })
}

/// Evaluate in process, rooms spread over `opts.workers` threads; `progress(done)` after
/// each room. Results are in the order of `opts.rooms`.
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
    std::thread::scope(|s| {
        for _ in 0..opts.workers.clamp(1, rooms.len().max(1)) {
            s.spawn(|| {
                let put = |i: usize, r: Result<FlightEval, EvalError>| {
                    if let Ok(mut v) = results.lock() {
                        v[i] = Some(r);
                    }
                };
                let setup = || -> Result<(Sim, Backbone, Student<'_>), EvalError> {
                    let sim =
                        Sim::new(SimConfig { camera: Some(opts.camera), ..SimConfig::default() }).map_err(sim_err)?;
                    let student =
                        Student::new(model).map_err(|m| EvalError::Policy { path: "student".into(), message: m })?;
                    let strips = student.strips();
                    let backbone = Backbone::load(
                        &opts.backbone,
                        opts.camera.width as usize / strips,
                        opts.camera.height as usize,
                    )
                    .map_err(|e| EvalError::File {
                        path: opts.backbone.display().to_string(),
                        message: e.to_string(),
                    })?;
                    Ok((sim, backbone, student))
                };
                let mut ctx = None;
                loop {
                    let i = match next.lock() {
                        Ok(mut n) => {
                            *n += 1;
                            *n - 1
                        }
                        Err(_) => return,
                    };
                    let Some((id, room)) = rooms.get(i) else { return };
                    if ctx.is_none() {
                        match setup() {
                            Ok(c) => ctx = Some(c),
                            Err(e) => return put(i, Err(e)),
                        }
                    }
                    let Some((sim, backbone, student)) = ctx.as_mut() else { return };
                    let start = opts.starts.get(i).copied().unwrap_or(opts.start);
                    put(i, fly_one(sim, backbone, student, id, room.clone(), start, opts));
                    if let Ok(mut d) = done.lock() {
                        *d += 1;
                        progress(*d);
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
fn annotate(id: &str, room: Room, traj: &Trajectory) -> Result<Vec<[f32; CONTROLS]>, EvalError> {
    let mut sim = Sim::new(SimConfig::default()).map_err(sim_err)?;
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
        let expert = annotate(id, room, &trajectory)?;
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
    let n = flights.len().max(1) as f64;
    let ok = flights.iter().filter(|f| f.success()).count();
    let loss = flights.iter().map(FlightEval::imitation_loss).filter(|v| v.is_finite()).sum::<f64>() / n;
    let my = flights.iter().map(|f| f.max_y() as f64).sum::<f64>() / n;
    s += &format!("| **all** | **{ok}/{}** | **{loss:.3}** | **{my:.1}** |\n", flights.len());
    s
}

/// Write flights as one CSV per room into `dir` (the student's trajectory with the expert's
/// control beside it).
pub fn write_flights(dir: &Path, flights: &[FlightEval]) -> Result<(), EvalError> {
    std::fs::create_dir_all(dir)
        .map_err(|e| EvalError::File { path: dir.display().to_string(), message: e.to_string() })?;
    for f in flights {
        let name = f.room.replace([':', '/', '\\'], "_");
        let p = dir.join(format!("{name}.csv"));
        crossroom_train::write_atomic(&p, f.trajectory.to_csv().as_bytes())
            .map_err(|e| EvalError::File { path: p.display().to_string(), message: e.to_string() })?;
    }
    Ok(())
}
