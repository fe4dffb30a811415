//! MAVProxy (PyPI `MAVProxy`, a ground station and router drone engineers use) against the
//! SITL: as the ground station it names the ArduPilot profile's modes and flies it by name
//! (GUIDED, arm, takeoff, LAND) from the floor, showing the autopilot's STATUSTEXT; as the
//! router between the autopilot and `crossroom-fw` (`--out`, as on a drone where a router
//! sits on the companion computer) it carries the camera frames and setpoints, and as the
//! firmware's ground station (`crossroom-fw --gcs`) it shows the firmware's STATUSTEXT.
//!
//! Needs Python with MAVProxy: `./run test` installs it in `.venv`
//! (`tests/python/requirements-nodeps.txt`); set CROSSROOM_PYTHON to use another
//! interpreter.

use std::io::{BufRead, BufReader, Write};
use std::process::{Child, ChildStdin, Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{Receiver, channel};
use std::time::{Duration, Instant};

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

/// A MAVProxy process: its console lines arrive on a channel, commands go to its stdin.
struct MavProxy {
    child: Child,
    stdin: ChildStdin,
    lines: Receiver<String>,
    seen: Vec<String>,
}

impl MavProxy {
    fn start(args: &[String]) -> Self {
        static STARTED: AtomicUsize = AtomicUsize::new(0);
        let n = STARTED.fetch_add(1, Ordering::Relaxed);
        let state = std::env::temp_dir().join(format!("crossroom-mavproxy-{}-{n}", std::process::id()));
        let mut child = Command::new(crossroom_tests::python())
            .args(["-m", "MAVProxy.mavproxy", "--source-system=255"])
            .arg(format!("--state-basedir={}", state.display()))
            .args(args)
            .current_dir(std::env::temp_dir())
            .stdin(Stdio::piped())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("start MAVProxy (python -m MAVProxy.mavproxy)");
        let stdin = child.stdin.take().expect("stdin");
        let stdout = child.stdout.take().expect("stdout");
        let (tx, lines) = channel();
        std::thread::spawn(move || {
            for line in BufReader::new(stdout).lines().map_while(Result::ok) {
                if tx.send(line).is_err() {
                    break;
                }
            }
        });
        MavProxy { child, stdin, lines, seen: Vec::new() }
    }

    /// Wait for a console line containing `text`.
    fn expect(&mut self, text: &str, within: Duration) {
        self.wait_for(&format!("`{text}`"), |l| l.contains(text), within);
    }

    /// Wait for a console line with `word` as a whole word ("ARMED" is not "DISARMED").
    fn expect_word(&mut self, word: &str, within: Duration) {
        let has = |l: &str| l.split(|c: char| !c.is_ascii_alphanumeric()).any(|w| w == word);
        self.wait_for(&format!("the word `{word}`"), has, within);
    }

    fn wait_for(&mut self, what: &str, hit: impl Fn(&str) -> bool, within: Duration) {
        if self.seen.iter().any(|l| hit(l)) {
            return;
        }
        let end = Instant::now() + within;
        while let Some(left) = end.checked_duration_since(Instant::now()) {
            match self.lines.recv_timeout(left) {
                Ok(l) => {
                    let found = hit(&l);
                    self.seen.push(l);
                    if found {
                        return;
                    }
                }
                Err(_) => break,
            }
        }
        panic!("MAVProxy never printed {what}; it printed:\n{}", self.seen.join("\n"));
    }

    /// Type a console command.
    fn command(&mut self, cmd: &str) {
        self.seen.clear();
        writeln!(self.stdin, "{cmd}").expect("MAVProxy stdin");
        self.stdin.flush().expect("MAVProxy stdin");
    }
}

impl Drop for MavProxy {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

#[test]
fn mavproxy_names_the_ardupilot_modes_and_flies_the_vehicle_from_the_floor_by_name() {
    let gcs = crossroom_tests::free_udp_port();
    let stop = Arc::new(AtomicBool::new(false));
    let handle = crossroom_tests::serve_ardupilot_on_the_floor(gcs, stop.clone());
    let mut mp = MavProxy::start(&[format!("--master=udpin:127.0.0.1:{gcs}")]);
    let t = Duration::from_secs(20);
    mp.expect("Mode STABILIZE", t);
    mp.command("mode GUIDED");
    mp.expect("Mode GUIDED", t);
    mp.command("arm throttle");
    mp.expect_word("ARMED", t);
    mp.command("takeoff 1");
    mp.expect("NAV_TAKEOFF: ACCEPTED", t);
    mp.expect("AP: takeoff detected", t);
    std::thread::sleep(Duration::from_secs(2));
    mp.command("mode LAND");
    mp.expect("Mode LAND", t);
    mp.expect("AP: landed: disarmed", t);
    mp.expect_word("DISARMED", t);
    drop(mp);
    stop.store(true, Ordering::Relaxed);
    let served = handle.join().expect("server thread").expect("served");
    assert_eq!((served.stats.takeoffs, served.stats.landings), (1, 1), "{:?}", served.stats);
    let top = served.trajectory.rows.iter().map(|r| r.pose.position[2]).fold(f32::MIN, f32::max);
    assert!((top - 1.09).abs() < 0.12, "took off 1 m above its gear: top {top:.2} m");
}

#[test]
fn crossroom_fw_flies_through_mavproxy_as_the_router() {
    let (api, out) = (crossroom_tests::free_udp_port(), crossroom_tests::free_udp_port());
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], api).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(5) },
        max_wall: Some(Duration::from_secs(60)),
        stop: Some(stop.clone()),
        // MAVProxy speaks as a ground station (255) and forwards the firmware (1:191).
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let handle = std::thread::spawn(move || server.run(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0));
    let mut mp = MavProxy::start(&[format!("--master=udpout:127.0.0.1:{api}"), format!("--out=udpin:127.0.0.1:{out}")]);
    // A second MAVProxy as the ground station of the firmware's own messages (`--gcs`).
    let gcs = crossroom_tests::free_udp_port();
    let mut ground = MavProxy::start(&[format!("--master=udpin:127.0.0.1:{gcs}")]);
    mp.expect("online system 1", Duration::from_secs(20));
    let fw = Command::new(crossroom_tests::fw_binary())
        .args(["--link", &format!("udp:127.0.0.1:{out}"), "--max-frames", "30", "--max-wall-s", "40"])
        .args(["--gcs", &format!("127.0.0.1:{gcs}")])
        .arg("--policy")
        .arg(crossroom_tests::workspace().join("models/policy_e2e_fc.q8"))
        .output()
        .expect("crossroom-fw");
    let stdout = String::from_utf8_lossy(&fw.stdout);
    assert!(fw.status.success(), "crossroom-fw through MAVProxy:\n{stdout}\n{}", String::from_utf8_lossy(&fw.stderr));
    assert!(stdout.contains("answered 30 ") && stdout.contains("dropped 0 "), "{stdout}");
    // MAVProxy saw the firmware arm the vehicle and take it into OFFBOARD.
    mp.expect_word("ARMED", Duration::from_secs(5));
    mp.expect("Mode OFFBOARD", Duration::from_secs(5));
    // The firmware's STATUSTEXT, as MAVProxy shows it.
    ground.expect("AP: fw: Crossing", Duration::from_secs(5));
    drop((mp, ground));
    stop.store(true, Ordering::Relaxed);
    let served = handle.join().expect("server thread").expect("served");
    assert!(served.stats.answers >= 29, "{:?}", served.stats);
}
