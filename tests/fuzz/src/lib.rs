//! crossroom's coverage-guided fuzz targets: every parser that reads bytes from outside the
//! process (the MAVLink link, camera frames, policy blobs, room specs, data sets, ONNX
//! models), each as a function of the fuzzer's bytes that panics only on a bug.
//!
//! The functions are plain library code so that the same inputs run three ways: under
//! libFuzzer (`fuzz_targets/`, built with coverage instrumentation by `tests/fuzz/run`),
//! as regression tests over the saved crashes and corpora (`tests/fuzz/regressions/`), and
//! in `cargo test` over deterministic pseudo-random inputs.
//!
//! Most targets are structure-aware: they decode the fuzzer's bytes with `arbitrary` into
//! well-formed objects (frames with valid CRCs, blobs with fixed-up checksums, specs of
//! plausible sizes, ONNX models edited field by field) so that inputs get past the
//! integrity checks to the code behind them.

pub mod blob;
pub mod camera;
pub mod dataset;
pub mod mavlink;
pub mod onnx;
pub mod room;
mod small_nets;

/// A fuzz target: its name (the libFuzzer binary's) and its function.
pub struct Target {
    /// Name of the binary in `fuzz_targets/` and of its regression directory.
    pub name: &'static str,
    /// Runs one input; panics on a bug.
    pub run: fn(&[u8]),
}

/// Every target.
pub const TARGETS: [Target; 6] = [
    Target { name: "mavlink_frames", run: mavlink::run },
    Target { name: "camera_frames", run: camera::run },
    Target { name: "policy_blob", run: blob::run },
    Target { name: "room_spec", run: room::run },
    Target { name: "dataset_files", run: dataset::run },
    Target { name: "onnx_import", run: onnx::run },
];

/// Every target on its saved regressions (crashes libFuzzer found, kept so they stay fixed)
/// and on deterministic pseudo-random inputs, without libFuzzer: the same functions
/// `tests/fuzz/run` fuzzes, in every `cargo test`. (Unit tests, not an integration test, so
/// that `cargo test` does not build the libFuzzer binaries.)
#[cfg(test)]
mod tests {
    use std::path::Path;

    use super::TARGETS;

    /// Pseudo-random inputs per target (xorshift, fixed seed): a smoke run, not the fuzzing.
    const RANDOM_INPUTS: usize = 400;

    #[test]
    fn every_saved_regression_runs_clean() {
        let root = Path::new(env!("CARGO_MANIFEST_DIR")).join("regressions");
        let mut replayed = 0;
        for t in &TARGETS {
            let Ok(dir) = std::fs::read_dir(root.join(t.name)) else { continue };
            for entry in dir {
                let path = entry.expect("a directory entry").path();
                let bytes = std::fs::read(&path).expect("a regression input");
                eprintln!("{}: {}", t.name, path.display());
                (t.run)(&bytes);
                replayed += 1;
            }
        }
        eprintln!("{replayed} regressions replayed");
    }

    #[test]
    fn every_target_takes_random_bytes() {
        let mut s = 0x853c_49e6_748f_ea9bu64;
        let mut next = move || {
            s ^= s << 13;
            s ^= s >> 7;
            s ^= s << 17;
            s
        };
        for t in &TARGETS {
            for i in 0..RANDOM_INPUTS {
                let len = (next() % (64 << (i % 6))) as usize;
                let bytes: Vec<u8> = (0..len).map(|_| next() as u8).collect();
                (t.run)(&bytes);
            }
        }
    }

    #[test]
    fn every_target_has_its_libfuzzer_binary() {
        let manifest =
            std::fs::read_to_string(Path::new(env!("CARGO_MANIFEST_DIR")).join("Cargo.toml")).expect("Cargo.toml");
        for t in &TARGETS {
            assert!(
                manifest.contains(&format!("name = \"{}\"", t.name)),
                "{} has a [[bin]] in tests/fuzz/Cargo.toml",
                t.name
            );
            assert!(
                Path::new(env!("CARGO_MANIFEST_DIR")).join(format!("fuzz_targets/{}.rs", t.name)).is_file(),
                "fuzz_targets/{}.rs exists",
                t.name
            );
        }
    }
}
