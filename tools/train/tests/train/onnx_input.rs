//! ONNX import takes hostile files: initializers whose dimensions are negative, huge, zero or
//! multiply past `usize` (a crafted file once wrapped a product and made `crossroom export`
//! index out of bounds), and random corruptions of a real export, are refused with an error
//! and never panic; an untouched export still imports.

use std::collections::BTreeMap;

use burn::tensor::Device;
use crossroom_firmware::policy::PolicyInput;
use crossroom_train::net::{Arch, ControlNet, NetConfig};
use crossroom_train::onnx;
use proptest::prelude::*;
use prost::Message;
use tract_onnx::pb;

fn export(kind: Arch) -> Vec<u8> {
    let cfg = NetConfig { kind, input: PolicyInput::Features { strips: 1, features: 8 }, hidden: 4, layers: 2 };
    onnx::export(&ControlNet::init(&cfg, 1, &Device::flex()).to_float(&cfg), &BTreeMap::new()).expect("export")
}

/// `bytes` with initializer `name`'s dimensions replaced by `dims`.
fn with_dims(bytes: &[u8], name: &str, dims: &[i64]) -> Vec<u8> {
    let mut m = pb::ModelProto::decode(bytes).expect("decode");
    let g = m.graph.as_mut().expect("graph");
    let t = g.initializer.iter_mut().find(|t| t.name == name).expect("initializer");
    t.dims = dims.to_vec();
    m.encode_to_vec()
}

#[test]
fn initializers_with_hostile_dimensions_are_refused() {
    for kind in [Arch::Fc, Arch::Lstm] {
        let good = export(kind);
        assert!(onnx::import(&good).is_ok(), "{kind}: the untouched export imports");
        let name = if kind == Arch::Lstm { "lstm0.W" } else { "dense0.weight" };
        for dims in [
            vec![-1, 32],
            vec![1 << 40, 1 << 40],
            vec![i64::MAX, 2, 2],
            // (2^62 + 8) × 4 wraps to 32 in 64 bits: the dense layer's 8 × 4 values, so an
            // unchecked product matches and the import indexes 2^62 rows.
            vec![(1 << 62) + 8, 4],
            vec![1 << 62, 4],
            vec![0, 4],
            vec![8],
        ] {
            let bad = with_dims(&good, name, &dims);
            let e = onnx::import(&bad).expect_err(&format!("{kind}: {name} with dims {dims:?}"));
            assert!(e.to_string().contains("onnx"), "{e}");
        }
    }
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 200, ..ProptestConfig::default() })]

    #[test]
    fn corrupted_exports_never_panic(kind in prop_oneof![Just(Arch::Fc), Just(Arch::Lstm)], flips in proptest::collection::vec((any::<usize>(), any::<u8>()), 1..16), cut in any::<usize>()) {
        let mut bytes = export(kind);
        for (at, v) in flips {
            let i = at % bytes.len();
            bytes[i] ^= v | 1;
        }
        bytes.truncate(bytes.len() - cut % bytes.len().min(64));
        // Ok or a clear error; a panic fails the test.
        let _ = onnx::import(&bytes);
    }
}
