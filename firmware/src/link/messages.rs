//! The messages the firmware sends, and the protocol constants both sides share.

use mavlink::dialects::common::{
    HEARTBEAT_DATA, MavAutopilot, MavFrame, MavMessage, MavModeFlag, MavSeverity, MavState, MavType,
    NAMED_VALUE_FLOAT_DATA, PositionTargetTypemask, SET_POSITION_TARGET_LOCAL_NED_DATA, STATUSTEXT_DATA,
};

/// The autopilot's system id.
pub const AUTOPILOT_SYSTEM: u8 = 1;
/// The autopilot's component id.
pub const AUTOPILOT_COMPONENT: u8 = 1;
/// The camera's component id.
pub const CAMERA_COMPONENT: u8 = 100;
/// The firmware's component id (onboard computer).
pub const FIRMWARE_COMPONENT: u8 = 191;
/// SET_POSITION_TARGET_LOCAL_NED type mask for velocity + yaw rate (ignore position,
/// acceleration and yaw).
pub const TYPE_MASK_VELOCITY_YAW_RATE: u16 = 1479;
/// PX4's OFFBOARD main mode in a heartbeat's custom_mode (`6 << 16`).
pub const PX4_OFFBOARD_CUSTOM_MODE: u32 = 6 << 16;
/// PX4's OFFBOARD main mode number (DO_SET_MODE param2).
pub const PX4_OFFBOARD_MAIN_MODE: f32 = 6.0;
/// ArduPilot Copter's GUIDED mode number (heartbeat custom_mode, DO_SET_MODE param2).
pub const ARDUPILOT_GUIDED_MODE: u32 = 4;
/// MAVLink id of EXTENDED_SYS_STATE (the landed state), asked for with
/// SET_MESSAGE_INTERVAL: ArduPilot streams it only when asked.
pub const EXTENDED_SYS_STATE_ID: f32 = 245.0;

/// The autopilot families the firmware flies with, each by its own MAVLink sequence.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Autopilot {
    /// PX4 (and any autopilot that is not ArduPilot): arm, stream setpoints, OFFBOARD.
    #[default]
    Px4,
    /// ArduPilot Copter: GUIDED, arm, NAV_TAKEOFF, then setpoints.
    ArduPilot,
}

impl Autopilot {
    /// The family a heartbeat's `autopilot` field names.
    pub fn of(a: MavAutopilot) -> Self {
        if a == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA { Autopilot::ArduPilot } else { Autopilot::Px4 }
    }

    /// Whether a heartbeat's custom_mode is the mode in which this autopilot flies the
    /// firmware's setpoints (PX4 OFFBOARD, ArduPilot GUIDED).
    pub fn is_offboard(self, custom_mode: u32) -> bool {
        match self {
            Autopilot::Px4 => custom_mode == PX4_OFFBOARD_CUSTOM_MODE,
            Autopilot::ArduPilot => custom_mode == ARDUPILOT_GUIDED_MODE,
        }
    }
}

impl core::str::FromStr for Autopilot {
    type Err = &'static str;
    fn from_str(s: &str) -> Result<Self, Self::Err> {
        match s {
            "px4" => Ok(Autopilot::Px4),
            "ardupilot" => Ok(Autopilot::ArduPilot),
            _ => Err("expected px4 or ardupilot"),
        }
    }
}

impl core::fmt::Display for Autopilot {
    fn fmt(&self, f: &mut core::fmt::Formatter<'_>) -> core::fmt::Result {
        f.write_str(match self {
            Autopilot::Px4 => "px4",
            Autopilot::ArduPilot => "ardupilot",
        })
    }
}

/// A body-frame velocity + yaw-rate setpoint in MAVLink's BODY_NED convention: forward,
/// right, down (m/s) and yaw rate (rad/s, positive clockwise seen from above).
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct BodyVelocity {
    /// Forward (m/s).
    pub forward: f32,
    /// Right (m/s).
    pub right: f32,
    /// Down (m/s).
    pub down: f32,
    /// Yaw rate (rad/s), clockwise positive.
    pub yaw_rate: f32,
}

/// The firmware's heartbeat: an onboard controller, not an autopilot.
pub fn heartbeat_onboard(state: MavState) -> MavMessage {
    MavMessage::HEARTBEAT(HEARTBEAT_DATA {
        custom_mode: 0,
        mavtype: MavType::MAV_TYPE_ONBOARD_CONTROLLER,
        autopilot: MavAutopilot::MAV_AUTOPILOT_INVALID,
        base_mode: MavModeFlag::empty(),
        system_status: state,
        mavlink_version: 3,
    })
}

/// A velocity + yaw-rate setpoint in MAV_FRAME_BODY_NED (8): superseded in the MAVLink
/// spec by BODY_FRD, but the frame PX4 offboard and ArduPilot GUIDED accept for this. `time_boot_ms` stamps the camera
/// frame it answers (lockstep uses it).
#[allow(deprecated)]
pub fn setpoint(time_boot_ms: u32, v: BodyVelocity) -> MavMessage {
    MavMessage::SET_POSITION_TARGET_LOCAL_NED(SET_POSITION_TARGET_LOCAL_NED_DATA {
        time_boot_ms,
        x: 0.0,
        y: 0.0,
        z: 0.0,
        vx: v.forward,
        vy: v.right,
        vz: v.down,
        afx: 0.0,
        afy: 0.0,
        afz: 0.0,
        yaw: 0.0,
        yaw_rate: v.yaw_rate,
        type_mask: PositionTargetTypemask::from_bits_truncate(TYPE_MASK_VELOCITY_YAW_RATE),
        target_system: AUTOPILOT_SYSTEM,
        target_component: AUTOPILOT_COMPONENT,
        coordinate_frame: MavFrame::MAV_FRAME_BODY_NED,
    })
}

/// A STATUSTEXT; text longer than 50 bytes is cut at a character boundary.
pub fn statustext(severity: MavSeverity, text: &str) -> MavMessage {
    let mut end = text.len().min(50);
    while !text.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::STATUSTEXT(STATUSTEXT_DATA { severity, text: text[..end].into() })
}

/// A NAMED_VALUE_FLOAT; names longer than 10 bytes are cut.
pub fn named_value_float(time_boot_ms: u32, name: &str, value: f32) -> MavMessage {
    let mut end = name.len().min(10);
    while !name.is_char_boundary(end) {
        end -= 1;
    }
    MavMessage::NAMED_VALUE_FLOAT(NAMED_VALUE_FLOAT_DATA { time_boot_ms, value, name: name[..end].into() })
}

/// The text of a STATUSTEXT, up to its first NUL.
pub fn text_of(t: &STATUSTEXT_DATA) -> &str {
    t.text.to_str().unwrap_or("<invalid utf-8>")
}
