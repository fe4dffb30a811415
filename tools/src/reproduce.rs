//! `crossroom reproduce`: the paper's experiments, from recording to markdown tables and
//! figures — Table 1 (RC1: the fc, depth and LSTM rows, the window sweep, the end-to-end fc)
//! and Table 2 (RC2: known and unknown rooms, with and without recovery cameras, and
//! DAgger). Resumable: data sets, trained runs and DAgger iterations that exist are kept.

use std::fmt;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use crossroom_sitl::expert::ExpertParams;
use crossroom_sitl::plot::plot_lines;
use crossroom_sitl::room::Start;
use crossroom_train::Scheme;
use crossroom_train::net::Arch;

use crate::card::ModelCard;
use crate::dagger::{DaggerOptions, Prep, dagger, ensure_looks, looks_seed};
use crate::eval::{FlightEval, Summary, eval_rooms_cached, plot_flights};
use crate::record::{DatasetSpec, record};
use crate::rooms::room_list;
use crate::sequences::InputKind;
use crate::train::{Preset, TrainOptions, TrainSettings, train, validation_curve};

/// Most epochs of the f-bptt lstm (whole trajectories of ~875 frames: about 80 s an epoch
/// here).
pub const FBPTT_EPOCHS: usize = 12;
/// Looks per trajectory of the appearance-augmented Table 2 rows.
pub const RC2_LOOKS: usize = 3;
/// Frame stride of the end-to-end fc.
pub const E2E_FRAME_STRIDE: usize = 8;
/// Most epochs of the end-to-end fc: what a 2-core CPU trains in about 20 minutes (the
/// paper: 6.5 h on a GPU).
pub const E2E_EPOCHS: usize = 8;
/// Image augmentation factor of the augmented end-to-end fc (the paper's 8).
pub const E2E_AUGMENT: usize = 8;
/// Most epochs of the augmented end-to-end fc: each is eight plain epochs' worth of steps,
/// about 20 minutes here (2 epochs fly 8/18, 4 fly 16/18).
pub const E2E_AUGMENTED_EPOCHS: usize = 4;

/// Which of the paper's tables.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Table {
    /// RC1.
    One,
    /// RC2.
    Two,
}

impl std::str::FromStr for Table {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        match s {
            "1" => Ok(Table::One),
            "2" => Ok(Table::Two),
            _ => Err(format!("`{s}`: the paper's tables are 1 (RC1) and 2 (RC2)")),
        }
    }
}

/// What `crossroom reproduce` does.
#[derive(Debug, Clone)]
pub struct ReproduceOptions {
    /// Which table.
    pub table: Table,
    /// Where data sets, runs, tables and figures go (resumable).
    pub out: PathBuf,
    /// Most epochs per training (None: the preset's, 30 or 100; the runs stop early on a
    /// flat validation loss).
    pub epochs: Option<usize>,
    /// Seed of the recorded data and, unless `seeds` says otherwise, of the training (0).
    pub seed: u64,
    /// Training seeds: every row is trained and flown once for each (default: `seed`);
    /// with more than one, the table gives each seed's success and the mean ± spread.
    pub seeds: Vec<u64>,
    /// The optimisation settings of every training (crossroom's).
    pub preset: Preset,
    /// Backbone ONNX.
    pub backbone: PathBuf,
    /// The data set recorded (default: the table's, `rc1` or `rc2`).
    pub data: Option<DatasetSpec>,
    /// Only the rows of these names (default: all).
    pub only: Vec<String>,
    /// The rooms flown (default: the table's: `rc1`; `rc2-known` and `rc2-unknown`).
    pub rooms: Option<[String; 2]>,
    /// Only train this row with this seed (recording and preparing its data set if they are
    /// not there) and fly it, keeping its flights for the table, which it does not write:
    /// one task of a Slurm chain's train array.
    pub train_one: Option<(String, u64)>,
}

impl ReproduceOptions {
    /// All of `table` into `out`, at most 30 epochs a training, seed 0.
    pub fn new(table: Table, out: PathBuf, backbone: PathBuf) -> Self {
        ReproduceOptions {
            table,
            out,
            epochs: None,
            seed: 0,
            seeds: Vec::new(),
            preset: Preset::Crossroom,
            backbone,
            data: None,
            only: Vec::new(),
            rooms: None,
            train_one: None,
        }
    }

    /// The training seeds.
    pub fn training_seeds(&self) -> Vec<u64> {
        if self.seeds.is_empty() { vec![self.seed] } else { self.seeds.clone() }
    }

    /// The settings of row `v` trained with seed `seed`.
    fn settings_of(&self, v: &Variant, seed: u64, val_fraction: f64) -> TrainSettings {
        let s = v.settings.with_preset(self.preset);
        let most = self.epochs.unwrap_or(s.epochs);
        let epochs = v.epochs.map_or(most, |e| e.min(most));
        TrainSettings { epochs, val_fraction, seed, ..s }
    }

    /// Row `v`'s run directory for `seed`: its name, then `-paper` under the paper preset
    /// and `-seedN` for seeds other than 0 (so runs of other settings never resume each
    /// other).
    fn run_dir(&self, v: &Variant, seed: u64) -> PathBuf {
        self.out.join(self.run_name(&v.name, seed))
    }

    /// `name` with the preset's and the seed's suffixes (see [`Self::run_dir`]). (A run made
    /// before seeds had suffixes, with `--seed N`, sits under the bare name: move it to
    /// `NAME-seedN` to keep it.)
    fn run_name(&self, name: &str, seed: u64) -> String {
        let mut name = name.to_string();
        if self.preset != Preset::Crossroom {
            name += &format!("-{}", self.preset);
        }
        if seed != 0 {
            name += &format!("-seed{seed}");
        }
        name
    }
}

/// One trained row of a table.
#[derive(Debug, Clone)]
pub struct Variant {
    /// Its name (the run's directory).
    pub name: String,
    /// The network's settings.
    pub settings: TrainSettings,
    /// The paper's number for it.
    pub paper: &'static str,
    /// Appearance augmentation: also train on the flights under this many new looks (0).
    pub looks: usize,
    /// Its own epoch budget, where it is not the run's (the costly rows); the run's is the
    /// most either way.
    pub epochs: Option<usize>,
}

fn variant(name: &str, net: Arch, scheme: Scheme, window: usize, input: InputKind, paper: &'static str) -> Variant {
    Variant {
        name: name.into(),
        settings: TrainSettings { net, scheme, window, input, ..TrainSettings::DEFAULT },
        paper,
        looks: 0,
        epochs: None,
    }
}

/// The rows of Table 1, in the paper's order.
pub fn table1_variants() -> Vec<Variant> {
    use Arch::{Fc, Lstm};
    use InputKind::{Depth, Features, Rgb};
    use Scheme::{FBptt, STbptt, WwTbptt};
    let with = |mut v: Variant, f: &dyn Fn(&mut TrainSettings)| {
        f(&mut v.settings);
        v
    };
    vec![
        variant("fc-features", Fc, WwTbptt, 20, Features, "inception FC 18/18"),
        variant("fc-depth", Fc, WwTbptt, 20, Depth, "depth FC 2/18"),
        variant("lstm-depth-ww20", Lstm, WwTbptt, 20, Depth, "depth LSTM 3/18"),
        Variant { epochs: Some(FBPTT_EPOCHS), ..variant("lstm-fbptt", Lstm, FBptt, 20, Features, "LSTM F-BPTT 0/18") },
        variant("lstm-stbptt20", Lstm, STbptt, 20, Features, "LSTM S-TBPTT 18/18"),
        variant("lstm-ww5", Lstm, WwTbptt, 5, Features, "w=5 18/18"),
        variant("lstm-ww10", Lstm, WwTbptt, 10, Features, "w=10 17/18"),
        variant("lstm-ww20", Lstm, WwTbptt, 20, Features, "WW-TBPTT w=20 18/18"),
        variant("lstm-ww40", Lstm, WwTbptt, 40, Features, "w=40 18/18"),
        Variant {
            epochs: Some(E2E_EPOCHS),
            ..with(variant("e2e-fc", Fc, WwTbptt, 20, Rgb, "end FC 4/18"), &|s| s.frame_stride = E2E_FRAME_STRIDE)
        },
        // The same frames, each seen 8 times an epoch (mirrored and photometric changes).
        Variant {
            epochs: Some(E2E_AUGMENTED_EPOCHS),
            ..with(variant("e2e-fc-augmented", Fc, WwTbptt, 20, Rgb, "end FC augmented 12/18"), &|s| {
                s.frame_stride = E2E_FRAME_STRIDE;
                s.augment = E2E_AUGMENT;
            })
        },
    ]
}

/// The rows of Table 2 before DAgger: without and with recovery cameras, and (not in the
/// paper) with new looks.
pub fn table2_variants() -> Vec<Variant> {
    use Arch::{Fc, Fc5, Lstm};
    use Scheme::{STbptt, WwTbptt};
    let rows: [(&str, Arch, Scheme, [&'static str; 2]); 4] = [
        ("fc", Fc, WwTbptt, ["FC 1/5 (0/4)", "FC with recovery 3/5 (1/4)"]),
        ("fc5", Fc5, WwTbptt, ["5-FC 1/5 (0/4)", "5-FC with recovery 2/5 (0/4)"]),
        ("lstm-stbptt", Lstm, STbptt, ["S-TBPTT 2/5 (0/4)", "S-TBPTT with recovery 2/5 (2/4)"]),
        ("lstm-ww", Lstm, WwTbptt, ["WW-TBPTT 2/5 (0/4)", "WW-TBPTT with recovery 2/5 (1/4)"]),
    ];
    let mut v = Vec::new();
    for recovery in [false, true] {
        let r = if recovery { "-recovery" } else { "" };
        for (name, net, scheme, paper) in rows {
            let mut x = variant(&format!("{name}{r}"), net, scheme, 20, InputKind::Features, paper[recovery as usize]);
            x.settings.recovery = recovery;
            v.push(x);
        }
    }
    for (name, net) in [("fc-recovery", Fc), ("lstm-ww-recovery", Lstm)] {
        let mut x =
            variant(&format!("{name}-looks{RC2_LOOKS}"), net, WwTbptt, 20, InputKind::Features, "— (not in the paper)");
        x.settings.recovery = true;
        x.looks = RC2_LOOKS;
        v.push(x);
    }
    v
}

/// A finished table.
#[derive(Debug, Clone)]
pub struct Reproduced {
    /// `table1.md` or `table2.md`.
    pub path: PathBuf,
    /// Its markdown.
    pub markdown: String,
}

impl fmt::Display for Reproduced {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.markdown.trim_end())
    }
}

/// Record `spec` into `dir` and prepare it (features; with `prep`'s recovery cameras), unless
/// done.
fn ensure_data(spec: &DatasetSpec, dir: &Path, prep: &Prep) -> Result<()> {
    if !dir.join("manifest.json").exists() {
        eprintln!("recording into {}", dir.display());
        record(spec, dir, crate::progress::all_cores(), &|_, _| {})?;
    }
    if !prep.done(dir) {
        eprintln!("featurising {}", dir.display());
        prep.run(dir)?;
    }
    Ok(())
}

/// Train a row (kept when its model exists); returns the model and its validation loss.
fn train_variant(
    v: &Variant,
    data: &Path,
    o: &ReproduceOptions,
    val_fraction: f64,
    seed: u64,
) -> Result<(PathBuf, f64)> {
    let run = o.run_dir(v, seed);
    let model = run.join("model.onnx");
    if !model.exists() {
        let mut dirs = vec![data.to_path_buf()];
        if v.looks > 0 {
            let name = format!("{}-looks{}", data.file_name().and_then(|n| n.to_str()).unwrap_or("data"), v.looks);
            let prep = Prep { input: InputKind::Features, backbone: &o.backbone, recovery: v.settings.recovery };
            dirs.push(ensure_looks(data, &o.out.join(name), v.looks, looks_seed(o.seed, 0), &prep)?);
        }
        let settings = o.settings_of(v, seed, val_fraction);
        train(&TrainOptions { data: dirs, out: run.clone(), init: None, resume: true, encoder: None, settings })?;
    }
    let card = ModelCard::load(&ModelCard::path_of(&model))?;
    Ok((model, card.metrics.val_loss.unwrap_or(f64::NAN)))
}

/// The rows of `o.table` that `o.only` selects (all without it); an unknown name is an error
/// listing the table's rows.
pub fn selected(o: &ReproduceOptions, all: Vec<Variant>) -> Result<Vec<Variant>> {
    if o.only.is_empty() {
        return Ok(all);
    }
    for name in &o.only {
        if !all.iter().any(|v| &v.name == name) {
            let names: Vec<&str> = all.iter().map(|v| v.name.as_str()).collect();
            bail!("--only {name}: no such row (the table's rows: {})", names.join(", "));
        }
    }
    Ok(all.into_iter().filter(|v| o.only.contains(&v.name)).collect())
}

/// `ROW:SEED` (`crossroom reproduce --train`), e.g. `lstm-ww20:0`.
pub fn parse_row_seed(s: &str) -> Result<(String, u64), String> {
    match s.rsplit_once(':').map(|(n, k)| (n, k.parse::<u64>())) {
        Some((n, Ok(k))) if !n.is_empty() => Ok((n.to_string(), k)),
        _ => Err(format!("`{s}`: expected ROW:SEED, e.g. lstm-ww20:0")),
    }
}

/// The data set directory of `table` in `out` (`data-rc1`, `data-rc2`).
pub fn data_dir(table: Table, out: &Path) -> PathBuf {
    out.join(match table {
        Table::One => "data-rc1",
        Table::Two => "data-rc2",
    })
}

/// `crossroom reproduce`.
pub fn reproduce(o: &ReproduceOptions) -> Result<Reproduced> {
    std::fs::create_dir_all(&o.out).with_context(|| format!("creating {}", o.out.display()))?;
    if let Some((name, seed)) = &o.train_one {
        return train_one(o, name, *seed);
    }
    match o.table {
        Table::One => table1(o),
        Table::Two => table2(o),
    }
}

/// The room sets a table flies every row in: RC1's 18 rooms; RC2's known and unknown.
fn table_rooms(o: &ReproduceOptions) -> Vec<String> {
    match (o.table, &o.rooms) {
        (Table::One, r) => vec![r.as_ref().map_or("rc1".to_string(), |r| r[0].clone())],
        (Table::Two, Some(r)) => r.to_vec(),
        (Table::Two, None) => vec!["rc2-known".into(), "rc2-unknown".into()],
    }
}

/// `--train NAME:SEED`: one row's training, its data set prepared first when missing.
fn train_one(o: &ReproduceOptions, name: &str, seed: u64) -> Result<Reproduced> {
    let all = match o.table {
        Table::One => table1_variants(),
        Table::Two => table2_variants(),
    };
    let Some(v) = all.iter().find(|v| v.name == name) else {
        let names: Vec<&str> = all.iter().map(|v| v.name.as_str()).collect();
        bail!("--train {name}:{seed}: no such row (the table's rows: {})", names.join(", "))
    };
    let data = data_dir(o.table, &o.out);
    let (set, val_fraction) = if o.table == Table::One { ("rc1", 0.1) } else { ("rc2", 0.0) };
    let spec = o.data.clone().unwrap_or_else(|| DatasetSpec::set(set, o.seed));
    let input = if v.settings.input == InputKind::Rgb { InputKind::Rgb } else { InputKind::Features };
    let recovery = o.table == Table::Two;
    ensure_data(&spec, &data, &Prep { input, backbone: &o.backbone, recovery })?;
    let (model, val) = train_variant(v, &data, o, val_fraction, seed)?;
    // Fly the row's rooms now and keep the flights: the table's job reads them back.
    let sets = table_rooms(o);
    let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
    let flown = eval_rooms_cached(&o.run_dir(v, seed), &model, &sets, &o.backbone, &ExpertParams::default())?;
    let crossed: Vec<String> = flown.iter().map(|f| Summary::of(f).success()).collect();
    let markdown = format!(
        "{name} seed {seed}: validation loss {val:.4}, {} crossed → {}\n",
        crossed.join(" and "),
        model.display()
    );
    Ok(Reproduced { path: model, markdown })
}

fn table1(o: &ReproduceOptions) -> Result<Reproduced> {
    let t0 = Instant::now();
    let variants = selected(o, table1_variants())?;
    let rooms = o.rooms.as_ref().map_or("rc1", |r| r[0].as_str());
    let data = data_dir(Table::One, &o.out);
    let spec = o.data.clone().unwrap_or_else(|| DatasetSpec::set("rc1", o.seed));
    let needs = |k: InputKind| variants.iter().any(|v| v.settings.input == k);
    if needs(InputKind::Features) || needs(InputKind::Depth) {
        ensure_data(&spec, &data, &Prep { input: InputKind::Features, backbone: &o.backbone, recovery: false })?;
    }
    if needs(InputKind::Rgb) {
        // The end-to-end networks' 128 × 72 RGB images.
        ensure_data(&spec, &data, &Prep { input: InputKind::Rgb, backbone: &o.backbone, recovery: false })?;
    }
    let path = o.out.join("table1.md");
    let mut md = format!(
        "# Table 1 — RC1, {rooms} from x = 0, z = 1.5 (float ONNX in process)\n\n| network | validation loss | success | imitation loss | max y | paper |\n|---|---|---|---|---|---|\n"
    );
    let seeds = o.training_seeds();
    if seeds.len() > 1 {
        md = format!(
            "# Table 1 — RC1, {rooms} from x = 0, z = 1.5 (float ONNX in process), seeds {}\n\n| network | validation loss | success per seed | mean success ± sd | imitation loss | max y | paper |\n|---|---|---|---|---|---|---|\n",
            seeds.iter().map(|s| s.to_string()).collect::<Vec<_>>().join(", ")
        );
    }
    let mut all = Vec::new();
    let mut curves = Vec::new();
    for (row, v) in variants.iter().enumerate() {
        let mut runs = Vec::new();
        for &seed in &seeds {
            let (model, val) = train_variant(v, &data, o, 0.1, seed)?;
            let flights =
                eval_rooms_cached(&o.run_dir(v, seed), &model, &[rooms], &o.backbone, &ExpertParams::default())?
                    .remove(0);
            let t = Summary::of(&flights);
            eprintln!(
                "{} seed {seed}: validation loss {val:.4}, {} crossed, imitation loss {:.3}, max y {:.1}",
                v.name,
                t.success(),
                t.imitation_loss,
                t.max_y
            );
            runs.push((val, t));
            if seed == seeds[0] {
                all.push((v.name.clone(), flights));
            }
        }
        md += &table1_row(&v.name, v.paper, &runs);
        crossroom_io::write_atomic(&path, md.as_bytes())?;
        for &seed in &seeds {
            let label = if seeds.len() > 1 { format!("{} seed {seed}", v.name) } else { v.name.clone() };
            curves.push((
                label,
                crate::train::PALETTE[row % crate::train::PALETTE.len()],
                validation_curve(&o.run_dir(v, seed))?,
            ));
        }
    }
    if variants.iter().any(|v| v.settings.input == InputKind::Rgb) {
        md += &format!(
            "\nThe end-to-end fc trains on every {E2E_FRAME_STRIDE}th frame for at most {E2E_EPOCHS} epochs; augmented, each of those frames {E2E_AUGMENT} times an epoch (at random mirrored, and under random exposure, contrast, colour and noise) for at most {E2E_AUGMENTED_EPOCHS} epochs.\n"
        );
    }
    md += &format!(
        "\n{}Wall time {:.0} s on {}.\n",
        if o.preset == Preset::Crossroom { String::new() } else { format!("Preset {}. ", o.preset) },
        t0.elapsed().as_secs_f64(),
        crate::progress::machine()
    );
    crossroom_io::write_atomic(&path, md.as_bytes())?;
    plot_flights("Table 1 networks on RC1", &room_list(rooms)?, Start::TEST, &all, &o.out.join("table1.png"))?;
    plot_lines(
        "Table 1 — validation loss per epoch",
        "epoch",
        "validation loss",
        &curves,
        &o.out.join("table1-curves.png"),
    )
    .context("writing table1-curves.png")?;
    Ok(Reproduced { path, markdown: md })
}

/// A row of Table 1 from one run, or several seeds' (`(validation loss, flights)` each):
/// then each seed's successes and the mean ± standard deviation of every figure.
fn table1_row(name: &str, paper: &str, runs: &[(f64, Summary)]) -> String {
    if let [(val, t)] = runs {
        return format!(
            "| {name} | {val:.4} | {} | {:.3} | {:.1} | {paper} |\n",
            t.success(),
            t.imitation_loss,
            t.max_y
        );
    }
    let rooms = runs.first().map_or(0, |r| r.1.flights);
    let per_seed: Vec<String> = runs.iter().map(|r| r.1.crossed.to_string()).collect();
    let (val, val_sd) = mean_sd(runs.iter().map(|r| r.0));
    let (ok, ok_sd) = mean_sd(runs.iter().map(|r| r.1.crossed as f64));
    let (il, il_sd) = mean_sd(runs.iter().map(|r| r.1.imitation_loss));
    let (y, y_sd) = mean_sd(runs.iter().map(|r| r.1.max_y));
    format!(
        "| {name} | {val:.4} ± {val_sd:.4} | {} (of {rooms}) | {ok:.1} ± {ok_sd:.1} | {il:.3} ± {il_sd:.3} | {y:.1} ± {y_sd:.1} | {paper} |\n",
        per_seed.join(", ")
    )
}

/// Mean and sample standard deviation (0 for one value).
fn mean_sd(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let v: Vec<f64> = v.collect();
    let n = v.len().max(1) as f64;
    let mean = v.iter().sum::<f64>() / n;
    let var = if v.len() > 1 { v.iter().map(|x| (x - mean).powi(2)).sum::<f64>() / (n - 1.0) } else { 0.0 };
    (mean, var.sqrt())
}

fn table2(o: &ReproduceOptions) -> Result<Reproduced> {
    if o.training_seeds() != [o.seed] {
        bail!("--seeds is for Table 1; Table 2 trains once, with --seed");
    }
    let t0 = Instant::now();
    let variants = selected(o, table2_variants())?;
    let [known, unknown] = o.rooms.clone().unwrap_or_else(|| ["rc2-known".into(), "rc2-unknown".into()]);
    let data = data_dir(Table::Two, &o.out);
    let spec = o.data.clone().unwrap_or_else(|| DatasetSpec::set("rc2", o.seed));
    ensure_data(&spec, &data, &Prep { input: InputKind::Features, backbone: &o.backbone, recovery: true })?;
    let path = o.out.join("table2.md");
    let mut md = format!(
        "# Table 2 — RC2, known ({known}) and unknown ({unknown}) rooms from x = 0, z = 1.5 (float ONNX in process)\n\n| network | known | unknown | imitation loss known | unknown | paper known (unknown) |\n|---|---|---|---|---|---|\n"
    );
    let row = |name: &str, k: &[FlightEval], u: &[FlightEval], paper: &str| {
        let (k, u) = (Summary::of(k), Summary::of(u));
        format!(
            "| {name} | {} | {} | {:.3} | {:.3} | {paper} |\n",
            k.success(),
            u.success(),
            k.imitation_loss,
            u.imitation_loss
        )
    };
    for v in &variants {
        // Five training rooms: no room is held out; the lowest training loss is kept.
        let (model, _) = train_variant(v, &data, o, 0.0, o.seed)?;
        let flights = eval_rooms_cached(
            &o.run_dir(v, o.seed),
            &model,
            &[&known, &unknown],
            &o.backbone,
            &ExpertParams::default(),
        )?;
        md += &row(&v.name, &flights[0], &flights[1], v.paper);
        crossroom_io::write_atomic(&path, md.as_bytes())?;
    }
    // DAgger on the lstm with recovery cameras, retrained and fine-tuned (when asked for).
    let dagger_rows = ["dagger-scratch", "dagger-finetune"];
    for (name, finetune) in dagger_rows.iter().zip([false, true]) {
        if !o.only.is_empty() && !o.only.iter().any(|n| n == name) {
            continue;
        }
        let mut d = DaggerOptions::new(vec![data.clone()], o.out.join(o.run_name(name, o.seed)), o.backbone.clone());
        d.finetune = finetune;
        d.known = known.clone();
        d.unknown = unknown.clone();
        let lstm = TrainSettings { recovery: true, seed: o.seed, ..TrainSettings::DEFAULT }.with_preset(o.preset);
        d.train = TrainSettings { epochs: o.epochs.unwrap_or(lstm.epochs), ..lstm };
        let run = dagger(&d)?;
        for (i, it) in run.iterations.iter().enumerate().skip(1) {
            // The paper ran DAgger 1–4 from scratch and DAgger 2 with fine-tuning.
            let paper = match (i, finetune) {
                (1, false) => "LSTM DAgger 1 2/5 (1/4)",
                (2, false) => "LSTM DAgger 2 4/5 (0/4)",
                (3, false) => "LSTM DAgger 3 2/5 (1/4)",
                (2, true) => "LSTM DAgger 2 with fine-tuning 4/5 (1/4)",
                _ => "—",
            };
            md += &row(&format!("lstm-ww-recovery DAgger {i} ({name})"), &it.known, &it.unknown, paper);
        }
        crossroom_io::write_atomic(&path, md.as_bytes())?;
    }
    md += &format!("\nWall time {:.0} s on {}.\n", t0.elapsed().as_secs_f64(), crate::progress::machine());
    crossroom_io::write_atomic(&path, md.as_bytes())?;
    Ok(Reproduced { path, markdown: md })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn summary(crossed: usize, imitation_loss: f64, max_y: f64) -> Summary {
        Summary { crossed, flights: 18, imitation_loss, max_y }
    }

    #[test]
    fn a_row_over_seeds_gives_each_seed_and_the_mean_and_spread() {
        let one = table1_row("lstm-ww20", "w=20 18/18", &[(0.0392, summary(16, 0.66, 14.2))]);
        assert_eq!(one, "| lstm-ww20 | 0.0392 | 16/18 | 0.660 | 14.2 | w=20 18/18 |\n");
        let runs = [(0.04, summary(18, 0.3, 16.0)), (0.05, summary(15, 0.5, 13.0)), (0.06, summary(12, 0.7, 10.0))];
        let row = table1_row("lstm-stbptt20", "S-TBPTT 18/18", &runs);
        assert_eq!(
            row,
            "| lstm-stbptt20 | 0.0500 ± 0.0100 | 18, 15, 12 (of 18) | 15.0 ± 3.0 | 0.500 ± 0.200 | 13.0 ± 3.0 | S-TBPTT 18/18 |\n"
        );
    }

    #[test]
    fn runs_of_other_presets_and_seeds_never_share_a_directory() {
        let mut o = ReproduceOptions::new(Table::One, PathBuf::from("out"), PathBuf::from("b.onnx"));
        let v = &table1_variants()[4];
        assert_eq!(v.name, "lstm-stbptt20");
        assert_eq!(o.run_dir(v, 0), Path::new("out/lstm-stbptt20"), "the runs made before seeds keep their place");
        assert_eq!(o.run_dir(v, 2), Path::new("out/lstm-stbptt20-seed2"));
        o.preset = Preset::Paper;
        assert_eq!(o.run_dir(v, 0), Path::new("out/lstm-stbptt20-paper"));
        assert_eq!(o.run_dir(v, 1), Path::new("out/lstm-stbptt20-paper-seed1"));
        // The preset's budget unless --epochs says less; the costly rows keep their own cap.
        let s = o.settings_of(v, 1, 0.1);
        assert_eq!((s.epochs, s.lr, s.batch, s.seed, s.scheme), (100, 1e-4, 5, 1, Scheme::STbptt));
        o.epochs = Some(12);
        assert_eq!(o.settings_of(v, 1, 0.1).epochs, 12);
        let fbptt = &table1_variants()[3];
        assert_eq!(o.settings_of(fbptt, 0, 0.1).epochs, FBPTT_EPOCHS.min(12));
        assert_eq!(o.training_seeds(), [0]);
        o.seeds = vec![0, 1, 2];
        assert_eq!(o.training_seeds(), [0, 1, 2]);
    }
}
