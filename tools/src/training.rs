//! From recorded data sets to training sequences: `crossroom train` reads the features that
//! `crossroom features` wrote (backbone features or the clean depth image) and the expert's
//! labels, one [`Sequence`] per trajectory and, with recovery cameras, one per recovery view.

use std::path::Path;

use crossroom_firmware::policy::CONTROLS;
use crossroom_train::{Sequence, SequenceSet};
use safetensors::{Dtype, SafeTensors};

use crate::dataset::{DatasetError, Manifest, TrajectoryData};
use crate::features::feature_file;

/// What the network sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    /// MobileNetV2 pooled features (1280).
    Features,
    /// The expert's clean depth image, 32 × 24 (768), as in the paper's depth networks.
    Depth,
}

impl std::str::FromStr for InputKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "features" => Ok(InputKind::Features),
            "depth" => Ok(InputKind::Depth),
            _ => Err(format!("unknown input `{s}` (expected features or depth)")),
        }
    }
}

impl std::fmt::Display for InputKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InputKind::Features => "features",
            InputKind::Depth => "depth",
        })
    }
}

fn corrupt(path: &Path, m: impl ToString) -> DatasetError {
    DatasetError::Corrupt { path: path.display().to_string(), message: m.to_string() }
}

fn f32s(st: &SafeTensors<'_>, name: &str, path: &Path) -> Result<(Vec<usize>, Vec<f32>), DatasetError> {
    let v = st.tensor(name).map_err(|e| corrupt(path, format!("{name}: {e}")))?;
    if v.dtype() != Dtype::F32 {
        return Err(corrupt(path, format!("{name}: expected f32, got {:?}", v.dtype())));
    }
    let data = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((v.shape().to_vec(), data))
}

/// Load a data set's features and labels. `recovery` adds the left/right recovery views
/// (which `crossroom features --recovery` must have rendered); `source_offset` numbers
/// trajectories so that several data sets (DAgger) keep distinct sources.
pub fn load_sequences(
    dir: &Path,
    input: InputKind,
    recovery: bool,
    source_offset: usize,
) -> Result<SequenceSet, DatasetError> {
    let m = Manifest::verify(dir)?;
    let mut set = SequenceSet { dim: 0, seqs: Vec::new() };
    for (i, e) in m.trajectories.iter().enumerate() {
        let traj = TrajectoryData::load(&dir.join(&e.file))?;
        let fp = dir.join(feature_file(&e.file));
        let bytes = std::fs::read(&fp).map_err(|_| {
            corrupt(&fp, "missing: run `crossroom features` on the data set first (with --recovery for recovery views)")
        })?;
        let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(&fp, e))?;
        let views: &[(&str, bool)] = match (input, recovery) {
            (InputKind::Features, false) => &[("center", false)],
            (InputKind::Features, true) => &[("center", false), ("left", true), ("right", true)],
            (InputKind::Depth, _) => &[("depth", false)],
        };
        if input == InputKind::Depth && recovery {
            return Err(corrupt(&fp, "recovery views have no depth image: train depth networks without --recovery"));
        }
        for &(name, is_recovery) in views {
            let (shape, x) = f32s(&st, name, &fp).map_err(|e| match e {
                DatasetError::Corrupt { path, message } if is_recovery => DatasetError::Corrupt {
                    path,
                    message: format!("{message} (featurise with `crossroom features --recovery`)"),
                },
                e => e,
            })?;
            let frames = shape.first().copied().unwrap_or(0);
            let dim: usize = shape.iter().skip(1).product();
            if frames == 0 || frames > traj.len() {
                return Err(corrupt(&fp, format!("{name} has {frames} frames, the trajectory {}", traj.len())));
            }
            if set.dim != 0 && set.dim != dim {
                return Err(corrupt(&fp, format!("{name} has {dim} features per frame, earlier files {}", set.dim)));
            }
            set.dim = dim;
            let labels = match name {
                "left" => &traj.recovery_left,
                "right" => &traj.recovery_right,
                _ => &traj.control,
            };
            let y: Vec<f32> = labels[..frames].iter().flat_map(|r| r.iter().copied()).collect();
            debug_assert_eq!(y.len(), frames * CONTROLS);
            set.seqs.push(Sequence { x, y, source: source_offset + i });
        }
    }
    Ok(set)
}
