//! Running an exported policy on tract-onnx: the parity reference for export, the float
//! baseline the int8 firmware is timed against, a float policy for evaluation flights, and
//! the frozen encoder that turns a data set's images into a head's features.

use tract_onnx::prelude::*;

use crate::TrainError;
use crate::onnx;
use crossroom_firmware::policy::float::FloatEncoder;
use crossroom_firmware::policy::{Arch, PolicyInput};
use rayon::prelude::*;

type Plan = std::sync::Arc<TypedRunnableModel>;

/// An exported policy, optimised by tract for one window length `S` and batch `N`.
#[derive(Debug)]
pub struct OnnxPolicy {
    plan: Plan,
    /// Which network.
    pub kind: Arch,
    /// What it takes each frame.
    pub input: PolicyInput,
    /// Window length the plan takes (1 for the frame-wise networks).
    pub steps: usize,
    /// Batch.
    pub batch: usize,
    /// LSTM layers and width (0 for the frame-wise networks).
    pub layers: usize,
    /// LSTM width.
    pub hidden: usize,
}

/// One run's outputs.
#[derive(Debug, Clone, PartialEq)]
pub struct OnnxOutput {
    /// Controls, `[S, N, 6]` (or `[N, 6]`).
    pub y: Vec<f32>,
    /// Final hidden state `[layers, N, H]` (empty for the frame-wise networks).
    pub hn: Vec<f32>,
    /// Final cell state.
    pub cn: Vec<f32>,
}

fn err(e: TractError) -> TrainError {
    TrainError::Onnx(format!("{e:#}"))
}

impl OnnxPolicy {
    /// Load `bytes` for windows of `steps` frames and batches of `batch`.
    pub fn load(bytes: &[u8], steps: usize, batch: usize) -> Result<Self, TrainError> {
        let policy = onnx::import(bytes)?;
        let kind = policy.arch;
        let (layers, hidden) = policy
            .layers
            .iter()
            .filter_map(|l| {
                if let crossroom_firmware::policy::float::FloatLayer::Lstm(l) = l { Some(l.hidden) } else { None }
            })
            .fold((0, 0), |(n, _), h| (n + 1, h));
        let d = policy.input_dim();
        let mut model = tract_onnx::onnx().model_for_read(&mut &bytes[..]).map_err(err)?;
        if kind == Arch::Lstm {
            model = model
                .with_input_fact(0, f32::fact([steps, batch, d]).into())
                .map_err(err)?
                .with_input_fact(1, f32::fact([layers, batch, hidden]).into())
                .map_err(err)?
                .with_input_fact(2, f32::fact([layers, batch, hidden]).into())
                .map_err(err)?;
        } else {
            model = model.with_input_fact(0, f32::fact([batch, d * kind.frames()]).into()).map_err(err)?;
        }
        let plan = model.into_optimized().map_err(err)?.into_runnable().map_err(err)?;
        let steps = if kind == Arch::Lstm { steps } else { 1 };
        Ok(OnnxPolicy { plan, kind, input: policy.input, steps, batch, layers, hidden })
    }

    /// Values per frame.
    pub fn input_dim(&self) -> usize {
        self.input.dim()
    }

    /// An end-to-end network's image (width, height).
    pub fn image(&self) -> Option<(usize, usize)> {
        self.input.image()
    }

    /// Run: `x` `[S, N, D]` (LSTM) or `[N, frames·D]`; `h0`/`c0` `[layers, N, H]` for the LSTM.
    pub fn run(&self, x: &[f32], h0: &[f32], c0: &[f32]) -> Result<OnnxOutput, TrainError> {
        let t = |shape: &[usize], v: &[f32]| -> Result<TValue, TrainError> {
            if v.len() != shape.iter().product::<usize>() {
                return Err(TrainError::Data(format!("input of {} values for shape {shape:?}", v.len())));
            }
            Ok(Tensor::from_shape(shape, v).map_err(err)?.into())
        };
        let out = if self.kind == Arch::Lstm {
            let st = [self.layers, self.batch, self.hidden];
            self.plan
                .run(tvec!(t(&[self.steps, self.batch, self.input_dim()], x)?, t(&st, h0)?, t(&st, c0)?))
                .map_err(err)?
        } else {
            self.plan.run(tvec!(t(&[self.batch, self.input_dim() * self.kind.frames()], x)?)).map_err(err)?
        };
        let take = |i: usize| -> Result<Vec<f32>, TrainError> {
            match out.get(i) {
                Some(v) => Ok(v.to_plain_array_view::<f32>().map_err(err)?.iter().copied().collect()),
                None => Ok(Vec::new()),
            }
        };
        Ok(OnnxOutput { y: take(0)?, hn: take(1)?, cn: take(2)? })
    }
}

/// An end-to-end policy's convolution encoder on tract, `batch` images a call, the calls
/// spread over rayon's threads. Encoding a data set is the slow part of training a head on a
/// frozen encoder, and tract's convolutions, one image a call, beat burn's batched forward
/// pass on the CPU (`cargo bench -p crossroom-train --bench train -- encode`).
#[derive(Debug)]
pub struct OnnxEncoder {
    plan: Plan,
    batch: usize,
    input_len: usize,
    features: usize,
}

impl OnnxEncoder {
    /// `encoder` ([`crate::onnx::export_encoder`]) optimised for batches of `batch` images.
    pub fn new(encoder: &FloatEncoder, batch: usize) -> Result<Self, TrainError> {
        if batch == 0 {
            return Err(TrainError::Model("an encoder batch of 0 images".into()));
        }
        let bytes = onnx::export_encoder(encoder)?;
        let (input_len, features) = (encoder.input_len(), encoder.output_len());
        let plan = tract_onnx::onnx()
            .model_for_read(&mut &bytes[..])
            .map_err(err)?
            .with_input_fact(0, f32::fact([batch, input_len]).into())
            .map_err(err)?
            .into_optimized()
            .map_err(err)?
            .into_runnable()
            .map_err(err)?;
        Ok(OnnxEncoder { plan, batch, input_len, features })
    }

    /// Features per image.
    pub fn features(&self) -> usize {
        self.features
    }

    /// `images` (a whole number of images, each `3·H·W` values) → `[N, features]`,
    /// row-major. A last partial batch is padded with black images whose features are
    /// dropped.
    pub fn encode(&self, images: &[f32]) -> Result<Vec<f32>, TrainError> {
        if !images.len().is_multiple_of(self.input_len) {
            return Err(TrainError::Data(format!(
                "{} values are not a whole number of {}-value images",
                images.len(),
                self.input_len
            )));
        }
        let parts: Vec<Vec<f32>> = images
            .par_chunks(self.batch * self.input_len)
            .map(|chunk| {
                let n = chunk.len() / self.input_len;
                // Only a last, partial batch is copied, to be padded.
                let padded;
                let full = if n == self.batch {
                    chunk
                } else {
                    padded = [chunk, &vec![0.0; (self.batch - n) * self.input_len]].concat();
                    &padded
                };
                let x = Tensor::from_shape(&[self.batch, self.input_len], full).map_err(err)?;
                let out = self.plan.run(tvec!(x.into())).map_err(err)?;
                let y = out[0].to_plain_array_view::<f32>().map_err(err)?;
                Ok(y.iter().take(n * self.features).copied().collect())
            })
            .collect::<Result<_, TrainError>>()?;
        Ok(parts.concat())
    }
}
