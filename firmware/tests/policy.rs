//! The int8 policy against its float reference, and the blob's validation.

use crossroom_firmware::policy::blob::write::{downgrade, upgrade};
use crossroom_firmware::policy::blob::{Arch, BlobError, BlobView, INPUT_RECORD_AT, LayerView, VERSION, crc32};
use crossroom_firmware::policy::float::{FloatConv, FloatDense, FloatEncoder, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy, PolicyError, PolicyInput};
use proptest::prelude::*;

/// RMS control error of the int8 policy relative to the RMS output of the same float network
/// with its weights rounded to int8 ([`FloatPolicy::with_int8_weights`]), over held-out
/// frames from the calibration distribution: the kernels' own error (activation rounding,
/// gate tables, fixed-point LSTM state). Worst of 300 random networks: 0.025 (LSTM).
const KERNEL_REL_RMS_TOL: f32 = 0.05;
/// The same against the float network itself: the kernels' error plus the weight rounding,
/// which a near-integrating LSTM unit (forget gate close to 1) amplifies over a sequence.
/// Worst of 300 random networks: 0.035; one case proptest found in CI: 0.064, of which
/// 0.061 is the weight rounding alone (its entry in `policy.proptest-regressions`).
const POLICY_REL_RMS_TOL: f32 = 0.1;
/// End-to-end policies: RMS control error relative to the RMS frame-to-frame variation of
/// the float controls (the encoder's requantised convolutions add error).
const E2E_REL_RMS_TOL: f32 = 0.1;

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
    FloatPolicy { arch, input: PolicyInput::Features { strips: 1, features: d as u16 }, encoder: None, layers }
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
    let mut p = Policy::load(blob).expect("load");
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
        let kernel = rel_rms(&net.with_int8_weights(), &blob, &test);
        prop_assert!(kernel < KERNEL_REL_RMS_TOL, "{arch:?} d={d}: relative RMS error {kernel} against the int8-weight float network");
        let total = rel_rms(&net, &blob, &test);
        prop_assert!(total < POLICY_REL_RMS_TOL, "{arch:?} d={d}: relative RMS error {total} against the float network");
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
    let mut p = Policy::load(&blob).expect("load");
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
    assert!(Policy::load(&blob).is_ok());

    let mut bad = blob.clone();
    let mid = bad.len() / 2;
    bad[mid] ^= 0x40;
    let e = Policy::load(&bad).err().expect("crc");
    assert!(matches!(e, BlobError::BadCrc { .. }) && e.to_string().contains("CRC mismatch"), "{e}");

    let mut v4 = blob.clone();
    v4[4] = 4;
    let n = v4.len() - 4;
    let crc = crc32(&v4[..n]);
    v4[n..].copy_from_slice(&crc.to_le_bytes());
    let e = Policy::load(&v4).err().expect("version");
    assert_eq!(e, BlobError::UnsupportedVersion(4));
    assert!(e.to_string().contains("version 4"));

    let e = Policy::load(&blob[..blob.len() / 3]).err().expect("truncated");
    assert!(matches!(e, BlobError::BadCrc { .. } | BlobError::Truncated { .. }), "{e}");
    let e = Policy::load(&blob[..10]).err().expect("truncated");
    assert!(matches!(e, BlobError::Truncated { .. }) && e.to_string().contains("truncated"), "{e}");

    // The blob says what it takes; a record that does not match the input size is refused.
    assert_eq!(Policy::load(&blob).expect("load").input(), PolicyInput::Features { strips: 1, features: 32 });
    let mut lie = blob.clone();
    lie[INPUT_RECORD_AT + 2] = 2; // two strips of 32 = 64 values, but the input is 32
    let n = lie.len() - 4;
    let crc = crc32(&lie[..n]);
    lie[n..].copy_from_slice(&crc.to_le_bytes());
    let e = Policy::load(&lie).err().expect("input record");
    assert_eq!(e, BlobError::BadInput);
    assert!(e.to_string().contains("input record"), "{e}");

    let mut magic = blob.clone();
    magic[0] = b'X';
    assert_eq!(Policy::load(&magic).err(), Some(BlobError::BadMagic));

    // The float output scales are the last 6 × 4 bytes before the CRC: a non-finite or
    // absurd one would step to non-finite controls, so the blob is refused.
    for bad_scale in [f32::NAN, f32::INFINITY, 1e30] {
        let mut scaled = blob.clone();
        let n = scaled.len() - 4;
        scaled[n - 24..n - 20].copy_from_slice(&bad_scale.to_le_bytes());
        let crc = crc32(&scaled[..n]);
        scaled[n..].copy_from_slice(&crc.to_le_bytes());
        let last = 2; // the fc's third layer
        assert_eq!(Policy::load(&scaled).err(), Some(BlobError::BadQuant(last)), "scale {bad_scale}");
    }

    let mut p = Policy::load(&blob).expect("load");
    let mut out = [0.0; CONTROLS];
    assert_eq!(p.step(&[0.0; 31], &mut out), Err(PolicyError::InputMismatch { expected: 32, got: 31 }));
}

/// A small end-to-end network: two convolutions on a `w`×`h` image, then `arch`'s head.
fn e2e_network(arch: Arch, w: usize, h: usize, seed: u64) -> FloatPolicy {
    let mut r = Rng(seed | 1);
    let mut conv = |i: usize, o: usize, k: usize| {
        let s = 2.0 / ((i * k * k) as f32).sqrt();
        let b = r.vec(o, 0.05).iter().map(|v| v + 0.1).collect();
        FloatConv { in_channels: i, out_channels: o, kernel: k, w: r.vec(o * i * k * k, s), b }
    };
    let encoder = FloatEncoder { width: w, height: h, convs: vec![conv(3, 4, 5), conv(4, 8, 3)] };
    let f = encoder.output_len();
    let layers = match arch {
        Arch::Lstm => vec![lstm(&mut r, f, 16), dense(&mut r, 16, CONTROLS, false)],
        _ => vec![dense(&mut r, f, 32, true), dense(&mut r, 32, CONTROLS, false)],
    };
    FloatPolicy { arch, input: PolicyInput::Rgb { width: w as u16, height: h as u16 }, encoder: Some(encoder), layers }
}

/// Moving RGB8 scenes: coloured blobs drifting over a gradient, as a camera sees walls and
/// obstacles slide by.
fn images(w: usize, h: usize, n: usize, seed: u64) -> Vec<Vec<u8>> {
    let mut r = Rng(seed | 1);
    let blobs: Vec<[f32; 6]> =
        (0..4).map(|_| [r.f() * w as f32, r.f() * h as f32, (r.f() - 0.5) * 3.0, r.f(), r.f(), r.f()]).collect();
    (0..n)
        .map(|t| {
            let mut img = vec![0u8; w * h * 3];
            for y in 0..h {
                for x in 0..w {
                    for c in 0..3 {
                        let mut v = 30.0 * c as f32 + 60.0 * y as f32 / h as f32;
                        for b in &blobs {
                            let (dx, dy) = (x as f32 - b[0] - b[2] * t as f32, y as f32 - b[1]);
                            v += 220.0 * b[3 + c] * (-(dx * dx + dy * dy) / 12.0).exp();
                        }
                        img[(y * w + x) * 3 + c] = v.clamp(0.0, 255.0) as u8;
                    }
                }
            }
            img
        })
        .collect()
}

#[test]
fn end_to_end_int8_policies_track_their_float_reference() {
    let (w, h) = (24, 16);
    for arch in [Arch::Fc, Arch::Lstm] {
        let net = e2e_network(arch, w, h, 11);
        net.validate().expect("valid");
        let frames = images(w, h, 60, 3);
        let x: Vec<Vec<f32>> = frames.iter().map(|f| FloatEncoder::image_input(f, w, h)).collect();
        let blob = net.quantize(&[x[..40].to_vec()]).expect("quantize");
        let mut p = Policy::load(&blob).expect("load");
        assert_eq!(p.image_size(), Some((w, h)));
        let mut scratch = Box::new(ConvScratch::new());
        let mut st = net.new_state();
        let (mut got_all, mut want_all) = (vec![], vec![]);
        for (img, xi) in frames.iter().zip(&x) {
            want_all.push(net.step(&mut st, xi));
            let mut got = [0.0; CONTROLS];
            p.step_image(img, w, h, &mut scratch, &mut got).expect("step");
            got_all.push(got);
        }
        // Error relative to how much the float controls vary from frame to frame (the
        // signal), not to their mean, which a dead encoder would also reproduce.
        let (mut err, mut var) = (0.0f32, 0.0f32);
        for k in 0..CONTROLS {
            let mean = want_all.iter().map(|v| v[k]).sum::<f32>() / want_all.len() as f32;
            for (g, wv) in got_all.iter().zip(&want_all) {
                err += (g[k] - wv[k]).powi(2);
                var += (wv[k] - mean).powi(2);
            }
        }
        let rel = (err / var.max(1e-12)).sqrt();
        eprintln!("{arch:?}: error / signal RMS {rel} (signal RMS {})", (var / (60.0 * 6.0)).sqrt());
        assert!(var / (60.0 * 6.0) > 1e-6, "{arch:?}: the float controls do not depend on the image");
        assert!(rel < E2E_REL_RMS_TOL, "{arch:?}: relative RMS error {rel}");
        // A control: a different image gives a different control.
        let mut a = [0.0; CONTROLS];
        let mut b = [0.0; CONTROLS];
        p.reset();
        p.step_image(&frames[0], w, h, &mut scratch, &mut a).expect("step");
        p.reset();
        p.step_image(&images(w, h, 1, 99)[0], w, h, &mut scratch, &mut b).expect("step");
        assert_ne!(a, b);
    }
}

#[test]
fn end_to_end_input_errors_are_clear() {
    let (w, h) = (24, 16);
    let net = e2e_network(Arch::Fc, w, h, 5);
    let x: Vec<Vec<f32>> = images(w, h, 4, 1).iter().map(|f| FloatEncoder::image_input(f, w, h)).collect();
    let blob = net.quantize(&[x]).expect("quantize");
    let mut p = Policy::load(&blob).expect("the backbone size does not apply to an image policy");
    let mut out = [0.0; CONTROLS];
    let mut scratch = Box::new(ConvScratch::new());
    let e = p.step(&[0.0; 1280], &mut out).expect_err("features");
    assert_eq!(e, PolicyError::WrongInputKind { takes_images: true });
    assert!(e.to_string().contains("camera images"));
    let e = p.step_image(&[0; 20 * 16 * 3], 20, 16, &mut scratch, &mut out).expect_err("size");
    assert_eq!(e, PolicyError::ImageMismatch { expected: (w, h), got: (20, 16) });
    assert!(e.to_string().contains("24x16"), "{e}");
    let e = p.step_image(&[0; 10], w, h, &mut scratch, &mut out).expect_err("short buffer");
    assert!(matches!(e, PolicyError::ImageMismatch { .. }));

    let feat = network(Arch::Fc, 32, 5);
    let fblob = feat.quantize(&sequences(32, 2, 10, 2)).expect("quantize");
    let mut fp = Policy::load(&fblob).expect("load");
    let e = fp.step_image(&[0; 24 * 16 * 3], w, h, &mut scratch, &mut out).expect_err("no encoder");
    assert_eq!(e, PolicyError::WrongInputKind { takes_images: false });

    // Every single-byte corruption of an image blob is refused.
    for i in (0..blob.len()).step_by(7) {
        let mut bad = blob.clone();
        bad[i] ^= 0x5a;
        assert!(BlobView::parse(&bad).is_err(), "byte {i}");
    }
    // A float model that is inconsistent is refused before quantising.
    let mut broken = net.clone();
    broken.input = PolicyInput::Rgb { width: w as u16 + 1, height: h as u16 };
    assert!(broken.quantize(&[]).expect_err("shape").contains("encoder"));
}

#[test]
fn old_blobs_load_as_they_did_and_upgrade_to_the_same_policy() {
    // Version 1 (features) and 2 (an image) blobs have no input record: their input is the
    // old rule's, and `upgrade` gives back exactly the version 3 bytes.
    let feat = network(Arch::Lstm, 1280, 3);
    let seqs = sequences(1280, 2, 12, 8);
    let (w, h) = (24, 16);
    let img = e2e_network(Arch::Fc, w, h, 4);
    let x: Vec<Vec<f32>> = images(w, h, 6, 2).iter().map(|f| FloatEncoder::image_input(f, w, h)).collect();
    for (blob, want_version, input) in [
        (feat.quantize(&seqs).expect("quantize"), 1, PolicyInput::POOLED),
        (img.quantize(&[x]).expect("quantize"), 2, PolicyInput::Rgb { width: w as u16, height: h as u16 }),
    ] {
        let view = BlobView::parse(&blob).expect("v3 parses");
        assert_eq!((view.version, view.input), (VERSION, input));
        let old = downgrade(&blob).expect("downgrade");
        let old_view = BlobView::parse(&old).expect("old parses");
        assert_eq!((old_view.version, old_view.input), (want_version, input), "the legacy rule");
        assert_eq!(old.len() + 8, blob.len());
        assert_eq!(upgrade(&old, None).expect("upgrade"), blob);
        assert_eq!(upgrade(&old, Some(input)).expect("upgrade"), blob);
        // An upgrade that names another input of a different size is refused.
        assert_eq!(upgrade(&old, Some(PolicyInput::strips(2))).err(), Some(BlobError::BadInput));
    }
    // The same outputs from the old and the new layout.
    let blob = feat.quantize(&seqs).expect("quantize");
    let old = downgrade(&blob).expect("downgrade");
    let (mut a, mut b) = (Policy::load(&blob).expect("new"), Policy::load(&old).expect("old"));
    for x in &seqs[0] {
        let (mut ya, mut yb) = ([0.0; CONTROLS], [0.0; CONTROLS]);
        a.step(x, &mut ya).expect("step");
        b.step(x, &mut yb).expect("step");
        assert_eq!(ya, yb);
    }
}

/// The parser finds which weight matrices hold a −128 (the one weight the AVX2 matrix
/// kernel cannot take without a check), matrix by matrix, and a policy with one planted
/// still loads and steps.
#[test]
fn weight_matrices_holding_minus_128_are_found_by_the_parser() {
    let net = network(Arch::Lstm, 48, 11);
    let blob = net.quantize(&sequences(48, 2, 10, 3)).expect("quantize");
    let view = BlobView::parse(&blob).expect("parse");
    let layers: Vec<_> = view.layers().copied().collect();
    // The quantiser writes weights in −127..=127; layers past the last have no matrices,
    // whatever their index.
    for i in [layers.len(), 8, 9, 1000, usize::MAX] {
        assert!(view.weight_rows(i).iter().all(|w| w.bytes().is_empty() && !w.holds_min()), "layer {i}");
    }
    for i in 0..layers.len() {
        for w in view.weight_rows(i) {
            assert!(!w.holds_min(), "layer {i}");
        }
    }
    // Plant a −128 in each matrix in turn and re-sign the blob.
    let offset = |s: &[u8]| s.as_ptr() as usize - blob.as_ptr() as usize;
    for (i, layer) in layers.iter().enumerate() {
        let mats: Vec<&[u8]> = match layer {
            LayerView::Lstm(l) => vec![l.wx, l.wh],
            LayerView::Dense(l) => vec![l.weights],
            LayerView::Conv(_) => vec![],
        };
        for (k, m) in mats.iter().enumerate() {
            let mut planted = blob.clone();
            planted[offset(m) + m.len() / 2] = 0x80;
            let n = planted.len() - 4;
            let crc = crc32(&planted[..n]);
            planted[n..].copy_from_slice(&crc.to_le_bytes());
            let v = BlobView::parse(&planted).expect("parse planted");
            for j in 0..layers.len() {
                for (kk, w) in v.weight_rows(j).iter().enumerate() {
                    assert_eq!(
                        w.holds_min(),
                        (j, kk) == (i, k),
                        "planted in layer {i} matrix {k}; layer {j} matrix {kk}"
                    );
                    assert_eq!(w.holds_min(), w.bytes().contains(&0x80));
                }
            }
            let mut p = Policy::load(&planted).expect("load planted");
            let mut out = [0.0; CONTROLS];
            p.step(&[0.5; 48], &mut out).expect("step");
            assert!(out.iter().all(|v| v.is_finite()));
        }
    }
}
