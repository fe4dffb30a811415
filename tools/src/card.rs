//! The model card: `NAME.json` beside `NAME.onnx` and `NAME.q8`, a shipped format. One
//! typed, versioned struct ([`ModelCard`]) that every writer (`train`, `export`,
//! `quantize`, `eval --update-card`, `upgrade`) and every reader uses.
//!
//! Schema [`CARD_SCHEMA`] (2) is written. Cards without a `schema` field are schema 1 (every
//! card before it existed) and are migrated when read ([`ModelCard::from_json`]): the network's
//! `input_dim`/`image` and the card's `input` kind become the recorded [`PolicyInput`], a
//! `val_loss_note` becomes a note. A card of any other schema is refused with its number.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use crossroom_firmware::policy::PolicyInput;
use crossroom_train::{NetConfig, TrainConfig};
use serde::{Deserialize, Serialize};

use crate::quantize::QuantReport;
use crate::record::DatasetSpec;

/// The schema version written.
pub const CARD_SCHEMA: u32 = 2;

/// Why a card could not be read or written.
#[derive(Debug, thiserror::Error)]
pub enum CardError {
    /// Reading the file.
    #[error("model card {path}: {source}")]
    Io {
        /// The card.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A schema this build does not read.
    #[error("model card {path} has schema {found}; this build reads schemas 1 to {CARD_SCHEMA}")]
    Schema {
        /// The card.
        path: String,
        /// Its schema.
        found: u64,
    },
    /// Not a valid card of its schema.
    #[error("model card {path}: {message}")]
    Invalid {
        /// The card.
        path: String,
        /// What is wrong.
        message: String,
    },
    /// Writing the card.
    #[error(transparent)]
    Write(#[from] crossroom_io::WriteError),
}

/// What a policy is, how it was made and how it flies.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ModelCard {
    /// [`CARD_SCHEMA`].
    pub schema: u32,
    /// The network, with what it takes each frame (`architecture.input`).
    pub architecture: NetConfig,
    /// Every K-th recorded frame was trained on.
    #[serde(default = "one")]
    pub frame_stride: usize,
    /// Trained with the recovery cameras' views.
    #[serde(default)]
    pub recovery_cameras: bool,
    /// The training run.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub training: Option<TrainingRecord>,
    /// Validation and flight results.
    #[serde(default)]
    pub metrics: Metrics,
    /// The ONNX file.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub onnx: Option<FileRecord>,
    /// The int8 blob.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub int8: Option<Int8Record>,
    /// Which checkpoint of which run `crossroom export` copied.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub exported_from: Option<ExportRecord>,
    /// The commands that made it, in order (for policies shipped in `models/`).
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub lineage: Vec<String>,
    /// The named room set this policy was chosen on among the others tried (`rc2-val`;
    /// `rc2-unknown` for `policy_rc2_e2e_fc`, chosen before `rc2-val` existed): its scores
    /// there are not held-out scores. `None`: not recorded. Written by hand when a policy
    /// ships, with its `lineage`; an optional field, so the schema stays 2.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub chosen_on: Option<String>,
    /// The policies this one averages (`crossroom ensemble`), each with its card: the
    /// merged network has no training run of its own. An optional field, so the schema
    /// stays 2.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub ensemble: Vec<EnsembleMember>,
}

/// A member of an ensemble ([`ModelCard::ensemble`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct EnsembleMember {
    /// The member's ONNX file, as it was given.
    pub file: String,
    /// Its sha256.
    pub sha256: String,
    /// Its card, as it was when merged.
    pub card: Box<ModelCard>,
}

fn one() -> usize {
    1
}

/// A training run.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TrainingRecord {
    /// Every setting.
    pub config: TrainConfig,
    /// The data sets.
    pub data: Vec<DataRecord>,
    /// Training sequences (trajectories and recovery views).
    pub train_sequences: usize,
    /// Training frames.
    pub train_frames: usize,
    /// Validation sequences.
    pub val_sequences: usize,
    /// Validation frames.
    pub val_frames: usize,
    /// The ONNX policy fine-tuned from.
    pub init: Option<String>,
    /// The end-to-end policy whose encoder was frozen (only the head was trained; `config`
    /// is the head's, on the encoder's features).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub frozen_encoder: Option<String>,
    /// Where it computed (flex, the CPU, for cards written before the choice existed).
    #[serde(default)]
    pub backend: crossroom_train::ComputeBackend,
    /// Epochs run.
    pub epochs_run: usize,
    /// Stopped by early stopping.
    pub stopped_early: bool,
    /// Wall time (s).
    pub wall_s: f64,
    /// The machine.
    pub machine: String,
}

/// A data set trained on.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DataRecord {
    /// Its directory.
    pub dir: String,
    /// Its spec.
    #[serde(default)]
    pub spec: Option<DatasetSpec>,
    /// The spec's hash.
    #[serde(default)]
    pub spec_hash: Option<String>,
    /// Frames.
    #[serde(default)]
    pub frames: Option<usize>,
    /// Trajectories.
    #[serde(default)]
    pub trajectories: Option<usize>,
}

/// Validation and flight results.
#[derive(Debug, Clone, Default, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Metrics {
    /// The epoch kept.
    #[serde(default)]
    pub best_epoch: Option<usize>,
    /// Its validation loss (training loss when nothing was held out).
    #[serde(default)]
    pub val_loss: Option<f64>,
    /// The validation loss of predicting the training mean.
    #[serde(default)]
    pub val_loss_predict_mean: Option<f64>,
    /// Flights, by "ROOMS KIND PATH" (e.g. `rc1 int8 in process`).
    #[serde(default)]
    pub flights: BTreeMap<String, FlightRecord>,
    /// Remarks on the numbers.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub notes: Vec<String>,
}

/// A set of evaluation flights.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FlightRecord {
    /// Crossed / flown, e.g. `18/18`.
    pub success: String,
    /// Mean imitation loss.
    pub imitation_loss: Option<f64>,
    /// Mean largest y.
    pub max_y: Option<f64>,
    /// Start (x, z).
    pub start: [f32; 2],
    /// Wall time (s).
    pub wall_s: f64,
    /// The machine.
    pub machine: String,
}

/// A model file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FileRecord {
    /// File name (beside the card).
    pub file: String,
    /// Its sha256.
    pub sha256: String,
    /// Its size.
    pub bytes: usize,
    /// ONNX opset.
    pub opset: i64,
}

/// The int8 blob.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Int8Record {
    /// File name (beside the card).
    pub file: String,
    /// Its sha256.
    pub sha256: String,
    /// Its size.
    pub bytes: usize,
    /// Blob format version (absent: written before version 3).
    #[serde(default)]
    pub blob_version: Option<u16>,
    /// Calibration trajectories.
    pub calibration_trajectories: usize,
    /// Calibration frames.
    pub calibration_frames: usize,
    /// Against the float model on held-out frames.
    pub vs_float: Option<QuantReport>,
}

/// Where an export came from.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct ExportRecord {
    /// The training directory.
    pub run: String,
    /// `best` or `last`.
    pub checkpoint: String,
}

/// `None` for a NaN (JSON has no NaN).
pub fn finite(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

impl ModelCard {
    /// A card for a freshly trained `architecture`.
    pub fn new(architecture: NetConfig) -> Self {
        ModelCard {
            schema: CARD_SCHEMA,
            architecture,
            frame_stride: 1,
            recovery_cameras: false,
            training: None,
            metrics: Metrics::default(),
            onnx: None,
            int8: None,
            exported_from: None,
            lineage: Vec::new(),
            chosen_on: None,
            ensemble: Vec::new(),
        }
    }

    /// The training runs behind the policy: its own, or each ensemble member's (in order,
    /// through nested ensembles).
    pub fn trainings(&self) -> Vec<&TrainingRecord> {
        let mut all: Vec<&TrainingRecord> = self.training.iter().collect();
        for m in &self.ensemble {
            all.extend(m.card.trainings());
        }
        all
    }

    /// What the policy takes each frame.
    pub fn input(&self) -> PolicyInput {
        self.architecture.input
    }

    /// The card of the model at `model` (`NAME.onnx` or `NAME.q8` → `NAME.json`).
    pub fn path_of(model: &Path) -> PathBuf {
        model.with_extension("json")
    }

    /// Read a card (any schema this build reads; older ones are migrated).
    pub fn load(path: &Path) -> Result<Self, CardError> {
        let bytes = crossroom_io::read_capped(path, 16 << 20)
            .map_err(|source| CardError::Io { path: path.display().to_string(), source })?;
        Self::from_json(&bytes, &path.display().to_string())
    }

    /// Parse a card's JSON; `path` names it in errors.
    pub fn from_json(bytes: &[u8], path: &str) -> Result<Self, CardError> {
        let invalid = |m: String| CardError::Invalid { path: path.into(), message: m };
        let mut v: serde_json::Value = serde_json::from_slice(bytes).map_err(|e| invalid(e.to_string()))?;
        if !v.is_object() {
            return Err(invalid("not a JSON object".into()));
        }
        let schema = match v.get("schema") {
            None => 1,
            Some(s) => s.as_u64().ok_or_else(|| invalid(format!("schema {s} is not a number")))?,
        };
        match schema {
            1 => migrate_v1(&mut v).map_err(invalid)?,
            s if s == u64::from(CARD_SCHEMA) => {}
            found => return Err(CardError::Schema { path: path.into(), found }),
        }
        serde_json::from_value(v).map_err(|e| invalid(e.to_string()))
    }

    /// The card's JSON (pretty).
    pub fn to_json(&self) -> String {
        // A card is plain data (no maps with non-string keys): serialising cannot fail.
        serde_json::to_string_pretty(self).unwrap_or_default()
    }

    /// Write the card crash-consistently.
    pub fn save(&self, path: &Path) -> Result<(), CardError> {
        Ok(crossroom_io::write_atomic(path, self.to_json().as_bytes())?)
    }
}

/// Schema 1 → 2, in place, as JSON.
fn migrate_v1(v: &mut serde_json::Value) -> Result<(), String> {
    use serde_json::{Value, json};
    let Some(card) = v.as_object_mut() else { return Err("not a JSON object".into()) };
    card.insert("schema".into(), json!(CARD_SCHEMA));
    // The old top-level input kind: the network's `input_dim`/`image` say the rest.
    let kind = card.remove("input");
    if let Some(arch) = card.get("architecture") {
        let net: NetConfig = serde_json::from_value(arch.clone()).map_err(|e| format!("architecture: {e}"))?;
        let agrees = matches!(
            (kind.as_ref().and_then(Value::as_str), net.input),
            (None, _)
                | (Some("features"), PolicyInput::Features { .. })
                | (Some("depth"), PolicyInput::Depth { .. })
                | (Some("rgb"), PolicyInput::Rgb { .. })
        );
        if !agrees {
            return Err(format!("its input {kind:?} does not match its network's input {}", net.input));
        }
        card.insert("architecture".into(), serde_json::to_value(net).map_err(|e| e.to_string())?);
    }
    if let Some(Value::Object(t)) = card.get_mut("training")
        && let Some(Value::Array(data)) = t.get_mut("data")
    {
        for d in data.iter_mut().filter_map(Value::as_object_mut) {
            // An early card's misnamed, always-null hash.
            if let Some(h) = d.remove("spec_sha256").filter(|h| !h.is_null()) {
                d.insert("spec_hash".into(), h);
            }
        }
    }
    if let Some(Value::Object(m)) = card.get_mut("metrics")
        && let Some(note) = m.remove("val_loss_note")
    {
        m.insert("notes".into(), json!([note]));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_card_of_another_schema_is_refused_with_its_number() {
        let e = ModelCard::from_json(br#"{"schema": 7, "architecture": {}}"#, "x.json").expect_err("schema 7");
        assert!(matches!(e, CardError::Schema { found: 7, .. }), "{e}");
        assert!(e.to_string().contains("schema 7") && e.to_string().contains("x.json"), "{e}");
        let e = ModelCard::from_json(b"[1, 2]", "y.json").expect_err("not an object");
        assert!(e.to_string().contains("y.json"), "{e}");
    }

    #[test]
    fn a_schema_1_card_migrates_and_reads_back() {
        let v1 = br#"{
            "architecture": {"hidden": 400, "image": [128, 72], "input_dim": 27648, "kind": "fc", "layers": 2},
            "input": "rgb", "frame_stride": 8, "recovery_cameras": false,
            "metrics": {"best_epoch": 1, "val_loss": 0.1, "val_loss_note": "no split", "val_loss_predict_mean": null}
        }"#;
        let c = ModelCard::from_json(v1, "v1.json").expect("migrates");
        assert_eq!(c.schema, CARD_SCHEMA);
        assert_eq!(c.input(), PolicyInput::Rgb { width: 128, height: 72 });
        assert_eq!(c.metrics.notes, ["no split"]);
        assert_eq!(ModelCard::from_json(c.to_json().as_bytes(), "v2.json").expect("reads back"), c);
        // A schema 1 card whose input kind contradicts its network is refused.
        let bad =
            br#"{"architecture": {"hidden": 100, "input_dim": 1280, "kind": "lstm", "layers": 2}, "input": "depth"}"#;
        assert!(ModelCard::from_json(bad, "bad.json").is_err());
        // Unknown fields in a schema 2 card are refused, naming them.
        let mut v: serde_json::Value = serde_json::from_str(&c.to_json()).expect("json");
        v["surprise"] = serde_json::json!(1);
        let e = ModelCard::from_json(v.to_string().as_bytes(), "s.json").expect_err("unknown field");
        assert!(e.to_string().contains("surprise"), "{e}");
    }
}
