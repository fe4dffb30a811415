//! `crossroom train`: a control network on featurised data sets → `model.onnx` with its
//! model card `model.json`, `loss.png` (train, validation, predict-the-mean), `history.csv`
//! and `checkpoints/` (resumable).

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use crossroom_sitl::plot::plot_lines;
use crossroom_train::net::{Arch, FrozenEncoder, NetConfig};
use crossroom_train::{
    Checkpoints, ClipScope, ComputeBackend, ControlLoss, Sampling, Scheme, TrainConfig, TrainReport, onnx,
};
use plotters::style::RGBColor;

use crate::card::{DataRecord, Metrics, ModelCard, TrainingRecord, finite};
use crate::dataset::Manifest;
use crate::progress::machine;
use crate::sequences::{AuxLabels, InputKind, data_input, load_data_sets, load_encoded_data_sets};

/// Every setting of a training run but its data and output (all `Copy`, so that other steps
/// — DAgger, reproduce — and the command line share one set of defaults, [`Self::DEFAULT`]).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TrainSettings {
    /// Network (lstm).
    pub net: Arch,
    /// LSTM scheme (ww-tbptt).
    pub scheme: Scheme,
    /// Window of the truncated schemes (20; the paper's 5, 10, 20, 40).
    pub window: usize,
    /// What the network sees (backbone features).
    pub input: InputKind,
    /// Keep every K-th frame (1; the end-to-end fc only).
    pub frame_stride: usize,
    /// Image augmentation factor (1: none; the end-to-end fc only).
    pub augment: usize,
    /// Add the recovery cameras' views and labels (no).
    pub recovery: bool,
    /// Most epochs (30).
    pub epochs: usize,
    /// Frames (fc, fc5) or windows (lstm) per batch (32).
    pub batch: usize,
    /// Initial learning rate (1e-3).
    pub lr: f64,
    /// Learning-rate factor per epoch (0.9).
    pub lr_decay: f64,
    /// Gradient clipping, L2 norm (5).
    pub clip: f32,
    /// Stop after this many epochs without a better validation loss (5).
    pub patience: usize,
    /// Hidden width (the paper's: 400 for fc, 100 otherwise).
    pub hidden: Option<usize>,
    /// Fraction of trajectories held out for validation (0.1).
    pub val_fraction: f64,
    /// Seed (0).
    pub seed: u64,
    /// How the truncated schemes draw their windows (crossroom's).
    pub sampling: Sampling,
    /// The decay starts after this epoch (0; see [`TrainConfig::lr_hold`]).
    pub lr_hold: usize,
    /// What the gradient clipping bounds (each tensor's norm).
    pub clip_scope: ClipScope,
    /// Initial weights uniform in ± this (None: ±1/√fan-in).
    pub init_scale: Option<f32>,
    /// Where the training computes (burn-flex on the CPU).
    pub backend: ComputeBackend,
    /// Weight of the auxiliary depth loss (0: none; the end-to-end fc only, on data sets
    /// with depth labels; see [`TrainConfig::depth_aux`]).
    pub depth_aux: f32,
    /// Weight of the auxiliary pose loss (0: none; the end-to-end fc only; see
    /// [`TrainConfig::pose_aux`]).
    pub pose_aux: f32,
    /// The control loss descended (the paper's ‖e‖₂; see [`ControlLoss`]).
    pub loss: ControlLoss,
}

impl TrainSettings {
    /// The defaults: the paper's networks, Adam at lr 1e-3 ×0.9 per epoch, clip 5 (the
    /// authors used lr 1e-4 ×0.87; the larger rate converges in far fewer epochs here).
    pub const DEFAULT: TrainSettings = TrainSettings {
        net: Arch::Lstm,
        scheme: Scheme::WwTbptt,
        window: 20,
        input: InputKind::Features,
        frame_stride: 1,
        augment: 1,
        recovery: false,
        epochs: 30,
        batch: 32,
        lr: 1e-3,
        lr_decay: 0.9,
        clip: 5.0,
        patience: 5,
        hidden: None,
        val_fraction: 0.1,
        seed: 0,
        sampling: Sampling::Crossroom,
        lr_hold: 0,
        clip_scope: ClipScope::PerTensor,
        init_scale: None,
        backend: ComputeBackend::Flex,
        depth_aux: 0.0,
        pose_aux: 0.0,
        loss: ControlLoss::Norm,
    };

    /// The authors' settings, as far as the paper and their code (`kkelchte/autopilot_p2_t7`
    /// at 97d8c70: `pilot_model.py`, `pilot_train.py`, `pilot_data.py`, `pilot_settings.py`,
    /// `condor_task.sh`) say: Adam at lr 1e-4, held through epoch 50 (their `max_epoch`) and then
    /// divided by 1.15 an epoch up to 100 (`max_max_epoch`); gradients clipped to a global
    /// norm of 5; weights uniform in ±0.1, forget bias 0.9; windows of 20 in batches of 5
    /// (their "hard" lstm runs) drawn as their code draws them ([`Sampling::Paper`]). Early
    /// stopping is ours (their code trains to the last epoch): 20 epochs without a better
    /// validation loss. Their fc batch is not in the code; it keeps ours (32).
    pub const PAPER: TrainSettings = TrainSettings {
        epochs: 100,
        batch: PAPER_LSTM_BATCH,
        lr: 1e-4,
        lr_decay: 1.0 / 1.15,
        clip: 5.0,
        patience: 20,
        sampling: Sampling::Paper,
        lr_hold: 50,
        clip_scope: ClipScope::Global,
        init_scale: Some(0.1),
        ..TrainSettings::DEFAULT
    };

    /// `self` with the optimisation settings of `preset` (the network, its input, scheme,
    /// window and seed stay).
    pub fn with_preset(self, preset: Preset) -> TrainSettings {
        let p = match preset {
            Preset::Crossroom => TrainSettings::DEFAULT,
            Preset::Paper => TrainSettings::PAPER,
        };
        let batch = match (self.net, preset) {
            (Arch::Lstm, _) => p.batch,
            (_, Preset::Crossroom) if self.input != InputKind::Rgb => FRAME_BATCH,
            _ => TrainSettings::DEFAULT.batch,
        };
        TrainSettings {
            epochs: p.epochs,
            batch,
            lr: p.lr,
            lr_decay: p.lr_decay,
            clip: p.clip,
            patience: p.patience,
            sampling: p.sampling,
            lr_hold: p.lr_hold,
            clip_scope: p.clip_scope,
            init_scale: p.init_scale,
            ..self
        }
    }
}

/// Optimisation options given beside a preset (on a command line): each one that is set
/// wins over the preset's.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Overrides {
    /// Window sampling.
    pub sampling: Option<Sampling>,
    /// Most epochs.
    pub epochs: Option<usize>,
    /// Initial learning rate.
    pub lr: Option<f64>,
    /// Batch.
    pub batch: Option<usize>,
    /// Learning-rate factor per epoch.
    pub lr_decay: Option<f64>,
    /// Gradient clipping.
    pub clip: Option<f32>,
    /// Early-stopping patience.
    pub patience: Option<usize>,
}

impl TrainSettings {
    /// `self` under `preset`, then with every option of `given` that is set.
    pub fn with_preset_and(self, preset: Preset, given: Overrides) -> TrainSettings {
        let s = self.with_preset(preset);
        TrainSettings {
            sampling: given.sampling.unwrap_or(s.sampling),
            epochs: given.epochs.unwrap_or(s.epochs),
            lr: given.lr.unwrap_or(s.lr),
            batch: given.batch.unwrap_or(s.batch),
            lr_decay: given.lr_decay.unwrap_or(s.lr_decay),
            clip: given.clip.unwrap_or(s.clip),
            patience: given.patience.unwrap_or(s.patience),
            ..s
        }
    }
}

/// The batch of the frame-wise networks (fc, fc5) on backbone features or depth under the
/// crossroom preset. At 64 rather than 32, burn's per-step work (Adam's elementwise passes,
/// thread wake-ups) is spread over twice the frames: `crossroom train --net fc` on RC1, 20
/// epochs, took 120–130 s against 207–233 s, with validation losses 0.0335, 0.0342, 0.0327
/// against 0.0342, 0.0359, 0.0332 for seeds 0, 1, 2 (`docs/benchmarks.md`). The end-to-end
/// fc keeps 32: its step is the convolutions', not the optimiser's.
pub const FRAME_BATCH: usize = 64;

/// The batch of the authors' lstm runs (`condor_task.sh`: `bsize='5'`).
pub const PAPER_LSTM_BATCH: usize = 5;

/// A named set of optimisation settings; options given beside it win.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Preset {
    /// crossroom's defaults: lr 1e-3 ×0.9 an epoch, 30 epochs, batch 32 ([`FRAME_BATCH`]
    /// for fc and fc5 on features or depth), early stopping after 5 (they converge in far
    /// fewer epochs here).
    #[default]
    Crossroom,
    /// The authors' ([`TrainSettings::PAPER`]).
    Paper,
}

impl fmt::Display for Preset {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Preset::Crossroom => "crossroom",
            Preset::Paper => "paper",
        })
    }
}

impl std::str::FromStr for Preset {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "crossroom" => Ok(Preset::Crossroom),
            "paper" => Ok(Preset::Paper),
            _ => Err(format!("unknown preset `{s}` (expected crossroom or paper)")),
        }
    }
}

impl Default for TrainSettings {
    fn default() -> Self {
        Self::DEFAULT
    }
}

/// What `crossroom train` does.
#[derive(Debug, Clone)]
pub struct TrainOptions {
    /// Featurised data sets (several are aggregated).
    pub data: Vec<PathBuf>,
    /// Output directory.
    pub out: PathBuf,
    /// Start from this ONNX policy (fine-tuning).
    pub init: Option<PathBuf>,
    /// Continue from the checkpoints in `out`.
    pub resume: bool,
    /// Freeze the convolution encoder of this end-to-end ONNX policy and train only a new
    /// head (`settings.net`) on its features (the data sets hold RGB images, `--input rgb`);
    /// the shipped policy is that encoder with the head.
    pub encoder: Option<PathBuf>,
    /// The rest.
    pub settings: TrainSettings,
}

impl TrainOptions {
    /// Train on `data` into `out` with the default settings, from scratch.
    pub fn new(data: Vec<PathBuf>, out: PathBuf) -> Self {
        TrainOptions { data, out, init: None, resume: false, encoder: None, settings: TrainSettings::DEFAULT }
    }
}

/// What a training run produced.
#[derive(Debug)]
pub struct TrainOutcome {
    /// `model.onnx`.
    pub model: PathBuf,
    /// Its card.
    pub card: ModelCard,
    /// Losses per epoch and the kept weights.
    pub report: TrainReport,
    /// Whether anything was held out for validation.
    pub validated: bool,
    /// Wall time (s).
    pub wall_s: f64,
}

impl fmt::Display for TrainOutcome {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        let r = &self.report;
        write!(
            f,
            "{}: best {} loss {:.4} (epoch {}, predict-the-mean {:.4}); {} epochs in {:.0} s, {:.0} samples/s → {}",
            self.card.architecture.kind,
            if self.validated { "validation" } else { "training" },
            r.best_val,
            r.best_epoch,
            r.baseline_val,
            r.history.len(),
            self.wall_s,
            r.history.last().map_or(0.0, |e| e.samples_per_s),
            self.model.display()
        )
    }
}

/// The data sets as the card records them (from their typed manifests). A data set with a
/// flight in `rc2-val`, `rc2-val2` or `rc2-test100` is refused: nothing trains on those rooms.
fn data_records(dirs: &[PathBuf]) -> Result<Vec<DataRecord>> {
    dirs.iter()
        .map(|d| {
            let m = Manifest::read(d)?;
            crate::rooms::refuse_held_out(m.trajectories.iter().map(|e| e.room.as_str()), "train")
                .with_context(|| format!("data set {}", d.display()))?;
            Ok(DataRecord {
                dir: d.display().to_string(),
                spec: Some(m.spec),
                spec_hash: Some(m.spec_hash),
                frames: Some(m.frames),
                trajectories: Some(m.trajectories.len()),
            })
        })
        .collect()
}

/// The network a run trains on `data` with `s`.
fn net_config(data: &[PathBuf], s: &TrainSettings) -> Result<NetConfig> {
    let first = data.first().context("no data set (--data)")?;
    let input = data_input(first, s.input)?;
    for d in &data[1..] {
        let other = data_input(d, s.input)?;
        if other != input {
            bail!("{} holds {other}, {} holds {input}: train on data sets of one input", d.display(), first.display());
        }
    }
    let mut net = match input.image() {
        Some((w, h)) => NetConfig::end_to_end(s.net, w, h)?,
        None => NetConfig::paper(s.net, input),
    };
    if let Some(h) = s.hidden {
        net.hidden = h;
    }
    Ok(net)
}

/// `crossroom train`.
pub fn train(o: &TrainOptions) -> Result<TrainOutcome> {
    let s = &o.settings;
    if !(0.0..1.0).contains(&s.val_fraction) {
        bail!("--val-fraction must be in [0, 1), got {}", s.val_fraction);
    }
    if s.frame_stride == 0 || (s.frame_stride > 1 && (s.input != InputKind::Rgb || s.net == Arch::Lstm)) {
        bail!("--frame-stride {} is for the end-to-end fc (--input rgb --net fc) only, and at least 1", s.frame_stride);
    }
    if s.augment == 0 || (s.augment > 1 && (s.input != InputKind::Rgb || s.net != Arch::Fc)) {
        bail!("--augment {} is for the end-to-end fc (--input rgb --net fc) only, and at least 1", s.augment);
    }
    if !(s.depth_aux >= 0.0 && s.depth_aux.is_finite())
        || (s.depth_aux > 0.0 && (s.input != InputKind::Rgb || s.net != Arch::Fc || o.encoder.is_some()))
    {
        bail!(
            "--depth-aux {} shapes the encoder of the end-to-end fc (--input rgb --net fc, no --encoder), and is 0 or more",
            s.depth_aux
        );
    }
    if !(s.pose_aux >= 0.0 && s.pose_aux.is_finite())
        || (s.pose_aux > 0.0 && (s.input != InputKind::Rgb || s.net != Arch::Fc || o.encoder.is_some()))
    {
        bail!(
            "--pose-aux {} shapes the encoder of the end-to-end fc (--input rgb --net fc, no --encoder), and is 0 or more",
            s.pose_aux
        );
    }
    let t0 = Instant::now();
    let records = data_records(&o.data)?;
    let mut net = net_config(&o.data, s)?;
    let frozen = match &o.encoder {
        Some(p) => Some(frozen_encoder(p, &net, s)?),
        None => None,
    };
    let all = match &frozen {
        Some(e) => {
            let head = NetConfig::paper(s.net, e.head_input()?);
            net = NetConfig { hidden: s.hidden.unwrap_or(head.hidden), ..head };
            eprintln!("encoding the data sets' images with the frozen encoder ({} features an image)", e.features());
            load_encoded_data_sets(&o.data, s.recovery, e)?
        }
        None => {
            let labels = AuxLabels { depth: s.depth_aux > 0.0, pose: s.pose_aux > 0.0 };
            load_data_sets(&o.data, s.input, s.recovery, s.frame_stride, labels)?
        }
    };
    // Moved, not copied: the features of many rooms are held once.
    let (train_set, val) = all.into_split(s.val_fraction, s.seed);
    let cfg = TrainConfig {
        net,
        scheme: s.scheme,
        window: s.window,
        batch: s.batch,
        epochs: s.epochs,
        lr: s.lr,
        lr_decay: s.lr_decay,
        clip: s.clip,
        patience: s.patience,
        seed: s.seed,
        augment: s.augment,
        sampling: s.sampling,
        lr_hold: s.lr_hold,
        clip_scope: s.clip_scope,
        init_scale: s.init_scale,
        depth_aux: s.depth_aux,
        pose_aux: s.pose_aux,
        loss: s.loss,
    };
    let init = match &o.init {
        Some(p) => {
            let policy =
                onnx::import(&crate::export::read_model_file(p).with_context(|| format!("reading {}", p.display()))?)
                    .with_context(|| format!("--init {}", p.display()))?;
            Some(match &frozen {
                Some(e) => e.head_of(&policy).with_context(|| format!("--init {}", p.display()))?,
                None => policy,
            })
        }
        None => None,
    };
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    eprintln!(
        "training {} ({}) on {} sequences / {} frames of {}, validating on {} / {} frames",
        cfg.net.kind,
        if cfg.net.kind == Arch::Lstm { cfg.scheme.to_string() } else { "frames".into() },
        train_set.seqs.len(),
        train_set.frames(),
        cfg.net.input,
        val.seqs.len(),
        val.frames()
    );
    let ck = Checkpoints { dir: Some(o.out.join("checkpoints")), resume: o.resume };
    let report = crossroom_train::train(&cfg, &train_set, &val, init.as_ref(), &ck, &s.backend.device()?)?;
    let wall_s = t0.elapsed().as_secs_f64();
    write_history(&o.out, &report, &cfg, !val.seqs.is_empty())?;
    let (policy, architecture) = match &frozen {
        Some(e) => {
            let p = e.compose(&report.policy)?;
            let arch = NetConfig { input: p.input, ..cfg.net };
            (p, arch)
        }
        None => (report.policy.clone(), cfg.net),
    };
    let mut card = ModelCard::new(architecture);
    card.frame_stride = s.frame_stride;
    card.recovery_cameras = s.recovery;
    card.training = Some(TrainingRecord {
        config: cfg.clone(),
        data: records,
        train_sequences: train_set.seqs.len(),
        train_frames: train_set.frames(),
        val_sequences: val.seqs.len(),
        val_frames: val.frames(),
        init: o.init.as_ref().map(|p| p.display().to_string()),
        frozen_encoder: o.encoder.as_ref().map(|p| p.display().to_string()),
        backend: s.backend,
        epochs_run: report.history.len(),
        stopped_early: report.stopped_early,
        wall_s,
        machine: machine(),
    });
    card.metrics = Metrics {
        best_epoch: Some(report.best_epoch),
        val_loss: finite(report.best_val),
        val_loss_predict_mean: finite(report.baseline_val),
        ..Metrics::default()
    };
    let model = o.out.join("model.onnx");
    let card = crate::export::write_policy(&model, &policy, card)?;
    Ok(TrainOutcome { model, card, report, validated: !val.seqs.is_empty(), wall_s })
}

/// The encoder of the end-to-end policy at `path`, frozen, checked against the data sets'
/// images (`net`, the network their input would make).
fn frozen_encoder(path: &Path, net: &NetConfig, s: &TrainSettings) -> Result<FrozenEncoder> {
    if s.input != InputKind::Rgb || s.frame_stride != 1 || s.augment != 1 {
        bail!("--encoder trains a head on the images of RGB data sets (--input rgb), every frame, not augmented");
    }
    let bytes = crate::export::read_model_file(path).with_context(|| format!("reading {}", path.display()))?;
    let policy = onnx::import(&bytes).with_context(|| format!("--encoder {}", path.display()))?;
    if policy.input != net.input {
        bail!("--encoder {} takes {}, the data sets hold {}", path.display(), policy.input, net.input);
    }
    FrozenEncoder::of(&policy).with_context(|| format!("--encoder {}", path.display()))
}

/// `loss.png` and `history.csv`.
fn write_history(out: &Path, report: &TrainReport, cfg: &TrainConfig, validated: bool) -> Result<()> {
    let curve = |f: fn(&crossroom_train::EpochStats) -> f64| {
        report.history.iter().map(|e| (e.epoch as f32 + 1.0, f(e) as f32)).collect::<Vec<_>>()
    };
    let mut series = vec![("train".to_string(), RGBColor(30, 90, 220), curve(|e| e.train_loss))];
    if validated {
        series.push(("validation".into(), RGBColor(220, 60, 40), curve(|e| e.val_loss)));
        let b = report.baseline_val as f32;
        series.push((
            "predict the mean".into(),
            RGBColor(120, 120, 120),
            vec![(0.0, b), (report.history.len() as f32, b)],
        ));
    }
    let title = format!("{} {} — loss (mean ‖target − prediction‖)", cfg.net.kind, cfg.scheme);
    plot_lines(&title, "epoch", "loss", &series, &out.join("loss.png")).context("writing loss.png")?;
    let mut csv = String::from("epoch,train_loss,val_loss,lr,samples_per_s,replay_s,seconds\n");
    for e in &report.history {
        csv += &format!(
            "{},{:.6},{:.6},{:.3e},{:.1},{:.2},{:.2}\n",
            e.epoch, e.train_loss, e.val_loss, e.lr, e.samples_per_s, e.replay_s, e.seconds
        );
    }
    crossroom_io::write_atomic(&out.join("history.csv"), csv.as_bytes())?;
    Ok(())
}

/// Line colours of runs in a curves figure.
pub const PALETTE: [RGBColor; 11] = [
    RGBColor(31, 119, 180),
    RGBColor(255, 127, 14),
    RGBColor(44, 160, 44),
    RGBColor(214, 39, 40),
    RGBColor(148, 103, 189),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
    RGBColor(23, 190, 207),
    RGBColor(0, 0, 0),
];

/// `(epoch, validation loss)` of a training run, from its `history.csv` (epochs from 1).
pub fn validation_curve(run: &Path) -> Result<Vec<(f32, f32)>> {
    let path = run.join("history.csv");
    let text = std::fs::read_to_string(&path).with_context(|| format!("reading {}", path.display()))?;
    text.lines()
        .skip(1)
        .map(|l| {
            let f: Vec<&str> = l.split(',').collect();
            match (f.first().map(|v| v.parse::<f32>()), f.get(2).map(|v| v.parse::<f32>())) {
                (Some(Ok(e)), Some(Ok(v))) => Ok((e + 1.0, v)),
                _ => bail!("{}: `{l}` is not epoch,train_loss,val_loss,…", path.display()),
            }
        })
        .collect()
}

/// `crossroom curves`: the validation loss per epoch of several training runs in one
/// figure, each labelled with its directory's name.
pub fn plot_validation_curves(runs: &[PathBuf], out: &Path) -> Result<()> {
    if runs.is_empty() {
        bail!("no runs to plot");
    }
    let series = runs
        .iter()
        .enumerate()
        .map(|(k, r)| {
            let name = r.file_name().map_or_else(|| r.display().to_string(), |n| n.to_string_lossy().to_string());
            Ok((name, PALETTE[k % PALETTE.len()], validation_curve(r)?))
        })
        .collect::<Result<Vec<_>>>()?;
    plot_lines("validation loss per epoch", "epoch", "validation loss", &series, out)
        .with_context(|| format!("writing {}", out.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_give_each_network_its_batch() {
        let on = |net, input, preset| TrainSettings { net, input, ..TrainSettings::DEFAULT }.with_preset(preset).batch;
        use {Arch::*, InputKind::*, Preset::*};
        assert_eq!(on(Fc, Features, Crossroom), FRAME_BATCH);
        assert_eq!(on(Fc5, Depth, Crossroom), FRAME_BATCH);
        assert_eq!(on(Fc, Rgb, Crossroom), 32, "the end-to-end fc keeps 32");
        assert_eq!(on(Lstm, Features, Crossroom), 32);
        assert_eq!(on(Lstm, Features, Paper), PAPER_LSTM_BATCH);
        assert_eq!(on(Fc, Features, Paper), 32, "the paper preset's fc keeps 32");
        // A batch given on the command line wins.
        let given = Overrides { batch: Some(7), ..Overrides::default() };
        let s = TrainSettings { net: Fc, ..TrainSettings::DEFAULT }.with_preset_and(Crossroom, given);
        assert_eq!(s.batch, 7);
    }
}
