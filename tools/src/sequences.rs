//! From recorded data sets to training sequences: `crossroom train` reads the features that
//! `crossroom features` wrote (backbone features or the clean depth image) and the expert's
//! labels, one [`Sequence`] per trajectory and, with recovery cameras, one per recovery view.

use std::path::{Path, PathBuf};

use crossroom_firmware::policy::{CONTROLS, PolicyInput};
use crossroom_train::net::FrozenEncoder;
use crossroom_train::{Sequence, SequenceSet};
use safetensors::{Dtype, SafeTensors};

use crate::dataset::{DatasetError, Manifest, TrajectoryData};
use crate::features::{RGB_VIEWS, feature_file, rgb_file};
use crossroom_firmware::policy::float::FloatEncoder;

/// What the network sees.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum InputKind {
    /// MobileNetV2 pooled features (1280).
    Features,
    /// The expert's clean depth image, 32 × 24 (768), as in the paper's depth networks.
    Depth,
    /// The centre camera's RGB image for the end-to-end networks (128 × 72 by default),
    /// from `crossroom features --rgb-only` or `--raw-rgb`; channel-major, in [0, 1].
    Rgb,
}

impl std::str::FromStr for InputKind {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "features" => Ok(InputKind::Features),
            "depth" => Ok(InputKind::Depth),
            "rgb" => Ok(InputKind::Rgb),
            _ => Err(format!("unknown input `{s}` (expected features, depth or rgb)")),
        }
    }
}

impl std::fmt::Display for InputKind {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(match self {
            InputKind::Features => "features",
            InputKind::Depth => "depth",
            InputKind::Rgb => "rgb",
        })
    }
}

fn corrupt(path: &Path, m: impl ToString) -> DatasetError {
    DatasetError::Corrupt { path: path.display().to_string(), message: m.to_string() }
}

/// The f32 tensor `name` of a safetensors file at `path`: its shape and values.
pub(crate) fn f32s(st: &SafeTensors<'_>, name: &str, path: &Path) -> Result<(Vec<usize>, Vec<f32>), DatasetError> {
    let v = st.tensor(name).map_err(|e| corrupt(path, format!("{name}: {e}")))?;
    if v.dtype() != Dtype::F32 {
        return Err(corrupt(path, format!("{name}: expected f32, got {:?}", v.dtype())));
    }
    let data = v.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
    Ok((v.shape().to_vec(), data))
}

/// The RGB images of a trajectory for the end-to-end networks: from `rgb-NNNN.safetensors`
/// (`crossroom features --rgb-only`) or the `rgb` tensor of the feature file (`--raw-rgb`).
/// Returns (width, height, frames, bytes `[T, H, W, 3]`).
pub fn load_rgb(dir: &Path, traj_file: &str) -> Result<(usize, usize, usize, Vec<u8>), DatasetError> {
    load_rgb_view(dir, traj_file, RGB_VIEWS[0])
}

/// One camera's RGB images of a trajectory, as [`load_rgb`]: `view` is one of
/// [`RGB_VIEWS`] (`rgb_left` and `rgb_right` are the recovery cameras, which
/// `crossroom features --rgb-only WxH --recovery` renders).
pub fn load_rgb_view(dir: &Path, traj_file: &str, view: &str) -> Result<(usize, usize, usize, Vec<u8>), DatasetError> {
    let (path, bytes) = read_rgb_file(dir, traj_file, view != RGB_VIEWS[0])?;
    let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(&path, e))?;
    rgb_view(&st, view, &path)
}

/// The file holding a trajectory's RGB images (`rgb-NNNN`, else the feature file) and its bytes.
fn read_rgb_file(dir: &Path, traj_file: &str, recovery: bool) -> Result<(std::path::PathBuf, Vec<u8>), DatasetError> {
    let (rp, fp) = (dir.join(rgb_file(traj_file)), dir.join(feature_file(traj_file)));
    let path = if rp.exists() { rp } else { fp };
    let flag = if recovery { " --recovery" } else { "" };
    let bytes = std::fs::read(&path).map_err(|_| {
        corrupt(&path, format!("missing: run `crossroom features --rgb-only 128x72{flag}` on the data set first"))
    })?;
    Ok((path, bytes))
}

/// One camera's images from an RGB file read by [`read_rgb_file`].
fn rgb_view(st: &SafeTensors<'_>, view: &str, path: &Path) -> Result<(usize, usize, usize, Vec<u8>), DatasetError> {
    let recovery = if view == RGB_VIEWS[0] { "" } else { " --recovery" };
    let v = st.tensor(view).map_err(|_| {
        corrupt(
            path,
            format!("has no `{view}` images: run `crossroom features --rgb-only 128x72{recovery}` on the data set"),
        )
    })?;
    let shape = v.shape().to_vec();
    if v.dtype() != Dtype::U8 || shape.len() != 4 || shape[3] != 3 || shape[0] == 0 {
        return Err(corrupt(path, format!("`{view}` is {:?} {shape:?}, expected u8 [T, H, W, 3]", v.dtype())));
    }
    Ok((shape[2], shape[1], shape[0], v.data().to_vec()))
}

/// The image size (width, height) of a data set's RGB images.
pub fn rgb_size(dir: &Path) -> Result<(usize, usize), DatasetError> {
    let m = Manifest::verify(dir)?;
    let e = m.trajectories.first().ok_or_else(|| corrupt(dir, "the data set has no trajectories"))?;
    let (w, h, _, _) = load_rgb(dir, &e.file)?;
    Ok((w, h))
}

/// Load a data set's RGB images (as the end-to-end encoder's input) and labels, keeping
/// every `stride`-th frame (frame-wise networks only: it thins the data, not the time) of
/// the first `max_frames` of each trajectory (all if `None`). As f32 an image takes 108 KB:
/// all of RC1 would take 10 GB.
pub fn load_rgb_sequences(
    dir: &Path,
    stride: usize,
    max_frames: Option<usize>,
    source_offset: usize,
) -> Result<SequenceSet, DatasetError> {
    load_rgb_views(dir, stride, max_frames, source_offset, false)
}

/// [`load_rgb_sequences`], and with `recovery` also the recovery cameras' images, each
/// labelled with its turn back (one sequence per trajectory and camera, as
/// [`load_sequences`] does for features).
pub fn load_rgb_views(
    dir: &Path,
    stride: usize,
    max_frames: Option<usize>,
    source_offset: usize,
    recovery: bool,
) -> Result<SequenceSet, DatasetError> {
    load_views(dir, ViewLoad { stride, max_frames, source_offset, recovery, ..ViewLoad::default() })
}

/// [`load_rgb_views`] with the expert's depth image at each centre-camera frame
/// ([`Sequence::depth`], from `crossroom dataset depth`), the auxiliary depth loss's target;
/// the recovery views have none.
pub fn load_rgb_views_with_depth(
    dir: &Path,
    stride: usize,
    source_offset: usize,
    recovery: bool,
) -> Result<SequenceSet, DatasetError> {
    let labels = AuxLabels { depth: true, pose: false };
    load_views(dir, ViewLoad { stride, source_offset, recovery, labels, ..ViewLoad::default() })
}

/// [`load_rgb_views`] of every frame through a frozen `encoder`: the sequences hold its
/// features, not the images, so a data set far larger than memory as f32 images fits (an
/// RC2 room's 870 frames × 3 cameras take 21 MB as features, 290 MB as images).
pub fn load_encoded_views(
    dir: &Path,
    source_offset: usize,
    recovery: bool,
    encoder: &FrozenEncoder,
) -> Result<SequenceSet, DatasetError> {
    load_views(dir, ViewLoad { source_offset, recovery, encoder: Some(encoder), ..ViewLoad::default() })
}

/// What [`load_views`] reads of a data set's RGB views.
#[derive(Clone, Copy, Default)]
struct ViewLoad<'a> {
    /// Every `stride`-th frame (0 and 1: every frame).
    stride: usize,
    /// At most this many frames of each trajectory (before the stride).
    max_frames: Option<usize>,
    /// Added to the trajectories' indices, to keep them distinct across data sets.
    source_offset: usize,
    /// The recovery cameras' images too.
    recovery: bool,
    /// The frozen encoder's features in place of the images.
    encoder: Option<&'a FrozenEncoder>,
    /// The auxiliary targets at each centre-camera frame.
    labels: AuxLabels,
}

/// Which auxiliary targets [`load_data_sets`] reads beside the RGB images, at each
/// centre-camera frame (the recovery views have none).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct AuxLabels {
    /// The expert's depth image ([`Sequence::depth`], from `crossroom dataset depth`).
    pub depth: bool,
    /// The heading and lateral offset of the recorded pose ([`Sequence::pose`]).
    pub pose: bool,
}

fn load_views(dir: &Path, o: ViewLoad<'_>) -> Result<SequenceSet, DatasetError> {
    let ViewLoad { stride, max_frames, source_offset, recovery, encoder, labels: aux } = o;
    let m = Manifest::verify(dir)?;
    let stride = stride.max(1);
    let views = if recovery { &RGB_VIEWS[..] } else { &RGB_VIEWS[..1] };
    let mut set = SequenceSet { dim: 0, seqs: Vec::new() };
    // Which encoder, hashed once for the data set's cache files.
    let encoder_id = encoder.map(FrozenEncoder::sha256);
    for (i, e) in m.trajectories.iter().enumerate() {
        let traj = TrajectoryData::load(&dir.join(&e.file))?;
        // One read of the file for all its cameras.
        let (path, bytes) = read_rgb_file(dir, &e.file, recovery)?;
        let cache = encoder.zip(encoder_id.as_deref()).map(|(enc, id)| EncodedCache::new(dir, &path, &bytes, enc, id));
        if let Some(c) = &cache
            && let Some(cached) = c.load(views, traj.len())
        {
            for (view, x) in views.iter().zip(cached) {
                let labels = labels_of(&traj, view);
                let frames = x.len() / c.features;
                set.dim = c.features;
                let y = labels[..frames].iter().flat_map(|r| r.iter().copied()).collect();
                set.seqs.push(Sequence { x, y, source: source_offset + i, depth: Vec::new(), pose: Vec::new() });
            }
            continue;
        }
        let mut encoded = Vec::new();
        let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(&path, e))?;
        for &view in views {
            let (w, h, frames, rgb) = rgb_view(&st, view, &path)?;
            if let Some(e) = encoder
                && (e.float.width, e.float.height) != (w, h)
            {
                return Err(corrupt(
                    &path,
                    format!("{w}x{h} images, the encoder takes {}x{}", e.float.width, e.float.height),
                ));
            }
            let dim = encoder.map_or(3 * w * h, FrozenEncoder::features);
            if frames > traj.len() {
                return Err(corrupt(&dir.join(&e.file), format!("{frames} `{view}` images for {} frames", traj.len())));
            }
            if set.dim != 0 && set.dim != dim {
                return Err(corrupt(&dir.join(&e.file), format!("{w}x{h} images, earlier files {} values", set.dim)));
            }
            set.dim = dim;
            let labels = labels_of(&traj, view);
            let keep: Vec<usize> = (0..max_frames.map_or(frames, |m| m.min(frames))).step_by(stride).collect();
            let mut x = Vec::with_capacity(keep.len() * dim);
            // A few hundred images at a time through the encoder, so that only features stay.
            for part in keep.chunks(256) {
                let mut images = Vec::with_capacity(part.len() * 3 * w * h);
                for &t in part {
                    images.extend(FloatEncoder::image_input(&rgb[t * w * h * 3..(t + 1) * w * h * 3], w, h));
                }
                match encoder {
                    Some(e) => x.extend(e.encode(&images).map_err(|e| DatasetError::Features {
                        what: format!("the frozen encoder on {}", path.display()),
                        message: e.to_string(),
                    })?),
                    None => x.extend(images),
                }
            }
            let y = keep.iter().flat_map(|&t| labels[t].iter().copied()).collect();
            if cache.is_some() {
                encoded.push(x.clone());
            }
            let depth = if aux.depth && view == RGB_VIEWS[0] {
                let all = crate::depth_labels::load_depth_images(dir, e, traj.len())?;
                let n = crossroom_train::net::DEPTH_PIXELS;
                keep.iter().flat_map(|&t| all[t * n..(t + 1) * n].iter().copied()).collect()
            } else {
                Vec::new()
            };
            let pose = if aux.pose && view == RGB_VIEWS[0] {
                keep.iter().flat_map(|&t| crossroom_train::net::pose_targets(&traj.pose[t])).collect()
            } else {
                Vec::new()
            };
            set.seqs.push(Sequence { x, y, source: source_offset + i, depth, pose });
        }
        if let Some(c) = &cache {
            c.store(views, &encoded)?;
        }
    }
    Ok(set)
}

/// A camera's labels: the expert's controls, or a recovery camera's turn back.
fn labels_of<'a>(traj: &'a TrajectoryData, view: &str) -> &'a [[f32; CONTROLS]] {
    match view {
        "rgb_left" => &traj.recovery_left,
        "rgb_right" => &traj.recovery_right,
        _ => &traj.control,
    }
}

/// Where a frozen encoder's features of one RGB file are kept, so that DAgger's iterations
/// and reruns encode each image once: `DIR/encoded/<encoder sha256>/<rgb file>`, one f32
/// tensor `[T, features]` per camera, valid while the RGB file's sha256 (in its metadata)
/// matches.
struct EncodedCache {
    path: PathBuf,
    rgb_sha256: String,
    features: usize,
}

impl EncodedCache {
    fn new(dir: &Path, rgb_path: &Path, rgb_bytes: &[u8], encoder: &FrozenEncoder, encoder_id: &str) -> Self {
        let name = rgb_path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        EncodedCache {
            path: dir.join("encoded").join(encoder_id).join(name),
            rgb_sha256: crate::dataset::sha256_hex(rgb_bytes),
            features: encoder.features(),
        }
    }

    /// The cached features of `views`, if they are there and of these images; a stale or
    /// damaged cache is ignored (and rewritten), never trusted.
    fn load(&self, views: &[&str], frames: usize) -> Option<Vec<Vec<f32>>> {
        let bytes = std::fs::read(&self.path).ok()?;
        let (_, meta) = SafeTensors::read_metadata(&bytes).ok()?;
        if meta.metadata().as_ref()?.get("rgb_sha256") != Some(&self.rgb_sha256) {
            return None;
        }
        let st = SafeTensors::deserialize(&bytes).ok()?;
        views
            .iter()
            .map(|v| {
                let (shape, x) = f32s(&st, v, &self.path).ok()?;
                (shape.len() == 2 && shape[1] == self.features && shape[0] <= frames).then_some(x)
            })
            .collect()
    }

    fn store(&self, views: &[&str], encoded: &[Vec<f32>]) -> Result<(), DatasetError> {
        let bufs: Vec<Vec<u8>> = encoded.iter().map(|x| x.iter().flat_map(|v| v.to_le_bytes()).collect()).collect();
        let mut tensors = Vec::new();
        for ((view, b), x) in views.iter().zip(&bufs).zip(encoded) {
            let t = safetensors::tensor::TensorView::new(Dtype::F32, vec![x.len() / self.features, self.features], b)
                .map_err(|e| corrupt(&self.path, e))?;
            tensors.push((view.to_string(), t));
        }
        let meta = std::collections::HashMap::from([("rgb_sha256".to_string(), self.rgb_sha256.clone())]);
        let bytes = safetensors::serialize(tensors, Some(meta)).map_err(|e| corrupt(&self.path, e))?;
        if let Some(parent) = self.path.parent() {
            std::fs::create_dir_all(parent).map_err(|e| corrupt(parent, e))?;
        }
        crossroom_io::write_atomic(&self.path, &bytes).map_err(|e| corrupt(&self.path, e))
    }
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
    if input == InputKind::Rgb {
        return load_rgb_views(dir, 1, None, source_offset, recovery);
    }
    let m = Manifest::verify(dir)?;
    let mut set = SequenceSet { dim: 0, seqs: Vec::new() };
    for (i, e) in m.trajectories.iter().enumerate() {
        let traj = TrajectoryData::load(&dir.join(&e.file))?;
        let fp = dir.join(feature_file(&e.file));
        // Each view's name, frame count, values per frame and values.
        let mut views: Vec<(&str, usize, usize, Vec<f32>)> = Vec::new();
        if input == InputKind::Depth && !recovery && !fp.exists() {
            // A depth network needs no backbone: without a features file, the ray-cast depth
            // labels of `crossroom dataset depth` are the same images (tested against them).
            let x = crate::depth_labels::load_depth_images(dir, e, traj.len()).map_err(|err| match err {
                DatasetError::DepthLabels { path, message } => DatasetError::DepthLabels {
                    path,
                    message: format!(
                        "{message} (a depth network reads `crossroom features` files or, without them, these labels)"
                    ),
                },
                err => err,
            })?;
            views.push(("depth", traj.len(), crossroom_train::net::DEPTH_PIXELS, x));
        } else {
            let bytes = std::fs::read(&fp).map_err(|_| {
                corrupt(
                    &fp,
                    "missing: run `crossroom features` on the data set first (with --recovery for recovery views)",
                )
            })?;
            let st = SafeTensors::deserialize(&bytes).map_err(|e| corrupt(&fp, e))?;
            let names: &[(&str, bool)] = match (input, recovery) {
                (InputKind::Features, false) => &[("center", false)],
                (InputKind::Features, true) => &[("center", false), ("left", true), ("right", true)],
                (InputKind::Depth | InputKind::Rgb, _) => &[("depth", false)],
            };
            if input == InputKind::Depth && recovery {
                return Err(corrupt(
                    &fp,
                    "recovery views have no depth image: train depth networks without --recovery",
                ));
            }
            for &(name, is_recovery) in names {
                let (shape, x) = f32s(&st, name, &fp).map_err(|e| match e {
                    DatasetError::Corrupt { path, message } if is_recovery => DatasetError::Corrupt {
                        path,
                        message: format!("{message} (featurise with `crossroom features --recovery`)"),
                    },
                    e => e,
                })?;
                views.push((name, shape.first().copied().unwrap_or(0), shape.iter().skip(1).product(), x));
            }
        }
        for (name, frames, dim, x) in views {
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
            set.seqs.push(Sequence { x, y, source: source_offset + i, depth: Vec::new(), pose: Vec::new() });
        }
    }
    Ok(set)
}

/// The frames a trained `policy` takes, from a data set: RGB images for an end-to-end
/// network (the first `image_frames` of each trajectory), the depth image for a depth
/// network, backbone features otherwise.
pub fn load_for_policy(
    dir: &Path,
    policy: &crossroom_firmware::policy::float::FloatPolicy,
    image_frames: Option<usize>,
) -> Result<SequenceSet, DatasetError> {
    match policy.input {
        PolicyInput::Rgb { .. } => load_rgb_sequences(dir, 1, image_frames, 0),
        PolicyInput::Depth { .. } => load_sequences(dir, InputKind::Depth, false, 0),
        PolicyInput::Features { .. } => load_sequences(dir, InputKind::Features, false, 0),
    }
}

/// Several data sets as one training set (DAgger aggregates its iterations' this way):
/// RGB images (every `stride`-th frame) for `InputKind::Rgb`, else features or depth;
/// the recovery views too with `recovery`. Trajectory ids stay distinct across data sets.
pub fn load_data_sets(
    dirs: &[PathBuf],
    input: InputKind,
    recovery: bool,
    stride: usize,
    labels: AuxLabels,
) -> Result<SequenceSet, DatasetError> {
    if labels != AuxLabels::default() && input != InputKind::Rgb {
        return Err(DatasetError::Features {
            what: format!("the {} labels", if labels.depth { "depth" } else { "pose" }),
            message: format!("are targets for an encoder of RGB images, not for {input} data"),
        });
    }
    aggregate(dirs, |d| {
        if input == InputKind::Rgb {
            load_views(d, ViewLoad { stride, recovery, labels, ..ViewLoad::default() })
        } else {
            load_sequences(d, input, recovery, 0)
        }
    })
}

/// Several RGB data sets through a frozen `encoder` as one training set of its features, as
/// [`load_data_sets`] aggregates them.
pub fn load_encoded_data_sets(
    dirs: &[PathBuf],
    recovery: bool,
    encoder: &FrozenEncoder,
) -> Result<SequenceSet, DatasetError> {
    aggregate(dirs, |d| load_encoded_views(d, 0, recovery, encoder))
}

/// One set of the data sets `load` reads, trajectory ids kept distinct across them.
fn aggregate(
    dirs: &[PathBuf],
    load: impl Fn(&Path) -> Result<SequenceSet, DatasetError>,
) -> Result<SequenceSet, DatasetError> {
    let mut all = SequenceSet::default();
    for d in dirs {
        let s = load(d)?;
        if all.dim != 0 && s.dim != all.dim {
            return Err(corrupt(d, format!("has {} values per frame, the other data sets {}", s.dim, all.dim)));
        }
        all.dim = s.dim;
        let base = all.seqs.iter().map(|q| q.source + 1).max().unwrap_or(0);
        all.seqs.extend(s.seqs.into_iter().map(|mut q| {
            q.source += base;
            q
        }));
    }
    Ok(all)
}

/// What a network trained on `dir` with `input` takes each frame: the images' size, the
/// depth image, or the backbone features of as many strips as `crossroom features --strips`
/// cut (its `features.json`; one for data sets featurised before it said).
pub fn data_input(dir: &Path, input: InputKind) -> Result<PolicyInput, DatasetError> {
    match input {
        InputKind::Rgb => {
            let (w, h) = rgb_size(dir)?;
            match (u16::try_from(w), u16::try_from(h)) {
                (Ok(width), Ok(height)) => Ok(PolicyInput::Rgb { width, height }),
                _ => Err(corrupt(dir, format!("{w}x{h} images are too large"))),
            }
        }
        InputKind::Depth => Ok(PolicyInput::DEPTH),
        InputKind::Features => {
            #[derive(serde::Deserialize)]
            struct Index {
                #[serde(default = "one_strip")]
                strips: u16,
            }
            fn one_strip() -> u16 {
                1
            }
            let p = dir.join("features.json");
            let text = std::fs::read(&p)
                .map_err(|_| corrupt(&p, "missing: run `crossroom features` on the data set first"))?;
            let index: Index = serde_json::from_slice(&text).map_err(|e| corrupt(&p, e))?;
            Ok(PolicyInput::strips(index.strips.max(1)))
        }
    }
}
