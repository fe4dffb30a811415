//! Interoperability with a real MAVLink peer: pymavlink, as a ground station on the GCS
//! port, sees HEARTBEAT and LOCAL_POSITION_NED, reads parameters, arms, switches to
//! OFFBOARD, streams velocity setpoints and sees the vehicle move forward, up and yaw; a bad
//! setpoint is refused and the failsafe holds when the stream stops
//! (`tests/python/gcs_interop.py`). As a ground station for the ArduPilot profile it names
//! Copter's modes, is refused arming in LAND, takes off from the floor, and lands
//! (`tests/python/ardupilot_interop.py`).
//!
//! Needs Python with pymavlink: `./run test` creates `.venv` from
//! `tests/python/requirements.txt`; set CROSSROOM_PYTHON to use another interpreter.

use std::path::PathBuf;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, ServeError, ServeOutcome, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

fn workspace() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("..")
}

use crossroom_tests::python;

/// Run the pymavlink script `script` (in tests/python) with `args` against the server on
/// `handle`; stop the server once the script is done and return what it served. The
/// script must exit 0 and print "OK all".
fn run_peer(
    script: &str,
    args: &[String],
    stop: &AtomicBool,
    handle: std::thread::JoinHandle<Result<ServeOutcome, ServeError>>,
) -> ServeOutcome {
    let out = Command::new(python())
        .arg(workspace().join("tests/python").join(script))
        .args(args)
        .output()
        .expect("run the pymavlink script");
    stop.store(true, Ordering::Relaxed);
    let served = handle.join().expect("server thread").expect("server ran");
    let stdout = String::from_utf8_lossy(&out.stdout);
    let stderr = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "pymavlink checks ({script}) failed:\n{stdout}\n{stderr}");
    assert!(stdout.lines().any(|l| l == "OK all"), "{stdout}");
    served
}

#[test]
fn pymavlink_ground_station_flies_the_sitl() {
    let (api, gcs) = (crossroom_tests::free_udp_port(), crossroom_tests::free_udp_port());
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], api).into(),
        gcs: Some(([127, 0, 0, 1], gcs).into()),
        clock: ClockMode::RealTime { latency: Duration::ZERO, loss: 0.0, seed: 0 },
        max_wall: Some(Duration::from_secs(90)),
        stop: Some(stop.clone()),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let handle = std::thread::spawn(move || server.run(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0));
    let served = run_peer("gcs_interop.py", &[gcs.to_string()], &stop, handle);
    assert!(
        served.stats.setpoints > 50 && served.stats.setpoints_refused >= 1 && served.stats.failsafes == 1,
        "{:?}",
        served.stats
    );
}

#[test]
fn a_signed_sitl_obeys_only_frames_signed_with_its_key_by_pymavlink() {
    let key: [u8; 32] = core::array::from_fn(|i| (i as u8).wrapping_mul(37).wrapping_add(11));
    let gcs = crossroom_tests::free_udp_port();
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], crossroom_tests::free_udp_port()).into(),
        gcs: Some(([127, 0, 0, 1], gcs).into()),
        clock: ClockMode::RealTime { latency: Duration::ZERO, loss: 0.0, seed: 0 },
        max_wall: Some(Duration::from_secs(60)),
        stop: Some(stop.clone()),
        signing_key: Some(key),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let handle = std::thread::spawn(move || server.run(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0));
    let hex: String = key.iter().map(|b| format!("{b:02x}")).collect();
    let served = run_peer("signing_interop.py", &[gcs.to_string(), hex], &stop, handle);
    // The two refused ARMs (another key, unsigned) were counted as such.
    assert!(served.stats.bad_signature >= 2, "{:?}", served.stats);
}

#[test]
fn pymavlink_flies_the_ardupilot_profile_from_the_floor_by_copters_rules() {
    let gcs = crossroom_tests::free_udp_port();
    let stop = Arc::new(AtomicBool::new(false));
    let handle = crossroom_tests::serve_ardupilot_on_the_floor(gcs, stop.clone());
    let served = run_peer("ardupilot_interop.py", &[gcs.to_string()], &stop, handle);
    assert_eq!((served.stats.takeoffs, served.stats.landings), (1, 1), "{:?}", served.stats);
    let last = served.trajectory.rows.last().expect("rows");
    assert!((last.pose.position[2] - 0.09).abs() < 1e-3, "ends on the floor: {:?}", last.pose);
}
