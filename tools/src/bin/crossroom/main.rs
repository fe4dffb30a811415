//! `crossroom`: the workflow's steps on the command line. Each subcommand maps its
//! arguments onto a step's options (`crossroom_tools::*`) and prints what the step returns.

mod args;

use anyhow::{Context, Result, bail};
use clap::Parser;
use crossroom_io::{outln, print};
use crossroom_sitl::room::Start;
use crossroom_tools::dagger::DaggerOptions;
use crossroom_tools::eval::EvalRun;
use crossroom_tools::export::ExportOptions;
use crossroom_tools::features::FeatureOptions;
use crossroom_tools::golden::GoldenOptions;
use crossroom_tools::quantize::QuantizeOptions;
use crossroom_tools::record::DatasetSpec;
use crossroom_tools::reproduce::ReproduceOptions;
use crossroom_tools::train::{Overrides, TrainOptions, TrainSettings};

use args::*;

fn main() {
    crossroom_sitl::camera::render::quiet_headless_vulkan();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    use crossroom_tools as t;
    match cli.command {
        Command::Record(a) => {
            let spec = match (a.set, a.spec) {
                (Some(s), None) => DatasetSpec::set(&s, a.seed),
                (None, Some(p)) => DatasetSpec::load(&p)?,
                _ => bail!("pass exactly one of --set rc1|rc2 and --spec FILE"),
            };
            let jobs = a.jobs.unwrap_or_else(t::progress::all_cores);
            match a.shard {
                Some(s) => outln!("{}", t::record::record_shard_with_progress(&spec, &a.out, s, jobs)?)?,
                None => outln!("{}", t::record::record_with_progress(&spec, &a.out, jobs)?)?,
            }
        }
        Command::Features(a) => {
            let opts = FeatureOptions {
                recovery: a.recovery,
                limit_frames: a.limit_frames,
                raw_rgb: a.raw_rgb.or(a.rgb_only),
                rgb_only: a.rgb_only.is_some(),
                strips: a.strips,
                shard: a.shard,
                workers: a.jobs.unwrap_or_else(t::progress::all_cores),
                render_batch: a.render_batch,
                backbone_batch: a.backbone_batch,
                ..FeatureOptions::new(a.backbone)
            };
            outln!("{}", t::features::featurise_with_progress(&a.dir, &opts)?)?;
        }
        Command::Dataset { command: DatasetCommand::Looks { dir, out, looks, seed, mirror } } => {
            let m = t::augment::add_copies(&dir, &out, looks, seed, mirror)?;
            outln!(
                "{}: {} trajectories ({looks} looks of each of {}'s), {} frames; featurise it with `crossroom features {}`",
                out.display(),
                m.trajectories.len(),
                dir.display(),
                m.frames,
                out.display()
            )?;
        }
        Command::Dataset { command: DatasetCommand::Depth { dir, jobs } } => {
            let workers = jobs.unwrap_or_else(t::progress::all_cores);
            outln!("{}", t::depth_labels::label_depth_with_progress(&dir, workers)?)?;
        }
        Command::Dataset { command: DatasetCommand::Inspect { dir, montage, montage_out } } => {
            // Printed once at the end, and quietly into a closed pipe (`inspect DIR | head -1`).
            print(&t::dataset::inspect(&dir, montage, montage_out)?)?;
        }
        Command::Train(a) => {
            let given = Overrides {
                batch: a.batch,
                lr_decay: a.lr_decay,
                clip: a.clip,
                patience: a.patience,
                ..Overrides::default()
            };
            let settings = TrainSettings { hidden: a.hidden, val_fraction: a.val_fraction, ..a.net.settings(given) };
            let o =
                TrainOptions { data: a.data, out: a.out, init: a.init, resume: a.resume, encoder: a.encoder, settings };
            outln!("{}", t::train::train(&o)?)?;
        }
        Command::Export(a) => {
            let o = ExportOptions { run: a.run, checkpoint: a.checkpoint, out: a.out };
            let from = t::export::export(&o)?;
            outln!("{} → {} (+ {})", from.display(), o.out.display(), o.out.with_extension("json").display())?;
        }
        Command::Ensemble(a) => outln!("{}", t::ensemble::ensemble(&a.models, &a.out)?)?,
        Command::Quantize(a) => {
            let o = QuantizeOptions {
                calibration: a.calibration,
                holdout: a.holdout,
                out: a.out,
                ..QuantizeOptions::new(a.model, a.data)
            };
            outln!("{}", t::quantize::quantize_model(&o)?)?;
        }
        Command::Upgrade { blobs } => {
            for b in &blobs {
                outln!("{}", t::quantize::upgrade_blob(b)?)?;
            }
        }
        Command::Eval(a) => {
            let o = EvalRun {
                start: a.start.unwrap_or(Start::TEST),
                full_stack: a.full_stack,
                fw: a.fw,
                workers: a.jobs,
                batch: a.batch,
                out: a.out,
                update_card: a.update_card,
                shard: a.shard,
                expert_turn_horizon: a.expert_turn_horizon,
                ..EvalRun::new(a.policy, &a.rooms, a.backbone)
            };
            t::eval::evaluate(&o, &|table| {
                let _ = print(table);
            })?;
            match o.shard {
                Some(s) => outln!("part: {}", s.part_path(&o.out).display())?,
                None => outln!(
                    "metrics: {}\ntrajectories: {}",
                    o.out.join("metrics.md").display(),
                    o.out.join("trajectories.png").display()
                )?,
            }
        }
        Command::Merge { dir } => {
            let m = t::merge::merge(&dir)?;
            print(&m.to_string())?;
            if !m.eval.is_empty() {
                outln!(
                    "metrics: {}\ntrajectories: {}",
                    dir.join("metrics.md").display(),
                    dir.join("trajectories.png").display()
                )?;
            }
        }
        Command::Slurm { command } => slurm(command)?,
        Command::Golden(a) => {
            let o = GoldenOptions {
                trajectory: a.trajectory,
                frames: a.frames,
                out: a.out,
                ..GoldenOptions::new(a.model, a.data)
            };
            let (out, n) = t::golden::golden(&o)?;
            outln!("{n} frames of {} → {}", o.data.display(), out.display())?;
        }
        Command::Dagger(a) => {
            let o = DaggerOptions {
                student: a.student,
                iterations: a.iterations,
                rooms_per_iteration: a.rooms_per_iteration,
                rooms: a.rooms,
                finetune: a.finetune,
                known: a.known,
                unknown: a.unknown,
                looks: a.looks,
                encoder: a.encoder,
                until: a.until,
                rollout: a.rollout.zip(a.shard),
                train: a.net.settings(Overrides::default()),
                ..DaggerOptions::new(a.data, a.out, a.backbone)
            };
            outln!("{}", t::dagger::dagger(&o)?)?;
        }
        Command::Curves { runs, out } => {
            t::train::plot_validation_curves(&runs, &out)?;
            outln!("{}", out.display())?;
        }
        Command::LearningCurve { models, rooms, out } => {
            let points = t::learning::points(&models, &rooms)?;
            t::learning::plot(&points, &rooms, &out)?;
            outln!("{}{}", t::learning::table(&points), out.display())?;
        }
        Command::Reproduce(a) => {
            let o = reproduce_options(a);
            let r = t::reproduce::reproduce(&o).with_context(|| format!("reproducing into {}", o.out.display()))?;
            outln!("{r}")?;
        }
    }
    Ok(())
}

fn reproduce_options(a: ReproduceArgs) -> ReproduceOptions {
    ReproduceOptions {
        epochs: a.epochs,
        seed: a.seed,
        seeds: a.seeds,
        preset: a.preset,
        only: a.only,
        train_one: a.train,
        ..ReproduceOptions::new(a.table, a.out, a.backbone)
    }
}

/// `crossroom slurm STEP`: the step's arguments checked as the step takes them, its chain
/// written (and submitted).
fn slurm(command: SlurmCommand) -> Result<()> {
    use crossroom_tools::slurm;
    let (SlurmCommand::Eval(s) | SlurmCommand::Dagger(s) | SlurmCommand::Reproduce(s)) = &command;
    let (workdir, crossroom) = slurm::here(s.crossroom.as_deref())?;
    let plan = match &command {
        SlurmCommand::Eval(s) => {
            let a: EvalArgs = parse_step("eval", &s.args)?;
            slurm::eval_plan(&s.args, &a.out, s.shards, workdir, crossroom)?
        }
        SlurmCommand::Dagger(s) => {
            let a: DaggerArgs = parse_step("dagger", &s.args)?;
            slurm::dagger_plan(&s.args, a.iterations, a.rooms_per_iteration, s.shards, workdir, crossroom)?
        }
        SlurmCommand::Reproduce(s) => {
            let o = reproduce_options(parse_step("reproduce", &s.args)?);
            slurm::reproduce_plan(&slurm::reproduce_chain(&o, s.args.clone())?, s.shards, workdir, crossroom)?
        }
    };
    let res = slurm::Resources {
        cpus_per_task: s.cpus_per_task,
        gpus: s.gpus,
        partition: s.partition.clone(),
        time: s.time.clone(),
        extra: s.sbatch.clone(),
    };
    outln!("{}", slurm::emit_and_submit(&plan, &res, &s.emit, s.submit)?)?;
    Ok(())
}
