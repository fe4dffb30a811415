//! A [`SimBatch`] steps several rooms in lockstep and renders them in one submit; each of
//! its environments must see exactly what a [`Sim`] given the same commands sees: the same
//! poses, statuses, depth images and RGB pixels, bit for bit, through resets, idle steps and
//! the recovery cameras.
//!
//! Needs a graphics adapter (lavapipe on a CPU-only machine: the test command installs it).

use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::sim::SimError;
use crossroom_sitl::{BatchCommand, Observation, RoomSet, Sim, SimBatch, SimConfig, Start};

fn config() -> SimConfig {
    let camera = CameraConfig { width: 64, height: 48, hfov_deg: 80.0, recovery_yaw_deg: Some(30.0) };
    SimConfig { camera: Some(camera), ..SimConfig::default() }
}

fn same(env: usize, frame: usize, a: &Observation, b: &Observation) {
    let at = format!("environment {env}, step {frame}");
    assert_eq!((a.frame, a.time, a.status, a.on_ground), (b.frame, b.time, b.status, b.on_ground), "{at}");
    assert_eq!(a.pose, b.pose, "{at}: pose");
    assert_eq!(a.depth, b.depth, "{at}: depth image");
    assert_eq!(a.rgb.len(), 3, "{at}: three cameras");
    for (c, (x, y)) in a.rgb.iter().zip(&b.rgb).enumerate() {
        assert!(x == y, "{at}: camera {c}'s pixels differ from the single room's");
    }
}

#[test]
fn every_environment_sees_what_one_room_alone_sees() {
    let config = config();
    let rooms = [RoomSet::Rc1.room(0), RoomSet::Rc2.room(5), RoomSet::Rc1.room(9)];
    let rooms: Vec<_> = rooms.into_iter().map(|r| r.expect("room")).collect();
    let later = RoomSet::Rc2.room(11).expect("rc2:11");
    let starts = [Start::TEST, Start { x: 0.5, ..Start::TEST }, Start::TEST];
    let mut batch = SimBatch::new(config.clone(), 3).expect("a batch (install mesa-vulkan-drivers)");
    let mut alone: Vec<Sim> = (0..3).map(|_| Sim::new(config.clone()).expect("a sim")).collect();

    let resets: Vec<BatchCommand> =
        (0..3).map(|k| BatchCommand::Reset { room: rooms[k].clone(), start: starts[k], seed: k as u64 }).collect();
    let first = batch.step(resets).expect("reset");
    for k in 0..3 {
        let want = alone[k].reset(rooms[k].clone(), starts[k], k as u64).expect("reset");
        same(k, 0, first[k].as_ref().expect("an observation"), &want);
    }
    let mut frames = [1usize; 3];
    for step in 1..25 {
        // Environment 1 rests every third step; environment 2 moves to another room at 12.
        let mut commands = Vec::new();
        let mut wants: Vec<Option<Observation>> = Vec::new();
        for (k, sim) in alone.iter_mut().enumerate() {
            if k == 1 && step % 3 == 0 {
                commands.push(BatchCommand::Idle);
                wants.push(None);
            } else if k == 2 && step == 12 {
                commands.push(BatchCommand::Reset { room: later.clone(), start: Start::TEST, seed: 7 });
                wants.push(Some(sim.reset(later.clone(), Start::TEST, 7).expect("reset")));
            } else {
                let c = batch.expert(k).expect("the batch's expert");
                assert_eq!(c, sim.expert().expect("the expert"), "environment {k}, step {step}: expert");
                commands.push(BatchCommand::Control(c));
                wants.push(Some(sim.step(c).expect("step")));
            }
        }
        let got = batch.step(commands).expect("step");
        for (k, (g, w)) in got.iter().zip(&wants).enumerate() {
            match (g, w) {
                (Some(g), Some(w)) => {
                    same(k, step, g, w);
                    frames[k] += 1;
                }
                (None, None) => {}
                _ => panic!("environment {k}, step {step}: observed {} but wanted {}", g.is_some(), w.is_some()),
            }
        }
    }
    assert_eq!(batch.room(2).map(|r| r.name.as_str()), Some(later.name.as_str()));
    let t = batch.timings();
    assert_eq!(t.steps, 25);
    assert_eq!(t.frames as usize, frames.iter().sum::<usize>(), "every observed frame counted");
    let r = batch.renderer().expect("a renderer").timings();
    assert_eq!(r.submits, 25, "one submit a step");
    assert_eq!(r.images as usize, 3 * frames.iter().sum::<usize>(), "three cameras a frame");
}

#[test]
fn bad_commands_are_refused_and_change_nothing() {
    let mut batch = SimBatch::new(SimConfig::default(), 2).expect("a batch without a camera");
    let room = RoomSet::Rc1.room(3).expect("rc1:3");
    assert!(matches!(
        batch.step(vec![BatchCommand::Idle]),
        Err(SimError::Config(m)) if m.contains("1 commands for a batch of 2")
    ));
    // A step before the environment's first reset.
    let c = crossroom_sitl::Control::default();
    assert!(matches!(batch.step(vec![BatchCommand::Idle, BatchCommand::Control(c)]), Err(SimError::NotReset)));
    // A start that does not fit, beside a good reset: neither happens.
    let bad = Start { x: 100.0, ..Start::TEST };
    let r = batch.step(vec![
        BatchCommand::Reset { room: room.clone(), start: Start::TEST, seed: 0 },
        BatchCommand::Reset { room: room.clone(), start: bad, seed: 0 },
    ]);
    assert!(matches!(r, Err(SimError::Config(m)) if m.contains("does not fit")));
    assert!(batch.room(0).is_none(), "the good reset did not happen either");
    assert!(matches!(batch.expert(0), Err(SimError::NotReset)));
    assert!(matches!(SimBatch::new(SimConfig::default(), 0), Err(SimError::Config(_))));
    // Without a camera the batch flies the expert like a Sim.
    let mut sim = Sim::new(SimConfig::default()).expect("a sim");
    let mut want = sim.reset(room.clone(), Start::TEST, 3).expect("reset");
    let mut got = batch.step(vec![BatchCommand::Idle, BatchCommand::Reset { room, start: Start::TEST, seed: 3 }]);
    for _ in 0..40 {
        let obs = got.expect("step").pop().flatten().expect("environment 1 observed");
        assert_eq!((obs.pose, obs.status), (want.pose, want.status));
        assert!(obs.rgb.is_empty());
        let c = batch.expert(1).expect("expert");
        assert_eq!(c, sim.expert().expect("expert"));
        want = sim.step(c).expect("step");
        got = batch.step(vec![BatchCommand::Idle, BatchCommand::Control(c)]);
    }
}

#[test]
fn slots_past_the_device_limits_are_refused_not_panicked() {
    use crossroom_sitl::camera::render::{RenderError, Renderer};
    let small = CameraConfig { width: 32, height: 24, hfov_deg: 80.0, recovery_yaw_deg: None };
    assert!(matches!(Renderer::with_slots(small, 0), Err(RenderError::TooManySlots { slots: 0, .. })));
    assert!(matches!(Renderer::with_slots(small, 257), Err(RenderError::TooManySlots { slots: 257, .. })));
    // 256 rigs of three 640 × 480 cameras would need a 943 MB readback buffer.
    let large = CameraConfig { width: 640, height: 480, hfov_deg: 80.0, recovery_yaw_deg: Some(30.0) };
    match Renderer::with_slots(large, 256) {
        Err(RenderError::TooManySlots { slots: 256, why }) => assert!(why.contains("readback"), "{why}"),
        Err(e) => panic!("another error: {e}"),
        Ok(_) => panic!("a 943 MB readback buffer was accepted"),
    }
    let mut r = Renderer::with_slots(small, 2).expect("a renderer (install mesa-vulkan-drivers)");
    let rot = nalgebra::UnitQuaternion::identity();
    assert!(matches!(r.render_slots(&[(2, [0.0; 3], rot)]), Err(RenderError::NoSuchSlot { slot: 2, slots: 2 })));
    assert!(matches!(r.render_slots(&[(1, [0.0; 3], rot), (1, [0.0; 3], rot)]), Err(RenderError::DuplicateSlot(1))));
    assert!(r.render_slots(&[]).expect("nothing to render").is_empty());
}
