//! The workflow's loops on a tiny data set, checked by what they write: DAgger (one room,
//! one iteration, the end-to-end fc) and `reproduce --table 1` (one room, two depth rows).
//! Both resume without redoing finished work.

use std::path::{Path, PathBuf};
use std::time::SystemTime;

use crossroom_tools::card::ModelCard;
use crossroom_tools::dagger::{DaggerOptions, Prep, random_starts};
use crossroom_tools::dataset::{Manifest, TrajectoryData};
use crossroom_tools::eval::{EvalOptions, StudentModel, Summary, eval_in_process, eval_rooms};
use crossroom_tools::record::{DatasetSpec, record};
use crossroom_tools::reproduce::{ReproduceOptions, Table, reproduce};
use crossroom_tools::sequences::InputKind;
use crossroom_tools::train::{TrainOptions, TrainSettings};
use crossroom_train::net::Arch;

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crossroom-workflow-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    d
}

fn backbone() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/mobilenet_v2_features.onnx")
}

fn one_room(room: &str) -> DatasetSpec {
    DatasetSpec { set: None, rooms: vec![room.into()], starts: vec![[0.0, 1.5]], ..DatasetSpec::set("rc1", 0) }
}

/// An lstm head on the frozen `encoder`, trained on every flight of `data` (no validation
/// split) for `epochs`, patient throughout.
fn frozen_lstm_head(data: &Path, encoder: &Path, out: PathBuf, epochs: usize, seed: u64) -> TrainOptions {
    let mut o = TrainOptions::new(vec![data.to_path_buf()], out);
    o.encoder = Some(encoder.to_path_buf());
    o.settings = TrainSettings {
        net: Arch::Lstm,
        input: InputKind::Rgb,
        // Two flights make 88 windows: small batches for enough steps.
        epochs,
        batch: 8,
        lr: 3e-3,
        patience: epochs,
        val_fraction: 0.0,
        seed,
        ..TrainSettings::DEFAULT
    };
    o
}

fn modified(p: &Path) -> SystemTime {
    std::fs::metadata(p).and_then(|m| m.modified()).unwrap_or_else(|e| panic!("{}: {e}", p.display()))
}

#[test]
fn dagger_flies_the_student_labels_its_flight_with_the_expert_and_retrains_on_both() {
    let out = tmp("dagger");
    let data = out.join("data-rc2-0");
    record(&one_room("rc2:0"), &data, 2, &|_, _| {}).expect("record");
    let prep = Prep { input: InputKind::Rgb, backbone: &backbone(), recovery: false };
    prep.run(&data).expect("render");
    let mut o = DaggerOptions::new(vec![data.clone()], out.join("run"), backbone());
    o.iterations = 1;
    o.rooms_per_iteration = 1;
    o.rooms = "rc2:20".into();
    o.known = "rc2:0".into();
    o.unknown = "rc2:12".into();
    o.train =
        TrainSettings { net: Arch::Fc, input: InputKind::Rgb, frame_stride: 16, epochs: 1, ..TrainSettings::DEFAULT };
    let run = crossroom_tools::dagger::dagger(&o).expect("dagger");
    assert_eq!(run.iterations.len(), 2, "iteration 0 and one DAgger iteration");

    // The iteration's data set is the iteration-0 student's flight in rc2:20 from DAgger's
    // start, labelled by the expert.
    let d1 = o.out.join("data-1");
    let m = Manifest::verify(&d1).expect("data-1");
    assert_eq!(m.trajectories.len(), 1);
    assert_eq!(m.trajectories[0].room, "rc2:20");
    let mut opts = EvalOptions::new(vec!["rc2:20".into()], backbone());
    opts.starts = random_starts(1, o.train.seed + 1);
    let student = StudentModel::load(&run.iterations[0].model).expect("student");
    let flight = eval_in_process(&student, &opts, &|_| {}).expect("flight").remove(0);
    let t = TrajectoryData::load(&d1.join(&m.trajectories[0].file)).expect("trajectory");
    assert_eq!(t.len(), flight.expert.len(), "every annotated frame of the student's flight");
    let poses: Vec<[f32; 6]> = flight.trajectory.rows[..t.len()]
        .iter()
        .map(|r| {
            let p = r.pose;
            [p.position[0], p.position[1], p.position[2], p.roll, p.pitch, p.yaw]
        })
        .collect();
    assert_eq!(t.pose, poses, "the student's poses");
    assert_eq!(t.control, flight.expert, "the expert's labels");
    assert!(d1.join("rgb.json").exists(), "the flight's images were rendered");

    // Iteration 1 trained on both data sets.
    let card = ModelCard::load(&ModelCard::path_of(&run.iterations[1].model)).expect("card");
    let tr = card.training.expect("training record");
    let dirs: Vec<&str> = tr.data.iter().map(|d| d.dir.as_str()).collect();
    assert_eq!(dirs, [data.display().to_string(), d1.display().to_string()]);
    assert_eq!((tr.config.net.kind, tr.config.epochs, tr.val_sequences), (Arch::Fc, 1, 0));

    // The table reports each iteration's flights.
    let md = std::fs::read_to_string(o.out.join("dagger.md")).expect("dagger.md");
    for (i, it) in run.iterations.iter().enumerate() {
        let (k, u) = (Summary::of(&it.known), Summary::of(&it.unknown));
        let row =
            format!("| {i} | {} | {} | {:.3} | {:.3} |", k.success(), u.success(), k.imitation_loss, u.imitation_loss);
        assert!(md.contains(&row), "{row} not in\n{md}");
        assert_eq!((it.known.len(), it.unknown.len()), (1, 1));
    }
    assert!(o.out.join("dagger-rc2_0.png").exists() && o.out.join("dagger-rc2_12.png").exists());

    // A rerun resumes: nothing is retrained or re-flown, the same table comes out.
    let stamps: Vec<SystemTime> = run.iterations.iter().map(|i| modified(&i.model)).collect();
    let again = crossroom_tools::dagger::dagger(&o).expect("rerun");
    assert_eq!(again.table, run.table);
    assert_eq!(again.iterations.iter().map(|i| modified(&i.model)).collect::<Vec<_>>(), stamps);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn reproduce_table_1_trains_each_row_and_reports_its_flights() {
    let out = tmp("reproduce");
    let mut o = ReproduceOptions::new(Table::One, out.clone(), backbone());
    o.data = Some(one_room("rc1:0"));
    o.only = vec!["fc-depth".into(), "lstm-depth-ww20".into()];
    o.rooms = Some(["rc1:0".into(), String::new()]);
    o.epochs = Some(2);
    let r = reproduce(&o).expect("reproduce");
    assert_eq!(r.path, out.join("table1.md"));
    let md = std::fs::read_to_string(&r.path).expect("table1.md");
    assert_eq!(md, r.markdown);
    let rows: Vec<&str> = md.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| network")).collect();
    assert_eq!(rows.len(), 2, "{md}");
    for (row, name, paper) in [(rows[0], "fc-depth", "depth FC 2/18"), (rows[1], "lstm-depth-ww20", "depth LSTM 3/18")]
    {
        let model = out.join(name).join("model.onnx");
        let card = ModelCard::load(&ModelCard::path_of(&model)).expect("card");
        assert_eq!(card.input(), crossroom_firmware::policy::PolicyInput::DEPTH, "{name}");
        let tr = card.training.as_ref().expect("training");
        assert_eq!(tr.config.epochs, 2, "{name}: the run's epoch budget");
        assert!(tr.epochs_run <= 2);
        let t = Summary::of(&eval_rooms(&model, "rc1:0", &backbone(), &Default::default()).expect("flight"));
        let val = card.metrics.val_loss.unwrap_or(f64::NAN);
        let want =
            format!("| {name} | {val:.4} | {} | {:.3} | {:.1} | {paper} |", t.success(), t.imitation_loss, t.max_y);
        assert_eq!(row, want);
    }
    assert!(out.join("table1.png").exists());
    assert!(out.join("table1-curves.png").exists());
    // A row that is not in the table is refused, naming the table's rows.
    let e = reproduce(&ReproduceOptions { only: vec!["lstm-ww99".into()], ..o.clone() }).expect_err("no such row");
    assert!(e.to_string().contains("lstm-ww99") && e.to_string().contains("lstm-ww20"), "{e}");
    // Resumed: no retraining, no flying (the rows' flights are kept), the same rows.
    let stamp = modified(&out.join("fc-depth/model.onnx"));
    let scores = modified(&out.join("fc-depth/scores.json"));
    let again = reproduce(&o).expect("rerun");
    assert_eq!(modified(&out.join("fc-depth/model.onnx")), stamp);
    assert_eq!(modified(&out.join("fc-depth/scores.json")), scores, "flights read back");
    // One row alone (a Slurm train task): trained already, so only its report.
    let one = reproduce(&ReproduceOptions { train_one: Some(("fc-depth".into(), 0)), ..o.clone() }).expect("--train");
    assert_eq!(one.path, out.join("fc-depth/model.onnx"));
    assert!(one.markdown.starts_with("fc-depth seed 0: validation loss"), "{}", one.markdown);
    assert_eq!(modified(&out.join("fc-depth/model.onnx")), stamp);
    let rows2: Vec<&str> =
        again.markdown.lines().filter(|l| l.starts_with("| ") && !l.starts_with("| network")).collect();
    assert_eq!(rows2, rows);
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn record_train_and_dagger_refuse_the_reserved_rooms() {
    use crossroom_sitl::room::resolve_room;
    use crossroom_sitl::sim::{Sim, SimConfig, fly_expert};
    use crossroom_tools::eval::FlightEval;
    // Recording a validation room.
    let e = crossroom_tools::record::plan(&one_room("rc2:2005")).expect_err("rc2-val");
    assert!(e.to_string().contains("record refuses rc2:2005") && e.to_string().contains("rc2-val"), "{e}");
    // Training on a data set with a flight in a test room (written as DAgger writes one).
    let dir = tmp("held-out");
    let start = random_starts(1, 0)[0];
    let mut sim = Sim::new(SimConfig::default()).expect("sim");
    let t = fly_expert(&mut sim, resolve_room("rc2:3005+look2", 0).expect("room"), start, 0, Some(4)).expect("flight");
    let n = t.rows.len() - 1;
    let labels: Vec<[f32; 6]> = t.rows[..n].iter().map(|r| r.control.to_array()).collect();
    let f = FlightEval { room: "rc2:3005+look2".into(), trajectory: t, expert: labels.clone(), student: labels };
    crossroom_tools::dagger::write_annotated(&dir, &[f], &[start], None).expect("write");
    let o = crossroom_tools::train::TrainOptions::new(vec![dir.clone()], dir.join("run"));
    let e = crossroom_tools::train::train(&o).expect_err("rc2-test100");
    let msg = format!("{e:#}");
    assert!(msg.contains("train refuses rc2:3005+look2") && msg.contains("rc2-test100"), "{msg}");
    assert!(!dir.join("run/model.onnx").exists());
    // DAgger flying a validation room for annotation.
    let mut d = DaggerOptions::new(vec![dir.clone()], dir.join("dagger"), backbone());
    d.rooms = "rc2:40,rc2:2049".into();
    d.iterations = 1;
    let e = crossroom_tools::dagger::dagger(&d).expect_err("rc2-val");
    assert!(e.to_string().contains("dagger refuses rc2:2049"), "{e}");
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn a_run_killed_in_the_middle_of_a_checkpoint_resumes_to_the_uninterrupted_result() {
    use std::process::Command;
    let out = tmp("kill");
    let data = out.join("data");
    record(&one_room("rc1:0"), &data, 2, &|_, _| {}).expect("record");
    Prep { input: InputKind::Rgb, backbone: &backbone(), recovery: false }.run(&data).expect("render");
    let train = |run: &Path, extra: &[&str], abort_in: Option<usize>| {
        let mut c = Command::new(env!("CARGO_BIN_EXE_crossroom"));
        c.args(["train", "--input", "rgb", "--net", "fc", "--frame-stride", "16", "--epochs", "3"])
            .args(["--val-fraction", "0", "--patience", "9", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(run)
            .args(extra);
        if let Some(e) = abort_in {
            c.env(crossroom_train::checkpoint::ABORT_IN_CHECKPOINT_ENV, e.to_string());
        }
        c.output().expect("run crossroom train")
    };
    let whole = out.join("whole");
    assert!(train(&whole, &[], None).status.success());
    // Killed after epoch 1's files were written and before its state.json was.
    let killed = out.join("killed");
    let crash = train(&killed, &[], Some(1));
    assert!(!crash.status.success(), "the fault hook did not fire");
    assert!(!killed.join("model.onnx").exists());
    let resumed = train(&killed, &["--resume"], None);
    assert!(resumed.status.success(), "{}", String::from_utf8_lossy(&resumed.stderr));
    // The same weights and the same losses as the uninterrupted run.
    let weights = |run: &Path| {
        let p = crossroom_train::onnx::import(&std::fs::read(run.join("model.onnx")).expect("model")).expect("onnx");
        p.layers
            .iter()
            .flat_map(|l| match l {
                crossroom_firmware::policy::float::FloatLayer::Dense(d) => d.w.clone(),
                crossroom_firmware::policy::float::FloatLayer::Lstm(l) => l.wx.clone(),
            })
            .collect::<Vec<f32>>()
    };
    let (a, b) = (weights(&whole), weights(&killed));
    assert_eq!(a.len(), b.len());
    let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
    assert!(diff <= 1e-6, "resumed weights differ by {diff}");
    let losses = |run: &Path| {
        std::fs::read_to_string(run.join("history.csv"))
            .expect("history")
            .lines()
            .skip(1)
            .map(|l| l.split(',').take(2).collect::<Vec<_>>().join(","))
            .collect::<Vec<_>>()
    };
    assert_eq!(losses(&whole), losses(&killed));
    // Only the committed set's files are left.
    let mut names: Vec<String> = std::fs::read_dir(killed.join("checkpoints"))
        .expect("checkpoints")
        .flatten()
        .map(|e| e.file_name().to_string_lossy().to_string())
        .collect();
    names.sort();
    assert_eq!(names, ["best-0002.onnx", "last-0002.onnx", "optimizer-0002.bin", "state.json"], "{names:?}");
    // A set whose file does not match its state is refused, not trusted.
    let last = killed.join("checkpoints/last-0002.onnx");
    let mut bytes = std::fs::read(&last).expect("last");
    let n = bytes.len();
    bytes[n - 5] ^= 1;
    std::fs::write(&last, &bytes).expect("corrupt");
    let refused = train(&killed, &["--resume"], None);
    let err = String::from_utf8_lossy(&refused.stderr);
    assert!(!refused.status.success() && err.contains("inconsistent"), "{err}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn a_head_trained_on_a_frozen_encoder_keeps_the_encoder_and_learns() {
    use crossroom_firmware::policy::PolicyInput;
    use crossroom_tools::train::train;
    use crossroom_train::net::FrozenEncoder;
    let out = tmp("frozen");
    let data = out.join("data");
    // Two flights, both trained on.
    let spec = DatasetSpec { starts: vec![[0.0, 1.5], [0.3, 1.3]], ..one_room("rc1:0") };
    record(&spec, &data, 2, &|_, _| {}).expect("record");
    Prep { input: InputKind::Rgb, backbone: &backbone(), recovery: false }.run(&data).expect("render");
    // The shipped RC2 end-to-end fc's encoder, under an lstm head.
    let models = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models");
    let encoder = models.join("policy_rc2_e2e_fc.onnx");
    let head = frozen_lstm_head(&data, &encoder, out.join("lstm"), 20, 0);
    let lstm = train(&head).expect("lstm head");

    // The shipped policy is the fc's encoder, bit for bit, with an lstm head.
    let import = |p: &Path| crossroom_train::onnx::import(&std::fs::read(p).expect("model")).expect("onnx");
    let (enc_policy, policy) = (import(&encoder), import(&lstm.model));
    assert_eq!(policy.arch, Arch::Lstm);
    assert_eq!(policy.input, PolicyInput::Rgb { width: 128, height: 72 });
    assert_eq!(policy.encoder, enc_policy.encoder, "the encoder changed");
    let tr = lstm.card.training.as_ref().expect("training record");
    assert_eq!(tr.frozen_encoder.as_deref(), Some(encoder.display().to_string().as_str()));
    assert_eq!(tr.config.net.input, PolicyInput::Features { strips: 1, features: 2048 }, "the head's input");
    assert_eq!(lstm.card.architecture.input, policy.input);

    // The composed policy is the encoder then the head, frame for frame.
    let frozen = FrozenEncoder::of(&enc_policy).expect("encoder");
    let cached = data.join("encoded").join(frozen.sha256()).join("rgb-0000.safetensors");
    assert!(cached.is_file(), "the features were not kept for the next run: {}", cached.display());
    let head_only = frozen.head_of(&policy).expect("head");
    let seqs = crossroom_tools::sequences::load_rgb_sequences(&data, 1, Some(5), 0).expect("images");
    let flights = crossroom_tools::sequences::load_rgb_sequences(&data, 1, None, 0).expect("flights");
    let (mut s_full, mut s_head) = (policy.new_state(), head_only.new_state());
    for img in seqs.seqs[0].x.chunks(seqs.dim) {
        let features = frozen.encode(img).expect("encode");
        let (a, b) = (policy.step(&mut s_full, img), head_only.step(&mut s_head, &features));
        let diff = a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0.0f32, f32::max);
        assert!(diff < 1e-4, "composed {a:?} against encoder + head {b:?}");
    }

    // The head learns on the frozen features: the training loss falls, below that of
    // predicting the mean control of the training flights.
    let h = &lstm.report.history;
    let last = h.last().expect("epochs").train_loss;
    assert!(last < h[0].train_loss, "{h:?}");
    let mean_loss = flights.constant_loss(&flights.mean_target());
    assert!(last < mean_loss, "training loss {last} against predicting the mean {mean_loss}");

    // Exporting the run's best checkpoint (the head alone) gives the composed policy.
    let exported = out.join("exported.onnx");
    let o = crossroom_tools::export::ExportOptions {
        run: out.join("lstm"),
        checkpoint: crossroom_tools::export::Checkpoint::Best,
        out: exported.clone(),
    };
    crossroom_tools::export::export(&o).expect("export");
    assert_eq!(import(&exported), policy, "the exported policy is not the run's model.onnx");

    // Fine-tuning takes the head of a policy on the same encoder, and refuses another.
    let mut again = head.clone();
    again.out = out.join("lstm-finetuned");
    again.init = Some(lstm.model.clone());
    again.settings.epochs = 1;
    train(&again).expect("fine-tune on the same encoder");
    let mut other = again.clone();
    other.out = out.join("other");
    // The RC1 end-to-end fc's encoder is another one.
    other.encoder = Some(models.join("policy_e2e_fc.onnx"));
    let e = train(&other).expect_err("fine-tuning a head of another encoder");
    assert!(format!("{e:#}").contains("not the frozen one"), "{e:#}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn the_paper_preset_trains_with_the_authors_settings_and_explicit_options_win() {
    use crossroom_train::{ClipScope, Sampling, Scheme};
    use std::process::Command;
    let out = tmp("preset");
    let data = out.join("data");
    // Two flights of one room, the clean depth input (of the features files).
    let spec = DatasetSpec { starts: vec![[0.0, 1.5], [0.3, 1.3]], ..one_room("rc1:0") };
    record(&spec, &data, 2, &|_, _| {}).expect("record");
    Prep { input: InputKind::Features, backbone: &backbone(), recovery: false }.run(&data).expect("features");
    let train = |run: &Path, scheme: &str, extra: &[&str]| {
        let o = Command::new(env!("CARGO_BIN_EXE_crossroom"))
            .args(["train", "--input", "depth", "--net", "lstm", "--scheme", scheme, "--preset", "paper"])
            .args(["--val-fraction", "0", "--data"])
            .arg(&data)
            .arg("--out")
            .arg(run)
            .args(extra)
            .output()
            .expect("run crossroom train");
        assert!(o.status.success(), "{}", String::from_utf8_lossy(&o.stderr));
        let card = ModelCard::load(&ModelCard::path_of(&run.join("model.onnx"))).expect("card");
        card.training.expect("a training record").config
    };
    // The preset's optimisation settings, with --lr and --epochs given beside it.
    let c = train(&out.join("s"), "s-tbptt", &["--lr", "3e-4", "--epochs", "2"]);
    assert_eq!((c.scheme, c.sampling, c.clip_scope), (Scheme::STbptt, Sampling::Paper, ClipScope::Global));
    assert_eq!((c.lr, c.epochs), (3e-4, 2), "explicit options win over the preset");
    let p = TrainSettings::PAPER;
    assert_eq!((c.lr_decay, c.lr_hold, c.batch, c.clip, c.init_scale), (p.lr_decay, 50, 5, 5.0, Some(0.1)));
    assert_eq!((p.lr, p.epochs, p.lr_decay), (1e-4, 100, 1.0 / 1.15), "the authors' code's numbers");
    // WW-TBPTT with the authors' sampling, and crossroom's sampling under the preset when asked.
    let c = train(&out.join("ww"), "ww-tbptt", &["--epochs", "1", "--batch", "8", "--sampling", "crossroom"]);
    assert_eq!((c.sampling, c.batch, c.lr, c.epochs), (Sampling::Crossroom, 8, 1e-4, 1));
    let c = train(&out.join("ww-paper"), "ww-tbptt", &["--epochs", "1"]);
    assert_eq!((c.sampling, c.batch, c.lr), (Sampling::Paper, 5, 1e-4));
    // The runs' curves in one figure; a directory that is not a run is named.
    let png = out.join("curves.png");
    crossroom_tools::train::plot_validation_curves(&[out.join("s"), out.join("ww")], &png).expect("curves");
    assert!(std::fs::metadata(&png).expect("curves.png").len() > 1000);
    let e = crossroom_tools::train::plot_validation_curves(std::slice::from_ref(&data), &png).expect_err("not a run");
    assert!(e.to_string().contains("history.csv"), "{e}");
    let _ = std::fs::remove_dir_all(&out);
}

#[test]
fn two_seeds_merged_by_ensemble_fly_a_held_out_flight_with_less_loss_than_their_mean() {
    use crossroom_tools::train::train;
    let out = tmp("ensemble");
    let (data, held) = (out.join("data"), out.join("held"));
    // Two training flights and a third, from another start, that no head trains on.
    let spec = DatasetSpec { starts: vec![[0.0, 1.5], [0.3, 1.3]], ..one_room("rc1:0") };
    record(&spec, &data, 2, &|_, _| {}).expect("record");
    record(&DatasetSpec { starts: vec![[-0.3, 1.7]], ..one_room("rc1:0") }, &held, 1, &|_, _| {}).expect("record");
    for d in [&data, &held] {
        Prep { input: InputKind::Rgb, backbone: &backbone(), recovery: false }.run(d).expect("render");
    }
    let encoder = Path::new(env!("CARGO_MANIFEST_DIR")).join("../models/policy_rc2_e2e_fc.onnx");
    let head = |seed: u64| {
        let o = frozen_lstm_head(&data, &encoder, out.join(format!("lstm-s{seed}")), 8, seed);
        train(&o).expect("an lstm head").model
    };
    let members = [head(0), head(1)];
    let merged = out.join("mean.onnx");
    crossroom_tools::ensemble::ensemble(&members, &merged).expect("the two heads merge");

    // The paper's loss (the mean over frames of the control error's L2 norm) on the held-out
    // flight. It is convex in the controls, so the mean of two policies' controls can only
    // do as well as the mean of their losses or better; a merge that did not steer as
    // the members' mean would not keep to that.
    let flight = crossroom_tools::sequences::load_rgb_sequences(&held, 1, None, 0).expect("the held-out flight");
    let seq = &flight.seqs[0];
    let fly = |model: &Path| -> Vec<[f32; 6]> {
        let p = crossroom_train::onnx::import(&std::fs::read(model).expect("model")).expect("onnx");
        let mut s = p.new_state();
        seq.x.chunks_exact(flight.dim).map(|x| p.step(&mut s, x)).collect()
    };
    let loss = |u: &[[f32; 6]]| {
        let errors = u
            .iter()
            .zip(seq.y.chunks_exact(6))
            .map(|(u, y)| u.iter().zip(y).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt());
        errors.sum::<f64>() / u.len() as f64
    };
    let (ua, ub, um) = (fly(&members[0]), fly(&members[1]), fly(&merged));
    let apart = ua.iter().zip(&ub).flat_map(|(a, b)| a.iter().zip(b).map(|(x, y)| (x - y).abs())).fold(0.0, f32::max);
    assert!(apart > 1e-3, "the seeds must give two heads that steer apart ({apart})");
    let (a, b, m) = (loss(&ua), loss(&ub), loss(&um));
    assert!(m <= 0.5 * (a + b) + 1e-6, "the ensemble's held-out loss {m} against its members' {a} and {b}");
    let _ = std::fs::remove_dir_all(&out);
}
