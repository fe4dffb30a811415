//! `crossroom dataset depth DIR`: the expert's depth image at every recorded frame, as the
//! target of the end-to-end encoder's auxiliary depth loss (`crossroom train --depth-aux`).
//!
//! Per trajectory `depth-NNNN.safetensors` holds `depth` f32 [T, 24, 32]: planar depth in
//! metres, clipped at the depth camera's range ([`DepthConfig::default`], 4 m), taken from
//! the pose each frame was recorded at. The simulator ray-casts it, so no renderer runs.
//! Files are written atomically with the trajectory's sha256 in their metadata; a rerun
//! skips trajectories whose file holds the labels of the trajectory as it is now, and a
//! reader refuses a file made from another recording.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crossroom_sitl::camera::depth::{DepthCamera, DepthConfig};
use crossroom_sitl::room::resolve_room;
use crossroom_sitl::sim::SimConfig;
use crossroom_sitl::vehicle::Physics;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

use crossroom_train::net::DEPTH_PIXELS;

use crate::dataset::{DatasetError, Manifest, TrajectoryData, sha256_hex};

/// The metadata key holding the sha256 of the trajectory file a label file was made from.
const TRAJECTORY_SHA: &str = "trajectory_sha256";

/// Depth-label file name of trajectory file `traj`.
pub fn depth_file(traj: &str) -> String {
    traj.replace("traj-", "depth-")
}

fn corrupt(path: &Path, m: impl ToString) -> DatasetError {
    DatasetError::Corrupt { path: path.display().to_string(), message: m.to_string() }
}

fn io(path: &Path, source: std::io::Error) -> DatasetError {
    DatasetError::Io { path: path.display().to_string(), source }
}

/// What [`label_depth`] did.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct DepthReport {
    /// Trajectories labelled now.
    pub labelled: usize,
    /// Trajectories whose labels were already there.
    pub kept: usize,
    /// Frames in the data set.
    pub frames: usize,
}

impl std::fmt::Display for DepthReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "depth labels of {} frames: {} trajectories labelled, {} already were",
            self.frames, self.labelled, self.kept
        )
    }
}

/// Write the depth labels of every trajectory of the data set in `dir` on `workers`
/// threads; `progress(done_frames)` after each trajectory.
pub fn label_depth(dir: &Path, workers: usize, progress: &(dyn Fn(usize) + Sync)) -> Result<DepthReport, DatasetError> {
    let m = Manifest::verify(dir)?;
    crossroom_io::remove_stale_temporaries(dir, crossroom_io::STALE_TEMPORARY).map_err(|e| io(dir, e))?;
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let labelled = AtomicUsize::new(0);
    let errors: Mutex<Vec<DatasetError>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            s.spawn(|| {
                while let Some(e) = m.trajectories.get(next.fetch_add(1, Ordering::Relaxed)) {
                    let r = label_one(dir, &e.file, &e.room, m.spec.seed);
                    match r {
                        Ok(true) => _ = labelled.fetch_add(1, Ordering::Relaxed),
                        Ok(false) => {}
                        Err(err) => {
                            if let Ok(mut v) = errors.lock() {
                                v.push(err);
                            }
                            return;
                        }
                    }
                    progress(done.fetch_add(e.frames, Ordering::Relaxed) + e.frames);
                }
            });
        }
    });
    if let Some(e) = errors.into_inner().ok().and_then(|mut v| v.pop()) {
        return Err(e);
    }
    let labelled = labelled.into_inner();
    Ok(DepthReport { labelled, kept: m.trajectories.len() - labelled, frames: m.frames })
}

/// [`label_depth`] on every core with a progress bar.
pub fn label_depth_with_progress(dir: &Path, workers: usize) -> Result<DepthReport, DatasetError> {
    let m = Manifest::verify(dir)?;
    let bar = crate::progress::bar(m.frames, "frames");
    let r = label_depth(dir, workers, &|d| bar.set_position(d as u64));
    bar.finish_and_clear();
    r
}

/// Label one trajectory; `false` if its file was already there and current.
fn label_one(dir: &Path, traj_file: &str, room_id: &str, seed: u64) -> Result<bool, DatasetError> {
    let traj_path = dir.join(traj_file);
    let traj_bytes = std::fs::read(&traj_path).map_err(|e| io(&traj_path, e))?;
    let sha = sha256_hex(&traj_bytes);
    let out = dir.join(depth_file(traj_file));
    if out.exists() && std::fs::read(&out).ok().is_some_and(|b| made_from(&b) == Some(sha.clone())) {
        return Ok(false);
    }
    let t = TrajectoryData::load(&traj_path)?;
    let room = resolve_room(room_id, seed).map_err(|e| corrupt(&traj_path, e))?;
    let cfg = SimConfig::default();
    // The room's static geometry is all the rays meet; the vehicle's own state is unused.
    let physics = Physics::new(&room, cfg.vehicle, cfg.physics_hz as f32, [0.0, room.start_y, 1.0], 0.0);
    let camera = DepthCamera::new(DepthConfig::default());
    let mut depth = Vec::with_capacity(t.len() * DEPTH_PIXELS);
    for p in &t.pose {
        let (eye, rot) = crate::features::camera_pose(p);
        depth.extend(camera.capture(&physics, eye, &rot).data);
    }
    if depth.len() != t.len() * DEPTH_PIXELS {
        return Err(corrupt(&traj_path, "the depth camera is not 32 × 24"));
    }
    crossroom_io::write_atomic(&out, &depth_labels_to_bytes(&depth, &sha, &out)?)?;
    Ok(true)
}

/// A depth-label file holding `depth` (`[T][768]` in metres) made from the trajectory whose
/// file has sha256 `trajectory_sha256` (`path` names it in errors).
pub fn depth_labels_to_bytes(depth: &[f32], trajectory_sha256: &str, path: &Path) -> Result<Vec<u8>, DatasetError> {
    if !depth.len().is_multiple_of(DEPTH_PIXELS) {
        return Err(corrupt(path, format!("{} depth values are not whole 32 × 24 images", depth.len())));
    }
    let bytes: Vec<u8> = depth.iter().flat_map(|v| v.to_le_bytes()).collect();
    let view =
        TensorView::new(Dtype::F32, vec![depth.len() / DEPTH_PIXELS, 24, 32], &bytes).map_err(|e| corrupt(path, e))?;
    let meta = HashMap::from([(TRAJECTORY_SHA.to_string(), trajectory_sha256.to_string())]);
    safetensors::serialize([("depth".to_string(), view)], Some(meta)).map_err(|e| corrupt(path, e))
}

/// The trajectory sha256 a label file says it was made from.
fn made_from(bytes: &[u8]) -> Option<String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata().as_ref()?.get(TRAJECTORY_SHA).cloned()
}

/// The depth labels of trajectory `traj_file` of `dir`, `[T][768]` row-major in metres,
/// checked against the trajectory file they must have been made from.
pub fn load_depth_labels(dir: &Path, traj_file: &str) -> Result<Vec<f32>, DatasetError> {
    let path = dir.join(depth_file(traj_file));
    let bytes = std::fs::read(&path).map_err(|_| {
        corrupt(
            &path,
            format!("missing: run `crossroom dataset depth {}` first (the --depth-aux targets)", dir.display()),
        )
    })?;
    let traj_path = dir.join(traj_file);
    let traj_bytes = std::fs::read(&traj_path).map_err(|e| io(&traj_path, e))?;
    depth_labels_from_bytes(&bytes, &sha256_hex(&traj_bytes), &path).map_err(|e| match e {
        DatasetError::Corrupt { path, message } if message.contains("another recording") => DatasetError::Corrupt {
            path,
            message: format!("{message}: run `crossroom dataset depth {}` again", dir.display()),
        },
        e => e,
    })
}

/// Parse a depth-label file's `bytes` (read from `path`, named in errors), made from the
/// trajectory whose file has sha256 `trajectory_sha256`: `[T][768]` depths in metres, each
/// finite and in [0, range].
pub fn depth_labels_from_bytes(bytes: &[u8], trajectory_sha256: &str, path: &Path) -> Result<Vec<f32>, DatasetError> {
    if made_from(bytes).as_deref() != Some(trajectory_sha256) {
        return Err(corrupt(path, "was made from another recording of its trajectory"));
    }
    let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(path, e))?;
    let (shape, depth) = crate::sequences::f32s(&st, "depth", path)?;
    if shape.len() != 3 || shape[1..] != [24, 32] {
        return Err(corrupt(path, format!("`depth` is {shape:?}, not [T, 24, 32]")));
    }
    let range = DepthConfig::default().range;
    if let Some(d) = depth.iter().find(|d| !(0.0..=range).contains(*d)) {
        return Err(corrupt(path, format!("`depth` holds {d}, outside [0, {range}] m")));
    }
    Ok(depth)
}
