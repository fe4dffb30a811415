//! The int8 policy blob: versioned header, architecture, shapes, per-channel requantisation,
//! weights, CRC-32. Parsed zero-copy from `&[u8]` (flash or a file); weights and tables are
//! read in place, little-endian.
//!
//! ```text
//! 0   magic "CRQ8"           4   version u16 (1)     6  arch u8 (1 fc, 2 fc5, 3 lstm)  7 reserved
//! 8   input_dim u32          12  frames u32 (1, or 5 for fc5)
//! 16  input scale f32        20  input zero point i32
//! 24  layer count u32        28  layers…             end-4  CRC-32 (IEEE) of all bytes before
//! layer header (16 B): kind u8 (1 dense, 2 lstm, 3 conv), relu u8, float_out u8, pool u8 (conv: 2), in u32, out u32, 0 u32
//! dense:  weights i8[out·in] (padded to 4), bias i32[out] (with −zp_in·Σw folded in), then
//!         int8 out: mult i32[out], shift i32[out], out scale f32, out zero point i32
//!         float out: scale f32[out]   (y = scale · acc)
//! lstm (out = hidden H, gates in ONNX order i, o, f, c):
//!         Wx i8[4H·in] (pad 4), Wh i8[4H·H] (pad 4), bias i32[4H] (Wx accumulator units, −zp·Σw folded),
//!         mult_x i32[4H], shift_x i32[4H], mult_h i32[4H], shift_h i32[4H]  (→ Q3.12)
//! ```
//!
//! Version 2 adds the end-to-end networks' image input: header byte 7 is 1, `input_dim` is
//! 3·H·W (an RGB8 image, scale 1/255, zero point −128) and the first layers are
//! convolutions (kind 3; `in`/`out` are the flattened sizes before and after the layer):
//!
//! ```text
//! conv (16 B more header): in_channels u32, height u32, width u32, kernel u32; stride 1,
//!         `same` padding, ReLU, 2×2 max-pool. weights i8[out_c·in_c·k·k] (pad 4),
//!         bias i32[out_c] (accumulator units; the kernel subtracts the input zero point),
//!         mult i32[out_c], shift i32[out_c], out scale f32, out zero point i32
//! ```
//!
//! Version 3, the one written now, says what the policy takes: an 8-byte input record sits
//! between the input zero point and the layer count (which moves to offset 32), so the
//! layers start at 36:
//!
//! ```text
//! 24  input kind u8 (1 backbone features, 2 depth image, 3 RGB image)   25  reserved u8 (0)
//! 26  a u16 (strips | width)   28  b u16 (features per strip | height)   30  reserved u16 (0)
//! ```
//!
//! `input_dim` must equal what the record describes (strips × features, width × height,
//! 3 × width × height), byte 7 is 1 exactly for an RGB input, and an RGB input's size is
//! its first convolution's. Versions 1 and 2 (no record) are still read; their input is
//! [`PolicyInput::legacy`]'s rule, and [`write::upgrade`] (feature `alloc`) rewrites them as
//! version 3.

use core::fmt;

use super::input::PolicyInput;
use crate::quant::{ConvShape, MAX_CONV_TERMS, Multiplier, QParams, WeightRows, conv_patch_stride};

#[cfg(feature = "alloc")]
pub mod write;

/// Magic bytes.
pub const MAGIC: [u8; 4] = *b"CRQ8";
/// The format version written: 3, the input recorded (read: 1, 2 and 3).
pub const VERSION: u16 = 3;
/// The first version, feature-input policies only.
pub const VERSION_FEATURES: u16 = 1;
/// The version that added image-input (end-to-end) policies.
pub const VERSION_IMAGE: u16 = 2;
/// Header length before the layers in versions 1 and 2 (version 3 adds [`INPUT_RECORD_LEN`]).
pub const HEADER_LEN: usize = 28;
/// Length of version 3's input record.
pub const INPUT_RECORD_LEN: usize = 8;
/// Largest blob the host tools and `crossroom-fw` read (the largest a firmware's buffers
/// take is far smaller; the shipped ones are 0.6–1.1 MB).
pub const MAX_BLOB_BYTES: u64 = 64 << 20;
/// Offset of the input record (version 3).
pub const INPUT_RECORD_AT: usize = 24;
/// Layer header length.
pub const LAYER_HEADER_LEN: usize = 16;
/// Most layers a blob may have.
pub const MAX_LAYERS: usize = 8;
/// Extra header bytes of a convolution layer.
pub const CONV_HEADER_LEN: usize = 16;
/// Largest activation (values) an encoder layer may read or write: [`ConvScratch`](super::ConvScratch) size.
pub const ENC_MAX_ACT: usize = 32_768;
/// Largest input patch row (width × in_channels·k·k) of an encoder layer.
pub const ENC_MAX_PATCH: usize = 32_768;
/// Largest accumulator block (2 rows × out_channels × width) of an encoder layer.
pub const ENC_MAX_ACC: usize = 8_192;

/// Network architecture: the one enum of the control networks, used by the blob, the
/// trainer, the ONNX export and the model card (`fc`, `fc5`, `lstm`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
#[cfg_attr(feature = "serde", derive(serde::Serialize, serde::Deserialize))]
#[cfg_attr(feature = "serde", serde(rename_all = "lowercase"))]
pub enum Arch {
    /// Fully connected on one frame's features.
    Fc = 1,
    /// Fully connected on five consecutive frames' features.
    Fc5 = 2,
    /// Recurrent (LSTM layers, then dense).
    Lstm = 3,
}

/// Frames an [`Arch::Fc5`] network sees at once.
pub const FC5_FRAMES: usize = 5;

impl Arch {
    /// Frames concatenated at the input (5 for fc5, else 1).
    pub const fn frames(self) -> usize {
        match self {
            Arch::Fc5 => FC5_FRAMES,
            Arch::Fc | Arch::Lstm => 1,
        }
    }

    /// Its name on the command line and in model cards.
    pub const fn name(self) -> &'static str {
        match self {
            Arch::Fc => "fc",
            Arch::Fc5 => "fc5",
            Arch::Lstm => "lstm",
        }
    }
}

impl fmt::Display for Arch {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// An architecture name that is not `fc`, `fc5` or `lstm`.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ParseArchError;

impl fmt::Display for ParseArchError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str("unknown network (expected fc, fc5 or lstm)")
    }
}

impl core::error::Error for ParseArchError {}

impl core::str::FromStr for Arch {
    type Err = ParseArchError;
    fn from_str(s: &str) -> Result<Self, ParseArchError> {
        [Arch::Fc, Arch::Fc5, Arch::Lstm].into_iter().find(|a| a.name() == s).ok_or(ParseArchError)
    }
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
    /// The input record is malformed, or does not match the input size or the encoder.
    BadInput,
    /// Bytes left over after the last layer.
    TrailingBytes(usize),
}

impl fmt::Display for BlobError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            BlobError::Truncated { needed, len } => write!(f, "policy blob truncated: needs {needed} bytes, has {len}"),
            BlobError::BadMagic => write!(f, "not a crossroom int8 policy blob (bad magic)"),
            BlobError::UnsupportedVersion(v) => {
                write!(f, "policy blob version {v} is not supported (this firmware reads 1 to {VERSION})")
            }
            BlobError::BadCrc { stored, computed } => {
                write!(f, "policy blob CRC mismatch: stored {stored:08x}, computed {computed:08x}")
            }
            BlobError::BadArch(a) => write!(f, "unknown policy architecture {a}"),
            BlobError::BadLayer(i) => write!(f, "policy layer {i} is malformed or does not fit its neighbours"),
            BlobError::TooLarge(i) => write!(f, "policy layer {i} exceeds the firmware's buffers"),
            BlobError::BadQuant(i) => write!(f, "policy layer {i} has invalid quantisation parameters"),
            BlobError::BadInput => {
                write!(f, "policy blob's input record is malformed or does not match its input size")
            }
            BlobError::TrailingBytes(n) => write!(f, "policy blob has {n} unexpected trailing bytes"),
        }
    }
}

impl core::error::Error for BlobError {}

/// The input record of version 3 (see the module docs).
pub fn input_record(input: PolicyInput) -> [u8; INPUT_RECORD_LEN] {
    let (kind, a, b) = match input {
        PolicyInput::Features { strips, features } => (1, strips, features),
        PolicyInput::Depth { width, height } => (2, width, height),
        PolicyInput::Rgb { width, height } => (3, width, height),
    };
    let (a, b) = (a.to_le_bytes(), b.to_le_bytes());
    [kind, 0, a[0], a[1], b[0], b[1], 0, 0]
}

fn parse_input_record(r: &[u8]) -> Result<PolicyInput, BlobError> {
    let &[kind, 0, a0, a1, b0, b1, 0, 0] = r else { return Err(BlobError::BadInput) };
    let (a, b) = (u16::from_le_bytes([a0, a1]), u16::from_le_bytes([b0, b1]));
    let input = match kind {
        1 => PolicyInput::Features { strips: a, features: b },
        2 => PolicyInput::Depth { width: a, height: b },
        3 => PolicyInput::Rgb { width: a, height: b },
        _ => return Err(BlobError::BadInput),
    };
    if input.is_valid() { Ok(input) } else { Err(BlobError::BadInput) }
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
    /// The little-endian bytes of the values from `first` on (none past the end).
    pub fn bytes_from(&self, first: usize) -> &'a [u8] {
        first.checked_mul(4).and_then(|a| self.0.get(a..)).unwrap_or(&[])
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

/// A convolution layer's tables (ReLU and 2×2 max-pool included).
#[derive(Debug, Clone, Copy)]
pub struct ConvView<'a> {
    /// Geometry.
    pub shape: ConvShape,
    /// int8 weights `[out][in][k][k]`.
    pub weights: &'a [u8],
    /// Bias per output channel, in accumulator units.
    pub bias: Le32<'a>,
    /// Q31 mantissas per output channel.
    pub mult: Le32<'a>,
    /// Shifts per output channel.
    pub shift: Le32<'a>,
    /// Output quantisation.
    pub q: QParams,
}

/// One layer.
#[derive(Debug, Clone, Copy)]
pub enum LayerView<'a> {
    /// Convolution + ReLU + max-pool (image-input policies only, before all other layers).
    Conv(ConvView<'a>),
    /// Dense.
    Dense(DenseView<'a>),
    /// LSTM.
    Lstm(LstmView<'a>),
}

/// A parsed, validated blob; borrows the bytes.
#[derive(Debug, Clone, Copy)]
pub struct BlobView<'a> {
    /// Format version of the bytes (1 to [`VERSION`]).
    pub version: u16,
    /// Architecture.
    pub arch: Arch,
    /// What the policy takes each frame (recorded from version 3, else
    /// [`PolicyInput::legacy`]).
    pub input: PolicyInput,
    /// Frames concatenated at the input (5 for fc5).
    pub frames: usize,
    /// Input quantisation.
    pub input_q: QParams,
    layers: [Option<LayerView<'a>>; MAX_LAYERS],
    n_layers: usize,
    /// Which weight matrices hold a −128 (found once, here): bit 2i for layer i's input
    /// matrix, bit 2i + 1 for an LSTM's recurrent one. A bit mask, not a flag in each view:
    /// the views stay slices, and so does the code that moves them (a larger view once
    /// made the Cortex-M4F run's stack 85 KB instead of 35 KB).
    holds_min: u16,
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
/// Largest magnitude of a float output's scale (`y = scale · acc`): with any i32
/// accumulator the controls stay finite (2³¹ · 10⁶ ≈ 2·10¹⁵). A quantised policy's are
/// below 1; a larger or non-finite one is refused, so a blob that parses never steps to a
/// non-finite control (found by fuzzing).
pub const MAX_OUTPUT_SCALE: f32 = 1e6;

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
        if !(VERSION_FEATURES..=VERSION).contains(&version) {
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
        let image_input = match body[7] {
            0 => false,
            1 if version >= VERSION_IMAGE && arch != Arch::Fc5 => true,
            _ => return Err(BlobError::BadArch(body[7])),
        };
        let recorded = if version >= VERSION {
            let input = parse_input_record(r.take(INPUT_RECORD_LEN)?)?;
            if input.dim() != input_dim || input.image().is_some() != image_input {
                return Err(BlobError::BadInput);
            }
            Some(input)
        } else {
            None
        };
        let expect_frames = arch.frames();
        let max_input = if image_input { ENC_MAX_ACT } else { MAX_WIDTH };
        if frames != expect_frames || input_dim == 0 || input_dim.saturating_mul(frames) > max_input {
            return Err(BlobError::TooLarge(0));
        }
        // The image input is exactly the camera's bytes: q = v − 128.
        if image_input && (zp != -128 || (scale - 1.0 / 255.0).abs() > 1e-9) {
            return Err(BlobError::BadQuant(usize::MAX));
        }
        let mut image = None;
        let n_layers = r.u32()? as usize;
        if n_layers == 0 || n_layers > MAX_LAYERS {
            return Err(BlobError::BadLayer(0));
        }
        let mut layers = [None; MAX_LAYERS];
        let mut holds_min = 0u16;
        let mut width = input_dim * frames;
        let mut prev_conv = false;
        for (i, slot) in layers.iter_mut().enumerate().take(n_layers) {
            let h = r.take(LAYER_HEADER_LEN)?;
            let (kind, relu, float_out) = (h[0], h[1] != 0, h[2] != 0);
            let inputs = u32::from_le_bytes([h[4], h[5], h[6], h[7]]) as usize;
            let outputs = u32::from_le_bytes([h[8], h[9], h[10], h[11]]) as usize;
            if inputs != width || outputs == 0 {
                return Err(BlobError::BadLayer(i));
            }
            let last = i + 1 == n_layers;
            // Convolutions only on an image input, all before the other layers; an image
            // input starts with one.
            let after_convs = i == 0 || prev_conv;
            prev_conv = kind == 3;
            if (kind == 3 && !(image_input && after_convs)) || (image_input && i == 0 && kind != 3) {
                return Err(BlobError::BadLayer(i));
            }
            if kind != 3 && inputs > MAX_WIDTH {
                return Err(BlobError::TooLarge(i));
            }
            let layer = match kind {
                3 => {
                    let g = r.take(CONV_HEADER_LEN)?;
                    let word =
                        |k: usize| u32::from_le_bytes([g[4 * k], g[4 * k + 1], g[4 * k + 2], g[4 * k + 3]]) as usize;
                    let (in_c, height, width, kernel) = (word(0), word(1), word(2), word(3));
                    let plane = height.saturating_mul(width);
                    let pooled = (height / 2).saturating_mul(width / 2);
                    if !relu || h[3] != 2 || float_out || last || kernel % 2 == 0 || pooled == 0 {
                        return Err(BlobError::BadLayer(i));
                    }
                    if in_c.saturating_mul(plane) != inputs || !outputs.is_multiple_of(pooled) || (i == 0 && in_c != 3)
                    {
                        return Err(BlobError::BadLayer(i));
                    }
                    let terms = in_c.saturating_mul(kernel).saturating_mul(kernel);
                    if outputs > ENC_MAX_ACT
                        || terms > MAX_CONV_TERMS
                        || width.saturating_mul(conv_patch_stride(terms)) > ENC_MAX_PATCH
                        || (outputs / pooled).saturating_mul(2 * width) > ENC_MAX_ACC
                    {
                        return Err(BlobError::TooLarge(i));
                    }
                    let shape = ConvShape { in_channels: in_c, out_channels: outputs / pooled, kernel, height, width };
                    if i == 0 {
                        image = Some((width, height));
                    }
                    let weights = r.padded(shape.weight_len())?;
                    let oc = shape.out_channels;
                    let (bias, mult, shift) = (r.le32(oc)?, r.le32(oc)?, r.le32(oc)?);
                    let scale = f32::from_bits(r.u32()?);
                    let zp = r.u32()? as i32;
                    if !valid_q(scale, zp) {
                        return Err(BlobError::BadQuant(i));
                    }
                    check_multipliers(mult, shift, i)?;
                    LayerView::Conv(ConvView {
                        shape,
                        weights,
                        bias,
                        mult,
                        shift,
                        q: QParams { scale, zero_point: zp },
                    })
                }
                1 => {
                    if outputs > MAX_WIDTH || float_out != last {
                        return Err(if outputs > MAX_WIDTH { BlobError::TooLarge(i) } else { BlobError::BadLayer(i) });
                    }
                    let weights = r.padded(outputs.checked_mul(inputs).ok_or(BlobError::TooLarge(i))?)?;
                    let bias = r.le32(outputs)?;
                    let output = if float_out {
                        let scale = r.le32(outputs)?;
                        if (0..outputs).map(|o| scale.f32(o)).any(|s| !s.is_finite() || s.abs() > MAX_OUTPUT_SCALE) {
                            return Err(BlobError::BadQuant(i));
                        }
                        DenseOutput::Float { scale }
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
            let (first, second) = match &layer {
                LayerView::Dense(l) => (l.weights, &[][..]),
                LayerView::Lstm(l) => (l.wx, l.wh),
                LayerView::Conv(_) => (&[][..], &[][..]),
            };
            holds_min |= u16::from(first.contains(&0x80)) << (2 * i) | u16::from(second.contains(&0x80)) << (2 * i + 1);
            *slot = Some(layer);
            width = outputs;
        }
        if width != 6 {
            return Err(BlobError::BadLayer(n_layers - 1));
        }
        if r.at != body.len() {
            return Err(BlobError::TrailingBytes(body.len() - r.at));
        }
        let input = match recorded {
            Some(input) if input.image().is_some() && input.image() != image => return Err(BlobError::BadInput),
            Some(input) => input,
            None => PolicyInput::legacy(input_dim, image),
        };
        Ok(BlobView { version, arch, input, frames, input_q, layers, n_layers, holds_min })
    }

    /// Values the policy reads per frame.
    pub fn input_dim(&self) -> usize {
        self.input.dim()
    }

    /// The image an end-to-end policy takes (width, height; RGB8), `None` otherwise.
    pub fn image(&self) -> Option<(usize, usize)> {
        self.input.image()
    }

    /// The layers in order.
    pub fn layers(&self) -> impl Iterator<Item = &LayerView<'a>> {
        self.layers[..self.n_layers].iter().flatten()
    }

    /// Layer `i`'s weight matrices (a dense layer's, or an LSTM's input then recurrent
    /// matrix; empty where the layer has none), with what the kernels need to know of them.
    pub fn weight_rows(&self, i: usize) -> [WeightRows<'a>; 2] {
        // `i < MAX_LAYERS` first: 2i + k stays within the mask's 16 bits, whatever `i` is.
        let held = |k: usize| i < MAX_LAYERS && self.holds_min >> (2 * i + k) & 1 == 1;
        let rows = |b, cols, k| WeightRows::scanned(b, cols, held(k));
        match self.layers.get(i).copied().flatten() {
            Some(LayerView::Dense(l)) => [rows(l.weights, l.inputs, 0), rows(&[], 1, 1)],
            Some(LayerView::Lstm(l)) => [rows(l.wx, l.inputs, 0), rows(l.wh, l.hidden, 1)],
            _ => [rows(&[], 1, 0), rows(&[], 1, 1)],
        }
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
