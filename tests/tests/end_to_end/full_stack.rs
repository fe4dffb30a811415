//! The full stack across two processes: `crossroom-fw` (tract MobileNetV2 → int8 lstm →
//! pilot) flies the SITL over MAVLink/UDP in lockstep. The policy here is a quantised
//! untrained lstm calibrated on real backbone features of rendered frames: this checks the
//! plumbing (frames in, features, policy, setpoints out, every frame answered), not skill.

use crossroom_firmware::policy::PolicyInput;
use std::process::Command;
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use crossroom_firmware::backbone::{Backbone, FEATURES};
use crossroom_firmware::policy::blob::Arch;
use crossroom_firmware::policy::float::{FloatDense, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, ServeOutcome, Server};
use crossroom_sitl::sim::{Sim, SimConfig};
use crossroom_sitl::vehicle::Control;

fn weights(n: usize, scale: f32, seed: usize) -> Vec<f32> {
    (0..n).map(|i| (((i + seed) * 2654435761usize % 1000) as f32 / 500.0 - 1.0) * scale).collect()
}

#[test]
fn crossroom_fw_flies_the_sitl_over_udp() {
    let cam = CameraConfig::default();
    // Calibration: backbone features of frames the drone sees along the room.
    let backbone = Backbone::load(&crossroom_tests::workspace().join("models/mobilenet_v2_features.onnx"), 160, 120)
        .expect("backbone");
    let mut sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim");
    let mut obs = sim.reset(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0).expect("reset");
    let mut frames = Vec::new();
    for _ in 0..12 {
        let img = &obs.rgb[0];
        frames.push(backbone.run(&img.data, img.width as usize, img.height as usize).expect("features").features);
        obs = sim.step(Control { vx: 0.5, ..Control::default() }).expect("step");
    }
    let h = 32;
    let net = FloatPolicy {
        arch: Arch::Lstm,
        input: PolicyInput::POOLED,
        encoder: None,
        layers: vec![
            FloatLayer::Lstm(FloatLstm {
                inputs: FEATURES,
                hidden: h,
                wx: weights(4 * h * FEATURES, 0.03, 1),
                wh: weights(4 * h * h, 0.1, 2),
                b: weights(4 * h, 0.1, 3),
            }),
            FloatLayer::Dense(FloatDense {
                inputs: h,
                outputs: 6,
                w: weights(6 * h, 0.2, 4),
                b: vec![0.3, 0.0, 0.0, 0.0, 0.0, 0.0],
                relu: false,
            }),
        ],
    };
    let blob = net.quantize(&[frames]).expect("quantize");
    let (out, served) =
        fly_25_frames(&blob, 0, &crossroom_tests::workspace().join("models/mobilenet_v2_features.onnx"), Keys::None);
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{stdout}\n{}", String::from_utf8_lossy(&out.stderr));
    assert!(stdout.contains("answered 25") && stdout.contains("failures 0"), "{stdout}");
    assert!(served.stats.answers >= 24 && served.stats.lockstep_timeouts == 0, "{:?}", served.stats);
    assert!(served.trajectory.rows.len() >= 24);
    // The policy's bias asks for forward flight: the vehicle moved down the room.
    assert!(served.trajectory.max_y() > -15.9, "max y {}", served.trajectory.max_y());
}

#[test]
fn crossroom_fw_flies_an_end_to_end_policy_without_a_backbone() {
    use crossroom_firmware::policy::float::{FloatConv, FloatEncoder};
    let cam = CameraConfig::default();
    let (iw, ih) = (128, 72);
    // The paper's encoder with fixed pseudo-random weights and an fc head whose bias asks
    // for forward flight; calibrated on frames the camera sees.
    let convs = [(3, 12, 5), (12, 24, 5), (24, 48, 5), (48, 64, 3)]
        .iter()
        .enumerate()
        .map(|(k, &(i, o, ks))| FloatConv {
            in_channels: i,
            out_channels: o,
            kernel: ks,
            w: weights(o * i * ks * ks, 1.0 / ((i * ks * ks) as f32).sqrt(), 10 + k),
            b: vec![0.05; o],
        })
        .collect();
    let encoder = FloatEncoder { width: iw, height: ih, convs };
    let f = encoder.output_len();
    let mut head_bias = vec![0.0; 6];
    head_bias[0] = 0.6;
    let net = FloatPolicy {
        arch: Arch::Fc,
        input: PolicyInput::Rgb { width: iw as u16, height: ih as u16 },
        encoder: Some(encoder),
        layers: vec![
            FloatLayer::Dense(FloatDense {
                inputs: f,
                outputs: 16,
                w: weights(16 * f, 0.02, 3),
                b: vec![0.0; 16],
                relu: true,
            }),
            FloatLayer::Dense(FloatDense {
                inputs: 16,
                outputs: 6,
                w: weights(6 * 16, 0.05, 4),
                b: head_bias,
                relu: false,
            }),
        ],
    };
    let mut sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim");
    let mut obs = sim.reset(RoomSet::Rc1.room(2).expect("room"), Start::TEST, 0).expect("reset");
    let mut frames = Vec::new();
    for _ in 0..6 {
        let img = &obs.rgb[0];
        let small =
            crossroom_firmware::backbone::resize_rgb(&img.data, img.width as usize, img.height as usize, iw, ih)
                .expect("resize");
        frames.push(FloatEncoder::image_input(&small, iw, ih));
        obs = sim.step(Control { vx: 0.5, ..Control::default() }).expect("step");
    }
    let blob = net.quantize(&[frames]).expect("quantize");
    // No backbone file: an end-to-end policy must not need one. The link is signed (MAVLink
    // 2 signing, both ends holding the key).
    let no_backbone = std::path::Path::new("/nonexistent/backbone.onnx");
    let (out, served) = fly_25_frames(&blob, 2, no_backbone, Keys::Both(SIGNING_KEY));
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{stdout}\n{stderr}");
    assert!(stderr.contains("end to end on 128x72 RGB"), "{stderr}");
    assert!(stdout.contains("answered 25") && stdout.contains("failures 0"), "{stdout}");
    assert!(served.stats.answers >= 24 && served.stats.lockstep_timeouts == 0, "{:?}", served.stats);
    assert!(served.trajectory.max_y() > -15.9, "max y {}", served.trajectory.max_y());
    assert_eq!(served.stats.bad_signature, 0, "{:?}", served.stats);
    // The firmware without the key is refused: no frame of the signed SITL reaches it, and
    // none of its frames moves the vehicle.
    let (out, served) = fly_25_frames(&blob, 2, no_backbone, Keys::SitlOnly(SIGNING_KEY));
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(!out.status.success() && stdout.contains("answered 0"), "{stdout}");
    assert!(served.stats.answers == 0 && served.stats.bad_signature > 0, "{:?}", served.stats);
}

/// A MAVLink 2 signing key of the tests.
const SIGNING_KEY: [u8; 32] = [0x5a; 32];

/// Who holds a signing key.
enum Keys {
    None,
    Both([u8; 32]),
    SitlOnly([u8; 32]),
}

/// Serve `room` of RC1 in lockstep and fly it with `crossroom-fw` on `blob` for 25 frames,
/// with `backbone` passed as its backbone; returns the firmware's output and what was served.
fn fly_25_frames(
    blob: &[u8],
    room: usize,
    backbone: &std::path::Path,
    keys: Keys,
) -> (std::process::Output, ServeOutcome) {
    let dir = std::env::temp_dir().join(format!("crossroom-fullstack-{}-{room}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let policy = dir.join("policy.q8");
    std::fs::write(&policy, blob).expect("write blob");
    let port = crossroom_tests::free_udp_port();
    let stop = Arc::new(AtomicBool::new(false));
    let sim = Sim::new(SimConfig { camera: Some(CameraConfig::default()), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(5) },
        max_wall: Some(Duration::from_secs(120)),
        stop: Some(stop.clone()),
        signing_key: match keys {
            Keys::None => None,
            Keys::Both(k) | Keys::SitlOnly(k) => Some(k),
        },
        ..ServeConfig::default()
    };
    let mut server = Server::bind(sim, config).expect("bind");
    let handle = std::thread::spawn(move || server.run(RoomSet::Rc1.room(room).expect("room"), Start::TEST, 0));
    let mut fw = Command::new(crossroom_tests::fw_binary());
    if let Keys::Both(k) = keys {
        let file = dir.join("signing.key");
        std::fs::write(&file, k.iter().map(|b| format!("{b:02x}")).collect::<String>()).expect("key file");
        fw.arg("--signing-key").arg(file);
    }
    // Refused, it would wait for frames that never come: a short wall limit.
    let wall = if matches!(keys, Keys::SitlOnly(_)) { "4" } else { "100" };
    let out = fw
        .args(["--link", &format!("udp:127.0.0.1:{port}"), "--max-frames", "25", "--max-wall-s", wall])
        .arg("--policy")
        .arg(&policy)
        .arg("--backbone")
        .arg(backbone)
        .output()
        .expect("run crossroom-fw");
    stop.store(true, Ordering::Relaxed);
    let served = handle.join().expect("server").expect("served");
    std::fs::remove_dir_all(&dir).ok();
    (out, served)
}

#[test]
fn crossroom_fw_refuses_bad_policies_with_a_clear_error() {
    let dir = std::env::temp_dir().join(format!("crossroom-fw-bad-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let garbage = dir.join("garbage.q8");
    std::fs::write(&garbage, b"CRQ8 but not really a policy blob").expect("write");
    for (policy, says) in [
        (std::path::PathBuf::from("/dev/zero"), "larger than"),
        (garbage, "policy blob"),
        (dir.join("missing.q8"), "No such file"),
    ] {
        let out = Command::new(crossroom_tests::fw_binary())
            .args(["--link", "udp:127.0.0.1:9", "--max-wall-s", "5"])
            .arg("--policy")
            .arg(&policy)
            .output()
            .expect("run crossroom-fw");
        let err = String::from_utf8_lossy(&out.stderr);
        assert!(!out.status.success() && err.contains(says), "{}: {err}", policy.display());
    }
    let _ = std::fs::remove_dir_all(&dir);
}
