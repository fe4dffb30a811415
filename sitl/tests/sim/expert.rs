//! The expert crosses rooms without collision, and a seeded flight matches its golden digest.

use crossroom_sitl::room::{RoomSet, Start};
use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig, fly_expert};

fn assert_crosses(set: RoomSet, rooms: &[usize], starts: &[Start]) {
    let mut sim = Sim::new(SimConfig::default()).expect("sim without camera");
    for &i in rooms {
        for s in starts {
            let room = set.room(i).expect("room");
            let t = fly_expert(&mut sim, room, *s, 11, None).expect("flight");
            assert_eq!(t.outcome(), FlightStatus::Crossed, "{}:{i} from {s:?}: max y {}", set.name(), t.max_y());
            assert!(t.rows.iter().all(|r| !matches!(r.status, FlightStatus::Crashed(_))));
            // The paper's expert flies about 0.4 m/s: ~800 frames for 32 m at 10 Hz.
            assert!((700..1300).contains(&t.rows.len()), "{} frames", t.rows.len());
        }
    }
}

#[test]
fn expert_crosses_rc1_subset_from_all_training_starts() {
    // The easiest, a middle and the hardest room; `crossroom-sitl fly-expert --set rc1
    // --all-starts` checks all 108 flights.
    assert_crosses(RoomSet::Rc1, &[0, 9, 17], &Start::rc1_training());
}

#[test]
fn expert_crosses_rc2_subset_from_the_test_start() {
    // Training, DAgger and unknown rooms; `fly-expert --set rc2` checks all 15.
    assert_crosses(RoomSet::Rc2, &[0, 6, 11, 14], &[Start::TEST]);
}

/// Digest of rc1:4 flown by the expert (noise seed 7, yaw offset 0.05) for 400 frames.
/// Regenerate with `cargo test --release -p crossroom-sitl --test expert -- --nocapture`
/// after an intentional change to physics, autopilot or expert, and say why in the commit.
const GOLDEN_RC1_4: &str = "6b7786b0694c3060e5852d50650970c532399399808afe2b2eac819c4a6ab8d5";

#[test]
fn seeded_flight_matches_golden_digest() {
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let room = RoomSet::Rc1.room(4).expect("room");
    let start = Start { x: 0.5, z: 1.0, yaw_offset: 0.05 };
    let a = fly_expert(&mut sim, room.clone(), start, 7, Some(400)).expect("flight");
    let b = fly_expert(&mut sim, room.clone(), start, 7, Some(400)).expect("flight");
    assert_eq!(a.rows.len(), 401);
    assert_eq!(a, b, "same seed, same flight");
    let c = fly_expert(&mut sim, room, start, 8, Some(400)).expect("flight");
    assert_ne!(a.digest(), c.digest(), "the noise seed must matter");
    println!("digest {}", a.digest());
    assert_eq!(a.digest(), GOLDEN_RC1_4);
}

#[test]
fn noise_off_is_deterministic_regardless_of_seed() {
    let mut config = SimConfig::default();
    config.expert.noise = None;
    let mut sim = Sim::new(config).expect("sim");
    let room = RoomSet::Rc2.room(2).expect("room");
    let a = fly_expert(&mut sim, room.clone(), Start::TEST, 1, Some(200)).expect("flight");
    let b = fly_expert(&mut sim, room, Start::TEST, 2, Some(200)).expect("flight");
    assert_eq!(a.digest(), b.digest());
}

#[test]
fn step_before_reset_is_an_error() {
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let e = sim.step(Default::default()).expect_err("no room yet");
    assert!(e.to_string().contains("reset"), "{e}");
    let bad = SimConfig { physics_hz: 250, camera_hz: 7, ..SimConfig::default() };
    let e = Sim::new(bad).err().expect("250 is not a multiple of 7");
    assert!(e.to_string().contains("camera_hz"), "{e}");
}

#[test]
fn absurd_setpoints_fly_within_the_limits_and_never_freeze_the_physics() {
    use crossroom_sitl::sim::{FlightStatus, Sim, SimConfig};
    use crossroom_sitl::vehicle::Setpoint;
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let room = RoomSet::Rc1.room(0).expect("room");
    let mut reference = Sim::new(SimConfig::default()).expect("sim");
    let full = Setpoint { forward: 1.0, left: 0.0, up: 0.0, yaw_rate: 0.0 };
    for absurd in [1e20, f32::MAX, 3.0] {
        let mut a = sim.reset(room.clone(), Start::TEST, 0).expect("reset");
        let mut b = reference.reset(room.clone(), Start::TEST, 0).expect("reset");
        for _ in 0..20 {
            a = sim.step_setpoint(Setpoint { forward: absurd, ..full }).expect("step");
            b = reference.step_setpoint(full).expect("step");
        }
        // A setpoint beyond the limit flies as the limit (1 m/s forward), not as 1e20.
        assert_eq!(a.pose, b.pose, "{absurd}");
        assert!(a.pose.position[1] > b.pose.position[1] - 1e-3 && a.status == FlightStatus::Flying);
    }
    // Non-finite values are no command at all.
    for bad in [f32::NAN, f32::INFINITY, f32::NEG_INFINITY] {
        let mut a = sim.reset(room.clone(), Start::TEST, 0).expect("reset");
        let mut b = reference.reset(room.clone(), Start::TEST, 0).expect("reset");
        for _ in 0..10 {
            a = sim.step_setpoint(Setpoint { forward: bad, left: bad, up: bad, yaw_rate: bad }).expect("step");
            b = reference.step_setpoint(Setpoint::default()).expect("step");
        }
        assert_eq!(a.pose, b.pose, "{bad}");
        assert!(a.pose.is_finite() && a.status == FlightStatus::Flying);
    }
}

#[test]
fn a_start_outside_the_room_is_refused() {
    use crossroom_sitl::sim::{Sim, SimConfig};
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let room = RoomSet::Rc1.room(0).expect("room");
    for (x, z) in [(0.0, 4.5), (0.0, 0.0), (0.0, -1.0), (11.0, 1.5), (f32::NAN, 1.5), (0.0, f32::INFINITY)] {
        let e = sim.reset(room.clone(), Start { x, z, yaw_offset: 0.0 }, 0).expect_err("outside");
        assert!(e.to_string().contains("does not fit room rc1:0"), "{e}");
    }
    sim.reset(room, Start { x: 0.5, z: 2.0, yaw_offset: 0.0 }, 0).expect("inside");
}

#[test]
fn an_expert_with_a_turn_horizon_holds_the_rooms_axis_until_the_wall_is_near() {
    use crossroom_sitl::room::{ObstacleKind, resolve_room};
    const HORIZON: f32 = 8.0;
    // The first of these training-range rooms whose wall begins more than 12 m past the
    // start: 4 m of flight before the horizon is reached.
    let (room, wall_near, opening_x) = (4000..4100)
        .find_map(|i| {
            let room = resolve_room(&format!("rc2:{i}"), 0).expect("room");
            let k = room.obstacles.iter().position(|o| o.kind == ObstacleKind::Wall)?;
            let near = room.obstacles[k].aabb.min[1];
            (near - room.start_y > HORIZON + 4.0).then(|| (room.clone(), near, room.waypoints()[k].x))
        })
        .expect("a room with a far wall");
    let fly = |horizon: Option<f32>| {
        let mut config = SimConfig::default();
        config.expert.noise = None;
        config.expert.turn_horizon = horizon;
        let mut sim = Sim::new(config).expect("sim");
        fly_expert(&mut sim, room.clone(), Start::TEST, 3, None).expect("flight")
    };
    let (paper, near) = (fly(None), fly(Some(HORIZON)));
    for t in [&paper, &near] {
        assert_eq!(t.outcome(), FlightStatus::Crossed, "{}: max y {}", room.name, t.max_y());
    }
    // Heading off the room's axis (+y), in degrees, toward the opening's side.
    let toward_opening = |r: &crossroom_sitl::sim::TrajectoryRow| {
        (r.pose.yaw - std::f32::consts::FRAC_PI_2).to_degrees() * -opening_x.signum()
    };
    let before = |t: &crossroom_sitl::sim::Trajectory| {
        t.rows.iter().filter(|r| wall_near - r.pose.position[1] > HORIZON + 0.5).map(toward_opening).fold(0.0, f32::max)
    };
    // Until the wall is within the horizon, the expert with one flies down the axis while
    // the paper's has already turned for the opening, far away.
    assert!(before(&near) < 3.0, "{}: turned {}° before the horizon", room.name, before(&near));
    assert!(before(&paper) > 10.0, "{}: the paper's expert turned only {}°", room.name, before(&paper));
    // Within it, it turns for the opening and goes through on its side.
    let at_wall = near.rows.iter().find(|r| r.pose.position[1] > wall_near).expect("reached the wall");
    assert!(
        at_wall.pose.position[0] * opening_x.signum() > 1.0,
        "{}: at the wall x = {}, opening at x = {opening_x}",
        room.name,
        at_wall.pose.position[0]
    );
}
