//! The command line of `crossroom`: clap's structs for every subcommand and the parsers of
//! their values. `main.rs` maps them onto the steps' options.

use anyhow::Result;
use clap::{Args, Parser, Subcommand};
use crossroom_sitl::room::Start;
use crossroom_tools::export::Checkpoint;
use crossroom_tools::reproduce::Table;
use crossroom_tools::sequences::InputKind;
use crossroom_tools::train::{Overrides, Preset, TrainSettings};
use crossroom_train::net::Arch;
use crossroom_train::{ComputeBackend, Sampling, Scheme};
use std::path::PathBuf;

/// The defaults every step shares.
pub(crate) const D: TrainSettings = TrainSettings::DEFAULT;
pub(crate) const BACKBONE: &str = "models/mobilenet_v2_features.onnx";

#[derive(Parser)]
#[command(
    name = "crossroom",
    version,
    about = "crossroom tools: record expert data, featurise, train, export, quantize, eval, DAgger, reproduce"
)]
pub(crate) struct Cli {
    #[command(subcommand)]
    pub(crate) command: Command,
}

#[derive(Subcommand)]
pub(crate) enum Command {
    /// Fly the expert over a data-set spec and write the data set (resumable).
    Record(RecordArgs),
    /// Render every frame of a data set, run the backbone, write features (resumable).
    Features(FeaturesArgs),
    /// Data-set tools.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Train a control network on featurised data sets (resumable with --resume).
    Train(TrainArgs),
    /// Copy a training checkpoint to an ONNX policy with its model card.
    Export(ExportArgs),
    /// Quantise an ONNX policy to the firmware's int8 blob and report its error.
    Quantize(QuantizeArgs),
    /// Rewrite an int8 blob of an older format version in the current one (input recorded).
    Upgrade {
        /// The blobs (.q8); each one's model card (NAME.json) is updated too.
        #[arg(required = true)]
        blobs: Vec<PathBuf>,
    },
    /// Fly policies through rooms and report success, imitation loss and max y.
    Eval(EvalArgs),
    /// Join the parts that `--shard K/N` runs left in DIR/parts/ into what one process
    /// would have written: a recording's manifest, a featurisation's index, an evaluation's
    /// metrics.md, flights/ and trajectories.png.
    Merge {
        /// The --out directory of the shards (with parts/ in it); for record and features,
        /// the data set's.
        dir: PathBuf,
    },
    /// Write a step as Slurm sbatch scripts (job arrays for its shards, afterok chains
    /// between its steps) and submit.sh; --submit also submits them.
    Slurm {
        #[command(subcommand)]
        command: SlurmCommand,
    },
    /// Freeze a model's outputs on recorded frames as a golden test set.
    Golden(GoldenArgs),
    /// DAgger: fly the student in new rooms with the expert annotating, aggregate, retrain.
    Dagger(DaggerArgs),
    /// The paper's experiments, from recording to markdown tables and figures (resumable).
    Reproduce(ReproduceArgs),
    /// Plot the validation loss per epoch of training runs (their history.csv) in one figure.
    Curves {
        /// Training output directories.
        #[arg(required = true)]
        runs: Vec<PathBuf>,
        /// The PNG to write.
        #[arg(long, default_value = "curves.png")]
        out: PathBuf,
    },
    /// Plot policies' success on a room set against the rooms they trained on (a learning
    /// curve, from their model cards: `eval --update-card` records the flights), one line per
    /// architecture, and print the points as a table.
    LearningCurve {
        /// Policies (.onnx or .q8 with their NAME.json card, or training run directories).
        #[arg(required = true)]
        models: Vec<PathBuf>,
        /// The room set whose flights are plotted (choose on rc2-val, never on rc2-test100).
        #[arg(long, default_value = "rc2-val")]
        rooms: String,
        /// The PNG to write.
        #[arg(long, default_value = "learning-curve.png")]
        out: PathBuf,
    },
}

#[derive(Subcommand)]
pub(crate) enum SlurmCommand {
    /// `crossroom eval ARGS`: an array of --shards shards, then `crossroom merge OUT`.
    Eval(SlurmArgs),
    /// `crossroom dagger ARGS`: iteration 0, then per iteration its rollouts as an array of
    /// at most --shards tasks and its fan-in (label, prepare, train, score).
    Dagger(SlurmArgs),
    /// `crossroom reproduce ARGS`: record and prepare the data set in --shards shards each,
    /// train every row as an array task, then fly the rows and write the table.
    Reproduce(SlurmArgs),
}

#[derive(Args)]
pub(crate) struct SlurmArgs {
    /// Where the scripts, submit.sh and the jobs' logs go.
    #[arg(long)]
    pub(crate) emit: PathBuf,
    /// Also submit the chain (sbatch must be on the PATH) and print the job ids.
    #[arg(long)]
    pub(crate) submit: bool,
    /// Array tasks of each sharded step.
    #[arg(long, default_value_t = 4)]
    pub(crate) shards: usize,
    /// Cores of every job (each step's --jobs follows it).
    #[arg(long, default_value_t = 2)]
    pub(crate) cpus_per_task: usize,
    /// GPUs (--gres=gpu:G) of the steps that render: features, evaluation shards, DAgger's
    /// rollouts.
    #[arg(long, default_value_t = 0)]
    pub(crate) gpus: usize,
    /// Slurm partition.
    #[arg(long)]
    pub(crate) partition: Option<String>,
    /// Time limit of every job (e.g. 2:00:00).
    #[arg(long)]
    pub(crate) time: Option<String>,
    /// More #SBATCH options, e.g. --sbatch-arg=--account=lab (several allowed).
    #[arg(long = "sbatch-arg", allow_hyphen_values = true)]
    pub(crate) sbatch: Vec<String>,
    /// The crossroom binary the jobs run (default: this one; it must be where the nodes see it).
    #[arg(long)]
    pub(crate) crossroom: Option<PathBuf>,
    /// The step's own arguments, after `--` (as `crossroom eval|dagger|reproduce` takes them).
    #[arg(last = true, required = true)]
    pub(crate) args: Vec<String>,
}

#[derive(Args)]
pub(crate) struct RecordArgs {
    /// rc1 (108 trajectories) or rc2 (5 training rooms, one random start each).
    #[arg(long)]
    pub(crate) set: Option<String>,
    /// A data-set spec file (TOML or JSON) instead of --set.
    #[arg(long)]
    pub(crate) spec: Option<PathBuf>,
    /// Seed.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Output directory.
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub(crate) jobs: Option<usize>,
    /// Record only shard K of N (every N-th trajectory from the K-th) and write
    /// OUT/parts/record-K-of-N.json instead of the manifest; `crossroom merge OUT` joins them.
    #[arg(long)]
    pub(crate) shard: Option<crossroom_tools::shard::Shard>,
}

#[derive(Args)]
pub(crate) struct FeaturesArgs {
    /// The data-set directory (from `crossroom record`).
    pub(crate) dir: PathBuf,
    /// Backbone ONNX.
    #[arg(long, default_value = BACKBONE)]
    pub(crate) backbone: PathBuf,
    /// Also the left/right recovery cameras.
    #[arg(long)]
    pub(crate) recovery: bool,
    /// Only the first N frames of each trajectory (quick checks).
    #[arg(long)]
    pub(crate) limit_frames: Option<usize>,
    /// Also store the centre image resized to WxH RGB8 (`rgb`), e.g. 128x72 for the
    /// end-to-end network.
    #[arg(long, value_parser = parse_size)]
    pub(crate) raw_rgb: Option<(usize, usize)>,
    /// Only render the centre image resized to WxH RGB8, without the backbone
    /// (`rgb-NNNN.safetensors`, for `crossroom train --input rgb`), e.g. 128x72. With
    /// --recovery also the recovery cameras' images (`crossroom train --input rgb
    /// --recovery`).
    #[arg(long, conflicts_with_all = ["raw_rgb"], value_parser = parse_size)]
    pub(crate) rgb_only: Option<(usize, usize)>,
    /// Cut each camera image into K vertical strips before the backbone and keep each
    /// strip's 1280 features, left to right (K × 1280 a view): where across the image a
    /// thing is survives the global pool. 1 is the paper's features. Featurise a
    /// fresh copy of the data set (its manifest and trajectories) to keep both.
    #[arg(long, default_value_t = 1)]
    pub(crate) strips: usize,
    /// Worker threads (default: all cores).
    #[arg(long)]
    pub(crate) jobs: Option<usize>,
    /// Frames each worker renders in one submit (the images do not depend on it).
    #[arg(long, default_value_t = crossroom_tools::features::DEFAULT_RENDER_BATCH, value_parser = slots())]
    pub(crate) render_batch: usize,
    /// Images the backbone runs in one call (the features do not depend on it).
    #[arg(long, default_value_t = crossroom_tools::features::DEFAULT_BACKBONE_BATCH, value_parser = slots())]
    pub(crate) backbone_batch: usize,
    /// Only shard K of N of the trajectories; DIR/parts/features-K-of-N.json (or rgb-…)
    /// instead of the index, which `crossroom merge DIR` writes.
    #[arg(long)]
    pub(crate) shard: Option<crossroom_tools::shard::Shard>,
}

#[derive(Subcommand)]
pub(crate) enum DatasetCommand {
    /// Write the expert's depth image at every recorded frame (`depth-NNNN.safetensors`, 32x24,
    /// ray-cast from the recorded poses, no renderer): the targets of `crossroom train
    /// --depth-aux`. Reruns keep the labels of unchanged trajectories.
    Depth {
        /// The data-set directory.
        dir: PathBuf,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Verify a data set against its manifest and print counts and control histograms.
    Inspect {
        /// The data-set directory.
        dir: PathBuf,
        /// Also write a PNG montage of this many frames with their labels.
        #[arg(long, default_value_t = 16)]
        montage: usize,
        /// Where the montage goes (default: DIR/montage.png).
        #[arg(long)]
        montage_out: Option<PathBuf>,
    },
    /// Appearance augmentation: copy every flight of a data set under K new looks
    /// (textures and lighting redrawn, geometry and labels kept) into a new data set, to
    /// featurise with `crossroom features` and train beside the original.
    Looks {
        /// The recorded data set.
        dir: PathBuf,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Looks per trajectory.
        #[arg(long, default_value_t = 3)]
        looks: usize,
        /// Seed of the looks.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Also reflect every copy across x = 0 (room and flight): the wall's opening
        /// changes side.
        #[arg(long)]
        mirror: bool,
    },
}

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
pub(crate) struct EvalArgs {
    /// Policies to fly (.q8 int8 blobs or .onnx); each gets its colour in the figure.
    #[arg(long, required = true)]
    pub(crate) policy: Vec<PathBuf>,
    /// Rooms: rc1, rc2-known, rc2-unknown, rc2-dagger, rc2-val, rc2-test100, or a comma list of
    /// ids (rc1:4,rc2:12,FILE).
    #[arg(long, default_value = "rc1")]
    pub(crate) rooms: String,
    /// Start as X,Z (default: the test start 0,1.5).
    #[arg(long, value_parser = parse_start)]
    pub(crate) start: Option<Start>,
    /// Backbone ONNX.
    #[arg(long, default_value = BACKBONE)]
    pub(crate) backbone: PathBuf,
    /// Fly through the full stack: the SITL server and a crossroom-fw process over MAVLink/UDP
    /// (needs .q8 policies).
    #[arg(long)]
    pub(crate) full_stack: bool,
    /// The crossroom-fw binary for --full-stack (default: beside this one).
    #[arg(long)]
    pub(crate) fw: Option<PathBuf>,
    /// Worker threads for the in-process path.
    #[arg(long)]
    pub(crate) jobs: Option<usize>,
    /// Rooms each worker flies at once, their cameras rendered in one submit (in-process
    /// path; the flights do not depend on it).
    #[arg(long, default_value_t = crossroom_tools::eval::DEFAULT_EVAL_BATCH, value_parser = slots())]
    pub(crate) batch: usize,
    /// Output directory: metrics.md, trajectories.png, flights/.
    #[arg(long, default_value = "out/eval")]
    pub(crate) out: PathBuf,
    /// Record the results in each policy's model card (NAME.json beside it).
    #[arg(long)]
    pub(crate) update_card: bool,
    /// Fly only shard K of N (every N-th room from the K-th; K from 0, as
    /// SLURM_ARRAY_TASK_ID) and write its flights to OUT/parts/; `crossroom merge OUT`
    /// joins the parts.
    #[arg(long)]
    pub(crate) shard: Option<crossroom_tools::shard::Shard>,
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

#[derive(Args)]
pub(crate) struct DaggerArgs {
    /// The initial data sets (e.g. RC2's 5 training rooms), featurised for `--input`;
    /// several are aggregated.
    #[arg(long, required = true)]
    pub(crate) data: Vec<PathBuf>,
    #[command(flatten)]
    pub(crate) net: NetArgs,
    /// Iteration 0's student: this trained ONNX policy (trained on `--data`) instead of
    /// training one; with `--finetune`, iteration 1 starts from it.
    #[arg(long)]
    pub(crate) student: Option<PathBuf>,
    /// DAgger iterations.
    #[arg(long, default_value_t = 3)]
    pub(crate) iterations: usize,
    /// New rooms flown per iteration, taken in order from --rooms.
    #[arg(long, default_value_t = 2)]
    pub(crate) rooms_per_iteration: usize,
    /// Rooms the student flies for annotation.
    #[arg(long, default_value = "rc2-dagger")]
    pub(crate) rooms: String,
    /// Fine-tune from the previous iteration's network instead of training from scratch.
    #[arg(long)]
    pub(crate) finetune: bool,
    /// Rooms each iteration is evaluated on (known) …
    #[arg(long, default_value = "rc2-known")]
    pub(crate) known: String,
    /// … and never trained on (unknown).
    #[arg(long, default_value = "rc2-unknown")]
    pub(crate) unknown: String,
    /// Appearance augmentation: also train on every data set's flights (the initial one and
    /// each iteration's) under this many new looks, as `crossroom dataset looks` makes them;
    /// 0 turns it off.
    #[arg(long, default_value_t = 0)]
    pub(crate) looks: usize,
    /// Backbone ONNX.
    #[arg(long, default_value = BACKBONE)]
    pub(crate) backbone: PathBuf,
    /// Train only a head on the frozen encoder of this end-to-end ONNX policy (as `train
    /// --encoder`).
    #[arg(long)]
    pub(crate) encoder: Option<PathBuf>,
    /// Output directory (resumable: finished iterations are kept).
    #[arg(long)]
    pub(crate) out: PathBuf,
    /// Stop after this iteration (a later run goes on from there).
    #[arg(long)]
    pub(crate) until: Option<usize>,
    /// Only fly iteration I's new rooms (those of --shard) with iteration I − 1's student
    /// and write OUT/data-I/parts/rollout-K-of-N.json; the run that reaches iteration I
    /// joins them.
    #[arg(long, requires = "shard")]
    pub(crate) rollout: Option<usize>,
    /// The shard of --rollout.
    #[arg(long, requires = "rollout")]
    pub(crate) shard: Option<crossroom_tools::shard::Shard>,
}

#[derive(Args)]
pub(crate) struct ReproduceArgs {
    /// Which of the paper's tables: 1 (RC1) or 2 (RC2).
    #[arg(long)]
    pub(crate) table: Table,
    /// Where data sets, runs, tables and figures go (resumable: finished steps are kept).
    #[arg(long, default_value = "out/reproduce")]
    pub(crate) out: PathBuf,
    /// Most epochs per training (default: the preset's, 30 or 100; the runs stop early on a
    /// flat validation loss).
    #[arg(long)]
    pub(crate) epochs: Option<usize>,
    /// Seed of the recorded data and of the training.
    #[arg(long, default_value_t = 0)]
    pub(crate) seed: u64,
    /// Train and fly every row once per seed (comma list, e.g. 0,1,2); the table gives the
    /// mean ± spread. Default: --seed.
    #[arg(long, value_delimiter = ',')]
    pub(crate) seeds: Vec<u64>,
    /// Optimisation settings of every training: crossroom or paper (as `train --preset`).
    #[arg(long, default_value_t = Preset::Crossroom)]
    pub(crate) preset: Preset,
    /// Backbone ONNX.
    #[arg(long, default_value = BACKBONE)]
    pub(crate) backbone: PathBuf,
    /// Only these rows (by name, e.g. lstm-ww20; several allowed).
    #[arg(long)]
    pub(crate) only: Vec<String>,
    /// Only train row NAME with seed SEED (NAME:SEED), recording and preparing the data set
    /// first if needed, and fly it (its flights kept for the table); no table (a Slurm
    /// train array's task).
    #[arg(long, value_parser = crossroom_tools::reproduce::parse_row_seed)]
    pub(crate) train: Option<(String, u64)>,
}

/// Parse a step's arguments as its subcommand does (`crossroom slurm STEP -- ARGS`).
pub(crate) fn parse_step<T: clap::Args + clap::FromArgMatches>(step: &'static str, args: &[String]) -> Result<T> {
    let cmd = T::augment_args(clap::Command::new(step).no_binary_name(true));
    let m = cmd.try_get_matches_from(args).map_err(|e| {
        let e = e.to_string();
        anyhow::anyhow!("the arguments after -- (crossroom {step}'s): {}", e.trim_start_matches("error: ").trim_end())
    })?;
    Ok(T::from_arg_matches(&m)?)
}

pub(crate) fn parse_size(s: &str) -> Result<(usize, usize), String> {
    match s.split_once('x').map(|(w, h)| (w.parse::<usize>(), h.parse::<usize>())) {
        Some((Ok(w), Ok(h))) if (1..=1024).contains(&w) && (1..=1024).contains(&h) => Ok((w, h)),
        _ => Err(format!("`{s}`: expected WxH within 1..1024, e.g. 128x72")),
    }
}

pub(crate) fn parse_start(s: &str) -> Result<Start, String> {
    let v: Vec<f32> =
        s.split(',').map(|p| p.trim().parse::<f32>()).collect::<Result<_, _>>().map_err(|e| e.to_string())?;
    match v[..] {
        [x, z] if x.is_finite() && z.is_finite() => Ok(Start { x, z, yaw_offset: 0.0 }),
        _ => Err(format!("`{s}`: expected X,Z")),
    }
}

/// A number of rooms or frames rendered in one submit: 1 to the renderer's most slots.
fn slots() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..=crossroom_sitl::camera::render::MAX_SLOTS as u64)
}
