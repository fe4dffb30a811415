//! crossroom-firmware: the onboard flight software.
//!
//! The core is `no_std` and allocation-free: the MAVLink link ([`link`]) with fixed-capacity
//! camera-frame reassembly, the integer kernels ([`quant`]) and the int8 control networks
//! ([`policy`]) loaded zero-copy from a blob. With feature `std` it also provides the companion-computer
//! transports ([`host`]) and the `crossroom-fw` binary.
#![cfg_attr(not(feature = "std"), no_std)]

pub mod link;
pub mod pilot;
pub mod policy;
pub mod quant;
pub mod runner;

#[cfg(feature = "std")]
pub mod backbone;
#[cfg(feature = "std")]
pub mod host;

pub use mavlink;
