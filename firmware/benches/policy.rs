//! Benchmark: int8 policy step latency against the float reference implementation of the
//! same network, for lstm (2 × 100), fc (2 × 400) and fc5 (2 × 100) at D = 1280; the
//! policy's RAM (size of `Policy`) and blob sizes; and the end-to-end fc (the paper's conv
//! encoder on a 128 × 72 RGB image, 2 × 400 head) through the int8 encoder, with the size
//! of its `ConvScratch`. Run:
//! `cargo bench -p crossroom-firmware --features alloc,std --bench policy` (without `std`
//! the SIMD kernels are not detected); `CROSSROOM_BENCH_INT8_ONLY=1` skips the slow float
//! references.

use std::hint::black_box;
use std::time::Instant;

use crossroom_firmware::policy::blob::Arch;
use crossroom_firmware::policy::float::{FloatConv, FloatDense, FloatEncoder, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_firmware::policy::{CONTROLS, ConvScratch, Policy, PolicyInput};

fn w(n: usize, s: f32, seed: usize) -> Vec<f32> {
    (0..n).map(|i| (((i + seed) * 2654435761usize % 1000) as f32 / 500.0 - 1.0) * s).collect()
}

fn dense(i: usize, o: usize, relu: bool, seed: usize) -> FloatLayer {
    FloatLayer::Dense(FloatDense {
        inputs: i,
        outputs: o,
        w: w(i * o, 1.0 / (i as f32).sqrt(), seed),
        b: w(o, 0.1, seed + 1),
        relu,
    })
}

fn lstm(i: usize, h: usize, seed: usize) -> FloatLayer {
    FloatLayer::Lstm(FloatLstm {
        inputs: i,
        hidden: h,
        wx: w(4 * h * i, 1.0 / (i as f32).sqrt(), seed),
        wh: w(4 * h * h, 0.1, seed + 2),
        b: w(4 * h, 0.1, seed + 3),
    })
}

/// How long each measurement first runs unmeasured, so that no measured call pays for
/// cold caches (a count of calls alone is 3 ms for the lstm step).
const WARM_UP: std::time::Duration = std::time::Duration::from_millis(300);

/// Microseconds a call: the median of five runs of `iters` calls (after [`WARM_UP`] and at
/// least `iters / 10` calls), which neighbours on a shared machine disturb less than a
/// single mean.
fn time(mut f: impl FnMut(), iters: u32) -> f64 {
    let t = Instant::now();
    let mut n = 0;
    while n < iters / 10 || t.elapsed() < WARM_UP {
        f();
        n += 1;
    }
    let mut runs: Vec<f64> = (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..iters {
                f();
            }
            t.elapsed().as_secs_f64() * 1e6 / iters as f64
        })
        .collect();
    runs.sort_by(f64::total_cmp);
    runs[2]
}

fn main() {
    let d = 1280;
    let nets = [
        (
            "lstm 2x100",
            FloatPolicy {
                arch: Arch::Lstm,
                input: PolicyInput::POOLED,
                encoder: None,
                layers: vec![lstm(d, 100, 1), lstm(100, 100, 2), dense(100, CONTROLS, false, 3)],
            },
        ),
        (
            "fc 2x400",
            FloatPolicy {
                arch: Arch::Fc,
                input: PolicyInput::POOLED,
                encoder: None,
                layers: vec![dense(d, 400, true, 4), dense(400, 400, true, 5), dense(400, CONTROLS, false, 6)],
            },
        ),
        (
            "fc5 2x100",
            FloatPolicy {
                arch: Arch::Fc5,
                input: PolicyInput::POOLED,
                encoder: None,
                layers: vec![dense(5 * d, 100, true, 7), dense(100, 100, true, 8), dense(100, CONTROLS, false, 9)],
            },
        ),
    ];
    let frames: Vec<Vec<f32>> = (0..16).map(|t| w(d, 2.0, t * 7).iter().map(|v| v.abs()).collect()).collect();
    println!("policy bench, D = {d}, one thread, {}", std::env::consts::ARCH);
    println!("  size_of::<Policy>() = {} bytes (activations, fc5 ring, LSTM state)", std::mem::size_of::<Policy>());
    for (name, net) in nets {
        let blob = net.quantize(std::slice::from_ref(&frames)).expect("quantize");
        let mut p = Box::new(Policy::load(&blob).expect("load"));
        let mut out = [0.0; CONTROLS];
        let mut k = 0;
        let q = time(
            || {
                p.step(black_box(&frames[k % 16]), &mut out).expect("step");
                k += 1;
            },
            2000,
        );
        if std::env::var_os("CROSSROOM_BENCH_INT8_ONLY").is_some() {
            println!("  {name:10} int8 {q:8.1} µs/step");
            continue;
        }
        let mut st = net.new_state();
        let mut k = 0;
        let f = time(
            || {
                black_box(net.step(&mut st, black_box(&frames[k % 16])));
                k += 1;
            },
            500,
        );
        println!(
            "  {name:10} int8 {q:8.1} µs/step   float reference {f:8.1} µs/step   ({:.1}x)   blob {} bytes",
            f / q,
            blob.len()
        );
    }
    end_to_end();
    gate_kernel();
}

fn end_to_end() {
    let (iw, ih) = (128, 72);
    let conv = |i: usize, o: usize, k: usize, seed: usize| FloatConv {
        in_channels: i,
        out_channels: o,
        kernel: k,
        w: w(o * i * k * k, 1.0 / ((i * k * k) as f32).sqrt(), seed),
        b: w(o, 0.05, seed + 1),
    };
    let encoder = FloatEncoder {
        width: iw,
        height: ih,
        convs: vec![conv(3, 12, 5, 1), conv(12, 24, 5, 2), conv(24, 48, 5, 3), conv(48, 64, 3, 4)],
    };
    let f = encoder.output_len();
    let net = FloatPolicy {
        arch: Arch::Fc,
        input: PolicyInput::Rgb { width: iw as u16, height: ih as u16 },
        encoder: Some(encoder),
        layers: vec![dense(f, 400, true, 5), dense(400, 400, true, 6), dense(400, CONTROLS, false, 7)],
    };
    let images: Vec<Vec<u8>> =
        (0..4).map(|t| (0..iw * ih * 3).map(|i| ((i * 7 + t * 31) % 251) as u8).collect()).collect();
    let cal: Vec<Vec<f32>> = images.iter().map(|im| FloatEncoder::image_input(im, iw, ih)).collect();
    let blob = net.quantize(std::slice::from_ref(&cal)).expect("quantize");
    let mut p = Box::new(Policy::load(&blob).expect("load"));
    let mut scratch = Box::new(ConvScratch::new());
    let mut out = [0.0; CONTROLS];
    let mut k = 0;
    let q = time(
        || {
            p.step_image(black_box(&images[k % 4]), iw, ih, &mut scratch, &mut out).expect("step");
            k += 1;
        },
        100,
    );
    let mut st = net.new_state();
    let fl = time(
        || {
            black_box(net.step(&mut st, black_box(&cal[0])));
        },
        10,
    );
    println!(
        "  e2e fc 128x72 int8 {:8.2} ms/frame float reference {:8.2} ms/frame ({:.1}x)   blob {} bytes, size_of::<ConvScratch>() = {} bytes",
        q / 1e3,
        fl / 1e3,
        fl / q,
        blob.len(),
        std::mem::size_of::<ConvScratch>()
    );
}

/// The LSTM's gate matrix-vector product alone (`quant::dot_i8_rows_on`, as the policy
/// runs it, on each kernel this CPU has) on matrices of 1 280 columns: 100 rows (128 KB) to
/// 400 (the first layer's gates, 512 KB) and 1 600 (2 MB, beyond L2 on most CPUs). A rate
/// that falls as the matrix grows is the memory's limit, not the kernel's. Without `std`
/// only the portable kernel runs.
fn gate_kernel() {
    use crossroom_firmware::quant::{DotKernel, WeightRows, dot_i8_rows_on};
    let cols = 1280;
    let x: Vec<i8> = (0..cols).map(|i| ((i * 37) % 255) as i8).collect();
    for kernel in DotKernel::ALL.into_iter().filter(|k| k.is_available()) {
        for rows in [100usize, 200, 400, 800, 1600] {
            // Weights in −127..=127, as the quantiser writes them (a matrix holding −128
            // takes AVX2's checked four-row kernel instead).
            let wt: Vec<u8> =
                (0..rows * cols).map(|i| ((((i * 2654435761usize) >> 7) % 255) as i16 - 127) as i8 as u8).collect();
            let m = WeightRows::new(&wt, cols);
            let mut acc = vec![0i32; rows];
            let us = time(
                || {
                    dot_i8_rows_on(kernel, black_box(&x), m, &mut acc);
                    black_box(&acc);
                },
                if rows <= 400 { 20_000 } else { 4_000 },
            );
            let macs = (rows * cols) as f64;
            println!(
                "gate kernel {:<10} {rows:>5} x {cols} ({:>5} KB): {us:8.2} µs, {:6.1} GMAC/s",
                format!("{kernel:?}"),
                rows * cols / 1024,
                macs / us / 1e3
            );
        }
    }
}
