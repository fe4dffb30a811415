//! `crossroom slurm eval|dagger|reproduce … --emit DIR`: the same steps as one machine runs
//! them, as `sbatch` scripts for a Slurm cluster — array jobs for the shards
//! (`--shard $SLURM_ARRAY_TASK_ID/N`), `--dependency=afterok` chains from one step to the
//! next (record → features → train → eval → merge; DAgger's per-iteration rollouts and
//! their fan-in), and `submit.sh`, which submits the chain in order and prints each job's
//! id. Nothing is shared between jobs but the output directories (and the checkout the
//! scripts run in): every step reads what the one before it wrote there, and every step
//! is resumable, so a failed shard is rerun by itself (`sbatch --array=K DIR/NN-step.sbatch`)
//! and the chain's later jobs resubmitted.
//!
//! The scripts are plain text a user can read, edit and submit by hand; `--submit` runs
//! `submit.sh` here.

use std::fmt::Write as _;
use std::path::{Path, PathBuf};

use anyhow::{Context, Result, bail};

/// What every job asks the scheduler for.
#[derive(Debug, Clone, PartialEq)]
pub struct Resources {
    /// `--cpus-per-task` of every job (each step's `--jobs` follows it).
    pub cpus_per_task: usize,
    /// `--gres=gpu:G` for the steps that render (features, evaluation shards, DAgger's
    /// rollouts: the wgpu camera takes the node's GPU when it has one); 0: none.
    pub gpus: usize,
    /// `--partition`.
    pub partition: Option<String>,
    /// `--time` of every job (e.g. 2:00:00).
    pub time: Option<String>,
    /// More `#SBATCH` options, as written (e.g. `--account=lab`).
    pub extra: Vec<String>,
}

impl Default for Resources {
    fn default() -> Self {
        Resources { cpus_per_task: 2, gpus: 0, partition: None, time: None, extra: Vec::new() }
    }
}

/// One `sbatch` script of a chain.
#[derive(Debug, Clone, PartialEq)]
pub struct Job {
    /// Its name (`eval`, `merge`, `rollout-2`, …): the script's and the log's.
    pub name: String,
    /// An array job of this many tasks (`$SLURM_ARRAY_TASK_ID` from 0), or one task.
    pub array: Option<usize>,
    /// The jobs (indices into the chain, all earlier) that must have succeeded first.
    pub after: Vec<usize>,
    /// Whether it renders (and takes `--gres=gpu` when asked).
    pub renders: bool,
    /// Its bash body, each line a command.
    pub body: Vec<String>,
}

/// A chain of jobs, run in `workdir` with the `crossroom` binary at `crossroom`.
#[derive(Debug, Clone, PartialEq)]
pub struct Plan {
    /// What it does, for the scripts' headers.
    pub title: String,
    /// The directory the jobs run in (`--chdir`): relative paths in the arguments are
    /// relative to it.
    pub workdir: PathBuf,
    /// The `crossroom` binary every job runs.
    pub crossroom: PathBuf,
    /// The jobs, in submission order.
    pub jobs: Vec<Job>,
}

/// Quote `s` for bash (single quotes, unless it is plain).
pub fn sh_quote(s: &str) -> String {
    let plain = !s.is_empty()
        && s.chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./:,=+@%^".contains(c) || (!c.is_ascii() && !c.is_control()));
    if plain { s.to_string() } else { format!("'{}'", s.replace('\'', r"'\''")) }
}

/// `crossroom STEP ARGS…` as a bash line, `$CROSSROOM` standing for the binary; `more` is
/// appended unquoted (it may hold `$K`).
fn crossroom_line(step: &str, args: &[String], more: &str) -> String {
    let mut line = format!("\"$CROSSROOM\" {step}");
    for a in args {
        line.push(' ');
        line += &sh_quote(a);
    }
    if !more.is_empty() {
        line.push(' ');
        line += more;
    }
    line
}

/// Refuse passed-through arguments the chain sets itself.
fn refuse(args: &[String], step: &str, owned: &[&str]) -> Result<()> {
    for a in args {
        let flag = a.split('=').next().unwrap_or(a);
        if owned.contains(&flag) {
            bail!("`crossroom slurm {step}` sets {flag} itself for every job: leave it out of the arguments after --");
        }
    }
    Ok(())
}

/// The shard of an array task: `$K/N`.
const SHARD: &str = "--shard \"$K/$N\"";

fn array_preamble(n: usize) -> Vec<String> {
    vec![format!("N={n}"), "K=\"$SLURM_ARRAY_TASK_ID\"".into()]
}

/// `crossroom slurm eval`: `shards` array tasks of `crossroom eval ARGS --shard K/N`, then
/// `crossroom merge OUT`.
pub fn eval_plan(args: &[String], out: &Path, shards: usize, workdir: PathBuf, crossroom: PathBuf) -> Result<Plan> {
    refuse(args, "eval", &["--shard", "--jobs", "--update-card"])?;
    if shards == 0 {
        bail!("--shards 0: at least one shard");
    }
    let mut body = array_preamble(shards);
    body.push(crossroom_line("eval", args, &format!("{SHARD} --jobs \"$CPUS\"")));
    let merge = vec![crossroom_line("merge", &[out.display().to_string()], "")];
    Ok(Plan {
        title: format!("crossroom eval {} in {shards} shards", join(args)),
        workdir,
        crossroom,
        jobs: vec![
            Job { name: "eval".into(), array: Some(shards), after: vec![], renders: true, body },
            Job { name: "merge".into(), array: None, after: vec![0], renders: false, body: merge },
        ],
    })
}

fn join(args: &[String]) -> String {
    args.iter().map(|a| sh_quote(a)).collect::<Vec<_>>().join(" ")
}

/// `crossroom slurm dagger`: iteration 0 (`--until 0`), then for each iteration I its
/// rollouts as an array (`--rollout I --shard K/N`, the new rooms split over at most
/// `shards` tasks) and its fan-in (`--until I`: join the flights, label, prepare, train,
/// score).
pub fn dagger_plan(
    args: &[String],
    iterations: usize,
    rooms_per_iteration: usize,
    shards: usize,
    workdir: PathBuf,
    crossroom: PathBuf,
) -> Result<Plan> {
    refuse(args, "dagger", &["--rollout", "--shard", "--until"])?;
    if shards == 0 {
        bail!("--shards 0: at least one shard");
    }
    let tasks = shards.min(rooms_per_iteration.max(1));
    // Every DAgger job renders: the fan-ins prepare the flights and score the student.
    let mut jobs = vec![Job {
        name: "dagger-0".into(),
        array: None,
        after: vec![],
        renders: true,
        body: vec![crossroom_line("dagger", args, "--until 0")],
    }];
    for it in 1..=iterations {
        let last = jobs.len() - 1;
        let mut body = array_preamble(tasks);
        body.push(crossroom_line("dagger", args, &format!("--rollout {it} {SHARD}")));
        jobs.push(Job { name: format!("rollout-{it}"), array: Some(tasks), after: vec![last], renders: true, body });
        jobs.push(Job {
            name: format!("dagger-{it}"),
            array: None,
            after: vec![last + 1],
            renders: true,
            body: vec![crossroom_line("dagger", args, &format!("--until {it}"))],
        });
    }
    Ok(Plan { title: format!("crossroom dagger {} ({iterations} iterations)", join(args)), workdir, crossroom, jobs })
}

/// What `crossroom slurm reproduce` needs to know of the run.
#[derive(Debug, Clone, PartialEq)]
pub struct ReproduceChain {
    /// `crossroom reproduce`'s arguments, as given.
    pub args: Vec<String>,
    /// The data set's directory (`OUT/data-rc1`).
    pub data: PathBuf,
    /// `crossroom record` arguments of the data set (`--set rc1 --seed S`).
    pub record: Vec<String>,
    /// `crossroom features` arguments of each preparation the rows need (`--recovery`,
    /// `--rgb-only 128x72`, the backbone).
    pub preps: Vec<Vec<String>>,
    /// The rows the train array trains, as `NAME:SEED`; the rest train in the table's job.
    pub rows: Vec<String>,
}

/// The chain of `crossroom reproduce` run `o` (its arguments `args`, as given): its data set,
/// the preparations its rows need, and the rows the train array trains (every selected row
/// × seed; Table 2's rows with new looks and its DAgger rows train in the table's job, which
/// makes their data sets once).
pub fn reproduce_chain(o: &crate::reproduce::ReproduceOptions, args: Vec<String>) -> Result<ReproduceChain> {
    use crate::reproduce::{Table, data_dir, selected, table1_variants, table2_variants};
    use crate::sequences::InputKind;
    let (set, all) = match o.table {
        Table::One => ("rc1", table1_variants()),
        Table::Two => ("rc2", table2_variants()),
    };
    if o.table == Table::Two && o.training_seeds() != [o.seed] {
        bail!("--seeds is for Table 1; Table 2 trains once, with --seed");
    }
    let rows = selected(o, all)?;
    let backbone = vec!["--backbone".to_string(), o.backbone.display().to_string()];
    let needs = |k: InputKind| rows.iter().any(|v| v.settings.input == k);
    let mut preps = Vec::new();
    if o.table == Table::Two {
        preps.push([vec!["--recovery".to_string()], backbone].concat());
    } else {
        if needs(InputKind::Features) || needs(InputKind::Depth) {
            preps.push(backbone);
        }
        if needs(InputKind::Rgb) {
            let (w, h) = crossroom_train::net::E2E_IMAGE;
            preps.push(vec!["--rgb-only".into(), format!("{w}x{h}")]);
        }
    }
    let seeds = if o.table == Table::One { o.training_seeds() } else { vec![o.seed] };
    let trained: Vec<String> = rows
        .iter()
        .filter(|v| v.looks == 0)
        .flat_map(|v| seeds.iter().map(move |s| format!("{}:{s}", v.name)))
        .collect();
    Ok(ReproduceChain {
        args,
        data: data_dir(o.table, &o.out),
        record: vec!["--set".into(), set.into(), "--seed".into(), o.seed.to_string()],
        preps,
        rows: trained,
    })
}

/// `crossroom slurm reproduce`: record the data set in `shards` array tasks, merge, prepare
/// it in `shards` tasks, merge, train and fly every row (× seed) as a task of its own
/// (`--train NAME:SEED`), then one job that writes the table (resuming: it trains and flies
/// nothing the array did).
pub fn reproduce_plan(c: &ReproduceChain, shards: usize, workdir: PathBuf, crossroom: PathBuf) -> Result<Plan> {
    refuse(&c.args, "reproduce", &["--train"])?;
    if shards == 0 {
        bail!("--shards 0: at least one shard");
    }
    let data = c.data.display().to_string();
    let mut record = array_preamble(shards);
    let rec_args: Vec<String> = c.record.iter().cloned().chain(["--out".to_string(), data.clone()]).collect();
    record.push(crossroom_line("record", &rec_args, &format!("{SHARD} --jobs \"$CPUS\"")));
    let merge = || vec![crossroom_line("merge", std::slice::from_ref(&data), "")];
    let mut jobs = vec![
        Job { name: "record".into(), array: Some(shards), after: vec![], renders: false, body: record },
        Job { name: "merge-record".into(), array: None, after: vec![0], renders: false, body: merge() },
    ];
    if !c.preps.is_empty() {
        let mut body = array_preamble(shards);
        for p in &c.preps {
            let a: Vec<String> = std::iter::once(data.clone()).chain(p.iter().cloned()).collect();
            body.push(crossroom_line("features", &a, &format!("{SHARD} --jobs \"$CPUS\"")));
        }
        jobs.push(Job { name: "features".into(), array: Some(shards), after: vec![1], renders: true, body });
        jobs.push(Job { name: "merge-features".into(), array: None, after: vec![2], renders: false, body: merge() });
    }
    let ready = jobs.len() - 1;
    let mut table_after = vec![ready];
    if !c.rows.is_empty() {
        let mut body = vec![
            format!("ROWS=({})", c.rows.iter().map(|r| sh_quote(r)).collect::<Vec<_>>().join(" ")),
            "ROW=\"${ROWS[$SLURM_ARRAY_TASK_ID]}\"".into(),
        ];
        body.push(crossroom_line("reproduce", &c.args, "--train \"$ROW\""));
        jobs.push(Job { name: "train".into(), array: Some(c.rows.len()), after: vec![ready], renders: false, body });
        table_after = vec![jobs.len() - 1];
    }
    jobs.push(Job {
        name: "table".into(),
        array: None,
        after: table_after,
        renders: true,
        body: vec![crossroom_line("reproduce", &c.args, "")],
    });
    Ok(Plan { title: format!("crossroom reproduce {}", join(&c.args)), workdir, crossroom, jobs })
}

/// The scripts of `plan` written into `dir`: `NN-NAME.sbatch` for each job, `submit.sh`,
/// and `logs/` for the jobs' output. Returns `submit.sh`'s path.
pub fn emit(plan: &Plan, res: &Resources, dir: &Path) -> Result<PathBuf> {
    if res.cpus_per_task == 0 {
        bail!("--cpus-per-task 0: every job needs a core");
    }
    // `#SBATCH` lines are not shell: a value cannot be quoted there, and `%` is a pattern.
    let plain = |what: &str, v: &str| {
        if v.is_empty() || v.chars().any(|c| c.is_whitespace() || c.is_control() || c == '%') {
            bail!("{what} `{v}`: an #SBATCH value cannot hold spaces, control characters or %")
        }
        Ok(())
    };
    for (what, v) in [("--partition", &res.partition), ("--time", &res.time)] {
        if let Some(v) = v {
            plain(what, v)?;
        }
    }
    for e in &res.extra {
        plain("--sbatch-arg", e)?;
    }
    plain("the working directory", &plan.workdir.display().to_string())?;
    for (i, j) in plan.jobs.iter().enumerate() {
        if j.after.iter().any(|&a| a >= i) {
            bail!("job {} ({}) waits for a job after it", i, j.name);
        }
    }
    std::fs::create_dir_all(dir.join("logs")).with_context(|| format!("creating {}", dir.display()))?;
    let dir = dir.canonicalize().with_context(|| format!("{}", dir.display()))?;
    plain("--emit", &dir.display().to_string())?;
    let mut submit = format!(
        "#!/usr/bin/env bash\n# {}\n# Submits the chain in order; each job waits (afterok) for the ones it needs.\n# Prints each job's name and id. Written by `crossroom slurm`.\nset -euo pipefail\ncd \"$(dirname \"$0\")\"\n",
        plan.title.replace('\n', " ")
    );
    for (i, j) in plan.jobs.iter().enumerate() {
        let file = script_name(i, j);
        crossroom_io::write_atomic(&dir.join(&file), script(plan, res, j, &dir).as_bytes())?;
        let dep = if j.after.is_empty() {
            String::new()
        } else {
            format!(" --dependency=afterok:{}", j.after.iter().map(|a| format!("$j{a}")).collect::<Vec<_>>().join(":"))
        };
        let _ = writeln!(submit, "j{i}=$(sbatch --parsable{dep} {file} | cut -d';' -f1)\necho \"{} $j{i}\"", j.name);
    }
    let path = dir.join("submit.sh");
    crossroom_io::write_atomic(&path, submit.as_bytes())?;
    make_executable(&path)?;
    Ok(path)
}

fn script_name(i: usize, j: &Job) -> String {
    format!("{i:02}-{}.sbatch", j.name)
}

fn make_executable(path: &Path) -> Result<()> {
    #[cfg(unix)]
    {
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(path, std::fs::Permissions::from_mode(0o755))
            .with_context(|| format!("chmod {}", path.display()))?;
    }
    Ok(())
}

fn script(plan: &Plan, res: &Resources, j: &Job, dir: &Path) -> String {
    let mut s = format!("#!/usr/bin/env bash\n# {} — {}\n", plan.title.replace('\n', " "), j.name);
    let log = match j.array {
        Some(_) => format!("{}-%A_%a.out", j.name),
        None => format!("{}-%j.out", j.name),
    };
    let mut opt = |o: String| {
        let _ = writeln!(s, "#SBATCH {o}");
    };
    opt(format!("--job-name=crossroom-{}", j.name));
    opt(format!("--output={}", dir.join("logs").join(log).display()));
    opt(format!("--chdir={}", plan.workdir.display()));
    opt("--nodes=1".into());
    opt("--ntasks=1".into());
    opt(format!("--cpus-per-task={}", res.cpus_per_task));
    if let Some(n) = j.array {
        opt(format!("--array=0-{}", n.saturating_sub(1)));
    }
    if j.renders && res.gpus > 0 {
        opt(format!("--gres=gpu:{}", res.gpus));
    }
    if let Some(p) = &res.partition {
        opt(format!("--partition={p}"));
    }
    if let Some(t) = &res.time {
        opt(format!("--time={t}"));
    }
    for e in &res.extra {
        opt(e.clone());
    }
    s += "set -euo pipefail\n";
    let _ = writeln!(s, "CROSSROOM={}", sh_quote(&plan.crossroom.display().to_string()));
    s += "CPUS=\"${SLURM_CPUS_PER_TASK:-1}\"\n";
    for line in &j.body {
        s += line;
        s.push('\n');
    }
    s
}

/// Where the jobs run and what they run when `crossroom slurm` is called here: the current
/// directory, and `crossroom` (absolute), by default this program.
pub fn here(crossroom: Option<&Path>) -> Result<(PathBuf, PathBuf)> {
    let workdir = std::env::current_dir()?;
    let binary = match crossroom {
        Some(c) => std::path::absolute(c)?,
        None => std::env::current_exe()?,
    };
    Ok((workdir, binary))
}

/// [`emit`] into `dir`, and with `submit` also [`submit`]: what to tell the user (the
/// scripts, then each job's name and id).
pub fn emit_and_submit(plan: &Plan, res: &Resources, dir: &Path, submit_too: bool) -> Result<String> {
    let script = emit(plan, res, dir)?;
    let mut out = format!("{} jobs → {} (submit with: {})", plan.jobs.len(), dir.display(), script.display());
    if submit_too {
        for (name, id) in submit(&script)? {
            let _ = write!(out, "\n{name}: job {id}");
        }
    }
    Ok(out)
}

/// Run `submit.sh` in `dir` (`sbatch` must be on the PATH): each job's name and id.
pub fn submit(submit_sh: &Path) -> Result<Vec<(String, String)>> {
    let out = std::process::Command::new("bash").arg(submit_sh).output().with_context(|| "running bash")?;
    if !out.status.success() {
        let err = String::from_utf8_lossy(&out.stderr);
        if err.contains("sbatch: command not found") || err.contains("sbatch: not found") {
            bail!("sbatch not found: run --submit on a Slurm login node, or submit {} there", submit_sh.display());
        }
        bail!("{} failed: {}", submit_sh.display(), err.trim());
    }
    Ok(String::from_utf8_lossy(&out.stdout)
        .lines()
        .filter_map(|l| l.split_once(' ').map(|(n, id)| (n.to_string(), id.trim().to_string())))
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn quoting_survives_bash() {
        for s in ["plain", "with space", "it's", "$HOME", "a;b", "", "rc1:1,rc1:2", "x\"y"] {
            let out = std::process::Command::new("bash").arg("-c").arg(format!("printf %s {}", sh_quote(s))).output();
            let Ok(out) = out else { return };
            assert_eq!(String::from_utf8_lossy(&out.stdout), s, "{s}");
        }
    }

    #[test]
    fn a_chain_waits_for_its_steps_and_owns_its_flags() {
        let args: Vec<String> = ["--policy", "models/policy_lstm.q8", "--rooms", "rc1", "--out", "out/e"]
            .iter()
            .map(|s| s.to_string())
            .collect();
        let p = eval_plan(&args, Path::new("out/e"), 3, "/w".into(), "/bin/crossroom".into()).expect("plan");
        assert_eq!(p.jobs.len(), 2);
        assert_eq!((p.jobs[0].array, &p.jobs[1].after), (Some(3), &vec![0]));
        let mut with_shard = args.clone();
        with_shard.push("--shard=0/2".into());
        let e = eval_plan(&with_shard, Path::new("out/e"), 3, "/w".into(), "/c".into()).expect_err("owned");
        assert!(e.to_string().contains("--shard"), "{e}");
        let d = dagger_plan(&args, 2, 30, 4, "/w".into(), "/c".into()).expect("dagger");
        let names: Vec<&str> = d.jobs.iter().map(|j| j.name.as_str()).collect();
        assert_eq!(names, ["dagger-0", "rollout-1", "dagger-1", "rollout-2", "dagger-2"]);
        assert!(d.jobs.iter().enumerate().skip(1).all(|(i, j)| j.after == vec![i - 1]), "a chain");
        assert_eq!(dagger_plan(&args, 1, 2, 8, "/w".into(), "/c".into()).expect("d").jobs[1].array, Some(2));
        // An #SBATCH value that would break its line is refused before anything is written.
        let res = Resources { partition: Some("gpu long".into()), ..Resources::default() };
        let e = emit(&p, &res, Path::new("/nonexistent/never")).expect_err("a space");
        assert!(e.to_string().contains("--partition"), "{e}");
    }
}
