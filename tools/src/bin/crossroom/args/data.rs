//! The data steps: `record`, `features` and `dataset`.

use super::{BACKBONE, parse_size, slots};
use clap::{Args, Subcommand};
use std::path::PathBuf;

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
