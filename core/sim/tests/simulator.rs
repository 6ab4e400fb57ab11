//! The simulator is physically right: a moving edge of known contrast gives |delta log I| / C
//! events at the right pixels and times; depth and poses re-project onto the written mesh;
//! the written EVT3 round-trips through our reader event for event.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::Path;

use evrecon_core::calib::CameraModel;
use evrecon_core::events;
use evrecon_core::mesh::TriangleMesh;
use evrecon_sim::esim::EventModel;
use evrecon_sim::{self as sim, EventsFormat, SceneKind, SimConfig};
use nalgebra::{Isometry3, Point3, Quaternion, Translation3, UnitQuaternion, Vector3};
use parry3d::query::PointQuery;

fn read_npy_f32(path: &Path) -> Vec<f32> {
    let bytes = std::fs::read(path).unwrap();
    let hl = u16::from_le_bytes([bytes[8], bytes[9]]) as usize;
    bytes[10 + hl..].chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect()
}

fn poses(dir: &Path) -> Vec<(f64, Isometry3<f64>)> {
    std::fs::read_to_string(dir.join("poses.txt"))
        .unwrap()
        .lines()
        .filter(|l| !l.starts_with('#'))
        .map(|l| {
            let v: Vec<f64> = l.split_whitespace().map(|x| x.parse().unwrap()).collect();
            let q = UnitQuaternion::from_quaternion(Quaternion::new(v[7], v[4], v[5], v[6]));
            (v[0], Isometry3::from_parts(Translation3::new(v[1], v[2], v[3]), q))
        })
        .collect()
}

#[test]
fn moving_edge_gives_delta_log_over_c_events_at_the_right_time() {
    let dir = tempfile::tempdir().unwrap();
    let duration = 1.0;
    let mut cfg = SimConfig::new(SceneKind::Edge, 3, duration).with_resolution(64, 8);
    cfg.events = EventModel { c_pos: 0.2, c_neg: 0.2, c_sigma: 0.0, refractory_us: 0, shot_noise_hz: 0.0, leak_hz: 0.0, log_eps: 0.01 };
    cfg.shake_rad = 0.0;
    cfg.max_render_interval_us = Some(400);
    cfg.min_render_interval_us = 100;
    cfg.frame_rate_hz = 10.0;
    sim::simulate(&cfg, dir.path(), |_| {}).unwrap();
    let ev = events::open(dir.path().join("events.raw")).unwrap().read_all().unwrap();
    let cam = cfg.camera;
    // The plane is 4 m away; the edge (x = 0) crosses column u when the camera is at
    // x = -(u - cx) * 4 / fx; the camera moves linearly from x = -1 to x = +1.
    let shade = |albedo: f64| {
        // Lambert term of the fixed sun on a plane facing -y.
        let sun = [0.35f64, -0.45, 0.82];
        let n = (sun[0] * sun[0] + sun[1] * sun[1] + sun[2] * sun[2]).sqrt();
        let k = 0.45 + 0.55 * (0.45 / n);
        (albedo * k).clamp(0.0, 1.0)
    };
    let dl = ((shade(0.8) + 0.01) as f32 as f64).ln() - ((shade(0.2) + 0.01) as f32 as f64).ln();
    let expected = (dl / 0.2).floor() as i64;
    let mut checked = 0;
    for y in 0..cam.height as u16 {
        for u in 0..cam.width as u16 {
            let cam_x = -(u as f64 - cam.cx) * 4.0 / cam.fx;
            if cam_x.abs() > 0.9 {
                continue; // the edge never crosses this column
            }
            let times: Vec<i64> = (0..ev.len()).filter(|&i| ev.x[i] == u && ev.y[i] == y).map(|i| ev.t[i]).collect();
            let pols: Vec<u8> = (0..ev.len()).filter(|&i| ev.x[i] == u && ev.y[i] == y).map(|i| ev.p[i]).collect();
            assert!((times.len() as i64 - expected).abs() <= 1, "pixel ({u},{y}): {} events, expected {expected}", times.len());
            assert!(pols.iter().all(|&p| p == 1), "dark to bright is ON");
            let t_cross = (cam_x + 1.0) / 2.0 * duration * 1e6;
            for t in times {
                assert!((t as f64 - t_cross).abs() <= 1000.0, "pixel ({u},{y}): event at {t} us, edge crosses at {t_cross:.0} us");
            }
            checked += 1;
        }
    }
    assert!(checked >= 100, "{checked} pixels checked");
}

#[test]
fn depth_and_poses_land_on_the_mesh_and_events_round_trip() {
    let dir = tempfile::tempdir().unwrap();
    let mut cfg = SimConfig::new(SceneKind::Street, 11, 0.25).with_resolution(96, 72);
    cfg.frame_rate_hz = 20.0;
    let summary = sim::simulate(&cfg, dir.path(), |_| {}).unwrap();
    assert_eq!(summary.frames, 6);
    let mesh = TriangleMesh::read(&dir.path().join("mesh.ply")).unwrap();
    let verts: Vec<parry3d::math::Vector> = mesh.vertices.iter().map(|v| parry3d::math::Vector::new(v[0], v[1], v[2])).collect();
    let tri = parry3d::shape::TriMesh::new(verts, mesh.triangles.clone()).unwrap();
    let cam: CameraModel = toml::from_str(&std::fs::read_to_string(dir.path().join("intrinsics.toml")).unwrap()).unwrap();
    let poses = poses(dir.path());
    assert_eq!(poses.len(), 6);
    let (w, h) = (cam.width as usize, cam.height as usize);
    let mut worst: f64 = 0.0;
    let mut n = 0;
    for (k, (_, pose)) in poses.iter().enumerate() {
        let depth = read_npy_f32(&dir.path().join(format!("depth/{k:06}.npy")));
        assert_eq!(depth.len(), w * h);
        for v in (0..h).step_by(5) {
            for u in (0..w).step_by(5) {
                let d = depth[v * w + u] as f64;
                if d <= 0.0 {
                    continue;
                }
                let pc = Vector3::new((u as f64 - cam.cx) / cam.fx * d, (v as f64 - cam.cy) / cam.fy * d, d);
                let pw = pose * Point3::from(pc);
                let p = parry3d::math::Vector::new(pw.x as f32, pw.y as f32, pw.z as f32);
                let dist = tri.distance_to_local_point(p, true) as f64;
                worst = worst.max(dist / d);
                n += 1;
            }
        }
    }
    assert!(n > 500, "{n} points checked");
    // f32 ray casting: 1e-4 of the depth is far above its rounding.
    assert!(worst < 1e-4, "worst point-to-mesh distance {worst:e} of the depth");

    // The same run as text: identical events.
    let dir2 = tempfile::tempdir().unwrap();
    let mut cfg2 = cfg.clone();
    cfg2.events_format = EventsFormat::Txt;
    sim::simulate(&cfg2, dir2.path(), |_| {}).unwrap();
    let raw = events::open(dir.path().join("events.raw")).unwrap().read_all().unwrap();
    let txt = events::open(dir2.path().join("events.txt")).unwrap().read_all().unwrap();
    assert_eq!(raw.len() as u64, summary.events);
    assert!(raw.len() > 1000);
    let key = |b: &events::EventBatch| {
        let mut v: Vec<_> = (0..b.len()).map(|i| (b.t[i], b.y[i], b.x[i], b.p[i])).collect();
        v.sort();
        v
    };
    assert_eq!(key(&raw), key(&txt));
    // And as DSEC-layout HDF5 (with the `hdf5-write` feature): the same events, the sensor size,
    // and ms_to_idx seeking to the right event.
    #[cfg(feature = "hdf5-write")]
    {
        let dir_h5 = tempfile::tempdir().unwrap();
        let mut cfg_h5 = cfg.clone();
        cfg_h5.events_format = EventsFormat::H5;
        sim::simulate(&cfg_h5, dir_h5.path(), |_| {}).unwrap();
        let mut stream = events::open(dir_h5.path().join("events.h5")).unwrap();
        assert_eq!(stream.info().format, events::Format::Dsec);
        let g = stream.info().geometry.unwrap();
        assert_eq!((g.width as u32, g.height as u32), (cfg.camera.width, cfg.camera.height));
        let h5 = stream.read_all().unwrap();
        assert_eq!(key(&raw), key(&h5), "HDF5 round trip event for event");
        let mid = raw.t[raw.len() / 2];
        let mut seeking = events::open(dir_h5.path().join("events.h5")).unwrap();
        seeking.seek(mid).unwrap();
        let after = seeking.read_all().unwrap();
        assert_eq!(after.len(), raw.t.iter().filter(|&&t| t >= mid).count(), "seek to {mid} us");
    }
    // Deterministic: same config, same bytes.
    let dir3 = tempfile::tempdir().unwrap();
    sim::simulate(&cfg, dir3.path(), |_| {}).unwrap();
    for f in ["events.raw", "poses.txt", "mesh.ply", "depth/000003.npy", "frames/000002.png"] {
        assert_eq!(std::fs::read(dir.path().join(f)).unwrap(), std::fs::read(dir3.path().join(f)).unwrap(), "{f} differs between runs");
    }
}

fn shared() -> std::path::PathBuf {
    evrecon_tests::shared_root("data/sim-regressions/box-clutter.ply")
}

/// The box-clutter path once made the step controller shrink to 1 us after a frame boundary
/// cut a step short (0.3 s in 0.5 s, then no end in sight). The whole 0.5 s now takes about
/// a hundred renders; the bound on renders is what a slow machine cannot blur.
#[test]
fn the_box_clutter_regression_finishes_in_a_bounded_number_of_renders() {
    let dir = shared().join("data/sim-regressions");
    let mut cfg = SimConfig::new(SceneKind::Mesh(dir.join("box-clutter.ply")), 31, 0.5).with_resolution(168, 126);
    cfg.trajectory_file = Some(dir.join("box-clutter-path.txt"));
    let out = tempfile::tempdir().unwrap();
    let summary = sim::simulate(&cfg, out.path(), |_| {}).unwrap();
    assert_eq!(summary.frames, 11);
    // 0.5 s at the 250 us floor would be 2,000 renders; the regression made millions.
    assert!(summary.renders < 1000, "{} renders for 0.5 s", summary.renders);
    assert!(summary.events > 10_000, "{} events", summary.events);
}

/// Every family, every motion and the randomised sensor simulate (short, small) with depth in
/// every frame, and `--randomize-sensor` draws one of the presets deterministically.
#[test]
fn every_family_and_motion_simulates() {
    use evrecon_sim::motion::Motion;
    for (scene, motion) in [
        (SceneKind::Street, Motion::Turning),
        (SceneKind::Orbit, Motion::Handheld),
        (SceneKind::Room, Motion::Sideways),
        (SceneKind::Clutter, Motion::Forward),
        (SceneKind::Random, Motion::Orbit),
    ] {
        let out = tempfile::tempdir().unwrap();
        let mut cfg = SimConfig::new(scene.clone(), 4, 0.15).with_resolution(64, 48);
        cfg.motion = Some(motion);
        let s = sim::simulate(&cfg, out.path(), |_| {}).unwrap();
        assert_eq!(s.frames, 4, "{scene:?}");
        assert!(s.events > 0, "{scene:?} {motion:?}: no events");
        let d = read_npy_f32(&out.path().join("depth/000003.npy"));
        assert!(d.iter().filter(|v| **v > 0.0).count() > d.len() / 4, "{scene:?}: little depth");
        let toml = std::fs::read_to_string(out.path().join("scene.toml")).unwrap();
        assert!(toml.contains(&format!("motion = \"{}\"", motion.name())), "scene.toml records the motion");
    }
    let a = SimConfig::new(SceneKind::Room, 9, 1.0).randomize_sensor();
    assert_eq!(a, SimConfig::new(SceneKind::Room, 9, 1.0).randomize_sensor());
    let sizes: std::collections::BTreeSet<(u32, u32)> =
        (0..30).map(|s| SimConfig::new(SceneKind::Room, s, 1.0).randomize_sensor()).map(|c| (c.camera.width, c.camera.height)).collect();
    assert_eq!(sizes.len(), 3, "all three presets drawn: {sizes:?}");
    for s in 0..30 {
        let c = SimConfig::new(SceneKind::Room, s, 1.0).randomize_sensor();
        assert!((0.1..=0.5).contains(&c.events.c_pos) && (0.1..=0.5).contains(&c.events.c_neg));
        let hfov = 2.0 * (c.camera.width as f64 / 2.0 / c.camera.fx).atan();
        assert!((55f64.to_radians()..=100f64.to_radians()).contains(&hfov));
    }
}
