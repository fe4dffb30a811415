//! crossroom training: the paper's control networks (`fc`, `fc5`, `lstm`) in burn, its
//! training schemes for the LSTM (`f-bptt`, `s-tbptt`, `ww-tbptt`), and ONNX export and
//! import built on `tract_onnx::pb`.
//!
//! Data come in as [`SequenceSet`]s (one sequence per trajectory or recovery view); the
//! `crossroom` CLI in `crossroom-tools` loads them from recorded data sets. The trained
//! weights leave as ONNX ([`onnx::export`]) and, through the firmware's float reference, as
//! the int8 blob.

pub mod augment;
pub mod backend;
pub mod checkpoint;
pub mod net;
pub mod onnx;
pub mod runtime;
pub mod trainer;

pub use backend::ComputeBackend;
pub use net::{Arch, ControlNet, NetConfig};
pub use trainer::{
    Checkpoints, ClipScope, ControlLoss, EpochStats, PAPER_WINDOWS_PER_EPOCH, Sampling, Scheme, Sequence, SequenceSet,
    TrainConfig, TrainReport, train,
};

/// Flush denormal floats to zero on this thread (x86-64: MXCSR FTZ and DAZ; elsewhere a
/// no-op).
///
/// Why: Adam's first moment of a weight whose input is often zero (MobileNetV2 features are
/// sparse) decays by 0.9 per step into the denormal range, where every multiply costs ~100×;
/// a profile of `crossroom train` on RC1 showed burn-flex's elementwise ops at 80 % of the
/// time and one epoch of `fc` taking minutes instead of seconds. Training does not need
/// numbers below 1e-38.
#[allow(unsafe_code)]
pub fn flush_denormals() {
    #[cfg(target_arch = "x86_64")]
    // SAFETY: setting the FTZ (bit 15) and DAZ (bit 6) bits of MXCSR only changes how this
    // thread rounds subnormal results; SSE2 is baseline on x86-64.
    #[allow(deprecated)]
    unsafe {
        use std::arch::x86_64::{_mm_getcsr, _mm_setcsr};
        _mm_setcsr(_mm_getcsr() | (1 << 15) | (1 << 6));
    }
}

/// [`flush_denormals`] on this thread and on every thread of rayon's global pool (which
/// burn-flex computes on). Call before training; idempotent.
pub fn init_compute_threads() {
    flush_denormals();
    static ONCE: std::sync::Once = std::sync::Once::new();
    ONCE.call_once(|| {
        // Fails only if the pool was already built, in which case its threads keep their mode.
        let _ = rayon::ThreadPoolBuilder::new().start_handler(|_| flush_denormals()).build_global();
    });
}

/// Why training, export or import failed.
#[derive(Debug, thiserror::Error)]
pub enum TrainError {
    /// The data do not fit the network or are empty.
    #[error("data: {0}")]
    Data(String),
    /// Invalid settings.
    #[error("config: {0}")]
    Config(String),
    /// A network that does not match what was asked for.
    #[error("model: {0}")]
    Model(String),
    /// A malformed or foreign ONNX file.
    #[error("onnx: {0}")]
    Onnx(String),
    /// Reading or writing files.
    #[error("io: {0}")]
    Io(String),
    /// Writing a file (checkpoint, history).
    #[error(transparent)]
    Write(#[from] crossroom_io::WriteError),
    /// The loss became non-finite.
    #[error("training diverged in epoch {0} (non-finite loss); lower the learning rate")]
    Diverged(usize),
}
