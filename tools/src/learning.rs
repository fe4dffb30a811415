//! Learning curves: the success of policies on a named room set (e.g. `rc2-val`) against
//! the number of distinct rooms each trained on (expert and DAgger rooms alike), read from
//! their model cards. The numbers come only from what `train` and `eval --update-card`
//! recorded, so a figure cannot show a flight that was not flown.

use std::collections::BTreeSet;
use std::path::{Path, PathBuf};

use crossroom_firmware::policy::PolicyInput;
use crossroom_sitl::plot::{Series, plot_points};

use crate::card::{CardError, FlightRecord, ModelCard};
use crate::record::DatasetSpec;
use crate::train::PALETTE;

/// Why a learning curve could not be drawn.
#[derive(Debug, thiserror::Error)]
pub enum LearningError {
    /// A card could not be read.
    #[error(transparent)]
    Card(#[from] CardError),
    /// A card has no training record, so its rooms are unknown.
    #[error("{model}: its card records no training run, so the rooms it trained on are unknown")]
    NoTraining {
        /// The model.
        model: String,
    },
    /// A card has no flights on the room set.
    #[error("{model}: no `{rooms}` flights in its card (fly them with `crossroom eval --rooms {rooms} --update-card`)")]
    NotFlown {
        /// The model.
        model: String,
        /// The room set.
        rooms: String,
    },
    /// A success field that is not `CROSSED/FLOWN`.
    #[error("{model}: success `{value}` of `{key}` is not CROSSED/FLOWN")]
    BadSuccess {
        /// The model.
        model: String,
        /// The flight record's key.
        key: String,
        /// Its success field.
        value: String,
    },
    /// No models given.
    #[error("a learning curve needs at least one model")]
    Empty,
    /// Writing the figure.
    #[error("writing {path}: {source}")]
    Plot {
        /// The PNG.
        path: String,
        /// Why.
        source: std::io::Error,
    },
}

/// One policy on the curve.
#[derive(Debug, Clone, PartialEq)]
pub struct CurvePoint {
    /// The model file.
    pub model: PathBuf,
    /// Which line it belongs to (its architecture, see [`series_of`]).
    pub series: String,
    /// Distinct rooms it trained on.
    pub rooms: usize,
    /// Rooms crossed.
    pub crossed: usize,
    /// Rooms flown.
    pub flown: usize,
    /// Which flights were used (the flight record's key).
    pub flights: String,
}

/// The card of `model`: `NAME.json` beside `NAME.onnx`/`NAME.q8`, or `model.json` in a
/// training run's directory.
pub fn card_path(model: &Path) -> PathBuf {
    if model.is_dir() { model.join("model.json") } else { ModelCard::path_of(model) }
}

/// Distinct rooms in the card's training data (each data set's spec expanded as `record`
/// plans it; an ensemble's, over its members); `None` without a training record.
pub fn training_rooms(card: &ModelCard) -> Option<usize> {
    let trainings = card.trainings();
    if trainings.is_empty() {
        return None;
    }
    let mut rooms = BTreeSet::new();
    for d in trainings.iter().flat_map(|t| &t.data) {
        let Some(spec) = &d.spec else { continue };
        match crate::record::plan(spec) {
            Ok(jobs) => rooms.extend(jobs.into_iter().map(|j| j.room)),
            // Specs `record` would not plan (new looks of other flights): their listed rooms.
            Err(_) => rooms.extend(spec.rooms.iter().cloned()),
        }
    }
    Some(rooms.len())
}

/// The line a card's policy belongs to: its network, what it sees and whether its data
/// was flown with vertical or yaw exploration noise, and the control loss it descended.
pub fn series_of(card: &ModelCard) -> String {
    let a = &card.architecture;
    // An ensemble's members share one recipe (`crossroom ensemble` merges one shape): the
    // first member's run names it.
    let training = card.trainings().first().copied();
    let frozen = training.is_some_and(|t| t.frozen_encoder.is_some());
    let what = match a.input {
        PolicyInput::Rgb { .. } if frozen => "head on a frozen end-to-end encoder".to_string(),
        PolicyInput::Rgb { .. } => "end to end".to_string(),
        other => format!("on {other}"),
    };
    let recovery = if card.recovery_cameras { ", recovery cameras" } else { "" };
    // Data flown with exploration noise is another line: other training states.
    let explored = |which: fn(&DatasetSpec) -> bool| {
        training.is_some_and(|t| t.data.iter().any(|d| d.spec.as_ref().is_some_and(which)))
    };
    let vertical = if explored(|s| s.vertical_noise.is_some()) { ", vertical noise" } else { "" };
    let yaw = if explored(|s| s.yaw_rate_noise.is_some()) { ", yaw noise" } else { "" };
    // The squared error learns the labels' mean, the paper's norm their median: other
    // policies from the same data.
    let squared = if training.is_some_and(|t| !t.config.loss.is_norm()) { ", squared error" } else { "" };
    let members = match card.ensemble.len() {
        0 => String::new(),
        m => format!(", mean of {m}"),
    };
    format!("{} {what}{recovery}{vertical}{yaw}{squared}{members}", a.kind)
}

/// The card's flights on `rooms`, preferring int8 in process, then int8 through the full
/// stack, then float: `(key, crossed, flown)`.
pub fn success_on(card: &ModelCard, rooms: &str, model: &str) -> Result<Option<(String, usize, usize)>, LearningError> {
    let flights: Vec<(&String, &FlightRecord)> =
        card.metrics.flights.iter().filter(|(k, _)| k.split(' ').next() == Some(rooms)).collect();
    let rank = |k: &str| {
        let rest = &k[rooms.len()..];
        if rest.starts_with(" int8 in process") {
            0
        } else if rest.starts_with(" int8 full stack") {
            1
        } else {
            2
        }
    };
    let Some((key, f)) = flights.into_iter().min_by_key(|(k, _)| (rank(k), k.len())) else { return Ok(None) };
    let bad = || LearningError::BadSuccess { model: model.into(), key: key.clone(), value: f.success.clone() };
    let (c, n) = f.success.split_once('/').ok_or_else(bad)?;
    let (c, n) = (c.trim().parse::<usize>().map_err(|_| bad())?, n.trim().parse::<usize>().map_err(|_| bad())?);
    if n == 0 || c > n {
        return Err(bad());
    }
    Ok(Some((key.clone(), c, n)))
}

/// Every model's point on the curve of `rooms`.
pub fn points(models: &[PathBuf], rooms: &str) -> Result<Vec<CurvePoint>, LearningError> {
    if models.is_empty() {
        return Err(LearningError::Empty);
    }
    models
        .iter()
        .map(|m| {
            let name = m.display().to_string();
            let card = ModelCard::load(&card_path(m))?;
            let trained = training_rooms(&card).ok_or_else(|| LearningError::NoTraining { model: name.clone() })?;
            let (flights, crossed, flown) = success_on(&card, rooms, &name)?
                .ok_or_else(|| LearningError::NotFlown { model: name.clone(), rooms: rooms.into() })?;
            Ok(CurvePoint { model: m.clone(), series: series_of(&card), rooms: trained, crossed, flown, flights })
        })
        .collect()
}

/// Draw the points as one line per series (sorted by rooms), success in percent against
/// training rooms. Written atomically.
pub fn plot(points: &[CurvePoint], rooms: &str, out: &Path) -> Result<(), LearningError> {
    let mut names: Vec<&str> = Vec::new();
    for p in points {
        if !names.contains(&p.series.as_str()) {
            names.push(&p.series);
        }
    }
    let series: Vec<Series> = names
        .iter()
        .enumerate()
        .map(|(k, name)| {
            let mut pts: Vec<(f32, f32)> = points
                .iter()
                .filter(|p| p.series == *name)
                .map(|p| (p.rooms as f32, 100.0 * p.crossed as f32 / p.flown as f32))
                .collect();
            pts.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
            (name.to_string(), PALETTE[k % PALETTE.len()], pts)
        })
        .collect();
    let title = format!("{rooms}: rooms crossed against rooms trained on");
    plot_points(&title, "rooms trained on (expert and DAgger)", &format!("{rooms} crossed (%)"), &series, 100.0, out)
        .map_err(|source| LearningError::Plot { path: out.display().to_string(), source })
}

/// The points as a markdown table.
pub fn table(points: &[CurvePoint]) -> String {
    let mut s = String::from("| model | series | rooms trained on | crossed | flights |\n|---|---|---|---|---|\n");
    for p in points {
        s += &format!(
            "| `{}` | {} | {} | {}/{} | {} |\n",
            p.model.display(),
            p.series,
            p.rooms,
            p.crossed,
            p.flown,
            p.flights
        );
    }
    s
}
