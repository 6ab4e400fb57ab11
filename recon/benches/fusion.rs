//! Fusion speed on the workload: 240 frames of 504 x 252 (a camera driving down an
//! analytic 4 m x 3 m corridor, so no simulator time is measured). Stages timed separately,
//! as the Open3D anchor was (2 threads, this machine): back-projection + 2 cm voxel
//! down-sampling 3.9 s; TSDF integration (2 cm voxels, 8 cm truncation) + mesh extraction
//! 4.1 s. Then the multi-view consistency check on top, and the pose stages of
//! `reconstruct --poses` (issue 15: `icp` under 10 s, `point-map` under 1 s): tracking on the
//! depth from head poses that are off (translations x 0.9, 1 deg rotation noise), and each
//! frame's pose fitted onto its point map.
//!
//! `cargo bench -p evrecon-recon --bench fusion` (RAYON_NUM_THREADS sets the threads).
//! With `EVRECON_OPEN3D_PYTHON=path/to/python` (a Python with `open3d` and `numpy`) the bench
//! writes its frames as a depth folder and times Open3D on exactly those frames in the same
//! run (`open3d_fusion.py`, OMP_NUM_THREADS = the rayon threads): the last column.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::time::Instant;

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::geometry::FrameGeometry;
use evrecon_recon::align::AlignOptions;
use evrecon_recon::fusion::{ConsistencyOptions, FusionOptions, fuse};
use evrecon_recon::poses::fit_point_map;
use evrecon_recon::tracking::{TrackOptions, track_frames};
use evrecon_recon::tsdf::{TsdfOptions, TsdfVolume};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

fn corridor_frames(n: usize, w: u32, h: u32) -> Vec<FrameGeometry> {
    let camera =
        CameraModel { width: w, height: h, fx: 250.0, fy: 250.0, cx: (w as f64 - 1.0) / 2.0, cy: (h as f64 - 1.0) / 2.0, distortion: Distortion::None };
    (0..n)
        .map(|i| {
            let yaw = 0.05 * (i as f64 * 0.05).sin();
            let wfc =
                Isometry3::from_parts(Translation3::new(0.3 * (i as f64 * 0.03).sin(), 0.0, 0.05 * i as f64), UnitQuaternion::from_euler_angles(0.0, yaw, 0.0));
            let mut depth = vec![0f32; (w * h) as usize];
            let mut colors = vec![[0u8; 3]; (w * h) as usize];
            for v in 0..h as usize {
                for u in 0..w as usize {
                    let ray_c = Vector3::new((u as f64 - camera.cx) / camera.fx, (v as f64 - camera.cy) / camera.fy, 1.0);
                    let ray = wfc.rotation * ray_c;
                    let o = wfc.translation.vector;
                    // Walls x = +-2, floor / ceiling y = +-1.5, end wall z = 40.
                    let mut t = f64::INFINITY;
                    for (axis, bound) in [(0, 2.0), (0, -2.0), (1, 1.5), (1, -1.5), (2, 40.0)] {
                        if ray[axis].abs() > 1e-12 {
                            let s = (bound - o[axis]) / ray[axis];
                            if s > 0.0 {
                                t = t.min(s);
                            }
                        }
                    }
                    let p = o + ray * t;
                    depth[v * w as usize + u] = t as f32; // ray_c has z = 1, so t is the depth
                    let checker = ((p.x * 4.0).floor() + (p.y * 4.0).floor() + (p.z * 4.0).floor()) as i64 & 1;
                    colors[v * w as usize + u] = if checker == 0 { [200, 180, 160] } else { [60, 70, 90] };
                }
            }
            FrameGeometry {
                index: i,
                t_us: i as i64 * 50_000,
                camera,
                cam_from_world: wfc.inverse(),
                confidence: vec![1.0; depth.len()],
                depth,
                colors: Some(colors),
            }
        })
        .collect()
}

/// Writes the frames as a depth folder (depth/NNNNNN.npy, poses.txt, intrinsics.toml) and
/// times Open3D on it with `python` (see the module); the script's JSON line.
fn open3d_on(frames: &[FrameGeometry], python: &std::path::Path) -> serde_json::Value {
    let dir = tempfile::tempdir().expect("a temporary folder");
    std::fs::create_dir_all(dir.path().join("depth")).unwrap();
    let mut tum = String::new();
    for (i, f) in frames.iter().enumerate() {
        let mut file = std::io::BufWriter::new(std::fs::File::create(dir.path().join(format!("depth/{i:06}.npy"))).unwrap());
        evrecon_core::sim_folder::write_npy_f32(&mut file, &f.depth, f.height(), f.width()).unwrap();
        tum.push_str(&evrecon_core::geometry::tum_line(f.t_us, &f.world_from_cam()));
    }
    std::fs::write(dir.path().join("poses.txt"), tum).unwrap();
    let c = &frames[0].camera;
    std::fs::write(
        dir.path().join("intrinsics.toml"),
        format!("width = {}\nheight = {}\nfx = {}\nfy = {}\ncx = {}\ncy = {}\n", c.width, c.height, c.fx, c.fy, c.cx, c.cy),
    )
    .unwrap();
    let script = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("benches/open3d_fusion.py");
    let out = std::process::Command::new(python)
        .arg(script)
        .arg(dir.path())
        .env("OMP_NUM_THREADS", rayon::current_num_threads().to_string())
        .output()
        .expect("run the Open3D script");
    assert!(out.status.success(), "the Open3D script failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).expect("the Open3D script's JSON line")
}

/// The `--poses icp` row: the frames' cameras shrunk 10 % towards the origin and wobbled by
/// 1 degree, tracked back on their exact depth.
fn icp_row(frames: &[FrameGeometry], pixels: usize) {
    let mut head = frames.to_vec();
    for (i, f) in head.iter_mut().enumerate().skip(1) {
        let mut wfc = f.world_from_cam();
        wfc.translation.vector *= 0.9;
        let wobble = Vector3::new((i as f64 * 1.3).sin(), (i as f64 * 2.1).cos(), (i as f64 * 0.7).sin()).normalize();
        wfc.rotation = UnitQuaternion::from_scaled_axis(wobble * 1f64.to_radians()) * wfc.rotation;
        f.cam_from_world = wfc.inverse();
    }
    let t = Instant::now();
    let report = track_frames(&mut head, &TrackOptions::default());
    let s = t.elapsed().as_secs_f64();
    let worst = head.iter().zip(frames).map(|(a, b)| (a.center() - b.center()).norm()).fold(0.0, f64::max);
    println!(
        "| --poses icp (tracking on the depth) | {s:.2} | {:.1} M | {} tracked, {} degenerate, {} kept the head; worst centre error {worst:.3} m | goal < 10 |",
        pixels as f64 / s / 1e6,
        report.tracked,
        report.degenerate,
        report.kept_head
    );
}

/// The `--poses point-map` row: every frame's pose fitted onto its own exact point map.
fn point_map_row(frames: &[FrameGeometry], pixels: usize) {
    let maps: Vec<Vec<[f32; 3]>> = frames
        .iter()
        .map(|f| {
            let (w, wfc) = (f.width(), f.world_from_cam());
            (0..f.depth.len())
                .map(|i| {
                    let p = wfc * f.unproject_cam((i % w) as f64, (i / w) as f64, f.depth[i] as f64);
                    [p.x as f32, p.y as f32, p.z as f32]
                })
                .collect()
        })
        .collect();
    let confidence = vec![1f32; frames[0].depth.len()];
    let opts = AlignOptions::default();
    let t = Instant::now();
    let fits: Vec<_> = frames.par_iter().zip(&maps).map(|(f, m)| fit_point_map(f, m, &confidence, &opts)).collect();
    let s = t.elapsed().as_secs_f64();
    let worst = fits
        .iter()
        .zip(frames)
        .filter_map(|(fit, f)| fit.as_ref().map(|fit| (fit.fit.transform.isometry.translation.vector - f.center().coords).norm()))
        .fold(0.0, f64::max);
    let fitted = fits.iter().filter(|f| f.is_some()).count();
    println!(
        "| --poses point-map (Procrustes per frame) | {s:.2} | {:.1} M | {fitted} of {} frames fitted; worst centre error {worst:.1e} m | goal < 1 |",
        pixels as f64 / s / 1e6,
        frames.len()
    );
}

fn main() {
    // `-- voxel tsdf check outliers` runs only the named stages (for profiling one).
    let only: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with('-')).collect();
    let run = |stage: &str| only.is_empty() || only.iter().any(|o| o == stage);
    println!("rayon threads: {}", rayon::current_num_threads());
    let frames = corridor_frames(240, 504, 252);
    let pixels: usize = frames.iter().map(|f| f.depth.len()).sum();
    let open3d = std::env::var_os("EVRECON_OPEN3D_PYTHON").map(|python| open3d_on(&frames, std::path::Path::new(&python)));
    let open3d_cell = |key: &str, fallback: &str| -> String {
        match &open3d {
            Some(v) => format!(
                "{:.2} (Open3D {}, {} threads, same frames)",
                v[key].as_f64().unwrap_or(f64::NAN),
                v["open3d"].as_str().unwrap_or("?"),
                rayon::current_num_threads()
            ),
            None => format!("{fallback} (anchor, another scene)"),
        }
    };
    if let Some(v) = &open3d {
        println!("Open3D output: {} points after voxels, {} triangles", v["points"], v["triangles"]);
    }
    println!("| stage | seconds | input points/s | output | Open3D s |");
    println!("|---|---|---|---|---|");
    let plain = FusionOptions { conf_percentile: 0.0, consistency: None, outliers: None, voxel: Some(0.02), ..Default::default() };
    if run("voxel") {
        let t = Instant::now();
        let (cloud, _) = fuse(&frames, &plain, |_| {});
        let s = t.elapsed().as_secs_f64();
        println!(
            "| back-projection + 2 cm voxel averaging | {s:.2} | {:.1} M | {} points | {} |",
            pixels as f64 / s / 1e6,
            cloud.len(),
            open3d_cell("voxel_s", "3.9")
        );
    }
    if run("tsdf") {
        let t = Instant::now();
        let mut vol = TsdfVolume::new(0.02, TsdfOptions { trunc_voxels: 4.0, confidence_weighted: false, ..Default::default() });
        vol.integrate_batch(&frames);
        let ti = t.elapsed().as_secs_f64();
        let mesh = vol.extract_mesh();
        let s = t.elapsed().as_secs_f64();
        println!(
            "| TSDF integration ({ti:.2} s) + marching cubes | {s:.2} | {:.1} M | {} triangles, {} blocks | {} |",
            pixels as f64 / s / 1e6,
            mesh.triangles.len(),
            vol.block_count(),
            open3d_cell("tsdf_s", "4.1")
        );
    }
    if run("icp") {
        icp_row(&frames, pixels);
    }
    if run("point-map") {
        point_map_row(&frames, pixels);
    }
    let checked = FusionOptions { consistency: Some(ConsistencyOptions::default()), ..plain.clone() };
    if run("check") {
        let t = Instant::now();
        let (cloud, report) = fuse(&frames, &checked, |_| {});
        let s = t.elapsed().as_secs_f64();
        println!(
            "| + consistency check (8 neighbours, 1 px, 1 %) | {s:.2} | {:.1} M | {} points, {} rejected | goal < 5 |",
            pixels as f64 / s / 1e6,
            cloud.len(),
            report.inconsistent
        );
    }
    if !run("outliers") {
        return;
    }
    let with_outliers = FusionOptions { outliers: Some(Default::default()), ..checked };
    let t = Instant::now();
    let (cloud, report) = fuse(&frames, &with_outliers, |_| {});
    let s = t.elapsed().as_secs_f64();
    println!(
        "| + statistical outlier removal (20, 2.0) | {s:.2} | {:.1} M | {} points, {} outliers | - |",
        pixels as f64 / s / 1e6,
        cloud.len(),
        report.outliers
    );
}
