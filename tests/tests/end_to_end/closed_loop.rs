//! Closed loop across two processes: the SITL server (in this process) and
//! `scripted-pilot` (a separate process using the firmware's link code) over UDP in
//! lockstep; the trajectory must equal the in-process flight of the same controller.

use std::process::{Command, Stdio};
use std::time::Duration;

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

fn pilot(port: u16, extra: &[&str]) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_scripted-pilot"))
        .args(["--link", &format!("udp:127.0.0.1:{port}")])
        .args(extra)
        .stdout(Stdio::piped())
        .spawn()
        .expect("start scripted-pilot")
}

#[test]
fn lockstep_over_udp_equals_in_process() {
    let room = RoomSet::Rc1.room(3).expect("room");
    let cam = CameraConfig::default();
    let reference = crossroom_tests::fly_in_process(room.clone(), Start::TEST, cam, 10_000).expect("in-process flight");
    assert!(reference.rows.len() > 100, "the scripted flight should last a while");

    let port = crossroom_tests::free_udp_port();
    let sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim with camera");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(5) },
        linger_after_end: Some(Duration::from_millis(300)),
        max_wall: Some(Duration::from_secs(240)),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let child = pilot(port, &["--max-wall-s", "240"]);
    let out = server.run(room, Start::TEST, 0).expect("serve");
    let pilot_out = child.wait_with_output().expect("pilot exits");
    let summary = String::from_utf8_lossy(&pilot_out.stdout);
    assert!(pilot_out.status.success(), "{summary}");
    assert!(summary.contains("dropped 0") && summary.contains("ended true"), "{summary}");
    assert_eq!(out.stats.lockstep_timeouts, 0, "every frame was answered");
    assert_eq!(out.trajectory.outcome(), reference.outcome());
    assert_eq!(out.trajectory.rows.len(), reference.rows.len());
    for (a, b) in out.trajectory.rows.iter().zip(&reference.rows) {
        assert_eq!(a.pose, b.pose, "frame {} differs", a.frame);
        assert_eq!(a.control, b.control, "frame {} control differs", a.frame);
    }
    assert_eq!(out.trajectory.digest(), reference.digest());
}
