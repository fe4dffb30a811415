//! crossroom's tools end to end: record, train, DAgger, shards and Slurm, the workflow, model files.
//!
//! One test binary for the crate rather than one per file: each links the whole stack
//! (100-140 MB apiece), and one binary keeps CI's disk and link time down. Each module
//! is what was a file of its own; `cargo test --test tools -- MODULE::` runs one.

mod dagger;
mod ensemble;
mod learning;
mod looks;
mod models;
mod record;
mod shard;
mod slurm;
mod workflow;
