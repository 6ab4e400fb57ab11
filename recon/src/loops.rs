//! Loop closure over chunks (VGGT-Long's idea, with geometry instead of image retrieval):
//! loop candidates are frame pairs from non-adjacent chunks whose cameras come close and look
//! the same way; each candidate's Sim(3) comes from projective ICP between the two frames'
//! depth maps (a robust Umeyama fit per round); then a Sim(3) pose graph — sequential edges
//! keep each chunk link as chained, loop edges pull the ends together, Huber-robust, chunk 0
//! fixed — is solved by Levenberg–Marquardt. The result is one correction per chunk, applied
//! to its frames as they are read ([`CorrectedFrames`]).
//!
//! Written by hand: no Rust crate offers a Sim(3) pose graph (the graph is small — one node
//! per chunk — so the normal equations are dense).

use std::borrow::Cow;

use evrecon_core::frame_store::{FrameHeader, FrameSequence, FrameStoreError};
use evrecon_core::geometry::FrameGeometry;
use nalgebra::{DMatrix, DVector, Point3, Similarity3, Translation3, UnitQuaternion, Vector3};

use crate::align::{transform_frame, transform_pose};

/// Loop-closure settings.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LoopOptions {
    /// Candidate when two camera centres are closer than this fraction of the trajectory's
    /// bounding-box diagonal.
    pub radius_relative: f64,
    /// ... and their optical axes differ by less than this (degrees).
    pub max_view_angle_deg: f64,
    /// Chunks closer than this in the sequence are not loop candidates (their link is
    /// already an edge).
    pub min_chunk_gap: usize,
    /// At most this many loop edges (the closest candidates).
    pub max_edges: usize,
    /// Projective ICP rounds per candidate.
    pub icp_iterations: usize,
    /// Accept an edge when its inlier ratio (pairs within 2 % of their depth) is at least this ...
    pub min_inlier_ratio: f64,
    /// ... and its median point-to-plane residual / depth at most this.
    pub max_median_residual: f64,
    /// Weight of a loop edge relative to a sequential one.
    pub loop_weight: f64,
    /// Huber threshold on an edge's residual norm (radians / relative units).
    pub huber: f64,
    /// Levenberg–Marquardt iterations at most.
    pub max_iterations: usize,
    /// Largest graph solved (nodes = chunks; the normal equations are dense 7n x 7n).
    pub max_chunks: usize,
}

impl Default for LoopOptions {
    fn default() -> Self {
        LoopOptions {
            radius_relative: 0.25,
            max_view_angle_deg: 30.0,
            min_chunk_gap: 2,
            max_edges: 20,
            icp_iterations: 30,
            min_inlier_ratio: 0.5,
            max_median_residual: 0.01,
            loop_weight: 10.0,
            huber: 0.05,
            max_iterations: 50,
            max_chunks: 400,
        }
    }
}

/// One loop candidate and what came of it.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LoopEdge {
    /// Frame positions (in the sequence) of the pair; `frame_a` is in the earlier chunk.
    pub frame_a: usize,
    /// The later frame.
    pub frame_b: usize,
    /// Their chunks.
    pub chunk_a: usize,
    /// The later chunk.
    pub chunk_b: usize,
    /// Camera-centre distance before closing (scene units).
    pub distance: f64,
    /// ICP inlier ratio (0 when ICP found too few correspondences).
    pub inlier_ratio: f64,
    /// ICP median point-to-plane residual / depth.
    pub median_residual: f64,
    /// Scale of the fitted Sim(3) (1 = no scale drift between the two).
    pub scale: f64,
    /// Whether the edge entered the graph.
    pub accepted: bool,
    /// Its residual norm after optimisation.
    pub residual_after: Option<f64>,
}

/// What loop closure did.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct LoopReport {
    /// Candidates examined (edges listed below).
    pub edges: Vec<LoopEdge>,
    /// Levenberg–Marquardt iterations run (0 when no edge was accepted).
    pub iterations: usize,
    /// Robust cost before and after.
    pub cost_before: f64,
    /// After.
    pub cost_after: f64,
    /// Per chunk: the correction's translation norm (scene units), rotation (degrees), scale.
    pub corrections: Vec<[f64; 3]>,
}

/// Which chunk each frame position belongs to when chunk `k` starts at frame `k x step`
/// (`step` = chunk length - overlap, as `reconstruct` cuts them) and there are `chunks` of
/// them; a shared frame counts to the later chunk, which re-predicted it.
pub fn chunk_of_frames(frames: usize, step: usize, chunks: usize) -> Vec<usize> {
    (0..frames).map(|i| (i / step.max(1)).min(chunks.saturating_sub(1))).collect()
}

/// The diagonal of the camera centres' bounding box: the scene length loop closure measures
/// its radius and translations in.
fn trajectory_extent(headers: &[FrameHeader]) -> f64 {
    if headers.is_empty() {
        return 0.0;
    }
    let (mut lo, mut hi) = (Vector3::repeat(f64::INFINITY), Vector3::repeat(f64::NEG_INFINITY));
    for h in headers {
        let c = h.world_from_cam().translation.vector;
        lo = lo.inf(&c);
        hi = hi.sup(&c);
    }
    (hi - lo).norm()
}

/// Loop candidates: per pair of chunks at least `min_chunk_gap` apart, the closest pair of
/// frames looking the same way, if within the radius; the closest `max_edges` overall.
pub fn find_candidates(headers: &[FrameHeader], chunk_of: &[usize], opts: &LoopOptions) -> Vec<(usize, usize, f64)> {
    let centres: Vec<Vector3<f64>> = headers.iter().map(|h| h.world_from_cam().translation.vector).collect();
    let axes: Vec<Vector3<f64>> = headers.iter().map(|h| h.world_from_cam().rotation * Vector3::z()).collect();
    let radius = opts.radius_relative * trajectory_extent(headers);
    let min_cos = opts.max_view_angle_deg.to_radians().cos();
    let mut best: std::collections::BTreeMap<(usize, usize), (usize, usize, f64)> = std::collections::BTreeMap::new();
    for a in 0..headers.len() {
        for b in a + 1..headers.len() {
            let (ca, cb) = (chunk_of[a], chunk_of[b]);
            if cb < ca + opts.min_chunk_gap.max(1) {
                continue;
            }
            let d = (centres[a] - centres[b]).norm();
            if d > radius || axes[a].dot(&axes[b]) < min_cos {
                continue;
            }
            let e = best.entry((ca, cb)).or_insert((a, b, d));
            if d < e.2 {
                *e = (a, b, d);
            }
        }
    }
    let mut out: Vec<(usize, usize, f64)> = best.into_values().collect();
    out.sort_by(|x, y| x.2.total_cmp(&y.2).then((x.0, x.1).cmp(&(y.0, y.1))));
    out.truncate(opts.max_edges);
    out
}

/// How well frame `b`'s surface lies on frame `a`'s after a loop fit.
#[derive(Clone, Debug)]
pub struct IcpFit {
    /// Maps `b`'s world onto `a`'s.
    pub transform: Similarity3<f64>,
    /// Fraction of pairs within the Huber threshold (2 % of their depth).
    pub inlier_ratio: f64,
    /// Median point-to-plane distance / depth.
    pub median_residual: f64,
    /// Pairs in the last round.
    pub pairs: usize,
}

/// The Sim(3) mapping frame `b`'s surface onto frame `a`'s (world coordinates), by projective
/// point-to-plane ICP: `b`'s points (every 4th pixel) go through the current estimate into
/// `a`'s camera and meet `a`'s surface (point and depth-map normal) at the pixel they land on;
/// a Gauss–Newton step on the 7 Sim(3) parameters with Huber weights (threshold 2 % of the
/// depth) minimises the distances along the normals. Point-to-point pairs slide along walls
/// and, with a free scale, shrink every round (regression dilution); along the normal they
/// converge from several degrees off. `None` when fewer than 100 pairs meet.
pub fn icp_similarity(a: &FrameGeometry, b: &FrameGeometry, iterations: usize) -> Option<IcpFit> {
    let wfc_b = b.world_from_cam();
    let source: Vec<(Point3<f64>, f64)> = (0..b.height())
        .step_by(4)
        .flat_map(|v| (0..b.width()).step_by(4).map(move |u| (u, v)))
        .filter_map(|(u, v)| b.depth_at(u, v).map(|d| (wfc_b * b.unproject_cam(u as f64, v as f64, d as f64), b.confidence[v * b.width() + u] as f64)))
        .collect();
    let wfc_a = a.world_from_cam();
    let centre = Point3::from(wfc_a.translation.vector);
    let surface = |u: usize, v: usize| -> Option<(Point3<f64>, Vector3<f64>)> {
        if u == 0 || v == 0 || u + 1 >= a.width() || v + 1 >= a.height() {
            return None;
        }
        let p = |u: usize, v: usize| a.depth_at(u, v).map(|d| a.unproject_cam(u as f64, v as f64, d as f64));
        let (c, dx, dy) = (p(u, v)?, p(u + 1, v)? - p(u - 1, v)?, p(u, v + 1)? - p(u, v - 1)?);
        let n = dx.cross(&dy);
        let len = n.norm();
        // Grazing or broken neighbourhoods (depth edges) give no usable plane.
        if !(len > 0.0) || (n.dot(&c.coords) / (len * c.coords.norm())).abs() < 0.2 || dx.norm().max(dy.norm()) > 0.1 * c.z {
            return None;
        }
        Some((wfc_a * c, wfc_a.rotation * (n / len)))
    };
    let mut estimate = Similarity3::identity();
    let mut last = None;
    for _ in 0..iterations.max(1) {
        let mut h = nalgebra::Matrix::<f64, nalgebra::U7, nalgebra::U7, _>::zeros();
        let mut g = nalgebra::SVector::<f64, 7>::zeros();
        let mut residuals = Vec::new();
        let mut inliers = 0usize;
        for (q, conf) in &source {
            let x = estimate * q;
            let pc = a.cam_from_world * x;
            if pc.z <= 0.0 {
                continue;
            }
            let k = &a.camera;
            let (u, v) = ((k.fx * pc.x / pc.z + k.cx).round(), (k.fy * pc.y / pc.z + k.cy).round());
            if u < 0.0 || v < 0.0 || u >= a.width() as f64 || v >= a.height() as f64 {
                continue;
            }
            let Some((p, n)) = surface(u as usize, v as usize) else { continue };
            let r = n.dot(&(x - p));
            let threshold = 0.02 * pc.z;
            let rel = r.abs() / pc.z;
            residuals.push(rel);
            if r.abs() <= threshold {
                inliers += 1;
            }
            // Pairs far off are not the same surface yet.
            if r.abs() > 10.0 * threshold {
                continue;
            }
            let w = conf * if r.abs() <= threshold { 1.0 } else { threshold / r.abs() };
            let xr = x - centre;
            let jr = xr.cross(&n);
            let j = nalgebra::SVector::<f64, 7>::from_column_slice(&[jr.x, jr.y, jr.z, n.x, n.y, n.z, n.dot(&xr)]);
            h += w * j * j.transpose();
            g += w * j * r;
        }
        if residuals.len() < 100 {
            return last;
        }
        let mid = residuals.len() / 2;
        let median = *residuals.select_nth_unstable_by(mid, f64::total_cmp).1;
        last = Some(IcpFit { transform: estimate, inlier_ratio: inliers as f64 / residuals.len() as f64, median_residual: median, pairs: residuals.len() });
        for i in 0..7 {
            h[(i, i)] += 1e-9 * (1.0 + h[(i, i)]);
        }
        let Some(step) = h.cholesky().map(|c| c.solve(&(-g))) else { return last };
        // x' = c + (1 + ds) R(dw) (x - c) + dt, as a Sim(3) applied after the estimate.
        let (dw, dt, ds) = (Vector3::new(step[0], step[1], step[2]), Vector3::new(step[3], step[4], step[5]), step[6]);
        let rot = UnitQuaternion::from_scaled_axis(dw);
        let scale = (1.0 + ds).max(0.5);
        let update = Similarity3::from_parts(Translation3::from(centre.coords + dt - (rot * centre.coords) * scale), rot, scale);
        estimate = update * estimate;
        if dw.norm() + dt.norm() / centre.coords.norm().max(1.0) + ds.abs() < 1e-9 {
            break;
        }
    }
    last
}

/// A graph edge: `relative` maps chunk `to`'s corrected world onto chunk `from`'s, i.e. the
/// corrections should satisfy `C_to = C_from * relative`.
#[derive(Clone, Debug)]
pub struct GraphEdge {
    /// Earlier chunk.
    pub from: usize,
    /// Later chunk.
    pub to: usize,
    /// The measurement.
    pub relative: Similarity3<f64>,
    /// Weight (information) of the edge.
    pub weight: f64,
}

/// Residual of an edge: rotation vector, translation / `length`, log scale of
/// `relative^-1 C_from^-1 C_to` (zero when the edge is satisfied).
fn edge_residual(e: &GraphEdge, c: &[Similarity3<f64>], length: f64) -> [f64; 7] {
    let err = e.relative.inverse() * c[e.from].inverse() * c[e.to];
    let w = err.isometry.rotation.scaled_axis();
    let t = err.isometry.translation.vector / length;
    [w.x, w.y, w.z, t.x, t.y, t.z, err.scaling().ln()]
}

/// A small Sim(3) step (rotation vector, translation in units of `length`, log scale).
fn retract(c: &Similarity3<f64>, d: &[f64], length: f64) -> Similarity3<f64> {
    let step = Similarity3::from_parts(
        Translation3::new(d[3] * length, d[4] * length, d[5] * length),
        UnitQuaternion::from_scaled_axis(Vector3::new(d[0], d[1], d[2])),
        d[6].exp(),
    );
    c * step
}

/// Solves the pose graph: corrections `C_k` (one per chunk, chunk 0 fixed at identity)
/// minimising the Huber-robust weighted squared residuals of `edges`; `length` is the scene
/// length that makes translations comparable to radians. Returns the corrections, the
/// iterations and the cost before / after.
pub fn optimize_graph(chunks: usize, edges: &[GraphEdge], length: f64, opts: &LoopOptions) -> (Vec<Similarity3<f64>>, usize, f64, f64) {
    let mut c = vec![Similarity3::identity(); chunks];
    let n = 7 * chunks.saturating_sub(1);
    let huber = opts.huber;
    let robust = |r: &[f64; 7]| -> (f64, f64) {
        // (cost, IRLS weight) of a residual vector under Huber on its norm.
        let norm = r.iter().map(|x| x * x).sum::<f64>().sqrt();
        if norm <= huber { (0.5 * norm * norm, 1.0) } else { (huber * (norm - 0.5 * huber), huber / norm) }
    };
    let cost_of = |c: &[Similarity3<f64>]| -> f64 { edges.iter().map(|e| e.weight * robust(&edge_residual(e, c, length)).0).sum() };
    let before = cost_of(&c);
    if n == 0 || edges.is_empty() {
        return (c, 0, before, before);
    }
    let mut cost = before;
    let mut lambda = 1e-4;
    let mut iterations = 0;
    for _ in 0..opts.max_iterations {
        iterations += 1;
        let mut h = DMatrix::<f64>::zeros(n, n);
        let mut g = DVector::<f64>::zeros(n);
        for e in edges {
            let r = edge_residual(e, &c, length);
            let w = e.weight * robust(&r).1;
            // Numeric Jacobian over the (up to) two free nodes of the edge.
            let nodes: Vec<usize> = [e.from, e.to].into_iter().filter(|&k| k > 0).collect();
            let mut jac: Vec<(usize, [[f64; 7]; 7])> = Vec::new();
            for &k in &nodes {
                let mut jk = [[0.0; 7]; 7];
                for p in 0..7 {
                    let mut d = [0.0; 7];
                    let eps = 1e-6;
                    d[p] = eps;
                    let mut cp = c.clone();
                    cp[k] = retract(&c[k], &d, length);
                    let rp = edge_residual(e, &cp, length);
                    d[p] = -eps;
                    cp[k] = retract(&c[k], &d, length);
                    let rm = edge_residual(e, &cp, length);
                    for q in 0..7 {
                        jk[q][p] = (rp[q] - rm[q]) / (2.0 * eps);
                    }
                }
                jac.push((k, jk));
            }
            for (ka, ja) in &jac {
                let oa = 7 * (ka - 1);
                for p in 0..7 {
                    g[oa + p] += w * (0..7).map(|q| ja[q][p] * r[q]).sum::<f64>();
                }
                for (kb, jb) in &jac {
                    let ob = 7 * (kb - 1);
                    for p in 0..7 {
                        for s in 0..7 {
                            h[(oa + p, ob + s)] += w * (0..7).map(|q| ja[q][p] * jb[q][s]).sum::<f64>();
                        }
                    }
                }
            }
        }
        let mut improved = false;
        for _ in 0..10 {
            let mut damped = h.clone();
            for i in 0..n {
                damped[(i, i)] += lambda * (h[(i, i)] + 1e-12);
            }
            let Some(chol) = damped.cholesky() else {
                lambda *= 10.0;
                continue;
            };
            let step = chol.solve(&(-&g));
            let trial: Vec<Similarity3<f64>> =
                (0..chunks).map(|k| if k == 0 { c[0] } else { retract(&c[k], &step.as_slice()[7 * (k - 1)..7 * k], length) }).collect();
            let trial_cost = cost_of(&trial);
            if trial_cost < cost {
                let rel = (cost - trial_cost) / cost.max(1e-300);
                c = trial;
                cost = trial_cost;
                lambda = (lambda * 0.3).max(1e-9);
                improved = rel > 1e-8;
                break;
            }
            lambda *= 10.0;
        }
        if !improved {
            break;
        }
    }
    (c, iterations, before, cost)
}

/// Why loop closure could not run.
#[derive(Debug, thiserror::Error)]
pub enum LoopError {
    /// More chunks than the dense pose-graph solver takes (`[loops] max_chunks`).
    #[error("loop closure solves graphs of at most {max} chunks (dense normal equations); this sequence has {chunks}: use longer chunks")]
    TooManyChunks {
        /// Chunks of the sequence.
        chunks: usize,
        /// The most the solver takes.
        max: usize,
    },
    /// A frame could not be read back.
    #[error(transparent)]
    Frames(#[from] FrameStoreError),
}

impl LoopError {
    /// Too many chunks is the settings' (the user's) to fix; a frame that cannot be read is not.
    pub fn is_user_error(&self) -> bool {
        match self {
            LoopError::TooManyChunks { .. } => true,
            LoopError::Frames(e) => e.is_user_error(),
        }
    }
}

/// Finds loops in a chained sequence and solves the pose graph. `chunk_of[i]` is frame `i`'s
/// chunk. Returns one correction per chunk (identity when no loop was accepted) and the report.
pub fn close_loops<S: FrameSequence + ?Sized>(frames: &S, chunk_of: &[usize], opts: &LoopOptions) -> Result<(Vec<Similarity3<f64>>, LoopReport), LoopError> {
    let chunks = chunk_of.iter().max().map_or(0, |m| m + 1);
    let headers: Vec<FrameHeader> = (0..frames.len()).map(|i| frames.header(i)).collect();
    let mut report = LoopReport::default();
    if chunks > opts.max_chunks {
        return Err(LoopError::TooManyChunks { chunks, max: opts.max_chunks });
    }
    let length = trajectory_extent(&headers).max(1e-9);
    let mut edges: Vec<GraphEdge> = (1..chunks).map(|k| GraphEdge { from: k - 1, to: k, relative: Similarity3::identity(), weight: 1.0 }).collect();
    let mut loop_edges = Vec::new();
    for (a, b, distance) in find_candidates(&headers, chunk_of, opts) {
        let fit = icp_similarity(&*frames.frame(a)?, &*frames.frame(b)?, opts.icp_iterations);
        let (inlier_ratio, median_residual, scale) =
            fit.as_ref().map_or((0.0, f64::INFINITY, 1.0), |f| (f.inlier_ratio, f.median_residual, f.transform.scaling()));
        let accepted = fit.is_some() && inlier_ratio >= opts.min_inlier_ratio && median_residual <= opts.max_median_residual;
        if accepted {
            // S maps b's world onto a's: C_b should equal C_a * S.
            let s = fit.as_ref().expect("accepted").transform;
            loop_edges.push(report.edges.len());
            edges.push(GraphEdge { from: chunk_of[a], to: chunk_of[b], relative: s, weight: opts.loop_weight });
        }
        report.edges.push(LoopEdge {
            frame_a: a,
            frame_b: b,
            chunk_a: chunk_of[a],
            chunk_b: chunk_of[b],
            distance,
            inlier_ratio,
            median_residual,
            scale,
            accepted,
            residual_after: None,
        });
    }
    if loop_edges.is_empty() {
        report.corrections = vec![[0.0, 0.0, 1.0]; chunks];
        return Ok((vec![Similarity3::identity(); chunks], report));
    }
    let (corrections, iterations, before, after) = optimize_graph(chunks, &edges, length, opts);
    report.iterations = iterations;
    report.cost_before = before;
    report.cost_after = after;
    for (k, e) in loop_edges.iter().zip(&edges[chunks.saturating_sub(1)..]) {
        let r = edge_residual(e, &corrections, length);
        report.edges[*k].residual_after = Some(r.iter().map(|x| x * x).sum::<f64>().sqrt());
    }
    report.corrections = corrections.iter().map(|c| [c.isometry.translation.vector.norm(), c.isometry.rotation.angle().to_degrees(), c.scaling()]).collect();
    Ok((corrections, report))
}

/// A frame sequence with a per-chunk Sim(3) correction applied on read.
pub struct CorrectedFrames<'a, S: FrameSequence + ?Sized> {
    inner: &'a S,
    chunk_of: Vec<usize>,
    corrections: Vec<Similarity3<f64>>,
}

impl<'a, S: FrameSequence + ?Sized> CorrectedFrames<'a, S> {
    /// Wraps `inner`; frame `i` gets `corrections[chunk_of[i]]`.
    pub fn new(inner: &'a S, chunk_of: Vec<usize>, corrections: Vec<Similarity3<f64>>) -> Self {
        CorrectedFrames { inner, chunk_of, corrections }
    }
}

impl<S: FrameSequence + ?Sized> FrameSequence for CorrectedFrames<'_, S> {
    fn len(&self) -> usize {
        self.inner.len()
    }

    fn frame(&self, i: usize) -> Result<Cow<'_, FrameGeometry>, FrameStoreError> {
        let mut f = self.inner.frame(i)?.into_owned();
        transform_frame(&mut f, &self.corrections[self.chunk_of[i]]);
        Ok(Cow::Owned(f))
    }

    fn header(&self, i: usize) -> FrameHeader {
        let h = self.inner.header(i);
        FrameHeader { cam_from_world: transform_pose(&h.cam_from_world, &self.corrections[self.chunk_of[i]]), ..h }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_membership_follows_the_chunk_plan() {
        // chunk 8, overlap 3: chunks start at 0, 5, 10; a shared frame counts to the later one.
        let c = chunk_of_frames(17, 5, 3);
        assert_eq!(c, vec![0, 0, 0, 0, 0, 1, 1, 1, 1, 1, 2, 2, 2, 2, 2, 2, 2]);
        assert_eq!(chunk_of_frames(5, 5, 1), vec![0; 5]);
    }

    #[test]
    fn the_graph_spreads_a_loop_error_over_the_links() {
        // Six chunks; the loop edge says the last chunk is off by D from the first; sequential
        // edges say each link is exact. The optimum splits the error evenly along the chain.
        let d = Similarity3::new(Vector3::new(0.3, -0.1, 0.2), Vector3::new(0.0, 0.05, 0.02), 1.06);
        let mut edges: Vec<GraphEdge> = (1..6).map(|k| GraphEdge { from: k - 1, to: k, relative: Similarity3::identity(), weight: 1.0 }).collect();
        edges.push(GraphEdge { from: 0, to: 5, relative: d, weight: 1e4 });
        let opts = LoopOptions { huber: 1e3, ..Default::default() };
        let (c, _, before, after) = optimize_graph(6, &edges, 1.0, &opts);
        assert!(after < 1e-3 * before, "cost {before} -> {after}");
        let err = (c[0].inverse() * c[5] * d.inverse()).scaling().ln().abs();
        assert!(err < 1e-3, "loop edge not satisfied: {err}");
        // Spread along the chain: no link takes more than half of the loop's error.
        let norm = |r: [f64; 7]| r.iter().map(|x| x * x).sum::<f64>().sqrt();
        let total = norm(edge_residual(&GraphEdge { from: 0, to: 1, relative: Similarity3::identity(), weight: 1.0 }, &[Similarity3::identity(), d], 1.0));
        for k in 1..6 {
            let link = norm(edge_residual(&edges[k - 1], &c, 1.0));
            assert!(link > 0.05 * total && link < 0.5 * total, "link {k} carries {link:.4} of {total:.4}");
        }
        assert_eq!(c[0], Similarity3::identity(), "chunk 0 stays fixed");
    }
}
