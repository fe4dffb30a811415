//! int8 inference of the control networks: `fc`, `fc5` (with its five-frame ring) and
//! `lstm` (state kept between frames, reset on demand), from a [`blob`]. All buffers are
//! fixed-capacity fields of [`Policy`]: no allocation, no panics on any input.

pub mod blob;
#[cfg(feature = "std")]
pub mod float;

use core::fmt;

use blob::{Arch, BlobError, BlobView, DenseOutput, LayerView, MAX_HIDDEN, MAX_LAYERS, MAX_WIDTH, multiplier};

use crate::quant::{self, GATE_FRAC};

/// Number of controls the policy outputs (the paper's 6-d control).
pub const CONTROLS: usize = 6;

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
}

impl fmt::Display for PolicyError {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        match *self {
            PolicyError::InputMismatch { expected, got } => {
                write!(f, "policy input has {got} features, expected {expected}")
            }
            PolicyError::NonFinite => write!(f, "policy output is not finite"),
        }
    }
}

const FC5_FRAMES: usize = 5;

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
    /// Load a blob; `backbone_dim` is the feature size the backbone produces.
    pub fn load(bytes: &'a [u8], backbone_dim: usize) -> Result<Self, BlobError> {
        let blob = BlobView::parse(bytes)?;
        if blob.input_dim != backbone_dim {
            return Err(BlobError::InputMismatch { expected: blob.input_dim, got: backbone_dim });
        }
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

    /// Features per frame.
    pub fn input_dim(&self) -> usize {
        self.blob.input_dim
    }

    /// Forget the LSTM state and the fc5 ring (start of a flight).
    pub fn reset(&mut self) {
        self.c = [[0; MAX_HIDDEN]; MAX_LAYERS];
        self.h = [[0; MAX_HIDDEN]; MAX_LAYERS];
        self.ring_filled = 0;
    }

    /// One frame: backbone features in, the 6-d control out.
    pub fn step(&mut self, features: &[f32], out: &mut [f32; CONTROLS]) -> Result<(), PolicyError> {
        let d = self.blob.input_dim;
        if features.len() != d {
            return Err(PolicyError::InputMismatch { expected: d, got: features.len() });
        }
        let q = self.blob.input_q;
        let width = match self.blob.arch {
            Arch::Fc5 => {
                // Shift the ring by one frame; until five frames arrived, repeat the first.
                let n = d * FC5_FRAMES;
                self.ring.copy_within(d..n, 0);
                for (dst, &x) in self.ring[n - d..n].iter_mut().zip(features) {
                    *dst = q.quantize(x);
                }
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
                for (dst, &x) in self.act[0][..d].iter_mut().zip(features) {
                    *dst = q.quantize(x);
                }
                d
            }
        };
        let mut cur = 0usize;
        let mut width = width;
        let mut lstm_index = 0usize;
        let layers = self.blob;
        for layer in layers.layers() {
            match layer {
                LayerView::Dense(l) => {
                    let (src, dst) = split(&mut self.act, cur);
                    let x = &src[..width];
                    match l.output {
                        DenseOutput::Int8 { mult, shift, q } => {
                            // Zero points are folded into the biases by the quantiser.
                            let rows = l.weights.chunks_exact(l.inputs);
                            for (o, (y, row)) in dst[..l.outputs].iter_mut().zip(rows).enumerate() {
                                let acc = quant::dot_i8(x, row).wrapping_add(l.bias.i32(o));
                                *y = quant::requantize_i8(acc, multiplier(mult, shift, o), q.zero_point, l.relu);
                            }
                        }
                        DenseOutput::Float { scale } => {
                            for (o, y) in out.iter_mut().enumerate().take(l.outputs.min(CONTROLS)) {
                                let row = &l.weights[o * l.inputs..(o + 1) * l.inputs];
                                let acc = quant::dot_i8(x, row).wrapping_add(l.bias.i32(o));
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
                    let h_prev = &self.h[lstm_index][..hdim];
                    for g in 0..4 * hdim {
                        let ax = quant::dot_i8(x, &l.wx[g * l.inputs..(g + 1) * l.inputs]).wrapping_add(l.bias.i32(g));
                        let ah = quant::dot_i8(h_prev, &l.wh[g * hdim..(g + 1) * hdim]);
                        let v = multiplier(l.mult_x, l.shift_x, g).apply(ax) as i64
                            + multiplier(l.mult_h, l.shift_h, g).apply(ah) as i64;
                        self.gates[g] = v.clamp(i16::MIN as i64, i16::MAX as i64) as i16;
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

/// Q3.12 value of a real gate pre-activation (for the quantiser and tests).
pub fn gate_scale() -> f32 {
    1.0 / (1u32 << GATE_FRAC) as f32
}

fn split(act: &mut [[i8; MAX_WIDTH]; 2], cur: usize) -> (&[i8; MAX_WIDTH], &mut [i8; MAX_WIDTH]) {
    let (a, b) = act.split_at_mut(1);
    if cur == 0 { (&a[0], &mut b[0]) } else { (&b[0], &mut a[0]) }
}
