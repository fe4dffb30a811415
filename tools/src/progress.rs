//! Progress bars for long steps (on a terminal; hidden when standard error is not one).

use indicatif::{ProgressBar, ProgressStyle};

/// A bar of `len` units named `what` ("rooms", "trajectories", "frames"), with elapsed
/// time and an estimate of what is left.
pub fn bar(len: usize, what: &str) -> ProgressBar {
    ProgressBar::new(len as u64).with_style(
        ProgressStyle::with_template(&format!("{{bar:40}} {{pos}}/{{len}} {what} {{per_sec}} {{elapsed}} eta {{eta}}"))
            .unwrap_or_else(|_| ProgressStyle::default_bar()),
    )
}

/// A spinner with a message, for steps of unknown length.
pub fn spinner(message: String) -> ProgressBar {
    let pb = ProgressBar::new_spinner();
    pb.set_message(message);
    pb
}

/// The machine, for records of where a figure was measured.
pub fn machine() -> String {
    let cores = all_cores();
    format!("{} {}, {cores} cores", std::env::consts::OS, std::env::consts::ARCH)
}

/// Worker threads when none are asked for: every core.
pub fn all_cores() -> usize {
    std::thread::available_parallelism().map_or(1, |n| n.get())
}
