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
