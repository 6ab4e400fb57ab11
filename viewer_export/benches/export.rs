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
    // 240 frames of 504 x 252: camera, event frame, depth, confidence.
    let cam = evrecon_core::calib::CameraModel {
        width: 504,
        height: 252,
        fx: 250.0,
        fy: 250.0,
        cx: 251.5,
        cy: 125.5,
        distortion: evrecon_core::calib::Distortion::None,
    };
    let frames: Vec<evrecon_core::geometry::FrameGeometry> = (0..240)
        .map(|i| evrecon_core::geometry::FrameGeometry {
            index: i,
            t_us: i as i64 * 50_000,
            camera: cam,
            cam_from_world: nalgebra::Isometry3::translation(0.0, 0.0, -0.05 * i as f64),
            depth: (0..504 * 252).map(|k| 1.0 + (k % 997) as f32 * 0.01).collect(),
            confidence: (0..504 * 252).map(|k| 1.0 + (k % 13) as f32).collect(),
            colors: Some((0..504 * 252).map(|k| [(k % 256) as u8, (i % 256) as u8, 128]).collect()),
        })
        .collect();
    let r = dir.path().join("frames.rrd");
    let t = Instant::now();
    evrecon_export::rrd::write_rrd(&r, &frames, None, None, 0.01).expect("rrd");
    let s = t.elapsed().as_secs_f64();
    let mb = std::fs::metadata(&r).map(|m| m.len()).unwrap_or(0) as f64 / 1e6;
    let raw = 240.0 * 504.0 * 252.0 * (4.0 + 1.0 + 3.0) / 1e6;
    println!("| .rrd, 240 frames 504x252 (depth f32, confidence u8, RGB) | - | {mb:.0} ({raw:.0} MB of pixels) | {s:.2} | {:.0} (pixels) |", raw / s);
}
