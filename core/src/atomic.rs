//! Atomic file writes, the one home of the temp-then-rename pattern: a file is made under a
//! hidden temporary sibling and renamed over its final name only when complete, so an
//! interrupted or failed write never leaves a partial file where a user (or the next stage)
//! would take it for a finished one.

use std::fs::File;
use std::io::{BufWriter, Write};
use std::path::{Path, PathBuf};

/// The temporary sibling `path` is written under: `.NAME.tmp-PID` in the same folder (the
/// same file system, so the rename is atomic; the process id keeps two runs apart).
pub fn temp_sibling(path: &Path) -> PathBuf {
    let name = path.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_default();
    path.with_file_name(format!(".{name}.tmp-{}", std::process::id()))
}

/// Makes `path` by running `make` on [`temp_sibling`]`(path)`, then renames the result into
/// place; when `make` or the rename fails, the temporary file is removed and the error
/// returned.
pub fn create_with<T, E: From<std::io::Error>>(path: &Path, make: impl FnOnce(&Path) -> Result<T, E>) -> Result<T, E> {
    let tmp = temp_sibling(path);
    let result = make(&tmp).and_then(|value| std::fs::rename(&tmp, path).map(|_| value).map_err(E::from));
    if result.is_err() {
        let _ = std::fs::remove_file(&tmp);
    }
    result
}

/// Streams `path` through `body` (a 1 MiB buffer; flushed and synced before the rename).
pub fn write_with(path: &Path, body: impl FnOnce(&mut BufWriter<File>) -> std::io::Result<()>) -> std::io::Result<()> {
    create_with(path, |tmp| {
        let mut w = BufWriter::with_capacity(1 << 20, File::create(tmp)?);
        body(&mut w)?;
        w.flush()?;
        w.into_inner().map_err(|e| e.into_error())?.sync_all()
    })
}

/// Writes `bytes` to `path`.
pub fn write_bytes(path: &Path, bytes: &[u8]) -> std::io::Result<()> {
    create_with(path, |tmp| std::fs::write(tmp, bytes))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_failed_write_leaves_neither_the_file_nor_its_temporary() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("out.bin");
        let err = write_with(&path, |w| {
            w.write_all(b"half")?;
            Err(std::io::Error::other("disk full"))
        })
        .unwrap_err();
        assert_eq!(err.to_string(), "disk full");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0, "something was left behind");
        write_bytes(&path, b"whole").unwrap();
        assert_eq!(std::fs::read(&path).unwrap(), b"whole");
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 1);
    }
}
