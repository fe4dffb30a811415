//! `crossroom dataset looks`: the same flights under new looks keep their poses and labels,
//! render other images, are deterministic, and bad requests are clear errors.

use std::path::PathBuf;

use crossroom_tools::augment::{add_copies, add_looks, mirrored};
use crossroom_tools::dataset::{Manifest, TrajectoryData};
use crossroom_tools::features::{FeatureOptions, featurise};
use crossroom_tools::record::{DatasetSpec, plan, record};
use crossroom_tools::sequences::load_rgb_sequences;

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
    let spec: &DatasetSpec = &m.spec;
    assert_eq!(spec.looks.as_ref().map(|l| (l.per_trajectory, l.seed)), Some((2, 7)));
    // Deterministic: the same request writes the same data set.
    add_looks(&src, &b, 2, 7).expect("again");
    assert_eq!(std::fs::read(Manifest::path(&a)).ok(), std::fs::read(Manifest::path(&b)).ok());

    // Rendered: other images, the same labels.
    let opts = FeatureOptions {
        limit_frames: Some(3),
        raw_rgb: Some((64, 36)),
        workers: 2,
        rgb_only: true,
        ..FeatureOptions::new(PathBuf::new())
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
    let e = plan(spec).expect_err("a looks spec is not a recording");
    assert!(e.to_string().contains("crossroom dataset looks"), "{e}");
    let e = add_looks(&tmp("missing"), &tmp("out"), 1, 7).expect_err("missing source");
    assert!(e.to_string().contains("manifest"), "{e}");
}

/// Largest difference between a reflected flight and the expert's flight in the reflected
/// room: the simulation is not bit-symmetric (summation order), so they drift apart a
/// little over ~870 frames (2.7e-3 measured).
const MIRROR_TOL: f32 = 0.01;

#[test]
fn a_reflected_flight_is_the_experts_flight_in_the_reflected_room() {
    let d = tmp("mirror");
    let spec = DatasetSpec {
        set: None,
        rooms: vec!["rc2:12".into(), "rc2:12+mirror".into()],
        starts: vec![[0.0, 1.5]],
        yaw_noise_deg: 0.0,
        expert_noise: false,
        ..DatasetSpec::set("rc2", 0)
    };
    let m = record(&spec, &d, 2, &|_, _| {}).expect("record");
    let load = |i: usize| TrajectoryData::load(&d.join(&m.trajectories[i].file)).expect("trajectory");
    let (t, in_mirror) = (load(0), load(1));
    let r = mirrored(&t);
    assert_eq!(r.len(), in_mirror.len(), "the same number of frames");
    let worst = |a: &[[f32; 6]], b: &[[f32; 6]]| {
        a.iter().zip(b).flat_map(|(p, q)| p.iter().zip(q).map(|(x, y)| (x - y).abs())).fold(0.0f32, f32::max)
    };
    for (name, a, b) in [
        ("pose", &r.pose, &in_mirror.pose),
        ("control", &r.control, &in_mirror.control),
        ("left recovery label", &r.recovery_left, &in_mirror.recovery_left),
        ("right recovery label", &r.recovery_right, &in_mirror.recovery_right),
    ] {
        let e = worst(a, b);
        assert!(e < MIRROR_TOL, "{name}: {e}");
    }
    assert!(t.control.iter().any(|c| c[5].abs() > 0.3), "the flight turns, so the reflection is seen");
    assert_eq!(mirrored(&r).control, t.control, "reflecting twice gives the flight back");

    // As a data set: reflected flights under new looks.
    let out = tmp("mirror-looks");
    let src = tmp("mirror-src");
    record(&DatasetSpec { rooms: vec!["rc2:12".into()], starts: vec![[0.3, 1.2]], ..spec }, &src, 1, &|_, _| {})
        .expect("record one");
    let mm = add_copies(&src, &out, 2, 1, true).expect("mirrored looks");
    assert!(mm.trajectories.iter().all(|e| e.room.starts_with("rc2:12+mirror+look")));
    let recorded = Manifest::verify(&src).expect("source");
    let source = &recorded.trajectories[0];
    let s0 = source.start;
    assert_eq!(mm.trajectories[0].start, [-s0[0], s0[1], -s0[2]], "the reflected start");
    let copy = TrajectoryData::load(&out.join(&mm.trajectories[0].file)).expect("copy");
    let flown = TrajectoryData::load(&src.join(&source.file)).expect("source flight");
    assert_eq!(copy.control, mirrored(&flown).control);
    let e = add_looks(&out, &tmp("mirror-twice"), 1, 1).expect_err("copies of copies");
    assert!(e.to_string().contains("already"), "{e}");
}
