//! Loop closure on a closed trajectory with known drift: a camera turning on a circle inside
//! an analytic box room (exact depth), its chunks drifted by a Sim(3) that compounds from
//! chunk to chunk, as chaining does. Closing the loop must find the pair of chunks that meet,
//! and bring the trajectory back towards the truth.

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::frame_store::FrameSequence;
use evrecon_core::geometry::FrameGeometry;
use evrecon_recon::align::transform_frame;
use evrecon_recon::loops::{CorrectedFrames, LoopOptions, chunk_of_frames, close_loops};
use evrecon_recon::metrics::trajectory_metrics;
use nalgebra::{Isometry3, Similarity3, Translation3, UnitQuaternion, Vector3};

/// Frame `i` of `n` on a circle of radius 0.5 m in a 6 x 3 x 5 m room, looking outwards.
fn room_frame(i: usize, n: usize) -> FrameGeometry {
    let (w, h) = (96u32, 72u32);
    let camera = CameraModel { width: w, height: h, fx: 60.0, fy: 60.0, cx: 47.5, cy: 35.5, distortion: Distortion::None };
    let angle = i as f64 / n as f64 * std::f64::consts::TAU;
    let centre = Vector3::new(0.5 * angle.cos() + 0.4, 0.1, 0.5 * angle.sin() - 0.3);
    // Camera z (forward) radially outwards in the x-z plane, y down.
    let rotation = UnitQuaternion::from_euler_angles(0.0, std::f64::consts::FRAC_PI_2 - angle, 0.0);
    let world_from_cam = Isometry3::from_parts(Translation3::from(centre), rotation);
    let (lo, hi) = (Vector3::new(-3.0, -1.5, -2.5), Vector3::new(3.0, 1.5, 2.5));
    let mut depth = Vec::with_capacity((w * h) as usize);
    let mut colors = Vec::with_capacity((w * h) as usize);
    for v in 0..h {
        for u in 0..w {
            let ray_c = Vector3::new((u as f64 - camera.cx) / camera.fx, (v as f64 - camera.cy) / camera.fy, 1.0);
            let ray = world_from_cam.rotation * ray_c;
            let mut t = f64::INFINITY;
            for a in 0..3 {
                for bound in [lo[a], hi[a]] {
                    if ray[a].abs() > 1e-12 {
                        let s = (bound - centre[a]) / ray[a];
                        if s > 0.0 {
                            t = t.min(s);
                        }
                    }
                }
            }
            // Pillars and crates between the circle and the walls: every view sees surfaces at
            // several depths (walls alone leave the scale free about their corner).
            let pillars = (0..8).map(|k| {
                let a = k as f64 * std::f64::consts::FRAC_PI_4 + 0.35;
                let c = Vector3::new(0.4 + 1.6 * a.cos(), 0.0, -0.3 + 1.6 * a.sin());
                let half = Vector3::new(0.15, if k % 2 == 0 { 1.5 } else { 0.6 }, 0.15);
                (c - half + Vector3::new(0.0, if k % 2 == 0 { 0.0 } else { 0.9 }, 0.0), c + half + Vector3::new(0.0, if k % 2 == 0 { 0.0 } else { 0.9 }, 0.0))
            });
            for (bmin, bmax) in pillars {
                let (mut t0, mut t1) = (0.0f64, f64::INFINITY);
                for a in 0..3 {
                    let inv = 1.0 / ray[a];
                    let (s0, s1) = ((bmin[a] - centre[a]) * inv, (bmax[a] - centre[a]) * inv);
                    t0 = t0.max(s0.min(s1));
                    t1 = t1.min(s0.max(s1));
                }
                if t0 <= t1 && t0 > 0.0 {
                    t = t.min(t0);
                }
            }
            let p = centre + ray * t;
            depth.push(t as f32);
            let checker = ((p.x * 3.0).floor() + (p.y * 3.0).floor() + (p.z * 3.0).floor()) as i64 & 1;
            colors.push(if checker == 0 { [200, 180, 160] } else { [60, 70, 90] });
        }
    }
    FrameGeometry {
        index: i,
        t_us: i as i64 * 50_000,
        camera,
        cam_from_world: world_from_cam.inverse(),
        confidence: vec![2.0; depth.len()],
        depth,
        colors: Some(colors),
    }
}

#[test]
fn closing_the_loop_undoes_compounding_drift() {
    let (n, step) = (48usize, 8usize);
    let truth: Vec<FrameGeometry> = (0..n).map(|i| room_frame(i, n)).collect();
    let chunks = n / step;
    let chunk_of = chunk_of_frames(n, step, chunks);
    // Chaining error per link: 1.5 degrees, 3 cm, 1.5 % scale; chunk k carries it k times,
    // about the trajectory's centre (as a link error acts on the chunk it joins).
    let link = Similarity3::from_parts(Translation3::new(0.03, -0.01, 0.02), UnitQuaternion::from_euler_angles(0.005, 0.026, -0.004), 1.015);
    let mut drift = vec![Similarity3::identity(); chunks];
    for k in 1..chunks {
        drift[k] = drift[k - 1] * link;
    }
    let drifted: Vec<FrameGeometry> = truth
        .iter()
        .map(|f| {
            let mut f = f.clone();
            let chunk = chunk_of[f.index];
            transform_frame(&mut f, &drift[chunk]);
            f
        })
        .collect();
    let poses = |frames: &dyn Fn(usize) -> Isometry3<f64>| -> Vec<Isometry3<f64>> { (0..n).map(frames).collect() };
    let gt = poses(&|i| truth[i].cam_from_world);
    let before = trajectory_metrics(&poses(&|i| drifted[i].cam_from_world), &gt).expect("trajectory metrics");

    let (corrections, report) = close_loops(&drifted, &chunk_of, &LoopOptions::default()).expect("loop closure");
    println!("{report:#?}");
    let accepted: Vec<_> = report.edges.iter().filter(|e| e.accepted).collect();
    assert!(!accepted.is_empty(), "no loop edge accepted: {:#?}", report.edges);
    assert!(accepted.iter().any(|e| e.chunk_a == 0 && e.chunk_b == chunks - 1), "the first and last chunks meet: {accepted:#?}");
    let corrected = CorrectedFrames::new(&drifted, chunk_of.clone(), corrections);
    let after = trajectory_metrics(&poses(&|i| corrected.header(i).cam_from_world), &gt).expect("trajectory metrics");
    println!("ATE before {:.4} m, after {:.4} m", before.ate, after.ate);
    assert!(after.ate < 0.35 * before.ate, "ATE {:.4} -> {:.4}", before.ate, after.ate);
    // Headers and frames agree (the same correction reaches the pixels).
    let f = corrected.frame(n - 1).unwrap();
    assert_eq!(f.cam_from_world, corrected.header(n - 1).cam_from_world);
}

#[test]
fn without_a_loop_nothing_changes() {
    // Half a circle: the ends never meet.
    let n = 24;
    let frames: Vec<FrameGeometry> = (0..n).map(|i| room_frame(i, 2 * n)).collect();
    let chunk_of = chunk_of_frames(n, 8, 3);
    let (corrections, report) = close_loops(&frames, &chunk_of, &LoopOptions::default()).unwrap();
    assert!(report.edges.iter().all(|e| !e.accepted), "{:#?}", report.edges);
    assert!(corrections.iter().all(|c| *c == Similarity3::identity()));
}
