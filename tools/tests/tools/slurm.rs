//! `crossroom slurm eval` on a real Slurm: a single-node cluster started here (munged,
//! slurmctld and slurmd of Debian's `slurm-wlm` and `munge`, configured for localhost in a
//! temporary directory, on ports of their own) runs a 2-shard evaluation of four RC1 rooms
//! submitted by `crossroom slurm eval --submit`: an array job of two shards, then the merge
//! (afterok). The merged metrics and flights equal the single-process evaluation's, flight
//! for flight. Then a shard's part is removed, as when a shard dies, that shard alone is
//! resubmitted (`sbatch --array=0`) with the merge after it, and the result is the same
//! again. The daemons are stopped and the directory removed at the end, pass or fail.
//!
//! Ignored by default: it needs the daemons (`apt-get install slurm-wlm munge`, which
//! `./run test` does) and runs them as the current user; `./run test` runs it with
//! `--ignored`.

use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::{Duration, Instant};

fn workspace() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..").canonicalize().expect("workspace")
}

fn crossroom() -> Command {
    let mut c = Command::new(env!("CARGO_BIN_EXE_crossroom"));
    c.current_dir(workspace());
    c
}

fn free_tcp_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0").and_then(|l| l.local_addr()).map(|a| a.port()).expect("a free port")
}

fn run_ok(c: &mut Command) -> String {
    let out = c.stdin(Stdio::null()).output().unwrap_or_else(|e| panic!("{c:?}: {e}"));
    let (o, e) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    assert!(out.status.success(), "{c:?} failed:\n{o}\n{e}");
    o.to_string()
}

/// A single-node Slurm cluster in a temporary directory; stopped when dropped.
struct Cluster {
    dir: tempfile::TempDir,
}

impl Cluster {
    fn conf(&self) -> PathBuf {
        self.dir.path().join("slurm.conf")
    }

    fn munge_socket(&self) -> PathBuf {
        self.dir.path().join("munge/socket")
    }

    fn start() -> Cluster {
        for daemon in ["munged", "slurmctld", "slurmd", "sbatch", "scontrol"] {
            let mut found = Command::new("sh");
            found.arg("-c").arg(format!("command -v {daemon} || test -x /usr/sbin/{daemon}"));
            assert!(
                found.output().is_ok_and(|o| o.status.success()),
                "{daemon} not found: install Debian's slurm-wlm and munge (apt-get install slurm-wlm munge; ./run test does)"
            );
        }
        let dir = tempfile::tempdir().expect("tempdir");
        let d = dir.path().to_path_buf();
        let d = d.as_path();
        for sub in ["munge", "state", "spool", "log"] {
            std::fs::create_dir_all(d.join(sub)).expect("mkdir");
        }
        let key: Vec<u8> = (0..1024u32).map(|i| (i.wrapping_mul(2654435761) >> 13) as u8).collect();
        std::fs::write(d.join("munge/munge.key"), key).expect("key");
        use std::os::unix::fs::PermissionsExt;
        std::fs::set_permissions(d.join("munge/munge.key"), std::fs::Permissions::from_mode(0o600)).expect("chmod");
        std::fs::set_permissions(d.join("munge"), std::fs::Permissions::from_mode(0o700)).expect("chmod");
        let c = Cluster { dir };
        run_ok(
            Command::new("/usr/sbin/munged")
                .arg("--force")
                .arg(format!("--socket={}", c.munge_socket().display()))
                .arg(format!("--key-file={}", d.join("munge/munge.key").display()))
                .arg(format!("--log-file={}", d.join("log/munged.log").display()))
                .arg(format!("--pid-file={}", d.join("munge/munged.pid").display()))
                .arg(format!("--seed-file={}", d.join("munge/munged.seed").display())),
        );
        let host = run_ok(Command::new("hostname").arg("-s")).trim().to_string();
        let user = run_ok(Command::new("id").arg("-un")).trim().to_string();
        let cpus = std::thread::available_parallelism().map_or(2, |n| n.get());
        let p = |s: &str| d.join(s).display().to_string();
        let conf = format!(
            "ClusterName=crossroom-test\nSlurmctldHost={host}(127.0.0.1)\nSlurmUser={user}\nSlurmctldPort={}\nSlurmdPort={}\n\
             AuthType=auth/munge\nAuthInfo=socket={}\nCredType=cred/munge\nStateSaveLocation={}\nSlurmdSpoolDir={}\n\
             SlurmctldPidFile={}\nSlurmdPidFile={}\nSlurmctldLogFile={}\nSlurmdLogFile={}\n\
             ProctrackType=proctrack/linuxproc\nTaskPlugin=task/none\nSelectType=select/cons_tres\nSelectTypeParameters=CR_Core\n\
             JobAcctGatherType=jobacct_gather/none\nAccountingStorageType=accounting_storage/none\nMpiDefault=none\n\
             ReturnToService=2\nMinJobAge=600\nSchedulerParameters=sched_interval=1\n\
             NodeName=crossroom-node NodeHostname={host} NodeAddr=127.0.0.1 CPUs={cpus} State=UNKNOWN\n\
             PartitionName=test Nodes=crossroom-node Default=YES MaxTime=INFINITE State=UP\n",
            free_tcp_port(),
            free_tcp_port(),
            c.munge_socket().display(),
            p("state"),
            p("spool"),
            p("slurmctld.pid"),
            p("slurmd.pid"),
            p("log/slurmctld.log"),
            p("log/slurmd.log"),
        );
        std::fs::write(c.conf(), conf).expect("slurm.conf");
        run_ok(Command::new("/usr/sbin/slurmctld").arg("-f").arg(c.conf()).env("SLURM_CONF", c.conf()));
        run_ok(
            Command::new("/usr/sbin/slurmd")
                .arg("-f")
                .arg(c.conf())
                .args(["-N", "crossroom-node"])
                .env("SLURM_CONF", c.conf()),
        );
        // Up when the node is idle.
        let t0 = Instant::now();
        loop {
            let out = c.command("sinfo").args(["-h", "-o", "%T"]).output().expect("sinfo");
            if String::from_utf8_lossy(&out.stdout).trim() == "idle" {
                break;
            }
            assert!(t0.elapsed() < Duration::from_secs(60), "the node never came up:\n{}", c.logs());
            std::thread::sleep(Duration::from_millis(250));
        }
        c
    }

    /// A Slurm client command against this cluster.
    fn command(&self, name: &str) -> Command {
        let mut c = Command::new(name);
        c.env("SLURM_CONF", self.conf());
        c
    }

    /// Wait for job `id` to end; its final state.
    fn wait(&self, id: &str, limit: Duration) -> String {
        let t0 = Instant::now();
        loop {
            let out = self.command("scontrol").args(["show", "job", id, "-o"]).output().expect("scontrol");
            let text = String::from_utf8_lossy(&out.stdout).to_string();
            let state = text.split_whitespace().find_map(|w| w.strip_prefix("JobState=")).unwrap_or("").to_string();
            if ["COMPLETED", "FAILED", "CANCELLED", "TIMEOUT", "NODE_FAIL", "OUT_OF_MEMORY"].contains(&state.as_str())
                || state.is_empty() && !out.status.success()
            {
                return state;
            }
            assert!(t0.elapsed() < limit, "job {id} still {state} after {limit:?}:\n{}", self.logs());
            std::thread::sleep(Duration::from_millis(500));
        }
    }

    fn logs(&self) -> String {
        ["log/slurmctld.log", "log/slurmd.log"]
            .iter()
            .map(|f| {
                let t = std::fs::read_to_string(self.dir.path().join(f)).unwrap_or_default();
                let tail: Vec<&str> = t.lines().rev().take(20).collect();
                format!("{f}:\n{}", tail.into_iter().rev().collect::<Vec<_>>().join("\n"))
            })
            .collect::<Vec<_>>()
            .join("\n")
    }
}

impl Drop for Cluster {
    fn drop(&mut self) {
        let _ = self.command("scancel").args(["--user", &whoami()]).output();
        let _ = self.command("scontrol").arg("shutdown").output();
        let t0 = Instant::now();
        let pid =
            |f: &str| std::fs::read_to_string(self.dir.path().join(f)).ok().and_then(|s| s.trim().parse::<i32>().ok());
        while ["slurmctld.pid", "slurmd.pid"].iter().any(|f| pid(f).is_some_and(alive))
            && t0.elapsed() < Duration::from_secs(10)
        {
            std::thread::sleep(Duration::from_millis(200));
        }
        for f in ["slurmctld.pid", "slurmd.pid"] {
            if let Some(p) = pid(f).filter(|&p| alive(p)) {
                let _ = Command::new("kill").arg("-9").arg(p.to_string()).output();
            }
        }
        let _ = Command::new("/usr/sbin/munged")
            .arg("--stop")
            .arg(format!("--socket={}", self.munge_socket().display()))
            .output();
    }
}

fn whoami() -> String {
    Command::new("id")
        .arg("-un")
        .output()
        .map(|o| String::from_utf8_lossy(&o.stdout).trim().to_string())
        .unwrap_or_default()
}

fn alive(pid: i32) -> bool {
    Path::new(&format!("/proc/{pid}")).exists()
}

/// The flight CSVs under `dir/flights`, by path.
fn flights(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let mut out = Vec::new();
    let mut stack = vec![dir.join("flights")];
    while let Some(d) = stack.pop() {
        for e in std::fs::read_dir(&d).unwrap_or_else(|e| panic!("{}: {e}", d.display())) {
            let p = e.expect("entry").path();
            if p.is_dir() {
                stack.push(p);
            } else {
                out.push((p.strip_prefix(dir).expect("under").to_path_buf(), std::fs::read(&p).expect("read")));
            }
        }
    }
    out.sort();
    out
}

/// metrics.md without its wall-time lines (a sum over shards there).
fn tables(dir: &Path) -> String {
    std::fs::read_to_string(dir.join("metrics.md"))
        .expect("metrics.md")
        .lines()
        .filter(|l| !l.starts_with("wall time"))
        .collect::<Vec<_>>()
        .join("\n")
}

const ROOMS: &str = "rc1:0,rc1:5,rc1:10,rc1:15";

#[test]
#[ignore = "starts a Slurm cluster (slurm-wlm, munge); ./run test runs it"]
fn a_sharded_eval_on_slurm_merges_into_the_single_process_eval() {
    let t0 = Instant::now();
    let cluster = Cluster::start();
    let work = tempfile::tempdir().expect("tempdir");
    let (sharded, whole, scripts) = (work.path().join("sharded"), work.path().join("whole"), work.path().join("slurm"));
    let policy = workspace().join("models/policy_e2e_fc.q8");
    let eval_args = |out: &Path| -> Vec<String> {
        ["--policy", &policy.display().to_string(), "--rooms", ROOMS, "--out", &out.display().to_string()]
            .iter()
            .map(|s| s.to_string())
            .collect()
    };

    let submitted = run_ok(
        crossroom()
            .env("SLURM_CONF", cluster.conf())
            .args(["slurm", "eval", "--shards", "2", "--cpus-per-task", "1", "--submit", "--emit"])
            .arg(&scripts)
            .arg("--")
            .args(eval_args(&sharded)),
    );
    let id = |name: &str| -> String {
        submitted
            .lines()
            .find_map(|l| l.strip_prefix(&format!("{name}: job ")))
            .unwrap_or_else(|| panic!("no {name} job in:\n{submitted}"))
            .trim()
            .to_string()
    };
    let (eval_job, merge_job) = (id("eval"), id("merge"));
    assert_eq!(cluster.wait(&merge_job, Duration::from_secs(300)), "COMPLETED", "the merge:\n{}", cluster.logs());
    assert_eq!(cluster.wait(&eval_job, Duration::from_secs(10)), "COMPLETED", "the shards");
    for k in 0..2 {
        let part = sharded.join(format!("parts/eval-{k:05}-of-00002.json"));
        assert!(part.is_file(), "shard {k} wrote {}", part.display());
    }
    let logs: Vec<_> = std::fs::read_dir(scripts.join("logs")).expect("logs").collect();
    assert_eq!(logs.len(), 3, "two shards' logs and the merge's");
    let slurm_s = t0.elapsed().as_secs_f64();

    run_ok(crossroom().arg("eval").args(eval_args(&whole)));
    assert_eq!(tables(&sharded), tables(&whole), "the metrics");
    let (s, w) = (flights(&sharded), flights(&whole));
    assert_eq!(s.len(), 4, "four flights");
    assert_eq!(s, w, "the flights, CSV for CSV");
    assert_eq!(
        std::fs::read(sharded.join("trajectories.png")).expect("png"),
        std::fs::read(whole.join("trajectories.png")).expect("png"),
        "the figure"
    );

    // Shard 0 died: its part is gone. Rerun alone through the scheduler, with the merge
    // after it, and the result is the same again.
    let part0 = sharded.join("parts/eval-00000-of-00002.json");
    std::fs::remove_file(&part0).expect("rm part");
    std::fs::remove_file(sharded.join("metrics.md")).expect("rm metrics");
    let sbatch = |args: &[&str]| -> String {
        run_ok(cluster.command("sbatch").arg("--parsable").args(args).current_dir(&scripts)).trim().to_string()
    };
    let rerun = sbatch(&["--array=0", "00-eval.sbatch"]);
    let merge = sbatch(&[&format!("--dependency=afterok:{rerun}"), "01-merge.sbatch"]);
    assert_eq!(cluster.wait(&merge, Duration::from_secs(300)), "COMPLETED", "the merge after the rerun");
    assert_eq!(tables(&sharded), tables(&whole), "the metrics after the rerun");
    assert_eq!(flights(&sharded), w, "the flights after the rerun");
    eprintln!(
        "slurm: 2-shard eval of {ROOMS} and its merge through the scheduler in {slurm_s:.1} s; whole test {:.1} s",
        t0.elapsed().as_secs_f64()
    );
}
