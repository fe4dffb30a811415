//! (feature `video`) The SITL camera as a video stream, the way a real drone's camera
//! reaches its companion computer: each frame is pushed into a GStreamer pipeline through
//! an `appsrc`. `udp:HOST:PORT` streams lossless RTP raw video (RFC 4175, `rtpvrawpay`),
//! which `crossroom-fw --camera gst:…` takes back with [`VideoOut::receiver`]'s pipeline;
//! `gst:PIPELINE` is any sink pipeline (an H.264 stream to a ground station, files).

use gstreamer as gst;
use gstreamer::prelude::*;
use gstreamer_app as gst_app;
use gstreamer_video as gst_video;
use gstreamer_video::prelude::*;

use crate::camera::render::RgbImage;
use crate::server::FrameSink;

/// Name of the appsrc [`VideoOut`] puts in front of the pipeline.
const SOURCE: &str = "crossroom_sitl_camera";

/// Why a video stream does not start or a frame does not go out.
#[derive(Debug, thiserror::Error)]
pub enum VideoError {
    /// `--video-out` does not parse.
    #[error("video out `{0}`: expected udp:HOST:PORT (RTP raw video) or gst:PIPELINE (a GStreamer sink pipeline)")]
    BadSpec(String),
    /// GStreamer refused the pipeline.
    #[error("video pipeline `{pipeline}`: {message}")]
    Pipeline {
        /// The whole pipeline tried.
        pipeline: String,
        /// GStreamer's message.
        message: String,
    },
}

/// A GStreamer pipeline fed with the camera's frames.
pub struct VideoOut {
    pipeline: gst::Pipeline,
    source: gst_app::AppSrc,
    description: String,
    /// The layout of the frames pushed so far, whose caps the appsrc has (set on the first
    /// frame, renewed on a size change).
    info: Option<gst_video::VideoInfo>,
    frame_hz: u32,
    /// The UDP destination, for the matching receiver.
    udp_port: Option<u16>,
}

impl VideoOut {
    /// Start the stream `spec` for frames at `frame_hz`.
    pub fn open(spec: &str, frame_hz: u32) -> Result<Self, VideoError> {
        let (tail, udp_port) = if let Some(addr) = spec.strip_prefix("udp:") {
            let (host, port) = addr.rsplit_once(':').ok_or_else(|| VideoError::BadSpec(spec.into()))?;
            let port: u16 = port.parse().map_err(|_| VideoError::BadSpec(spec.into()))?;
            if host.is_empty() || host.contains(char::is_whitespace) || port == 0 {
                return Err(VideoError::BadSpec(spec.into()));
            }
            // Below a 1500-byte MTU; sync=false: frames leave when simulated, not on a clock.
            (format!("rtpvrawpay mtu=1400 ! udpsink host={host} port={port} sync=false async=false"), Some(port))
        } else if let Some(p) = spec.strip_prefix("gst:") {
            if p.trim().is_empty() {
                return Err(VideoError::BadSpec(spec.into()));
            }
            (p.to_string(), None)
        } else {
            return Err(VideoError::BadSpec(spec.into()));
        };
        let description = format!("appsrc name={SOURCE} format=time is-live=true do-timestamp=false ! {tail}");
        let fail = |message: String| VideoError::Pipeline { pipeline: description.clone(), message };
        gst::init().map_err(|e| fail(e.to_string()))?;
        let pipeline = gst::parse::launch(&description)
            .map_err(|e| fail(e.to_string()))?
            .downcast::<gst::Pipeline>()
            .map_err(|_| fail("not a pipeline".into()))?;
        let source = pipeline
            .by_name(SOURCE)
            .and_then(|e| e.downcast::<gst_app::AppSrc>().ok())
            .ok_or_else(|| fail("no appsrc".into()))?;
        pipeline.set_state(gst::State::Playing).map_err(|e| fail(e.to_string()))?;
        Ok(VideoOut { pipeline, source, description, info: None, frame_hz: frame_hz.max(1), udp_port })
    }

    /// The pipeline, as started.
    pub fn description(&self) -> &str {
        &self.description
    }

    /// For a `udp:` stream of `width × height` frames: the `crossroom-fw --camera gst:…`
    /// pipeline that receives it.
    pub fn receiver(&self, width: u32, height: u32) -> Option<String> {
        self.udp_port.map(|port| rtp_raw_receiver(port, width, height))
    }

    /// Push one frame, stamped with its simulated time.
    pub fn push(&mut self, image: &RgbImage, stamp_ms: u32) -> Result<(), VideoError> {
        let fail = |message: String| VideoError::Pipeline { pipeline: self.description.clone(), message };
        self.check_bus().map_err(fail)?;
        let info = match &self.info {
            Some(i) if (i.width(), i.height()) == (image.width, image.height) => i.clone(),
            _ => {
                let info = gst_video::VideoInfo::builder(gst_video::VideoFormat::Rgb, image.width, image.height)
                    .fps(gst::Fraction::new(self.frame_hz as i32, 1))
                    .build()
                    .map_err(|e| fail(e.to_string()))?;
                self.source.set_caps(Some(&info.to_caps().map_err(|e| fail(e.to_string()))?));
                self.info = Some(info.clone());
                info
            }
        };
        let row = image.width as usize * 3;
        if image.data.len() != row * image.height as usize {
            return Err(fail(format!(
                "frame of {} bytes is not {}×{} RGB",
                image.data.len(),
                image.width,
                image.height
            )));
        }
        let mut buffer = gst::Buffer::with_size(info.size()).map_err(|e| fail(e.to_string()))?;
        {
            let b = buffer.get_mut().ok_or_else(|| fail("buffer not writable".into()))?;
            b.set_pts(gst::ClockTime::from_mseconds(u64::from(stamp_ms)));
            b.set_duration(gst::ClockTime::from_nseconds(1_000_000_000 / u64::from(self.frame_hz)));
            let mut frame =
                gst_video::VideoFrameRef::from_buffer_ref_writable(b, &info).map_err(|e| fail(e.to_string()))?;
            // Rows are padded to the format's stride (a multiple of 4 bytes).
            let stride = frame.plane_stride()[0] as usize;
            let data = frame.plane_data_mut(0).map_err(|e| fail(e.to_string()))?;
            for (y, src) in image.data.chunks_exact(row).enumerate() {
                data[y * stride..y * stride + row].copy_from_slice(src);
            }
        }
        self.source.push_buffer(buffer).map_err(|e| fail(format!("push: {e:?}")))?;
        Ok(())
    }

    /// The first error an element posted, if any.
    fn check_bus(&self) -> Result<(), String> {
        let Some(bus) = self.pipeline.bus() else { return Ok(()) };
        if let Some(msg) = bus.pop_filtered(&[gst::MessageType::Error])
            && let gst::MessageView::Error(e) = msg.view()
        {
            return Err(e.error().to_string());
        }
        Ok(())
    }
}

impl FrameSink for VideoOut {
    fn send_frame(&mut self, image: &RgbImage, stamp: u32) -> Result<(), String> {
        self.push(image, stamp).map_err(|e| e.to_string())
    }
}

impl Drop for VideoOut {
    fn drop(&mut self) {
        let _ = self.source.end_of_stream();
        let _ = self.pipeline.set_state(gst::State::Null);
    }
}

/// The GStreamer source pipeline receiving `udp:…:port`'s RTP raw video of
/// `width × height` RGB frames (what `crossroom-fw --camera gst:` takes).
pub fn rtp_raw_receiver(port: u16, width: u32, height: u32) -> String {
    // RFC 4175 carries no size: the caps say it. A socket buffer of a few frames, so that a
    // busy receiver loses no packet.
    format!(
        "udpsrc port={port} buffer-size=4194304 caps=\"application/x-rtp,media=video,clock-rate=90000,encoding-name=RAW,\
         sampling=RGB,depth=(string)8,width=(string){width},height=(string){height}\" ! rtpvrawdepay"
    )
}
