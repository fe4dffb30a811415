//! The learning steps: the network's options, `train`, `export`, `quantize` and `golden`.

use super::D;
use clap::Args;
use crossroom_tools::export::Checkpoint;
use crossroom_tools::sequences::InputKind;
use crossroom_tools::train::{Overrides, Preset, TrainSettings};
use crossroom_train::net::Arch;
use crossroom_train::{ComputeBackend, ControlLoss, Sampling, Scheme};
use std::path::PathBuf;

/// The network and its data (shared by `train` and `dagger`).
#[derive(Args)]
pub(crate) struct NetArgs {
    /// Network: fc, fc5 or lstm.
    #[arg(long, default_value_t = D.net)]
    pub(crate) net: Arch,
    /// LSTM scheme: f-bptt, s-tbptt or ww-tbptt.
    #[arg(long, default_value_t = D.scheme)]
    pub(crate) scheme: Scheme,
    /// Window size of the truncated schemes (5, 10, 20, 40 in the paper).
    #[arg(long, default_value_t = D.window)]
    pub(crate) window: usize,
    /// Input: backbone features, the clean depth image, or the RGB image (`rgb`: the
    /// end-to-end network, the paper's conv encoder before the fc or lstm head).
    #[arg(long, default_value_t = D.input)]
    pub(crate) input: InputKind,
    /// Keep every K-th frame (end-to-end fc only: thins the data set, which is costly to
    /// train on at 128x72).
    #[arg(long, default_value_t = D.frame_stride)]
    pub(crate) frame_stride: usize,
    /// Image augmentation factor (end-to-end fc only; the paper's "augmented" end FC used 8):
    /// each frame is trained on K times an epoch, once as recorded and K − 1 times mirrored
    /// (with the mirrored control) at random and under random exposure, contrast, colour and
    /// noise. 1 is none.
    #[arg(long, default_value_t = D.augment)]
    pub(crate) augment: usize,
    /// Add the recovery cameras' views and labels.
    #[arg(long)]
    pub(crate) recovery: bool,
    /// Weight of an auxiliary depth loss (end-to-end fc only): a training-only head predicts
    /// the expert's 32x24 depth image from the encoder's features, and its mean squared error
    /// (depth as a fraction of the 4 m range) times W joins the control loss. The data sets
    /// need depth labels (`crossroom dataset depth DIR`). 0 is none.
    #[arg(long, default_value_t = D.depth_aux, value_name = "W")]
    pub(crate) depth_aux: f32,
    /// Weight of an auxiliary pose loss (end-to-end fc only): a training-only head predicts
    /// the vehicle's heading off the room's axis (rad) and its lateral offset (a fraction of
    /// 10 m) from the encoder's features, and their mean squared error times W joins the
    /// control loss. The targets come from the recorded poses. 0 is none.
    #[arg(long, default_value_t = D.pose_aux, value_name = "W")]
    pub(crate) pose_aux: f32,
    /// Control loss: norm (the paper's, the mean over frames of the error's L2 norm, which
    /// learns the median of the expert's labels where the image does not decide them) or
    /// squared (the squared error, which learns their mean: a turn the expert makes in a
    /// minority of look-alike frames is not averaged away). Reported losses stay the
    /// paper's either way.
    #[arg(long, default_value_t = D.loss)]
    pub(crate) loss: ControlLoss,
    /// Optimisation settings: crossroom (lr 1e-3 ×0.9 an epoch, 30 epochs, batch 32 (64 for
    /// fc/fc5 on features or depth), early
    /// stop after 5) or paper (the authors' code: lr 1e-4 to epoch 50, then ÷1.15 an
    /// epoch, 100 epochs, lstm batch 5, global-norm clip 5, init ±0.1, their window
    /// sampling; early stop after 20). Options given beside it win.
    #[arg(long, default_value_t = Preset::Crossroom)]
    pub(crate) preset: Preset,
    /// Window sampling of the truncated schemes: crossroom (S-TBPTT: consecutive windows,
    /// the state carried; WW-TBPTT: frames/w windows of w/2..w frames) or paper (S-TBPTT:
    /// a window sliding one frame at a time over `batch` trajectories; WW-TBPTT: at most 500
    /// windows of w frames) or paper-staggered (paper's, with S-TBPTT's trajectories at
    /// staggered phases of their slide: an experiment of issue 23). Default: the preset's.
    #[arg(long)]
    pub(crate) sampling: Option<Sampling>,
    /// Most epochs (default: the preset's, 30 or 100).
    #[arg(long)]
    pub(crate) epochs: Option<usize>,
    /// Initial learning rate (default: the preset's, 1e-3 or 1e-4).
    #[arg(long)]
    pub(crate) lr: Option<f64>,
    /// Seed.
    #[arg(long, default_value_t = D.seed)]
    pub(crate) seed: u64,
    /// Where training computes: flex (burn on the CPU, every core) or wgpu (burn on the
    /// machine's GPU through Vulkan, Metal or DX12; a software Vulkan such as lavapipe works,
    /// slowly).
    #[arg(long, default_value_t = D.backend)]
    pub(crate) backend: ComputeBackend,
}

impl NetArgs {
    /// The settings, the preset's under the options given (`more`: those of the caller's
    /// own arguments).
    pub(crate) fn settings(&self, more: Overrides) -> TrainSettings {
        TrainSettings {
            net: self.net,
            scheme: self.scheme,
            window: self.window,
            input: self.input,
            frame_stride: self.frame_stride,
            augment: self.augment,
            recovery: self.recovery,
            seed: self.seed,
            backend: self.backend,
            depth_aux: self.depth_aux,
            pose_aux: self.pose_aux,
            loss: self.loss,
            ..D
        }
        .with_preset_and(self.preset, Overrides { sampling: self.sampling, epochs: self.epochs, lr: self.lr, ..more })
    }
}

#[derive(Args)]
pub(crate) struct TrainArgs {
    /// Featurised data-set directories (several are aggregated, as DAgger does).
    #[arg(long, required = true)]
    pub(crate) data: Vec<PathBuf>,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    /// Batch size: frames for fc/fc5, windows (trajectories for s-tbptt) for the lstm
    /// (default: the preset's, 32, and 64 for fc/fc5 on features or depth; the paper's lstm 5).
    #[arg(long)]
    pub(crate) batch: Option<usize>,
    /// Learning-rate factor per epoch (default: the preset's, 0.9 or 1/1.15).
    #[arg(long)]
    pub(crate) lr_decay: Option<f64>,
    /// Gradient clipping, L2 norm (default: the preset's, 5).
    #[arg(long)]
    pub(crate) clip: Option<f32>,
    /// Stop after this many epochs without a better validation loss (default: the
    /// preset's, 5 or 20).
    #[arg(long)]
    pub(crate) patience: Option<usize>,
    /// Hidden width (default: the paper's, 400 for fc, 100 otherwise).
    #[arg(long)]
    pub(crate) hidden: Option<usize>,
    /// Freeze the convolution encoder of this end-to-end ONNX policy and train only a new
    /// `--net` head on its features (`--input rgb` data sets); the result is that encoder
    /// with the new head.
    #[arg(long)]
    pub(crate) encoder: Option<PathBuf>,
    /// Fraction of trajectories held out for validation.
    #[arg(long, default_value_t = D.val_fraction)]
    pub(crate) val_fraction: f64,
    /// Start from this ONNX policy (fine-tuning).
    #[arg(long)]
    pub(crate) init: Option<PathBuf>,
    /// Continue from the checkpoints in OUT.
    #[arg(long)]
    pub(crate) resume: bool,
    /// Output directory: model.onnx, model.json, loss.png, history.csv, checkpoints/.
    #[arg(long)]
    pub(crate) out: PathBuf,
}

#[derive(Args)]
pub(crate) struct ExportArgs {
    /// A training output directory (from `crossroom train --out`).
    pub(crate) run: PathBuf,
    /// Which weights: best (lowest validation loss) or last.
    #[arg(long, default_value_t = Checkpoint::Best)]
    pub(crate) checkpoint: Checkpoint,
    /// Destination ONNX (its model card goes beside it as .json).
    #[arg(long)]
    pub(crate) out: PathBuf,
}

#[derive(Args)]
pub(crate) struct EnsembleArgs {
    /// The member ONNX policies (two or more; each with its card beside it).
    #[arg(long = "model", required = true)]
    pub(crate) models: Vec<PathBuf>,
    /// Destination ONNX (its model card goes beside it as .json).
    #[arg(long)]
    pub(crate) out: PathBuf,
}

#[derive(Args)]
pub(crate) struct QuantizeArgs {
    /// The ONNX policy.
    #[arg(long)]
    pub(crate) model: PathBuf,
    /// A featurised data set: calibration and held-out frames come from it.
    #[arg(long)]
    pub(crate) data: PathBuf,
    /// Trajectories used for calibration (the rest, up to --holdout, are held out).
    #[arg(long, default_value_t = 16)]
    pub(crate) calibration: usize,
    /// Held-out trajectories for the error report.
    #[arg(long, default_value_t = 8)]
    pub(crate) holdout: usize,
    /// Output blob (default: the model's path with .q8).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
}

#[derive(Args)]
pub(crate) struct GoldenArgs {
    /// The ONNX policy (its int8 blob is the same path with .q8).
    #[arg(long)]
    pub(crate) model: PathBuf,
    /// A featurised data set to take the input frames from.
    #[arg(long)]
    pub(crate) data: PathBuf,
    /// Trajectory index in the data set.
    #[arg(long, default_value_t = 0)]
    pub(crate) trajectory: usize,
    /// Frames.
    #[arg(long, default_value_t = 40)]
    pub(crate) frames: usize,
    /// Output (default: models/testdata/NAME.golden.safetensors).
    #[arg(long)]
    pub(crate) out: Option<PathBuf>,
}
