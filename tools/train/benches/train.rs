//! Training throughput at the paper's sizes: D = 1280 features, batch 32, window 20.
//! Windows per second for the LSTM schemes, samples (frames) per second for fc and fc5, and
//! the `ww-tbptt` replay cost (rebuilding the state cache once per epoch).
//!
//! The end-to-end fc (the paper's conv encoder on 128 × 72 RGB, batch 32) in samples per
//! second.
//!
//! Encoding images with a frozen end-to-end encoder (what `crossroom train --encoder` does to
//! every image of its data sets first), in images per second: on tract, as it runs, and
//! burn's forward pass of the same encoder, as it ran before.
//!
//! `cargo bench -p crossroom-train --bench train` (`-- e2e` for the end-to-end network only,
//! `-- encode` for the encoders; `-- --backend=wgpu e2e` on burn's GPU backend instead of
//! flex)

use burn::tensor::Device;
use burn::tensor::{Tensor, TensorData};
use crossroom_firmware::policy::PolicyInput;
use crossroom_train::net::{Arch, ControlNet, E2E_IMAGE, NetConfig, values};
use crossroom_train::runtime::OnnxEncoder;
use crossroom_train::{Checkpoints, ComputeBackend, Scheme, Sequence, SequenceSet, TrainConfig, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::time::Instant;

fn data(seqs: usize, len: usize, dim: usize) -> SequenceSet {
    let mut rng = ChaCha8Rng::seed_from_u64(0);
    SequenceSet {
        dim,
        seqs: (0..seqs)
            .map(|i| Sequence {
                x: (0..len * dim).map(|_| rng.random_range(0.0f32..1.0)).collect(),
                y: (0..len * 6).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                source: i,
                depth: Vec::new(),
                pose: Vec::new(),
            })
            .collect(),
    }
}

fn main() {
    let d = 1280;
    let set = data(32, 400, d);
    let empty = SequenceSet::default();
    let backend: ComputeBackend = std::env::args()
        .find_map(|a| a.strip_prefix("--backend=").map(str::to_owned))
        .map_or(Ok(ComputeBackend::Flex), |b| b.parse())
        .expect("--backend=flex or --backend=wgpu");
    let dev: Device = backend.device().expect("the backend's device");
    // `cargo bench --bench train -- lstm` runs only the networks whose name contains `lstm`.
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    println!("training throughput on {backend}, D = {d}, batch 32, window 20, {} frames per epoch", set.frames());
    for (kind, scheme) in [
        (Arch::Fc, Scheme::WwTbptt),
        (Arch::Fc5, Scheme::WwTbptt),
        (Arch::Lstm, Scheme::WwTbptt),
        (Arch::Lstm, Scheme::STbptt),
        (Arch::Lstm, Scheme::FBptt),
    ] {
        let what = if kind == Arch::Lstm { format!("{kind} {scheme}") } else { kind.to_string() };
        if filter.as_ref().is_some_and(|f| !what.contains(f.as_str())) {
            continue;
        }
        let mut cfg = TrainConfig::new(NetConfig::paper(kind, PolicyInput::Features { strips: 1, features: d as u16 }));
        cfg.scheme = scheme;
        cfg.epochs = 2;
        let r = train(&cfg, &set, &empty, None, &Checkpoints::default(), &dev).expect("train");
        let e = r.history.last().expect("an epoch");
        let unit = match (kind, scheme) {
            (Arch::Lstm, Scheme::FBptt) => "trajectories/s",
            (Arch::Lstm, _) => "windows/s",
            _ => "samples/s",
        };
        println!(
            "{what:16} {:9.1} {unit:15} epoch {:.2} s (replay for the state cache {:.2} s)",
            e.samples_per_s, e.seconds, e.replay_s
        );
    }
    if filter.as_ref().is_none_or(|f| "e2e fc".contains(f.as_str())) {
        let (w, h) = E2E_IMAGE;
        let images = data(4, 64, 3 * w * h);
        let mut cfg = TrainConfig::new(NetConfig::end_to_end(Arch::Fc, w, h).expect("config"));
        cfg.epochs = 2;
        let r = train(&cfg, &images, &empty, None, &Checkpoints::default(), &dev).expect("train");
        let e = r.history.last().expect("an epoch");
        println!(
            "{:16} {:9.1} {:15} epoch {:.2} s ({} frames of {w}x{h} RGB)",
            "e2e fc",
            e.samples_per_s,
            "samples/s",
            e.seconds,
            images.frames()
        );
    }
    if filter.as_ref().is_none_or(|f| "encode".contains(f.as_str())) {
        let (w, h) = E2E_IMAGE;
        let cfg = NetConfig::end_to_end(Arch::Fc, w, h).expect("config");
        let net = ControlNet::init(&cfg, 1, &dev);
        let float = net.to_float(&cfg);
        let encoder = float.encoder.as_ref().expect("an encoder");
        let d = encoder.input_len();
        let n = 512;
        let images = data(1, n, d).seqs.remove(0).x;
        let tract = OnnxEncoder::new(encoder, 1).expect("tract encoder");
        let t = Instant::now();
        let features = tract.encode(&images).expect("encode");
        let tract_rate = n as f64 / t.elapsed().as_secs_f64();
        let t = Instant::now();
        let mut burn_features = Vec::with_capacity(features.len());
        for chunk in images.chunks(64 * d) {
            let x = Tensor::<2>::from_data(TensorData::new(chunk.to_vec(), [chunk.len() / d, d]), &dev);
            burn_features.extend(values(&net.encode(x)));
        }
        let burn_rate = n as f64 / t.elapsed().as_secs_f64();
        let diff = features.iter().zip(&burn_features).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        println!(
            "{:16} {tract_rate:9.1} {:15} on tract (one a call), {burn_rate:.1} on burn (64 a call); {n} images of {w}x{h}, features differ by {diff:.1e} at most",
            "encode", "images/s"
        );
    }
}
