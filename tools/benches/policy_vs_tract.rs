//! The shipped feature policies (the RC1 lstm and fc), one control step each: the firmware's
//! int8 kernels against tract running the float ONNX export of the same network (S = 1,
//! N = 1, state fed back); and the end-to-end fc on a 128 × 72 image (int8 encoder and head
//! against tract's Conv/MaxPool), whose encoder is the shipped lstm's kind.
//!
//! `cargo bench -p crossroom-tools --bench policy_vs_tract`

use std::path::Path;
use std::time::{Duration, Instant};

use crossroom_firmware::backbone::FEATURES;
use crossroom_firmware::policy::float::FloatEncoder;
use crossroom_firmware::policy::{ConvScratch, Policy};
use crossroom_train::runtime::OnnxPolicy;

/// How long each policy first runs unmeasured, so that no measured step pays for cold
/// caches.
const WARM_UP: Duration = Duration::from_millis(300);

/// Runs `f` for [`WARM_UP`].
fn warm_up(mut f: impl FnMut()) {
    let t = Instant::now();
    while t.elapsed() < WARM_UP {
        f();
    }
}

fn main() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let x: Vec<f32> = (0..FEATURES).map(|i| ((i * 37 % 101) as f32) / 101.0).collect();
    println!("one step, D = {FEATURES} (median of 5 runs of 2000 steps)");
    for name in ["policy_rc1_lstm", "policy_fc"] {
        let blob = std::fs::read(models.join(format!("{name}.q8"))).expect("blob");
        let onnx = std::fs::read(models.join(format!("{name}.onnx"))).expect("onnx");
        let mut q = Policy::load(&blob).expect("int8 policy");
        let f = OnnxPolicy::load(&onnx, 1, 1).expect("tract plan");
        let n = f.layers * f.hidden;
        let (mut h, mut c) = (vec![0.0f32; n], vec![0.0f32; n]);
        let steps = 2000;
        let mut int8 = Vec::new();
        let mut tract = Vec::new();
        let mut out = [0.0; 6];
        warm_up(|| q.step(std::hint::black_box(&x), &mut out).expect("step"));
        warm_up(|| {
            std::hint::black_box(f.run(std::hint::black_box(&x), &h, &c).expect("run"));
        });
        for _ in 0..5 {
            let t = Instant::now();
            let mut out = [0.0; 6];
            for _ in 0..steps {
                q.step(std::hint::black_box(&x), &mut out).expect("step");
            }
            int8.push(t.elapsed().as_secs_f64() * 1e6 / steps as f64);
            let t = Instant::now();
            for _ in 0..steps {
                let o = f.run(std::hint::black_box(&x), &h, &c).expect("run");
                if !o.hn.is_empty() {
                    h = o.hn;
                    c = o.cn;
                }
            }
            tract.push(t.elapsed().as_secs_f64() * 1e6 / steps as f64);
        }
        int8.sort_by(f64::total_cmp);
        tract.sort_by(f64::total_cmp);
        println!(
            "{name:16} int8 {:7.1} µs   tract f32 {:7.1} µs   speed-up {:.1}×   blob {} bytes",
            int8[2],
            tract[2],
            tract[2] / int8[2],
            blob.len()
        );
    }
    let (blob, onnx) = (models.join("policy_e2e_fc.q8"), models.join("policy_e2e_fc.onnx"));
    let (Ok(blob), Ok(onnx)) = (std::fs::read(blob), std::fs::read(onnx)) else { return };
    let mut q = Policy::load(&blob).expect("int8 policy");
    let (w, h) = q.image_size().expect("an end-to-end policy");
    let f = OnnxPolicy::load(&onnx, 1, 1).expect("tract plan");
    let img: Vec<u8> = (0..w * h * 3).map(|i| (i * 7 % 251) as u8).collect();
    let x = FloatEncoder::image_input(&img, w, h);
    let mut scratch = Box::new(ConvScratch::new());
    let steps = 100;
    let (mut int8, mut tract) = (Vec::new(), Vec::new());
    let mut out = [0.0; 6];
    warm_up(|| q.step_image(std::hint::black_box(&img), w, h, &mut scratch, &mut out).expect("step"));
    warm_up(|| {
        std::hint::black_box(f.run(std::hint::black_box(&x), &[], &[]).expect("run"));
    });
    for _ in 0..5 {
        let t = Instant::now();
        let mut out = [0.0; 6];
        for _ in 0..steps {
            q.step_image(std::hint::black_box(&img), w, h, &mut scratch, &mut out).expect("step");
        }
        int8.push(t.elapsed().as_secs_f64() * 1e3 / steps as f64);
        let t = Instant::now();
        for _ in 0..steps {
            std::hint::black_box(f.run(std::hint::black_box(&x), &[], &[]).expect("run"));
        }
        tract.push(t.elapsed().as_secs_f64() * 1e3 / steps as f64);
    }
    int8.sort_by(f64::total_cmp);
    tract.sort_by(f64::total_cmp);
    println!(
        "policy_e2e_fc ({w}x{h}) int8 {:6.2} ms   tract f32 {:6.2} ms   speed-up {:.2}×   blob {} bytes",
        int8[2],
        tract[2],
        tract[2] / int8[2],
        blob.len()
    );
}
