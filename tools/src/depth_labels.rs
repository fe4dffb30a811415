//! `crossroom dataset depth DIR`: the expert's depth image at every recorded frame, as the
//! target of the end-to-end encoder's auxiliary depth loss (`crossroom train --depth-aux`).
//!
//! Per trajectory `depth-NNNN.safetensors` holds `depth` f32 [T, 24, 32]: planar depth in
//! metres, clipped at the depth camera's range ([`DepthConfig::default`], 4 m), taken from
//! the pose each frame was recorded at. The simulator ray-casts it, so no renderer runs.
//! Files are written atomically with the trajectory's sha256 (the manifest's) in their
//! metadata; a rerun skips trajectories whose file holds valid labels of the trajectory as
//! it is now, and a reader refuses a file made from another recording.

use std::collections::HashMap;
use std::path::Path;
use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

use crossroom_firmware::policy::input::DEPTH_IMAGE;
use crossroom_sitl::camera::depth::{DepthCamera, DepthConfig};
use crossroom_sitl::room::resolve_room;
use crossroom_sitl::sim::SimConfig;
use crossroom_sitl::vehicle::Physics;
use safetensors::SafeTensors;
use safetensors::tensor::{Dtype, TensorView};

use crossroom_train::net::DEPTH_PIXELS;

use crate::dataset::{DatasetError, Entry, Manifest, TrajectoryData};

/// The metadata key holding the sha256 of the trajectory file a label file was made from.
const TRAJECTORY_SHA: &str = "trajectory_sha256";

/// Depth-label file name of trajectory file `traj`: `traj-NNNN…` → `depth-NNNN…`, any other
/// name `depth-` + the name (never the trajectory's own name).
pub fn depth_file(traj: &str) -> String {
    format!("depth-{}", traj.strip_prefix("traj-").unwrap_or(traj))
}

fn labels_err(path: &Path, m: impl ToString) -> DatasetError {
    DatasetError::DepthLabels { path: path.display().to_string(), message: m.to_string() }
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
    label_verified(dir, &m, workers, progress)
}

fn label_verified(
    dir: &Path,
    m: &Manifest,
    workers: usize,
    progress: &(dyn Fn(usize) + Sync),
) -> Result<DepthReport, DatasetError> {
    crossroom_io::remove_stale_temporaries(dir, crossroom_io::STALE_TEMPORARY)
        .map_err(|source| DatasetError::Io { path: dir.display().to_string(), source })?;
    let next = AtomicUsize::new(0);
    let done = AtomicUsize::new(0);
    let labelled = AtomicUsize::new(0);
    let errors: Mutex<Vec<DatasetError>> = Mutex::new(Vec::new());
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            s.spawn(|| {
                while let Some(e) = m.trajectories.get(next.fetch_add(1, Ordering::Relaxed)) {
                    match label_one(dir, e, m.spec.seed) {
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

/// [`label_depth`] with a progress bar.
pub fn label_depth_with_progress(dir: &Path, workers: usize) -> Result<DepthReport, DatasetError> {
    let m = Manifest::verify(dir)?;
    let bar = crate::progress::bar(m.frames, "frames");
    let r = label_verified(dir, &m, workers, &|d| bar.set_position(d as u64));
    bar.finish_and_clear();
    r
}

/// Label one trajectory (its manifest entry, verified); `false` if its file was already
/// there, valid and made from this recording.
fn label_one(dir: &Path, e: &Entry, seed: u64) -> Result<bool, DatasetError> {
    let out = dir.join(depth_file(&e.file));
    if std::fs::read(&out).is_ok_and(|b| depth_labels_from_bytes(&b, &e.sha256, &out).is_ok()) {
        return Ok(false);
    }
    let traj_path = dir.join(&e.file);
    let t = TrajectoryData::load(&traj_path)?;
    let room = resolve_room(&e.room, seed)
        .map_err(|err| DatasetError::Features { what: format!("room {}", e.room), message: err.to_string() })?;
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
        return Err(labels_err(&out, "the depth camera's image is not the 32 × 24 a label holds"));
    }
    crossroom_io::write_atomic(&out, &depth_labels_to_bytes(&depth, &e.sha256, &out)?)?;
    Ok(true)
}

/// A depth-label file holding `depth` (`[T][768]` in metres) made from the trajectory whose
/// file has sha256 `trajectory_sha256` (`path` names it in errors).
pub fn depth_labels_to_bytes(depth: &[f32], trajectory_sha256: &str, path: &Path) -> Result<Vec<u8>, DatasetError> {
    if !depth.len().is_multiple_of(DEPTH_PIXELS) {
        return Err(labels_err(path, format!("{} depth values are not whole 32 × 24 images", depth.len())));
    }
    let bytes: Vec<u8> = depth.iter().flat_map(|v| v.to_le_bytes()).collect();
    let shape = vec![depth.len() / DEPTH_PIXELS, DEPTH_IMAGE.1, DEPTH_IMAGE.0];
    let view = TensorView::new(Dtype::F32, shape, &bytes).map_err(|e| labels_err(path, e))?;
    let meta = HashMap::from([(TRAJECTORY_SHA.to_string(), trajectory_sha256.to_string())]);
    safetensors::serialize([("depth".to_string(), view)], Some(meta)).map_err(|e| labels_err(path, e))
}

/// The trajectory sha256 a label file says it was made from.
fn made_from(bytes: &[u8]) -> Option<String> {
    let (_, meta) = SafeTensors::read_metadata(bytes).ok()?;
    meta.metadata().as_ref()?.get(TRAJECTORY_SHA).cloned()
}

/// The depth labels of the trajectory of manifest entry `e` (verified) of `dir`, `[T][768]`
/// row-major in metres, checked against the recording they must have been made from.
pub fn load_depth_labels(dir: &Path, e: &Entry) -> Result<Vec<f32>, DatasetError> {
    let path = dir.join(depth_file(&e.file));
    let again = format!("run `crossroom dataset depth {}`", dir.display());
    let bytes = std::fs::read(&path).map_err(|err| match err.kind() {
        std::io::ErrorKind::NotFound => labels_err(&path, format!("missing: {again} first (the --depth-aux targets)")),
        _ => DatasetError::Io { path: path.display().to_string(), source: err },
    })?;
    match depth_labels_from_bytes(&bytes, &e.sha256, &path) {
        Err(DatasetError::DepthLabels { path, message }) => {
            Err(DatasetError::DepthLabels { path, message: format!("{message}; {again} again") })
        }
        r => r,
    }
}

/// [`load_depth_labels`], checked to hold one image per frame of the trajectory, which has
/// `frames` frames.
pub fn load_depth_images(dir: &Path, e: &Entry, frames: usize) -> Result<Vec<f32>, DatasetError> {
    let all = load_depth_labels(dir, e)?;
    if all.len() != frames * DEPTH_PIXELS {
        return Err(labels_err(
            &dir.join(depth_file(&e.file)),
            format!(
                "{} depth images for {frames} frames: run `crossroom dataset depth {}` again",
                all.len() / DEPTH_PIXELS,
                dir.display()
            ),
        ));
    }
    Ok(all)
}

/// Parse a depth-label file's `bytes` (read from `path`, named in errors), made from the
/// trajectory whose file has sha256 `trajectory_sha256`: `[T][768]` depths in metres, each
/// in [0, range].
pub fn depth_labels_from_bytes(bytes: &[u8], trajectory_sha256: &str, path: &Path) -> Result<Vec<f32>, DatasetError> {
    let st = SafeTensors::deserialize(bytes).map_err(|e| labels_err(path, format!("not a safetensors file: {e}")))?;
    match made_from(bytes) {
        Some(sha) if sha == trajectory_sha256 => {}
        Some(_) => return Err(labels_err(path, "made from another recording of its trajectory")),
        None => return Err(labels_err(path, format!("no `{TRAJECTORY_SHA}` in its metadata"))),
    }
    let v = st.tensor("depth").map_err(|e| labels_err(path, format!("`depth`: {e}")))?;
    let (h, w) = (DEPTH_IMAGE.1, DEPTH_IMAGE.0);
    if v.dtype() != Dtype::F32 || v.shape().len() != 3 || v.shape()[1..] != [h, w] {
        return Err(labels_err(path, format!("`depth` is {:?} {:?}, not f32 [T, {h}, {w}]", v.dtype(), v.shape())));
    }
    let depth: Vec<f32> = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    let range = DepthConfig::default().range;
    if let Some(d) = depth.iter().find(|d| !(0.0..=range).contains(*d)) {
        return Err(labels_err(path, format!("`depth` holds {d}, outside [0, {range}] m")));
    }
    Ok(depth)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn label_files_are_named_after_their_trajectory_and_never_take_its_name() {
        assert_eq!(depth_file("traj-0007.safetensors"), "depth-0007.safetensors");
        assert_eq!(depth_file("run.safetensors"), "depth-run.safetensors");
    }

    /// The trainer scales depths by its own copy of the camera's range and image size.
    #[test]
    fn the_trainers_depth_constants_are_the_depth_cameras() {
        let c = DepthConfig::default();
        assert_eq!(crossroom_train::net::DEPTH_RANGE_M, c.range);
        assert_eq!((c.width as usize, c.height as usize), DEPTH_IMAGE);
        assert_eq!(DEPTH_PIXELS, DEPTH_IMAGE.0 * DEPTH_IMAGE.1);
    }
}
