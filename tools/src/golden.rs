//! `crossroom golden`: freeze a model's behaviour on recorded frames as a test set
//! (`models/testdata/NAME.golden.safetensors`), which `tools/tests/tools/models.rs` replays: the
//! input frames, the float model's outputs (tract) and the int8 blob's.

use std::path::PathBuf;

use anyhow::{Context, Result};
use crossroom_firmware::policy::CONTROLS;
use crossroom_train::{Sequence, SequenceSet};

use crate::quantize::run_both;

/// Names of the golden set's tensors: input features, float (tract) and int8 outputs.
pub const GOLDEN_TENSORS: [&str; 3] = ["features", "float", "int8"];

/// Run both models over the frames of `set`'s first sequence and serialise the inputs and
/// both outputs (safetensors: `features` [T, D], `float` [T, 6], `int8` [T, 6]).
pub fn golden_set(blob: &[u8], onnx: &[u8], set: &SequenceSet) -> Result<Vec<u8>> {
    let (float, int8) = run_both(blob, onnx, set, 0)?;
    let s = set.seqs.first().context("no sequence for the golden set")?;
    let t = s.len();
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let bufs = [(bytes(&s.x), vec![t, set.dim]), (bytes(&float), vec![t, CONTROLS]), (bytes(&int8), vec![t, CONTROLS])];
    let views = GOLDEN_TENSORS
        .iter()
        .zip(&bufs)
        .map(|(n, (b, shape))| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b).map(|v| (n.to_string(), v))
        })
        .collect::<Result<Vec<_>, _>>()?;
    Ok(safetensors::serialize(views, None)?)
}

/// What `crossroom golden` does.
#[derive(Debug, Clone)]
pub struct GoldenOptions {
    /// The ONNX policy (its int8 blob is the same path with `.q8`).
    pub model: PathBuf,
    /// A featurised data set to take the input frames from.
    pub data: PathBuf,
    /// Trajectory index in the data set (0).
    pub trajectory: usize,
    /// Frames (40).
    pub frames: usize,
    /// Output (default: `models/testdata/NAME.golden.safetensors`).
    pub out: Option<PathBuf>,
}

impl GoldenOptions {
    /// The first 40 frames of the data set's first trajectory.
    pub fn new(model: PathBuf, data: PathBuf) -> Self {
        GoldenOptions { model, data, trajectory: 0, frames: 40, out: None }
    }
}

/// `crossroom golden`: writes the set; returns its path and the frames in it.
pub fn golden(o: &GoldenOptions) -> Result<(PathBuf, usize)> {
    let onnx_bytes =
        crate::export::read_model_file(&o.model).with_context(|| format!("reading {}", o.model.display()))?;
    let q8 = o.model.with_extension("q8");
    let blob = crate::export::read_model_file(&q8)
        .with_context(|| format!("reading {} (run crossroom quantize first)", q8.display()))?;
    let float = crossroom_train::onnx::import(&onnx_bytes).with_context(|| o.model.display().to_string())?;
    let all = crate::sequences::load_for_policy(&o.data, &float, Some(o.frames))?;
    let s = all.seqs.get(o.trajectory).with_context(|| format!("the data set has no trajectory {}", o.trajectory))?;
    let n = o.frames.min(s.len());
    let set = SequenceSet {
        dim: all.dim,
        seqs: vec![Sequence {
            x: s.x[..n * all.dim].to_vec(),
            y: s.y[..n * CONTROLS].to_vec(),
            source: 0,
            depth: Vec::new(),
            pose: Vec::new(),
        }],
    };
    let g = golden_set(&blob, &onnx_bytes, &set)?;
    let name = o.model.file_stem().map_or("policy".into(), |s| s.to_string_lossy().to_string());
    let out =
        o.out.clone().unwrap_or_else(|| PathBuf::from("models/testdata").join(format!("{name}.golden.safetensors")));
    if let Some(d) = out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(d).with_context(|| format!("creating {}", d.display()))?;
    }
    crossroom_io::write_atomic(&out, &g)?;
    Ok((out, n))
}
