//! The pilot's state machine and failsafes, driven through the firmware's main loop
//! ([`Runner`]) with an in-memory link and a fake clock.

use std::cell::Cell;

use crossroom_firmware::camera::{Camera, CameraError, CameraFrame, MemoryCamera};
use crossroom_firmware::link::camera;
use crossroom_firmware::link::frame::{Endpoint, FrameParser, MAX_FRAME};
use crossroom_firmware::link::messages::{self, PX4_OFFBOARD_CUSTOM_MODE};
use crossroom_firmware::link::{Clock, MemoryLink};
use crossroom_firmware::mavlink::dialects::common::{
    ATTITUDE_DATA, COMMAND_ACK_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, LOCAL_POSITION_NED_DATA, MavAutopilot,
    MavCmd, MavLandedState, MavMessage, MavModeFlag, MavResult, MavSeverity,
};
use crossroom_firmware::pilot::{HoldReason, LandReason, PilotConfig, PilotState};
use crossroom_firmware::runner::Runner;

struct FakeClock(Cell<u64>);
impl Clock for FakeClock {
    fn now_ms(&self) -> u64 {
        self.0.get()
    }
}

type Link = MemoryLink<65536>;

struct Rig {
    link: Link,
    clock: FakeClock,
    runner: Box<Runner<{ 16 * 12 * 3 }>>,
    autopilot: Endpoint,
    camera: Endpoint,
    policy_out: [f32; 6],
    policy_calls: u32,
    /// What the autopilot's EXTENDED_SYS_STATE says with each heartbeat.
    landed: MavLandedState,
    /// The autopilot family its heartbeat names.
    autopilot_kind: MavAutopilot,
}

impl Rig {
    fn new() -> Self {
        Rig {
            link: Link::default(),
            clock: FakeClock(Cell::new(0)),
            runner: Box::new(Runner::new(1, PilotConfig::default())),
            autopilot: Endpoint::new(1, 1),
            camera: Endpoint::new(1, 100),
            policy_out: [0.4, 0.0, 0.1, 0.0, 0.0, -0.2],
            policy_calls: 0,
            landed: MavLandedState::MAV_LANDED_STATE_IN_AIR,
            autopilot_kind: MavAutopilot::MAV_AUTOPILOT_PX4,
        }
    }
    fn with_config(cfg: PilotConfig) -> Self {
        Rig { runner: Box::new(Runner::new(1, cfg)), ..Rig::new() }
    }
    fn inject(&mut self, from_camera: bool, m: &MavMessage) {
        let mut b = [0u8; MAX_FRAME];
        let ep = if from_camera { &mut self.camera } else { &mut self.autopilot };
        let n = ep.encode(m, &mut b).expect("encode");
        for &x in &b[..n] {
            self.link.incoming.push_back(x).expect("room in the fake link");
        }
    }
    fn heartbeat(&mut self, armed: bool, offboard: bool) {
        let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
        if armed {
            base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
        }
        let ardupilot = self.autopilot_kind == MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
        let custom_mode = match (offboard, ardupilot) {
            (true, false) => PX4_OFFBOARD_CUSTOM_MODE,
            (true, true) => messages::ARDUPILOT_GUIDED_MODE,
            (false, _) => 0,
        };
        let hb = HEARTBEAT_DATA { custom_mode, base_mode: base, autopilot: self.autopilot_kind, ..Default::default() };
        self.inject(false, &MavMessage::HEARTBEAT(hb));
        let es = EXTENDED_SYS_STATE_DATA { landed_state: self.landed, ..Default::default() };
        self.inject(false, &MavMessage::EXTENDED_SYS_STATE(es));
    }
    /// LOCAL_POSITION_NED at `height` m above the floor, `north` m along the room.
    fn position(&mut self, stamp: u32, north: f32, height: f32) {
        let p = LOCAL_POSITION_NED_DATA { time_boot_ms: stamp, x: north, z: -height, ..Default::default() };
        self.inject(false, &MavMessage::LOCAL_POSITION_NED(p));
    }
    fn text(&mut self, t: &str) {
        self.inject(false, &messages::statustext(MavSeverity::MAV_SEVERITY_INFO, t));
    }
    fn ack(&mut self, command: MavCmd) {
        self.inject(
            false,
            &MavMessage::COMMAND_ACK(COMMAND_ACK_DATA { command, result: MavResult::MAV_RESULT_ACCEPTED }),
        );
    }
    fn frame(&mut self, stamp: u32) {
        self.inject(false, &MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: stamp, ..Default::default() }));
        let rgb = vec![100u8; 16 * 12 * 3];
        let hs = camera::handshake(16, 12);
        self.inject(true, &MavMessage::DATA_TRANSMISSION_HANDSHAKE(hs.clone()));
        for i in 0..hs.packets {
            self.inject(true, &MavMessage::ENCAPSULATED_DATA(camera::chunk(&rgb, i)));
        }
    }
    /// Advance the clock by `ms` in 10 ms polls; returns what the firmware sent.
    fn run(&mut self, ms: u64) -> Vec<MavMessage> {
        let mut sent = Vec::new();
        let steps = (ms / 10).max(1);
        for _ in 0..steps {
            let out = self.policy_out;
            let calls = &mut self.policy_calls;
            self.runner
                .poll(&mut self.link, &self.clock, |_f| {
                    *calls += 1;
                    out
                })
                .expect("poll");
            self.clock.0.set(self.clock.0.get() + 10);
        }
        let mut p = FrameParser::new();
        p.feed(&self.link.sent, |r| sent.extend(r.ok().map(|(_, m)| m)));
        self.link.sent.clear();
        sent
    }
    /// [`Rig::run`] with frames from an onboard `camera`; also the camera errors seen.
    fn run_camera(&mut self, ms: u64, camera: &mut dyn Camera) -> (Vec<MavMessage>, Vec<CameraError>) {
        let (mut sent, mut errors) = (Vec::new(), Vec::new());
        for _ in 0..(ms / 10).max(1) {
            let out = self.policy_out;
            let calls = &mut self.policy_calls;
            let e = self
                .runner
                .poll_camera(&mut self.link, &self.clock, camera, |_f| {
                    *calls += 1;
                    out
                })
                .expect("poll");
            errors.extend(e);
            self.clock.0.set(self.clock.0.get() + 10);
        }
        let mut p = FrameParser::new();
        p.feed(&self.link.sent, |r| sent.extend(r.ok().map(|(_, m)| m)));
        self.link.sent.clear();
        (sent, errors)
    }
    fn state(&self) -> PilotState {
        self.runner.pilot().state()
    }
    /// Take the rig through arming and offboard into the crossing.
    fn enter_crossing(&mut self) {
        self.heartbeat(false, false);
        let out = self.run(20);
        assert!(commands(&out).contains(&MavCmd::MAV_CMD_COMPONENT_ARM_DISARM), "arms after the first heartbeat");
        self.ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
        let out = self.run(60);
        assert!(commands(&out).contains(&MavCmd::MAV_CMD_DO_SET_MODE));
        assert!(!setpoints(&out).is_empty(), "streams setpoints before asking for offboard");
        self.ack(MavCmd::MAV_CMD_DO_SET_MODE);
        self.heartbeat(true, true);
        self.run(20);
        assert_eq!(self.state(), PilotState::Crossing);
    }
}

fn commands(out: &[MavMessage]) -> Vec<MavCmd> {
    out.iter().filter_map(|m| if let MavMessage::COMMAND_LONG(c) = m { Some(c.command) } else { None }).collect()
}

fn setpoints(out: &[MavMessage]) -> Vec<(u32, f32, f32, f32)> {
    out.iter()
        .filter_map(|m| {
            if let MavMessage::SET_POSITION_TARGET_LOCAL_NED(s) = m {
                Some((s.time_boot_ms, s.vx, s.vz, s.yaw_rate))
            } else {
                None
            }
        })
        .collect()
}

fn texts(out: &[MavMessage]) -> Vec<String> {
    out.iter()
        .filter_map(|m| if let MavMessage::STATUSTEXT(t) = m { Some(messages::text_of(t).to_string()) } else { None })
        .collect()
}

#[test]
fn arms_switches_offboard_and_answers_frames_with_stamped_setpoints() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.frame(1300);
    let out = r.run(10);
    assert_eq!(r.policy_calls, 1);
    let sp = setpoints(&out);
    // Rate limit: 0 → 0.4 forward is within one step; NED: down = -vz, yaw clockwise = -yaw.
    assert_eq!(sp.last().copied(), Some((1300, 0.4, -0.1, 0.2)), "{sp:?}");
    assert!(texts(&out).is_empty());
}

#[test]
fn controls_are_rate_limited_and_clamped() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.policy_out = [1.4, 0.0, -1.2, 0.0, 0.0, 0.0];
    r.frame(1000);
    let first = setpoints(&r.run(10));
    r.frame(1100);
    let second = setpoints(&r.run(10));
    assert_eq!(first.last().map(|s| (s.1, s.2)), Some((0.5, 0.5)), "one step of 0.5 toward the clamped target");
    assert_eq!(second.last().map(|s| (s.1, s.2)), Some((1.0, 1.0)), "then the clamp at ±1");
}

#[test]
fn no_frames_holds_with_zero_velocity_and_recovers() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.frame(1000);
    r.run(10);
    r.heartbeat(true, true);
    let out = r.run(600);
    assert_eq!(r.state(), PilotState::Holding(HoldReason::NoFrames));
    assert!(texts(&out).iter().any(|t| t == "pilot: hold, no camera frames"), "{:?}", texts(&out));
    assert!(setpoints(&out).last().is_some_and(|s| s.1 == 0.0 && s.2 == 0.0 && s.3 == 0.0), "zero-velocity hold");
    r.heartbeat(true, true);
    let sp = setpoints(&r.run(300));
    assert!(sp.len() >= 5, "keeps streaming (> 2 Hz) while holding: {sp:?}");
    assert!(sp.iter().all(|s| s.1 == 0.0 && s.2 == 0.0 && s.3 == 0.0), "zero-velocity hold: {sp:?}");
    r.frame(1700);
    let out = r.run(10);
    assert_eq!(r.state(), PilotState::Crossing);
    assert!(texts(&out).iter().any(|t| t == "pilot: crossing"));
}

#[test]
fn autopilot_heartbeat_lost_lands() {
    let mut r = Rig::new();
    r.enter_crossing();
    let out = r.run(3500);
    assert_eq!(r.state(), PilotState::Landing(LandReason::AutopilotLost));
    assert!(texts(&out).iter().any(|t| t == "pilot: autopilot lost, landing"));
    assert!(commands(&out).contains(&MavCmd::MAV_CMD_NAV_LAND));
    // LAND is retried until acknowledged …
    let out = r.run(1100);
    assert!(commands(&out).iter().filter(|&&c| c == MavCmd::MAV_CMD_NAV_LAND).count() >= 2);
    r.ack(MavCmd::MAV_CMD_NAV_LAND);
    let out = r.run(1000);
    assert!(!commands(&out).contains(&MavCmd::MAV_CMD_NAV_LAND), "not after its acknowledgement");
    assert_eq!(r.state(), PilotState::Landing(LandReason::AutopilotLost));
    // … and the flight is done when the autopilot, back, says disarmed (landed).
    r.heartbeat(false, false);
    r.run(10);
    assert_eq!(r.state(), PilotState::Done);
}

#[test]
fn non_finite_or_saturated_policy_output_holds_and_reports() {
    for bad in [f32::NAN, f32::INFINITY, 3.0] {
        let mut r = Rig::new();
        r.enter_crossing();
        r.policy_out = [0.4, 0.0, bad, 0.0, 0.0, 0.0];
        r.frame(1000);
        let out = r.run(10);
        assert_eq!(r.state(), PilotState::Holding(HoldReason::BadPolicyOutput), "{bad}");
        assert!(texts(&out).iter().any(|t| t == "pilot: hold, bad policy output"));
        assert!(setpoints(&out).iter().all(|s| s.1.is_finite() && s.1 == 0.0), "never sends the bad output");
        // The hold is final: later frames are not flown.
        r.policy_out = [0.4, 0.0, 0.0, 0.0, 0.0, 0.0];
        r.frame(1100);
        r.run(10);
        assert_eq!(r.policy_calls, 1);
    }
}

#[test]
fn at_the_goal_it_holds_then_lands_and_is_done_when_disarmed() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.text("goal reached: room crossed");
    let out = r.run(10);
    assert_eq!(r.state(), PilotState::Holding(HoldReason::AtGoal));
    assert!(texts(&out).iter().any(|t| t == "pilot: crossing over, holding"));
    // Frames during the hold are answered with zero velocity, not flown by the policy; the
    // hold is timed on the autopilot's clock (frame stamps), 1 s by default.
    for k in 0..10 {
        r.frame(5000 + 100 * k);
        let sp = setpoints(&r.run(10));
        assert_eq!(sp.last().copied(), Some((5000 + 100 * k, 0.0, 0.0, 0.0)), "frame {k}");
        assert_eq!(r.state(), PilotState::Holding(HoldReason::AtGoal), "frame {k}");
    }
    assert_eq!(r.policy_calls, 0);
    r.frame(6000);
    let out = r.run(20);
    assert_eq!(r.state(), PilotState::Landing(LandReason::AtGoal));
    assert!(commands(&out).contains(&MavCmd::MAV_CMD_NAV_LAND));
    r.ack(MavCmd::MAV_CMD_NAV_LAND);
    r.heartbeat(true, false);
    r.run(100);
    assert_eq!(r.state(), PilotState::Landing(LandReason::AtGoal), "still descending");
    r.heartbeat(false, false);
    let out = r.run(10);
    assert_eq!(r.state(), PilotState::Done);
    assert!(texts(&out).iter().any(|t| t == "pilot: done"));
}

#[test]
fn without_frames_the_hold_at_the_goal_is_timed_on_the_firmware_clock() {
    // A simulator without landing gear stops at its verdict: no more frames or telemetry.
    let mut r = Rig::new();
    r.enter_crossing();
    r.text("time limit reached");
    r.run(900);
    assert_eq!(r.state(), PilotState::Holding(HoldReason::AtGoal));
    let out = r.run(200);
    assert_eq!(r.state(), PilotState::Landing(LandReason::AtGoal));
    assert!(commands(&out).contains(&MavCmd::MAV_CMD_NAV_LAND));
}

#[test]
fn a_crash_ends_the_flight_at_once() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.text("crash: hit Floor");
    r.run(10);
    assert_eq!(r.state(), PilotState::Done);
}

#[test]
fn the_crossing_ends_after_cross_distance_on_a_drone_that_knows_no_goal() {
    let mut r = Rig::with_config(PilotConfig { cross_distance: Some(8.0), ..PilotConfig::default() });
    r.position(900, 2.0, 1.5);
    r.enter_crossing();
    r.position(2000, 9.9, 1.5);
    r.run(10);
    assert_eq!(r.state(), PilotState::Crossing, "7.9 m flown");
    r.position(2100, 10.0, 1.5);
    r.run(10);
    assert_eq!(r.state(), PilotState::Holding(HoldReason::AtGoal));
}

#[test]
fn px4_from_the_floor_climbs_in_offboard_answering_frames_then_crosses() {
    let mut r = Rig::new();
    r.landed = MavLandedState::MAV_LANDED_STATE_ON_GROUND;
    r.position(900, 0.0, 0.09);
    r.heartbeat(false, false);
    r.run(20);
    r.ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    r.run(60);
    r.ack(MavCmd::MAV_CMD_DO_SET_MODE);
    let out = r.run(10);
    assert_eq!(r.state(), PilotState::TakingOff);
    assert!(texts(&out).iter().any(|t| t == "pilot: taking off to 1.5 m"), "{:?}", texts(&out));
    r.heartbeat(true, true);
    // Each frame is answered with a climb (NED down < 0), capped at 0.8 m/s, slowing near 1.5 m.
    r.frame(1000);
    let sp = setpoints(&r.run(10));
    assert_eq!(sp.last().map(|s| (s.0, s.1)), Some((1000, 0.0)));
    assert!(sp.last().is_some_and(|s| (s.2 + 0.8).abs() < 1e-6), "{sp:?}");
    r.landed = MavLandedState::MAV_LANDED_STATE_IN_AIR;
    r.heartbeat(true, true);
    r.position(1100, 0.0, 1.2);
    r.frame(1100);
    let sp = setpoints(&r.run(10));
    assert!(sp.last().is_some_and(|s| s.0 == 1100 && (s.2 + 0.45).abs() < 1e-5), "{sp:?}");
    assert_eq!(r.policy_calls, 0, "the policy does not fly the take-off");
    r.position(1200, 0.0, 1.45);
    r.frame(1200);
    r.run(10);
    assert_eq!(r.state(), PilotState::Crossing);
    assert_eq!(r.policy_calls, 1, "the frame after reaching the height is the policy's");
}

#[test]
fn ardupilot_guided_arm_takeoff_command_and_no_setpoint_until_the_height() {
    let mut r = Rig::new();
    r.autopilot_kind = MavAutopilot::MAV_AUTOPILOT_ARDUPILOTMEGA;
    r.landed = MavLandedState::MAV_LANDED_STATE_ON_GROUND;
    r.position(900, 0.0, 0.09);
    r.heartbeat(false, false);
    let out = r.run(20);
    assert_eq!(r.state(), PilotState::Guided);
    let set_mode = out.iter().find_map(|m| match m {
        MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_DO_SET_MODE => Some((c.param1, c.param2)),
        _ => None,
    });
    assert_eq!(set_mode, Some((1.0, 4.0)), "GUIDED is Copter's mode 4");
    let asks = out.iter().any(|m| {
        matches!(m, MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_SET_MESSAGE_INTERVAL && c.param1 == 245.0)
    });
    assert!(asks, "asks for EXTENDED_SYS_STATE, which ArduPilot streams only when asked");
    r.heartbeat(false, true);
    let out = r.run(20);
    assert_eq!(r.state(), PilotState::Arming);
    assert!(commands(&out).contains(&MavCmd::MAV_CMD_COMPONENT_ARM_DISARM));
    r.ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
    let out = r.run(20);
    assert_eq!(r.state(), PilotState::TakingOff);
    let takeoff = out.iter().find_map(|m| match m {
        MavMessage::COMMAND_LONG(c) if c.command == MavCmd::MAV_CMD_NAV_TAKEOFF => Some(c.param7),
        _ => None,
    });
    assert!(takeoff.is_some_and(|a| (a - 1.41).abs() < 1e-5), "param7 = metres above home: {takeoff:?}");
    r.ack(MavCmd::MAV_CMD_NAV_TAKEOFF);
    r.landed = MavLandedState::MAV_LANDED_STATE_TAKEOFF;
    r.heartbeat(true, true);
    let out = r.run(1500);
    assert!(setpoints(&out).is_empty(), "a velocity target would cancel Copter's climb");
    assert!(!commands(&out).contains(&MavCmd::MAV_CMD_NAV_TAKEOFF), "not repeated once accepted");
    r.landed = MavLandedState::MAV_LANDED_STATE_IN_AIR;
    r.heartbeat(true, true);
    r.position(3000, 0.0, 1.46);
    r.frame(3000);
    let out = r.run(10);
    assert_eq!(r.state(), PilotState::Crossing);
    assert_eq!(r.policy_calls, 1);
    assert_eq!(setpoints(&out).last().map(|s| s.0), Some(3000));
}

/// What another system on the link sends: a second vehicle's autopilot (system 2) or a
/// ground station (system 255, autopilot INVALID), its heartbeats saying armed and OFFBOARD.
fn stranger_heartbeat(r: &mut Rig, system: u8, component: u8, autopilot: MavAutopilot) {
    let hb = HEARTBEAT_DATA {
        custom_mode: PX4_OFFBOARD_CUSTOM_MODE,
        base_mode: MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED | MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED,
        autopilot,
        ..Default::default()
    };
    let mut ep = Endpoint::new(system, component);
    let mut b = [0u8; MAX_FRAME];
    let n = ep.encode(&MavMessage::HEARTBEAT(hb), &mut b).expect("encode");
    for &x in &b[..n] {
        r.link.incoming.push_back(x).expect("room in the fake link");
    }
}

#[test]
fn only_the_vehicles_autopilot_keeps_the_pilot_going() {
    // Strangers' heartbeats do not wake the pilot …
    let mut r = Rig::new();
    stranger_heartbeat(&mut r, 2, 1, MavAutopilot::MAV_AUTOPILOT_PX4);
    stranger_heartbeat(&mut r, 1, 1, MavAutopilot::MAV_AUTOPILOT_INVALID);
    stranger_heartbeat(&mut r, 255, 190, MavAutopilot::MAV_AUTOPILOT_INVALID);
    r.run(50);
    assert_eq!(r.state(), PilotState::WaitAutopilot);
    // … nor keep the heartbeat-loss failsafe from firing once its own autopilot is gone.
    r.enter_crossing();
    for _ in 0..40 {
        stranger_heartbeat(&mut r, 2, 1, MavAutopilot::MAV_AUTOPILOT_PX4);
        stranger_heartbeat(&mut r, 255, 190, MavAutopilot::MAV_AUTOPILOT_INVALID);
        r.run(100);
    }
    assert_eq!(
        r.state(),
        PilotState::Landing(LandReason::AutopilotLost),
        "a second vehicle's heartbeat must not count"
    );
    // A stranger's acknowledgement does not end the landing either.
    let mut ep = Endpoint::new(2, 1);
    let mut b = [0u8; MAX_FRAME];
    let ack = COMMAND_ACK_DATA { command: MavCmd::MAV_CMD_NAV_LAND, result: MavResult::MAV_RESULT_ACCEPTED };
    let n = ep.encode(&MavMessage::COMMAND_ACK(ack), &mut b).expect("encode");
    b[..n].iter().for_each(|&x| r.link.incoming.push_back(x).expect("room"));
    let out = r.run(600);
    assert_eq!(r.state(), PilotState::Landing(LandReason::AutopilotLost));
    assert!(commands(&out).contains(&MavCmd::MAV_CMD_NAV_LAND), "LAND still retried after a stranger's ACK");
}

#[test]
fn camera_frames_from_another_system_are_not_flown() {
    let mut r = Rig::new();
    r.enter_crossing();
    r.camera = Endpoint::new(7, 100);
    r.frame(1000);
    r.run(10);
    assert_eq!(r.policy_calls, 0, "a frame from system 7's camera was flown");
    r.camera = Endpoint::new(1, 100);
    r.frame(1100);
    r.run(10);
    assert_eq!(r.policy_calls, 1);
}

#[test]
fn a_take_off_climbs_only_on_a_known_height_and_odd_settings_never_panic() {
    for (climb, height) in [(0.8, 1.5), (0.0, 1.5), (f32::NAN, 1.5), (0.8, f32::NAN), (-1.0, f32::INFINITY)] {
        let cfg = PilotConfig { takeoff_climb: climb, takeoff_height: height, ..PilotConfig::default() };
        let mut r = Rig::with_config(cfg);
        r.landed = MavLandedState::MAV_LANDED_STATE_ON_GROUND;
        r.heartbeat(false, false);
        r.run(20);
        r.ack(MavCmd::MAV_CMD_COMPONENT_ARM_DISARM);
        r.run(60);
        r.ack(MavCmd::MAV_CMD_DO_SET_MODE);
        r.heartbeat(true, true);
        r.frame(1000);
        let sp = setpoints(&r.run(10));
        assert_eq!(r.state(), PilotState::TakingOff, "{climb} {height}");
        assert!(sp.iter().all(|s| s.2 == 0.0), "no climb before a height is known: {sp:?}");
        r.position(1100, 0.0, 0.09);
        r.frame(1100);
        let sp = setpoints(&r.run(100));
        assert!(!sp.is_empty() && sp.iter().all(|s| s.2.is_finite() && s.2 <= 0.0), "{climb} {height}: {sp:?}");
    }
}

#[test]
fn an_onboard_camera_is_flown_stamped_by_the_telemetry_sent_before_it() {
    let mut r = Rig::new();
    r.enter_crossing();
    let rgb = [90u8; 16 * 12 * 3];
    let frames = [CameraFrame { width: 16, height: 12, rgb: &rgb }];
    let mut cam = MemoryCamera::new(&frames, Ok(()));
    // The autopilot's telemetry for this frame waits in the link as the frame arrives.
    r.inject(false, &MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: 1700, ..Default::default() }));
    let (out, errors) = r.run_camera(10, &mut cam);
    assert_eq!((cam.shown(), r.policy_calls), (1, 1));
    assert!(errors.is_empty(), "{errors:?}");
    assert_eq!(setpoints(&out).last().map(|s| s.0), Some(1700), "answer stamped with the telemetry before it");
    // With an onboard camera, camera frames over MAVLink are not flown.
    r.frame(1800);
    r.run_camera(10, &mut cam);
    assert_eq!(r.policy_calls, 1, "MAVLink frames ignored");
    assert_eq!(r.runner.camera_counts().completed, 0);
}

#[test]
fn an_onboard_camera_that_ends_holds_the_vehicle() {
    let mut r = Rig::new();
    r.enter_crossing();
    let rgb = [90u8; 16 * 12 * 3];
    let frames = [CameraFrame { width: 16, height: 12, rgb: &rgb }; 3];
    let mut cam = MemoryCamera::new(&frames, Err(CameraError::Ended));
    r.heartbeat(true, true);
    let (_, errors) = r.run_camera(30, &mut cam);
    assert_eq!(r.policy_calls, 3);
    assert!(errors.is_empty(), "three frames, then the end: {errors:?}");
    assert_eq!(r.state(), PilotState::Crossing);
    r.heartbeat(true, true);
    let (out, errors) = r.run_camera(600, &mut cam);
    assert!(errors.iter().all(|e| *e == CameraError::Ended) && !errors.is_empty(), "{errors:?}");
    assert_eq!(r.state(), PilotState::Holding(HoldReason::NoFrames));
    assert!(setpoints(&out).last().is_some_and(|s| s.1 == 0.0 && s.2 == 0.0 && s.3 == 0.0), "holds still");
}
