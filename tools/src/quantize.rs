//! `crossroom quantize`: an exported ONNX policy plus calibration frames → the firmware's
//! int8 blob (per-channel int8 weights, int8 activations with zero points, int32
//! accumulators, Q31 requantisation, lookup-table gates), and its error against the float
//! model (run by tract) on held-out frames.

use crossroom_firmware::policy::float::{FloatEncoder, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy};
use crossroom_train::SequenceSet;
use crossroom_train::runtime::OnnxPolicy;

/// How close the int8 policy is to the float one.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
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
pub fn quantize(onnx: &[u8], calibration: &SequenceSet) -> Result<Vec<u8>, String> {
    let policy: FloatPolicy = crossroom_train::onnx::import(onnx).map_err(|e| e.to_string())?;
    if calibration.dim != policy.input_dim {
        return Err(format!(
            "calibration frames have {} features, the policy takes {}",
            calibration.dim, policy.input_dim
        ));
    }
    let seqs: Vec<Vec<Vec<f32>>> = (0..calibration.seqs.len()).map(|i| frames_of(calibration, i)).collect();
    policy.quantize(&seqs)
}

/// Run the int8 `blob` and the float `onnx` side by side over every sequence of `holdout`
/// (each from a fresh state, one frame at a time as in flight) and compare the controls.
pub fn compare(blob: &[u8], onnx: &[u8], holdout: &SequenceSet) -> Result<QuantReport, String> {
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
        return Err("no held-out frames".into());
    }
    let n = values as f64;
    Ok(QuantReport { frames: values / CONTROLS, rms: (sq / n).sqrt(), max_abs, float_rms: (fsq / n).sqrt() })
}

/// Name of the golden set's tensors: input features, float (tract) and int8 outputs.
pub const GOLDEN_TENSORS: [&str; 3] = ["features", "float", "int8"];

/// Run both models over the frames of `set`'s first sequence and serialise the inputs and
/// both outputs (safetensors: `features` [T, D], `float` [T, 6], `int8` [T, 6]).
pub fn golden(blob: &[u8], onnx: &[u8], set: &SequenceSet) -> Result<Vec<u8>, String> {
    let (float, int8) = run_both(blob, onnx, set, 0)?;
    let s = &set.seqs[0];
    let t = s.len();
    let bytes = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let bufs = [(bytes(&s.x), vec![t, set.dim]), (bytes(&float), vec![t, CONTROLS]), (bytes(&int8), vec![t, CONTROLS])];
    let views = GOLDEN_TENSORS
        .iter()
        .zip(&bufs)
        .map(|(n, (b, shape))| {
            safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), b)
                .map(|v| (n.to_string(), v))
                .map_err(|e| e.to_string())
        })
        .collect::<Result<Vec<_>, _>>()?;
    safetensors::serialize(views, None).map_err(|e| e.to_string())
}

/// The float (tract, step by step) and int8 outputs `[T·6]` over sequence `i` of `set`.
pub fn run_both(blob: &[u8], onnx: &[u8], set: &SequenceSet, i: usize) -> Result<(Vec<f32>, Vec<f32>), String> {
    let mut q = Policy::load(blob, set.dim).map_err(|e| e.to_string())?;
    let f = OnnxPolicy::load(onnx, 1, 1).map_err(|e| e.to_string())?;
    let n = f.layers * f.hidden;
    let (mut h, mut c) = (vec![0.0; n], vec![0.0; n]);
    let mut ring: Vec<Vec<f32>> = Vec::new();
    let (mut fo, mut qo) = (Vec::new(), Vec::new());
    let mut scratch = q.image_size().map(|_| Box::new(ConvScratch::new()));
    for x in frames_of(set, i) {
        let mut qy = [0.0; CONTROLS];
        match (q.image_size(), scratch.as_mut()) {
            // An end-to-end policy flies on the camera's bytes.
            (Some((w, h)), Some(s)) => {
                q.step_image(&FloatEncoder::image_bytes(&x, w, h), w, h, s, &mut qy).map_err(|e| e.to_string())?
            }
            _ => q.step(&x, &mut qy).map_err(|e| e.to_string())?,
        }
        if ring.is_empty() {
            ring = vec![x.clone(); f.kind.frames()];
        } else {
            ring.remove(0);
            ring.push(x);
        }
        let o = f.run(&ring.concat(), &h, &c).map_err(|e| e.to_string())?;
        if !o.hn.is_empty() {
            h = o.hn;
            c = o.cn;
        }
        fo.extend_from_slice(&o.y[..CONTROLS]);
        qo.extend_from_slice(&qy);
    }
    Ok((fo, qo))
}
