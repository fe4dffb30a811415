//! Flights across processes over MAVLink with real peers: the full stack, the GCS, MAVProxy, serial, GStreamer, faults, the aarch64 build.
//!
//! One test binary for the crate rather than one per file: each links the whole stack
//! (100-140 MB apiece), and one binary keeps CI's disk and link time down. Each module
//! is what was a file of its own; `cargo test --test end_to_end -- MODULE::` runs one.

mod aarch64;
mod access;
mod closed_loop;
mod faults;
mod flight_phases;
mod full_stack;
mod gcs;
mod gstreamer_camera;
mod mavproxy;
mod serial;
mod shipped_policy;
