//! The auxiliary pose loss (issue 18): an end-to-end fc that also predicts the vehicle's
//! heading and lateral offset from its encoder's features learns the control better from
//! few images than the same network without the pose head, where the expert turns only
//! once the heading is far off (so most frames' controls say nothing of it); the head is
//! training-only, resumes with its checkpoint, and is refused where it cannot apply.

use burn::tensor::Device;
use crossroom_firmware::policy::CONTROLS;
use crossroom_train::net::{Arch, NetConfig, POSE_TARGETS};
use crossroom_train::{Checkpoints, Sequence, SequenceSet, TrainConfig, TrainError, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Image size of the synthetic scenes.
const SIZE: (usize, usize) = (32, 16);
/// The lateral-velocity slot of the control.
const LATERAL: usize = 1;
/// The yaw-rate slot of the control.
const YAW: usize = 5;
/// Below this heading or offset (of ±1) the expert flies straight on.
const DEAD_ZONE: f32 = 0.7;

/// The expert's correction of `v` in ±1: none inside the dead zone, then back towards 0.
fn correction(v: f32) -> f32 {
    if v.abs() <= DEAD_ZONE { 0.0 } else { -v.signum() * (v.abs() - DEAD_ZONE) / (1.0 - DEAD_ZONE) }
}

/// Scenes looking down a corridor over a textured background: the far end (a tall bright
/// strip) sits left or right of the centre with the heading h in ±1, and a floor band lies
/// higher or lower with the lateral offset l in ±1; dim strips of clutter lie anywhere. The
/// expert corrects h and l only outside [`DEAD_ZONE`], so half the frames' controls are 0
/// whatever the pose, while the pose targets are (h, l) at every frame.
fn scenes(n: usize, seed: u64) -> SequenceSet {
    let (w, h) = SIZE;
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seqs = (0..n)
        .map(|i| {
            let (mut x, mut y, mut pose) = (Vec::new(), Vec::new(), Vec::new());
            for _ in 0..20 {
                let (heading, lateral) = (rng.random_range(-1.0f32..1.0), rng.random_range(-1.0f32..1.0));
                let mut img: Vec<f32> = (0..3 * w * h).map(|_| rng.random_range(0.0f32..0.35)).collect();
                let mut paint = |cols: std::ops::Range<usize>, rows: std::ops::Range<usize>, v: f32| {
                    for c in 0..3 {
                        for r in rows.clone() {
                            for k in cols.clone() {
                                img[c * w * h + r * w + k] = v;
                            }
                        }
                    }
                };
                for _ in 0..2 {
                    let left = rng.random_range(0..w - 3);
                    paint(left..left + 3, 0..h / 2, 0.55);
                }
                let end = ((0.5 + 0.4 * heading) * w as f32) as usize;
                paint(end.saturating_sub(1)..(end + 2).min(w), 0..h, 0.9);
                let band = ((0.5 + 0.4 * lateral) * h as f32) as usize;
                paint(0..w, band.min(h - 1)..(band + 1).min(h), 0.75);
                x.extend(img);
                let mut label = [0.0f32; CONTROLS];
                label[0] = 1.0;
                label[LATERAL] = correction(lateral);
                label[YAW] = correction(heading);
                y.extend(label);
                pose.extend([heading, lateral]);
            }
            Sequence { x, y, source: i, depth: Vec::new(), pose }
        })
        .collect();
    SequenceSet { dim: 3 * w * h, seqs }
}

/// The pose loss's weight, chosen on scenes of data seeds the test does not use (session 29:
/// [`pair`] for each weight over training seeds 20–25 on data seeds 500–505, a one-off scan
/// not kept as a test). On 10 training sequences (200 images) over six seeds the ratio of the
/// control losses with and without the head was: weight 0.1, mean 0.940 (lower on 6 of 6);
/// 0.3, mean 0.876 (5 of 6); on 16 sequences 0.3 gave 0.913 (5 of 6) and 1 gave 0.980; on 4
/// or 6 sequences no weight did better than 0.949. The effect is real but noisy from seed to
/// seed, so the test asserts a mean over four seeds and a majority, not every seed.
const POSE_WEIGHT: f32 = 0.3;

/// Training sequences of 20 images each.
const TRAIN_SEQUENCES: usize = 10;

/// The mean ratio of the control losses with and without the pose head must be below this.
const MEAN_RATIO: f64 = 0.95;

fn config(pose_aux: f32, seed: u64) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig::end_to_end(Arch::Fc, SIZE.0, SIZE.1).expect("config"));
    c.net.hidden = 64;
    c.epochs = 20;
    c.patience = 20;
    c.lr = 2e-3;
    c.seed = seed;
    c.pose_aux = pose_aux;
    c
}

/// (validation control loss without the pose head, with it) for training seed `seed` on
/// scenes of data seed `data`.
fn pair(seed: u64, data: u64, weight: f32) -> (f64, f64) {
    let dev = Device::flex();
    let (train_set, val) = (scenes(TRAIN_SEQUENCES, data), scenes(8, data + 1000));
    let plain = train(&config(0.0, seed), &train_set, &val, None, &Checkpoints::default(), &dev).expect("plain");
    let aux = train(&config(weight, seed), &train_set, &val, None, &Checkpoints::default(), &dev).expect("pose head");
    assert_eq!(aux.policy.layers.len(), plain.policy.layers.len(), "the head is not exported");
    eprintln!(
        "seed {seed}, data {data}, weight {weight}: validation control loss {:.4} without the pose head, {:.4} with it \
         (predict-the-mean {:.4})",
        plain.best_val, aux.best_val, plain.baseline_val
    );
    (plain.best_val, aux.best_val)
}

#[test]
fn a_pose_head_lowers_the_control_loss_of_the_same_network_trained_on_few_images() {
    let ratios: Vec<f64> = (10..14u64)
        .map(|seed| {
            let (plain, aux) = pair(seed, 300 + seed, POSE_WEIGHT);
            aux / plain
        })
        .collect();
    let lower = ratios.iter().filter(|&&r| r < 1.0).count();
    assert!(lower >= 3, "the pose head lowered the control loss on {lower} of 4 seeds: {ratios:.3?}");
    let mean = ratios.iter().sum::<f64>() / ratios.len() as f64;
    assert!(mean < MEAN_RATIO, "mean ratio {mean:.3} is not below {MEAN_RATIO} ({ratios:.3?})");
}

#[test]
fn a_run_with_both_auxiliary_heads_resumes_where_it_stopped() {
    // Depth labels too, so that the checkpoint holds both heads in one file.
    let with_depth = |set: SequenceSet| SequenceSet {
        dim: set.dim,
        seqs: set
            .seqs
            .into_iter()
            .map(|s| Sequence { depth: vec![1.0; s.len() * crossroom_train::net::DEPTH_PIXELS], ..s })
            .collect(),
    };
    let (data, val) = (with_depth(scenes(4, 31)), scenes(2, 32));
    let mut c = config(POSE_WEIGHT, 4);
    c.epochs = 4;
    c.depth_aux = 0.3;
    c.augment = 2; // mirrored copies negate their pose targets
    let dev = Device::flex();
    let whole = train(&c, &data, &val, None, &Checkpoints::default(), &dev).expect("uninterrupted");
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = Checkpoints { dir: Some(dir.path().to_path_buf()), resume: true };
    train(&TrainConfig { epochs: 2, ..c.clone() }, &data, &val, None, &ck, &dev).expect("first half");
    let resumed = train(&c, &data, &val, None, &ck, &dev).expect("resumed");
    assert_eq!(resumed.history.len(), 4);
    // Both heads came back with the weights: the run ends exactly where the other did.
    assert_eq!(resumed.policy, whole.policy);
    // A checkpoint of a run without the pose loss does not resume a run with it.
    let plain = tempfile::tempdir().expect("tempdir");
    let pk = Checkpoints { dir: Some(plain.path().to_path_buf()), resume: true };
    train(&TrainConfig { pose_aux: 0.0, epochs: 1, ..c.clone() }, &data, &val, None, &pk, &dev).expect("plain run");
    let e = train(&TrainConfig { epochs: 2, ..c.clone() }, &data, &val, None, &pk, &dev).expect_err("other settings");
    assert!(matches!(e, TrainError::Config(_)), "{e}");
}

#[test]
fn the_pose_loss_is_refused_where_it_cannot_apply() {
    let dev = Device::flex();
    let data = scenes(2, 41);
    let none = SequenceSet::default();
    let run = |c: &TrainConfig, d: &SequenceSet| train(c, d, &none, None, &Checkpoints::default(), &dev);
    let unlabelled = SequenceSet {
        dim: data.dim,
        seqs: data.seqs.iter().map(|s| Sequence { pose: Vec::new(), ..s.clone() }).collect(),
    };
    let e = run(&config(POSE_WEIGHT, 1), &unlabelled).expect_err("no labels");
    assert!(matches!(e, TrainError::Data(_)) && e.to_string().contains("pose labels"), "{e}");
    let mut short = data.clone();
    let keep = short.seqs[0].len() * POSE_TARGETS - 1;
    short.seqs[0].pose.truncate(keep);
    let e = run(&config(POSE_WEIGHT, 1), &short).expect_err("short labels");
    assert!(matches!(e, TrainError::Data(_)) && e.to_string().contains("pose values"), "{e}");
    let mut lstm = config(POSE_WEIGHT, 1);
    lstm.net = NetConfig::end_to_end(Arch::Lstm, SIZE.0, SIZE.1).expect("config");
    let e = run(&lstm, &data).expect_err("lstm");
    assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("end-to-end fc"), "{e}");
    for w in [-1.0, f32::INFINITY] {
        let e = run(&config(w, 1), &data).expect_err("weight");
        assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("pose loss weight"), "{e}");
    }
    // The card of a run without the pose loss reads as before: the field is left out.
    let card = serde_json::to_string(&config(0.0, 1)).expect("serialise");
    assert!(!card.contains("pose_aux"), "{card}");
    let back: TrainConfig = serde_json::from_str(&card).expect("an older card");
    assert_eq!(back.pose_aux, 0.0);
}
