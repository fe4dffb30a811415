//! A sharded evaluation joins into the single-process one: `crossroom eval --shard K/N`
//! parts merged by `crossroom merge` give the same flights (CSV for CSV), metrics tables and
//! figure; an incomplete set is refused with the missing shard named; a shard rerun alone
//! writes the same part. Batching the rooms (`--batch`) changes no flight either.

use std::path::{Path, PathBuf};

use crossroom_tools::eval::{EvalRun, evaluate, merge_eval};
use crossroom_tools::shard::Shard;

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// Four RC1 rooms, the shipped end-to-end fc (no backbone: the cheapest policy to fly).
fn run(out: &Path, shard: Option<Shard>) -> EvalRun {
    let models = workspace().join("models");
    EvalRun {
        out: out.to_path_buf(),
        shard,
        workers: Some(2),
        ..EvalRun::new(
            vec![models.join("policy_e2e_fc.q8")],
            "rc1:0,rc1:5,rc1:10,rc1:15",
            models.join("mobilenet_v2_features.onnx"),
        )
    }
}

fn files_under(dir: &Path) -> Vec<(String, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.to_path_buf()];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).expect("dir") {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                let rel = p.strip_prefix(dir).expect("under").display().to_string();
                out.push((rel, std::fs::read(&p).expect("read")));
            }
        }
    }
    out.sort();
    out
}

#[test]
fn rooms_flown_in_batches_fly_as_rooms_flown_one_at_a_time() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let one = EvalRun { batch: 1, workers: Some(1), ..run(&tmp.path().join("one"), None) };
    // One worker flying three rooms at once: the fourth room takes the first slot freed.
    let batched = EvalRun { batch: 3, workers: Some(1), ..run(&tmp.path().join("batched"), None) };
    let (a, b) = (evaluate(&one, &|_| {}).expect("one at a time"), evaluate(&batched, &|_| {}).expect("batched"));
    assert_eq!(a[0].table, b[0].table, "metrics table");
    assert_eq!(a[0].flights.len(), 4);
    for (x, y) in a[0].flights.iter().zip(&b[0].flights) {
        assert_eq!(x.room, y.room, "in the order of the rooms");
        assert_eq!(x.trajectory, y.trajectory, "{}: the same flight", x.room);
        assert_eq!((&x.expert, &x.student), (&y.expert, &y.student), "{}", x.room);
    }
    let rows: Vec<usize> = a[0].flights.iter().map(|f| f.trajectory.rows.len()).collect();
    assert!(
        rows.iter().any(|&r| r != rows[0]),
        "flights of different lengths, so slots free at different steps: {rows:?}"
    );
}

#[test]
fn merged_shards_equal_the_single_process_evaluation() {
    let tmp = tempfile::tempdir().expect("tempdir");
    let (whole, sharded) = (tmp.path().join("whole"), tmp.path().join("sharded"));
    let one = evaluate(&run(&whole, None), &|_| {}).expect("single process");

    // Shard 1 of 2 first: the order shards finish in does not matter.
    for k in [1, 0] {
        evaluate(&run(&sharded, Some(Shard { index: k, count: 2 })), &|_| {}).expect("shard");
    }
    assert!(!sharded.join("metrics.md").exists(), "a shard writes only its part");
    let merged = merge_eval(&sharded).expect("merge");
    assert_eq!(merged.len(), one.len());
    for (m, o) in merged.iter().zip(&one) {
        assert_eq!(m.table, o.table, "metrics table");
        for (a, b) in m.flights.iter().zip(&o.flights) {
            assert_eq!(a.trajectory, b.trajectory, "{}: the same flight", a.room);
            assert_eq!((&a.expert, &a.student), (&b.expert, &b.student), "{}", a.room);
        }
    }
    let (w, s) = (files_under(&whole), files_under(&sharded));
    let pick = |v: &[(String, Vec<u8>)], name: &str| {
        v.iter().filter(|(p, _)| p.starts_with(name)).cloned().collect::<Vec<_>>()
    };
    assert_eq!(pick(&w, "flights"), pick(&s, "flights"), "flight CSVs byte for byte");
    assert_eq!(pick(&w, "trajectories.png"), pick(&s, "trajectories.png"), "the same figure");
    let md = std::fs::read_to_string(sharded.join("metrics.md")).expect("metrics");
    assert!(md.contains(&one[0].table) && md.contains("summed over 2 shards"), "{md}");

    // A shard that died: its part is gone; the merge names it; rerun alone, it writes the
    // same part and the merge is whole again.
    let part0 = Shard { index: 0, count: 2 }.part_path(&sharded);
    let before = std::fs::read(&part0).expect("part");
    std::fs::remove_file(&part0).expect("rm");
    let e = merge_eval(&sharded).expect_err("incomplete");
    assert!(e.to_string().contains("shard 0/2"), "{e}");
    evaluate(&run(&sharded, Some(Shard { index: 0, count: 2 })), &|_| {}).expect("rerun");
    let after: serde_json::Value = serde_json::from_slice(&std::fs::read(&part0).expect("part")).expect("json");
    let mut before: serde_json::Value = serde_json::from_slice(&before).expect("json");
    // Only the wall time may differ.
    before["policies"][0]["wall_s"] = after["policies"][0]["wall_s"].clone();
    assert_eq!(before, after, "the rerun shard's part");
    merge_eval(&sharded).expect("whole again");

    // A part of another run is refused.
    let other = tmp.path().join("other");
    let mut o = run(&other, Some(Shard { index: 1, count: 2 }));
    o.rooms = "rc1:1,rc1:2".into();
    evaluate(&o, &|_| {}).expect("other shard");
    std::fs::copy(Shard { index: 1, count: 2 }.part_path(&other), Shard { index: 1, count: 2 }.part_path(&sharded))
        .expect("copy");
    let e = merge_eval(&sharded).expect_err("mixed runs");
    assert!(e.to_string().contains("another run"), "{e}");
}

/// Three trajectories in two rooms: a recording small enough to make twice.
fn small_spec() -> crossroom_tools::record::DatasetSpec {
    crossroom_tools::record::DatasetSpec {
        set: None,
        rooms: vec!["rc1:0".into(), "rc1:9".into(), "rc2:11".into()],
        starts: vec![[0.0, 1.5]],
        ..crossroom_tools::record::DatasetSpec::set("rc1", 7)
    }
}

#[test]
fn a_sharded_recording_and_featurisation_merge_into_what_one_process_writes() {
    use crossroom_tools::features::{FeatureOptions, featurise};
    use crossroom_tools::merge::merge;
    use crossroom_tools::record::{record, record_shard};
    let tmp = tempfile::tempdir().expect("tempdir");
    let (whole, sharded) = (tmp.path().join("whole"), tmp.path().join("sharded"));
    let spec = small_spec();
    record(&spec, &whole, 2, &|_, _| {}).expect("record");
    for k in [1, 0] {
        let part = record_shard(&spec, &sharded, Shard { index: k, count: 2 }, 1, &|_, _| {}).expect("shard");
        assert_eq!(part.entries.len(), if k == 0 { 2 } else { 1 }, "every 2nd trajectory from the {k}th");
    }
    assert!(!sharded.join("manifest.json").exists(), "a shard writes no manifest");
    // A shard missing: named.
    let part1 = Shard { index: 1, count: 2 }.part_file(&sharded, "record");
    let kept = std::fs::read(&part1).expect("part");
    std::fs::remove_file(&part1).expect("rm");
    let e = merge(&sharded).expect_err("incomplete");
    assert!(e.to_string().contains("shard 1/2"), "{e}");
    std::fs::write(&part1, kept).expect("restore");
    let m = merge(&sharded).expect("merge");
    assert!(m.manifest.is_some() && m.eval.is_empty());
    let read = |d: &Path, f: &str| std::fs::read(d.join(f)).unwrap_or_else(|e| panic!("{}/{f}: {e}", d.display()));
    assert_eq!(read(&sharded, "manifest.json"), read(&whole, "manifest.json"), "the manifest, byte for byte");
    for i in 0..3 {
        let f = format!("traj-{i:04}.safetensors");
        assert_eq!(read(&sharded, &f), read(&whole, &f), "{f}");
    }

    // The end-to-end networks' images, in two shards and in one process.
    let opts = |shard| FeatureOptions {
        raw_rgb: Some((32, 18)),
        rgb_only: true,
        limit_frames: Some(12),
        workers: 1,
        shard,
        ..FeatureOptions::new(PathBuf::new())
    };
    featurise(&whole, &opts(None), &|_| {}).expect("features");
    featurise(&sharded, &opts(Some(Shard { index: 0, count: 2 })), &|_| {}).expect("shard 0");
    let e = merge(&sharded).expect_err("rgb shard 1 missing");
    assert!(e.to_string().contains("rgb parts missing") && e.to_string().contains("1/2"), "{e}");
    featurise(&sharded, &opts(Some(Shard { index: 1, count: 2 })), &|_| {}).expect("shard 1");
    assert!(!sharded.join("rgb.json").exists(), "a shard writes no index");
    let m = merge(&sharded).expect("merge");
    assert_eq!(m.indexes, vec![sharded.join("rgb.json")]);
    assert_eq!(read(&sharded, "rgb.json"), read(&whole, "rgb.json"), "the index, byte for byte");
    for i in 0..3 {
        let f = format!("rgb-{i:04}.safetensors");
        assert_eq!(read(&sharded, &f), read(&whole, &f), "{f}");
    }
}

#[test]
fn dagger_rollout_shards_join_into_the_flights_of_one_process_and_scores_are_kept() {
    use crossroom_tools::dagger::{DaggerOptions, dagger, join_rollouts, random_starts};
    use crossroom_tools::eval::{EvalOptions, StudentModel, eval_in_process};
    let tmp = tempfile::tempdir().expect("tempdir");
    let models = workspace().join("models");
    let student = models.join("policy_e2e_fc.onnx");
    // The data set is not trained on (iteration 1 is rolled out only); DAgger reads which
    // expert recorded it, the expert that labels the rollouts.
    let data = tmp.path().join("data");
    let spec = crossroom_tools::record::DatasetSpec { rooms: vec!["rc1:0".into()], ..small_spec() };
    crossroom_tools::record::record(&spec, &data, 1, &|_, _| {}).expect("record");
    let mut o = DaggerOptions::new(vec![data], tmp.path().join("dagger"), models.join("mobilenet_v2_features.onnx"));
    o.student = Some(student.clone());
    o.iterations = 1;
    o.rooms_per_iteration = 3;
    o.rooms = "rc2:100,rc2:101,rc2:102".into();
    o.known = "rc2:0".into();
    o.unknown = "rc2:11".into();
    o.train.input = crossroom_tools::sequences::InputKind::Rgb;
    // Iteration 0 alone: the student scored, its scores kept.
    o.until = Some(0);
    dagger(&o).expect("iteration 0");
    let scores = o.out.join("iter-0/scores.json");
    let kept = std::fs::read(&scores).expect("scores kept");
    dagger(&o).expect("iteration 0 again");
    assert_eq!(std::fs::read(&scores).expect("scores"), kept, "read back, not flown again");

    for k in [1, 0] {
        let mut r = o.clone();
        r.rollout = Some((1, Shard { index: k, count: 2 }));
        dagger(&r).expect("rollout shard");
    }
    let rooms: Vec<String> = ["rc2:100", "rc2:101", "rc2:102"].iter().map(|s| s.to_string()).collect();
    let starts = random_starts(3, o.train.seed + 1);
    let student_sha = crossroom_tools::dataset::sha256_hex(&std::fs::read(&student).expect("student"));
    let joined = join_rollouts(&o.out.join("data-1"), 1, &rooms, &starts, &student_sha).expect("join").expect("parts");
    let mut opts = EvalOptions::new(rooms.clone(), o.backbone.clone());
    opts.starts = starts.clone();
    let one = eval_in_process(&StudentModel::load(&student).expect("student"), &opts, &|_| {}).expect("one process");
    assert_eq!(joined.len(), 3);
    for (a, b) in joined.iter().zip(&one) {
        assert_eq!((&a.room, &a.trajectory, &a.expert, &a.student), (&b.room, &b.trajectory, &b.expert, &b.student));
    }
    // Another labelling expert (one that turns late) changes the labels, not the flight.
    let mut late = EvalOptions::new(rooms[..1].to_vec(), o.backbone.clone());
    late.starts = starts[..1].to_vec();
    late.expert.turn_horizon = Some(4.0);
    let relabelled = eval_in_process(&StudentModel::load(&student).expect("student"), &late, &|_| {}).expect("late");
    assert_eq!((&relabelled[0].trajectory, &relabelled[0].student), (&one[0].trajectory, &one[0].student));
    assert_ne!(relabelled[0].expert, one[0].expert, "the late-turning expert labels the same frames otherwise");
    // A rollout of a room list the parts were not flown for is refused.
    let e = join_rollouts(&o.out.join("data-1"), 1, &rooms[..2], &starts[..2], &student_sha).expect_err("other rooms");
    assert!(e.to_string().contains("another run"), "{e}");
    // … and so are flights of another student (iteration I − 1 retrained since).
    let e = join_rollouts(&o.out.join("data-1"), 1, &rooms, &starts, "0123").expect_err("other student");
    assert!(e.to_string().contains("another run"), "{e}");
    // Without iteration 1's student, iteration 2 cannot roll out.
    let mut r = o.clone();
    r.iterations = 2;
    r.rooms = "rc2:100,rc2:101,rc2:102,rc2:103,rc2:104,rc2:105".into();
    r.rollout = Some((2, Shard { index: 0, count: 2 }));
    let e = dagger(&r).expect_err("no student yet");
    assert!(e.to_string().contains("iteration 1's student"), "{e}");
}
