//! Output folders that appear complete or not at all: everything is written into a staging
//! folder beside the target and renamed into place at the end. A run that is stopped (Ctrl-C,
//! SIGTERM, SIGHUP) removes its staging folders before it exits, and a staging folder left by
//! a process that no longer runs (killed with SIGKILL, a crash of the machine) is removed by
//! the next run that writes beside it.

use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::Context;

use crate::user_error;

/// Staging folders of this process that are not committed yet: what a stop signal removes.
static LIVE_STAGING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// Removes every live staging folder (a stop signal arrived).
fn remove_live_staging() {
    let dirs = LIVE_STAGING.lock().map(|d| d.clone()).unwrap_or_default();
    // Other threads may still be writing into them: retry until they are gone.
    for d in dirs {
        for _ in 0..20 {
            if std::fs::remove_dir_all(&d).is_ok() || !d.exists() {
                break;
            }
            std::thread::sleep(std::time::Duration::from_millis(25));
        }
    }
}

/// Installs the stop-signal handler (once, at start-up): on SIGINT, SIGTERM or SIGHUP a thread
/// removes every live staging folder and exits with the shell's 128 + signal (130, 143, 129),
/// so that a stopped run leaves nothing behind and its caller can tell which signal it was.
#[cfg(unix)]
pub fn install_stop_handler() {
    use signal_hook::consts::{SIGHUP, SIGINT, SIGTERM};
    let Ok(mut signals) = signal_hook::iterator::Signals::new([SIGINT, SIGTERM, SIGHUP]) else {
        tracing::warn!("could not install the stop-signal handler: a stopped run may leave its .partial folder behind");
        return;
    };
    std::thread::spawn(move || {
        if let Some(signal) = signals.forever().next() {
            remove_live_staging();
            eprintln!("evrecon: stopped; partial output removed");
            std::process::exit(128 + signal);
        }
    });
}

/// Installs the stop-signal handler (once, at start-up): on Ctrl-C it removes every live
/// staging folder and exits 130.
#[cfg(not(unix))]
pub fn install_stop_handler() {
    let _ = ctrlc::set_handler(|| {
        remove_live_staging();
        eprintln!("evrecon: stopped; partial output removed");
        std::process::exit(130);
    });
}

/// Whether the process `pid` still runs (Linux: /proc; elsewhere it is assumed to, so that
/// nothing of a live run is ever removed).
fn process_alive(pid: u32) -> bool {
    if cfg!(target_os = "linux") { Path::new("/proc").join(pid.to_string()).exists() } else { true }
}

/// Removes `.NAME.partial-PID` folders in `parent` whose process is gone, saying so; returns
/// the PIDs of other live processes staging the same output.
fn remove_stale_staging(parent: &Path, name: &str) -> Vec<u32> {
    let prefix = format!(".{name}.partial-");
    let mut live = Vec::new();
    let Ok(entries) = std::fs::read_dir(parent) else { return live };
    for e in entries.flatten() {
        let file_name = e.file_name();
        let Some(pid) = file_name.to_str().and_then(|n| n.strip_prefix(&prefix)).and_then(|p| p.parse::<u32>().ok()) else { continue };
        if pid == std::process::id() {
            continue;
        }
        if process_alive(pid) {
            live.push(pid);
        } else {
            tracing::warn!("removing {}, left by a run (pid {pid}) that no longer runs", e.path().display());
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
    live
}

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
        if let Ok(mut live) = LIVE_STAGING.lock() {
            live.push(staging.clone());
        }
        std::fs::create_dir_all(&staging).with_context(|| format!("creating {}", staging.display()))?;
        let staged = Self { target: target.to_path_buf(), staging, committed: false };
        // The staging folders are the lock: looked at after ours exists, two runs started at
        // once both see the other and both refuse, and a later one sees the earlier one; never
        // do two runs write one output.
        if let Some(pid) = remove_stale_staging(&parent, &name.to_string_lossy()).first() {
            return Err(user_error(format!(
                "another evrecon run (pid {pid}) is writing {}; wait for it to finish, or stop it, then run again",
                target.display()
            )));
        }
        Ok(staged)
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
        if let Ok(mut live) = LIVE_STAGING.lock() {
            live.retain(|d| d != &self.staging);
        }
        if !self.committed {
            let _ = std::fs::remove_dir_all(&self.staging);
        }
    }
}
