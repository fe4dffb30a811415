//! The converted backbone classifies real photographs correctly (top-1), which checks the
//! conversion and the shared preprocessing, not just that the file loads. Photographs:
//! scikit-image's sample data (CC0), committed in models/testdata.

use std::path::{Path, PathBuf};

use crossroom_firmware::backbone::{Backbone, BackboneError, FEATURES, argmax, preprocess};

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn load_png(path: &Path) -> (Vec<u8>, usize, usize) {
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(path).expect("test image")));
    let mut reader = dec.read_info().expect("png");
    let mut buf = vec![0; reader.output_buffer_size().expect("size")];
    let info = reader.next_frame(&mut buf).expect("frame");
    let (w, h) = (info.width as usize, info.height as usize);
    let ch = info.color_type.samples();
    let rgb = buf[..w * h * ch].chunks_exact(ch).flat_map(|p| [p[0], p[1], p[2]]).collect();
    (rgb, w, h)
}

#[test]
fn classifies_a_cat_and_a_cup_of_coffee() {
    let b = Backbone::load(&models().join("mobilenet_v2_features.onnx"), 224, 224).expect("load backbone");
    let (rgb, w, h) = load_png(&models().join("testdata/chelsea.png"));
    let out = b.run(&rgb, w, h).expect("run");
    assert_eq!(out.features.len(), FEATURES);
    let cat = argmax(&out.logits);
    assert!((281..=285).contains(&cat), "chelsea.png classified as {cat}, not a cat (281-285)");
    let (rgb, w, h) = load_png(&models().join("testdata/coffee.png"));
    let out = b.run(&rgb, w, h).expect("run");
    let cup = argmax(&out.logits);
    assert!(cup == 967 || cup == 968, "coffee.png classified as {cup}, not espresso (967) or cup (968)");
    // Pooled ReLU6 features are non-negative and bounded by 6.
    assert!(out.features.iter().all(|&v| (0.0..=6.0).contains(&v)));
}

#[test]
fn preprocessing_is_imagenet_normalised_nchw() {
    // A 2×1 image: red then blue; resized to itself it must come back normalised, NCHW.
    let x = preprocess(&[255, 0, 0, 0, 0, 255], 2, 1, 2, 1).expect("preprocess");
    let n = |v: f32, c: usize| (v - [0.485, 0.456, 0.406][c]) / [0.229, 0.224, 0.225][c];
    let want = [n(1.0, 0), n(0.0, 0), n(0.0, 1), n(0.0, 1), n(0.0, 2), n(1.0, 2)];
    for (a, b) in x.iter().zip(want) {
        assert!((a - b).abs() < 1e-6, "{x:?}");
    }
    let e = preprocess(&[0; 5], 2, 1, 2, 1).expect_err("wrong size");
    assert!(e.to_string().contains("5 bytes, expected 6"), "{e}");
}

#[test]
fn missing_or_corrupt_model_files_are_clear_errors() {
    let e = Backbone::load(Path::new("/nonexistent/backbone.onnx"), 224, 224).err().expect("missing");
    assert!(matches!(e, BackboneError::Model { .. }) && e.to_string().contains("/nonexistent/backbone.onnx"), "{e}");
    let dir = std::env::temp_dir().join(format!("crossroom-bb-{}", std::process::id()));
    std::fs::create_dir_all(&dir).expect("tmp");
    let bad = dir.join("truncated.onnx");
    let bytes = std::fs::read(models().join("mobilenet_v2_features.onnx")).expect("model");
    std::fs::write(&bad, &bytes[..bytes.len() / 2]).expect("write");
    let e = Backbone::load(&bad, 224, 224).err().expect("corrupt");
    assert!(e.to_string().contains("truncated.onnx"), "{e}");
}
