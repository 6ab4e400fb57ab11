//! Chunk alignment: each network chunk predicts its frames in its own frame and scale; overlap
//! frames (same frame, same pixel in two chunks) give dense correspondences from which a
//! confidence-weighted Sim(3) is fitted (weighted Umeyama, then IRLS with a Huber kernel whose
//! threshold is relative to the scene radius). Chunks are chained as they arrive, so only the
//! overlap of the previous chunk is ever held.

use std::ops::Range;

use evrecon_core::geometry::FrameGeometry;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Similarity3, Translation3, UnitQuaternion, Vector3};

/// How the closed-form fit estimates scale.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Estimator {
    /// Umeyama's least-squares scale `tr(DS) / sigma_x^2` (default).
    Umeyama,
    /// VGGT-Long's ratio of weighted RMS spreads (parity option).
    SpreadRatio,
    /// Rigid only (scale 1), for metric predictions.
    Se3,
}

/// Settings of one alignment.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct AlignOptions {
    /// Scale estimator.
    pub estimator: Estimator,
    /// Huber threshold as a fraction of the weighted RMS radius of the target points.
    pub huber_relative: f64,
    /// IRLS iterations at most.
    pub max_iterations: usize,
    /// Stop when the parameters or the cost change by less than this.
    pub tolerance: f64,
    /// Pixels below this percentile of their chunk's confidence are not used.
    pub gate_percentile: f64,
    /// At most this many correspondences (uniformly strided).
    pub max_correspondences: usize,
    /// Fewer correspondences than this fall back to camera centres.
    pub min_correspondences: usize,
    /// Flag a link whose median residual / radius exceeds this.
    pub max_median_residual: f64,
    /// Flag a link whose inlier ratio is below this.
    pub min_inlier_ratio: f64,
    /// Flag a link whose scale differs from the previous link's by more than this factor.
    pub max_scale_jump: f64,
}

impl Default for AlignOptions {
    fn default() -> Self {
        AlignOptions {
            estimator: Estimator::Umeyama,
            huber_relative: 0.1,
            max_iterations: 20,
            tolerance: 1e-9,
            gate_percentile: 20.0,
            max_correspondences: 200_000,
            min_correspondences: 1000,
            max_median_residual: 0.05,
            min_inlier_ratio: 0.5,
            max_scale_jump: 2.0,
        }
    }
}

/// Closed-form weighted similarity mapping `src` onto `dst` (`dst ~ s R src + t`). Weights need
/// not be normalised. `None` when the points are degenerate (fewer than 3, all weights zero,
/// or no spread).
pub fn weighted_similarity(src: &[Point3<f64>], dst: &[Point3<f64>], weights: &[f64], estimator: Estimator) -> Option<Similarity3<f64>> {
    assert_eq!(src.len(), dst.len());
    assert_eq!(src.len(), weights.len());
    let wsum: f64 = weights.iter().sum();
    if src.len() < 3 || !(wsum > 0.0) || !wsum.is_finite() {
        return None;
    }
    let mut mx = Vector3::zeros();
    let mut my = Vector3::zeros();
    for ((x, y), w) in src.iter().zip(dst).zip(weights) {
        mx += x.coords * *w;
        my += y.coords * *w;
    }
    mx /= wsum;
    my /= wsum;
    let mut sxx = 0.0;
    let mut syy = 0.0;
    let mut cov = Matrix3::zeros();
    for ((x, y), w) in src.iter().zip(dst).zip(weights) {
        let xc = x.coords - mx;
        let yc = y.coords - my;
        sxx += w * xc.norm_squared();
        syy += w * yc.norm_squared();
        cov += (yc * xc.transpose()) * *w;
    }
    sxx /= wsum;
    syy /= wsum;
    cov /= wsum;
    if !(sxx > 1e-300) {
        return None;
    }
    let svd = cov.svd(true, true);
    let (u, vt) = (svd.u?, svd.v_t?);
    let mut s_fix = Matrix3::identity();
    if u.determinant() * vt.determinant() < 0.0 {
        s_fix[(2, 2)] = -1.0;
    }
    let r = u * s_fix * vt;
    let d = svd.singular_values;
    let scale = match estimator {
        Estimator::Umeyama => (d[0] * s_fix[(0, 0)] + d[1] * s_fix[(1, 1)] + d[2] * s_fix[(2, 2)]) / sxx,
        Estimator::SpreadRatio => (syy / sxx).sqrt(),
        Estimator::Se3 => 1.0,
    };
    if !(scale > 0.0 && scale.is_finite()) {
        return None;
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    let t = my - scale * (rot * mx);
    Some(Similarity3::from_parts(Translation3::from(t), rot, scale))
}

/// A robust fit's result and diagnostics.
#[derive(Clone, Debug, serde::Serialize)]
pub struct RobustFit {
    /// The transform mapping source onto target.
    #[serde(skip)]
    pub transform: Similarity3<f64>,
    /// Correspondences used.
    pub correspondences: usize,
    /// Weighted RMS radius of the target points about their centroid (the scale residuals are relative to).
    pub radius: f64,
    /// Median residual / radius after the fit.
    pub median_residual: f64,
    /// 90th percentile residual / radius.
    pub p90_residual: f64,
    /// Fraction of correspondences with residual below the Huber threshold.
    pub inlier_ratio: f64,
    /// IRLS iterations run.
    pub iterations: usize,
}

/// Confidence-weighted Sim(3) with IRLS + Huber (threshold `huber_relative` x radius).
pub fn robust_similarity(src: &[Point3<f64>], dst: &[Point3<f64>], confidence: &[f64], opts: &AlignOptions) -> Option<RobustFit> {
    let mut transform = weighted_similarity(src, dst, confidence, opts.estimator)?;
    let wsum: f64 = confidence.iter().sum();
    let centroid = dst.iter().zip(confidence).fold(Vector3::zeros(), |a, (p, w)| a + p.coords * *w) / wsum;
    let radius = (dst.iter().zip(confidence).map(|(p, w)| w * (p.coords - centroid).norm_squared()).sum::<f64>() / wsum).sqrt();
    if !(radius > 0.0) {
        return None;
    }
    let delta = opts.huber_relative * radius;
    let residuals = |t: &Similarity3<f64>| -> Vec<f64> { src.iter().zip(dst).map(|(x, y)| (t * x - y).norm()).collect() };
    let huber_cost = |r: &[f64]| -> f64 { r.iter().zip(confidence).map(|(r, c)| c * if *r <= delta { 0.5 * r * r } else { delta * (r - 0.5 * delta) }).sum() };
    let mut res = residuals(&transform);
    let mut cost = huber_cost(&res);
    let mut iterations = 0;
    let mut weights = vec![0.0; src.len()];
    for _ in 0..opts.max_iterations {
        iterations += 1;
        for ((w, r), c) in weights.iter_mut().zip(&res).zip(confidence) {
            *w = c * if *r <= delta { 1.0 } else { delta / r };
        }
        let Some(next) = weighted_similarity(src, dst, &weights, opts.estimator) else { break };
        let dparam = (next.scaling() - transform.scaling()).abs() + (next.isometry.translation.vector - transform.isometry.translation.vector).norm() / radius;
        let dangle = next.isometry.rotation.angle_to(&transform.isometry.rotation);
        transform = next;
        res = residuals(&transform);
        let new_cost = huber_cost(&res);
        let rel = (cost - new_cost).abs() / cost.max(1e-300);
        cost = new_cost;
        if (dparam < opts.tolerance && dangle < 0.1f64.to_radians()) || rel < opts.tolerance {
            break;
        }
    }
    let mut sorted = res.clone();
    sorted.sort_by(f64::total_cmp);
    let q = |p: f64| sorted[((sorted.len() - 1) as f64 * p).round() as usize] / radius;
    let inliers = res.iter().filter(|r| **r <= delta).count();
    Some(RobustFit {
        transform,
        correspondences: src.len(),
        radius,
        median_residual: q(0.5),
        p90_residual: q(0.9),
        inlier_ratio: inliers as f64 / res.len() as f64,
        iterations,
    })
}

/// Splits `n` frames into chunks of `chunk` frames overlapping by `overlap` (VGGT-Long's rule:
/// `step = chunk - overlap`, the last chunk ends at `n`).
pub fn plan_chunks(n: usize, chunk: usize, overlap: usize) -> Result<Vec<Range<usize>>, String> {
    if chunk == 0 || overlap >= chunk {
        return Err(format!("overlap ({overlap}) must be smaller than the chunk length ({chunk})"));
    }
    if n <= chunk {
        return Ok(std::iter::once(0..n).collect());
    }
    let step = chunk - overlap;
    let count = (n - overlap).div_ceil(step);
    Ok((0..count).map(|i| i * step..(i * step + chunk).min(n)).collect())
}

/// A camera's `cam_from_world` after the world is moved by `g` (the camera moves with it;
/// its rotation is unchanged by the scale).
pub fn transform_pose(cam_from_world: &Isometry3<f64>, g: &Similarity3<f64>) -> Isometry3<f64> {
    let wfc = cam_from_world.inverse();
    let rot = g.isometry.rotation * wfc.rotation;
    let trans = g.isometry.translation.vector + (g.isometry.rotation * wfc.translation.vector) * g.scaling();
    Isometry3::from_parts(Translation3::from(trans), rot).inverse()
}

/// Applies a Sim(3) `g` (chunk -> global) to one frame's geometry: depths scale by `s`, the
/// camera moves rigidly with `g` and keeps its intrinsics.
pub fn transform_frame(frame: &mut FrameGeometry, g: &Similarity3<f64>) {
    let s = g.scaling();
    frame.cam_from_world = transform_pose(&frame.cam_from_world, g);
    if s != 1.0 {
        let sf = s as f32;
        for d in &mut frame.depth {
            *d *= sf;
        }
    }
}

/// Diagnostics of one chunk-to-chunk link.
#[derive(Clone, Debug, serde::Serialize)]
pub struct LinkReport {
    /// Index of the earlier chunk.
    pub from_chunk: usize,
    /// Index of the later chunk (the one being aligned).
    pub to_chunk: usize,
    /// Frames the two chunks share.
    pub shared_frames: usize,
    /// Scale of the link (later chunk -> earlier chunk).
    pub scale: f64,
    /// Cumulative scale (later chunk -> global).
    pub cumulative_scale: f64,
    /// Rotation of the link in degrees.
    pub rotation_deg: f64,
    /// The dense fit (absent when the fallback was used).
    pub fit: Option<RobustFit>,
    /// True when camera centres were used because pixels were too few or too inconsistent.
    pub camera_fallback: bool,
    /// Largest disagreement of a shared camera's centre after alignment, relative to the radius.
    pub center_disagreement: f64,
    /// Largest disagreement of a shared camera's rotation after alignment (degrees).
    pub rotation_disagreement_deg: f64,
    /// Why this link is suspicious (empty when it is fine).
    pub flags: Vec<String>,
}

/// Chains chunks into one global frame (chunk 0's), emitting each frame exactly once.
pub struct ChunkChainer {
    options: AlignOptions,
    /// Frames of the previous chunk not yet emitted (its overlap with the next), globally aligned.
    pending: Vec<FrameGeometry>,
    /// Mean confidence of the chunk the pending frames came from.
    pending_chunk_conf: f64,
    global: Similarity3<f64>,
    chunks: usize,
    /// One report per link.
    pub links: Vec<LinkReport>,
}

/// Alignment failed outright (not merely flagged).
#[derive(Debug, thiserror::Error)]
#[error("{0}")]
pub struct AlignError(pub String);

fn mean_conf(frames: &[FrameGeometry]) -> f64 {
    let (s, n) = frames.iter().flat_map(|f| f.confidence.iter()).fold((0.0, 0usize), |(s, n), c| (s + *c as f64, n + 1));
    if n == 0 { 1.0 } else { (s / n as f64).max(1e-12) }
}

/// True when points lie (nearly) on a line, so a rotation about it cannot be fitted.
fn collinear(points: &[Point3<f64>]) -> bool {
    if points.len() < 3 {
        return true;
    }
    let m = points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / points.len() as f64;
    let cov = points.iter().fold(Matrix3::zeros(), |a, p| a + (p.coords - m) * (p.coords - m).transpose());
    let mut ev: Vec<f64> = cov.symmetric_eigenvalues().iter().copied().collect();
    ev.sort_by(f64::total_cmp);
    !(ev[1] > 1e-6 * ev[2].max(1e-300))
}

impl ChunkChainer {
    /// A chainer with these settings.
    pub fn new(options: AlignOptions) -> Self {
        ChunkChainer { options, pending: Vec::new(), pending_chunk_conf: 1.0, global: Similarity3::identity(), chunks: 0, links: Vec::new() }
    }

    /// Adds the next chunk (frames in chunk coordinates, global `index` set, shared frames
    /// first). Returns the frames that are now final, in global coordinates, in order; frames
    /// shared with the next chunk are held until [`Self::push`] or [`Self::finish`].
    pub fn push(&mut self, mut chunk: Vec<FrameGeometry>, next_overlap: usize) -> Result<Vec<FrameGeometry>, AlignError> {
        if chunk.is_empty() {
            return Err(AlignError("empty chunk".into()));
        }
        let chunk_conf = mean_conf(&chunk);
        let mut out = Vec::new();
        if self.chunks > 0 {
            let g_new = self.link(&chunk)?;
            for f in &mut chunk {
                transform_frame(f, &g_new);
            }
            self.global = g_new;
            // Each shared frame once: the copy whose confidence is higher relative to its own
            // chunk's (confidence scales differ between passes).
            let pending = std::mem::take(&mut self.pending);
            for old in pending {
                match chunk.iter().position(|f| f.index == old.index) {
                    Some(k) => {
                        let rel_old = mean_conf(std::slice::from_ref(&old)) / self.pending_chunk_conf;
                        let rel_new = mean_conf(&chunk[k..=k]) / chunk_conf;
                        if rel_old >= rel_new {
                            chunk[k] = old;
                        }
                    }
                    None => out.push(old),
                }
            }
        }
        self.chunks += 1;
        let keep = next_overlap.min(chunk.len());
        let split = chunk.len() - keep;
        self.pending = chunk.split_off(split);
        self.pending_chunk_conf = chunk_conf;
        out.extend(chunk);
        out.sort_by_key(|f| f.index);
        Ok(out)
    }

    /// Emits the frames still held.
    pub fn finish(&mut self) -> Vec<FrameGeometry> {
        std::mem::take(&mut self.pending)
    }

    /// Fits the transform mapping the new chunk into the global frame from the frames it
    /// shares with the pending (already global) frames.
    fn link(&mut self, chunk: &[FrameGeometry]) -> Result<Similarity3<f64>, AlignError> {
        let opts = &self.options;
        let pairs: Vec<(&FrameGeometry, &FrameGeometry)> =
            chunk.iter().filter_map(|f| self.pending.iter().find(|p| p.index == f.index).map(|p| (f, p))).collect();
        let from_chunk = self.chunks - 1;
        if pairs.is_empty() {
            return Err(AlignError(format!("chunks {from_chunk} and {} share no frame: use an overlap of at least 1 frame", self.chunks)));
        }
        let (src, dst, w) = correspondences(&pairs, opts)?;
        let mut flags = Vec::new();
        let fit = if src.len() >= opts.min_correspondences { robust_similarity(&src, &dst, &w, opts) } else { None };
        let mut camera_fallback = false;
        let fit = match fit {
            Some(f) if f.median_residual <= opts.max_median_residual && f.inlier_ratio >= opts.min_inlier_ratio => Some(f),
            other => {
                if let Some(f) = &other {
                    flags.push(format!(
                        "dense fit rejected: median residual {:.3} of the radius (max {}), inlier ratio {:.2} (min {})",
                        f.median_residual, opts.max_median_residual, f.inlier_ratio, opts.min_inlier_ratio
                    ));
                } else {
                    flags.push(format!("only {} usable correspondences (min {})", src.len(), opts.min_correspondences));
                }
                camera_fallback = true;
                other
            }
        };
        let transform = if camera_fallback {
            let cs: Vec<Point3<f64>> = pairs.iter().map(|p| p.0.center()).collect();
            let cd: Vec<Point3<f64>> = pairs.iter().map(|p| p.1.center()).collect();
            match weighted_similarity(&cs, &cd, &vec![1.0; cs.len()], opts.estimator) {
                Some(t) if !collinear(&cs) => t,
                _ => match &fit {
                    Some(f) => {
                        flags.push("camera centres degenerate: kept the rejected dense fit".into());
                        f.transform
                    }
                    None => {
                        return Err(AlignError(format!(
                            "chunks {from_chunk} and {}: {} usable correspondences and {} shared cameras — cannot align; raise --overlap",
                            self.chunks,
                            src.len(),
                            cs.len()
                        )));
                    }
                },
            }
        } else {
            fit.as_ref().expect("fit").transform
        };
        // Shared cameras must agree after the fit.
        let radius = fit.as_ref().map(|f| f.radius).unwrap_or_else(|| {
            let c: Vec<Point3<f64>> = pairs.iter().map(|p| p.1.center()).collect();
            let m = c.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / c.len() as f64;
            c.iter().map(|p| (p.coords - m).norm()).fold(0.0, f64::max).max(1e-9)
        });
        let (center_dis, rot_dis) = shared_camera_disagreement(&pairs, &transform, radius);
        if center_dis > 0.02 {
            flags.push(format!("shared cameras disagree by {:.1}% of the radius after alignment (max 2%)", center_dis * 100.0));
        }
        if rot_dis > 2.0 {
            flags.push(format!("shared cameras' rotations disagree by {rot_dis:.2} deg after alignment (max 2)"));
        }
        let link_scale = transform.scaling() / self.global.scaling();
        // Chunks are normalised per pass, so a link's scale is only suspicious relative to its
        // neighbour's.
        if let Some(prev) = self.links.last() {
            let jump = link_scale / prev.scale;
            if jump > opts.max_scale_jump || jump < 1.0 / opts.max_scale_jump {
                flags.push(format!(
                    "scale jump: link scale {link_scale:.3} vs {:.3} for the previous link (allowed factor {})",
                    prev.scale, opts.max_scale_jump
                ));
            }
        }
        let link_rot = (self.global.isometry.rotation.inverse() * transform.isometry.rotation).angle().to_degrees();
        // Flags go into the link report; the caller warns once, at the end of the run (they
        // were printed twice when this warned too).
        for f in &flags {
            tracing::debug!("link {from_chunk}->{}: {f}", self.chunks);
        }
        self.links.push(LinkReport {
            from_chunk,
            to_chunk: self.chunks,
            shared_frames: pairs.len(),
            scale: link_scale,
            cumulative_scale: transform.scaling(),
            rotation_deg: link_rot,
            fit,
            camera_fallback,
            center_disagreement: center_dis,
            rotation_disagreement_deg: rot_dis,
            flags,
        });
        Ok(transform)
    }
}

/// World points of the pixels two chunks' shared frames both see confidently (above each
/// side's gate percentile), on a stride that keeps at most `max_correspondences`, with their
/// weights: `(chunk's points, pending points, weights)`.
fn correspondences(pairs: &[(&FrameGeometry, &FrameGeometry)], opts: &AlignOptions) -> Result<(Vec<Point3<f64>>, Vec<Point3<f64>>, Vec<f64>), AlignError> {
    let gate = |frames: &mut dyn Iterator<Item = &FrameGeometry>| -> f32 {
        let all: Vec<f32> = frames.flat_map(|f| f.confidence.iter().copied()).step_by(7).collect();
        crate::fusion::percentile(&all, opts.gate_percentile)
    };
    let gate_src = gate(&mut pairs.iter().map(|p| p.0));
    let gate_dst = gate(&mut pairs.iter().map(|p| p.1));
    let total_px: usize = pairs.iter().map(|(f, _)| f.depth.len()).sum();
    let stride = total_px.div_ceil(opts.max_correspondences).max(1);
    let (mut src, mut dst, mut w) = (Vec::new(), Vec::new(), Vec::new());
    let mut counter = 0usize;
    for (a, b) in pairs {
        if a.width() != b.width() || a.height() != b.height() {
            return Err(AlignError(format!("frame {} has {}x{} in one chunk and {}x{} in the other", a.index, a.width(), a.height(), b.width(), b.height())));
        }
        let (wa, wb) = (a.world_from_cam(), b.world_from_cam());
        for v in 0..a.height() {
            for u in 0..a.width() {
                counter += 1;
                if !counter.is_multiple_of(stride) {
                    continue;
                }
                let i = v * a.width() + u;
                let (ca, cb) = (a.confidence[i], b.confidence[i]);
                if ca < gate_src || cb < gate_dst || ca <= 0.0 || cb <= 0.0 {
                    continue;
                }
                let (Some(da), Some(db)) = (a.depth_at(u, v), b.depth_at(u, v)) else { continue };
                src.push(wa * a.unproject_cam(u as f64, v as f64, da as f64));
                dst.push(wb * b.unproject_cam(u as f64, v as f64, db as f64));
                w.push(((ca as f64) * (cb as f64)).sqrt());
            }
        }
    }
    Ok((src, dst, w))
}

/// How far the shared cameras end up apart once the chunk's side is moved by `transform`:
/// the largest centre distance (relative to `radius`) and the largest rotation (degrees).
fn shared_camera_disagreement(pairs: &[(&FrameGeometry, &FrameGeometry)], transform: &Similarity3<f64>, radius: f64) -> (f64, f64) {
    let mut center_dis: f64 = 0.0;
    let mut rot_dis: f64 = 0.0;
    for (a, b) in pairs {
        let mut moved = (*a).clone();
        moved.depth.clear();
        transform_frame(&mut moved, transform);
        center_dis = center_dis.max((moved.center() - b.center()).norm() / radius);
        rot_dis = rot_dis.max(moved.cam_from_world.rotation.angle_to(&b.cam_from_world.rotation).to_degrees());
    }
    (center_dis, rot_dis)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chunk_plan_covers_every_frame_with_exact_overlaps() {
        let r = plan_chunks(100, 24, 8).unwrap();
        assert_eq!(r.first().unwrap().start, 0);
        assert_eq!(r.last().unwrap().end, 100);
        for w in r.windows(2) {
            assert_eq!(w[0].end - w[1].start, 8);
            assert!(w[1].len() > 8);
        }
        assert_eq!(plan_chunks(10, 24, 8).unwrap(), vec![0..10]);
        assert!(plan_chunks(10, 8, 8).is_err());
    }
}
