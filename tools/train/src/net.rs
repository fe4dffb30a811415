//! The control networks of the paper in burn: `fc` (2 × 400), `fc5` (five frames' features
//! concatenated, 2 × 100) and `lstm` (2 × 100 LSTM layers), each ending in a linear layer to
//! the 6 controls; and the end-to-end networks, whose input is the camera image (128 × 72
//! RGB) through a convolution encoder ([`E2E_CONVS`]: each a `same`-padded convolution,
//! ReLU and 2 × 2 max-pool) in front of an `fc` or `lstm` head.
//!
//! Layers keep their weights in the layout the ONNX file uses, so export is a copy: dense
//! weights `[inputs, outputs]`, LSTM gates fused and in ONNX order (input, output, forget,
//! cell). One fused matmul per step instead of eight small ones is also what makes the LSTM
//! fast on a CPU.

use burn::module::{Module, Param, ParamId};
use burn::tensor::activation::{relu, sigmoid};
use burn::tensor::module::{conv2d, max_pool2d};
use burn::tensor::ops::{ConvOptions, MaxPoolOptions};
use burn::tensor::{Device, Tensor, TensorData};
use crossroom_firmware::policy::CONTROLS;
use crossroom_firmware::policy::PolicyInput;
use crossroom_firmware::policy::float::{FloatConv, FloatDense, FloatEncoder, FloatLayer, FloatLstm, FloatPolicy};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use crate::TrainError;

/// Frames an `fc5` network sees at once.
pub use crossroom_firmware::policy::blob::FC5_FRAMES;

/// The end-to-end encoder of the paper's figure, as (output channels, kernel side): 5×5×12,
/// 5×5×24, 5×5×48, 3×3×64; on 128 × 72 it leaves 64 × 4 × 8 = 2048 features.
pub const E2E_CONVS: [(usize, usize); 4] = [(12, 5), (24, 5), (48, 5), (64, 3)];
/// The end-to-end networks' image size (width, height).
pub const E2E_IMAGE: (usize, usize) = (128, 72);

/// Pixels of the depth image the auxiliary depth head predicts: the expert's 32 × 24.
pub const DEPTH_PIXELS: usize =
    crossroom_firmware::policy::input::DEPTH_IMAGE.0 * crossroom_firmware::policy::input::DEPTH_IMAGE.1;
/// The depth camera's range (m): depth targets are divided by it, to [0, 1].
pub const DEPTH_RANGE_M: f32 = 4.0;

/// Targets of the auxiliary pose head per frame: the heading off the room's axis (rad,
/// wrapped to ±π) and the lateral offset from the axis as a fraction of
/// [`POSE_LATERAL_SCALE_M`]; see [`pose_targets`].
pub const POSE_TARGETS: usize = 2;
/// The lateral offset's scale (m): half the rooms' default 20 m width, so the walls are ±1.
pub const POSE_LATERAL_SCALE_M: f32 = 10.0;

/// The pose head's targets of a recorded pose `[x, y, z, roll, pitch, yaw]` (the world's
/// frame: the room's axis is x = 0, flown towards +y, yaw π/2): (yaw − π/2 wrapped to ±π,
/// x / [`POSE_LATERAL_SCALE_M`]). Both change sign when the image is mirrored.
pub fn pose_targets(pose: &[f32; 6]) -> [f32; POSE_TARGETS] {
    use core::f32::consts::{FRAC_PI_2, PI, TAU};
    let heading = (pose[5] - FRAC_PI_2 + PI).rem_euclid(TAU) - PI;
    [heading, pose[0] / POSE_LATERAL_SCALE_M]
}

/// Which control network: the firmware's architecture enum, the one the blob, the ONNX
/// export and the model card name.
pub use crossroom_firmware::policy::Arch;

/// Hidden width of the paper's network of `arch`: 400 for fc, 100 for fc5 and lstm.
pub fn paper_hidden(arch: Arch) -> usize {
    match arch {
        Arch::Fc => 400,
        Arch::Fc5 | Arch::Lstm => 100,
    }
}

/// The shape of a control network. Reads also the layout written before the input was
/// recorded (`input_dim` and `image`; checkpoints and model cards of that time), through
/// [`PolicyInput::legacy`].
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(from = "NetConfigRepr")]
pub struct NetConfig {
    /// Which network.
    pub kind: Arch,
    /// What it takes each frame: backbone features (1280 a strip), the 32×24 depth image,
    /// or (end to end) the RGB image the [`E2E_CONVS`] encoder reads.
    pub input: PolicyInput,
    /// Hidden width.
    pub hidden: usize,
    /// Hidden layers (dense or LSTM).
    pub layers: usize,
}

/// The layouts of [`NetConfig`] that deserialise.
#[derive(serde::Deserialize)]
#[serde(untagged)]
enum NetConfigRepr {
    Current {
        kind: Arch,
        input: PolicyInput,
        hidden: usize,
        layers: usize,
    },
    Legacy {
        kind: Arch,
        input_dim: usize,
        hidden: usize,
        layers: usize,
        #[serde(default)]
        image: Option<(usize, usize)>,
    },
}

impl From<NetConfigRepr> for NetConfig {
    fn from(r: NetConfigRepr) -> Self {
        match r {
            NetConfigRepr::Current { kind, input, hidden, layers } => NetConfig { kind, input, hidden, layers },
            NetConfigRepr::Legacy { kind, input_dim, hidden, layers, image } => {
                NetConfig { kind, input: PolicyInput::legacy(input_dim, image), hidden, layers }
            }
        }
    }
}

impl NetConfig {
    /// The paper's network of `kind` on a vector `input` (features or depth).
    pub fn paper(kind: Arch, input: PolicyInput) -> Self {
        NetConfig { kind, input, hidden: paper_hidden(kind), layers: 2 }
    }

    /// The paper's end-to-end network: the [`E2E_CONVS`] encoder on a `width` × `height`
    /// RGB image, then the `kind` head (fc or lstm).
    pub fn end_to_end(kind: Arch, width: usize, height: usize) -> Result<Self, TrainError> {
        if kind == Arch::Fc5 {
            return Err(TrainError::Model("end-to-end networks are fc or lstm, not fc5".into()));
        }
        if width >> E2E_CONVS.len() == 0 || height >> E2E_CONVS.len() == 0 {
            return Err(TrainError::Model(format!(
                "a {width}x{height} image is too small for {} 2x2 poolings",
                E2E_CONVS.len()
            )));
        }
        let (Ok(w), Ok(h)) = (u16::try_from(width), u16::try_from(height)) else {
            return Err(TrainError::Model(format!("a {width}x{height} image is too large")));
        };
        Ok(NetConfig::paper(kind, PolicyInput::Rgb { width: w, height: h }))
    }

    /// Values per frame at the input.
    pub fn input_dim(&self) -> usize {
        self.input.dim()
    }

    /// The end-to-end network's image (width, height).
    pub fn image(&self) -> Option<(usize, usize)> {
        self.input.image()
    }

    /// Features the control layers see per frame (the encoder's output for end-to-end).
    pub fn feature_dim(&self) -> usize {
        match self.image() {
            Some((w, h)) => {
                let (mut w, mut h) = (w, h);
                for _ in E2E_CONVS {
                    (w, h) = (w / 2, h / 2);
                }
                E2E_CONVS[E2E_CONVS.len() - 1].0 * w * h
            }
            None => self.input_dim(),
        }
    }
}

/// A convolution with `same` padding, then ReLU and 2 × 2 max-pool.
#[derive(Module, Debug)]
pub struct ConvLayer {
    /// Weights `[out, in, k, k]` (ONNX's layout).
    pub weight: Param<Tensor<4>>,
    /// Bias `[out]`.
    pub bias: Param<Tensor<1>>,
}

impl ConvLayer {
    fn forward(&self, x: Tensor<4>) -> Tensor<4> {
        let k = self.weight.val().dims()[2];
        let y =
            conv2d(x, self.weight.val(), Some(self.bias.val()), ConvOptions::new([1, 1], [k / 2, k / 2], [1, 1], 1));
        max_pool2d(relu(y), MaxPoolOptions::new([2, 2]))
    }
}

/// A dense layer, `y = x·W + b`, `W` `[inputs, outputs]`.
#[derive(Module, Debug)]
pub struct Dense {
    /// Weights `[inputs, outputs]`.
    pub weight: Param<Tensor<2>>,
    /// Bias `[outputs]`.
    pub bias: Param<Tensor<1>>,
}

impl Dense {
    fn forward<const D: usize>(&self, x: Tensor<D>) -> Tensor<D> {
        burn::tensor::module::linear(x, self.weight.val(), Some(self.bias.val()))
    }
}

/// An LSTM layer with fused gates in ONNX order (i, o, f, c).
#[derive(Module, Debug)]
pub struct LstmLayer {
    /// Input weights `[inputs, 4H]`.
    pub wx: Param<Tensor<2>>,
    /// Recurrent weights `[H, 4H]`.
    pub wh: Param<Tensor<2>>,
    /// Bias `[4H]`.
    pub bias: Param<Tensor<1>>,
}

/// The recurrent state of one LSTM layer for a batch: `h`, `c` `[N, H]`.
#[derive(Debug, Clone)]
pub struct LayerState {
    /// Hidden state.
    pub h: Tensor<2>,
    /// Cell state.
    pub c: Tensor<2>,
}

impl LstmLayer {
    fn hidden(&self) -> usize {
        self.wh.val().dims()[0]
    }

    /// Run `x` `[S, N, inputs]` from `state`; returns `[S, N, H]` and the final state.
    fn forward(&self, x: Tensor<3>, state: LayerState) -> (Tensor<3>, LayerState) {
        let [s, n, d] = x.dims();
        let h4 = 4 * self.hidden();
        // The input projection of the whole window at once: one large matmul.
        let gx = burn::tensor::module::linear(x.reshape([s * n, d]), self.wx.val(), Some(self.bias.val()))
            .reshape([s, n, h4]);
        let wh = self.wh.val();
        let LayerState { mut h, mut c } = state;
        let mut ys = Vec::with_capacity(s);
        for t in 0..s {
            let g = gx.clone().narrow(0, t, 1).reshape([n, h4]) + h.matmul(wh.clone());
            let [i, o, f, cc]: [Tensor<2>; 4] = g.chunk(4, 1).try_into().expect("four gates");
            c = sigmoid(f) * c + sigmoid(i) * cc.tanh();
            h = sigmoid(o) * c.clone().tanh();
            ys.push(h.clone());
        }
        (Tensor::stack(ys, 0), LayerState { h, c })
    }
}

/// A control network: LSTM layers (for `lstm`), then dense layers, the last one linear to
/// the 6 controls.
#[derive(Module, Debug)]
pub struct ControlNet {
    /// The end-to-end encoder's convolutions (empty on features).
    pub conv: Vec<ConvLayer>,
    /// The image (width, height) the encoder takes; not a parameter.
    #[module(skip)]
    pub image: Option<(usize, usize)>,
    /// LSTM layers (empty for `fc` and `fc5`).
    pub lstm: Vec<LstmLayer>,
    /// Dense layers; ReLU after each but the last.
    pub dense: Vec<Dense>,
    /// The auxiliary depth head (training only, never exported): encoder features →
    /// [`DEPTH_PIXELS`] depths as fractions of [`DEPTH_RANGE_M`].
    pub depth: Option<Dense>,
    /// The auxiliary pose head (training only, never exported): encoder features → the
    /// [`POSE_TARGETS`] of [`pose_targets`].
    pub pose: Option<Dense>,
}

/// The recurrent state of a whole network (one entry per LSTM layer).
pub type NetState = Vec<LayerState>;

fn uniform(rng: &mut ChaCha8Rng, n: usize, bound: f32) -> Vec<f32> {
    (0..n).map(|_| rng.random_range(-bound..bound)).collect()
}

/// A trainable parameter with an id fixed by its place in the network, so that optimiser
/// state saved with one instance (a checkpoint) applies to a network rebuilt from its weights.
fn param<const D: usize>(v: Vec<f32>, shape: [usize; D], device: &Device, id: u64) -> Param<Tensor<D>> {
    let mut p = Param::from_tensor(Tensor::from_data(TensorData::new(v, shape), device));
    p.id = ParamId::from(id);
    p
}

fn lstm_id(layer: usize, k: u64) -> u64 {
    1000 + 10 * layer as u64 + k
}

fn dense_id(layer: usize, k: u64) -> u64 {
    2000 + 10 * layer as u64 + k
}

fn conv_id(layer: usize, k: u64) -> u64 {
    3000 + 10 * layer as u64 + k
}

/// The depth head's weight id (its bias is the next).
const DEPTH_ID: u64 = 4000;
/// The pose head's weight id (its bias is the next).
const POSE_ID: u64 = 4100;

/// LSTM forget-gate bias at initialisation (the authors' 0.9).
pub const FORGET_BIAS: f32 = 0.9;

impl ControlNet {
    /// A freshly initialised network (uniform ±1/√fan-in, forget bias [`FORGET_BIAS`]),
    /// deterministic in `seed`.
    pub fn init(cfg: &NetConfig, seed: u64, device: &Device) -> Self {
        Self::init_scaled(cfg, seed, None, device)
    }

    /// [`Self::init`], or with `scale`, the LSTM and dense weights uniform in ±scale and
    /// their biases 0 but the forget gate's (the authors' TensorFlow initialiser; the
    /// convolutions stay He-uniform).
    pub fn init_scaled(cfg: &NetConfig, seed: u64, scale: Option<f32>, device: &Device) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut conv = Vec::new();
        if cfg.image().is_some() {
            let mut c = 3;
            for (k, &(o, ks)) in E2E_CONVS.iter().enumerate() {
                // He-uniform for ReLU layers.
                let bound = (6.0 / (c * ks * ks) as f32).sqrt();
                conv.push(ConvLayer {
                    weight: param(uniform(&mut rng, o * c * ks * ks, bound), [o, c, ks, ks], device, conv_id(k, 0)),
                    bias: param(vec![0.0; o], [o], device, conv_id(k, 1)),
                });
                c = o;
            }
        }
        let mut lstm = Vec::new();
        let mut dense = Vec::new();
        let mut width = cfg.feature_dim() * cfg.kind.frames();
        let h = cfg.hidden;
        for _ in 0..cfg.layers {
            if cfg.kind == Arch::Lstm {
                let bound = scale.unwrap_or(1.0 / (h as f32).sqrt());
                let mut b = if scale.is_some() { vec![0.0; 4 * h] } else { uniform(&mut rng, 4 * h, bound) };
                b[2 * h..3 * h].iter_mut().for_each(|v| *v = FORGET_BIAS);
                let k = lstm.len();
                lstm.push(LstmLayer {
                    wx: param(uniform(&mut rng, width * 4 * h, bound), [width, 4 * h], device, lstm_id(k, 0)),
                    wh: param(uniform(&mut rng, h * 4 * h, bound), [h, 4 * h], device, lstm_id(k, 1)),
                    bias: param(b, [4 * h], device, lstm_id(k, 2)),
                });
            } else {
                let bound = scale.unwrap_or((6.0 / width as f32).sqrt() / 2.0);
                let k = dense.len();
                dense.push(Dense {
                    weight: param(uniform(&mut rng, width * h, bound), [width, h], device, dense_id(k, 0)),
                    bias: param(vec![0.0; h], [h], device, dense_id(k, 1)),
                });
            }
            width = h;
        }
        let bound = scale.unwrap_or(1.0 / (width as f32).sqrt());
        let k = dense.len();
        dense.push(Dense {
            weight: param(uniform(&mut rng, width * CONTROLS, bound), [width, CONTROLS], device, dense_id(k, 0)),
            bias: param(vec![0.0; CONTROLS], [CONTROLS], device, dense_id(k, 1)),
        });
        ControlNet { conv, image: cfg.image(), lstm, dense, depth: None, pose: None }
    }

    /// `self` with a freshly initialised auxiliary depth head (deterministic in `seed`), the
    /// one [`TrainConfig::depth_aux`](crate::TrainConfig::depth_aux) trains.
    pub fn with_depth_head(mut self, seed: u64, device: &Device) -> Self {
        self.depth = Some(self.aux_head(seed ^ 0xde97, DEPTH_PIXELS, 0.5, DEPTH_ID, device));
        self
    }

    /// `self` with a freshly initialised auxiliary pose head (deterministic in `seed`), the
    /// one [`TrainConfig::pose_aux`](crate::TrainConfig::pose_aux) trains.
    pub fn with_pose_head(mut self, seed: u64, device: &Device) -> Self {
        self.pose = Some(self.aux_head(seed ^ 0x905e, POSE_TARGETS, 0.0, POSE_ID, device));
        self
    }

    fn aux_head(&self, seed: u64, outputs: usize, bias: f32, id: u64, device: &Device) -> Dense {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let width = self.encoded_dim();
        let bound = 1.0 / (width as f32).sqrt();
        Dense {
            weight: param(uniform(&mut rng, width * outputs, bound), [width, outputs], device, id),
            bias: param(vec![bias; outputs], [outputs], device, id + 1),
        }
    }

    /// The auxiliary heads' weights as safetensors, for a checkpoint: the depth head's
    /// `weight` `[features, DEPTH_PIXELS]` and `bias`, the pose head's `pose.weight`
    /// `[features, POSE_TARGETS]` and `pose.bias`, f32; `None` without either head.
    pub fn aux_heads_bytes(&self) -> Result<Option<Vec<u8>>, TrainError> {
        let bad = |e: safetensors::SafeTensorError| TrainError::Io(format!("the auxiliary heads: {e}"));
        let le = |v: Vec<f32>| v.into_iter().flat_map(f32::to_le_bytes).collect::<Vec<u8>>();
        let mut tensors = Vec::new();
        for (prefix, head) in [("", &self.depth), ("pose.", &self.pose)] {
            if let Some(d) = head {
                let (w, b) = (d.weight.val(), d.bias.val());
                tensors.push((format!("{prefix}weight"), w.dims().to_vec(), le(values(&w))));
                tensors.push((format!("{prefix}bias"), b.dims().to_vec(), le(values(&b))));
            }
        }
        if tensors.is_empty() {
            return Ok(None);
        }
        let views = tensors
            .iter()
            .map(|(name, shape, bytes)| {
                safetensors::tensor::TensorView::new(safetensors::Dtype::F32, shape.clone(), bytes)
                    .map(|v| (name.clone(), v))
                    .map_err(bad)
            })
            .collect::<Result<Vec<_>, _>>()?;
        safetensors::serialize(views, None).map(Some).map_err(bad)
    }

    /// `self` with the auxiliary heads read from [`Self::aux_heads_bytes`] (resuming a run):
    /// the depth head if `depth`, the pose head if `pose`; a head asked for and missing is
    /// an error.
    pub fn with_aux_heads_from(
        mut self,
        bytes: &[u8],
        depth: bool,
        pose: bool,
        device: &Device,
    ) -> Result<Self, TrainError> {
        let bad = |m: String| TrainError::Io(format!("the checkpoint's auxiliary heads: {m}"));
        let st = safetensors::SafeTensors::deserialize(bytes).map_err(|e| bad(e.to_string()))?;
        let width = self.encoded_dim();
        let read = |name: &str, shape: &[usize]| -> Result<Vec<f32>, TrainError> {
            let v = st.tensor(name).map_err(|e| bad(format!("`{name}`: {e}")))?;
            if v.dtype() != safetensors::Dtype::F32 || v.shape() != shape {
                return Err(bad(format!("`{name}` is {:?} {:?}, not f32 {shape:?}", v.dtype(), v.shape())));
            }
            Ok(v.data().chunks_exact(4).map(|b| f32::from_le_bytes([b[0], b[1], b[2], b[3]])).collect())
        };
        let head = |prefix: &str, outputs: usize, id: u64| -> Result<Dense, TrainError> {
            let w = read(&format!("{prefix}weight"), &[width, outputs])?;
            let b = read(&format!("{prefix}bias"), &[outputs])?;
            Ok(Dense { weight: param(w, [width, outputs], device, id), bias: param(b, [outputs], device, id + 1) })
        };
        if depth {
            self.depth = Some(head("", DEPTH_PIXELS, DEPTH_ID)?);
        }
        if pose {
            self.pose = Some(head("pose.", POSE_TARGETS, POSE_ID)?);
        }
        Ok(self)
    }

    /// Features per frame after the encoder (the input width of the first head layer).
    fn encoded_dim(&self) -> usize {
        match (self.lstm.first(), self.dense.first()) {
            (Some(l), _) => l.wx.val().dims()[0],
            (None, Some(d)) => d.weight.val().dims()[0],
            (None, None) => 0,
        }
    }

    /// Frame-wise networks with their auxiliary heads: `x` → (controls `[N, 6]`, depth `[N,
    /// DEPTH_PIXELS]`, pose `[N, POSE_TARGETS]`; `None` for a head the network lacks), one
    /// encoder pass for all.
    pub fn forward_frames_with_aux(&self, x: Tensor<2>) -> (Tensor<2>, Option<Tensor<2>>, Option<Tensor<2>>) {
        let f = self.encode(x);
        let depth = self.depth.as_ref().map(|d| d.forward(f.clone()));
        let pose = self.pose.as_ref().map(|d| d.forward(f.clone()));
        (self.head(f), depth, pose)
    }

    /// The encoder on `x` `[N, 3·H·W]` (channel-major images) → `[N, features]`; the
    /// identity for feature networks. (Public for the benchmark that sets it against the
    /// frozen encoder on tract.)
    pub fn encode(&self, x: Tensor<2>) -> Tensor<2> {
        let Some((w, h)) = self.image else { return x };
        let n = x.dims()[0];
        let mut y = x.reshape([n, 3, h, w]);
        for c in &self.conv {
            y = c.forward(y);
        }
        let [_, c, hh, ww] = y.dims();
        y.reshape([n, c * hh * ww])
    }

    /// A zero recurrent state for a batch of `n`.
    pub fn zero_state(&self, n: usize, device: &Device) -> NetState {
        self.lstm
            .iter()
            .map(|l| LayerState {
                h: Tensor::zeros([n, l.hidden()], device),
                c: Tensor::zeros([n, l.hidden()], device),
            })
            .collect()
    }

    fn head<const D: usize>(&self, mut x: Tensor<D>) -> Tensor<D> {
        let last = self.dense.len() - 1;
        for (i, d) in self.dense.iter().enumerate() {
            x = d.forward(x);
            if i < last {
                x = relu(x);
            }
        }
        x
    }

    /// Frame-wise networks: `x` `[N, frames·D]` → `[N, 6]`.
    pub fn forward_frames(&self, x: Tensor<2>) -> Tensor<2> {
        self.head(self.encode(x))
    }

    /// The recurrent network on a window: `x` `[S, N, D]` from `state` → `[S, N, 6]` and
    /// the state after the window.
    pub fn forward_seq(&self, x: Tensor<3>, state: NetState) -> (Tensor<3>, NetState) {
        let mut x = x;
        if self.image.is_some() {
            let [s, n, d] = x.dims();
            let f = self.encode(x.reshape([s * n, d]));
            let fd = f.dims()[1];
            x = f.reshape([s, n, fd]);
        }
        let mut out = Vec::with_capacity(state.len());
        for (l, s) in self.lstm.iter().zip(state) {
            let (y, s) = l.forward(x, s);
            x = y;
            out.push(s);
        }
        (self.head(x), out)
    }

    /// The weights as the firmware's float reference (what export writes and quantize reads).
    pub fn to_float(&self, cfg: &NetConfig) -> FloatPolicy {
        let encoder = cfg.image().map(|(width, height)| FloatEncoder {
            width,
            height,
            convs: self
                .conv
                .iter()
                .map(|c| {
                    let [o, i, k, _] = c.weight.val().dims();
                    FloatConv {
                        in_channels: i,
                        out_channels: o,
                        kernel: k,
                        w: values(&c.weight.val()),
                        b: values(&c.bias.val()),
                    }
                })
                .collect(),
        });
        let mut layers = Vec::new();
        for l in &self.lstm {
            let wx = values(&l.wx.val());
            let wh = values(&l.wh.val());
            let [inputs, g] = l.wx.val().dims();
            let h = g / 4;
            layers.push(FloatLayer::Lstm(FloatLstm {
                inputs,
                hidden: h,
                wx: transpose(&wx, inputs, g),
                wh: transpose(&wh, h, g),
                b: values(&l.bias.val()),
            }));
        }
        let last = self.dense.len() - 1;
        for (i, d) in self.dense.iter().enumerate() {
            let [inputs, outputs] = d.weight.val().dims();
            layers.push(FloatLayer::Dense(FloatDense {
                inputs,
                outputs,
                w: transpose(&values(&d.weight.val()), inputs, outputs),
                b: values(&d.bias.val()),
                relu: i < last,
            }));
        }
        FloatPolicy { arch: cfg.kind, input: cfg.input, encoder, layers }
    }

    /// A network holding `policy`'s weights (fine-tuning, `--init`), and its shape.
    pub fn from_float(policy: &FloatPolicy, device: &Device) -> Result<(NetConfig, Self), TrainError> {
        policy.validate().map_err(TrainError::Model)?;
        let kind = policy.arch;
        let mut conv = Vec::new();
        let image = policy.encoder.as_ref().map(|e| (e.width, e.height));
        if let Some(e) = &policy.encoder {
            let expect = NetConfig::end_to_end(kind, e.width, e.height)?;
            if e.convs.len() != E2E_CONVS.len()
                || e.convs.iter().zip(E2E_CONVS).any(|(c, (o, k))| c.out_channels != o || c.kernel != k)
            {
                return Err(TrainError::Model(format!(
                    "the encoder is not the paper's {E2E_CONVS:?} (channels, kernel); expected {} features",
                    expect.feature_dim()
                )));
            }
            for (k, c) in e.convs.iter().enumerate() {
                let shape = [c.out_channels, c.in_channels, c.kernel, c.kernel];
                conv.push(ConvLayer {
                    weight: param(c.w.clone(), shape, device, conv_id(k, 0)),
                    bias: param(c.b.clone(), [c.out_channels], device, conv_id(k, 1)),
                });
            }
        }
        let mut lstm = Vec::new();
        let mut dense = Vec::new();
        let mut hidden = 0;
        for l in &policy.layers {
            match l {
                FloatLayer::Lstm(l) => {
                    if kind != Arch::Lstm {
                        return Err(TrainError::Model(format!("{kind} network with an LSTM layer")));
                    }
                    let g = 4 * l.hidden;
                    hidden = l.hidden;
                    let k = lstm.len();
                    lstm.push(LstmLayer {
                        wx: param(transpose(&l.wx, g, l.inputs), [l.inputs, g], device, lstm_id(k, 0)),
                        wh: param(transpose(&l.wh, g, l.hidden), [l.hidden, g], device, lstm_id(k, 1)),
                        bias: param(l.b.clone(), [g], device, lstm_id(k, 2)),
                    });
                }
                FloatLayer::Dense(d) => {
                    if dense.is_empty() && kind != Arch::Lstm {
                        hidden = d.outputs;
                    }
                    let k = dense.len();
                    dense.push(Dense {
                        weight: param(
                            transpose(&d.w, d.outputs, d.inputs),
                            [d.inputs, d.outputs],
                            device,
                            dense_id(k, 0),
                        ),
                        bias: param(d.b.clone(), [d.outputs], device, dense_id(k, 1)),
                    });
                }
            }
        }
        let layers = if kind == Arch::Lstm { lstm.len() } else { dense.len() - 1 };
        if kind == Arch::Lstm && dense.len() != 1 {
            return Err(TrainError::Model("an lstm network must end in exactly one dense layer".into()));
        }
        Ok((
            NetConfig { kind, input: policy.input, hidden, layers },
            ControlNet { conv, image, lstm, dense, depth: None, pose: None },
        ))
    }
}

/// A tensor's values, row-major.
pub fn values<const D: usize>(t: &Tensor<D>) -> Vec<f32> {
    t.to_data().convert::<f32>().as_slice::<f32>().map(|s| s.to_vec()).unwrap_or_default()
}

/// Transpose a row-major `[rows, cols]` matrix.
pub fn transpose(m: &[f32], rows: usize, cols: usize) -> Vec<f32> {
    let mut out = vec![0.0; m.len()];
    for r in 0..rows {
        for c in 0..cols {
            out[c * rows + r] = m[r * cols + c];
        }
    }
    out
}

/// The convolution encoder of a trained end-to-end policy, frozen: it turns camera images
/// into the features a new head trains on. The features are computed once, before training,
/// instead of in every window of every epoch (and every `ww-tbptt` replay): a head trains
/// on them at the speed of a feature network.
#[derive(Debug)]
pub struct FrozenEncoder {
    /// The weights, as the policy file holds them.
    pub float: FloatEncoder,
    runtime: crate::runtime::OnnxEncoder,
}

/// Images tract encodes per call: one, the calls spread over the cores. Batches of 4 and 16
/// ran at 0.57× and 0.45× the rate of single images on the 2-core machine (measured beside
/// a build, as ratios; why is not measured).
const ENCODE_BATCH: usize = 1;

impl FrozenEncoder {
    /// The encoder of `policy` (an end-to-end policy).
    pub fn of(policy: &FloatPolicy) -> Result<Self, TrainError> {
        policy.validate().map_err(TrainError::Model)?;
        let Some(e) = &policy.encoder else {
            return Err(TrainError::Model(format!(
                "the policy takes {}, not camera images: it has no encoder to freeze",
                policy.input
            )));
        };
        let runtime = crate::runtime::OnnxEncoder::new(e, ENCODE_BATCH)?;
        Ok(FrozenEncoder { float: e.clone(), runtime })
    }

    /// Features per image.
    pub fn features(&self) -> usize {
        self.float.output_len()
    }

    /// The hex sha256 of the encoder's shapes and weights: which encoder made a set of
    /// features.
    pub fn sha256(&self) -> String {
        use sha2::Digest;
        let mut h = sha2::Sha256::new();
        for v in [self.float.width, self.float.height] {
            h.update((v as u64).to_le_bytes());
        }
        for c in &self.float.convs {
            for v in [c.in_channels, c.out_channels, c.kernel] {
                h.update((v as u64).to_le_bytes());
            }
            for v in c.w.iter().chain(&c.b) {
                h.update(v.to_le_bytes());
            }
        }
        h.finalize().iter().map(|b| format!("{b:02x}")).collect()
    }

    /// What a head on these features takes: one strip of [`Self::features`].
    pub fn head_input(&self) -> Result<PolicyInput, TrainError> {
        u16::try_from(self.features())
            .map(|features| PolicyInput::Features { strips: 1, features })
            .map_err(|_| TrainError::Model(format!("{} encoder features do not fit a policy input", self.features())))
    }

    /// Encode images (each [`FloatEncoder::input_len`] values, channel-major, as
    /// [`FloatEncoder::image_input`] makes them) → `[N, features]`, row-major.
    pub fn encode(&self, images: &[f32]) -> Result<Vec<f32>, TrainError> {
        self.runtime.encode(images)
    }

    /// The end-to-end policy made of this encoder and `head`, a policy trained on its
    /// features (what `crossroom train --encoder` ships).
    pub fn compose(&self, head: &FloatPolicy) -> Result<FloatPolicy, TrainError> {
        if head.encoder.is_some() || head.input != self.head_input()? {
            return Err(TrainError::Model(format!(
                "the head takes {}, the encoder gives {} features",
                head.input,
                self.features()
            )));
        }
        let (Ok(width), Ok(height)) = (u16::try_from(self.float.width), u16::try_from(self.float.height)) else {
            return Err(TrainError::Model("the encoder's image is too large".into()));
        };
        let p = FloatPolicy {
            arch: head.arch,
            input: PolicyInput::Rgb { width, height },
            encoder: Some(self.float.clone()),
            layers: head.layers.clone(),
        };
        p.validate().map_err(TrainError::Model)?;
        Ok(p)
    }

    /// The head of `policy` (an end-to-end policy whose encoder is this one, e.g. the last
    /// DAgger student), as a policy on this encoder's features: fine-tuning starts there.
    pub fn head_of(&self, policy: &FloatPolicy) -> Result<FloatPolicy, TrainError> {
        if policy.encoder.as_ref() != Some(&self.float) {
            return Err(TrainError::Model(
                "the policy's encoder is not the frozen one: fine-tune a policy trained on the same --encoder".into(),
            ));
        }
        Ok(FloatPolicy { arch: policy.arch, input: self.head_input()?, encoder: None, layers: policy.layers.clone() })
    }
}
