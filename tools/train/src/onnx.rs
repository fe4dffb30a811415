//! ONNX export and import of the control networks, built with the prost types that
//! `tract_onnx::pb` re-exports (burn has no ONNX export).
//!
//! The graphs, opset 14:
//! - `fc`, `fc5`: `x` `[N, frames·D]` → MatMul/Add/Relu … → `y` `[N, 6]`.
//! - `lstm`: `x` `[S, N, D]`, `h0`, `c0` `[layers, N, H]` → one standard ONNX `LSTM` op per
//!   layer (gates i, o, f, c; `initial_h`/`initial_c` sliced from `h0`/`c0`) → MatMul/Add →
//!   `y` `[S, N, 6]`, `hn`, `cn` `[layers, N, H]`. The same file runs a whole window or one
//!   step at a time.
//!
//! - end-to-end (`fc` or `lstm` on the image): `x` is the channel-major RGB image in [0, 1],
//!   flattened (`[N, 3·H·W]` or `[S, N, 3·H·W]`, like a feature vector, so one runtime serves
//!   both kinds); Reshape to `[·, 3, H, W]` → (Conv `same` → Relu → MaxPool 2×2) per encoder
//!   layer → Reshape to `[N, F]` or (Shape/Slice/Concat) `[S, N, F]` → the head above.
//!
//! Metadata (`metadata_props`) names the architecture, what the policy takes
//! (`crossroom.input`, e.g. `features:1280` or `rgb:128x72`), the per-frame input size and
//! the image size of an end-to-end network, so [`import`] can rebuild the [`FloatPolicy`]
//! that `crossroom quantize` and `--init` need. Files written before `crossroom.input`
//! existed get [`PolicyInput::legacy`]'s rule.

use crossroom_firmware::policy::float::{FloatConv, FloatDense, FloatEncoder, FloatLayer, FloatLstm, FloatPolicy};
use crossroom_firmware::policy::{Arch, CONTROLS, PolicyInput};
use prost::Message;
use std::collections::BTreeMap;
use tract_onnx::pb;

use crate::TrainError;

/// The opset the exported graphs use.
pub const OPSET: i64 = 14;
/// ONNX IR version written.
pub const IR_VERSION: i64 = 8;
/// Metadata key: `fc`, `fc5` or `lstm`.
pub const META_ARCH: &str = "crossroom.arch";
/// Metadata key: features per frame.
pub const META_INPUT_DIM: &str = "crossroom.input_dim";
/// Metadata key: `WxH` of an end-to-end network's image.
pub const META_IMAGE: &str = "crossroom.image";
/// Largest dimension an initializer may have: the float reference's.
pub use crossroom_firmware::policy::float::MAX_DIM;
/// Metadata key: what the policy takes each frame ([`PolicyInput`]'s text form).
pub const META_INPUT: &str = "crossroom.input";

const FLOAT: i32 = pb::tensor_proto::DataType::Float as i32;
const INT64: i32 = pb::tensor_proto::DataType::Int64 as i32;

fn f32_tensor(name: &str, dims: &[usize], v: &[f32]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: dims.iter().map(|&d| d as i64).collect(),
        data_type: FLOAT,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn i64_tensor(name: &str, v: &[i64]) -> pb::TensorProto {
    pb::TensorProto {
        name: name.into(),
        dims: vec![v.len() as i64],
        data_type: INT64,
        raw_data: v.iter().flat_map(|x| x.to_le_bytes()).collect(),
        ..Default::default()
    }
}

fn node(op: &str, name: &str, inputs: &[&str], outputs: &[&str], attrs: Vec<pb::AttributeProto>) -> pb::NodeProto {
    pb::NodeProto {
        op_type: op.into(),
        name: name.into(),
        input: inputs.iter().map(|s| s.to_string()).collect(),
        output: outputs.iter().map(|s| s.to_string()).collect(),
        attribute: attrs,
        ..Default::default()
    }
}

fn attr_int(name: &str, i: i64) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Int as i32,
        i,
        ..Default::default()
    }
}

fn attr_ints(name: &str, v: &[i64]) -> pb::AttributeProto {
    pb::AttributeProto {
        name: name.into(),
        r#type: pb::attribute_proto::AttributeType::Ints as i32,
        ints: v.to_vec(),
        ..Default::default()
    }
}

/// The encoder's nodes from `x` (flattened images, `[rows, 3·H·W]` after `flat`) to
/// `[rows, F]` named `enc.out`.
fn encoder_nodes(e: &FloatEncoder, flat: &str, nodes: &mut Vec<pb::NodeProto>, inits: &mut Vec<pb::TensorProto>) {
    inits.push(i64_tensor("enc.image_shape", &[-1, 3, e.height as i64, e.width as i64]));
    inits.push(i64_tensor("enc.flat_shape", &[-1, e.output_len() as i64]));
    nodes.push(node("Reshape", "enc.reshape_in", &[flat, "enc.image_shape"], &["enc.in"], vec![]));
    let mut cur = "enc.in".to_string();
    for (k, c) in e.convs.iter().enumerate() {
        let p = format!("conv{k}");
        let (w, b) = (format!("{p}.weight"), format!("{p}.bias"));
        inits.push(f32_tensor(&w, &[c.out_channels, c.in_channels, c.kernel, c.kernel], &c.w));
        inits.push(f32_tensor(&b, &[c.out_channels], &c.b));
        let pad = (c.kernel / 2) as i64;
        let k2 = c.kernel as i64;
        let (pre, act, out) = (format!("{p}.pre"), format!("{p}.act"), format!("{p}.out"));
        nodes.push(node(
            "Conv",
            &p,
            &[&cur, &w, &b],
            &[&pre],
            vec![attr_ints("kernel_shape", &[k2, k2]), attr_ints("pads", &[pad; 4]), attr_ints("strides", &[1, 1])],
        ));
        nodes.push(node("Relu", &format!("{p}.relu"), &[&pre], &[&act], vec![]));
        nodes.push(node(
            "MaxPool",
            &format!("{p}.pool"),
            &[&act],
            &[&out],
            vec![attr_ints("kernel_shape", &[2, 2]), attr_ints("strides", &[2, 2])],
        ));
        cur = out;
    }
    nodes.push(node("Reshape", "enc.reshape_out", &[&cur, "enc.flat_shape"], &["enc.out"], vec![]));
}

fn value_info(name: &str, dims: &[Dim]) -> pb::ValueInfoProto {
    use pb::tensor_shape_proto::{Dimension, dimension::Value};
    let dim = dims
        .iter()
        .map(|d| Dimension {
            value: Some(match d {
                Dim::Fixed(n) => Value::DimValue(*n as i64),
                Dim::Sym(s) => Value::DimParam(s.to_string()),
            }),
            ..Default::default()
        })
        .collect();
    pb::ValueInfoProto {
        name: name.into(),
        r#type: Some(pb::TypeProto {
            value: Some(pb::type_proto::Value::TensorType(pb::type_proto::Tensor {
                elem_type: FLOAT,
                shape: Some(pb::TensorShapeProto { dim }),
            })),
            ..Default::default()
        }),
        ..Default::default()
    }
}

enum Dim {
    Fixed(usize),
    Sym(&'static str),
}

/// Export `policy` to ONNX bytes; `meta` adds metadata entries (the model card's summary).
pub fn export(policy: &FloatPolicy, meta: &BTreeMap<String, String>) -> Result<Vec<u8>, TrainError> {
    policy.validate().map_err(TrainError::Model)?;
    let kind = policy.arch;
    let mut nodes = Vec::new();
    let mut inits = Vec::new();
    let mut inputs = Vec::new();
    let mut outputs = Vec::new();
    let lstms: Vec<&FloatLstm> =
        policy.layers.iter().filter_map(|l| if let FloatLayer::Lstm(l) = l { Some(l) } else { None }).collect();
    let denses: Vec<&FloatDense> =
        policy.layers.iter().filter_map(|l| if let FloatLayer::Dense(d) = l { Some(d) } else { None }).collect();
    let mut cur = "x".to_string();
    if let Some(e) = &policy.encoder {
        encoder_nodes(e, "x", &mut nodes, &mut inits);
        cur = "enc.out".into();
        if kind == Arch::Lstm {
            // Back to [S, N, F]: S and N from x's shape.
            inits.push(i64_tensor("enc.sn_start", &[0]));
            inits.push(i64_tensor("enc.sn_end", &[2]));
            inits.push(i64_tensor("enc.features", &[e.output_len() as i64]));
            nodes.push(node("Shape", "enc.shape", &["x"], &["enc.x_shape"], vec![]));
            nodes.push(node("Slice", "enc.sn", &["enc.x_shape", "enc.sn_start", "enc.sn_end"], &["enc.sn"], vec![]));
            nodes.push(node(
                "Concat",
                "enc.seq_shape",
                &["enc.sn", "enc.features"],
                &["enc.seq_shape"],
                vec![attr_int("axis", 0)],
            ));
            nodes.push(node("Reshape", "enc.reshape_seq", &["enc.out", "enc.seq_shape"], &["enc.seq"], vec![]));
            cur = "enc.seq".into();
        }
    }
    if kind == Arch::Lstm {
        let h = lstms[0].hidden;
        if lstms.iter().any(|l| l.hidden != h) {
            return Err(TrainError::Model("LSTM layers of different widths cannot share h0/c0".into()));
        }
        let layers = lstms.len();
        inputs.push(value_info("x", &[Dim::Sym("S"), Dim::Sym("N"), Dim::Fixed(policy.input_dim())]));
        inputs.push(value_info("h0", &[Dim::Fixed(layers), Dim::Sym("N"), Dim::Fixed(h)]));
        inputs.push(value_info("c0", &[Dim::Fixed(layers), Dim::Sym("N"), Dim::Fixed(h)]));
        inits.push(i64_tensor("axis0", &[0]));
        inits.push(i64_tensor("axis1", &[1]));
        let mut hn = Vec::new();
        let mut cn = Vec::new();
        for (k, l) in lstms.iter().enumerate() {
            let p = format!("lstm{k}");
            inits.push(i64_tensor(&format!("{p}.start"), &[k as i64]));
            inits.push(i64_tensor(&format!("{p}.end"), &[k as i64 + 1]));
            inits.push(f32_tensor(&format!("{p}.W"), &[1, 4 * h, l.inputs], &l.wx));
            inits.push(f32_tensor(&format!("{p}.R"), &[1, 4 * h, h], &l.wh));
            let mut b = l.b.clone();
            b.extend(std::iter::repeat_n(0.0, 4 * h));
            inits.push(f32_tensor(&format!("{p}.B"), &[1, 8 * h], &b));
            let (start, end) = (format!("{p}.start"), format!("{p}.end"));
            let (ih, ic) = (format!("{p}.h0"), format!("{p}.c0"));
            nodes.push(node("Slice", &format!("{p}.slice_h"), &["h0", &start, &end, "axis0"], &[&ih], vec![]));
            nodes.push(node("Slice", &format!("{p}.slice_c"), &["c0", &start, &end, "axis0"], &[&ic], vec![]));
            let (y, yh, yc) = (format!("{p}.Y"), format!("{p}.Y_h"), format!("{p}.Y_c"));
            nodes.push(node(
                "LSTM",
                &p,
                &[&cur, &format!("{p}.W"), &format!("{p}.R"), &format!("{p}.B"), "", &ih, &ic],
                &[&y, &yh, &yc],
                vec![attr_int("hidden_size", h as i64)],
            ));
            let out = format!("{p}.out");
            nodes.push(node("Squeeze", &format!("{p}.squeeze"), &[&y, "axis1"], &[&out], vec![]));
            cur = out;
            hn.push(yh);
            cn.push(yc);
        }
        let hn: Vec<&str> = hn.iter().map(|s| s.as_str()).collect();
        let cn: Vec<&str> = cn.iter().map(|s| s.as_str()).collect();
        nodes.push(node("Concat", "hn", &hn, &["hn"], vec![attr_int("axis", 0)]));
        nodes.push(node("Concat", "cn", &cn, &["cn"], vec![attr_int("axis", 0)]));
        outputs.push(value_info("y", &[Dim::Sym("S"), Dim::Sym("N"), Dim::Fixed(CONTROLS)]));
        outputs.push(value_info("hn", &[Dim::Fixed(layers), Dim::Sym("N"), Dim::Fixed(h)]));
        outputs.push(value_info("cn", &[Dim::Fixed(layers), Dim::Sym("N"), Dim::Fixed(h)]));
    } else {
        inputs.push(value_info("x", &[Dim::Sym("N"), Dim::Fixed(policy.input_dim() * kind.frames())]));
        outputs.push(value_info("y", &[Dim::Sym("N"), Dim::Fixed(CONTROLS)]));
    }
    for (i, d) in denses.iter().enumerate() {
        let p = format!("dense{i}");
        let (w, b) = (format!("{p}.weight"), format!("{p}.bias"));
        // ONNX MatMul wants [inputs, outputs]; the float reference is row-major [outputs][inputs].
        inits.push(f32_tensor(&w, &[d.inputs, d.outputs], &crate::net::transpose(&d.w, d.outputs, d.inputs)));
        inits.push(f32_tensor(&b, &[d.outputs], &d.b));
        let last = i + 1 == denses.len();
        let mm = format!("{p}.mm");
        let out = if last { "y".to_string() } else { format!("{p}.out") };
        nodes.push(node("MatMul", &mm, &[&cur, &w], &[&mm], vec![]));
        if d.relu {
            let pre = format!("{p}.pre");
            nodes.push(node("Add", &format!("{p}.add"), &[&mm, &b], &[&pre], vec![]));
            nodes.push(node("Relu", &format!("{p}.relu"), &[&pre], &[&out], vec![]));
        } else {
            nodes.push(node("Add", &format!("{p}.add"), &[&mm, &b], &[&out], vec![]));
        }
        cur = out;
    }
    let mut props = vec![
        pb::StringStringEntryProto { key: META_ARCH.into(), value: kind.to_string() },
        pb::StringStringEntryProto { key: META_INPUT_DIM.into(), value: policy.input_dim().to_string() },
        pb::StringStringEntryProto { key: META_INPUT.into(), value: policy.input.to_string() },
    ];
    if let Some(e) = &policy.encoder {
        props.push(pb::StringStringEntryProto { key: META_IMAGE.into(), value: format!("{}x{}", e.width, e.height) });
    }
    props.extend(meta.iter().map(|(k, v)| pb::StringStringEntryProto { key: k.clone(), value: v.clone() }));
    let graph = pb::GraphProto {
        node: nodes,
        name: format!("crossroom_{kind}"),
        initializer: inits,
        input: inputs,
        output: outputs,
        ..Default::default()
    };
    Ok(model_bytes(graph, props))
}

/// A model of `graph` at [`OPSET`] and [`IR_VERSION`], with `props` as its metadata.
fn model_bytes(graph: pb::GraphProto, props: Vec<pb::StringStringEntryProto>) -> Vec<u8> {
    pb::ModelProto {
        ir_version: IR_VERSION,
        opset_import: vec![pb::OperatorSetIdProto { domain: String::new(), version: OPSET }],
        producer_name: "crossroom".into(),
        producer_version: env!("CARGO_PKG_VERSION").into(),
        graph: Some(graph),
        metadata_props: props,
        ..Default::default()
    }
    .encode_to_vec()
}

/// The convolution encoder of an end-to-end policy alone, as ONNX: `x` `[N, 3·H·W]` (the
/// images as [`FloatEncoder::image_input`] makes them) → `features` `[N, F]`, the same nodes
/// as in [`export`]'s end-to-end graphs. A frozen encoder runs it on tract.
pub fn export_encoder(e: &FloatEncoder) -> Result<Vec<u8>, TrainError> {
    if e.convs.is_empty() || e.output_len() == 0 {
        return Err(TrainError::Model("the encoder has no convolution or no output".into()));
    }
    let (mut nodes, mut inits) = (Vec::new(), Vec::new());
    encoder_nodes(e, "x", &mut nodes, &mut inits);
    nodes.push(node("Identity", "enc.features", &["enc.out"], &["features"], vec![]));
    let graph = pb::GraphProto {
        node: nodes,
        name: "crossroom_encoder".into(),
        initializer: inits,
        input: vec![value_info("x", &[Dim::Sym("N"), Dim::Fixed(e.input_len())])],
        output: vec![value_info("features", &[Dim::Sym("N"), Dim::Fixed(e.output_len())])],
        ..Default::default()
    };
    Ok(model_bytes(graph, Vec::new()))
}

/// The metadata entries of an ONNX model.
pub fn metadata(bytes: &[u8]) -> Result<BTreeMap<String, String>, TrainError> {
    let model = pb::ModelProto::decode(bytes).map_err(|e| TrainError::Onnx(format!("not an ONNX model: {e}")))?;
    Ok(model.metadata_props.into_iter().map(|p| (p.key, p.value)).collect())
}

fn floats(t: &pb::TensorProto) -> Result<Vec<f32>, TrainError> {
    if t.data_type != FLOAT {
        return Err(TrainError::Onnx(format!("initializer `{}` is not float32", t.name)));
    }
    if !t.float_data.is_empty() {
        return Ok(t.float_data.clone());
    }
    if !t.raw_data.len().is_multiple_of(4) {
        return Err(TrainError::Onnx(format!("initializer `{}` has {} raw bytes", t.name, t.raw_data.len())));
    }
    Ok(t.raw_data.chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

/// Rebuild the float policy from an ONNX file written by [`export`].
pub fn import(bytes: &[u8]) -> Result<FloatPolicy, TrainError> {
    let model = pb::ModelProto::decode(bytes).map_err(|e| TrainError::Onnx(format!("not an ONNX model: {e}")))?;
    let meta: BTreeMap<_, _> = model.metadata_props.iter().map(|p| (p.key.as_str(), p.value.as_str())).collect();
    let kind: Arch = meta
        .get(META_ARCH)
        .ok_or_else(|| TrainError::Onnx(format!("not a crossroom policy: metadata `{META_ARCH}` missing")))?
        .parse()
        .map_err(|e| TrainError::Onnx(format!("metadata `{META_ARCH}`: {e}")))?;
    let input_dim: usize = meta
        .get(META_INPUT_DIM)
        .and_then(|v| v.parse().ok())
        .ok_or_else(|| TrainError::Onnx(format!("metadata `{META_INPUT_DIM}` missing or not a number")))?;
    let graph = model.graph.ok_or_else(|| TrainError::Onnx("model has no graph".into()))?;
    let inits: BTreeMap<&str, &pb::TensorProto> = graph.initializer.iter().map(|t| (t.name.as_str(), t)).collect();
    let get = |name: &str, dims: Option<&[usize]>| -> Result<(Vec<usize>, Vec<f32>), TrainError> {
        let t = inits.get(name).ok_or_else(|| TrainError::Onnx(format!("initializer `{name}` missing")))?;
        let shape: Vec<usize> = t
            .dims
            .iter()
            .map(|&d| usize::try_from(d).ok().filter(|&d| d <= MAX_DIM))
            .collect::<Option<_>>()
            .ok_or_else(|| TrainError::Onnx(format!("initializer `{name}` has dimensions {:?}", t.dims)))?;
        let v = floats(t)?;
        // Checked: a crafted file's dimensions must not wrap into a small product.
        let n = shape.iter().try_fold(1usize, |a, &d| a.checked_mul(d));
        if n != Some(v.len()) || dims.is_some_and(|d| d != shape.as_slice()) {
            return Err(TrainError::Onnx(format!("initializer `{name}` has shape {shape:?} and {} values", v.len())));
        }
        Ok((shape, v))
    };
    let encoder = match meta.get(META_IMAGE) {
        None => None,
        Some(v) => {
            let (w, h) = v
                .split_once('x')
                .and_then(|(w, h)| Some((w.parse::<usize>().ok()?, h.parse::<usize>().ok()?)))
                .ok_or_else(|| TrainError::Onnx(format!("metadata `{META_IMAGE}` is `{v}`, expected WxH")))?;
            let mut convs = Vec::new();
            let mut c = 0;
            while inits.contains_key(format!("conv{c}.weight").as_str()) {
                let (ws, w) = get(&format!("conv{c}.weight"), None)?;
                if ws.len() != 4 || ws[2] != ws[3] {
                    return Err(TrainError::Onnx(format!(
                        "`conv{c}.weight` has shape {ws:?}, expected [out, in, k, k]"
                    )));
                }
                let (_, b) = get(&format!("conv{c}.bias"), Some(&[ws[0]]))?;
                convs.push(FloatConv { in_channels: ws[1], out_channels: ws[0], kernel: ws[2], w, b });
                c += 1;
            }
            Some(FloatEncoder { width: w, height: h, convs })
        }
    };
    let mut layers = Vec::new();
    let mut k = 0;
    while inits.contains_key(format!("lstm{k}.W").as_str()) {
        let p = format!("lstm{k}");
        let (ws, wx) = get(&format!("{p}.W"), None)?;
        if ws.len() != 3 || ws[0] != 1 || ws[1] % 4 != 0 {
            return Err(TrainError::Onnx(format!("`{p}.W` has shape {ws:?}, expected [1, 4H, inputs]")));
        }
        let (h, inputs) = (ws[1] / 4, ws[2]);
        let (_, wh) = get(&format!("{p}.R"), Some(&[1, 4 * h, h]))?;
        let (_, b8) = get(&format!("{p}.B"), Some(&[1, 8 * h]))?;
        let b = (0..4 * h).map(|i| b8[i] + b8[4 * h + i]).collect();
        layers.push(FloatLayer::Lstm(FloatLstm { inputs, hidden: h, wx, wh, b }));
        k += 1;
    }
    let relus = graph.node.iter().filter(|n| n.op_type == "Relu" && n.name.starts_with("dense")).count();
    let mut i = 0;
    while inits.contains_key(format!("dense{i}.weight").as_str()) {
        let (ws, w) = get(&format!("dense{i}.weight"), None)?;
        if ws.len() != 2 {
            return Err(TrainError::Onnx(format!("`dense{i}.weight` has shape {ws:?}, expected [inputs, outputs]")));
        }
        let (_, b) = get(&format!("dense{i}.bias"), Some(&[ws[1]]))?;
        layers.push(FloatLayer::Dense(FloatDense {
            inputs: ws[0],
            outputs: ws[1],
            w: crate::net::transpose(&w, ws[0], ws[1]),
            b,
            relu: i < relus,
        }));
        i += 1;
    }
    if i == 0 || relus + 1 != i {
        return Err(TrainError::Onnx(format!(
            "expected a dense head with a ReLU between layers; found {i} dense layers and {relus} ReLUs"
        )));
    }
    let image = encoder.as_ref().map(|e| (e.width, e.height));
    let input = match meta.get(META_INPUT) {
        Some(v) => {
            let input: PolicyInput =
                v.parse().map_err(|e| TrainError::Onnx(format!("metadata `{META_INPUT}` is `{v}`: {e}")))?;
            if input.dim() != input_dim || input.image() != image {
                return Err(TrainError::Onnx(format!(
                    "metadata `{META_INPUT}` is {input} ({} values), but the network takes {input_dim}",
                    input.dim()
                )));
            }
            input
        }
        None => PolicyInput::legacy(input_dim, image),
    };
    let policy = FloatPolicy { arch: kind, input, encoder, layers };
    policy.validate().map_err(|e| TrainError::Onnx(format!("inconsistent network: {e}")))?;
    if (kind == Arch::Lstm) != (k > 0) {
        return Err(TrainError::Onnx(format!("a {kind} network with {k} LSTM layers")));
    }
    Ok(policy)
}
