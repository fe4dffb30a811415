//! The companion computer's camera through GStreamer: the SITL streams its camera as RTP raw
//! video (`serve --video-out udp:…`, an appsrc pipeline) and `crossroom-fw --camera gst:…`
//! flies the shipped RC1 int8 LSTM (`models/policy_rc1_lstm.q8`, the backbone policy) on
//! those frames across an RC1 room, frame for frame as the in-process evaluation does; a
//! replay of recorded frames through `multifilesrc` gives the in-process controls bit for bit.

use std::time::{Duration, Instant};

use crossroom_firmware::camera::Camera;
use crossroom_firmware::camera::gst::{GstCamera, GstCameraConfig};
use crossroom_firmware::frame_policy::{Frame, FramePolicy, Int8Net};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::server::{ClockMode, ServeConfig, Server};
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig};
use crossroom_sitl::vehicle::Control;
use crossroom_sitl::video::{VideoOut, rtp_raw_receiver};
use crossroom_tools::eval::{EvalOptions, StudentModel, eval_in_process};

/// The RC1 lstm crosses it in process (as in `shipped_policy.rs`).
const ROOM: &str = "rc1:1";

#[test]
fn the_rc1_lstm_crosses_on_frames_from_a_gstreamer_pipeline_as_in_process() {
    let models = crossroom_tests::workspace().join("models");
    let (port, video_port) = (crossroom_tests::free_udp_port(), crossroom_tests::free_udp_port());
    let cam = CameraConfig::default();
    let sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim");
    let config = ServeConfig {
        api: ([127, 0, 0, 1], port).into(),
        gcs: None,
        clock: ClockMode::Lockstep { timeout: Duration::from_secs(10) },
        linger_after_end: Some(Duration::from_millis(300)),
        max_wall: Some(Duration::from_secs(300)),
        ..ServeConfig::default()
    };
    let video = VideoOut::open(&format!("udp:127.0.0.1:{video_port}"), sim.config().camera_hz).expect("video out");
    let receiver = video.receiver(cam.width, cam.height).expect("a udp stream has a receiver");
    assert_eq!(receiver, rtp_raw_receiver(video_port, cam.width, cam.height));
    let mut server = Server::bind(sim, config).expect("bind").with_frame_sink(Box::new(video));
    let fw = crossroom_tests::shipped_fw("policy_rc1_lstm.q8", port, 300)
        .arg("--camera")
        .arg(format!("gst:{receiver}"))
        .spawn()
        .expect("start crossroom-fw");
    let room = crossroom_sitl::room::resolve_room(ROOM, 0).expect("room");
    let served = server.run(room, Start::TEST, 0);
    drop(server); // the stream ends with the flight
    let out = fw.wait_with_output().expect("crossroom-fw");
    let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let served = served.unwrap_or_else(|e| panic!("served: {e}\n{stderr}"));
    assert!(out.status.success(), "crossroom-fw failed:\n{stderr}");
    assert!(stdout.contains("camera live: arrived"), "the camera's counts are reported:\n{stdout}");
    let t = &served.trajectory;
    assert_eq!(t.outcome(), FlightStatus::Crossed, "max y {}\n{stderr}", t.max_y());
    assert_eq!(served.stats.lockstep_timeouts, 0, "every streamed frame answered: {:?}\n{stderr}", served.stats);

    let backbone = models.join("mobilenet_v2_features.onnx");
    let mut opts = EvalOptions::new(vec![ROOM.to_string()], backbone);
    opts.workers = 1;
    let model = StudentModel::load(&models.join("policy_rc1_lstm.q8")).expect("blob");
    let local = eval_in_process(&model, &opts, &|_| {}).expect("in-process flight").remove(0);
    assert_eq!(local.trajectory.rows.len(), t.rows.len(), "same number of frames");
    for (a, b) in local.trajectory.rows.iter().zip(&t.rows) {
        assert_eq!((a.pose, a.control), (b.pose, b.control), "frame {} differs from the in-process flight", a.frame);
    }
}

#[test]
fn a_replay_through_multifilesrc_gives_the_in_process_controls_bit_for_bit() {
    let models = crossroom_tests::workspace().join("models");
    let dir = tempfile::tempdir().expect("tempdir");
    let cam = CameraConfig::default();
    let mut sim = Sim::new(SimConfig { camera: Some(cam), ..SimConfig::default() }).expect("sim");
    let mut obs = sim.reset(RoomSet::Rc1.room(0).expect("room"), Start::TEST, 0).expect("reset");
    let mut frames = Vec::new();
    for i in 0..12 {
        obs.rgb[0].save_png(&dir.path().join(format!("frame_{i:05}.png"))).expect("png");
        frames.push(obs.rgb[0].data.clone());
        obs = sim.step(Control { vx: 0.6, yaw_rate: 0.2, ..Control::default() }).expect("step");
    }
    let blob = std::fs::read(models.join("policy_rc1_lstm.q8")).expect("blob");
    let backbone = models.join("mobilenet_v2_features.onnx");
    let size = (cam.width as usize, cam.height as usize);
    let mut direct = FramePolicy::new(Int8Net::load(&blob).expect("load"), &backbone, size).expect("policy");
    let mut replayed = FramePolicy::new(Int8Net::load(&blob).expect("load"), &backbone, size).expect("policy");
    let pipeline = format!(
        "multifilesrc location={}/frame_%05d.png stop-index=11 caps=image/png,framerate=10/1 ! pngdec",
        dir.path().display()
    );
    let mut camera = GstCamera::open(&pipeline, GstCameraConfig::default()).expect("replay");
    let (mut k, t0) = (0, Instant::now());
    loop {
        assert!(t0.elapsed() < Duration::from_secs(60), "the replay did not end");
        match camera.next_frame() {
            Ok(Some(f)) => {
                assert_eq!(f.rgb, &frames[k][..], "frame {k} replayed byte for byte");
                let frame = |rgb| Frame { rgb, width: size.0, height: size.1, depth: None };
                let a = direct.control(&frame(&frames[k])).expect("control");
                let b = replayed.control(&frame(f.rgb)).expect("control");
                assert_eq!(a.map(f32::to_bits), b.map(f32::to_bits), "frame {k}");
                k += 1;
            }
            Ok(None) => {}
            Err(e) => {
                assert_eq!(e, crossroom_firmware::camera::CameraError::Ended);
                break;
            }
        }
    }
    assert_eq!(k, frames.len(), "every recorded frame replayed");
}
