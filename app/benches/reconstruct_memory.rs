//! Peak memory of `evrecon reconstruct` against recording length: the shipped street sample's
//! events looped 1, 4 and 16 times (2 s each, time-shifted, written as EVT3) through the
//! network path at 504 x 252, so each frame's geometry is ~1.4 MB. Memory should stay flat:
//! frames are spilled to disk as they are made and every later pass reads them one by one.
//!
//! `cargo bench -p evrecon --bench reconstruct_memory [-- LOOPS... --FLAGS]` (needs /usr/bin/time;
//! `EVRECON_BIN` runs another build of the binary instead, e.g. an older one to compare).

use std::path::PathBuf;
use std::process::Command;

use evrecon_core::events::{self, EventBatch, Evt3Writer};

fn main() {
    let loops: Vec<usize> = {
        let given: Vec<usize> = std::env::args().skip(1).filter_map(|a| a.parse().ok()).collect();
        if given.is_empty() { vec![1, 4, 16] } else { given }
    };
    // Other `--flags` go to `evrecon reconstruct` (e.g. --no-rrd --no-mesh); cargo's --bench is not one.
    let extra: Vec<String> = std::env::args().skip(1).filter(|a| a.starts_with("--") && a != "--bench").collect();
    let bin = std::env::var_os("EVRECON_BIN").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_BIN_EXE_evrecon")));
    if !std::path::Path::new("/usr/bin/time").exists() {
        eprintln!("this bench reads peak RSS through /usr/bin/time (Debian package `time`), which is missing");
        std::process::exit(1);
    }
    let street = evrecon_tests::sample("street");
    let mut source = events::open(street.join("events.raw")).expect("samples/street/events.raw");
    let geometry = source.info().geometry.expect("EVT3 header has the geometry");
    let all = source.read_all().expect("decode the street sample");
    let span = all.t.last().copied().unwrap_or(0) - all.t.first().copied().unwrap_or(0) + 1;
    let tmp = tempfile::tempdir().expect("temp dir");
    // EVRECON_BENCH_DIR keeps the looped recordings (to rerun one by hand).
    let dir_path = std::env::var_os("EVRECON_BENCH_DIR").map(PathBuf::from).unwrap_or_else(|| tmp.path().to_path_buf());
    std::fs::create_dir_all(&dir_path).expect("bench dir");
    println!("binary: {}, extra flags: {extra:?}", bin.display());
    println!("| loops | recording s | events | frames | peak RSS MB | wall s |");
    println!("|---|---|---|---|---|---|");
    for n in loops {
        let path = dir_path.join(format!("street-x{n}.raw"));
        {
            let file = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
            let mut w = Evt3Writer::new(file, geometry.width as u16, geometry.height as u16).expect("header");
            for k in 0..n {
                let mut b = EventBatch::default();
                for i in 0..all.len() {
                    b.push(all.t[i] + k as i64 * span, all.x[i], all.y[i], all.p[i]);
                }
                w.write_batch(&b).expect("write");
            }
            w.finish().expect("finish");
        }
        let out = dir_path.join(format!("out-{n}"));
        let output = Command::new("/usr/bin/time")
            .args(["-f", "%M %e"])
            .arg(&bin)
            .arg("reconstruct")
            .arg(&path)
            .args(["--calib"])
            .arg(street.join("intrinsics.toml"))
            .args(["--resolution", "504x252", "--quiet", "--json"])
            .args(&extra)
            .arg("--out")
            .arg(&out)
            .output()
            .expect("run evrecon");
        let stderr = String::from_utf8_lossy(&output.stderr);
        assert!(output.status.success(), "evrecon failed: {stderr}");
        let last = stderr.lines().last().unwrap_or_default().to_string();
        let mut fields = last.split_whitespace();
        let rss_kb: f64 = fields.next().and_then(|v| v.parse().ok()).expect("peak RSS from /usr/bin/time");
        let wall: f64 = fields.next().and_then(|v| v.parse().ok()).expect("wall time from /usr/bin/time");
        let summary: serde_json::Value = serde_json::from_slice(&output.stdout).expect("--json summary");
        println!("| {n} | {:.0} | {} | {} | {:.0} | {wall:.1} |", n as f64 * span as f64 * 1e-6, all.len() * n, summary["frames"], rss_kb / 1024.0);
        std::fs::remove_dir_all(&out).ok();
    }
}
