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

/// The pipeline's progress as indicatif bars: a counter for a stage without a known end, a
/// bar for one with.
pub struct Bars {
    /// Draw nothing.
    pub quiet: bool,
}

/// One stage's bar, cleared when the stage ends.
struct StageBar(ProgressBar);

impl Drop for StageBar {
    fn drop(&mut self) {
        self.0.finish_and_clear();
    }
}

impl evrecon::pipeline::progress::StageProgress for StageBar {
    fn set_position(&self, done: u64) {
        self.0.set_position(done);
    }

    fn set_message(&self, message: String) {
        self.0.set_message(message);
    }
}

impl evrecon::pipeline::progress::Progress for Bars {
    fn stage(&self, name: &str, total: Option<u64>) -> Box<dyn evrecon::pipeline::progress::StageProgress> {
        Box::new(StageBar(match total {
            Some(n) => stage(self.quiet, name, n),
            None => counter(self.quiet, name),
        }))
    }
}
