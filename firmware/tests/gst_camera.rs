//! The GStreamer camera (feature `gstreamer`) on real pipelines: what it delivers, how it
//! crops, how it ends and fails; and `videotestsrc` driving the firmware's main loop with a
//! scripted PX4 autopilot on an in-memory link (no SITL), holding when the pipeline stops.

use std::cell::Cell;
use std::time::{Duration, Instant};

use crossroom_firmware::camera::gst::{GstCamera, GstCameraConfig, GstOpenError};
use crossroom_firmware::camera::{Camera, CameraError, CameraFrame, FovCrop};
use crossroom_firmware::link::frame::{Endpoint, FrameParser, MAX_FRAME};
use crossroom_firmware::link::messages::PX4_OFFBOARD_CUSTOM_MODE;
use crossroom_firmware::link::{Clock, MemoryLink};
use crossroom_firmware::mavlink::dialects::common::{
    ATTITUDE_DATA, COMMAND_ACK_DATA, EXTENDED_SYS_STATE_DATA, HEARTBEAT_DATA, MavAutopilot, MavLandedState, MavMessage,
    MavModeFlag, MavResult,
};
use crossroom_firmware::pilot::{HoldReason, PilotConfig, PilotState};
use crossroom_firmware::runner::Runner;

/// `n` solid frames of `w × h` in `colour` (0xAARRGGBB), as fast as they are taken.
fn solid(n: u32, w: u32, h: u32, colour: u32) -> String {
    format!(
        "videotestsrc num-buffers={n} pattern=solid-color foreground-color={colour} ! video/x-raw,width={w},height={h}"
    )
}

/// Frames until the stream ends (at most 10 s).
fn all_frames(cam: &mut GstCamera) -> (Vec<(u16, u16, Vec<u8>)>, CameraError) {
    let (mut frames, t0) = (Vec::new(), Instant::now());
    while t0.elapsed() < Duration::from_secs(10) {
        match cam.next_frame() {
            Ok(Some(f)) => frames.push((f.width, f.height, f.rgb.to_vec())),
            Ok(None) => {}
            Err(e) => return (frames, e),
        }
    }
    panic!("the stream did not end in 10 s");
}

#[test]
fn a_file_like_source_delivers_every_frame_as_rgb_then_ends() {
    // An odd width: GStreamer pads each RGB row to 4 bytes; the frame handed over is packed.
    let mut cam = GstCamera::open(&solid(7, 161, 20, 0xff10c020), GstCameraConfig::default()).expect("pipeline");
    assert!(!cam.is_live());
    let (frames, end) = all_frames(&mut cam);
    assert_eq!(end, CameraError::Ended);
    assert_eq!(frames.len(), 7, "every frame of a non-live source");
    for (w, h, rgb) in &frames {
        assert_eq!((*w, *h, rgb.len()), (161, 20, 161 * 20 * 3));
        assert!(rgb.chunks_exact(3).all(|p| p == [0x10, 0xc0, 0x20]), "packed RGB in the colour asked for");
    }
    let c = cam.counts();
    assert_eq!((c.arrived, c.delivered, c.late, c.bad, c.replaced()), (7, 7, 0, 0, 0));
    assert_eq!(cam.next_frame().map(|f| f.is_some()), Err(CameraError::Ended), "the end is final");
}

#[test]
fn a_wide_camera_is_cropped_to_the_trained_view() {
    // Left half red, right half blue would need a pattern; a centred crop of a solid frame
    // is checked by its size, its content by the colour.
    let crop = FovCrop::new(110.0, 80.0, (4, 3)).expect("angles");
    let want = crop.rect(640, 480).expect("fits");
    let config = GstCameraConfig { crop: Some(crop), ..GstCameraConfig::default() };
    let mut cam = GstCamera::open(&solid(2, 640, 480, 0xff0000ff), config).expect("pipeline");
    let (frames, _) = all_frames(&mut cam);
    assert_eq!(frames.len(), 2);
    let (w, h, rgb) = &frames[0];
    assert_eq!((*w as usize, *h as usize), (want.width, want.height));
    assert!(want.width < 640 && want.height < 480, "{want:?}");
    assert!(rgb.chunks_exact(3).all(|p| p == [0, 0, 0xff]));
    // A 16:9 camera at the trained angle cannot show the 4:3 view: a clear error per frame.
    let config = GstCameraConfig { crop: Some(FovCrop::new(80.0, 80.0, (4, 3)).expect("angles")), ..config };
    let mut cam = GstCamera::open(&solid(1, 1280, 720, 0xff0000ff), config).expect("pipeline");
    let t0 = Instant::now();
    let e = loop {
        match cam.next_frame() {
            Ok(None) if t0.elapsed() < Duration::from_secs(10) => continue,
            other => break other.map(|f| f.map(|f| f.width)),
        }
    };
    assert_eq!(e, Err(CameraError::FieldOfView));
    assert_eq!(cam.counts().bad, 1);
}

#[test]
fn bad_pipelines_are_refused_with_gstreamer_s_reason() {
    let e = GstCamera::open("no_such_element_here", GstCameraConfig::default()).err().expect("refused");
    assert!(matches!(e, GstOpenError::Parse { .. }), "{e}");
    assert!(e.to_string().contains("no_such_element_here"), "{e}");
    // A pipeline that already ends in a sink cannot feed the camera.
    let e = GstCamera::open("videotestsrc ! fakesink", GstCameraConfig::default()).err().expect("refused");
    assert!(e.to_string().contains("fakesink"), "{e}");
    // Audio is not video.
    let e = GstCamera::open("audiotestsrc num-buffers=3", GstCameraConfig::default());
    if let Ok(mut cam) = e {
        let (frames, end) = all_frames(&mut cam);
        assert!(frames.is_empty());
        assert_eq!(end, CameraError::Failed);
        assert!(cam.last_error().is_some_and(|m| !m.is_empty()));
    }
}

#[test]
fn a_source_that_fails_mid_stream_reports_it() {
    // identity error-after=4 posts an element error on its fourth frame, as a camera that
    // goes away mid-flight does.
    let pipeline = "videotestsrc num-buffers=10 ! video/x-raw,width=32,height=24 ! identity error-after=4";
    let mut cam = GstCamera::open(pipeline, GstCameraConfig::default()).expect("starts");
    let (frames, end) = all_frames(&mut cam);
    assert!(frames.len() <= 3, "{} frames before the failure", frames.len());
    assert_eq!(end, CameraError::Failed);
    assert!(
        cam.last_error().is_some_and(|m| m.contains("identity")),
        "the failing element named: {:?}",
        cam.last_error()
    );
    assert_eq!(cam.next_frame().map(|f| f.is_some()), Err(CameraError::Ended), "nothing follows a failure");
    // A device that is not there fails at the start, in GStreamer's words.
    let e = GstCamera::open("filesrc location=/nonexistent/camera ! pngdec", GstCameraConfig::default())
        .err()
        .expect("refused");
    assert!(matches!(e, GstOpenError::Start { .. }), "{e}");
    assert!(e.to_string().to_lowercase().contains("not found"), "{e}");
}

#[test]
fn a_live_source_keeps_only_fresh_frames() {
    let live = "videotestsrc is-live=true ! video/x-raw,width=32,height=24,framerate=50/1";
    let mut cam = GstCamera::open(live, GstCameraConfig::default()).expect("pipeline");
    assert!(cam.is_live());
    let t0 = Instant::now();
    while cam.counts().delivered == 0 && t0.elapsed() < Duration::from_secs(5) {
        let _ = cam.next_frame();
    }
    // A busy firmware: frames arriving meanwhile replace each other; the next is the newest.
    std::thread::sleep(Duration::from_millis(300));
    let t0 = Instant::now();
    while cam.counts().delivered < 2 && t0.elapsed() < Duration::from_secs(5) {
        let _ = cam.next_frame();
    }
    let c = cam.counts();
    assert_eq!(c.delivered, 2);
    assert!(c.replaced() >= 5, "{c:?}");
    // With no age allowed every live frame is late: none is flown.
    let config = GstCameraConfig { max_age: Duration::ZERO, ..GstCameraConfig::default() };
    let mut cam = GstCamera::open(live, config).expect("pipeline");
    let t0 = Instant::now();
    while cam.counts().late < 3 && t0.elapsed() < Duration::from_secs(5) {
        assert!(cam.next_frame().expect("no error").is_none(), "a late frame is not handed over");
    }
    assert_eq!(cam.counts().delivered, 0);
    assert!(cam.counts().late >= 3);
}

struct FakeClock(Cell<u64>);
impl Clock for FakeClock {
    fn now_ms(&self) -> u64 {
        self.0.get()
    }
}

#[test]
fn videotestsrc_drives_the_firmware_with_no_sitl_and_it_holds_when_the_pipeline_stops() {
    // 40 frames of a moving test pattern, taken one per 10 ms poll of the fake clock once the
    // vehicle is crossing (the camera starts then).
    let pipeline = "videotestsrc num-buffers=40 pattern=ball ! video/x-raw,width=160,height=120";
    let mut cam: Option<GstCamera> = None;
    let mut link = MemoryLink::<65536>::default();
    let clock = FakeClock(Cell::new(0));
    let mut runner: Box<Runner<16>> = Box::new(Runner::new(1, PilotConfig::default()));
    let mut autopilot = Endpoint::new(1, 1);
    let (mut armed, mut offboard, mut flown, mut errors) = (false, false, 0u32, Vec::new());
    let mut states = vec![runner.pilot().state()];
    let mut buf = [0u8; MAX_FRAME];
    for step in 0..400u32 {
        let now = clock.0.get();
        // A scripted PX4: heartbeat every 100 ms, telemetry every poll, ACKs what it is asked.
        let mut out = Vec::new();
        if step % 10 == 0 {
            let mut base = MavModeFlag::MAV_MODE_FLAG_CUSTOM_MODE_ENABLED;
            if armed {
                base |= MavModeFlag::MAV_MODE_FLAG_SAFETY_ARMED;
            }
            let custom_mode = if offboard { PX4_OFFBOARD_CUSTOM_MODE } else { 0 };
            out.push(MavMessage::HEARTBEAT(HEARTBEAT_DATA {
                custom_mode,
                base_mode: base,
                autopilot: MavAutopilot::MAV_AUTOPILOT_PX4,
                ..Default::default()
            }));
            out.push(MavMessage::EXTENDED_SYS_STATE(EXTENDED_SYS_STATE_DATA {
                landed_state: MavLandedState::MAV_LANDED_STATE_IN_AIR,
                ..Default::default()
            }));
        }
        out.push(MavMessage::ATTITUDE(ATTITUDE_DATA { time_boot_ms: now as u32, ..Default::default() }));
        for m in out {
            let n = autopilot.encode(&m, &mut buf).expect("encode");
            for &b in &buf[..n] {
                link.incoming.push_back(b).expect("room");
            }
        }
        if cam.is_none() && runner.pilot().state() == PilotState::Crossing {
            cam = Some(GstCamera::open(pipeline, GstCameraConfig::default()).expect("pipeline"));
        }
        let policy = |f: &CameraFrame<'_>| {
            assert_eq!((f.width, f.height, f.rgb.len()), (160, 120, 160 * 120 * 3));
            flown += 1;
            [0.3, 0.0, 0.0, 0.0, 0.0, 0.0]
        };
        match cam.as_mut() {
            Some(cam) => errors.extend(runner.poll_camera(&mut link, &clock, cam, policy).expect("poll")),
            None => runner.poll(&mut link, &clock, policy).expect("poll"),
        }
        let mut p = FrameParser::new();
        p.feed(&link.sent, |r| {
            if let Ok((_, MavMessage::COMMAND_LONG(c))) = r {
                use crossroom_firmware::mavlink::dialects::common::MavCmd;
                match c.command {
                    MavCmd::MAV_CMD_COMPONENT_ARM_DISARM => armed = c.param1 == 1.0,
                    MavCmd::MAV_CMD_DO_SET_MODE => offboard = true,
                    _ => {}
                }
                let ack = MavMessage::COMMAND_ACK(COMMAND_ACK_DATA {
                    command: c.command,
                    result: MavResult::MAV_RESULT_ACCEPTED,
                });
                let n = autopilot.encode(&ack, &mut buf).expect("encode");
                for &b in &buf[..n] {
                    link.incoming.push_back(b).expect("room");
                }
            }
        });
        link.sent.clear();
        if states.last() != Some(&runner.pilot().state()) {
            states.push(runner.pilot().state());
        }
        clock.0.set(now + 10);
    }
    assert!(states.contains(&PilotState::Crossing), "{states:?}");
    assert_eq!(states.last(), Some(&PilotState::Holding(HoldReason::NoFrames)), "{states:?}");
    assert_eq!(flown, 40, "every frame of the pipeline flown");
    assert_eq!(cam.expect("camera started").counts().delivered, 40);
    assert!(errors.iter().all(|e| *e == CameraError::Ended) && !errors.is_empty(), "{errors:?}");
}
