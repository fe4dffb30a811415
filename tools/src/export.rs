//! `crossroom export`: a training checkpoint → an ONNX policy with its model card; and the
//! one place a policy file and its card are written together ([`write_policy`]).

use std::collections::BTreeMap;
use std::fmt;
use std::path::{Path, PathBuf};
use std::str::FromStr;

use anyhow::{Context, Result};
use crossroom_firmware::policy::float::FloatPolicy;
use crossroom_train::onnx;

use crate::card::{ExportRecord, FileRecord, ModelCard};
use crate::dataset::sha256_hex;

/// Largest policy file (ONNX or int8 blob) the tools read: far above any control network's
/// (the shipped ones are under 5 MB), so that a wrong path (`/dev/zero`) is an error, not an
/// exhausted memory.
pub const MAX_MODEL_BYTES: u64 = 256 << 20;

/// Read a policy file (ONNX or int8 blob), at most [`MAX_MODEL_BYTES`].
pub fn read_model_file(path: &Path) -> std::io::Result<Vec<u8>> {
    crossroom_io::read_capped(path, MAX_MODEL_BYTES)
}

/// ONNX metadata key holding the card's summary (as it was before the file was written).
pub const META_CARD: &str = "crossroom.card";

/// Write `policy` as ONNX at `path` and its card beside it (`NAME.json`), the card naming
/// the file by checksum; the ONNX metadata carries the card too. Returns the card written.
pub fn write_policy(path: &Path, policy: &FloatPolicy, mut card: ModelCard) -> Result<ModelCard> {
    let mut meta = BTreeMap::new();
    meta.insert(META_CARD.to_string(), serde_json::to_string(&card)?);
    let bytes = onnx::export(policy, &meta)?;
    crossroom_io::write_atomic(path, &bytes)?;
    card.onnx = Some(FileRecord {
        file: path.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default(),
        sha256: sha256_hex(&bytes),
        bytes: bytes.len(),
        opset: onnx::OPSET,
    });
    card.save(&ModelCard::path_of(path))?;
    Ok(card)
}

/// Which weights of a run.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Checkpoint {
    /// The lowest validation loss.
    #[default]
    Best,
    /// The last epoch's.
    Last,
}

impl fmt::Display for Checkpoint {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Checkpoint::Best => "best",
            Checkpoint::Last => "last",
        })
    }
}

impl FromStr for Checkpoint {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "best" => Ok(Checkpoint::Best),
            "last" => Ok(Checkpoint::Last),
            _ => Err(format!("`{s}`: expected best or last")),
        }
    }
}

/// What `crossroom export` does.
#[derive(Debug, Clone)]
pub struct ExportOptions {
    /// A training output directory (`crossroom train --out`).
    pub run: PathBuf,
    /// Which weights (best).
    pub checkpoint: Checkpoint,
    /// Destination ONNX (its card goes beside it).
    pub out: PathBuf,
}

/// `crossroom export`: returns the checkpoint read.
pub fn export(o: &ExportOptions) -> Result<PathBuf> {
    let ck = crossroom_train::checkpoint::weights_file(&o.run.join("checkpoints"), o.checkpoint == Checkpoint::Best)?;
    let bytes = read_model_file(&ck).with_context(|| format!("reading {}", ck.display()))?;
    let policy = onnx::import(&bytes).with_context(|| ck.display().to_string())?;
    let card_path = o.run.join("model.json");
    let mut card = ModelCard::load(&card_path).with_context(|| format!("the run's card, {}", card_path.display()))?;
    // A head trained on a frozen encoder (`train --encoder`) is checkpointed alone: the
    // policy is the encoder with it, taken from the run's model.onnx (or, for a run that did
    // not finish, the encoder file it names).
    let policy = match card.training.as_ref().and_then(|t| t.frozen_encoder.clone()) {
        Some(encoder) => {
            let model = o.run.join("model.onnx");
            let src = if model.is_file() { model } else { PathBuf::from(encoder) };
            let bytes = read_model_file(&src).with_context(|| format!("reading the encoder, {}", src.display()))?;
            let outer = onnx::import(&bytes).with_context(|| src.display().to_string())?;
            let frozen = crossroom_train::net::FrozenEncoder::of(&outer)?;
            frozen.compose(&policy).with_context(|| format!("{} on the encoder of {}", ck.display(), src.display()))?
        }
        None => policy,
    };
    card.exported_from = Some(ExportRecord { run: o.run.display().to_string(), checkpoint: o.checkpoint.to_string() });
    // The run's card describes its model.onnx: the exported weights get their own files.
    card.int8 = None;
    if let Some(dir) = o.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    }
    write_policy(&o.out, &policy, card)?;
    Ok(ck)
}
