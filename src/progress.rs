//! Progress bars for the examples' long runs.

use indicatif::{ProgressBar, ProgressStyle};

/// A bar over `n` files, hidden for a single file (nothing to watch).
pub fn files_bar(n: usize) -> ProgressBar {
    if n <= 1 {
        return ProgressBar::hidden();
    }
    ProgressBar::new(n as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} {per_sec} eta {eta} {msg}")
            .expect("valid template"),
    )
}

/// A bar over simulated seconds, with the run's state in its message.
pub fn sim_bar(max_s: f32) -> ProgressBar {
    ProgressBar::new(max_s.ceil().max(1.0) as u64).with_style(
        ProgressStyle::with_template("{bar:30} {pos}/{len} sim s, {elapsed} elapsed {msg}")
            .expect("valid template"),
    )
}
