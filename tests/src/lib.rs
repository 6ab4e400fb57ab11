//! End-to-end tests across crates live in `tests/tests/`. This library is the one home of the
//! support every crate's tests and benches share (a dev-dependency of them all; it depends on
//! nothing, so no crate's build waits for it): where the shared data and the samples are, and
//! the process's peak memory.

use std::path::PathBuf;

/// The repository's root folder.
pub fn workspace_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).parent().expect("tests/ sits in the workspace").to_path_buf()
}

/// The project's shared folder (recordings, fixtures, design notes): `EVRECON_SHARED`, else
/// `../shared` beside the repository. Tests read it in place and never copy it.
pub fn shared_dir() -> PathBuf {
    std::env::var_os("EVRECON_SHARED").map(PathBuf::from).unwrap_or_else(|| workspace_dir().join("../shared"))
}

/// `shared_dir().join(rel)`, panicking with what is missing and how to point at it when it is
/// not there (a test that needs the shared data fails rather than skips).
pub fn shared(rel: &str) -> PathBuf {
    let path = shared_dir().join(rel);
    assert!(path.exists(), "the shared test data is missing: expected {} (set EVRECON_SHARED to the shared folder)", path.display());
    path
}

/// The shared folder, after checking that it holds `must_hold` (see [`shared`]).
pub fn shared_root(must_hold: &str) -> PathBuf {
    shared(must_hold);
    shared_dir()
}

/// The shipped samples folder, `samples/`.
pub fn samples_dir() -> PathBuf {
    workspace_dir().join("samples")
}

/// A shipped sample folder or file under `samples/`.
pub fn sample(rel: &str) -> PathBuf {
    samples_dir().join(rel)
}

/// Peak resident memory of this process so far (VmHWM), in MiB; NaN where /proc is absent.
pub fn peak_rss_mib() -> f64 {
    let status = std::fs::read_to_string("/proc/self/status").unwrap_or_default();
    status.lines().find(|l| l.starts_with("VmHWM")).and_then(|l| l.split_whitespace().nth(1)).and_then(|v| v.parse::<f64>().ok()).unwrap_or(f64::NAN) / 1024.0
}

/// The independent readers' folder, `target/validators/` (Python venv with plyfile, pycolmap,
/// numpy, rerun; Node with the glTF validator), panicking with how to install it when absent.
pub fn validators_dir() -> PathBuf {
    let dir = workspace_dir().join("target/validators");
    assert!(
        dir.join("venv/bin/python").is_file() && dir.join("node/validate.js").is_file(),
        "the independent readers are not installed in {}: run `scripts/install-validators` (needs PyPI and npm)",
        dir.display()
    );
    dir
}

/// Runs a Python script with the validators' interpreter; its stdout (panics with its output
/// when it fails).
pub fn python(script: &str) -> String {
    let out = std::process::Command::new(validators_dir().join("venv/bin/python")).arg("-c").arg(script).output().expect("run python");
    assert!(out.status.success(), "python failed:\n{}\n{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    String::from_utf8_lossy(&out.stdout).into_owned()
}
