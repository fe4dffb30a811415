//! Every shipped policy in `models/` replays its golden set: the int8 blob gives exactly
//! the recorded outputs, the ONNX file (on tract) gives them within [`FLOAT_TOL`], the blob
//! stays within [`INT8_VS_FLOAT_RMS`] of the float model, and the model card's checksums
//! match the files.

use std::path::{Path, PathBuf};

use crossroom_firmware::backbone::FEATURES;
use crossroom_firmware::policy::Policy;
use crossroom_tools::dataset::sha256_hex;
use crossroom_tools::quantize::{GOLDEN_TENSORS, run_both};
use crossroom_train::{Sequence, SequenceSet};

/// Float replay tolerance (same tract, same machine class; summation order may differ
/// across CPUs' SIMD paths).
const FLOAT_TOL: f32 = 1e-4;
/// Bound on the RMS difference between the int8 and float outputs on the golden frames.
const INT8_VS_FLOAT_RMS: f64 = 0.05;

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn policies() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(models())
        .expect("models/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "onnx")
                && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("policy_"))
        })
        .collect();
    v.sort();
    v
}

fn f32s(st: &safetensors::SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("golden tensor {name}: {e}"));
    (t.shape().to_vec(), t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

#[test]
fn the_shipped_policies_include_an_lstm_and_an_fc() {
    let names: Vec<String> =
        policies().iter().filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().to_string())).collect();
    assert!(names.iter().any(|n| n == "policy_lstm"), "models/policy_lstm.onnx is missing: {names:?}");
    assert!(names.iter().any(|n| n == "policy_fc"), "models/policy_fc.onnx is missing: {names:?}");
}

#[test]
fn every_shipped_policy_replays_its_golden_set() {
    let list = policies();
    assert!(!list.is_empty(), "no policies in models/");
    for onnx in list {
        let name = onnx.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let q8 = onnx.with_extension("q8");
        let onnx_bytes = std::fs::read(&onnx).expect("onnx");
        let blob = std::fs::read(&q8).unwrap_or_else(|_| panic!("{name}: {} is missing", q8.display()));
        let policy = Policy::load(&blob, FEATURES).unwrap_or_else(|e| panic!("{name}: the blob does not load: {e}"));
        // Feature policies take backbone features; end-to-end ones the image (3·H·W values).
        let dim = policy.input_dim();
        assert!(dim == FEATURES || policy.image_size().is_some(), "{name}: takes {dim} inputs");
        // The model card names both files by checksum.
        let card: serde_json::Value =
            serde_json::from_slice(&std::fs::read(onnx.with_extension("json")).expect("model card"))
                .expect("card JSON");
        assert_eq!(card["onnx"]["sha256"].as_str(), Some(sha256_hex(&onnx_bytes).as_str()), "{name}: ONNX sha256");
        assert_eq!(card["int8"]["sha256"].as_str(), Some(sha256_hex(&blob).as_str()), "{name}: blob sha256");
        assert!(card["metrics"].is_object(), "{name}: the card has no metrics");
        // The golden set.
        let g = models().join("testdata").join(format!("{name}.golden.safetensors"));
        let bytes = std::fs::read(&g).unwrap_or_else(|_| panic!("{name}: {} is missing", g.display()));
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden parses");
        let (shape, x) = f32s(&st, GOLDEN_TENSORS[0]);
        let (_, float) = f32s(&st, GOLDEN_TENSORS[1]);
        let (_, int8) = f32s(&st, GOLDEN_TENSORS[2]);
        assert!(shape.len() == 2 && shape[1] == dim && shape[0] >= 8, "{name}: golden input shape {shape:?}");
        let set = SequenceSet { dim, seqs: vec![Sequence { x, y: vec![0.0; shape[0] * 6], source: 0 }] };
        let (f, q) = run_both(&blob, &onnx_bytes, &set, 0).expect("replay");
        assert_eq!(q, int8, "{name}: the int8 policy's outputs changed");
        let diff = f.iter().zip(&float).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(diff <= FLOAT_TOL, "{name}: the float outputs changed by {diff}");
        let rms = (q.iter().zip(&f).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / q.len() as f64).sqrt();
        assert!(rms < INT8_VS_FLOAT_RMS, "{name}: int8 vs float RMS {rms}");
    }
}
