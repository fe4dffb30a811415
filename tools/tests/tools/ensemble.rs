//! `crossroom ensemble` on the shipped lstm: the merged ONNX, on tract, steers as the mean
//! of its members frame for frame on the golden camera frames, and onnxruntime agrees with
//! tract on it; its int8 blob stays within
//! the shipped policies' bound of its float model; its card names its members.

use std::path::{Path, PathBuf};

use crossroom_firmware::frame_policy::StepNet;
use crossroom_firmware::policy::PolicyInput;
use crossroom_firmware::policy::float::{FloatEncoder, FloatLayer};
use crossroom_tools::card::ModelCard;
use crossroom_tools::dataset::sha256_hex;
use crossroom_tools::eval::OnnxNet;
use crossroom_tools::golden::GOLDEN_TENSORS;
use crossroom_tools::quantize::run_both;
use crossroom_train::{Sequence, SequenceSet};

/// tract against the members' mean: other summation orders in a 200-unit LSTM.
const MEAN_TOL: f32 = 1e-4;
/// The shipped policies' int8-against-float bound (`models.rs`).
const INT8_VS_FLOAT_RMS: f64 = 0.05;

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

/// The golden frames of `models/NAME` as one sequence.
fn golden_frames(name: &str) -> SequenceSet {
    let bytes = std::fs::read(models().join(format!("testdata/{name}.golden.safetensors"))).expect("golden set");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden parses");
    let (shape, x) = crate::models::f32s(&st, GOLDEN_TENSORS[0]);
    let (n, dim) = (shape[0], shape[1]);
    SequenceSet { dim, seqs: vec![Sequence { x, y: vec![0.0; n * 6], source: 0, depth: Vec::new(), pose: Vec::new() }] }
}

/// The policy at `onnx` on tract, from a zero state, on `set`'s one sequence (as camera
/// bytes for an end-to-end policy).
fn fly(onnx: &Path, set: &SequenceSet) -> Vec<[f32; 6]> {
    let mut net = OnnxNet::load(&std::fs::read(onnx).expect("onnx")).expect("loads on tract");
    let input = net.input();
    set.seqs[0]
        .x
        .chunks_exact(set.dim)
        .map(|x| match input {
            PolicyInput::Rgb { width, height } => {
                net.step_image(&FloatEncoder::image_bytes(x, width as usize, height as usize))
            }
            _ => net.step(x),
        })
        .map(|y| y.expect("steps"))
        .collect()
}

/// `y` of the LSTM policy at `onnx` on `set`'s one sequence from a zero state, run by
/// onnxruntime (`tests/python/onnx_run.py`).
fn onnxruntime_outputs(onnx: &Path, set: &SequenceSet, hidden: usize) -> Vec<f32> {
    let py = std::env::var_os("CROSSROOM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    assert!(py.exists(), "no Python with onnxruntime: run ./run test (creates .venv) or set CROSSROOM_PYTHON");
    let dir = tempfile::tempdir().expect("tempdir");
    let x = &set.seqs[0].x;
    let zeros = vec![0.0f32; 2 * hidden];
    let bytes = |v: &[f32]| v.iter().flat_map(|f| f.to_le_bytes()).collect::<Vec<u8>>();
    let (xb, zb) = (bytes(x), bytes(&zeros));
    fn view(shape: Vec<usize>, b: &[u8]) -> safetensors::tensor::TensorView<'_> {
        safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape, b).expect("a tensor view")
    }
    let tensors = vec![
        ("0/x".to_string(), view(vec![x.len() / set.dim, 1, set.dim], &xb)),
        ("0/h0".to_string(), view(vec![2, 1, hidden], &zb)),
        ("0/c0".to_string(), view(vec![2, 1, hidden], &zb)),
    ];
    let (inp, outp) = (dir.path().join("in.safetensors"), dir.path().join("out.safetensors"));
    std::fs::write(&inp, safetensors::serialize(tensors, None).expect("serialises")).expect("writes");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../tests/python/onnx_run.py");
    let out = std::process::Command::new(&py).arg(script).arg(&inp).arg(&outp).arg(onnx).output().expect("python");
    assert!(out.status.success(), "onnxruntime failed: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&outp).expect("outputs");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("outputs parse");
    let y = st.tensor("0/y").expect("onnxruntime gave y");
    y.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect()
}

#[test]
fn the_merged_rc1_lstm_flies_as_its_members_mean_and_quantises() {
    let dir = tempfile::tempdir().expect("tempdir");
    let a = models().join("policy_rc1_lstm.onnx");
    // A second member of the same shape: the shipped head with other weights.
    let mut other = crossroom_train::onnx::import(&std::fs::read(&a).expect("onnx")).expect("imports");
    for layer in &mut other.layers {
        match layer {
            FloatLayer::Lstm(l) => l.wx.iter_mut().for_each(|w| *w *= 0.8),
            FloatLayer::Dense(d) => d.b.iter_mut().for_each(|b| *b += 0.05),
        }
    }
    let b = dir.path().join("other.onnx");
    let card = ModelCard::load(&a.with_extension("json")).expect("the shipped card");
    crossroom_tools::export::write_policy(&b, &other, card.clone()).expect("writes");
    let e = dir.path().join("mean.onnx");
    let written = crossroom_tools::ensemble::ensemble(&[a.clone(), b.clone()], &e).expect("merges");
    assert_eq!((written.members, written.hidden), (2, 200));

    let set = golden_frames("policy_rc1_lstm");
    let (fa, fb, fe) = (fly(&a, &set), fly(&b, &set), fly(&e, &set));
    let mut apart = 0.0f32;
    for (i, ((ya, yb), ye)) in fa.iter().zip(&fb).zip(&fe).enumerate() {
        for k in 0..6 {
            let mean = 0.5 * (ya[k] + yb[k]);
            assert!((ye[k] - mean).abs() <= MEAN_TOL, "frame {i}, control {k}: {} against the mean {mean}", ye[k]);
            apart = apart.max((ya[k] - yb[k]).abs());
        }
    }
    assert!(apart > 0.01, "the two members must steer apart for the mean to say anything ({apart})");

    // The merged card holds both members' cards and checksums; the network is 200 wide.
    let merged = ModelCard::load(&e.with_extension("json")).expect("the merged card");
    assert_eq!(merged.architecture.hidden, 200);
    assert!(merged.training.is_none(), "no run of its own");
    let sums: Vec<&str> = merged.ensemble.iter().map(|m| m.sha256.as_str()).collect();
    let sum = |p: &Path| sha256_hex(&std::fs::read(p).expect("member"));
    assert_eq!(sums, [sum(&a), sum(&b)]);
    assert_eq!(*merged.ensemble[0].card, card);

    // Its int8 blob (calibrated on the golden frames) against its float model on them.
    let policy = crossroom_train::onnx::import(&std::fs::read(&e).expect("onnx")).expect("imports");
    let frames: Vec<Vec<f32>> = set.seqs[0].x.chunks_exact(set.dim).map(<[f32]>::to_vec).collect();
    let blob = policy.quantize(&[frames]).expect("quantises");
    let (f, q) = run_both(&blob, &std::fs::read(&e).expect("onnx"), &set, 0).expect("replays");
    let rms = (q.iter().zip(&f).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / q.len() as f64).sqrt();
    assert!(rms < INT8_VS_FLOAT_RMS, "int8 against float RMS {rms}");
}

#[test]
fn onnxruntime_flies_the_shipped_ensemble_as_tract_does() {
    let onnx = models().join("policy_lstm.onnx");
    let card = ModelCard::load(&onnx.with_extension("json")).expect("the shipped card");
    assert_eq!((card.ensemble.len(), card.architecture.hidden), (2, 200), "two 100-unit heads as one");
    // onnxruntime, the second consumer of the export, on the golden camera frames as one
    // sequence, against tract stepping them one by one.
    let set = golden_frames("policy_lstm");
    let ort = onnxruntime_outputs(&onnx, &set, card.architecture.hidden);
    let tract: Vec<f32> = fly(&onnx, &set).into_iter().flatten().collect();
    let diff = ort.iter().zip(&tract).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
    assert!(ort.len() == tract.len() && diff <= MEAN_TOL, "onnxruntime against tract: {diff}");
}
