//! Fault tests in real-time mode: injected latency and packet loss. Frames are dropped
//! cleanly (counted, never misassembled), the failsafe holds the vehicle when setpoints
//! stop, and nothing crashes.

use std::process::{Command, Stdio};
use std::time::Duration;

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, ServeOutcome, Server};
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig};

/// Serve for `serve_s` while the scripted pilot flies for `pilot_s`, then stops.
fn session(latency_ms: u64, loss: f32, pilot_s: f32, serve_s: u64) -> (ServeOutcome, String) {
    let port = crossroom_tests::free_udp_port();
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::RealTime { latency: Duration::from_millis(latency_ms), loss, seed: 7 },
        max_wall: Some(Duration::from_secs(serve_s)),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let child = Command::new(env!("CARGO_BIN_EXE_scripted-pilot"))
        .args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-wall-s", &pilot_s.to_string()])
        .stdout(Stdio::piped())
        .spawn()
        .expect("pilot");
    let out = server.run(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0).expect("the server survives faults");
    let p = child.wait_with_output().expect("pilot exits");
    assert!(p.status.success());
    (out, String::from_utf8_lossy(&p.stdout).into_owned())
}

fn field(summary: &str, name: &str) -> u64 {
    let mut it = summary.split_whitespace();
    while let Some(w) = it.next() {
        if w == name {
            return it.next().and_then(|v| v.parse().ok()).expect("a number");
        }
    }
    panic!("no {name} in {summary}");
}

#[test]
fn latency_flies_then_failsafe_holds_when_setpoints_stop() {
    let (out, pilot) = session(100, 0.0, 4.0, 7);
    assert!(field(&pilot, "answers") >= 15, "with 100 ms latency the pilot still flies: {pilot}");
    assert_eq!(field(&pilot, "bad_frames"), 0);
    // The vehicle flew forward while the pilot answered…
    let t = &out.trajectory;
    assert!(t.max_y() > -15.5, "moved forward: max y {}", t.max_y());
    // …and held after the pilot stopped: exactly one failsafe, and the vehicle came to rest.
    assert_eq!(out.stats.failsafes, 1, "{:?}", out.stats);
    assert_eq!(t.outcome(), FlightStatus::Flying);
    let tail = &t.rows[t.rows.len().saturating_sub(5)..];
    assert!(tail.iter().all(|r| r.pose.velocity.iter().map(|v| v * v).sum::<f32>().sqrt() < 0.05), "holding still");
}

#[test]
fn ten_percent_loss_and_latency_drop_frames_cleanly() {
    let (out, pilot) = session(100, 0.1, 4.0, 7);
    assert!(out.stats.injected_drops > 100, "{:?}", out.stats);
    let (frames, dropped) = (field(&pilot, "frames"), field(&pilot, "dropped"));
    // A frame spans ~47 datagrams: at 10 % loss nearly every frame loses one and is
    // dropped, counted, and never delivered half-assembled.
    assert!(dropped > 10, "{pilot}");
    assert!(frames + dropped > 20, "{pilot}");
    assert_eq!(field(&pilot, "bad_frames"), 0, "losing whole datagrams never corrupts frames: {pilot}");
    // Without answers (or once the pilot stops) the failsafe holds the vehicle.
    assert!(out.stats.failsafes >= 1, "{:?}", out.stats);
    assert!(!matches!(out.trajectory.outcome(), FlightStatus::Crashed(_)));
}
