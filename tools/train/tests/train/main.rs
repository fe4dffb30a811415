//! crossroom-train: learning on small sets, ONNX parity and input checks, training schemes.
//!
//! One test binary for the crate rather than one per file: each links the whole stack
//! (100-140 MB apiece), and one binary keeps CI's disk and link time down. Each module
//! is what was a file of its own; `cargo test --test train -- MODULE::` runs one.

mod control_loss;
mod depth_aux;
mod learning;
mod onnx_input;
mod parity;
mod pose_aux;
mod schemes;
