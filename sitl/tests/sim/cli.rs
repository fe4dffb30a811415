//! The `crossroom-sitl` command line: outputs exist and bad input gets a clear error.

use std::path::PathBuf;
use std::process::{Command, Output};

fn sitl(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut c = Command::new(env!("CARGO_BIN_EXE_crossroom-sitl"));
    c.args(args);
    for (k, v) in env {
        c.env(k, v);
    }
    c.output().expect("run crossroom-sitl")
}

fn tmp(name: &str) -> PathBuf {
    let d = std::env::temp_dir().join(format!("crossroom-cli-{}-{name}", std::process::id()));
    let _ = std::fs::remove_dir_all(&d);
    std::fs::create_dir_all(&d).expect("tmp dir");
    d
}

fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

#[test]
fn fly_expert_writes_trajectory_and_plot() {
    let out = tmp("fly");
    let o = sitl(&["fly-expert", "--room", "rc1:2", "--out", out.to_str().expect("utf8")], &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stdout = String::from_utf8_lossy(&o.stdout);
    assert!(stdout.lines().last().is_some_and(|l| l == "1/1 crossed"), "{stdout}");
    let csv = std::fs::read_to_string(out.join("rc1-2-x+0.0_z1.5.csv")).expect("trajectory csv");
    assert!(csv.starts_with("frame,time,x,y,z,"));
    assert!(csv.lines().last().is_some_and(|l| l.ends_with(",crossed")));
    let png = std::fs::read(out.join("rc1-2.png")).expect("plot");
    assert_eq!(&png[1..4], b"PNG");
}

#[test]
fn render_writes_a_png_of_the_requested_size() {
    let out = tmp("render").join("frame.png");
    let o = sitl(
        &[
            "render",
            "--room",
            "rc2:3",
            "--pose",
            "0,-14,1.5,90",
            "--width",
            "64",
            "--height",
            "48",
            "--out",
            out.to_str().expect("utf8"),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let dec = png::Decoder::new(std::io::BufReader::new(std::fs::File::open(&out).expect("png")));
    let reader = dec.read_info().expect("valid png");
    assert_eq!((reader.info().width, reader.info().height), (64, 48));
}

#[test]
fn spec_output_is_a_valid_spec_file() {
    let dir = tmp("spec");
    let o = sitl(&["spec", "--room", "rc2:3"], &[]);
    assert!(o.status.success(), "{}", stderr(&o));
    let path = dir.join("room.toml");
    std::fs::write(&path, &o.stdout).expect("write");
    let o = sitl(
        &[
            "fly-expert",
            "--room",
            path.to_str().expect("utf8"),
            "--max-frames",
            "30",
            "--out",
            dir.to_str().expect("utf8"),
        ],
        &[],
    );
    assert!(o.status.success(), "{}", stderr(&o));
}

#[test]
fn spec_into_a_closed_pipe_exits_quietly() {
    // The reading end is closed before the process starts, so its write fails with
    // EPIPE every time (as in `crossroom-sitl spec --room rc2:3 | head -0`).
    let (reader, writer) = std::io::pipe().expect("pipe");
    drop(reader);
    let o = Command::new(env!("CARGO_BIN_EXE_crossroom-sitl"))
        .args(["spec", "--room", "rc2:40"])
        .stdout(writer)
        .output()
        .expect("run crossroom-sitl");
    assert!(o.status.success(), "{}", stderr(&o));
    assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
}

#[test]
fn bad_input_gets_clear_errors() {
    let cases: [(&[&str], &str); 6] = [
        (&["fly-expert", "--room", "rc1:99"], "unknown room `rc1:99`"),
        (&["fly-expert", "--set", "rc7"], "unknown room set `rc7`"),
        (&["fly-expert"], "no rooms selected"),
        (&["render", "--room", "rc1:0", "--pose", "1,2", "--out", "/tmp/x.png"], "--pose `1,2`"),
        (&["render", "--room", "rc1:0", "--width", "0", "--out", "/tmp/x.png"], "resolution 0x120"),
        (&["fly-expert", "--room", "/nonexistent/r.toml"], "/nonexistent/r.toml"),
    ];
    for (args, want) in cases {
        let o = sitl(args, &[]);
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
        assert!(stderr(&o).contains(want), "{args:?}: expected `{want}` in: {}", stderr(&o));
        assert!(!stderr(&o).contains("panicked"), "{}", stderr(&o));
    }
}

#[test]
fn invalid_spec_file_names_file_and_field() {
    let dir = tmp("badspec");
    let path = dir.join("bad.toml");
    std::fs::write(&path, "[[obstacle]]\nkind = \"block\"\ny = -9.0\nheight = -1.0\n").expect("write");
    let o = sitl(&["fly-expert", "--room", path.to_str().expect("utf8")], &[]);
    assert_eq!(o.status.code(), Some(1));
    assert!(stderr(&o).contains("obstacle[0].height") && stderr(&o).contains("positive"), "{}", stderr(&o));
    std::fs::write(&path, "[[obstacle]]\nkind = \"block\"\ny = -9.0\nheight = [1.0\n").expect("write");
    let o = sitl(&["fly-expert", "--room", path.to_str().expect("utf8")], &[]);
    assert!(stderr(&o).contains("bad.toml"), "{}", stderr(&o));
}

#[test]
fn no_graphics_adapter_is_a_clear_error() {
    // Only Metal allowed: no adapter exists on Linux, as on a machine without GPU or lavapipe.
    let o = sitl(&["render", "--room", "rc1:0", "--out", "/tmp/never.png"], &[("WGPU_BACKEND", "metal")]);
    assert_eq!(o.status.code(), Some(1), "{}", stderr(&o));
    assert!(stderr(&o).contains("no graphics adapter") && stderr(&o).contains("mesa-vulkan-drivers"), "{}", stderr(&o));
}
