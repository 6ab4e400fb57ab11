//! Simulator speed: the target is a 2 s, 346 x 260 recording of every scene family in under
//! 60 s on this machine (2 cores), and the `sim-regressions` box-clutter path (which once hung)
//! in under 10 s. Prints one table row per case: wall seconds, renders, events, render rate.
//!
//! `cargo bench -p evrecon-core --bench sim [-- SECONDS] [-- SEEDS]` (default 2 s, seeds 1 2 3).

use std::time::Instant;

use evrecon_sim::{SceneKind, SimConfig, simulate};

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
    for (name, scene) in
        [("street", SceneKind::Street), ("orbit", SceneKind::Orbit), ("room", SceneKind::Room), ("clutter", SceneKind::Clutter), ("random", SceneKind::Random)]
    {
        for &seed in &seeds {
            row(name, seed, &SimConfig::new(scene.clone(), seed, duration));
        }
    }
    // A mesh scene of ~10k triangles: 800 boxes of random size on a 20 m square, written as
    // PLY and simulated as `--scene mesh.ply` (the default orbit around its bounds).
    {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
        let mut b = evrecon_sim::scene::SceneBuilder::default();
        let m = evrecon_sim::scene::Material { color: [0.8; 3], pattern: evrecon_sim::scene::Pattern::Flat, seed: 0 };
        for _ in 0..800 {
            let (x, y) = (rng.random_range(-10.0..10.0f32), rng.random_range(-10.0..10.0f32));
            let (sx, sy, h) = (rng.random_range(0.1..0.6f32), rng.random_range(0.1..0.6f32), rng.random_range(0.1..2.0f32));
            b.cuboid([x, y, 0.0], [x + sx, y + sy, h], m);
        }
        let mesh = b.build([0.5; 3]).expect("mesh").mesh;
        let dir = tempfile::tempdir().expect("temp dir");
        let path = dir.path().join("boxes.ply");
        let mut f = std::io::BufWriter::new(std::fs::File::create(&path).expect("create"));
        mesh.write_ply(&mut f).expect("write");
        drop(f);
        row(&format!("mesh, {} triangles", mesh.triangles.len()), 1, &SimConfig::new(SceneKind::Mesh(path), 1, duration));
    }
    // The regression of ../shared/data/sim-regressions (a mesh and a path through it).
    let dir = evrecon_tests::shared_dir().join("data/sim-regressions");
    if dir.join("box-clutter.ply").is_file() {
        let mut config = SimConfig::new(SceneKind::Mesh(dir.join("box-clutter.ply")), 31, 0.5).with_resolution(168, 126);
        config.trajectory_file = Some(dir.join("box-clutter-path.txt"));
        row("sim-regressions box-clutter (0.5 s)", 31, &config);
    } else {
        println!("(no {}: the sim-regressions case is skipped)", dir.display());
    }
}
