//! crossroom end-to-end test support: a scripted controller that flies from camera frames,
//! flown either in process (sitl as a library) or across processes over MAVLink/UDP with the
//! firmware's link code (`scripted-pilot`), so the two can be compared bit for bit.

use std::time::{Duration, Instant};

use crossroom_firmware::link::Link;
use crossroom_firmware::link::camera::FrameAssembler;
use crossroom_firmware::link::frame::{Endpoint, FrameParser, MAX_FRAME};
use crossroom_firmware::link::messages::{self, BodyVelocity};
use crossroom_firmware::mavlink::dialects::common::{
    COMMAND_LONG_DATA, MavCmd, MavMessage, MavModeFlag, MavResult, MavSeverity, MavState,
};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{Room, Start};
use crossroom_sitl::sim::{Sim, SimConfig, SimError, Trajectory, TrajectoryRow};
use crossroom_sitl::vehicle::Control;

/// Largest camera frame the pilot accepts (the default 160 × 120 RGB).
pub const FRAME_CAP: usize = 160 * 120 * 3;

/// A deterministic controller of camera frames: fly forward, climb gently, and yaw toward
/// the brighter half of the image. Outputs stay within [-1, 1] so no clamping is involved.
pub fn scripted_control(rgb: &[u8], width: usize, frame: u64) -> Control {
    let mut left = 0u64;
    let mut right = 0u64;
    for (i, px) in rgb.chunks_exact(3).enumerate() {
        let v = px[0] as u64 + px[1] as u64 + px[2] as u64;
        if i % width < width / 2 { left += v } else { right += v }
    }
    let total = (left + right).max(1) as f32;
    let balance = (left as f32 - right as f32) / total;
    let t = frame as f32 / 10.0;
    Control { vx: 0.4, vz: 0.15 * (t / 4.0).sin(), yaw_rate: (0.8 * balance).clamp(-0.5, 0.5), ..Control::default() }
}

/// The in-process reference: the same controller on the same frames, lockstep, rows as the
/// SITL server logs them.
pub fn fly_in_process(room: Room, start: Start, camera: CameraConfig, max_frames: u64) -> Result<Trajectory, SimError> {
    let mut sim = Sim::new(SimConfig { camera: Some(camera), ..SimConfig::default() })?;
    let name = room.name.clone();
    let mut obs = sim.reset(room, start, 0)?;
    let mut rows = Vec::new();
    while !obs.status.is_over() && obs.frame < max_frames {
        let img = &obs.rgb[0];
        let c = scripted_control(&img.data, img.width as usize, obs.frame);
        rows.push(TrajectoryRow { frame: obs.frame, time: obs.time, pose: obs.pose, control: c, status: obs.status });
        obs = sim.step(c)?;
    }
    rows.push(TrajectoryRow {
        frame: obs.frame,
        time: obs.time,
        pose: obs.pose,
        control: Control::default(),
        status: obs.status,
    });
    Ok(Trajectory { room: name, start, seed: 0, rows })
}

/// What a pilot session saw.
#[derive(Debug, Clone, Copy, Default)]
pub struct PilotReport {
    /// Camera frames completed.
    pub frames: u32,
    /// Camera frames dropped (any reason).
    pub dropped: u32,
    /// Setpoints sent in answer to frames.
    pub answers: u32,
    /// MAVLink frames rejected by the parser.
    pub bad_frames: u32,
    /// Whether the autopilot ended the flight (disarmed after flying, or said so).
    pub flight_ended: bool,
    /// Sum over answered frames of the time from the frame's last chunk parsed to its
    /// setpoint handed to the link (µs).
    pub answer_us_sum: u64,
    /// Largest such time (µs).
    pub answer_us_max: u64,
}

/// Fly the SITL over `link` with [`scripted_control`]: wait for the autopilot's heartbeat,
/// stream setpoints, arm, switch to OFFBOARD, then answer every camera frame with a
/// setpoint stamped with the frame's time. Stops when the flight ends, after `max_frames`
/// answers, or after `max_wall`.
pub fn fly_over_link(link: &mut dyn Link, max_frames: u64, max_wall: Duration) -> PilotReport {
    let mut me = Endpoint::new(1, messages::FIRMWARE_COMPONENT);
    let mut parser = FrameParser::new();
    let mut asm: Box<FrameAssembler<FRAME_CAP>> = Box::new(FrameAssembler::new());
    let mut rx = vec![0u8; 65536];
    let mut out = [0u8; MAX_FRAME];
    let mut report = PilotReport::default();
    let t0 = Instant::now();
    let mut last_hb: Option<Instant> = None;
    let mut last_idle_sp: Option<Instant> = None;
    let mut autopilot_seen = false;
    let mut armed = false;
    let mut offboard = false;
    let mut requested: Option<(MavCmd, Instant)> = None;
    let mut stamp = 0u32;
    let mut send = |link: &mut dyn Link, me: &mut Endpoint, m: &MavMessage| {
        if let Ok(n) = me.encode(m, &mut out) {
            let _ = link.send(&out[..n]);
        }
    };
    while t0.elapsed() < max_wall && !report.flight_ended && (report.answers as u64) < max_frames {
        let now = Instant::now();
        if last_hb.is_none_or(|t| now - t >= Duration::from_secs(1)) {
            send(link, &mut me, &messages::heartbeat_onboard(MavState::MAV_STATE_ACTIVE));
            last_hb = Some(now);
        }
        if !offboard && last_idle_sp.is_none_or(|t| now - t >= Duration::from_millis(50)) {
            // PX4 wants a setpoint stream before OFFBOARD; stamp 0 answers no frame.
            send(link, &mut me, &messages::setpoint(0, BodyVelocity::default()));
            last_idle_sp = Some(now);
        }
        if autopilot_seen && requested.is_none_or(|(_, at)| now - at > Duration::from_millis(500)) {
            let cmd = if !armed {
                Some(COMMAND_LONG_DATA { command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM, param1: 1.0, ..cmd_base() })
            } else if !offboard && t0.elapsed() > Duration::from_millis(300) {
                Some(COMMAND_LONG_DATA { command: MavCmd::MAV_CMD_DO_SET_MODE, param1: 1.0, param2: 6.0, ..cmd_base() })
            } else {
                None
            };
            if let Some(c) = cmd {
                requested = Some((c.command, now));
                send(link, &mut me, &MavMessage::COMMAND_LONG(c));
            }
        }
        let n = match link.recv(&mut rx) {
            Ok(n) => n,
            Err(_) => break,
        };
        let mut msgs = Vec::new();
        parser.feed(&rx[..n], |r| {
            if let Ok((h, m)) = r {
                msgs.push((h, m));
            }
        });
        for (h, m) in msgs {
            match m {
                MavMessage::HEARTBEAT(hb) if h.component_id == messages::AUTOPILOT_COMPONENT => {
                    autopilot_seen = true;
                    let is_armed = hb.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED);
                    if armed && offboard && !is_armed {
                        report.flight_ended = true;
                    }
                }
                MavMessage::COMMAND_ACK(ack) if ack.result == MavResult::MAV_RESULT_ACCEPTED => {
                    match ack.command {
                        MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => armed = true,
                        MavCmd::MAV_CMD_DO_SET_MODE => offboard = true,
                        _ => {}
                    }
                    requested = None;
                }
                MavMessage::STATUSTEXT(t) => {
                    let text = messages::text_of(&t);
                    if text.starts_with("goal reached") || text.starts_with("crash") || text.starts_with("time limit") {
                        report.flight_ended = true;
                    }
                }
                MavMessage::ATTITUDE(a) => stamp = a.time_boot_ms,
                MavMessage::DATA_TRANSMISSION_HANDSHAKE(hs) => {
                    let _ = asm.on_handshake(&hs);
                }
                MavMessage::ENCAPSULATED_DATA(chunk) => {
                    let t_chunk = Instant::now();
                    if let Ok(Some(frame)) = asm.on_chunk(&chunk) {
                        report.frames += 1;
                        if offboard {
                            // Frame k of the flight is stamped BOOT_OFFSET + 100 k ms.
                            let k = (stamp.saturating_sub(1000) / 100) as u64;
                            let c = scripted_control(frame.rgb, frame.width as usize, k);
                            let v = BodyVelocity { forward: c.vx, right: -c.vy, down: -c.vz, yaw_rate: -c.yaw_rate };
                            send(link, &mut me, &messages::setpoint(stamp, v));
                            report.answers += 1;
                            let us = t_chunk.elapsed().as_micros() as u64;
                            report.answer_us_sum += us;
                            report.answer_us_max = report.answer_us_max.max(us);
                        }
                    }
                }
                _ => {}
            }
        }
    }
    send(link, &mut me, &messages::statustext(MavSeverity::MAV_SEVERITY_INFO, "scripted pilot: done"));
    report.dropped = asm.counts().dropped();
    let s = parser.stats();
    report.bad_frames = s.bad_crc + s.unknown_message + s.malformed + s.unsupported_flags;
    report
}

fn cmd_base() -> COMMAND_LONG_DATA {
    COMMAND_LONG_DATA { target_system: 1, target_component: 1, ..Default::default() }
}
