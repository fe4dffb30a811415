//! `policy_blob`: `BlobView::parse` and the int8 policy it loads, on blobs edited from valid
//! ones (fc, fc5, lstm, an end-to-end encoder) with the CRC fixed up after the edit, so the
//! checks after the CRC (header, input record, shapes, quantisation) and the kernels see
//! the bytes; raw bytes too.
//!
//! Checked: no panic; a blob that parses loads, steps on inputs of its size with finite
//! controls, and refuses an input of another size with an error.

use std::sync::OnceLock;

use arbitrary::{Arbitrary, Unstructured};
use crossroom_firmware::policy::blob::{Arch, BlobView, crc32};
use crossroom_firmware::policy::float::{FloatConv, FloatEncoder, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy, PolicyInput};

use crate::small_nets::{Rng, dense, lstm};

/// Feature width of the small feature policies.
const D: usize = 8;
/// Image of the small end-to-end policy.
const W: usize = 12;
const H: usize = 8;

#[derive(Debug, Arbitrary)]
struct Input {
    /// Which valid blob to start from (past the last: no blob, the raw bytes below).
    base: u8,
    edits: Vec<(u16, u8)>,
    /// Cut the blob to this many bytes (before the CRC fix-up).
    truncate: Option<u16>,
    /// Recompute the trailing CRC-32 after the edits.
    fix_crc: bool,
    raw: Vec<u8>,
    /// Input values per frame, cycled.
    values: Vec<f32>,
    frames: u8,
}

/// The valid blobs edits start from.
fn bases() -> &'static [Vec<u8>] {
    static BASES: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    BASES.get_or_init(|| {
        let mut r = Rng(0x9e37_79b9_7f4a_7c15);
        let features = PolicyInput::Features { strips: 1, features: D as u16 };
        let nets = [
            FloatPolicy {
                arch: Arch::Fc,
                input: features,
                encoder: None,
                layers: vec![dense(&mut r, D, 8, true), dense(&mut r, 8, CONTROLS, false)],
            },
            FloatPolicy {
                arch: Arch::Fc5,
                input: features,
                encoder: None,
                layers: vec![dense(&mut r, 5 * D, 8, true), dense(&mut r, 8, CONTROLS, false)],
            },
            FloatPolicy {
                arch: Arch::Lstm,
                input: features,
                encoder: None,
                layers: vec![lstm(&mut r, D, 4), lstm(&mut r, 4, 4), dense(&mut r, 4, CONTROLS, false)],
            },
        ];
        let calibration: Vec<Vec<Vec<f32>>> = vec![(0..8).map(|_| r.vec(D, 1.0)).collect()];
        let mut blobs: Vec<Vec<u8>> = nets.iter().map(|n| n.quantize(&calibration).expect("quantize")).collect();
        let conv = |r: &mut Rng, i: usize, o: usize, k: usize| FloatConv {
            in_channels: i,
            out_channels: o,
            kernel: k,
            w: r.vec(o * i * k * k, 0.3),
            b: r.vec(o, 0.05),
        };
        let encoder = FloatEncoder { width: W, height: H, convs: vec![conv(&mut r, 3, 2, 3), conv(&mut r, 2, 4, 3)] };
        let f = encoder.output_len();
        let e2e = FloatPolicy {
            arch: Arch::Lstm,
            input: PolicyInput::Rgb { width: W as u16, height: H as u16 },
            encoder: Some(encoder),
            layers: vec![lstm(&mut r, f, 4), dense(&mut r, 4, CONTROLS, false)],
        };
        let images: Vec<Vec<f32>> = (0..4)
            .map(|t| {
                let img: Vec<u8> = (0..W * H * 3).map(|i| (i * 7 + t * 31) as u8).collect();
                FloatEncoder::image_input(&img, W, H)
            })
            .collect();
        blobs.push(e2e.quantize(&[images]).expect("quantize the end-to-end policy"));
        blobs
    })
}

/// The target.
pub fn run(data: &[u8]) {
    let Ok(input) = Input::arbitrary_take_rest(Unstructured::new(data)) else { return };
    let mut blob = match bases().get(input.base as usize) {
        Some(b) => b.clone(),
        None => input.raw.clone(),
    };
    if let Some(n) = input.truncate {
        blob.truncate(n as usize);
    }
    for (at, v) in &input.edits {
        if !blob.is_empty() {
            let i = *at as usize % blob.len();
            blob[i] = *v;
        }
    }
    if input.fix_crc && blob.len() >= 4 {
        let n = blob.len() - 4;
        let crc = crc32(&blob[..n]);
        blob[n..].copy_from_slice(&crc.to_le_bytes());
    }
    let Ok(view) = BlobView::parse(&blob) else {
        assert!(Policy::load(&blob).is_err(), "load refuses what parse refuses");
        return;
    };
    let dim = view.input_dim();
    let mut policy = Policy::load(&blob).expect("a blob that parses loads");
    let mut out = [0.0f32; CONTROLS];
    let value = |i: usize| if input.values.is_empty() { 0.5 } else { input.values[i % input.values.len()] };
    if let Some((w, h)) = policy.image_size() {
        let mut scratch = Box::new(ConvScratch::new());
        for t in 0..(input.frames % 4) as usize {
            let img: Vec<u8> = (0..w * h * 3).map(|i| (value(i + t).abs() * 255.0) as u8).collect();
            policy.step_image(&img, w, h, &mut scratch, &mut out).expect("an image of the blob's size steps");
            assert!(out.iter().all(|v| v.is_finite()), "finite controls from a valid blob: {out:?}");
        }
        assert!(policy.step_image(&[0; 3], 1, 1, &mut scratch, &mut out).is_err(), "a wrong image is refused");
    } else {
        let frames = (input.frames % 8) as usize;
        for t in 0..frames {
            // Values as the tools give them: finite (a backbone's features, a depth image).
            let x: Vec<f32> = (0..dim).map(|i| value(i + t)).map(|v| if v.is_finite() { v } else { 0.0 }).collect();
            policy.step(&x, &mut out).expect("an input of the blob's size steps");
            assert!(out.iter().all(|v| v.is_finite()), "finite controls from a valid blob: {out:?}");
        }
        assert!(policy.step(&vec![0.0; dim + 1], &mut out).is_err(), "an input of another size is refused");
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The edits start from blobs the firmware loads, so the fuzzer is past the checks.
    #[test]
    fn every_base_blob_parses() {
        assert_eq!(bases().len(), 4);
        for b in bases() {
            BlobView::parse(b).expect("a base blob parses");
        }
    }
}
