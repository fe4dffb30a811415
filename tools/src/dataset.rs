//! The data-set format: a directory with `manifest.json` and one safetensors file per
//! trajectory (readable by Python's `safetensors` too). Every file is written through
//! [`crossroom_io::write_atomic`], so an interrupted run never leaves a partial file under
//! a final name.
//!
//! Per trajectory (`traj-NNNN.safetensors`), T frames:
//! * `pose` f32 [T, 6]: x, y, z, roll, pitch, yaw (world frame, metres and radians);
//! * `control` f32 [T, 6]: the expert's 6-d control (vx, vy, vz, roll, pitch, yaw rates);
//! * `recovery_left`, `recovery_right` f32 [T, 6]: labels of the recovery cameras (the
//!   expert's control with a yaw rate that turns back to the heading in `recovery_s`);
//! * `flags` u8 [T]: bit 0 collision, bit 1 success.
//!
//! The safetensors metadata key `crossroom` holds JSON with the room, start, seed and spec hash.

use std::collections::{BTreeMap, HashMap};
use std::path::{Path, PathBuf};

use safetensors::tensor::{Dtype, SafeTensors, TensorView};
use serde::{Deserialize, Serialize};
use sha2::{Digest, Sha256};

use crate::record::DatasetSpec;

/// Format name in manifests.
pub const FORMAT: &str = "crossroom-dataset/1";

/// Data-set errors; each names the file or field at fault.
#[derive(Debug, thiserror::Error)]
pub enum DatasetError {
    /// I/O.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: String,
        /// Why.
        source: std::io::Error,
    },
    /// A trajectory file does not parse (truncated or not safetensors).
    #[error("{path}: not a valid trajectory file: {message}")]
    Corrupt {
        /// The file.
        path: String,
        /// Why.
        message: String,
    },
    /// The manifest is missing or invalid.
    #[error("{path}: invalid manifest: {message}")]
    Manifest {
        /// The manifest.
        path: String,
        /// Why.
        message: String,
    },
    /// Featurising failed for a reason other than a bad file: an option, the backbone, the
    /// renderer, a room (`what` names it).
    #[error("{what}: {message}")]
    Features {
        /// The option, file or component at fault.
        what: String,
        /// Why.
        message: String,
    },
    /// A depth-label file (`crossroom dataset depth`) is missing, stale or invalid.
    #[error("{path}: depth labels: {message}")]
    DepthLabels {
        /// The file.
        path: String,
        /// Why, and what to run.
        message: String,
    },
    /// Writing a file.
    #[error(transparent)]
    Write(#[from] crossroom_io::WriteError),
    /// A room that may not be used so (a reserved room in a recording).
    #[error(transparent)]
    Rooms(#[from] crate::rooms::RoomsError),
    /// A file's checksum differs from the manifest's.
    #[error("{path}: sha256 {actual} does not match the manifest's {expected}")]
    Checksum {
        /// The file.
        path: String,
        /// Manifest value.
        expected: String,
        /// Computed value.
        actual: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> DatasetError + '_ {
    move |source| DatasetError::Io { path: path.display().to_string(), source }
}

/// Whether `name` is a plain file name: not empty, no path separator, not `.` or `..`, not
/// hidden, and no NUL.
pub fn is_plain_file_name(name: &str) -> bool {
    !name.is_empty()
        && !name.starts_with('.')
        && !name.contains(['/', '\\', '\0'])
        && Path::new(name).file_name().is_some_and(|f| f == std::ffi::OsStr::new(name))
}

/// SHA-256 hex of a file's bytes.
pub fn sha256_file(path: &Path) -> Result<String, DatasetError> {
    std::fs::read(path).map(|b| sha256_hex(&b)).map_err(io(path))
}

/// Lowercase hex sha256 of `bytes`.
pub fn sha256_hex(bytes: &[u8]) -> String {
    Sha256::digest(bytes).iter().map(|b| format!("{b:02x}")).collect()
}

/// One recorded trajectory.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TrajectoryData {
    /// `[T][6]` poses.
    pub pose: Vec<[f32; 6]>,
    /// `[T][6]` expert controls.
    pub control: Vec<[f32; 6]>,
    /// `[T][6]` left recovery-camera labels.
    pub recovery_left: Vec<[f32; 6]>,
    /// `[T][6]` right recovery-camera labels.
    pub recovery_right: Vec<[f32; 6]>,
    /// `[T]` flags: bit 0 collision, bit 1 success.
    pub flags: Vec<u8>,
    /// Metadata (room, start, seed, spec hash).
    pub metadata: BTreeMap<String, String>,
}

/// The safetensors metadata key holding the trajectory's metadata as JSON.
pub const METADATA_KEY: &str = "crossroom";

/// Flag: the frame is a collision.
pub const FLAG_COLLISION: u8 = 1;
/// Flag: the frame reached the goal.
pub const FLAG_SUCCESS: u8 = 2;

fn f32_bytes(rows: &[[f32; 6]]) -> Vec<u8> {
    rows.iter().flat_map(|r| r.iter().flat_map(|v| v.to_le_bytes())).collect()
}

impl TrajectoryData {
    /// Frames.
    pub fn len(&self) -> usize {
        self.flags.len()
    }

    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.flags.is_empty()
    }

    /// Serialise to safetensors bytes (deterministic: sorted names, sorted metadata).
    pub fn to_bytes(&self) -> Result<Vec<u8>, DatasetError> {
        let t = self.len();
        let bufs = [
            ("control", f32_bytes(&self.control)),
            ("pose", f32_bytes(&self.pose)),
            ("recovery_left", f32_bytes(&self.recovery_left)),
            ("recovery_right", f32_bytes(&self.recovery_right)),
        ];
        let mut views: Vec<(String, TensorView<'_>)> = Vec::new();
        for (name, b) in &bufs {
            let v = TensorView::new(Dtype::F32, vec![t, 6], b)
                .map_err(|e| DatasetError::Corrupt { path: (*name).into(), message: e.to_string() })?;
            views.push(((*name).to_string(), v));
        }
        let fv = TensorView::new(Dtype::U8, vec![t], &self.flags)
            .map_err(|e| DatasetError::Corrupt { path: "flags".into(), message: e.to_string() })?;
        views.push(("flags".into(), fv));
        // One metadata key holding sorted JSON: a HashMap's order would make the bytes vary.
        let json = serde_json::to_string(&self.metadata)
            .map_err(|e| DatasetError::Corrupt { path: "metadata".into(), message: e.to_string() })?;
        let meta: HashMap<String, String> = HashMap::from([(METADATA_KEY.to_string(), json)]);
        safetensors::serialize(views, Some(meta))
            .map_err(|e| DatasetError::Corrupt { path: "serialize".into(), message: e.to_string() })
    }

    /// Parse safetensors bytes; `path` names the file in errors.
    pub fn from_bytes(bytes: &[u8], path: &Path) -> Result<Self, DatasetError> {
        let corrupt = |m: String| DatasetError::Corrupt { path: path.display().to_string(), message: m };
        let (_, meta) = SafeTensors::read_metadata(bytes).map_err(|e| corrupt(e.to_string()))?;
        let st = SafeTensors::deserialize(bytes).map_err(|e| corrupt(e.to_string()))?;
        let rows = |name: &str| -> Result<Vec<[f32; 6]>, DatasetError> {
            let v = st.tensor(name).map_err(|e| corrupt(format!("{name}: {e}")))?;
            if v.dtype() != Dtype::F32 || v.shape().len() != 2 || v.shape()[1] != 6 {
                return Err(corrupt(format!("{name}: expected f32 [T, 6], got {:?} {:?}", v.dtype(), v.shape())));
            }
            Ok(v.data()
                .chunks_exact(24)
                .map(|c| {
                    let mut r = [0.0f32; 6];
                    for (k, b) in c.chunks_exact(4).enumerate() {
                        r[k] = f32::from_le_bytes([b[0], b[1], b[2], b[3]]);
                    }
                    r
                })
                .collect())
        };
        let flags = st.tensor("flags").map_err(|e| corrupt(format!("flags: {e}")))?;
        if flags.dtype() != Dtype::U8 || flags.shape().len() != 1 {
            return Err(corrupt(format!("flags: expected u8 [T], got {:?} {:?}", flags.dtype(), flags.shape())));
        }
        let d = TrajectoryData {
            pose: rows("pose")?,
            control: rows("control")?,
            recovery_left: rows("recovery_left")?,
            recovery_right: rows("recovery_right")?,
            flags: flags.data().to_vec(),
            metadata: match meta.metadata().as_ref().and_then(|m| m.get(METADATA_KEY)) {
                Some(j) => serde_json::from_str(j).map_err(|e| corrupt(format!("metadata: {e}")))?,
                None => BTreeMap::new(),
            },
        };
        let t = d.len();
        if [d.pose.len(), d.control.len(), d.recovery_left.len(), d.recovery_right.len()].iter().any(|&n| n != t) {
            return Err(corrupt("tensors disagree on the number of frames".into()));
        }
        Ok(d)
    }

    /// Load a trajectory file.
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let bytes = std::fs::read(path).map_err(io(path))?;
        Self::from_bytes(&bytes, path)
    }
}

/// A trajectory's manifest entry.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Entry {
    /// File name inside the data-set directory.
    pub file: String,
    /// Room id.
    pub room: String,
    /// Start x, z and yaw offset.
    pub start: [f32; 3],
    /// Expert noise seed.
    pub seed: u64,
    /// Frames.
    pub frames: usize,
    /// Final status.
    pub outcome: String,
    /// sha256 of the file.
    pub sha256: String,
}

/// `manifest.json`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Manifest {
    /// [`FORMAT`].
    pub format: String,
    /// The spec the data set was recorded from.
    pub spec: DatasetSpec,
    /// sha256 of the canonical spec JSON: resuming into a directory of another spec fails.
    pub spec_hash: String,
    /// Versions of the code that wrote it.
    pub versions: std::collections::BTreeMap<String, String>,
    /// Trajectories.
    pub trajectories: Vec<Entry>,
    /// Total frames.
    pub frames: usize,
}

impl Manifest {
    /// The manifest of `entries` recorded from `spec` (its JSON and hash), written atomically
    /// into `dir`.
    pub fn write(
        dir: &Path,
        spec: DatasetSpec,
        spec_hash: String,
        entries: Vec<Entry>,
    ) -> Result<Manifest, DatasetError> {
        let frames = entries.iter().map(|e| e.frames).sum();
        let mut versions = std::collections::BTreeMap::new();
        versions.insert("crossroom-tools".to_string(), env!("CARGO_PKG_VERSION").to_string());
        let m = Manifest { format: FORMAT.into(), spec, spec_hash, versions, trajectories: entries, frames };
        let text = serde_json::to_string_pretty(&m)
            .map_err(|e| DatasetError::Manifest { path: "manifest".into(), message: e.to_string() })?;
        crossroom_io::write_atomic(&Manifest::path(dir), text.as_bytes())?;
        Ok(m)
    }

    /// Read a data set's manifest without checking its files (see [`Manifest::verify`]).
    pub fn read(dir: &Path) -> Result<Manifest, DatasetError> {
        let mp = Self::path(dir);
        let text = std::fs::read_to_string(&mp).map_err(io(&mp))?;
        Self::from_json(&text, &mp)
    }

    /// Parse and check a manifest's JSON; `path` names it in errors.
    pub fn from_json(text: &str, path: &Path) -> Result<Manifest, DatasetError> {
        let bad = |message: String| DatasetError::Manifest { path: path.display().to_string(), message };
        let m: Manifest = serde_json::from_str(text).map_err(|e| bad(e.to_string()))?;
        if m.format != FORMAT {
            return Err(bad(format!("format `{}`, expected `{FORMAT}`", m.format)));
        }
        // Every file is a plain name inside the data set: a manifest must not send a reader
        // (or `crossroom features`, which writes beside them) anywhere else.
        if let Some(e) = m.trajectories.iter().find(|e| !is_plain_file_name(&e.file)) {
            return Err(bad(format!("`{}` is not a file name inside the data set (no paths, no `..`)", e.file)));
        }
        Ok(m)
    }

    /// Path of the manifest in `dir`.
    pub fn path(dir: &Path) -> PathBuf {
        dir.join("manifest.json")
    }

    /// Read a data set's manifest and check every file against it: present, parseable,
    /// checksum equal. Errors name the file.
    pub fn verify(dir: &Path) -> Result<Manifest, DatasetError> {
        let m = Self::read(dir)?;
        Self::verify_entries(dir, &m.trajectories)?;
        Ok(m)
    }

    /// Check `entries` against their files in `dir`: present, parseable, checksum and frame
    /// count equal. Errors name the file.
    pub fn verify_entries(dir: &Path, entries: &[Entry]) -> Result<(), DatasetError> {
        let mp = Self::path(dir);
        for e in entries {
            let p = dir.join(&e.file);
            let bytes = std::fs::read(&p).map_err(io(&p))?;
            let actual = sha256_hex(&bytes);
            if actual != e.sha256 {
                return Err(DatasetError::Checksum {
                    path: p.display().to_string(),
                    expected: e.sha256.clone(),
                    actual,
                });
            }
            let t = TrajectoryData::from_bytes(&bytes, &p)?;
            if t.len() != e.frames {
                return Err(DatasetError::Manifest {
                    path: mp.display().to_string(),
                    message: format!("{} has {} frames, the manifest says {}", e.file, t.len(), e.frames),
                });
            }
        }
        Ok(())
    }
}

/// `crossroom dataset inspect`: verify the data set against its manifest and report its
/// counts and control histograms; with `montage` > 0 also write a PNG montage of that many
/// frames with their labels (at `montage_out`, default `DIR/montage.png`).
pub fn inspect(dir: &Path, montage: usize, montage_out: Option<PathBuf>) -> Result<String, DatasetError> {
    let m = Manifest::verify(dir)?;
    let mut report =
        format!("{}: {} trajectories, {} frames, all checksums match\n", dir.display(), m.trajectories.len(), m.frames);
    let mut hist = [[0usize; 10]; 3];
    let (mut collisions, mut successes) = (0, 0);
    for e in &m.trajectories {
        let t = TrajectoryData::load(&dir.join(&e.file))?;
        for (c, f) in t.control.iter().zip(&t.flags) {
            for (h, v) in hist.iter_mut().zip([c[0], c[2], c[5]]) {
                h[(((v + 1.0) / 2.0 * 10.0) as usize).min(9)] += 1;
            }
            collisions += (f & FLAG_COLLISION != 0) as usize;
            successes += (f & FLAG_SUCCESS != 0) as usize;
        }
    }
    report += &format!("success frames {successes}, collision frames {collisions}");
    for (name, h) in ["vx", "vz", "yaw_rate"].iter().zip(hist) {
        let total: usize = h.iter().sum::<usize>().max(1);
        let bars: String =
            h.iter().map(|&n| [' ', '▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'][(n * 8 / total).min(8)]).collect();
        report += &format!("\n  {name:9} [-1 {bars} +1]  {h:?}");
    }
    if montage > 0 {
        let out = montage_out.unwrap_or_else(|| dir.join("montage.png"));
        let n = crate::features::montage(dir, montage, &out)?;
        report += &format!("\nmontage of {n} frames with their labels: {}", out.display());
    }
    Ok(report)
}
