//! The converted backbone classifies real photographs correctly (top-1), which checks the
//! conversion and the shared preprocessing, not just that the file loads. Photographs:
//! scikit-image's sample data (CC0), committed in models/testdata.

use std::path::{Path, PathBuf};

use crossroom_firmware::backbone::{Backbone, BackboneError, FEATURES, RgbView, argmax, preprocess};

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

/// Mirrored left–right, row by row.
fn mirrored(rgb: &[u8], w: usize) -> Vec<u8> {
    rgb.chunks_exact(3 * w).flat_map(|row| row.chunks_exact(3).rev().flatten().copied().collect::<Vec<u8>>()).collect()
}

fn distance(a: &[f32], b: &[f32]) -> f32 {
    a.iter().zip(b).map(|(x, y)| (x - y) * (x - y)).sum::<f32>().sqrt()
}

#[test]
fn strip_features_are_each_strips_features_left_to_right() {
    let (rgb, w, h) = load_png(&models().join("testdata/chelsea.png"));
    let half = w / 2;
    let b = Backbone::load(&models().join("mobilenet_v2_features.onnx"), half, h).expect("load backbone");
    let two = b.strip_features(&rgb, w, h, 2).expect("two strips");
    assert_eq!(two.len(), 2 * FEATURES);
    let strip = |x0: usize, x1: usize| -> Vec<u8> {
        rgb.chunks_exact(3 * w).flat_map(|row| row[3 * x0..3 * x1].iter().copied()).collect()
    };
    let left = b.run(&strip(0, half), half, h).expect("left").features;
    let right = b.run(&strip(half, w), w - half, h).expect("right").features;
    assert_eq!(two, [left, right].concat());
    assert_eq!(b.strip_features(&rgb, w, h, 1).expect("one strip"), b.run(&rgb, w, h).expect("run").features);
    // The global pool keeps little of left and right; two strips keep it: mirroring the photo
    // moves the strip features (relative to their size) more than the pooled ones.
    let flipped = mirrored(&rgb, w);
    let rel = |a: &[f32], b: &[f32]| distance(a, b) / a.iter().map(|v| v * v).sum::<f32>().sqrt();
    let pooled = rel(&b.run(&rgb, w, h).expect("run").features, &b.run(&flipped, w, h).expect("run").features);
    let strips = rel(&two, &b.strip_features(&flipped, w, h, 2).expect("mirrored strips"));
    eprintln!("mirroring moves two-strip features by {strips:.3} of their size, pooled ones by {pooled:.3}");
    assert!(strips > 1.5 * pooled, "mirroring moves strip features by {strips:.3}, pooled ones by {pooled:.3}");
    // Bad requests are errors, not panics.
    assert!(matches!(b.strip_features(&rgb, w, h, 0), Err(BackboneError::BadStrips { strips: 0, .. })));
    assert!(matches!(b.strip_features(&rgb[1..], w, h, 2), Err(BackboneError::BadImage { .. })));
    let e = b.strip_features(&rgb, w, h, w + 1).expect_err("too many strips");
    assert!(e.to_string().contains(&format!("{w}-pixel-wide image into {} strips", w + 1)), "{e}");
}

#[test]
fn a_batch_gives_each_image_its_own_features_bit_for_bit() {
    let model = models().join("mobilenet_v2_features.onnx");
    let (cat, cw, chh) = load_png(&models().join("testdata/chelsea.png"));
    let (cup, uw, uh) = load_png(&models().join("testdata/coffee.png"));
    let (w, h) = (80, 60);
    let one = Backbone::load(&model, w, h).expect("load backbone");
    let three = Backbone::load_batched(&model, w, h, 3).expect("load batched backbone");
    assert_eq!(three.batch(), 3);
    // Four images: a full batch of three, then one padded with zeros.
    let mirrored_cat = mirrored(&cat, cw);
    let images = [
        RgbView { data: &cat, width: cw, height: chh },
        RgbView { data: &cup, width: uw, height: uh },
        RgbView { data: &mirrored_cat, width: cw, height: chh },
        RgbView { data: &cup, width: uw, height: uh },
    ];
    let batched = three.features(&images).expect("batched features");
    let single: Vec<f32> =
        images.iter().flat_map(|i| one.run(i.data, i.width, i.height).expect("one image").features).collect();
    assert_eq!(batched.len(), 4 * FEATURES);
    assert!(batched == single, "batched features differ from one image at a time");
    assert_ne!(batched[..FEATURES], batched[FEATURES..2 * FEATURES], "different images, different features");
    // Strips batch too, and `run` on a batched plan is the single image's.
    let strips = three.strip_features_of(&images[..2], 2).expect("strips");
    let want = [one.strip_features(&cat, cw, chh, 2).expect("cat"), one.strip_features(&cup, uw, uh, 2).expect("cup")]
        .concat();
    assert!(strips == want, "batched strip features differ");
    assert!(three.run(&cup, uw, uh).expect("run") == one.run(&cup, uw, uh).expect("run"));
    assert!(three.features(&[]).expect("no images").is_empty());
    assert!(matches!(Backbone::load_batched(&model, w, h, 0), Err(BackboneError::BadBatch)));
}
