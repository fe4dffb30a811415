//! `crossroom`: record expert data sets, featurise, train, export, quantise, evaluate.

use std::path::PathBuf;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use crossroom_tools::dataset::{FLAG_COLLISION, FLAG_SUCCESS, Manifest, TrajectoryData};
use crossroom_tools::record::{DatasetSpec, record};
use indicatif::{ProgressBar, ProgressStyle};

#[path = "crossroom/cmd.rs"]
mod cmd;

#[derive(Parser)]
#[command(
    name = "crossroom",
    version,
    about = "crossroom tools: record expert data, featurise, train, export, quantize, eval"
)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Fly the expert over a data-set spec and write the data set (resumable).
    Record {
        /// rc1 (108 trajectories) or rc2 (5 training rooms, one random start each).
        #[arg(long)]
        set: Option<String>,
        /// A data-set spec file (TOML or JSON) instead of --set.
        #[arg(long)]
        spec: Option<PathBuf>,
        /// Seed.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Output directory.
        #[arg(long)]
        out: PathBuf,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Render every frame of a data set, run the backbone, write features (resumable).
    Features {
        /// The data-set directory (from `crossroom record`).
        dir: PathBuf,
        /// Backbone ONNX.
        #[arg(long, default_value = "models/mobilenet_v2_features.onnx")]
        backbone: PathBuf,
        /// Also the left/right recovery cameras.
        #[arg(long)]
        recovery: bool,
        /// Only the first N frames of each trajectory (quick checks).
        #[arg(long)]
        limit_frames: Option<usize>,
        /// Also store the centre image resized to WxH RGB8 (`rgb`), e.g. 128x72 for the
        /// end-to-end network.
        #[arg(long)]
        raw_rgb: Option<String>,
        /// Only render the centre image resized to WxH RGB8, without the backbone
        /// (`rgb-NNNN.safetensors`, for `crossroom train --input rgb`), e.g. 128x72. With
        /// --recovery also the recovery cameras' images (`crossroom train --input rgb
        /// --recovery`).
        #[arg(long, conflicts_with_all = ["raw_rgb"])]
        rgb_only: Option<String>,
        /// Cut each camera image into K vertical strips before the backbone and keep each
        /// strip's 1280 features, left to right (K × 1280 a view): where across the image a
        /// thing is survives the global pool. 1 is the paper's features. Featurise a
        /// fresh copy of the data set (its manifest and trajectories) to keep both.
        #[arg(long, default_value_t = 1)]
        strips: usize,
        /// Worker threads (default: all cores).
        #[arg(long)]
        jobs: Option<usize>,
    },
    /// Data-set tools.
    Dataset {
        #[command(subcommand)]
        command: DatasetCommand,
    },
    /// Train a control network on featurised data sets (resumable with --resume).
    Train(cmd::TrainArgs),
    /// Copy a training checkpoint to an ONNX policy with its model card.
    Export(cmd::ExportArgs),
    /// Quantise an ONNX policy to the firmware's int8 blob and report its error.
    Quantize(cmd::QuantizeArgs),
    /// Fly policies through rooms and report success, imitation loss and max y.
    Eval(cmd::EvalArgs),
    /// Freeze a model's outputs on recorded frames as a golden test set.
    Golden(cmd::GoldenArgs),
    /// DAgger: fly the student in new rooms with the expert annotating, aggregate, retrain.
    Dagger(cmd::DaggerArgs),
    /// The paper's experiments, from recording to markdown tables and figures (resumable).
    Reproduce(cmd::ReproduceArgs),
}

#[derive(Subcommand)]
enum DatasetCommand {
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

fn main() {
    crossroom_sitl::camera::render::quiet_headless_vulkan();
    if let Err(e) = run(Cli::parse()) {
        eprintln!("error: {e:#}");
        std::process::exit(1);
    }
}

fn run(cli: Cli) -> Result<()> {
    match cli.command {
        Command::Train(a) => cmd::train(a),
        Command::Export(a) => cmd::export(a),
        Command::Quantize(a) => cmd::quantize(a),
        Command::Eval(a) => cmd::eval(a).map(|_| ()),
        Command::Golden(a) => cmd::golden(a),
        Command::Dagger(a) => cmd::dagger(a).map(|_| ()),
        Command::Reproduce(a) => cmd::reproduce(a),
        Command::Record { set, spec, seed, out, jobs } => {
            let spec = match (set, spec) {
                (Some(s), None) => DatasetSpec::set(&s, seed),
                (None, Some(p)) => DatasetSpec::load(&p)?,
                _ => bail!("pass exactly one of --set rc1|rc2 and --spec FILE"),
            };
            let n = crossroom_tools::record::plan(&spec)?.len();
            let bar = ProgressBar::new(n as u64).with_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} trajectories {elapsed} eta {eta}")
                    .unwrap_or(ProgressStyle::default_bar()),
            );
            let workers = jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get()));
            let m = record(&spec, &out, workers, &|d, _| bar.set_position(d as u64))
                .with_context(|| format!("recording into {}", out.display()))?;
            bar.finish_and_clear();
            let crossed = m.trajectories.iter().filter(|e| e.outcome == "crossed").count();
            crossroom_sitl::outln!(
                "{} trajectories, {} frames, {crossed} crossed → {}",
                m.trajectories.len(),
                m.frames,
                out.display()
            )?;
            Ok(())
        }
        Command::Features { dir, backbone, recovery, limit_frames, raw_rgb, rgb_only, strips, jobs } => {
            let only = rgb_only.is_some();
            let raw_rgb = match raw_rgb.or(rgb_only) {
                None => None,
                Some(s) => match s.split_once('x').map(|(w, h)| (w.parse::<usize>(), h.parse::<usize>())) {
                    Some((Ok(w), Ok(h))) if (1..=1024).contains(&w) && (1..=1024).contains(&h) => Some((w, h)),
                    _ => bail!("--raw-rgb/--rgb-only `{s}`: expected WxH, e.g. 128x72"),
                },
            };
            let m = Manifest::verify(&dir)?;
            let total =
                m.trajectories.iter().map(|e| limit_frames.map_or(e.frames, |l| l.min(e.frames))).sum::<usize>();
            let bar = ProgressBar::new(m.frames as u64).with_style(
                ProgressStyle::with_template("{bar:40} {pos}/{len} frames {per_sec} {elapsed} eta {eta}")
                    .unwrap_or(ProgressStyle::default_bar()),
            );
            let opts = crossroom_tools::features::FeatureOptions {
                backbone,
                camera: crossroom_sitl::camera::CameraConfig::default(),
                recovery,
                limit_frames,
                raw_rgb,
                workers: jobs.unwrap_or_else(|| std::thread::available_parallelism().map_or(1, |n| n.get())),
                rgb_only: only,
                strips,
            };
            let t0 = std::time::Instant::now();
            crossroom_tools::features::featurise(&dir, &opts, &|d| bar.set_position(d as u64))
                .with_context(|| format!("featurising {}", dir.display()))?;
            bar.finish_and_clear();
            let cams = if recovery { 3 } else { 1 };
            let secs = t0.elapsed().as_secs_f64();
            crossroom_sitl::outln!(
                "{} frames × {cams} camera(s) {} in {secs:.1} s ({:.1} images/s) → {}",
                total,
                if only { "rendered" } else { "featurised" },
                (total * cams) as f64 / secs.max(1e-9),
                dir.join(if only { "rgb.json" } else { "features.json" }).display()
            )?;
            Ok(())
        }
        Command::Dataset { command: DatasetCommand::Looks { dir, out, looks, seed, mirror } } => {
            let m = crossroom_tools::augment::add_copies(&dir, &out, looks, seed, mirror)?;
            crossroom_sitl::outln!(
                "{}: {} trajectories ({looks} looks of each of {}'s), {} frames; featurise it with `crossroom features {}`",
                out.display(),
                m.trajectories.len(),
                dir.display(),
                m.frames,
                out.display()
            )?;
            Ok(())
        }
        Command::Dataset { command: DatasetCommand::Inspect { dir, montage, montage_out } } => {
            let m = Manifest::verify(&dir)?;
            let mut report = format!(
                "{}: {} trajectories, {} frames, all checksums match\n",
                dir.display(),
                m.trajectories.len(),
                m.frames
            );
            let mut hist = [[0usize; 10]; 3];
            let (mut collisions, mut successes) = (0, 0);
            for e in &m.trajectories {
                let t = TrajectoryData::load(&dir.join(&e.file))?;
                for (c, f) in t.control.iter().zip(&t.flags) {
                    for (h, v) in hist.iter_mut().zip([c[0], c[2], c[5]]) {
                        h[(((v + 1.0) / 2.0 * 10.0) as usize).min(9)] += 1;
                    }
                    collisions += (f & FLAG_COLLISION != 0) as usize;
                    successes += (f & FLAG_SUCCESS != 0) as usize;
                }
            }
            report += &format!("success frames {successes}, collision frames {collisions}");
            for (name, h) in ["vx", "vz", "yaw_rate"].iter().zip(hist) {
                let total: usize = h.iter().sum::<usize>().max(1);
                let bars: String =
                    h.iter().map(|&n| [' ', '▁', '▂', '▃', '▄', '▅', '▆', '▇', '█'][(n * 8 / total).min(8)]).collect();
                report += &format!("\n  {name:9} [-1 {bars} +1]  {h:?}");
            }
            if montage > 0 {
                let out = montage_out.unwrap_or_else(|| dir.join("montage.png"));
                let n = crossroom_tools::features::montage(&dir, montage, &out)?;
                report += &format!("\nmontage of {n} frames with their labels: {}", out.display());
            }
            // Printed once at the end, and quietly into a closed pipe (`inspect DIR | head -1`).
            crossroom_sitl::stdout::print(&report)?;
            Ok(())
        }
    }
}
