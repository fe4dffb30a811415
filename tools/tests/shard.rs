//! A sharded evaluation joins into the single-process one: `crossroom eval --shard K/N`
//! parts merged by `crossroom merge` give the same flights (CSV for CSV), metrics tables and
//! figure; an incomplete set is refused with the missing shard named; a shard rerun alone
//! writes the same part.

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
