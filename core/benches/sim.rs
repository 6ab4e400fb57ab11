//! Simulator speed: the target is a 2 s, 346 x 260 recording in under 60 s on this
//! machine. Prints one table row per scene: wall seconds, renders, events, render rate.
//!
//! `cargo bench -p evrecon-core --bench sim [-- SECONDS]` (default 2 s of each scene).

use std::time::Instant;

use evrecon_core::sim::{SceneKind, SimConfig, simulate};

fn main() {
    let duration: f64 = std::env::args().skip(1).find(|a| !a.starts_with("--")).and_then(|a| a.parse().ok()).unwrap_or(2.0);
    println!("rayon threads: {}", rayon::current_num_threads());
    println!("| scene | duration s | resolution | wall s | renders | events | renders/s | M events/s |");
    println!("|---|---|---|---|---|---|---|---|");
    for (name, scene) in [("street", SceneKind::Street), ("orbit", SceneKind::Orbit)] {
        let out = tempfile::tempdir().expect("temp dir");
        let config = SimConfig::new(scene, 7, duration);
        let start = Instant::now();
        let summary = simulate(&config, out.path(), |_| {}).expect("simulate");
        let wall = start.elapsed().as_secs_f64();
        println!(
            "| {name} | {duration} | {}x{} | {wall:.1} | {} | {} | {:.1} | {:.2} |",
            config.camera.width,
            config.camera.height,
            summary.renders,
            summary.events,
            summary.renders as f64 / wall,
            summary.events as f64 / wall / 1e6
        );
    }
}
