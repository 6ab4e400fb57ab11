//! evrecon-core's error: every fallible function of this crate returns one of the types this
//! enum holds (an event file, another file, the frame spill file, a pose file's line), and
//! [`Error::user_fault`] tells, for any error met in a chain, whether one of them says the
//! user can fix it. Each evrecon crate has the same pair (its enum and `user_fault`), so the
//! CLI's exit code comes from the errors themselves, not from a list kept in the binary.

use crate::events::EventError;
use crate::file_error::FileError;
use crate::frame_store::FrameStoreError;
use crate::geometry::TumError;

/// Anything evrecon-core fails with, its source kept.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// A recording that cannot be read.
    #[error(transparent)]
    Events(#[from] EventError),
    /// Any other file that cannot be read, used or written.
    #[error(transparent)]
    File(#[from] FileError),
    /// The frame store's spill file.
    #[error(transparent)]
    FrameStore(#[from] FrameStoreError),
    /// A line of a TUM pose file that is not a pose.
    #[error(transparent)]
    Tum(#[from] TumError),
}

impl Error {
    /// Whether the user can fix it (exit code 2 in the CLI) rather than the machine or a bug.
    pub fn is_user_error(&self) -> bool {
        match self {
            Error::Events(e) => e.is_user_error(),
            Error::File(e) => e.is_user_error(),
            Error::FrameStore(e) => e.is_user_error(),
            // Pose files are inputs the user brings.
            Error::Tum(_) => true,
        }
    }

    /// What `cause`, if it is one of this crate's errors, says about who can fix it; `None`
    /// for errors of other crates.
    pub fn user_fault(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
        if let Some(e) = cause.downcast_ref::<Error>() {
            return Some(e.is_user_error());
        }
        if let Some(e) = cause.downcast_ref::<EventError>() {
            return Some(e.is_user_error());
        }
        if let Some(e) = cause.downcast_ref::<FileError>() {
            return Some(e.is_user_error());
        }
        if let Some(e) = cause.downcast_ref::<FrameStoreError>() {
            return Some(e.is_user_error());
        }
        cause.downcast_ref::<TumError>().map(|_| true)
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    #[test]
    fn each_error_says_whose_it_is_wrapped_or_not() {
        let input = FileError::input(Path::new("c.yaml"), "no K");
        let output = FileError::output(Path::new("out/scene.ply"), "No space left on device");
        assert_eq!(Error::user_fault(&input), Some(true));
        assert_eq!(Error::user_fault(&output), Some(false));
        assert_eq!(Error::user_fault(&Error::from(output)), Some(false));
        assert_eq!(Error::user_fault(&TumError { line: 3, why: "7 numbers".into() }), Some(true));
        // Another crate's error says nothing.
        assert_eq!(Error::user_fault(&std::io::Error::other("disk")), None);
        // The message is the wrapped error's own.
        assert_eq!(Error::from(input).to_string(), "c.yaml: no K");
    }
}
