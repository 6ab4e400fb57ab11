//! The hostile-file corpus through the command line: every recording seed of the fuzz corpus
//! and its regressions, each also cut at three places and with bytes overwritten at four
//! (deterministic positions), through `inspect` and `frames`. Every run must end in exit 0
//! (a readable file, or the complete events before a cut) or 2 (bad input, named), never a
//! panic, an abort or a signal, and a failed `frames` leaves no output folder. The histogram
//! of exit codes is printed (FUZZING.md quotes it).

#![cfg(unix)]

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_evrecon"))
}

/// The corpus folders of the event-recording readers.
const RECORDING_TARGETS: &[&str] = &["evt2", "evt3", "dat", "aedat2", "aedat4", "dsec", "mvsec", "monash", "nmnist", "npy", "npz", "text", "sniff"];

fn seeds() -> Vec<PathBuf> {
    let fuzz = Path::new(env!("CARGO_MANIFEST_DIR")).join("../fuzz");
    let mut out = Vec::new();
    for kind in ["corpus", "regressions"] {
        for target in RECORDING_TARGETS {
            let Ok(dir) = std::fs::read_dir(fuzz.join(kind).join(target)) else { continue };
            out.extend(dir.flatten().map(|e| e.path()).filter(|p| p.is_file()));
        }
    }
    out.sort();
    out
}

/// The file as it is, cut at a third, two thirds and one byte short, and with 4 bytes
/// overwritten (0x00, 0xff, 0x7f, 0x80) at positions drawn from a fixed hash.
fn variants(bytes: &[u8]) -> Vec<(String, Vec<u8>)> {
    let n = bytes.len();
    let mut out = vec![("as is".to_string(), bytes.to_vec())];
    for (name, len) in [("cut at 1/3", n / 3), ("cut at 2/3", 2 * n / 3), ("one byte short", n.saturating_sub(1))] {
        out.push((name.to_string(), bytes[..len].to_vec()));
    }
    for (k, value) in [0x00u8, 0xff, 0x7f, 0x80].into_iter().enumerate() {
        if n == 0 {
            break;
        }
        let mut m = bytes.to_vec();
        let mut h = (k as u64 + 1).wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ n as u64;
        for _ in 0..4 {
            h ^= h >> 31;
            h = h.wrapping_mul(0xBF58_476D_1CE4_E5B9);
            let at = (h % n as u64) as usize;
            m[at] = value;
        }
        out.push((format!("4 bytes set to {value:#04x}"), m));
    }
    out
}

#[test]
fn hostile_recordings_exit_0_or_2_and_leave_nothing_behind() {
    let tmp = tempfile::tempdir().unwrap();
    let files = seeds();
    assert!(files.len() >= 20, "the fuzz corpus is missing: {} seed files", files.len());
    let mut histogram: BTreeMap<(String, String), usize> = BTreeMap::new();
    let mut bad = Vec::new();
    let mut count = 0;
    for seed in &files {
        let bytes = std::fs::read(seed).unwrap();
        for (k, (what, data)) in variants(&bytes).into_iter().enumerate() {
            // The seed's name and extension, so that format detection sees what a user's file shows.
            let path = tmp.path().join(format!("{k}-{}", seed.file_name().unwrap().to_string_lossy()));
            std::fs::write(&path, &data).unwrap();
            count += 1;
            let out_dir = tmp.path().join(format!("frames-{count}"));
            for (command, run) in [
                ("inspect", bin().arg("inspect").arg(&path).output().unwrap()),
                ("frames", bin().args(["-q", "frames", "--no-png"]).arg(&path).arg("--out").arg(&out_dir).output().unwrap()),
            ] {
                let code =
                    run.status.code().map_or_else(|| format!("signal {:?}", std::os::unix::process::ExitStatusExt::signal(&run.status)), |c| c.to_string());
                *histogram.entry((command.to_string(), code.clone())).or_default() += 1;
                let stderr = String::from_utf8_lossy(&run.stderr);
                if !matches!(code.as_str(), "0" | "2") || stderr.contains("panicked") {
                    bad.push(format!("{command} {} ({what}): exit {code}: {stderr}", seed.display()));
                }
                if command == "frames" && code != "0" && out_dir.exists() {
                    bad.push(format!("frames {} ({what}) failed and left {}", seed.display(), out_dir.display()));
                }
            }
            let _ = std::fs::remove_dir_all(&out_dir);
            std::fs::remove_file(&path).unwrap();
        }
    }
    println!("{} hostile files from {} seeds; exit codes:", count, files.len());
    for ((command, code), n) in &histogram {
        println!("  {command:8} exit {code:>3}: {n}");
    }
    assert!(bad.is_empty(), "{} runs misbehaved:\n{}", bad.len(), bad.join("\n"));
}
