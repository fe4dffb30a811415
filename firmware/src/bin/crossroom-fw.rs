//! `crossroom-fw`: the firmware on a companion computer. Camera frames arrive over MAVLink
//! (UDP or a serial line) or from a GStreamer pipeline (`--camera gst:…`, the companion
//! computer's own camera); the int8 policy turns each into a control (an end-to-end policy,
//! the default `models/policy_lstm.q8`, through its own int8 encoder on the resized image; a
//! feature policy after MobileNetV2 on tract-onnx), and the pilot the control into a
//! body-velocity setpoint.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use crossroom_firmware::camera::{Camera, CameraFrame};
use crossroom_firmware::frame_policy::{Frame, FramePolicy, Int8Net};
use crossroom_firmware::host::{StdClock, UdpLink, open_link, read_blob};
use crossroom_firmware::link::Link;
use crossroom_firmware::link::frame::{Endpoint, MAX_FRAME};
use crossroom_firmware::link::messages::{self, FIRMWARE_COMPONENT};
use crossroom_firmware::link::signing::{self, SignedLink};
use crossroom_firmware::pilot::{PilotConfig, PilotState};
use crossroom_firmware::policy::CONTROLS;
use crossroom_firmware::runner::Runner;

/// Largest camera frame accepted (RGB bytes): up to 320 × 240.
const FRAME_CAP: usize = 320 * 240 * 3;

#[derive(Parser)]
#[command(name = "crossroom-fw", version, about = "crossroom flight software for a companion computer")]
struct Args {
    /// Link to the autopilot: udp:HOST:PORT or serial:DEVICE:BAUD.
    #[arg(long, default_value = "udp:127.0.0.1:14540")]
    link: String,
    /// int8 policy blob (from `crossroom quantize`); the default is the end-to-end lstm.
    #[arg(long, default_value = "models/policy_lstm.q8")]
    policy: PathBuf,
    /// Backbone ONNX (feature policies only; an end-to-end policy loads none).
    #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
    backbone: PathBuf,
    /// Backbone input size WxH, camera frames are resized to it (feature policies only; an
    /// end-to-end policy resizes them to its own image size).
    #[arg(long, default_value = "160x120")]
    input: String,
    /// Where camera frames come from: `mavlink` (ENCAPSULATED_DATA from the vehicle's camera
    /// component, as the SITL sends them) or `gst:PIPELINE`, a GStreamer pipeline ending in
    /// raw video (feature `gstreamer`), e.g. `gst:v4l2src device=/dev/video0`,
    /// `gst:libcamerasrc`, `gst:rtspsrc location=rtsp://… ! decodebin`.
    #[arg(long, default_value = "mavlink")]
    camera: String,
    /// The onboard camera's horizontal field of view (degrees): its frames are cropped to
    /// the trained camera's view (`--trained-hfov`, its 4:3 image). Default: the trained
    /// camera's, no crop.
    #[arg(long)]
    camera_hfov: Option<f32>,
    /// The horizontal field of view the policy was trained on (the SITL camera's).
    #[arg(long, default_value_t = 80.0)]
    trained_hfov: f32,
    /// A live camera's frame older than this on arrival (ms) is dropped as late.
    #[arg(long, default_value_t = 200)]
    max_frame_age_ms: u64,
    /// Also send the firmware's STATUSTEXT and NAMED_VALUE_FLOAT to a ground station here.
    #[arg(long)]
    gcs: Option<String>,
    /// MAVLink system id (the vehicle's).
    #[arg(long, default_value_t = 1)]
    system: u8,
    /// MAVLink 2 signing key file (64 hexadecimal digits, the autopilot's): frames that are
    /// unsigned, badly signed or replayed are ignored, and everything sent is signed.
    #[arg(long)]
    signing_key: Option<PathBuf>,
    /// Take-off height (m above the floor) when the vehicle starts on it; a vehicle already
    /// in the air crosses from where it is.
    #[arg(long, default_value_t = 1.5)]
    takeoff_height: f32,
    /// End the crossing (hold, then land) after flying this far (m); without it only the
    /// autopilot's "goal reached" or "time limit" ends it (the SITL says so).
    #[arg(long)]
    cross_distance: Option<f32>,
    /// Stop after answering this many frames.
    #[arg(long)]
    max_frames: Option<u64>,
    /// Stop after this many seconds.
    #[arg(long)]
    max_wall_s: Option<f64>,
}

fn main() {
    if let Err(e) = run(Args::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(a: Args) -> Result<()> {
    if !(a.takeoff_height.is_finite() && (0.3..=50.0).contains(&a.takeoff_height)) {
        bail!("--takeoff-height {}: expected metres within 0.3..50", a.takeoff_height);
    }
    if a.cross_distance.is_some_and(|d| !(d.is_finite() && d > 0.0)) {
        bail!("--cross-distance {:?}: expected a positive distance in metres", a.cross_distance);
    }
    let pilot =
        PilotConfig { takeoff_height: a.takeoff_height, cross_distance: a.cross_distance, ..PilotConfig::default() };
    let (w, h) = a
        .input
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .filter(|&(w, h)| (8..=1024).contains(&w) && (8..=1024).contains(&h))
        .with_context(|| format!("--input `{}`: expected WxH within 8..1024, e.g. 160x120", a.input))?;
    let blob = read_blob(&a.policy).with_context(|| format!("reading policy {}", a.policy.display()))?;
    let net = Int8Net::load(&blob).with_context(|| format!("policy {}", a.policy.display()))?;
    let arch = net.policy().arch();
    if let crossroom_firmware::policy::PolicyInput::Depth { .. } = net.policy().input() {
        bail!(
            "policy {} flies on the expert's clean depth image, which only the simulator has: crossroom-fw flies camera policies",
            a.policy.display()
        );
    }
    let mut policy =
        Box::new(FramePolicy::new(net, &a.backbone, (w, h)).with_context(|| format!("policy {}", a.policy.display()))?);
    let mut camera = open_camera(&a)?;
    // With an onboard camera the loop waits on the camera; the link is only drained.
    let link_poll = if camera.is_some() { Duration::ZERO } else { Duration::from_millis(2) };
    let mut link = open_link(&a.link, link_poll)?;
    let mut gcs = match &a.gcs {
        Some(addr) => Some(UdpLink::connect(addr, Duration::from_millis(1))?),
        None => None,
    };
    eprintln!(
        "crossroom-fw: {arch:?} policy {} ({} bytes) taking {}: {policy}, link {}, camera {}",
        a.policy.display(),
        blob.len(),
        policy.input(),
        a.link,
        a.camera
    );
    let clock = StdClock::default();
    let key = a.signing_key.as_deref().map(signing::read_key_file).transpose()?;
    // Link 0 to the autopilot, link 1 to the ground station: each its own signed stream, on
    // the wall clock (a peer refuses a new stream more than a minute behind its own).
    let signed = |link_id| key.map(|k| SignedLink::new(k, link_id).with_clock(signing::wall_timestamp));
    let mut runner: Box<Runner<FRAME_CAP, Option<SignedLink>>> =
        Box::new(Runner::with_signing(a.system, pilot, signed(0)));
    let mut gcs_signing = signed(1);
    let mut me = Endpoint::new(a.system, FIRMWARE_COMPONENT);
    let mut buf = [0u8; MAX_FRAME];
    let t0 = Instant::now();
    let mut answered = 0u64;
    let mut last_state = runner.pilot().state();
    let mut last_control = [0.0f32; CONTROLS];
    let mut failures = 0u32;
    let mut busy = Duration::ZERO;
    let mut camera_error = None;
    loop {
        if a.max_frames.is_some_and(|m| answered >= m) || a.max_wall_s.is_some_and(|m| t0.elapsed().as_secs_f64() > m) {
            break;
        }
        let mut out = [0.0f32; CONTROLS];
        let mut stepped = false;
        let mut answer = |frame: &CameraFrame<'_>| {
            let t = Instant::now();
            stepped = true;
            let r = policy.control(&Frame {
                rgb: frame.rgb,
                width: frame.width as usize,
                height: frame.height as usize,
                depth: None,
            });
            busy += t.elapsed();
            match r {
                Ok(c) => {
                    out = c;
                    out
                }
                Err(e) => {
                    failures += 1;
                    eprintln!("crossroom-fw: frame failed: {e}");
                    // Non-finite output: the pilot holds and reports.
                    [f32::NAN; CONTROLS]
                }
            }
        };
        match camera.as_mut() {
            None => runner.poll(link.as_mut(), &clock, &mut answer).with_context(|| format!("link {}", a.link))?,
            Some(cam) => {
                let e = runner
                    .poll_camera(link.as_mut(), &clock, cam.as_camera(), &mut answer)
                    .with_context(|| format!("link {}", a.link))?;
                if e != camera_error {
                    if let Some(e) = e {
                        eprintln!("crossroom-fw: {e}{}", cam.detail());
                    }
                    camera_error = e;
                }
            }
        }
        if stepped {
            answered += 1;
            last_control = out;
            if let Some(g) = gcs.as_mut() {
                for (name, v) in [("vx", out[0]), ("vz", out[2]), ("yaw_rate", out[5])] {
                    let m = messages::named_value_float(clock_ms(&t0), name, v);
                    if let Ok(n) = me.encode_with(&mut gcs_signing, &m, &mut buf) {
                        let _ = g.send(&buf[..n]);
                    }
                }
            }
        }
        let state = runner.pilot().state();
        if state != last_state {
            eprintln!("crossroom-fw: {last_state:?} -> {state:?} ({} autopilot)", runner.pilot().autopilot());
            if let Some(g) = gcs.as_mut() {
                let m = messages::statustext(
                    crossroom_firmware::mavlink::dialects::common::MavSeverity::MAV_SEVERITY_INFO,
                    &format!("fw: {state:?}"),
                );
                if let Ok(n) = me.encode_with(&mut gcs_signing, &m, &mut buf) {
                    let _ = g.send(&buf[..n]);
                }
            }
            last_state = state;
        }
        if state == PilotState::Done {
            break;
        }
    }
    let c = runner.camera_counts();
    println!(
        "crossroom-fw: state {:?} frames {} dropped {} answered {} failures {} refused signatures {} mean frame→setpoint {:.2} ms last control {:?}",
        runner.pilot().state(),
        c.completed,
        c.dropped(),
        answered,
        failures,
        runner.link_stats().bad_signature,
        if answered > 0 { busy.as_secs_f64() * 1e3 / answered as f64 } else { 0.0 },
        last_control
    );
    if let Some(cam) = &camera {
        println!("crossroom-fw: camera {}", cam.summary());
    }
    if answered == 0 && a.max_frames.is_some() {
        bail!("no camera frame was answered");
    }
    Ok(())
}

/// The onboard camera `--camera` names (`None`: frames over MAVLink).
fn open_camera(a: &Args) -> Result<Option<OnboardCamera>> {
    if a.camera == "mavlink" {
        if a.camera_hfov.is_some() {
            bail!("--camera-hfov crops an onboard camera's frames: it needs --camera gst:PIPELINE");
        }
        return Ok(None);
    }
    let Some(pipeline) = a.camera.strip_prefix("gst:") else {
        bail!(
            "--camera `{}`: expected `mavlink` or `gst:PIPELINE` (a GStreamer pipeline ending in raw video)",
            a.camera
        );
    };
    OnboardCamera::open(pipeline, a).map(Some)
}

/// A GStreamer pipeline as the vehicle's camera.
#[cfg(feature = "gstreamer")]
struct OnboardCamera(crossroom_firmware::camera::gst::GstCamera);

#[cfg(feature = "gstreamer")]
impl OnboardCamera {
    fn open(pipeline: &str, a: &Args) -> Result<Self> {
        use crossroom_firmware::camera::FovCrop;
        use crossroom_firmware::camera::gst::{GstCamera, GstCameraConfig};
        let crop = match a.camera_hfov {
            // The SITL's camera, which every policy here was trained on, is 4:3 (160 × 120).
            Some(h) => {
                Some(FovCrop::new(h, a.trained_hfov, (4, 3)).map_err(|e| anyhow::anyhow!("--camera-hfov: {e}"))?)
            }
            None => None,
        };
        let config =
            GstCameraConfig { max_age: Duration::from_millis(a.max_frame_age_ms), crop, ..GstCameraConfig::default() };
        Ok(OnboardCamera(GstCamera::open(pipeline, config)?))
    }
    fn as_camera(&mut self) -> &mut dyn Camera {
        &mut self.0
    }
    fn detail(&self) -> String {
        self.0.last_error().map(|m| format!(": {m}")).unwrap_or_default()
    }
    fn summary(&self) -> String {
        format!("{}: {}", if self.0.is_live() { "live" } else { "replay" }, self.0.counts())
    }
}

/// Without the `gstreamer` feature there is no onboard camera.
#[cfg(not(feature = "gstreamer"))]
struct OnboardCamera(std::convert::Infallible);

#[cfg(not(feature = "gstreamer"))]
impl OnboardCamera {
    fn open(_: &str, _: &Args) -> Result<Self> {
        bail!(
            "this crossroom-fw was built without GStreamer: rebuild it with `--features gstreamer` for --camera gst:…"
        )
    }
    fn as_camera(&mut self) -> &mut dyn Camera {
        match self.0 {}
    }
    fn detail(&self) -> String {
        match self.0 {}
    }
    fn summary(&self) -> String {
        match self.0 {}
    }
}

fn clock_ms(t0: &Instant) -> u32 {
    t0.elapsed().as_millis() as u32
}
