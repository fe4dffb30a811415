//! DAgger's data: the student's flights with the expert's annotation of every frame, written
//! as an ordinary data set (the student's poses, the expert's controls as labels, recovery
//! labels from them) so `crossroom features` and `crossroom train` take it like any other.

use std::path::Path;

use crossroom_sitl::room::Start;
use crossroom_sitl::sim::SimConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{DatasetError, Entry, Manifest, TrajectoryData, sha256_hex, write_atomic};
use crate::eval::FlightEval;
use crate::record::{DatasetSpec, file_name, outcome_name, recovery_turn};

/// A start as RC2 draws them: x ∈ [-0.5, 0.5], z ∈ [1, 2], facing the goal.
pub fn random_start(rng: &mut ChaCha8Rng) -> Start {
    Start { x: rng.random_range(-0.5..=0.5), z: rng.random_range(1.0..=2.0), yaw_offset: 0.0 }
}

/// Seeded RC2-style starts, one per room.
pub fn random_starts(n: usize, seed: u64) -> Vec<Start> {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0xda66e);
    (0..n).map(|_| random_start(&mut rng)).collect()
}

/// Write `flights` (student flights annotated by the expert) into `dir` as a data set.
/// `flights[i]` was flown from `starts[i]`; the spec recorded names the rooms and starts.
pub fn write_annotated(dir: &Path, flights: &[FlightEval], starts: &[Start]) -> Result<Manifest, DatasetError> {
    std::fs::create_dir_all(dir).map_err(|source| DatasetError::Io { path: dir.display().to_string(), source })?;
    let spec = DatasetSpec {
        set: None,
        rooms: flights.iter().map(|f| f.room.clone()).collect(),
        starts: starts.iter().map(|s| [s.x, s.z]).collect(),
        ..DatasetSpec::set("rc2", 0)
    };
    let spec_json = serde_json::to_value(&spec)
        .map_err(|e| DatasetError::Manifest { path: "spec".into(), message: e.to_string() })?;
    let spec_hash = sha256_hex(spec_json.to_string().as_bytes());
    let turn = recovery_turn(&spec, SimConfig::default().vehicle.max_yaw_rate);
    let mut entries = Vec::new();
    for (i, (f, start)) in flights.iter().zip(starts).enumerate() {
        let mut d = TrajectoryData::default();
        // Frames the expert annotated (the last row, the end of the flight, has none).
        for (row, label) in f.trajectory.rows.iter().zip(&f.expert) {
            d.push(row, *label, turn);
        }
        d.metadata.insert("room".into(), f.room.clone());
        d.metadata.insert("start".into(), format!("{},{},0", start.x, start.z));
        d.metadata.insert("source".into(), "dagger: student flight, expert labels".into());
        d.metadata.insert("spec_hash".into(), spec_hash.clone());
        let bytes = d.to_bytes()?;
        let file = file_name(i);
        write_atomic(&dir.join(&file), &bytes)?;
        entries.push(Entry {
            file,
            room: f.room.clone(),
            start: [start.x, start.z, 0.0],
            seed: 0,
            frames: d.len(),
            // The flight's end, not its last annotated frame's: the frame that crossed or
            // crashed ends the flight unannotated.
            outcome: outcome_name(f.outcome()).into(),
            sha256: sha256_hex(&bytes),
        });
    }
    Manifest::write(dir, spec_json, spec_hash, entries)
}
