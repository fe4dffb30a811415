//! DAgger's data: a student's flight, annotated by the expert, becomes a data set that the
//! end-to-end fc trains on — its RGB images rendered from the student's poses (every camera's
//! with recovery), its labels the expert's controls, not the student's.

use std::path::PathBuf;

use crossroom_sitl::room::resolve_room;
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig, fly_expert};
use crossroom_sitl::vehicle::Surface;
use crossroom_tools::dataset::{Manifest, TrajectoryData};
use crossroom_tools::eval::FlightEval;
use crossroom_tools::features::{FeatureOptions, featurise, rgb_file};
use crossroom_tools::sequences::load_rgb_views;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crossroom-dagger-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

/// Frames of the flight: enough to cover the take-off and a turn, few to render.
const FRAMES: u64 = 24;
/// The yaw rate the test's expert asks for at every frame.
const EXPERT_YAW: f32 = 0.1;

#[test]
fn an_annotated_student_flight_trains_the_end_to_end_fc_on_the_experts_labels() {
    let starts = crossroom_tools::dagger::random_starts(1, 3);
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let room = resolve_room("rc2:7", 0).expect("room");
    let mut flown = fly_expert(&mut sim, room, starts[0], 1, Some(FRAMES)).expect("flight");
    assert!(flown.rows.len() >= 3, "{} rows", flown.rows.len());
    // The flight ends in a wall: its last row is the crash, which no one annotates.
    flown.rows.last_mut().expect("rows").status = FlightStatus::Crashed(Surface::Wall);
    // The "student" flew these controls; the expert, asked at every frame, said otherwise: a
    // gentle turn (well inside ±1, so the recovery labels are not clamped).
    let n = flown.rows.len() - 1;
    let student: Vec<[f32; 6]> = flown.rows[..n].iter().map(|r| r.control.to_array()).collect();
    let expert: Vec<[f32; 6]> = student.iter().map(|c| [c[0], c[1], c[2], c[3], c[4], EXPERT_YAW]).collect();
    assert_ne!(student, expert);
    let flight = FlightEval { room: "rc2:7".into(), trajectory: flown, expert: expert.clone(), student };

    let dir = tmp("rgb");
    let m =
        crossroom_tools::dagger::write_annotated(&dir, std::slice::from_ref(&flight), &starts, None).expect("write");
    assert_eq!(Manifest::verify(&dir).expect("verify"), m);
    assert_eq!(m.trajectories.len(), 1);
    assert_eq!(m.trajectories[0].outcome, "crashed", "the flight's end, though its crash frame is not in the data");
    let t = TrajectoryData::load(&dir.join(&m.trajectories[0].file)).expect("load");
    assert_eq!(t.len(), n);
    assert_eq!(t.control, expert, "the labels are the expert's");
    assert_eq!(t.metadata.get("room").map(String::as_str), Some("rc2:7"));

    // What `crossroom dagger --input rgb --recovery` renders for the end-to-end fc.
    let opts = FeatureOptions {
        raw_rgb: Some((128, 72)),
        rgb_only: true,
        recovery: true,
        workers: 1,
        ..FeatureOptions::new(PathBuf::from("unused: RGB only"))
    };
    featurise(&dir, &opts, &|_| {}).expect("render");
    assert!(dir.join(rgb_file(&m.trajectories[0].file)).exists());
    let set = load_rgb_views(&dir, 1, None, 0, true).expect("views");
    assert_eq!(set.dim, 3 * 128 * 72);
    assert_eq!(set.seqs.len(), 3, "centre, left and right cameras");
    let (centre, left, right) = (&set.seqs[0], &set.seqs[1], &set.seqs[2]);
    for s in [centre, left, right] {
        assert_eq!((s.x.len(), s.y.len()), (n * set.dim, n * 6));
    }
    let labels: Vec<f32> = expert.iter().flatten().copied().collect();
    assert_eq!(centre.y, labels, "the centre camera trains on the expert's controls");
    // Recovery cameras turn back toward the heading: left → right (lower yaw rate), and the
    // views are other images than the centre's.
    for f in 0..n {
        assert!(left.y[f * 6 + 5] < centre.y[f * 6 + 5] && right.y[f * 6 + 5] > centre.y[f * 6 + 5], "frame {f}");
    }
    assert_ne!(left.x, centre.x);
    assert_ne!(right.x, centre.x);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn dagger_refuses_an_input_it_cannot_annotate_and_a_missing_student() {
    let dir = tmp("cli");
    let run = |extra: &[&str]| {
        let out = std::process::Command::new(env!("CARGO_BIN_EXE_crossroom"))
            .args(["dagger", "--data", "no-such-data", "--out"])
            .arg(&dir)
            .args(extra)
            .output()
            .expect("crossroom");
        assert!(!out.status.success(), "{extra:?} must fail");
        String::from_utf8_lossy(&out.stderr).into_owned()
    };
    let e = run(&["--input", "depth"]);
    assert!(e.contains("--input depth"), "{e}");
    let e = run(&["--input", "rgb", "--net", "fc", "--depth-aux", "0.3"]);
    assert!(e.contains("--depth-aux 0.3") && e.contains("no depth labels"), "{e}");
    let e = run(&["--input", "rgb", "--net", "fc", "--pose-aux", "1"]);
    assert!(e.contains("--pose-aux 1") && e.contains("run DAgger on it without"), "{e}");
    // `crossroom train` keeps the pose loss to the end-to-end fc's encoder.
    let train = std::process::Command::new(env!("CARGO_BIN_EXE_crossroom"))
        .args(["train", "--data", "no-such-data", "--input", "rgb", "--net", "lstm", "--pose-aux", "1", "--out"])
        .arg(&dir)
        .output()
        .expect("crossroom");
    let e = String::from_utf8_lossy(&train.stderr);
    assert!(!train.status.success() && e.contains("--pose-aux 1 shapes the encoder of the end-to-end fc"), "{e}");
    let e = run(&["--input", "rgb", "--net", "fc", "--student", "no-such-policy.onnx"]);
    assert!(e.contains("--student no-such-policy.onnx: no such file"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn dagger_labels_with_the_expert_its_data_sets_were_recorded_by() {
    use crossroom_tools::dagger::{recorded_expert, write_annotated};
    use crossroom_tools::record::{DatasetSpec, record};
    let one_flight = |name: &str, horizon: Option<f32>| {
        let d = tmp(name);
        let spec = DatasetSpec {
            set: None,
            rooms: vec!["rc2:7".into()],
            starts: vec![[0.0, 1.5]],
            expert_turn_horizon_m: horizon,
            ..DatasetSpec::set("rc2", 0)
        };
        record(&spec, &d, 1, &|_, _| {}).expect("record");
        d
    };
    let (paper, late, late2) =
        (one_flight("paper", None), one_flight("late", Some(8.0)), one_flight("late2", Some(8.0)));
    assert_eq!(recorded_expert(std::slice::from_ref(&paper)).expect("paper").turn_horizon, None);
    assert_eq!(recorded_expert(&[late.clone(), late2.clone()]).expect("late").turn_horizon, Some(8.0));
    // Data sets of two experts would label the same frames two ways: refused, naming both.
    let e = recorded_expert(&[late.clone(), paper.clone()]).expect_err("mixed experts");
    let msg = e.to_string();
    assert!(msg.contains("8 m") && msg.contains("paper's expert") && msg.contains(&*paper.to_string_lossy()), "{msg}");
    // The iteration's flights become a data set that says which expert labelled them.
    let t = TrajectoryData::load(&late.join("traj-0000.safetensors")).expect("flight");
    let starts = crossroom_tools::dagger::random_starts(1, 3);
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let flown = fly_expert(&mut sim, resolve_room("rc2:7", 0).expect("room"), starts[0], 1, Some(FRAMES)).expect("fly");
    let n = flown.rows.len() - 1;
    let labels = t.control[..n].to_vec();
    let flight = FlightEval { room: "rc2:7".into(), trajectory: flown, expert: labels.clone(), student: labels };
    let dir = tmp("annotated-late");
    let m = write_annotated(&dir, &[flight], &starts, Some(8.0)).expect("write");
    assert_eq!(m.spec.expert_turn_horizon_m, Some(8.0));
    assert_eq!(recorded_expert(&[late.clone(), dir.clone()]).expect("aggregated").turn_horizon, Some(8.0));
    for d in [paper, late, late2, dir] {
        std::fs::remove_dir_all(&d).ok();
    }
}
