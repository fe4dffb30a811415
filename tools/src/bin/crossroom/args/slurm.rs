//! `crossroom slurm`: the steps it writes as sbatch scripts, and the scripts' settings.

use clap::{Args, Subcommand};
use std::path::PathBuf;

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
