//! `crossroom quantize`: an exported ONNX policy plus calibration frames → the firmware's
//! int8 blob (per-channel int8 weights, int8 activations with zero points, int32
//! accumulators, Q31 requantisation, lookup-table gates), and its error against the float
//! model (run by tract) on held-out frames; the model card records both. `crossroom
//! upgrade` rewrites a blob of an older format version in the current one.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};
use crossroom_firmware::frame_policy::{Int8Net, StepNet};
use crossroom_firmware::policy::blob::{self, BlobView};
use crossroom_firmware::policy::float::{FloatEncoder, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, PolicyInput};
use crossroom_train::SequenceSet;

use crate::card::{Int8Record, ModelCard};
use crate::dataset::sha256_hex;
use crate::eval::OnnxNet;

/// How close the int8 policy is to the float one.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct QuantReport {
    /// Frames compared.
    pub frames: usize,
    /// Root mean square of (int8 − float) over frames and the 6 controls.
    pub rms: f64,
    /// Largest absolute difference.
    pub max_abs: f64,
    /// RMS of the float outputs themselves (for scale).
    pub float_rms: f64,
}

fn frames_of(set: &SequenceSet, i: usize) -> Vec<Vec<f32>> {
    set.seqs[i].x.chunks_exact(set.dim).map(<[f32]>::to_vec).collect()
}

/// Quantise `onnx` (bytes of an export) with the sequences of `calibration`.
pub fn quantize(onnx: &[u8], calibration: &SequenceSet) -> Result<Vec<u8>> {
    let policy: FloatPolicy = crossroom_train::onnx::import(onnx)?;
    if calibration.dim != policy.input_dim() {
        bail!(
            "calibration frames have {} values, the policy takes {} ({})",
            calibration.dim,
            policy.input_dim(),
            policy.input
        );
    }
    let seqs: Vec<Vec<Vec<f32>>> = (0..calibration.seqs.len()).map(|i| frames_of(calibration, i)).collect();
    policy.quantize(&seqs).map_err(anyhow::Error::msg)
}

/// Run the int8 `blob` and the float `onnx` side by side over every sequence of `holdout`
/// (each from a fresh state, one frame at a time as in flight) and compare the controls.
pub fn compare(blob: &[u8], onnx: &[u8], holdout: &SequenceSet) -> Result<QuantReport> {
    let (mut sq, mut fsq, mut max_abs, mut values) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for i in 0..holdout.seqs.len() {
        let (f, q) = run_both(blob, onnx, holdout, i)?;
        for (a, b) in q.iter().zip(&f) {
            let d = (*a - *b) as f64;
            sq += d * d;
            fsq += (*b as f64).powi(2);
            max_abs = max_abs.max(d.abs());
            values += 1;
        }
    }
    if values == 0 {
        bail!("no held-out frames");
    }
    let n = values as f64;
    Ok(QuantReport { frames: values / CONTROLS, rms: (sq / n).sqrt(), max_abs, float_rms: (fsq / n).sqrt() })
}

/// The float (tract, step by step) and int8 outputs `[T·6]` over sequence `i` of `set`,
/// both networks stepped as in flight.
pub fn run_both(blob: &[u8], onnx: &[u8], set: &SequenceSet, i: usize) -> Result<(Vec<f32>, Vec<f32>)> {
    let mut q = Int8Net::load(blob)?;
    let mut f = OnnxNet::load(onnx)?;
    let (mut fo, mut qo) = (Vec::new(), Vec::new());
    for x in frames_of(set, i) {
        let (qy, fy) = match q.input() {
            // An end-to-end policy flies on the camera's bytes.
            PolicyInput::Rgb { width, height } => {
                let rgb = FloatEncoder::image_bytes(&x, width as usize, height as usize);
                (q.step_image(&rgb), f.step_image(&rgb))
            }
            _ => (q.step(&x), f.step(&x)),
        };
        qo.extend_from_slice(&qy.map_err(anyhow::Error::from_boxed)?);
        fo.extend_from_slice(&fy.map_err(anyhow::Error::from_boxed)?);
    }
    Ok((fo, qo))
}

/// What `crossroom quantize` does.
#[derive(Debug, Clone)]
pub struct QuantizeOptions {
    /// The ONNX policy.
    pub model: PathBuf,
    /// A featurised data set: calibration and held-out frames come from it.
    pub data: PathBuf,
    /// Trajectories used for calibration (16).
    pub calibration: usize,
    /// Held-out trajectories for the error report (8).
    pub holdout: usize,
    /// Output blob (default: the model's path with `.q8`).
    pub out: Option<PathBuf>,
}

impl QuantizeOptions {
    /// Quantise `model` with frames of `data`: 16 calibration trajectories, 8 held out.
    pub fn new(model: PathBuf, data: PathBuf) -> Self {
        QuantizeOptions { model, data, calibration: 16, holdout: 8, out: None }
    }
}

/// Frames per trajectory an end-to-end policy is calibrated and compared on (the float
/// encoder is slow on a CPU).
pub const IMAGE_QUANT_FRAMES: usize = 60;

/// The calibration and held-out sets, spread over the data set: every other trajectory, up
/// to the counts asked.
pub fn calibration_split(all: &SequenceSet, calibration: usize, holdout: usize) -> (SequenceSet, SequenceSet) {
    let (mut cal, mut hold) = (SequenceSet { dim: all.dim, seqs: vec![] }, SequenceSet { dim: all.dim, seqs: vec![] });
    for (i, s) in all.seqs.iter().enumerate() {
        if i % 2 == 0 && cal.seqs.len() < calibration {
            cal.seqs.push(s.clone());
        } else if i % 2 == 1 && hold.seqs.len() < holdout {
            hold.seqs.push(s.clone());
        }
    }
    (cal, hold)
}

/// What `crossroom quantize` wrote.
#[derive(Debug, Clone)]
pub struct QuantizeOutcome {
    /// The blob.
    pub blob: PathBuf,
    /// Its size.
    pub bytes: usize,
    /// Against the float model (none without held-out trajectories).
    pub report: Option<QuantReport>,
}

impl fmt::Display for QuantizeOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match &self.report {
            Some(r) => write!(
                f,
                "{} bytes → {}; int8 vs float on {} held-out frames: RMS {:.4}, max |Δ| {:.4} (float output RMS {:.3})",
                self.bytes,
                self.blob.display(),
                r.frames,
                r.rms,
                r.max_abs,
                r.float_rms
            ),
            None => write!(
                f,
                "{} bytes → {} (no held-out trajectories for an error report)",
                self.bytes,
                self.blob.display()
            ),
        }
    }
}

/// `crossroom quantize`: write the blob and record it in the model card (when there is one).
pub fn quantize_model(o: &QuantizeOptions) -> Result<QuantizeOutcome> {
    let onnx_bytes =
        crate::export::read_model_file(&o.model).with_context(|| format!("reading {}", o.model.display()))?;
    let float = crossroom_train::onnx::import(&onnx_bytes).with_context(|| o.model.display().to_string())?;
    let all = crate::sequences::load_for_policy(&o.data, &float, Some(IMAGE_QUANT_FRAMES))?;
    let (cal, hold) = calibration_split(&all, o.calibration, o.holdout);
    if cal.seqs.is_empty() {
        bail!("{} has no trajectories to calibrate on", o.data.display());
    }
    let blob = quantize(&onnx_bytes, &cal).with_context(|| format!("quantising {}", o.model.display()))?;
    let out = o.out.clone().unwrap_or_else(|| o.model.with_extension("q8"));
    crossroom_io::write_atomic(&out, &blob)?;
    let report =
        if hold.seqs.is_empty() { None } else { Some(compare(&blob, &onnx_bytes, &hold).map_err(anyhow::Error::msg)?) };
    let card_path = ModelCard::path_of(&o.model);
    if card_path.exists() {
        let mut card = ModelCard::load(&card_path)?;
        card.int8 = Some(Int8Record {
            file: file_name(&out),
            sha256: sha256_hex(&blob),
            bytes: blob.len(),
            blob_version: Some(blob::VERSION),
            calibration_trajectories: cal.seqs.len(),
            calibration_frames: cal.frames(),
            vs_float: report,
        });
        card.save(&card_path)?;
    }
    Ok(QuantizeOutcome { blob: out, bytes: blob.len(), report })
}

fn file_name(p: &Path) -> String {
    p.file_name().map(|f| f.to_string_lossy().to_string()).unwrap_or_default()
}

/// What `crossroom upgrade` did to a blob.
#[derive(Debug, Clone)]
pub struct UpgradeOutcome {
    /// The blob.
    pub blob: PathBuf,
    /// Its format version before.
    pub from_version: u16,
    /// What it takes, now recorded.
    pub input: PolicyInput,
}

impl fmt::Display for UpgradeOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        if self.from_version == blob::VERSION {
            write!(f, "{}: already version {} ({})", self.blob.display(), blob::VERSION, self.input)
        } else {
            write!(
                f,
                "{}: version {} → {}, input {} recorded (weights unchanged)",
                self.blob.display(),
                self.from_version,
                blob::VERSION,
                self.input
            )
        }
    }
}

/// `crossroom upgrade`: rewrite an int8 blob of an older format version as the current one,
/// recording its input (the model card's when there is one), weights and tables unchanged;
/// the card's checksum follows.
pub fn upgrade_blob(path: &Path) -> Result<UpgradeOutcome> {
    let bytes = crate::export::read_model_file(path).with_context(|| format!("reading {}", path.display()))?;
    let view = BlobView::parse(&bytes).with_context(|| path.display().to_string())?;
    let card_path = ModelCard::path_of(path);
    let mut card = if card_path.exists() { Some(ModelCard::load(&card_path)?) } else { None };
    let input = card.as_ref().map(ModelCard::input);
    let new = blob::write::upgrade(&bytes, input)
        .with_context(|| format!("{}: the card says it takes {input:?}", path.display()))?;
    if new != bytes {
        crossroom_io::write_atomic(path, &new)?;
    }
    if let Some(card) = card.as_mut()
        && let Some(r) = card.int8.as_mut()
        && r.file == file_name(path)
    {
        r.sha256 = sha256_hex(&new);
        r.bytes = new.len();
        r.blob_version = Some(blob::VERSION);
        card.save(&card_path)?;
    }
    Ok(UpgradeOutcome { blob: path.to_path_buf(), from_version: view.version, input: BlobView::parse(&new)?.input })
}
