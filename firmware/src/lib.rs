//! crossroom-firmware: the onboard flight software.
//!
//! The core is `no_std` and allocation-free: the MAVLink link ([`link`]) with fixed-capacity
//! camera-frame reassembly, the onboard [`camera`] seam, the integer kernels ([`quant`]), the int8 control networks
//! ([`policy`]) loaded zero-copy from a blob, the [`pilot`] and the main loop ([`runner`]).
//! Features add one job each:
//!
//! | feature | adds |
//! |---|---|
//! | `alloc` | the float reference, the quantiser and the blob writer ([`policy::float`], [`policy::blob::write`]) |
//! | `serde` | serde for the architecture and the policy's input (model cards) |
//! | `backbone` | MobileNetV2 on tract ([`backbone`]) and the one frame → control path ([`frame_policy`]) |
//! | `host` | the companion computer's UDP and serial transports ([`host`]) and `crossroom-fw` |
//! | `gstreamer` | frames from a GStreamer pipeline (`camera::gst`): `crossroom-fw --camera gst:…` |
#![cfg_attr(not(feature = "std"), no_std)]

#[cfg(feature = "alloc")]
extern crate alloc;

pub mod camera;
pub mod link;
pub mod pilot;
pub mod policy;
pub mod quant;
pub mod runner;

#[cfg(feature = "backbone")]
pub mod backbone;
#[cfg(feature = "backbone")]
pub mod frame_policy;
#[cfg(feature = "host")]
pub mod host;

pub use mavlink;
