//! `crossroom record`: deterministic, resumable after a kill, readable by Python's
//! safetensors, and clear errors for bad data sets and specs.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

use crossroom_tools::dataset::{DatasetError, FLAG_SUCCESS, Manifest, TrajectoryData};
use crossroom_tools::record::{DatasetSpec, plan, record};

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crossroom-rec-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn custom_spec(dir: &Path) -> PathBuf {
    std::fs::create_dir_all(dir).expect("dir");
    let p = dir.join("spec.toml");
    std::fs::write(&p, "rooms = [\"rc1:0\", \"rc1:9\", \"rc2:11\"]\nstarts = [[0.0, 1.5], [0.5, 1.0]]\nseed = 4\n")
        .expect("spec");
    p
}

fn files(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut v: Vec<(String, Vec<u8>)> = std::fs::read_dir(dir)
        .expect("dir")
        .map(|e| e.expect("entry").path())
        .filter(|p| p.file_name().is_some_and(|n| n != "spec.toml"))
        .map(|p| (p.file_name().expect("name").to_string_lossy().into_owned(), std::fs::read(&p).expect("read")))
        .collect();
    v.sort();
    v
}

#[test]
fn recording_is_deterministic_and_verifiable() {
    let (a, b) = (tmp("det-a"), tmp("det-b"));
    let spec = DatasetSpec::set("rc2", 3);
    let ma = record(&spec, &a, 2, &|_, _| {}).expect("record a");
    let mb = record(&spec, &b, 1, &|_, _| {}).expect("record b");
    assert_eq!(ma, mb);
    assert_eq!(files(&a), files(&b), "same spec and seed, byte-identical files");
    assert_eq!(ma.trajectories.len(), 5);
    assert!(ma.trajectories.iter().all(|e| e.outcome == "crossed"));
    let m = Manifest::verify(&a).expect("verify");
    let t = TrajectoryData::load(&a.join(&m.trajectories[0].file)).expect("load");
    assert_eq!(t.len(), m.trajectories[0].frames);
    // Recovery labels turn back toward the heading: left camera → turn right.
    assert!(t.recovery_left.iter().zip(&t.control).all(|(l, c)| l[5] <= c[5]));
    assert!(t.recovery_right.iter().zip(&t.control).all(|(r, c)| r[5] >= c[5]));
}

#[test]
fn killing_record_part_way_and_rerunning_gives_the_uninterrupted_data_set() {
    let work = tmp("kill");
    let spec = custom_spec(&work);
    let (killed, clean) = (work.join("killed"), work.join("clean"));
    let exe = env!("CARGO_BIN_EXE_crossroom");
    let args = |out: &Path| {
        vec![
            "record".to_string(),
            "--spec".into(),
            spec.display().to_string(),
            "--out".into(),
            out.display().to_string(),
            "--jobs".into(),
            "1".into(),
        ]
    };
    let mut child = Command::new(exe).args(args(&killed)).spawn().expect("start record");
    let t0 = Instant::now();
    loop {
        let n = std::fs::read_dir(&killed)
            .map(|d| {
                d.filter(|e| e.as_ref().is_ok_and(|e| e.file_name().to_string_lossy().starts_with("traj-"))).count()
            })
            .unwrap_or(0);
        if n >= 2 || t0.elapsed() > Duration::from_secs(60) {
            break;
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    child.kill().expect("kill");
    let _ = child.wait();
    assert!(!Manifest::path(&killed).exists(), "killed before the manifest was written");
    let st = Command::new(exe).args(args(&killed)).status().expect("rerun");
    assert!(st.success());
    let st = Command::new(exe).args(args(&clean)).status().expect("clean run");
    assert!(st.success());
    // A write cut short leaves only its temporary file (`.traj-0001.safetensors.XXXX.tmp.safetensors`).
    let strip = |v: Vec<(String, Vec<u8>)>| v.into_iter().filter(|(n, _)| !n.contains(".tmp")).collect::<Vec<_>>();
    let (a, b) = (strip(files(&killed)), strip(files(&clean)));
    let names = |v: &[(String, Vec<u8>)]| v.iter().map(|(n, _)| n.clone()).collect::<Vec<_>>();
    assert_eq!(names(&a), names(&b));
    assert!(a == b, "the resumed data set's files differ from the uninterrupted one's");
    Manifest::verify(&killed).expect("resumed data set verifies");
}

#[test]
fn bad_data_sets_and_specs_are_clear_errors() {
    let d = tmp("bad");
    record(&DatasetSpec::set("rc2", 1), &d, 2, &|_, _| {}).expect("record");
    let m = Manifest::verify(&d).expect("verify");
    let f = d.join(&m.trajectories[1].file);
    let bytes = std::fs::read(&f).expect("read");
    // A flipped byte: checksum mismatch naming the file.
    let mut flipped = bytes.clone();
    let last = flipped.len() - 1;
    flipped[last] ^= 1;
    std::fs::write(&f, &flipped).expect("write");
    let e = Manifest::verify(&d).expect_err("checksum");
    assert!(matches!(e, DatasetError::Checksum { .. }) && e.to_string().contains(&m.trajectories[1].file), "{e}");
    // A truncated file: not a valid trajectory, naming the file.
    std::fs::write(&f, &bytes[..bytes.len() / 2]).expect("write");
    let e = TrajectoryData::load(&f).expect_err("truncated");
    assert!(e.to_string().contains(&m.trajectories[1].file) && e.to_string().contains("not a valid trajectory"), "{e}");
    // A manifest naming a file outside the data set is refused before anything is read.
    std::fs::write(&f, &bytes).expect("restore");
    let manifest = std::fs::read_to_string(Manifest::path(&d)).expect("manifest");
    for outside in ["/etc/passwd", "../traj-0000.safetensors", "sub/traj-0000.safetensors", ".."] {
        let evil = manifest.replacen(&format!("\"{}\"", m.trajectories[0].file), &format!("{outside:?}"), 1);
        assert_ne!(evil, manifest);
        std::fs::write(Manifest::path(&d), &evil).expect("write");
        let e = Manifest::verify(&d).expect_err(outside);
        assert!(e.to_string().contains(outside) && e.to_string().contains("not a file name inside"), "{e}");
    }
    std::fs::write(Manifest::path(&d), &manifest).expect("restore");
    Manifest::verify(&d).expect("restored");
    // A spec naming a room that does not exist.
    let spec =
        DatasetSpec { set: None, rooms: vec!["rc1:42".into()], starts: vec![[0.0, 1.5]], ..DatasetSpec::set("rc1", 0) };
    let e = plan(&spec).expect_err("unknown room");
    assert!(e.to_string().contains("rc1:42"), "{e}");
    let e = plan(&DatasetSpec::set("rc9", 0)).expect_err("unknown set");
    assert!(e.to_string().contains("rc9"), "{e}");
    // A directory of another spec is not silently mixed in.
    let e = record(&DatasetSpec::set("rc2", 2), &d, 1, &|_, _| {}).expect_err("other spec");
    assert!(e.to_string().contains("different data-set spec"), "{e}");
}

#[test]
fn the_extra_rc2_rooms_specs_plan_one_flight_in_each_new_room() {
    // rc2:15–39 and rc2:60–159: none of the paper's training, DAgger or unknown rooms, and not
    // rc2:40–59, where the networks trained on them are flown as further unknown rooms;
    // rc2:4000–4099 (the frozen-encoder heads' rooms): outside rc2-val and rc2-test100.
    for (file, first, end) in [
        ("rc2-extra25.toml", 15, 40),
        ("rc2-extra100.toml", 60, 160),
        ("rc2-4000a.toml", 4000, 4050),
        ("rc2-4000b.toml", 4050, 4100),
    ] {
        let path = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/specs").join(file);
        let jobs = plan(&DatasetSpec::load(&path).expect(file)).expect("plan");
        let rooms: Vec<&str> = jobs.iter().map(|j| j.room.as_str()).collect();
        let want: Vec<String> = (first..end).map(|i| format!("rc2:{i}")).collect();
        assert_eq!(rooms, want.iter().map(String::as_str).collect::<Vec<_>>(), "{file}");
    }
    // rc2-4000-v1..v8: the learning curve's quarters q1..q8 (rooms, starts, seeds), flown
    // with vertical exploration noise; y1..y8 with yaw exploration noise as well.
    let specs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/specs");
    for q in 1..=8 {
        let load = |kind: &str| DatasetSpec::load(&specs.join(format!("rc2-4000-{kind}{q}.toml"))).expect("spec");
        let (clean, noisy) = (load("q"), load("v"));
        assert!(clean.vertical_noise.is_none() && noisy.vertical_noise.is_some(), "q{q} / v{q}");
        assert_eq!(DatasetSpec { vertical_noise: None, ..noisy.clone() }, clean, "v{q} is q{q} with vertical noise");
        assert_eq!(plan(&noisy).expect("plan"), plan(&clean).expect("plan"), "v{q}: the same flights as q{q}");
        // rc2-4000-y1..y8: v1..v8 with yaw exploration noise too.
        let yawed = load("y");
        assert!(noisy.yaw_rate_noise.is_none() && yawed.yaw_rate_noise.is_some(), "v{q} / y{q}");
        assert_eq!(DatasetSpec { yaw_rate_noise: None, ..yawed.clone() }, noisy, "y{q} is v{q} with yaw noise");
    }
}

#[test]
fn python_safetensors_reads_the_files() {
    let py = std::env::var_os("CROSSROOM_PYTHON")
        .map(PathBuf::from)
        .unwrap_or_else(|| Path::new(env!("CARGO_MANIFEST_DIR")).join("../.venv/bin/python"));
    assert!(py.exists(), "no Python with safetensors: run ./run test (creates .venv) or set CROSSROOM_PYTHON");
    let d = tmp("py");
    let m = record(&DatasetSpec::set("rc2", 5), &d, 2, &|_, _| {}).expect("record");
    let f = d.join(&m.trajectories[0].file);
    let code = "import sys\nfrom safetensors.numpy import load_file\nt = load_file(sys.argv[1])\nprint(','.join(f'{k}:{t[k].shape[0]}x{t[k].shape[1] if t[k].ndim > 1 else 1}:{t[k].dtype}' for k in sorted(t)))\n";
    let out = Command::new(py).arg("-c").arg(code).arg(&f).output().expect("python");
    let s = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "{s}{}", String::from_utf8_lossy(&out.stderr));
    let n = m.trajectories[0].frames;
    assert_eq!(
        s.trim(),
        format!(
            "control:{n}x6:float32,flags:{n}x1:uint8,pose:{n}x6:float32,recovery_left:{n}x6:float32,recovery_right:{n}x6:float32"
        )
    );
}

#[test]
fn features_are_rendered_deterministically_and_resume() {
    use crossroom_tools::features::{FeatureOptions, feature_file, featurise};
    let (a, b) = (tmp("feat-a"), tmp("feat-b"));
    for d in [&a, &b] {
        record(&DatasetSpec::set("rc2", 9), d, 2, &|_, _| {}).expect("record");
    }
    let opts = FeatureOptions {
        recovery: true,
        limit_frames: Some(4),
        raw_rgb: Some((128, 72)),
        workers: 2,
        // Three frames a submit: a batch of three and one of one over each trajectory's four.
        render_batch: 3,
        // Five images a backbone call: 12 images (4 frames × 3 cameras) in 5, 5 and a padded 2.
        backbone_batch: 5,
        ..FeatureOptions::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mobilenet_v2_features.onnx"))
    };
    featurise(&a, &opts, &|_| {}).expect("features a");
    // One worker rendering one frame a submit, the backbone on one image a call: the same bytes.
    featurise(&b, &FeatureOptions { workers: 1, render_batch: 1, backbone_batch: 1, ..opts.clone() }, &|_| {})
        .expect("features b");
    let m = Manifest::verify(&a).expect("manifest");
    let f0 = feature_file(&m.trajectories[0].file);
    let bytes = std::fs::read(a.join(&f0)).expect("feature file");
    assert_eq!(bytes, std::fs::read(b.join(&f0)).expect("feature file b"), "same frames, same features");
    let st = safetensors::SafeTensors::deserialize(&bytes).expect("safetensors");
    for (name, shape) in
        [("center", vec![4, 1280]), ("left", vec![4, 1280]), ("right", vec![4, 1280]), ("depth", vec![4, 24, 32])]
    {
        assert_eq!(st.tensor(name).expect(name).shape(), &shape[..], "{name}");
    }
    // The end-to-end network's raw input: the centre image at 128 × 72, RGB8.
    let rgb = st.tensor("rgb").expect("rgb");
    assert_eq!((rgb.dtype(), rgb.shape()), (safetensors::Dtype::U8, &[4usize, 72, 128, 3][..]));
    assert!(rgb.data().iter().any(|&v| v != rgb.data()[0]), "a real image, not a constant");
    assert_ne!(
        st.tensor("center").expect("c").data(),
        st.tensor("left").expect("l").data(),
        "recovery cameras see other images"
    );
    // Resume: existing feature files are kept as they are.
    let before = std::fs::metadata(a.join(&f0)).and_then(|m| m.modified()).expect("mtime");
    featurise(&a, &opts, &|_| {}).expect("rerun");
    assert_eq!(std::fs::metadata(a.join(&f0)).and_then(|m| m.modified()).expect("mtime"), before);
    // Strip features: another run into a fresh copy of the data set (manifest and
    // trajectories), 2 × 1280 a view; into a featurised copy it is refused, not mixed.
    let e = featurise(&a, &FeatureOptions { strips: 2, ..opts.clone() }, &|_| {}).expect_err("mixed strips");
    assert!(e.to_string().contains("fresh copy"), "{e}");
    let c = tmp("feat-strips");
    std::fs::create_dir_all(&c).expect("dir");
    for e in std::iter::once("manifest.json".to_string()).chain(m.trajectories.iter().map(|t| t.file.clone())) {
        std::fs::copy(a.join(&e), c.join(&e)).expect("copy");
    }
    let strips = FeatureOptions { strips: 2, recovery: false, raw_rgb: None, ..opts.clone() };
    featurise(&c, &strips, &|_| {}).expect("strips");
    let sb = std::fs::read(c.join(&f0)).expect("strip features");
    let ss = safetensors::SafeTensors::deserialize(&sb).expect("safetensors");
    assert_eq!(ss.tensor("center").expect("center").shape(), &[4, 2560]);
    let index: serde_json::Value =
        serde_json::from_slice(&std::fs::read(c.join("features.json")).expect("index")).expect("json");
    assert_eq!((index["strips"].as_u64(), index["features"].as_u64()), (Some(2), Some(2560)));
    let e = featurise(&c, &FeatureOptions { strips: 0, ..strips.clone() }, &|_| {}).expect_err("0 strips");
    assert!(e.to_string().contains("--strips 0"), "{e}");
    // A missing backbone is named as such, not taken for a bad trajectory file.
    let d = tmp("feat-no-backbone");
    std::fs::create_dir_all(&d).expect("dir");
    for e in std::iter::once("manifest.json".to_string()).chain(m.trajectories.iter().map(|t| t.file.clone())) {
        std::fs::copy(a.join(&e), d.join(&e)).expect("copy");
    }
    let missing = FeatureOptions { backbone: d.join("no-such-backbone.onnx"), ..strips.clone() };
    let e = featurise(&d, &missing, &|_| {}).expect_err("no backbone").to_string();
    assert!(e.contains("no-such-backbone.onnx") && !e.contains("trajectory"), "{e}");
    // The training loader: one sequence per view, recovery views labelled with their turn.
    let set = crossroom_tools::sequences::load_sequences(&a, crossroom_tools::sequences::InputKind::Features, true, 0)
        .expect("sequences");
    assert_eq!(set.dim, 1280);
    assert_eq!(set.seqs.len(), 3 * m.trajectories.len());
    assert!(set.seqs.iter().all(|q| q.len() == 4));
    assert_ne!(set.seqs[1].y, set.seqs[0].y, "the left view's label turns back");
    // RGB only (no backbone): the same images as the feature file's `rgb`, loaded as the
    // end-to-end encoder's channel-major input, thinned by a frame stride on request.
    use crossroom_tools::sequences::{load_rgb, load_rgb_sequences, rgb_size};
    let only = FeatureOptions { rgb_only: true, recovery: false, ..opts.clone() };
    featurise(&b, &only, &|_| {}).expect("rgb only");
    let rgb_path = b.join(crossroom_tools::features::rgb_file(&m.trajectories[0].file));
    let (w, h, t, bytes_only) = load_rgb(&b, &m.trajectories[0].file).expect("rgb file");
    assert!(rgb_path.exists() && b.join("rgb.json").exists());
    assert_eq!((w, h, t), (128, 72, 4));
    assert_eq!(bytes_only, rgb.data(), "rgb-only renders the same images");
    assert_eq!(rgb_size(&b).expect("size"), (128, 72));
    let images = load_rgb_sequences(&b, 1, None, 0).expect("rgb sequences");
    assert_eq!(images.dim, 3 * 128 * 72);
    assert_eq!(images.seqs[0].len(), 4);
    let px = 5 * 128 + 7;
    assert_eq!(images.seqs[0].x[128 * 72 + px], bytes_only[px * 3 + 1] as f32 / 255.0, "channel-major, in [0, 1]");
    assert_eq!(load_rgb_sequences(&b, 2, None, 0).expect("strided").seqs[0].len(), 2);
    assert_eq!(load_rgb_sequences(&b, 1, Some(3), 0).expect("first frames").seqs[0].len(), 3);
    let e = crossroom_tools::sequences::load_sequences(&b, crossroom_tools::sequences::InputKind::Rgb, true, 0)
        .expect_err("no recovery rgb yet");
    assert!(e.to_string().contains("rgb_left") && e.to_string().contains("--rgb-only 128x72 --recovery"), "{e}");
    // With the recovery cameras: the centre-only files are rendered again (not skipped as
    // done), and each camera becomes a sequence labelled with its own control.
    featurise(&b, &FeatureOptions { recovery: true, ..only.clone() }, &|_| {}).expect("rgb with recovery");
    let (_, _, _, centre_again) = load_rgb(&b, &m.trajectories[0].file).expect("rgb file");
    assert_eq!(centre_again, bytes_only, "the centre images do not change");
    let (_, _, t_left, left) =
        crossroom_tools::sequences::load_rgb_view(&b, &m.trajectories[0].file, "rgb_left").expect("left view");
    assert_eq!(t_left, 4);
    assert_ne!(left, bytes_only, "the left camera looks elsewhere");
    let views = crossroom_tools::sequences::load_sequences(&b, crossroom_tools::sequences::InputKind::Rgb, true, 0)
        .expect("rgb sequences with recovery");
    assert_eq!(views.dim, 3 * 128 * 72);
    assert_eq!(views.seqs.len(), 3 * m.trajectories.len());
    let traj = TrajectoryData::load(&b.join(&m.trajectories[0].file)).expect("trajectory");
    assert_eq!(views.seqs[0].y[..6], traj.control[0]);
    assert_eq!(views.seqs[1].y[..6], traj.recovery_left[0], "the left view's label turns back");
    assert_eq!(views.seqs[2].y[..6], traj.recovery_right[0]);
    assert_eq!(views.seqs[1].x[px], left[px * 3] as f32 / 255.0);
    assert_eq!(
        crossroom_tools::sequences::load_rgb_views(&b, 2, None, 0, true).expect("strided").seqs.len(),
        3 * m.trajectories.len()
    );
    // Depth labels (`crossroom dataset depth`): every frame's depth image, the one the
    // feature file holds for its first four frames, loaded beside the centre camera's
    // images only (the recovery cameras look elsewhere).
    use crossroom_tools::depth_labels::{depth_file, label_depth, load_depth_labels};
    let px = 32 * 24;
    let r = label_depth(&b, 2, &|_| {}).expect("depth labels");
    assert_eq!((r.labelled, r.kept, r.frames), (m.trajectories.len(), 0, m.frames));
    let labels = load_depth_labels(&b, &m.trajectories[0]).expect("labels");
    assert_eq!(labels.len(), m.trajectories[0].frames * px);
    let featured: Vec<f32> = st
        .tensor("depth")
        .expect("depth")
        .data()
        .chunks_exact(4)
        .map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]]))
        .collect();
    assert_eq!(labels[..4 * px], featured[..], "the feature file's depth of the same frames");
    assert!(labels.iter().all(|d| *d > 0.0 && *d <= 4.0) && labels.iter().any(|d| *d < 3.0));
    let again = label_depth(&b, 1, &|_| {}).expect("rerun");
    assert_eq!((again.labelled, again.kept), (0, m.trajectories.len()), "a rerun keeps current labels");
    let with = crossroom_tools::sequences::load_rgb_views_with_depth(&b, 2, 0, true).expect("with depth");
    let frames_0_and_2: Vec<f32> = labels[..px].iter().chain(&labels[2 * px..3 * px]).copied().collect();
    assert_eq!(with.seqs[0].depth, frames_0_and_2, "every second frame's depth with every second image");
    assert!(with.seqs[1].depth.is_empty() && with.seqs[2].depth.is_empty(), "recovery views have none");
    // Pose labels: the recorded pose's heading and lateral offset, beside the same frames of
    // the centre camera only; with the depth labels or without them.
    use crossroom_tools::sequences::{AuxLabels, load_data_sets};
    let traj = TrajectoryData::load(&b.join(&m.trajectories[0].file)).expect("trajectory");
    let both = AuxLabels { depth: true, pose: true };
    let posed = load_data_sets(std::slice::from_ref(&b), InputKind::Rgb, true, 2, both).expect("with poses");
    let every_second: Vec<f32> = (0..traj.len())
        .step_by(2)
        .take(posed.seqs[0].len())
        .flat_map(|t| crossroom_train::net::pose_targets(&traj.pose[t]))
        .collect();
    assert_eq!(posed.seqs[0].len(), with.seqs[0].len());
    assert_eq!(posed.seqs[0].pose, every_second, "every second frame's pose with every second image");
    assert_eq!(posed.seqs[0].depth, with.seqs[0].depth);
    assert!(posed.seqs[0].pose.iter().any(|v| *v != 0.0), "a flight that never leaves the axis says nothing");
    assert!(posed.seqs[1].pose.is_empty() && posed.seqs[2].pose.is_empty(), "recovery views have none");
    let pose_only = AuxLabels { depth: false, pose: true };
    let e = load_data_sets(std::slice::from_ref(&b), InputKind::Features, false, 1, pose_only).expect_err("features");
    assert!(e.to_string().contains("pose labels"), "{e}");
    // Another trajectory's labels are refused, and a rerun labels the trajectory again.
    let (f0, f1) = (depth_file(&m.trajectories[0].file), depth_file(&m.trajectories[1].file));
    std::fs::copy(b.join(&f1), b.join(&f0)).expect("copy labels");
    let e = load_depth_labels(&b, &m.trajectories[0]).expect_err("another trajectory's labels");
    assert!(e.to_string().contains("another recording"), "{e}");
    assert_eq!(label_depth(&b, 2, &|_| {}).expect("relabel").labelled, 1);
    assert_eq!(load_depth_labels(&b, &m.trajectories[0]).expect("relabelled"), labels);
    // A data set without labels names the command that makes them.
    let e = load_depth_labels(&a, &m.trajectories[0]).expect_err("unlabelled");
    assert!(e.to_string().contains("crossroom dataset depth"), "{e}");
    // A depth network trains from the labels alone, with no backbone run: the same images
    // as a feature file's, beside the expert's controls.
    use crossroom_tools::sequences::{InputKind, load_sequences};
    let c = tmp("depth-only");
    record(&DatasetSpec::set("rc2", 9), &c, 2, &|_, _| {}).expect("record c");
    let e = load_sequences(&c, InputKind::Depth, false, 0).expect_err("neither features nor labels");
    assert!(e.to_string().contains("crossroom dataset depth"), "{e}");
    label_depth(&c, 2, &|_| {}).expect("depth labels c");
    let from_labels = load_sequences(&c, InputKind::Depth, false, 0).expect("depth from labels");
    let from_features = load_sequences(&b, InputKind::Depth, false, 0).expect("depth from features");
    assert_eq!((from_labels.dim, from_labels.seqs.len()), (px, m.trajectories.len()));
    assert_eq!(from_labels.seqs[0].x, labels, "every frame's depth image");
    assert_eq!(from_labels.seqs[0].x[..4 * px], from_features.seqs[0].x[..], "the feature file's images");
    let traj = TrajectoryData::load(&c.join(&m.trajectories[0].file)).expect("trajectory");
    assert_eq!(from_labels.seqs[0].y, traj.control.concat(), "the expert's controls as labels");
    assert!(load_sequences(&c, InputKind::Depth, true, 0).is_err(), "no recovery views of depth");
    // A montage of frames with labels, for the eye.
    let png = a.join("montage.png");
    let n = crossroom_tools::features::montage(&a, 6, &png).expect("montage");
    assert_eq!(n, 6);
    let decoder = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&png).expect("png")));
    let info = decoder.read_info().expect("png header").info().clone();
    assert_eq!((info.width, info.height), (4 * (160 + 4), 2 * (120 + 34)));
}

#[test]
fn training_on_a_small_recorded_rc1_subset_beats_predicting_the_mean() {
    use crossroom_tools::features::{FeatureOptions, featurise};
    use crossroom_tools::sequences::{InputKind, load_sequences};
    let d = tmp("learn");
    std::fs::create_dir_all(&d).expect("dir");
    let spec = d.join("spec.toml");
    std::fs::write(&spec, "rooms = [\"rc1:1\", \"rc1:8\", \"rc1:15\"]\nstarts = [[0.0, 1.5], [-0.5, 1.0], [0.5, 2.0]]\nseed = 2\nexpert_noise = false\n")
        .expect("spec");
    record(&DatasetSpec::load(&spec).expect("spec"), &d, 2, &|_, _| {}).expect("record");
    let opts = FeatureOptions {
        limit_frames: Some(FRAMES),
        workers: 2,
        ..FeatureOptions::new(Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mobilenet_v2_features.onnx"))
    };
    featurise(&d, &opts, &|_| {}).expect("features");
    let all = load_sequences(&d, InputKind::Features, false, 0).expect("sequences");
    // Validate on the third start of every room, train on the other two.
    let (v, t): (Vec<_>, Vec<_>) = all.seqs.iter().cloned().partition(|q| q.source % 3 == 2);
    let (train, val) = (
        crossroom_train::SequenceSet { dim: all.dim, seqs: t },
        crossroom_train::SequenceSet { dim: all.dim, seqs: v },
    );
    assert_eq!((train.seqs.len(), val.seqs.len()), (6, 3));
    let mut cfg = crossroom_train::TrainConfig::new(crossroom_train::NetConfig::paper(
        crossroom_train::Arch::Fc,
        crossroom_firmware::policy::PolicyInput::POOLED,
    ));
    cfg.epochs = 10;
    cfg.seed = 1;
    let r = crossroom_train::train(
        &cfg,
        &train,
        &val,
        None,
        &crossroom_train::Checkpoints::default(),
        &burn::tensor::Device::flex(),
    )
    .expect("train");
    eprintln!("validation loss {:.4}, predict-the-mean {:.4}", r.best_val, r.baseline_val);
    assert!(
        r.best_val < BELOW_MEAN * r.baseline_val,
        "validation loss {} is not well below the predict-the-mean baseline {}",
        r.best_val,
        r.baseline_val
    );
}

/// Frames per trajectory of the small subset (the first 45 s of each flight: the block and the turn for the wall).
const FRAMES: usize = 450;
/// "Well below": the trained fc's validation loss must be under this fraction of the baseline.
const BELOW_MEAN: f64 = 0.8;

/// One flight of rc2:12 from (0, 1.5) with the expert's yaw noise off and `extra` TOML lines
/// in its spec (an exploration noise, or none).
fn flight_of_rc2_12(name: &str, extra: &str) -> TrajectoryData {
    let d = tmp(name);
    std::fs::create_dir_all(&d).expect("dir");
    let spec_path = d.join("spec.toml");
    let toml = format!("rooms = [\"rc2:12\"]\nstarts = [[0.0, 1.5]]\nseed = 7\nexpert_noise = false\n{extra}");
    std::fs::write(&spec_path, toml).expect("spec");
    let spec = DatasetSpec::load(&spec_path).expect("load spec");
    let out = d.join("data");
    let m = record(&spec, &out, 1, &|_, _| {}).expect("record");
    TrajectoryData::load(&out.join(&m.trajectories[0].file)).expect("load")
}

/// Plan a spec of rc2:12 from (0, 1.5) with `field = value` added (TOML), as written to a
/// file and loaded.
fn plan_with(field: &str, value: &str) -> Result<Vec<crossroom_tools::record::Job>, DatasetError> {
    let d = tmp(&format!("plan-{field}"));
    std::fs::create_dir_all(&d).expect("dir");
    let p = d.join("spec.toml");
    std::fs::write(&p, format!("rooms = [\"rc2:12\"]\nstarts = [[0.0, 1.5]]\n{field} = {value}\n")).expect("spec");
    plan(&DatasetSpec::load(&p).expect("load"))
}

/// For every frame of the disturbed flight, the undisturbed flight's frame nearest along the
/// room: how far the vehicle is off the expert's own path there on pose index `axis`
/// (measured by `off`), and how the expert's label on the same index (z and vz are 2, yaw
/// and yaw rate 5) differs from the one it gave on its own path. Returns the largest |offset|
/// and the label differences of the frames more than 0.15 below and above.
fn off_the_experts_path(
    noisy: &TrajectoryData,
    clean: &TrajectoryData,
    axis: usize,
    off: impl Fn(f32) -> f32,
) -> (f32, Vec<f32>, Vec<f32>) {
    let (mut below, mut above) = (Vec::new(), Vec::new());
    let mut furthest = 0.0f32;
    for (p, c) in noisy.pose.iter().zip(&noisy.control) {
        let j = (0..clean.len())
            .min_by(|&a, &b| (clean.pose[a][1] - p[1]).abs().total_cmp(&(clean.pose[b][1] - p[1]).abs()))
            .expect("a clean frame");
        let o = off(p[axis] - clean.pose[j][axis]);
        furthest = furthest.max(o.abs());
        let label = c[axis] - clean.control[j][axis];
        if o < -0.15 {
            below.push(label);
        } else if o > 0.15 {
            above.push(label);
        }
    }
    (furthest, below, above)
}

/// The expert's flight of rc2:12 without and with `noise` (a spec line), the noisy one
/// checked to be the same bytes when recorded again from the same spec.
fn clean_and_noisy_flights(name: &str, noise: &str) -> (TrajectoryData, TrajectoryData) {
    let clean = flight_of_rc2_12(&format!("{name}-clean"), "");
    let noisy = flight_of_rc2_12(&format!("{name}-noisy"), noise);
    let again = flight_of_rc2_12(&format!("{name}-again"), noise);
    assert_eq!(noisy.to_bytes().expect("bytes"), again.to_bytes().expect("bytes"), "same spec, same flight");
    (clean, noisy)
}

#[test]
fn vertical_exploration_flies_off_the_experts_height_and_labels_the_way_back() {
    let (clean, noisy) = clean_and_noisy_flights("vz", "vertical_noise = { theta = 0.5, std = 0.2 }\n");
    let (furthest, low, high) = off_the_experts_path(&noisy, &clean, 2, |dz| dz);
    assert!(furthest > 0.3, "the disturbance took the vehicle only {furthest} m off the expert's height");
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    assert!(low.len() + high.len() >= 50, "{} frames below and {} above the expert's height", low.len(), high.len());
    // The labels are the expert's commands from where the vehicle is: climb when low,
    // descend when high (not the disturbed command it flew).
    if !low.is_empty() {
        assert!(
            mean(&low) > 0.0,
            "below its height the expert's labels climb less than on its own path: {}",
            mean(&low)
        );
    }
    if !high.is_empty() {
        assert!(
            mean(&high) < 0.0,
            "above its height the expert's labels descend less than on its own path: {}",
            mean(&high)
        );
    }
    // No vertical noise, no change: the spec hashes (and records) as before the option.
    let spec = serde_json::to_value(DatasetSpec::set("rc2", 0)).expect("json");
    assert!(spec.get("vertical_noise").is_none(), "{spec}");
    for field in ["vertical_noise", "yaw_rate_noise"] {
        for bad in ["{ theta = 0.5, std = -0.1 }", "{ theta = 0.0, std = 0.1 }", "{ theta = nan, std = 0.1 }"] {
            let e = plan_with(field, bad).expect_err(bad);
            assert!(e.to_string().contains(field), "{field} = {bad}: {e}");
        }
    }
}

#[test]
fn yaw_exploration_flies_off_the_experts_heading_and_labels_the_turn_back() {
    let (clean, noisy) = clean_and_noisy_flights("yaw", "yaw_rate_noise = { theta = 0.5, std = 0.3 }\n");
    assert_ne!(noisy.pose, clean.pose, "the disturbance changed the flight");
    assert_eq!(noisy.flags.last(), clean.flags.last(), "the expert still ends its flight as it does undisturbed");
    // Yaw + is anticlockwise, and a + yaw-rate label turns anticlockwise: turned left of the
    // expert's heading is above it.
    let wrap = |a: f32| (a + std::f32::consts::PI).rem_euclid(std::f32::consts::TAU) - std::f32::consts::PI;
    let (furthest, right, left) = off_the_experts_path(&noisy, &clean, 5, wrap);
    assert!(furthest > 0.3, "the disturbance turned the vehicle only {furthest} rad off the expert's heading");
    assert!(left.len() + right.len() >= 50, "{} frames turned left and {} right", left.len(), right.len());
    let mean = |v: &[f32]| v.iter().sum::<f32>() / v.len().max(1) as f32;
    // Turned left of its heading, the expert's label turns right (and the other way): the
    // expert's command from where the vehicle points, not the disturbed one it flew.
    if !left.is_empty() {
        assert!(
            mean(&left) < 0.0,
            "turned left, the expert's labels turn right less than on its path: {}",
            mean(&left)
        );
    }
    if !right.is_empty() {
        assert!(
            mean(&right) > 0.0,
            "turned right, the expert's labels turn left less than on its path: {}",
            mean(&right)
        );
    }
    let spec = serde_json::to_value(DatasetSpec::set("rc2", 0)).expect("json");
    assert!(spec.get("yaw_rate_noise").is_none(), "{spec}");
}

#[test]
fn a_turn_horizon_in_the_spec_records_the_expert_that_turns_late() {
    // No start-yaw noise: both start on the room's axis.
    let paper = flight_of_rc2_12("horizon-paper", "yaw_noise_deg = 0.0\n");
    let late = flight_of_rc2_12("horizon-late", "yaw_noise_deg = 0.0\nexpert_turn_horizon_m = 6.0\n");
    assert_ne!(late.pose, paper.pose, "the horizon changed the expert's flight");
    assert_eq!(late.flags.last(), Some(&FLAG_SUCCESS), "the late-turning expert still crosses rc2:12");
    // Its first frames hold the room's axis: no yaw-rate label while every obstacle that
    // sets a heading is beyond the horizon (the paper's expert turns from the first frame).
    let first_turn = |t: &TrajectoryData| t.control.iter().position(|c| c[5].abs() > 0.05).unwrap_or(t.len());
    assert!(first_turn(&late) > first_turn(&paper), "late {} paper {}", first_turn(&late), first_turn(&paper));
    // Absent, the spec serialises (and hashes) as before the option.
    let spec = serde_json::to_value(DatasetSpec::set("rc2", 0)).expect("json");
    assert!(spec.get("expert_turn_horizon_m").is_none(), "{spec}");
    for bad in ["0.0", "-3.0", "nan", "inf"] {
        let e = plan_with("expert_turn_horizon_m", bad).expect_err(bad);
        assert!(e.to_string().contains("expert_turn_horizon_m"), "{bad}: {e}");
    }
    // `crossroom eval --expert-turn-horizon` takes a distance, and says so.
    for bad in ["0", "nan", "far"] {
        let o = Command::new(env!("CARGO_BIN_EXE_crossroom"))
            .args(["eval", "--policy", "unused.q8", "--expert-turn-horizon", bad])
            .output()
            .expect("run crossroom eval");
        let err = String::from_utf8_lossy(&o.stderr);
        assert!(!o.status.success() && err.contains("--expert-turn-horizon") && err.contains("metres"), "{bad}: {err}");
    }
    // docs/specs/rc2-4000-h8y1..y32 are y1..y32 with the 8 m horizon.
    let specs = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/specs");
    for q in 1..=32 {
        let load = |kind: &str| DatasetSpec::load(&specs.join(format!("rc2-4000-{kind}{q}.toml"))).expect("spec");
        let (y, h) = (load("y"), load("h8y"));
        assert_eq!(h.expert_turn_horizon_m, Some(8.0), "h8y{q}");
        assert_eq!(DatasetSpec { expert_turn_horizon_m: None, ..h.clone() }, y, "h8y{q} is y{q} with the horizon");
        if q > 16 {
            continue;
        }
        // rc2-4000-h8w1..w16: h8y1..y16 with wider yaw exploration.
        let w = load("h8w");
        let wide = Some(crossroom_sitl::expert::NoiseParams { theta: 0.5, std: 0.6 });
        assert_eq!(w.yaw_rate_noise, wide, "h8w{q}");
        assert_eq!(DatasetSpec { yaw_rate_noise: h.yaw_rate_noise, ..w }, h, "h8w{q} is h8y{q} with std 0.6");
    }
    // docs/specs/rc1-h8.toml (the shipped lstm's RC1 data): RC1's 108 training flights, as
    // `--set rc1` plans them, under the h8y sets' expert and exploration noise.
    let rc1 = DatasetSpec::load(&specs.join("rc1-h8.toml")).expect("rc1-h8.toml");
    let h8y1 = DatasetSpec::load(&specs.join("rc2-4000-h8y1.toml")).expect("h8y1");
    assert_eq!(
        (rc1.vertical_noise, rc1.yaw_rate_noise, rc1.expert_turn_horizon_m),
        (h8y1.vertical_noise, h8y1.yaw_rate_noise, h8y1.expert_turn_horizon_m),
        "rc1-h8 flies h8y's expert and noise"
    );
    let flights = plan(&rc1).expect("plan");
    assert_eq!(flights, plan(&DatasetSpec::set("rc1", rc1.seed)).expect("plan"), "RC1's own flights");
    assert_eq!(flights.len(), 108);
}
