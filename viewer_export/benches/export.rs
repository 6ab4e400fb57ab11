//! Writer throughput: 10 M points to binary PLY and to GLB (goal >= 200 MB/s each on this
//! machine), written to a temporary folder on the same disk.
//!
//! `cargo bench -p evrecon-export --bench export [-- POINTS]`.

use std::time::Instant;

use evrecon_core::geometry::PointCloud;
use evrecon_export::glb::{GlbContent, write_glb};
use evrecon_export::ply::{PlyEncoding, write_point_cloud};

fn main() {
    let n: usize = std::env::args().skip(1).find(|a| !a.starts_with("--")).and_then(|a| a.parse().ok()).unwrap_or(10_000_000);
    let mut c = PointCloud::default();
    let mut state = 0x9e37_79b9_7f4a_7c15u64;
    let mut next = || {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        (state >> 40) as f32 / (1u64 << 24) as f32
    };
    for i in 0..n {
        c.positions.push([next() * 10.0, next() * 5.0, next() * 30.0]);
        c.colors.push([(i % 251) as u8, (i % 127) as u8, (i % 31) as u8]);
        c.normals.push([0.0, 0.0, 1.0]);
        c.confidence.push(1.0 + next());
        c.views.push((i % 9) as u8);
        c.frame.push((i / 40_000) as u32);
    }
    let dir = tempfile::tempdir_in(".").expect("temp dir");
    println!("| file | points | MB | seconds | MB/s |");
    println!("|---|---|---|---|---|");
    let report = |name: &str, path: &std::path::Path, s: f64| {
        let mb = std::fs::metadata(path).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
        println!("| {name} | {n} | {mb:.0} | {s:.2} | {:.0} |", mb / s);
    };
    let p = dir.path().join("cloud.ply");
    let t = Instant::now();
    write_point_cloud(&p, &c, PlyEncoding::Binary).expect("ply");
    report("PLY binary (x y z nx ny nz rgb confidence views frame)", &p, t.elapsed().as_secs_f64());
    let g = dir.path().join("cloud.glb");
    let t = Instant::now();
    write_glb(&g, &GlbContent { cloud: Some(&c), mesh: None, cameras: &[], frustum_size: 0.1, max_points: None }).expect("glb");
    report("GLB (POSITION + COLOR_0)", &g, t.elapsed().as_secs_f64());
}
