//! The shipped policies, one control step each: the firmware's int8 kernels against tract
//! running the float ONNX export of the same network (S = 1, N = 1, state fed back).
//!
//! `cargo bench -p crossroom-tools --bench policy_vs_tract`

use std::path::Path;
use std::time::Instant;

use crossroom_firmware::backbone::FEATURES;
use crossroom_firmware::policy::Policy;
use crossroom_train::runtime::OnnxPolicy;

fn main() {
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let x: Vec<f32> = (0..FEATURES).map(|i| ((i * 37 % 101) as f32) / 101.0).collect();
    println!("one step, D = {FEATURES} (median of 5 runs of 2000 steps)");
    for name in ["policy_lstm", "policy_fc"] {
        let blob = std::fs::read(models.join(format!("{name}.q8"))).expect("blob");
        let onnx = std::fs::read(models.join(format!("{name}.onnx"))).expect("onnx");
        let mut q = Policy::load(&blob, FEATURES).expect("int8 policy");
        let f = OnnxPolicy::load(&onnx, 1, 1).expect("tract plan");
        let n = f.layers * f.hidden;
        let (mut h, mut c) = (vec![0.0f32; n], vec![0.0f32; n]);
        let steps = 2000;
        let mut int8 = Vec::new();
        let mut tract = Vec::new();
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
            "{name:12} int8 {:7.1} µs   tract f32 {:7.1} µs   speed-up {:.1}×   blob {} bytes",
            int8[2],
            tract[2],
            tract[2] / int8[2],
            blob.len()
        );
    }
}
