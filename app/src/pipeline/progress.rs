//! How the pipeline shows its progress without knowing a terminal: the front end hands it a
//! [`Progress`] (the CLI's draws indicatif bars and honours `--quiet`); tests hand it
//! [`NoProgress`].

/// Makes the display of each stage as it starts.
pub trait Progress {
    /// A stage over `total` items, or a counter without a known end (`None`). The display
    /// ends when the returned handle is dropped.
    fn stage(&self, name: &str, total: Option<u64>) -> Box<dyn StageProgress>;
}

/// The display of one running stage.
pub trait StageProgress {
    /// Items done so far.
    fn set_position(&self, done: u64);
    /// A note beside the count (which network chunk runs, say).
    fn set_message(&self, message: String);
}

/// Shows nothing.
pub struct NoProgress;

impl Progress for NoProgress {
    fn stage(&self, _name: &str, _total: Option<u64>) -> Box<dyn StageProgress> {
        Box::new(NoProgress)
    }
}

impl StageProgress for NoProgress {
    fn set_position(&self, _done: u64) {}
    fn set_message(&self, _message: String) {}
}
