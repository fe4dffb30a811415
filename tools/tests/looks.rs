//! `crossroom dataset looks`: the same flights under new looks keep their poses and labels,
//! render other images, are deterministic, and bad requests are clear errors.

use std::path::PathBuf;

use crossroom_tools::augment::add_looks;
use crossroom_tools::dataset::Manifest;
use crossroom_tools::features::{FeatureOptions, featurise};
use crossroom_tools::record::{DatasetSpec, plan, record};
use crossroom_tools::training::load_rgb_sequences;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crossroom-looks-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

#[test]
fn looks_keep_the_flights_and_labels_and_change_the_images() {
    let (src, a, b) = (tmp("src"), tmp("a"), tmp("b"));
    record(&DatasetSpec::set("rc2", 3), &src, 2, &|_, _| {}).expect("record");
    let m = add_looks(&src, &a, 2, 7).expect("looks");
    let orig = Manifest::verify(&src).expect("source");
    assert_eq!(m.trajectories.len(), 2 * orig.trajectories.len());
    assert_eq!(m.frames, 2 * orig.frames);
    let mut rooms: Vec<&str> = m.trajectories.iter().map(|e| e.room.as_str()).collect();
    for (i, e) in m.trajectories.iter().enumerate() {
        let o = &orig.trajectories[i / 2];
        assert!(e.room.starts_with(&format!("{}+look", o.room)), "{} from {}", e.room, o.room);
        assert_eq!((e.start, e.frames, &e.outcome), (o.start, o.frames, &o.outcome));
        assert_eq!(
            std::fs::read(a.join(&e.file)).expect("copy"),
            std::fs::read(src.join(&o.file)).expect("original"),
            "the flight itself is unchanged"
        );
    }
    rooms.sort();
    rooms.dedup();
    assert_eq!(rooms.len(), m.trajectories.len(), "every copy has its own look");
    let spec: DatasetSpec = serde_json::from_value(m.spec.clone()).expect("spec");
    assert_eq!(spec.looks.as_ref().map(|l| (l.per_trajectory, l.seed)), Some((2, 7)));
    // Deterministic: the same request writes the same data set.
    add_looks(&src, &b, 2, 7).expect("again");
    assert_eq!(std::fs::read(Manifest::path(&a)).ok(), std::fs::read(Manifest::path(&b)).ok());

    // Rendered: other images, the same labels.
    let opts = FeatureOptions {
        backbone: PathBuf::new(),
        camera: crossroom_sitl::camera::CameraConfig::default(),
        recovery: false,
        limit_frames: Some(3),
        raw_rgb: Some((64, 36)),
        workers: 2,
        rgb_only: true,
    };
    featurise(&src, &opts, &|_| {}).expect("render source");
    featurise(&a, &opts, &|_| {}).expect("render looks");
    let (s, l) =
        (load_rgb_sequences(&src, 1, None, 0).expect("source"), load_rgb_sequences(&a, 1, None, 0).expect("looks"));
    assert_eq!(l.seqs.len(), 2 * s.seqs.len());
    for (i, q) in l.seqs.iter().enumerate() {
        let o = &s.seqs[i / 2];
        assert_eq!(q.y, o.y, "labels are the expert's, whatever the look");
        let diff = q.x.iter().zip(&o.x).map(|(p, r)| (p - r).abs()).sum::<f32>() / q.x.len() as f32;
        assert!(diff > 0.02, "copy {i} looks like its source (mean |Δ| {diff})");
    }
    assert_ne!(l.seqs[0].x, l.seqs[1].x, "two looks of one flight differ");

    // Bad requests.
    let e = add_looks(&src, &tmp("zero"), 0, 7).expect_err("no looks");
    assert!(e.to_string().contains("at least 1"), "{e}");
    let e = add_looks(&a, &tmp("twice"), 1, 7).expect_err("looks of looks");
    assert!(e.to_string().contains("already has a look"), "{e}");
    let e = plan(&spec).expect_err("a looks spec is not a recording");
    assert!(e.to_string().contains("crossroom dataset looks"), "{e}");
    let e = add_looks(&tmp("missing"), &tmp("out"), 1, 7).expect_err("missing source");
    assert!(e.to_string().contains("manifest"), "{e}");
}
