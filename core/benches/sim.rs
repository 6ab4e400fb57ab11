//! Simulator speed: the target is a 2 s, 346 x 260 recording of every scene family in under
//! 60 s on this machine (2 cores), and the `sim-regressions` box-clutter path (which once hung)
//! in under 10 s. Prints one table row per case: wall seconds, renders, events, render rate.
//!
//! `cargo bench -p evrecon-core --bench sim [-- SECONDS] [-- SEEDS]` (default 2 s, seeds 1 2 3).

use std::path::PathBuf;
use std::time::Instant;

use evrecon_core::sim::{SceneKind, SimConfig, simulate};

fn main() {
    let numbers: Vec<f64> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).filter_map(|a| a.parse().ok()).collect();
    let duration = numbers.first().copied().unwrap_or(2.0);
    let seeds: Vec<u64> = if numbers.len() > 1 { numbers[1..].iter().map(|s| *s as u64).collect() } else { vec![1, 2, 3] };
    println!("rayon threads: {}", rayon::current_num_threads());
    println!("| scene | seed | duration s | resolution | wall s | renders | events | renders/s | M events/s |");
    println!("|---|---|---|---|---|---|---|---|---|");
    let row = |name: &str, seed: u64, config: &SimConfig| {
        let out = tempfile::tempdir().expect("temp dir");
        let start = Instant::now();
        let summary = simulate(config, out.path(), |_| {}).expect("simulate");
        let wall = start.elapsed().as_secs_f64();
        println!(
            "| {name} | {seed} | {} | {}x{} | {wall:.1} | {} | {} | {:.1} | {:.2} |",
            config.duration_s,
            config.camera.width,
            config.camera.height,
            summary.renders,
            summary.events,
            summary.renders as f64 / wall,
            summary.events as f64 / wall / 1e6
        );
    };
    for (name, scene) in [
        ("street", SceneKind::Street),
        ("orbit", SceneKind::Orbit),
        ("room", SceneKind::Room),
        ("clutter", SceneKind::Clutter),
        ("random", SceneKind::Random),
    ] {
        for &seed in &seeds {
            row(name, seed, &SimConfig::new(scene.clone(), seed, duration));
        }
    }
    // The regression of ../shared/data/sim-regressions (a mesh and a path through it).
    let shared = std::env::var_os("EVRECON_SHARED").map(PathBuf::from).unwrap_or_else(|| PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../../shared"));
    let dir = shared.join("data/sim-regressions");
    if dir.join("box-clutter.ply").is_file() {
        let mut config = SimConfig::new(SceneKind::Mesh(dir.join("box-clutter.ply")), 31, 0.5).with_resolution(168, 126);
        config.trajectory_file = Some(dir.join("box-clutter-path.txt"));
        row("sim-regressions box-clutter (0.5 s)", 31, &config);
    } else {
        println!("(no {}: the sim-regressions case is skipped)", dir.display());
    }
}
