//! Training: Adam with learning-rate decay and gradient clipping on the paper's loss (the
//! 2-norm of target − prediction, averaged over time and batch), a validation split by
//! trajectory, early stopping, resumable checkpoints, and the three LSTM schemes.

use burn::grad_clipping::GradientClippingConfig;
use burn::module::{Module, ModuleVisitor, Param};
use burn::optim::{AdamConfig, GradientsParams, ModuleOptimizer};
use burn::tensor::{Device, Tensor, TensorData};
use crossroom_firmware::policy::CONTROLS;
use crossroom_firmware::policy::float::FloatPolicy;
use indicatif::{ProgressBar, ProgressStyle};
use rand::seq::SliceRandom;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use std::fmt;
use std::path::PathBuf;
use std::str::FromStr;
use std::time::Instant;

use crate::checkpoint::{self, CheckpointState};
use crate::net::{Arch, ControlNet, DEPTH_PIXELS, DEPTH_RANGE_M, LayerState, NetConfig, NetState, POSE_TARGETS};
use crate::{TrainError, onnx};

/// One trajectory's inputs and targets.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// `[T][D]` inputs, row-major.
    pub x: Vec<f32>,
    /// `[T][6]` target controls, row-major.
    pub y: Vec<f32>,
    /// Which recorded trajectory it comes from (recovery views share their trajectory's id),
    /// so the validation split never leaks a trajectory.
    pub source: usize,
    /// `[T][DEPTH_PIXELS]` the expert's depth image at each frame in metres (the target of
    /// the auxiliary depth loss, [`TrainConfig::depth_aux`]), or empty where there is none
    /// (feature data, recovery views).
    pub depth: Vec<f32>,
    /// `[T][POSE_TARGETS]` the vehicle's heading and lateral offset at each frame
    /// ([`pose_targets`](crate::net::pose_targets), the target of the auxiliary pose loss,
    /// [`TrainConfig::pose_aux`]), or empty where there is none (feature data, recovery
    /// views, whose camera looks elsewhere).
    pub pose: Vec<f32>,
}

impl Sequence {
    /// Frames.
    pub fn len(&self) -> usize {
        self.y.len() / CONTROLS
    }
    /// No frames.
    pub fn is_empty(&self) -> bool {
        self.y.is_empty()
    }
}

/// A training or validation set.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SequenceSet {
    /// Features per frame.
    pub dim: usize,
    /// Sequences.
    pub seqs: Vec<Sequence>,
}

impl SequenceSet {
    /// Frames in all sequences.
    pub fn frames(&self) -> usize {
        self.seqs.iter().map(Sequence::len).sum()
    }

    /// Check shapes: every sequence has `dim` features per frame and 6 targets.
    pub fn validate(&self) -> Result<(), TrainError> {
        if self.seqs.is_empty() || self.frames() == 0 {
            return Err(TrainError::Data("the data set is empty".into()));
        }
        for (i, s) in self.seqs.iter().enumerate() {
            if s.y.len() % CONTROLS != 0 || s.x.len() != s.len() * self.dim {
                return Err(TrainError::Data(format!(
                    "sequence {i}: {} inputs and {} targets do not make frames of {} features and {CONTROLS} controls",
                    s.x.len(),
                    s.y.len(),
                    self.dim
                )));
            }
            if !s.depth.is_empty() && s.depth.len() != s.len() * DEPTH_PIXELS {
                return Err(TrainError::Data(format!(
                    "sequence {i}: {} depth values for {} frames of {DEPTH_PIXELS} pixels",
                    s.depth.len(),
                    s.len()
                )));
            }
            if !s.pose.is_empty() && s.pose.len() != s.len() * POSE_TARGETS {
                return Err(TrainError::Data(format!(
                    "sequence {i}: {} pose values for {} frames of {POSE_TARGETS} targets",
                    s.pose.len(),
                    s.len()
                )));
            }
            if s.x.iter().chain(&s.y).chain(&s.depth).chain(&s.pose).any(|v| !v.is_finite()) {
                return Err(TrainError::Data(format!("sequence {i} holds a non-finite value")));
            }
        }
        Ok(())
    }

    /// Split by source trajectory: about `fraction` of the trajectories (at least one, when
    /// there are two or more) go to validation, chosen by `seed`. The set is copied; see
    /// [`SequenceSet::into_split`] for the same split without the copy.
    pub fn split(&self, fraction: f64, seed: u64) -> (SequenceSet, SequenceSet) {
        self.clone().into_split(fraction, seed)
    }

    /// [`SequenceSet::split`], moving the sequences instead of copying them: a training on a
    /// frozen encoder's features holds them once (1 200 rooms of 2 048 features a frame are
    /// about 11 GB), not twice.
    pub fn into_split(self, fraction: f64, seed: u64) -> (SequenceSet, SequenceSet) {
        let val = self.validation_sources(fraction, seed);
        let dim = self.dim;
        let (v, t): (Vec<_>, Vec<_>) = self.seqs.into_iter().partition(|s| val.contains(&s.source));
        (SequenceSet { dim, seqs: t }, SequenceSet { dim, seqs: v })
    }

    /// The source trajectories [`SequenceSet::into_split`] holds out.
    fn validation_sources(&self, fraction: f64, seed: u64) -> std::collections::BTreeSet<usize> {
        let mut sources: Vec<usize> = self.seqs.iter().map(|s| s.source).collect();
        sources.sort_unstable();
        sources.dedup();
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5b17);
        sources.shuffle(&mut rng);
        let mut n_val = (sources.len() as f64 * fraction).round() as usize;
        if fraction > 0.0 && n_val == 0 && sources.len() > 1 {
            n_val = 1;
        }
        sources.into_iter().take(n_val).collect()
    }

    /// The mean target (the predict-the-mean baseline).
    pub fn mean_target(&self) -> [f32; CONTROLS] {
        let mut m = [0.0f64; CONTROLS];
        let n = self.frames().max(1) as f64;
        for s in &self.seqs {
            for row in s.y.chunks_exact(CONTROLS) {
                for k in 0..CONTROLS {
                    m[k] += row[k] as f64;
                }
            }
        }
        m.map(|v| (v / n) as f32)
    }

    /// The loss of predicting `c` for every frame.
    pub fn constant_loss(&self, c: &[f32; CONTROLS]) -> f64 {
        let mut sum = 0.0f64;
        for s in &self.seqs {
            for row in s.y.chunks_exact(CONTROLS) {
                sum += row.iter().zip(c).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
            }
        }
        sum / self.frames().max(1) as f64
    }
}

/// How the LSTM sees its trajectories.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub enum Scheme {
    /// Full back-propagation through time: a whole trajectory per sample.
    #[serde(rename = "f-bptt")]
    FBptt,
    /// Sequential truncated BPTT: windows of `w` in order, the state carried over.
    #[serde(rename = "s-tbptt")]
    STbptt,
    /// Window-wise truncated BPTT: windows of random length at random positions, each
    /// starting from the state the network reaches by replaying its trajectory up to there
    /// (without gradient; cached, refreshed every epoch).
    #[serde(rename = "ww-tbptt")]
    WwTbptt,
}

impl fmt::Display for Scheme {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Scheme::FBptt => "f-bptt",
            Scheme::STbptt => "s-tbptt",
            Scheme::WwTbptt => "ww-tbptt",
        })
    }
}

impl FromStr for Scheme {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "f-bptt" => Ok(Scheme::FBptt),
            "s-tbptt" => Ok(Scheme::STbptt),
            "ww-tbptt" => Ok(Scheme::WwTbptt),
            _ => Err(format!("unknown scheme `{s}` (expected f-bptt, s-tbptt or ww-tbptt)")),
        }
    }
}

/// How the truncated schemes draw their windows in an epoch.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Sampling {
    /// crossroom's: S-TBPTT cuts every trajectory into consecutive windows of `w` frames,
    /// each starting in the state the previous one ended in; WW-TBPTT draws frames / `w`
    /// windows of a random length in [w/2, w] at random frames (so trajectories weigh by
    /// their length).
    #[default]
    Crossroom,
    /// The authors' code (`kkelchte/autopilot_p2_t7`, `pilot_data.py`, `pick_sliding_windows`
    /// and `pick_random_windows`): S-TBPTT draws `batch` trajectories at the start of the
    /// epoch (with replacement) and slides a window of `w` frames over them **one frame at
    /// a time**, every window starting in the state replayed with the epoch's starting
    /// weights; WW-TBPTT draws windows of exactly `w` frames, each of a trajectory chosen
    /// uniformly and at a uniform start, at most [`PAPER_WINDOWS_PER_EPOCH`] an epoch.
    Paper,
    /// The authors' scheme with the batch's trajectories at staggered phases: S-TBPTT slides
    /// the same windows over the same trajectories in as many updates as [`Sampling::Paper`],
    /// but trajectory k of B starts k/B of the way through the batch's slide (the longest
    /// trajectory's, its own empty tail included) and wraps round, so
    /// that every update sees starts, walls and goals side by side instead of one phase of
    /// the flight for hundreds of updates. WW-TBPTT is [`Sampling::Paper`]'s (its windows
    /// are drawn at random phases already). An experiment for issue 23, not the paper's.
    PaperStaggered,
}

/// The most windows an epoch of the authors' WW-TBPTT draws (their `max_num_windows`).
pub const PAPER_WINDOWS_PER_EPOCH: usize = 500;

impl fmt::Display for Sampling {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            Sampling::Crossroom => "crossroom",
            Sampling::Paper => "paper",
            Sampling::PaperStaggered => "paper-staggered",
        })
    }
}

impl FromStr for Sampling {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "crossroom" => Ok(Sampling::Crossroom),
            "paper" => Ok(Sampling::Paper),
            "paper-staggered" => Ok(Sampling::PaperStaggered),
            _ => Err(format!("unknown window sampling `{s}` (expected crossroom, paper or paper-staggered)")),
        }
    }
}

/// What gradient clipping bounds.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ClipScope {
    /// The L2 norm of each parameter tensor's gradient (burn's `GradientClipping::Norm`).
    #[default]
    PerTensor,
    /// The L2 norm of all gradients together (TensorFlow's `clip_by_global_norm`, as the
    /// authors' code).
    Global,
}

/// What the control loss charges a frame for its error `e` (target − prediction, the six
/// controls).
///
/// The choice decides which statistic of the expert's labels a network learns where its input
/// does not determine them: the paper's ‖e‖₂ leads to their (geometric) median, ‖e‖₂² to
/// their mean. Where the expert turns hard in a minority of the frames that look alike, the
/// median is "do not turn" and the mean is a turn of that minority's share. (Issue 18 found
/// the lstm head steering at a fifth of the expert's yaw-rate spread on its own flights; the
/// squared error did not change that spread, `docs/results.md`, session 28.)
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ControlLoss {
    /// The paper's: the mean over frames of ‖e‖₂.
    #[default]
    Norm,
    /// The mean over frames of ‖e‖₂² (the squared error summed over the controls).
    Squared,
}

impl ControlLoss {
    /// The paper's loss.
    pub fn is_norm(&self) -> bool {
        *self == ControlLoss::Norm
    }
}

impl fmt::Display for ControlLoss {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(match self {
            ControlLoss::Norm => "norm",
            ControlLoss::Squared => "squared",
        })
    }
}

impl FromStr for ControlLoss {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "norm" => Ok(ControlLoss::Norm),
            "squared" => Ok(ControlLoss::Squared),
            _ => Err(format!("unknown control loss `{s}` (expected norm or squared)")),
        }
    }
}

/// Everything that shapes a training run.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct TrainConfig {
    /// The network.
    pub net: NetConfig,
    /// LSTM scheme (ignored by `fc` and `fc5`).
    pub scheme: Scheme,
    /// Window size for the truncated schemes (the longest window for `ww-tbptt`).
    pub window: usize,
    /// Samples (frames, or windows/trajectories for the LSTM) per step.
    pub batch: usize,
    /// Most epochs.
    pub epochs: usize,
    /// Initial learning rate.
    pub lr: f64,
    /// Learning-rate factor per epoch.
    pub lr_decay: f64,
    /// Gradient clipping (L2 norm per parameter tensor).
    pub clip: f32,
    /// Stop after this many epochs without a better validation loss.
    pub patience: usize,
    /// Seed for initialisation and sampling.
    pub seed: u64,
    /// Image augmentation factor of an end-to-end fc: each frame is trained on this many
    /// times an epoch, once as recorded and otherwise under a random
    /// [`augment_frame`](crate::augment::augment_frame). 1 is none.
    #[serde(default = "no_augmentation")]
    pub augment: usize,
    /// How the truncated schemes draw their windows.
    #[serde(default)]
    pub sampling: Sampling,
    /// The decay starts after this epoch (from 0): lr × decay^max(epoch − lr_hold, 0), the
    /// authors' `lr_decay ** max(epoch_index - max_epoch, 0)` with their `max_epoch` 50. 0:
    /// decay from the second epoch, as before.
    #[serde(default)]
    pub lr_hold: usize,
    /// What `clip` bounds.
    #[serde(default)]
    pub clip_scope: ClipScope,
    /// Initialise the LSTM and dense weights uniformly in ±this (biases 0, forget bias
    /// [`FORGET_BIAS`](crate::net::FORGET_BIAS); the authors' 0.1) instead of ±1/√fan-in.
    #[serde(default)]
    pub init_scale: Option<f32>,
    /// Weight of the auxiliary depth loss of an end-to-end fc (0: none): a dense layer from
    /// the encoder's features predicts the expert's depth image ([`DEPTH_PIXELS`], as a
    /// fraction of [`DEPTH_RANGE_M`]), and its mean squared error times this joins the control
    /// loss. The layer only shapes the encoder: it is not exported, and validation scores
    /// the control loss alone. With [`ClipScope::Global`] the head's gradient counts in the
    /// one norm that is clipped, so a large depth gradient also scales the control's down.
    #[serde(default)]
    pub depth_aux: f32,
    /// Weight of the auxiliary pose loss of an end-to-end fc (0: none): a dense layer from
    /// the encoder's features predicts the vehicle's heading off the room's axis and its
    /// lateral offset ([`pose_targets`](crate::net::pose_targets)), and their mean squared
    /// error times this joins the control loss. Like the depth head, it only shapes the
    /// encoder: it is not exported, and validation scores the control loss alone.
    // (Left out where it is 0, so that the cards of earlier runs read as written.)
    #[serde(default, skip_serializing_if = "is_zero")]
    pub pose_aux: f32,
    /// The control loss descended ([`ControlLoss`]). Whatever it is, the losses a run reports
    /// (training and validation, per epoch) are the paper's ‖e‖₂, comparable across runs.
    // (Left out where it is the paper's, so that the cards of earlier runs read as written.)
    #[serde(default, skip_serializing_if = "ControlLoss::is_norm")]
    pub loss: ControlLoss,
}

fn no_augmentation() -> usize {
    1
}

fn is_zero(w: &f32) -> bool {
    *w == 0.0
}

impl TrainConfig {
    /// Defaults for `net`: the authors' Adam settings with a larger learning rate, which
    /// converges in far fewer epochs on this data (lr 1e-3, decay 0.9 per epoch, clip 5),
    /// window 20, batch 32.
    pub fn new(net: NetConfig) -> Self {
        TrainConfig {
            net,
            scheme: Scheme::WwTbptt,
            window: 20,
            batch: 32,
            epochs: 30,
            lr: 1e-3,
            lr_decay: 0.9,
            clip: 5.0,
            patience: 5,
            seed: 0,
            augment: 1,
            sampling: Sampling::Crossroom,
            lr_hold: 0,
            clip_scope: ClipScope::PerTensor,
            init_scale: None,
            depth_aux: 0.0,
            pose_aux: 0.0,
            loss: ControlLoss::Norm,
        }
    }

    /// The learning rate of `epoch` (from 0): lr × lr_decay^max(epoch − lr_hold, 0).
    pub fn lr_at(&self, epoch: usize) -> f64 {
        self.lr * self.lr_decay.powi(epoch.saturating_sub(self.lr_hold) as i32)
    }

    fn check(&self, data: &SequenceSet) -> Result<(), TrainError> {
        if data.dim != self.net.input_dim() {
            return Err(TrainError::Data(format!(
                "the data set has {} features per frame, the {} network takes {}",
                data.dim,
                self.net.kind,
                self.net.input_dim()
            )));
        }
        if self.batch == 0 || self.window == 0 || self.epochs == 0 {
            return Err(TrainError::Config("batch, window and epochs must be at least 1".into()));
        }
        if !(self.lr > 0.0 && self.lr.is_finite() && self.lr_decay > 0.0 && self.clip > 0.0) {
            return Err(TrainError::Config("lr, lr decay and clip must be positive".into()));
        }
        if let Some(k) = self.init_scale
            && !(k > 0.0 && k.is_finite())
        {
            return Err(TrainError::Config(format!("the initialisation scale must be positive, not {k}")));
        }
        if !(self.depth_aux >= 0.0 && self.depth_aux.is_finite()) {
            return Err(TrainError::Config(format!("the depth loss weight must be 0 or more, not {}", self.depth_aux)));
        }
        if self.depth_aux > 0.0 && (self.net.image().is_none() || self.net.kind != Arch::Fc) {
            return Err(TrainError::Config(format!(
                "the auxiliary depth loss shapes the encoder of an end-to-end fc, not a {} on {}",
                self.net.kind, self.net.input
            )));
        }
        if !(self.pose_aux >= 0.0 && self.pose_aux.is_finite()) {
            return Err(TrainError::Config(format!("the pose loss weight must be 0 or more, not {}", self.pose_aux)));
        }
        if self.pose_aux > 0.0 && (self.net.image().is_none() || self.net.kind != Arch::Fc) {
            return Err(TrainError::Config(format!(
                "the auxiliary pose loss shapes the encoder of an end-to-end fc, not a {} on {}",
                self.net.kind, self.net.input
            )));
        }
        if self.augment == 0 {
            return Err(TrainError::Config("the augmentation factor must be at least 1 (1: none)".into()));
        }
        if self.augment > 1 && (self.net.image().is_none() || self.net.kind != Arch::Fc) {
            return Err(TrainError::Config(format!(
                "image augmentation is for the end-to-end fc, not a {} on {}",
                self.net.kind,
                if self.net.image().is_some() { "images" } else { "features, which cannot be mirrored" }
            )));
        }
        Ok(())
    }
}

/// One epoch's figures.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct EpochStats {
    /// Epoch number, from 0.
    pub epoch: usize,
    /// Mean training loss over the epoch's steps.
    pub train_loss: f64,
    /// Validation loss (NaN without a validation set; JSON has no NaN, so it is written as
    /// null and read back as NaN).
    #[serde(deserialize_with = "crate::checkpoint::nan_if_null")]
    pub val_loss: f64,
    /// Learning rate used.
    pub lr: f64,
    /// Samples (frames for fc/fc5, windows for the LSTM) per second.
    pub samples_per_s: f64,
    /// Seconds spent replaying trajectories for the `ww-tbptt` state cache.
    pub replay_s: f64,
    /// Seconds for the epoch.
    pub seconds: f64,
}

/// The result of a run.
#[derive(Debug, Clone)]
pub struct TrainReport {
    /// Per epoch.
    pub history: Vec<EpochStats>,
    /// Epoch whose weights were kept (lowest validation loss).
    pub best_epoch: usize,
    /// Its validation loss.
    pub best_val: f64,
    /// Validation loss of predicting the training mean.
    pub baseline_val: f64,
    /// The kept weights.
    pub policy: FloatPolicy,
    /// Training stopped early.
    pub stopped_early: bool,
}

/// Where checkpoints go and whether to pick up from them.
#[derive(Debug, Clone, Default)]
pub struct Checkpoints {
    /// Directory (created); `None` for no checkpoints.
    pub dir: Option<PathBuf>,
    /// Continue from the last checkpoint in `dir` if there is one.
    pub resume: bool,
}

/// Train a network on `train`, keep the weights with the best loss on `val`.
///
/// `init` starts from given weights (fine-tuning); it must match `cfg.net`.
pub fn train(
    cfg: &TrainConfig,
    train: &SequenceSet,
    val: &SequenceSet,
    init: Option<&FloatPolicy>,
    ckpt: &Checkpoints,
    device: &Device,
) -> Result<TrainReport, TrainError> {
    crate::init_compute_threads();
    train.validate()?;
    cfg.check(train)?;
    if cfg.depth_aux > 0.0 && train.seqs.iter().all(|s| s.depth.is_empty()) {
        return Err(TrainError::Data("the auxiliary depth loss needs depth labels, and no sequence has them".into()));
    }
    if cfg.pose_aux > 0.0 && train.seqs.iter().all(|s| s.pose.is_empty()) {
        return Err(TrainError::Data("the auxiliary pose loss needs pose labels, and no sequence has them".into()));
    }
    if !val.seqs.is_empty() {
        val.validate()?;
        cfg.check(val)?;
    }
    let ad = Device::autodiff(device.clone());
    let mut net = match init {
        Some(p) => {
            let (c, n) = ControlNet::from_float(p, &ad)?;
            if c != cfg.net {
                return Err(TrainError::Model(format!(
                    "the initial network is {} on {}, {}×{}; the run trains {} on {}, {}×{}",
                    c.kind, c.input, c.layers, c.hidden, cfg.net.kind, cfg.net.input, cfg.net.layers, cfg.net.hidden
                )));
            }
            n
        }
        None => ControlNet::init_scaled(&cfg.net, cfg.seed, cfg.init_scale, &ad),
    };
    if cfg.depth_aux > 0.0 {
        net = net.with_depth_head(cfg.seed, &ad);
    }
    if cfg.pose_aux > 0.0 {
        net = net.with_pose_head(cfg.seed, &ad);
    }
    let per_tensor = match cfg.clip_scope {
        ClipScope::PerTensor => Some(GradientClippingConfig::Norm(cfg.clip)),
        ClipScope::Global => None,
    };
    let mut optim: ModuleOptimizer = AdamConfig::new().with_grad_clipping(per_tensor).init();
    let mut history = Vec::new();
    let mut best_epoch = 0;
    let mut best_val = f64::INFINITY;
    let mut best: Option<FloatPolicy> = None;
    if let (Some(dir), true) = (&ckpt.dir, ckpt.resume)
        && let Some(set) = checkpoint::load(dir)?
    {
        let s = set.state;
        // More epochs may be asked for on resume; everything else must match.
        if (TrainConfig { epochs: cfg.epochs, ..s.config.clone() }) != *cfg {
            return Err(TrainError::Config(format!(
                "{} was written by a run with other settings; use a new checkpoint directory or the same settings",
                dir.join("state.json").display()
            )));
        }
        net = ControlNet::from_float(&onnx::import(&set.last)?, &ad)?.1;
        if cfg.depth_aux > 0.0 || cfg.pose_aux > 0.0 {
            let aux = set.aux.as_deref().ok_or_else(|| {
                TrainError::Io(format!("{} holds no auxiliary heads for the auxiliary losses", dir.display()))
            })?;
            net = net.with_aux_heads_from(aux, cfg.depth_aux > 0.0, cfg.pose_aux > 0.0, &ad)?;
        }
        optim = optim
            .from_bytes(burn::tensor::Bytes::from_bytes_vec(set.optimizer))
            .map_err(|e| TrainError::Io(format!("optimizer state: {e:?}")))?;
        if let Some(b) = &set.best {
            best = Some(onnx::import(b)?);
        }
        history = s.history;
        best_epoch = s.best_epoch;
        best_val = s.best_val;
    }
    let baseline_val = if val.seqs.is_empty() { f64::NAN } else { val.constant_loss(&train.mean_target()) };
    let mut stopped_early = false;
    let start_epoch = history.len();
    for epoch in start_epoch..cfg.epochs {
        if epoch > best_epoch + cfg.patience && best.is_some() {
            stopped_early = true;
            break;
        }
        let lr = cfg.lr_at(epoch);
        let t0 = Instant::now();
        let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed.wrapping_mul(0x9e37_79b9).wrapping_add(epoch as u64));
        let (train_loss, samples, replay_s) = run_epoch(cfg, &mut net, &mut optim, train, lr, &mut rng, device, &ad)?;
        let val_loss = if val.seqs.is_empty() { f64::NAN } else { evaluate(cfg, &net.valid(), val, device) };
        let seconds = t0.elapsed().as_secs_f64();
        if !train_loss.is_finite() {
            return Err(TrainError::Diverged(epoch));
        }
        let score = if val.seqs.is_empty() { train_loss } else { val_loss };
        if score < best_val || best.is_none() {
            best_val = score;
            best_epoch = epoch;
            best = Some(net.valid().to_float(&cfg.net));
        }
        history.push(EpochStats {
            epoch,
            train_loss,
            val_loss,
            lr,
            samples_per_s: samples as f64 / (seconds - replay_s).max(1e-9),
            replay_s,
            seconds,
        });
        if let Some(dir) = &ckpt.dir {
            let meta = Default::default();
            let last = onnx::export(&net.valid().to_float(&cfg.net), &meta)?;
            let new_best = match (best_epoch == epoch, &best) {
                (true, Some(b)) => Some(onnx::export(b, &meta)?),
                _ => None,
            };
            let ob = optim.clone().into_bytes().map_err(|e| TrainError::Io(format!("optimizer state: {e:?}")))?;
            let state =
                CheckpointState { config: cfg.clone(), history: history.clone(), best_epoch, best_val, files: None };
            let aux = net.aux_heads_bytes()?;
            checkpoint::save(dir, epoch, &last, new_best.as_deref(), &ob[..], aux.as_deref(), state)?;
        }
    }
    let policy = best.ok_or_else(|| TrainError::Config("no epoch was run".into()))?;
    Ok(TrainReport { history, best_epoch, best_val, baseline_val, policy, stopped_early })
}

fn bar(len: usize, epoch: usize) -> ProgressBar {
    let pb = ProgressBar::new(len as u64);
    pb.set_style(
        ProgressStyle::with_template("epoch {prefix:>3} {bar:30} {pos}/{len} {msg} ({eta})")
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    );
    pb.set_prefix(epoch.to_string());
    pb
}

fn tensor2(v: Vec<f32>, shape: [usize; 2], d: &Device) -> Tensor<2> {
    Tensor::from_data(TensorData::new(v, shape), d)
}

fn tensor3(v: Vec<f32>, shape: [usize; 3], d: &Device) -> Tensor<3> {
    Tensor::from_data(TensorData::new(v, shape), d)
}

/// The paper's loss: mean over frames of ‖target − prediction‖₂, frames weighted by `mask`.
fn loss_2norm<const D: usize>(pred: Tensor<D>, target: Tensor<D>, mask: Option<Tensor<D>>) -> Tensor<1> {
    let sq = (pred - target).powi_scalar(2).sum_dim(D - 1);
    // The epsilon keeps the gradient of the square root finite at a perfect prediction.
    frame_mean((sq + 1e-8).sqrt(), mask)
}

/// The mean over frames of ‖target − prediction‖₂², frames weighted by `mask`.
fn loss_squared<const D: usize>(pred: Tensor<D>, target: Tensor<D>, mask: Option<Tensor<D>>) -> Tensor<1> {
    frame_mean((pred - target).powi_scalar(2).sum_dim(D - 1), mask)
}

/// The mean of a per-frame loss (its last dimension 1), frames weighted by `mask`.
fn frame_mean<const D: usize>(per_frame: Tensor<D>, mask: Option<Tensor<D>>) -> Tensor<1> {
    match mask {
        Some(m) => {
            let total = m.clone().sum();
            (per_frame * m).sum() / total
        }
        None => per_frame.mean(),
    }
}

/// The loss `kind` to descend, and beside it the paper's ‖e‖₂ to report where that is another
/// number (computed without a gradient).
fn control_loss<const D: usize>(
    kind: ControlLoss,
    pred: Tensor<D>,
    target: Tensor<D>,
    mask: Option<Tensor<D>>,
) -> (Tensor<1>, Option<Tensor<1>>) {
    match kind {
        ControlLoss::Norm => (loss_2norm(pred, target, mask), None),
        ControlLoss::Squared => {
            let report = loss_2norm(pred.clone().detach(), target.clone(), mask.clone());
            (loss_squared(pred, target, mask), Some(report))
        }
    }
}

/// The frame-wise input of sample `t` of `s`: one frame, or five ending at `t` (earlier
/// frames clamped to the first, as the firmware's ring starts full of the first frame).
fn frame_input(s: &Sequence, t: usize, dim: usize, frames: usize, out: &mut Vec<f32>) {
    for j in 0..frames {
        let k = (t + j + 1).saturating_sub(frames);
        out.extend_from_slice(&s.x[k * dim..(k + 1) * dim]);
    }
}

/// Every `(sequence, frame)` of `data`, in order.
fn frame_index(data: &SequenceSet) -> Vec<(usize, usize)> {
    data.seqs.iter().enumerate().flat_map(|(i, s)| (0..s.len()).map(move |t| (i, t))).collect()
}

/// Inputs `[B, frames·D]` and targets `[B, 6]` of frame-wise samples.
fn frame_batch(data: &SequenceSet, chunk: &[(usize, usize)], frames: usize, d: &Device) -> (Tensor<2>, Tensor<2>) {
    let dim = data.dim;
    let mut x = Vec::with_capacity(chunk.len() * dim * frames);
    let mut y = Vec::with_capacity(chunk.len() * CONTROLS);
    for &(i, t) in chunk {
        frame_input(&data.seqs[i], t, dim, frames, &mut x);
        y.extend_from_slice(&data.seqs[i].y[t * CONTROLS..(t + 1) * CONTROLS]);
    }
    (tensor2(x, [chunk.len(), dim * frames], d), tensor2(y, [chunk.len(), CONTROLS], d))
}

/// [`frame_batch`] of single images `(sequence, frame, copy)`, every copy but the first
/// augmented (`image` is the end-to-end network's (width, height)), and which of them the
/// augmentation mirrored.
fn augmented_batch(
    data: &SequenceSet,
    chunk: &[(usize, usize, usize)],
    image: (usize, usize),
    rng: &mut ChaCha8Rng,
    d: &Device,
) -> (Tensor<2>, Tensor<2>, Vec<bool>) {
    let dim = data.dim;
    let mut x = Vec::with_capacity(chunk.len() * dim);
    let mut y = Vec::with_capacity(chunk.len() * CONTROLS);
    let mut mirrored = Vec::with_capacity(chunk.len());
    for &(i, t, copy) in chunk {
        let s = &data.seqs[i];
        let mut img = s.x[t * dim..(t + 1) * dim].to_vec();
        let mut label = [0.0f32; CONTROLS];
        label.copy_from_slice(&s.y[t * CONTROLS..(t + 1) * CONTROLS]);
        mirrored.push(copy > 0 && crate::augment::augment_frame(&mut img, &mut label, image.0, image.1, rng));
        x.extend_from_slice(&img);
        y.extend_from_slice(&label);
    }
    (tensor2(x, [chunk.len(), dim], d), tensor2(y, [chunk.len(), CONTROLS], d), mirrored)
}

/// The depth targets `[B, DEPTH_PIXELS]` (fractions of [`DEPTH_RANGE_M`], mirrored where
/// the image was) and a mask `[B, 1]` of the samples that have them; `None` if none has.
fn depth_batch(
    data: &SequenceSet,
    chunk: &[(usize, usize, usize)],
    mirrored: &[bool],
    d: &Device,
) -> Option<(Tensor<2>, Tensor<2>)> {
    let width = crossroom_firmware::policy::input::DEPTH_IMAGE.0;
    aux_batch(
        data,
        chunk,
        mirrored,
        DEPTH_PIXELS,
        |s| &s.depth,
        d,
        |out, labels, flip| {
            for (o, v) in out.iter_mut().zip(labels) {
                *o = v / DEPTH_RANGE_M;
            }
            if flip {
                out.chunks_exact_mut(width).for_each(<[f32]>::reverse);
            }
        },
    )
}

/// The pose targets `[B, POSE_TARGETS]` (negated where the image was mirrored: the heading
/// and the lateral offset change sign with it) and a mask `[B, 1]` of the samples that have
/// them; `None` if none has.
fn pose_batch(
    data: &SequenceSet,
    chunk: &[(usize, usize, usize)],
    mirrored: &[bool],
    d: &Device,
) -> Option<(Tensor<2>, Tensor<2>)> {
    aux_batch(
        data,
        chunk,
        mirrored,
        POSE_TARGETS,
        |s| &s.pose,
        d,
        |out, labels, flip| {
            let sign = if flip { -1.0 } else { 1.0 };
            for (o, v) in out.iter_mut().zip(labels) {
                *o = sign * v;
            }
        },
    )
}

/// An auxiliary head's targets `[B, width]` for the samples of `chunk`, each frame's
/// `width` labels (of `labels`) written by `fill` (told whether its image was mirrored), and
/// a mask `[B, 1]` of the samples whose sequence has labels; `None` if none has.
fn aux_batch(
    data: &SequenceSet,
    chunk: &[(usize, usize, usize)],
    mirrored: &[bool],
    width: usize,
    labels: impl Fn(&Sequence) -> &[f32],
    d: &Device,
    fill: impl Fn(&mut [f32], &[f32], bool),
) -> Option<(Tensor<2>, Tensor<2>)> {
    if chunk.iter().all(|&(i, _, _)| labels(&data.seqs[i]).is_empty()) {
        return None;
    }
    let mut target = vec![0.0f32; chunk.len() * width];
    let mut mask = vec![0.0f32; chunk.len()];
    for (k, (&(i, t, _), &flip)) in chunk.iter().zip(mirrored).enumerate() {
        let l = labels(&data.seqs[i]);
        if l.is_empty() {
            continue;
        }
        fill(&mut target[k * width..(k + 1) * width], &l[t * width..(t + 1) * width], flip);
        mask[k] = 1.0;
    }
    Some((tensor2(target, [chunk.len(), width], d), tensor2(mask, [chunk.len(), 1], d)))
}

/// An auxiliary head's loss: the mean squared error per output over the masked samples.
fn masked_mse(pred: Tensor<2>, target: Tensor<2>, mask: Tensor<2>) -> Tensor<1> {
    let per_sample = (pred - target).powi_scalar(2).mean_dim(1);
    let total = mask.clone().sum();
    (per_sample * mask).sum() / total
}

/// The indices of the sequences with at least one frame (`validate` ensures there is one).
fn nonempty_sequences(data: &SequenceSet) -> Vec<usize> {
    (0..data.seqs.len()).filter(|&i| !data.seqs[i].is_empty()).collect()
}

/// The authors' S-TBPTT batches over `movies` (side by side): a window of `w` frames at
/// every start frame in turn, cut short where a trajectory ends (empty past its end).
fn paper_sliding_windows(data: &SequenceSet, movies: &[usize], w: usize) -> Vec<Vec<Window>> {
    let maxlen = movies.iter().map(|&i| data.seqs[i].len()).max().unwrap_or(0);
    (0..maxlen.saturating_sub(w) + 1)
        .map(|start| {
            movies
                .iter()
                .map(|&i| {
                    let len = data.seqs[i].len();
                    (i, start.min(len), w.min(len.saturating_sub(start)))
                })
                .collect()
        })
        .collect()
}

/// [`paper_sliding_windows`] with trajectory k of B rotated by k/B of the batch's slide (n
/// updates, the longest trajectory's): update j holds trajectory k's window of update
/// (j + ⌊k·n/B⌋) mod n, so every trajectory gets the same windows as the authors' scheme,
/// in another order. A shorter trajectory's empty windows past its end rotate with it.
fn staggered_sliding_windows(data: &SequenceSet, movies: &[usize], w: usize) -> Vec<Vec<Window>> {
    let sliding = paper_sliding_windows(data, movies, w);
    let (n, b) = (sliding.len(), movies.len());
    (0..n).map(|j| (0..b).map(|k| sliding[(j + k * n / b) % n][k]).collect()).collect()
}

/// crossroom's WW-TBPTT windows: frames / `w` of them, each at a random frame of the data
/// set with a random length in [w/2, w] that fits its trajectory.
fn crossroom_random_windows(data: &SequenceSet, w: usize, rng: &mut ChaCha8Rng) -> Vec<Window> {
    let total = data.frames();
    (0..total.div_ceil(w).max(1))
        .map(|_| {
            let mut f = rng.random_range(0..total);
            let mut si = 0;
            while f >= data.seqs[si].len() {
                f -= data.seqs[si].len();
                si += 1;
            }
            let len_max = w.min(data.seqs[si].len() - f);
            let len = rng.random_range((w / 2).clamp(1, len_max)..=len_max);
            (si, f, len)
        })
        .collect()
}

/// The authors' WW-TBPTT windows: frames / `w` of them, at most
/// [`PAPER_WINDOWS_PER_EPOCH`], each of `w` frames (its trajectory's length if shorter) in
/// a trajectory chosen uniformly, at a uniform start.
fn paper_random_windows(data: &SequenceSet, w: usize, rng: &mut ChaCha8Rng) -> Vec<Window> {
    let nonempty = nonempty_sequences(data);
    (0..(data.frames() / w).clamp(1, PAPER_WINDOWS_PER_EPOCH))
        .map(|_| {
            let si = nonempty[rng.random_range(0..nonempty.len())];
            let len = data.seqs[si].len();
            let l = w.min(len);
            (si, rng.random_range(0..=len - l), l)
        })
        .collect()
}

/// A batch of windows: `(sequence, start, length)`.
type Window = (usize, usize, usize);

/// Build `[W, B, D]` inputs, targets `[W, B, 6]` and mask `[W, B, 1]` for windows.
fn window_batch(data: &SequenceSet, windows: &[Window], d: &Device) -> (Tensor<3>, Tensor<3>, Tensor<3>) {
    let w = windows.iter().map(|w| w.2).max().unwrap_or(1);
    let b = windows.len();
    let dim = data.dim;
    let mut x = vec![0.0f32; w * b * dim];
    let mut y = vec![0.0f32; w * b * CONTROLS];
    let mut m = vec![0.0f32; w * b];
    for (n, &(si, start, len)) in windows.iter().enumerate() {
        let s = &data.seqs[si];
        for t in 0..len {
            let f = start + t;
            x[(t * b + n) * dim..(t * b + n + 1) * dim].copy_from_slice(&s.x[f * dim..(f + 1) * dim]);
            y[(t * b + n) * CONTROLS..(t * b + n + 1) * CONTROLS]
                .copy_from_slice(&s.y[f * CONTROLS..(f + 1) * CONTROLS]);
            m[t * b + n] = 1.0;
        }
    }
    (tensor3(x, [w, b, dim], d), tensor3(y, [w, b, CONTROLS], d), tensor3(m, [w, b, 1], d))
}

/// Per sequence, per frame, per layer: the state *before* that frame (h then c, each H).
struct StateCache {
    layers: usize,
    hidden: usize,
    states: Vec<Vec<f32>>,
}

impl StateCache {
    fn build(net: &ControlNet, data: &SequenceSet, device: &Device) -> Self {
        let all: Vec<usize> = (0..data.seqs.len()).collect();
        Self::build_for(net, data, &all, device)
    }

    /// The states of the sequences in `which` only (the others' stay empty).
    fn build_for(net: &ControlNet, data: &SequenceSet, which: &[usize], device: &Device) -> Self {
        let layers = net.lstm.len();
        let hidden = net.lstm.first().map(|l| l.wh.val().dims()[0]).unwrap_or(0);
        let per = layers * 2 * hidden;
        let mut order: Vec<usize> = which.to_vec();
        order.sort_unstable();
        order.dedup();
        let mut states: Vec<Vec<f32>> = vec![Vec::new(); data.seqs.len()];
        for &i in &order {
            states[i] = vec![0.0; data.seqs[i].len() * per];
        }
        // Replay the sequences side by side, a chunk of frames at a time.
        const CHUNK: usize = 64;
        for group in order.chunks(64) {
            let maxlen = group.iter().map(|&i| data.seqs[i].len()).max().unwrap_or(0);
            let mut state = net.zero_state(group.len(), device);
            let mut t0 = 0;
            while t0 < maxlen {
                let len = CHUNK.min(maxlen - t0);
                let windows: Vec<Window> = group
                    .iter()
                    .map(|&i| (i, t0.min(data.seqs[i].len()), len.min(data.seqs[i].len().saturating_sub(t0))))
                    .collect();
                let (x, _, _) = window_batch(data, &windows, device);
                let steps = x.dims()[0];
                for t in 0..steps {
                    // State before frame t0 + t.
                    for (k, s) in state.iter().enumerate() {
                        let h = crate::net::values(&s.h);
                        let c = crate::net::values(&s.c);
                        for (n, &i) in group.iter().enumerate() {
                            let f = t0 + t;
                            if f < data.seqs[i].len() {
                                let base = f * per + k * 2 * hidden;
                                states[i][base..base + hidden].copy_from_slice(&h[n * hidden..(n + 1) * hidden]);
                                states[i][base + hidden..base + 2 * hidden]
                                    .copy_from_slice(&c[n * hidden..(n + 1) * hidden]);
                            }
                        }
                    }
                    let xt = x.clone().narrow(0, t, 1);
                    state = net.forward_seq(xt, state).1;
                }
                t0 += len;
            }
        }
        StateCache { layers, hidden, states }
    }

    fn initial(&self, windows: &[Window], device: &Device) -> NetState {
        let b = windows.len();
        let per = self.layers * 2 * self.hidden;
        (0..self.layers)
            .map(|k| {
                let mut h = Vec::with_capacity(b * self.hidden);
                let mut c = Vec::with_capacity(b * self.hidden);
                for &(si, start, len) in windows {
                    let base = start * per + k * 2 * self.hidden;
                    match self.states[si].get(base..base + 2 * self.hidden) {
                        Some(st) if len > 0 => {
                            h.extend_from_slice(&st[..self.hidden]);
                            c.extend_from_slice(&st[self.hidden..]);
                        }
                        // An empty window past its sequence's end: masked, any state does.
                        _ => {
                            h.extend(std::iter::repeat_n(0.0, self.hidden));
                            c.extend(std::iter::repeat_n(0.0, self.hidden));
                        }
                    }
                }
                LayerState { h: tensor2(h, [b, self.hidden], device), c: tensor2(c, [b, self.hidden], device) }
            })
            .collect()
    }
}

/// Scale every gradient by `max / ‖all gradients‖₂` when that norm exceeds `max`, as
/// TensorFlow's `clip_by_global_norm` (burn's clipping bounds each tensor on its own).
fn clip_global_norm(grads: &mut GradientsParams, net: &ControlNet, max: f32) {
    struct SquaredNorm<'a>(&'a GradientsParams, f64);
    impl ModuleVisitor for SquaredNorm<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.0.get::<D>(param.id) {
                self.1 += g.powi_scalar(2).sum().into_scalar::<f32>() as f64;
            }
        }
    }
    struct Scale<'a>(&'a mut GradientsParams, f32);
    impl ModuleVisitor for Scale<'_> {
        fn visit_float<const D: usize>(&mut self, param: &Param<Tensor<D>>) {
            if let Some(g) = self.0.remove::<D>(param.id) {
                self.0.register::<D>(param.id, g.mul_scalar(self.1));
            }
        }
    }
    let mut norm = SquaredNorm(grads, 0.0);
    net.visit(&mut norm);
    let norm = norm.1.sqrt();
    if norm > max as f64 {
        net.visit(&mut Scale(grads, (max as f64 / norm) as f32));
    }
}

fn detach(state: NetState) -> NetState {
    state.into_iter().map(|s| LayerState { h: s.h.detach(), c: s.c.detach() }).collect()
}

/// S-TBPTT over one group of sequences: windows of `w` frames in time order, each starting
/// from the state the previous one ended in, detached, so that no gradient crosses a window
/// boundary. `step` gets each window's loss, its live sequences and the state it started
/// from, and may update the network before the next window.
fn stbptt_group(
    net: &mut ControlNet,
    data: &SequenceSet,
    group: &[usize],
    w: usize,
    ad: &Device,
    kind: ControlLoss,
    mut step: impl FnMut(&mut ControlNet, (Tensor<1>, Option<Tensor<1>>), usize, &NetState),
) {
    let maxlen = group.iter().map(|&i| data.seqs[i].len()).max().unwrap_or(0);
    let mut state = net.zero_state(group.len(), ad);
    let mut t0 = 0;
    while t0 < maxlen {
        let windows: Vec<Window> = group
            .iter()
            .map(|&i| {
                let len = data.seqs[i].len();
                (i, t0.min(len), w.min(len.saturating_sub(t0)))
            })
            .collect();
        let (x, y, m) = window_batch(data, &windows, ad);
        let (pred, next) = net.forward_seq(x, state.clone());
        let live = windows.iter().filter(|w| w.2 > 0).count();
        step(net, control_loss(kind, pred, y, Some(m)), live, &state);
        state = detach(next);
        t0 += w;
    }
}

#[allow(clippy::too_many_arguments)]
fn run_epoch(
    cfg: &TrainConfig,
    net: &mut ControlNet,
    optim: &mut ModuleOptimizer,
    data: &SequenceSet,
    lr: f64,
    rng: &mut ChaCha8Rng,
    device: &Device,
    ad: &Device,
) -> Result<(f64, usize, f64), TrainError> {
    let mut losses = 0.0f64;
    let mut steps = 0usize;
    let mut samples = 0usize;
    let mut replay_s = 0.0;
    // `control`: the paper's ‖e‖₂ where `loss` is another number (the auxiliary depth loss
    // added, or another control loss); the epoch's training loss stays the paper's either
    // way, comparable across runs.
    let mut step = |net: &mut ControlNet, loss: Tensor<1>, control: Option<Tensor<1>>, n: usize| -> f64 {
        let v = control.unwrap_or_else(|| loss.clone()).into_scalar::<f32>() as f64;
        let mut grads = GradientsParams::from_grads(loss.backward(), &*net);
        if cfg.clip_scope == ClipScope::Global {
            clip_global_norm(&mut grads, net, cfg.clip);
        }
        let taken = std::mem::replace(
            net,
            ControlNet { conv: Vec::new(), image: None, lstm: Vec::new(), dense: Vec::new(), depth: None, pose: None },
        );
        *net = optim.step(lr, taken, grads);
        losses += v;
        steps += 1;
        samples += n;
        v
    };
    match cfg.net.kind {
        Arch::Fc | Arch::Fc5 => {
            let frames = cfg.net.kind.frames();
            // Every frame `augment` times (copy 0 as recorded); `check` allows more than one
            // copy only for the end-to-end fc.
            let copies = cfg.augment.max(1);
            let mut idx: Vec<(usize, usize, usize)> =
                frame_index(data).into_iter().flat_map(|(i, t)| (0..copies).map(move |c| (i, t, c))).collect();
            idx.shuffle(rng);
            let pb = bar(idx.len().div_ceil(cfg.batch), 0);
            for chunk in idx.chunks(cfg.batch) {
                let (x, y, mirrored) = match cfg.net.image() {
                    Some(image) if copies > 1 => augmented_batch(data, chunk, image, rng, ad),
                    _ => {
                        let plain: Vec<(usize, usize)> = chunk.iter().map(|&(i, t, _)| (i, t)).collect();
                        let (x, y) = frame_batch(data, &plain, frames, ad);
                        (x, y, vec![false; chunk.len()])
                    }
                };
                let depth = (cfg.depth_aux > 0.0).then(|| depth_batch(data, chunk, &mirrored, ad)).flatten();
                let pose = (cfg.pose_aux > 0.0).then(|| pose_batch(data, chunk, &mirrored, ad)).flatten();
                let v = if depth.is_some() || pose.is_some() {
                    let (pred, depth_pred, pose_pred) = net.forward_frames_with_aux(x);
                    let (control, report) = control_loss(cfg.loss, pred, y, None);
                    let report = report.unwrap_or_else(|| control.clone());
                    let mut total = control;
                    for (p, batch, weight) in [(depth_pred, depth, cfg.depth_aux), (pose_pred, pose, cfg.pose_aux)] {
                        if let (Some(p), Some((target, mask))) = (p, batch) {
                            total = total + masked_mse(p, target, mask).mul_scalar(weight);
                        }
                    }
                    step(net, total, Some(report), chunk.len())
                } else {
                    let (l, report) = control_loss(cfg.loss, net.forward_frames(x), y, None);
                    step(net, l, report, chunk.len())
                };
                pb.inc(1);
                pb.set_message(format!("loss {v:.4}"));
            }
            pb.finish_and_clear();
        }
        Arch::Lstm => match cfg.scheme {
            Scheme::FBptt => {
                let mut order: Vec<usize> = (0..data.seqs.len()).collect();
                order.shuffle(rng);
                let b = cfg.batch.clamp(1, 8);
                let pb = bar(order.len().div_ceil(b), 0);
                for group in order.chunks(b) {
                    let windows: Vec<Window> = group.iter().map(|&i| (i, 0, data.seqs[i].len())).collect();
                    let (x, y, m) = window_batch(data, &windows, ad);
                    let (pred, _) = net.forward_seq(x, net.zero_state(windows.len(), ad));
                    let (l, report) = control_loss(cfg.loss, pred, y, Some(m));
                    let v = step(net, l, report, windows.len());
                    pb.inc(1);
                    pb.set_message(format!("loss {v:.4}"));
                }
                pb.finish_and_clear();
            }
            Scheme::STbptt if cfg.sampling != Sampling::Crossroom => {
                let nonempty = nonempty_sequences(data);
                let movies: Vec<usize> =
                    (0..cfg.batch).map(|_| nonempty[rng.random_range(0..nonempty.len())]).collect();
                let t = Instant::now();
                let cache = StateCache::build_for(&net.valid(), data, &movies, device);
                replay_s = t.elapsed().as_secs_f64();
                let batches = match cfg.sampling {
                    Sampling::PaperStaggered => staggered_sliding_windows(data, &movies, cfg.window),
                    _ => paper_sliding_windows(data, &movies, cfg.window),
                };
                let pb = bar(batches.len(), 0);
                for windows in &batches {
                    let live = windows.iter().filter(|w| w.2 > 0).count();
                    let (x, y, m) = window_batch(data, windows, ad);
                    let (pred, _) = net.forward_seq(x, cache.initial(windows, ad));
                    let (l, report) = control_loss(cfg.loss, pred, y, Some(m));
                    let v = step(net, l, report, live);
                    pb.inc(1);
                    pb.set_message(format!("loss {v:.4}"));
                }
                pb.finish_and_clear();
            }
            Scheme::STbptt => {
                let mut order: Vec<usize> = (0..data.seqs.len()).collect();
                order.shuffle(rng);
                let w = cfg.window;
                let total: usize = order
                    .chunks(cfg.batch)
                    .map(|g| g.iter().map(|&i| data.seqs[i].len()).max().unwrap_or(0).div_ceil(w))
                    .sum();
                let pb = bar(total, 0);
                for group in order.chunks(cfg.batch) {
                    stbptt_group(net, data, group, w, ad, cfg.loss, |net, (loss, report), live, _| {
                        let v = step(net, loss, report, live);
                        pb.inc(1);
                        pb.set_message(format!("loss {v:.4}"));
                    });
                }
                pb.finish_and_clear();
            }
            Scheme::WwTbptt => {
                let t = Instant::now();
                let cache = StateCache::build(&net.valid(), data, device);
                replay_s = t.elapsed().as_secs_f64();
                let w = cfg.window;
                let windows = match cfg.sampling {
                    Sampling::Crossroom => crossroom_random_windows(data, w, rng),
                    Sampling::Paper | Sampling::PaperStaggered => paper_random_windows(data, w, rng),
                };
                let pb = bar(windows.len().div_ceil(cfg.batch), 0);
                for group in windows.chunks(cfg.batch) {
                    let (x, y, m) = window_batch(data, group, ad);
                    let init = cache.initial(group, ad);
                    let (pred, _) = net.forward_seq(x, init);
                    let (l, report) = control_loss(cfg.loss, pred, y, Some(m));
                    let v = step(net, l, report, group.len());
                    pb.inc(1);
                    pb.set_message(format!("loss {v:.4}"));
                }
                pb.finish_and_clear();
            }
        },
    }
    Ok((losses / steps.max(1) as f64, samples, replay_s))
}

/// Validation loss of `net` (on a plain device) over `data`: frame-wise networks on every
/// frame, the LSTM on whole sequences from a zero state (as it flies).
pub fn evaluate(cfg: &TrainConfig, net: &ControlNet, data: &SequenceSet, device: &Device) -> f64 {
    let mut sum = 0.0f64;
    let mut frames = 0usize;
    match cfg.net.kind {
        Arch::Fc | Arch::Fc5 => {
            for chunk in frame_index(data).chunks(1024) {
                let (x, y) = frame_batch(data, chunk, cfg.net.kind.frames(), device);
                let l = loss_2norm(net.forward_frames(x), y, None);
                sum += l.into_scalar::<f32>() as f64 * chunk.len() as f64;
                frames += chunk.len();
            }
        }
        Arch::Lstm => {
            let order: Vec<usize> = (0..data.seqs.len()).collect();
            for group in order.chunks(16) {
                let windows: Vec<Window> = group.iter().map(|&i| (i, 0, data.seqs[i].len())).collect();
                let (x, y, m) = window_batch(data, &windows, device);
                let n: usize = windows.iter().map(|w| w.2).sum();
                let (pred, _) = net.forward_seq(x, net.zero_state(windows.len(), device));
                sum += loss_2norm(pred, y, Some(m)).into_scalar::<f32>() as f64 * n as f64;
                frames += n;
            }
        }
    }
    sum / frames.max(1) as f64
}

#[cfg(test)]
mod tests {
    //! The schemes' state handling against the network's own forward pass over whole
    //! sequences (issue 23), on a 2-unit lstm.

    use super::*;
    use crate::net::values;
    use crossroom_firmware::policy::PolicyInput;

    /// Two computations of the same f32 values in a different grouping agree to this.
    const SAME: f32 = 1e-5;

    fn data() -> SequenceSet {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        let seqs = [10usize, 7]
            .iter()
            .enumerate()
            .map(|(i, &n)| Sequence {
                x: (0..n * 3).map(|_| rng.random_range(-1.0f32..1.0)).collect(),
                y: (0..n * CONTROLS).map(|_| rng.random_range(-0.5f32..0.5)).collect(),
                source: i,
                depth: Vec::new(),
                pose: Vec::new(),
            })
            .collect();
        SequenceSet { dim: 3, seqs }
    }

    fn cfg() -> NetConfig {
        NetConfig { kind: Arch::Lstm, input: PolicyInput::Features { strips: 1, features: 3 }, hidden: 2, layers: 2 }
    }

    fn net(device: &Device) -> ControlNet {
        ControlNet::init(&cfg(), 4, device)
    }

    /// The state (h, c of every layer) after `frames` frames of sequence `i` from zero.
    fn forward_state(net: &ControlNet, data: &SequenceSet, i: usize, frames: usize, d: &Device) -> Vec<f32> {
        if frames == 0 {
            return vec![0.0; net.lstm.len() * 4];
        }
        let (x, _, _) = window_batch(data, &[(i, 0, frames)], d);
        let (_, s) = net.forward_seq(x, net.zero_state(1, d));
        s.iter().flat_map(|l| [values(&l.h), values(&l.c)].concat()).collect()
    }

    fn diff(a: &[f32], b: &[f32]) -> f32 {
        assert_eq!(a.len(), b.len());
        a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0.0, f32::max)
    }

    #[test]
    fn ww_tbptt_replays_the_state_the_forward_pass_reaches() {
        let d = Device::flex();
        let (net, data) = (net(&d), data());
        let cache = StateCache::build(&net, &data, &d);
        for (i, s) in data.seqs.iter().enumerate() {
            for t in 0..s.len() {
                let init = cache.initial(&[(i, t, 1)], &d);
                let got: Vec<f32> = init.iter().flat_map(|l| [values(&l.h), values(&l.c)].concat()).collect();
                let want = forward_state(&net, &data, i, t, &d);
                assert!(diff(&got, &want) <= SAME, "sequence {i}, frame {t}: replayed {got:?}, forward {want:?}");
            }
        }
    }

    #[test]
    fn s_tbptt_carries_the_forward_state_and_cuts_the_gradient_at_each_window() {
        let ad = Device::autodiff(Device::flex());
        let (mut net, data) = (net(&ad), data());
        let w = 3;
        let mut windows = 0;
        // The network is not updated here, so that every window's start state must be the
        // forward pass's over the frames before it.
        stbptt_group(&mut net, &data, &[0, 1], w, &ad, ControlLoss::Norm, |net, (loss, _), _, start| {
            let t0 = windows * w;
            // (A sequence that has ended is padded, and its state no longer matters.)
            for (n, _) in data.seqs.iter().enumerate().filter(|(_, s)| t0 < s.len()) {
                let got: Vec<f32> = start
                    .iter()
                    .flat_map(|l| [values(&l.h.clone().narrow(0, n, 1)), values(&l.c.clone().narrow(0, n, 1))].concat())
                    .collect();
                let want = forward_state(&net.valid(), &data, n, t0, &Device::flex());
                assert!(diff(&got, &want) <= SAME, "window {windows}, sequence {n}: {got:?} against {want:?}");
            }
            // The window's gradient equals that of the same window started from a constant
            // state of the same values: nothing flows back into the earlier windows.
            let grads = GradientsParams::from_grads(loss.backward(), &*net);
            let constant: NetState = start
                .iter()
                .map(|l| LayerState {
                    h: tensor2(values(&l.h), l.h.dims(), &ad),
                    c: tensor2(values(&l.c), l.c.dims(), &ad),
                })
                .collect();
            let spans: Vec<Window> = data
                .seqs
                .iter()
                .enumerate()
                .map(|(i, s)| (i, t0.min(s.len()), w.min(s.len().saturating_sub(t0))))
                .collect();
            let (x, y, m) = window_batch(&data, &spans, &ad);
            let (pred, _) = net.forward_seq(x, constant);
            let reference = GradientsParams::from_grads(loss_2norm(pred, y, Some(m)).backward(), &*net);
            for l in &net.lstm {
                for p in [&l.wx, &l.wh] {
                    let (a, b) = (grads.get::<2>(p.id), reference.get::<2>(p.id));
                    let (a, b) = (a.map(|g| values(&g)), b.map(|g| values(&g)));
                    let (a, b) = (a.expect("a gradient"), b.expect("a reference gradient"));
                    assert!(diff(&a, &b) <= SAME, "window {windows}: gradient {a:?} against {b:?}");
                    assert!(a.iter().any(|v| *v != 0.0), "window {windows}: no gradient at all");
                }
            }
            windows += 1;
        });
        assert_eq!(windows, 4, "10 frames in windows of 3");
    }

    #[test]
    fn the_authors_s_tbptt_slides_one_frame_at_a_time_from_the_replayed_state() {
        let d = Device::flex();
        let (net, data) = (net(&d), data());
        let w = 3;
        let batches = paper_sliding_windows(&data, &[0, 1], w);
        // Starts 0..=7 over the 10-frame sequence; the 7-frame one ends early.
        assert_eq!(batches.len(), 10 - w + 1);
        let cache = StateCache::build_for(&net, &data, &[0, 1], &d);
        for (k, windows) in batches.iter().enumerate() {
            assert_eq!(windows[0], (0, k, w), "batch {k}");
            assert_eq!(windows[1], (1, k.min(7), w.min(7usize.saturating_sub(k))), "batch {k}");
            let init = cache.initial(windows, &d);
            for (n, &(i, start, len)) in windows.iter().enumerate().filter(|(_, w)| w.2 > 0) {
                let got: Vec<f32> = init
                    .iter()
                    .flat_map(|l| [values(&l.h.clone().narrow(0, n, 1)), values(&l.c.clone().narrow(0, n, 1))].concat())
                    .collect();
                let want = forward_state(&net, &data, i, start, &d);
                assert!(diff(&got, &want) <= SAME, "batch {k}, window {n} ({len} frames): {got:?} against {want:?}");
            }
        }
    }

    #[test]
    fn staggered_s_tbptt_slides_the_same_windows_at_other_phases() {
        let data = data();
        let w = 3;
        let movies = [0, 1, 0, 1];
        let (paper, staggered) =
            (paper_sliding_windows(&data, &movies, w), staggered_sliding_windows(&data, &movies, w));
        assert_eq!(staggered.len(), paper.len(), "as many updates");
        let n = paper.len();
        for k in 0..movies.len() {
            let mut a: Vec<Window> = paper.iter().map(|b| b[k]).collect();
            let mut b: Vec<Window> = staggered.iter().map(|b| b[k]).collect();
            // Trajectory k's slide, rotated by k/B of it.
            assert_eq!(b[0], a[k * n / movies.len()], "trajectory {k} starts k/B of the way in");
            a.sort_unstable();
            b.sort_unstable();
            assert_eq!(a, b, "trajectory {k}: the same windows");
        }
        // The first update sees four phases, not one.
        let starts: std::collections::BTreeSet<usize> = staggered[0].iter().map(|w| w.1).collect();
        assert_eq!(starts.len(), 4, "{:?}", staggered[0]);
        // One trajectory: the authors' scheme itself.
        assert_eq!(staggered_sliding_windows(&data, &[0], w), paper_sliding_windows(&data, &[0], w));
    }

    #[test]
    fn the_authors_ww_tbptt_draws_whole_windows_and_at_most_500() {
        let data = data();
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let w = 3;
        let windows = paper_random_windows(&data, w, &mut rng);
        assert_eq!(windows.len(), 17 / w);
        for &(i, start, len) in &windows {
            assert_eq!(len, w);
            assert!(start + len <= data.seqs[i].len(), "{:?}", (i, start, len));
        }
        // Starts cover the trajectory, first and last included, over many draws.
        let starts: std::collections::BTreeSet<usize> =
            (0..200).flat_map(|_| paper_random_windows(&data, w, &mut rng)).filter(|w| w.0 == 0).map(|w| w.1).collect();
        assert_eq!(starts.into_iter().collect::<Vec<_>>(), (0..=10 - w).collect::<Vec<_>>());
        let long = SequenceSet {
            dim: 1,
            seqs: vec![Sequence {
                x: vec![0.0; 20_000],
                y: vec![0.0; 20_000 * CONTROLS],
                source: 0,
                depth: Vec::new(),
                pose: Vec::new(),
            }],
        };
        assert_eq!(paper_random_windows(&long, 5, &mut rng).len(), PAPER_WINDOWS_PER_EPOCH);
        // A trajectory shorter than the window gives one window of its whole length.
        for (i, start, len) in paper_random_windows(&data, 9, &mut rng) {
            assert!(if i == 1 { (start, len) == (0, 7) } else { start <= 1 && len == 9 }, "{:?}", (i, start, len));
        }
    }

    #[test]
    fn global_norm_clipping_scales_every_gradient_by_one_factor() {
        let ad = Device::autodiff(Device::flex());
        let (net, data) = (net(&ad), data());
        let grads_of = || {
            let (x, y, m) = window_batch(&data, &[(0, 0, 10), (1, 0, 7)], &ad);
            let (pred, _) = net.forward_seq(x, net.zero_state(2, &ad));
            GradientsParams::from_grads((loss_2norm(pred, y, Some(m)) * 100.0).backward(), &net)
        };
        let ids: Vec<(burn::module::ParamId, bool)> = net
            .lstm
            .iter()
            .flat_map(|l| [(l.wx.id, true), (l.wh.id, true), (l.bias.id, false)])
            .chain(net.dense.iter().flat_map(|d| [(d.weight.id, true), (d.bias.id, false)]))
            .collect();
        let flat = |g: &GradientsParams| -> Vec<f32> {
            ids.iter()
                .flat_map(|&(id, two)| {
                    if two {
                        values(&g.get::<2>(id).expect("a 2-d gradient"))
                    } else {
                        values(&g.get::<1>(id).expect("a bias gradient"))
                    }
                })
                .collect()
        };
        let raw = flat(&grads_of());
        let norm = raw.iter().map(|v| (*v as f64).powi(2)).sum::<f64>().sqrt() as f32;
        assert!(norm > 1.0, "a test gradient this small says nothing: {norm}");
        let mut clipped = grads_of();
        clip_global_norm(&mut clipped, &net, norm / 4.0);
        let clipped = flat(&clipped);
        let quarter: Vec<f32> = raw.iter().map(|v| v / 4.0).collect();
        assert!(diff(&clipped, &quarter) <= SAME * norm, "clipped gradients are not the raw ones / 4");
        let mut kept = grads_of();
        clip_global_norm(&mut kept, &net, norm * 2.0);
        assert!(diff(&flat(&kept), &raw) <= SAME * norm, "a gradient under the bound was changed");
    }

    #[test]
    fn the_learning_rate_holds_then_decays() {
        let mut cfg = TrainConfig::new(cfg());
        (cfg.lr, cfg.lr_decay, cfg.lr_hold) = (1e-4, 0.5, 2);
        let lrs: Vec<f64> = (0..5).map(|e| cfg.lr_at(e)).collect();
        assert_eq!(lrs, [1e-4, 1e-4, 1e-4, 0.5e-4, 0.25e-4]);
        cfg.lr_hold = 0;
        assert_eq!(cfg.lr_at(1), 0.5e-4);
    }

    #[test]
    fn the_authors_initialisation_is_uniform_in_a_tenth_with_the_forget_bias() {
        let n = ControlNet::init_scaled(&cfg(), 3, Some(0.1), &Device::flex());
        for l in &n.lstm {
            let (wx, wh) = (values(&l.wx.val()), values(&l.wh.val()));
            assert!(wx.iter().chain(&wh).all(|v| v.abs() <= 0.1) && wx.iter().any(|v| v.abs() > 0.05));
            let b = values(&l.bias.val());
            let hidden = b.len() / 4;
            for (k, v) in b.iter().enumerate() {
                let forget = (2 * hidden..3 * hidden).contains(&k);
                assert_eq!(*v, if forget { crate::net::FORGET_BIAS } else { 0.0 }, "bias {k}");
            }
        }
        for dl in &n.dense {
            assert!(values(&dl.weight.val()).iter().all(|v| v.abs() <= 0.1));
            assert!(values(&dl.bias.val()).iter().all(|v| *v == 0.0));
        }
    }

    /// The depth targets of a batch: scaled to the range, mirrored with their image, and
    /// masked where a sequence has none.
    #[test]
    fn depth_targets_follow_their_images() {
        let width = crossroom_firmware::policy::input::DEPTH_IMAGE.0;
        let depth: Vec<f32> = (0..2 * DEPTH_PIXELS).map(|k| (k % 97) as f32 / 97.0 * DEPTH_RANGE_M).collect();
        let labelled =
            Sequence { x: vec![0.0; 2], y: vec![0.0; 2 * CONTROLS], source: 0, depth: depth.clone(), pose: Vec::new() };
        let bare = Sequence { depth: Vec::new(), source: 1, ..labelled.clone() };
        let set = SequenceSet { dim: 1, seqs: vec![labelled, bare] };
        let dev = Device::flex();
        let chunk = [(0, 1, 0), (0, 1, 1), (1, 0, 0)];
        let (target, mask) = depth_batch(&set, &chunk, &[false, true, false], &dev).expect("labelled samples");
        let (t, m) = (values(&target), values(&mask));
        assert_eq!(m, [1.0, 1.0, 0.0]);
        let plain: Vec<f32> = depth[DEPTH_PIXELS..].iter().map(|d| d / DEPTH_RANGE_M).collect();
        assert_eq!(t[..DEPTH_PIXELS], plain[..]);
        let mirrored: Vec<f32> = plain.chunks_exact(width).flat_map(|r| r.iter().rev().copied()).collect();
        assert_eq!(t[DEPTH_PIXELS..2 * DEPTH_PIXELS], mirrored[..]);
        assert!(depth_batch(&set, &[(1, 0, 0)], &[false], &dev).is_none(), "no labels, no depth term");
        // The loss counts the labelled samples only.
        let pred = Tensor::<2>::zeros([3, DEPTH_PIXELS], &dev);
        let expected = plain.iter().map(|v| v * v).sum::<f32>() / DEPTH_PIXELS as f32;
        let got = masked_mse(pred, target, mask).into_scalar::<f32>();
        assert!((got - expected).abs() < SAME, "{got} vs {expected}");
    }

    /// The pose targets of a batch: negated with a mirrored image, masked where a sequence
    /// has none; and the targets of a recorded pose, the heading wrapped.
    #[test]
    fn pose_targets_follow_their_images() {
        use crate::net::pose_targets;
        use core::f32::consts::{FRAC_PI_2, PI};
        assert_eq!(pose_targets(&[5.0, 3.0, 1.0, 0.0, 0.0, FRAC_PI_2]), [0.0, 0.5]);
        let [h, l] = pose_targets(&[-2.0, 0.0, 1.0, 0.0, 0.0, FRAC_PI_2 + 0.25]);
        assert!((h - 0.25).abs() < SAME && l == -0.2, "{h} {l}");
        // Flown back down the room, turned either way round: the offset is near ±π, not 2π.
        for yaw in [-FRAC_PI_2 + 0.01, 3.0 * FRAC_PI_2 + 0.01, 3.0 * FRAC_PI_2 - 0.01] {
            let [h, _] = pose_targets(&[0.0, 0.0, 1.0, 0.0, 0.0, yaw]);
            assert!((-PI..PI).contains(&h) && h.abs() > PI - 0.02, "yaw {yaw}: {h}");
        }
        let pose = vec![0.1, -0.2, 0.3, 0.4];
        let labelled = Sequence { x: vec![0.0; 2], y: vec![0.0; 2 * CONTROLS], source: 0, depth: Vec::new(), pose };
        let bare = Sequence { pose: Vec::new(), source: 1, ..labelled.clone() };
        let set = SequenceSet { dim: 1, seqs: vec![labelled, bare] };
        let dev = Device::flex();
        let (target, mask) =
            pose_batch(&set, &[(0, 1, 0), (0, 0, 1), (1, 0, 0)], &[false, true, false], &dev).expect("labelled");
        assert_eq!(values(&mask), [1.0, 1.0, 0.0]);
        assert_eq!(values(&target), [0.3, 0.4, -0.1, 0.2, 0.0, 0.0]);
        assert!(pose_batch(&set, &[(1, 0, 0)], &[false], &dev).is_none(), "no labels, no pose term");
        let mut short = set.clone();
        short.seqs[0].pose.pop();
        assert!(short.validate().is_err_and(|e| e.to_string().contains("pose values")));
    }

    /// The split holds out whole trajectories (every camera of one on the same side), as
    /// many as the fraction asks, and the same ones it drew when it still copied the set (the
    /// draw's code did not change; pinned here so that it does not, since a run's card reports
    /// losses on the split its seed drew).
    #[test]
    fn the_split_holds_out_whole_trajectories_as_it_always_drew_them() {
        let mut set = data();
        // Twelve trajectories, each seen by two cameras (two sequences of one source).
        set.seqs = (0..24).map(|k| Sequence { source: k / 2, ..set.seqs[k % 2].clone() }).collect();
        let drawn: [(f64, u64, &[usize]); 5] = [
            (0.1, 0, &[6]),
            (0.25, 7, &[4, 6, 7]),
            (0.5, 3, &[0, 2, 4, 8, 9, 11]),
            (0.0, 1, &[]),
            (1.0, 2, &[0, 1, 2, 3, 4, 5, 6, 7, 8, 9, 10, 11]),
        ];
        for (fraction, seed, want) in drawn {
            let (train, val) = set.clone().into_split(fraction, seed);
            assert_eq!(set.split(fraction, seed), (train.clone(), val.clone()), "fraction {fraction}, seed {seed}");
            assert_eq!(train.seqs.len() + val.seqs.len(), 24);
            let held: std::collections::BTreeSet<usize> = val.seqs.iter().map(|q| q.source).collect();
            assert!(train.seqs.iter().all(|q| !held.contains(&q.source)), "a trajectory on both sides");
            assert_eq!(val.seqs.len(), 2 * held.len(), "a trajectory's cameras split up");
            assert_eq!(held.into_iter().collect::<Vec<_>>(), want, "fraction {fraction}, seed {seed}");
        }
    }
}
