//! Export parity: every network kind, exported to ONNX, gives burn's outputs when run by
//! tract-onnx and by Python's onnxruntime; import gives back the same weights; the firmware's
//! float reference agrees too.

use burn::tensor::{Device, Tensor, TensorData};
use crossroom_firmware::policy::PolicyInput;
use crossroom_firmware::policy::float::FloatPolicy;
use crossroom_train::net::{Arch, ControlNet, LayerState, NetConfig, values};
use crossroom_train::onnx;
use crossroom_train::runtime::{OnnxEncoder, OnnxPolicy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

/// Largest difference allowed between burn and an ONNX runtime.
const PARITY_TOL: f32 = 1e-4;

fn rand_vec(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-1.0f32..1.0)).collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len(), "lengths differ");
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn net(kind: Arch, d: usize, seed: u64) -> (NetConfig, ControlNet, Vec<u8>) {
    let cfg = NetConfig::paper(kind, PolicyInput::Features { strips: 1, features: d as u16 });
    let n = ControlNet::init(&cfg, seed, &Device::flex());
    let bytes = onnx::export(&n.to_float(&cfg), &BTreeMap::new()).expect("export");
    (cfg, n, bytes)
}

/// The small image the end-to-end parity tests use (the paper's encoder, fewer pixels).
const E2E_TEST_IMAGE: (usize, usize) = (32, 16);

fn e2e_net(kind: Arch, seed: u64) -> (NetConfig, ControlNet, Vec<u8>) {
    let (w, h) = E2E_TEST_IMAGE;
    let cfg = NetConfig::end_to_end(kind, w, h).expect("config");
    let n = ControlNet::init(&cfg, seed, &Device::flex());
    let bytes = onnx::export(&n.to_float(&cfg), &BTreeMap::new()).expect("export");
    (cfg, n, bytes)
}

/// Images in [0, 1], as the encoder sees them.
fn rand_image(rng: &mut ChaCha8Rng, n: usize) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(0.0f32..1.0)).collect()
}

fn t2(v: Vec<f32>, s: [usize; 2]) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, s), &Device::flex())
}

fn t3(v: Vec<f32>, s: [usize; 3]) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, s), &Device::flex())
}

fn state(h: &[f32], c: &[f32], layers: usize, n: usize, hid: usize) -> Vec<LayerState> {
    (0..layers)
        .map(|k| LayerState {
            h: t2(h[k * n * hid..(k + 1) * n * hid].to_vec(), [n, hid]),
            c: t2(c[k * n * hid..(k + 1) * n * hid].to_vec(), [n, hid]),
        })
        .collect()
}

fn flat(s: &[LayerState]) -> (Vec<f32>, Vec<f32>) {
    (s.iter().flat_map(|l| values(&l.h)).collect(), s.iter().flat_map(|l| values(&l.c)).collect())
}

#[test]
fn frame_networks_match_tract() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    for kind in [Arch::Fc, Arch::Fc5] {
        let d = 1280;
        let (cfg, n, bytes) = net(kind, d, 3);
        let batch = 4;
        let x = rand_vec(&mut rng, batch * d * kind.frames());
        let burn_y = values(&n.forward_frames(t2(x.clone(), [batch, d * kind.frames()])));
        let plan = OnnxPolicy::load(&bytes, 1, batch).expect("tract loads the export");
        let y = plan.run(&x, &[], &[]).expect("run").y;
        let diff = max_diff(&burn_y, &y);
        assert!(diff < PARITY_TOL, "{kind}: tract differs from burn by {diff}");
        // The import gives back the float reference the quantiser uses.
        let back = onnx::import(&bytes).expect("import");
        assert_eq!(back, n.to_float(&cfg), "{kind}: import round trip");
    }
}

#[test]
fn lstm_matches_tract_whole_window_and_step_by_step() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let d = 1280;
    let (cfg, n, bytes) = net(Arch::Lstm, d, 4);
    let (s, b, h, layers) = (7, 3, cfg.hidden, cfg.layers);
    let x = rand_vec(&mut rng, s * b * d);
    let h0: Vec<f32> = rand_vec(&mut rng, layers * b * h).iter().map(|v| v * 0.5).collect();
    let c0: Vec<f32> = rand_vec(&mut rng, layers * b * h);
    let (burn_y, burn_state) = n.forward_seq(t3(x.clone(), [s, b, d]), state(&h0, &c0, layers, b, h));
    let burn_y = values(&burn_y);
    let (burn_hn, burn_cn) = flat(&burn_state);

    // Whole window at once.
    let window = OnnxPolicy::load(&bytes, s, b).expect("tract loads the LSTM export");
    let out = window.run(&x, &h0, &c0).expect("run");
    for (name, a, e) in [("y", &out.y, &burn_y), ("hn", &out.hn, &burn_hn), ("cn", &out.cn, &burn_cn)] {
        let diff = max_diff(a, e);
        assert!(diff < PARITY_TOL, "whole window {name}: tract differs from burn by {diff}");
    }

    // One step at a time, feeding the state back.
    let step = OnnxPolicy::load(&bytes, 1, b).expect("one-step plan");
    let (mut hs, mut cs) = (h0.clone(), c0.clone());
    let mut ys = Vec::new();
    for t in 0..s {
        let o = step.run(&x[t * b * d..(t + 1) * b * d], &hs, &cs).expect("step");
        ys.extend(o.y);
        hs = o.hn;
        cs = o.cn;
    }
    let diff = max_diff(&ys, &burn_y).max(max_diff(&hs, &burn_hn)).max(max_diff(&cs, &burn_cn));
    assert!(diff < PARITY_TOL, "step by step: tract differs from burn by {diff}");

    // Control: the initial state matters, so a zero state gives another answer.
    let zero = window.run(&x, &vec![0.0; h0.len()], &vec![0.0; c0.len()]).expect("zero state");
    assert!(max_diff(&zero.y, &burn_y) > 1e-3, "a zero initial state should change the output");

    // The firmware's float reference (batch element 0, zero state) agrees with burn.
    let fp: FloatPolicy = onnx::import(&bytes).expect("import");
    assert_eq!(fp, n.to_float(&cfg));
    let mut st = fp.new_state();
    let zero_burn = values(&n.forward_seq(t3(x.clone(), [s, b, d]), n.zero_state(b, &Device::flex())).0);
    for t in 0..s {
        let y = fp.step(&mut st, &x[(t * b) * d..(t * b + 1) * d]);
        let e = &zero_burn[(t * b) * 6..(t * b) * 6 + 6];
        assert!(max_diff(&y, e) < PARITY_TOL, "float reference differs from burn at step {t}");
    }
}

#[test]
fn end_to_end_networks_match_tract_and_the_float_reference() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    // fc: a batch of frames.
    let (cfg, n, bytes) = e2e_net(Arch::Fc, 21);
    let d = cfg.input_dim();
    assert_eq!(cfg.feature_dim(), 64 * 2);
    let b = 3;
    let x = rand_image(&mut rng, b * d);
    let burn_y = values(&n.forward_frames(t2(x.clone(), [b, d])));
    let y = OnnxPolicy::load(&bytes, 1, b).expect("tract loads the end-to-end fc").run(&x, &[], &[]).expect("run").y;
    let diff = max_diff(&burn_y, &y);
    assert!(diff < PARITY_TOL, "e2e fc: tract differs from burn by {diff}");
    let fp = onnx::import(&bytes).expect("import");
    assert_eq!(fp, n.to_float(&cfg), "e2e fc import round trip");
    let fy = fp.step(&mut fp.new_state(), &x[..d]);
    assert!(max_diff(&fy, &burn_y[..6]) < PARITY_TOL, "float reference differs from burn");

    // lstm: a window from a non-zero state, then step by step.
    let (cfg, n, bytes) = e2e_net(Arch::Lstm, 22);
    let (s, b, h, layers) = (4, 2, cfg.hidden, cfg.layers);
    let x = rand_image(&mut rng, s * b * d);
    let h0: Vec<f32> = rand_vec(&mut rng, layers * b * h).iter().map(|v| v * 0.5).collect();
    let c0 = rand_vec(&mut rng, layers * b * h);
    let (burn_y, st) = n.forward_seq(t3(x.clone(), [s, b, d]), state(&h0, &c0, layers, b, h));
    let (burn_y, (burn_hn, burn_cn)) = (values(&burn_y), flat(&st));
    let out = OnnxPolicy::load(&bytes, s, b).expect("tract loads the end-to-end lstm").run(&x, &h0, &c0).expect("run");
    let diff = max_diff(&out.y, &burn_y).max(max_diff(&out.hn, &burn_hn)).max(max_diff(&out.cn, &burn_cn));
    assert!(diff < PARITY_TOL, "e2e lstm window: tract differs from burn by {diff}");
    let step = OnnxPolicy::load(&bytes, 1, b).expect("one-step plan");
    let (mut hs, mut cs, mut ys) = (h0.clone(), c0.clone(), Vec::new());
    for t in 0..s {
        let o = step.run(&x[t * b * d..(t + 1) * b * d], &hs, &cs).expect("step");
        ys.extend(o.y);
        (hs, cs) = (o.hn, o.cn);
    }
    assert!(max_diff(&ys, &burn_y) < PARITY_TOL, "e2e lstm step by step differs from burn");
    let zero = OnnxPolicy::load(&bytes, s, b).expect("plan").run(&x, &vec![0.0; h0.len()], &vec![0.0; c0.len()]);
    assert!(max_diff(&zero.expect("zero").y, &burn_y) > 1e-4, "a zero initial state should change the output");
    assert_eq!(onnx::import(&bytes).expect("import"), n.to_float(&cfg), "e2e lstm import round trip");

    // fc5 cannot be end to end; a too-small image is refused.
    assert!(NetConfig::end_to_end(Arch::Fc5, 32, 16).is_err());
    assert!(NetConfig::end_to_end(Arch::Fc, 8, 8).expect_err("small").to_string().contains("too small"));
}

#[test]
fn the_frozen_encoder_on_tract_gives_the_float_references_features_for_any_number_of_images() {
    let mut rng = ChaCha8Rng::seed_from_u64(8);
    let (cfg, n, _) = e2e_net(Arch::Fc, 23);
    let float = n.to_float(&cfg);
    let e = float.encoder.as_ref().expect("an end-to-end net has an encoder");
    let (d, f) = (e.input_len(), e.output_len());
    let tract = OnnxEncoder::new(e, 4).expect("tract loads the encoder");
    assert_eq!(tract.features(), f);
    // Fewer than a batch, a whole batch, several and a part: the padding is dropped.
    for images in [1usize, 4, 9] {
        let x = rand_image(&mut rng, images * d);
        let got = tract.encode(&x).expect("encode");
        assert_eq!(got.len(), images * f, "{images} images");
        for (k, (image, features)) in x.chunks(d).zip(got.chunks(f)).enumerate() {
            let want = e.forward_traced(image, |_, _| {});
            let diff = max_diff(features, &want);
            assert!(diff < PARITY_TOL, "image {k} of {images}: tract differs from the float reference by {diff}");
        }
    }
    assert!(tract.encode(&[]).expect("no images").is_empty());
    let err = tract.encode(&vec![0.5; d + 1]).expect_err("a partial image").to_string();
    assert!(err.contains("whole number"), "{err}");
    assert!(OnnxEncoder::new(e, 0).is_err(), "a batch of 0 images");
}

fn python() -> PathBuf {
    std::env::var_os("CROSSROOM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../../.venv/bin/python"))
}

#[test]
fn onnxruntime_gives_the_same_outputs() {
    let py = python();
    assert!(py.exists(), "no Python with onnxruntime: run ./run test (creates .venv) or set CROSSROOM_PYTHON");
    let dir = std::env::temp_dir().join(format!("crossroom-ort-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let d = 64;
    let mut inputs: Vec<(String, Vec<usize>, Vec<f32>)> = Vec::new();
    let mut expected: Vec<(String, Vec<f32>)> = Vec::new();
    let mut paths = Vec::new();
    // Feature networks, then the end-to-end ones (images in [0, 1]).
    let cases = [(Arch::Fc, false), (Arch::Fc5, false), (Arch::Lstm, false), (Arch::Fc, true), (Arch::Lstm, true)];
    for (i, (kind, e2e)) in cases.into_iter().enumerate() {
        let (cfg, n, bytes) = if e2e { e2e_net(kind, 10 + i as u64) } else { net(kind, d, 10 + i as u64) };
        let d = cfg.input_dim();
        let input = |rng: &mut ChaCha8Rng, len: usize| if e2e { rand_image(rng, len) } else { rand_vec(rng, len) };
        let p = dir.join(format!("{}{kind}.onnx", if e2e { "e2e-" } else { "" }));
        std::fs::write(&p, &bytes).expect("write");
        paths.push(p);
        if kind == Arch::Lstm {
            let (s, b, h) = (if e2e { 3 } else { 5 }, 2, cfg.hidden);
            let x = input(&mut rng, s * b * d);
            let h0 = rand_vec(&mut rng, 2 * b * h);
            let c0 = rand_vec(&mut rng, 2 * b * h);
            let (y, st) = n.forward_seq(t3(x.clone(), [s, b, d]), state(&h0, &c0, 2, b, h));
            let (hn, cn) = flat(&st);
            expected.extend([(format!("{i}/y"), values(&y)), (format!("{i}/hn"), hn), (format!("{i}/cn"), cn)]);
            inputs.push((format!("{i}/x"), vec![s, b, d], x));
            inputs.push((format!("{i}/h0"), vec![2, b, h], h0));
            inputs.push((format!("{i}/c0"), vec![2, b, h], c0));
        } else {
            let b = 2;
            let x = input(&mut rng, b * d * kind.frames());
            expected.push((format!("{i}/y"), values(&n.forward_frames(t2(x.clone(), [b, d * kind.frames()])))));
            inputs.push((format!("{i}/x"), vec![b, d * kind.frames()], x));
        }
    }
    let views: Vec<(String, safetensors::tensor::TensorView<'_>)> = inputs
        .iter()
        .map(|(k, shape, v)| {
            let bytes: &[u8] = bytemuck_cast(v);
            (
                k.clone(),
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes).expect("view"),
            )
        })
        .collect();
    let inp = dir.join("in.safetensors");
    let outp = dir.join("out.safetensors");
    std::fs::write(&inp, safetensors::serialize(views, None).expect("serialize")).expect("write");
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../tests/python/onnx_run.py");
    let out = std::process::Command::new(&py).arg(script).arg(&inp).arg(&outp).args(&paths).output().expect("python");
    assert!(out.status.success(), "onnxruntime failed: {}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(&outp).expect("outputs");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("outputs parse");
    for (k, e) in &expected {
        let t = st.tensor(k).unwrap_or_else(|_| panic!("onnxruntime gave no `{k}`"));
        let got: Vec<f32> = t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
        let diff = max_diff(&got, e);
        assert!(diff < PARITY_TOL, "onnxruntime `{k}` differs from burn by {diff}");
    }
    std::fs::remove_dir_all(&dir).ok();
}

fn bytemuck_cast(v: &[f32]) -> &[u8] {
    bytemuck::cast_slice(v)
}
