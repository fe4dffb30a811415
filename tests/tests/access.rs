//! Who may command the SITL's vehicle, tried as an attacker would on the same network:
//! a stranger's ARM (system 200) is dropped while a ground station's (system 255) is
//! obeyed; garbage and a stranger's frames sent to the API port during a lockstep flight
//! neither take the camera stream nor disturb the flight, which stays frame for frame the
//! in-process one; a flood of parameter-list requests is answered at most once a second.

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
    let values =
        receive(&gcs, Duration::from_millis(500)).0.iter().filter(|m| matches!(m, MavMessage::PARAM_VALUE(_))).count();
    stop.store(true, Ordering::Relaxed);
    let stats = server.join().expect("server thread");
    assert!((1..=10).contains(&values), "{values} PARAM_VALUE for 100 requests in half a second");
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
    let pilot = Command::new(env!("CARGO_BIN_EXE_scripted-pilot"))
        .args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-wall-s", "240"])
        .stdout(Stdio::piped())
        .spawn()
        .expect("start scripted-pilot");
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
