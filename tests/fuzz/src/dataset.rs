//! `dataset_files`: a recorded data set's manifest (JSON) and trajectory files (safetensors),
//! raw and edited from valid ones.
//!
//! Checked: no panic; a manifest that parses names only files inside the data set; a
//! trajectory that parses has as many rows of every tensor as flags, and writes back to
//! bytes that parse to the same trajectory.

use std::collections::BTreeMap;
use std::path::Path;

use arbitrary::{Arbitrary, Unstructured};
use crossroom_tools::dataset::{Entry, FORMAT, Manifest, TrajectoryData};
use crossroom_tools::record::DatasetSpec;

#[derive(Debug, Arbitrary)]
enum Input {
    Manifest(String),
    /// A manifest with these file names (the rest valid).
    ManifestFiles(Vec<String>),
    Trajectory(Vec<u8>),
    /// A valid trajectory of these rows and metadata, then byte edits.
    Edited {
        rows: Vec<([f32; 6], u8)>,
        metadata: Vec<(String, String)>,
        edits: Vec<(u16, u8)>,
    },
}

/// A manifest holding `files` (the rest as `crossroom record` writes it).
fn manifest_with(files: &[String]) -> String {
    let m = Manifest {
        format: FORMAT.into(),
        spec: serde_json::from_str::<DatasetSpec>("{}").expect("a spec of defaults"),
        spec_hash: "00".into(),
        versions: BTreeMap::new(),
        trajectories: files
            .iter()
            .map(|f| Entry {
                file: f.clone(),
                room: "rc1:0".into(),
                start: [0.0; 3],
                seed: 0,
                frames: 1,
                outcome: "success".into(),
                sha256: "00".into(),
            })
            .collect(),
        frames: files.len(),
    };
    serde_json::to_string(&m).expect("a manifest serialises")
}

fn check_manifest(text: &str) {
    let dir = Path::new("/data/set");
    if let Ok(m) = Manifest::from_json(text, &dir.join("manifest.json")) {
        for e in &m.trajectories {
            let p = dir.join(&e.file);
            assert_eq!(p.parent(), Some(dir), "`{}` stays inside the data set", e.file);
            assert!(p.components().count() == dir.components().count() + 1, "`{}` is one plain name", e.file);
        }
    }
}

fn check_trajectory(bytes: &[u8]) {
    let Ok(t) = TrajectoryData::from_bytes(bytes, Path::new("fuzz.safetensors")) else { return };
    let n = t.len();
    for rows in [&t.pose, &t.control, &t.recovery_left, &t.recovery_right] {
        assert_eq!(rows.len(), n, "every tensor has a row per flag");
    }
    let again = t.to_bytes().expect("a parsed trajectory serialises");
    let back = TrajectoryData::from_bytes(&again, Path::new("again.safetensors")).expect("and parses back");
    assert_eq!(back.to_bytes().expect("serialise"), again, "a trajectory round-trips");
}

/// The target.
pub fn run(data: &[u8]) {
    let Ok(input) = Input::arbitrary_take_rest(Unstructured::new(data)) else { return };
    match input {
        Input::Manifest(text) => check_manifest(&text),
        Input::ManifestFiles(files) => check_manifest(&manifest_with(&files)),
        Input::Trajectory(bytes) => check_trajectory(&bytes),
        Input::Edited { rows, metadata, edits } => {
            let t = TrajectoryData {
                pose: rows.iter().map(|r| r.0).collect(),
                control: rows.iter().map(|r| r.0.map(|v| -v)).collect(),
                recovery_left: rows.iter().map(|r| r.0).collect(),
                recovery_right: rows.iter().map(|r| r.0).collect(),
                flags: rows.iter().map(|r| r.1).collect(),
                metadata: metadata.into_iter().collect::<BTreeMap<_, _>>(),
            };
            let Ok(mut bytes) = t.to_bytes() else { return };
            for (at, v) in edits {
                let i = at as usize % bytes.len();
                bytes[i] = v;
            }
            check_trajectory(&bytes);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The built manifest is one the reader takes, so only the file names decide.
    #[test]
    fn a_built_manifest_parses_and_a_path_in_it_is_refused() {
        let ok = manifest_with(&["t0.safetensors".into()]);
        Manifest::from_json(&ok, Path::new("m.json")).expect("a built manifest parses");
        let bad = manifest_with(&["../../etc/passwd".into()]);
        assert!(Manifest::from_json(&bad, Path::new("m.json")).is_err());
    }
}
