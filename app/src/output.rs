//! Output folders that appear complete or not at all: everything is written into a staging
//! folder beside the target and renamed into place at the end.

use std::path::{Path, PathBuf};

use anyhow::Context;

use crate::user_error;

/// A staging folder for an output folder.
pub struct StagedDir {
    target: PathBuf,
    staging: PathBuf,
    committed: bool,
}

impl StagedDir {
    /// Prepares `target`: refuses an existing one unless `force`.
    pub fn create(target: &Path, force: bool) -> anyhow::Result<Self> {
        if target.exists() && !force {
            return Err(user_error(format!("output folder {} exists; pass --force to replace it", target.display())));
        }
        let name = target.file_name().ok_or_else(|| user_error(format!("output path {} has no folder name", target.display())))?;
        let parent = match target.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        std::fs::create_dir_all(&parent).with_context(|| format!("creating {}", parent.display()))?;
        let staging = parent.join(format!(".{}.partial-{}", name.to_string_lossy(), std::process::id()));
        if staging.exists() {
            std::fs::remove_dir_all(&staging).ok();
        }
        std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
        Ok(Self { target: target.to_path_buf(), staging, committed: false })
    }

    /// Where to write the files.
    pub fn path(&self) -> &Path {
        &self.staging
    }

    /// Moves the finished folder into place (replacing an old one when forced).
    pub fn commit(mut self) -> anyhow::Result<PathBuf> {
        if self.target.exists() {
            std::fs::remove_dir_all(&self.target).with_context(|| format!("removing the old {}", self.target.display()))?;
        }
        std::fs::rename(&self.staging, &self.target).with_context(|| format!("moving the output into {}", self.target.display()))?;
        self.committed = true;
        Ok(self.target.clone())
    }
}

impl Drop for StagedDir {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}
