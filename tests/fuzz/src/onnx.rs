//! `onnx_import`: `crossroom_train::onnx::import`, which `crossroom export`, `quantize` and
//! the training's warm starts read ONNX files with, on raw bytes and on valid exports
//! changed structurally (dimensions, raw data, data types, metadata, missing or renamed
//! initializers) and encoded again, so the import's checks, not protobuf decoding, see
//! most inputs.
//!
//! Checked: no panic; an imported policy validates, steps, converts to the training
//! network, and quantizes to a blob the firmware parses (or the quantizer refuses it).

use std::collections::BTreeMap;
use std::sync::OnceLock;

use arbitrary::{Arbitrary, Unstructured};
use crossroom_firmware::policy::blob::BlobView;
use crossroom_firmware::policy::float::{FloatConv, FloatEncoder, FloatPolicy};
use crossroom_firmware::policy::{Arch, CONTROLS, PolicyInput};
use crossroom_train::onnx::{META_ARCH, META_IMAGE, META_INPUT, META_INPUT_DIM, export, import};
use prost::Message;
use tract_onnx::pb;

use crate::small_nets::{Rng, dense, lstm};

#[derive(Debug, Arbitrary)]
enum Input {
    Raw(Vec<u8>),
    /// A valid export with byte edits.
    Bytes {
        base: u8,
        edits: Vec<(u32, u8)>,
    },
    /// A valid export with structural edits.
    Edited {
        base: u8,
        edits: Vec<Edit>,
    },
}

#[derive(Debug, Arbitrary)]
enum Edit {
    Dim {
        tensor: u8,
        dim: u8,
        value: Dim,
    },
    AddDim {
        tensor: u8,
        value: Dim,
    },
    DropDim {
        tensor: u8,
    },
    /// Keep the first `len` raw bytes (or float values) of a tensor.
    Truncate {
        tensor: u8,
        len: u16,
    },
    DataType {
        tensor: u8,
        data_type: i32,
    },
    /// Move a tensor's raw bytes into `float_data`.
    ToFloatData {
        tensor: u8,
    },
    Rename {
        tensor: u8,
        name: String,
    },
    DropTensor {
        tensor: u8,
    },
    Meta {
        key: u8,
        value: String,
    },
    DropMeta {
        key: u8,
    },
    /// Rename a node's operator (the ReLU count decides where the ReLUs are).
    Op {
        node: u8,
        op: String,
    },
    Value {
        tensor: u8,
        at: u16,
        value: f32,
    },
}

#[derive(Debug, Arbitrary)]
enum Dim {
    Small(u8),
    Any(i64),
}

impl Dim {
    fn get(&self) -> i64 {
        match self {
            Dim::Small(d) => *d as i64,
            Dim::Any(d) => *d,
        }
    }
}

const KEYS: [&str; 4] = [META_ARCH, META_INPUT_DIM, META_IMAGE, META_INPUT];

/// Valid exports: an fc and an lstm on 8 features, an end-to-end lstm on a 12×8 image.
fn bases() -> &'static [Vec<u8>] {
    static BASES: OnceLock<Vec<Vec<u8>>> = OnceLock::new();
    BASES.get_or_init(|| {
        let mut r = Rng(0x2545_f491_4f6c_dd1d);
        let fc = FloatPolicy {
            arch: Arch::Fc,
            input: PolicyInput::Features { strips: 1, features: 8 },
            encoder: None,
            layers: vec![dense(&mut r, 8, 6, true), dense(&mut r, 6, CONTROLS, false)],
        };
        let head = dense(&mut r, 4, CONTROLS, false);
        let mut r = Rng(7);
        let rnn = FloatPolicy {
            arch: Arch::Lstm,
            input: PolicyInput::Features { strips: 1, features: 8 },
            encoder: None,
            layers: vec![lstm(&mut r, 8, 4), head.clone()],
        };
        let mut r = Rng(11);
        let conv = FloatConv { in_channels: 3, out_channels: 2, kernel: 3, w: r.vec(54, 0.3), b: r.vec(2, 0.05) };
        let encoder = FloatEncoder { width: 12, height: 8, convs: vec![conv] };
        let f = encoder.output_len();
        let e2e = FloatPolicy {
            arch: Arch::Lstm,
            input: PolicyInput::Rgb { width: 12, height: 8 },
            encoder: Some(encoder),
            layers: vec![lstm(&mut r, f, 4), head],
        };
        [fc, rnn, e2e].iter().map(|p| export(p, &BTreeMap::new()).expect("export a valid policy")).collect()
    })
}

fn tensor(g: &mut pb::GraphProto, i: u8) -> Option<&mut pb::TensorProto> {
    let n = g.initializer.len();
    if n == 0 { None } else { g.initializer.get_mut(i as usize % n) }
}

fn apply(model: &mut pb::ModelProto, edit: &Edit) {
    let Some(g) = model.graph.as_mut() else { return };
    match edit {
        Edit::Dim { tensor: t, dim, value } => {
            if let Some(t) = tensor(g, *t) {
                let n = t.dims.len();
                if n > 0 {
                    t.dims[*dim as usize % n] = value.get();
                }
            }
        }
        Edit::AddDim { tensor: t, value } => {
            if let Some(t) = tensor(g, *t) {
                t.dims.push(value.get());
            }
        }
        Edit::DropDim { tensor: t } => {
            if let Some(t) = tensor(g, *t) {
                t.dims.pop();
            }
        }
        Edit::Truncate { tensor: t, len } => {
            if let Some(t) = tensor(g, *t) {
                t.raw_data.truncate(*len as usize);
                t.float_data.truncate(*len as usize);
            }
        }
        Edit::DataType { tensor: t, data_type } => {
            if let Some(t) = tensor(g, *t) {
                t.data_type = *data_type;
            }
        }
        Edit::ToFloatData { tensor: t } => {
            if let Some(t) = tensor(g, *t) {
                t.float_data =
                    t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect();
                t.raw_data.clear();
            }
        }
        Edit::Rename { tensor: t, name } => {
            if let Some(t) = tensor(g, *t) {
                t.name = name.clone();
            }
        }
        Edit::DropTensor { tensor: t } => {
            let n = g.initializer.len();
            if n > 0 {
                g.initializer.remove(*t as usize % n);
            }
        }
        Edit::Meta { key, value } => {
            let k = KEYS[*key as usize % KEYS.len()];
            match model.metadata_props.iter_mut().find(|p| p.key == k) {
                Some(p) => p.value = value.clone(),
                None => model.metadata_props.push(pb::StringStringEntryProto { key: k.into(), value: value.clone() }),
            }
        }
        Edit::DropMeta { key } => {
            let k = KEYS[*key as usize % KEYS.len()];
            model.metadata_props.retain(|p| p.key != k);
        }
        Edit::Op { node, op } => {
            let n = g.node.len();
            if n > 0 {
                g.node[*node as usize % n].op_type = op.clone();
            }
        }
        Edit::Value { tensor: t, at, value } => {
            if let Some(t) = tensor(g, *t) {
                let i = *at as usize * 4;
                if i + 4 <= t.raw_data.len() {
                    t.raw_data[i..i + 4].copy_from_slice(&value.to_le_bytes());
                }
            }
        }
    }
}

fn check(bytes: &[u8]) {
    let Ok(policy) = import(bytes) else { return };
    policy.validate().expect("an imported policy is consistent");
    let dim = policy.input_dim();
    let mut state = policy.new_state();
    let _ = policy.step(&mut state, &vec![0.5; dim]);
    let device = Default::default();
    let _ = crossroom_train::ControlNet::from_float(&policy, &device);
    let calibration = vec![vec![vec![0.25f32; dim]; 2]];
    if let Ok(blob) = policy.quantize(&calibration) {
        BlobView::parse(&blob).expect("the quantizer writes blobs the firmware reads");
    }
}

/// The target.
pub fn run(data: &[u8]) {
    let Ok(input) = Input::arbitrary_take_rest(Unstructured::new(data)) else { return };
    let b = bases();
    match input {
        Input::Raw(bytes) => check(&bytes),
        Input::Bytes { base, edits } => {
            let mut bytes = b[base as usize % b.len()].clone();
            for (at, v) in edits {
                let i = at as usize % bytes.len();
                bytes[i] = v;
            }
            check(&bytes);
        }
        Input::Edited { base, edits } => {
            let mut model = pb::ModelProto::decode(b[base as usize % b.len()].as_slice()).expect("a valid export");
            for e in &edits {
                apply(&mut model, e);
            }
            check(&model.encode_to_vec());
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The edits start from exports the import reads.
    #[test]
    fn every_base_model_imports_and_an_untouched_reencoding_too() {
        for b in bases() {
            import(b).expect("a base model imports");
            let model = pb::ModelProto::decode(b.as_slice()).expect("decode");
            import(&model.encode_to_vec()).expect("re-encoded, it still imports");
        }
    }
}
