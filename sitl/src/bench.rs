//! Lockstep throughput of the simulator (`crossroom-sitl bench`): one room at a time with
//! a [`Sim`], or many in one [`SimBatch`], with the expert flying.

use std::time::Instant;

use crate::camera::CameraConfig;
use crate::room::{Room, Start};
use crate::sim::{BatchCommand, BatchTimings, Sim, SimBatch, SimConfig, SimError};

/// The camera rigs `bench` compares: none (the expert's depth only), one RGB camera, and
/// three (with recovery cameras at `base`'s yaw, or 30° without one), each with the depth.
pub fn rigs(base: CameraConfig) -> [(&'static str, Option<CameraConfig>); 3] {
    [
        ("expert depth only", None),
        ("1 RGB camera + depth", Some(CameraConfig { recovery_yaw_deg: None, ..base })),
        (
            "3 RGB cameras + depth",
            Some(CameraConfig { recovery_yaw_deg: Some(base.recovery_yaw_deg.unwrap_or(30.0)), ..base }),
        ),
    ]
}

fn check_seconds(seconds: f32) -> Result<(), SimError> {
    if !(seconds.is_finite() && seconds > 0.0 && seconds <= 86_400.0) {
        return Err(SimError::Config(format!("{seconds} simulated seconds: between 0 and a day, please")));
    }
    Ok(())
}

/// What [`bench_lockstep`] measured.
#[derive(Debug, Clone)]
pub struct LockstepBench {
    /// Frames stepped.
    pub frames: u64,
    /// Wall seconds.
    pub wall_s: f64,
    /// Camera rate, to turn frames into simulated seconds.
    pub camera_hz: u32,
    /// The renderer's adapter, if the rig has cameras.
    pub adapter: Option<String>,
}

impl LockstepBench {
    /// Simulated seconds per wall second.
    pub fn real_time(&self) -> f64 {
        self.frames as f64 / self.camera_hz as f64 / self.wall_s
    }

    /// Wall milliseconds a frame.
    pub fn ms_per_frame(&self) -> f64 {
        self.wall_s * 1e3 / self.frames.max(1) as f64
    }
}

/// Fly the expert in `room` from the test start (restarted when a flight ends) in one
/// [`Sim`] on this thread, `seconds` simulated seconds.
pub fn bench_lockstep(room: &Room, config: &SimConfig, seconds: f32) -> Result<LockstepBench, SimError> {
    check_seconds(seconds)?;
    let frames = ((seconds * config.camera_hz as f32) as u64).max(1);
    let mut sim = Sim::new(config.clone())?;
    let adapter = sim.renderer().map(|r| r.adapter().to_string());
    let mut done = 0u64;
    let t0 = Instant::now();
    let mut status = sim.reset(room.clone(), Start::TEST, 0)?.status;
    while done < frames {
        if status.is_over() {
            sim.reset(room.clone(), Start::TEST, done)?;
        }
        let c = sim.expert()?;
        status = sim.step(c)?.status;
        done += 1;
    }
    Ok(LockstepBench { frames: done, wall_s: t0.elapsed().as_secs_f64(), camera_hz: config.camera_hz, adapter })
}

/// What [`bench_batch`] measured.
#[derive(Debug, Clone, Copy)]
pub struct BatchBench {
    /// The batch's own split of the time.
    pub timings: BatchTimings,
    /// Wall seconds of the whole run.
    pub wall_s: f64,
    /// Camera rate, to turn frames into simulated seconds.
    pub camera_hz: u32,
}

impl BatchBench {
    /// Simulated seconds per wall second, over every environment.
    pub fn real_time(&self) -> f64 {
        self.timings.frames as f64 / self.camera_hz as f64 / self.wall_s
    }

    /// Wall seconds outside the batch's phases (the experts, the loop).
    pub fn rest_s(&self) -> f64 {
        let t = &self.timings;
        self.wall_s - t.physics_s - t.depth_s - t.render_s - t.readback_s
    }
}

/// Fly the expert in `envs` copies of `room` (each its own seed, restarted from the test
/// start when its flight ends) in one [`SimBatch`], `seconds` simulated seconds each.
pub fn bench_batch(room: &Room, config: &SimConfig, envs: usize, seconds: f32) -> Result<BatchBench, SimError> {
    check_seconds(seconds)?;
    let mut batch = SimBatch::new(config.clone(), envs)?;
    let frames = (seconds * config.camera_hz as f32).max(1.0) as u64 * envs as u64;
    let reset = |seed: u64| BatchCommand::Reset { room: room.clone(), start: Start::TEST, seed };
    let t0 = Instant::now();
    let mut flights = envs as u64;
    let mut obs = batch.step((0..envs as u64).map(reset).collect())?;
    while batch.timings().frames < frames {
        let mut commands = Vec::with_capacity(envs);
        for (k, o) in obs.iter().enumerate() {
            commands.push(if o.as_ref().is_none_or(|o| o.status.is_over()) {
                flights += 1;
                reset(flights)
            } else {
                BatchCommand::Control(batch.expert(k)?)
            });
        }
        obs = batch.step(commands)?;
    }
    Ok(BatchBench { timings: batch.timings(), wall_s: t0.elapsed().as_secs_f64(), camera_hz: config.camera_hz })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::room::RoomSet;

    #[test]
    fn the_lockstep_bench_steps_the_simulated_seconds_asked_for_and_refuses_others() {
        let room = RoomSet::Rc1.rooms().expect("rc1").swap_remove(9);
        let config = SimConfig { camera: None, ..SimConfig::default() };
        let b = bench_lockstep(&room, &config, 0.5).expect("bench");
        assert_eq!(b.frames, u64::from(config.camera_hz) / 2);
        assert!(b.adapter.is_none(), "no cameras, no renderer");
        assert!(b.real_time() > 0.0 && b.ms_per_frame() > 0.0);
        for bad in [0.0, -1.0, f32::NAN, f32::INFINITY] {
            let e = bench_lockstep(&room, &config, bad).expect_err("bad duration");
            assert!(e.to_string().contains("simulated seconds"), "{e}");
        }
        assert_eq!(rigs(CameraConfig::default())[2].1.and_then(|c| c.recovery_yaw_deg), Some(30.0));
    }
}
