//! The shipped samples are exactly what the documented command makes (the simulator is
//! deterministic), and our readers decode them.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};

use evrecon_sim::{self as sim, SceneKind, SimConfig};

fn samples() -> PathBuf {
    evrecon_tests::samples_dir()
}

fn regenerate(scene: SceneKind, seed: u64, out: &Path) {
    // The flags of samples/README.md: --duration 1.25 --resolution 168x126 --fps 10 --contrast 0.4
    let mut cfg = SimConfig::new(scene, seed, 1.25).with_resolution(168, 126);
    cfg.frame_rate_hz = 10.0;
    cfg.events.c_pos = 0.4;
    cfg.events.c_neg = 0.4;
    cfg.shake_rad = 0.23f64.to_radians();
    sim::simulate(&cfg, out, |_| {}).unwrap();
}

#[test]
fn samples_regenerate_byte_for_byte() {
    for (name, scene, seed) in [("street", SceneKind::StreetV1, 7), ("orbit", SceneKind::OrbitV1, 3)] {
        let shipped = samples().join(name);
        assert!(shipped.join("events.raw").is_file(), "missing sample {}", shipped.display());
        let dir = tempfile::tempdir().unwrap();
        regenerate(scene, seed, dir.path());
        for f in ["events.raw", "poses.txt", "frames.txt", "intrinsics.toml", "scene.toml", "mesh.ply", "depth/000006.npy", "frames/000012.png"] {
            let a = std::fs::read(shipped.join(f)).unwrap();
            let b = std::fs::read(dir.path().join(f)).unwrap();
            assert!(a == b, "samples/{name}/{f} differs from a fresh simulation");
        }
        let mut s = evrecon_core::events::open(shipped.join("events.raw")).unwrap();
        let n = s.read_all().unwrap().len();
        assert!(n > 100_000, "{name}: {n} events");
        let size: u64 = walk(&shipped);
        assert!(size < 5 << 20, "{name} is {size} bytes, over 5 MB");
    }
}

fn walk(p: &Path) -> u64 {
    std::fs::read_dir(p)
        .unwrap()
        .map(|e| {
            let e = e.unwrap();
            if e.file_type().unwrap().is_dir() { walk(&e.path()) } else { e.metadata().unwrap().len() }
        })
        .sum()
}
