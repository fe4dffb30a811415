//! Learning works, and bad input is refused: on a synthetic task whose target is a sum over
//! the last ten frames, the lstm beats fc5, which beats fc; a data set of the wrong width,
//! an empty one, and a checkpoint of another architecture are clear errors.

use burn::tensor::Device;
use crossroom_firmware::policy::PolicyInput;
use crossroom_train::net::{Arch, ControlNet, NetConfig};
use crossroom_train::{Checkpoints, Scheme, Sequence, SequenceSet, TrainConfig, TrainError, train};
use std::ops::Range;

use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Frames the target sums over: more than fc5's five, so only memory solves it.
const HISTORY: usize = 10;
const DIM: usize = 8;

fn synthetic(seqs: usize, len: usize, seed: u64) -> SequenceSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seqs = (0..seqs)
        .map(|i| {
            let mut x = Vec::with_capacity(len * DIM);
            let mut y = Vec::with_capacity(len * 6);
            let mut signal = Vec::with_capacity(len);
            for t in 0..len {
                let s = if rng.random_bool(0.5) { 1.0f32 } else { -1.0 };
                signal.push(s);
                x.push(s);
                x.extend((1..DIM).map(|_| rng.random_range(-0.2f32..0.2)));
                let sum: f32 = signal[t.saturating_sub(HISTORY - 1)..=t].iter().sum();
                y.extend([sum / HISTORY as f32, 0.0, 0.0, 0.0, 0.0, 0.0]);
            }
            Sequence { x, y, source: i, depth: Vec::new(), pose: Vec::new() }
        })
        .collect();
    SequenceSet { dim: DIM, seqs }
}

fn config(kind: Arch) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig {
        kind,
        input: PolicyInput::Features { strips: 1, features: DIM as u16 },
        hidden: 32,
        layers: 2,
    });
    c.epochs = 25;
    c.lr = 5e-3;
    c.lr_decay = 0.95;
    c.patience = 25;
    c.seed = 3;
    c.scheme = Scheme::WwTbptt;
    c
}

/// How much better the lstm must be than fc5 (validation loss ratio).
const LSTM_OVER_FC5: f64 = 0.7;

#[test]
fn lstm_beats_fc5_beats_fc_when_the_target_needs_memory() {
    let train_set = synthetic(48, 120, 1);
    let val = synthetic(8, 120, 2);
    let dev = Device::flex();
    let mut losses = Vec::new();
    for kind in [Arch::Fc, Arch::Fc5, Arch::Lstm] {
        let r = train(&config(kind), &train_set, &val, None, &Checkpoints::default(), &dev).expect("train");
        losses.push(r.best_val);
        assert!(
            r.best_val < r.baseline_val,
            "{kind}: {} is not below the mean baseline {}",
            r.best_val,
            r.baseline_val
        );
    }
    let (fc, fc5, lstm) = (losses[0], losses[1], losses[2]);
    eprintln!("validation loss: fc {fc:.4}, fc5 {fc5:.4}, lstm {lstm:.4}");
    assert!(fc5 < fc, "fc5 ({fc5:.4}) should beat fc ({fc:.4})");
    assert!(lstm < LSTM_OVER_FC5 * fc5, "lstm ({lstm:.4}) should beat fc5 ({fc5:.4}) by a factor {LSTM_OVER_FC5}");
}

#[test]
fn every_lstm_scheme_learns() {
    let train_set = synthetic(24, 80, 4);
    let val = synthetic(4, 80, 5);
    for scheme in [Scheme::FBptt, Scheme::STbptt, Scheme::WwTbptt] {
        let mut c = config(Arch::Lstm);
        c.scheme = scheme;
        c.epochs = 6;
        let r = train(&c, &train_set, &val, None, &Checkpoints::default(), &Device::flex()).expect("train");
        assert!(r.best_val < r.baseline_val, "{scheme}: {} not below the baseline {}", r.best_val, r.baseline_val);
        assert!(r.history.iter().all(|e| e.train_loss.is_finite()));
    }
}

#[test]
fn bad_input_is_refused_clearly() {
    let dev = Device::flex();
    let data = synthetic(4, 20, 6);
    // Feature size that does not match the network.
    let mut wrong = config(Arch::Fc);
    wrong.net.input = PolicyInput::POOLED;
    let e =
        train(&wrong, &data, &SequenceSet::default(), None, &Checkpoints::default(), &dev).expect_err("wrong width");
    assert!(matches!(e, TrainError::Data(_)) && e.to_string().contains("1280"), "{e}");
    // Empty data set.
    let empty = SequenceSet { dim: DIM, seqs: vec![] };
    let e = train(&config(Arch::Fc), &empty, &empty, None, &Checkpoints::default(), &dev).expect_err("empty");
    assert!(e.to_string().contains("empty"), "{e}");
    // A checkpoint of another architecture.
    let fc = ControlNet::init(&config(Arch::Fc).net, 0, &dev).to_float(&config(Arch::Fc).net);
    let e = train(&config(Arch::Lstm), &data, &SequenceSet::default(), Some(&fc), &Checkpoints::default(), &dev)
        .expect_err("other architecture");
    assert!(matches!(e, TrainError::Model(_)) && e.to_string().contains("fc"), "{e}");
    // A corrupt ONNX file.
    let e = crossroom_train::onnx::import(b"not onnx at all").expect_err("corrupt");
    assert!(e.to_string().contains("ONNX"), "{e}");
}

#[test]
fn a_resumed_run_ends_where_an_uninterrupted_one_does() {
    let data = synthetic(8, 40, 7);
    let val = synthetic(2, 40, 8);
    let mut c = config(Arch::Lstm);
    c.epochs = 4;
    let dev = Device::flex();
    let whole = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("train");
    let dir = std::env::temp_dir().join(format!("crossroom-resume-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let ck = Checkpoints { dir: Some(dir.clone()), resume: true };
    let mut first = c.clone();
    first.epochs = 2;
    // The first half writes checkpoints; a run with other settings refuses them.
    train(&first, &data, &val, None, &ck, &dev).expect("first half");
    let e = train(&first.clone(), &data, &val, None, &ck, &dev);
    assert!(e.is_ok(), "same settings resume (nothing left to do)");
    let mut other = c.clone();
    other.lr = 1e-2;
    assert!(matches!(train(&other, &data, &val, None, &ck, &dev), Err(TrainError::Config(_))));
    // Resuming with the full epoch count finishes the run with the same result.
    let mut second = c.clone();
    second.epochs = 4;
    let e = train(&second, &data, &val, None, &Checkpoints { dir: Some(dir.clone()), resume: true }, &dev);
    let resumed = e.expect("resume");
    assert_eq!(resumed.history.len(), 4);
    let diff = (resumed.best_val - whole.best_val).abs();
    assert!(diff < 1e-6, "resumed best {} vs uninterrupted {}", resumed.best_val, whole.best_val);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn the_same_seed_trains_the_same_network() {
    let data = synthetic(8, 40, 9);
    let val = synthetic(2, 40, 10);
    let mut c = config(Arch::Lstm);
    c.epochs = 3;
    let dev = Device::flex();
    let a = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("train");
    let b = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("train");
    assert_eq!(a.policy, b.policy, "same seed, same weights");
    c.seed += 1;
    let d = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("train");
    assert_ne!(a.policy, d.policy, "another seed, other weights");
}

/// The end-to-end network's loss against predicting the mean, on images whose target is
/// where a bright bar is.
const E2E_OVER_MEAN: f64 = 0.5;

/// Images of `w` × `h` RGB with a vertical bar three pixels wide at a random column of
/// `cols` (all if `None`), and as the target (at control `target`) the column in [-1, 1],
/// which no single pixel tells but the encoder can find.
fn bar_images(n: usize, seed: u64, (w, h): (usize, usize), target: usize, cols: Option<Range<usize>>) -> SequenceSet {
    let cols = cols.unwrap_or(0..w - 3);
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seqs = (0..n)
        .map(|i| {
            let len = 40;
            let mut x = Vec::with_capacity(len * 3 * w * h);
            let mut y = Vec::with_capacity(len * 6);
            for _ in 0..len {
                let col = rng.random_range(cols.clone());
                let mut img = vec![0.0f32; 3 * w * h];
                for c in 0..3 {
                    for r in 0..h {
                        for k in 0..w {
                            let bar = (col..col + 3).contains(&k);
                            img[c * w * h + r * w + k] = if bar { 0.9 } else { rng.random_range(0.0f32..0.3) };
                        }
                    }
                }
                x.extend(img);
                let mut control = [0.0f32; 6];
                control[target] = 2.0 * col as f32 / (w - 3) as f32 - 1.0;
                y.extend(control);
            }
            Sequence { x, y, source: i, depth: Vec::new(), pose: Vec::new() }
        })
        .collect();
    SequenceSet { dim: 3 * w * h, seqs }
}

/// A small end-to-end fc for [`bar_images`].
fn bar_config((w, h): (usize, usize)) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig::end_to_end(Arch::Fc, w, h).expect("config"));
    c.net.hidden = 64;
    c.epochs = 8;
    c.lr = 2e-3;
    c.seed = 5;
    c
}

/// The validation loss is below [`E2E_OVER_MEAN`] × that of predicting the mean.
fn assert_learned(what: &str, r: &crossroom_train::TrainReport) {
    eprintln!("{what}: validation {:.4}, predict-the-mean {:.4}", r.best_val, r.baseline_val);
    assert!(
        r.best_val < E2E_OVER_MEAN * r.baseline_val,
        "{what}: {:.4} is not below {E2E_OVER_MEAN} × the mean baseline {:.4}",
        r.best_val,
        r.baseline_val
    );
}

#[test]
fn the_end_to_end_network_learns_from_pixels() {
    let size = (32, 16);
    let (train_set, val) = (bar_images(24, 11, size, 0, None), bar_images(4, 12, size, 0, None));
    let r = train(&bar_config(size), &train_set, &val, None, &Checkpoints::default(), &Device::flex()).expect("train");
    assert_learned("end-to-end fc", &r);
    // The exported network is the end-to-end one.
    assert!(r.policy.encoder.is_some());
}

#[test]
fn augmented_training_mirrors_the_label_with_the_image() {
    // The bar's column is the lateral velocity (control 1), which a mirror image negates.
    // Training sees bars in the left half only, validation in the right half only: the
    // network flies those only if augmentation showed it mirror images with mirrored labels
    // (with the labels left as they were it learns the opposite sign there, and without
    // augmentation it never saw a bar there).
    let size = (32, 16);
    let (left, right) = (Some(0..size.0 / 2 - 3), Some(size.0 / 2..size.0 - 3));
    let (train_set, val) = (bar_images(12, 13, size, 1, left), bar_images(4, 14, size, 1, right));
    let mut c = bar_config(size);
    c.augment = 4;
    c.epochs = 4;
    let dev = Device::flex();
    let r = train(&c, &train_set, &val, None, &Checkpoints::default(), &dev).expect("train");
    assert_learned("augmented end-to-end fc", &r);
    // Each epoch trains on every frame `augment` times, deterministically.
    let frames = train_set.frames() as f64;
    let again = train(&c, &train_set, &val, None, &Checkpoints::default(), &dev).expect("train");
    assert_eq!(r.policy, again.policy, "same seed, same augmented run");
    assert!(r.history.iter().all(|e| (e.samples_per_s * (e.seconds - e.replay_s) - 4.0 * frames).abs() < 0.5));
    // Augmentation is refused where it cannot apply: on features, on an lstm, or as 0.
    let features = synthetic(4, 20, 6);
    let mut on_features = config(Arch::Fc);
    on_features.augment = 2;
    let e = train(&on_features, &features, &SequenceSet::default(), None, &Checkpoints::default(), &dev)
        .expect_err("features");
    assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("mirrored"), "{e}");
    let mut lstm = c.clone();
    lstm.net = NetConfig::end_to_end(Arch::Lstm, size.0, size.1).expect("config");
    let e = train(&lstm, &train_set, &val, None, &Checkpoints::default(), &dev).expect_err("lstm");
    assert!(e.to_string().contains("end-to-end fc"), "{e}");
    let mut zero = c.clone();
    zero.augment = 0;
    let e = train(&zero, &train_set, &val, None, &Checkpoints::default(), &dev).expect_err("zero");
    assert!(e.to_string().contains("at least 1"), "{e}");
}

/// How far the GPU's first-epoch loss may stray from the CPU's from the same weights on the
/// same batches: the kernels sum in other orders and fuse other multiply-adds, so the runs
/// part by rounding, which Adam's steps grow (about 1 % after an epoch here, 10 % after three).
const WGPU_FIRST_EPOCH_TOLERANCE: f64 = 0.03;

/// burn's wgpu backend (here whatever Vulkan the machine has; lavapipe in CI) trains the
/// end-to-end fc and the lstm as the CPU does: the same first-epoch loss within rounding,
/// then falling, and a network better than the mean. Short runs: lavapipe is slow.
#[test]
fn the_gpu_backend_trains_as_the_cpu_does() {
    let gpu = crossroom_train::ComputeBackend::Wgpu.device().expect("a Vulkan adapter (lavapipe will do)");
    let check = |what: &str, cpu: &crossroom_train::TrainReport, gpu: &crossroom_train::TrainReport| {
        let losses = |r: &crossroom_train::TrainReport| r.history.iter().map(|e| e.train_loss).collect::<Vec<_>>();
        let (c, g) = (losses(cpu), losses(gpu));
        eprintln!("{what}: training losses cpu {c:?}, gpu {g:?}; gpu validation {:.4}", gpu.best_val);
        assert_eq!(c.len(), g.len(), "{what}: as many epochs");
        let rel = (c[0] - g[0]).abs() / c[0];
        assert!(rel < WGPU_FIRST_EPOCH_TOLERANCE, "{what}: first epoch cpu {} gpu {}", c[0], g[0]);
        assert!(g.windows(2).all(|w| w[1] < w[0]), "{what}: the gpu's training loss falls: {g:?}");
        assert!(gpu.best_val < gpu.baseline_val, "{what} on wgpu: {} vs the mean {}", gpu.best_val, gpu.baseline_val);
    };
    let size = (32, 16);
    let (train_set, val) = (bar_images(12, 11, size, 0, None), bar_images(4, 12, size, 0, None));
    let mut c = bar_config(size);
    c.epochs = 3;
    let on_cpu = train(&c, &train_set, &val, None, &Checkpoints::default(), &Device::flex()).expect("cpu");
    let on_gpu = train(&c, &train_set, &val, None, &Checkpoints::default(), &gpu).expect("gpu");
    check("end-to-end fc", &on_cpu, &on_gpu);
    let (seqs, val) = (synthetic(24, 80, 4), synthetic(4, 80, 5));
    let mut c = config(Arch::Lstm);
    c.epochs = 6;
    let on_cpu = train(&c, &seqs, &val, None, &Checkpoints::default(), &Device::flex()).expect("cpu");
    let on_gpu = train(&c, &seqs, &val, None, &Checkpoints::default(), &gpu).expect("gpu");
    check("lstm", &on_cpu, &on_gpu);
}
