//! The int8 policy blob: versioned header, architecture, shapes, per-channel requantisation,
//! weights, CRC-32. Parsed zero-copy from `&[u8]` (flash or a file); weights and tables are
//! read in place, little-endian.
//!
//! ```text
//! 0   magic "CRQ8"           4   version u16 (1)     6  arch u8 (1 fc, 2 fc5, 3 lstm)  7 reserved
//! 8   input_dim u32          12  frames u32 (1, or 5 for fc5)
//! 16  input scale f32        20  input zero point i32
//! 24  layer count u32        28  layers…             end-4  CRC-32 (IEEE) of all bytes before
//! layer header (16 B): kind u8 (1 dense, 2 lstm), relu u8, float_out u8, 0, in u32, out u32, 0 u32
//! dense:  weights i8[out·in] (padded to 4), bias i32[out] (with −zp_in·Σw folded in), then
//!         int8 out: mult i32[out], shift i32[out], out scale f32, out zero point i32
//!         float out: scale f32[out]   (y = scale · acc)
//! lstm (out = hidden H, gates in ONNX order i, o, f, c):
//!         Wx i8[4H·in] (pad 4), Wh i8[4H·H] (pad 4), bias i32[4H] (Wx accumulator units, −zp·Σw folded),
//!         mult_x i32[4H], shift_x i32[4H], mult_h i32[4H], shift_h i32[4H]  (→ Q3.12)
//! ```

use core::fmt;

use crate::quant::{Multiplier, QParams};

/// Magic bytes.
pub const MAGIC: [u8; 4] = *b"CRQ8";
/// Format version.
pub const VERSION: u16 = 1;
/// Header length before the layers.
pub const HEADER_LEN: usize = 28;
/// Layer header length.
pub const LAYER_HEADER_LEN: usize = 16;
/// Most layers a blob may have.
pub const MAX_LAYERS: usize = 6;

/// Network architecture.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Arch {
    /// Fully connected on one frame's features.
    Fc = 1,
    /// Fully connected on five consecutive frames' features.
    Fc5 = 2,
    /// Recurrent (LSTM layers, then dense).
    Lstm = 3,
}

/// Why a blob was refused.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BlobError {
    /// Shorter than its structure requires.
    Truncated {
        /// Bytes needed.
        needed: usize,
        /// Bytes present.
        len: usize,
    },
    /// Not a crossroom int8 blob.
    BadMagic,
    /// A version this firmware does not read.
    UnsupportedVersion(u16),
    /// The CRC does not match: corrupt or truncated.
    BadCrc {
        /// CRC stored in the blob.
        stored: u32,
        /// CRC computed over the blob.
        computed: u32,
    },
    /// Unknown architecture byte.
    BadArch(u8),
    /// Unknown layer kind, or a layer that does not fit its neighbours.
    BadLayer(usize),
    /// Shapes exceed the firmware's fixed buffers.
    TooLarge(usize),
    /// Quantisation parameters out of range (layer index, or usize::MAX for the input).
    BadQuant(usize),
    /// The blob expects a different input size than the backbone gives.
    InputMismatch {
        /// What the blob expects.
        expected: usize,
        /// What is given.
        got: usize,
    },
    /// Bytes left over after the last layer.
    TrailingBytes(usize),
}

impl fmt::Display for BlobError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            BlobError::Truncated { needed, len } => write!(f, "policy blob truncated: needs {needed} bytes, has {len}"),
            BlobError::BadMagic => write!(f, "not a crossroom int8 policy blob (bad magic)"),
            BlobError::UnsupportedVersion(v) => {
                write!(f, "policy blob version {v} is not supported (this firmware reads {VERSION})")
            }
            BlobError::BadCrc { stored, computed } => {
                write!(f, "policy blob CRC mismatch: stored {stored:08x}, computed {computed:08x}")
            }
            BlobError::BadArch(a) => write!(f, "unknown policy architecture {a}"),
            BlobError::BadLayer(i) => write!(f, "policy layer {i} is malformed or does not fit its neighbours"),
            BlobError::TooLarge(i) => write!(f, "policy layer {i} exceeds the firmware's buffers"),
            BlobError::BadQuant(i) => write!(f, "policy layer {i} has invalid quantisation parameters"),
            BlobError::InputMismatch { expected, got } => {
                write!(f, "policy expects {expected} input features, the backbone gives {got}")
            }
            BlobError::TrailingBytes(n) => write!(f, "policy blob has {n} unexpected trailing bytes"),
        }
    }
}

/// CRC-32 (IEEE 802.3, as zlib) of `bytes`.
pub fn crc32(bytes: &[u8]) -> u32 {
    const CRC: crc::Crc<u32> = crc::Crc::<u32>::new(&crc::CRC_32_ISO_HDLC);
    CRC.checksum(bytes)
}

/// Little-endian array of 4-byte values read in place.
#[derive(Debug, Clone, Copy)]
pub struct Le32<'a>(&'a [u8]);

impl<'a> Le32<'a> {
    /// Number of values.
    pub fn len(&self) -> usize {
        self.0.len() / 4
    }
    /// Whether empty.
    pub fn is_empty(&self) -> bool {
        self.0.is_empty()
    }
    /// Value `i` as i32 (0 if out of range).
    pub fn i32(&self, i: usize) -> i32 {
        self.0.get(4 * i..4 * i + 4).map_or(0, |b| i32::from_le_bytes([b[0], b[1], b[2], b[3]]))
    }
    /// Value `i` as f32 (0 if out of range).
    pub fn f32(&self, i: usize) -> f32 {
        f32::from_bits(self.i32(i) as u32)
    }
}

/// A dense layer's tables.
#[derive(Debug, Clone, Copy)]
pub struct DenseView<'a> {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// ReLU after the layer.
    pub relu: bool,
    /// Row-major int8 weights `[outputs][inputs]`.
    pub weights: &'a [u8],
    /// Bias per output, in accumulator units (zero-point correction folded in).
    pub bias: Le32<'a>,
    /// Output stage.
    pub output: DenseOutput<'a>,
}

/// How a dense layer's accumulators leave it.
#[derive(Debug, Clone, Copy)]
pub enum DenseOutput<'a> {
    /// Requantised to int8.
    Int8 {
        /// Q31 mantissas per output.
        mult: Le32<'a>,
        /// Shifts per output.
        shift: Le32<'a>,
        /// Output quantisation.
        q: QParams,
    },
    /// Dequantised to f32: `y = scale[o] · acc`.
    Float {
        /// Scales per output.
        scale: Le32<'a>,
    },
}

/// An LSTM layer's tables.
#[derive(Debug, Clone, Copy)]
pub struct LstmView<'a> {
    /// Input size.
    pub inputs: usize,
    /// Hidden size H.
    pub hidden: usize,
    /// Input weights `[4H][inputs]`.
    pub wx: &'a [u8],
    /// Recurrent weights `[4H][H]`.
    pub wh: &'a [u8],
    /// Bias per gate row, in Wx accumulator units.
    pub bias: Le32<'a>,
    /// Input-path multipliers to Q3.12 (mantissa, shift).
    pub mult_x: Le32<'a>,
    /// See `mult_x`.
    pub shift_x: Le32<'a>,
    /// Recurrent-path multipliers to Q3.12.
    pub mult_h: Le32<'a>,
    /// See `mult_h`.
    pub shift_h: Le32<'a>,
}

/// One layer.
#[derive(Debug, Clone, Copy)]
pub enum LayerView<'a> {
    /// Dense.
    Dense(DenseView<'a>),
    /// LSTM.
    Lstm(LstmView<'a>),
}

/// A parsed, validated blob; borrows the bytes.
#[derive(Debug, Clone, Copy)]
pub struct BlobView<'a> {
    /// Architecture.
    pub arch: Arch,
    /// Features per frame.
    pub input_dim: usize,
    /// Frames concatenated at the input (5 for fc5).
    pub frames: usize,
    /// Input quantisation.
    pub input_q: QParams,
    layers: [Option<LayerView<'a>>; MAX_LAYERS],
    n_layers: usize,
}

struct Reader<'a> {
    b: &'a [u8],
    at: usize,
}

impl<'a> Reader<'a> {
    fn take(&mut self, n: usize) -> Result<&'a [u8], BlobError> {
        let end = self.at.checked_add(n).ok_or(BlobError::Truncated { needed: usize::MAX, len: self.b.len() })?;
        let s = self.b.get(self.at..end).ok_or(BlobError::Truncated { needed: end, len: self.b.len() })?;
        self.at = end;
        Ok(s)
    }
    fn padded(&mut self, n: usize) -> Result<&'a [u8], BlobError> {
        let s = self.take(n)?;
        self.take((4 - n % 4) % 4)?;
        Ok(s)
    }
    fn u32(&mut self) -> Result<u32, BlobError> {
        let s = self.take(4)?;
        Ok(u32::from_le_bytes([s[0], s[1], s[2], s[3]]))
    }
    fn le32(&mut self, n: usize) -> Result<Le32<'a>, BlobError> {
        Ok(Le32(self.take(n.checked_mul(4).ok_or(BlobError::Truncated { needed: usize::MAX, len: self.b.len() })?)?))
    }
}

/// Largest layer width the firmware's buffers hold.
pub const MAX_WIDTH: usize = 6400;
/// Largest LSTM hidden size.
pub const MAX_HIDDEN: usize = 256;

impl<'a> BlobView<'a> {
    /// Parse and validate: magic, version, CRC, architecture, shapes and quantisation.
    pub fn parse(bytes: &'a [u8]) -> Result<Self, BlobError> {
        if bytes.len() < HEADER_LEN + 4 {
            return Err(BlobError::Truncated { needed: HEADER_LEN + 4, len: bytes.len() });
        }
        if bytes[..4] != MAGIC {
            return Err(BlobError::BadMagic);
        }
        let version = u16::from_le_bytes([bytes[4], bytes[5]]);
        if version != VERSION {
            return Err(BlobError::UnsupportedVersion(version));
        }
        let (body, tail) = bytes.split_at(bytes.len() - 4);
        let stored = u32::from_le_bytes([tail[0], tail[1], tail[2], tail[3]]);
        let computed = crc32(body);
        if stored != computed {
            return Err(BlobError::BadCrc { stored, computed });
        }
        let arch = match body[6] {
            1 => Arch::Fc,
            2 => Arch::Fc5,
            3 => Arch::Lstm,
            a => return Err(BlobError::BadArch(a)),
        };
        let mut r = Reader { b: body, at: 8 };
        let input_dim = r.u32()? as usize;
        let frames = r.u32()? as usize;
        let scale = f32::from_bits(r.u32()?);
        let zp = r.u32()? as i32;
        let input_q = QParams { scale, zero_point: zp };
        if !valid_q(scale, zp) {
            return Err(BlobError::BadQuant(usize::MAX));
        }
        let expect_frames = if arch == Arch::Fc5 { 5 } else { 1 };
        if frames != expect_frames || input_dim == 0 || input_dim.saturating_mul(frames) > MAX_WIDTH {
            return Err(BlobError::TooLarge(0));
        }
        let n_layers = r.u32()? as usize;
        if n_layers == 0 || n_layers > MAX_LAYERS {
            return Err(BlobError::BadLayer(0));
        }
        let mut layers = [None; MAX_LAYERS];
        let mut width = input_dim * frames;
        for (i, slot) in layers.iter_mut().enumerate().take(n_layers) {
            let h = r.take(LAYER_HEADER_LEN)?;
            let (kind, relu, float_out) = (h[0], h[1] != 0, h[2] != 0);
            let inputs = u32::from_le_bytes([h[4], h[5], h[6], h[7]]) as usize;
            let outputs = u32::from_le_bytes([h[8], h[9], h[10], h[11]]) as usize;
            if inputs != width || outputs == 0 {
                return Err(BlobError::BadLayer(i));
            }
            let last = i + 1 == n_layers;
            let layer = match kind {
                1 => {
                    if outputs > MAX_WIDTH || float_out != last {
                        return Err(if outputs > MAX_WIDTH { BlobError::TooLarge(i) } else { BlobError::BadLayer(i) });
                    }
                    let weights = r.padded(outputs.checked_mul(inputs).ok_or(BlobError::TooLarge(i))?)?;
                    let bias = r.le32(outputs)?;
                    let output = if float_out {
                        DenseOutput::Float { scale: r.le32(outputs)? }
                    } else {
                        let (mult, shift) = (r.le32(outputs)?, r.le32(outputs)?);
                        let scale = f32::from_bits(r.u32()?);
                        let zp = r.u32()? as i32;
                        if !valid_q(scale, zp) {
                            return Err(BlobError::BadQuant(i));
                        }
                        check_multipliers(mult, shift, i)?;
                        DenseOutput::Int8 { mult, shift, q: QParams { scale, zero_point: zp } }
                    };
                    LayerView::Dense(DenseView { inputs, outputs, relu, weights, bias, output })
                }
                2 => {
                    if outputs > MAX_HIDDEN || last || arch != Arch::Lstm {
                        return Err(if outputs > MAX_HIDDEN { BlobError::TooLarge(i) } else { BlobError::BadLayer(i) });
                    }
                    let g = 4 * outputs;
                    let wx = r.padded(g.checked_mul(inputs).ok_or(BlobError::TooLarge(i))?)?;
                    let wh = r.padded(g * outputs)?;
                    let bias = r.le32(g)?;
                    let (mult_x, shift_x, mult_h, shift_h) = (r.le32(g)?, r.le32(g)?, r.le32(g)?, r.le32(g)?);
                    check_multipliers(mult_x, shift_x, i)?;
                    check_multipliers(mult_h, shift_h, i)?;
                    LayerView::Lstm(LstmView {
                        inputs,
                        hidden: outputs,
                        wx,
                        wh,
                        bias,
                        mult_x,
                        shift_x,
                        mult_h,
                        shift_h,
                    })
                }
                _ => return Err(BlobError::BadLayer(i)),
            };
            *slot = Some(layer);
            width = outputs;
        }
        if width != 6 {
            return Err(BlobError::BadLayer(n_layers - 1));
        }
        if r.at != body.len() {
            return Err(BlobError::TrailingBytes(body.len() - r.at));
        }
        Ok(BlobView { arch, input_dim, frames, input_q, layers, n_layers })
    }

    /// The layers in order.
    pub fn layers(&self) -> impl Iterator<Item = &LayerView<'a>> {
        self.layers[..self.n_layers].iter().flatten()
    }
}

fn valid_q(scale: f32, zp: i32) -> bool {
    scale.is_finite() && scale > 0.0 && (-128..=127).contains(&zp)
}

fn check_multipliers(mult: Le32<'_>, shift: Le32<'_>, layer: usize) -> Result<(), BlobError> {
    for k in 0..mult.len() {
        let (m, s) = (mult.i32(k), shift.i32(k));
        if m < 0 || !(-31..=62).contains(&s) {
            return Err(BlobError::BadQuant(layer));
        }
    }
    Ok(())
}

/// A multiplier from a blob table entry.
pub fn multiplier(mult: Le32<'_>, shift: Le32<'_>, k: usize) -> Multiplier {
    Multiplier { mult: mult.i32(k), shift: shift.i32(k) }
}
