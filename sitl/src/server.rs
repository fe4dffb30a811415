//! The SITL as a MAVLink autopilot (system 1, component 1) with a camera (component 100),
//! over UDP: an offboard/API port for the firmware and a ground-station stream.
//!
//! It emulates one of two autopilots ([`Autopilot`]), each as its own MAVLink behaviour
//! says (PX4: `px4_custom_mode.h`, Commander; ArduPilot Copter: `mode.h`,
//! `GCS_MAVLink_Copter.cpp`, `mode_guided.cpp`):
//!
//! * **Telemetry**: HEARTBEAT (QUADROTOR; MAV_AUTOPILOT_PX4 with PX4's main/sub custom
//!   modes, or MAV_AUTOPILOT_ARDUPILOTMEGA with Copter's mode numbers) and SYS_STATUS once a
//!   second of wall time and at once on every arming or mode change; ATTITUDE,
//!   LOCAL_POSITION_NED and EXTENDED_SYS_STATE (landed state; ArduPilot only once asked for
//!   with SET_MESSAGE_INTERVAL, as Copter streams it in no default group) every frame,
//!   stamped with the simulation time (`time_boot_ms`). World → NED only here:
//!   north = +y, east = +x, down = −z (the floor is z = 0), NED yaw = π/2 − yaw.
//! * **PX4** (default): set mode (176, param1 = 1, param2 = main mode, param3 = sub mode):
//!   OFFBOARD (6) needs a setpoint in the last second; AUTO.LOITER (4/3), AUTO.TAKEOFF
//!   (4/2), AUTO.LAND (4/6). Arming is accepted until the flight is over. Take-off either by
//!   upward velocity in OFFBOARD or by NAV_TAKEOFF (22; param7 is the altitude above the
//!   floor, NaN for MIS_TAKEOFF_ALT = 2.5 m), then LOITER. NAV_LAND (21) lands at the
//!   current position; disarmed 2 s after touchdown (COM_DISARM_LAND), or 10 s after arming
//!   without a take-off (COM_DISARM_PRFLT). In OFFBOARD, setpoints older than
//!   `setpoint_timeout` (COM_OF_LOSS_T, 1 s) switch to LOITER with a STATUSTEXT.
//! * **ArduPilot Copter** (`--autopilot ardupilot`): boots in STABILIZE (0); set mode by
//!   DO_SET_MODE or SET_MODE: STABILIZE, GUIDED (4), LOITER (5), LAND (9); others FAILED.
//!   Arming is FAILED in LAND ("Arm: LAND mode not armable"). NAV_TAKEOFF (param7 metres
//!   above home) only armed, landed and in GUIDED, and only upwards, else FAILED; the climb
//!   ends holding in GUIDED. Velocity setpoints are used only in GUIDED; one sent during
//!   the take-off cancels it, and on the floor they leave the vehicle there. GUIDED stops
//!   the vehicle when setpoints are older than GUID_TIMEOUT (3 s). NAV_LAND or LAND mode
//!   descends at LAND_SPEED (0.5 m/s) and disarms at touchdown. Disarmed 10 s after arming
//!   without a take-off (DISARM_DELAY).
//! * **Without landing gear** ([`crate::sim::SimConfig::landing_gear`], the paper's flights
//!   that begin after take-off): the vehicle spawns hovering at the start height, a
//!   take-off completes at once and a land command ends the flight. With it (`serve
//!   --start-on-ground`) take-off and landing are flown, and a touchdown outside a landing,
//!   too fast or tilted, is a crash.
//! * **Commands** also: set message interval (511, acknowledged). Others: UNSUPPORTED.
//! * **Setpoints**: SET_POSITION_TARGET_LOCAL_NED with type_mask 1479 (velocity + yaw rate)
//!   in BODY_NED (8) or LOCAL_NED (1); anything else is refused with a STATUSTEXT.
//! * **Camera**: each frame as DATA_TRANSMISSION_HANDSHAKE then ENCAPSULATED_DATA chunks, to
//!   the API peer only (see `crossroom_firmware::link::camera` for the format).
//! * **Who may command it** ([`ServeConfig::allow`]): only messages from the allowed
//!   system/component ids are handled (by default this vehicle's onboard computer, 1/191,
//!   and ground stations, system 255); the rest are dropped and counted. The API peer is
//!   pinned to the first address that sends a valid frame from an allowed id, so garbage or
//!   a stranger's frames never take the camera stream; it moves only after the pinned peer
//!   has been silent for [`PEER_STALE`]. The ground-station socket binds the API's
//!   interface unless told otherwise, and parameter lists are answered at most once a
//!   second (a list request is 20 bytes, the answer 10 messages).
//! * **Clocks**: lockstep (frame k+1 is simulated only once a setpoint stamped ≥ frame k's
//!   time arrived, or after `lockstep_timeout` of wall time) or real time (one frame per
//!   camera period of wall time) with injected latency and loss.

use std::collections::VecDeque;
use std::net::{SocketAddr, UdpSocket};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossroom_firmware::link::camera as cam;
use crossroom_firmware::link::frame::{Endpoint, FrameParser, LinkError, MAX_FRAME};
use crossroom_firmware::link::messages as fwmsg;
use crossroom_firmware::link::signing::{self, SignedLink};
use crossroom_firmware::mavlink::dialects::common::{
    ATTITUDE_DATA, COMMAND_ACK_DATA, COMMAND_LONG_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA,
    LOCAL_POSITION_NED_DATA, MavAutopilot, MavCmd, MavFrame, MavLandedState, MavMessage, MavModeFlag, MavParamType,
    MavResult, MavSeverity, MavState, MavSysStatusSensor, MavType, MavVtolState, PARAM_VALUE_DATA,
    SET_POSITION_TARGET_LOCAL_NED_DATA, SYS_STATUS_DATA,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::room::{Room, Start};
use crate::sim::{FlightStatus, Observation, Sim, SimError, Trajectory, TrajectoryRow};
use crate::vehicle::{Control, Setpoint, VehicleParams, wrap_angle as wrap};

/// `time_boot_ms` of frame 0: the flight starts one second after the autopilot booted, so
/// setpoints a pilot sends before its first frame (stamped 0) never answer a frame.
pub const BOOT_OFFSET_MS: u32 = 1000;

/// Largest UDP datagram the camera stream sends: five ENCAPSULATED_DATA frames.
pub const DATAGRAM_BUDGET: usize = 1400;

/// How long the pinned API peer may be silent before another allowed sender may take its
/// place (a firmware restarted on a new port).
pub const PEER_STALE: Duration = Duration::from_secs(3);

/// A sender allowed to command the vehicle: a system id and one of its components, or all.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Sender {
    /// System id.
    pub system: u8,
    /// Component id; `None` is any.
    pub component: Option<u8>,
}

impl Sender {
    /// Whether a message with this header's ids comes from the sender.
    pub fn matches(&self, system: u32, component: u8) -> bool {
        u32::from(self.system) == system && self.component.is_none_or(|c| c == component)
    }
}

impl std::str::FromStr for Sender {
    type Err = String;
    /// `SYSTEM` or `SYSTEM:COMPONENT`, e.g. `255` or `1:191`.
    fn from_str(s: &str) -> Result<Self, String> {
        let id = |v: &str| {
            v.trim().parse::<u8>().map_err(|_| format!("`{s}`: expected SYSTEM or SYSTEM:COMPONENT, ids 0–255"))
        };
        match s.split_once(':') {
            Some((sys, comp)) => Ok(Sender { system: id(sys)?, component: Some(id(comp)?) }),
            None => Ok(Sender { system: id(s)?, component: None }),
        }
    }
}

impl std::fmt::Display for Sender {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self.component {
            Some(c) => write!(f, "{}:{c}", self.system),
            None => write!(f, "{}", self.system),
        }
    }
}

/// The senders allowed by default: this vehicle's onboard computer (1/191, `crossroom-fw`)
/// and ground stations (system 255: QGroundControl, MAVProxy, pymavlink).
pub const DEFAULT_ALLOW: [Sender; 2] =
    [Sender { system: 1, component: Some(fwmsg::FIRMWARE_COMPONENT) }, Sender { system: 255, component: None }];

/// PX4 custom_mode for AUTO.LOITER (hold): main mode 4, sub mode 3.
pub const PX4_HOLD_CUSTOM_MODE: u32 = (4 << 16) | (3 << 24);
/// PX4 custom_mode for AUTO.TAKEOFF: main mode 4, sub mode 2.
pub const PX4_TAKEOFF_CUSTOM_MODE: u32 = (4 << 16) | (2 << 24);
/// PX4 custom_mode for AUTO.LAND: main mode 4, sub mode 6.
pub const PX4_LAND_CUSTOM_MODE: u32 = (4 << 16) | (6 << 24);
/// ArduPilot Copter's mode numbers (its `Mode::Number`) that the SITL flies.
pub mod ardupilot_mode {
    /// STABILIZE: manual (the boot mode here; with no pilot it holds).
    pub const STABILIZE: u32 = 0;
    /// GUIDED: flies the companion computer's setpoints (the firmware's own constant).
    pub const GUIDED: u32 = crossroom_firmware::link::messages::ARDUPILOT_GUIDED_MODE;
    /// LOITER: holds position.
    pub const LOITER: u32 = 5;
    /// LAND: descends and lands.
    pub const LAND: u32 = 9;
}
/// PX4's take-off altitude when NAV_TAKEOFF gives none (MIS_TAKEOFF_ALT, m).
pub const PX4_TAKEOFF_ALT: f32 = 2.5;
/// PX4's landing descent (MPC_LAND_SPEED, m/s).
pub const PX4_LAND_SPEED: f32 = 0.7;
/// PX4 disarms this long after touchdown (COM_DISARM_LAND, s).
pub const PX4_DISARM_LAND_S: f32 = 2.0;
/// ArduPilot's landing descent (LAND_SPEED, m/s).
pub const ARDUPILOT_LAND_SPEED: f32 = 0.5;
/// ArduPilot GUIDED stops the vehicle when velocity setpoints are older than this
/// (GUID_TIMEOUT).
pub const ARDUPILOT_GUIDED_TIMEOUT: Duration = Duration::from_secs(3);
/// Both autopilots disarm a vehicle armed on the floor that has not taken off after this
/// long (PX4 COM_DISARM_PRFLT, ArduPilot DISARM_DELAY).
pub const PREFLIGHT_DISARM: Duration = Duration::from_secs(10);
/// Take-off climb rate when the autopilot flies the take-off (m/s; capped by the vehicle's
/// vertical limit).
pub const TAKEOFF_CLIMB: f32 = 1.0;

/// Which autopilot the SITL emulates (the firmware's own names for them).
pub use crossroom_firmware::link::messages::Autopilot;

/// How simulated time advances.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum ClockMode {
    /// Deterministic: wait for the firmware's answer to each frame (or the timeout).
    Lockstep {
        /// Longest wall-time wait for an answer before stepping anyway.
        timeout: Duration,
    },
    /// Wall clock, with fault injection on every datagram in both directions.
    RealTime {
        /// Added one-way latency.
        latency: Duration,
        /// Probability of dropping a datagram.
        loss: f32,
        /// Seed of the loss process.
        seed: u64,
    },
}

/// Server settings.
#[derive(Debug, Clone)]
pub struct ServeConfig {
    /// Address the API/offboard port binds (the firmware sends here).
    pub api: SocketAddr,
    /// Where the ground-station stream goes (QGroundControl listens on 14550).
    pub gcs: Option<SocketAddr>,
    /// Clock mode.
    pub clock: ClockMode,
    /// Offboard-loss failsafe timeout.
    pub setpoint_timeout: Duration,
    /// Stop serving once the flight has ended and this long has passed.
    pub linger_after_end: Option<Duration>,
    /// Stop serving after this much wall time in any case.
    pub max_wall: Option<Duration>,
    /// Stop serving when this flag is set (from another thread).
    pub stop: Option<Arc<AtomicBool>>,
    /// Who may command the vehicle (see [`DEFAULT_ALLOW`]).
    pub allow: Vec<Sender>,
    /// Where the ground-station socket binds (default: the API's address, any port).
    pub gcs_bind: Option<SocketAddr>,
    /// MAVLink 2 signing key: when set, every frame received on either socket must be
    /// signed with it (unsigned, badly signed and replayed frames are dropped) and every
    /// frame sent is signed.
    pub signing_key: Option<[u8; signing::KEY_LEN]>,
    /// The autopilot emulated.
    pub autopilot: Autopilot,
}

impl Default for ServeConfig {
    fn default() -> Self {
        ServeConfig {
            api: SocketAddr::from(([127, 0, 0, 1], 14540)),
            gcs: Some(SocketAddr::from(([127, 0, 0, 1], 14550))),
            clock: ClockMode::Lockstep { timeout: Duration::from_secs(2) },
            setpoint_timeout: Duration::from_secs(1),
            linger_after_end: Some(Duration::from_secs(2)),
            max_wall: None,
            stop: None,
            allow: DEFAULT_ALLOW.to_vec(),
            gcs_bind: None,
            signing_key: None,
            autopilot: Autopilot::Px4,
        }
    }
}

/// Server errors.
#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    /// Socket trouble.
    #[error("UDP {what}: {source}")]
    Io {
        /// What was being done.
        what: String,
        /// The OS error.
        source: std::io::Error,
    },
    /// The simulator failed.
    #[error(transparent)]
    Sim(#[from] SimError),
    /// The video stream refused a frame.
    #[error("video out: {0}")]
    FrameSink(String),
    /// A camera is required to serve frames.
    #[error("the SITL server needs a camera: set SimConfig::camera")]
    NoCamera,
}

fn io(what: impl Into<String>) -> impl FnOnce(std::io::Error) -> ServeError {
    let what = what.into();
    move |source| ServeError::Io { what, source }
}

/// Counters reported at the end of a session.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct ServeStats {
    /// Camera frames sent.
    pub frames_sent: u64,
    /// Setpoints accepted.
    pub setpoints: u64,
    /// Setpoints refused (bad frame or mask).
    pub setpoints_refused: u64,
    /// Lockstep waits that timed out.
    pub lockstep_timeouts: u64,
    /// Times the offboard-loss failsafe triggered.
    pub failsafes: u64,
    /// Datagrams dropped by fault injection.
    pub injected_drops: u64,
    /// Lockstep answers received.
    pub answers: u64,
    /// Sum of lockstep round trips, last chunk of a frame sent → its answer handled (µs).
    pub answer_rtt_us_sum: u64,
    /// Largest such round trip (µs).
    pub answer_rtt_us_max: u64,
    /// Messages dropped: from a sender not allowed, or from another address than the
    /// pinned API peer.
    pub foreign: u64,
    /// Parameter-list requests not answered (within a second of the last one).
    pub rate_limited: u64,
    /// Frames dropped on a signed link: unsigned, badly signed or replayed.
    pub bad_signature: u64,
    /// Lift-offs from the floor.
    pub takeoffs: u64,
    /// Touchdowns that were landings.
    pub landings: u64,
}

/// What a session produced.
#[derive(Debug, Clone)]
pub struct ServeOutcome {
    /// The flight.
    pub trajectory: Trajectory,
    /// Counters.
    pub stats: ServeStats,
}

/// One line, as `crossroom-sitl serve` prints it: the flight (room, outcome, progress,
/// digest), then every counter by name.
impl std::fmt::Display for ServeOutcome {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let (t, s) = (&self.trajectory, &self.stats);
        write!(
            f,
            "{} {} max_y {:.2} frames {} digest {} | frames_sent {} setpoints {} refused {} lockstep_timeouts {} failsafes {} injected_drops {} foreign {} rate_limited {} bad_signature {} takeoffs {} landings {} final_z {:.2}",
            t.room,
            format!("{:?}", t.outcome()).to_lowercase(),
            t.max_y(),
            t.rows.len(),
            t.digest(),
            s.frames_sent,
            s.setpoints,
            s.setpoints_refused,
            s.lockstep_timeouts,
            s.failsafes,
            s.injected_drops,
            s.foreign,
            s.rate_limited,
            s.bad_signature,
            s.takeoffs,
            s.landings,
            t.rows.last().map_or(f32::NAN, |r| r.pose.position[2])
        )
    }
}

/// The flight modes emulated (each autopilot uses its own subset).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Mode {
    /// PX4 AUTO.LOITER, ArduPilot LOITER: hold position.
    Hold,
    /// PX4 OFFBOARD.
    Offboard,
    /// ArduPilot GUIDED.
    Guided,
    /// ArduPilot STABILIZE: manual; with no pilot on the sticks it holds.
    Stabilize,
    /// PX4 AUTO.TAKEOFF.
    Takeoff,
    /// PX4 AUTO.LAND, ArduPilot LAND.
    Land,
}

struct Delayed {
    due: Instant,
    bytes: Vec<u8>,
    to: SocketAddr,
    gcs: bool,
}

/// Where the camera's frames go instead of MAVLink: a video stream the companion computer
/// takes as its own camera (`video::VideoOut`, feature `video`), or a test's fake.
pub trait FrameSink: Send {
    /// One frame, `time_boot_ms` = `stamp`, the telemetry of which has already been sent.
    fn send_frame(&mut self, image: &crate::camera::render::RgbImage, stamp: u32) -> Result<(), String>;
}

/// The autopilot + camera endpoint.
pub struct Server {
    config: ServeConfig,
    /// Frames go here rather than over MAVLink, when set.
    frame_sink: Option<Box<dyn FrameSink>>,
    sim: Sim,
    api: UdpSocket,
    gcs: UdpSocket,
    api_peer: Option<SocketAddr>,
    /// When the pinned API peer last sent an allowed frame.
    api_peer_seen: Instant,
    /// When a parameter list was last sent.
    last_param_list: Option<Instant>,
    /// Whether the ground station was told about a refused sender already (once a session).
    told_foreign: bool,
    autopilot: Endpoint,
    camera: Endpoint,
    parser: FrameParser,
    /// The signed link, with a key.
    signing: Option<SignedLink>,
    /// Whether the ground station was told about refused signatures already.
    told_unsigned: bool,
    armed: bool,
    mode: Mode,
    last_setpoint: Option<(Instant, u32, Setpoint)>,
    rng: ChaCha8Rng,
    outbox: VecDeque<Delayed>,
    stats: ServeStats,
    params: Vec<(&'static str, f32)>,
    /// Status and yaw of the latest observation.
    status: FlightStatus,
    yaw: f32,
    /// LAND ended the flight (without landing gear).
    landed: bool,
    /// The autopilot emulated.
    profile: Autopilot,
    /// A take-off in progress: the height it climbs to.
    climb_to: Option<f32>,
    /// Whether the vehicle has left the floor since it was armed.
    lifted: bool,
    /// When it was armed (the pre-flight disarm timer).
    armed_at: Instant,
    /// Simulated time of the touchdown that landed it, while still armed.
    touched_down_at: Option<f32>,
    /// The latest observation stood on the floor.
    on_ground: bool,
    /// ArduPilot GUIDED stopped for stale setpoints (lockstep).
    guided_stale: bool,
    /// Whether EXTENDED_SYS_STATE is streamed (PX4 always; ArduPilot once asked).
    ext_state: bool,
    /// Send a heartbeat now (arming or mode changed).
    heartbeat_due: bool,
    /// Simulated time of the latest observation (s).
    sim_time: f32,
    /// Height of the latest observation (m above the floor).
    height: f32,
}

/// Receive buffer asked for on the API socket (bytes). Linux's default, 208 KiB, holds three
/// of the 64 KiB datagrams anyone on the network may send to the port: a burst of them while
/// the server renders a frame would push out the firmware's answers, and a lockstep flight
/// would wait for one that the kernel dropped.
pub const API_RECV_BUFFER: usize = 4 << 20;

/// `time_boot_ms` of an observation.
pub fn stamp(obs: &Observation) -> u32 {
    BOOT_OFFSET_MS + (obs.time * 1000.0).round() as u32
}

impl Server {
    /// The API socket's receive buffer as the OS granted it (bytes; Linux reports twice
    /// what it reserves for data and caps the request at `net.core.rmem_max`).
    pub fn api_recv_buffer(&self) -> Option<usize> {
        socket2::SockRef::from(&self.api).recv_buffer_size().ok()
    }

    /// Bind the sockets. `sim` must have a camera.
    pub fn bind(sim: Sim, config: ServeConfig) -> Result<Self, ServeError> {
        let cam = sim.config().camera.ok_or(ServeError::NoCamera)?;
        let api = UdpSocket::bind(config.api).map_err(io(format!("binding API port {}", config.api)))?;
        // Non-blocking: socket read timeouts round up to a kernel tick (4–10 ms), which would
        // cap lockstep at a few tens of frames per second; the loop sleeps 100 µs instead.
        api.set_nonblocking(true).map_err(io("socket option"))?;
        // Best effort: where the OS refuses the size (or caps it, as Linux does at
        // net.core.rmem_max), the default buffer still serves an unflooded link.
        let _ = socket2::SockRef::from(&api).set_recv_buffer_size(API_RECV_BUFFER);
        let gcs_bind = config.gcs_bind.unwrap_or(SocketAddr::new(config.api.ip(), 0));
        let gcs = UdpSocket::bind(gcs_bind).map_err(io(format!("binding the ground-station socket {gcs_bind}")))?;
        gcs.set_nonblocking(true).map_err(io("socket option"))?;
        let seed = match config.clock {
            ClockMode::RealTime { seed, .. } => seed,
            ClockMode::Lockstep { .. } => 0,
        };
        let sc = sim.config();
        let mut params = vec![
            ("SIM_PHYS_HZ", sc.physics_hz as f32),
            ("SIM_CAM_HZ", sc.camera_hz as f32),
            ("SIM_CAM_W", cam.width as f32),
            ("SIM_CAM_H", cam.height as f32),
            ("SIM_CAM_HFOV", cam.hfov_deg),
            ("SIM_TIME_LIMIT", sc.time_limit_s),
        ];
        // The limits under each autopilot's own parameter names and units.
        params.extend(match config.autopilot {
            Autopilot::Px4 => [
                ("MPC_XY_VEL_MAX", sc.vehicle.max_speed),
                ("MPC_Z_VEL_MAX", sc.vehicle.max_vertical_speed),
                ("MPC_YAWRAUTO_MAX", sc.vehicle.max_yaw_rate.to_degrees()),
                ("COM_OF_LOSS_T", config.setpoint_timeout.as_secs_f32()),
                ("MPC_LAND_SPEED", PX4_LAND_SPEED),
            ],
            Autopilot::ArduPilot => [
                ("WPNAV_SPEED", sc.vehicle.max_speed * 100.0),
                ("WPNAV_SPEED_UP", sc.vehicle.max_vertical_speed * 100.0),
                ("ATC_RATE_Y_MAX", sc.vehicle.max_yaw_rate.to_degrees()),
                ("GUID_TIMEOUT", ARDUPILOT_GUIDED_TIMEOUT.as_secs_f32()),
                ("LAND_SPEED", ARDUPILOT_LAND_SPEED * 100.0),
            ],
        });
        let signing = config.signing_key.map(|k| SignedLink::new(k, 0).with_clock(signing::wall_timestamp));
        let profile = config.autopilot;
        Ok(Server {
            profile,
            climb_to: None,
            lifted: false,
            armed_at: Instant::now(),
            touched_down_at: None,
            on_ground: false,
            guided_stale: false,
            ext_state: profile == Autopilot::Px4,
            heartbeat_due: false,
            sim_time: 0.0,
            height: 0.0,
            signing,
            told_unsigned: false,
            config,
            frame_sink: None,
            sim,
            api,
            gcs,
            api_peer: None,
            api_peer_seen: Instant::now(),
            last_param_list: None,
            told_foreign: false,
            autopilot: Endpoint::new(fwmsg::AUTOPILOT_SYSTEM, fwmsg::AUTOPILOT_COMPONENT),
            camera: Endpoint::new(fwmsg::AUTOPILOT_SYSTEM, fwmsg::CAMERA_COMPONENT),
            parser: FrameParser::new(),
            armed: false,
            mode: Server::boot_mode(profile),
            last_setpoint: None,
            rng: ChaCha8Rng::seed_from_u64(seed),
            outbox: VecDeque::new(),
            stats: ServeStats::default(),
            params,
            status: FlightStatus::Flying,
            yaw: 0.0,
            landed: false,
        })
    }

    /// Send the camera's frames to `sink` instead of MAVLink ENCAPSULATED_DATA (telemetry
    /// still goes over MAVLink, just before each frame).
    pub fn with_frame_sink(mut self, sink: Box<dyn FrameSink>) -> Self {
        self.frame_sink = Some(sink);
        self
    }

    /// The address the API port is bound to.
    pub fn api_addr(&self) -> Result<SocketAddr, ServeError> {
        self.api.local_addr().map_err(io("local address"))
    }

    /// Fly one flight in `room` from `start` (expert noise seed `seed` only matters for the
    /// expert annotation): serve until it ends (plus the linger time) or `max_wall`.
    pub fn run(&mut self, room: Room, start: Start, seed: u64) -> Result<ServeOutcome, ServeError> {
        let name = room.name.clone();
        let mut obs = self.sim.reset(room, start, seed)?;
        self.landed = false;
        self.armed = false;
        self.mode = Server::boot_mode(self.profile);
        self.last_setpoint = None;
        self.climb_to = None;
        self.lifted = false;
        self.touched_down_at = None;
        self.guided_stale = false;
        self.observe(&obs);
        let gear = self.sim.config().landing_gear.is_some();
        let mut verdict_frame: Option<u64> = None;
        let t0 = Instant::now();
        let mut rows = Vec::new();
        let mut last_heartbeat: Option<Instant> = None;
        let mut ended_at: Option<Instant> = None;
        let frame_period = Duration::from_secs_f64(1.0 / self.sim.config().camera_hz as f64);
        let mut next_frame = Instant::now();
        let mut frame_sent_for: Option<u64> = None;
        let mut wait_started = Instant::now();
        let mut answered_since = 0u32; // frames without an answer (lockstep)
        let mut started = false; // the flight clock starts at the first OFFBOARD
        let (mut stale_next_frame, mut stale_seen) = (Instant::now(), false);
        loop {
            let now = Instant::now();
            if self.config.max_wall.is_some_and(|m| now - t0 > m)
                || self.config.stop.as_ref().is_some_and(|s| s.load(Ordering::Relaxed))
            {
                break;
            }
            if let (Some(e), Some(l)) = (ended_at, self.config.linger_after_end)
                && now - e > l
            {
                break;
            }
            if self.heartbeat_due || last_heartbeat.is_none_or(|t| now - t >= Duration::from_secs(1)) {
                self.heartbeat_due = false;
                self.send_heartbeat(obs.status)?;
                if !self.accepts_setpoints() {
                    // Idle: position and attitude at 1 Hz so a ground station sees the vehicle.
                    self.send_telemetry(&obs)?;
                }
                last_heartbeat = Some(now);
            }
            let was_armed = self.armed;
            if self.poll_incoming()? == 0 {
                std::thread::sleep(Duration::from_micros(100));
            }
            self.flush_outbox(false)?;
            if gear && self.armed && !self.lifted && self.armed_at.elapsed() > PREFLIGHT_DISARM {
                self.disarm("disarmed: no take-off after arming")?;
            }
            if obs.status.is_over() {
                verdict_frame.get_or_insert(obs.frame);
            }
            let over = if gear {
                // With landing gear the flight goes on after the verdict until the vehicle
                // is disarmed (landed), crashes, or a minute of simulated time has passed.
                matches!(obs.status, FlightStatus::Crashed(_))
                    || (!self.armed && (self.lifted || obs.status.is_over()))
                    || verdict_frame.is_some_and(|v| obs.frame - v >= u64::from(self.sim.config().camera_hz) * 60)
            } else {
                obs.status.is_over() || self.landed
            };
            if over {
                // A disarm after the end (a pilot landing at the goal) restarts the linger,
                // so that the pilot sees it.
                if was_armed != self.armed {
                    ended_at = Some(now);
                }
                ended_at.get_or_insert(now);
                std::thread::sleep(Duration::from_millis(2));
                continue;
            }
            let flying = self.accepts_setpoints();
            // Lockstep: ArduPilot stopped by GUID_TIMEOUT flies on its own until answered.
            let lockstep_flying = flying && !self.guided_stale;
            let frame_time_ms = stamp(&obs);
            match self.config.clock {
                ClockMode::Lockstep { timeout } => {
                    if !lockstep_flying {
                        if self.armed && (started || self.flies_itself()) {
                            // The autopilot flies on its own (hold after a failsafe,
                            // take-off, landing): no answer to wait for.
                            started = true;
                            if self.guided_stale {
                                // ArduPilot stays in GUIDED: a setpoint answering a frame
                                // takes the vehicle back. Paced at the camera rate of wall
                                // time, so that the pilot can answer and is not flooded.
                                if Instant::now() < stale_next_frame {
                                    continue;
                                }
                                stale_next_frame = Instant::now() + frame_period;
                                stale_seen = true;
                                self.send_frame(&obs)?;
                            }
                            let sp = self.autopilot_setpoint();
                            obs = self.advance(&mut rows, obs, sp)?;
                            self.send_telemetry(&obs)?;
                            continue;
                        }
                        // Not yet flying: the world waits (the clock starts at OFFBOARD).
                        frame_sent_for = None;
                        continue;
                    }
                    started = true;
                    if std::mem::take(&mut stale_seen) {
                        answered_since = 0; // taken back from GUID_TIMEOUT by an answer
                    }
                    if frame_sent_for != Some(obs.frame) {
                        self.send_frame(&obs)?;
                        frame_sent_for = Some(obs.frame);
                        wait_started = Instant::now();
                    }
                    // The answer: a setpoint stamped with this frame's time, received after
                    // the frame went out.
                    let answer = self.last_setpoint.filter(|(at, t, _)| *t == frame_time_ms && *at >= wait_started);
                    let timed_out = Instant::now() - wait_started > timeout;
                    if answer.is_none() && !timed_out {
                        continue;
                    }
                    if answer.is_none() {
                        self.stats.lockstep_timeouts += 1;
                        answered_since += 1;
                    } else {
                        answered_since = 0;
                        let rtt = wait_started.elapsed().as_micros() as u64;
                        self.stats.answers += 1;
                        self.stats.answer_rtt_us_sum += rtt;
                        self.stats.answer_rtt_us_max = self.stats.answer_rtt_us_max.max(rtt);
                    }
                    // Sim-time failsafe: no answer for setpoint_timeout of simulated time.
                    let limit = (self.config.setpoint_timeout.as_secs_f64() / frame_period.as_secs_f64()).ceil() as u32;
                    let sp = if answered_since >= limit.max(1) {
                        self.failsafe("lockstep: no setpoint answers")?;
                        Setpoint::default()
                    } else {
                        self.last_setpoint.map(|(_, _, s)| s).unwrap_or_default()
                    };
                    obs = self.advance(&mut rows, obs, sp)?;
                }
                ClockMode::RealTime { .. } => {
                    if Instant::now() < next_frame {
                        continue;
                    }
                    next_frame += frame_period;
                    started |= flying || (self.armed && self.flies_itself());
                    if !flying && self.armed && started {
                        let sp = self.autopilot_setpoint();
                        obs = self.advance(&mut rows, obs, sp)?;
                    } else if flying {
                        let timeout = match self.profile {
                            Autopilot::Px4 => self.config.setpoint_timeout,
                            Autopilot::ArduPilot => ARDUPILOT_GUIDED_TIMEOUT,
                        };
                        let fresh = self.last_setpoint.filter(|(at, _, _)| Instant::now() - *at <= timeout);
                        let sp = match fresh {
                            Some((_, _, s)) => s,
                            // Copter holding after its take-off has no velocity target to
                            // time out.
                            None if self.profile == Autopilot::ArduPilot && self.last_setpoint.is_none() => {
                                Setpoint::default()
                            }
                            None => {
                                self.failsafe("offboard setpoints lost")?;
                                Setpoint::default()
                            }
                        };
                        obs = self.advance(&mut rows, obs, sp)?;
                    }
                    self.send_frame(&obs)?;
                }
            }
        }
        self.flush_outbox(true)?;
        if rows.last().is_none_or(|r: &TrajectoryRow| r.frame != obs.frame) {
            rows.push(TrajectoryRow::of(&obs, Control::default()));
        }
        Ok(ServeOutcome { trajectory: Trajectory { room: name, start, seed, rows }, stats: self.stats })
    }

    fn advance(
        &mut self,
        rows: &mut Vec<TrajectoryRow>,
        obs: Observation,
        sp: Setpoint,
    ) -> Result<Observation, ServeError> {
        rows.push(TrajectoryRow::of(&obs, normalised(&self.sim.config().vehicle, sp)));
        self.sim.set_touchdown_allowed(self.mode == Mode::Land);
        let before = self.status;
        let next = self.sim.step_setpoint(sp)?;
        self.observe(&next);
        if self.armed && !next.on_ground && !self.lifted {
            self.lifted = true;
            self.stats.takeoffs += 1;
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, "takeoff detected")?;
        }
        if self.armed && self.lifted && next.on_ground && self.touched_down_at.is_none() {
            self.touched_down_at = Some(next.time);
            self.stats.landings += 1;
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, "landing detected")?;
        }
        self.land_disarm_check()?;
        if next.status == before {
            // Only a change of verdict is announced.
        } else if let FlightStatus::Crashed(s) = next.status {
            self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, &format!("crash: hit {s:?}"))?;
            self.armed = false;
            self.heartbeat_due = true;
        } else if next.status == FlightStatus::Crossed {
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, "goal reached: room crossed")?;
        } else if next.status == FlightStatus::TimedOut {
            self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "time limit reached")?;
        }
        if next.status.is_over() && next.status != before && self.sim.config().landing_gear.is_none() {
            // Without landing gear the paper's flight ends at its verdict: the vehicle is
            // disarmed there (a pilot holding at the goal is done at once).
            self.armed = false;
            self.heartbeat_due = true;
        }
        Ok(next)
    }

    fn failsafe(&mut self, why: &str) -> Result<(), ServeError> {
        if self.mode == Mode::Offboard {
            self.set_mode(Mode::Hold);
            self.stats.failsafes += 1;
            self.statustext(MavSeverity::MAV_SEVERITY_WARNING, &format!("failsafe: {why}; holding"))?;
        } else if self.mode == Mode::Guided && !self.guided_stale {
            // ArduPilot: GUID_TIMEOUT zeroes the velocity and stays in GUIDED.
            self.guided_stale = true;
            self.stats.failsafes += 1;
            self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "failsafe: guided setpoints timed out; stopping")?;
        }
        Ok(())
    }

    /// The mode the autopilot boots in.
    fn boot_mode(profile: Autopilot) -> Mode {
        match profile {
            Autopilot::Px4 => Mode::Hold,
            Autopilot::ArduPilot => Mode::Stabilize,
        }
    }

    fn set_mode(&mut self, m: Mode) {
        if self.mode != m {
            self.mode = m;
            self.heartbeat_due = true;
            if m != Mode::Guided && m != Mode::Takeoff {
                self.climb_to = None;
            }
        }
    }

    fn disarm(&mut self, text: &str) -> Result<(), ServeError> {
        if self.armed {
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, text)?;
        }
        self.armed = false;
        self.heartbeat_due = true;
        self.climb_to = None;
        self.set_mode(Server::boot_mode(self.profile));
        Ok(())
    }

    fn observe(&mut self, obs: &Observation) {
        self.status = obs.status;
        self.yaw = obs.pose.yaw;
        self.on_ground = obs.on_ground;
        self.sim_time = obs.time;
        self.height = obs.pose.position[2];
    }

    /// Whether the companion computer's setpoints fly the vehicle now (lockstep waits for
    /// them).
    fn accepts_setpoints(&self) -> bool {
        self.armed
            && match self.profile {
                Autopilot::Px4 => self.mode == Mode::Offboard,
                // Copter ignores velocity on the floor and during its take-off climb.
                Autopilot::ArduPilot => self.mode == Mode::Guided && self.climb_to.is_none() && !self.on_ground,
            }
    }

    /// Whether the autopilot moves the vehicle on its own now (take-off, landing).
    fn flies_itself(&self) -> bool {
        self.climb_to.is_some() || (self.mode == Mode::Land && !self.on_ground)
    }

    /// What the autopilot flies when the companion computer's setpoints do not.
    fn autopilot_setpoint(&mut self) -> Setpoint {
        let v = self.sim.config().vehicle;
        if self.mode == Mode::Land {
            let speed = match self.profile {
                Autopilot::Px4 => PX4_LAND_SPEED,
                Autopilot::ArduPilot => ARDUPILOT_LAND_SPEED,
            };
            return Setpoint { up: -speed.min(v.max_vertical_speed), ..Setpoint::default() };
        }
        if let Some(target) = self.climb_to {
            let left = target - self.height;
            if left <= 0.03 {
                self.climb_to = None;
                if self.mode == Mode::Takeoff {
                    self.set_mode(Mode::Hold);
                }
                return Setpoint::default();
            }
            // Slowing into the height: the velocity loop's lag overshoots by about v / gain.
            let up = (1.5 * left).min(TAKEOFF_CLIMB).min(v.max_vertical_speed).max(0.1);
            return Setpoint { up, ..Setpoint::default() };
        }
        Setpoint::default()
    }

    /// Disarm after landing: PX4 COM_DISARM_LAND after touchdown, ArduPilot's LAND at once.
    fn land_disarm_check(&mut self) -> Result<(), ServeError> {
        let delay = match self.profile {
            Autopilot::Px4 => PX4_DISARM_LAND_S,
            Autopilot::ArduPilot => 0.0,
        };
        if let Some(t) = self.touched_down_at
            && self.armed
            && self.on_ground
            && self.sim_time - t >= delay
        {
            self.touched_down_at = None;
            self.disarm("landed: disarmed")?;
        }
        Ok(())
    }

    // ---- outgoing ----

    fn send(&mut self, from_camera: bool, msg: &MavMessage, to_gcs: bool, to_api: bool) -> Result<(), ServeError> {
        let mut buf = [0u8; MAX_FRAME];
        let ep = if from_camera { &mut self.camera } else { &mut self.autopilot };
        // Our buffers always fit a frame: encoding cannot fail here.
        let n = ep.encode_with(&mut self.signing, msg, &mut buf).unwrap_or(0);
        let bytes = &buf[..n];
        if to_api && let Some(peer) = self.api_peer {
            self.emit(bytes, peer, false)?;
        }
        if to_gcs && let Some(g) = self.config.gcs {
            self.emit(bytes, g, true)?;
        }
        Ok(())
    }

    fn emit_api(&mut self, bytes: &[u8]) -> Result<(), ServeError> {
        match self.api_peer {
            Some(peer) if !bytes.is_empty() => self.emit(bytes, peer, false),
            _ => Ok(()),
        }
    }

    fn emit(&mut self, bytes: &[u8], to: SocketAddr, gcs: bool) -> Result<(), ServeError> {
        if let ClockMode::RealTime { latency, loss, .. } = self.config.clock {
            if loss > 0.0 && self.rng.random::<f32>() < loss {
                self.stats.injected_drops += 1;
                return Ok(());
            }
            if !latency.is_zero() {
                self.outbox.push_back(Delayed { due: Instant::now() + latency, bytes: bytes.to_vec(), to, gcs });
                return Ok(());
            }
        }
        self.raw_send(bytes, to, gcs)
    }

    fn raw_send(&self, bytes: &[u8], to: SocketAddr, gcs: bool) -> Result<(), ServeError> {
        let sock = if gcs { &self.gcs } else { &self.api };
        match sock.send_to(bytes, to) {
            Ok(_) => Ok(()),
            // No ground station listening, or a full buffer: telemetry is best effort.
            Err(e)
                if matches!(
                    e.kind(),
                    std::io::ErrorKind::ConnectionRefused
                        | std::io::ErrorKind::WouldBlock
                        | std::io::ErrorKind::TimedOut
                ) =>
            {
                Ok(())
            }
            Err(e) => Err(ServeError::Io { what: format!("sending to {to}"), source: e }),
        }
    }

    fn flush_outbox(&mut self, all: bool) -> Result<(), ServeError> {
        let now = Instant::now();
        while self.outbox.front().is_some_and(|d| all || d.due <= now) {
            if let Some(d) = self.outbox.pop_front() {
                self.raw_send(&d.bytes, d.to, d.gcs)?;
            }
        }
        Ok(())
    }

    fn statustext(&mut self, severity: MavSeverity, text: &str) -> Result<(), ServeError> {
        self.send(false, &fwmsg::statustext(severity, text), true, true)
    }

    fn send_heartbeat(&mut self, status: FlightStatus) -> Result<(), ServeError> {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if self.armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let (autopilot, custom_mode) = match self.profile {
            // Ground stations (QGroundControl, MAVProxy, pymavlink) name the custom modes
            // by the autopilot the heartbeat names, and set them by name.
            Autopilot::Px4 => {
                if self.mode == Mode::Offboard {
                    base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
                }
                let m = match self.mode {
                    Mode::Offboard => fwmsg::PX4_OFFBOARD_CUSTOM_MODE,
                    Mode::Takeoff => PX4_TAKEOFF_CUSTOM_MODE,
                    Mode::Land => PX4_LAND_CUSTOM_MODE,
                    Mode::Hold | Mode::Guided | Mode::Stabilize => PX4_HOLD_CUSTOM_MODE,
                };
                (MavAutopilot::MAV_AUTOPILOT_PX4, m)
            }
            Autopilot::ArduPilot => {
                // Copter's base_mode: always stabilize, manual input and custom mode;
                // guided while its position controller runs.
                base |= MavModeFlag::MAV_MODE_FLAG_STABILIZE_ENABLED | MavModeFlag::MAV_MODE_FLAG_MANUAL_INPUT_ENABLED;
                if matches!(self.mode, Mode::Guided | Mode::Hold) {
                    base |= MavModeFlag::MAV_MODE_FLAG_GUIDED_ENABLED;
                }
                let m = match self.mode {
                    Mode::Guided | Mode::Offboard | Mode::Takeoff => ardupilot_mode::GUIDED,
                    Mode::Hold => ardupilot_mode::LOITER,
                    Mode::Land => ardupilot_mode::LAND,
                    Mode::Stabilize => ardupilot_mode::STABILIZE,
                };
                (MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA, m)
            }
        };
        let system_status = match status {
            FlightStatus::Crashed(_) => MavState::MAV_STATE_EMERGENCY,
            _ if self.armed => MavState::MAV_STATE_ACTIVE,
            _ => MavState::MAV_STATE_STANDBY,
        };
        let hb = MavMessage::HEARTBEAT(HEARTBEAT_DATA {
            custom_mode,
            mavtype: MavType::MAV_TYPE_QUADROTOR,
            autopilot,
            base_mode: base,
            system_status,
            mavlink_version: 3,
        });
        self.send(false, &hb, true, true)?;
        let sensors = MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_GYRO
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_3D_ACCEL
            | MavSysStatusSensor::MAV_SYS_STATUS_SENSOR_VISION_POSITION;
        let ss = MavMessage::SYS_STATUS(SYS_STATUS_DATA {
            onboard_control_sensors_present: sensors,
            onboard_control_sensors_enabled: sensors,
            // No geofence, so none breached (MAVProxy reads a missing health bit as a breach).
            onboard_control_sensors_health: sensors | MavSysStatusSensor::MAV_SYS_STATUS_GEOFENCE,
            load: 0,
            voltage_battery: 12_600,
            current_battery: -1,
            drop_rate_comm: 0,
            errors_comm: self.parser.stats().bad_crc.min(u16::MAX as u32) as u16,
            errors_count1: 0,
            errors_count2: 0,
            errors_count3: 0,
            errors_count4: 0,
            battery_remaining: -1,
        });
        self.send(false, &ss, true, true)
    }

    fn send_frame(&mut self, obs: &Observation) -> Result<(), ServeError> {
        self.send_telemetry(obs)?;
        if let (Some(img), Some(sink)) = (obs.rgb.first(), self.frame_sink.as_mut()) {
            sink.send_frame(img, stamp(obs)).map_err(ServeError::FrameSink)?;
            self.stats.frames_sent += 1;
        } else if let Some(img) = obs.rgb.first() {
            let (w, h) = (img.width as u16, img.height as u16);
            let hs = cam::handshake(w, h);
            self.send(true, &MavMessage::DATA_TRANSMISSION_HANDSHAKE(hs.clone()), false, true)?;
            // Several chunks per datagram (under a 1500-byte MTU): a burst of hundreds of
            // small datagrams overflows the receiver's socket buffer.
            let mut batch = Vec::with_capacity(DATAGRAM_BUDGET);
            let mut buf = [0u8; MAX_FRAME];
            for i in 0..hs.packets {
                let chunk = MavMessage::ENCAPSULATED_DATA(cam::chunk(&img.data, i));
                let n = self.camera.encode_with(&mut self.signing, &chunk, &mut buf).unwrap_or(0);
                if batch.len() + n > DATAGRAM_BUDGET {
                    self.emit_api(&batch)?;
                    batch.clear();
                }
                batch.extend_from_slice(&buf[..n]);
            }
            self.emit_api(&batch)?;
            self.stats.frames_sent += 1;
        }
        Ok(())
    }

    fn send_telemetry(&mut self, obs: &Observation) -> Result<(), ServeError> {
        let t = stamp(obs);
        let p = obs.pose;
        let ned_yaw = wrap(std::f32::consts::FRAC_PI_2 - p.yaw);
        let lp = MavMessage::LOCAL_POSITION_NED(LOCAL_POSITION_NED_DATA {
            time_boot_ms: t,
            x: p.position[1],
            y: p.position[0],
            z: -p.position[2],
            vx: p.velocity[1],
            vy: p.velocity[0],
            vz: -p.velocity[2],
        });
        // Body rates FLU → FRD: roll rate keeps its sign, pitch and yaw rates flip.
        let att = MavMessage::ATTITUDE(ATTITUDE_DATA {
            time_boot_ms: t,
            roll: p.roll,
            pitch: p.pitch,
            yaw: ned_yaw,
            rollspeed: p.body_rates[0],
            pitchspeed: -p.body_rates[1],
            yawspeed: -p.body_rates[2],
        });
        self.send(false, &lp, true, true)?;
        self.send(false, &att, true, true)?;
        if self.ext_state {
            let landed_state = if obs.on_ground {
                MavLandedState::MAV_LANDED_STATE_ON_GROUND
            } else if self.mode == Mode::Land {
                MavLandedState::MAV_LANDED_STATE_LANDING
            } else if self.climb_to.is_some() {
                MavLandedState::MAV_LANDED_STATE_TAKEOFF
            } else {
                MavLandedState::MAV_LANDED_STATE_IN_AIR
            };
            let es = MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                vtol_state: MavVtolState::MAV_VTOL_STATE_UNDEFINED,
                landed_state,
            });
            self.send(false, &es, true, true)?;
        }
        Ok(())
    }

    // ---- incoming ----

    /// Read and handle every datagram waiting on both sockets; returns how many arrived.
    fn poll_incoming(&mut self) -> Result<usize, ServeError> {
        let mut buf = [0u8; 2048];
        let mut count = 0;
        let mut msgs = Vec::new();
        for gcs in [false, true] {
            loop {
                let sock = if gcs { &self.gcs } else { &self.api };
                let r = sock.recv_from(&mut buf);
                let (n, from) = match r {
                    Ok(x) => x,
                    Err(e)
                        if matches!(
                            e.kind(),
                            std::io::ErrorKind::WouldBlock
                                | std::io::ErrorKind::TimedOut
                                | std::io::ErrorKind::ConnectionRefused
                        ) =>
                    {
                        break;
                    }
                    Err(e) => return Err(ServeError::Io { what: "receiving".into(), source: e }),
                };
                if let ClockMode::RealTime { loss, .. } = self.config.clock
                    && loss > 0.0
                    && self.rng.random::<f32>() < loss
                {
                    self.stats.injected_drops += 1;
                    continue;
                }
                count += 1;
                let mut frames = Vec::new();
                let mut unsigned = 0u64;
                let keep = |r: Result<_, LinkError>| match r {
                    Ok((h, m)) => frames.push((h, m)),
                    Err(LinkError::BadSignature(_)) => unsigned += 1,
                    Err(_) => {}
                };
                self.parser.feed_with(&buf[..n], &mut self.signing, keep);
                self.stats.bad_signature += unsigned;
                if unsigned > 0 && !self.told_unsigned {
                    self.told_unsigned = true;
                    self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "ignoring unsigned or badly signed frames")?;
                }
                let allow = &self.config.allow;
                let (ok, refused): (Vec<_>, Vec<_>) =
                    frames.into_iter().partition(|(h, _)| allow.iter().any(|a| a.matches(h.system_id, h.component_id)));
                if let Some((h, _)) = refused.first()
                    && !self.told_foreign
                {
                    self.told_foreign = true;
                    let t = format!("ignoring system {} component {}: not allowed", h.system_id, h.component_id);
                    self.statustext(MavSeverity::MAV_SEVERITY_WARNING, &t)?;
                }
                self.stats.foreign += refused.len() as u64;
                if !gcs {
                    // The API peer: pinned to the first address with an allowed frame; another
                    // takes its place only once it has been silent for PEER_STALE.
                    let pinned = self.api_peer == Some(from);
                    let free = self.api_peer.is_none() || self.api_peer_seen.elapsed() > PEER_STALE;
                    if !ok.is_empty() && (pinned || free) {
                        self.api_peer = Some(from);
                        self.api_peer_seen = Instant::now();
                    } else if !pinned {
                        self.stats.foreign += ok.len() as u64;
                        continue;
                    }
                }
                msgs.extend(ok.into_iter().map(|(_, m)| m));
            }
        }
        for m in msgs {
            self.handle(m)?;
        }
        Ok(count)
    }

    fn handle(&mut self, m: MavMessage) -> Result<(), ServeError> {
        match m {
            MavMessage::COMMAND_LONG(c) if matches!(c.target_system, 0 | 1) && matches!(c.target_component, 0 | 1) => {
                let result = self.command(&c)?;
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command: c.command, result });
                self.send(false, &ack, true, true)?;
            }
            MavMessage::SET_POSITION_TARGET_LOCAL_NED(sp) => self.setpoint(&sp)?,
            // SET_MODE (what older ground stations send): as DO_SET_MODE, unacknowledged.
            #[allow(deprecated)]
            MavMessage::SET_MODE(m) if matches!(m.target_system, 0 | 1) => {
                let (p2, p3) = match self.profile {
                    Autopilot::Px4 => (((m.custom_mode >> 16) & 0xff) as f32, (m.custom_mode >> 24) as f32),
                    Autopilot::ArduPilot => (m.custom_mode as f32, 0.0),
                };
                let base = f32::from(m.base_mode.bits());
                self.set_mode_command(base, p2, p3)?;
            }
            MavMessage::PARAM_REQUEST_LIST(_) => {
                // At most one list a second: a small request must not buy a flood of replies.
                if self.last_param_list.is_some_and(|t| t.elapsed() < Duration::from_secs(1)) {
                    self.stats.rate_limited += 1;
                } else {
                    self.last_param_list = Some(Instant::now());
                    for i in 0..self.params.len() {
                        self.send_param(i)?;
                    }
                }
            }
            MavMessage::PARAM_REQUEST_READ(r) => {
                let idx = if r.param_index >= 0 {
                    Some(r.param_index as usize).filter(|&i| i < self.params.len())
                } else {
                    let id = r.param_id.to_str().unwrap_or("");
                    self.params.iter().position(|(n, _)| *n == id)
                };
                if let Some(i) = idx {
                    self.send_param(i)?;
                }
            }
            MavMessage::PARAM_SET(p) => {
                let id = p.param_id.to_str().unwrap_or("").to_string();
                if let Some(i) = self.params.iter().position(|(n, _)| *n == id) {
                    self.statustext(MavSeverity::MAV_SEVERITY_WARNING, &format!("{id} is read-only in the SITL"))?;
                    self.send_param(i)?;
                }
            }
            _ => {}
        }
        Ok(())
    }

    fn send_param(&mut self, i: usize) -> Result<(), ServeError> {
        let (name, value) = self.params[i];
        let pv = MavMessage::PARAM_VALUE(PARAM_VALUE_DATA {
            param_value: value,
            param_count: self.params.len() as u16,
            param_index: i as u16,
            param_id: name.into(),
            param_type: MavParamType::MAV_PARAM_TYPE_REAL32,
        });
        self.send(false, &pv, true, true)
    }

    fn command(&mut self, c: &COMMAND_LONG_DATA) -> Result<MavResult, ServeError> {
        let gear = self.sim.config().landing_gear.is_some();
        let ardupilot = self.profile == Autopilot::ArduPilot;
        // ArduPilot answers a refusal with FAILED, PX4 with DENIED or TEMPORARILY_REJECTED.
        let refused = |px4: MavResult| if ardupilot { MavResult::MAV_RESULT_FAILED } else { px4 };
        Ok(match c.command {
            MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => {
                if c.param1 == 1.0 {
                    if self.sim_status().is_over() {
                        self.statustext(MavSeverity::MAV_SEVERITY_ERROR, "arming denied: flight is over")?;
                        refused(MavResult::MAV_RESULT_DENIED)
                    } else if ardupilot && self.mode == Mode::Land {
                        self.statustext(MavSeverity::MAV_SEVERITY_CRITICAL, "Arm: LAND mode not armable")?;
                        MavResult::MAV_RESULT_FAILED
                    } else {
                        if !self.armed {
                            self.statustext(MavSeverity::MAV_SEVERITY_INFO, "armed")?;
                            self.armed_at = Instant::now();
                            self.lifted = !self.on_ground;
                            self.heartbeat_due = true;
                        }
                        self.armed = true;
                        MavResult::MAV_RESULT_ACCEPTED
                    }
                } else {
                    self.disarm("disarmed")?;
                    MavResult::MAV_RESULT_ACCEPTED
                }
            }
            MavCmd::MAV_CMD_DO_SET_MODE => self.set_mode_command(c.param1, c.param2, c.param3)?,
            MavCmd::MAV_CMD_NAV_TAKEOFF => self.takeoff(c.param7)?,
            MavCmd::MAV_CMD_NAV_LAND => {
                if !gear {
                    self.armed = false;
                    self.heartbeat_due = true;
                    self.set_mode(Server::boot_mode(self.profile));
                    self.statustext(MavSeverity::MAV_SEVERITY_INFO, "landing: flight ended")?;
                    self.landed = true;
                } else {
                    self.set_mode(Mode::Land);
                    self.statustext(MavSeverity::MAV_SEVERITY_INFO, "Landing at current position")?;
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL => {
                if c.param1 == fwmsg::EXTENDED_SYS_STATE_ID {
                    self.ext_state = c.param2 >= 0.0;
                }
                MavResult::MAV_RESULT_ACCEPTED
            }
            _ => MavResult::MAV_RESULT_UNSUPPORTED,
        })
    }

    /// DO_SET_MODE (or SET_MODE): `base` must have MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
    /// PX4 reads `main` and `sub`, ArduPilot `main` as Copter's mode number.
    fn set_mode_command(&mut self, base: f32, main: f32, sub: f32) -> Result<MavResult, ServeError> {
        if base as u32 & 1 == 0 {
            return Ok(match self.profile {
                Autopilot::Px4 => MavResult::MAV_RESULT_UNSUPPORTED,
                Autopilot::ArduPilot => MavResult::MAV_RESULT_DENIED,
            });
        }
        let (main, sub) = (main as u32, sub as u32);
        let want = match self.profile {
            Autopilot::Px4 => match (main, sub) {
                (6, _) => Mode::Offboard,
                (4, 0 | 3) => Mode::Hold,
                (4, 2) => Mode::Takeoff,
                (4, 6) => Mode::Land,
                _ => return Ok(MavResult::MAV_RESULT_UNSUPPORTED),
            },
            Autopilot::ArduPilot => match main {
                ardupilot_mode::STABILIZE => Mode::Stabilize,
                ardupilot_mode::GUIDED => Mode::Guided,
                ardupilot_mode::LOITER => Mode::Hold,
                ardupilot_mode::LAND => Mode::Land,
                n => {
                    self.statustext(MavSeverity::MAV_SEVERITY_WARNING, &format!("mode {n} is not emulated"))?;
                    return Ok(MavResult::MAV_RESULT_FAILED);
                }
            },
        };
        if want == Mode::Offboard {
            let recent = self.last_setpoint.is_some_and(|(at, _, _)| Instant::now() - at <= Duration::from_secs(1));
            if !recent {
                self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "offboard rejected: stream setpoints first")?;
                return Ok(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
            }
        }
        if want == Mode::Takeoff {
            return self.takeoff(f32::NAN);
        }
        if self.mode != want {
            let name = match want {
                Mode::Hold if self.profile == Autopilot::Px4 => "hold",
                Mode::Hold => "loiter",
                Mode::Offboard => "offboard",
                Mode::Guided => "guided",
                Mode::Stabilize => "stabilize",
                Mode::Takeoff => "takeoff",
                Mode::Land => "land",
            };
            self.statustext(MavSeverity::MAV_SEVERITY_INFO, &format!("mode: {name}"))?;
        }
        self.set_mode(want);
        Ok(MavResult::MAV_RESULT_ACCEPTED)
    }

    /// NAV_TAKEOFF to `altitude` (m above the floor for PX4, whose home is at sea level
    /// here, NaN for its default; m above home for ArduPilot).
    fn takeoff(&mut self, altitude: f32) -> Result<MavResult, ServeError> {
        if self.sim.config().landing_gear.is_none() {
            // The paper's flights begin after take-off: the vehicle spawns at the height.
            return Ok(if self.armed {
                MavResult::MAV_RESULT_ACCEPTED
            } else if self.profile == Autopilot::ArduPilot {
                MavResult::MAV_RESULT_FAILED
            } else {
                MavResult::MAV_RESULT_TEMPORARILY_REJECTED
            });
        }
        let target = match self.profile {
            Autopilot::Px4 => {
                if !self.armed || !self.on_ground {
                    return Ok(MavResult::MAV_RESULT_TEMPORARILY_REJECTED);
                }
                if altitude.is_finite() { altitude } else { self.height + PX4_TAKEOFF_ALT }
            }
            Autopilot::ArduPilot => {
                // Copter's do_user_takeoff: armed, landed, GUIDED, and upwards.
                let target = self.height + altitude;
                if !self.armed
                    || !self.on_ground
                    || self.mode != Mode::Guided
                    || !altitude.is_finite()
                    || altitude <= 0.0
                {
                    self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "takeoff refused")?;
                    return Ok(MavResult::MAV_RESULT_FAILED);
                }
                target
            }
        };
        let room_height = self.sim.room().map_or(f32::INFINITY, |r| r.height);
        if !target.is_finite() || target >= room_height - self.sim.config().vehicle.half_extents[2] {
            self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "takeoff refused: altitude above the ceiling")?;
            return Ok(MavResult::MAV_RESULT_DENIED);
        }
        if self.profile == Autopilot::Px4 {
            self.set_mode(Mode::Takeoff);
        }
        if self.profile == Autopilot::ArduPilot {
            // Copter's take-off sub-mode forgets earlier velocity targets.
            self.last_setpoint = None;
        }
        self.climb_to = Some(target);
        self.statustext(MavSeverity::MAV_SEVERITY_INFO, &format!("takeoff to {target:.2} m"))?;
        Ok(MavResult::MAV_RESULT_ACCEPTED)
    }

    fn sim_status(&self) -> FlightStatus {
        if self.landed { FlightStatus::TimedOut } else { self.status }
    }

    fn setpoint(&mut self, sp: &SET_POSITION_TARGET_LOCAL_NED_DATA) -> Result<(), ServeError> {
        let Some(v) = body_setpoint(sp, self.yaw) else {
            let mask = sp.type_mask.bits();
            self.stats.setpoints_refused += 1;
            if self.stats.setpoints_refused.is_power_of_two() {
                self.statustext(
                    MavSeverity::MAV_SEVERITY_WARNING,
                    &format!("setpoint refused: frame {:?} mask {mask}", sp.coordinate_frame as u8),
                )?;
            }
            return Ok(());
        };
        if self.profile == Autopilot::ArduPilot {
            // Copter flies velocity only in GUIDED; a velocity target ends a take-off climb
            // (on the floor the vehicle then stays there).
            if self.mode != Mode::Guided {
                return Ok(());
            }
            if self.climb_to.take().is_some() {
                self.statustext(MavSeverity::MAV_SEVERITY_WARNING, "takeoff cancelled by a velocity setpoint")?;
            }
            // In lockstep only an answer to a frame (stamped) takes the vehicle back; a
            // ground station's unstamped stream does in real time.
            if sp.time_boot_ms > 0 || matches!(self.config.clock, ClockMode::RealTime { .. }) {
                self.guided_stale = false;
            }
        }
        self.stats.setpoints += 1;
        self.last_setpoint = Some((Instant::now(), sp.time_boot_ms, v));
        Ok(())
    }
}

/// The body setpoint a SET_POSITION_TARGET_LOCAL_NED asks for, `yaw` being the vehicle's
/// heading; `None` for what the autopilot refuses (another type mask or frame, non-finite
/// values). Shared by the server and the in-process evaluation, so both fly a setpoint the
/// same way.
pub fn body_setpoint(sp: &SET_POSITION_TARGET_LOCAL_NED_DATA, yaw: f32) -> Option<Setpoint> {
    #[allow(deprecated)]
    let frame_ok = matches!(sp.coordinate_frame, MavFrame::MAV_FRAME_BODY_NED | MavFrame::MAV_FRAME_LOCAL_NED);
    let finite = [sp.vx, sp.vy, sp.vz, sp.yaw_rate].iter().all(|v| v.is_finite());
    if sp.type_mask.bits() != fwmsg::TYPE_MASK_VELOCITY_YAW_RATE || !frame_ok || !finite {
        return None;
    }
    // NED → FLU body: right → left, down → up, clockwise → counter-clockwise.
    let (mut forward, mut left) = (sp.vx, -sp.vy);
    #[allow(deprecated)]
    if sp.coordinate_frame == MavFrame::MAV_FRAME_LOCAL_NED {
        // World NED velocity (north = +y, east = +x) → body forward/left by the yaw.
        let (vx_w, vy_w) = (sp.vy, sp.vx);
        let (s, c) = yaw.sin_cos();
        forward = c * vx_w + s * vy_w;
        left = -s * vx_w + c * vy_w;
    }
    Some(Setpoint { forward, left, up: -sp.vz, yaw_rate: -sp.yaw_rate })
}

/// A setpoint as the paper's normalised control (what flight logs record).
pub fn normalised(v: &VehicleParams, sp: Setpoint) -> Control {
    Control {
        vx: sp.forward / v.max_speed,
        vy: sp.left / v.max_speed,
        vz: sp.up / v.max_vertical_speed,
        yaw_rate: sp.yaw_rate / v.max_yaw_rate,
        ..Control::default()
    }
}
