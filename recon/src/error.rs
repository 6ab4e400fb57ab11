//! evrecon-recon's error: the alignment, loop-closure and settings errors of this crate (and
//! evrecon-core's, which its frame store and files raise) in one enum, with
//! [`Error::user_fault`] telling the CLI's exit code for any of them met in a chain.

use crate::align::AlignError;
use crate::loops::LoopError;
use crate::settings::SettingError;

/// Anything evrecon-recon fails with, its source kept.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// Chunks that cannot be aligned at all (no shared frame, frames of different sizes).
    #[error(transparent)]
    Align(#[from] AlignError),
    /// Loop closure that cannot run.
    #[error(transparent)]
    Loop(#[from] LoopError),
    /// A setting outside its range.
    #[error(transparent)]
    Setting(#[from] SettingError),
    /// The data layer (frame store, files).
    #[error(transparent)]
    Core(#[from] evrecon_core::Error),
}

impl Error {
    /// Whether the user can fix it (exit code 2 in the CLI).
    pub fn is_user_error(&self) -> bool {
        match self {
            // Alignment fails outright on what it is given: chunks without a shared frame
            // (the overlap setting) or of different sizes (predictions files).
            Error::Align(_) | Error::Setting(_) => true,
            Error::Loop(e) => e.is_user_error(),
            Error::Core(e) => e.is_user_error(),
        }
    }

    /// What `cause`, if it is one of this crate's errors or evrecon-core's, says about who
    /// can fix it; `None` for other crates' errors.
    pub fn user_fault(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
        if let Some(e) = cause.downcast_ref::<Error>() {
            return Some(e.is_user_error());
        }
        if let Some(e) = cause.downcast_ref::<LoopError>() {
            return Some(e.is_user_error());
        }
        if cause.is::<AlignError>() || cause.is::<SettingError>() {
            return Some(true);
        }
        evrecon_core::Error::user_fault(cause)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn settings_and_loops_are_the_users_a_lost_spill_file_is_not() {
        let setting = SettingError { table: "tsdf", key: "voxel", value: "0".into(), must: "must be > 0" };
        assert_eq!(Error::user_fault(&setting), Some(true));
        assert_eq!(Error::user_fault(&LoopError::TooManyChunks { chunks: 900, max: 400 }), Some(true));
        let lost = evrecon_core::frame_store::FrameStoreError::NotFlushed { path: "/tmp/spill".into() };
        assert_eq!(Error::user_fault(&Error::from(LoopError::from(lost))), Some(false));
        assert_eq!(Error::user_fault(&std::fmt::Error), None);
        assert_eq!(Error::from(setting).to_string(), "[tsdf] voxel = 0: must be > 0");
    }
}
