//! The policy step loop allocates nothing: a counting global allocator around 200 steps of
//! an lstm at D = 1280 and 50 steps of an end-to-end lstm on 128×72 images (counted per
//! thread, so other tests do not interfere).

use std::alloc::{GlobalAlloc, Layout, System};
use std::cell::Cell;

use crossroom_firmware::policy::blob::Arch;
use crossroom_firmware::policy::float::{FloatConv, FloatDense, FloatEncoder, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy, PolicyInput};

struct Counting;

thread_local! {
    static ALLOCS: Cell<u64> = const { Cell::new(0) };
}

#[allow(unsafe_code)]
// SAFETY: forwards to the system allocator; only counts.
unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        let _ = ALLOCS.try_with(|c| c.set(c.get() + 1));
        // SAFETY: same contract as the caller's.
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        // SAFETY: same contract as the caller's.
        unsafe { System.dealloc(p, l) }
    }
}

#[global_allocator]
static A: Counting = Counting;

/// Allocations this thread makes while running `f`.
fn allocations_in(f: impl FnOnce()) -> u64 {
    let before = ALLOCS.with(|c| c.get());
    f();
    ALLOCS.with(|c| c.get()) - before
}

/// Deterministic weights in [-s, s].
fn weights(n: usize, s: f32) -> Vec<f32> {
    (0..n).map(|i| ((i * 2654435761usize % 1000) as f32 / 500.0 - 1.0) * s).collect()
}

/// An lstm layer with deterministic weights.
fn lstm(inputs: usize, hidden: usize) -> FloatLayer {
    FloatLayer::Lstm(FloatLstm {
        inputs,
        hidden,
        wx: weights(4 * hidden * inputs, if inputs > hidden { 0.03 } else { 0.1 }),
        wh: weights(4 * hidden * hidden, 0.1),
        b: weights(4 * hidden, 0.1),
    })
}

/// The linear layer to the controls.
fn head(inputs: usize) -> FloatLayer {
    FloatLayer::Dense(FloatDense {
        inputs,
        outputs: CONTROLS,
        w: weights(CONTROLS * inputs, 0.1),
        b: vec![0.0; CONTROLS],
        relu: false,
    })
}

#[test]
fn step_loop_allocates_nothing() {
    let (d, h) = (1280, 100);
    let net = FloatPolicy {
        arch: Arch::Lstm,
        input: PolicyInput::POOLED,
        encoder: None,
        layers: vec![lstm(d, h), lstm(h, h), head(h)],
    };
    let frames: Vec<Vec<f32>> =
        (0..20).map(|t| weights(d, 1.0 + t as f32 * 0.01).iter().map(|v| v.abs()).collect()).collect();
    let blob = net.quantize(std::slice::from_ref(&frames)).expect("quantize");
    let mut policy = Box::new(Policy::load(&blob).expect("load"));
    let mut out = [0.0; CONTROLS];
    let allocs = allocations_in(|| {
        for k in 0..200 {
            policy.step(&frames[k % frames.len()], &mut out).expect("step");
            if k == 100 {
                policy.reset();
            }
        }
    });
    assert_eq!(allocs, 0, "the step loop allocated");
    assert!(out.iter().all(|v| v.is_finite()));
}

#[test]
fn end_to_end_step_allocates_nothing() {
    let (iw, ih) = (128, 72);
    let conv = |i: usize, o: usize, k: usize| FloatConv {
        in_channels: i,
        out_channels: o,
        kernel: k,
        w: weights(o * i * k * k, 1.0 / ((i * k * k) as f32).sqrt()),
        b: vec![0.01; o],
    };
    let encoder = FloatEncoder {
        width: iw,
        height: ih,
        convs: vec![conv(3, 12, 5), conv(12, 24, 5), conv(24, 48, 5), conv(48, 64, 3)],
    };
    let f = encoder.output_len();
    let h = 32;
    let net = FloatPolicy {
        arch: Arch::Lstm,
        input: PolicyInput::Rgb { width: iw as u16, height: ih as u16 },
        encoder: Some(encoder),
        layers: vec![lstm(f, h), head(h)],
    };
    let images: Vec<Vec<u8>> =
        (0..3).map(|t| (0..iw * ih * 3).map(|i| ((i * 7 + t * 31) % 251) as u8).collect()).collect();
    let cal: Vec<Vec<f32>> = images.iter().map(|im| FloatEncoder::image_input(im, iw, ih)).collect();
    let blob = net.quantize(std::slice::from_ref(&cal)).expect("quantize");
    let mut policy = Box::new(Policy::load(&blob).expect("load"));
    let mut scratch = Box::new(ConvScratch::new());
    let mut out = [0.0; CONTROLS];
    let allocs = allocations_in(|| {
        for k in 0..50 {
            policy.step_image(&images[k % images.len()], iw, ih, &mut scratch, &mut out).expect("step");
        }
    });
    assert_eq!(allocs, 0, "the end-to-end step loop allocated");
    assert!(out.iter().all(|v| v.is_finite()));
}
