//! The pilot: the flight state machine between the autopilot and the policy.
//!
//! ```text
//! PX4:       WaitAutopilot ─hb─▶ Arming ─armed─▶ Offboard ─OFFBOARD─▶ TakingOff ─height─▶ Crossing
//! ArduPilot: WaitAutopilot ─hb─▶ Guided ─GUIDED─▶ Arming ─armed────▶ TakingOff ─height─▶ Crossing
//!
//! Crossing ─"goal reached" / "time limit" / cross_distance─▶ Holding(AtGoal) ─hold_at_goal─▶
//!          Landing(AtGoal) ─disarmed─▶ Done
//! Crossing ─no frame for frame_timeout─▶ Holding(NoFrames) ─frames back─▶ Crossing
//! Crossing ─non-finite or saturated policy output─▶ Holding(BadPolicyOutput) (final, reported)
//! any state but Landing and Done ─autopilot heartbeat lost─▶ Landing(AutopilotLost) (LAND)
//! ```
//!
//! The autopilot is recognised from its heartbeat (MAV_AUTOPILOT_ARDUPILOTMEGA flies
//! ArduPilot Copter's sequence, anything else PX4's). Take-off is flown only from the floor
//! (EXTENDED_SYS_STATE says ON_GROUND; the pilot asks for it with SET_MESSAGE_INTERVAL, as
//! ArduPilot streams it only when asked): PX4 climbs by upward velocity in OFFBOARD (the
//! pilot answers each frame with it), ArduPilot by MAV_CMD_NAV_TAKEOFF in GUIDED (the pilot
//! sends no setpoint until the climb is done, as a velocity target would cancel it). A
//! vehicle already in the air crosses at once.
//!
//! The pilot is pure: it sees messages, camera-frame events and policy outputs with a
//! timestamp, and queues the messages to send in a fixed-capacity outbox. Every transition
//! is reported as a STATUSTEXT. No allocation, no panics.
//!
//! It trusts one autopilot: system [`PilotConfig::autopilot_system`], component 1, whose
//! heartbeat names an autopilot (not a ground station's `MAV_AUTOPILOT_INVALID`). Heartbeats,
//! acknowledgements, status texts and telemetry from anyone else are ignored, so a second
//! vehicle or a ground station on the link cannot keep the heartbeat-loss failsafe from
//! firing or move the pilot along.

use core::fmt::Write as _;

use heapless::{String, Vec};
use mavlink::dialects::common::{
    COMMAND_LONG_DATA, MavAutopilot, MavCmd, MavLandedState, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState,
};

use crate::link::messages::{
    self, ARDUPILOT_GUIDED_MODE, AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM, Autopilot, BodyVelocity, EXTENDED_SYS_STATE_ID,
    PX4_OFFBOARD_MAIN_MODE,
};

/// Flight states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PilotState {
    /// No autopilot heartbeat yet.
    WaitAutopilot,
    /// ArduPilot: asking for GUIDED.
    Guided,
    /// Asking the autopilot to arm.
    Arming,
    /// PX4: streaming setpoints and asking for OFFBOARD.
    Offboard,
    /// Climbing from the floor to the take-off height (or learning that the vehicle is
    /// already in the air).
    TakingOff,
    /// The policy flies.
    Crossing,
    /// Zero-velocity hold.
    Holding(HoldReason),
    /// LAND requested; done once the autopilot disarms.
    Landing(LandReason),
    /// The flight is over.
    Done,
}

/// Why the pilot lands.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LandReason {
    /// The crossing is over and the hold at its end is done.
    AtGoal,
    /// The autopilot's heartbeat was lost.
    AutopilotLost,
}

/// Why the pilot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// No camera frame for longer than `frame_timeout_ms`.
    NoFrames,
    /// The policy produced a non-finite or saturated control.
    BadPolicyOutput,
    /// The crossing is over (goal reached, time limit, or `cross_distance` flown): hold,
    /// then land.
    AtGoal,
}

/// Pilot settings.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PilotConfig {
    /// A normalised velocity of 1 is this many m/s (must match the autopilot's mapping).
    pub max_speed: f32,
    /// A normalised vz of 1 is this many m/s.
    pub max_vertical_speed: f32,
    /// A normalised yaw rate of 1 is this many rad/s.
    pub max_yaw_rate: f32,
    /// Hold when no camera frame arrived for this long.
    pub frame_timeout_ms: u64,
    /// Land when the autopilot's heartbeat is missing for this long.
    pub heartbeat_timeout_ms: u64,
    /// Setpoint stream period while not answering frames (PX4 wants > 2 Hz).
    pub setpoint_period_ms: u64,
    /// Retry a command after this long without its ACK.
    pub command_retry_ms: u64,
    /// Largest change of a normalised control per frame (rate limit).
    pub max_step: f32,
    /// A policy output beyond this magnitude counts as saturated (the training range is ±1).
    pub saturation: f32,
    /// The system id of the autopilot flown with (the vehicle's); every other system is
    /// ignored.
    pub autopilot_system: u8,
    /// Take-off height (m above the floor, LOCAL_POSITION_NED's −z): the paper's flights
    /// start at 1.5 m.
    pub takeoff_height: f32,
    /// Climb rate of a PX4 velocity take-off (m/s).
    pub takeoff_climb: f32,
    /// Hold this long (autopilot time) at the end of the crossing before landing.
    pub hold_at_goal_ms: u64,
    /// End the crossing after flying this far (m, horizontally from where it began); on a
    /// real drone nothing says "goal reached". `None`: only the autopilot's word ends it.
    pub cross_distance: Option<f32>,
    /// Without EXTENDED_SYS_STATE for this long, decide on the floor or in the air by the
    /// height (under 0.3 m is the floor).
    pub landed_state_timeout_ms: u64,
}

impl Default for PilotConfig {
    fn default() -> Self {
        PilotConfig {
            max_speed: 1.0,
            max_vertical_speed: 1.0,
            max_yaw_rate: 1.0,
            frame_timeout_ms: 500,
            heartbeat_timeout_ms: 3000,
            setpoint_period_ms: 50,
            command_retry_ms: 500,
            max_step: 0.5,
            saturation: 1.5,
            autopilot_system: AUTOPILOT_SYSTEM,
            takeoff_height: 1.5,
            takeoff_climb: 0.8,
            hold_at_goal_ms: 1000,
            cross_distance: None,
            landed_state_timeout_ms: 3000,
        }
    }
}

/// The pilot's shaping of a policy output: refuse non-finite or saturated outputs (beyond
/// `saturation`), else clamp (vx, vz, yaw rate) to ±1 and move `current` toward them by at
/// most `max_step` per frame. In-process evaluation applies the same function, so a flight
/// in one process matches the firmware's flight over MAVLink.
pub fn shape_control(
    current: &mut [f32; 3],
    control: &[f32; 6],
    max_step: f32,
    saturation: f32,
) -> Result<(), HoldReason> {
    if control.iter().any(|v| !v.is_finite() || v.abs() > saturation) {
        return Err(HoldReason::BadPolicyOutput);
    }
    let want = [control[0], control[2], control[5]];
    for (c, w) in current.iter_mut().zip(want) {
        let w = w.clamp(-1.0, 1.0);
        let d = w - *c;
        // Within the limit the target is taken exactly (no rounding from c + (w - c)).
        *c = if d.abs() <= max_step { w } else { *c + d.clamp(-max_step, max_step) };
    }
    Ok(())
}

/// Messages queued for the link.
pub const OUTBOX: usize = 8;

/// Heights within this of the take-off height count as reached (m): ArduPilot ends its
/// climb within its stopping distance.
const TAKEOFF_TOLERANCE: f32 = 0.1;

/// Autopilot stamps unchanged this long (firmware ms) count as stalled.
const STAMP_STALL_MS: u64 = 500;

/// The pilot.
pub struct Pilot {
    cfg: PilotConfig,
    state: PilotState,
    /// The autopilot family, from its heartbeat.
    autopilot: Autopilot,
    /// The latest landed state (EXTENDED_SYS_STATE).
    landed: Option<MavLandedState>,
    /// The latest LOCAL_POSITION_NED (north, east, down).
    position: Option<[f32; 3]>,
    /// Where the crossing began (north, east).
    crossing_from: Option<[f32; 2]>,
    /// When the current state was entered: (firmware clock, autopilot stamp).
    entered: (u64, u32),
    /// The autopilot accepted the current state's command (take-off, land).
    command_accepted: bool,
    /// The take-off began on the floor.
    from_floor: bool,
    /// The first autopilot stamp of the hold at the goal (its clock times the hold).
    hold_from: Option<u32>,
    /// Firmware time at which the autopilot's stamp last changed.
    stamp_changed_ms: u64,
    last_autopilot_ms: Option<u64>,
    last_frame_ms: Option<u64>,
    last_heartbeat_sent: Option<u64>,
    last_setpoint_sent: Option<u64>,
    last_command: Option<(MavCmd, u64)>,
    /// Current (rate-limited) normalised control.
    control: [f32; 3],
    /// `time_boot_ms` of the latest autopilot telemetry (stamps answers).
    stamp: u32,
    outbox: Vec<MavMessage, OUTBOX>,
    dropped_messages: u32,
}

impl Pilot {
    /// A pilot waiting for its autopilot.
    pub fn new(cfg: PilotConfig) -> Self {
        Pilot {
            cfg,
            state: PilotState::WaitAutopilot,
            autopilot: Autopilot::Px4,
            landed: None,
            position: None,
            crossing_from: None,
            entered: (0, 0),
            command_accepted: false,
            from_floor: false,
            hold_from: None,
            stamp_changed_ms: 0,
            last_autopilot_ms: None,
            last_frame_ms: None,
            last_heartbeat_sent: None,
            last_setpoint_sent: None,
            last_command: None,
            control: [0.0; 3],
            stamp: 0,
            outbox: Vec::new(),
            dropped_messages: 0,
        }
    }

    /// Current state.
    pub fn state(&self) -> PilotState {
        self.state
    }

    /// The autopilot family flown with (PX4 until a heartbeat says otherwise).
    pub fn autopilot(&self) -> Autopilot {
        self.autopilot
    }

    /// Whether the pilot wants policy outputs now (the caller skips inference otherwise).
    /// A hold for bad policy output is final for the flight.
    pub fn wants_control(&self) -> bool {
        self.state == PilotState::Crossing
    }

    /// Messages the outbox could not hold (never expected with a drained outbox).
    pub fn dropped_messages(&self) -> u32 {
        self.dropped_messages
    }

    /// Take the queued messages.
    pub fn drain(&mut self) -> impl Iterator<Item = MavMessage> + '_ {
        let mut out: Vec<MavMessage, OUTBOX> = Vec::new();
        core::mem::swap(&mut out, &mut self.outbox);
        out.into_iter()
    }

    fn queue(&mut self, m: MavMessage) {
        if self.outbox.push(m).is_err() {
            self.dropped_messages = self.dropped_messages.saturating_add(1);
        }
    }

    fn report(&mut self, severity: MavSeverity, text: &str) {
        self.queue(messages::statustext(severity, text));
    }

    fn enter(&mut self, s: PilotState, now_ms: u64) {
        if self.state == s {
            return;
        }
        self.state = s;
        self.last_command = None;
        self.command_accepted = false;
        self.from_floor = false;
        self.hold_from = None;
        self.entered = (now_ms, self.stamp);
        let mut t: String<50> = String::new();
        let _ = match s {
            PilotState::WaitAutopilot => write!(t, "pilot: waiting for autopilot"),
            PilotState::Guided => write!(t, "pilot: requesting guided"),
            PilotState::Arming => write!(t, "pilot: arming"),
            PilotState::Offboard => write!(t, "pilot: requesting offboard"),
            PilotState::TakingOff => write!(t, "pilot: taking off to {:.1} m", self.cfg.takeoff_height),
            PilotState::Crossing => write!(t, "pilot: crossing"),
            PilotState::Holding(HoldReason::NoFrames) => write!(t, "pilot: hold, no camera frames"),
            PilotState::Holding(HoldReason::BadPolicyOutput) => write!(t, "pilot: hold, bad policy output"),
            PilotState::Holding(HoldReason::AtGoal) => write!(t, "pilot: crossing over, holding"),
            PilotState::Landing(LandReason::AtGoal) => write!(t, "pilot: landing"),
            PilotState::Landing(LandReason::AutopilotLost) => write!(t, "pilot: autopilot lost, landing"),
            PilotState::Done => write!(t, "pilot: done"),
        };
        let sev = match s {
            PilotState::Holding(HoldReason::NoFrames | HoldReason::BadPolicyOutput)
            | PilotState::Landing(LandReason::AutopilotLost) => MavSeverity::MAV_SEVERITY_WARNING,
            _ => MavSeverity::MAV_SEVERITY_INFO,
        };
        self.report(sev, &t);
        if s == PilotState::Crossing && self.crossing_from.is_none() {
            // Where the first crossing began (a hold for lost frames does not restart it).
            self.crossing_from = self.position.map(|p| [p[0], p[1]]);
        }
        if matches!(s, PilotState::Holding(_) | PilotState::Landing(_) | PilotState::Done) {
            self.control = [0.0; 3];
            self.send_setpoint(now_ms, 0);
        }
    }

    /// Armed and in the setpoint mode: take off from the floor, or cross at once if the
    /// vehicle is already in the air.
    fn after_arming(&mut self, now_ms: u64) {
        // An unknown landed state is waited for in TakingOff (its timeout counts from there).
        let in_air = !matches!(
            self.landed,
            None | Some(MavLandedState::MAV_LANDED_STATE_UNDEFINED | MavLandedState::MAV_LANDED_STATE_ON_GROUND)
        );
        if in_air { self.enter(PilotState::Crossing, now_ms) } else { self.enter(PilotState::TakingOff, now_ms) }
    }

    /// Whether the vehicle stands on the floor; `None` while that is unknown.
    fn on_floor(&self, now_ms: u64) -> Option<bool> {
        match self.landed {
            Some(MavLandedState::MAV_LANDED_STATE_ON_GROUND) => Some(true),
            Some(MavLandedState::MAV_LANDED_STATE_UNDEFINED) | None => {
                let waited = now_ms.saturating_sub(self.entered.0) >= self.cfg.landed_state_timeout_ms;
                // No landed state: judge by the height, and with no height either take the
                // vehicle as airborne (the paper's flights start in the air).
                waited.then(|| self.height().is_some_and(|h| h < 0.3))
            }
            Some(_) => Some(false),
        }
    }

    fn set_stamp(&mut self, now_ms: u64, stamp: u32) {
        if stamp != self.stamp {
            self.stamp = stamp;
            self.stamp_changed_ms = now_ms;
        }
    }

    /// Height above the floor (m), from LOCAL_POSITION_NED.
    fn height(&self) -> Option<f32> {
        self.position.map(|p| -p[2])
    }

    /// The take-off, each event: PX4 by the climb setpoint, ArduPilot by NAV_TAKEOFF.
    fn take_off(&mut self, now_ms: u64) {
        let Some(floor) = self.on_floor(now_ms) else {
            self.command(now_ms, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, EXTENDED_SYS_STATE_ID, 1e6, f32::NAN);
            return;
        };
        self.from_floor |= floor;
        if !self.from_floor {
            // Already in the air (the paper's flights start there): cross at once.
            self.enter(PilotState::Crossing, now_ms);
            return;
        }
        let Some(h) = self.height() else {
            // No height yet: no climb on a guess.
            self.control = [0.0; 3];
            return;
        };
        let climbing = self.landed == Some(MavLandedState::MAV_LANDED_STATE_TAKEOFF);
        if !floor && !climbing && h >= self.cfg.takeoff_height - TAKEOFF_TOLERANCE {
            self.enter(PilotState::Crossing, now_ms);
            return;
        }
        match self.autopilot {
            Autopilot::Px4 => {
                // min/max, not clamp: a configuration with a climb under 0.2 or NaN must
                // not panic.
                let up = (1.5 * (self.cfg.takeoff_height - h)).min(self.cfg.takeoff_climb).max(0.2);
                let vz = up / self.cfg.max_vertical_speed.max(1e-3);
                self.control = [0.0, if vz.is_finite() { vz.min(1.0) } else { 0.0 }, 0.0];
            }
            Autopilot::ArduPilot if !self.command_accepted => {
                // param7: metres above home (where it stands).
                let climb = self.cfg.takeoff_height - h;
                self.command(now_ms, MavCmd::MAV_CMD_NAV_TAKEOFF, 0.0, 0.0, climb);
            }
            Autopilot::ArduPilot => {}
        }
    }

    fn command(&mut self, now_ms: u64, command: MavCmd, p1: f32, p2: f32, p7: f32) {
        let due = self
            .last_command
            .is_none_or(|(c, at)| c != command || now_ms.saturating_sub(at) >= self.cfg.command_retry_ms);
        if due {
            self.last_command = Some((command, now_ms));
            self.queue(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p1,
                param2: p2,
                param7: p7,
                command,
                target_system: self.cfg.autopilot_system,
                target_component: AUTOPILOT_COMPONENT,
                ..Default::default()
            }));
        }
    }

    fn send_setpoint(&mut self, now_ms: u64, stamp: u32) {
        let [vx, vz, yaw] = self.control;
        let v = BodyVelocity {
            forward: vx * self.cfg.max_speed,
            right: 0.0,
            down: -vz * self.cfg.max_vertical_speed,
            yaw_rate: -yaw * self.cfg.max_yaw_rate,
        };
        self.queue(messages::setpoint(stamp, v));
        self.last_setpoint_sent = Some(now_ms);
    }

    /// A message from `system`/`component`; only the autopilot's are acted on.
    pub fn on_message(&mut self, now_ms: u64, system: u32, component: u8, msg: &MavMessage) {
        if system != u32::from(self.cfg.autopilot_system) || component != AUTOPILOT_COMPONENT {
            return;
        }
        match msg {
            MavMessage::HEARTBEAT(hb) if hb.autopilot != MavAutopilot::MAV_AUTOPILOT_INVALID => {
                let first = self.last_autopilot_ms.is_none();
                self.last_autopilot_ms = Some(now_ms);
                self.autopilot = Autopilot::of(hb.autopilot);
                let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                let offboard = self.autopilot.is_offboard(hb.custom_mode);
                if first {
                    // ArduPilot streams the landed state only when asked.
                    self.command(now_ms, MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL, EXTENDED_SYS_STATE_ID, 1e6, f32::NAN);
                }
                match (self.state, self.autopilot) {
                    (PilotState::WaitAutopilot, Autopilot::Px4) => self.enter(PilotState::Arming, now_ms),
                    (PilotState::WaitAutopilot, Autopilot::ArduPilot) => self.enter(PilotState::Guided, now_ms),
                    (PilotState::Guided, _) if offboard => self.enter(PilotState::Arming, now_ms),
                    (PilotState::Arming, Autopilot::Px4) if armed => self.enter(PilotState::Offboard, now_ms),
                    (PilotState::Arming, Autopilot::ArduPilot) if armed && offboard => self.after_arming(now_ms),
                    (PilotState::Offboard, _) if armed && offboard => self.after_arming(now_ms),
                    (
                        PilotState::TakingOff | PilotState::Crossing | PilotState::Holding(_) | PilotState::Landing(_),
                        _,
                    ) if !armed => self.enter(PilotState::Done, now_ms),
                    _ => {}
                }
            }
            MavMessage::COMMAND_ACK(ack) if ack.result == MavResult::MAV_RESULT_ACCEPTED => {
                match (self.state, ack.command) {
                    (PilotState::Guided, MavCmd::MAV_CMD_DO_SET_MODE) => self.enter(PilotState::Arming, now_ms),
                    (PilotState::Arming, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => match self.autopilot {
                        Autopilot::Px4 => self.enter(PilotState::Offboard, now_ms),
                        Autopilot::ArduPilot => self.after_arming(now_ms),
                    },
                    (PilotState::Offboard, MavCmd::MAV_CMD_DO_SET_MODE) => self.after_arming(now_ms),
                    (PilotState::TakingOff, MavCmd::MAV_CMD_NAV_TAKEOFF)
                    | (PilotState::Landing(_), MavCmd::MAV_CMD_NAV_LAND) => self.command_accepted = true,
                    _ => {}
                }
            }
            MavMessage::STATUSTEXT(t) => {
                let text = messages::text_of(t);
                if text.starts_with("crash") {
                    self.enter(PilotState::Done, now_ms);
                } else if (text.starts_with("goal reached") || text.starts_with("time limit"))
                    && matches!(
                        self.state,
                        PilotState::TakingOff
                            | PilotState::Crossing
                            | PilotState::Holding(HoldReason::NoFrames | HoldReason::BadPolicyOutput)
                    )
                {
                    self.enter(PilotState::Holding(HoldReason::AtGoal), now_ms);
                }
            }
            MavMessage::EXTENDED_SYS_STATE(e) => self.landed = Some(e.landed_state),
            MavMessage::ATTITUDE(a) => self.set_stamp(now_ms, a.time_boot_ms),
            MavMessage::LOCAL_POSITION_NED(p) => {
                self.set_stamp(now_ms, p.time_boot_ms);
                if self.state == PilotState::Crossing && self.crossing_from.is_none() {
                    self.crossing_from = Some([p.x, p.y]).filter(|q| q.iter().all(|v| v.is_finite()));
                }
                if [p.x, p.y, p.z].iter().all(|v| v.is_finite()) {
                    self.position = Some([p.x, p.y, p.z]);
                }
                if let (Some(d), Some(from), PilotState::Crossing) =
                    (self.cfg.cross_distance, self.crossing_from, self.state)
                {
                    let (dn, de) = (p.x - from[0], p.y - from[1]);
                    if dn * dn + de * de >= d * d {
                        self.enter(PilotState::Holding(HoldReason::AtGoal), now_ms);
                    }
                }
            }
            _ => {}
        }
        // Only what moves the take-off along (the landed state, the height, arming and
        // mode) is acted on at once; the rest waits for the next tick.
        let feeds_takeoff = matches!(
            msg,
            MavMessage::EXTENDED_SYS_STATE(_)
                | MavMessage::LOCAL_POSITION_NED(_)
                | MavMessage::HEARTBEAT(_)
                | MavMessage::COMMAND_ACK(_)
        );
        if feeds_takeoff && self.state == PilotState::TakingOff {
            self.take_off(now_ms);
        }
    }

    /// A complete camera frame arrived (the caller runs the policy on it if
    /// [`Pilot::wants_control`]).
    pub fn on_frame(&mut self, now_ms: u64) {
        self.last_frame_ms = Some(now_ms);
        match self.state {
            PilotState::Holding(HoldReason::NoFrames) => self.enter(PilotState::Crossing, now_ms),
            // The pilot flies these frames itself: answered with its own setpoint (lockstep
            // waits for an answer to each frame).
            PilotState::TakingOff if self.autopilot == Autopilot::Px4 => {
                self.take_off(now_ms);
                if self.state == PilotState::TakingOff {
                    let stamp = self.stamp;
                    self.send_setpoint(now_ms, stamp);
                }
            }
            PilotState::Holding(HoldReason::AtGoal) => {
                let stamp = self.stamp;
                self.send_setpoint(now_ms, stamp);
            }
            _ => {}
        }
    }

    /// The policy's 6-d control for the latest frame: clamp, rate-limit, send as a setpoint
    /// stamped with the frame's time. Non-finite or saturated outputs hold and report.
    pub fn on_control(&mut self, now_ms: u64, control: &[f32; 6]) {
        if self.state != PilotState::Crossing {
            return;
        }
        if let Err(reason) = shape_control(&mut self.control, control, self.cfg.max_step, self.cfg.saturation) {
            self.enter(PilotState::Holding(reason), now_ms);
            return;
        }
        let stamp = self.stamp;
        self.send_setpoint(now_ms, stamp);
    }

    /// Periodic work: heartbeats, the setpoint stream, command retries and the failsafes.
    pub fn tick(&mut self, now_ms: u64) {
        if self.last_heartbeat_sent.is_none_or(|t| now_ms.saturating_sub(t) >= 1000) {
            let st =
                if self.state == PilotState::Done { MavState::MAV_STATE_STANDBY } else { MavState::MAV_STATE_ACTIVE };
            self.queue(messages::heartbeat_onboard(st));
            self.last_heartbeat_sent = Some(now_ms);
        }
        let lost = self.last_autopilot_ms.is_some_and(|t| now_ms.saturating_sub(t) > self.cfg.heartbeat_timeout_ms);
        let landing_anyway =
            matches!(self.state, PilotState::Landing(_) | PilotState::Done | PilotState::WaitAutopilot);
        if lost && !landing_anyway {
            self.enter(PilotState::Landing(LandReason::AutopilotLost), now_ms);
        }
        match self.state {
            PilotState::Guided => {
                let guided = ARDUPILOT_GUIDED_MODE as f32;
                self.command(now_ms, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, guided, f32::NAN)
            }
            PilotState::Arming => self.command(now_ms, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0, f32::NAN),
            PilotState::Offboard => {
                self.command(now_ms, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, PX4_OFFBOARD_MAIN_MODE, f32::NAN)
            }
            PilotState::TakingOff => self.take_off(now_ms),
            PilotState::Holding(HoldReason::AtGoal) => {
                // The hold is timed on the autopilot's clock while its telemetry flows (a
                // lockstep simulation may run faster or slower than the wall), else on ours.
                let (at_ms, at_stamp) = self.entered;
                if self.stamp != at_stamp && self.hold_from.is_none() {
                    self.hold_from = Some(self.stamp);
                }
                // Telemetry that stalls (a simulator stopped at its verdict, a lost link)
                // hands the timing back to the firmware clock.
                let stalled = now_ms.saturating_sub(self.stamp_changed_ms) > STAMP_STALL_MS;
                let held = match self.hold_from {
                    // Stamps of two streams may step back a little: never a negative hold.
                    Some(from) if !stalled => u64::from(self.stamp.saturating_sub(from)),
                    _ => now_ms.saturating_sub(at_ms),
                };
                if held >= self.cfg.hold_at_goal_ms {
                    self.enter(PilotState::Landing(LandReason::AtGoal), now_ms);
                }
            }
            PilotState::Landing(_) if !self.command_accepted => {
                self.command(now_ms, MavCmd::MAV_CMD_NAV_LAND, 0.0, 0.0, f32::NAN)
            }
            PilotState::Crossing => {
                let stale = match self.last_frame_ms {
                    Some(t) => now_ms.saturating_sub(t) > self.cfg.frame_timeout_ms,
                    None => false,
                };
                if stale {
                    self.enter(PilotState::Holding(HoldReason::NoFrames), now_ms);
                } else if self.last_frame_ms.is_none() {
                    // Entering the crossing: frames start with the autopilot's clock.
                    self.last_frame_ms = Some(now_ms);
                }
            }
            _ => {}
        }
        // Keep the setpoint stream alive (> 2 Hz) outside the frame-driven crossing; stamp 0
        // answers no lockstep frame.
        // (An ArduPilot take-off sends none: a velocity target would cancel its climb.)
        let px4_takeoff = self.state == PilotState::TakingOff && self.autopilot == Autopilot::Px4;
        let streaming = px4_takeoff
            || matches!(self.state, PilotState::Arming | PilotState::Offboard | PilotState::Holding(_))
                && !(self.autopilot == Autopilot::ArduPilot && self.state == PilotState::Arming);
        if streaming && self.last_setpoint_sent.is_none_or(|t| now_ms.saturating_sub(t) >= self.cfg.setpoint_period_ms)
        {
            if !px4_takeoff {
                self.control = [0.0; 3];
            }
            self.send_setpoint(now_ms, 0);
        }
    }
}
