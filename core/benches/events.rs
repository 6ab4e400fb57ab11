//! Decode and frame-building throughput, and peak memory while streaming a large EVT3 file.
//!
//! `cargo bench -p evrecon-core --bench events` prints a table. Set `EVRECON_BENCH_GB` to
//! change the size of the generated EVT3 file (default 1 GB); peak memory is the process's
//! VmHWM from /proc (Linux). With `EVRECON_H5PY_PYTHON` set to a Python with h5py, hdf5plugin
//! and numpy, a whole 52 M-event DSEC-layout file is also read by h5py beside our stream.
//! `-- frames [NAMES]` runs the frame tables only (the decode tables skipped), for the
//! representations named (`tencode voxel ...`; all when none is).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};
use std::time::Instant;

use evrecon_core::events::{self, EventBatch, Evt3Writer};
use evrecon_core::repr::{FrameBuilder, PixelMap, Representation, WindowSchedule, Windows};

fn shared() -> PathBuf {
    evrecon_tests::shared_dir()
}

/// Decodes `path` `reps` times; returns (events, best seconds).
fn time_decode(path: &Path, reps: usize) -> (u64, f64) {
    let mut best = f64::INFINITY;
    let mut n = 0;
    let mut batch = EventBatch::default();
    for _ in 0..reps {
        let start = Instant::now();
        let mut s = events::open(path).unwrap();
        n = 0;
        while s.next_batch(&mut batch).unwrap() {
            n += batch.len() as u64;
        }
        best = best.min(start.elapsed().as_secs_f64());
    }
    (n, best)
}

/// Writes a synthetic EVT3 file of about `bytes` bytes: a moving edge over a 1280x720 sensor
/// at ~30 M events/s, in sensor-like vector runs.
fn make_evt3(path: &Path, bytes: u64) -> u64 {
    let file = std::io::BufWriter::with_capacity(1 << 22, std::fs::File::create(path).unwrap());
    let mut w = Evt3Writer::new(file, 1280, 720).unwrap();
    let mut batch = EventBatch::with_capacity(1 << 20);
    let mut n = 0u64;
    let mut t = 0i64;
    let mut rng = 0x9E3779B97F4A7C15u64;
    loop {
        batch.clear();
        while batch.len() < (1 << 20) {
            t += 1;
            for _ in 0..30 {
                rng ^= rng << 13;
                rng ^= rng >> 7;
                rng ^= rng << 17;
                let y = (rng % 720) as u16;
                let x0 = ((rng >> 20) % 1268) as u16;
                let p = ((rng >> 40) & 1) as u8;
                let run = 1 + ((rng >> 44) % 4) as u16;
                for k in 0..run {
                    batch.push(t, x0 + k * 3, y, p);
                }
            }
            // Sort one timestamp's events by row so vector runs form.
            let len = batch.len();
            let start = len - (0..len).rev().take_while(|&i| batch.t[i] == t).count();
            let mut idx: Vec<usize> = (start..len).collect();
            idx.sort_by_key(|&i| (batch.y[i], batch.p[i], batch.x[i]));
            let rows: Vec<_> = idx.iter().map(|&i| (batch.x[i], batch.y[i], batch.p[i])).collect();
            for (k, (x, y, p)) in rows.into_iter().enumerate() {
                batch.x[start + k] = x;
                batch.y[start + k] = y;
                batch.p[start + k] = p;
            }
        }
        w.write_batch(&batch).unwrap();
        n += batch.len() as u64;
        if std::fs::metadata(path).map(|m| m.len()).unwrap_or(0) >= bytes {
            break;
        }
    }
    w.finish().unwrap();
    n
}

/// A whole DSEC-layout file of 52 M events (the shared file tiled 100 times with DSEC's codec)
/// read by our stream and by h5py + hdf5plugin, alternating three times (issue 18). Runs where
/// `EVRECON_H5PY_PYTHON` names a Python with h5py, hdf5plugin and numpy; the h5py side is
/// `dsec_vs_h5py.py`, which `scripts/bench-dsec-vs-h5py` also uses.
fn dsec_beside_h5py(src: &Path) {
    let Some(python) = std::env::var_os("EVRECON_H5PY_PYTHON") else {
        println!();
        println!("(DSEC beside h5py: set EVRECON_H5PY_PYTHON to a Python with h5py, hdf5plugin and numpy)");
        return;
    };
    if !src.exists() {
        println!("(DSEC beside h5py: {} is missing)", src.display());
        return;
    }
    let script = Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/dsec_vs_h5py.py");
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("dsec-big.h5");
    let python_run = |args: &[&std::ffi::OsStr]| -> String {
        let out = std::process::Command::new(&python).arg(&script).args(args).output().unwrap();
        assert!(out.status.success(), "{}: {}", script.display(), String::from_utf8_lossy(&out.stderr));
        String::from_utf8(out.stdout).unwrap()
    };
    python_run(&[std::ffi::OsStr::new("tile"), src.as_os_str(), big.as_os_str(), std::ffi::OsStr::new("100")]);
    println!();
    println!("| DSEC-layout file, whole (52 M events, Blosc zstd) | run | seconds | M events/s |");
    println!("|---|---|---|---|");
    for run in 1..=3 {
        let started = Instant::now();
        let printed = python_run(&[std::ffi::OsStr::new("read"), big.as_os_str()]);
        let whole = started.elapsed().as_secs_f64();
        let mut fields = printed.split_whitespace();
        let n: f64 = fields.next().unwrap().parse().unwrap();
        let read: f64 = fields.next().unwrap().parse().unwrap();
        println!("| h5py + hdf5plugin, read (whole process) | {run} | {read:.3} ({whole:.3}) | {:.1} ({:.1}) |", n / read / 1e6, n / whole / 1e6);
        let (events, s) = time_decode(&big, 1);
        println!("| evrecon stream (open, decode, check every event) | {run} | {s:.3} | {:.1} |", events as f64 / s / 1e6);
    }
}

fn main() {
    if std::env::args().any(|a| a == "--list") {
        return;
    }
    let data = shared().join("data");
    let frames_only = std::env::args().skip(1).any(|a| a == "frames");
    println!("| input | format | events | best of 5 (s) | M events/s |");
    println!("|---|---|---|---|---|");
    for (rel, format) in if frames_only {
        &[][..]
    } else {
        &[
            ("expelliarmus/evt3_sample.raw", "evt3"),
            ("expelliarmus/evt2_sample.raw", "evt2"),
            ("faery/evt2.raw", "evt2"),
            ("tonic/sample.aedat4", "aedat4 (lz4)"),
            ("derived/dsec_layout_blosc_zstd_from_faery_evt2.h5", "dsec h5 (blosc zstd)"),
            ("tonic/sample_ncars.dat", "dat"),
            ("tub-rip-ecd-rotation/boxes_rotation/events.txt", "text"),
            ("expelliarmus/evt3_sample.npy", "npy"),
        ][..]
    } {
        let path = data.join(rel);
        if !path.exists() {
            println!("| {rel} | {format} | missing ../shared | - | - |");
            continue;
        }
        let (n, s) = time_decode(&path, 5);
        println!("| {rel} | {format} | {n} | {s:.4} | {:.1} |", n as f64 / s / 1e6);
    }

    if !frames_only {
        dsec_beside_h5py(&data.join("derived/dsec_layout_blosc_zstd_from_faery_evt2.h5"));
    }

    let gb: f64 = std::env::var("EVRECON_BENCH_GB").ok().and_then(|v| v.parse().ok()).unwrap_or(1.0);
    let dir = tempfile::tempdir().unwrap();
    let big = dir.path().join("big.raw");
    let t = Instant::now();
    let written = make_evt3(&big, (gb * 1e9) as u64);
    let size = std::fs::metadata(&big).unwrap().len();
    eprintln!("generated {:.2} GB EVT3 with {written} events in {:.1} s", size as f64 / 1e9, t.elapsed().as_secs_f64());
    let rss_before = evrecon_tests::peak_rss_mib();
    let (n, s) = time_decode(&big, 1);
    println!("| generated {:.2} GB | evt3 | {n} | {s:.3} | {:.1} |", size as f64 / 1e9, n as f64 / s / 1e6);
    println!();
    println!("peak RSS after generating: {rss_before:.0} MB; after streaming the whole file: {:.0} MB", evrecon_tests::peak_rss_mib());

    // Frame building: windows of 50 ms binned into the default representation and a voxel grid.
    println!();
    println!("| representation | frames | events | seconds | M events/s |");
    println!("|---|---|---|---|---|");
    for repr in [
        Representation::default(),
        Representation::Voxel { bins: 5 },
        Representation::TencodeRaw,
        Representation::Histogram,
        Representation::StackedHistogram { bins: 10 },
    ] {
        let named: Vec<String> = std::env::args().skip(1).filter(|a| Representation::from_name(a).is_some()).collect();
        if !named.is_empty() && !named.iter().any(|n| n == repr.name()) {
            continue;
        }
        let stream = events::open(&big).unwrap();
        let mut builder = FrameBuilder::new(repr, PixelMap::identity(1280, 720));
        let mut windows = Windows::new(stream, WindowSchedule::FixedRate { length_us: 50_000, start_us: None, end_us: Some(2_000_000) });
        let (mut frames, mut events_in, mut build_s) = (0, 0usize, 0.0);
        while let Some(w) = windows.next_window().unwrap() {
            let t = Instant::now();
            let f = builder.build(&w.events, w.t_start_us, w.t_end_us);
            build_s += t.elapsed().as_secs_f64();
            events_in += f.events;
            frames += 1;
        }
        println!("| {} | {frames} | {events_in} | {build_s:.3} | {:.1} |", repr.name(), events_in as f64 / build_s / 1e6);
    }
    // The same on real recordings (spatially coherent edges, unlike the random generated file).
    for (rel, w, h) in [("faery/evt2.raw", 640, 480), ("expelliarmus/evt2_sample.raw", 640, 480), ("expelliarmus/evt3_sample.raw", 1280, 720)] {
        let path = data.join(rel);
        if !path.exists() {
            continue;
        }
        let all = events::open(&path).unwrap().read_all().unwrap();
        for repr in [Representation::default(), Representation::Voxel { bins: 5 }] {
            let mut builder = FrameBuilder::new(repr, PixelMap::identity(w, h));
            let mut best = f64::INFINITY;
            for _ in 0..5 {
                let t = Instant::now();
                let f = builder.build(&all, all.t[0], all.t[all.len() - 1] + 1);
                best = best.min(t.elapsed().as_secs_f64());
                assert_eq!(f.events, all.len());
            }
            println!("| {} on {rel} (one window) | 1 | {} | {best:.4} | {:.1} |", repr.name(), all.len(), all.len() as f64 / best / 1e6);
        }
    }
    println!();
    println!("final peak RSS: {:.0} MB", evrecon_tests::peak_rss_mib());
}
