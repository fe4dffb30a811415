//! The control loss (issue 18): where frames that look alike carry a hard turn in a minority
//! of them, the paper's ‖e‖₂ learns not to turn (the labels' median) and the squared error
//! learns a turn of the minority's share (their mean), for the fc and the lstm alike; the
//! losses a run reports stay the paper's either way.

use burn::tensor::Device;
use crossroom_firmware::policy::float::FloatPolicy;
use crossroom_firmware::policy::{CONTROLS, PolicyInput};
use crossroom_train::net::{Arch, NetConfig};
use crossroom_train::{Checkpoints, ControlLoss, Sequence, SequenceSet, TrainConfig, TrainError, train};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

const DIM: usize = 4;
/// The share of the "doorway" frames in which the expert turns.
const TURN_SHARE: f64 = 0.3;
/// The yaw rate of that turn.
const TURN: f32 = 1.0;
/// The yaw-rate slot of the control.
const YAW: usize = 5;
/// How far a learnt yaw rate may sit from the statistic it should learn (the labels' share
/// of turns in the training set scatters by about ±0.02 around [`TURN_SHARE`]).
const STATISTIC_TOLERANCE: f32 = 0.08;

/// Frames of two looks, in stretches of eight: "corridor" (input 1, 0) where the expert never
/// turns and "doorway" (0, 1) where it turns at [`TURN`] in [`TURN_SHARE`] of them, both with a little
/// input noise; the expert flies forward at 1 throughout.
fn flights(n: usize, seed: u64) -> SequenceSet {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let seqs = (0..n)
        .map(|i| {
            let (mut x, mut y) = (Vec::new(), Vec::new());
            let mut doorway = false;
            for t in 0..40 {
                // A look holds for stretches of eight frames, as a room's does in flight.
                if t % 8 == 0 {
                    doorway = rng.random_bool(0.5);
                }
                x.extend([f32::from(u8::from(!doorway)), f32::from(u8::from(doorway))]);
                x.extend((2..DIM).map(|_| rng.random_range(-0.1f32..0.1)));
                let mut label = [0.0f32; CONTROLS];
                label[0] = 1.0;
                if doorway && rng.random_bool(TURN_SHARE) {
                    label[YAW] = TURN;
                }
                y.extend(label);
            }
            Sequence { x, y, source: i, depth: Vec::new(), pose: Vec::new() }
        })
        .collect();
    SequenceSet { dim: DIM, seqs }
}

fn config(kind: Arch, loss: ControlLoss) -> TrainConfig {
    let mut c = TrainConfig::new(NetConfig {
        kind,
        input: PolicyInput::Features { strips: 1, features: DIM as u16 },
        hidden: 16,
        layers: 2,
    });
    c.epochs = 30;
    c.patience = 30;
    c.lr = 3e-3;
    c.window = 10;
    c.seed = 5;
    c.loss = loss;
    c
}

/// The mean yaw rate the trained policy commands on the doorway frames and on the corridor
/// frames of `flights`, each flight flown from a fresh state (the lstm's as it flies).
fn yaw_by_look(policy: &FloatPolicy, flights: &SequenceSet) -> (f32, f32) {
    let (mut door, mut corridor) = ((0.0f64, 0usize), (0.0f64, 0usize));
    for s in &flights.seqs {
        let mut state = policy.new_state();
        for frame in s.x.chunks_exact(DIM) {
            let yaw = f64::from(policy.step(&mut state, frame)[YAW]);
            let look = if frame[1] > 0.5 { &mut door } else { &mut corridor };
            look.0 += yaw;
            look.1 += 1;
        }
    }
    ((door.0 / door.1.max(1) as f64) as f32, (corridor.0 / corridor.1.max(1) as f64) as f32)
}

#[test]
fn the_squared_loss_learns_the_share_of_a_turn_that_the_norm_loss_learns_away() {
    let (train_set, val) = (flights(120, 1), flights(20, 2));
    let dev = Device::flex();
    for kind in [Arch::Fc, Arch::Lstm] {
        let run = |loss| train(&config(kind, loss), &train_set, &val, None, &Checkpoints::default(), &dev);
        let norm = run(ControlLoss::Norm).expect("norm");
        let squared = run(ControlLoss::Squared).expect("squared");
        let (norm_door, norm_corridor) = yaw_by_look(&norm.policy, &val);
        let (sq_door, sq_corridor) = yaw_by_look(&squared.policy, &val);
        eprintln!(
            "{kind}: doorway yaw {norm_door:.3} (norm), {sq_door:.3} (squared); corridor {norm_corridor:.3}, {sq_corridor:.3}; \
             validation ‖e‖₂ {:.4} (norm), {:.4} (squared)",
            norm.best_val, squared.best_val
        );
        // The median of the doorway's labels is no turn, their mean a turn of 0.3.
        assert!(norm_door.abs() < STATISTIC_TOLERANCE, "{kind}: the norm loss turns at {norm_door} in the doorway");
        assert!(
            (sq_door - TURN_SHARE as f32 * TURN).abs() < STATISTIC_TOLERANCE,
            "{kind}: the squared loss turns at {sq_door} in the doorway, not about {TURN_SHARE}"
        );
        for (name, y) in [("norm", norm_corridor), ("squared", sq_corridor)] {
            assert!(y.abs() < STATISTIC_TOLERANCE, "{kind}, {name}: turns at {y} in the corridor");
        }
        // Both report the paper's ‖e‖₂, under which the median is the better constant (an
        // error of 0.3 in 30 % of the doorway frames against 0.3 and 0.7 for the mean); in
        // squared units the mean would be.
        assert!(
            norm.best_val < squared.best_val,
            "{kind}: validation {} (norm) is not below {} (squared): not the paper's loss",
            norm.best_val,
            squared.best_val
        );
        assert_eq!(norm.baseline_val, squared.baseline_val);
    }
}

#[test]
fn a_control_loss_is_named_on_the_command_line_and_an_unknown_one_is_refused() {
    assert_eq!("norm".parse::<ControlLoss>(), Ok(ControlLoss::Norm));
    assert_eq!("squared".parse::<ControlLoss>(), Ok(ControlLoss::Squared));
    assert_eq!(ControlLoss::Squared.to_string(), "squared");
    let e = "cubic".parse::<ControlLoss>().expect_err("unknown");
    assert!(e.contains("`cubic`") && e.contains("norm or squared"), "{e}");
    // A card written before the option reads as the paper's loss, and the paper's loss is
    // left out of new cards.
    let c = config(Arch::Fc, ControlLoss::Norm);
    let json = serde_json::to_value(&c).expect("serialise");
    assert!(json.get("loss").is_none(), "{json}");
    let back: TrainConfig = serde_json::from_value(json).expect("read back");
    assert_eq!(back.loss, ControlLoss::Norm);
    let json = serde_json::to_value(config(Arch::Fc, ControlLoss::Squared)).expect("serialise");
    assert_eq!(json["loss"], "squared");
    // A checkpoint of the paper's loss does not resume a run of the squared one.
    let (data, dev) = (flights(4, 3), Device::flex());
    let dir = tempfile::tempdir().expect("tempdir");
    let ck = Checkpoints { dir: Some(dir.path().to_path_buf()), resume: true };
    let one = |loss| TrainConfig { epochs: 1, ..config(Arch::Fc, loss) };
    train(&one(ControlLoss::Norm), &data, &data, None, &ck, &dev).expect("norm run");
    let e = train(&one(ControlLoss::Squared), &data, &data, None, &ck, &dev).expect_err("other loss");
    assert!(matches!(e, TrainError::Config(_)) && e.to_string().contains("other settings"), "{e}");
}
