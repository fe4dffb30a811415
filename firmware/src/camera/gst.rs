//! (feature `gstreamer`) Frames from any GStreamer pipeline: `v4l2src`, `libcamerasrc`,
//! `nvarguscamerasrc`, `rtspsrc … ! decodebin`, `udpsrc … ! rtpvrawdepay` (the SITL's
//! `serve --video-out`), `multifilesrc … ! pngdec` (a recorded replay), `videotestsrc`.
//!
//! The user's pipeline ends in raw video; [`GstCamera`] appends the conversion to RGB8 and
//! an `appsink`, crops each frame to the trained camera's view ([`FovCrop`]) and hands it
//! over. A live source keeps only the newest frame (older ones are dropped and counted) and
//! frames older than `max_age` are dropped as late, so that a stalled camera reaches the
//! pilot's frame-loss failsafe instead of a stale picture; a file replay delivers every
//! frame in order.

use std::fmt;
use std::time::Duration;

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use gstreamer_video as gst_video;
use gstreamer_video::prelude::*;

use super::{Camera, CameraError, CameraFrame, CropRect, FovCrop};

/// Name of the appsink [`GstCamera`] appends.
const SINK: &str = "crossroom_camera";

/// Settings of a [`GstCamera`].
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GstCameraConfig {
    /// How long [`Camera::next_frame`] waits for a frame.
    pub wait: Duration,
    /// A live source's frame older than this on arrival is dropped as late.
    pub max_age: Duration,
    /// The trained camera's view inside this one (`None`: the whole frame).
    pub crop: Option<FovCrop>,
}

impl Default for GstCameraConfig {
    fn default() -> Self {
        GstCameraConfig { wait: Duration::from_millis(2), max_age: Duration::from_millis(200), crop: None }
    }
}

/// Counts of what the camera saw.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GstCameraCounts {
    /// Frames that reached the appsink.
    pub arrived: u64,
    /// Frames handed to the caller.
    pub delivered: u64,
    /// Frames dropped as older than `max_age`.
    pub late: u64,
    /// Frames that were not RGB8 of their caps' size, or too small for the crop.
    pub bad: u64,
}

impl GstCameraCounts {
    /// Frames a live source replaced before they were taken (the caller was busy).
    pub fn replaced(&self) -> u64 {
        self.arrived.saturating_sub(self.delivered + self.late + self.bad)
    }
}

impl fmt::Display for GstCameraCounts {
    /// The summary line's counts.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(
            f,
            "arrived {} delivered {} replaced {} late {} bad {}",
            self.arrived,
            self.delivered,
            self.replaced(),
            self.late,
            self.bad
        )
    }
}

/// Why a pipeline does not start.
#[derive(Debug)]
pub enum GstOpenError {
    /// GStreamer itself does not initialise.
    Init(String),
    /// The description does not parse or names an element that is not installed.
    Parse {
        /// The whole pipeline tried.
        pipeline: String,
        /// GStreamer's message.
        message: String,
    },
    /// The pipeline refused to start playing.
    Start {
        /// The whole pipeline tried.
        pipeline: String,
        /// The first error on its bus, if any.
        message: String,
    },
}

impl fmt::Display for GstOpenError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            GstOpenError::Init(m) => write!(f, "GStreamer does not initialise: {m}"),
            GstOpenError::Parse { pipeline, message } => write!(f, "camera pipeline `{pipeline}`: {message}"),
            GstOpenError::Start { pipeline, message } => {
                write!(f, "camera pipeline `{pipeline}` does not start: {message}")
            }
        }
    }
}

impl std::error::Error for GstOpenError {}

/// A GStreamer pipeline as the firmware's camera.
pub struct GstCamera {
    pipeline: gst::Pipeline,
    sink: gst_app::AppSink,
    config: GstCameraConfig,
    live: bool,
    ended: bool,
    failed: bool,
    counts: std::sync::Arc<std::sync::atomic::AtomicU64>,
    taken: GstCameraCounts,
    last_error: Option<String>,
    frame: Vec<u8>,
}

impl GstCamera {
    /// Start `pipeline` (a `gst-launch-1.0` description ending in raw video), followed by
    /// conversion to RGB8 and the appsink.
    pub fn open(pipeline: &str, config: GstCameraConfig) -> Result<Self, GstOpenError> {
        gst::init().map_err(|e| GstOpenError::Init(e.to_string()))?;
        let full = format!(
            "{pipeline} ! videoconvert ! video/x-raw,format=RGB ! appsink name={SINK} max-buffers=1 drop=false sync=false"
        );
        let parse_err = |message: String| GstOpenError::Parse { pipeline: full.clone(), message };
        let element = gst::parse::launch(&full).map_err(|e| parse_err(e.to_string()))?;
        let pipeline = element
            .downcast::<gst::Pipeline>()
            .map_err(|_| parse_err("not a pipeline of elements joined by `!`".into()))?;
        let sink = pipeline.by_name(SINK).and_then(|e| e.downcast::<gst_app::AppSink>().ok()).ok_or_else(|| {
            parse_err(format!("the appsink `{SINK}` is missing (the description must not end in a sink)"))
        })?;
        // Count every buffer that reaches the sink: arrivals less the frames taken are the
        // frames a live source replaced.
        let counts = std::sync::Arc::new(std::sync::atomic::AtomicU64::new(0));
        if let Some(pad) = sink.static_pad("sink") {
            let c = counts.clone();
            pad.add_probe(gst::PadProbeType::BUFFER, move |_, _| {
                c.fetch_add(1, std::sync::atomic::Ordering::Relaxed);
                gst::PadProbeReturn::Ok
            });
        }
        // PAUSED first: a live source answers NO_PREROLL there, a file prerolls.
        let started = pipeline.set_state(gst::State::Paused).and_then(|p| {
            pipeline.set_state(gst::State::Playing)?;
            Ok(p)
        });
        let live = matches!(started, Ok(gst::StateChangeSuccess::NoPreroll));
        if started.is_err() {
            let message = first_bus_error(&pipeline).unwrap_or_else(|| "state change to PLAYING failed".into());
            let _ = pipeline.set_state(gst::State::Null);
            return Err(GstOpenError::Start { pipeline: full, message });
        }
        if live {
            // A live camera: the newest frame only, never a queue of old ones.
            sink.set_drop(true);
        }
        Ok(GstCamera {
            pipeline,
            sink,
            config,
            live,
            ended: false,
            failed: false,
            counts,
            taken: GstCameraCounts::default(),
            last_error: None,
            frame: Vec::new(),
        })
    }

    /// Whether the source is live (a camera or a network stream) rather than a file.
    pub fn is_live(&self) -> bool {
        self.live
    }

    /// What the camera saw so far.
    pub fn counts(&self) -> GstCameraCounts {
        GstCameraCounts { arrived: self.counts.load(std::sync::atomic::Ordering::Relaxed), ..self.taken }
    }

    /// The message of the latest pipeline error (an element's own words), if any.
    pub fn last_error(&self) -> Option<&str> {
        self.last_error.as_deref()
    }

    /// End of stream or an error on the bus since the last call.
    fn check_bus(&mut self) -> Result<(), CameraError> {
        let Some(bus) = self.pipeline.bus() else { return Ok(()) };
        while let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error, gst::MessageType::Eos]) {
            match msg.view() {
                gst::MessageView::Eos(_) => self.ended = true,
                gst::MessageView::Error(e) => {
                    let from = msg.src().map(|s| s.path_string().to_string()).unwrap_or_default();
                    self.last_error = Some(format!("{from}: {}", e.error()));
                    // An error stops the pipeline's streaming threads: no frame will follow.
                    self.ended = true;
                    self.failed = true;
                    return Err(CameraError::Failed);
                }
                _ => {}
            }
        }
        Ok(())
    }

    /// Copy the cropped RGB rows of `sample` into the frame buffer; its size, or `None` for
    /// a late frame.
    fn take(&mut self, sample: &gst::Sample) -> Result<Option<(usize, usize)>, CameraError> {
        let (Some(buffer), Some(caps)) = (sample.buffer(), sample.caps()) else { return Err(CameraError::BadFrame) };
        let info = gst_video::VideoInfo::from_caps(caps).map_err(|_| CameraError::BadFrame)?;
        if info.format() != gst_video::VideoFormat::Rgb {
            return Err(CameraError::BadFrame);
        }
        if self.live
            && let (Some(pts), Some(now)) = (buffer.pts(), self.pipeline.current_running_time())
            && now.saturating_sub(pts) > gst::ClockTime::from_nseconds(self.config.max_age.as_nanos() as u64)
        {
            self.taken.late += 1;
            return Ok(None);
        }
        let (w, h) = (info.width() as usize, info.height() as usize);
        let rect = match &self.config.crop {
            Some(c) => c.rect(w, h)?,
            None => CropRect { x: 0, y: 0, width: w, height: h },
        };
        if rect.width > u16::MAX as usize || rect.height > u16::MAX as usize {
            return Err(CameraError::BadFrame);
        }
        let frame =
            gst_video::VideoFrameRef::from_buffer_ref_readable(buffer, &info).map_err(|_| CameraError::BadFrame)?;
        let stride = usize::try_from(frame.plane_stride()[0]).map_err(|_| CameraError::BadFrame)?;
        let data = frame.plane_data(0).map_err(|_| CameraError::BadFrame)?;
        self.frame.clear();
        for row in rect.y..rect.y + rect.height {
            let start = row * stride + rect.x * 3;
            let bytes = data.get(start..start + rect.width * 3).ok_or(CameraError::BadFrame)?;
            self.frame.extend_from_slice(bytes);
        }
        Ok(Some((rect.width, rect.height)))
    }
}

impl Camera for GstCamera {
    fn next_frame(&mut self) -> Result<Option<CameraFrame<'_>>, CameraError> {
        if self.failed {
            // Frames still queued behind an error are not flown: the source is gone. The
            // wait is kept, so that a loop waiting on the camera does not spin.
            std::thread::sleep(self.config.wait);
            return Err(CameraError::Ended);
        }
        self.check_bus()?;
        let wait = gst::ClockTime::from_nseconds(self.config.wait.as_nanos() as u64);
        let Some(sample) = self.sink.try_pull_sample(wait) else {
            self.check_bus()?;
            if self.ended || self.sink.is_eos() {
                if self.ended {
                    std::thread::sleep(self.config.wait); // as above: an ended stream returns at once
                }
                self.ended = true;
                return Err(CameraError::Ended);
            }
            return Ok(None);
        };
        match self.take(&sample) {
            Ok(Some((width, height))) => {
                self.taken.delivered += 1;
                Ok(Some(CameraFrame { width: width as u16, height: height as u16, rgb: &self.frame }))
            }
            Ok(None) => Ok(None),
            Err(e) => {
                self.taken.bad += 1;
                Err(e)
            }
        }
    }
}

impl Drop for GstCamera {
    fn drop(&mut self) {
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

/// The first error message waiting on `pipeline`'s bus.
fn first_bus_error(pipeline: &gst::Pipeline) -> Option<String> {
    let bus = pipeline.bus()?;
    let msg = bus.timed_pop_filtered(gst::ClockTime::from_mseconds(100), &[gst::MessageType::Error])?;
    match msg.view() {
        gst::MessageView::Error(e) => Some(format!("{}", e.error())),
        _ => None,
    }
}
