//! Progress display: indicatif bars on a terminal, nothing when `--quiet` or piped (the
//! `tracing` log lines carry the story there).

use std::io::IsTerminal;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

/// A spinner counting items (events, frames) with a rate.
pub fn counter(quiet: bool, what: &str) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(None, target(quiet));
    bar.set_style(
        ProgressStyle::with_template(&format!("{{spinner}} {{elapsed_precise}} {{human_pos}} {what} ({{per_sec}}) {{msg}}")).expect("a valid template"),
    );
    bar.enable_steady_tick(Duration::from_millis(200));
    bar
}

fn target(quiet: bool) -> ProgressDrawTarget {
    if quiet || !std::io::stderr().is_terminal() { ProgressDrawTarget::hidden() } else { ProgressDrawTarget::stderr() }
}

/// A bar over a known number of items with an ETA (one pipeline stage).
pub fn stage(quiet: bool, what: &str, total: u64) -> ProgressBar {
    let bar = ProgressBar::with_draw_target(Some(total), target(quiet));
    bar.set_style(ProgressStyle::with_template(&format!("{what:>10} [{{bar:30}}] {{pos}}/{{len}} {{elapsed}} ETA {{eta}} {{msg}}")).expect("a valid template"));
    bar
}
