//! Whole flights from the floor, for both autopilot profiles: the SITL (landing gear, the
//! vehicle standing on the floor) and a `crossroom-fw` process flying the shipped RC1 int8
//! LSTM (`models/policy_rc1_lstm.q8`) over MAVLink/UDP in lockstep take off, cross an RC1
//! room, hold at the goal and land; the firmware exits done once the autopilot has disarmed
//! on the floor.

use std::time::Duration;

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{Autopilot, ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{FlightStatus, LandingGear, Sim, SimConfig};

fn fly_from_the_floor(autopilot: Autopilot) {
    let port = crossroom_tests::free_udp_port();
    let gear = LandingGear::default();
    let sim =
        Sim::new(SimConfig { camera: Some(CameraConfig::default()), landing_gear: Some(gear), ..SimConfig::default() })
            .expect("sim");
    let rest = sim.config().rest_height().expect("gear");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(10) },
        linger_after_end: Some(Duration::from_millis(500)),
        max_wall: Some(Duration::from_secs(400)),
        autopilot,
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let fw = crossroom_tests::shipped_fw("policy_rc1_lstm.q8", port, 400).spawn().expect("start crossroom-fw");
    let served = server.run(RoomSet::Rc1.room(0).expect("room"), Start { z: 0.0, ..Start::TEST }, 0).expect("served");
    let out = fw.wait_with_output().expect("crossroom-fw");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let t = &served.trajectory;
    assert!(out.status.success(), "{autopilot}: crossroom-fw failed:\n{stderr}");
    assert!(stdout.contains("state Done"), "{autopilot}: the firmware is done after the landing:\n{stdout}\n{stderr}");
    for phase in ["TakingOff -> Crossing", "Crossing -> Holding(AtGoal)", "Landing(AtGoal) -> Done"] {
        assert!(stderr.contains(phase), "{autopilot}: no `{phase}` in\n{stderr}");
    }
    assert!(stderr.contains(&format!("({autopilot} autopilot)")), "{autopilot}: recognised from its heartbeat");
    assert_eq!(t.outcome(), FlightStatus::Crossed, "{autopilot}: max y {}", t.max_y());
    assert_eq!((served.stats.takeoffs, served.stats.landings), (1, 1), "{autopilot}: {:?}", served.stats);
    assert_eq!(served.stats.lockstep_timeouts, 0, "{autopilot}: {:?}", served.stats);
    let (first, last) = (t.rows.first().expect("rows"), t.rows.last().expect("rows"));
    assert!((first.pose.position[2] - rest).abs() < 1e-6, "{autopilot}: starts on the floor {:?}", first.pose);
    assert!((last.pose.position[2] - rest).abs() < 1e-6, "{autopilot}: ends on the floor {:?}", last.pose);
    let top = t.rows.iter().map(|r| r.pose.position[2]).fold(f32::MIN, f32::max);
    assert!(top > 1.3, "{autopilot}: took off to the crossing height, top {top:.2} m");
    let landed_at = last.pose.position[1];
    let goal = RoomSet::Rc1.room(0).expect("room").goal_y;
    assert!(landed_at >= goal - 0.5, "{autopilot}: landed at y {landed_at:.2}, the goal line is {goal}");
}

#[test]
fn px4_profile_takes_off_crosses_and_lands() {
    fly_from_the_floor(Autopilot::Px4);
}

#[test]
fn ardupilot_profile_takes_off_crosses_and_lands() {
    fly_from_the_floor(Autopilot::ArduPilot);
}
