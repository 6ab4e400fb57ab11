//! The exports' error type and their atomic writes (through `evrecon_core::atomic`), so an
//! interrupted or failed export never leaves a partial file behind.

use std::fs::File;
use std::io::BufWriter;
use std::path::{Path, PathBuf};

/// An export that failed, naming the file.
#[derive(Debug, thiserror::Error)]
#[error("{path}: {why}")]
pub struct ExportError {
    /// The file being written.
    pub path: PathBuf,
    /// What went wrong.
    pub why: String,
}

impl ExportError {
    /// An error about `path`.
    pub fn new(path: &Path, why: impl std::fmt::Display) -> Self {
        ExportError { path: path.to_path_buf(), why: why.to_string() }
    }
}

/// Writes `path` through `body` into a temporary sibling, then renames it into place.
pub fn write_atomic(path: &Path, body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>) -> Result<(), ExportError> {
    evrecon_core::atomic::write_with(path, body).map_err(|e| ExportError::new(path, e))
}
