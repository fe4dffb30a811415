//! Checkpoints that survive a crash: each epoch's files are one consistent set.
//!
//! An epoch writes its weights (`last-NNNN.onnx`), Adam's state (`optimizer-NNNN.bin`),
//! when it is the best so far `best-NNNN.onnx`, and when the run trains weights the ONNX does
//! not hold (the auxiliary depth and pose heads) `aux-NNNN.safetensors`, each crash-consistently under
//! a name of its own; then `state.json`, which names the set's files with their sha256, replaces the
//! previous one: that rename is the commit. Only then are the previous epoch's files
//! removed. A crash at any moment leaves the last committed set intact, and resuming checks
//! every file of it against `state.json` before trusting it.
//!
//! Directories written before sets existed (`last.onnx`, `best.onnx`, `optimizer.bin`
//! beside a `state.json` without `files`) still resume, unchecked.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::TrainError;
use crate::trainer::{EpochStats, TrainConfig};

/// `state.json`: the commit record of a checkpoint set.
const STATE: &str = "state.json";

/// Environment variable for fault-injection tests: abort the process in the middle of the
/// checkpoint of this epoch (0-based), after its files and before `state.json`, as a crash
/// or a `kill -9` would.
pub const ABORT_IN_CHECKPOINT_ENV: &str = "CROSSROOM_ABORT_IN_CHECKPOINT";

/// A number that JSON wrote as null (serde_json writes NaN so) read back as NaN.
pub fn nan_if_null<'de, D: serde::Deserializer<'de>>(d: D) -> Result<f64, D::Error> {
    Option::<f64>::deserialize(d).map(|v| v.unwrap_or(f64::NAN))
}

/// A file of a set, with its checksum.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetFile {
    /// Name inside the checkpoint directory.
    pub name: String,
    /// Its sha256.
    pub sha256: String,
}

/// The files of a set.
#[derive(Debug, Clone, PartialEq, Eq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SetFiles {
    /// The last epoch's weights.
    pub last: SetFile,
    /// Adam's state after it.
    pub optimizer: SetFile,
    /// The best weights so far (absent until an epoch was scored).
    pub best: Option<SetFile>,
    /// The last epoch's training-only weights, which the ONNX does not hold (the auxiliary
    /// depth and pose heads; absent without either).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub aux: Option<SetFile>,
}

/// `state.json`.
#[derive(Debug, Clone, Serialize, Deserialize)]
pub struct CheckpointState {
    /// The run's settings (a resume must match them, but for more epochs).
    pub config: TrainConfig,
    /// Every epoch so far.
    pub history: Vec<EpochStats>,
    /// The epoch of the best weights.
    pub best_epoch: usize,
    /// Their loss.
    #[serde(deserialize_with = "nan_if_null")]
    pub best_val: f64,
    /// The set's files (absent in directories written before sets existed).
    #[serde(default)]
    pub files: Option<SetFiles>,
}

/// A loaded, verified set.
pub struct Loaded {
    /// Its state.
    pub state: CheckpointState,
    /// The last weights (ONNX).
    pub last: Vec<u8>,
    /// Adam's state.
    pub optimizer: Vec<u8>,
    /// The best weights (ONNX), if any.
    pub best: Option<Vec<u8>>,
    /// The training-only weights ([`SetFiles::aux`]), if the run has them.
    pub aux: Option<Vec<u8>>,
}

fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

fn io_err(p: &Path) -> impl Fn(std::io::Error) -> TrainError + '_ {
    move |e| TrainError::Io(format!("{}: {e}", p.display()))
}

/// Write `bytes` as `name` in `dir` and describe it.
fn put(dir: &Path, name: String, bytes: &[u8]) -> Result<SetFile, TrainError> {
    crossroom_io::write_atomic(&dir.join(&name), bytes)?;
    Ok(SetFile { name, sha256: sha256_hex(bytes) })
}

/// Commit epoch `epoch`'s set: `best` is `Some` when this epoch's weights are the best so
/// far (else the previous set's best stays referenced); `aux` the training-only weights.
pub fn save(
    dir: &Path,
    epoch: usize,
    last: &[u8],
    best: Option<&[u8]>,
    optimizer: &[u8],
    aux: Option<&[u8]>,
    mut state: CheckpointState,
) -> Result<(), TrainError> {
    std::fs::create_dir_all(dir).map_err(io_err(dir))?;
    let previous = read_state(dir)?.and_then(|s| s.files);
    let last = put(dir, format!("last-{epoch:04}.onnx"), last)?;
    let optimizer = put(dir, format!("optimizer-{epoch:04}.bin"), optimizer)?;
    let best = match best {
        Some(b) => Some(put(dir, format!("best-{epoch:04}.onnx"), b)?),
        None => previous.as_ref().and_then(|p| p.best.clone()),
    };
    let aux = aux.map(|a| put(dir, format!("aux-{epoch:04}.safetensors"), a)).transpose()?;
    if std::env::var(ABORT_IN_CHECKPOINT_ENV).ok().and_then(|v| v.parse::<usize>().ok()) == Some(epoch) {
        eprintln!("{ABORT_IN_CHECKPOINT_ENV}={epoch}: aborting in the middle of the checkpoint");
        std::process::abort();
    }
    let files = SetFiles { last, optimizer, best, aux };
    state.files = Some(files.clone());
    let text = serde_json::to_vec_pretty(&state).map_err(|e| TrainError::Io(e.to_string()))?;
    crossroom_io::write_atomic(&dir.join(STATE), &text)?;
    // Committed: the files of earlier sets (and of a set a crash left uncommitted) go.
    let keep = [&files.last.name, &files.optimizer.name]
        .into_iter()
        .chain(files.best.as_ref().map(|b| &b.name))
        .chain(files.aux.as_ref().map(|a| &a.name));
    let keep: Vec<&String> = keep.collect();
    if let Ok(entries) = std::fs::read_dir(dir) {
        for e in entries.flatten() {
            let name = e.file_name().to_string_lossy().to_string();
            let ours = ["last-", "optimizer-", "best-", "aux-"].iter().any(|p| name.starts_with(p));
            if ours && !keep.contains(&&name) {
                let _ = std::fs::remove_file(e.path());
            }
        }
    }
    Ok(())
}

fn read_state(dir: &Path) -> Result<Option<CheckpointState>, TrainError> {
    let p = dir.join(STATE);
    if !p.exists() {
        return Ok(None);
    }
    let bytes = std::fs::read(&p).map_err(io_err(&p))?;
    serde_json::from_slice(&bytes).map(Some).map_err(|e| TrainError::Io(format!("{}: {e}", p.display())))
}

fn read_checked(dir: &Path, f: &SetFile) -> Result<Vec<u8>, TrainError> {
    let p = dir.join(&f.name);
    let bytes = std::fs::read(&p).map_err(io_err(&p))?;
    let actual = sha256_hex(&bytes);
    if actual != f.sha256 {
        return Err(TrainError::Io(format!(
            "checkpoint {} has sha256 {actual}, but {STATE} names {}: the set is inconsistent",
            p.display(),
            f.sha256
        )));
    }
    Ok(bytes)
}

/// The committed set in `dir`, every file checked against `state.json`; `None` if there is
/// none.
pub fn load(dir: &Path) -> Result<Option<Loaded>, TrainError> {
    // A run killed mid-checkpoint left its temporaries: they are not part of any set.
    crossroom_io::remove_stale_temporaries(dir, crossroom_io::STALE_TEMPORARY).map_err(io_err(dir))?;
    let Some(state) = read_state(dir)? else { return Ok(None) };
    let (last, optimizer, best, aux) = match &state.files {
        Some(f) => (
            read_checked(dir, &f.last)?,
            read_checked(dir, &f.optimizer)?,
            f.best.as_ref().map(|b| read_checked(dir, b)).transpose()?,
            f.aux.as_ref().map(|a| read_checked(dir, a)).transpose()?,
        ),
        None => {
            let read = |n: &str| std::fs::read(dir.join(n)).map_err(io_err(&dir.join(n)));
            let best = if dir.join("best.onnx").exists() { Some(read("best.onnx")?) } else { None };
            (read("last.onnx")?, read("optimizer.bin")?, best, None)
        }
    };
    Ok(Some(Loaded { state, last, optimizer, best, aux }))
}

/// The weights file of a run's checkpoints: `best` or else the last (`crossroom export`).
pub fn weights_file(dir: &Path, best: bool) -> Result<PathBuf, TrainError> {
    let name = match read_state(dir)?.and_then(|s| s.files) {
        Some(f) if best => f.best.map(|b| b.name).ok_or_else(|| TrainError::Io("no best weights yet".into()))?,
        Some(f) => f.last.name,
        None => (if best { "best.onnx" } else { "last.onnx" }).to_string(),
    };
    Ok(dir.join(name))
}
