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
use crate::expert::{Expert, ExpertParams};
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
        if config.physics_hz == 0 || config.camera_hz == 0 || !config.physics_hz.is_multiple_of(config.camera_hz) {
            return Err(SimError::Config(format!(
                "physics_hz ({}) must be a positive multiple of camera_hz ({})",
                config.physics_hz, config.camera_hz
            )));
        }
        if config.time_limit_s.is_nan() || config.time_limit_s <= 0.0 {
            return Err(SimError::Config(format!("time_limit_s must be positive, got {}", config.time_limit_s)));
        }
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
        // The hull must fit where the flight starts.
        let he = self.config.vehicle.half_extents;
        let ground_start = self.config.rest_height().is_some_and(|r| start.z >= 0.0 && start.z <= r);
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
        let rest = self.config.rest_height();
        let on_ground = rest.is_some_and(|r| start.z <= r);
        let z = if on_ground { rest.unwrap_or(start.z) } else { start.z };
        let yaw = std::f32::consts::FRAC_PI_2 + start.yaw_offset;
        let physics =
            Physics::new(&room, self.config.vehicle, self.config.physics_hz as f32, [start.x, room.start_y, z], yaw);
        let expert =
            Expert::new(&room, self.config.expert, self.config.vehicle, 1.0 / self.config.camera_hz as f32, seed);
        if let Some(r) = self.renderer.as_mut() {
            r.set_room(&room)?;
        }
        self.flight = Some(Flight {
            room,
            physics,
            expert,
            frame: 0,
            status: FlightStatus::Flying,
            last: None,
            on_ground,
            touchdown_allowed: false,
        });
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
        let ticks = self.config.physics_hz / self.config.camera_hz;
        let limit = (self.config.time_limit_s * self.config.camera_hz as f32).round() as u64;
        // Whatever is asked (a setpoint of 1e20 m/s once froze the physics), the vehicle flies
        // within its advertised limits.
        let sp = self.config.vehicle.limit(sp);
        let gear = self.config.landing_gear;
        let rest = self.config.rest_height().unwrap_or(0.0);
        let f = self.flight.as_mut().ok_or(SimError::NotReset)?;
        // With landing gear the vehicle flies on after the verdict (to land); a crash ends it.
        let goes_on = match f.status {
            FlightStatus::Flying => true,
            FlightStatus::Crashed(_) => false,
            FlightStatus::Crossed | FlightStatus::TimedOut => gear.is_some(),
        };
        if goes_on {
            for _ in 0..ticks {
                if f.on_ground {
                    if sp.up <= LIFT_OFF_CLIMB {
                        continue; // motors idle on the floor
                    }
                    f.on_ground = false;
                }
                if let Some(s) = f.physics.step(sp) {
                    f.status = FlightStatus::Crashed(s);
                    break;
                }
                let pose = f.physics.pose();
                if !pose.is_finite() {
                    f.status = FlightStatus::Crashed(Surface::Diverged);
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
                    if !(f.touchdown_allowed && gentle) {
                        f.status = FlightStatus::Crashed(Surface::Floor);
                        break;
                    }
                    f.physics.settle(rest);
                    f.on_ground = true;
                }
            }
            f.frame += 1;
            if !f.status.is_over() {
                if f.physics.pose().position[1] >= f.room.goal_y {
                    f.status = FlightStatus::Crossed;
                } else if f.frame >= limit {
                    f.status = FlightStatus::TimedOut;
                }
            }
        }
        self.observe()
    }

    fn observe(&mut self) -> Result<Observation, SimError> {
        let f = self.flight.as_mut().ok_or(SimError::NotReset)?;
        let pose = f.physics.pose();
        let rot = f.physics.rotation();
        let depth = self.depth_camera.capture(&f.physics, pose.position, &rot);
        let rgb = match self.renderer.as_mut() {
            Some(r) => r.render(pose.position, &rot)?,
            None => Vec::new(),
        };
        let obs = Observation {
            frame: f.frame,
            time: f.frame as f32 / self.config.camera_hz as f32,
            pose,
            status: f.status,
            rgb,
            depth,
            on_ground: f.on_ground,
        };
        f.last = Some(Observation { rgb: Vec::new(), ..obs.clone() });
        Ok(obs)
    }

    /// The expert's control for the last observation (advances the expert's state).
    pub fn expert(&mut self) -> Result<Control, SimError> {
        let f = self.flight.as_mut().ok_or(SimError::NotReset)?;
        let obs = f.last.as_ref().ok_or(SimError::NotReset)?;
        let rot = f.physics.rotation();
        Ok(f.expert.control(&obs.pose, &self.depth_camera, &obs.depth, &rot))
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
    let name = room.name.clone();
    let mut obs = sim.reset(room, start, seed)?;
    let mut rows = Vec::new();
    loop {
        let control = sim.expert()?;
        rows.push(TrajectoryRow::of(&obs, control));
        if obs.status.is_over() || max_frames.is_some_and(|m| obs.frame >= m) {
            break;
        }
        obs = sim.step(control)?;
    }
    Ok(Trajectory { room: name, start, seed, rows })
}
