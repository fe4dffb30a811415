//! `crossroom dagger`: iteration 0 trains on the data sets (or takes a trained student);
//! each iteration flies the last student in new rooms from RC2-style starts with the expert
//! annotating every frame, writes the flights as a data set ([`write_annotated`]: the
//! student's poses, the expert's controls as labels, recovery labels from them), prepares it
//! (backbone features or RGB images), aggregates, and retrains from scratch or fine-tunes.
//! Every iteration is scored on known and unknown rooms; `dagger.md` holds the table and
//! `dagger-*.png` the flights. Finished iterations are kept, so a rerun resumes.

use std::fmt;
use std::path::{Path, PathBuf};

use anyhow::{Result, bail};

use crossroom_sitl::expert::ExpertParams;
use crossroom_sitl::room::Start;
use crossroom_sitl::sim::SimConfig;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::dataset::{DatasetError, Entry, Manifest, TrajectoryData, sha256_file, sha256_hex};
use crate::eval::{EvalOptions, FlightEval, StudentModel, Summary, eval_in_process, eval_rooms_cached, plot_flights};
use crate::features::{FeatureOptions, featurise};
use crate::record::{DatasetSpec, file_name, outcome_name, recovery_turn};
use crate::rooms::room_list;
use crate::sequences::InputKind;
use crate::shard::{Part, PartFlight, Shard, load_parts};
use crate::train::{TrainOptions, TrainSettings, train};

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
/// `flights[i]` was flown from `starts[i]`; the spec recorded names the rooms and starts,
/// and the turn horizon of the expert that labelled them (`None`: the paper's expert).
pub fn write_annotated(
    dir: &Path,
    flights: &[FlightEval],
    starts: &[Start],
    expert_turn_horizon_m: Option<f32>,
) -> Result<Manifest, DatasetError> {
    std::fs::create_dir_all(dir).map_err(|source| DatasetError::Io { path: dir.display().to_string(), source })?;
    let spec = DatasetSpec {
        set: None,
        rooms: flights.iter().map(|f| f.room.clone()).collect(),
        starts: starts.iter().map(|s| [s.x, s.z]).collect(),
        expert_turn_horizon_m,
        ..DatasetSpec::set("rc2", 0)
    };
    let spec_hash = spec.hash();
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
        crossroom_io::write_atomic(&dir.join(&file), &bytes)?;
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
    Manifest::write(dir, spec, spec_hash, entries)
}

/// What a network reads from a data set: backbone features (through `backbone`) or, for
/// the end-to-end networks, RGB images; the recovery cameras' too with `recovery`.
#[derive(Debug, Clone, Copy)]
pub struct Prep<'a> {
    /// Features or RGB.
    pub input: InputKind,
    /// The backbone ONNX (features).
    pub backbone: &'a Path,
    /// Every camera, not only the centre one.
    pub recovery: bool,
}

impl Prep<'_> {
    /// Whether `dir` already holds it.
    pub fn done(&self, dir: &Path) -> bool {
        dir.join(if self.input == InputKind::Rgb { "rgb.json" } else { "features.json" }).exists()
    }

    /// Featurise (or render) the data set `dir`.
    pub fn run(&self, dir: &Path) -> Result<()> {
        let opts = if self.input == InputKind::Rgb {
            FeatureOptions {
                raw_rgb: Some(crossroom_train::net::E2E_IMAGE),
                rgb_only: true,
                recovery: self.recovery,
                ..FeatureOptions::new(PathBuf::new())
            }
        } else {
            FeatureOptions { recovery: self.recovery, ..FeatureOptions::new(self.backbone.to_path_buf()) }
        };
        featurise(dir, &opts, &|_| {}).map_err(|e| anyhow::anyhow!("preparing {}: {e}", dir.display()))?;
        Ok(())
    }
}

/// `src`'s flights under `looks` new looks (drawn from `seed`) in `dst`, prepared (kept when
/// already there).
pub fn ensure_looks(src: &Path, dst: &Path, looks: usize, seed: u64, prep: &Prep) -> Result<PathBuf> {
    if !prep.done(dst) {
        eprintln!("{} under {looks} new looks into {}", src.display(), dst.display());
        crate::augment::add_looks(src, dst, looks, seed)?;
        prep.run(dst)?;
    }
    Ok(dst.to_path_buf())
}

/// Seed of the looks of DAgger data set `it` (0: the initial one): distinct per data set.
pub fn looks_seed(seed: u64, it: usize) -> u64 {
    seed.wrapping_mul(1000).wrapping_add(it as u64 + 1)
}

/// What `crossroom dagger` does.
#[derive(Debug, Clone)]
pub struct DaggerOptions {
    /// The initial data sets (e.g. RC2's 5 training rooms), prepared for the input; several
    /// are aggregated.
    pub data: Vec<PathBuf>,
    /// Output directory (resumable).
    pub out: PathBuf,
    /// Iteration 0's student: a policy already trained on `data`, instead of training one.
    pub student: Option<PathBuf>,
    /// DAgger iterations (3).
    pub iterations: usize,
    /// New rooms flown per iteration, in order from `rooms` (2).
    pub rooms_per_iteration: usize,
    /// Rooms the student flies for annotation (rc2-dagger).
    pub rooms: String,
    /// Fine-tune from the last network instead of training from scratch (no).
    pub finetune: bool,
    /// Rooms each iteration is scored on, known (rc2-known) …
    pub known: String,
    /// … and never trained on (rc2-unknown).
    pub unknown: String,
    /// Appearance augmentation: every data set's flights also under this many new looks (0).
    pub looks: usize,
    /// Backbone ONNX.
    pub backbone: PathBuf,
    /// Train only a head on the frozen encoder of this end-to-end policy
    /// ([`TrainOptions::encoder`]; RGB data sets).
    pub encoder: Option<PathBuf>,
    /// Each training's settings; DAgger holds nothing out (`val_fraction` is ignored: five
    /// rooms are too few to hold one out, so the lowest training loss is kept).
    pub train: TrainSettings,
    /// Stop after this iteration (resumable: a later run with a later one goes on); the
    /// room pool is still checked for all `iterations`.
    pub until: Option<usize>,
    /// Only fly this shard of iteration `.0`'s new rooms with the student before it, and
    /// write the flights as `data-I/parts/rollout-K-of-N.json`; the run that reaches
    /// iteration I joins every shard's flights instead of flying them.
    pub rollout: Option<(usize, Shard)>,
}

impl DaggerOptions {
    /// The paper's DAgger on `data` into `out`: 3 iterations of 2 rc2-dagger rooms, trained
    /// from scratch with the default settings, scored on rc2-known and rc2-unknown.
    pub fn new(data: Vec<PathBuf>, out: PathBuf, backbone: PathBuf) -> Self {
        DaggerOptions {
            data,
            out,
            student: None,
            iterations: 3,
            rooms_per_iteration: 2,
            rooms: "rc2-dagger".into(),
            finetune: false,
            known: "rc2-known".into(),
            unknown: "rc2-unknown".into(),
            looks: 0,
            backbone,
            encoder: None,
            train: TrainSettings::DEFAULT,
            until: None,
            rollout: None,
        }
    }
}

/// One iteration's student and its flights.
#[derive(Debug, Clone)]
pub struct Iteration {
    /// The student.
    pub model: PathBuf,
    /// In the known rooms.
    pub known: Vec<FlightEval>,
    /// In the unknown rooms.
    pub unknown: Vec<FlightEval>,
}

/// A DAgger run.
#[derive(Debug, Clone)]
pub struct DaggerOutcome {
    /// Iterations 0 (the first student) to N.
    pub iterations: Vec<Iteration>,
    /// `dagger.md`.
    pub table: String,
}

impl fmt::Display for DaggerOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.table.trim_end())
    }
}

/// The student's flights of one shard of an iteration's new rooms
/// (`data-I/parts/rollout-K-of-N.json`), before the expert's labels become a data set.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RolloutPart {
    /// [`ROLLOUT_PART_KIND`].
    pub kind: String,
    /// [`ROLLOUT_PART_SCHEMA`].
    pub schema: u32,
    /// Which shard.
    pub shard: Shard,
    /// The DAgger iteration whose data set the flights become.
    pub iteration: usize,
    /// The iteration's rooms, all of them.
    pub rooms: Vec<String>,
    /// Their starts, x and z.
    pub starts: Vec<[f32; 2]>,
    /// sha256 of the student that flew.
    pub student_sha256: String,
    /// This shard's flights.
    pub flights: Vec<PartFlight>,
}

/// The rollout parts' prefix.
pub const ROLLOUT_PART_PREFIX: &str = "rollout";
/// What a rollout part holds.
pub const ROLLOUT_PART_KIND: &str = "crossroom dagger rollout part";
/// Its format's version.
pub const ROLLOUT_PART_SCHEMA: u32 = 1;

crate::shard::impl_part!(RolloutPart, ROLLOUT_PART_KIND, ROLLOUT_PART_SCHEMA, |_p| ROLLOUT_PART_PREFIX);

/// The expert the data sets in `data` were recorded with, which labels DAgger's flights
/// too: data sets recorded by experts of different turn horizons are refused (their labels
/// would disagree on the same frames).
pub fn recorded_expert(data: &[PathBuf]) -> Result<ExpertParams> {
    let mut horizon: Option<(Option<f32>, &Path)> = None;
    for d in data {
        let h = Manifest::read(d)?.spec.expert_turn_horizon_m;
        match horizon {
            Some((first, at)) if first != h => bail!(
                "{} was recorded by an expert with turn horizon {} and {} by one with {}: DAgger labels \
                 its flights with one expert, so train on data sets of one",
                at.display(),
                horizon_name(first),
                d.display(),
                horizon_name(h)
            ),
            Some(_) => {}
            None => horizon = Some((h, d)),
        }
    }
    Ok(ExpertParams { turn_horizon: horizon.and_then(|(h, _)| h), ..ExpertParams::default() })
}

fn horizon_name(h: Option<f32>) -> String {
    h.map_or_else(|| "none (the paper's expert)".into(), |m| format!("{m} m"))
}

/// The student of iteration `it` (0: `student`, when given).
fn student_of(o: &DaggerOptions, it: usize) -> PathBuf {
    match (&o.student, it) {
        (Some(student), 0) => student.clone(),
        _ => o.out.join(format!("iter-{it}")).join("model.onnx"),
    }
}

/// Iteration `it`'s new rooms (taken in order from the pool) and their seeded starts.
fn iteration_rooms(o: &DaggerOptions, pool: &[String], it: usize) -> (Vec<String>, Vec<Start>) {
    let rooms = pool[(it - 1) * o.rooms_per_iteration..it * o.rooms_per_iteration].to_vec();
    let starts = random_starts(rooms.len(), o.train.seed + it as u64);
    (rooms, starts)
}

/// `--rollout I --shard K/N`: fly shard K/N of iteration I's new rooms with iteration I − 1's
/// student (which must exist) and write the part.
fn rollout_shard(
    o: &DaggerOptions,
    pool: &[String],
    it: usize,
    shard: Shard,
    expert: ExpertParams,
) -> Result<DaggerOutcome> {
    if it == 0 || it > o.iterations {
        bail!("--rollout {it}: the iterations that fly new rooms are 1 to {}", o.iterations);
    }
    let student = student_of(o, it - 1);
    if !student.is_file() {
        bail!(
            "--rollout {it}: iteration {}'s student {} is not there yet (run `crossroom dagger … --until {}` first)",
            it - 1,
            student.display(),
            it - 1
        );
    }
    let (rooms, starts) = iteration_rooms(o, pool, it);
    let positions = shard.positions(rooms.len());
    let mut opts = EvalOptions::new(positions.iter().map(|&i| rooms[i].clone()).collect(), o.backbone.clone());
    opts.starts = positions.iter().map(|&i| starts[i]).collect();
    opts.expert = expert;
    let flights = eval_in_process(&StudentModel::load(&student)?, &opts, &|_| {})?;
    let part = RolloutPart {
        kind: ROLLOUT_PART_KIND.into(),
        schema: ROLLOUT_PART_SCHEMA,
        shard,
        iteration: it,
        rooms: rooms.clone(),
        starts: starts.iter().map(|s| [s.x, s.z]).collect(),
        student_sha256: sha256_file(&student)?,
        flights: crate::shard::EvalPart::flights(&flights, &positions),
    };
    let path = part.save(&o.out.join(format!("data-{it}")))?;
    let crossed = flights.iter().filter(|f| f.success()).count();
    Ok(DaggerOutcome {
        iterations: Vec::new(),
        table: format!(
            "iteration {it}, rollout shard {shard}: {} of {} rooms flown, {crossed} crossed → {}",
            flights.len(),
            rooms.len(),
            path.display()
        ),
    })
}

/// Iteration `it`'s flights joined from its rollout parts in `dir`, if any shard wrote one
/// (all of them must have, for these rooms and starts, flown by the student of sha256
/// `student`).
pub fn join_rollouts(
    dir: &Path,
    it: usize,
    rooms: &[String],
    starts: &[Start],
    student: &str,
) -> Result<Option<Vec<FlightEval>>> {
    let Some(parts) = load_parts::<RolloutPart>(dir, ROLLOUT_PART_PREFIX)? else { return Ok(None) };
    let xz: Vec<[f32; 2]> = starts.iter().map(|s| [s.x, s.z]).collect();
    let mut slots: Vec<Option<FlightEval>> = vec![None; rooms.len()];
    for p in &parts {
        if p.iteration != it || p.rooms != rooms || p.starts != xz || p.student_sha256 != student {
            bail!(
                "{}: rollout shard {} is of another run (iteration, rooms, starts or student differ)",
                dir.display(),
                p.shard
            );
        }
        for f in &p.flights {
            let mine = p.shard.takes(f.position);
            let Some(slot) = slots.get_mut(f.position).filter(|_| mine && rooms[f.position] == f.room) else {
                bail!("rollout shard {}: flight {} ({}) is not this shard's room there", p.shard, f.position, f.room)
            };
            if slot.is_some() {
                bail!("rollout shard {}: room {} ({}) flown twice", p.shard, f.position, f.room);
            }
            *slot = Some(f.to_flight());
        }
    }
    if slots.iter().any(Option::is_none) {
        bail!("{}: the rollout parts do not cover iteration {it}'s {} rooms", dir.display(), rooms.len());
    }
    Ok(Some(slots.into_iter().flatten().collect()))
}

/// Iteration `model`'s flights in the known and unknown rooms, kept in `run/scores.json`
/// ([`eval_rooms_cached`]) so that a resumed run (a Slurm chain's next job) does not fly
/// them again.
fn scores(
    run: &Path,
    model: &Path,
    o: &DaggerOptions,
    expert: &ExpertParams,
) -> Result<(Vec<FlightEval>, Vec<FlightEval>)> {
    let mut sets = eval_rooms_cached(run, model, &[&o.known, &o.unknown], &o.backbone, expert)?.into_iter();
    Ok((sets.next().unwrap_or_default(), sets.next().unwrap_or_default()))
}

/// `crossroom dagger`.
pub fn dagger(o: &DaggerOptions) -> Result<DaggerOutcome> {
    let pool = room_list(&o.rooms)?;
    crate::rooms::refuse_held_out(pool.iter().map(String::as_str), "dagger")?;
    if pool.len() < o.iterations * o.rooms_per_iteration {
        bail!("--rooms has {} rooms, {} iterations × {} need more", pool.len(), o.iterations, o.rooms_per_iteration);
    }
    if o.train.input == InputKind::Depth {
        bail!("--input depth: DAgger trains on backbone features or RGB images, not the expert's depth");
    }
    if o.train.depth_aux != 0.0 {
        bail!(
            "--depth-aux {}: DAgger's new flights have no depth labels; train the encoder with the depth loss \
             (crossroom train) and run DAgger on it without",
            o.train.depth_aux
        );
    }
    if o.train.pose_aux != 0.0 {
        bail!(
            "--pose-aux {}: DAgger trains the student on its own and the expert's flights; shape the encoder with \
             the pose loss (crossroom train) and run DAgger on it without",
            o.train.pose_aux
        );
    }
    if let Some(s) = &o.student
        && !s.is_file()
    {
        bail!("--student {}: no such file", s.display());
    }
    std::fs::create_dir_all(&o.out)?;
    let s = &o.train;
    let expert = recorded_expert(&o.data)?;
    if let Some((it, shard)) = o.rollout {
        return rollout_shard(o, &pool, it, shard, expert);
    }
    let mut data = o.data.clone();
    let prep = Prep { input: s.input, backbone: &o.backbone, recovery: s.recovery };
    if o.looks > 0 {
        for (i, d) in o.data.iter().enumerate() {
            // The first data set's looks keep their old place (resumable runs find them).
            let dst = o.out.join(if i == 0 { "data-0-looks".into() } else { format!("data-0.{i}-looks") });
            let seed = looks_seed(s.seed, 0).wrapping_add(1000 * i as u64);
            data.push(ensure_looks(d, &dst, o.looks, seed, &prep)?);
        }
    }
    let mut table = format!(
        "# DAgger: {}{} {}{}{}, {}\n\n| iteration | known | unknown | imitation loss known | unknown | max y known | unknown |\n|---|---|---|---|---|---|---|\n",
        s.net,
        if s.input == InputKind::Rgb { " end to end" } else { "" },
        s.scheme,
        if s.recovery { " + recovery" } else { "" },
        if o.looks > 0 { format!(" + {} looks", o.looks) } else { String::new() },
        if o.finetune { "fine-tuned" } else { "retrained from scratch" }
    );
    let mut iterations: Vec<Iteration> = Vec::new();
    for it in 0..=o.iterations {
        let pb = crate::progress::spinner(format!("DAgger iteration {it}"));
        if let Some(last) = iterations.last() {
            // Fly the last student in new rooms, the expert annotating, and aggregate.
            let dir = o.out.join(format!("data-{it}"));
            if !prep.done(&dir) {
                let (rooms, starts) = iteration_rooms(o, &pool, it);
                let flights = match join_rollouts(&dir, it, &rooms, &starts, &sha256_file(&last.model)?)? {
                    Some(f) => f,
                    None => {
                        let mut opts = EvalOptions::new(rooms.clone(), o.backbone.clone());
                        opts.starts = starts.clone();
                        opts.expert = expert;
                        eval_in_process(&StudentModel::load(&last.model)?, &opts, &|_| {})?
                    }
                };
                write_annotated(&dir, &flights, &starts, expert.turn_horizon)?;
                prep.run(&dir)?;
            }
            if o.looks > 0 {
                let dst = o.out.join(format!("data-{it}-looks"));
                data.push(ensure_looks(&dir, &dst, o.looks, looks_seed(s.seed, it), &prep)?);
            }
            data.push(dir);
        }
        let run = o.out.join(format!("iter-{it}"));
        let model = student_of(o, it);
        if !model.exists() {
            let init = if o.finetune { iterations.last().map(|i| i.model.clone()) } else { None };
            train(&TrainOptions {
                data: data.clone(),
                out: run.clone(),
                init,
                resume: true,
                encoder: o.encoder.clone(),
                settings: TrainSettings { val_fraction: 0.0, ..*s },
            })?;
        }
        let (known, unknown) = scores(&run, &model, o, &expert)?;
        let (k, u) = (Summary::of(&known), Summary::of(&unknown));
        table += &format!(
            "| {it} | {} | {} | {:.3} | {:.3} | {:.1} | {:.1} |\n",
            k.success(),
            u.success(),
            k.imitation_loss,
            u.imitation_loss,
            k.max_y,
            u.max_y
        );
        pb.finish_and_clear();
        eprintln!("iteration {it}: known {}, unknown {}", k.success(), u.success());
        iterations.push(Iteration { model, known, unknown });
        if o.until == Some(it) {
            break;
        }
    }
    crossroom_io::write_atomic(&o.out.join("dagger.md"), table.as_bytes())?;
    // Figures: every iteration's flights, blue (first) → red (last).
    for (group, unknown) in [(&o.known, false), (&o.unknown, true)] {
        let rooms = room_list(group)?;
        let policies: Vec<(String, Vec<FlightEval>)> = iterations
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("DAgger {i}"), if unknown { r.unknown.clone() } else { r.known.clone() }))
            .collect();
        let path = o.out.join(format!("dagger-{}.png", group.replace([':', ','], "_")));
        plot_flights(&format!("DAgger iterations, {group}"), &rooms, Start::TEST, &policies, &path)?;
    }
    Ok(DaggerOutcome { iterations, table })
}
