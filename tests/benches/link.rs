//! Benchmark: camera frames per second through the MAVLink/UDP link in lockstep at the
//! default camera resolution (160 × 120 RGB, 228 chunks a frame), and the latencies from the
//! last chunk of a frame to the setpoint leaving (pilot side) and to the answer arriving
//! back at the SITL (round trip). Run: `cargo bench -p crossroom-tests --bench link`.

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossroom_firmware::host::UdpLink;
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

fn main() {
    let frames: u64 = std::env::var("LINK_BENCH_FRAMES").ok().and_then(|v| v.parse().ok()).unwrap_or(500);
    let port = crossroom_tests::free_udp_port();
    let cam = CameraConfig::default();
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(cam), time_limit_s: 1e6, ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(5) },
        linger_after_end: Some(Duration::ZERO),
        max_wall: Some(Duration::from_secs(300)),
        stop: Some(stop.clone()),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let pilot = std::thread::spawn(move || {
        let mut link = UdpLink::connect(&format!("127.0.0.1:{port}"), Duration::from_millis(2)).expect("link");
        let t0 = Instant::now();
        let r = crossroom_tests::fly_over_link(&mut link, frames, Duration::from_secs(300));
        (r, t0.elapsed())
    });
    // rc1:0 is wide open: the scripted pilot flies long enough for the measurement.
    let room = RoomSet::Rc1.room(0).expect("room");
    let stop_after = std::thread::spawn(move || server.run(room, Start::TEST, 0));
    let (r, wall) = pilot.join().expect("pilot");
    stop.store(true, Ordering::Relaxed);
    let out = stop_after.join().expect("server").expect("served");
    let s = out.stats;
    println!(
        "link bench: {}x{} RGB ({} bytes, {} chunks/frame), lockstep over UDP loopback",
        cam.width,
        cam.height,
        cam.width * cam.height * 3,
        (cam.width * cam.height * 3).div_ceil(253)
    );
    println!("  frames answered        {}", r.answers);
    println!(
        "  frames per second      {:.1}  (wall {:.2} s incl. arming)",
        r.answers as f64 / wall.as_secs_f64(),
        wall.as_secs_f64()
    );
    println!(
        "  last chunk → setpoint  mean {:.1} µs, max {} µs (pilot side)",
        r.answer_us_sum as f64 / r.answers.max(1) as f64,
        r.answer_us_max
    );
    println!(
        "  frame out → answer in  mean {:.1} µs, max {} µs (SITL side round trip)",
        s.answer_rtt_us_sum as f64 / s.answers.max(1) as f64,
        s.answer_rtt_us_max
    );
    println!("  dropped frames {}  lockstep timeouts {}", r.dropped, s.lockstep_timeouts);
}
