//! The lockstep stepping API: `reset(room, start, seed)`, `step(control) → Observation`,
//! `expert() → Control`.
//!
//! One [`Sim::step`] is one camera frame: the control is held for `physics_hz / camera_hz`
//! physics steps, then the depth camera (and, if configured, the RGB rig) captures.

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::camera::CameraConfig;
use crate::camera::depth::{DepthCamera, DepthConfig, DepthImage};
use crate::camera::render::{RenderError, Renderer, RgbImage};
use crate::expert::{Expert, ExpertParams, NoiseParams, OuNoise};
use crate::room::{Room, Start};
use crate::vehicle::{Control, Physics, Pose, Setpoint, Surface, VehicleParams};

/// Simulation settings.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct SimConfig {
    /// Physics rate (Hz).
    pub physics_hz: u32,
    /// Camera (and control) rate (Hz); must divide `physics_hz`.
    pub camera_hz: u32,
    /// Flights end as timed out after this long (s).
    pub time_limit_s: f32,
    /// Airframe and autopilot.
    pub vehicle: VehicleParams,
    /// Student camera rig; `None` renders no RGB (expert-only flights need none).
    pub camera: Option<CameraConfig>,
    /// The expert's depth camera.
    pub depth: DepthConfig,
    /// The expert.
    pub expert: ExpertParams,
    /// Landing gear: with it the vehicle can stand on the floor, take off from it and land
    /// on it, and a flight goes on after the crossing's verdict so that it can land. `None`
    /// (the paper's flights, which begin after take-off): any floor contact is a crash and
    /// the verdict ends the flight.
    pub landing_gear: Option<LandingGear>,
}

/// The skids under the hull, and what a touchdown on them survives.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(default)]
pub struct LandingGear {
    /// Skid height below the hull (m).
    pub height: f32,
    /// Fastest descent a touchdown survives (m/s); faster is a crash into the floor.
    pub max_touchdown_speed: f32,
    /// Largest roll or pitch a touchdown survives (rad).
    pub max_touchdown_tilt: f32,
}

impl Default for LandingGear {
    fn default() -> Self {
        LandingGear { height: 0.04, max_touchdown_speed: 1.0, max_touchdown_tilt: 0.3 }
    }
}

/// Climb rate (m/s) above which a vehicle standing on its gear lifts off; below it the
/// motors idle and it stays on the floor.
pub const LIFT_OFF_CLIMB: f32 = 0.05;

impl Default for SimConfig {
    fn default() -> Self {
        SimConfig {
            physics_hz: 250,
            camera_hz: 10,
            time_limit_s: 150.0,
            vehicle: VehicleParams::default(),
            camera: None,
            depth: DepthConfig::default(),
            expert: ExpertParams::default(),
            landing_gear: None,
        }
    }
}

impl SimConfig {
    /// Height of the vehicle's centre when it stands on its landing gear (`None` without
    /// gear).
    pub fn rest_height(&self) -> Option<f32> {
        self.landing_gear.map(|g| self.vehicle.half_extents[2] + g.height)
    }
}

/// How the flight stands.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum FlightStatus {
    /// Still flying.
    Flying,
    /// Hit something: the flight is over.
    Crashed(Surface),
    /// Reached the goal line without collision.
    Crossed,
    /// Ran out of time.
    TimedOut,
}

impl FlightStatus {
    /// Whether the flight has ended.
    pub fn is_over(self) -> bool {
        self != FlightStatus::Flying
    }
}

/// Errors of the simulator.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Bad configuration.
    #[error("invalid simulation config: {0}")]
    Config(String),
    /// The renderer failed.
    #[error(transparent)]
    Render(#[from] RenderError),
    /// `step` before `reset`.
    #[error("the simulation has no room yet: call reset first")]
    NotReset,
}

/// What the drone and the expert see after a step.
#[derive(Debug, Clone)]
pub struct Observation {
    /// Frame number since reset (0 = the reset frame).
    pub frame: u64,
    /// Simulated time since reset (s).
    pub time: f32,
    /// Vehicle state.
    pub pose: Pose,
    /// Flight status.
    pub status: FlightStatus,
    /// RGB images of the rig (centre, left, right), empty without a camera.
    pub rgb: Vec<RgbImage>,
    /// The expert's depth image.
    pub depth: DepthImage,
    /// Standing on the landing gear (only with [`SimConfig::landing_gear`]).
    pub on_ground: bool,
}

struct Flight {
    room: Room,
    physics: Physics,
    expert: Expert,
    frame: u64,
    status: FlightStatus,
    last: Option<Observation>,
    on_ground: bool,
    touchdown_allowed: bool,
}

impl Flight {
    /// A flight in `room` from `start`, checked to fit; `seed` drives the expert's noise.
    fn start(config: &SimConfig, room: Room, start: Start, seed: u64) -> Result<Flight, SimError> {
        // The hull must fit where the flight starts.
        let he = config.vehicle.half_extents;
        let ground_start = config.rest_height().is_some_and(|r| start.z >= 0.0 && start.z <= r);
        let fits_z = ground_start || (start.z > he[2] && start.z < room.height - he[2]);
        let fits_x = start.x.abs() < room.width / 2.0 - he[0].max(he[1]);
        if !(fits_z && fits_x && start.yaw_offset.is_finite()) {
            return Err(SimError::Config(format!(
                "start x = {}, z = {} (yaw offset {}) does not fit room {} ({} m wide, {} m high) with the {}×{} m hull",
                start.x,
                start.z,
                start.yaw_offset,
                room.name,
                room.width,
                room.height,
                2.0 * he[0],
                2.0 * he[2]
            )));
        }
        // With landing gear, a start at or under the gear's height stands on the floor.
        let rest = config.rest_height();
        let on_ground = rest.is_some_and(|r| start.z <= r);
        let z = if on_ground { rest.unwrap_or(start.z) } else { start.z };
        let yaw = std::f32::consts::FRAC_PI_2 + start.yaw_offset;
        let physics = Physics::new(&room, config.vehicle, config.physics_hz as f32, [start.x, room.start_y, z], yaw);
        let expert = Expert::new(&room, config.expert, config.vehicle, 1.0 / config.camera_hz as f32, seed);
        Ok(Flight {
            room,
            physics,
            expert,
            frame: 0,
            status: FlightStatus::Flying,
            last: None,
            on_ground,
            touchdown_allowed: false,
        })
    }

    /// Hold a physical body-velocity setpoint for one camera frame (no capture).
    fn advance(&mut self, config: &SimConfig, sp: Setpoint) {
        let ticks = config.physics_hz / config.camera_hz;
        let limit = (config.time_limit_s * config.camera_hz as f32).round() as u64;
        // Whatever is asked (a setpoint of 1e20 m/s once froze the physics), the vehicle flies
        // within its advertised limits.
        let sp = config.vehicle.limit(sp);
        let gear = config.landing_gear;
        let rest = config.rest_height().unwrap_or(0.0);
        // With landing gear the vehicle flies on after the verdict (to land); a crash ends it.
        let goes_on = match self.status {
            FlightStatus::Flying => true,
            FlightStatus::Crashed(_) => false,
            FlightStatus::Crossed | FlightStatus::TimedOut => gear.is_some(),
        };
        if !goes_on {
            return;
        }
        for _ in 0..ticks {
            if self.on_ground {
                if sp.up <= LIFT_OFF_CLIMB {
                    continue; // motors idle on the floor
                }
                self.on_ground = false;
            }
            if let Some(s) = self.physics.step(sp) {
                self.status = FlightStatus::Crashed(s);
                break;
            }
            let pose = self.physics.pose();
            if !pose.is_finite() {
                self.status = FlightStatus::Crashed(Surface::Diverged);
                break;
            }
            if let Some(g) = gear
                && pose.position[2] <= rest
                && pose.velocity[2] < 0.0
            {
                // The skids touch the floor: a landing if the autopilot is landing and
                // the touchdown is gentle and level, else the gear goes through the floor.
                let gentle = -pose.velocity[2] <= g.max_touchdown_speed
                    && pose.roll.abs() <= g.max_touchdown_tilt
                    && pose.pitch.abs() <= g.max_touchdown_tilt;
                if !(self.touchdown_allowed && gentle) {
                    self.status = FlightStatus::Crashed(Surface::Floor);
                    break;
                }
                self.physics.settle(rest);
                self.on_ground = true;
            }
        }
        self.frame += 1;
        if !self.status.is_over() {
            if self.physics.pose().position[1] >= self.room.goal_y {
                self.status = FlightStatus::Crossed;
            } else if self.frame >= limit {
                self.status = FlightStatus::TimedOut;
            }
        }
    }

    /// Where the camera rig is: the body's position and rotation.
    fn eye(&self) -> ([f32; 3], nalgebra::UnitQuaternion<f32>) {
        (self.physics.pose().position, self.physics.rotation())
    }

    /// The depth camera's image of the current pose.
    fn depth(&self, camera: &DepthCamera) -> DepthImage {
        let (eye, rot) = self.eye();
        camera.capture(&self.physics, eye, &rot)
    }

    /// The observation of the current pose with these images (kept, less the RGB, for
    /// the expert).
    fn observe(&mut self, config: &SimConfig, rgb: Vec<RgbImage>, depth: DepthImage) -> Observation {
        let obs = Observation {
            frame: self.frame,
            time: self.frame as f32 / config.camera_hz as f32,
            pose: self.physics.pose(),
            status: self.status,
            rgb,
            depth,
            on_ground: self.on_ground,
        };
        self.last = Some(Observation { rgb: Vec::new(), ..obs.clone() });
        obs
    }

    /// The expert's control for the last observation (advances the expert's state).
    fn expert(&mut self, camera: &DepthCamera) -> Result<Control, SimError> {
        let obs = self.last.as_ref().ok_or(SimError::NotReset)?;
        let rot = self.physics.rotation();
        Ok(self.expert.control(&obs.pose, camera, &obs.depth, &rot))
    }
}

fn check_rates(config: &SimConfig) -> Result<(), SimError> {
    if config.physics_hz == 0 || config.camera_hz == 0 || !config.physics_hz.is_multiple_of(config.camera_hz) {
        return Err(SimError::Config(format!(
            "physics_hz ({}) must be a positive multiple of camera_hz ({})",
            config.physics_hz, config.camera_hz
        )));
    }
    if config.time_limit_s.is_nan() || config.time_limit_s <= 0.0 {
        return Err(SimError::Config(format!("time_limit_s must be positive, got {}", config.time_limit_s)));
    }
    Ok(())
}

/// The simulator.
pub struct Sim {
    config: SimConfig,
    depth_camera: DepthCamera,
    renderer: Option<Renderer>,
    flight: Option<Flight>,
}

impl Sim {
    /// Build a simulator; opens the graphics adapter if a camera is configured.
    pub fn new(config: SimConfig) -> Result<Self, SimError> {
        check_rates(&config)?;
        let renderer = config.camera.map(Renderer::new).transpose()?;
        Ok(Sim { depth_camera: DepthCamera::new(config.depth), renderer, flight: None, config })
    }

    /// Configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// The renderer, if a camera is configured.
    pub fn renderer(&self) -> Option<&Renderer> {
        self.renderer.as_ref()
    }

    /// The current room.
    pub fn room(&self) -> Option<&Room> {
        self.flight.as_ref().map(|f| &f.room)
    }

    /// Start a flight in `room` from `start`; `seed` drives the expert's noise.
    pub fn reset(&mut self, room: Room, start: Start, seed: u64) -> Result<Observation, SimError> {
        let flight = Flight::start(&self.config, room, start, seed)?;
        if let Some(r) = self.renderer.as_mut() {
            r.set_room(&flight.room)?;
        }
        self.flight = Some(flight);
        self.observe()
    }

    /// Whether a touchdown on the landing gear is a landing (the autopilot is landing) or,
    /// by default, a crash into the floor. Without landing gear every floor contact is a
    /// crash.
    pub fn set_touchdown_allowed(&mut self, allowed: bool) {
        if let Some(f) = self.flight.as_mut() {
            f.touchdown_allowed = allowed;
        }
    }

    /// Hold the normalised `control` for one camera frame and observe.
    pub fn step(&mut self, control: Control) -> Result<Observation, SimError> {
        let sp = self.config.vehicle.setpoint(control);
        self.step_setpoint(sp)
    }

    /// Hold a physical body-velocity setpoint (what MAVLink carries) for one camera frame.
    pub fn step_setpoint(&mut self, sp: Setpoint) -> Result<Observation, SimError> {
        self.flight.as_mut().ok_or(SimError::NotReset)?.advance(&self.config, sp);
        self.observe()
    }

    fn observe(&mut self) -> Result<Observation, SimError> {
        let f = self.flight.as_mut().ok_or(SimError::NotReset)?;
        let depth = f.depth(&self.depth_camera);
        let rgb = match self.renderer.as_mut() {
            Some(r) => {
                let (eye, rot) = f.eye();
                r.render(eye, &rot)?
            }
            None => Vec::new(),
        };
        Ok(f.observe(&self.config, rgb, depth))
    }

    /// The expert's control for the last observation (advances the expert's state).
    pub fn expert(&mut self) -> Result<Control, SimError> {
        self.flight.as_mut().ok_or(SimError::NotReset)?.expert(&self.depth_camera)
    }
}

/// What one environment of a [`SimBatch`] does in a step.
#[derive(Debug, Clone)]
pub enum BatchCommand {
    /// Start a flight (as [`Sim::reset`]) and observe it.
    Reset {
        /// The room.
        room: Room,
        /// Where in it.
        start: Start,
        /// The expert's noise.
        seed: u64,
    },
    /// Hold a normalised control for one camera frame and observe (as [`Sim::step`]).
    Control(Control),
    /// Hold a physical setpoint for one camera frame and observe (as [`Sim::step_setpoint`]).
    Setpoint(Setpoint),
    /// Nothing this step: no physics, no frame.
    Idle,
}

/// Where a [`SimBatch`]'s time went since it was built (wall seconds of each phase; the
/// physics and depth phases run the environments on every core).
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct BatchTimings {
    /// Steps taken.
    pub steps: u64,
    /// Frames observed (over every environment).
    pub frames: u64,
    /// The vehicles' physics (and resets).
    pub physics_s: f64,
    /// The expert's depth cameras (rapier ray casts).
    pub depth_s: f64,
    /// The renderer: upload, draws and the GPU's completion.
    pub render_s: f64,
    /// Mapping the readback and copying the pixels out.
    pub readback_s: f64,
}

/// N simulators stepped in lockstep: each [`SimBatch::step`] advances every environment
/// given a command (its physics on every core) and renders all their cameras in one submit
/// and one readback. Environment k's observations are bit-identical to those of a [`Sim`]
/// given the same commands.
pub struct SimBatch {
    config: SimConfig,
    depth_camera: DepthCamera,
    renderer: Option<Renderer>,
    flights: Vec<Option<Flight>>,
    timings: BatchTimings,
}

impl SimBatch {
    /// `envs` environments (1..=[`MAX_SLOTS`](crate::camera::render::MAX_SLOTS)); opens
    /// the graphics adapter once if a camera is configured.
    pub fn new(config: SimConfig, envs: usize) -> Result<Self, SimError> {
        check_rates(&config)?;
        if !(1..=crate::camera::render::MAX_SLOTS).contains(&envs) {
            return Err(SimError::Config(format!(
                "a batch of {envs} environments: 1..={} allowed",
                crate::camera::render::MAX_SLOTS
            )));
        }
        let renderer = config.camera.map(|c| Renderer::with_slots(c, envs)).transpose()?;
        Ok(SimBatch {
            depth_camera: DepthCamera::new(config.depth),
            renderer,
            flights: (0..envs).map(|_| None).collect(),
            config,
            timings: BatchTimings::default(),
        })
    }

    /// Configuration.
    pub fn config(&self) -> &SimConfig {
        &self.config
    }

    /// How many environments.
    pub fn len(&self) -> usize {
        self.flights.len()
    }

    /// Whether there are none (never: a batch has at least one).
    pub fn is_empty(&self) -> bool {
        self.flights.is_empty()
    }

    /// The renderer, if a camera is configured.
    pub fn renderer(&self) -> Option<&Renderer> {
        self.renderer.as_ref()
    }

    /// Environment `env`'s room.
    pub fn room(&self, env: usize) -> Option<&Room> {
        self.flights.get(env)?.as_ref().map(|f| &f.room)
    }

    /// Where the time went so far.
    pub fn timings(&self) -> BatchTimings {
        let mut t = self.timings;
        if let Some(r) = &self.renderer {
            let rt = r.timings();
            (t.render_s, t.readback_s) = (rt.render_s, rt.readback_s);
        }
        t
    }

    /// As [`Sim::set_touchdown_allowed`], for environment `env`.
    pub fn set_touchdown_allowed(&mut self, env: usize, allowed: bool) {
        if let Some(Some(f)) = self.flights.get_mut(env) {
            f.touchdown_allowed = allowed;
        }
    }

    /// One lockstep step: `commands[k]` for environment k (one per environment). Returns
    /// each environment's observation, `None` where it was idle. A reset that does not fit
    /// its room, or a step before an environment's first reset, fails the whole step and
    /// changes nothing.
    pub fn step(&mut self, commands: Vec<BatchCommand>) -> Result<Vec<Option<Observation>>, SimError> {
        if commands.len() != self.flights.len() {
            return Err(SimError::Config(format!(
                "{} commands for a batch of {} environments",
                commands.len(),
                self.flights.len()
            )));
        }
        let t0 = std::time::Instant::now();
        let config = &self.config;
        // Check everything first, so that a bad command changes nothing.
        let mut started: Vec<Option<Flight>> = Vec::with_capacity(commands.len());
        for (k, c) in commands.iter().enumerate() {
            started.push(match c {
                BatchCommand::Reset { room, start, seed } => {
                    if self.renderer.is_some() {
                        Renderer::check_room(room)?;
                    }
                    Some(Flight::start(config, room.clone(), *start, *seed)?)
                }
                BatchCommand::Control(_) | BatchCommand::Setpoint(_) if self.flights[k].is_none() => {
                    return Err(SimError::NotReset);
                }
                _ => None,
            });
        }
        let n = self.flights.len();
        // Per environment: not stepped (None), reset (Some(None)) or stepped (Some(Some(sp))).
        let mut what: Vec<Option<Option<Setpoint>>> = vec![None; commands.len()];
        for (k, (c, new)) in commands.into_iter().zip(started).enumerate() {
            what[k] = match c {
                BatchCommand::Reset { .. } => {
                    if let (Some(r), Some(f)) = (self.renderer.as_mut(), new.as_ref()) {
                        r.set_room_at(k, &f.room)?;
                    }
                    self.flights[k] = new;
                    Some(None)
                }
                BatchCommand::Control(control) => Some(Some(config.vehicle.setpoint(control))),
                BatchCommand::Setpoint(sp) => Some(Some(sp)),
                BatchCommand::Idle => None,
            };
        }
        // Physics, then depth, each environment on its own (rayon spreads them on every core).
        use rayon::prelude::*;
        let mut envs: Vec<(usize, &mut Flight, Option<Setpoint>)> = self
            .flights
            .iter_mut()
            .zip(what)
            .enumerate()
            .filter_map(|(k, (f, w))| Some((k, f.as_mut()?, w?)))
            .collect();
        envs.par_iter_mut().for_each(|(_, f, sp)| {
            if let Some(sp) = *sp {
                f.advance(config, sp);
            }
        });
        let t1 = std::time::Instant::now();
        let camera = &self.depth_camera;
        let depths: Vec<DepthImage> = envs.par_iter().map(|(_, f, _)| f.depth(camera)).collect();
        let t2 = std::time::Instant::now();
        let mut rgb = match self.renderer.as_mut() {
            Some(r) => {
                let requests: Vec<_> = envs
                    .iter()
                    .map(|(k, f, _)| {
                        let (eye, rot) = f.eye();
                        (*k, eye, rot)
                    })
                    .collect();
                r.render_slots(&requests)?
            }
            None => Vec::new(),
        };
        rgb.resize_with(envs.len(), Vec::new);
        let mut out: Vec<Option<Observation>> = (0..n).map(|_| None).collect();
        for (((k, f, _), depth), rgb) in envs.into_iter().zip(depths).zip(rgb) {
            out[k] = Some(f.observe(config, rgb, depth));
        }
        let t = &mut self.timings;
        t.steps += 1;
        t.frames += out.iter().filter(|o| o.is_some()).count() as u64;
        t.physics_s += (t1 - t0).as_secs_f64();
        t.depth_s += (t2 - t1).as_secs_f64();
        Ok(out)
    }

    /// The expert's control for environment `env`'s last observation (advances its expert).
    pub fn expert(&mut self, env: usize) -> Result<Control, SimError> {
        let f = self.flights.get_mut(env).and_then(|f| f.as_mut()).ok_or(SimError::NotReset)?;
        f.expert(&self.depth_camera)
    }
}

/// One row of a flight log.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryRow {
    /// Frame number.
    pub frame: u64,
    /// Time (s).
    pub time: f32,
    /// Vehicle state at the frame.
    pub pose: Pose,
    /// Control applied from this frame on.
    pub control: Control,
    /// Status at the frame.
    pub status: FlightStatus,
}

impl TrajectoryRow {
    /// The row of `obs` with the control applied from it.
    pub fn of(obs: &Observation, control: Control) -> Self {
        TrajectoryRow { frame: obs.frame, time: obs.time, pose: obs.pose, control, status: obs.status }
    }
}

/// A whole flight.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Trajectory {
    /// Room name.
    pub room: String,
    /// Start.
    pub start: Start,
    /// Seed of the expert's noise.
    pub seed: u64,
    /// Rows, one per frame.
    pub rows: Vec<TrajectoryRow>,
}

impl Trajectory {
    /// Final status.
    pub fn outcome(&self) -> FlightStatus {
        self.rows.last().map_or(FlightStatus::Flying, |r| r.status)
    }

    /// Largest y reached.
    pub fn max_y(&self) -> f32 {
        self.rows.iter().map(|r| r.pose.position[1]).fold(f32::NEG_INFINITY, f32::max)
    }

    /// SHA-256 over every row's frame, position, attitude and control, little-endian: the
    /// golden digest of a flight. Values are hashed as numbers (−0 as 0), so a control that
    /// crossed the MAVLink sign conventions hashes like the in-process one.
    pub fn digest(&self) -> String {
        let mut h = Sha256::new();
        for r in &self.rows {
            h.update(r.frame.to_le_bytes());
            let p = &r.pose;
            for v in p.position.iter().chain(&[p.roll, p.pitch, p.yaw]).chain(&r.control.to_array()) {
                h.update((v + 0.0).to_le_bytes());
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// CSV with a header line.
    pub fn to_csv(&self) -> String {
        let mut s =
            String::from("frame,time,x,y,z,roll,pitch,yaw,vx,vy,vz,c_vx,c_vy,c_vz,c_roll,c_pitch,c_yaw,status\n");
        for r in &self.rows {
            let p = &r.pose;
            let c = r.control.to_array();
            let status = match r.status {
                FlightStatus::Flying => "flying".to_string(),
                FlightStatus::Crossed => "crossed".to_string(),
                FlightStatus::TimedOut => "timedout".to_string(),
                FlightStatus::Crashed(s) => format!("crashed:{s:?}").to_lowercase(),
            };
            s += &format!(
                "{},{:.2},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{:.5},{}\n",
                r.frame,
                r.time,
                p.position[0],
                p.position[1],
                p.position[2],
                p.roll,
                p.pitch,
                p.yaw,
                p.velocity[0],
                p.velocity[1],
                p.velocity[2],
                c[0],
                c[1],
                c[2],
                c[3],
                c[4],
                c[5],
                status
            );
        }
        s
    }
}

/// Fly the expert from `start` until the flight ends or `max_frames` frames have passed.
pub fn fly_expert(
    sim: &mut Sim,
    room: Room,
    start: Start,
    seed: u64,
    max_frames: Option<u64>,
) -> Result<Trajectory, SimError> {
    fly_expert_exploring(sim, room, start, seed, max_frames, Exploration::default())
}

/// Seed offset of the vertical exploration noise: its own stream, apart from the expert's.
const VERTICAL_NOISE_STREAM: u64 = 0x7e27_1ca1_d0a2_7b01;
/// Seed offset of the yaw-rate exploration noise: a third stream.
const YAW_RATE_NOISE_STREAM: u64 = 0x3a9d_52c4_e1f0_86b3;

/// Disturbances the vehicle flies on top of the expert's command while the expert is
/// recorded (each an Ornstein–Uhlenbeck process in normalised command units; `None` is off).
/// The labels stay the expert's own commands: the data then hold states the expert never
/// visits, labelled with its way back, the noise injection of DART (Laskey et al., CoRL
/// 2017) on the axes a camera-only student drifts along.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Exploration {
    /// On the vertical command: the vehicle wanders off the expert's height.
    pub vertical: Option<NoiseParams>,
    /// On the yaw-rate command: the vehicle wanders off the expert's heading, the states a
    /// recovery camera imitates with a fixed yaw.
    pub yaw_rate: Option<NoiseParams>,
}

/// [`fly_expert`], with the vehicle flown off the expert's path by `exploration`. Each row
/// keeps the expert's own command as its label, not the disturbed one the vehicle flew.
pub fn fly_expert_exploring(
    sim: &mut Sim,
    room: Room,
    start: Start,
    seed: u64,
    max_frames: Option<u64>,
    exploration: Exploration,
) -> Result<Trajectory, SimError> {
    let name = room.name.clone();
    let dt = 1.0 / sim.config().camera_hz as f32;
    let mut push_vz = OuNoise::new(exploration.vertical, dt, seed ^ VERTICAL_NOISE_STREAM);
    let mut push_yaw = OuNoise::new(exploration.yaw_rate, dt, seed ^ YAW_RATE_NOISE_STREAM);
    let mut obs = sim.reset(room, start, seed)?;
    let mut rows = Vec::new();
    loop {
        let control = sim.expert()?;
        rows.push(TrajectoryRow::of(&obs, control));
        if obs.status.is_over() || max_frames.is_some_and(|m| obs.frame >= m) {
            break;
        }
        // The expert's command is already within limits: clamping again changes nothing
        // when the disturbances are off.
        let flown = Control { vz: push_vz.add_to(control.vz), yaw_rate: push_yaw.add_to(control.yaw_rate), ..control };
        obs = sim.step(flown.clamped())?;
    }
    Ok(Trajectory { room: name, start, seed, rows })
}
