//! The training, export, quantisation and evaluation commands.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use burn::tensor::Device;
use crossroom_sitl::plot::{FlightPlot, RoomPanel, plot_lines, plot_room_grid, ramp};
use crossroom_sitl::room::{RoomSet, Start, resolve_room};
use crossroom_sitl::sim::{Sim, SimConfig, fly_expert};
use crossroom_tools::dataset::sha256_hex;
use crossroom_tools::eval::{EvalOptions, FlightEval, StudentModel, eval_full_stack, eval_in_process, metrics_table};
use crossroom_tools::training::{InputKind, load_sequences};
use crossroom_train::net::{NetConfig, NetKind};
use crossroom_train::{Checkpoints, Scheme, SequenceSet, TrainConfig, onnx, write_atomic};
use indicatif::{ProgressBar, ProgressStyle};
use plotters::style::RGBColor;

fn bar(len: usize, what: &str) -> ProgressBar {
    ProgressBar::new(len as u64).with_style(
        ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{elapsed}} eta {{eta}}"))
            .unwrap_or(ProgressStyle::default_bar()),
    )
}

/// `crossroom train`.
#[derive(clap::Args)]
pub struct TrainArgs {
    /// Featurised data-set directories (several are aggregated, as DAgger does).
    #[arg(long, required = true)]
    data: Vec<PathBuf>,
    /// Network: fc, fc5 or lstm.
    #[arg(long, default_value = "lstm")]
    net: NetKind,
    /// LSTM scheme: f-bptt, s-tbptt or ww-tbptt.
    #[arg(long, default_value = "ww-tbptt")]
    scheme: Scheme,
    /// Window size of the truncated schemes (5, 10, 20, 40 in the paper).
    #[arg(long, default_value_t = 20)]
    window: usize,
    /// Input: backbone features, the clean depth image, or the RGB image (`rgb`: the
    /// end-to-end network, the paper's conv encoder before the fc or lstm head).
    #[arg(long, default_value = "features")]
    input: InputKind,
    /// Keep every K-th frame (end-to-end fc only: thins the data set, which is costly to
    /// train on at 128x72).
    #[arg(long, default_value_t = 1)]
    frame_stride: usize,
    /// Image augmentation factor (end-to-end fc only; the paper's "augmented" end FC used 8):
    /// each frame is trained on K times an epoch, once as recorded and K − 1 times mirrored
    /// (with the mirrored control) at random and under random exposure, contrast, colour and
    /// noise. 1 is none.
    #[arg(long, default_value_t = 1)]
    augment: usize,
    /// Add the recovery cameras' views and labels.
    #[arg(long)]
    recovery: bool,
    /// Most epochs.
    #[arg(long, default_value_t = 30)]
    epochs: usize,
    /// Batch size (frames for fc/fc5, windows for the lstm).
    #[arg(long, default_value_t = 32)]
    batch: usize,
    /// Initial learning rate.
    #[arg(long, default_value_t = 1e-3)]
    lr: f64,
    /// Learning-rate factor per epoch.
    #[arg(long, default_value_t = 0.9)]
    lr_decay: f64,
    /// Gradient clipping (L2 norm).
    #[arg(long, default_value_t = 5.0)]
    clip: f32,
    /// Stop after this many epochs without a better validation loss.
    #[arg(long, default_value_t = 5)]
    patience: usize,
    /// Hidden width (default: the paper's, 400 for fc, 100 otherwise).
    #[arg(long)]
    hidden: Option<usize>,
    /// Fraction of trajectories held out for validation.
    #[arg(long, default_value_t = 0.1)]
    val_fraction: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    seed: u64,
    /// Start from this ONNX policy (fine-tuning).
    #[arg(long)]
    init: Option<PathBuf>,
    /// Continue from the checkpoints in OUT.
    #[arg(long)]
    resume: bool,
    /// Output directory: model.onnx, model.json, loss.png, history.csv, checkpoints/.
    #[arg(long)]
    out: PathBuf,
}

fn load_all(dirs: &[PathBuf], input: InputKind, recovery: bool, stride: usize) -> Result<SequenceSet> {
    let mut all = SequenceSet::default();
    for d in dirs {
        let s = if input == InputKind::Rgb {
            crossroom_tools::training::load_rgb_views(d, stride, None, 0, recovery)
        } else {
            load_sequences(d, input, recovery, 0)
        }
        .with_context(|| format!("loading {}", d.display()))?;
        if all.dim != 0 && s.dim != all.dim {
            bail!("{} has {} features per frame, the other data sets {}", d.display(), s.dim, all.dim);
        }
        all.dim = s.dim;
        // Keep trajectory ids distinct across data sets.
        let base = all.seqs.iter().map(|q| q.source + 1).max().unwrap_or(0);
        all.seqs.extend(s.seqs.into_iter().map(|mut q| {
            q.source += base;
            q
        }));
    }
    Ok(all)
}

fn data_summary(dirs: &[PathBuf]) -> Vec<serde_json::Value> {
    dirs.iter()
        .map(|d| {
            let m = std::fs::read(d.join("manifest.json")).ok().and_then(|b| serde_json::from_slice::<serde_json::Value>(&b).ok());
            serde_json::json!({
                "dir": d.display().to_string(),
                "spec": m.as_ref().and_then(|m| m.get("spec")).cloned(),
                "spec_hash": m.as_ref().and_then(|m| m.get("spec_hash")).cloned(),
                "frames": m.as_ref().and_then(|m| m.get("frames")).cloned(),
                "trajectories": m.as_ref().and_then(|m| m.get("trajectories")).and_then(|t| t.as_array()).map(|a| a.len()),
            })
        })
        .collect()
}

fn machine() -> String {
    let cores = std::thread::available_parallelism().map_or(1, |n| n.get());
    format!("{} {}, {cores} cores", std::env::consts::OS, std::env::consts::ARCH)
}

/// `crossroom train`.
pub fn train(a: TrainArgs) -> Result<()> {
    if !(0.0..1.0).contains(&a.val_fraction) {
        bail!("--val-fraction must be in [0, 1), got {}", a.val_fraction);
    }
    if a.frame_stride == 0 || (a.frame_stride > 1 && (a.input != InputKind::Rgb || a.net == NetKind::Lstm)) {
        bail!("--frame-stride {} is for the end-to-end fc (--input rgb --net fc) only, and at least 1", a.frame_stride);
    }
    if a.augment == 0 || (a.augment > 1 && (a.input != InputKind::Rgb || a.net != NetKind::Fc)) {
        bail!("--augment {} is for the end-to-end fc (--input rgb --net fc) only, and at least 1", a.augment);
    }
    let t0 = Instant::now();
    let all = load_all(&a.data, a.input, a.recovery, a.frame_stride)?;
    let (train_set, val) = all.split(a.val_fraction, a.seed);
    let mut net = if a.input == InputKind::Rgb {
        let (w, h) = crossroom_tools::training::rgb_size(&a.data[0])?;
        NetConfig::end_to_end(a.net, w, h)?
    } else {
        NetConfig::paper(a.net, all.dim)
    };
    if let Some(h) = a.hidden {
        net.hidden = h;
    }
    let cfg = TrainConfig {
        net,
        scheme: a.scheme,
        window: a.window,
        batch: a.batch,
        epochs: a.epochs,
        lr: a.lr,
        lr_decay: a.lr_decay,
        clip: a.clip,
        patience: a.patience,
        seed: a.seed,
        augment: a.augment,
    };
    let init = match &a.init {
        Some(p) => Some(
            onnx::import(&std::fs::read(p).with_context(|| format!("reading {}", p.display()))?)
                .with_context(|| format!("--init {}", p.display()))?,
        ),
        None => None,
    };
    std::fs::create_dir_all(&a.out).with_context(|| format!("creating {}", a.out.display()))?;
    eprintln!(
        "training {} ({}) on {} sequences / {} frames, validating on {} / {} frames",
        cfg.net.kind,
        if cfg.net.kind == NetKind::Lstm { cfg.scheme.to_string() } else { "frames".into() },
        train_set.seqs.len(),
        train_set.frames(),
        val.seqs.len(),
        val.frames()
    );
    let ck = Checkpoints { dir: Some(a.out.join("checkpoints")), resume: a.resume };
    let report = crossroom_train::train(&cfg, &train_set, &val, init.as_ref(), &ck, &Device::flex())?;
    let wall = t0.elapsed().as_secs_f64();
    // Loss curves and history.
    let curve = |f: fn(&crossroom_train::EpochStats) -> f64| {
        report.history.iter().map(|e| (e.epoch as f32 + 1.0, f(e) as f32)).collect::<Vec<_>>()
    };
    let mut series = vec![("train".to_string(), RGBColor(30, 90, 220), curve(|e| e.train_loss))];
    if !val.seqs.is_empty() {
        series.push(("validation".into(), RGBColor(220, 60, 40), curve(|e| e.val_loss)));
        let b = report.baseline_val as f32;
        series.push((
            "predict the mean".into(),
            RGBColor(120, 120, 120),
            vec![(0.0, b), (report.history.len() as f32, b)],
        ));
    }
    let title = format!("{} {} — loss (mean ‖target − prediction‖)", cfg.net.kind, cfg.scheme);
    plot_lines(&title, "epoch", "loss", &series, &a.out.join("loss.png")).context("writing loss.png")?;
    let mut csv = String::from("epoch,train_loss,val_loss,lr,samples_per_s,replay_s,seconds\n");
    for e in &report.history {
        csv += &format!(
            "{},{:.6},{:.6},{:.3e},{:.1},{:.2},{:.2}\n",
            e.epoch, e.train_loss, e.val_loss, e.lr, e.samples_per_s, e.replay_s, e.seconds
        );
    }
    write_atomic(&a.out.join("history.csv"), csv.as_bytes())?;
    let card = serde_json::json!({
        "architecture": cfg.net,
        "input": a.input,
        "frame_stride": a.frame_stride,
        "recovery_cameras": a.recovery,
        "training": {
            "config": cfg,
            "data": data_summary(&a.data),
            "train_sequences": train_set.seqs.len(),
            "train_frames": train_set.frames(),
            "val_sequences": val.seqs.len(),
            "val_frames": val.frames(),
            "init": a.init.as_ref().map(|p| p.display().to_string()),
            "epochs_run": report.history.len(),
            "stopped_early": report.stopped_early,
            "wall_s": wall,
            "machine": machine(),
        },
        "metrics": {
            "best_epoch": report.best_epoch,
            "val_loss": report.best_val,
            "val_loss_predict_mean": report.baseline_val,
        },
    });
    write_model(&a.out.join("model.onnx"), &report.policy, card)?;
    let last = report.history.last();
    crossroom_sitl::outln!(
        "{}: best {} loss {:.4} (epoch {}, predict-the-mean {:.4}); {} epochs in {:.0} s, {:.0} samples/s → {}",
        cfg.net.kind,
        if val.seqs.is_empty() { "training" } else { "validation" },
        report.best_val,
        report.best_epoch,
        report.baseline_val,
        report.history.len(),
        wall,
        last.map_or(0.0, |e| e.samples_per_s),
        a.out.join("model.onnx").display()
    )?;
    Ok(())
}

/// Write a policy and its model card (`NAME.json` beside `NAME.onnx`), the card carrying the
/// file's sha256 and the summary also stored in the ONNX metadata.
fn write_model(
    path: &Path,
    policy: &crossroom_firmware::policy::float::FloatPolicy,
    mut card: serde_json::Value,
) -> Result<()> {
    let mut meta = BTreeMap::new();
    meta.insert("crossroom.card".to_string(), card.to_string());
    let bytes = onnx::export(policy, &meta)?;
    write_atomic(path, &bytes)?;
    card["onnx"] = serde_json::json!({
        "file": path.file_name().map(|f| f.to_string_lossy().to_string()),
        "sha256": sha256_hex(&bytes),
        "bytes": bytes.len(),
        "opset": onnx::OPSET,
    });
    write_atomic(&path.with_extension("json"), serde_json::to_string_pretty(&card)?.as_bytes())?;
    Ok(())
}

/// `crossroom export`.
#[derive(clap::Args)]
pub struct ExportArgs {
    /// A training output directory (from `crossroom train --out`).
    run: PathBuf,
    /// Which weights: best (lowest validation loss) or last.
    #[arg(long, default_value = "best")]
    checkpoint: String,
    /// Destination ONNX (its model card goes beside it as .json).
    #[arg(long)]
    out: PathBuf,
}

/// `crossroom export`.
pub fn export(a: ExportArgs) -> Result<()> {
    let ck = match a.checkpoint.as_str() {
        "best" | "last" => a.run.join("checkpoints").join(format!("{}.onnx", a.checkpoint)),
        other => bail!("--checkpoint must be best or last, got `{other}`"),
    };
    let bytes = std::fs::read(&ck).with_context(|| format!("reading {}", ck.display()))?;
    let policy = onnx::import(&bytes).with_context(|| ck.display().to_string())?;
    let card_path = a.run.join("model.json");
    let mut card: serde_json::Value = match std::fs::read(&card_path) {
        Ok(b) => serde_json::from_slice(&b).with_context(|| card_path.display().to_string())?,
        Err(_) => serde_json::json!({}),
    };
    card["exported_from"] = serde_json::json!({ "run": a.run.display().to_string(), "checkpoint": a.checkpoint });
    if let Some(dir) = a.out.parent().filter(|d| !d.as_os_str().is_empty()) {
        std::fs::create_dir_all(dir)?;
    }
    write_model(&a.out, &policy, card)?;
    crossroom_sitl::outln!("{} → {} (+ {})", ck.display(), a.out.display(), a.out.with_extension("json").display())?;
    Ok(())
}

/// `crossroom quantize`.
#[derive(clap::Args)]
pub struct QuantizeArgs {
    /// The ONNX policy.
    #[arg(long)]
    model: PathBuf,
    /// A featurised data set: calibration and held-out frames come from it.
    #[arg(long)]
    data: PathBuf,
    /// Trajectories used for calibration (the rest, up to --holdout, are held out).
    #[arg(long, default_value_t = 16)]
    calibration: usize,
    /// Held-out trajectories for the error report.
    #[arg(long, default_value_t = 8)]
    holdout: usize,
    /// Output blob (default: the model's path with .q8).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// Frames per trajectory an end-to-end policy is calibrated and compared on.
const IMAGE_QUANT_FRAMES: usize = 60;

/// `crossroom quantize`.
pub fn quantize(a: QuantizeArgs) -> Result<()> {
    let onnx_bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let float = onnx::import(&onnx_bytes).with_context(|| a.model.display().to_string())?;
    // The float encoder is slow on a CPU: calibrate and compare on the first frames.
    let all = crossroom_tools::training::load_for_policy(&a.data, &float, Some(IMAGE_QUANT_FRAMES))?;
    // Spread both sets over the data set: every other trajectory, up to the counts asked.
    let (mut cal, mut hold) = (SequenceSet { dim: all.dim, seqs: vec![] }, SequenceSet { dim: all.dim, seqs: vec![] });
    for (i, s) in all.seqs.iter().enumerate() {
        if i % 2 == 0 && cal.seqs.len() < a.calibration {
            cal.seqs.push(s.clone());
        } else if i % 2 == 1 && hold.seqs.len() < a.holdout {
            hold.seqs.push(s.clone());
        }
    }
    if cal.seqs.is_empty() {
        bail!("{} has no trajectories to calibrate on", a.data.display());
    }
    let blob = crossroom_tools::quantize::quantize(&onnx_bytes, &cal)
        .map_err(anyhow::Error::msg)
        .with_context(|| format!("quantising {}", a.model.display()))?;
    let out = a.out.clone().unwrap_or_else(|| a.model.with_extension("q8"));
    write_atomic(&out, &blob)?;
    let report = if hold.seqs.is_empty() {
        None
    } else {
        Some(crossroom_tools::quantize::compare(&blob, &onnx_bytes, &hold).map_err(anyhow::Error::msg)?)
    };
    let card_path = a.model.with_extension("json");
    if let Ok(b) = std::fs::read(&card_path) {
        let mut card: serde_json::Value =
            serde_json::from_slice(&b).with_context(|| card_path.display().to_string())?;
        card["int8"] = serde_json::json!({
            "file": out.file_name().map(|f| f.to_string_lossy().to_string()),
            "sha256": sha256_hex(&blob),
            "bytes": blob.len(),
            "calibration_trajectories": cal.seqs.len(),
            "calibration_frames": cal.frames(),
            "vs_float": report,
        });
        write_atomic(&card_path, serde_json::to_string_pretty(&card)?.as_bytes())?;
    }
    match report {
        Some(r) => crossroom_sitl::outln!(
            "{} bytes → {}; int8 vs float on {} held-out frames: RMS {:.4}, max |Δ| {:.4} (float output RMS {:.3})",
            blob.len(),
            out.display(),
            r.frames,
            r.rms,
            r.max_abs,
            r.float_rms
        )?,
        None => crossroom_sitl::outln!(
            "{} bytes → {} (no held-out trajectories for an error report)",
            blob.len(),
            out.display()
        )?,
    }
    Ok(())
}

/// `crossroom eval`.
#[derive(clap::Args)]
pub struct EvalArgs {
    /// Policies to fly (.q8 int8 blobs or .onnx); each gets its colour in the figure.
    #[arg(long, required = true)]
    pub policy: Vec<PathBuf>,
    /// Rooms: rc1, rc2-known, rc2-unknown, rc2-dagger, or a comma list of ids (rc1:4,rc2:12,FILE).
    #[arg(long, default_value = "rc1")]
    pub rooms: String,
    /// Start as X,Z (default: the test start 0,1.5).
    #[arg(long)]
    pub start: Option<String>,
    /// Backbone ONNX.
    #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
    pub backbone: PathBuf,
    /// Fly through the full stack: the SITL server and a crossroom-fw process over MAVLink/UDP
    /// (needs .q8 policies).
    #[arg(long)]
    pub full_stack: bool,
    /// The crossroom-fw binary for --full-stack (default: beside this one).
    #[arg(long)]
    pub fw: Option<PathBuf>,
    /// Worker threads for the in-process path.
    #[arg(long)]
    pub jobs: Option<usize>,
    /// Output directory: metrics.md, trajectories.png, flights/.
    #[arg(long, default_value = "out/eval")]
    pub out: PathBuf,
    /// Record the results in each policy's model card (NAME.json beside it).
    #[arg(long)]
    pub update_card: bool,
}

/// Expand a room list.
pub fn room_list(s: &str) -> Result<Vec<String>> {
    use crossroom_sitl::room::rc2_group;
    let ids: Vec<String> = match s {
        "rc1" => (0..RoomSet::Rc1.len()).map(|i| format!("rc1:{i}")).collect(),
        "rc2" => (0..RoomSet::Rc2.len()).map(|i| format!("rc2:{i}")).collect(),
        "rc2-known" => rc2_group::TRAINING.map(|i| format!("rc2:{i}")).collect(),
        "rc2-dagger" => rc2_group::DAGGER.map(|i| format!("rc2:{i}")).collect(),
        "rc2-unknown" => rc2_group::UNKNOWN.map(|i| format!("rc2:{i}")).collect(),
        list => list.split(',').map(|x| x.trim().to_string()).filter(|x| !x.is_empty()).collect(),
    };
    if ids.is_empty() {
        bail!("--rooms names no room");
    }
    for id in &ids {
        resolve_room(id, 0).with_context(|| format!("--rooms: {id}"))?;
    }
    Ok(ids)
}

fn parse_start(s: &Option<String>) -> Result<Start> {
    match s {
        None => Ok(Start::TEST),
        Some(s) => {
            let v: Vec<f32> = s
                .split(',')
                .map(|p| p.trim().parse::<f32>())
                .collect::<Result<_, _>>()
                .with_context(|| format!("--start `{s}`: expected X,Z"))?;
            match v[..] {
                [x, z] if x.is_finite() && z.is_finite() => Ok(Start { x, z, yaw_offset: 0.0 }),
                _ => bail!("--start `{s}`: expected X,Z"),
            }
        }
    }
}

/// `crossroom eval`; returns each policy's flights.
pub fn eval(a: EvalArgs) -> Result<Vec<(String, Vec<FlightEval>)>> {
    let rooms = room_list(&a.rooms)?;
    let mut opts = EvalOptions::new(rooms.clone(), a.backbone.clone());
    opts.start = parse_start(&a.start)?;
    if let Some(j) = a.jobs {
        opts.workers = j.max(1);
    }
    let mut all = Vec::new();
    let mut md = String::new();
    for p in &a.policy {
        let name = p.file_name().map_or_else(|| p.display().to_string(), |f| f.to_string_lossy().to_string());
        let t0 = Instant::now();
        let pb = bar(rooms.len(), "rooms");
        let flights = if a.full_stack {
            if p.extension().is_none_or(|e| e != "q8") {
                bail!("--full-stack flies the firmware, which takes int8 blobs (.q8); {} is not one", p.display());
            }
            StudentModel::load(p)?;
            let fw = match &a.fw {
                Some(f) => f.clone(),
                None => std::env::current_exe()?.with_file_name("crossroom-fw"),
            };
            if !fw.exists() {
                bail!(
                    "{} not found: build it (cargo build --release -p crossroom-firmware --features std) or pass --fw",
                    fw.display()
                );
            }
            eval_full_stack(&fw, p, &opts, &|d| pb.set_position(d as u64))?
        } else {
            let model = StudentModel::load(p)?;
            eval_in_process(&model, &opts, &|d| pb.set_position(d as u64))?
        };
        pb.finish_and_clear();
        let secs = t0.elapsed().as_secs_f64();
        let path = if a.full_stack { "full stack" } else { "in process" };
        let table = metrics_table(&name, &flights);
        crossroom_sitl::outln!("{name} ({path}, {} rooms in {secs:.1} s):\n{table}", rooms.len())?;
        md += &format!("## {name} ({path})\n\n{table}\nwall time {secs:.1} s on {}\n\n", machine());
        crossroom_tools::eval::write_flights(&a.out.join("flights").join(name.replace('.', "_")), &flights)?;
        if a.update_card {
            let card_path = p.with_extension("json");
            let mut card: serde_json::Value = serde_json::from_slice(
                &std::fs::read(&card_path)
                    .with_context(|| format!("--update-card: reading {}", card_path.display()))?,
            )
            .with_context(|| card_path.display().to_string())?;
            let (ok, n, loss, max_y) = summary(&flights);
            let kind = if p.extension().is_some_and(|e| e == "q8") { "int8" } else { "float" };
            card["metrics"]["flights"][format!("{} {kind} {path}", a.rooms)] = serde_json::json!({
                "success": format!("{ok}/{n}"),
                "imitation_loss": loss,
                "max_y": max_y,
                "start": [opts.start.x, opts.start.z],
                "wall_s": secs,
                "machine": machine(),
            });
            write_atomic(&card_path, serde_json::to_string_pretty(&card)?.as_bytes())?;
        }
        all.push((name, flights));
    }
    std::fs::create_dir_all(&a.out)?;
    write_atomic(&a.out.join("metrics.md"), md.as_bytes())?;
    let fig = a.out.join("trajectories.png");
    plot_flights(&format!("{} from x={}, z={}", a.rooms, opts.start.x, opts.start.z), &rooms, opts.start, &all, &fig)?;
    crossroom_sitl::outln!("metrics: {}\ntrajectories: {}", a.out.join("metrics.md").display(), fig.display())?;
    Ok(all)
}

/// Top views of every room: the expert's flight from the same start in black, then each
/// policy in its colour (blue → red).
pub fn plot_flights(
    title: &str,
    rooms: &[String],
    start: Start,
    policies: &[(String, Vec<FlightEval>)],
    path: &Path,
) -> Result<()> {
    let mut sim = Sim::new(SimConfig::default())?;
    let resolved: Vec<_> = rooms.iter().map(|id| resolve_room(id, 0)).collect::<Result<_, _>>()?;
    let experts =
        resolved.iter().map(|r| fly_expert(&mut sim, r.clone(), start, 0, None)).collect::<Result<Vec<_>, _>>()?;
    let n = policies.len();
    let panels: Vec<RoomPanel<'_>> = resolved
        .iter()
        .enumerate()
        .map(|(i, room)| {
            let mut flights =
                vec![FlightPlot { trajectory: &experts[i], color: RGBColor(0, 0, 0), label: "expert".into() }];
            for (k, (name, fl)) in policies.iter().enumerate() {
                if let Some(f) = fl.get(i) {
                    let t = if n > 1 { k as f32 / (n - 1) as f32 } else { 0.0 };
                    flights.push(FlightPlot { trajectory: &f.trajectory, color: ramp(t), label: name.clone() });
                }
            }
            RoomPanel { room, flights }
        })
        .collect();
    plot_room_grid(title, &panels, 3, path)?;
    Ok(())
}

/// `crossroom golden`.
#[derive(clap::Args)]
pub struct GoldenArgs {
    /// The ONNX policy (its int8 blob is the same path with .q8).
    #[arg(long)]
    model: PathBuf,
    /// A featurised data set to take the input frames from.
    #[arg(long)]
    data: PathBuf,
    /// Trajectory index in the data set.
    #[arg(long, default_value_t = 0)]
    trajectory: usize,
    /// Frames.
    #[arg(long, default_value_t = 40)]
    frames: usize,
    /// Output (default: models/testdata/NAME.golden.safetensors).
    #[arg(long)]
    out: Option<PathBuf>,
}

/// `crossroom golden`: freeze a model's behaviour on recorded frames as a test set.
pub fn golden(a: GoldenArgs) -> Result<()> {
    let onnx_bytes = std::fs::read(&a.model).with_context(|| format!("reading {}", a.model.display()))?;
    let q8 = a.model.with_extension("q8");
    let blob =
        std::fs::read(&q8).with_context(|| format!("reading {} (run crossroom quantize first)", q8.display()))?;
    let float = onnx::import(&onnx_bytes).with_context(|| a.model.display().to_string())?;
    let all = crossroom_tools::training::load_for_policy(&a.data, &float, Some(a.frames))?;
    let s = all.seqs.get(a.trajectory).with_context(|| format!("the data set has no trajectory {}", a.trajectory))?;
    let n = a.frames.min(s.len());
    let set = SequenceSet {
        dim: all.dim,
        seqs: vec![crossroom_train::Sequence { x: s.x[..n * all.dim].to_vec(), y: s.y[..n * 6].to_vec(), source: 0 }],
    };
    let g = crossroom_tools::quantize::golden(&blob, &onnx_bytes, &set).map_err(anyhow::Error::msg)?;
    let name = a.model.file_stem().map_or("policy".into(), |s| s.to_string_lossy().to_string());
    let out = a.out.unwrap_or_else(|| PathBuf::from("models/testdata").join(format!("{name}.golden.safetensors")));
    if let Some(d) = out.parent() {
        std::fs::create_dir_all(d)?;
    }
    write_atomic(&out, &g)?;
    crossroom_sitl::outln!("{n} frames of {} → {}", a.data.display(), out.display())?;
    Ok(())
}

/// `crossroom dagger`.
#[derive(clap::Args, Clone)]
pub struct DaggerArgs {
    /// The initial data sets (e.g. RC2's 5 training rooms), featurised for `--input`;
    /// several are aggregated.
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Network: fc, fc5 or lstm.
    #[arg(long, default_value = "lstm")]
    pub net: NetKind,
    /// Input: backbone features, or the RGB image of the end-to-end fc (each iteration's
    /// flights are then rendered at 128 × 72, as `crossroom features --rgb-only` does).
    #[arg(long, default_value = "features")]
    pub input: InputKind,
    /// Keep every K-th frame in training (end-to-end fc, as `crossroom train --frame-stride`).
    #[arg(long, default_value_t = 1)]
    pub frame_stride: usize,
    /// Image augmentation factor (end-to-end fc, as `crossroom train --augment`).
    #[arg(long, default_value_t = 1)]
    pub augment: usize,
    /// Iteration 0's student: this trained ONNX policy (trained on `--data`) instead of
    /// training one; with `--finetune`, iteration 1 starts from it.
    #[arg(long)]
    pub student: Option<PathBuf>,
    /// LSTM scheme.
    #[arg(long, default_value = "ww-tbptt")]
    pub scheme: Scheme,
    /// Window size of the truncated LSTM schemes.
    #[arg(long, default_value_t = 20)]
    pub window: usize,
    /// Train with the recovery cameras (every data set is featurised with them).
    #[arg(long)]
    pub recovery: bool,
    /// DAgger iterations.
    #[arg(long, default_value_t = 3)]
    pub iterations: usize,
    /// New rooms flown per iteration, taken in order from --rooms.
    #[arg(long, default_value_t = 2)]
    pub rooms_per_iteration: usize,
    /// Rooms the student flies for annotation.
    #[arg(long, default_value = "rc2-dagger")]
    pub rooms: String,
    /// Fine-tune from the previous iteration's network instead of training from scratch.
    #[arg(long)]
    pub finetune: bool,
    /// Epochs per training.
    #[arg(long, default_value_t = 30)]
    pub epochs: usize,
    /// Initial learning rate of each training (lower it to fine-tune gently).
    #[arg(long, default_value_t = 1e-3)]
    pub lr: f64,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Rooms each iteration is evaluated on (known) …
    #[arg(long, default_value = "rc2-known")]
    pub known: String,
    /// … and never trained on (unknown).
    #[arg(long, default_value = "rc2-unknown")]
    pub unknown: String,
    /// Appearance augmentation: also train on every data set's flights (the initial one and
    /// each iteration's) under this many new looks, as `crossroom dataset looks` makes them;
    /// 0 turns it off.
    #[arg(long, default_value_t = 0)]
    pub looks: usize,
    /// Backbone ONNX.
    #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
    pub backbone: PathBuf,
    /// Output directory (resumable: finished iterations are kept).
    #[arg(long)]
    pub out: PathBuf,
}

/// What a network reads from a data set: backbone features (through `backbone`) or, for
/// the end-to-end fc, RGB images; the recovery cameras' too with `recovery`.
struct Prep<'a> {
    input: InputKind,
    backbone: &'a Path,
    recovery: bool,
}

impl Prep<'_> {
    /// Whether `dir` already holds it.
    fn done(&self, dir: &Path) -> bool {
        dir.join(if self.input == InputKind::Rgb { "rgb.json" } else { "features.json" }).exists()
    }

    /// Featurise (or render) the data set `dir`.
    fn run(&self, dir: &Path) -> Result<()> {
        if self.input == InputKind::Rgb {
            render_rgb(dir, self.recovery)
        } else {
            featurise(dir, self.backbone, self.recovery)
        }
    }
}

/// `src`'s flights under `looks` new looks (drawn from `seed`) in `dst`, prepared (kept when
/// already there).
fn ensure_looks(src: &Path, dst: &Path, looks: usize, seed: u64, prep: &Prep) -> Result<PathBuf> {
    if !prep.done(dst) {
        eprintln!("{} under {looks} new looks into {}", src.display(), dst.display());
        crossroom_tools::augment::add_looks(src, dst, looks, seed)?;
        prep.run(dst)?;
    }
    Ok(dst.to_path_buf())
}

/// Seed of the looks of DAgger data set `it` (0: the initial one): distinct per data set.
fn looks_seed(seed: u64, it: usize) -> u64 {
    seed.wrapping_mul(1000).wrapping_add(it as u64 + 1)
}

/// Success count, mean imitation loss and mean max y of flights.
pub fn summary(f: &[FlightEval]) -> (usize, usize, f64, f64) {
    let n = f.len().max(1) as f64;
    (
        f.iter().filter(|x| x.success()).count(),
        f.len(),
        f.iter().map(FlightEval::imitation_loss).filter(|v| v.is_finite()).sum::<f64>() / n,
        f.iter().map(|x| x.max_y() as f64).sum::<f64>() / n,
    )
}

/// `crossroom train`'s arguments alone, to read its defaults.
#[derive(clap::Parser)]
struct TrainOnly {
    #[command(flatten)]
    args: TrainArgs,
}

impl TrainArgs {
    /// `crossroom train --data DATA --out OUT` with every other setting at the command line's
    /// default (one place holds the defaults: the `#[arg]` attributes), resuming.
    fn defaults(data: Vec<PathBuf>, out: PathBuf) -> Self {
        use clap::Parser;
        let mut a = TrainOnly::parse_from(["train", "--data", "-", "--out", "-"]).args;
        a.data = data;
        a.out = out;
        a.resume = true;
        a
    }
}

fn train_args(a: &DaggerArgs, data: Vec<PathBuf>, init: Option<PathBuf>, out: PathBuf) -> TrainArgs {
    TrainArgs {
        net: a.net,
        scheme: a.scheme,
        window: a.window,
        recovery: a.recovery,
        input: a.input,
        frame_stride: a.frame_stride,
        augment: a.augment,
        epochs: a.epochs,
        lr: a.lr,
        // Five rooms are too few to hold one out: train on all, keep the lowest training loss.
        val_fraction: 0.0,
        seed: a.seed,
        init,
        ..TrainArgs::defaults(data, out)
    }
}

/// Most epochs of the f-bptt lstm in `reproduce`.
const FBPTT_EPOCHS: usize = 12;
/// Looks per trajectory of the appearance-augmented Table 2 rows in `reproduce`.
const RC2_LOOKS: usize = 3;
/// Frame stride of the end-to-end fc in `reproduce`.
const E2E_FRAME_STRIDE: usize = 8;
/// Most epochs of the end-to-end fc in `reproduce`.
const E2E_EPOCHS: usize = 8;
/// Image augmentation factor of the augmented end-to-end fc in `reproduce` (the paper's 8).
const E2E_AUGMENT: usize = 8;
/// Most epochs of the augmented end-to-end fc in `reproduce`: each is eight plain epochs'
/// worth of steps, about 20 minutes here (2 epochs fly 8/18, 4 fly 16/18).
const E2E_AUGMENTED_EPOCHS: usize = 4;

/// The 128 × 72 RGB images the end-to-end networks train on (every camera's with `recovery`).
fn render_rgb(dir: &Path, recovery: bool) -> Result<()> {
    let opts = crossroom_tools::features::FeatureOptions {
        raw_rgb: Some(crossroom_train::net::E2E_IMAGE),
        rgb_only: true,
        recovery,
        ..crossroom_tools::features::FeatureOptions::new(PathBuf::new())
    };
    crossroom_tools::features::featurise(dir, &opts, &|_| {})
        .with_context(|| format!("rendering {}", dir.display()))?;
    Ok(())
}

fn featurise(dir: &Path, backbone: &Path, recovery: bool) -> Result<()> {
    let opts = crossroom_tools::features::FeatureOptions {
        recovery,
        ..crossroom_tools::features::FeatureOptions::new(backbone.to_path_buf())
    };
    crossroom_tools::features::featurise(dir, &opts, &|_| {})
        .with_context(|| format!("featurising {}", dir.display()))?;
    Ok(())
}

/// Evaluate a model in process on a room list (test start).
pub fn eval_rooms(model: &Path, rooms: &str, backbone: &Path) -> Result<Vec<FlightEval>> {
    let opts = EvalOptions::new(room_list(rooms)?, backbone.to_path_buf());
    Ok(eval_in_process(&StudentModel::load(model)?, &opts, &|_| {})?)
}

/// `crossroom dagger`: returns per iteration (known flights, unknown flights).
pub fn dagger(a: DaggerArgs) -> Result<Vec<(Vec<FlightEval>, Vec<FlightEval>)>> {
    let pool = room_list(&a.rooms)?;
    if pool.len() < a.iterations * a.rooms_per_iteration {
        bail!("--rooms has {} rooms, {} iterations × {} need more", pool.len(), a.iterations, a.rooms_per_iteration);
    }
    if a.input == InputKind::Depth {
        bail!("--input depth: DAgger trains on backbone features or RGB images, not the expert's depth");
    }
    if let Some(s) = &a.student
        && !s.is_file()
    {
        bail!("--student {}: no such file", s.display());
    }
    std::fs::create_dir_all(&a.out)?;
    let mut data = a.data.clone();
    let prep = Prep { input: a.input, backbone: &a.backbone, recovery: a.recovery };
    if a.looks > 0 {
        for (i, d) in a.data.iter().enumerate() {
            // The first data set's looks keep their old place (resumable runs find them).
            let dst = a.out.join(if i == 0 { "data-0-looks".into() } else { format!("data-0.{i}-looks") });
            let seed = looks_seed(a.seed, 0).wrapping_add(1000 * i as u64);
            data.push(ensure_looks(d, &dst, a.looks, seed, &prep)?);
        }
    }
    let mut results = Vec::new();
    let mut md = format!(
        "# DAgger: {}{} {}{}{}, {}\n\n| iteration | known | unknown | imitation loss known | unknown | max y known | unknown |\n|---|---|---|---|---|---|---|\n",
        a.net,
        if a.input == InputKind::Rgb { " end to end" } else { "" },
        a.scheme,
        if a.recovery { " + recovery" } else { "" },
        if a.looks > 0 { format!(" + {} looks", a.looks) } else { String::new() },
        if a.finetune { "fine-tuned" } else { "retrained from scratch" }
    );
    let mut prev: Option<PathBuf> = None;
    for it in 0..=a.iterations {
        let pb = ProgressBar::new_spinner();
        pb.set_message(format!("DAgger iteration {it}"));
        if it > 0 {
            // Fly the last student in new rooms, the expert annotating, and aggregate.
            let dir = a.out.join(format!("data-{it}"));
            let rooms: Vec<String> = pool[(it - 1) * a.rooms_per_iteration..it * a.rooms_per_iteration].to_vec();
            if !prep.done(&dir) {
                let Some(model) = &prev else { bail!("no student to fly") };
                let mut opts = EvalOptions::new(rooms.clone(), a.backbone.clone());
                opts.starts = crossroom_tools::dagger::random_starts(rooms.len(), a.seed + it as u64);
                let flights = eval_in_process(&StudentModel::load(model)?, &opts, &|_| {})?;
                crossroom_tools::dagger::write_annotated(&dir, &flights, &opts.starts)?;
                prep.run(&dir)?;
            }
            if a.looks > 0 {
                let dst = a.out.join(format!("data-{it}-looks"));
                data.push(ensure_looks(&dir, &dst, a.looks, looks_seed(a.seed, it), &prep)?);
            }
            data.push(dir);
        }
        let run = a.out.join(format!("iter-{it}"));
        let model = match (&a.student, it) {
            (Some(student), 0) => student.clone(),
            _ => run.join("model.onnx"),
        };
        if !model.exists() {
            let init = if a.finetune { prev.clone() } else { None };
            train(train_args(&a, data.clone(), init, run.clone()))?;
        }
        let known = eval_rooms(&model, &a.known, &a.backbone)?;
        let unknown = eval_rooms(&model, &a.unknown, &a.backbone)?;
        let (k, kn, kl, ky) = summary(&known);
        let (u, un, ul, uy) = summary(&unknown);
        md += &format!("| {it} | {k}/{kn} | {u}/{un} | {kl:.3} | {ul:.3} | {ky:.1} | {uy:.1} |\n");
        pb.finish_and_clear();
        crossroom_sitl::outln!("iteration {it}: known {k}/{kn}, unknown {u}/{un}")?;
        results.push((known, unknown));
        prev = Some(model);
    }
    write_atomic(&a.out.join("dagger.md"), md.as_bytes())?;
    // Figures: every iteration's flights, blue (first) → red (last).
    for (group, idx) in [(&a.known, 0usize), (&a.unknown, 1)] {
        let rooms = room_list(group)?;
        let policies: Vec<(String, Vec<FlightEval>)> = results
            .iter()
            .enumerate()
            .map(|(i, r)| (format!("DAgger {i}"), if idx == 0 { r.0.clone() } else { r.1.clone() }))
            .collect();
        let path = a.out.join(format!("dagger-{}.png", group.replace([':', ','], "_")));
        plot_flights(&format!("DAgger iterations, {group}"), &rooms, Start::TEST, &policies, &path)?;
    }
    print!("{md}");
    Ok(results)
}

/// `crossroom reproduce`.
#[derive(clap::Args)]
pub struct ReproduceArgs {
    /// Which of the paper's tables: 1 (RC1) or 2 (RC2).
    #[arg(long)]
    pub table: u8,
    /// Where data sets, runs, tables and figures go (resumable: finished steps are kept).
    #[arg(long, default_value = "out/reproduce")]
    pub out: PathBuf,
    /// Epochs per training (the runs stop early on a flat validation loss).
    #[arg(long, default_value_t = 30)]
    pub epochs: usize,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Backbone ONNX.
    #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
    pub backbone: PathBuf,
}

fn ensure_data(set: &str, dir: &Path, recovery: bool, seed: u64, backbone: &Path) -> Result<()> {
    if !dir.join("manifest.json").exists() {
        eprintln!("recording {set} into {}", dir.display());
        crossroom_tools::record::record(
            &crossroom_tools::record::DatasetSpec::set(set, seed),
            dir,
            std::thread::available_parallelism().map_or(1, |n| n.get()),
            &|_, _| {},
        )?;
    }
    if !dir.join("features.json").exists() {
        eprintln!("featurising {}", dir.display());
        featurise(dir, backbone, recovery)?;
    }
    Ok(())
}

/// One trained variant of a table.
struct Variant {
    name: String,
    net: NetKind,
    scheme: Scheme,
    window: usize,
    input: InputKind,
    recovery: bool,
    paper: &'static str,
    /// Frame stride and image augmentation factor (end-to-end fc) and most epochs, where
    /// they differ from the defaults.
    stride: usize,
    augment: usize,
    epochs: Option<usize>,
    /// Appearance augmentation: also train on the data set's flights under this many new
    /// looks (0: none, as in the paper).
    looks: usize,
}

fn variant(
    name: &str,
    net: NetKind,
    scheme: Scheme,
    window: usize,
    input: InputKind,
    recovery: bool,
    paper: &'static str,
) -> Variant {
    Variant {
        name: name.into(),
        net,
        scheme,
        window,
        input,
        recovery,
        paper,
        stride: 1,
        augment: 1,
        epochs: None,
        looks: 0,
    }
}

fn train_variant(
    v: &Variant,
    data: &Path,
    out: &Path,
    epochs: usize,
    seed: u64,
    val_fraction: f64,
    backbone: &Path,
) -> Result<(PathBuf, f64)> {
    let run = out.join(&v.name);
    let model = run.join("model.onnx");
    if !model.exists() {
        let mut dirs = vec![data.to_path_buf()];
        if v.looks > 0 {
            let name = format!("{}-looks{}", data.file_name().and_then(|n| n.to_str()).unwrap_or("data"), v.looks);
            let prep = Prep { input: InputKind::Features, backbone, recovery: v.recovery };
            dirs.push(ensure_looks(data, &out.join(name), v.looks, looks_seed(seed, 0), &prep)?);
        }
        train(TrainArgs {
            net: v.net,
            scheme: v.scheme,
            window: v.window,
            input: v.input,
            recovery: v.recovery,
            frame_stride: v.stride,
            augment: v.augment,
            epochs: v.epochs.map_or(epochs, |e| e.min(epochs)),
            val_fraction,
            seed,
            ..TrainArgs::defaults(dirs, run.clone())
        })?;
    }
    let card: serde_json::Value = serde_json::from_slice(&std::fs::read(model.with_extension("json"))?)?;
    Ok((model, card["metrics"]["val_loss"].as_f64().unwrap_or(f64::NAN)))
}

/// `crossroom reproduce`: the paper's experiments from recording to markdown tables and
/// figures.
pub fn reproduce(a: ReproduceArgs) -> Result<()> {
    use InputKind::{Depth, Features};
    use NetKind::{Fc, Fc5, Lstm};
    use Scheme::{FBptt, STbptt, WwTbptt};
    std::fs::create_dir_all(&a.out)?;
    let t0 = Instant::now();
    match a.table {
        1 => {
            let data = a.out.join("data-rc1");
            ensure_data("rc1", &data, false, a.seed, &a.backbone)?;
            let variants = vec![
                variant("fc-features", Fc, WwTbptt, 20, Features, false, "inception FC 18/18"),
                variant("fc-depth", Fc, WwTbptt, 20, Depth, false, "depth FC 2/18"),
                variant("lstm-depth-ww20", Lstm, WwTbptt, 20, Depth, false, "depth LSTM 3/18"),
                // Whole trajectories of ~875 frames: about 80 s an epoch here, so fewer epochs.
                Variant {
                    epochs: Some(FBPTT_EPOCHS),
                    ..variant("lstm-fbptt", Lstm, FBptt, 20, Features, false, "LSTM F-BPTT 0/18")
                },
                variant("lstm-stbptt20", Lstm, STbptt, 20, Features, false, "LSTM S-TBPTT 18/18"),
                variant("lstm-ww5", Lstm, WwTbptt, 5, Features, false, "w=5 18/18"),
                variant("lstm-ww10", Lstm, WwTbptt, 10, Features, false, "w=10 17/18"),
                variant("lstm-ww20", Lstm, WwTbptt, 20, Features, false, "WW-TBPTT w=20 18/18"),
                variant("lstm-ww40", Lstm, WwTbptt, 40, Features, false, "w=40 18/18"),
                // The end-to-end fc on 128 × 72 RGB: every 8th frame and 8 epochs, which is
                // what a 2-core CPU trains in about 20 minutes (the paper: 6.5 h on a GPU).
                Variant {
                    stride: E2E_FRAME_STRIDE,
                    epochs: Some(E2E_EPOCHS),
                    ..variant("e2e-fc", Fc, WwTbptt, 20, InputKind::Rgb, false, "end FC 4/18")
                },
                // The same frames, each seen 8 times an epoch (mirrored and photometric
                // changes): 8 times the cost of an epoch, so fewer epochs.
                Variant {
                    stride: E2E_FRAME_STRIDE,
                    augment: E2E_AUGMENT,
                    epochs: Some(E2E_AUGMENTED_EPOCHS),
                    ..variant("e2e-fc-augmented", Fc, WwTbptt, 20, InputKind::Rgb, false, "end FC augmented 12/18")
                },
            ];
            if !data.join("rgb.json").exists() {
                eprintln!("rendering 128x72 RGB for the end-to-end network into {}", data.display());
                render_rgb(&data, false)?;
            }
            let mut md = String::from(
                "# Table 1 — RC1, 18 rooms from x = 0, z = 1.5 (float ONNX in process)\n\n| network | validation loss | success | imitation loss | max y | paper |\n|---|---|---|---|---|---|\n",
            );
            let mut all = Vec::new();
            for v in &variants {
                let (model, val) = train_variant(v, &data, &a.out, a.epochs, a.seed, 0.1, &a.backbone)?;
                let flights = eval_rooms(&model, "rc1", &a.backbone)?;
                let (k, n, l, y) = summary(&flights);
                md += &format!("| {} | {val:.4} | {k}/{n} | {l:.3} | {y:.1} | {} |\n", v.name, v.paper);
                write_atomic(&a.out.join("table1.md"), md.as_bytes())?;
                all.push((v.name.clone(), flights));
            }
            md += &format!(
                "\nThe end-to-end fc trains on every {E2E_FRAME_STRIDE}th frame for at most {E2E_EPOCHS} epochs; augmented, each of those frames {E2E_AUGMENT} times an epoch (at random mirrored, and under random exposure, contrast, colour and noise) for at most {E2E_AUGMENTED_EPOCHS} epochs. Wall time {:.0} s on {}.\n",
                t0.elapsed().as_secs_f64(),
                machine()
            );
            write_atomic(&a.out.join("table1.md"), md.as_bytes())?;
            plot_flights("Table 1 networks on RC1", &room_list("rc1")?, Start::TEST, &all, &a.out.join("table1.png"))?;
            print!("{md}");
        }
        2 => {
            let data = a.out.join("data-rc2");
            ensure_data("rc2", &data, true, a.seed, &a.backbone)?;
            let mut variants = Vec::new();
            // The paper's Table 2: success known (unknown), without and with recovery cameras.
            let rows: [(&str, NetKind, Scheme, [&'static str; 2]); 4] = [
                ("fc", Fc, WwTbptt, ["FC 1/5 (0/4)", "FC with recovery 3/5 (1/4)"]),
                ("fc5", Fc5, WwTbptt, ["5-FC 1/5 (0/4)", "5-FC with recovery 2/5 (0/4)"]),
                ("lstm-stbptt", Lstm, STbptt, ["S-TBPTT 2/5 (0/4)", "S-TBPTT with recovery 2/5 (2/4)"]),
                ("lstm-ww", Lstm, WwTbptt, ["WW-TBPTT 2/5 (0/4)", "WW-TBPTT with recovery 2/5 (1/4)"]),
            ];
            for recovery in [false, true] {
                let r = if recovery { "-recovery" } else { "" };
                for (name, net, scheme, paper) in rows {
                    variants.push(variant(
                        &format!("{name}{r}"),
                        net,
                        scheme,
                        20,
                        Features,
                        recovery,
                        paper[recovery as usize],
                    ));
                }
            }
            // Not in the paper: the same flights under RC2_LOOKS new looks each.
            for (name, net) in [("fc-recovery", Fc), ("lstm-ww-recovery", Lstm)] {
                variants.push(Variant {
                    looks: RC2_LOOKS,
                    ..variant(
                        &format!("{name}-looks{RC2_LOOKS}"),
                        net,
                        WwTbptt,
                        20,
                        Features,
                        true,
                        "— (not in the paper)",
                    )
                });
            }
            let mut md = String::from(
                "# Table 2 — RC2, known (5) and unknown (4) rooms from x = 0, z = 1.5 (float ONNX in process)\n\n| network | known | unknown | imitation loss known | unknown | paper known (unknown) |\n|---|---|---|---|---|---|\n",
            );
            for v in &variants {
                // Five training rooms: no room is held out; the lowest training loss is kept.
                let (model, _) = train_variant(v, &data, &a.out, a.epochs, a.seed, 0.0, &a.backbone)?;
                let (k, kn, kl, _) = summary(&eval_rooms(&model, "rc2-known", &a.backbone)?);
                let (u, un, ul, _) = summary(&eval_rooms(&model, "rc2-unknown", &a.backbone)?);
                md += &format!("| {} | {k}/{kn} | {u}/{un} | {kl:.3} | {ul:.3} | {} |\n", v.name, v.paper);
                write_atomic(&a.out.join("table2.md"), md.as_bytes())?;
            }
            for finetune in [false, true] {
                let name = if finetune { "dagger-finetune" } else { "dagger-scratch" };
                let results = dagger(DaggerArgs {
                    data: vec![data.clone()],
                    net: Lstm,
                    input: InputKind::Features,
                    frame_stride: 1,
                    augment: 1,
                    student: None,
                    scheme: WwTbptt,
                    window: 20,
                    recovery: true,
                    iterations: 3,
                    rooms_per_iteration: 2,
                    rooms: "rc2-dagger".into(),
                    finetune,
                    epochs: a.epochs,
                    lr: 1e-3,
                    seed: a.seed,
                    known: "rc2-known".into(),
                    unknown: "rc2-unknown".into(),
                    looks: 0,
                    backbone: a.backbone.clone(),
                    out: a.out.join(name),
                })?;
                for (i, (known, unknown)) in results.iter().enumerate().skip(1) {
                    let (k, kn, kl, _) = summary(known);
                    let (u, un, ul, _) = summary(unknown);
                    // The paper ran DAgger 1–4 from scratch and DAgger 2 with fine-tuning.
                    let paper = match (i, finetune) {
                        (1, false) => "LSTM DAgger 1 2/5 (1/4)",
                        (2, false) => "LSTM DAgger 2 4/5 (0/4)",
                        (3, false) => "LSTM DAgger 3 2/5 (1/4)",
                        (2, true) => "LSTM DAgger 2 with fine-tuning 4/5 (1/4)",
                        _ => "—",
                    };
                    md += &format!(
                        "| lstm-ww-recovery DAgger {i} ({name}) | {k}/{kn} | {u}/{un} | {kl:.3} | {ul:.3} | {paper} |\n"
                    );
                }
                write_atomic(&a.out.join("table2.md"), md.as_bytes())?;
            }
            md += &format!("\nWall time {:.0} s on {}.\n", t0.elapsed().as_secs_f64(), machine());
            write_atomic(&a.out.join("table2.md"), md.as_bytes())?;
            print!("{md}");
        }
        t => bail!("--table must be 1 or 2, got {t}"),
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn programmatic_training_takes_the_command_lines_defaults() {
        let a = TrainArgs::defaults(vec![PathBuf::from("d")], PathBuf::from("o"));
        assert_eq!((a.data, a.out), (vec![PathBuf::from("d")], PathBuf::from("o")));
        assert_eq!(
            (a.net, a.scheme, a.window, a.batch, a.epochs, a.patience),
            (NetKind::Lstm, Scheme::WwTbptt, 20, 32, 30, 5)
        );
        assert_eq!((a.lr, a.lr_decay, a.clip, a.val_fraction), (1e-3, 0.9, 5.0, 0.1));
        assert!(a.resume && a.init.is_none() && a.hidden.is_none() && !a.recovery);
    }
}
