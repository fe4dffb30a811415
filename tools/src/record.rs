//! `crossroom record`: fly the expert over a data-set spec and write the data set.

use std::path::Path;
use std::sync::Mutex;

use crossroom_sitl::expert::NoiseParams;
use crossroom_sitl::room::{RoomSet, Start, resolve_room};
use crossroom_sitl::sim::{Exploration, FlightStatus, Sim, SimConfig, TrajectoryRow, fly_expert_exploring};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use crate::dataset::{DatasetError, Entry, FLAG_COLLISION, FLAG_SUCCESS, Manifest, TrajectoryData, sha256_hex};
use crate::shard::{Part, Shard, load_parts};

/// What to record (TOML or JSON). `set = "rc1"`: 18 rooms × z ∈ {1, 2} × x ∈ {-0.5, 0,
/// 0.5} = 108 trajectories; `set = "rc2"`: the 5 training rooms, one random start each;
/// otherwise `rooms` × `starts`.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct DatasetSpec {
    /// `rc1`, `rc2`, or absent for a custom list.
    #[serde(default)]
    pub set: Option<String>,
    /// Custom: room ids (rc1:N, rc2:N or spec files).
    #[serde(default)]
    pub rooms: Vec<String>,
    /// Custom: starts as [x, z].
    #[serde(default)]
    pub starts: Vec<[f32; 2]>,
    /// Seed of start yaw noise, RC2 starts and the expert's noise.
    #[serde(default)]
    pub seed: u64,
    /// Uniform start-yaw noise half-width (degrees).
    #[serde(default = "default_yaw_noise")]
    pub yaw_noise_deg: f32,
    /// Recovery cameras' yaw (degrees).
    #[serde(default = "default_recovery_yaw")]
    pub recovery_yaw_deg: f32,
    /// Time the recovery label takes to turn back (s).
    #[serde(default = "default_recovery_s")]
    pub recovery_s: f32,
    /// The expert's Ornstein–Uhlenbeck exploration noise (on by default, as in the paper;
    /// off gives labels that are a function of the state alone).
    #[serde(default = "default_expert_noise")]
    pub expert_noise: bool,
    /// Vertical exploration (DART-style noise injection): the vehicle flies the expert's
    /// command plus this Ornstein–Uhlenbeck disturbance on vz (normalised units, `theta` in
    /// 1/s), so that it wanders off the expert's height; the labels stay the expert's own
    /// commands, its way back. Absent: the expert flies as it commands.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub vertical_noise: Option<NoiseParams>,
    /// Yaw exploration, the same on the yaw-rate command (normalised units): the vehicle
    /// wanders off the expert's heading and the labels turn it back, the states a recovery
    /// camera shows with a fixed yaw. Absent: none.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub yaw_rate_noise: Option<NoiseParams>,
    /// The expert turns toward a wall's opening only once the wall is this close ahead
    /// (m; `ExpertParams::turn_horizon`), so that its turn is one the student's camera can
    /// see coming. Absent: the paper's expert, which turns for the opening from the start.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub expert_turn_horizon_m: Option<f32>,
    /// Set when the data set is another one's flights under new looks
    /// (`crossroom dataset looks`), not a recording.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub looks: Option<Looks>,
}

/// Where an appearance-augmented data set comes from ([`crate::augment`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Looks {
    /// The data set whose flights were copied.
    pub source: String,
    /// Looks per trajectory.
    pub per_trajectory: usize,
    /// Seed of the looks.
    pub seed: u64,
    /// Every copy is also reflected across x = 0.
    #[serde(default)]
    pub mirror: bool,
}

fn default_expert_noise() -> bool {
    true
}

fn default_yaw_noise() -> f32 {
    3.0
}
fn default_recovery_yaw() -> f32 {
    30.0
}
fn default_recovery_s() -> f32 {
    2.0
}

impl DatasetSpec {
    /// The RC1 or RC2 data-set spec.
    pub fn set(name: &str, seed: u64) -> Self {
        DatasetSpec {
            set: Some(name.into()),
            rooms: vec![],
            starts: vec![],
            seed,
            yaw_noise_deg: default_yaw_noise(),
            recovery_yaw_deg: default_recovery_yaw(),
            recovery_s: default_recovery_s(),
            expert_noise: true,
            vertical_noise: None,
            yaw_rate_noise: None,
            expert_turn_horizon_m: None,
            looks: None,
        }
    }

    /// sha256 of the spec's canonical JSON (what a manifest records: resuming into a
    /// directory of another spec fails).
    pub fn hash(&self) -> String {
        // A spec is plain data: serialising cannot fail.
        sha256_hex(serde_json::to_value(self).map(|v| v.to_string()).unwrap_or_default().as_bytes())
    }

    /// Load a spec file (`.json` or TOML).
    pub fn load(path: &Path) -> Result<Self, DatasetError> {
        let text = std::fs::read_to_string(path)
            .map_err(|source| DatasetError::Io { path: path.display().to_string(), source })?;
        let bad = |m: String| DatasetError::Manifest { path: path.display().to_string(), message: m };
        if path.extension().is_some_and(|e| e == "json") {
            serde_json::from_str(&text).map_err(|e| bad(e.to_string()))
        } else {
            toml::from_str(&text).map_err(|e| bad(e.to_string()))
        }
    }
}

/// One flight to record.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    /// Index in the data set.
    pub index: usize,
    /// Room id.
    pub room: String,
    /// Start.
    pub start: Start,
    /// Expert noise seed.
    pub seed: u64,
}

/// Expand a spec into flights; an unknown room is an error naming it, and so is a room of
/// `rc2-val`, `rc2-val2` or `rc2-test100` (nothing is recorded there).
pub fn plan(spec: &DatasetSpec) -> Result<Vec<Job>, DatasetError> {
    let bad = |m: String| DatasetError::Manifest { path: "spec".into(), message: m };
    if let Some(l) = &spec.looks {
        return Err(bad(format!(
            "this spec describes {}'s flights under new looks: make it with `crossroom dataset looks`, not by recording",
            l.source
        )));
    }
    for (field, noise) in [("vertical_noise", spec.vertical_noise), ("yaw_rate_noise", spec.yaw_rate_noise)] {
        if let Some(n) = noise
            && !(n.std.is_finite() && n.std >= 0.0 && n.theta.is_finite() && n.theta > 0.0)
        {
            return Err(bad(format!(
                "{field}: std must be finite and ≥ 0 and theta finite and > 0 (1/s), got std {} and theta {}",
                n.std, n.theta
            )));
        }
    }
    if let Some(h) = spec.expert_turn_horizon_m
        && !(h.is_finite() && h > 0.0)
    {
        return Err(bad(format!("expert_turn_horizon_m: must be finite and > 0 (metres), got {h}")));
    }
    let mut rng = ChaCha8Rng::seed_from_u64(spec.seed);
    let noise = spec.yaw_noise_deg.to_radians();
    let yaw = |rng: &mut ChaCha8Rng| if noise > 0.0 { (rng.random::<f32>() * 2.0 - 1.0) * noise } else { 0.0 };
    let mut jobs = Vec::new();
    let push = |room: String, start: Start, jobs: &mut Vec<Job>| {
        let index = jobs.len();
        jobs.push(Job { index, room, start, seed: spec.seed.wrapping_mul(1_000_003).wrapping_add(index as u64) });
    };
    match spec.set.as_deref() {
        Some("rc1") => {
            for r in 0..RoomSet::Rc1.len() {
                for s in Start::rc1_training() {
                    let y = yaw(&mut rng);
                    push(format!("rc1:{r}"), Start { yaw_offset: y, ..s }, &mut jobs);
                }
            }
        }
        Some("rc2") => {
            for r in crossroom_sitl::room::rc2_group::TRAINING {
                let x = rng.random::<f32>() - 0.5;
                let z = 1.0 + rng.random::<f32>();
                let y = yaw(&mut rng);
                push(format!("rc2:{r}"), Start { x, z, yaw_offset: y }, &mut jobs);
            }
        }
        Some(other) => return Err(bad(format!("set `{other}`: expected rc1 or rc2, or omit it and list rooms"))),
        None => {
            if spec.rooms.is_empty() || spec.starts.is_empty() {
                return Err(bad("a custom spec needs `rooms` and `starts`".into()));
            }
            crate::rooms::refuse_held_out(spec.rooms.iter().map(String::as_str), "record")?;
            for room in &spec.rooms {
                resolve_room(room, spec.seed).map_err(|e| bad(format!("rooms: {e}")))?;
                for &[x, z] in &spec.starts {
                    let y = yaw(&mut rng);
                    push(room.clone(), Start { x, z, yaw_offset: y }, &mut jobs);
                }
            }
        }
    }
    Ok(jobs)
}

/// File name of trajectory `index`.
pub fn file_name(index: usize) -> String {
    format!("traj-{index:04}.safetensors")
}

/// The normalised yaw rate that turns back by the recovery cameras' yaw in `recovery_s`.
pub fn recovery_turn(spec: &DatasetSpec, max_yaw_rate: f32) -> f32 {
    spec.recovery_yaw_deg.to_radians() / spec.recovery_s.max(1e-3) / max_yaw_rate
}

impl TrajectoryData {
    /// Append a frame flown as `row`, labelled with `label` (the expert's control), its
    /// recovery labels turning back by `turn`: the left camera looks left, so its label turns
    /// right (negative yaw rate), and vice versa.
    pub fn push(&mut self, row: &TrajectoryRow, label: [f32; 6], turn: f32) {
        let p = row.pose;
        self.pose.push([p.position[0], p.position[1], p.position[2], p.roll, p.pitch, p.yaw]);
        self.control.push(label);
        let mut l = label;
        l[5] = (label[5] - turn).clamp(-1.0, 1.0);
        let mut r = label;
        r[5] = (label[5] + turn).clamp(-1.0, 1.0);
        self.recovery_left.push(l);
        self.recovery_right.push(r);
        self.flags.push(match row.status {
            FlightStatus::Crashed(_) => FLAG_COLLISION,
            FlightStatus::Crossed => FLAG_SUCCESS,
            _ => 0,
        });
    }
}

/// Fly one job and build its data.
pub fn record_one(sim: &mut Sim, job: &Job, spec: &DatasetSpec, spec_hash: &str) -> Result<TrajectoryData, String> {
    let room = resolve_room(&job.room, spec.seed).map_err(|e| e.to_string())?;
    let exploration = Exploration { vertical: spec.vertical_noise, yaw_rate: spec.yaw_rate_noise };
    let t = fly_expert_exploring(sim, room, job.start, job.seed, None, exploration).map_err(|e| e.to_string())?;
    let max_yaw = sim.config().vehicle.max_yaw_rate;
    let turn = recovery_turn(spec, max_yaw);
    let mut d = TrajectoryData::default();
    for r in &t.rows {
        d.push(r, r.control.to_array(), turn);
    }
    d.metadata.insert("room".into(), job.room.clone());
    d.metadata.insert("start".into(), format!("{},{},{}", job.start.x, job.start.z, job.start.yaw_offset));
    d.metadata.insert("seed".into(), job.seed.to_string());
    d.metadata.insert("spec_hash".into(), spec_hash.into());
    Ok(d)
}

/// Record `spec` into `out`, resuming: trajectory files already there (complete, since they
/// are written atomically, and of this spec) are kept. `progress` is called after each file.
pub fn record(
    spec: &DatasetSpec,
    out: &Path,
    workers: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Manifest, DatasetError> {
    let jobs = plan(spec)?;
    let entries = record_jobs(spec, &jobs, out, workers, progress)?;
    Manifest::write(out, spec.clone(), spec.hash(), entries)
}

/// One shard's flights of a recording (`crossroom record --shard K/N`): its trajectory
/// files in `out`, as [`record`] writes them, and `out/parts/record-K-of-N.json` listing
/// them; no manifest, which [`merge_record`] writes once every shard's part is there.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RecordPart {
    /// [`RecordPart::KIND`].
    pub kind: String,
    /// [`RecordPart::SCHEMA`].
    pub schema: u32,
    /// Which shard.
    pub shard: Shard,
    /// The spec recorded (every shard's the same).
    pub spec: DatasetSpec,
    /// Its hash.
    pub spec_hash: String,
    /// Trajectories in the whole recording.
    pub trajectories: usize,
    /// This shard's entries, by trajectory index.
    pub entries: Vec<Entry>,
}

/// The record parts' file names' prefix.
pub const RECORD_PART_PREFIX: &str = "record";

crate::shard::impl_part!(RecordPart, "crossroom record part", 1, |_p| RECORD_PART_PREFIX);

/// Record shard `shard` of `spec` into `out` (resuming as [`record`] does) and write its
/// part.
pub fn record_shard(
    spec: &DatasetSpec,
    out: &Path,
    shard: Shard,
    workers: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> anyhow::Result<RecordPart> {
    let all = plan(spec)?;
    let jobs: Vec<Job> = shard.positions(all.len()).into_iter().map(|i| all[i].clone()).collect();
    let entries = record_jobs(spec, &jobs, out, workers, progress)?;
    let part = RecordPart {
        kind: RecordPart::KIND.into(),
        schema: RecordPart::SCHEMA,
        shard,
        spec: spec.clone(),
        spec_hash: spec.hash(),
        trajectories: all.len(),
        entries,
    };
    part.save(out)?;
    Ok(part)
}

/// `crossroom merge DIR` for a sharded recording: check every shard's part and its files,
/// and write the manifest one `crossroom record` would have written. `None`: `dir` holds
/// no record parts.
pub fn merge_record(dir: &Path) -> anyhow::Result<Option<Manifest>> {
    use anyhow::bail;
    let Some(parts) = load_parts::<RecordPart>(dir, RECORD_PART_PREFIX)? else { return Ok(None) };
    let head = &parts[0];
    // The spec decides how many trajectories there are, not the part.
    if head.spec.hash() != head.spec_hash || plan(&head.spec)?.len() != head.trajectories {
        bail!("shard {}: its part's spec, hash and trajectory count disagree (rerun it)", head.shard);
    }
    let mut entries: Vec<Option<Entry>> = vec![None; head.trajectories];
    for p in &parts {
        if p.spec_hash != head.spec_hash || p.trajectories != head.trajectories {
            bail!(
                "shard {} recorded another spec than shard {}: parts of two recordings are mixed",
                p.shard,
                head.shard
            );
        }
        let want = p.shard.positions(head.trajectories);
        if p.entries.len() != want.len() || p.entries.iter().zip(&want).any(|(e, &i)| e.file != file_name(i)) {
            bail!("shard {}: its part does not list the shard's trajectories (rerun it)", p.shard);
        }
        for (e, i) in p.entries.iter().zip(want) {
            entries[i] = Some(e.clone());
        }
    }
    let entries: Vec<Entry> = entries.into_iter().flatten().collect();
    if entries.len() != head.trajectories {
        bail!("{}: the parts do not cover the recording's {} trajectories", dir.display(), head.trajectories);
    }
    // The files the parts name must be the files on disk, before a manifest says so.
    Manifest::verify_entries(dir, &entries)?;
    Ok(Some(Manifest::write(dir, head.spec.clone(), head.spec_hash.clone(), entries)?))
}

/// Fly `jobs` of `spec` into `out` (resuming) on `workers` threads: their manifest entries,
/// in job order.
fn record_jobs(
    spec: &DatasetSpec,
    jobs: &[Job],
    out: &Path,
    workers: usize,
    progress: &(dyn Fn(usize, usize) + Sync),
) -> Result<Vec<Entry>, DatasetError> {
    std::fs::create_dir_all(out).map_err(|source| DatasetError::Io { path: out.display().to_string(), source })?;
    crossroom_io::remove_stale_temporaries(out, crossroom_io::STALE_TEMPORARY)
        .map_err(|source| DatasetError::Io { path: out.display().to_string(), source })?;
    let spec_hash = spec.hash();
    let results: Mutex<Vec<Option<Entry>>> = Mutex::new(vec![None; jobs.len()]);
    let errors: Mutex<Vec<DatasetError>> = Mutex::new(vec![]);
    let next = Mutex::new(0usize);
    let done = Mutex::new(0usize);
    std::thread::scope(|s| {
        for _ in 0..workers.max(1) {
            s.spawn(|| {
                let mut config = SimConfig::default();
                if !spec.expert_noise {
                    config.expert.noise = None;
                }
                config.expert.turn_horizon = spec.expert_turn_horizon_m;
                let mut sim = match Sim::new(config) {
                    Ok(sim) => sim,
                    Err(e) => {
                        errors
                            .lock()
                            .map(|mut v| v.push(DatasetError::Manifest { path: "sim".into(), message: e.to_string() }))
                            .ok();
                        return;
                    }
                };
                loop {
                    let i = {
                        let Ok(mut n) = next.lock() else { return };
                        let i = *n;
                        *n += 1;
                        i
                    };
                    let Some(job) = jobs.get(i) else { return };
                    let path = out.join(file_name(job.index));
                    let r = entry_for(&mut sim, job, spec, &spec_hash, &path);
                    match r {
                        Ok(e) => {
                            if let Ok(mut v) = results.lock() {
                                v[i] = Some(e);
                            }
                        }
                        Err(e) => {
                            if let Ok(mut v) = errors.lock() {
                                v.push(e);
                            }
                            return;
                        }
                    }
                    if let Ok(mut d) = done.lock() {
                        *d += 1;
                        progress(*d, jobs.len());
                    }
                }
            });
        }
    });
    if let Some(e) = errors.into_inner().ok().and_then(|mut v| v.pop()) {
        return Err(e);
    }
    Ok(results.into_inner().unwrap_or_default().into_iter().flatten().collect())
}

fn entry_for(
    sim: &mut Sim,
    job: &Job,
    spec: &DatasetSpec,
    spec_hash: &str,
    path: &Path,
) -> Result<Entry, DatasetError> {
    let entry = |bytes: &[u8], d: &TrajectoryData| Entry {
        file: file_name(job.index),
        room: job.room.clone(),
        start: [job.start.x, job.start.z, job.start.yaw_offset],
        seed: job.seed,
        frames: d.len(),
        outcome: outcome(d).into(),
        sha256: sha256_hex(bytes),
    };
    if path.exists() {
        // Resume: keep a complete file of this spec.
        let bytes =
            std::fs::read(path).map_err(|source| DatasetError::Io { path: path.display().to_string(), source })?;
        let d = TrajectoryData::from_bytes(&bytes, path)?;
        if d.metadata.get("spec_hash").map(String::as_str) != Some(spec_hash) {
            return Err(DatasetError::Manifest {
                path: path.display().to_string(),
                message: "belongs to a different data-set spec; record into an empty directory".into(),
            });
        }
        return Ok(entry(&bytes, &d));
    }
    let d = record_one(sim, job, spec, spec_hash)
        .map_err(|m| DatasetError::Manifest { path: job.room.clone(), message: m })?;
    let bytes = d.to_bytes()?;
    crossroom_io::write_atomic(path, &bytes)?;
    Ok(entry(&bytes, &d))
}

/// A flight's end as data-set manifests name it (a flight still flying counts as timed out).
pub fn outcome_name(status: FlightStatus) -> &'static str {
    match status {
        FlightStatus::Crossed => "crossed",
        FlightStatus::Crashed(_) => "crashed",
        FlightStatus::Flying | FlightStatus::TimedOut => "timedout",
    }
}

/// How a recorded flight ended, from its last frame's flags.
pub fn outcome(d: &TrajectoryData) -> &'static str {
    match d.flags.last() {
        Some(&f) if f & FLAG_SUCCESS != 0 => "crossed",
        Some(&f) if f & FLAG_COLLISION != 0 => "crashed",
        _ => "timedout",
    }
}

/// What [`record_with_progress`] recorded.
#[derive(Debug, Clone)]
pub struct RecordReport {
    /// Where.
    pub out: std::path::PathBuf,
    /// Its manifest.
    pub manifest: Manifest,
}

impl std::fmt::Display for RecordReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let m = &self.manifest;
        let crossed = m.trajectories.iter().filter(|e| e.outcome == "crossed").count();
        write!(
            f,
            "{} trajectories, {} frames, {crossed} crossed → {}",
            m.trajectories.len(),
            m.frames,
            self.out.display()
        )
    }
}

/// `crossroom record`: [`record`] on `workers` threads with a progress bar.
pub fn record_with_progress(spec: &DatasetSpec, out: &Path, workers: usize) -> Result<RecordReport, DatasetError> {
    let bar = crate::progress::bar(plan(spec)?.len(), "trajectories");
    let manifest = record(spec, out, workers, &|d, _| bar.set_position(d as u64))?;
    bar.finish_and_clear();
    Ok(RecordReport { out: out.to_path_buf(), manifest })
}

/// `crossroom record --shard K/N`: [`record_shard`] with a progress bar; what it says.
pub fn record_shard_with_progress(
    spec: &DatasetSpec,
    out: &Path,
    shard: Shard,
    workers: usize,
) -> anyhow::Result<String> {
    let bar = crate::progress::bar(shard.positions(plan(spec)?.len()).len(), "trajectories");
    let part = record_shard(spec, out, shard, workers, &|d, _| bar.set_position(d as u64))?;
    bar.finish_and_clear();
    let frames: usize = part.entries.iter().map(|e| e.frames).sum();
    Ok(format!(
        "shard {shard}: {} of {} trajectories, {frames} frames → {} (join the shards with `crossroom merge {}`)",
        part.entries.len(),
        part.trajectories,
        shard.part_file(out, RECORD_PART_PREFIX).display(),
        out.display()
    ))
}
