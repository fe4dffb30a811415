//! (feature `alloc`) The float reference of the control networks and the quantiser that
//! turns one into an int8 blob from calibration frames. `crossroom quantize` reads an ONNX
//! policy into a [`FloatPolicy`] and calls [`FloatPolicy::quantize`], which decides every
//! layer's int8 tables and hands them to the blob writer ([`blob::write`]); tests compare
//! the int8 [`super::Policy`] against [`FloatPolicy::step`].

// Weights, scales and biases are parallel per-row arrays: index loops read clearest.
#![allow(clippy::needless_range_loop)]

use alloc::format;
use alloc::string::String;
use alloc::vec;
use alloc::vec::Vec;

use super::CONTROLS;
use super::blob::write::{BlobSpec, DenseOutputSpec, LayerSpec};
use super::blob::{self, Arch};
use super::input::PolicyInput;
use crate::quant::{ConvShape, GATE_FRAC, HIDDEN_SCALE, Multiplier, QParams};

/// Largest layer dimension the float reference takes (far above any control network's).
pub const MAX_DIM: usize = 1 << 20;

/// A convolution of the end-to-end encoder: stride 1, `same` padding, ReLU, 2×2 max-pool.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatConv {
    /// Input channels.
    pub in_channels: usize,
    /// Output channels.
    pub out_channels: usize,
    /// Square kernel side (odd).
    pub kernel: usize,
    /// Weights `[out][in][k][k]`.
    pub w: Vec<f32>,
    /// Bias `[out]`.
    pub b: Vec<f32>,
}

/// The end-to-end networks' convolution encoder on an RGB image (values in [0, 1],
/// channel-major `[3][height][width]`); its flattened output feeds the control layers.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatEncoder {
    /// Image width.
    pub width: usize,
    /// Image height.
    pub height: usize,
    /// The convolutions in order.
    pub convs: Vec<FloatConv>,
}

impl FloatEncoder {
    /// Each convolution's geometry, in order.
    pub fn shapes(&self) -> Vec<ConvShape> {
        let (mut h, mut w, mut c) = (self.height, self.width, 3);
        self.convs
            .iter()
            .map(|l| {
                let s =
                    ConvShape { in_channels: c, out_channels: l.out_channels, kernel: l.kernel, height: h, width: w };
                (h, w, c) = (h / 2, w / 2, l.out_channels);
                s
            })
            .collect()
    }

    /// Values per input image (3 · height · width).
    pub fn input_len(&self) -> usize {
        3 * self.width * self.height
    }

    /// Features the encoder outputs.
    pub fn output_len(&self) -> usize {
        self.shapes().last().map_or(self.input_len(), |s| s.output_len())
    }

    /// An RGB8 image (row-major, 3 bytes a pixel) as the encoder's float input.
    pub fn image_input(rgb: &[u8], width: usize, height: usize) -> Vec<f32> {
        let plane = width * height;
        let mut x = vec![0.0; 3 * plane];
        for (p, px) in rgb.chunks_exact(3).take(plane).enumerate() {
            for (c, &v) in px.iter().enumerate() {
                x[c * plane + p] = v as f32 / 255.0;
            }
        }
        x
    }

    /// The inverse of [`FloatEncoder::image_input`]: `[3][h][w]` values in [0, 1] back to
    /// RGB8 bytes (rounded).
    pub fn image_bytes(x: &[f32], width: usize, height: usize) -> Vec<u8> {
        let plane = width * height;
        let mut rgb = vec![0u8; 3 * plane];
        for (i, v) in rgb.iter_mut().enumerate() {
            let (p, c) = (i / 3, i % 3);
            *v = libm::roundf(x.get(c * plane + p).copied().unwrap_or(0.0) * 255.0).clamp(0.0, 255.0) as u8;
        }
        rgb
    }

    /// Run on `x` (`[3][h][w]`); `trace` sees each convolution's pooled output.
    pub fn forward_traced(&self, x: &[f32], mut trace: impl FnMut(usize, &[f32])) -> Vec<f32> {
        let mut cur = x.to_vec();
        for (i, (l, s)) in self.convs.iter().zip(self.shapes()).enumerate() {
            cur = conv_relu_pool(l, s, &cur);
            trace(i, &cur);
        }
        cur
    }
}

fn conv_relu_pool(l: &FloatConv, s: ConvShape, x: &[f32]) -> Vec<f32> {
    let (h, w, k) = (s.height, s.width, s.kernel);
    let p = k / 2;
    let plane = h * w;
    let (oh, ow) = (s.out_height(), s.out_width());
    let mut y = vec![0.0; s.output_len()];
    let mut acc = vec![0.0f32; plane];
    for o in 0..s.out_channels {
        acc.fill(l.b[o]);
        for c in 0..s.in_channels {
            let src = &x[c * plane..(c + 1) * plane];
            for ky in 0..k {
                for kx in 0..k {
                    let wv = l.w[((o * s.in_channels + c) * k + ky) * k + kx];
                    let (x0, x1) = (p.saturating_sub(kx), (w + p).saturating_sub(kx).min(w));
                    for yy in p.saturating_sub(ky)..(h + p).saturating_sub(ky).min(h) {
                        let sy = yy + ky - p;
                        for xx in x0..x1 {
                            acc[yy * w + xx] += wv * src[sy * w + xx + kx - p];
                        }
                    }
                }
            }
        }
        for py in 0..oh {
            for px in 0..ow {
                let a = [(0, 0), (0, 1), (1, 0), (1, 1)]
                    .iter()
                    .map(|&(dy, dx)| acc[(2 * py + dy) * w + 2 * px + dx])
                    .fold(f32::NEG_INFINITY, f32::max);
                y[o * oh * ow + py * ow + px] = a.max(0.0);
            }
        }
    }
    y
}

/// A dense layer, row-major weights `[outputs][inputs]`.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatDense {
    /// Inputs.
    pub inputs: usize,
    /// Outputs.
    pub outputs: usize,
    /// Weights.
    pub w: Vec<f32>,
    /// Bias.
    pub b: Vec<f32>,
    /// ReLU after the layer.
    pub relu: bool,
}

/// An LSTM layer; gate rows in ONNX order (input, output, forget, cell).
#[derive(Debug, Clone, PartialEq)]
pub struct FloatLstm {
    /// Inputs.
    pub inputs: usize,
    /// Hidden size.
    pub hidden: usize,
    /// Input weights `[4H][inputs]`.
    pub wx: Vec<f32>,
    /// Recurrent weights `[4H][H]`.
    pub wh: Vec<f32>,
    /// Bias `[4H]` (ONNX's Wb + Rb).
    pub b: Vec<f32>,
}

/// A layer.
#[derive(Debug, Clone, PartialEq)]
pub enum FloatLayer {
    /// Dense.
    Dense(FloatDense),
    /// LSTM.
    Lstm(FloatLstm),
}

/// A float control network.
#[derive(Debug, Clone, PartialEq)]
pub struct FloatPolicy {
    /// Architecture.
    pub arch: Arch,
    /// What it takes each frame: backbone features, the depth image, or (with an encoder)
    /// the RGB image.
    pub input: PolicyInput,
    /// The convolution encoder of an end-to-end network (`None`: the input is a vector).
    pub encoder: Option<FloatEncoder>,
    /// Layers; the last is dense with 6 outputs.
    pub layers: Vec<FloatLayer>,
}

/// Recurrent and ring state of a float policy.
#[derive(Debug, Clone, Default)]
pub struct FloatState {
    h: Vec<Vec<f32>>,
    c: Vec<Vec<f32>>,
    ring: Vec<Vec<f32>>,
}

fn sigmoid(x: f32) -> f32 {
    1.0 / (1.0 + libm::expf(-x))
}

fn dense(l: &FloatDense, x: &[f32]) -> Vec<f32> {
    (0..l.outputs)
        .map(|o| {
            let v = l.w[o * l.inputs..(o + 1) * l.inputs].iter().zip(x).map(|(w, x)| w * x).sum::<f32>() + l.b[o];
            if l.relu { v.max(0.0) } else { v }
        })
        .collect()
}

impl FloatPolicy {
    /// Fresh state (zero LSTM state, empty ring).
    pub fn new_state(&self) -> FloatState {
        let mut s = FloatState::default();
        for l in &self.layers {
            if let FloatLayer::Lstm(l) = l {
                s.h.push(vec![0.0; l.hidden]);
                s.c.push(vec![0.0; l.hidden]);
            }
        }
        s
    }

    /// Number of encoder convolutions (0 for feature policies).
    pub fn conv_count(&self) -> usize {
        self.encoder.as_ref().map_or(0, |e| e.convs.len())
    }

    /// Values it reads per frame (the input's).
    pub fn input_dim(&self) -> usize {
        self.input.dim()
    }

    /// Width of the control layers' input per frame: the encoder's output or the input's.
    pub fn feature_dim(&self) -> usize {
        self.encoder.as_ref().map_or(self.input_dim(), |e| e.output_len())
    }

    /// One frame; `trace` sees every layer's output (for calibration): the encoder's
    /// convolutions first (indices `0..conv_count`), then the control layers.
    pub fn step_traced(
        &self,
        state: &mut FloatState,
        x: &[f32],
        mut trace: impl FnMut(usize, &[f32]),
    ) -> [f32; CONTROLS] {
        let nc = self.conv_count();
        let encoded;
        let x = match &self.encoder {
            Some(e) => {
                encoded = e.forward_traced(x, &mut trace);
                &encoded[..]
            }
            None => x,
        };
        let mut cur: Vec<f32> = match self.arch {
            Arch::Fc5 => {
                if state.ring.is_empty() {
                    state.ring = vec![x.to_vec(); 5];
                } else {
                    state.ring.remove(0);
                    state.ring.push(x.to_vec());
                }
                state.ring.concat()
            }
            _ => x.to_vec(),
        };
        let mut k = 0;
        for (i, l) in self.layers.iter().enumerate() {
            cur = match l {
                FloatLayer::Dense(l) => dense(l, &cur),
                FloatLayer::Lstm(l) => {
                    let (h, c) = (&mut state.h[k], &mut state.c[k]);
                    let n = l.hidden;
                    let g: Vec<f32> = (0..4 * n)
                        .map(|r| {
                            let a: f32 =
                                l.wx[r * l.inputs..(r + 1) * l.inputs].iter().zip(&cur).map(|(w, x)| w * x).sum();
                            let b: f32 = l.wh[r * n..(r + 1) * n].iter().zip(h.iter()).map(|(w, x)| w * x).sum();
                            a + b + l.b[r]
                        })
                        .collect();
                    for u in 0..n {
                        let (ig, og, fg, cg) =
                            (sigmoid(g[u]), sigmoid(g[n + u]), sigmoid(g[2 * n + u]), libm::tanhf(g[3 * n + u]));
                        c[u] = fg * c[u] + ig * cg;
                        h[u] = og * libm::tanhf(c[u]);
                    }
                    k += 1;
                    h.clone()
                }
            };
            trace(nc + i, &cur);
        }
        let mut out = [0.0; CONTROLS];
        out.copy_from_slice(&cur[..CONTROLS]);
        out
    }

    /// One frame.
    pub fn step(&self, state: &mut FloatState, x: &[f32]) -> [f32; CONTROLS] {
        self.step_traced(state, x, |_, _| {})
    }

    /// Check the structure: sizes chain and the output is 6 controls; no dimension is 0 or
    /// above [`MAX_DIM`].
    pub fn validate(&self) -> Result<(), String> {
        let dims =
            self.encoder.iter().flat_map(|e| e.convs.iter().flat_map(|c| [c.in_channels, c.out_channels, c.kernel]));
        let dims = dims.chain(self.layers.iter().flat_map(|l| match l {
            FloatLayer::Dense(d) => [d.inputs, d.outputs],
            FloatLayer::Lstm(l) => [l.inputs, l.hidden],
        }));
        if let Some(d) = dims.into_iter().find(|&d| d == 0 || d > MAX_DIM) {
            return Err(format!("a layer has a dimension of {d} (1 to {MAX_DIM})"));
        }
        let mut width = self.feature_dim() * if self.arch == Arch::Fc5 { 5 } else { 1 };
        if self.layers.is_empty() {
            return Err("policy has no layers".into());
        }
        if !self.input.is_valid() {
            return Err(format!("the input {} has a zero size", self.input));
        }
        if self.input.image().is_some() != self.encoder.is_some() {
            return Err(format!(
                "the input is {} but the network {} a convolution encoder",
                self.input,
                if self.encoder.is_some() { "has" } else { "has no" }
            ));
        }
        if let Some(e) = &self.encoder {
            if self.arch == Arch::Fc5 {
                return Err("an fc5 network cannot take images (end-to-end networks are fc or lstm)".into());
            }
            if self.input.image() != Some((e.width, e.height)) || e.convs.is_empty() {
                return Err(format!(
                    "the encoder takes {}x{} RGB ({} values) but the policy's input is {}",
                    e.width,
                    e.height,
                    e.input_len(),
                    self.input
                ));
            }
            for (i, (l, s)) in e.convs.iter().zip(e.shapes()).enumerate() {
                if l.in_channels != s.in_channels
                    || l.kernel % 2 == 0
                    || l.w.len() != s.weight_len()
                    || l.b.len() != l.out_channels
                    || s.out_height() == 0
                    || s.out_width() == 0
                {
                    return Err(format!("convolution {i}: shape mismatch"));
                }
            }
        }
        for (i, l) in self.layers.iter().enumerate() {
            let (inputs, outputs, ok) = match l {
                FloatLayer::Dense(d) => {
                    (d.inputs, d.outputs, d.w.len() == d.inputs * d.outputs && d.b.len() == d.outputs)
                }
                FloatLayer::Lstm(l) => (
                    l.inputs,
                    l.hidden,
                    l.wx.len() == 4 * l.hidden * l.inputs
                        && l.wh.len() == 4 * l.hidden * l.hidden
                        && l.b.len() == 4 * l.hidden,
                ),
            };
            if inputs != width || !ok {
                return Err(format!("layer {i}: shape mismatch (expects {inputs} inputs, gets {width})"));
            }
            width = outputs;
        }
        if width != CONTROLS || !matches!(self.layers.last(), Some(FloatLayer::Dense(_))) {
            return Err(format!("the last layer must be dense with {CONTROLS} outputs"));
        }
        Ok(())
    }

    /// Quantise to an int8 blob. `calibration` holds sequences of frames (each sequence run
    /// from a fresh state), which set the activation ranges.
    pub fn quantize(&self, calibration: &[Vec<Vec<f32>>]) -> Result<Vec<u8>, String> {
        let spec = self.quantized(calibration)?;
        blob::write::write(&spec).map_err(|e| format!("the quantised policy does not fit the firmware: {e}"))
    }

    /// The int8 tables [`FloatPolicy::quantize`] serialises: per-channel symmetric int8
    /// weights, activation ranges from `calibration`, Q31 requantisation.
    pub fn quantized(&self, calibration: &[Vec<Vec<f32>>]) -> Result<BlobSpec, String> {
        self.validate()?;
        let nc = self.conv_count();
        let n = self.layers.len();
        let mut ranges = vec![(0.0f32, 0.0f32); nc + n];
        let mut input = (0.0f32, 0.0f32);
        let mut frames = 0;
        for seq in calibration {
            let mut st = self.new_state();
            for x in seq {
                if x.len() != self.input_dim() {
                    return Err(format!(
                        "calibration frame has {} features, the policy takes {}",
                        x.len(),
                        self.input_dim()
                    ));
                }
                for &v in x {
                    input = (input.0.min(v), input.1.max(v));
                }
                self.step_traced(&mut st, x, |i, y| {
                    for &v in y {
                        ranges[i] = (ranges[i].0.min(v), ranges[i].1.max(v));
                    }
                });
                frames += 1;
            }
        }
        if frames == 0 {
            return Err("no calibration frames".into());
        }
        // An image input is the camera's bytes exactly: q = v − 128 for v/255.
        let in_q = if self.encoder.is_some() {
            QParams { scale: 1.0 / 255.0, zero_point: -128 }
        } else {
            QParams::from_range(input.0, input.1)
        };
        let mut layers = Vec::with_capacity(nc + n);
        let mut q = in_q;
        if let Some(e) = &self.encoder {
            for (i, (l, s)) in e.convs.iter().zip(e.shapes()).enumerate() {
                let per = s.in_channels * s.kernel * s.kernel;
                let (weights, sw) = per_channel(&l.w, l.out_channels, per);
                let bias = (0..l.out_channels).map(|o| round_i32(l.b[o] as f64 / (q.scale as f64 * sw[o]))).collect();
                let oq = QParams::from_range(ranges[i].0, ranges[i].1);
                let mult = (0..l.out_channels)
                    .map(|o| mult(q.scale as f64 * sw[o] / oq.scale as f64, i))
                    .collect::<Result<_, _>>()?;
                layers.push(LayerSpec::Conv { shape: s, weights, bias, mult, q: oq });
                q = oq;
            }
        }
        for (j, l) in self.layers.iter().enumerate() {
            let i = nc + j;
            let last = j + 1 == n;
            match l {
                FloatLayer::Dense(d) => {
                    let (weights, sw) = per_channel(&d.w, d.outputs, d.inputs);
                    let bias = (0..d.outputs)
                        .map(|o| {
                            let b = round_i32(d.b[o] as f64 / (q.scale as f64 * sw[o]));
                            b.saturating_sub(q.zero_point.saturating_mul(row_sum(&weights, o, d.inputs)))
                        })
                        .collect();
                    let output = if last {
                        DenseOutputSpec::Float {
                            scale: (0..d.outputs).map(|o| (q.scale as f64 * sw[o]) as f32).collect(),
                        }
                    } else {
                        let oq = QParams::from_range(ranges[i].0, ranges[i].1);
                        let mult = (0..d.outputs)
                            .map(|o| mult(q.scale as f64 * sw[o] / oq.scale as f64, i))
                            .collect::<Result<_, _>>()?;
                        q = oq;
                        DenseOutputSpec::Int8 { mult, q: oq }
                    };
                    layers.push(LayerSpec::Dense {
                        inputs: d.inputs,
                        outputs: d.outputs,
                        relu: d.relu,
                        weights,
                        bias,
                        output,
                    });
                }
                FloatLayer::Lstm(l) => {
                    let g = 4 * l.hidden;
                    let (wx, sx) = per_channel(&l.wx, g, l.inputs);
                    let (wh, sh) = per_channel(&l.wh, g, l.hidden);
                    let bias = (0..g)
                        .map(|r| {
                            let b = round_i32(l.b[r] as f64 / (q.scale as f64 * sx[r]));
                            b.saturating_sub(q.zero_point.saturating_mul(row_sum(&wx, r, l.inputs)))
                        })
                        .collect();
                    let gate = (1u32 << GATE_FRAC) as f64;
                    let mult_x = (0..g).map(|r| mult(q.scale as f64 * sx[r] * gate, i)).collect::<Result<_, _>>()?;
                    let mult_h =
                        (0..g).map(|r| mult(HIDDEN_SCALE as f64 * sh[r] * gate, i)).collect::<Result<_, _>>()?;
                    layers.push(LayerSpec::Lstm { inputs: l.inputs, hidden: l.hidden, wx, wh, bias, mult_x, mult_h });
                    q = QParams { scale: HIDDEN_SCALE, zero_point: 0 };
                }
            }
        }
        Ok(BlobSpec { arch: self.arch, input: self.input, input_q: in_q, layers })
    }
}

impl FloatPolicy {
    /// This network with every weight row rounded to int8 exactly as [`FloatPolicy::quantize`]
    /// rounds it, the arithmetic left in float. The int8 policy is held to this reference to
    /// tell the kernels' error (activations, gate tables, fixed-point state) from the
    /// weight rounding, which no kernel can undo and which a near-integrating LSTM unit can
    /// amplify over a sequence.
    pub fn with_int8_weights(&self) -> FloatPolicy {
        let round = |w: &[f32], rows: usize| -> Vec<f32> {
            let cols = w.len().checked_div(rows).unwrap_or(0);
            let (q, s) = per_channel(w, rows, cols);
            q.iter().enumerate().map(|(k, &v)| (v as f64 * s[k / cols.max(1)]) as f32).collect()
        };
        let mut net = self.clone();
        if let Some(e) = &mut net.encoder {
            for c in &mut e.convs {
                c.w = round(&c.w, c.out_channels);
            }
        }
        for l in &mut net.layers {
            match l {
                FloatLayer::Dense(d) => d.w = round(&d.w, d.outputs),
                FloatLayer::Lstm(l) => {
                    l.wx = round(&l.wx, 4 * l.hidden);
                    l.wh = round(&l.wh, 4 * l.hidden);
                }
            }
        }
        net
    }
}

fn mult(real: f64, layer: usize) -> Result<Multiplier, String> {
    Multiplier::from_real(real).ok_or_else(|| format!("layer {layer}: requantisation scale {real} out of range"))
}

fn row_sum(w: &[i8], row: usize, cols: usize) -> i32 {
    w[row * cols..(row + 1) * cols].iter().map(|&v| v as i32).sum()
}

fn round_i32(v: f64) -> i32 {
    libm::round(v).clamp(i32::MIN as f64, i32::MAX as f64) as i32
}

/// Symmetric per-row int8 weights and their scales.
fn per_channel(w: &[f32], rows: usize, cols: usize) -> (Vec<i8>, Vec<f64>) {
    let mut q = Vec::with_capacity(w.len());
    let mut scales = Vec::with_capacity(rows);
    for r in 0..rows {
        let row = &w[r * cols..(r + 1) * cols];
        let m = row.iter().fold(0.0f32, |a, v| a.max(v.abs())) as f64;
        let s = if m > 0.0 { m / 127.0 } else { 1.0 };
        q.extend(row.iter().map(|&v| libm::round(v as f64 / s).clamp(-127.0, 127.0) as i8));
        scales.push(s);
    }
    (q, scales)
}
