//! The int8 policy against its float reference, and the blob's validation.

use crossroom_firmware::policy::blob::{Arch, BlobError, BlobView, crc32};
use crossroom_firmware::policy::float::{FloatDense, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, Policy, PolicyError};
use proptest::prelude::*;

/// RMS control error of the int8 policy relative to the float policy's RMS output, over a
/// sequence of frames from the calibration distribution.
const POLICY_REL_RMS_TOL: f32 = 0.05;

struct Rng(u64);
impl Rng {
    fn f(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) as f32
    }
    fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| (self.f() * 2.0 - 1.0) * scale).collect()
    }
}

fn dense(r: &mut Rng, inputs: usize, outputs: usize, relu: bool) -> FloatLayer {
    let s = 1.5 / (inputs as f32).sqrt();
    FloatLayer::Dense(FloatDense { inputs, outputs, w: r.vec(inputs * outputs, s), b: r.vec(outputs, 0.1), relu })
}

fn lstm(r: &mut Rng, inputs: usize, hidden: usize) -> FloatLayer {
    let (sx, sh) = (1.5 / (inputs as f32).sqrt(), 1.0 / (hidden as f32).sqrt());
    let mut b = r.vec(4 * hidden, 0.1);
    // Forget-gate bias 0.9, as the authors' code.
    b[2 * hidden..3 * hidden].iter_mut().for_each(|v| *v += 0.9);
    FloatLayer::Lstm(FloatLstm {
        inputs,
        hidden,
        wx: r.vec(4 * hidden * inputs, sx),
        wh: r.vec(4 * hidden * hidden, sh),
        b,
    })
}

fn network(arch: Arch, d: usize, seed: u64) -> FloatPolicy {
    let mut r = Rng(seed | 1);
    let layers = match arch {
        Arch::Fc => vec![dense(&mut r, d, 64, true), dense(&mut r, 64, 64, true), dense(&mut r, 64, CONTROLS, false)],
        Arch::Fc5 => {
            vec![dense(&mut r, 5 * d, 32, true), dense(&mut r, 32, 32, true), dense(&mut r, 32, CONTROLS, false)]
        }
        Arch::Lstm => vec![lstm(&mut r, d, 24), lstm(&mut r, 24, 24), dense(&mut r, 24, CONTROLS, false)],
    };
    FloatPolicy { arch, input_dim: d, layers }
}

/// Smoothly varying, stationary feature sequences, like consecutive frames' features
/// (non-negative, as pooled ReLU features are).
fn sequences(d: usize, n: usize, len: usize, seed: u64) -> Vec<Vec<Vec<f32>>> {
    let mut r = Rng(seed | 1);
    (0..n)
        .map(|_| {
            let base = r.vec(d, 1.0);
            let phase = r.vec(d, 3.0);
            (0..len)
                .map(|t| {
                    base.iter().zip(&phase).map(|(b, p)| (b + 0.3 * (0.2 * t as f32 + p).sin()).abs() * 2.0).collect()
                })
                .collect()
        })
        .collect()
}

fn rel_rms(net: &FloatPolicy, blob: &[u8], seq: &[Vec<f32>]) -> f32 {
    let mut p = Policy::load(blob, net.input_dim).expect("load");
    let mut st = net.new_state();
    let (mut err, mut mag, mut n) = (0.0f32, 0.0f32, 0);
    for x in seq {
        let want = net.step(&mut st, x);
        let mut got = [0.0; CONTROLS];
        p.step(x, &mut got).expect("step");
        for k in 0..CONTROLS {
            err += (got[k] - want[k]).powi(2);
            mag += want[k].powi(2);
            n += 1;
        }
    }
    (err / n as f32).sqrt() / (mag / n as f32).sqrt().max(1e-3)
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(24))]
    #[test]
    fn int8_policies_track_their_float_reference(arch_i in 0usize..3, d in 8usize..96, seed in any::<u64>()) {
        let arch = [Arch::Fc, Arch::Fc5, Arch::Lstm][arch_i];
        let net = network(arch, d, seed);
        // Calibrate on the first 60 frames of each sequence, test on the held-out rest.
        let all = sequences(d, 8, 100, seed ^ 0x55);
        let cal: Vec<Vec<Vec<f32>>> = all.iter().map(|s| s[..60].to_vec()).collect();
        let blob = net.quantize(&cal).expect("quantize");
        let test = all[0][60..].to_vec();
        let e = rel_rms(&net, &blob, &test);
        prop_assert!(e < POLICY_REL_RMS_TOL, "{arch:?} d={d}: relative RMS error {e}");
    }

    #[test]
    fn random_bytes_are_refused_not_panicked(bytes in proptest::collection::vec(any::<u8>(), 0..400)) {
        prop_assert!(BlobView::parse(&bytes).is_err());
    }

    #[test]
    fn any_single_byte_corruption_is_refused(pos in any::<prop::sample::Index>(), flip in 1u8..=255) {
        let net = network(Arch::Lstm, 16, 3);
        let mut blob = net.quantize(&sequences(16, 2, 10, 1)).expect("quantize");
        let i = pos.index(blob.len());
        blob[i] ^= flip;
        prop_assert!(BlobView::parse(&blob).is_err());
    }
}

#[test]
fn lstm_state_persists_and_resets() {
    let net = network(Arch::Lstm, 16, 9);
    let seq = sequences(16, 1, 20, 4).remove(0);
    let blob = net.quantize(std::slice::from_ref(&seq)).expect("quantize");
    let mut p = Policy::load(&blob, 16).expect("load");
    let mut first = [0.0; CONTROLS];
    p.step(&seq[0], &mut first).expect("step");
    let mut again = [0.0; CONTROLS];
    for x in &seq[1..10] {
        p.step(x, &mut again).expect("step");
    }
    p.step(&seq[0], &mut again).expect("step");
    assert_ne!(first, again, "the state carries history");
    p.reset();
    p.step(&seq[0], &mut again).expect("step");
    assert_eq!(first, again, "reset restores the initial state");
}

#[test]
fn bad_blobs_get_clear_errors() {
    let net = network(Arch::Fc, 32, 5);
    let blob = net.quantize(&sequences(32, 2, 10, 2)).expect("quantize");
    assert!(Policy::load(&blob, 32).is_ok());

    let mut bad = blob.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x40;
    let e = Policy::load(&bad, 32).err().expect("crc");
    assert!(matches!(e, BlobError::BadCrc { .. }) && e.to_string().contains("CRC mismatch"), "{e}");

    let mut v2 = blob.clone();
    v2[4] = 2;
    let n = v2.len() - 4;
    let crc = crc32(&v2[..n]);
    v2[n..].copy_from_slice(&crc.to_le_bytes());
    let e = Policy::load(&v2, 32).err().expect("version");
    assert_eq!(e, BlobError::UnsupportedVersion(2));
    assert!(e.to_string().contains("version 2"));

    let e = Policy::load(&blob[..blob.len() / 3], 32).err().expect("truncated");
    assert!(matches!(e, BlobError::BadCrc { .. } | BlobError::Truncated { .. }), "{e}");
    let e = Policy::load(&blob[..10], 32).err().expect("truncated");
    assert!(matches!(e, BlobError::Truncated { .. }) && e.to_string().contains("truncated"), "{e}");

    let e = Policy::load(&blob, 1280).err().expect("shape");
    assert_eq!(e, BlobError::InputMismatch { expected: 32, got: 1280 });
    assert!(e.to_string().contains("1280"));

    let mut magic = blob.clone();
    magic[0] = b'X';
    assert_eq!(Policy::load(&magic, 32).err(), Some(BlobError::BadMagic));

    let mut p = Policy::load(&blob, 32).expect("load");
    let mut out = [0.0; CONTROLS];
    assert_eq!(p.step(&[0.0; 31], &mut out), Err(PolicyError::InputMismatch { expected: 32, got: 31 }));
}
