//! crossroom tools: the workflow of the paper as library steps, in the order data flows —
//!
//! | step | module | writes |
//! |---|---|---|
//! | record the expert | [`record`] | a data set: `manifest.json`, `traj-NNNN.safetensors` ([`dataset`]) |
//! | new looks, mirrored copies | [`augment`] | a data set of the same flights |
//! | render and featurise | [`features`] | `feat-`/`rgb-NNNN.safetensors`, `features.json` |
//! | read for training | [`sequences`] | — |
//! | train | [`train`] | `model.onnx`, `model.json` ([`card`]), `loss.png`, `history.csv`, checkpoints |
//! | export a checkpoint | [`export`] | an ONNX policy and its card |
//! | quantise | [`quantize`] | the int8 blob `.q8`, its card entry |
//! | freeze a golden set | [`golden`] | `models/testdata/NAME.golden.safetensors` |
//! | fly and score | [`eval`] | `metrics.md`, flight CSVs, `trajectories.png` |
//! | one shard of a step, then the join | [`shard`], [`merge`] | `parts/STEP-K-of-N.json`, then what one process writes |
//! | a Slurm cluster's job arrays | [`slurm`] | `sbatch` scripts and `submit.sh` |
//! | DAgger | [`dagger`] | per iteration a data set and a model, `dagger.md`, figures |
//! | the paper's tables | [`reproduce`] | `table1.md` / `table2.md`, figures |
//!
//! Each step takes a plain options struct with documented defaults; the `crossroom` binary
//! maps its arguments onto them and prints what they return. [`rooms`] names the room sets,
//! [`progress`] draws progress bars.

pub mod augment;
pub mod card;
pub mod dagger;
pub mod dataset;
pub mod depth_labels;
pub mod ensemble;
pub mod eval;
pub mod export;
pub mod features;
pub mod golden;
pub mod learning;
pub mod merge;
pub mod progress;
pub mod quantize;
pub mod record;
pub mod reproduce;
pub mod rooms;
pub mod sequences;
pub mod shard;
pub mod slurm;
pub mod train;
