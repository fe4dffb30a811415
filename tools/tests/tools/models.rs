//! Every shipped policy in `models/` replays its golden set: the int8 blob gives exactly
//! the recorded outputs, the ONNX file (on tract) gives them within [`FLOAT_TOL`], the blob
//! stays within [`INT8_VS_FLOAT_RMS`] of the float model, and the model card's checksums
//! match the files. The blob says what it takes, as its card does; the same blob in the old
//! layout (format 1 or 2) replays the same, and a schema 1 card still reads.

use std::path::{Path, PathBuf};

use crossroom_firmware::policy::blob::{VERSION, write::downgrade};
use crossroom_firmware::policy::{Policy, PolicyInput};
use crossroom_tools::card::{CARD_SCHEMA, ModelCard};
use crossroom_tools::dataset::sha256_hex;
use crossroom_tools::golden::GOLDEN_TENSORS;
use crossroom_tools::quantize::run_both;
use crossroom_train::{Sequence, SequenceSet};

/// Float replay tolerance (same tract, same machine class; summation order may differ
/// across CPUs' SIMD paths).
const FLOAT_TOL: f32 = 1e-4;
/// Bound on the RMS difference between the int8 and float outputs on the golden frames.
const INT8_VS_FLOAT_RMS: f64 = 0.05;

fn models() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models")
}

fn policies() -> Vec<PathBuf> {
    let mut v: Vec<PathBuf> = std::fs::read_dir(models())
        .expect("models/")
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| {
            p.extension().is_some_and(|e| e == "onnx")
                && p.file_name().is_some_and(|n| n.to_string_lossy().starts_with("policy_"))
        })
        .collect();
    v.sort();
    v
}

pub(crate) fn f32s(st: &safetensors::SafeTensors<'_>, name: &str) -> (Vec<usize>, Vec<f32>) {
    let t = st.tensor(name).unwrap_or_else(|e| panic!("golden tensor {name}: {e}"));
    (t.shape().to_vec(), t.data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect())
}

#[test]
fn the_shipped_policies_include_an_lstm_and_an_fc() {
    let names: Vec<String> =
        policies().iter().filter_map(|p| p.file_stem().map(|s| s.to_string_lossy().to_string())).collect();
    assert!(names.iter().any(|n| n == "policy_lstm"), "models/policy_lstm.onnx is missing: {names:?}");
    assert!(names.iter().any(|n| n == "policy_fc"), "models/policy_fc.onnx is missing: {names:?}");
}

#[test]
fn every_shipped_policy_replays_its_golden_set() {
    let list = policies();
    assert!(!list.is_empty(), "no policies in models/");
    for onnx in list {
        let name = onnx.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
        let q8 = onnx.with_extension("q8");
        let onnx_bytes = std::fs::read(&onnx).expect("onnx");
        let blob = std::fs::read(&q8).unwrap_or_else(|_| panic!("{name}: {} is missing", q8.display()));
        let policy = Policy::load(&blob).unwrap_or_else(|e| panic!("{name}: the blob does not load: {e}"));
        assert_eq!(policy.blob_version(), VERSION, "{name}: run `crossroom upgrade` on it");
        let dim = policy.input_dim();
        // The model card names both files by checksum and says what the policy takes.
        let card = ModelCard::load(&onnx.with_extension("json")).unwrap_or_else(|e| panic!("{e}"));
        assert_eq!(card.schema, CARD_SCHEMA, "{name}: the card's schema");
        assert_eq!(card.input(), policy.input(), "{name}: the card and the blob disagree on the input");
        assert!(
            matches!(policy.input(), PolicyInput::Features { features: 1280, .. } | PolicyInput::Rgb { .. }),
            "{name}: takes {}",
            policy.input()
        );
        let (o, q) = (card.onnx.as_ref().expect("onnx record"), card.int8.as_ref().expect("int8 record"));
        assert_eq!(o.sha256, sha256_hex(&onnx_bytes), "{name}: ONNX sha256");
        assert_eq!(q.sha256, sha256_hex(&blob), "{name}: blob sha256");
        // An ensemble (`crossroom ensemble`) has no run of its own: each member's card holds one.
        let losses = if card.ensemble.is_empty() {
            vec![card.metrics.val_loss]
        } else {
            card.ensemble.iter().map(|m| m.card.metrics.val_loss).collect()
        };
        assert!(losses.iter().all(Option::is_some), "{name}: the card has no validation loss");
        if let Some(set) = &card.chosen_on {
            crossroom_tools::rooms::room_list(set)
                .unwrap_or_else(|e| panic!("{name}: chosen_on names no room set: {e}"));
        }
        // The golden set.
        let g = models().join("testdata").join(format!("{name}.golden.safetensors"));
        let bytes = std::fs::read(&g).unwrap_or_else(|_| panic!("{name}: {} is missing", g.display()));
        let st = safetensors::SafeTensors::deserialize(&bytes).expect("golden parses");
        let (shape, x) = f32s(&st, GOLDEN_TENSORS[0]);
        let (_, float) = f32s(&st, GOLDEN_TENSORS[1]);
        let (_, int8) = f32s(&st, GOLDEN_TENSORS[2]);
        assert!(shape.len() == 2 && shape[1] == dim && shape[0] >= 8, "{name}: golden input shape {shape:?}");
        let set = SequenceSet {
            dim,
            seqs: vec![Sequence { x, y: vec![0.0; shape[0] * 6], source: 0, depth: Vec::new(), pose: Vec::new() }],
        };
        let (f, q) = run_both(&blob, &onnx_bytes, &set, 0).expect("replay");
        assert_eq!(q, int8, "{name}: the int8 policy's outputs changed");
        let old = downgrade(&blob).expect("the old layout");
        assert_eq!(run_both(&old, &onnx_bytes, &set, 0).expect("replay").1, int8, "{name}: the old layout replays");
        let diff = f.iter().zip(&float).map(|(a, b)| (a - b).abs()).fold(0.0f32, f32::max);
        assert!(diff <= FLOAT_TOL, "{name}: the float outputs changed by {diff}");
        let rms = (q.iter().zip(&f).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>() / q.len() as f64).sqrt();
        assert!(rms < INT8_VS_FLOAT_RMS, "{name}: int8 vs float RMS {rms}");
    }
}

#[test]
fn a_schema_1_card_reads_as_its_migrated_copy() {
    // The RC1 lstm's card as it was before schemas (kept in testdata; only the file names
    // changed when `policy_lstm` became `policy_rc1_lstm`).
    let old = ModelCard::load(&models().join("testdata/policy_rc1_lstm.card-schema1.json")).expect("schema 1 reads");
    let new = ModelCard::load(&models().join("policy_rc1_lstm.json")).expect("schema 2 reads");
    assert_eq!(old.schema, CARD_SCHEMA);
    assert_eq!(
        (old.architecture, old.training.as_ref().map(|t| &t.config)),
        (new.architecture, new.training.as_ref().map(|t| &t.config))
    );
    assert_eq!(old.metrics, new.metrics);
    // Only the blob's record moved on (format 3: new bytes, the same weights).
    assert_eq!(old.onnx, new.onnx);
}

#[test]
fn the_shipped_lstm_was_chosen_on_rc2_val_trained_on_no_reserved_room_and_scored_on_rc2_test100() {
    let card = ModelCard::load(&models().join("policy_lstm.json")).expect("the shipped lstm's card");
    assert_eq!(card.architecture.kind, crossroom_train::Arch::Lstm, "models/policy_lstm is an lstm");
    // Chosen on rc2-val (and, since session 37, rc2-val2 beside it): never on rc2-test100.
    let chosen =
        crossroom_tools::rooms::room_list(card.chosen_on.as_deref().expect("the card names where it was chosen"))
            .expect("chosen_on names rooms");
    let val = crossroom_tools::rooms::room_list("rc2-val").expect("rc2-val");
    assert!(val.iter().all(|r| chosen.contains(r)), "chosen on rc2-val: {:?}", card.chosen_on);
    let test = crossroom_tools::rooms::room_list("rc2-test100").expect("rc2-test100");
    assert!(!test.iter().any(|r| chosen.contains(r)), "never chosen on rc2-test100: {:?}", card.chosen_on);
    // Its own training run, or (an ensemble, `crossroom ensemble`) each member's.
    let trainings = card.trainings();
    assert!(!trainings.is_empty(), "the card records how it was trained");
    for training in trainings {
        let specs: Vec<_> = training.data.iter().filter_map(|d| d.spec.as_ref()).collect();
        let rooms: Vec<&str> = specs.iter().flat_map(|s| &s.rooms).map(String::as_str).collect();
        assert!(rooms.len() >= 800, "the card lists the RC2 rooms it trained on: {}", rooms.len());
        // Beside them RC1's own training flights (`set = "rc1"`, docs/specs/rc1-h8.toml), so
        // that one blob flies both sets (docs/results.md, session 32).
        let sets: Vec<&str> = specs.iter().filter_map(|s| s.set.as_deref()).collect();
        assert_eq!(sets, ["rc1"], "the card lists RC1's flights as a data set of its own");
        // The lstm head's data; the frozen encoder's own rooms are in its ancestors' cards
        // (`policy_rc2_e2e_fc`, RC2's training and DAgger rooms) and the lineage.
        crossroom_tools::rooms::refuse_held_out(rooms.iter().copied(), "train").expect("no reserved room trained on");
    }
    for key in [
        "rc2-val int8 in process",
        "rc2-test100 int8 full stack",
        "rc2-test100 float in process",
        "rc1 int8 in process",
    ] {
        assert!(card.metrics.flights.contains_key(key), "the card records `{key}`: {:?}", card.metrics.flights.keys());
    }
}
