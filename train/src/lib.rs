//! crossroom training: the paper's control networks (`fc`, `fc5`, `lstm`) in burn, its
//! training schemes for the LSTM (`f-bptt`, `s-tbptt`, `ww-tbptt`), and ONNX export and
//! import built on `tract_onnx::pb`.
//!
//! Data come in as [`SequenceSet`]s (one sequence per trajectory or recovery view); the
//! `crossroom` CLI in `crossroom-tools` loads them from recorded data sets. The trained
//! weights leave as ONNX ([`onnx::export`]) and, through the firmware's float reference, as
//! the int8 blob.

pub mod net;
pub mod onnx;
pub mod runtime;
pub mod trainer;

pub use net::{ControlNet, NetConfig, NetKind};
pub use trainer::{Checkpoints, EpochStats, Scheme, Sequence, SequenceSet, TrainConfig, TrainReport, train};

use std::path::Path;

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
    /// The loss became non-finite.
    #[error("training diverged in epoch {0} (non-finite loss); lower the learning rate")]
    Diverged(usize),
}

/// Write `bytes` to `path` atomically: a temporary name in the same directory, synced, then
/// renamed, so a crash leaves the old file or the new one, never half of one.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), TrainError> {
    use std::io::Write;
    let io = |p: &Path| {
        let p = p.display().to_string();
        move |e: std::io::Error| TrainError::Io(format!("{p}: {e}"))
    };
    let tmp = path.with_extension(format!("{}.tmp", path.extension().and_then(|e| e.to_str()).unwrap_or("")));
    {
        let mut f = std::fs::File::create(&tmp).map_err(io(&tmp))?;
        f.write_all(bytes).map_err(io(&tmp))?;
        f.sync_all().map_err(io(&tmp))?;
    }
    std::fs::rename(&tmp, path).map_err(io(path))
}
