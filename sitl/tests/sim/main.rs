//! The SITL: batched rendering, the camera, the CLI, the expert, the landing gear.
//!
//! One test binary for the crate rather than one per file: each links the whole stack
//! (100-140 MB apiece), and one binary keeps CI's disk and link time down. Each module
//! is what was a file of its own; `cargo test --test sim -- MODULE::` runs one.

mod batch;
mod camera;
mod cli;
mod expert;
mod landing_gear;
