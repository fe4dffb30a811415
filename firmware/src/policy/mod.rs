//! int8 inference of the control networks: `fc`, `fc5` (with its five-frame ring) and
//! `lstm` (state kept between frames, reset on demand), on backbone features
//! ([`Policy::step`]) or, for the end-to-end networks, on the camera image through the int8
//! convolution encoder ([`Policy::step_image`]), from a [`blob`]. All buffers are
//! fixed-capacity fields of [`Policy`] and [`ConvScratch`]: no allocation, no panics on any
//! input.

pub mod blob;
#[cfg(feature = "alloc")]
pub mod float;
pub mod input;

pub use blob::Arch;
pub use input::PolicyInput;

use core::fmt;

use blob::{
    BlobError, BlobView, DenseOutput, ENC_MAX_ACC, ENC_MAX_ACT, ENC_MAX_PATCH, LayerView, MAX_HIDDEN, MAX_LAYERS,
    MAX_WIDTH, multiplier,
};

use crate::quant::{self, GATE_FRAC, MAX_CONV_TERMS};

/// Number of controls the policy outputs (the paper's 6-d control).
pub const CONTROLS: usize = 6;

/// The control that flies the mirror image of a flight, reflected through the drone's
/// forward axis (vx, vy, vz, roll rate, pitch rate, yaw rate): the lateral velocity, the
/// roll rate and the yaw rate change sign, the rest stay.
pub const fn mirror_control(c: [f32; CONTROLS]) -> [f32; CONTROLS] {
    [c[0], -c[1], c[2], -c[3], c[4], -c[5]]
}

/// Errors of a policy step.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum PolicyError {
    /// The feature vector has the wrong length.
    InputMismatch {
        /// Expected length.
        expected: usize,
        /// Given length.
        got: usize,
    },
    /// The output is not finite (never expected from integer kernels; reported, not used).
    NonFinite,
    /// An end-to-end policy was given features, or a feature policy an image.
    WrongInputKind {
        /// Whether the policy takes images.
        takes_images: bool,
    },
    /// The image has the wrong size (or its byte count does not match its size).
    ImageMismatch {
        /// Expected width and height.
        expected: (usize, usize),
        /// Given width and height.
        got: (usize, usize),
    },
}

impl fmt::Display for PolicyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PolicyError::InputMismatch { expected, got } => {
                write!(f, "policy input has {got} features, expected {expected}")
            }
            PolicyError::NonFinite => write!(f, "policy output is not finite"),
            PolicyError::WrongInputKind { takes_images: true } => {
                write!(f, "this end-to-end policy takes camera images, not backbone features")
            }
            PolicyError::WrongInputKind { takes_images: false } => {
                write!(f, "this policy takes backbone features, not camera images")
            }
            PolicyError::ImageMismatch { expected, got } => write!(
                f,
                "policy takes {}x{} RGB8 images, got {}x{} (or a buffer of another size)",
                expected.0, expected.1, got.0, got.1
            ),
        }
    }
}

impl core::error::Error for PolicyError {}

use blob::FC5_FRAMES;

/// Working memory of the end-to-end policies' convolution encoder (about 160 KB), kept out
/// of [`Policy`] so that feature policies do not pay for it. Create one per flight loop
/// (on a host, boxed; on a microcontroller, a `static`).
pub struct ConvScratch {
    /// A layer's int8 input.
    input: [i8; ENC_MAX_ACT],
    /// One output row's input patches.
    patches: [i8; ENC_MAX_PATCH],
    /// One padded weight row.
    wrow: [u8; MAX_CONV_TERMS],
    /// Two pre-pool rows of accumulators per output channel.
    acc: [i32; ENC_MAX_ACC],
    /// A layer's pooled int8 output.
    output: [i8; ENC_MAX_ACT],
}

impl ConvScratch {
    /// Zeroed scratch.
    pub const fn new() -> Self {
        ConvScratch {
            input: [0; ENC_MAX_ACT],
            patches: [0; ENC_MAX_PATCH],
            wrow: [0; MAX_CONV_TERMS],
            acc: [0; ENC_MAX_ACC],
            output: [0; ENC_MAX_ACT],
        }
    }
}

impl Default for ConvScratch {
    fn default() -> Self {
        Self::new()
    }
}

/// A loaded policy with its state.
pub struct Policy<'a> {
    blob: BlobView<'a>,
    /// Ping-pong activation buffers.
    act: [[i8; MAX_WIDTH]; 2],
    /// fc5: the last five frames' quantised features, oldest first after rotation.
    ring: [i8; MAX_WIDTH],
    ring_filled: usize,
    /// LSTM state per layer.
    c: [[i16; MAX_HIDDEN]; MAX_LAYERS],
    h: [[i8; MAX_HIDDEN]; MAX_LAYERS],
    gates: [i16; 4 * MAX_HIDDEN],
}

impl<'a> Policy<'a> {
    /// Load a blob (any version the reader takes). What the policy takes each frame is
    /// [`Policy::input`]; the caller provides it (the frame → control path checks it
    /// against the backbone).
    pub fn load(bytes: &'a [u8]) -> Result<Self, BlobError> {
        let blob = BlobView::parse(bytes)?;
        Ok(Policy {
            blob,
            act: [[0; MAX_WIDTH]; 2],
            ring: [0; MAX_WIDTH],
            ring_filled: 0,
            c: [[0; MAX_HIDDEN]; MAX_LAYERS],
            h: [[0; MAX_HIDDEN]; MAX_LAYERS],
            gates: [0; 4 * MAX_HIDDEN],
        })
    }

    /// Architecture.
    pub fn arch(&self) -> Arch {
        self.blob.arch
    }

    /// What the policy takes each frame.
    pub fn input(&self) -> PolicyInput {
        self.blob.input
    }

    /// Values per frame ([`Policy::input`]'s size).
    pub fn input_dim(&self) -> usize {
        self.blob.input_dim()
    }

    /// The blob's format version.
    pub fn blob_version(&self) -> u16 {
        self.blob.version
    }

    /// Forget the LSTM state and the fc5 ring (start of a flight).
    pub fn reset(&mut self) {
        self.c = [[0; MAX_HIDDEN]; MAX_LAYERS];
        self.h = [[0; MAX_HIDDEN]; MAX_LAYERS];
        self.ring_filled = 0;
    }

    /// The camera image an end-to-end policy takes (width, height), `None` for features.
    pub fn image_size(&self) -> Option<(usize, usize)> {
        self.blob.image()
    }

    /// One frame of an end-to-end policy: an RGB8 image (row-major, 3 bytes a pixel, the
    /// size of [`Policy::image_size`]) through the int8 encoder and the control layers.
    pub fn step_image(
        &mut self,
        rgb: &[u8],
        width: usize,
        height: usize,
        scratch: &mut ConvScratch,
        out: &mut [f32; CONTROLS],
    ) -> Result<(), PolicyError> {
        let Some((iw, ih)) = self.blob.image() else {
            return Err(PolicyError::WrongInputKind { takes_images: false });
        };
        if (width, height) != (iw, ih) || rgb.len() != width * height * 3 {
            return Err(PolicyError::ImageMismatch { expected: (iw, ih), got: (width, height) });
        }
        let plane = iw * ih;
        // Channel-major int8 at zero point −128: q = v − 128.
        for (p, px) in rgb.chunks_exact(3).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                scratch.input[c * plane + p] = (v as i16 - 128) as i8;
            }
        }
        let mut width = 0;
        let mut zp = self.blob.input_q.zero_point;
        for layer in self.blob.layers() {
            let LayerView::Conv(l) = layer else { break };
            if width > 0 {
                // The previous layer's output is this one's input.
                scratch.input[..width].copy_from_slice(&scratch.output[..width]);
            }
            let s = l.shape;
            quant::conv_relu_pool(
                s,
                &scratch.input,
                zp,
                l.weights,
                |o| l.bias.i32(o),
                |o| multiplier(l.mult, l.shift, o),
                l.q.zero_point,
                &mut scratch.patches,
                &mut scratch.wrow,
                &mut scratch.acc,
                &mut scratch.output,
            )
            .map_err(|_| PolicyError::InputMismatch { expected: s.input_len(), got: width })?;
            zp = l.q.zero_point;
            width = s.output_len();
        }
        if width == 0 || width > MAX_WIDTH {
            return Err(PolicyError::InputMismatch { expected: MAX_WIDTH, got: width });
        }
        self.act[0][..width].copy_from_slice(&scratch.output[..width]);
        self.run_layers(width, out)
    }

    /// One frame: backbone features in, the 6-d control out.
    pub fn step(&mut self, features: &[f32], out: &mut [f32; CONTROLS]) -> Result<(), PolicyError> {
        if self.blob.image().is_some() {
            return Err(PolicyError::WrongInputKind { takes_images: true });
        }
        let d = self.blob.input_dim();
        if features.len() != d {
            return Err(PolicyError::InputMismatch { expected: d, got: features.len() });
        }
        let q = self.blob.input_q;
        let width = match self.blob.arch {
            Arch::Fc5 => {
                // Shift the ring by one frame; until five frames arrived, repeat the first.
                let n = d * FC5_FRAMES;
                self.ring.copy_within(d..n, 0);
                q.quantize_into(features, &mut self.ring[n - d..n]);
                if self.ring_filled == 0 {
                    for k in 0..FC5_FRAMES - 1 {
                        self.ring.copy_within(n - d..n, k * d);
                    }
                }
                self.ring_filled = (self.ring_filled + 1).min(FC5_FRAMES);
                self.act[0][..n].copy_from_slice(&self.ring[..n]);
                n
            }
            _ => {
                q.quantize_into(features, &mut self.act[0][..d]);
                d
            }
        };
        self.run_layers(width, out)
    }

    /// The dense and LSTM layers on `act[0][..width]`.
    fn run_layers(&mut self, width: usize, out: &mut [f32; CONTROLS]) -> Result<(), PolicyError> {
        let mut cur = 0usize;
        let mut width = width;
        let mut lstm_index = 0usize;
        // By reference: a copy of the view is a few KB a step.
        for (i, layer) in self.blob.layers().enumerate() {
            match layer {
                LayerView::Conv(_) => {}
                LayerView::Dense(l) => {
                    let (src, dst) = split(&mut self.act, cur);
                    let x = &src[..width];
                    match l.output {
                        DenseOutput::Int8 { mult, shift, q } => {
                            // Zero points are folded into the biases by the quantiser.
                            // A block of rows at a time (the input read once for four).
                            let mut acc = [0i32; ROW_BLOCK];
                            let [w, _] = self.blob.weight_rows(i);
                            for (o0, ys) in
                                dst[..l.outputs].chunks_mut(ROW_BLOCK).enumerate().map(|(i, c)| (ROW_BLOCK * i, c))
                            {
                                let acc = &mut acc[..ys.len()];
                                quant::dot_i8_rows(x, w.from_row(o0), acc);
                                for (k, (y, &a)) in ys.iter_mut().zip(acc.iter()).enumerate() {
                                    let o = o0 + k;
                                    let a = a.wrapping_add(l.bias.i32(o));
                                    *y = quant::requantize_i8(a, multiplier(mult, shift, o), q.zero_point, l.relu);
                                }
                            }
                        }
                        DenseOutput::Float { scale } => {
                            for (o, y) in out.iter_mut().enumerate().take(l.outputs.min(CONTROLS)) {
                                let acc = quant::dot_i8(x, &l.weights[o * l.inputs..(o + 1) * l.inputs])
                                    .wrapping_add(l.bias.i32(o));
                                let v = scale.f32(o) * acc as f32;
                                *y = if l.relu { v.max(0.0) } else { v };
                            }
                        }
                    }
                    width = l.outputs;
                    cur ^= 1;
                }
                LayerView::Lstm(l) => {
                    let hdim = l.hidden;
                    let x = &self.act[cur][..width];
                    let [wx, wh] = self.blob.weight_rows(i);
                    let h_prev = &self.h[lstm_index][..hdim];
                    // A block of gate rows at a time (4 · hidden of them), the input and
                    // the hidden state read once for four rows.
                    let (mut ax, mut ah) = ([0i32; ROW_BLOCK], [0i32; ROW_BLOCK]);
                    for (g0, gates) in
                        self.gates[..4 * hdim].chunks_mut(ROW_BLOCK).enumerate().map(|(i, c)| (ROW_BLOCK * i, c))
                    {
                        let (ax, ah) = (&mut ax[..gates.len()], &mut ah[..gates.len()]);
                        quant::dot_i8_rows(x, wx.from_row(g0), ax);
                        quant::dot_i8_rows(h_prev, wh.from_row(g0), ah);
                        let t = quant::GateTables {
                            bias: l.bias.bytes_from(g0),
                            mult_x: l.mult_x.bytes_from(g0),
                            shift_x: l.shift_x.bytes_from(g0),
                            mult_h: l.mult_h.bytes_from(g0),
                            shift_h: l.shift_h.bytes_from(g0),
                        };
                        quant::gate_preactivations(ax, ah, t, gates);
                    }
                    quant::lstm_cell(
                        &self.gates[..4 * hdim],
                        &mut self.c[lstm_index][..hdim],
                        &mut self.h[lstm_index][..hdim],
                    );
                    let nxt = cur ^ 1;
                    self.act[nxt][..hdim].copy_from_slice(&self.h[lstm_index][..hdim]);
                    cur = nxt;
                    width = hdim;
                    lstm_index += 1;
                }
            }
        }
        if out.iter().any(|v| !v.is_finite()) {
            return Err(PolicyError::NonFinite);
        }
        Ok(())
    }
}

/// Rows of a weight matrix taken per call of [`quant::dot_i8_rows`]: the accumulators of a
/// block live on the stack (256 bytes).
const ROW_BLOCK: usize = 64;

/// Q3.12 value of a real gate pre-activation (for the quantiser and tests).
pub fn gate_scale() -> f32 {
    1.0 / (1u32 << GATE_FRAC) as f32
}

fn split(act: &mut [[i8; MAX_WIDTH]; 2], cur: usize) -> (&[i8; MAX_WIDTH], &mut [i8; MAX_WIDTH]) {
    let (a, b) = act.split_at_mut(1);
    if cur == 0 { (&a[0], &mut b[0]) } else { (&b[0], &mut a[0]) }
}
