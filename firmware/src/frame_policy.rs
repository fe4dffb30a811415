//! (feature `backbone`) From a camera frame to the policy's 6-d control: the one path that
//! `crossroom-fw` flies and the tools' in-process evaluation flies, so the two cannot drift.
//!
//! The policy says what it takes ([`PolicyInput`]): backbone features of the whole image or
//! of its strips (MobileNetV2 on tract), the expert's clean depth image (simulation only),
//! or the RGB image itself, resized (the end-to-end networks, no backbone). A
//! [`StepNet`] is the network behind it: the firmware's int8 [`Int8Net`] here, or a float
//! one the tools bring.

use std::error::Error;
use std::fmt;
use std::path::Path;

use crate::backbone::{Backbone, BackboneError, FEATURES, resize_rgb};
use crate::policy::blob::BlobError;
use crate::policy::{CONTROLS, ConvScratch, Policy, PolicyInput};

/// A network's own failure, boxed so that int8 and float networks share the seam.
pub type NetError = Box<dyn Error + Send + Sync>;

/// A control network stepped one frame at a time (state kept between frames).
pub trait StepNet {
    /// What it takes each frame.
    fn input(&self) -> PolicyInput;
    /// Forget the recurrent state and frame history (start of a flight).
    fn reset(&mut self);
    /// One frame of a vector input: backbone features or the depth image.
    fn step(&mut self, x: &[f32]) -> Result<[f32; CONTROLS], NetError>;
    /// One frame of an RGB input: RGB8 bytes, row-major, at the input's size.
    fn step_image(&mut self, rgb: &[u8]) -> Result<[f32; CONTROLS], NetError>;
}

impl<N: StepNet + ?Sized> StepNet for Box<N> {
    fn input(&self) -> PolicyInput {
        (**self).input()
    }
    fn reset(&mut self) {
        (**self).reset()
    }
    fn step(&mut self, x: &[f32]) -> Result<[f32; CONTROLS], NetError> {
        (**self).step(x)
    }
    fn step_image(&mut self, rgb: &[u8]) -> Result<[f32; CONTROLS], NetError> {
        (**self).step_image(rgb)
    }
}

/// The firmware's int8 policy with the encoder's working memory it needs.
pub struct Int8Net<'a> {
    policy: Policy<'a>,
    scratch: Option<Box<ConvScratch>>,
}

impl<'a> Int8Net<'a> {
    /// Load a blob (any version the firmware reads).
    pub fn load(bytes: &'a [u8]) -> Result<Self, BlobError> {
        let policy = Policy::load(bytes)?;
        let scratch = policy.image_size().map(|_| Box::new(ConvScratch::new()));
        Ok(Int8Net { policy, scratch })
    }

    /// The int8 policy.
    pub fn policy(&self) -> &Policy<'a> {
        &self.policy
    }
}

impl StepNet for Int8Net<'_> {
    fn input(&self) -> PolicyInput {
        self.policy.input()
    }
    fn reset(&mut self) {
        self.policy.reset()
    }
    fn step(&mut self, x: &[f32]) -> Result<[f32; CONTROLS], NetError> {
        let mut out = [0.0; CONTROLS];
        self.policy.step(x, &mut out)?;
        Ok(out)
    }
    fn step_image(&mut self, rgb: &[u8]) -> Result<[f32; CONTROLS], NetError> {
        let (Some((w, h)), Some(scratch)) = (self.policy.image_size(), self.scratch.as_mut()) else {
            return Err(Box::new(crate::policy::PolicyError::WrongInputKind { takes_images: false }));
        };
        let mut out = [0.0; CONTROLS];
        self.policy.step_image(rgb, w, h, scratch, &mut out)?;
        Ok(out)
    }
}

/// One camera frame: RGB8, row-major, top row first; and, in simulation, the expert's
/// clean depth image.
#[derive(Debug, Clone, Copy)]
pub struct Frame<'a> {
    /// Pixels, 3 bytes each.
    pub rgb: &'a [u8],
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// The expert's depth image (row-major), where a simulator provides one.
    pub depth: Option<&'a [f32]>,
}

/// Why a frame gave no control.
#[derive(Debug)]
pub enum FrameError {
    /// The backbone failed or does not load.
    Backbone(BackboneError),
    /// The network failed.
    Net(NetError),
    /// The policy flies on the expert's depth image, which this frame (a real camera's) lacks.
    NoDepth,
    /// The policy's features are not this backbone's.
    BackboneMismatch {
        /// What the policy takes.
        policy: PolicyInput,
    },
}

impl fmt::Display for FrameError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match self {
            FrameError::Backbone(e) => write!(f, "{e}"),
            FrameError::Net(e) => write!(f, "policy step failed: {e}"),
            FrameError::NoDepth => {
                f.write_str("the policy flies on the expert's clean depth image, which only the simulator provides")
            }
            FrameError::BackboneMismatch { policy } => {
                write!(f, "the policy takes {policy}, the backbone gives {FEATURES} features per image")
            }
        }
    }
}

impl Error for FrameError {
    fn source(&self) -> Option<&(dyn Error + 'static)> {
        match self {
            FrameError::Backbone(e) => Some(e),
            FrameError::Net(e) => Some(e.as_ref()),
            _ => None,
        }
    }
}

impl From<BackboneError> for FrameError {
    fn from(e: BackboneError) -> Self {
        FrameError::Backbone(e)
    }
}

/// A control network behind what it needs from each frame.
pub struct FramePolicy<N> {
    net: N,
    /// The backbone and the strips it cuts each image into (feature policies only).
    backbone: Option<(Backbone, usize)>,
}

impl<N: StepNet> FramePolicy<N> {
    /// Put `net` behind its input. A feature policy loads the backbone ONNX at `backbone`,
    /// optimised for frames of `frame_size` (width, height) cut into the policy's strips;
    /// the other inputs need no backbone.
    pub fn new(net: N, backbone: &Path, frame_size: (usize, usize)) -> Result<Self, FrameError> {
        let backbone = match net.input() {
            PolicyInput::Features { strips, features } => {
                if features as usize != FEATURES {
                    return Err(FrameError::BackboneMismatch { policy: net.input() });
                }
                let strips = strips as usize;
                let b = Backbone::load(backbone, (frame_size.0 / strips).max(1), frame_size.1)?;
                Some((b, strips))
            }
            PolicyInput::Depth { .. } | PolicyInput::Rgb { .. } => None,
        };
        Ok(FramePolicy { net, backbone })
    }

    /// What the policy takes.
    pub fn input(&self) -> PolicyInput {
        self.net.input()
    }

    /// Start of a flight.
    pub fn reset(&mut self) {
        self.net.reset()
    }

    /// The control for `frame`.
    pub fn control(&mut self, frame: &Frame<'_>) -> Result<[f32; CONTROLS], FrameError> {
        let (rgb, w, h) = (frame.rgb, frame.width, frame.height);
        match (self.net.input(), &self.backbone) {
            (PolicyInput::Features { .. }, Some((b, strips))) => {
                let x = b.strip_features(rgb, w, h, *strips)?;
                self.net.step(&x).map_err(FrameError::Net)
            }
            (PolicyInput::Depth { .. }, _) => {
                let depth = frame.depth.ok_or(FrameError::NoDepth)?;
                self.net.step(depth).map_err(FrameError::Net)
            }
            (PolicyInput::Rgb { width, height }, _) => {
                let small = resize_rgb(rgb, w, h, width as usize, height as usize)?;
                self.net.step_image(&small).map_err(FrameError::Net)
            }
            (policy @ PolicyInput::Features { .. }, None) => Err(FrameError::BackboneMismatch { policy }),
        }
    }
}

impl<N: StepNet> fmt::Display for FramePolicy<N> {
    /// What the policy flies on, for logs.
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match (self.net.input(), &self.backbone) {
            (PolicyInput::Rgb { width, height }, _) => write!(f, "end to end on {width}x{height} RGB (no backbone)"),
            (PolicyInput::Depth { width, height }, _) => write!(f, "the expert's {width}x{height} depth image"),
            (_, Some((b, 1))) => write!(f, "backbone features at {}x{}", b.input_size().0, b.input_size().1),
            (_, Some((b, s))) => {
                write!(f, "backbone features of {s} strips of {}x{}", b.input_size().0, b.input_size().1)
            }
            (i, None) => write!(f, "{i}"),
        }
    }
}
