//! The exports' error type and their atomic writes (through `evrecon_core::atomic`), so an
//! interrupted or failed export never leaves a partial file behind.

use std::fs::File;
use std::io::BufWriter;
use std::path::Path;

/// An export that failed, or a predictions file that could not be read, naming the file.
pub type ExportError = evrecon_core::file_error::FileError;

/// Writes `path` through `body` into a temporary sibling, then renames it into place.
pub fn write_atomic(path: &Path, body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>) -> Result<(), ExportError> {
    evrecon_core::atomic::write_with(path, body).map_err(|e| ExportError::output(path, e))
}
