//! The shipped int8 lstm (`models/policy_lstm.q8`, the end-to-end encoder with an lstm head:
//! two heads trained on 800 RC2 rooms and RC1's, with two seeds, merged into one) flies: through the full stack (the SITL server and a
//! `crossroom-fw` process over MAVLink/UDP, lockstep) it crosses an `rc2-val` room, and the
//! in-process evaluation of the same blob gives the same trajectory frame for frame; the
//! float ONNX policy the blob was quantised from ends the flight the same way. The RC1 lstm
//! (`policy_rc1_lstm`, backbone features) does the same in an RC1 room. The shipped RC2
//! end-to-end fc crosses a room it never trained on, and an rc2-val room through the full
//! stack as in process.

use crossroom_sitl::sim::FlightStatus;
use crossroom_tools::eval::{EvalOptions, FlightEval, StudentModel, eval_full_stack, eval_in_process};

/// The RC1 room the RC1 lstm flies (it crosses it in the in-process evaluation).
const ROOM: &str = "rc1:1";

/// The `rc2-val` room the shipped lstm flies. rc2-val is where no policy trains (record,
/// train and dagger refuse it); of the 42 of its 50 rooms this blob crossed in process
/// (`crossroom eval --rooms rc2-val`, docs/results.md, session 37), it crossed this one most
/// cleanly (imitation loss 0.058 in that run's metrics.md), as the blob before it did, so the
/// test is about the stack, not about a hard room.
const VAL_ROOM: &str = "rc2:2044";

/// One room from the test start, on one worker.
fn one_room(room: &str) -> EvalOptions {
    let backbone = crossroom_tests::workspace().join("models/mobilenet_v2_features.onnx");
    EvalOptions { workers: 1, ..EvalOptions::new(vec![room.to_string()], backbone) }
}

/// The shipped policy `models/FILE` (blob or ONNX) flown in process with `opts`.
fn fly_in_process(file: &str, opts: &EvalOptions) -> FlightEval {
    let model = StudentModel::load(&crossroom_tests::workspace().join("models").join(file)).expect("model");
    eval_in_process(&model, opts, &|_| {}).expect("in-process flight").remove(0)
}

/// The shipped blob `models/NAME` flown in `room` through the full stack, then in process.
fn full_stack_and_in_process(name: &str, room: &str) -> (FlightEval, FlightEval) {
    let policy = crossroom_tests::workspace().join("models").join(name);
    let opts = one_room(room);
    let stack = eval_full_stack(&crossroom_tests::fw_binary(), &policy, &opts, &|_| {}).expect("full-stack flight");
    (stack.into_iter().next().expect("one flight"), fly_in_process(name, &opts))
}

/// The shipped blob `models/NAME` crosses `room` through the full stack with the same frames
/// and controls as in process.
fn crosses_through_the_full_stack_as_in_process(name: &str, room: &str) {
    let (f, l) = full_stack_and_in_process(name, room);
    assert_eq!(f.outcome(), FlightStatus::Crossed, "{name} should cross {room}; max y {}", f.max_y());
    assert!(f.imitation_loss().is_finite());
    assert_eq!(l.trajectory.rows.len(), f.trajectory.rows.len(), "{room}: same number of frames");
    for (a, b) in l.trajectory.rows.iter().zip(&f.trajectory.rows) {
        assert_eq!(a.pose, b.pose, "{room}: frame {} differs between in-process and full stack", a.frame);
        assert_eq!(a.control, b.control, "{room}: frame {} control differs", a.frame);
    }
    assert_eq!(l.trajectory.digest(), f.trajectory.digest());
}

/// The int8 blob `models/NAME.q8` and its float ONNX `models/NAME.onnx` end a flight in
/// `room` the same way, crossing, and end it less than `max_apart_m` apart across the room.
fn int8_and_float_both_cross(name: &str, room: &str, max_apart_m: f32) {
    let opts = one_room(room);
    let (int8, float) = (fly_in_process(&format!("{name}.q8"), &opts), fly_in_process(&format!("{name}.onnx"), &opts));
    assert_eq!(int8.outcome(), float.outcome(), "{name}: int8 and float end {room} differently");
    assert_eq!(int8.outcome(), FlightStatus::Crossed, "{name}: {room}");
    // Not the same numbers: the two flights take their own lines across the room.
    let end = |f: &FlightEval| f.trajectory.rows.last().map(|r| r.pose.position).unwrap_or_default();
    let apart = (end(&int8)[0] - end(&float)[0]).abs();
    assert!(apart < max_apart_m, "{name}: the int8 and float flights end {apart:.2} m apart across {room}");
}

#[test]
fn the_shipped_lstm_crosses_an_rc2_val_room_through_the_full_stack_as_in_process() {
    crosses_through_the_full_stack_as_in_process("policy_lstm.q8", VAL_ROOM);
}

#[test]
fn the_shipped_lstm_float_policy_ends_the_flight_as_the_int8_one_does() {
    // Measured 0.07 m apart here (2026-12-24); the room is 20 m wide and its openings 5–10 m.
    int8_and_float_both_cross("policy_lstm", VAL_ROOM, 5.0);
}

#[test]
fn the_rc1_lstm_crosses_a_room_through_the_full_stack_as_in_process() {
    crosses_through_the_full_stack_as_in_process("policy_rc1_lstm.q8", ROOM);
}

#[test]
fn the_rc1_lstm_float_policy_ends_the_flight_as_the_int8_one_does() {
    // Measured 2.58 m apart here (2026-12-15); the room is 20 m wide and its opening 5–10 m.
    int8_and_float_both_cross("policy_rc1_lstm", ROOM, 5.0);
}

#[test]
fn the_shipped_rc2_end_to_end_fc_crosses_a_room_it_never_trained_on() {
    // rc2:14 is one of the paper's four unknown RC2 rooms: neither the recorded flights nor
    // the DAgger flights the policy trained on were flown there.
    const UNKNOWN_ROOM: &str = "rc2:14";
    let f = fly_in_process("policy_rc2_e2e_fc.q8", &one_room(UNKNOWN_ROOM));
    assert_eq!(f.outcome(), FlightStatus::Crossed, "it should cross {UNKNOWN_ROOM}; max y {}", f.max_y());
}

#[test]
fn the_shipped_rc2_end_to_end_fc_crosses_an_rc2_val_room_through_the_full_stack_as_in_process() {
    // rc2:2022 is in rc2-val too. Of the 20 rc2-val rooms this blob crossed in process
    // (docs/results.md), it is the one it crossed most cleanly (imitation loss 0.10).
    const FC_VAL_ROOM: &str = "rc2:2022";
    let (f, local) = full_stack_and_in_process("policy_rc2_e2e_fc.q8", FC_VAL_ROOM);
    assert_eq!(f.outcome(), FlightStatus::Crossed, "it should cross {FC_VAL_ROOM}; max y {}", f.max_y());
    assert_eq!(local.trajectory.digest(), f.trajectory.digest(), "the full stack flies {FC_VAL_ROOM} as in process");
}
