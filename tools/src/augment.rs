//! Appearance augmentation: the same flights, seen under other looks.
//!
//! RC2's rooms differ in lighting and textures as well as in obstacle order, and five
//! training rooms show the networks only five looks. `crossroom dataset looks` copies every
//! trajectory of a data set `K` times into a new data set whose room ids carry an appearance
//! suffix (`rc2:3+look12`, see [`crossroom_sitl::room::Room::relook`]): the poses and the
//! expert's labels are unchanged (they depend on the geometry and the pose, not on the
//! textures), and `crossroom features` renders them under the new look. No new room is
//! flown, so the unknown rooms stay unknown.

use std::path::Path;

use crossroom_firmware::policy::mirror_control;
use crossroom_sitl::room::{LOOK_SUFFIX, MIRROR_SUFFIX, resolve_room};

use crate::dataset::{DatasetError, Entry, Manifest, TrajectoryData, sha256_hex};
use crate::record::{DatasetSpec, Looks, file_name};

/// The look of copy `copy` of trajectory `index` in a data set augmented with `looks`
/// looks per trajectory and seed `seed`: distinct for every copy of every trajectory.
pub fn look_of(seed: u64, index: usize, looks: usize, copy: usize) -> u64 {
    seed.wrapping_mul(1_000_003).wrapping_add((index * looks + copy) as u64)
}

/// Write into `dst` `looks` copies of every trajectory of the data set in `src`, each
/// under a new look (seeded by `seed`). Trajectory files are written atomically and the
/// manifest last, so an interrupted run leaves no data set that claims missing files; a
/// rerun rewrites the same bytes.
pub fn add_looks(src: &Path, dst: &Path, looks: usize, seed: u64) -> Result<Manifest, DatasetError> {
    add_copies(src, dst, looks, seed, false)
}

/// `t` reflected across x = 0 (see [`crossroom_sitl::room::Room::mirror`]): x, roll and the
/// heading (measured from +x) reflected; lateral velocity, roll and yaw rates negated; the
/// left and right recovery cameras swap their (reflected) labels.
pub fn mirrored(t: &TrajectoryData) -> TrajectoryData {
    let pose = |p: &[f32; 6]| [-p[0], p[1], p[2], -p[3], p[4], std::f32::consts::PI - p[5]];
    let control = |c: &[f32; 6]| mirror_control(*c);
    let mut metadata = t.metadata.clone();
    metadata.insert("mirrored".into(), "true".into());
    TrajectoryData {
        pose: t.pose.iter().map(pose).collect(),
        control: t.control.iter().map(control).collect(),
        recovery_left: t.recovery_right.iter().map(control).collect(),
        recovery_right: t.recovery_left.iter().map(control).collect(),
        flags: t.flags.clone(),
        metadata,
    }
}

/// [`add_looks`], with every copy also reflected across x = 0 when `mirror`
/// (`rc2:3+mirror+look12`, flights by [`mirrored`]): the wall's opening changes side, so
/// the copies add geometry that the recorded rooms do not have.
pub fn add_copies(src: &Path, dst: &Path, looks: usize, seed: u64, mirror: bool) -> Result<Manifest, DatasetError> {
    if looks == 0 {
        return Err(DatasetError::Manifest {
            path: dst.display().to_string(),
            message: "--looks must be at least 1".into(),
        });
    }
    let m = Manifest::verify(src)?;
    let suffix = if mirror { MIRROR_SUFFIX } else { "" };
    std::fs::create_dir_all(dst).map_err(|source| DatasetError::Io { path: dst.display().to_string(), source })?;
    let mut spec: DatasetSpec = m.spec.clone();
    let mut entries = Vec::with_capacity(m.trajectories.len() * looks);
    let mut rooms = Vec::with_capacity(m.trajectories.len() * looks);
    for (i, e) in m.trajectories.iter().enumerate() {
        if e.room.contains(LOOK_SUFFIX) || e.room.contains(MIRROR_SUFFIX) {
            return Err(DatasetError::Corrupt {
                path: src.join(&e.file).display().to_string(),
                message: format!("room `{}` already has a look or a mirror: augment the original data set", e.room),
            });
        }
        let from = src.join(&e.file);
        let mut bytes =
            std::fs::read(&from).map_err(|source| DatasetError::Io { path: from.display().to_string(), source })?;
        if mirror {
            bytes = mirrored(&TrajectoryData::from_bytes(&bytes, &from)?).to_bytes()?;
        }
        // Every copy holds the same bytes: one checksum serves them all.
        let sha256 = sha256_hex(&bytes);
        for k in 0..looks {
            let room = format!("{}{suffix}{LOOK_SUFFIX}{}", e.room, look_of(seed, i, looks, k));
            // Refuse now what `crossroom features` would refuse later.
            resolve_room(&room, 0)
                .map_err(|err| DatasetError::Corrupt { path: from.display().to_string(), message: err.to_string() })?;
            let file = file_name(entries.len());
            crossroom_io::write_atomic(&dst.join(&file), &bytes)?;
            rooms.push(room.clone());
            // A reflected flight starts from the reflected start.
            let start = if mirror { [-e.start[0], e.start[1], -e.start[2]] } else { e.start };
            entries.push(Entry { file, room, start, sha256: sha256.clone(), ..e.clone() });
        }
    }
    spec.rooms = rooms;
    spec.looks = Some(Looks { source: src.display().to_string(), per_trajectory: looks, seed, mirror });
    let spec_hash = spec.hash();
    Manifest::write(dst, spec, spec_hash, entries)
}
