//! The fuzz targets' smoke run, on the stable toolchain inside the test command: every target
//! replays its committed corpus (`fuzz/corpus/TARGET/`) and the regressions found so far
//! (`fuzz/regressions/TARGET/`), then runs random mutations of the corpus for
//! `EVRECON_FUZZ_SMOKE_SECONDS` (default 1) seconds. Any panic fails the test and leaves the
//! input in `target/fuzz-smoke-failures/` for `cargo fuzz run TARGET FILE`. The long,
//! coverage-guided runs are `scripts/fuzz` (FUZZING.md).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::path::{Path, PathBuf};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use evrecon_fuzzing::{TARGETS, Target, run};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

fn fuzz_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz")
}

fn files(dir: &Path) -> Vec<(PathBuf, Vec<u8>)> {
    let Ok(entries) = std::fs::read_dir(dir) else { return Vec::new() };
    let mut paths: Vec<PathBuf> = entries.filter_map(|e| e.ok()).map(|e| e.path()).filter(|p| p.is_file()).collect();
    paths.sort();
    paths.into_iter().map(|p| (p.clone(), std::fs::read(&p).unwrap())).collect()
}

/// One execution; a panic is saved for reproduction and reported. An input that takes longer
/// than `SLOW` (the debug build is ~20x slower than libFuzzer's -timeout=2 release build) is
/// reported too: the work must be bounded by the data.
fn execute(target: &Target, data: &[u8], what: &str) -> Result<(), String> {
    const SLOW: Duration = Duration::from_secs(20);
    let start = Instant::now();
    *RUNNING.lock().unwrap() = Some((target.name, data.to_vec(), start));
    let panicked = catch_unwind(AssertUnwindSafe(|| run(target, data))).is_err();
    *RUNNING.lock().unwrap() = None;
    let took = start.elapsed();
    if !panicked && took < SLOW {
        return Ok(());
    }
    let saved = save_failure(&format!("{}-{:016x}", target.name, fingerprint(data)), data);
    let how = if panicked { "panicked".to_string() } else { format!("took {took:?}") };
    Err(format!("fuzz target {} {how} on {what}; input saved as {} (reproduce: cargo fuzz run {} FILE)", target.name, saved.display(), target.name))
}

/// Keeps a failing input as `target/fuzz-smoke-failures/NAME` for reproduction.
fn save_failure(name: &str, data: &[u8]) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/fuzz-smoke-failures");
    std::fs::create_dir_all(&dir).unwrap();
    let saved = dir.join(name);
    std::fs::write(&saved, data).unwrap();
    saved
}

/// The input being run, for the watchdog.
static RUNNING: Mutex<Option<(&'static str, Vec<u8>, Instant)>> = Mutex::new(None);

/// An input that never returns would stall the test command without a word: after `HANG` on
/// one input, save it and stop the process with a message.
fn start_watchdog() {
    const HANG: Duration = Duration::from_secs(120);
    std::thread::spawn(|| {
        loop {
            std::thread::sleep(Duration::from_secs(1));
            let guard = RUNNING.lock().unwrap();
            if let Some((name, data, since)) = guard.as_ref().filter(|(_, _, since)| since.elapsed() > HANG) {
                let saved = save_failure(&format!("{name}-hang-{:016x}", fingerprint(data)), data);
                eprintln!("fuzz target {name} has not returned after {:?} on one input; input saved as {}", since.elapsed(), saved.display());
                std::process::exit(1);
            }
        }
    });
}

fn fingerprint(data: &[u8]) -> u64 {
    // FNV-1a: a stable name for a saved input.
    data.iter().fold(0xcbf2_9ce4_8422_2325u64, |h, &b| (h ^ b as u64).wrapping_mul(0x0100_0000_01b3))
}

/// libFuzzer-style byte mutations: bit flips, interesting values, truncation, insertion,
/// deletion, duplication and splicing with another corpus entry.
fn mutate(rng: &mut ChaCha8Rng, corpus: &[(PathBuf, Vec<u8>)]) -> Vec<u8> {
    const INTERESTING: [u64; 8] = [0, 1, 0x7f, 0x80, 0xff, 0xffff, 0x7fff_ffff, u64::MAX];
    let mut data = corpus[rng.random_range(0..corpus.len())].1.clone();
    for _ in 0..rng.random_range(1..=4) {
        let len = data.len();
        match rng.random_range(0..8) {
            0 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] ^= 1 << rng.random_range(0..8);
            }
            1 if len > 0 => {
                let i = rng.random_range(0..len);
                data[i] = rng.random();
            }
            2 if len >= 8 => {
                let i = rng.random_range(0..=len - 8);
                let width = [1, 2, 4, 8][rng.random_range(0..4)];
                let v = INTERESTING[rng.random_range(0..INTERESTING.len())].to_le_bytes();
                data[i..i + width].copy_from_slice(&v[..width]);
            }
            3 if len > 0 => data.truncate(rng.random_range(0..len)),
            4 => {
                let i = rng.random_range(0..=len);
                let n = rng.random_range(1..=16);
                let bytes: Vec<u8> = (0..n).map(|_| rng.random()).collect();
                data.splice(i..i, bytes);
            }
            5 if len > 1 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..=len.min(a + 64));
                data.drain(a..b);
            }
            6 if len > 1 => {
                let a = rng.random_range(0..len);
                let b = rng.random_range(a..=len.min(a + 64));
                let piece = data[a..b].to_vec();
                let at = rng.random_range(0..=len);
                data.splice(at..at, piece);
            }
            7 => {
                let other = &corpus[rng.random_range(0..corpus.len())].1;
                let cut = rng.random_range(0..=data.len());
                let from = rng.random_range(0..=other.len());
                data.truncate(cut);
                data.extend_from_slice(&other[from..]);
            }
            _ => {}
        }
    }
    data
}

#[test]
fn every_fuzz_target_survives_its_corpus_and_mutations() {
    let seconds: f64 = std::env::var("EVRECON_FUZZ_SMOKE_SECONDS").ok().and_then(|s| s.parse().ok()).unwrap_or(1.0);
    start_watchdog();
    let mut report = Vec::new();
    let mut failures = Vec::new();
    for (i, target) in TARGETS.iter().enumerate() {
        let corpus = files(&fuzz_dir().join("corpus").join(target.name));
        assert!(!corpus.is_empty(), "fuzz/corpus/{} is empty or missing: every target needs seeds (scripts/fuzz-seeds)", target.name);
        let regressions = files(&fuzz_dir().join("regressions").join(target.name));
        // Every target runs to the end of its time (or its first failure), so one test run
        // reports every target that fails.
        let mut result: Result<(), String> = corpus.iter().chain(&regressions).try_for_each(|(path, data)| execute(target, data, &path.display().to_string()));
        let mut rng = ChaCha8Rng::seed_from_u64(i as u64);
        let start = Instant::now();
        let mut executions = 0u64;
        while result.is_ok() && start.elapsed().as_secs_f64() < seconds {
            let data = mutate(&mut rng, &corpus);
            result = execute(target, &data, &format!("mutant {executions} of its corpus"));
            executions += 1;
        }
        report.push(format!("{:<20} {:>4} seeds {:>3} regressions {:>7} mutants", target.name, corpus.len(), regressions.len(), executions));
        failures.extend(result.err());
    }
    println!("{}", report.join("\n"));
    assert!(failures.is_empty(), "{} fuzz target(s) failed:\n{}", failures.len(), failures.join("\n"));
}
