//! `evrecon batch`: many recordings, one `reconstruct` each, in a child process so that a
//! failure (bad file, out of memory, even a crash) is reported and the others go on.

use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::Instant;

use anyhow::Context;
use evrecon_core::sim_folder::SimFolder;
use serde_json::json;

use crate::cli::BatchArgs;
use crate::user_error;

/// File extensions of the recording formats evrecon reads.
const RECORDING_EXTENSIONS: &[&str] = &["raw", "dat", "aedat4", "aedat", "h5", "hdf5", "txt", "csv", "bin", "npy", "npz"];

/// Recordings in `dir`, sorted by name: simulator folders, files whose name says recording
/// (listed even when they turn out to be unreadable, so the summary names every file it
/// could not use, with its error), and other files whose contents are a recognised format.
fn recordings(dir: &Path) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(dir).map_err(|e| user_error(format!("{}: {e}", dir.display())))? {
        let p = e?.path();
        let hidden = p.file_name().is_some_and(|n| n.to_string_lossy().starts_with('.'));
        if hidden {
            continue;
        }
        let named_like_one = p.extension().and_then(|e| e.to_str()).is_some_and(|e| RECORDING_EXTENSIONS.contains(&e.to_ascii_lowercase().as_str()));
        if SimFolder::is_sim_folder(&p) || (p.is_file() && (named_like_one || evrecon_core::events::detect_format(&p).is_ok())) {
            out.push(p);
        }
    }
    out.sort();
    Ok(out)
}

/// "killed by signal N" for a child stopped by a signal (SIGKILL, the OOM killer).
#[cfg(unix)]
fn killed_by(status: &std::process::ExitStatus) -> Option<String> {
    use std::os::unix::process::ExitStatusExt;
    status.signal().map(|s| format!("killed by signal {s}{}", if s == 9 { " (SIGKILL: out of memory, or killed)" } else { "" }))
}

#[cfg(not(unix))]
fn killed_by(_: &std::process::ExitStatus) -> Option<String> {
    None
}

/// Entry point of `evrecon batch`.
pub fn batch(args: BatchArgs, quiet: bool) -> anyhow::Result<()> {
    let inputs = recordings(&args.input)?;
    if inputs.is_empty() {
        return Err(user_error(format!("{}: no recordings or simulator folders found", args.input.display())));
    }
    std::fs::create_dir_all(&args.out).with_context(|| format!("creating {}", args.out.display()))?;
    let exe = std::env::current_exe().context("locating the evrecon binary")?;
    let mut rows = Vec::new();
    let mut failed = 0usize;
    for (k, input) in inputs.iter().enumerate() {
        let stem = input.file_stem().unwrap_or_default().to_string_lossy().to_string();
        let out_dir = args.out.join(&stem);
        if args.resume && out_dir.join("report.json").is_file() {
            rows.push(json!({ "recording": stem, "status": "skipped (done)" }));
            continue;
        }
        if !quiet {
            eprintln!("[{}/{}] {}", k + 1, inputs.len(), input.display());
        }
        let start = Instant::now();
        let out = Command::new(&exe)
            .arg("--quiet")
            .arg("reconstruct")
            .arg(input)
            .arg("--out")
            .arg(&out_dir)
            .arg("--force")
            .arg("--json")
            .args(&args.reconstruct_args)
            .output()
            .with_context(|| format!("starting {}", exe.display()))?;
        let seconds = start.elapsed().as_secs_f64();
        let summary: serde_json::Value = if out.status.success() { serde_json::from_slice(&out.stdout).unwrap_or_default() } else { serde_json::Value::Null };
        let warnings = summary["warnings"].as_array().map_or(0, |w| w.len());
        if out.status.success() && summary["points"].as_u64().is_some_and(|n| n > 0) {
            rows.push(json!({ "recording": stem, "status": "ok", "seconds": seconds, "frames": summary["frames"], "points": summary["points"], "warnings": warnings }));
        } else if out.status.success() {
            // A run that gives no points has nothing to show: a failure, with its reason.
            failed += 1;
            let reason = summary["warnings"].as_array().and_then(|w| w.first()).and_then(|w| w.as_str()).unwrap_or("no frame gave a valid depth");
            rows.push(json!({ "recording": stem, "status": "failed", "seconds": seconds, "frames": summary["frames"], "points": 0, "warnings": warnings, "error": format!("no points: {reason}") }));
        } else {
            failed += 1;
            let said = String::from_utf8_lossy(&out.stderr).lines().rfind(|l| l.contains("error")).map(|l| l.trim().to_string());
            let err = said.unwrap_or_else(|| killed_by(&out.status).unwrap_or_else(|| "failed".into()));
            rows.push(json!({ "recording": stem, "status": "failed", "exit_code": out.status.code(), "seconds": seconds, "error": err }));
        }
    }
    let mut md = String::from("| recording | status | frames | points | warnings | seconds | error |\n|---|---|---|---|---|---|---|\n");
    for r in &rows {
        let cell = |k: &str| r.get(k).filter(|v| !v.is_null()).map_or(String::new(), |v| v.as_str().map_or(v.to_string(), str::to_string));
        let secs = r["seconds"].as_f64().map_or(String::new(), |s| format!("{s:.1}"));
        md.push_str(&format!(
            "| {} | {} | {} | {} | {} | {} | {} |\n",
            cell("recording"),
            cell("status"),
            cell("frames"),
            cell("points"),
            cell("warnings"),
            secs,
            cell("error")
        ));
    }
    let summary = json!({ "recordings": rows, "failed": failed });
    evrecon_export::write_atomic(&args.out.join("summary.json"), |w| {
        std::io::Write::write_all(w, serde_json::to_string_pretty(&summary).unwrap_or_default().as_bytes())
    })?;
    evrecon_export::write_atomic(&args.out.join("summary.md"), |w| std::io::Write::write_all(w, md.as_bytes()))?;
    if !quiet {
        print!("{md}");
    }
    if failed > 0 {
        return Err(anyhow::anyhow!("{failed} of {} recordings failed (see {})", inputs.len(), args.out.join("summary.md").display()));
    }
    Ok(())
}
