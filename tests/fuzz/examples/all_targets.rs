//! libFuzzer over every target at once: the first byte picks the target, the rest is its
//! input. For one long campaign on a machine that should not be watched target by target:
//!
//! ```sh
//! RUSTC_WORKSPACE_WRAPPER=$PWD/tests/fuzz/sancov-rustc cargo build --release --workspace --example all_targets
//! ./target/release/examples/all_targets -max_total_time=3600 target/fuzz/corpus/all
//! ```
//!
//! (`tests/fuzz/run` builds it too: selecting an example makes cargo resolve features as
//! `cargo test --workspace` does, so the instrumented build reuses the test build's
//! dependencies.)
#![no_main]

use crossroom_fuzz::TARGETS;

libfuzzer_sys::fuzz_target!(|data: &[u8]| {
    if let Some((&pick, input)) = data.split_first() {
        (TARGETS[pick as usize % TARGETS.len()].run)(input);
    }
});
