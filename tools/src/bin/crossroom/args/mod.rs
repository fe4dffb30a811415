//! The command line of `crossroom`: clap's structs for every subcommand and the parsers of
//! their values, one module for each family of steps. `main.rs` maps them onto the steps'
//! options.

use anyhow::Result;
use clap::{Parser, Subcommand};
use crossroom_sitl::room::Start;
use crossroom_tools::train::TrainSettings;
use std::path::PathBuf;

mod data;
mod fly;
mod learn;
mod slurm;

pub(crate) use data::*;
pub(crate) use fly::*;
pub(crate) use learn::*;
pub(crate) use slurm::*;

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
    /// Merge policies of one shape (other seeds or data, one frozen encoder) into one wider
    /// policy that steers as the mean of theirs; its card holds theirs.
    Ensemble(EnsembleArgs),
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

/// A distance in metres: finite and above zero.
pub(crate) fn parse_metres(s: &str) -> Result<f32, String> {
    match s.trim().parse::<f32>() {
        Ok(m) if m.is_finite() && m > 0.0 => Ok(m),
        _ => Err(format!("`{s}`: expected a distance in metres above 0")),
    }
}

/// A number of rooms or frames rendered in one submit: 1 to the renderer's most slots.
fn slots() -> clap::builder::RangedU64ValueParser<usize> {
    clap::builder::RangedU64ValueParser::<usize>::new().range(1..=crossroom_sitl::camera::render::MAX_SLOTS as u64)
}
