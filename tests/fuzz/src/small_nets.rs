//! The small valid networks the `policy_blob` and `onnx_import` targets edit: a
//! deterministic weight generator and layer builders.

use crossroom_firmware::policy::float::{FloatDense, FloatLayer, FloatLstm};

/// A deterministic generator (xorshift) of weights in [-1, 1).
pub struct Rng(pub u64);

impl Rng {
    fn f(&mut self) -> f32 {
        self.0 ^= self.0 << 13;
        self.0 ^= self.0 >> 7;
        self.0 ^= self.0 << 17;
        ((self.0 >> 11) as f64 / (1u64 << 53) as f64) as f32 * 2.0 - 1.0
    }

    /// `n` values in [-scale, scale).
    pub fn vec(&mut self, n: usize, scale: f32) -> Vec<f32> {
        (0..n).map(|_| self.f() * scale).collect()
    }
}

/// A dense layer with weights in ±0.5 and biases in ±0.1.
pub fn dense(r: &mut Rng, inputs: usize, outputs: usize, relu: bool) -> FloatLayer {
    FloatLayer::Dense(FloatDense { inputs, outputs, w: r.vec(inputs * outputs, 0.5), b: r.vec(outputs, 0.1), relu })
}

/// An LSTM layer with input weights in ±0.4, recurrent weights in ±0.3, biases in ±0.1.
pub fn lstm(r: &mut Rng, inputs: usize, hidden: usize) -> FloatLayer {
    FloatLayer::Lstm(FloatLstm {
        inputs,
        hidden,
        wx: r.vec(4 * hidden * inputs, 0.4),
        wh: r.vec(4 * hidden * hidden, 0.3),
        b: r.vec(4 * hidden, 0.1),
    })
}
