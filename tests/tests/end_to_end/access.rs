//! Who may command the SITL's vehicle, tried as an attacker would on the same network:
//! a stranger's ARM (system 200) is dropped while a ground station's (system 255) is
//! obeyed; garbage and a stranger's frames sent to the API port during a lockstep flight
//! neither take the camera stream nor disturb the flight, which stays frame for frame the
//! in-process one; a flood of parameter-list requests is answered at most once a second;
//! a flood of garbage, strangers' frames and forged firmware frames from many ports leaves
//! the `crossroom-sitl serve` process serving its real firmware with flat memory.

use std::net::{SocketAddr, UdpSocket};
use std::process::{Command, Stdio};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::{Duration, Instant};

use crossroom_firmware::link::frame::{Endpoint, FrameParser, MAX_FRAME};
use crossroom_firmware::mavlink::dialects::common::{
    COMMAND_LONG_DATA, MavCmd, MavMessage, MavModeFlag, PARAM_REQUEST_LIST_DATA,
};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, ServeStats, Server};
use crossroom_sitl::sim::{Sim, SimConfig};

fn send(sock: &UdpSocket, to: SocketAddr, from: (u8, u8), m: &MavMessage) {
    let mut ep = Endpoint::new(from.0, from.1);
    let mut buf = [0u8; MAX_FRAME];
    let n = ep.encode(m, &mut buf).expect("encode");
    sock.send_to(&buf[..n], to).expect("send");
}

fn arm(target: u8) -> MavMessage {
    MavMessage::COMMAND_LONG(COMMAND_LONG_DATA {
        command: MavCmd::MAV_CMD_COMPONENT_ARM_DISARM,
        param1: 1.0,
        target_system: target,
        target_component: 1,
        ..Default::default()
    })
}

/// Everything `sock` receives for `wait`, and who sent the last datagram.
fn receive(sock: &UdpSocket, wait: Duration) -> (Vec<MavMessage>, Option<SocketAddr>) {
    sock.set_read_timeout(Some(Duration::from_millis(20))).expect("timeout");
    let (mut parser, mut out, mut buf, mut from) = (FrameParser::new(), Vec::new(), [0u8; 4096], None);
    let t0 = Instant::now();
    while t0.elapsed() < wait {
        if let Ok((n, f)) = sock.recv_from(&mut buf) {
            from = Some(f);
            parser.feed(&buf[..n], |r| out.extend(r.ok().map(|(_, m)| m)));
        }
    }
    (out, from)
}

fn armed(msgs: &[MavMessage]) -> Option<bool> {
    msgs.iter().rev().find_map(|m| match m {
        MavMessage::HEARTBEAT(h) => Some(h.base_mode.contains(MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED)),
        _ => None,
    })
}

/// The scripted firmware (`scripted-pilot`) flying over UDP to `port`, its summary piped.
fn scripted_pilot(port: u16) -> std::process::Child {
    Command::new(env!("CARGO_BIN_EXE_scripted-pilot"))
        .args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-wall-s", "240"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start scripted-pilot")
}

/// A real-time server whose ground-station stream goes to `gcs`; stopped by the flag.
fn realtime_server(gcs: &UdpSocket) -> (SocketAddr, Arc<AtomicBool>, std::thread::JoinHandle<ServeStats>) {
    let api: SocketAddr = ([127, 0, 0, 1], crossroom_tests::free_udp_port()).into();
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api,
        gcs: Some(gcs.local_addr().expect("addr")),
        clock: ClockMode::RealTime { latency: Duration::ZERO, loss: 0.0, seed: 0 },
        max_wall: Some(Duration::from_secs(60)),
        stop: Some(stop.clone()),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let h = std::thread::spawn(move || {
        server.run(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0).expect("serve").stats
    });
    (api, stop, h)
}

#[test]
fn a_strangers_commands_are_dropped_and_a_ground_stations_obeyed() {
    let gcs = UdpSocket::bind("127.0.0.1:0").expect("gcs socket");
    let (api, stop, server) = realtime_server(&gcs);
    let stranger = UdpSocket::bind("127.0.0.1:0").expect("stranger");
    // The stranger arms over the API port, as system 200 and as a forged firmware (1/50).
    send(&stranger, api, (200, 1), &arm(1));
    send(&stranger, api, (1, 50), &arm(1));
    let (seen, server_gcs) = receive(&gcs, Duration::from_millis(1300));
    assert_eq!(armed(&seen), Some(false), "the vehicle armed for a stranger");
    let told = |m: &MavMessage| matches!(m, MavMessage::STATUSTEXT(t) if t.text.to_str().is_ok_and(|s| s.contains("ignoring system 200")));
    assert!(seen.iter().any(told), "the ground station is told once");
    assert!(receive(&stranger, Duration::from_millis(100)).0.is_empty(), "the stranger got an answer");
    // The ground station (system 255) arms over its own link: the server's ground-station
    // socket, where its heartbeats come from.
    send(&gcs, server_gcs.expect("the server's heartbeats"), (255, 190), &arm(1));
    let (seen, _) = receive(&gcs, Duration::from_millis(1300));
    assert_eq!(armed(&seen), Some(true), "the ground station's ARM was not obeyed");
    stop.store(true, Ordering::Relaxed);
    let stats = server.join().expect("server thread");
    assert_eq!(stats.foreign, 2, "{stats:?}");
}

#[test]
fn a_flood_of_parameter_list_requests_is_answered_once_a_second() {
    let gcs = UdpSocket::bind("127.0.0.1:0").expect("gcs socket");
    let (_api, stop, server) = realtime_server(&gcs);
    let (_, peer) = receive(&gcs, Duration::from_millis(1100));
    let peer = peer.expect("the server's heartbeats");
    let req = MavMessage::PARAM_REQUEST_LIST(PARAM_REQUEST_LIST_DATA { target_system: 1, target_component: 1 });
    for _ in 0..100 {
        send(&gcs, peer, (255, 190), &req);
    }
    let values: Vec<u16> = receive(&gcs, Duration::from_millis(500))
        .0
        .iter()
        .filter_map(|m| if let MavMessage::PARAM_VALUE(p) = m { Some(p.param_count) } else { None })
        .collect();
    stop.store(true, Ordering::Relaxed);
    let stats = server.join().expect("server thread");
    // One list (param_count values) answers the whole flood.
    let one_list = values.first().map_or(0, |&c| usize::from(c));
    assert!(
        !values.is_empty() && values.len() <= one_list,
        "{} PARAM_VALUE for 100 requests in half a second (a list is {one_list})",
        values.len()
    );
    assert!(stats.rate_limited >= 98, "{stats:?}");
}

#[test]
fn garbage_and_strangers_on_the_api_port_do_not_take_the_camera_or_change_the_flight() {
    let room = RoomSet::Rc1.room(3).expect("room");
    let cam = CameraConfig::default();
    let reference = crossroom_tests::fly_in_process(room.clone(), Start::TEST, cam, 10_000).expect("in-process flight");
    let port = crossroom_tests::free_udp_port();
    let api: SocketAddr = ([127, 0, 0, 1], port).into();
    let sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api,
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(5) },
        linger_after_end: Some(Duration::from_millis(200)),
        max_wall: Some(Duration::from_secs(240)),
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let pilot = scripted_pilot(port);
    // The attacker, once the firmware is connected: garbage, a stranger's ARM, and the
    // firmware's own ids forged from another port, all through the flight.
    let done = Arc::new(AtomicBool::new(false));
    let attacker = {
        let done = done.clone();
        std::thread::spawn(move || {
            let s = UdpSocket::bind("127.0.0.1:0").expect("attacker");
            std::thread::sleep(Duration::from_secs(1));
            let mut k = 0u64;
            while !done.load(Ordering::Relaxed) {
                let _ = s.send_to(&[0xfd, 9, 0, 0, k as u8, 7, 7, 0, 0, 0, 1, 2, 3], api);
                send(&s, api, (200, 1), &arm(1));
                send(&s, api, (1, 191), &MavMessage::HEARTBEAT(Default::default()));
                k += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
            k
        })
    };
    let out = server.run(room, Start::TEST, 0).expect("serve");
    done.store(true, Ordering::Relaxed);
    let attacks = attacker.join().expect("attacker");
    let pilot_out = pilot.wait_with_output().expect("pilot exits");
    let summary = String::from_utf8_lossy(&pilot_out.stdout);
    assert!(pilot_out.status.success(), "{summary}");
    assert!(summary.contains("dropped 0") && summary.contains("ended true"), "{summary}");
    assert!(attacks > 10 && out.stats.foreign > attacks, "{attacks} rounds, {:?}", out.stats);
    assert_eq!(out.stats.lockstep_timeouts, 0, "the real pilot was served every frame: {:?}", out.stats);
    assert_eq!(out.trajectory.rows.len(), reference.rows.len());
    for (a, b) in out.trajectory.rows.iter().zip(&reference.rows) {
        assert_eq!(a.pose, b.pose, "frame {} differs from the undisturbed flight", a.frame);
    }
}

/// Resident memory of process `pid` in KiB (Linux `/proc`).
fn rss_kib(pid: u32) -> Option<u64> {
    let status = std::fs::read_to_string(format!("/proc/{pid}/status")).ok()?;
    status
        .lines()
        .find_map(|l| l.strip_prefix("VmRSS:"))
        .and_then(|v| v.trim().trim_end_matches("kB").trim().parse().ok())
}

/// Growth of the server's resident memory allowed between the flood's first half second and its
/// end: allocator noise, not a per-datagram leak (the flood sends hundreds of thousands).
const FLOOD_RSS_GROWTH_KIB: u64 = 4 * 1024;

#[test]
fn a_flood_from_many_ports_leaves_the_server_serving_its_firmware_with_flat_memory() {
    let port = crossroom_tests::free_udp_port();
    let api: SocketAddr = ([127, 0, 0, 1], port).into();
    let sitl = crossroom_tests::workspace_binary("crossroom-sitl");
    let mut server = Command::new(&sitl)
        .args(["serve", "--room", "rc1:3", "--api", &api.to_string(), "--no-gcs", "--linger-s", "0.2"])
        .args(["--lockstep-timeout-ms", "5000", "--max-wall-s", "240"])
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap_or_else(|e| panic!("start {}: {e}", sitl.display()));
    std::thread::sleep(Duration::from_millis(500));
    let pilot = scripted_pilot(port);
    let done = Arc::new(AtomicBool::new(false));
    let flood = {
        let done = done.clone();
        std::thread::spawn(move || {
            // Sixteen ports, so no single sender looks like one peer.
            let socks: Vec<UdpSocket> =
                (0..16).map(|_| UdpSocket::bind("127.0.0.1:0").expect("flood socket")).collect();
            std::thread::sleep(Duration::from_millis(200));
            let mut sent = 0u64;
            while !done.load(Ordering::Relaxed) {
                for (i, s) in socks.iter().enumerate() {
                    let k = sent as u8;
                    // A false start, a datagram as large as UDP carries, a stranger's ARM,
                    // the firmware's own ids, and a signed frame no key signed.
                    let _ = s.send_to(&[0xfd, 9, 0, 0, k, 7, 7, 0, 0, 0, 1, 2, 3], api);
                    if i == 0 && sent.is_multiple_of(64) {
                        let _ = s.send_to(&vec![0xfd; 65_507], api);
                    }
                    send(s, api, (k % 200 + 2, i as u8), &arm(1));
                    send(s, api, (1, 191), &MavMessage::HEARTBEAT(Default::default()));
                    let mut forged = [0u8; MAX_FRAME];
                    let n = Endpoint::new(1, 191).encode(&arm(1), &mut forged).expect("encode");
                    forged[2] |= 1;
                    let _ = s.send_to(&[&forged[..n], &[k; 13]].concat(), api);
                    sent += 5;
                }
                // Tens of thousands of datagrams a second: a flood for a drone's link (a
                // 921 600 baud telemetry radio carries under 100 kB/s), which the server
                // must drain while it serves its firmware.
                std::thread::sleep(Duration::from_millis(2));
            }
            sent
        })
    };
    // Memory once the flood is under way, then every 100 ms until the flight ends (about
    // 600 frames: 2–3 s on 2 cores).
    std::thread::sleep(Duration::from_millis(500));
    let pid = server.id();
    let first = rss_kib(pid).expect("the server's memory half a second into the flight");
    let mut peak = first;
    while server.try_wait().expect("poll the server").is_none() {
        if let Some(r) = rss_kib(pid) {
            peak = peak.max(r);
        }
        std::thread::sleep(Duration::from_millis(100));
    }
    done.store(true, Ordering::Relaxed);
    let sent = flood.join().expect("flood thread");
    let out = server.wait_with_output().expect("server exits");
    let summary = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{summary}{}", String::from_utf8_lossy(&out.stderr));
    let pilot_out = pilot.wait_with_output().expect("pilot exits");
    let flown = String::from_utf8_lossy(&pilot_out.stdout);
    assert!(pilot_out.status.success() && flown.contains("dropped 0") && flown.contains("ended true"), "{flown}");
    assert!(summary.contains("lockstep_timeouts 0 "), "the firmware was served every frame: {summary}");
    let foreign: u64 = summary
        .split_whitespace()
        .skip_while(|w| *w != "foreign")
        .nth(1)
        .and_then(|v| v.parse().ok())
        .expect("the summary counts foreign frames");
    eprintln!("flood: {sent} datagrams, {foreign} foreign frames; server resident memory {first} KiB, peak {peak} KiB");
    assert!(sent > 10_000 && foreign > sent / 5, "{sent} datagrams sent, {foreign} foreign frames counted: {summary}");
    assert!(
        peak <= first + FLOOD_RSS_GROWTH_KIB,
        "the server's memory grew from {first} KiB to {peak} KiB under {sent} datagrams"
    );
}
