//! Atomic file writes: a temporary sibling, renamed over the target only when complete, so
//! an interrupted or failed export never leaves a partial file behind.

use std::fs::File;
use std::io::{BufWriter, Write};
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
    let name = path.file_name().ok_or_else(|| ExportError::new(path, "no file name"))?;
    let tmp = path.with_file_name(format!(".{}.tmp-{}", name.to_string_lossy(), std::process::id()));
    let result = (|| -> std::io::Result<()> {
        let mut w = BufWriter::with_capacity(1 << 20, File::create(&tmp)?);
        body(&mut w)?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()?;
        std::fs::rename(&tmp, path)
    })();
    result.map_err(|e| {
        let _ = std::fs::remove_file(&tmp);
        ExportError::new(path, e)
    })
}
