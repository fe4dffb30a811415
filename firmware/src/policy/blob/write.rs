//! (feature `alloc`) The blob writer, beside its reader: a [`BlobSpec`] (what the quantiser
//! decided, layer by layer) serialised in the layout the module docs give, version
//! [`VERSION`]; and [`upgrade`], which rewrites a version 1 or 2 blob as version 3.

use alloc::vec::Vec;

use super::{Arch, BlobError, BlobView, INPUT_RECORD_AT, MAGIC, VERSION, VERSION_IMAGE, crc32, input_record};
use crate::policy::input::PolicyInput;
use crate::quant::{ConvShape, Multiplier, QParams};

/// A quantised policy, ready to serialise.
#[derive(Debug, Clone, PartialEq)]
pub struct BlobSpec {
    /// Architecture.
    pub arch: Arch,
    /// What the policy takes each frame.
    pub input: PolicyInput,
    /// Input quantisation (an RGB input is the camera's bytes: scale 1/255, zero point −128).
    pub input_q: QParams,
    /// Layers in order: convolutions first (RGB input only), then dense and LSTM layers,
    /// the last dense with float output.
    pub layers: Vec<LayerSpec>,
}

/// One quantised layer.
#[derive(Debug, Clone, PartialEq)]
pub enum LayerSpec {
    /// Convolution, ReLU and 2 × 2 max-pool.
    Conv {
        /// Geometry.
        shape: ConvShape,
        /// Weights `[out][in][k][k]`.
        weights: Vec<i8>,
        /// Bias per output channel, accumulator units.
        bias: Vec<i32>,
        /// Requantisation per output channel.
        mult: Vec<Multiplier>,
        /// Output quantisation.
        q: QParams,
    },
    /// Dense.
    Dense {
        /// Inputs.
        inputs: usize,
        /// Outputs.
        outputs: usize,
        /// ReLU after the layer.
        relu: bool,
        /// Weights `[outputs][inputs]`.
        weights: Vec<i8>,
        /// Bias per output, accumulator units, the input zero point folded in.
        bias: Vec<i32>,
        /// Output stage.
        output: DenseOutputSpec,
    },
    /// LSTM (gates in ONNX order i, o, f, c).
    Lstm {
        /// Inputs.
        inputs: usize,
        /// Hidden size H.
        hidden: usize,
        /// Input weights `[4H][inputs]`.
        wx: Vec<i8>,
        /// Recurrent weights `[4H][H]`.
        wh: Vec<i8>,
        /// Bias per gate row, Wx accumulator units, the input zero point folded in.
        bias: Vec<i32>,
        /// Input path to Q3.12, per gate row.
        mult_x: Vec<Multiplier>,
        /// Recurrent path to Q3.12, per gate row.
        mult_h: Vec<Multiplier>,
    },
}

/// How a dense layer's accumulators leave it.
#[derive(Debug, Clone, PartialEq)]
pub enum DenseOutputSpec {
    /// Requantised to int8.
    Int8 {
        /// Per output.
        mult: Vec<Multiplier>,
        /// Output quantisation.
        q: QParams,
    },
    /// Dequantised: `y = scale[o] · acc` (the last layer).
    Float {
        /// Per output.
        scale: Vec<f32>,
    },
}

/// A layer header: kind, relu, float output, pool, then in and out sizes.
fn header(out: &mut Vec<u8>, flags: [u8; 4], inputs: usize, outputs: usize) {
    out.extend_from_slice(&flags);
    push_u32(out, inputs);
    push_u32(out, outputs);
    push_u32(out, 0);
}

fn push_u32(out: &mut Vec<u8>, v: usize) {
    // Sizes are bounded by the firmware's buffers (far below 2³²); the reader refuses more.
    out.extend_from_slice(&u32::try_from(v).unwrap_or(u32::MAX).to_le_bytes());
}

fn push_i32(out: &mut Vec<u8>, v: i32) {
    out.extend_from_slice(&v.to_le_bytes());
}

fn push_q(out: &mut Vec<u8>, q: QParams) {
    out.extend_from_slice(&q.scale.to_le_bytes());
    push_i32(out, q.zero_point);
}

fn push_mults(out: &mut Vec<u8>, ms: &[Multiplier]) {
    ms.iter().for_each(|m| push_i32(out, m.mult));
    ms.iter().for_each(|m| push_i32(out, m.shift));
}

fn push_padded(out: &mut Vec<u8>, w: &[i8]) {
    out.extend(w.iter().map(|&v| v as u8));
    out.extend(core::iter::repeat_n(0u8, (4 - w.len() % 4) % 4));
}

/// Serialise `spec` as a version [`VERSION`] blob (CRC included). The result is checked by
/// the reader before it is returned, so a spec the firmware would refuse is an error here.
pub fn write(spec: &BlobSpec) -> Result<Vec<u8>, BlobError> {
    let image = spec.input.image().is_some();
    let mut out = Vec::new();
    out.extend_from_slice(&MAGIC);
    out.extend_from_slice(&VERSION.to_le_bytes());
    out.push(spec.arch as u8);
    out.push(image as u8);
    push_u32(&mut out, spec.input.dim());
    push_u32(&mut out, spec.arch.frames());
    push_q(&mut out, spec.input_q);
    out.extend_from_slice(&input_record(spec.input));
    push_u32(&mut out, spec.layers.len());
    let n = spec.layers.len();
    for (i, l) in spec.layers.iter().enumerate() {
        let last = i + 1 == n;
        match l {
            LayerSpec::Conv { shape: s, weights, bias, mult, q } => {
                header(&mut out, [3, 1, 0, 2], s.input_len(), s.output_len());
                for v in [s.in_channels, s.height, s.width, s.kernel] {
                    push_u32(&mut out, v);
                }
                push_padded(&mut out, weights);
                bias.iter().for_each(|&b| push_i32(&mut out, b));
                push_mults(&mut out, mult);
                push_q(&mut out, *q);
            }
            LayerSpec::Dense { inputs, outputs, relu, weights, bias, output } => {
                header(&mut out, [1, *relu as u8, last as u8, 0], *inputs, *outputs);
                push_padded(&mut out, weights);
                bias.iter().for_each(|&b| push_i32(&mut out, b));
                match output {
                    DenseOutputSpec::Float { scale } => {
                        scale.iter().for_each(|s| out.extend_from_slice(&s.to_le_bytes()))
                    }
                    DenseOutputSpec::Int8 { mult, q } => {
                        push_mults(&mut out, mult);
                        push_q(&mut out, *q);
                    }
                }
            }
            LayerSpec::Lstm { inputs, hidden, wx, wh, bias, mult_x, mult_h } => {
                header(&mut out, [2, 0, last as u8, 0], *inputs, *hidden);
                push_padded(&mut out, wx);
                push_padded(&mut out, wh);
                bias.iter().for_each(|&b| push_i32(&mut out, b));
                push_mults(&mut out, mult_x);
                push_mults(&mut out, mult_h);
            }
        }
    }
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    BlobView::parse(&out)?;
    Ok(out)
}

/// Rewrite a version 1 or 2 blob as version 3, recording `input` (what the policy takes:
/// the tools pass the model card's; `None` takes [`PolicyInput::legacy`]'s rule). Weights
/// and tables are copied unchanged, so the int8 policy computes exactly what it did. A
/// version 3 blob is returned as it is when `input` agrees with its record.
pub fn upgrade(bytes: &[u8], input: Option<PolicyInput>) -> Result<Vec<u8>, BlobError> {
    let view = BlobView::parse(bytes)?;
    let input = input.unwrap_or(view.input);
    if view.version == VERSION {
        return if input == view.input { Ok(bytes.to_vec()) } else { Err(BlobError::BadInput) };
    }
    if input.dim() != view.input_dim() || input.image() != view.image() {
        return Err(BlobError::BadInput);
    }
    debug_assert!(view.version <= VERSION_IMAGE);
    let body = &bytes[..bytes.len() - 4];
    let mut out = Vec::with_capacity(bytes.len() + super::INPUT_RECORD_LEN);
    out.extend_from_slice(&body[..INPUT_RECORD_AT]);
    out[4..6].copy_from_slice(&VERSION.to_le_bytes());
    out.extend_from_slice(&input_record(input));
    // The layer count and the layers, as they were.
    out.extend_from_slice(&body[INPUT_RECORD_AT..]);
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    BlobView::parse(&out)?;
    Ok(out)
}

/// The same blob in the version 1 or 2 layout (no input record), for tests that check old
/// blobs still load: version 2 if it takes an image, else version 1.
pub fn downgrade(bytes: &[u8]) -> Result<Vec<u8>, BlobError> {
    let view = BlobView::parse(bytes)?;
    if view.version != VERSION {
        return Ok(bytes.to_vec());
    }
    let body = &bytes[..bytes.len() - 4];
    let version = if view.image().is_some() { VERSION_IMAGE } else { super::VERSION_FEATURES };
    let mut out = Vec::with_capacity(bytes.len());
    out.extend_from_slice(&body[..INPUT_RECORD_AT]);
    out[4..6].copy_from_slice(&version.to_le_bytes());
    out.extend_from_slice(&body[INPUT_RECORD_AT + super::INPUT_RECORD_LEN..]);
    let crc = crc32(&out);
    out.extend_from_slice(&crc.to_le_bytes());
    BlobView::parse(&out)?;
    Ok(out)
}
