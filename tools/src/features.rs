//! `crossroom features`: render every recorded frame (centre and, if asked, the recovery
//! cameras), run the backbone, and write per trajectory `feat-NNNN.safetensors`:
//! * `center` f32 [T, 1280] (and `left`, `right` with recovery cameras): backbone features;
//! * `depth` f32 [T, 24, 32]: the expert's clean depth image (range 4), downscaled;
//! * with `raw_rgb`, `rgb` u8 [T, H, W, 3]: the centre image resized (e.g. 128 × 72).
//!
//! With `rgb_only` no backbone runs and `rgb-NNNN.safetensors` holds `rgb` alone, or with
//! the recovery cameras also `rgb_left` and `rgb_right` (the end-to-end networks' recovery
//! views).
//!
//! Images are a deterministic function of (room, pose, camera), so they are not stored.
//! Files are written atomically; a rerun skips trajectories whose feature file exists.

use std::collections::HashMap;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use crossroom_firmware::backbone::{Backbone, FEATURES, RgbView};
use crossroom_sitl::camera::CameraConfig;
use crossroom_sitl::camera::depth::{DepthCamera, DepthConfig};
use crossroom_sitl::camera::render::{Renderer, RgbImage};
use crossroom_sitl::room::resolve_room;
use crossroom_sitl::sim::SimConfig;
use crossroom_sitl::vehicle::Physics;
use nalgebra::UnitQuaternion;
use safetensors::tensor::{Dtype, TensorView};

use crate::dataset::{DatasetError, Manifest, TrajectoryData, sha256_hex};
use crate::record::DatasetSpec;
use crate::shard::{Part, Shard, load_parts};

/// Frames rendered in one submit by default: one. On the 2-core CPU machine two workers
/// already hide lavapipe's fixed cost per submit from each other (RC1's 21 600 first frames,
/// RGB only: 14.0 s at 1, 14.3 s at 4, 15.1 s at 16); one worker gains from a batch (22.1 s
/// at 1, 19.8 s at 16), and so should a GPU, whose submits cost more than its drawing.
pub const DEFAULT_RENDER_BATCH: usize = 1;

/// Images the backbone runs in one call by default (its plan's fixed batch dimension).
pub const DEFAULT_BACKBONE_BATCH: usize = 1;

/// Rendered batches a worker's renderer may run ahead of its backbone.
const RENDER_QUEUE: usize = 4;

/// Options of a featurisation run.
#[derive(Debug, Clone)]
pub struct FeatureOptions {
    /// Backbone ONNX.
    pub backbone: PathBuf,
    /// Camera (its recovery yaw is taken from the data set's spec when `recovery`).
    pub camera: CameraConfig,
    /// Also featurise the recovery cameras.
    pub recovery: bool,
    /// Only the first N frames of each trajectory (quick checks).
    pub limit_frames: Option<usize>,
    /// Also store the centre image resized to this `(width, height)` as RGB8 (`rgb`
    /// [T, H, W, 3], u8): the end-to-end network's raw input (128 × 72 in the paper).
    pub raw_rgb: Option<(usize, usize)>,
    /// Worker threads.
    pub workers: usize,
    /// Frames of a trajectory each worker renders in one submit and one readback
    /// ([`Renderer::render_slots`]); the images do not depend on it.
    pub render_batch: usize,
    /// Images the backbone runs in one call ([`Backbone::load_batched`]); the features do
    /// not depend on it.
    pub backbone_batch: usize,
    /// Only the resized RGB images (`raw_rgb`), without the backbone: `rgb-NNNN.safetensors`
    /// beside the trajectories, for the end-to-end networks; with `recovery` every camera's.
    pub rgb_only: bool,
    /// Vertical strips each camera image is cut into before the backbone
    /// ([`Backbone::strip_features`]): `strips` × 1280 features a view. 1 is the paper's
    /// pooled features.
    pub strips: usize,
    /// Only this shard's trajectories (every N-th from the K-th), written beside the others'
    /// with `parts/features-K-of-N.json` (or `rgb-…`) in place of the index, which
    /// [`merge_features`] writes once every shard's part is there.
    pub shard: Option<Shard>,
}

impl FeatureOptions {
    /// The paper's features of the centre camera through `backbone` (default camera, every
    /// frame, one strip, on every core); set the other fields for more.
    pub fn new(backbone: PathBuf) -> Self {
        FeatureOptions {
            backbone,
            camera: CameraConfig::default(),
            recovery: false,
            limit_frames: None,
            raw_rgb: None,
            workers: crate::progress::all_cores(),
            render_batch: DEFAULT_RENDER_BATCH,
            backbone_batch: DEFAULT_BACKBONE_BATCH,
            rgb_only: false,
            strips: 1,
            shard: None,
        }
    }
}

/// Feature file name of trajectory file `traj`: `traj-NNNN…` → `feat-NNNN…`, any other name
/// `feat-` + the name (never the trajectory's own name, which a write would replace).
pub fn feature_file(traj: &str) -> String {
    format!("feat-{}", traj.strip_prefix("traj-").unwrap_or(traj))
}

/// RGB-only file name of trajectory file `traj` (`crossroom features --rgb-only`), named as
/// [`feature_file`] names.
pub fn rgb_file(traj: &str) -> String {
    format!("rgb-{}", traj.strip_prefix("traj-").unwrap_or(traj))
}

fn err(what: &Path, m: impl ToString) -> DatasetError {
    DatasetError::Features { what: what.display().to_string(), message: m.to_string() }
}

fn corrupt(path: &Path, m: impl ToString) -> DatasetError {
    DatasetError::Corrupt { path: path.display().to_string(), message: m.to_string() }
}

/// Featurise the data set in `dir`; `progress(done_frames)` after each trajectory.
pub fn featurise(dir: &Path, opts: &FeatureOptions, progress: &(dyn Fn(usize) + Sync)) -> Result<usize, DatasetError> {
    let m = Manifest::verify(dir)?;
    crossroom_io::remove_stale_temporaries(dir, crossroom_io::STALE_TEMPORARY)
        .map_err(|source| DatasetError::Io { path: dir.display().to_string(), source })?;
    let spec: DatasetSpec = m.spec.clone();
    let mut camera = opts.camera;
    camera.recovery_yaw_deg = if opts.recovery { Some(spec.recovery_yaw_deg) } else { None };
    if opts.rgb_only && opts.raw_rgb.is_none() {
        return Err(err(dir, "RGB-only extraction needs an image size (--rgb-only WxH)"));
    }
    if opts.backbone_batch == 0 {
        return Err(err(dir, "--backbone-batch must be at least 1"));
    }
    if opts.strips == 0 || opts.strips > camera.width as usize {
        return Err(err(dir, format!("--strips {} must be between 1 and the camera's width", opts.strips)));
    }
    let out_name = |traj: &str| if opts.rgb_only { rgb_file(traj) } else { feature_file(traj) };
    let todo = Shard::positions_of(opts.shard, m.trajectories.len());
    let next = Mutex::new(0usize);
    let done = Mutex::new(0usize);
    let errors: Mutex<Vec<DatasetError>> = Mutex::new(vec![]);
    std::thread::scope(|s| {
        for _ in 0..opts.workers.max(1) {
            s.spawn(|| {
                let fail = |e: DatasetError| {
                    if let Ok(mut v) = errors.lock() {
                        v.push(e);
                    }
                };
                let (cw, ch) = (camera.width as usize, camera.height as usize);
                let backbone = if opts.rgb_only {
                    None
                } else {
                    match Backbone::load_batched(&opts.backbone, cw / opts.strips, ch, opts.backbone_batch) {
                        Ok(b) => Some(b),
                        Err(e) => return fail(err(&opts.backbone, e)),
                    }
                };
                let mut renderer = match Renderer::with_slots(camera, opts.render_batch) {
                    Ok(r) => r,
                    Err(e) => return fail(err(Path::new("renderer"), e)),
                };
                loop {
                    let i = match next.lock() {
                        Ok(mut n) => {
                            *n += 1;
                            *n - 1
                        }
                        Err(_) => return,
                    };
                    let Some(entry) = todo.get(i).and_then(|&t| m.trajectories.get(t)) else { return };
                    let out = dir.join(out_name(&entry.file));
                    // Resuming: a file written earlier must hold what this run would write; an
                    // RGB file without the recovery views asked for now is rendered again.
                    if out.exists() && (!opts.rgb_only || !opts.recovery || has_recovery_rgb(&out)) {
                        if !opts.rgb_only
                            && let Err(e) = check_strips(&out, opts.strips)
                        {
                            return fail(e);
                        }
                        if let Ok(mut d) = done.lock() {
                            *d += entry.frames;
                            progress(*d);
                        }
                        continue;
                    }
                    match one(dir, &entry.file, &entry.room, spec.seed, backbone.as_ref(), &mut renderer, opts) {
                        Ok(bytes) => {
                            if let Err(e) = crossroom_io::write_atomic(&out, &bytes) {
                                return fail(e.into());
                            }
                        }
                        Err(e) => return fail(e),
                    }
                    if let Ok(mut d) = done.lock() {
                        *d += entry.frames;
                        progress(*d);
                    }
                }
            });
        }
    });
    if let Some(e) = errors.into_inner().ok().and_then(|mut v| v.pop()) {
        return Err(e);
    }
    // An index of the feature files with their checksums.
    let mut files = serde_json::Map::new();
    for &t in &todo {
        let f = out_name(&m.trajectories[t].file);
        let p = dir.join(&f);
        let bytes = std::fs::read(&p).map_err(|source| DatasetError::Io { path: p.display().to_string(), source })?;
        files.insert(f, serde_json::Value::String(sha256_hex(&bytes)));
    }
    let backbone_sha = std::fs::read(&opts.backbone).map(|b| sha256_hex(&b)).unwrap_or_default();
    let header = serde_json::json!({
        "backbone": opts.backbone.display().to_string(),
        "backbone_sha256": backbone_sha,
        "camera": camera,
        "features": FEATURES * opts.strips,
        "strips": opts.strips,
    });
    let prefix = if opts.rgb_only { RGB_PART_PREFIX } else { FEATURES_PART_PREFIX };
    match opts.shard {
        Some(shard) => {
            let part = FeaturesPart {
                kind: FEATURES_PART_KIND.into(),
                schema: FEATURES_PART_SCHEMA,
                shard,
                step: prefix.into(),
                manifest_sha256: manifest_sha(dir)?,
                trajectories: m.trajectories.len(),
                header,
                files,
            };
            part.save(dir).map_err(|e| err(dir, format!("{e:#}")))?;
            Ok(todo.iter().map(|&t| m.trajectories[t].frames).sum())
        }
        None => {
            write_index(dir, prefix, header, files)?;
            Ok(m.frames)
        }
    }
}

/// The index's file name of a step (`features.json` or `rgb.json`).
fn index_name(prefix: &str) -> String {
    format!("{prefix}.json")
}

/// The index one featurisation writes: its header, and every file with its checksum.
fn write_index(
    dir: &Path,
    prefix: &str,
    header: serde_json::Value,
    files: serde_json::Map<String, serde_json::Value>,
) -> Result<(), DatasetError> {
    let mut doc = match header {
        serde_json::Value::Object(o) => o,
        _ => serde_json::Map::new(),
    };
    doc.insert("files".into(), serde_json::Value::Object(files));
    crossroom_io::write_atomic(&dir.join(index_name(prefix)), serde_json::Value::Object(doc).to_string().as_bytes())?;
    Ok(())
}

fn manifest_sha(dir: &Path) -> Result<String, DatasetError> {
    crate::dataset::sha256_file(&Manifest::path(dir))
}

/// The backbone features' parts' prefix (`parts/features-K-of-N.json`, then `features.json`).
pub const FEATURES_PART_PREFIX: &str = "features";
/// The RGB images' parts' prefix (`parts/rgb-K-of-N.json`, then `rgb.json`).
pub const RGB_PART_PREFIX: &str = "rgb";
/// What a featurisation part holds.
pub const FEATURES_PART_KIND: &str = "crossroom features part";
/// Its format's version.
pub const FEATURES_PART_SCHEMA: u32 = 1;

/// One shard's featurisation (`crossroom features --shard K/N`): the index entries of its
/// files, and the header every shard of the run shares.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FeaturesPart {
    /// [`FEATURES_PART_KIND`].
    pub kind: String,
    /// [`FEATURES_PART_SCHEMA`].
    pub schema: u32,
    /// Which shard.
    pub shard: Shard,
    /// `features` or `rgb`.
    pub step: String,
    /// sha256 of the data set's manifest it featurised.
    pub manifest_sha256: String,
    /// Trajectories in the data set.
    pub trajectories: usize,
    /// The index's header (backbone, camera, features a frame, strips).
    pub header: serde_json::Value,
    /// Its files and their checksums.
    pub files: serde_json::Map<String, serde_json::Value>,
}

crate::shard::impl_part!(FeaturesPart, FEATURES_PART_KIND, FEATURES_PART_SCHEMA, |p| &p.step);

/// `crossroom merge DIR` for a sharded featurisation: check that every shard's part is there
/// and of the same run and data set, and write the index one `crossroom features` would
/// have written (`features.json`, `rgb.json`, or both). Returns the indexes written.
pub fn merge_features(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    use anyhow::bail;
    let mut written = Vec::new();
    let mut manifest = None;
    for prefix in [FEATURES_PART_PREFIX, RGB_PART_PREFIX] {
        let Some(parts) = load_parts::<FeaturesPart>(dir, prefix)? else { continue };
        // Read once for both indexes.
        let (m, sha) = match &manifest {
            Some(x) => x,
            None => manifest.insert((Manifest::read(dir)?, manifest_sha(dir)?)),
        };
        let head = &parts[0];
        let mut files = serde_json::Map::new();
        for p in &parts {
            if p.manifest_sha256 != *sha || p.trajectories != m.trajectories.len() {
                bail!(
                    "shard {} ({prefix}) featurised another data set than {}'s manifest (rerun it)",
                    p.shard,
                    dir.display()
                );
            }
            if p.header != head.header {
                bail!(
                    "shards {} and {} ({prefix}) ran with other options (backbone, camera or strips)",
                    head.shard,
                    p.shard
                );
            }
            files.extend(p.files.clone());
        }
        // The index lists the files in the manifest's order, as one process writes it.
        let mut ordered = serde_json::Map::new();
        for e in &m.trajectories {
            let f = if prefix == RGB_PART_PREFIX { rgb_file(&e.file) } else { feature_file(&e.file) };
            let Some(sha) = files.remove(&f) else { bail!("{f}: in no {prefix} part (rerun its shard)") };
            if serde_json::Value::String(crate::dataset::sha256_file(&dir.join(&f))?) != sha {
                bail!("{}: changed since its shard wrote it (rerun the shard)", dir.join(&f).display());
            }
            ordered.insert(f, sha);
        }
        write_index(dir, prefix, head.header.clone(), ordered)?;
        written.push(dir.join(index_name(prefix)));
    }
    Ok(written)
}

/// Whether the RGB file at `path` holds the recovery cameras' images. Reads only the
/// safetensors header (an 8-byte length, then the JSON index of the tensors), not the
/// images: a resumed run checks every file. Read by hand because the crate's
/// `SafeTensors::read_metadata` wants the whole file in memory (it checks the buffer's
/// length against the header's offsets).
fn has_recovery_rgb(path: &Path) -> bool {
    use std::io::Read;
    let header = || -> Option<serde_json::Map<String, serde_json::Value>> {
        let mut f = std::fs::File::open(path).ok()?;
        let mut len = [0u8; 8];
        f.read_exact(&mut len).ok()?;
        let mut json = vec![0u8; usize::try_from(u64::from_le_bytes(len)).ok().filter(|&n| n <= 1 << 20)?];
        f.read_exact(&mut json).ok()?;
        serde_json::from_slice(&json).ok()
    };
    header().is_some_and(|h| RGB_VIEWS[1..].iter().all(|v| h.contains_key(*v)))
}

/// The tensors of an RGB file (`rgb_only`): centre, left and right camera.
pub const RGB_VIEWS: [&str; 3] = ["rgb", "rgb_left", "rgb_right"];

/// A feature file written earlier must have `strips` × 1280 features a frame.
fn check_strips(path: &Path, strips: usize) -> Result<(), DatasetError> {
    let bytes = std::fs::read(path).map_err(|source| DatasetError::Io { path: path.display().to_string(), source })?;
    let st = safetensors::SafeTensors::deserialize(&bytes).map_err(|e| corrupt(path, e))?;
    let dim = st.tensor("center").map_err(|e| corrupt(path, format!("center: {e}")))?.shape().get(1).copied();
    if dim != Some(FEATURES * strips) {
        return Err(err(
            path,
            format!(
                "holds {} features a frame, this run writes {} (--strips {strips}): featurise into a fresh copy of the data set",
                dim.unwrap_or(0),
                FEATURES * strips
            ),
        ));
    }
    Ok(())
}

/// A recorded pose `[x, y, z, roll, pitch, yaw]` as the camera's eye and the body rotation
/// the simulator composes from it (pitch positive nose up).
pub fn camera_pose(p: &[f32; 6]) -> ([f32; 3], UnitQuaternion<f32>) {
    ([p[0], p[1], p[2]], UnitQuaternion::from_euler_angles(p[3], -p[4], p[5]))
}

fn one(
    dir: &Path,
    file: &str,
    room_id: &str,
    seed: u64,
    backbone: Option<&Backbone>,
    renderer: &mut Renderer,
    opts: &FeatureOptions,
) -> Result<Vec<u8>, DatasetError> {
    let limit = opts.limit_frames;
    let path = dir.join(file);
    let t = TrajectoryData::load(&path)?;
    let room = resolve_room(room_id, seed).map_err(|e| err(&path, e))?;
    // Every slot holds the room: a batch of the trajectory's frames renders in one submit.
    for slot in 0..renderer.slots() {
        renderer.set_room_at(slot, &room).map_err(|e| err(&path, e))?;
    }
    let cfg = SimConfig::default();
    let physics = Physics::new(&room, cfg.vehicle, cfg.physics_hz as f32, [0.0, room.start_y, 1.0], 0.0);
    let depth_cam = DepthCamera::new(DepthConfig::default());
    let n = limit.map_or(t.len(), |l| l.min(t.len()));
    let cams = renderer.config().yaw_offsets().len();
    let dim = FEATURES * opts.strips;
    let mut feats: Vec<Vec<f32>> = vec![Vec::with_capacity(n * dim); cams];
    let mut depth = Vec::with_capacity(n * 32 * 24);
    // Resized images: the centre camera's, and with `rgb_only` every camera's.
    let raw_cams = if backbone.is_none() { cams } else { 1 };
    let mut raw: Vec<Vec<u8>> = vec![Vec::new(); raw_cams];
    let pose = camera_pose;
    // A pipeline: this worker's renderer draws the next frames (a bounded queue ahead) while
    // the backbone runs on the last ones, which matters where the renderer is a GPU.
    // Each frame's camera pose goes with its images (the expert's depth is taken there).
    type Rendered = Vec<(([f32; 3], UnitQuaternion<f32>), Vec<RgbImage>)>;
    let (tx, rx) = std::sync::mpsc::sync_channel::<Rendered>(RENDER_QUEUE);
    let poses = &t.pose[..n];
    let path = path.as_path();
    let mut frame = 0usize;
    let rendering = std::thread::scope(|scope| -> Result<(), DatasetError> {
        let renderer_thread = scope.spawn(move || -> Result<(), DatasetError> {
            for chunk in poses.chunks(renderer.slots()) {
                let requests: Vec<_> = chunk
                    .iter()
                    .enumerate()
                    .map(|(k, p)| {
                        let (eye, rot) = pose(p);
                        (k, eye, rot)
                    })
                    .collect();
                let images = renderer.render_slots(&requests).map_err(|e| err(path, e))?;
                let rendered = requests.into_iter().map(|(_, eye, rot)| (eye, rot)).zip(images).collect();
                if tx.send(rendered).is_err() {
                    // The backbone side stopped on an error of its own, which it reports.
                    return Ok(());
                }
            }
            Ok(())
        });
        // Images waiting for the backbone, with their camera: run `backbone_batch` at a time.
        let mut pending: Vec<(usize, RgbImage)> = Vec::new();
        let flush = |pending: &mut Vec<(usize, RgbImage)>, feats: &mut Vec<Vec<f32>>| -> Result<(), DatasetError> {
            let Some(backbone) = backbone else { return Ok(()) };
            let views: Vec<RgbView<'_>> = pending
                .iter()
                .map(|(_, img)| RgbView { data: &img.data, width: img.width as usize, height: img.height as usize })
                .collect();
            let f = backbone.strip_features_of(&views, opts.strips).map_err(|e| err(path, e))?;
            for ((k, _), f) in pending.iter().zip(f.chunks_exact(dim)) {
                feats[*k].extend_from_slice(f);
            }
            pending.clear();
            Ok(())
        };
        let consumed = (|| -> Result<(), DatasetError> {
            for rendered in rx.iter() {
                for ((eye, rot), images) in rendered {
                    frame += 1;
                    if let Some((w, h)) = opts.raw_rgb {
                        for (img, out) in images.iter().zip(raw.iter_mut()) {
                            out.extend(
                                crossroom_firmware::backbone::resize_rgb(
                                    &img.data,
                                    img.width as usize,
                                    img.height as usize,
                                    w,
                                    h,
                                )
                                .map_err(|e| err(path, e))?,
                            );
                        }
                    }
                    if backbone.is_some() {
                        depth.extend(depth_cam.capture(&physics, eye, &rot).data);
                        pending.extend(images.into_iter().enumerate());
                        if pending.len() * opts.strips >= opts.backbone_batch {
                            flush(&mut pending, &mut feats)?;
                        }
                    }
                }
            }
            flush(&mut pending, &mut feats)
        })();
        // Stop the renderer (if it is still drawing) before waiting for it.
        drop(rx);
        let rendered = renderer_thread.join().map_err(|_| err(path, "the renderer thread panicked"))?;
        consumed.and(rendered)
    });
    rendering?;
    if frame != n {
        return Err(err(path, "the renderer stopped before the trajectory's last frame"));
    }
    let bytes_of = |v: &[f32]| v.iter().flat_map(|x| x.to_le_bytes()).collect::<Vec<u8>>();
    let names = ["center", "left", "right"];
    if backbone.is_none() {
        let (w, h) = opts.raw_rgb.unwrap_or((0, 0));
        let mut views = Vec::new();
        for (name, r) in RGB_VIEWS.iter().zip(&raw) {
            views.push((name.to_string(), TensorView::new(Dtype::U8, vec![n, h, w, 3], r).map_err(|e| err(path, e))?));
        }
        let meta: HashMap<String, String> =
            HashMap::from([("crossroom".to_string(), format!("{{\"trajectory\":\"{file}\"}}"))]);
        return safetensors::serialize(views, Some(meta)).map_err(|e| err(path, e));
    }
    let bufs: Vec<(String, Vec<u8>, Vec<usize>)> = feats
        .iter()
        .enumerate()
        .map(|(k, f)| (names[k].to_string(), bytes_of(f), vec![n, dim]))
        .chain(std::iter::once(("depth".to_string(), bytes_of(&depth), vec![n, 24, 32])))
        .collect();
    let mut views = Vec::new();
    for (name, b, shape) in &bufs {
        views.push((name.clone(), TensorView::new(Dtype::F32, shape.clone(), b).map_err(|e| err(path, e))?));
    }
    if let Some((w, h)) = opts.raw_rgb {
        views.push((
            "rgb".to_string(),
            TensorView::new(Dtype::U8, vec![n, h, w, 3], &raw[0]).map_err(|e| err(path, e))?,
        ));
    }
    let meta: HashMap<String, String> =
        HashMap::from([("crossroom".to_string(), format!("{{\"trajectory\":\"{file}\"}}"))]);
    safetensors::serialize(views, Some(meta)).map_err(|e| err(path, e))
}

/// A PNG montage of `count` frames spread over the data set, each captioned with its
/// trajectory, frame and the expert's label (vx, vz, yaw rate), rendered as `crossroom
/// features` renders them.
pub fn montage(dir: &Path, count: usize, out: &Path) -> Result<usize, DatasetError> {
    let m = Manifest::verify(dir)?;
    let spec: DatasetSpec = m.spec.clone();
    let mut renderer = Renderer::new(CameraConfig::default()).map_err(|e| err(Path::new("renderer"), e))?;
    let mut frames = Vec::new();
    let n = m.trajectories.len();
    for k in 0..count.max(1) {
        let e = &m.trajectories[(k * n / count.max(1)).min(n - 1)];
        let path = dir.join(&e.file);
        let t = TrajectoryData::load(&path)?;
        if t.is_empty() {
            continue;
        }
        // Spread over the flight: a different phase for each picture.
        let f = ((k * 7 + 3) * t.len() / (count.max(1) * 7 + 3)).min(t.len() - 1);
        let room = resolve_room(&e.room, spec.seed).map_err(|x| err(&path, x))?;
        renderer.set_room(&room).map_err(|x| err(&path, x))?;
        let p = t.pose[f];
        let rot = UnitQuaternion::from_euler_angles(p[3], -p[4], p[5]);
        let mut images = renderer.render([p[0], p[1], p[2]], &rot).map_err(|x| err(&path, x))?;
        let c = t.control[f];
        let caption = format!(
            "{} #{f} {}\nvx {:+.2} vz {:+.2} yaw {:+.2}",
            e.file.replace(".safetensors", ""),
            e.room,
            c[0],
            c[2],
            c[5]
        );
        frames.push((images.swap_remove(0), caption));
    }
    crossroom_sitl::plot::montage(&frames, 4, out).map_err(|x| err(out, x))?;
    Ok(frames.len())
}

/// What [`featurise_with_progress`] did.
#[derive(Debug, Clone)]
pub struct FeatureReport {
    /// Frames featurised (or rendered).
    pub frames: usize,
    /// Cameras per frame.
    pub cameras: usize,
    /// Wall time (s).
    pub seconds: f64,
    /// The index written (`features.json` or `rgb.json`).
    pub index: PathBuf,
    /// Images only, no backbone.
    pub rgb_only: bool,
}

impl std::fmt::Display for FeatureReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} frames × {} camera(s) {} in {:.1} s ({:.1} images/s) → {}",
            self.frames,
            self.cameras,
            if self.rgb_only { "rendered" } else { "featurised" },
            self.seconds,
            (self.frames * self.cameras) as f64 / self.seconds.max(1e-9),
            self.index.display()
        )
    }
}

/// `crossroom features`: [`featurise`] with a progress bar and a report.
pub fn featurise_with_progress(dir: &Path, opts: &FeatureOptions) -> Result<FeatureReport, DatasetError> {
    let m = Manifest::verify(dir)?;
    let todo = Shard::positions_of(opts.shard, m.trajectories.len());
    let frames_of = |t: &usize| m.trajectories[*t].frames;
    let frames = todo.iter().map(|t| opts.limit_frames.map_or(frames_of(t), |l| l.min(frames_of(t)))).sum();
    let bar = crate::progress::bar(todo.iter().map(frames_of).sum(), "frames");
    let t0 = std::time::Instant::now();
    featurise(dir, opts, &|d| bar.set_position(d as u64))?;
    bar.finish_and_clear();
    let prefix = if opts.rgb_only { RGB_PART_PREFIX } else { FEATURES_PART_PREFIX };
    Ok(FeatureReport {
        frames,
        cameras: if opts.recovery { 3 } else { 1 },
        seconds: t0.elapsed().as_secs_f64(),
        index: match opts.shard {
            Some(s) => s.part_file(dir, prefix),
            None => dir.join(index_name(prefix)),
        },
        rgb_only: opts.rgb_only,
    })
}
