//! A camera on the companion computer, the seam beside [`crate::link::Link`]: frames that
//! do not come over MAVLink (USB/V4L2, CSI, RTSP, a recorded replay) reach the
//! [`crate::runner::Runner`] through the [`Camera`] trait. [`MemoryCamera`] is its in-memory
//! fake; `gst` (feature `gstreamer`) the GStreamer source `crossroom-fw --camera gst:…`
//! flies on; [`FovCrop`] (feature `std`) cuts a wider camera's image to the field of view
//! the policy was trained on.

use core::fmt;

pub use crate::link::camera::CameraFrame;

#[cfg(feature = "std")]
mod crop;
#[cfg(feature = "std")]
pub use crop::{CropRect, FovCrop};

#[cfg(feature = "gstreamer")]
pub mod gst;

/// Why a camera gave no frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CameraError {
    /// The source has finished (end of stream: a replay ran out, a pipeline stopped).
    Ended,
    /// The source failed (a device unplugged, a pipeline error).
    Failed,
    /// A frame was not 8-bit RGB of the size it announced.
    BadFrame,
    /// The camera cannot show what the policy was trained to see (its field of view is
    /// narrower than the trained camera's).
    FieldOfView,
}

impl fmt::Display for CameraError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            CameraError::Ended => "camera stream ended",
            CameraError::Failed => "camera failed",
            CameraError::BadFrame => "camera frame is not RGB8 of its announced size",
            CameraError::FieldOfView => "camera field of view narrower than the trained camera's",
        })
    }
}

impl core::error::Error for CameraError {}

/// A source of camera frames.
pub trait Camera {
    /// The newest frame not yet returned, waiting at most the source's poll interval;
    /// `Ok(None)` when none arrived. After an error the source may still recover (a live
    /// stream resuming); [`CameraError::Ended`] is final.
    fn next_frame(&mut self) -> Result<Option<CameraFrame<'_>>, CameraError>;
}

/// In-memory camera for tests: returns `frames` in order, then `then` forever.
pub struct MemoryCamera<'a> {
    frames: &'a [CameraFrame<'a>],
    next: usize,
    then: Result<(), CameraError>,
}

impl<'a> MemoryCamera<'a> {
    /// A camera that shows `frames`, one per call, then reports `then` (`Ok(())`: no frame).
    pub const fn new(frames: &'a [CameraFrame<'a>], then: Result<(), CameraError>) -> Self {
        MemoryCamera { frames, next: 0, then }
    }

    /// Frames returned so far.
    pub fn shown(&self) -> usize {
        self.next
    }
}

impl Camera for MemoryCamera<'_> {
    fn next_frame(&mut self) -> Result<Option<CameraFrame<'_>>, CameraError> {
        match self.frames.get(self.next) {
            Some(f) => {
                self.next += 1;
                Ok(Some(*f))
            }
            None => self.then.map(|()| None),
        }
    }
}
