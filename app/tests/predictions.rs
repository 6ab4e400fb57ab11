//! `reconstruct --predictions`: geometry from files, without the network — a previous run's
//! predictions.safetensors re-fused to the same bytes, and VGGT-demo `.npz` chunks (written
//! here from a simulator folder's ground truth, the second chunk in another frame and scale)
//! chained and evaluated against that ground truth.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::io::Write;
use std::path::{Path, PathBuf};
use std::process::Command;

use evrecon_core::sim_folder::SimFolder;
use nalgebra::{Similarity3, Translation3, UnitQuaternion, Vector3};

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_evrecon"))
}

fn samples() -> PathBuf {
    evrecon_tests::samples_dir()
}

fn run(args: &[&str], paths: &[&Path]) -> std::process::Output {
    let mut c = bin();
    c.args(args);
    for p in paths {
        c.arg(p);
    }
    c.output().unwrap()
}

fn ok(out: &std::process::Output) {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn a_previous_runs_predictions_fuse_to_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (first, again) = (tmp.path().join("first"), tmp.path().join("again"));
    ok(&run(&["reconstruct", "-q", "--threads", "2", "--no-rrd"], &[&samples().join("orbit"), Path::new("--out"), &first]));
    ok(&run(&["reconstruct", "-q", "--threads", "2", "--no-rrd", "--predictions"], &[&first.join("predictions.safetensors"), Path::new("--out"), &again]));
    for f in
        ["scene.ply", "mesh.ply", "scene.glb", "poses.txt", "predictions.safetensors", "colmap/points3D.txt", "colmap/images.txt", "colmap/images/000003.png"]
    {
        assert!(std::fs::read(first.join(f)).unwrap() == std::fs::read(again.join(f)).unwrap(), "{f} differs after re-fusing the predictions");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(again.join("report.json")).unwrap()).unwrap();
    assert!(report["geometry_source"].as_str().unwrap().starts_with("predictions files"), "{}", report["geometry_source"]);
}

/// A little-endian float32 `.npy` of `shape`.
fn npy(shape: &[usize], data: &[f32]) -> Vec<u8> {
    assert_eq!(shape.iter().product::<usize>(), data.len());
    let dims: Vec<String> = shape.iter().map(|d| d.to_string()).collect();
    let shape_text = if dims.len() == 1 { format!("({},)", dims[0]) } else { format!("({})", dims.join(", ")) };
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': {shape_text}, }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    let mut out = b"\x93NUMPY\x01\x00".to_vec();
    out.extend((header.len() as u16).to_le_bytes());
    out.extend(header.as_bytes());
    for v in data {
        out.extend(v.to_le_bytes());
    }
    out
}

fn write_npz(path: &Path, members: &[(&str, Vec<usize>, Vec<f32>)]) {
    let mut zip = zip::ZipWriter::new(std::fs::File::create(path).unwrap());
    let opts = zip::write::SimpleFileOptions::default().compression_method(zip::CompressionMethod::Stored);
    for (name, shape, data) in members {
        zip.start_file(format!("{name}.npy"), opts).unwrap();
        zip.write_all(&npy(shape, data)).unwrap();
    }
    zip.finish().unwrap();
}

/// The ground truth of `frames` of a simulator folder as a VGGT predictions.npz, every point
/// moved by `g` (another chunk's frame and scale).
fn gt_chunk(sim: &SimFolder, frames: std::ops::Range<usize>, g: &Similarity3<f64>, path: &Path, drop: Option<&str>) {
    gt_chunk_noisy(sim, frames, g, path, drop, &|_, p| p, &|_, _, d| d)
}

/// As [`gt_chunk`], each frame's camera-from-world passed through `corrupt(k, pose)` and each
/// depth through `noise(k, pixel, depth)` (k counts the chunk's frames from 0).
#[allow(clippy::too_many_arguments)]
fn gt_chunk_noisy(
    sim: &SimFolder,
    frames: std::ops::Range<usize>,
    g: &Similarity3<f64>,
    path: &Path,
    drop: Option<&str>,
    corrupt: &dyn Fn(usize, nalgebra::Isometry3<f64>) -> nalgebra::Isometry3<f64>,
    noise: &dyn Fn(usize, usize, f32) -> f32,
) {
    let (mut depth, mut conf, mut ext, mut intr, mut images) = (Vec::new(), Vec::new(), Vec::new(), Vec::new(), Vec::new());
    let n = frames.len();
    let (w, h) = (sim.camera.width as usize, sim.camera.height as usize);
    let first = frames.start;
    for i in frames {
        let f = sim.load_frame(i).unwrap();
        depth.extend(f.depth.iter().enumerate().map(|(p, d)| if d.is_finite() && *d > 0.0 { noise(i - first, p, *d * g.scaling() as f32) } else { 0.0 }));
        conf.extend(std::iter::repeat_n(1.0f32, w * h));
        // The camera moves with the world: cam_from_world' = cam_from_world * g^-1, the
        // translation scaled.
        let wfc = f.cam_from_world.inverse();
        let rot = g.isometry.rotation * wfc.rotation;
        let trans = g.isometry.translation.vector + (g.isometry.rotation * wfc.translation.vector) * g.scaling();
        let cfw = corrupt(i - first, nalgebra::Isometry3::from_parts(Translation3::from(trans), rot).inverse()).to_homogeneous();
        for r in 0..3 {
            for c in 0..4 {
                ext.push(cfw[(r, c)] as f32);
            }
        }
        let k = f.camera.k();
        for r in 0..3 {
            for c in 0..3 {
                intr.push(k[(r, c)] as f32);
            }
        }
        let colors = f.colors.unwrap();
        for c in 0..3 {
            images.extend(colors.iter().map(|p| p[c] as f32 / 255.0));
        }
    }
    let members: Vec<(&str, Vec<usize>, Vec<f32>)> = vec![
        ("depth", vec![n, h, w, 1], depth),
        ("depth_conf", vec![n, h, w], conf),
        ("extrinsic", vec![n, 3, 4], ext),
        ("intrinsic", vec![n, 3, 3], intr),
        ("images", vec![n, 3, h, w], images),
    ];
    let members: Vec<_> = members.into_iter().filter(|(name, _, _)| Some(*name) != drop).collect();
    write_npz(path, &members);
}

#[test]
fn vggt_npz_chunks_chain_into_the_ground_truth_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = samples().join("street");
    let sim = SimFolder::open(&rec).unwrap();
    let n = sim.frames.len();
    assert!(n >= 10);
    let (a, b) = (tmp.path().join("a.npz"), tmp.path().join("b.npz"));
    gt_chunk(&sim, 0..8, &Similarity3::identity(), &a, None);
    // The second chunk shares frames 5, 6, 7 and lives in another frame at twice the scale.
    let g = Similarity3::from_parts(Translation3::new(0.4, -1.0, 2.0), UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.5, -0.2)), 2.0);
    gt_chunk(&sim, 5..n, &g, &b, None);
    let times: Vec<String> = (0..8).chain(5..n).map(|i| sim.frames[i].t_us.to_string()).collect();
    let times_file = tmp.path().join("times.txt");
    std::fs::write(&times_file, times.join("\n") + "\n").unwrap();
    let out_dir = tmp.path().join("out");
    ok(&run(
        &["reconstruct", "-q", "--no-rrd", "--conf-percentile", "0", "--poses", "head", "--predictions"],
        &[&a, &b, Path::new("--frame-times"), &times_file, Path::new("--out"), &out_dir],
    ));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["frames"], n);
    assert_eq!(report["chunks"], 2);
    assert_eq!(report["alignment"][0]["shared_frames"], 3, "{}", report["alignment"]);
    let eval = run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
    ok(&eval);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(eval["frames_matched"], n);
    assert!(eval["trajectory"]["ate"].as_f64().unwrap() < 1e-3, "{}", eval["trajectory"]);
    assert!(eval["depth"]["absrel"].as_f64().unwrap() < 1e-4, "{}", eval["depth"]);

    // Bad files: the file and the key or shape at fault, exit 2, nothing left behind.
    let broken = tmp.path().join("broken.npz");
    gt_chunk(&sim, 0..4, &Similarity3::identity(), &broken, Some("extrinsic"));
    let bad_out = tmp.path().join("bad");
    let out = run(&["reconstruct", "-q", "--predictions"], &[&broken, Path::new("--out"), &bad_out]);
    assert_eq!(out.status.code(), Some(2));
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("broken.npz") && msg.contains("extrinsic"), "{msg}");
    assert!(!bad_out.exists());
    let wrong = tmp.path().join("wrong.npz");
    write_npz(
        &wrong,
        &[
            ("depth", vec![2, 4, 4, 1], vec![1.0; 32]),
            ("depth_conf", vec![2, 4, 5], vec![1.0; 40]),
            ("extrinsic", vec![2, 3, 4], vec![0.0; 24]),
            ("intrinsic", vec![2, 3, 3], vec![0.0; 18]),
        ],
    );
    let out = run(&["reconstruct", "-q", "--predictions"], &[&wrong, Path::new("--out"), &bad_out]);
    assert_eq!(out.status.code(), Some(2));
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("wrong.npz") && msg.contains("depth_conf") && msg.contains("[2, 4, 5]"), "{msg}");
    // Too few frame times for the files.
    std::fs::write(&times_file, "0\n50000\n").unwrap();
    let out = run(&["reconstruct", "-q", "--predictions"], &[&a, Path::new("--frame-times"), &times_file, Path::new("--out"), &bad_out]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--frame-times"));
}

/// Ground-truth depth of samples/orbit (through `noise`) with cameras that barely move
/// (translations x 0.1 about frame 0, 2 deg of rotation noise per frame), through
/// `reconstruct --predictions --poses P` and `eval --tau TAU`: (poses, ATE, F-score, chosen)
/// for head, icp and auto, and the path length.
fn corrupted_cameras(noise: &dyn Fn(usize, usize, f32) -> f32, tau: &str) -> (Vec<(&'static str, f64, f64, serde_json::Value)>, f64) {
    use rand::{Rng, SeedableRng};
    let tmp = tempfile::tempdir().unwrap();
    let rec = samples().join("orbit");
    let sim = SimFolder::open(&rec).unwrap();
    let n = sim.frames.len();
    let first = sim.frames[0].cam_from_world;
    let rotation_noise: Vec<Vector3<f64>> = {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        (0..n)
            .map(|_| Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize() * 2f64.to_radians())
            .collect()
    };
    let corrupt = |k: usize, cfw: nalgebra::Isometry3<f64>| -> nalgebra::Isometry3<f64> {
        if k == 0 {
            return cfw;
        }
        // The camera's motion relative to frame 0, its translation cut to a tenth.
        let mut rel = cfw * first.inverse();
        rel.translation.vector *= 0.1;
        rel.rotation = UnitQuaternion::from_scaled_axis(rotation_noise[k]) * rel.rotation;
        rel * first
    };
    let npz = tmp.path().join("corrupted.npz");
    gt_chunk_noisy(&sim, 0..n, &Similarity3::identity(), &npz, None, &corrupt, noise);
    let times_file = tmp.path().join("times.txt");
    std::fs::write(&times_file, sim.frames.iter().map(|f| f.t_us.to_string()).collect::<Vec<_>>().join("\n")).unwrap();
    let path_length: f64 =
        sim.frames.windows(2).map(|w| (w[1].cam_from_world.inverse().translation.vector - w[0].cam_from_world.inverse().translation.vector).norm()).sum();
    // The multi-view check (three agreeing views of a pixel) is off, so the F-score measures
    // the poses, not the fusion's filtering.
    let cfg = tmp.path().join("run.toml");
    std::fs::write(&cfg, "[fusion.consistency]\nmin_views = 0\n").unwrap();
    let mut results = Vec::new();
    for poses in ["head", "icp", "auto"] {
        let out_dir = tmp.path().join(poses);
        ok(&run(
            &["reconstruct", "-q", "--no-rrd", "--conf-percentile", "0", "--poses", poses, "--config"],
            &[&cfg, Path::new("--predictions"), &npz, Path::new("--frame-times"), &times_file, Path::new("--out"), &out_dir],
        ));
        let eval = run(&["eval", "--json", "--tau", tau, "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
        ok(&eval);
        let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
        let ate = eval["trajectory"]["ate"].as_f64().unwrap();
        let fscore = eval["geometry"]["fscore"].as_f64().unwrap_or(0.0);
        let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
        println!("--poses {poses}: ATE {ate:.4} (path {path_length:.3}), F-score {fscore:.3} at {tau}, chosen {}", report["poses"][0]["chosen"]);
        results.push((poses, ate, fscore, report["poses"][0]["chosen"].clone()));
    }
    (results, path_length)
}

/// Tracking on the depth brings the corrupted trajectory back; the camera head's poses do not.
/// (ATE aligns with a Sim(3), which takes out the uniform part of the shortening: what is
/// left of the head's error shows in the geometry.)
#[test]
fn tracking_on_the_depth_repairs_corrupted_cameras() {
    let (results, path_length) = corrupted_cameras(&|_, _, d| d, "0.05");
    let (_, _, head_f, _) = &results[0];
    assert!(*head_f < 0.3, "the corrupted head is not that bad: F-score {head_f}");
    for (poses, ate, fscore, chosen) in &results[1..] {
        assert!(*ate <= 0.05 * path_length, "--poses {poses}: ATE {ate:.4} > 5 % of the path {path_length:.3}");
        assert!(*fscore >= 0.8, "--poses {poses}: F-score {fscore:.3} at 5 cm");
        if *poses == "auto" {
            assert_eq!(chosen, "icp", "auto should pick the tracked poses");
        }
    }
}

/// The same with 3 % multiplicative depth noise per pixel, independent from pixel to pixel, and
/// a 5 % scale jitter per frame (frame 0 exact): the issue asks F >= 0.6 at 10 cm.
/// 2026-12-22: icp ATE 0.033 of a 3.0 m path, F 0.650. Before the errors-in-variables
/// correction of `evrecon_recon::tracking` (the source's own noise taken out of the cost, which
/// plain least squares lowered by shrinking the frame and sliding it along the ground's normal),
/// F 0.021; exact cameras with this noise give 0.85. The noise is a fixed hash of (frame,
/// pixel), the same bytes every run (a Weyl sequence, neighbours 0.618 apart modulo 1, was
/// far easier). `cargo run --release -p evrecon-recon --example track_noise` prints the same
/// corruption's per-frame errors.
#[test]
fn tracking_survives_noisy_depth_with_scale_jitter() {
    let noise = |k: usize, p: usize, d: f32| -> f32 {
        // A fixed hash of (frame, pixel) as the noise, independent from pixel to pixel
        // (splitmix64's finaliser): the same bytes every run.
        let mut z = (k as u64 * 1_000_003 + p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        let h = (z >> 40) as f32 / (1u64 << 24) as f32;
        let jitter = if k == 0 { 1.0 } else { 1.0 + 0.05 * (((k * 7919) % 11) as f32 / 5.0 - 1.0) };
        d * jitter * (1.0 + 0.03 * (2.0 * h - 1.0))
    };
    let (results, path_length) = corrupted_cameras(&noise, "0.1");
    for (poses, ate, fscore, _) in &results[1..] {
        assert!(*ate <= 0.05 * path_length, "--poses {poses}: ATE {ate:.4} > 5 % of the path {path_length:.3}");
        assert!(*fscore >= 0.6, "--poses {poses}: F-score {fscore:.3} at 10 cm");
    }
}

/// Writes a sample's ground truth (`samples/NAME`) as a depth folder (16-bit PNG in
/// millimetres, TUM poses, COLMAP cameras.txt): the layout depth networks and RGB-D datasets
/// leave behind.
fn depth_folder(dir: &Path, name: &str) -> (SimFolder, PathBuf) {
    let rec = samples().join(name);
    let sim = SimFolder::open(&rec).unwrap();
    std::fs::create_dir_all(dir.join("depth")).unwrap();
    let mut tum = String::new();
    for (i, meta) in sim.frames.iter().enumerate() {
        let f = sim.load_frame(i).unwrap();
        // Beyond 65.535 m a 16-bit PNG in millimetres holds no depth.
        let mm: Vec<u16> = f.depth.iter().map(|d| if d.is_finite() && *d > 0.0 && *d < 65.5 { (d * 1000.0).round() as u16 } else { 0 }).collect();
        image::ImageBuffer::<image::Luma<u16>, _>::from_raw(f.camera.width, f.camera.height, mm)
            .unwrap()
            .save(dir.join("depth").join(format!("{i}.png")))
            .unwrap();
        tum.push_str(&evrecon_core::geometry::tum_line(meta.t_us, &meta.cam_from_world.inverse()));
    }
    std::fs::write(dir.join("poses.txt"), tum).unwrap();
    let c = sim.camera;
    std::fs::write(dir.join("cameras.txt"), format!("1 PINHOLE {} {} {} {} {} {}\n", c.width, c.height, c.fx, c.fy, c.cx + 0.5, c.cy + 0.5)).unwrap();
    (sim, rec)
}

/// A depth folder fuses to the ground-truth scene, its times from the pose file; a folder
/// with a missing pose names the file.
#[test]
fn a_depth_folder_fuses_to_the_ground_truth_scene() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("run");
    let (sim, rec) = depth_folder(&folder, "street");
    let out_dir = tmp.path().join("out");
    // Without the multi-view check (three agreeing views of a pixel) every pixel counts.
    let cfg = tmp.path().join("run.toml");
    std::fs::write(&cfg, "[fusion.consistency]\nmin_views = 0\n").unwrap();
    ok(&run(
        &["reconstruct", "-q", "--no-rrd", "--conf-percentile", "0", "--poses", "head", "--config"],
        &[&cfg, Path::new("--predictions"), &folder, Path::new("--out"), &out_dir],
    ));
    let eval = run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
    ok(&eval);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    assert_eq!(eval["frames_matched"], sim.frames.len());
    assert!(eval["trajectory"]["ate"].as_f64().unwrap() < 1e-3, "{}", eval["trajectory"]);
    // Millimetre steps of depths of metres.
    assert!(eval["depth"]["absrel"].as_f64().unwrap() < 1e-3, "{}", eval["depth"]);
    assert!(eval["geometry"]["fscore"].as_f64().unwrap() > 0.95, "{}", eval["geometry"]);

    let text = std::fs::read_to_string(folder.join("poses.txt")).unwrap();
    std::fs::write(folder.join("poses.txt"), text.lines().skip(1).collect::<Vec<_>>().join("\n")).unwrap();
    let bad_out = tmp.path().join("bad");
    let out = run(&["reconstruct", "-q", "--predictions"], &[&folder, Path::new("--out"), &bad_out]);
    assert_eq!(out.status.code(), Some(2));
    let msg = String::from_utf8_lossy(&out.stderr);
    assert!(msg.contains("poses.txt") && msg.contains("poses for"), "{msg}");
    assert!(!bad_out.exists());
}

/// Poses in other units than the depth (a monocular SLAM trajectory beside a metric depth
/// network: here the orbit's true cameras with every translation a quarter as long) fuse
/// into a smeared scene as they are; `--poses head-scaled` finds the factor from the depth
/// maps' agreement and the scene comes back. (Not the street: its corridor's depth maps look
/// alike from anywhere along it, so they cannot tell how far the camera went.)
#[test]
fn head_scaled_gives_poses_the_units_of_the_depth() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("run");
    let (sim, rec) = depth_folder(&folder, "orbit");
    let shrunk: String = sim
        .frames
        .iter()
        .map(|meta| {
            let mut world_from_cam = meta.cam_from_world.inverse();
            world_from_cam.translation.vector *= 0.25;
            evrecon_core::geometry::tum_line(meta.t_us, &world_from_cam)
        })
        .collect();
    std::fs::write(folder.join("poses.txt"), shrunk).unwrap();
    let cfg = tmp.path().join("run.toml");
    std::fs::write(&cfg, "[fusion.consistency]\nmin_views = 0\n").unwrap();
    let mut fscores = Vec::new();
    for poses in ["head", "head-scaled"] {
        let out_dir = tmp.path().join(poses);
        ok(&run(
            &["reconstruct", "-q", "--no-rrd", "--no-mesh", "--conf-percentile", "0", "--poses", poses, "--config"],
            &[&cfg, Path::new("--predictions"), &folder, Path::new("--out"), &out_dir],
        ));
        let eval = run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
        ok(&eval);
        let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
        fscores.push(eval["geometry"]["fscore"].as_f64().unwrap());
        let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
        let fit = &report["poses"][0]["head_translation_scale"];
        if poses == "head-scaled" {
            let scale = fit["scale"].as_f64().unwrap_or_else(|| panic!("no scale fitted: {}", report["poses"]));
            assert!((scale / 4.0 - 1.0).abs() < 0.03, "fitted translation scale {scale} (want 4)");
            assert_eq!(report["poses"][0]["chosen"], "head-scaled");
        } else {
            assert!(fit.is_null(), "{fit}");
        }
    }
    println!("F-score: head {:.3}, head-scaled {:.3}", fscores[0], fscores[1]);
    assert!(fscores[1] > 0.9, "head-scaled F-score {:.3}", fscores[1]);
    assert!(fscores[0] < fscores[1] - 0.2, "the shrunk poses fused as well as the rescaled ones ({fscores:?}): the test shows nothing");
}

/// Tracking the street from exact cameras leaves them where they are (no slide along the
/// street) and reports every frame as tracked or kept, degenerate ones counted. The simulator's
/// street has enough structure along it (facade blocks of different setbacks, parked boxes)
/// that no frame is degenerate: the corridor and single-plane unit tests of
/// `evrecon_recon::tracking` are where degenerate frames are detected and left unslid.
#[test]
fn tracking_the_street_keeps_exact_cameras_in_place() {
    let tmp = tempfile::tempdir().unwrap();
    let folder = tmp.path().join("run");
    let (sim, rec) = depth_folder(&folder, "street");
    let out_dir = tmp.path().join("out");
    ok(&run(&["reconstruct", "-q", "--no-rrd", "--conf-percentile", "0", "--poses", "icp", "--predictions"], &[&folder, Path::new("--out"), &out_dir]));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    let icp = &report["poses"][0]["icp"];
    println!("{icp}");
    assert_eq!(icp["tracked"].as_u64().unwrap() + icp["kept_head"].as_u64().unwrap(), sim.frames.len() as u64 - 1, "{icp}");
    assert!(icp["degenerate"].as_u64().is_some(), "{icp}");
    let eval = run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
    ok(&eval);
    let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
    let path: f64 =
        sim.frames.windows(2).map(|w| (w[1].cam_from_world.inverse().translation.vector - w[0].cam_from_world.inverse().translation.vector).norm()).sum();
    let ate = eval["trajectory"]["ate"].as_f64().unwrap();
    assert!(ate < 0.002 * path, "ATE {ate:.4} of a {path:.2} m street: tracking moved the exact cameras");
}

/// A VGGT-demo `predictions.npz` written by numpy itself (`np.savez`, the demo's keys, dtypes
/// and shapes: depth [S,H,W,1], depth_conf [S,H,W], extrinsic [S,3,4] camera-from-world,
/// intrinsic [S,3,3], images [S,3,H,W], world_points [S,H,W,3], world_points_conf, pose_enc
/// [S,9]) from samples/orbit's ground truth loads and fuses to that ground truth.
#[test]
fn a_numpy_written_vggt_npz_loads_and_fuses() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = samples().join("orbit");
    let npz = tmp.path().join("predictions.npz");
    let times = tmp.path().join("times.txt");
    // The ground truth as numpy reads it: depth/NNNNNN.npy, poses.txt (TUM, world-from-camera),
    // intrinsics.toml, frames.txt (times).
    let script = format!(
        r#"
import numpy as np, pathlib
rec = pathlib.Path(r"{rec}")
k = dict(l.split(" = ") for l in rec.joinpath("intrinsics.toml").read_text().splitlines() if " = " in l and not l.startswith("model"))
fx, fy, cx, cy = (float(k[n]) for n in ("fx", "fy", "cx", "cy"))
poses = np.loadtxt(rec / "poses.txt")
times = [int(l.split()[0]) for l in (rec / "frames.txt").read_text().splitlines()]
depth, ext, intr, pts = [], [], [], []
for i, p in enumerate(poses):
    d = np.load(rec / "depth" / f"{{i:06d}}.npy").astype(np.float32)
    d[~np.isfinite(d)] = 0
    x, y, z, w = p[4:8]
    r = np.array([[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                  [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                  [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]])
    e = np.concatenate([r.T, -r.T @ p[1:4, None]], axis=1)
    h, wd = d.shape
    v, u = np.mgrid[0:h, 0:wd]
    cam = np.stack([(u - cx) / fx * d, (v - cy) / fy * d, d], -1)
    pts.append(((cam - e[:, 3]) @ e[:, :3]).astype(np.float32))
    depth.append(d[..., None]); ext.append(e.astype(np.float32))
    intr.append(np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1]], np.float32))
s = len(depth)
np.savez(r"{npz}", depth=np.stack(depth), depth_conf=np.ones((s, h, wd), np.float32), extrinsic=np.stack(ext),
         intrinsic=np.stack(intr), images=np.full((s, 3, h, wd), 0.5, np.float32), world_points=np.stack(pts),
         world_points_conf=np.ones((s, h, wd), np.float32), pose_enc=np.zeros((s, 9), np.float32))
pathlib.Path(r"{times}").write_text("\n".join(map(str, times[:s])) + "\n")
print(s)
"#,
        rec = rec.display(),
        npz = npz.display(),
        times = times.display()
    );
    let frames: usize = evrecon_tests::python(&script).trim().parse().unwrap();
    let cfg = tmp.path().join("run.toml");
    std::fs::write(&cfg, "[fusion.consistency]\nmin_views = 0\n").unwrap();
    for poses in ["head", "point-map"] {
        let out_dir = tmp.path().join(poses);
        ok(&run(
            &["reconstruct", "-q", "--no-rrd", "--conf-percentile", "0", "--poses", poses, "--config"],
            &[&cfg, Path::new("--predictions"), &npz, Path::new("--frame-times"), &times, Path::new("--out"), &out_dir],
        ));
        let eval = run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &rec]);
        ok(&eval);
        let eval: serde_json::Value = serde_json::from_slice(&eval.stdout).unwrap();
        assert_eq!(eval["frames_matched"], frames, "--poses {poses}");
        assert!(eval["trajectory"]["ate"].as_f64().unwrap() < 1e-3, "--poses {poses}: {}", eval["trajectory"]);
        assert!(eval["depth"]["absrel"].as_f64().unwrap() < 1e-4, "--poses {poses}: {}", eval["depth"]);
        assert!(eval["geometry"]["fscore"].as_f64().unwrap() > 0.95, "--poses {poses}: {}", eval["geometry"]);
    }
}
