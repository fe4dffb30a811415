//! The LSTM training schemes are what they say, on tiny sequences with a known answer
//! (issue 23): S-TBPTT whose one window covers each sequence is F-BPTT, step for step; with
//! shorter windows it trains otherwise (the state is carried, the gradient cut); and a
//! window-wise run starts each window from the state the network reaches there (the
//! replay's own test is beside the cache, in `trainer.rs`).

use burn::tensor::Device;
use crossroom_firmware::policy::PolicyInput;
use crossroom_firmware::policy::float::{FloatLayer, FloatPolicy};
use crossroom_train::net::{Arch, NetConfig};
use crossroom_train::{Checkpoints, Scheme, Sequence, SequenceSet, TrainConfig, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// Weights that agree to this are the same computation (f32 sums in the same order give the
/// same bits; the margin covers nothing else).
const SAME: f32 = 1e-5;

fn tiny(seqs: usize, len: usize) -> SequenceSet {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    SequenceSet {
        dim: 3,
        seqs: (0..seqs)
            .map(|i| {
                // Sequences of different lengths, so that masks and padding are exercised.
                let n = len - i;
                Sequence {
                    x: (0..n * 3).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                    y: (0..n * 6).map(|_| rng.random_range(-0.5f32..0.5)).collect(),
                    source: i,
                    depth: Vec::new(),
                    pose: Vec::new(),
                }
            })
            .collect(),
    }
}

fn config(scheme: Scheme, window: usize) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig {
        kind: Arch::Lstm,
        input: PolicyInput::Features { strips: 1, features: 3 },
        hidden: 2,
        layers: 1,
    });
    c.scheme = scheme;
    c.window = window;
    c.batch = 4;
    c.epochs = 2;
    c.lr = 1e-2;
    c.seed = 5;
    c
}

fn weights(p: &FloatPolicy) -> Vec<f32> {
    p.layers
        .iter()
        .flat_map(|l| match l {
            FloatLayer::Lstm(l) => [l.wx.clone(), l.wh.clone(), l.b.clone()].concat(),
            FloatLayer::Dense(d) => [d.w.clone(), d.b.clone()].concat(),
        })
        .collect()
}

fn max_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
}

fn run(cfg: &TrainConfig, data: &SequenceSet) -> FloatPolicy {
    let empty = SequenceSet::default();
    train(cfg, data, &empty, None, &Checkpoints::default(), &Device::flex()).expect("train").policy
}

#[test]
fn s_tbptt_with_one_window_over_each_sequence_is_f_bptt() {
    let data = tiny(4, 12);
    let f = run(&config(Scheme::FBptt, 20), &data);
    let s = run(&config(Scheme::STbptt, 12), &data);
    let d = max_diff(&weights(&f), &weights(&s));
    assert!(d <= SAME, "S-TBPTT with a 12-frame window differs from F-BPTT by {d}");
    // The runs moved the weights (the comparison is not of two untrained networks).
    let untrained = run(&TrainConfig { lr: 1e-12, ..config(Scheme::FBptt, 20) }, &data);
    assert!(max_diff(&weights(&f), &weights(&untrained)) > 1e-3);
}

#[test]
fn s_tbptt_with_shorter_windows_trains_otherwise() {
    // Windows of 4 make three optimiser steps per group of sequences where F-BPTT makes one:
    // if the windows were not cut (or the state not carried) this could not tell; the
    // replay test in `trainer.rs` checks the state itself.
    let data = tiny(4, 12);
    let f = run(&config(Scheme::FBptt, 20), &data);
    let s = run(&config(Scheme::STbptt, 4), &data);
    assert!(max_diff(&weights(&f), &weights(&s)) > 1e-4, "windows of 4 trained as one window of 12");
}
