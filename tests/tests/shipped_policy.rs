//! The shipped int8 lstm flies: through the full stack (the SITL server and a `crossroom-fw`
//! process over MAVLink/UDP, lockstep) it crosses an RC1 room, and the in-process
//! evaluation of the same blob gives the same trajectory frame for frame.

use std::path::{Path, PathBuf};

use crossroom_sitl::sim::FlightStatus;
use crossroom_tools::eval::{EvalOptions, StudentModel, eval_full_stack, eval_in_process};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

fn fw_binary() -> PathBuf {
    let exe = std::env::current_exe().expect("test path");
    let dir = exe.parent().and_then(Path::parent).expect("target dir");
    let fw = dir.join("crossroom-fw");
    assert!(fw.exists(), "{} not built: run the workspace tests (cargo test --workspace)", fw.display());
    fw
}

/// The room flown (the shipped lstm crosses it in the in-process evaluation).
const ROOM: &str = "rc1:1";

#[test]
fn the_shipped_lstm_crosses_a_room_through_the_full_stack_as_in_process() {
    let policy = workspace().join("models/policy_lstm.q8");
    let backbone = workspace().join("models/mobilenet_v2_features.onnx");
    let mut opts = EvalOptions::new(vec![ROOM.to_string()], backbone);
    opts.workers = 1;
    let stack = eval_full_stack(&fw_binary(), &policy, &opts, &|_| {}).expect("full-stack flight");
    let f = &stack[0];
    assert_eq!(f.outcome(), FlightStatus::Crossed, "the shipped lstm should cross {ROOM}; max y {}", f.max_y());
    assert!(f.imitation_loss().is_finite());

    let model = StudentModel::load(&policy).expect("blob");
    let local = eval_in_process(&model, &opts, &|_| {}).expect("in-process flight");
    let l = &local[0];
    assert_eq!(l.trajectory.rows.len(), f.trajectory.rows.len(), "same number of frames");
    for (a, b) in l.trajectory.rows.iter().zip(&f.trajectory.rows) {
        assert_eq!(a.pose, b.pose, "frame {} differs between in-process and full stack", a.frame);
        assert_eq!(a.control, b.control, "frame {} control differs", a.frame);
    }
    assert_eq!(l.trajectory.digest(), f.trajectory.digest());
}
