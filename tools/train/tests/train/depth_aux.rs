//! The auxiliary depth loss (issue 18): an end-to-end fc that also predicts the depth image
//! from its encoder's features learns the control better from few images than the same
//! network without the depth head; the head is training-only (the exported policy is the
//! same network), resumes with its checkpoint, and is refused where it cannot apply.

use burn::tensor::Device;
use crossroom_train::net::{Arch, DEPTH_PIXELS, NetConfig};
use crossroom_train::{Checkpoints, Sequence, SequenceSet, TrainConfig, TrainError, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Image size of the synthetic scenes.
const SIZE: (usize, usize) = (32, 16);
/// Depth-image columns (the expert's 32 × 24).
const DEPTH_W: usize = 32;

/// Scenes with an obstacle (a bright block some columns wide) in front of a far, textured
/// wall, and clutter (dim blocks) that is painted on the wall; the control is where the
/// obstacle's centre is, in [-1, 1]. The depth image is 1 m on the obstacle's columns and
/// 4 m elsewhere: it says which of the blocks is the one that counts, densely, where the
/// control says it with one number.
fn scenes(n: usize, seed: u64) -> SequenceSet {
    let (w, h) = SIZE;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seqs = (0..n)
        .map(|i| {
            let len = 20;
            let (mut x, mut y, mut depth) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..len {
                let width = rng.random_range(3..7);
                let left = rng.random_range(0..w - width);
                let mut img: Vec<f32> = (0..3 * w * h).map(|_| rng.random_range(0.0f32..0.35)).collect();
                // Clutter: two dim blocks anywhere, the obstacle drawn over them.
                for _ in 0..2 {
                    let (cw, cl) = (rng.random_range(2..6), rng.random_range(0..w - 6));
                    for c in 0..3 {
                        for r in 0..h {
                            for k in cl..cl + cw {
                                img[c * w * h + r * w + k] = 0.55;
                            }
                        }
                    }
                }
                for c in 0..3 {
                    for r in 0..h {
                        for k in left..left + width {
                            img[c * w * h + r * w + k] = 0.9;
                        }
                    }
                }
                x.extend(img);
                let centre = (left as f32 + width as f32 / 2.0) / w as f32;
                y.extend([0.0, 2.0 * centre - 1.0, 0.0, 0.0, 0.0, 0.0]);
                for _row in 0..DEPTH_PIXELS / DEPTH_W {
                    for col in 0..DEPTH_W {
                        let k = col * w / DEPTH_W;
                        depth.push(if (left..left + width).contains(&k) { 1.0 } else { 4.0 });
                    }
                }
            }
            Sequence { x, y, source: i, depth, pose: Vec::new() }
        })
        .collect();
    SequenceSet { dim: 3 * w * h, seqs }
}

/// The depth loss's weight: of 0.3, 1, 3 and 10, the one that lowered the control loss on
/// all of six seeds (0.3: by 2-20 %, mean 9 %; 1 on four of six; 3 and 10 raised it) on
/// scenes of data seeds 100-105 and 200-205, which the test below does not use.
const DEPTH_WEIGHT: f32 = 0.3;

/// The mean ratio of the control losses with and without the depth head must be below this.
const MEAN_RATIO: f64 = 0.95;

fn config(depth_aux: f32, seed: u64) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig::end_to_end(Arch::Fc, SIZE.0, SIZE.1).expect("config"));
    c.net.hidden = 64;
    c.epochs = 10;
    c.patience = 10;
    c.lr = 2e-3;
    c.seed = seed;
    c.depth_aux = depth_aux;
    c
}

#[test]
fn a_depth_head_lowers_the_control_loss_of_the_same_network_trained_on_few_images() {
    let dev = Device::flex();
    let mut ratios = Vec::new();
    for seed in 10..13u64 {
        // 120 training images, 160 validation images of other scenes.
        let (train_set, val) = (scenes(6, 300 + seed), scenes(8, 400 + seed));
        let plain = train(&config(0.0, seed), &train_set, &val, None, &Checkpoints::default(), &dev).expect("plain");
        let aux = train(&config(DEPTH_WEIGHT, seed), &train_set, &val, None, &Checkpoints::default(), &dev)
            .expect("with the depth head");
        eprintln!(
            "seed {seed}: validation control loss {:.4} without the depth head, {:.4} with it (predict-the-mean {:.4})",
            plain.best_val, aux.best_val, plain.baseline_val
        );
        assert!(aux.best_val < plain.best_val, "seed {seed}: {:.4} is not below {:.4}", aux.best_val, plain.best_val);
        // The exported policy is the same network: the head is not in it.
        assert_eq!(aux.policy.layers.len(), plain.policy.layers.len());
        assert_eq!(aux.policy.input, plain.policy.input);
        ratios.push(aux.best_val / plain.best_val);
    }
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(mean < MEAN_RATIO, "mean ratio {mean:.3} is not below {MEAN_RATIO}");
}

#[test]
fn a_run_with_the_depth_head_resumes_where_it_stopped() {
    let (data, val) = (scenes(4, 31), scenes(2, 32));
    let mut c = config(DEPTH_WEIGHT, 4);
    c.epochs = 4;
    c.augment = 2; // mirrored copies mirror their depth targets too
    let dev = Device::flex();
    let whole = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("uninterrupted");
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = Checkpoints { dir: Some(dir.path().to_path_buf()), resume: true };
    train(&TrainConfig { epochs: 2, ..c.clone() }, &data, &val, None, &ck, &dev).expect("first half");
    let aux_files = std::fs::read_dir(dir.path())
        .expect("checkpoint dir")
        .filter(|e| e.as_ref().is_ok_and(|e| e.file_name().to_string_lossy().starts_with("aux-")))
        .count();
    assert_eq!(aux_files, 1, "the set holds the depth head of its epoch alone");
    let resumed = train(&c, &data, &val, None, &ck, &dev).expect("resumed");
    assert_eq!(resumed.history.len(), 4);
    // The depth head came back with the weights: the run ends exactly where the other did.
    assert_eq!(resumed.policy, whole.policy);
    // A checkpoint of a run without the depth loss does not resume a run with it (the
    // settings differ).
    let plain = tempfile::tempdir().expect("tempdir");
    let pk = Checkpoints { dir: Some(plain.path().to_path_buf()), resume: true };
    let c0 = TrainConfig { depth_aux: 0.0, epochs: 1, ..c.clone() };
    train(&c0, &data, &val, None, &pk, &dev).expect("plain run");
    let e = train(&TrainConfig { epochs: 2, ..c.clone() }, &data, &val, None, &pk, &dev).expect_err("other settings");
    assert!(matches!(e, TrainError::Config(_)), "{e}");
}

#[test]
fn the_depth_loss_is_refused_where_it_cannot_apply() {
    let dev = Device::flex();
    let data = scenes(2, 41);
    let none = SequenceSet::default();
    let run = |c: &TrainConfig, d: &SequenceSet| train(c, d, &none, None, &Checkpoints::default(), &dev);
    // No depth labels in the data.
    let unlabelled = SequenceSet {
        dim: data.dim,
        seqs: data.seqs.iter().map(|s| Sequence { depth: Vec::new(), ..s.clone() }).collect(),
    };
    let e = run(&config(DEPTH_WEIGHT, 1), &unlabelled).expect_err("no labels");
    assert!(matches!(e, TrainError::Data(_)) && e.to_string().contains("depth labels"), "{e}");
    // Labels of the wrong size.
    let mut short = data.clone();
    short.seqs[0].depth.pop();
    let e = run(&config(DEPTH_WEIGHT, 1), &short).expect_err("short labels");
    assert!(matches!(e, TrainError::Data(_)) && e.to_string().contains("depth values"), "{e}");
    // An lstm, or a negative or non-finite weight.
    let mut lstm = config(DEPTH_WEIGHT, 1);
    lstm.net = NetConfig::end_to_end(Arch::Lstm, SIZE.0, SIZE.1).expect("config");
    let e = run(&lstm, &data).expect_err("lstm");
    assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("end-to-end fc"), "{e}");
    for w in [-1.0, f32::NAN] {
        let e = run(&config(w, 1), &data).expect_err("weight");
        assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("depth loss weight"), "{e}");
    }
}
