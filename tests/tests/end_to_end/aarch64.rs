//! `crossroom-fw` cross-built for an aarch64 companion computer (Raspberry Pi 4/5, Jetson)
//! runs: under `qemu-aarch64` it loads the shipped end-to-end int8 policy, flies the SITL
//! over MAVLink/UDP through arming and offboard, and answers its first camera frame with the
//! same control as the host's build, bit for bit.
//!
//! Ignored by default: it needs the cross build (`cargo build --profile cross-check
//! --target aarch64-unknown-linux-gnu -p crossroom-firmware --features host,backbone --bin
//! crossroom-fw`, Debian's `gcc-aarch64-linux-gnu`) and `qemu-aarch64` (`qemu-user`);
//! `./run test` builds it and runs this test with `--ignored`.

use std::process::{Command, Stdio};
use std::time::Duration;

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::Start;
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

/// The SITL serving rc1:1 in lockstep on a thread and `fw` (a command line) answering one
/// frame with the shipped end-to-end fc; `crossroom-fw`'s summary line.
fn first_answer(fw: &[String]) -> String {
    let port = crossroom_tests::free_udp_port();
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
    let config = ServeConfig {
        stop: Some(stop.clone()),
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        // Emulated and unoptimised, one frame takes seconds.
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(120) },
        max_wall: Some(Duration::from_secs(180)),
        linger_after_end: Some(Duration::from_millis(200)),
        ..ServeConfig::default()
    };
    // Bound before the firmware starts.
    let mut server = Server::bind(sim, config).expect("bind");
    let room = crossroom_sitl::room::resolve_room("rc1:1", 0).expect("room");
    let served = std::thread::spawn(move || server.run(room, Start::TEST, 0));
    let policy = crossroom_tests::workspace().join("models/policy_e2e_fc.q8");
    let out = Command::new(&fw[0])
        .args(&fw[1..])
        .args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-frames", "1", "--max-wall-s", "170"])
        .arg("--policy")
        .arg(policy)
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .output()
        .expect("start crossroom-fw");
    stop.store(true, std::sync::atomic::Ordering::Relaxed);
    let stdout = String::from_utf8_lossy(&out.stdout).to_string();
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{fw:?} failed:\n{stdout}\n{stderr}");
    assert!(stderr.contains("Offboard -> Crossing"), "{fw:?} reached the crossing:\n{stderr}");
    assert!(stdout.contains("answered 1 "), "{fw:?} answered its frame:\n{stdout}");
    served.join().expect("server thread").expect("served");
    stdout
        .split("last control ")
        .nth(1)
        .map(|s| s.trim().to_string())
        .unwrap_or_else(|| panic!("no control in {stdout}"))
}

#[test]
#[ignore = "needs the aarch64 cross build and qemu-aarch64: `./run test` builds and runs it"]
fn the_aarch64_build_answers_its_first_frame_as_the_host_build() {
    let exe = std::env::current_exe().expect("test path");
    let target = exe.ancestors().nth(3).expect("target dir");
    let arm = target.join("aarch64-unknown-linux-gnu/cross-check/crossroom-fw");
    assert!(arm.exists(), "{} not built (see this file's header)", arm.display());
    let host = first_answer(&[crossroom_tests::fw_binary().display().to_string()]);
    let emulated = first_answer(&[
        "qemu-aarch64".to_string(),
        "-L".to_string(),
        "/usr/aarch64-linux-gnu".to_string(),
        arm.display().to_string(),
    ]);
    assert_eq!(emulated, host, "the aarch64 build's first control differs from the host's");
}
