//! Alignment, fusion and meshing against the simulator's ground truth (the shipped samples).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use evrecon_core::sim_folder::SimFolder;
use evrecon_recon::align::{AlignOptions, ChunkChainer, Estimator, plan_chunks, robust_similarity, transform_frame, weighted_similarity};
use evrecon_recon::fusion::{ConsistencyOptions, Fusion, FusionOptions, fuse, sample_extent};
use evrecon_recon::metrics::{geometry_metrics, temporal_alignment_error, visible_samples};
use evrecon_recon::tsdf::{TsdfOptions, TsdfVolume};
use nalgebra::{Point3, Similarity3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, Normal};

fn sample(name: &str) -> (Vec<FrameGeometry>, TriangleMesh) {
    let dir = evrecon_tests::sample(name);
    let folder = SimFolder::open(&dir).unwrap_or_else(|e| panic!("the shipped sample is missing or broken: {e}"));
    let frames = (0..folder.frames.len()).map(|i| folder.load_frame(i).unwrap()).collect();
    let mesh = TriangleMesh::read(&dir.join("mesh.ply")).unwrap();
    (frames, mesh)
}

fn random_sim3(rng: &mut ChaCha8Rng) -> Similarity3<f64> {
    random_sim3_scaled(rng, 0.2..5.0)
}

fn random_sim3_scaled(rng: &mut ChaCha8Rng, scales: std::ops::Range<f64>) -> Similarity3<f64> {
    let axis = Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0));
    Similarity3::new(
        Vector3::new(rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0), rng.random_range(-5.0..5.0)),
        axis.normalize() * rng.random_range(0.1..2.5),
        rng.random_range(scales),
    )
}

fn sim_error(a: &Similarity3<f64>, b: &Similarity3<f64>) -> f64 {
    let ds = (a.scaling() - b.scaling()).abs() / b.scaling();
    let dr = a.isometry.rotation.angle_to(&b.isometry.rotation);
    let dt = (a.isometry.translation.vector - b.isometry.translation.vector).norm();
    ds.max(dr).max(dt / b.isometry.translation.vector.norm().max(1.0))
}

#[test]
fn alignment_recovers_a_known_sim3_exactly_and_under_outliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    for trial in 0..5 {
        let truth = random_sim3(&mut rng);
        let src: Vec<Point3<f64>> =
            (0..5000).map(|_| Point3::new(rng.random_range(-3.0..3.0), rng.random_range(-2.0..2.0), rng.random_range(2.0..20.0))).collect();
        let mut dst: Vec<Point3<f64>> = src.iter().map(|p| truth * p).collect();
        let conf: Vec<f64> = (0..src.len()).map(|_| 1.0 + rng.random_range(0.0..5.0)).collect();
        let fit = weighted_similarity(&src, &dst, &conf, Estimator::Umeyama).unwrap();
        assert!(sim_error(&fit, &truth) < 1e-6, "trial {trial}: clean error {}", sim_error(&fit, &truth));
        // 20 % gross outliers.
        let radius = 10.0 * truth.scaling();
        for p in dst.iter_mut().take(1000) {
            *p += Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)) * radius;
        }
        let robust = robust_similarity(&src, &dst, &conf, &AlignOptions::default()).unwrap();
        let ds = (robust.transform.scaling() / truth.scaling() - 1.0).abs();
        assert!(ds < 0.01, "trial {trial}: scale off by {:.2}% under 20% outliers", ds * 100.0);
        assert!((robust.inlier_ratio - 0.8).abs() < 0.05, "trial {trial}: inlier ratio {}", robust.inlier_ratio);
    }
}

#[test]
fn chained_copies_of_a_sample_come_back_to_the_ground_truth() {
    let (frames, _) = sample("street");
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let ranges = plan_chunks(frames.len(), 6, 3).unwrap();
    assert!(ranges.len() >= 3);
    let mut chainer = ChunkChainer::new(AlignOptions::default());
    let mut out = Vec::new();
    for (k, r) in ranges.iter().enumerate() {
        // Each chunk in its own random similarity frame, as a network pass would give it.
        let g = if k == 0 { Similarity3::identity() } else { random_sim3_scaled(&mut rng, 0.9..1.1) };
        let mut chunk: Vec<FrameGeometry> = frames[r.clone()].to_vec();
        for f in &mut chunk {
            transform_frame(f, &g);
        }
        let next_overlap = ranges.get(k + 1).map_or(0, |n| r.end.saturating_sub(n.start));
        out.extend(chainer.push(chunk, next_overlap).unwrap());
    }
    out.extend(chainer.finish());
    assert_eq!(out.iter().map(|f| f.index).collect::<Vec<_>>(), (0..frames.len()).collect::<Vec<_>>(), "every frame exactly once");
    for (a, b) in out.iter().zip(&frames) {
        let dc = (a.center() - b.center()).norm();
        assert!(dc < 1e-6, "frame {} centre off by {dc}", a.index);
        let dd = a.depth.iter().zip(&b.depth).map(|(x, y)| (x - y).abs() / y.max(1e-3)).fold(0f32, f32::max);
        assert!(dd < 1e-4, "frame {} depth off by {dd}", a.index);
    }
    for l in &chainer.links {
        assert!(l.flags.is_empty(), "{:?}", l.flags);
        assert!(l.fit.as_ref().unwrap().inlier_ratio > 0.99);
    }
}

#[test]
fn fusing_ground_truth_gives_the_ground_truth_surface() {
    let (frames, mesh) = sample("street");
    let tau = 0.05;
    let gt = visible_samples(&frames, tau / 2.0);
    // With the checks on, ground truth loses only what no other view can confirm.
    let (checked, report) = fuse(&frames, &FusionOptions::default(), |_| {});
    let m = geometry_metrics(&checked.positions, &mesh, &gt, tau).unwrap();
    println!("GT fusion, all checks: {m:?}\n{report:?}");
    assert!(m.precision >= 0.99, "precision {}", m.precision);
    assert!(report.inconsistent < report.pixels / 5, "{report:?}");
    let (cloud, report) = fuse(&frames, &FusionOptions::ground_truth(), |_| {});
    let m = geometry_metrics(&cloud.positions, &mesh, &gt, tau).unwrap();
    println!("GT fusion, ground-truth settings: {m:?}\n{report:?}");
    assert!(m.fscore >= 0.98, "F-score {} at tau {tau}", m.fscore);
    assert!(m.accuracy < 0.01, "accuracy {}", m.accuracy);
    // Self-consistent ground truth: TAE_self is ~0.
    // TAE of ground truth is small (only occlusions and nearest-pixel rounding) and grows with
    // frame-to-frame flicker: 5 % scale on every other frame.
    let tae_gt = temporal_alignment_error(&frames).unwrap();
    let mut flicker = frames.clone();
    for f in flicker.iter_mut().step_by(2) {
        f.depth.iter_mut().for_each(|d| *d *= 1.05);
    }
    let tae_flicker = temporal_alignment_error(&flicker).unwrap();
    println!("TAE ground truth {tae_gt:.3}, with 5% flicker {tae_flicker:.3}");
    assert!(tae_gt < 2.0 && tae_flicker > tae_gt + 3.0, "TAE {tae_gt} / {tae_flicker}");
}

#[test]
fn noisy_perturbed_chunks_still_fuse_and_outliers_are_removed() {
    let (frames, mesh) = sample("orbit");
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let noise = Normal::new(0.0f32, 0.02).unwrap();
    let mut noisy = frames.clone();
    let mut injected = 0u64;
    for f in &mut noisy {
        for d in &mut f.depth {
            if *d > 0.0 {
                if rng.random_range(0.0..1.0) < 0.02 {
                    // Gross outliers: 2 % of pixels at a random depth.
                    *d *= rng.random_range(0.3..3.0);
                    injected += 1;
                } else {
                    *d *= 1.0 + noise.sample(&mut rng);
                }
            }
        }
    }
    let split = noisy.len() / 2;
    let overlap = 4;
    let chunk_a = noisy[..split + overlap].to_vec();
    let mut chunk_b = noisy[split..].to_vec();
    let g = random_sim3(&mut rng);
    for f in &mut chunk_b {
        transform_frame(f, &g);
    }
    let mut chainer = ChunkChainer::new(AlignOptions::default());
    let mut aligned = chainer.push(chunk_a, overlap).unwrap();
    aligned.extend(chainer.push(chunk_b, 0).unwrap());
    aligned.extend(chainer.finish());
    assert_eq!(aligned.len(), frames.len());
    let link = &chainer.links[0];
    println!("link: {link:?}");
    assert!((link.cumulative_scale * g.scaling() - 1.0).abs() < 0.01, "scale recovered to 1%: {}", link.cumulative_scale * g.scaling());
    // Depth tolerance matched to the noise (2 % per view); statistical outlier removal off, so
    // what the gross outliers leave behind shows the consistency check alone.
    let opts = FusionOptions { consistency: Some(ConsistencyOptions { max_relative_depth: 0.05, ..Default::default() }), outliers: None, ..Default::default() };
    let tau = 0.05;
    let gt = visible_samples(&frames, tau / 2.0);
    let (cloud, report) = fuse(&aligned, &opts, |_| {});
    let m = geometry_metrics(&cloud.positions, &mesh, &gt, tau).unwrap();
    println!("noisy fusion: {m:?}\n{report:?}");
    assert!(m.fscore >= 0.9, "F-score {} at tau {tau}", m.fscore);
    // The injected outliers (depth x 0.3..3, so metres off the surface) are caught by the
    // consistency check: at most 10 % of them survive as points far from the GT mesh.
    let verts: Vec<parry3d::math::Vector> = mesh.vertices.iter().map(|v| parry3d::math::Vector::new(v[0], v[1], v[2])).collect();
    let tri = parry3d::shape::TriMesh::new(verts, mesh.triangles.clone()).unwrap();
    use parry3d::query::PointQuery;
    let gross = cloud.positions.iter().filter(|p| tri.distance_to_local_point(parry3d::math::Vector::new(p[0], p[1], p[2]), false) > 0.3).count();
    println!("injected {injected}, gross points left {gross}");
    assert!((gross as f64) <= 0.1 * injected as f64, "{gross} gross points survive of {injected} injected outliers");
}

#[test]
fn tsdf_mesh_of_ground_truth_lies_on_the_ground_truth_mesh() {
    let (frames, mesh) = sample("orbit");
    let extent = evrecon_recon::fusion::sample_extent(&frames);
    let mut vol = TsdfVolume::new(extent / 256.0, TsdfOptions::default());
    for f in &frames {
        vol.integrate(f);
    }
    let out = vol.extract_mesh();
    out.validate().unwrap();
    assert!(out.triangles.len() > 1000, "{} triangles", out.triangles.len());
    let tau = 2.0 * vol.voxel();
    let gt = visible_samples(&frames, tau / 2.0);
    let m = geometry_metrics(&out.vertices, &mesh, &gt, tau).unwrap();
    println!("TSDF mesh: {} vertices, {} triangles, voxel {:.4}: {m:?}", out.vertices.len(), out.triangles.len(), vol.voxel());
    assert!(m.precision > 0.95, "{m:?}");
    assert!(m.recall > 0.8, "{m:?}");
    // Triangles face the cameras that saw them: normals point towards free space.
    let normals = out.vertex_normals();
    let c = frames[0].center();
    let facing = out.vertices.iter().zip(&normals).filter(|(v, n)| {
        let to_cam = Vector3::new(c.x - v[0] as f64, c.y - v[1] as f64, c.z - v[2] as f64);
        to_cam.dot(&Vector3::new(n[0] as f64, n[1] as f64, n[2] as f64)) > 0.0
    });
    let ratio = facing.count() as f64 / out.vertices.len() as f64;
    assert!(ratio > 0.6, "only {ratio:.2} of the vertex normals face the first camera");
}

#[test]
fn streaming_fusion_holds_a_window_and_gives_the_same_cloud() {
    let (frames, _) = sample("street");
    let opts = FusionOptions::default();
    // What the all-frames-at-once implementation rejected on this sample (before streaming).
    assert_eq!(fuse(&frames, &opts, |_| {}).1.inconsistent, 27029);
    // A longer sequence (the sample three times over), fused with different thread counts:
    // batch sizes differ, so frames are fused and dropped on different schedules.
    let n = frames.len();
    let mut long: Vec<FrameGeometry> = Vec::new();
    for k in 0..3 {
        long.extend(frames.iter().map(|f| FrameGeometry { index: f.index + k * n, ..f.clone() }));
    }
    let pool = |n: usize| rayon::ThreadPoolBuilder::new().num_threads(n).build().unwrap();
    let (batch, _) = pool(1).install(|| fuse(&long, &opts, |_| {}));
    let (streamed, report, most) = pool(3).install(|| {
        let mut stream = Fusion::new(opts.clone(), sample_extent(&long));
        let mut most = 0;
        for f in &long {
            stream.push(f.clone());
            most = most.max(stream.frames_held());
        }
        let (c, r) = stream.finish();
        (c, r, most)
    });
    assert_eq!(streamed, batch, "same points, same order, same bytes");
    assert_eq!(report.frames, long.len());
    assert!(most <= 2 * 8 + 2 * 3 + 1, "held {most} of {} frames", long.len());
}
