//! `dataset_files`: a recorded data set's manifest (JSON), trajectory files and depth-label
//! files (safetensors), raw and edited from valid ones.
//!
//! Checked: no panic; a manifest that parses names only files inside the data set; a
//! trajectory that parses has as many rows of every tensor as flags, and writes back to
//! bytes that parse to the same trajectory; depth labels that parse are whole 32 × 24
//! images of depths in the camera's range.

use std::collections::BTreeMap;
use std::path::Path;

use arbitrary::{Arbitrary, Unstructured};
use crossroom_tools::dataset::{Entry, FORMAT, Manifest, TrajectoryData};
use crossroom_tools::depth_labels::{depth_labels_from_bytes, depth_labels_to_bytes};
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
    /// A depth-label file.
    DepthLabels(Vec<u8>),
    /// A valid depth-label file of this many frames of one depth, then byte edits.
    EditedDepth {
        frames: u8,
        depth: f32,
        edits: Vec<(u16, u8)>,
    },
}

/// The trajectory checksum the depth-label inputs are checked against.
const TRAJECTORY_SHA: &str = "ab";

fn check_depth_labels(bytes: &[u8]) {
    let Ok(d) = depth_labels_from_bytes(bytes, TRAJECTORY_SHA, Path::new("fuzz.safetensors")) else { return };
    assert!(d.len().is_multiple_of(32 * 24), "whole images");
    assert!(d.iter().all(|v| (0.0..=4.0).contains(v)), "depths in range");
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
        Input::DepthLabels(bytes) => check_depth_labels(&bytes),
        Input::EditedDepth { frames, depth, edits } => {
            let values = vec![depth; frames as usize * 32 * 24];
            let Ok(mut bytes) = depth_labels_to_bytes(&values, TRAJECTORY_SHA, Path::new("fuzz.safetensors")) else {
                return;
            };
            for (at, v) in edits {
                let i = at as usize % bytes.len();
                bytes[i] = v;
            }
            check_depth_labels(&bytes);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A written depth-label file parses back, and one made from another trajectory does not.
    #[test]
    fn written_depth_labels_parse_back_for_their_trajectory_only() {
        let values: Vec<f32> = (0..2 * 32 * 24).map(|k| (k % 40) as f32 / 10.0).collect();
        let p = Path::new("d.safetensors");
        let bytes = depth_labels_to_bytes(&values, TRAJECTORY_SHA, p).expect("write");
        assert_eq!(depth_labels_from_bytes(&bytes, TRAJECTORY_SHA, p).expect("read"), values);
        assert!(depth_labels_from_bytes(&bytes, "cd", p).is_err());
        let far = depth_labels_to_bytes(&[9.0; 32 * 24], TRAJECTORY_SHA, p).expect("write");
        assert!(depth_labels_from_bytes(&far, TRAJECTORY_SHA, p).is_err(), "beyond the range");
        assert!(depth_labels_to_bytes(&[1.0; 5], TRAJECTORY_SHA, p).is_err(), "not whole images");
    }

    /// The built manifest is one the reader takes, so only the file names decide.
    #[test]
    fn a_built_manifest_parses_and_a_path_in_it_is_refused() {
        let ok = manifest_with(&["t0.safetensors".into()]);
        Manifest::from_json(&ok, Path::new("m.json")).expect("a built manifest parses");
        let bad = manifest_with(&["../../etc/passwd".into()]);
        assert!(Manifest::from_json(&bad, Path::new("m.json")).is_err());
    }
}
