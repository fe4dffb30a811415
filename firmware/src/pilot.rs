//! The pilot: the flight state machine between the autopilot and the policy.
//!
//! ```text
//! WaitAutopilot ──heartbeat──▶ Arming ──ack──▶ Offboard ──ack──▶ Crossing ──"goal reached"──▶ Done
//!                                                   ▲              │ no frame for frame_timeout
//!                                                   │              ▼
//!                                                   └─frames back── Holding (zero velocity)
//! any state ── autopilot heartbeat lost ──▶ Landing (LAND command)
//! Crossing ── non-finite or saturated policy output ──▶ Holding (reported)
//! ```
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
    COMMAND_LONG_DATA, MavAutopilot, MavCmd, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState,
};

use crate::link::messages::{self, AUTOPILOT_COMPONENT, AUTOPILOT_SYSTEM, BodyVelocity, PX4_OFFBOARD_CUSTOM_MODE};

/// Flight states.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PilotState {
    /// No autopilot heartbeat yet.
    WaitAutopilot,
    /// Asking the autopilot to arm.
    Arming,
    /// Streaming setpoints and asking for OFFBOARD.
    Offboard,
    /// The policy flies.
    Crossing,
    /// Zero-velocity hold.
    Holding(HoldReason),
    /// The autopilot was lost: LAND requested.
    Landing,
    /// The flight is over.
    Done,
}

/// Why the pilot holds.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum HoldReason {
    /// No camera frame for longer than `frame_timeout_ms`.
    NoFrames,
    /// The policy produced a non-finite or saturated control.
    BadPolicyOutput,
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

/// The pilot.
pub struct Pilot {
    cfg: PilotConfig,
    state: PilotState,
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
        let mut t: String<50> = String::new();
        let _ = match s {
            PilotState::WaitAutopilot => write!(t, "pilot: waiting for autopilot"),
            PilotState::Arming => write!(t, "pilot: arming"),
            PilotState::Offboard => write!(t, "pilot: requesting offboard"),
            PilotState::Crossing => write!(t, "pilot: crossing"),
            PilotState::Holding(HoldReason::NoFrames) => write!(t, "pilot: hold, no camera frames"),
            PilotState::Holding(HoldReason::BadPolicyOutput) => write!(t, "pilot: hold, bad policy output"),
            PilotState::Landing => write!(t, "pilot: autopilot lost, landing"),
            PilotState::Done => write!(t, "pilot: done"),
        };
        let sev = match s {
            PilotState::Holding(_) | PilotState::Landing => MavSeverity::MAV_SEVERITY_WARNING,
            _ => MavSeverity::MAV_SEVERITY_INFO,
        };
        self.report(sev, &t);
        if matches!(s, PilotState::Holding(_) | PilotState::Landing | PilotState::Done) {
            self.control = [0.0; 3];
            self.send_setpoint(now_ms, 0);
        }
    }

    fn command(&mut self, now_ms: u64, command: MavCmd, p1: f32, p2: f32) {
        let due = self
            .last_command
            .is_none_or(|(c, at)| c != command || now_ms.saturating_sub(at) >= self.cfg.command_retry_ms);
        if due {
            self.last_command = Some((command, now_ms));
            self.queue(MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
                param1: p1,
                param2: p2,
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
                self.last_autopilot_ms = Some(now_ms);
                let armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                let offboard = hb.custom_mode == PX4_OFFBOARD_CUSTOM_MODE;
                match self.state {
                    PilotState::WaitAutopilot => self.enter(PilotState::Arming, now_ms),
                    PilotState::Arming if armed => self.enter(PilotState::Offboard, now_ms),
                    PilotState::Offboard if armed && offboard => self.enter(PilotState::Crossing, now_ms),
                    PilotState::Crossing | PilotState::Holding(_) if !armed => self.enter(PilotState::Done, now_ms),
                    _ => {}
                }
            }
            MavMessage::COMMAND_ACK(ack) if ack.result == MavResult::MAV_RESULT_ACCEPTED => {
                match (self.state, ack.command) {
                    (PilotState::Arming, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM) => {
                        self.enter(PilotState::Offboard, now_ms)
                    }
                    (PilotState::Offboard, MavCmd::MAV_CMD_DO_SET_MODE) => self.enter(PilotState::Crossing, now_ms),
                    (PilotState::Landing, MavCmd::MAV_CMD_NAV_LAND) => self.enter(PilotState::Done, now_ms),
                    _ => {}
                }
            }
            MavMessage::STATUSTEXT(t) => {
                let text = messages::text_of(t);
                if text.starts_with("goal reached") || text.starts_with("crash") || text.starts_with("time limit") {
                    self.enter(PilotState::Done, now_ms);
                }
            }
            MavMessage::ATTITUDE(a) => self.stamp = a.time_boot_ms,
            MavMessage::LOCAL_POSITION_NED(p) => self.stamp = p.time_boot_ms,
            _ => {}
        }
    }

    /// A complete camera frame arrived (the caller runs the policy on it if
    /// [`Pilot::wants_control`]).
    pub fn on_frame(&mut self, now_ms: u64) {
        self.last_frame_ms = Some(now_ms);
        if self.state == PilotState::Holding(HoldReason::NoFrames) {
            self.enter(PilotState::Crossing, now_ms);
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
        if lost && !matches!(self.state, PilotState::Landing | PilotState::Done | PilotState::WaitAutopilot) {
            self.enter(PilotState::Landing, now_ms);
        }
        match self.state {
            PilotState::Arming => self.command(now_ms, MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, 1.0, 0.0),
            PilotState::Offboard => self.command(now_ms, MavCmd::MAV_CMD_DO_SET_MODE, 1.0, 6.0),
            PilotState::Landing => self.command(now_ms, MavCmd::MAV_CMD_NAV_LAND, 0.0, 0.0),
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
        let streaming = matches!(self.state, PilotState::Arming | PilotState::Offboard | PilotState::Holding(_));
        if streaming && self.last_setpoint_sent.is_none_or(|t| now_ms.saturating_sub(t) >= self.cfg.setpoint_period_ms)
        {
            self.control = [0.0; 3];
            self.send_setpoint(now_ms, 0);
        }
    }
}
