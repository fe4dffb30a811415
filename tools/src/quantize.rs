//! `crossroom quantize`: an exported ONNX policy plus calibration frames → the firmware's
//! int8 blob (per-channel int8 weights, int8 activations with zero points, int32
//! accumulators, Q31 requantisation, lookup-table gates), and its error against the float
//! model (run by tract) on held-out frames.

use crossroom_firmware::policy::float::FloatPolicy;
use crossroom_firmware::policy::{CONTROLS, Policy};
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
    let mut q = Policy::load(blob, holdout.dim).map_err(|e| e.to_string())?;
    let f = OnnxPolicy::load(onnx, 1, 1).map_err(|e| e.to_string())?;
    let (mut sq, mut fsq, mut max_abs, mut frames) = (0.0f64, 0.0f64, 0.0f64, 0usize);
    for i in 0..holdout.seqs.len() {
        q.reset();
        let n = f.layers * f.hidden;
        let (mut h, mut c) = (vec![0.0; n], vec![0.0; n]);
        let mut ring: Vec<Vec<f32>> = Vec::new();
        for x in frames_of(holdout, i) {
            let mut qy = [0.0; CONTROLS];
            q.step(&x, &mut qy).map_err(|e| e.to_string())?;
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
            for k in 0..CONTROLS {
                let d = (qy[k] - o.y[k]) as f64;
                sq += d * d;
                fsq += (o.y[k] as f64).powi(2);
                max_abs = max_abs.max(d.abs());
            }
            frames += 1;
        }
    }
    if frames == 0 {
        return Err("no held-out frames".into());
    }
    let n = (frames * CONTROLS) as f64;
    Ok(QuantReport { frames, rms: (sq / n).sqrt(), max_abs, float_rms: (fsq / n).sqrt() })
}
