//! The error of a file that could not be used, said in one sentence with the file named: what
//! the mesh, calibration, simulator-folder, training-data and export code return. One type, so
//! that "whose fault is it" is decided once, when the error is made: a file the user gave that
//! is wrong is theirs to fix; an output that cannot be written is the machine's.

use std::path::{Path, PathBuf};

/// A file that could not be read, used or written.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {why}")]
pub struct FileError {
    /// The file at fault.
    pub path: PathBuf,
    /// What is wrong, and what to do where that is known.
    pub why: String,
    /// Whether the user can fix it (a bad input file) rather than the machine (a full disk).
    pub theirs: bool,
}

impl FileError {
    /// An input file that is wrong: the user's to fix (exit code 2 in the CLI).
    pub fn input(path: &Path, why: impl std::fmt::Display) -> Self {
        FileError { path: path.to_path_buf(), why: why.to_string(), theirs: true }
    }

    /// An output that could not be written: not the user's input at fault (exit code 1).
    pub fn output(path: &Path, why: impl std::fmt::Display) -> Self {
        FileError { path: path.to_path_buf(), why: why.to_string(), theirs: false }
    }

    /// Whether the user can fix it.
    pub fn is_user_error(&self) -> bool {
        self.theirs
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_input_is_the_users_an_output_the_machines_and_both_name_the_file() {
        let bad = FileError::input(Path::new("scene/mesh.ply"), "not a readable PLY");
        let full = FileError::output(Path::new("out/scene.glb"), "No space left on device");
        assert!(bad.is_user_error() && !full.is_user_error());
        assert_eq!(bad.to_string(), "scene/mesh.ply: not a readable PLY");
        assert_eq!(full.to_string(), "out/scene.glb: No space left on device");
        // The readers' aliases are the one type.
        let calib: crate::calib::CalibError = FileError::input(Path::new("c.yaml"), "no K");
        assert!(calib.is_user_error());
    }
}
