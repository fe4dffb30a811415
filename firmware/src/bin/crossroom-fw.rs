//! `crossroom-fw`: the firmware on a companion computer. Camera frames arrive over MAVLink
//! (UDP or a serial line), MobileNetV2 (tract-onnx) turns each into features, the int8
//! policy into a control, and the pilot into a body-velocity setpoint.

use std::path::PathBuf;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use clap::Parser;
use crossroom_firmware::backbone::{Backbone, load_policy, resize_rgb};
use crossroom_firmware::host::{StdClock, UdpLink, open_link};
use crossroom_firmware::link::Link;
use crossroom_firmware::link::frame::{Endpoint, MAX_FRAME};
use crossroom_firmware::link::messages::{self, FIRMWARE_COMPONENT};
use crossroom_firmware::pilot::{PilotConfig, PilotState};
use crossroom_firmware::policy::{CONTROLS, ConvScratch};
use crossroom_firmware::runner::Runner;

/// Largest camera frame accepted (RGB bytes): up to 320 × 240.
const FRAME_CAP: usize = 320 * 240 * 3;

#[derive(Parser)]
#[command(name = "crossroom-fw", version, about = "crossroom flight software for a companion computer")]
struct Args {
    /// Link to the autopilot: udp:HOST:PORT or serial:DEVICE:BAUD.
    #[arg(long, default_value = "udp:127.0.0.1:14540")]
    link: String,
    /// int8 policy blob (from `crossroom quantize`).
    #[arg(long, default_value = "models/policy_lstm.q8")]
    policy: PathBuf,
    /// Backbone ONNX.
    #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
    backbone: PathBuf,
    /// Backbone input size WxH (camera frames are resized to it).
    #[arg(long, default_value = "160x120")]
    input: String,
    /// Also send the firmware's STATUSTEXT and NAMED_VALUE_FLOAT to a ground station here.
    #[arg(long)]
    gcs: Option<String>,
    /// MAVLink system id (the vehicle's).
    #[arg(long, default_value_t = 1)]
    system: u8,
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
    let (w, h) = a
        .input
        .split_once('x')
        .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
        .filter(|&(w, h)| (8..=1024).contains(&w) && (8..=1024).contains(&h))
        .with_context(|| format!("--input `{}`: expected WxH within 8..1024, e.g. 160x120", a.input))?;
    let blob = std::fs::read(&a.policy).with_context(|| format!("reading policy {}", a.policy.display()))?;
    // Backbone features of the whole image, or of each of its strips.
    let (policy, strips) = load_policy(&blob).map_err(|e| anyhow::anyhow!("policy {}: {e}", a.policy.display()))?;
    let mut policy = Box::new(policy);
    // An end-to-end policy takes the camera image itself: no backbone.
    let image = policy.image_size();
    let backbone = match image {
        Some(_) => None,
        None => Some(Backbone::load(&a.backbone, (w / strips).max(1), h)?),
    };
    let mut scratch = image.map(|_| Box::new(ConvScratch::new()));
    let mut link = open_link(&a.link, Duration::from_millis(2))?;
    let mut gcs = match &a.gcs {
        Some(addr) => Some(UdpLink::connect(addr, Duration::from_millis(1))?),
        None => None,
    };
    let input = match image {
        Some((iw, ih)) => format!("end to end on {iw}x{ih} RGB (no backbone)"),
        None if strips > 1 => format!("backbone {} on {strips} strips of {w}x{h}", a.backbone.display()),
        None => format!("backbone {} at {w}x{h}", a.backbone.display()),
    };
    eprintln!(
        "crossroom-fw: {:?} policy {} ({} bytes), {input}, link {}",
        policy.arch(),
        a.policy.display(),
        blob.len(),
        a.link
    );
    let clock = StdClock::default();
    let mut runner: Box<Runner<FRAME_CAP>> = Box::new(Runner::new(a.system, PilotConfig::default()));
    let mut me = Endpoint::new(a.system, FIRMWARE_COMPONENT);
    let mut buf = [0u8; MAX_FRAME];
    let t0 = Instant::now();
    let mut answered = 0u64;
    let mut last_state = runner.pilot().state();
    let mut last_control = [0.0f32; CONTROLS];
    let mut failures = 0u32;
    let mut busy = Duration::ZERO;
    loop {
        if a.max_frames.is_some_and(|m| answered >= m) || a.max_wall_s.is_some_and(|m| t0.elapsed().as_secs_f64() > m) {
            break;
        }
        let mut out = [0.0f32; CONTROLS];
        let mut stepped = false;
        runner
            .poll(link.as_mut(), &clock, |frame| {
                let t = Instant::now();
                stepped = true;
                let (fw, fh) = (frame.width as usize, frame.height as usize);
                let r = match (&backbone, image, scratch.as_mut()) {
                    (Some(b), _, _) => b
                        .strip_features(frame.rgb, fw, fh, strips)
                        .map_err(|e| e.to_string())
                        .and_then(|f| policy.step(&f, &mut out).map_err(|e| e.to_string())),
                    (None, Some((iw, ih)), Some(s)) => resize_rgb(frame.rgb, fw, fh, iw, ih)
                        .map_err(|e| e.to_string())
                        .and_then(|img| policy.step_image(&img, iw, ih, s, &mut out).map_err(|e| e.to_string())),
                    _ => Err("no input path for this policy".to_string()),
                };
                busy += t.elapsed();
                match r {
                    Ok(()) => out,
                    Err(e) => {
                        failures += 1;
                        eprintln!("crossroom-fw: frame failed: {e}");
                        // Non-finite output: the pilot holds and reports.
                        [f32::NAN; CONTROLS]
                    }
                }
            })
            .map_err(|e| anyhow::anyhow!("link {}: {e}", a.link))?;
        if stepped {
            answered += 1;
            last_control = out;
            if let Some(g) = gcs.as_mut() {
                for (name, v) in [("vx", out[0]), ("vz", out[2]), ("yaw_rate", out[5])] {
                    let m = messages::named_value_float(clock_ms(&t0), name, v);
                    if let Ok(n) = me.encode(&m, &mut buf) {
                        let _ = g.send(&buf[..n]);
                    }
                }
            }
        }
        let state = runner.pilot().state();
        if state != last_state {
            eprintln!("crossroom-fw: {last_state:?} -> {state:?}");
            if let Some(g) = gcs.as_mut() {
                let m = messages::statustext(
                    crossroom_firmware::mavlink::dialects::common::MavSeverity::MAV_SEVERITY_INFO,
                    &format!("fw: {state:?}"),
                );
                if let Ok(n) = me.encode(&m, &mut buf) {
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
        "crossroom-fw: state {:?} frames {} dropped {} answered {} failures {} mean frame→setpoint {:.2} ms last control {:?}",
        runner.pilot().state(),
        c.completed,
        c.dropped(),
        answered,
        failures,
        if answered > 0 { busy.as_secs_f64() * 1e3 / answered as f64 } else { 0.0 },
        last_control
    );
    if answered == 0 && a.max_frames.is_some() {
        bail!("no camera frame was answered");
    }
    Ok(())
}

fn clock_ms(t0: &Instant) -> u32 {
    t0.elapsed().as_millis() as u32
}
