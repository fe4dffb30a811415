//! The flying steps: `eval`, `dagger` and `reproduce`.

use super::{BACKBONE, NetArgs, parse_start, slots};
use clap::Args;
use crossroom_sitl::room::Start;
use crossroom_tools::reproduce::Table;
use crossroom_tools::train::Preset;
use std::path::PathBuf;

#[derive(Args)]
pub(crate) struct EvalArgs {
    /// Policies to fly (.q8 int8 blobs or .onnx); each gets its colour in the figure.
    #[arg(long, required = true)]
    pub(crate) policy: Vec<PathBuf>,
    /// Rooms: rc1, rc2-known, rc2-unknown, rc2-dagger, rc2-val, rc2-val2, rc2-test100, or a comma list of
    /// ids and inclusive ranges (rc1:4,rc2:12,FILE,rc2:9000-9099,rc2-val,rc2-val2).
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
    /// Score the imitation loss against the expert that turns for a wall's opening only
    /// within this many metres of it (the `expert_turn_horizon_m` of the policy's data
    /// sets); default: the paper's expert. Crossings do not depend on it.
    #[arg(long, value_parser = super::parse_metres)]
    pub(crate) expert_turn_horizon: Option<f32>,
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
