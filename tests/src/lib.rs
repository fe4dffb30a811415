//! crossroom end-to-end test support: a scripted controller that flies from camera frames,
//! flown either in process (sitl as a library) or across processes over MAVLink/UDP with the
//! firmware's link code (`scripted-pilot`), so the two can be compared bit for bit.

use std::time::{Duration, Instant};

use crossroom_firmware::host::StdClock;
use crossroom_firmware::link::Link;
use crossroom_firmware::pilot::{PilotConfig, PilotState};
use crossroom_firmware::runner::Runner;
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{Room, RoomSet, Start};
use crossroom_sitl::server::{Autopilot, ClockMode, ServeConfig, ServeError, ServeOutcome, Server};
use crossroom_sitl::sim::{LandingGear, Sim, SimConfig, SimError, Trajectory, TrajectoryRow};
use crossroom_sitl::vehicle::Control;

/// The workspace root (for `models/`).
pub fn workspace() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// The workspace binary `name` built beside the running test (by `cargo test --workspace`).
pub fn workspace_binary(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().expect("test path");
    let dir = exe.parent().and_then(std::path::Path::parent).expect("target dir");
    let bin = dir.join(name);
    assert!(bin.exists(), "{} not built: run the workspace tests (cargo test --workspace)", bin.display());
    bin
}

/// The `crossroom-fw` binary built beside the running test.
pub fn fw_binary() -> std::path::PathBuf {
    workspace_binary("crossroom-fw")
}

/// `crossroom-fw` flying the shipped int8 blob `models/POLICY` (the backbone beside it, for
/// a feature policy) against an autopilot on loopback `port` for at most `max_wall_s`, its
/// output piped; add arguments, then spawn.
pub fn shipped_fw(policy: &str, port: u16, max_wall_s: u32) -> std::process::Command {
    let models = workspace().join("models");
    let mut c = std::process::Command::new(fw_binary());
    c.args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-wall-s", &max_wall_s.to_string()])
        .arg("--policy")
        .arg(models.join(policy))
        .arg("--backbone")
        .arg(models.join("mobilenet_v2_features.onnx"))
        .stdout(std::process::Stdio::piped())
        .stderr(std::process::Stdio::piped());
    c
}

/// A UDP port on loopback that was free a moment ago (for test servers).
pub fn free_udp_port() -> u16 {
    std::net::UdpSocket::bind("127.0.0.1:0").and_then(|s| s.local_addr()).map(|a| a.port()).expect("a free UDP port")
}

/// Python with the test peers (pymavlink, MAVProxy): `$CROSSROOM_PYTHON`, else the `.venv`
/// that `./run test` creates from `tests/python/requirements*.txt`.
pub fn python() -> std::path::PathBuf {
    if let Some(p) = std::env::var_os("CROSSROOM_PYTHON") {
        return p.into();
    }
    let venv = workspace().join(".venv/bin/python");
    assert!(
        venv.exists(),
        "no Python with pymavlink and MAVProxy: run `./run test` (it creates .venv) or set CROSSROOM_PYTHON"
    );
    venv
}

/// The SITL emulating ArduPilot Copter for a ground station on loopback port `gcs`: the
/// vehicle standing on its landing gear (rc1:0), real time, served on a thread until the
/// flight has ended (5 s linger), 90 s pass, or `stop` is set.
pub fn serve_ardupilot_on_the_floor(
    gcs: u16,
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
) -> std::thread::JoinHandle<Result<ServeOutcome, ServeError>> {
    let sim = Sim::new(SimConfig {
        camera: Some(CameraConfig::default()),
        landing_gear: Some(LandingGear::default()),
        ..SimConfig::default()
    })
    .expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], free_udp_port()).into(),
        gcs: Some(([127, 0, 0, 1], gcs).into()),
        clock: ClockMode::RealTime { latency: Duration::ZERO, loss: 0.0, seed: 0 },
        max_wall: Some(Duration::from_secs(90)),
        linger_after_end: Some(Duration::from_secs(5)),
        stop: Some(stop),
        autopilot: Autopilot::ArduPilot,
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let on_floor = Start { z: 0.0, ..Start::TEST };
    std::thread::spawn(move || server.run(RoomSet::Rc1.room(0).expect("room"), on_floor, 0))
}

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
        rows.push(TrajectoryRow::of(&obs, c));
        obs = sim.step(c)?;
    }
    rows.push(TrajectoryRow::of(&obs, Control::default()));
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
    /// Sum over answered frames of the time from the frame's last chunk parsed (the policy
    /// call) to its setpoint handed to the link (µs).
    pub answer_us_sum: u64,
    /// Largest such time (µs).
    pub answer_us_max: u64,
}

/// Fly the SITL over `link` with [`scripted_control`] through the firmware's main loop
/// (`Runner`: link parsing, camera reassembly, the pilot's arming/offboard/failsafe state
/// machine, setpoints stamped with the frame's time). The pilot's rate limit is opened up so
/// setpoints carry the controller's output exactly. Stops when the pilot is done, after
/// `max_frames` answers, or after `max_wall`.
pub fn fly_over_link(link: &mut dyn Link, max_frames: u64, max_wall: Duration) -> PilotReport {
    let clock = StdClock::default();
    let cfg = PilotConfig { max_step: 2.0, ..PilotConfig::default() };
    let mut runner: Box<Runner<FRAME_CAP>> = Box::new(Runner::new(1, cfg));
    let mut report = PilotReport::default();
    let t0 = Instant::now();
    let mut k = 0u64;
    while t0.elapsed() < max_wall && runner.pilot().state() != PilotState::Done && k < max_frames {
        let mut answered_at = None;
        let r = runner.poll(link, &clock, |f| {
            answered_at = Some(Instant::now());
            let c = scripted_control(f.rgb, f.width as usize, k);
            k += 1;
            c.to_array()
        });
        if r.is_err() {
            break;
        }
        if let Some(t) = answered_at {
            let us = t.elapsed().as_micros() as u64;
            report.answer_us_sum += us;
            report.answer_us_max = report.answer_us_max.max(us);
        }
    }
    let c = runner.camera_counts();
    let s = runner.link_stats();
    report.frames = c.completed;
    report.dropped = c.dropped();
    report.answers = k as u32;
    report.bad_frames = s.bad_crc + s.unknown_message + s.malformed + s.unsupported_flags;
    report.flight_ended = runner.pilot().state() == PilotState::Done;
    report
}
