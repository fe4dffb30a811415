//! Benchmark: MobileNetV2 features through tract-onnx on one core, at 224 × 224, 160 × 120
//! (the default camera) and 128 × 128, including the shared preprocessing, then at 160 × 120
//! with 1 to 16 images a call (`Backbone::load_batched`). Run:
//! `cargo bench -p crossroom-firmware --features backbone --bench backbone`.

use std::path::Path;
use std::time::Instant;

use crossroom_firmware::backbone::{Backbone, RgbView};

fn main() {
    let model = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mobilenet_v2_features.onnx");
    let (cw, ch) = (160usize, 120usize);
    let rgb: Vec<u8> = (0..cw * ch * 3).map(|i| (i * 31 % 251) as u8).collect();
    println!("backbone bench: {} (one thread)", model.display());
    for (w, h) in [(224, 224), (160, 120), (128, 128)] {
        let b = Backbone::load(&model, w, h).expect("load");
        for _ in 0..3 {
            b.run(&rgb, cw, ch).expect("run");
        }
        let n = 20;
        let t = Instant::now();
        for _ in 0..n {
            std::hint::black_box(b.run(&rgb, cw, ch).expect("run"));
        }
        println!(
            "  input {w:3}x{h:<3}  {:6.2} ms per frame (160x120 camera frame, resize + normalise + inference)",
            t.elapsed().as_secs_f64() * 1e3 / n as f64
        );
    }
    for batch in [1usize, 4, 8, 16] {
        let b = Backbone::load_batched(&model, cw, ch, batch).expect("load");
        let images = vec![RgbView { data: &rgb, width: cw, height: ch }; batch];
        b.features(&images).expect("warm up");
        let calls = (48 / batch).max(3);
        let t = Instant::now();
        for _ in 0..calls {
            std::hint::black_box(b.features(&images).expect("run"));
        }
        println!(
            "  input 160x120, batch {batch:2}  {:6.2} ms per image",
            t.elapsed().as_secs_f64() * 1e3 / (calls * batch) as f64
        );
    }
}
