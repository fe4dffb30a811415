//! The learning curve reads rooms and successes from model cards: the shipped RC2 fc's card
//! (130 expert rooms and two DAgger iterations of 30), a card whose flights are changed, and
//! the figure it draws.

use std::path::{Path, PathBuf};

use crossroom_tools::card::ModelCard;
use crossroom_tools::learning::{self, LearningError};

fn shipped() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/policy_rc2_e2e_fc.onnx")
}

#[test]
fn rooms_are_counted_once_across_expert_and_dagger_data() {
    let card = ModelCard::load(&learning::card_path(&shipped())).expect("card");
    // rc2's 5 training rooms, rc2:15–39, rc2:60–159 and the DAgger rooms rc2:160–219.
    assert_eq!(learning::training_rooms(&card), Some(190));
    // The same data set listed twice adds no rooms.
    let mut twice = card.clone();
    let t = twice.training.as_mut().expect("training");
    let again = t.data[1].clone();
    t.data.push(again);
    assert_eq!(learning::training_rooms(&twice), Some(190));
    assert_eq!(learning::series_of(&card), "fc end to end, recovery cameras");
    // Data flown with vertical exploration noise puts a policy on a line of its own.
    let mut vertical = card.clone();
    let spec = vertical.training.as_mut().expect("training").data[1].spec.as_mut().expect("spec");
    spec.vertical_noise = Some(crossroom_sitl::expert::NoiseParams { theta: 0.5, std: 0.15 });
    assert_eq!(learning::series_of(&vertical), "fc end to end, recovery cameras, vertical noise");
    let spec = vertical.training.as_mut().expect("training").data[0].spec.as_mut().expect("spec");
    spec.yaw_rate_noise = Some(crossroom_sitl::expert::NoiseParams { theta: 0.5, std: 0.2 });
    assert_eq!(learning::series_of(&vertical), "fc end to end, recovery cameras, vertical noise, yaw noise");
    // So does the squared error in place of the paper's norm (the same data, another policy).
    vertical.training.as_mut().expect("training").config.loss = crossroom_train::ControlLoss::Squared;
    assert_eq!(
        learning::series_of(&vertical),
        "fc end to end, recovery cameras, vertical noise, yaw noise, squared error"
    );
    // An ensemble (`crossroom ensemble`) has no run of its own: its rooms are its members'
    // together, its line theirs with the members counted.
    let member = |card: &ModelCard| crossroom_tools::card::EnsembleMember {
        file: "m.onnx".into(),
        sha256: String::new(),
        card: Box::new(card.clone()),
    };
    let mut mean = ModelCard::new(card.architecture);
    assert_eq!(learning::training_rooms(&mean), None, "no members, no training");
    let mut fewer = card.clone();
    fewer.training.as_mut().expect("training").data.truncate(1);
    mean.ensemble = vec![member(&fewer), member(&card)];
    mean.recovery_cameras = true;
    assert_eq!(learning::training_rooms(&mean), Some(190));
    assert_eq!(mean.trainings().len(), 2);
    assert_eq!(learning::series_of(&mean), "fc end to end, recovery cameras, mean of 2");
}

#[test]
fn int8_in_process_flights_are_preferred_and_bad_records_refused() {
    let card = ModelCard::load(&learning::card_path(&shipped())).expect("card");
    let (key, c, n) = learning::success_on(&card, "rc2-unknown", "m").expect("parses").expect("flown");
    assert_eq!((key.as_str(), c, n), ("rc2-unknown int8 in process", 3, 4));
    // A set that is a prefix of another's name is not confused with it.
    assert!(learning::success_on(&card, "rc2", "m").expect("parses").is_none());

    // Without in-process int8 flights, the full stack's come before float ones.
    let mut no_in_process = card.clone();
    no_in_process.metrics.flights.retain(|k, _| k != "rc2-unknown int8 in process");
    no_in_process.metrics.flights.get_mut("rc2-unknown float in process").expect("record").success = "1/4".into();
    let (key, c, n) = learning::success_on(&no_in_process, "rc2-unknown", "m").expect("parses").expect("flown");
    assert_eq!((key.as_str(), c, n), ("rc2-unknown int8 full stack", 3, 4));
    no_in_process.metrics.flights.retain(|k, _| k.starts_with("rc2-unknown float"));
    let (key, c, _) = learning::success_on(&no_in_process, "rc2-unknown", "m").expect("parses").expect("flown");
    assert_eq!((key.as_str(), c), ("rc2-unknown float in process", 1));

    let mut bad = card.clone();
    bad.metrics.flights.get_mut("rc2-unknown int8 in process").expect("record").success = "5/4".into();
    let e = learning::success_on(&bad, "rc2-unknown", "m").expect_err("more crossed than flown");
    assert!(matches!(e, LearningError::BadSuccess { .. }), "{e}");
}

#[test]
fn the_curve_is_drawn_from_cards_and_unflown_sets_are_named() {
    let dir = tempfile::tempdir().expect("tempdir");
    let out = dir.path().join("curve.png");
    let points = learning::points(&[shipped()], "rc2-unknown").expect("points");
    assert_eq!(points.len(), 1);
    assert_eq!((points[0].rooms, points[0].crossed, points[0].flown), (190, 3, 4));
    learning::plot(&points, "rc2-unknown", &out).expect("plot");
    let png = std::fs::read(&out).expect("written");
    assert_eq!(&png[..8], b"\x89PNG\r\n\x1a\n");
    assert!(learning::table(&points).contains("| 190 | 3/4 | rc2-unknown int8 in process |"));

    let e = learning::points(&[shipped()], "rc2-test100").expect_err("never flown there by this card");
    assert!(e.to_string().contains("no `rc2-test100` flights"), "{e}");
    assert!(matches!(learning::points(&[], "rc2-val"), Err(LearningError::Empty)));
}
