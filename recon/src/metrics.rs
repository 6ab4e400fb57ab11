//! Evaluation metrics: depth (the E2Depth protocol of the EventVGGT tables), trajectory (ATE
//! and RPE as evo computes them), geometry against a ground-truth mesh (accuracy,
//! completeness, Chamfer, precision / recall / F-score) and temporal consistency (TAE).

use std::collections::HashMap;

use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Isometry3, Point3, Similarity3};
use parry3d::query::PointQuery;
use rayon::prelude::*;

use crate::align::{Estimator, weighted_similarity};

/// Which depth protocol: the E2Depth script exactly (GT re-normalised by its per-frame max,
/// pixels at the max excluded), or plain metric depth (GT used as is; 0 / NaN = invalid).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum DepthProtocol {
    /// `uzh-rpg/rpg_e2depth` `evaluation.py` (MVSEC, DENSE).
    E2depth,
    /// Metric GT with invalid = 0 / NaN / >= D_max (simulator folders, DSEC depth).
    Metric,
}

/// Depth metrics of one selection of pixels (metrics.md §2, item 6).
#[derive(Clone, Copy, Debug, Default, PartialEq, serde::Serialize)]
pub struct DepthMetrics {
    /// Pixels evaluated.
    pub n: usize,
    /// Mean absolute error (metres).
    pub mean_abs: f64,
    /// Fraction with `max(T/P, P/T) <= 1.25^k`, k = 1, 2, 3.
    pub delta: [f64; 3],
    /// Mean |T - P| / T.
    pub abs_rel: f64,
    /// Mean |T - P|^2 / T^2.
    pub sq_rel: f64,
    /// Root mean squared error.
    pub rmse: f64,
    /// Root mean squared log error.
    pub rmse_log: f64,
    /// Scale-invariant log error (no root, no x100).
    pub silog: f64,
}

const EPS: f64 = 1e-5;

/// Metrics of one frame per the protocol, at an optional cut-off (pixels with GT >= cut-off
/// excluded). `None` when no pixel is selected.
pub fn depth_metrics(gt: &[f32], pred: &[f32], d_max: f32, cutoff: Option<f32>, protocol: DepthProtocol) -> Option<DepthMetrics> {
    assert_eq!(gt.len(), pred.len());
    let mut t: Vec<f64> = gt.iter().map(|&v| if v.is_nan() { f64::NAN } else { (v as f64).clamp(0.0, d_max as f64) }).collect();
    let m = match protocol {
        DepthProtocol::E2depth => {
            let mx = t.iter().copied().filter(|v| !v.is_nan()).fold(f64::NEG_INFINITY, f64::max);
            if !(mx > 0.0) {
                return None;
            }
            for v in &mut t {
                *v = *v / mx * d_max as f64;
            }
            t.iter().copied().filter(|v| !v.is_nan()).fold(f64::NEG_INFINITY, f64::max)
        }
        DepthProtocol::Metric => d_max as f64,
    };
    let (mut n, mut abs, mut d, mut ar, mut sr, mut sq, mut g2, mut g) = (0usize, 0.0, [0usize; 3], 0.0, 0.0, 0.0, 0.0, 0.0);
    for (tv, &pv) in t.iter().zip(pred) {
        let p = pv as f64;
        let tv = *tv;
        if !(p > 0.0 && p < m && tv > 0.0 && tv < m) {
            continue;
        }
        if let Some(c) = cutoff
            && !(tv < c as f64)
        {
            continue;
        }
        n += 1;
        let e = (tv - p).abs();
        abs += e;
        let r = (tv / (p + EPS)).max(p / (tv + EPS));
        for k in 0..3 {
            if r <= 1.25f64.powi(k as i32 + 1) {
                d[k] += 1;
            }
        }
        ar += e / (tv + EPS);
        sr += e * e / (tv * tv + EPS);
        sq += e * e;
        let lg = (tv + EPS).ln() - (p + EPS).ln();
        g2 += lg * lg;
        g += lg;
    }
    if n == 0 {
        return None;
    }
    let nf = n as f64;
    Some(DepthMetrics {
        n,
        mean_abs: abs / nf,
        delta: [d[0] as f64 / nf, d[1] as f64 / nf, d[2] as f64 / nf],
        abs_rel: ar / nf,
        sq_rel: sr / nf,
        rmse: (sq / nf).sqrt(),
        rmse_log: (g2 / nf).sqrt(),
        silog: g2 / nf - (g / nf).powi(2),
    })
}

/// Mean of per-frame metrics (E2Depth averaging: frames with no selected pixel are skipped).
pub fn mean_metrics(frames: &[DepthMetrics]) -> Option<DepthMetrics> {
    if frames.is_empty() {
        return None;
    }
    let k = frames.len() as f64;
    let mut m = DepthMetrics::default();
    for f in frames {
        m.n += f.n;
        m.mean_abs += f.mean_abs / k;
        for j in 0..3 {
            m.delta[j] += f.delta[j] / k;
        }
        m.abs_rel += f.abs_rel / k;
        m.sq_rel += f.sq_rel / k;
        m.rmse += f.rmse / k;
        m.rmse_log += f.rmse_log / k;
        m.silog += f.silog / k;
    }
    Some(m)
}

/// How predicted depth is scaled to the GT before the metrics (VGGT depth is up to scale).
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum ScaleAlign {
    /// Use the prediction as is.
    None,
    /// Per frame, `median(T) / median(P)`.
    FrameMedian,
    /// One median ratio over the whole sequence.
    SequenceMedian,
    /// Per frame, least squares `argmin_s sum (s P - T)^2`.
    FrameLsq,
    /// One least-squares scale over the sequence.
    SequenceLsq,
}

fn valid_pairs<'a>(gt: &'a [f32], pred: &'a [f32], d_max: f32) -> impl Iterator<Item = (f64, f64)> + 'a {
    gt.iter().zip(pred).filter(move |(t, p)| **t > 0.0 && **t < d_max && p.is_finite() && **p > 0.0).map(|(t, p)| (*t as f64, *p as f64))
}

fn median(v: &mut [f64]) -> f64 {
    let mid = v.len() / 2;
    *v.select_nth_unstable_by(mid, f64::total_cmp).1
}

/// Scale factors (one per frame) for `mode`, from the valid pixels (GT in (0, d_max)).
pub fn scale_factors(gts: &[&[f32]], preds: &[&[f32]], d_max: f32, mode: ScaleAlign) -> Vec<f64> {
    let lsq = |pairs: &mut dyn Iterator<Item = (f64, f64)>| {
        let (tp, pp) = pairs.fold((0.0, 0.0), |(a, b), (t, p)| (a + t * p, b + p * p));
        if pp > 0.0 { tp / pp } else { 1.0 }
    };
    let med = |pairs: &mut dyn Iterator<Item = (f64, f64)>| {
        let (mut t, mut p): (Vec<f64>, Vec<f64>) = pairs.unzip();
        if t.is_empty() { 1.0 } else { median(&mut t) / median(&mut p) }
    };
    let n = gts.len();
    match mode {
        ScaleAlign::None => vec![1.0; n],
        ScaleAlign::FrameMedian => (0..n).map(|i| med(&mut valid_pairs(gts[i], preds[i], d_max))).collect(),
        ScaleAlign::FrameLsq => (0..n).map(|i| lsq(&mut valid_pairs(gts[i], preds[i], d_max))).collect(),
        ScaleAlign::SequenceMedian => {
            let s = med(&mut (0..n).flat_map(|i| valid_pairs(gts[i], preds[i], d_max)));
            vec![s; n]
        }
        ScaleAlign::SequenceLsq => {
            let s = lsq(&mut (0..n).flat_map(|i| valid_pairs(gts[i], preds[i], d_max)));
            vec![s; n]
        }
    }
}

/// Trajectory errors after Sim(3) Umeyama alignment of the positions (evo `-as`).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct TrajectoryMetrics {
    /// Poses compared.
    pub poses: usize,
    /// ATE: RMSE of position errors after alignment (GT units).
    pub ate: f64,
    /// RPE over consecutive frames: RMSE of the translation part (GT units).
    pub rpe_trans: f64,
    /// RPE over consecutive frames: RMSE of the rotation angle (degrees).
    pub rpe_rot: f64,
    /// Scale of the alignment (estimate -> GT).
    pub scale: f64,
    /// The alignment itself (estimate -> GT), to bring the estimate's geometry along.
    #[serde(skip)]
    pub alignment: Similarity3<f64>,
}

/// ATE / RPE of estimated world-from-camera poses against GT ones (same length, same frames).
/// `None` with fewer than 3 poses or degenerate positions.
pub fn trajectory_metrics(est: &[Isometry3<f64>], gt: &[Isometry3<f64>]) -> Option<TrajectoryMetrics> {
    if est.len() != gt.len() || est.len() < 3 {
        return None;
    }
    let pe: Vec<Point3<f64>> = est.iter().map(|p| Point3::from(p.translation.vector)).collect();
    let pg: Vec<Point3<f64>> = gt.iter().map(|p| Point3::from(p.translation.vector)).collect();
    let sim = weighted_similarity(&pe, &pg, &vec![1.0; pe.len()], Estimator::Umeyama)?;
    let s = sim.scaling();
    let aligned: Vec<Isometry3<f64>> = est
        .iter()
        .map(|p| {
            let t = sim.isometry.translation.vector + (sim.isometry.rotation * p.translation.vector) * s;
            Isometry3::from_parts(t.into(), sim.isometry.rotation * p.rotation)
        })
        .collect();
    let n = est.len() as f64;
    let ate = (aligned.iter().zip(gt).map(|(a, g)| (a.translation.vector - g.translation.vector).norm_squared()).sum::<f64>() / n).sqrt();
    let (mut tr, mut rot) = (0.0, 0.0);
    for i in 0..est.len() - 1 {
        let rel_gt = gt[i].inverse() * gt[i + 1];
        let rel_est = aligned[i].inverse() * aligned[i + 1];
        let e = rel_gt.inverse() * rel_est;
        tr += e.translation.vector.norm_squared();
        rot += e.rotation.angle().to_degrees().powi(2);
    }
    let m = (est.len() - 1) as f64;
    Some(TrajectoryMetrics { poses: est.len(), ate, rpe_trans: (tr / m).sqrt(), rpe_rot: (rot / m).sqrt(), scale: s, alignment: sim })
}

/// Geometry against ground truth (T&T / DTU conventions).
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct GeometryMetrics {
    /// Threshold for precision / recall (GT units).
    pub tau: f64,
    /// Mean distance from reconstructed points to the GT mesh.
    pub accuracy: f64,
    /// Mean distance from GT samples to the reconstruction.
    pub completeness: f64,
    /// (accuracy + completeness) / 2.
    pub chamfer: f64,
    /// Fraction of reconstructed points within tau of the GT mesh.
    pub precision: f64,
    /// Fraction of GT samples within tau of the reconstruction.
    pub recall: f64,
    /// 2PR / (P + R).
    pub fscore: f64,
    /// Reconstructed points evaluated.
    pub points: usize,
    /// GT samples evaluated.
    pub gt_samples: usize,
}

/// GT surface samples for completeness: the ground-truth depth of every frame back-projected
/// (so only the surface the camera saw counts), voxel-averaged at `voxel` (T&T uses tau / 2).
pub fn visible_samples(frames: &[FrameGeometry], voxel: f64) -> Vec<[f32; 3]> {
    let mut grid: HashMap<[i64; 3], ([f64; 3], u32)> = HashMap::new();
    for f in frames {
        let wfc = f.world_from_cam();
        for v in 0..f.height() {
            for u in 0..f.width() {
                if let Some(d) = f.depth_at(u, v) {
                    let p = wfc * f.unproject_cam(u as f64, v as f64, d as f64);
                    let key = [(p.x / voxel).floor() as i64, (p.y / voxel).floor() as i64, (p.z / voxel).floor() as i64];
                    let e = grid.entry(key).or_insert(([0.0; 3], 0));
                    for k in 0..3 {
                        e.0[k] += p[k];
                    }
                    e.1 += 1;
                }
            }
        }
    }
    let mut cells: Vec<_> = grid.into_iter().collect();
    cells.sort_unstable_by_key(|c| c.0);
    cells.into_iter().map(|(_, (s, n))| [(s[0] / n as f64) as f32, (s[1] / n as f64) as f32, (s[2] / n as f64) as f32]).collect()
}

/// Accuracy / completeness / F-score of `points` against the GT mesh and GT samples.
/// `None` when either side is empty or the mesh is invalid.
pub fn geometry_metrics(points: &[[f32; 3]], mesh: &TriangleMesh, gt_samples: &[[f32; 3]], tau: f64) -> Option<GeometryMetrics> {
    if points.is_empty() || gt_samples.is_empty() || mesh.triangles.is_empty() {
        return None;
    }
    let verts: Vec<parry3d::math::Vector> = mesh.vertices.iter().map(|v| parry3d::math::Vector::new(v[0], v[1], v[2])).collect();
    let tri = parry3d::shape::TriMesh::new(verts, mesh.triangles.clone()).ok()?;
    let acc: Vec<f64> = points.par_iter().map(|p| tri.distance_to_local_point(parry3d::math::Vector::new(p[0], p[1], p[2]), false) as f64).collect();
    let tree = ImmutableKdTree::<f32, 3>::new_from_slice(points).ok()?;
    let comp: Vec<f64> = gt_samples.par_iter().map(|g| (tree.query(g).nearest_one::<SquaredEuclidean<f32>>().execute().distance as f64).sqrt()).collect();
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let frac = |v: &[f64]| v.iter().filter(|d| **d < tau).count() as f64 / v.len() as f64;
    let (accuracy, completeness) = (mean(&acc), mean(&comp));
    let (precision, recall) = (frac(&acc), frac(&comp));
    let fscore = if precision + recall > 0.0 { 2.0 * precision * recall / (precision + recall) } else { 0.0 };
    Some(GeometryMetrics {
        tau,
        accuracy,
        completeness,
        chamfer: 0.5 * (accuracy + completeness),
        precision,
        recall,
        fscore,
        points: points.len(),
        gt_samples: gt_samples.len(),
    })
}

/// Temporal alignment error (Video Depth Anything's TAE, step 2 onwards): each frame's depth
/// is moved into the next frame with the frames' own poses (nearest pixel, last write wins),
/// AbsRel against that frame's depth, both directions; `100 x sum / (2 (N - 1))`. With the
/// prediction's own poses this is the GT-free `TAE_self`. `None` with fewer than 2 frames.
pub fn temporal_alignment_error(frames: &[FrameGeometry]) -> Option<f64> {
    if frames.len() < 2 {
        return None;
    }
    let pair = |a: &FrameGeometry, b: &FrameGeometry| -> f64 {
        let (w, h) = (b.width(), b.height());
        let mut proj = vec![0f32; w * h];
        let to_b = b.cam_from_world * a.world_from_cam();
        for v in 0..a.height() {
            for u in 0..a.width() {
                let Some(d) = a.depth_at(u, v) else { continue };
                let x = to_b * a.unproject_cam(u as f64, v as f64, d as f64);
                if x.z <= 0.0 {
                    continue;
                }
                let pu = (b.camera.fx * x.x / x.z + b.camera.cx).round();
                let pv = (b.camera.fy * x.y / x.z + b.camera.cy).round();
                if pu >= 0.0 && pv >= 0.0 && pu < w as f64 && pv < h as f64 {
                    proj[pv as usize * w + pu as usize] = x.z as f32;
                }
            }
        }
        let (mut s, mut n) = (0.0, 0usize);
        for (i, p) in proj.iter().enumerate() {
            let t = b.depth[i];
            if *p > 0.0 && t.is_finite() && t > 0.0 {
                s += ((t - *p).abs() / t) as f64;
                n += 1;
            }
        }
        if n == 0 { 0.0 } else { s / n as f64 }
    };
    let errors: Vec<f64> = (0..frames.len() - 1).into_par_iter().map(|i| pair(&frames[i], &frames[i + 1]) + pair(&frames[i + 1], &frames[i])).collect();
    Some(100.0 * errors.iter().sum::<f64>() / (2.0 * (frames.len() - 1) as f64))
}

#[cfg(test)]
mod tests {
    use super::*;

    /// metrics.md §5 test vector (E2Depth rules, metric predictions, D_max = 80).
    #[test]
    fn depth_metrics_match_the_documented_vector() {
        let gt = [5.0, 15.0, 25.0, 35.0, f32::NAN, 80.0];
        let pred = [6.0, 12.0, 30.0, 30.0, 10.0, 70.0];
        let rows: [(Option<f32>, usize, f64, f64, f64, f64, f64, f64); 4] = [
            (None, 4, 3.5, 0.1857141, 0.0351020, 3.8729833, 0.1871080, 0.0349994),
            (Some(10.0), 1, 1.0, 0.1999996, 0.0399998, 1.0, 0.1823212, 0.0),
            (Some(20.0), 2, 2.0, 0.1999997, 0.0400000, 2.2360680, 0.2037572, 0.0411004),
            (Some(30.0), 3, 3.0, 0.1999998, 0.0400000, 3.4156503, 0.1968715, 0.0365337),
        ];
        for (cut, n, abs, ar, sr, rms, rlog, silog) in rows {
            let m = depth_metrics(&gt, &pred, 80.0, cut, DepthProtocol::E2depth).unwrap();
            assert_eq!(m.n, n, "{cut:?}");
            let close = |a: f64, b: f64| (a - b).abs() < 2e-7;
            assert!(close(m.mean_abs, abs), "{cut:?} abs {}", m.mean_abs);
            assert_eq!(m.delta[0], 1.0, "{cut:?}");
            assert!(close(m.abs_rel, ar), "{cut:?} absrel {}", m.abs_rel);
            assert!(close(m.sq_rel, sr), "{cut:?} sqrel {}", m.sq_rel);
            assert!(close(m.rmse, rms), "{cut:?} rms {}", m.rmse);
            assert!(close(m.rmse_log, rlog), "{cut:?} rmslog {}", m.rmse_log);
            assert!(close(m.silog, silog), "{cut:?} silog {}", m.silog);
        }
    }

    #[test]
    fn scale_alignment_recovers_a_global_factor() {
        let gt = [2.0f32, 4.0, 8.0, 0.0];
        let pred = [1.0f32, 2.0, 4.0, 3.0];
        for mode in [ScaleAlign::FrameMedian, ScaleAlign::FrameLsq, ScaleAlign::SequenceLsq, ScaleAlign::SequenceMedian] {
            let s = scale_factors(&[&gt], &[&pred], 80.0, mode);
            assert!((s[0] - 2.0).abs() < 1e-12, "{mode:?} {s:?}");
        }
    }

    #[test]
    fn trajectory_metrics_are_zero_for_a_similar_copy_and_see_a_shift() {
        let gt: Vec<Isometry3<f64>> = (0..10)
            .map(|i| {
                Isometry3::new(nalgebra::Vector3::new(i as f64, (i as f64 * 0.3).sin(), 0.1 * i as f64), nalgebra::Vector3::new(0.0, 0.05 * i as f64, 0.0))
            })
            .collect();
        let sim = nalgebra::Similarity3::new(nalgebra::Vector3::new(1.0, -2.0, 0.5), nalgebra::Vector3::new(0.1, 0.2, -0.3), 0.5);
        let est: Vec<Isometry3<f64>> = gt
            .iter()
            .map(|p| {
                let t = sim.isometry.translation.vector + (sim.isometry.rotation * p.translation.vector) * sim.scaling();
                Isometry3::from_parts(t.into(), sim.isometry.rotation * p.rotation)
            })
            .collect();
        let m = trajectory_metrics(&est, &gt).unwrap();
        assert!(m.ate < 1e-9 && m.rpe_trans < 1e-9 && m.rpe_rot < 1e-6, "{m:?}");
        assert!((m.scale - 2.0).abs() < 1e-9);
        let mut moved = est.clone();
        moved[5].translation.vector.x += 0.5; // 1.0 in GT units after the 2x scale
        let m = trajectory_metrics(&moved, &gt).unwrap();
        assert!(m.ate > 0.1 && m.rpe_trans > 0.3, "{m:?}");
    }
}
