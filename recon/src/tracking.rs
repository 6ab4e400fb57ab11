//! Frame-to-model tracking on predicted depth (`reconstruct --poses icp`): the motion a chunk's
//! depth maps hold, recovered where the camera head's poses disagree with them.
//!
//! Each frame is fitted onto the chunk's already tracked frames (the last three and keyframes
//! back to frame 0, which anchors the chunk) by projective point-to-plane ICP on a depth
//! pyramid, coarse to fine, with Huber weights whose threshold follows the residuals' spread.
//! Noisy depth (a network's, a few per cent per pixel) is smoothed per level as far as its
//! estimated noise needs; the fit's normal equations take the source's own noise out of the
//! cost (errors in variables: plain least squares shrinks a noisy frame and slides it along a
//! plane's normal to make up), and the per-frame scale is made inverse-consistent for what
//! bias is left.
//! Written here rather than taken from a crate: the Rust ICP crates match point to point over a
//! k-d tree, which slides along walls and knows no depth-map projection, confidence weights,
//! free scale or degeneracy test.

use evrecon_core::{calib::CameraModel, geometry::FrameGeometry};
use nalgebra::{Isometry3, Point3, SMatrix, SVector, Similarity3, SymmetricEigen, Translation3, UnitQuaternion, Vector3};
use rayon::prelude::*;

/// Settings of [`track_frames`].
#[derive(Clone, Debug)]
pub struct TrackOptions {
    /// Gauss–Newton iterations per pyramid level, coarsest first (Open3D's RGB-D odometry:
    /// 20 / 10 / 5).
    pub iterations: Vec<usize>,
    /// Fraction of pairs within the Huber threshold below which a fit is not trusted and the
    /// frame keeps the head's relative pose.
    pub min_inlier_ratio: f64,
    /// Fit a scale per frame (Sim(3)) as well as the rigid motion. A network's depth scale
    /// wanders from frame to frame even inside one pass; frame 0 and the keyframes keep the
    /// chunk's scale from drifting with it.
    pub free_scale: bool,
    /// A direction of the normal equations whose eigenvalue is below this fraction of the
    /// largest (rotations and scale in units of the median depth) is unobservable: the fit
    /// leaves the start's pose along it and the frame is counted as degenerate. 1e-3 called a
    /// ground plane with a few boxes on it (samples/orbit) degenerate; a true plane or corridor
    /// is below 1e-9.
    pub degeneracy: f64,
    /// Source points per level at most (a pixel stride keeps to it).
    pub max_points: usize,
}

impl Default for TrackOptions {
    fn default() -> Self {
        TrackOptions { iterations: vec![15, 10, 6], min_inlier_ratio: 0.3, free_scale: true, degeneracy: 1e-4, max_points: 6000 }
    }
}

/// What tracking made of a chunk (report.json's `poses[].icp`).
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct TrackReport {
    /// Frames whose fit was kept (degenerate ones included).
    pub tracked: usize,
    /// Tracked frames with an unobservable direction (a single plane, a corridor): along it
    /// they keep the head's pose.
    pub degenerate: usize,
    /// Frames that kept the head's relative pose (too few pairs, too few inliers, or a scale
    /// beyond 2x either way).
    pub kept_head: usize,
    /// Median over tracked frames of the fit's median point-to-plane residual / depth.
    pub median_residual: Option<f64>,
    /// Median over tracked frames of the fraction of pairs within the Huber threshold.
    pub median_inlier_ratio: Option<f64>,
    /// Median, min and max of the fitted depth scales (1 where the frames agree on scale).
    pub scale: Option<[f64; 3]>,
}

/// One level of a frame's depth pyramid, in its camera's coordinates.
struct Level {
    camera: CameraModel,
    /// Block-averaged depth (0: none).
    depth: Vec<f32>,
    confidence: Vec<f32>,
    /// The depth's relative noise per pixel after averaging and smoothing (a sigma).
    noise: f64,
}

impl Level {
    /// `frame`'s depth averaged over `factor` x `factor` blocks: a block with fewer than half
    /// of its pixels valid, or spanning a depth edge (15 %), has none.
    fn of(frame: &FrameGeometry, factor: usize) -> Level {
        let (w, h) = (frame.width() / factor, frame.height() / factor);
        let f = factor as f64;
        let c = &frame.camera;
        let camera = CameraModel {
            width: w as u32,
            height: h as u32,
            fx: c.fx / f,
            fy: c.fy / f,
            // Pixel centres: level pixel u covers full pixels factor*u .. factor*u + factor - 1.
            cx: (c.cx + 0.5) / f - 0.5,
            cy: (c.cy + 0.5) / f - 0.5,
            distortion: c.distortion,
        };
        let mut depth = vec![0f32; w * h];
        let mut confidence = vec![0f32; w * h];
        for v in 0..h {
            for u in 0..w {
                let (mut sum, mut conf, mut n, mut lo, mut hi) = (0f64, 0f64, 0usize, f32::INFINITY, 0f32);
                for y in v * factor..(v + 1) * factor {
                    for x in u * factor..(u + 1) * factor {
                        if let Some(d) = frame.depth_at(x, y) {
                            sum += d as f64;
                            conf += frame.confidence[y * frame.width() + x] as f64;
                            n += 1;
                            lo = lo.min(d);
                            hi = hi.max(d);
                        }
                    }
                }
                if 2 * n >= factor * factor && hi <= 1.15 * lo {
                    depth[v * w + u] = (sum / n as f64) as f32;
                    confidence[v * w + u] = (conf / n as f64) as f32;
                }
            }
        }
        Level { camera, depth, confidence, noise: 0.0 }
    }

    /// The level with its depth smoothed: the mean inverse depth over a `(2 radius + 1)^2`
    /// window; a pixel whose window is cut by the border or reaches another surface (a
    /// neighbour without depth or more than 10 % from its own) gets none. Inverse depth because
    /// a plane's is linear in the pixel coordinates: a plane stays a plane. A network's depth
    /// carries a few per cent of noise per pixel, several pixel spacings at the finest level,
    /// which would make every normal noise and every pixel a crease.
    fn smoothed(mut self, radius: usize) -> Level {
        if radius == 0 {
            return self;
        }
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let depth = &self.depth;
        let out: Vec<f32> = (0..w * h)
            .map(|i| {
                let c = depth[i];
                if c <= 0.0 {
                    return 0.0;
                }
                let (u, v) = (i % w, i / w);
                let (mut sum, mut n) = (0f64, 0usize);
                for y in v.saturating_sub(radius)..(v + radius + 1).min(h) {
                    for x in u.saturating_sub(radius)..(u + radius + 1).min(w) {
                        let d = depth[y * w + x];
                        if d > 0.0 && (d - c).abs() <= 0.1 * c {
                            sum += 1.0 / d as f64;
                            n += 1;
                        }
                    }
                }
                // A cut window would average around another point than the centre.
                if n < (2 * radius + 1).pow(2) {
                    return 0.0;
                }
                (n as f64 / sum) as f32
            })
            .collect();
        self.depth = out;
        self
    }

    fn point(&self, u: usize, v: usize) -> Option<Point3<f64>> {
        let d = self.depth[v * self.camera.width as usize + u];
        (d > 0.0).then(|| self.camera.unproject_pinhole(u as f64, v as f64, d as f64))
    }

    /// The surface at pixel (u, v): its point and unit normal (camera frame), from central
    /// differences; none at the border, at depth edges and where the surface is seen grazing.
    fn surface(&self, u: usize, v: usize) -> Option<(Point3<f64>, Vector3<f64>)> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        if u == 0 || v == 0 || u + 1 >= w || v + 1 >= h {
            return None;
        }
        let c = self.point(u, v)?;
        let (left, right, up, down) = (self.point(u - 1, v)?, self.point(u + 1, v)?, self.point(u, v - 1)?, self.point(u, v + 1)?);
        let (dx, dy) = (right - left, down - up);
        let n = dx.cross(&dy);
        let len = n.norm();
        // Neighbours more than 4x a frontal plane's spacing apart straddle an edge; a second
        // difference over a third of the first is a crease (two walls meeting), whose
        // central-difference normal belongs to neither wall.
        let spacing = 2.0 * c.z / self.camera.fx.min(self.camera.fy);
        let crease = |a: Point3<f64>, b: Point3<f64>, d: &Vector3<f64>| (a.coords + b.coords - 2.0 * c.coords).norm() > 0.3 * d.norm();
        if !(len > 0.0)
            || (n.dot(&c.coords) / (len * c.coords.norm())).abs() < 0.2
            || dx.norm().max(dy.norm()) > 4.0 * spacing
            || crease(left, right, &dx)
            || crease(up, down, &dy)
        {
            return None;
        }
        Some((c, n / len))
    }

    /// Valid pixels as camera points with their confidence, every `stride`-th in each direction.
    fn points(&self, max_points: usize) -> Vec<(Point3<f64>, f64)> {
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let valid = self.depth.iter().filter(|d| **d > 0.0).count();
        let stride = ((valid as f64 / max_points.max(1) as f64).sqrt().ceil() as usize).max(1);
        (0..h)
            .step_by(stride)
            .flat_map(|v| (0..w).step_by(stride).map(move |u| (u, v)))
            .filter_map(|(u, v)| self.point(u, v).map(|p| (p, self.confidence[v * w + u] as f64)))
            .collect()
    }
}

/// The widest smoothing window: 5 x 5 pixels of a level (7 x 7 let a room's drift grow).
const MAX_SMOOTHING_RADIUS: usize = 2;

/// The depth noise a level's normals and crease tests stand, as a fraction of its pixel
/// spacing: the crease test (second difference over 0.3 of the first) starts to throw out
/// flat surface at about this much.
const NOISE_PER_SPACING: f64 = 0.25;

/// Depth noise (relative sigma) from which the scale of a fit is unbiased (`unbias_scale`):
/// the bias grows with the noise's square and is below 0.02 % a frame under this.
const UNBIAS_FROM_NOISE: f64 = 0.002;

/// The depth's relative noise per pixel (a Gaussian's sigma, as a fraction of the depth),
/// from horizontal second differences: on a surface they are all but zero, so their median
/// (edges are outliers) is noise. 0 for exact depth.
fn depth_noise(frame: &FrameGeometry) -> f64 {
    let (w, h) = (frame.width(), frame.height());
    let mut second: Vec<f32> = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 1..w.saturating_sub(1) {
            if let (Some(l), Some(c), Some(r)) = (frame.depth_at(u - 1, v), frame.depth_at(u, v), frame.depth_at(u + 1, v)) {
                second.push((l + r - 2.0 * c).abs() / c);
            }
        }
    }
    if second.len() < 100 {
        return 0.0;
    }
    let mid = second.len() / 2;
    let median = *second.select_nth_unstable_by(mid, f32::total_cmp).1 as f64;
    // l + r - 2c of independent noise has sqrt(6) x the pixels' sigma, and the median of its
    // absolute value is 0.674 of that.
    median / (0.674 * 6f64.sqrt())
}

/// A frame's pyramid, finest level first.
struct Pyramid(Vec<Level>);

/// Block sizes of the pyramid levels, finest first: full resolution for small maps (a network's
/// 112-pixel output), half for larger ones, and coarser levels while they stay 40 pixels wide.
fn level_factors(width: usize, levels: usize) -> Vec<usize> {
    let finest = if width >= 320 { 2 } else { 1 };
    let mut out = vec![finest];
    while out.len() < levels && width / (out[out.len() - 1] * 2) >= 40 {
        out.push(out[out.len() - 1] * 2);
    }
    out
}

impl Pyramid {
    /// The levels of `frame`, each smoothed as far as its `noise` (relative sigma) needs:
    /// block averaging by `f` divides the noise by `f` and multiplies the pixel spacing by it,
    /// a `(2 r + 1)^2` window divides the noise by `2 r + 1`. Exact depth is not smoothed.
    fn of(frame: &FrameGeometry, levels: usize, noise: f64) -> Pyramid {
        let spacing = 1.0 / frame.camera.fx.min(frame.camera.fy);
        Pyramid(
            level_factors(frame.width(), levels)
                .into_iter()
                .map(|f| {
                    let window = noise / (f as f64 * f as f64 * spacing * NOISE_PER_SPACING);
                    let radius = ((window - 1.0) / 2.0).ceil().clamp(0.0, MAX_SMOOTHING_RADIUS as f64) as usize;
                    Level { noise: noise / (f * (2 * radius + 1)) as f64, ..Level::of(frame, f).smoothed(radius) }
                })
                .collect(),
        )
    }
}

/// A tracked frame as a reference: its pyramid and its world-from-camera Sim(3) (the scale is
/// the frame's depth scale).
struct Reference<'a> {
    pyramid: &'a Pyramid,
    world_from_cam: Similarity3<f64>,
}

/// One fit: the frame's world-from-camera Sim(3) and how well it sits on the references.
#[derive(Clone, Debug)]
struct Fit {
    world_from_cam: Similarity3<f64>,
    inlier_ratio: f64,
    median_residual: f64,
    degenerate: bool,
}

/// A point-to-plane pair: the residual's Jacobian (rotation, translation, scale about the
/// camera centre), the residual, the reference depth and the source confidence.
type Pair = (SVector<f64, 7>, f64, f64, f64);

/// Fits `source` (camera points of one level, with relative depth noise `source_noise`) from
/// `start` onto the same level of `references`.
fn fit_level(
    source: &[(Point3<f64>, f64)],
    source_noise: f64,
    references: &[Reference],
    level: usize,
    start: Similarity3<f64>,
    iterations: usize,
    opts: &TrackOptions,
) -> Option<Fit> {
    let mut estimate = start;
    let mut last = None;
    for _ in 0..iterations.max(1) {
        let centre = Point3::from(estimate.isometry.translation.vector);
        // Pairs by chunks of source points, in order: the sums below do not depend on the
        // thread count.
        let pairs: Vec<Pair> = source
            .par_chunks(512)
            .map(|chunk| {
                let mut out = Vec::with_capacity(chunk.len() * references.len());
                for (q, conf) in chunk {
                    let x = estimate * q;
                    for r in references {
                        let lv = &r.pyramid.0[level];
                        let pc = r.world_from_cam.inverse_transform_point(&x);
                        if pc.z <= 0.0 {
                            continue;
                        }
                        let k = &lv.camera;
                        let (u, v) = ((k.fx * pc.x / pc.z + k.cx).round(), (k.fy * pc.y / pc.z + k.cy).round());
                        if u < 0.0 || v < 0.0 || u >= k.width as f64 || v >= k.height as f64 {
                            continue;
                        }
                        let Some((p, n)) = lv.surface(u as usize, v as usize) else { continue };
                        // The reference's own depth at the pixel sets the pair's scale: the
                        // source point's depth shrinks with the estimate's scale and would let
                        // a shrunk fit throw out the pairs that argue against it.
                        let depth = r.world_from_cam.scaling() * p.z;
                        let (p, n) = (r.world_from_cam * p, r.world_from_cam.isometry.rotation * n);
                        let res = n.dot(&(x - p));
                        // Farther than a third of the depth is another surface (or none yet).
                        if res.abs() > 0.3 * depth {
                            continue;
                        }
                        let xr = x - centre;
                        let jr = xr.cross(&n);
                        out.push((SVector::<f64, 7>::from_column_slice(&[jr.x, jr.y, jr.z, n.x, n.y, n.z, n.dot(&xr)]), res, depth, *conf));
                    }
                }
                out
            })
            .flatten_iter()
            .collect();
        if pairs.len() < 100 {
            return last;
        }
        let mut relative: Vec<f64> = pairs.iter().map(|p| p.1.abs() / p.2).collect();
        let mid = relative.len() / 2;
        let median = *relative.select_nth_unstable_by(mid, f64::total_cmp).1;
        // The Huber threshold follows the residuals' spread (1.4826 x median: a Gaussian's
        // sigma), between 2 % and 8 % of the depth: exact depth meets 2 %, noisy depth its noise.
        let threshold = (2.5 * 1.4826 * median).clamp(0.02, 0.08);
        let mut h = SMatrix::<f64, 7, 7>::zeros();
        let mut g = SVector::<f64, 7>::zeros();
        let mut inliers = 0usize;
        let mut depths = Vec::with_capacity(pairs.len());
        for (j, res, depth, conf) in &pairs {
            let t = threshold * depth;
            if res.abs() <= t {
                inliers += 1;
            }
            // Pairs far beyond the threshold are occlusions, not noise.
            if res.abs() > 4.0 * t {
                continue;
            }
            let w = conf * if res.abs() <= t { 1.0 } else { t / res.abs() };
            h += w * j * j.transpose();
            g += w * j * *res;
            depths.push(*depth);
        }
        let inlier_ratio = inliers as f64 / pairs.len() as f64;
        if depths.len() < 100 {
            return last;
        }
        let mid = depths.len() / 2;
        let length = *depths.select_nth_unstable_by(mid, f64::total_cmp).1;
        if opts.free_scale {
            // The corrected score of errors in variables. A source point's own depth noise
            // (relative sigma `source_noise`) moves it along its ray from the camera centre, so
            // it enters the residual as eps J_s, scaled with the frame: its expected share of
            // the cost, sigma^2 sum w J_s^2 (1 + ds)^2, is what plain least squares lowers by
            // shrinking the frame, and a translation along a plane's normal makes up for the
            // shrinking at no cost. On a ground plane with 3 % depth noise the fit slid 10 %
            // smaller (and 30 cm away) in one coarse level; with that share taken out of the
            // cost it stays. (The same share's rotation terms, taken out as well, made the
            // noisy-orbit test's F-score 0.39 instead of 0.65: left in.)
            let q = source_noise * source_noise * h[(6, 6)];
            g[6] -= q;
            h[(6, 6)] -= q;
        }
        // No prior pulls the scale toward the previous frame's: even at 0.1 % of the data's
        // weight one biased a real 5 % per-frame depth scale change by 3 cm (the jitter test).
        let Some((step, degenerate)) = solve(&h, &g, length, opts) else { return last };
        last = Some(Fit { world_from_cam: estimate, inlier_ratio, median_residual: median, degenerate });
        // x' = c + (1 + ds) R(dw) (x - c) + dt, a Sim(3) applied after the estimate.
        let (dw, dt, ds) = (Vector3::new(step[0], step[1], step[2]), Vector3::new(step[3], step[4], step[5]), step[6]);
        let rot = UnitQuaternion::from_scaled_axis(dw);
        let scale = (1.0 + ds).clamp(0.8, 1.25);
        let update = Similarity3::from_parts(Translation3::from(centre.coords + dt - (rot * centre.coords) * scale), rot, scale);
        estimate = update * estimate;
        if dw.norm() + dt.norm() / length + ds.abs() < 1e-7 {
            break;
        }
    }
    // The estimate after the last step, scored by the last pairs.
    last.map(|f| Fit { world_from_cam: estimate, ..f })
}

/// The Gauss–Newton step of the normal equations `h x = -g` with rotations and scale in units
/// of `length` (so that the eigenvalues compare). Directions whose eigenvalue is below
/// `opts.degeneracy` of the largest are unobservable and get no step (solution remapping,
/// Zhang et al. 2016): a single plane's slide and spin, a corridor's length, and the scale
/// where it trades off against a translation (one plane in view: moving along its normal and
/// scaling about the camera look the same). The scale takes part in the analysis when it is
/// free; without that, a plane-dominated view let it run off to 0.8^15 in one level.
/// Returns the step and whether a direction was dropped; `None` without any constraint.
fn solve(h: &SMatrix<f64, 7, 7>, g: &SVector<f64, 7>, length: f64, opts: &TrackOptions) -> Option<(SVector<f64, 7>, bool)> {
    let unit = |i: usize| if i < 3 || i == 6 { 1.0 / length } else { 1.0 };
    let hn = SMatrix::<f64, 7, 7>::from_fn(|i, j| h[(i, j)] * unit(i) * unit(j));
    let gn = SVector::<f64, 7>::from_fn(|i, _| g[i] * unit(i));
    let dims = if opts.free_scale { 7 } else { 6 };
    let eigen = SymmetricEigen::new(hn.view((0, 0), (dims, dims)).into_owned());
    let largest = eigen.eigenvalues.max();
    if !(largest > 0.0) || !largest.is_finite() {
        return None;
    }
    let mut step_n = SVector::<f64, 7>::zeros();
    let mut kept = 0;
    for (i, &lambda) in eigen.eigenvalues.iter().enumerate() {
        if lambda >= opts.degeneracy * largest {
            let v = eigen.eigenvectors.column(i);
            let along = -(0..dims).map(|k| v[k] * gn[k]).sum::<f64>() / lambda;
            for k in 0..dims {
                step_n[k] += along * v[k];
            }
            kept += 1;
        }
    }
    Some((SVector::<f64, 7>::from_fn(|i, _| step_n[i] * unit(i)), kept < dims))
}

/// Fits `frame` (its pyramid) from `start` onto `references`, coarse to fine.
fn fit_frame(frame: &Pyramid, references: &[Reference], start: Similarity3<f64>, opts: &TrackOptions) -> Option<Fit> {
    let levels = frame.0.len();
    let mut estimate = start;
    let mut fit = None;
    for level in (0..levels).rev() {
        let iterations = opts.iterations.get(levels - 1 - level).or(opts.iterations.last()).copied().unwrap_or(10);
        let source = frame.0[level].points(opts.max_points);
        if let Some(f) = fit_level(&source, frame.0[level].noise, references, level, estimate, iterations, opts) {
            estimate = f.world_from_cam;
            fit = Some(f);
        }
    }
    fit
}

/// Takes the errors-in-variables bias out of a fit's scale. Least squares with noisy source
/// points shrinks the source (the noise adds to the spread that the scale has to explain), by
/// about 0.1 % a frame at 3 % noise, which compounds along the chunk (a room's scale was 1.5 %
/// off after 17 frames). Fitting the previous frame back onto this one is biased the other way
/// round; the inverse-consistent scale is the geometric mean of the two, after which the rigid
/// motion is refitted with the scale fixed (the two trade off along a plane's normal).
fn unbias_scale(fit: Fit, frame: &Pyramid, previous: &Pyramid, previous_pose: Similarity3<f64>, references: &[Reference], opts: &TrackOptions) -> Fit {
    let back_ref = [Reference { pyramid: frame, world_from_cam: fit.world_from_cam }];
    let Some(back) = fit_frame(previous, &back_ref, previous_pose, opts) else { return fit };
    let shrink = back.world_from_cam.scaling() / previous_pose.scaling();
    if !(0.9..=1.1).contains(&shrink) {
        return fit;
    }
    let mut corrected = fit.world_from_cam;
    corrected.set_scaling(fit.world_from_cam.scaling() / shrink.sqrt());
    let rigid = TrackOptions { free_scale: false, ..opts.clone() };
    fit_frame(frame, references, corrected, &rigid).map(|f| Fit { degenerate: f.degenerate || fit.degenerate, ..f }).unwrap_or(fit)
}

/// Keyframes (every 8th frame) stay references for the rest of the chunk, so the fit of a late
/// frame still reaches back to the chunk's start.
const KEYFRAME_EVERY: usize = 8;

/// The tracked frames frame `k` is fitted onto: the three before it and the last two
/// keyframes before those, and frame 0.
fn reference_frames(k: usize) -> Vec<usize> {
    let mut out: Vec<usize> = (k.saturating_sub(3)..k).collect();
    let first_recent = k.saturating_sub(3);
    let mut key = first_recent.saturating_sub(1) / KEYFRAME_EVERY * KEYFRAME_EVERY;
    let mut keys = 0;
    while first_recent > 0 && keys < 2 && key < first_recent {
        out.push(key);
        keys += 1;
        if key == 0 {
            break;
        }
        key -= KEYFRAME_EVERY.min(key);
    }
    if !out.contains(&0) {
        out.push(0);
    }
    out.sort_unstable();
    out.dedup();
    out
}

/// Tracks a chunk's frames on their depth (see the module). Frame 0 keeps its pose and scale:
/// it anchors the chunk. Each later frame starts from three poses — the head's motion relative
/// to the previous frame, the last tracked step repeated (the head may under-move), standing
/// still — each run on the coarsest level, the best (most inliers) refined to the finest. A
/// degenerate fit is redone from the head's pose so that what the depth cannot tell stays the
/// head's. Frames whose fit fails keep the head's relative pose. Poses and depth scales of
/// `frames` are replaced.
pub fn track_frames(frames: &mut [FrameGeometry], opts: &TrackOptions) -> TrackReport {
    let mut report = TrackReport::default();
    if frames.len() < 2 {
        return report;
    }
    let levels = opts.iterations.len().max(1);
    let head: Vec<Isometry3<f64>> = frames.windows(2).map(|w| w[1].cam_from_world * w[0].world_from_cam()).collect();
    let as_sim = |iso: Isometry3<f64>| Similarity3::from_isometry(iso, 1.0);
    let mut poses: Vec<Similarity3<f64>> = vec![as_sim(frames[0].world_from_cam())];
    // Pyramids of the frames still to be referenced; others are dropped as tracking moves on.
    let mut pyramids: Vec<Option<Pyramid>> = (0..frames.len()).map(|_| None).collect();
    pyramids[0] = Some(Pyramid::of(&frames[0], levels, depth_noise(&frames[0])));
    let (mut residuals, mut ratios, mut scales) = (Vec::new(), Vec::new(), Vec::new());
    for k in 1..frames.len() {
        let noise = depth_noise(&frames[k]);
        let pyramid = Pyramid::of(&frames[k], levels, noise);
        let refs: Vec<usize> = reference_frames(k);
        let references: Vec<Reference> =
            refs.iter().map(|&r| Reference { pyramid: pyramids[r].as_ref().expect("references keep their pyramids"), world_from_cam: poses[r] }).collect();
        let prev = poses[k - 1];
        let from_head = prev * as_sim(head[k - 1].inverse());
        let mut starts = vec![from_head];
        if k >= 2 {
            starts.push(prev * (poses[k - 2].inverse() * prev));
        }
        starts.push(prev);
        let coarsest = pyramid.0.len() - 1;
        let coarse_iterations = opts.iterations.first().copied().unwrap_or(10);
        let source = pyramid.0[coarsest].points(opts.max_points);
        let best = starts
            .iter()
            .enumerate()
            .filter_map(|(i, s)| fit_level(&source, pyramid.0[coarsest].noise, &references, coarsest, *s, coarse_iterations, opts).map(|f| (i, f)))
            .max_by(|a, b| a.1.inlier_ratio.total_cmp(&b.1.inlier_ratio).then(b.0.cmp(&a.0)));
        let mut fit = best.and_then(|(i, _)| fit_frame(&pyramid, &references, starts[i], opts).map(|f| (i, f)));
        if let Some((i, f)) = &fit
            && f.degenerate
            && *i != 0
        {
            fit = fit_frame(&pyramid, &references, from_head, opts).map(|f| (0, f));
        }
        let accepted = fit.map(|(_, f)| f).filter(|f| {
            let relative_scale = f.world_from_cam.scaling() / prev.scaling();
            f.inlier_ratio >= opts.min_inlier_ratio && (0.5..=2.0).contains(&relative_scale)
        });
        let accepted = match accepted {
            Some(f) if opts.free_scale && noise >= UNBIAS_FROM_NOISE => {
                let previous = pyramids[k - 1].as_ref().expect("the previous frame keeps its pyramid");
                Some(unbias_scale(f, &pyramid, previous, prev, &references, opts))
            }
            other => other,
        };
        match accepted {
            Some(f) => {
                report.tracked += 1;
                report.degenerate += f.degenerate as usize;
                residuals.push(f.median_residual);
                ratios.push(f.inlier_ratio);
                scales.push(f.world_from_cam.scaling());
                poses.push(f.world_from_cam);
            }
            None => {
                report.kept_head += 1;
                poses.push(from_head);
            }
        }
        pyramids[k] = Some(pyramid);
        // Frames no later frame will reference.
        for (j, p) in pyramids.iter_mut().enumerate().take(k.saturating_sub(2)) {
            if j % KEYFRAME_EVERY != 0 {
                *p = None;
            }
        }
    }
    for (frame, pose) in frames.iter_mut().zip(&poses) {
        frame.cam_from_world = pose.isometry.inverse();
        let s = pose.scaling() as f32;
        if s != 1.0 {
            frame.depth.iter_mut().for_each(|d| *d *= s);
        }
    }
    let median = |v: &mut Vec<f64>| -> Option<f64> {
        v.sort_by(f64::total_cmp);
        v.get(v.len() / 2).copied()
    };
    report.median_residual = median(&mut residuals);
    report.median_inlier_ratio = median(&mut ratios);
    report.scale = median(&mut scales).map(|m| [m, scales[0], scales[scales.len() - 1]]);
    report
}

#[cfg(test)]
mod tests {
    use super::*;
    use evrecon_core::calib::Distortion;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    const W: usize = 120;
    const H: usize = 90;

    fn camera() -> CameraModel {
        CameraModel { width: W as u32, height: H as u32, fx: 80.0, fy: 80.0, cx: 59.5, cy: 44.5, distortion: Distortion::None }
    }

    /// A surface of a test scene: a plane `n . x = offset` without end, or a box's outside.
    enum Surface {
        Plane { normal: Vector3<f64>, offset: f64 },
        Box { min: Vector3<f64>, max: Vector3<f64> },
    }

    impl Surface {
        /// The ray parameter of the first hit of `origin + t ray`, t > 0.
        fn hit(&self, origin: &Vector3<f64>, ray: &Vector3<f64>) -> Option<f64> {
            match self {
                Surface::Plane { normal, offset } => {
                    let t = (offset - normal.dot(origin)) / normal.dot(ray);
                    (t > 0.0 && t.is_finite()).then_some(t)
                }
                Surface::Box { min, max } => {
                    let (mut near, mut far) = (f64::NEG_INFINITY, f64::INFINITY);
                    for k in 0..3 {
                        let (a, b) = ((min[k] - origin[k]) / ray[k], (max[k] - origin[k]) / ray[k]);
                        near = near.max(a.min(b));
                        far = far.min(a.max(b));
                    }
                    (near <= far && near > 0.0).then_some(near)
                }
            }
        }
    }

    /// Depth of the nearest of `scene`'s surfaces along each pixel's ray.
    fn render(scene: &[Surface], index: usize, cam_from_world: Isometry3<f64>) -> FrameGeometry {
        let cam = camera();
        let wfc = cam_from_world.inverse();
        let c = wfc.translation.vector;
        let depth = (0..W * H)
            .map(|i| {
                let ray_cam = Vector3::new(((i % W) as f64 - cam.cx) / cam.fx, ((i / W) as f64 - cam.cy) / cam.fy, 1.0);
                let ray = wfc.rotation * ray_cam;
                scene.iter().filter_map(|s| s.hit(&c, &ray)).fold(f64::INFINITY, f64::min) as f32
            })
            .map(|d| if d.is_finite() && d < 50.0 { d } else { 0.0 })
            .collect();
        FrameGeometry { index, t_us: index as i64, camera: cam, cam_from_world, depth, confidence: vec![1.0; W * H], colors: None }
    }

    /// The inside of a box 6 m wide, 4 m high and 10 m deep, the camera near its middle, with
    /// two crates on the floor (y down) and a pillar.
    fn room() -> Vec<Surface> {
        let axis = |i: usize| Vector3::from_fn(|k, _| if k == i { 1.0 } else { 0.0 });
        let plane = |i: usize, offset: f64| Surface::Plane { normal: axis(i), offset };
        let cuboid = |min: [f64; 3], max: [f64; 3]| Surface::Box { min: min.into(), max: max.into() };
        vec![
            plane(0, -3.0),
            plane(0, 3.0),
            plane(1, -2.0),
            plane(1, 2.0),
            plane(2, 6.0),
            plane(2, -4.0),
            cuboid([-1.5, 1.0, 3.5], [-0.5, 2.0, 4.5]),
            cuboid([1.0, 1.2, 4.0], [2.2, 2.0, 4.6]),
            cuboid([0.3, -2.0, 5.0], [0.8, 2.0, 5.5]),
        ]
    }

    /// Two walls and a floor running along z without end: nothing fixes the motion along it.
    fn corridor() -> Vec<Surface> {
        vec![
            Surface::Plane { normal: Vector3::x(), offset: -2.0 },
            Surface::Plane { normal: Vector3::x(), offset: 2.0 },
            Surface::Plane { normal: Vector3::y(), offset: 1.5 },
        ]
    }

    /// The camera moving forward and to the side, turning a little (cam_from_world).
    fn pose(i: usize) -> Isometry3<f64> {
        let wfc = Isometry3::from_parts(
            Translation3::new(0.06 * i as f64, -0.02 * i as f64, 0.15 * i as f64),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.01 * i as f64, 0.025 * i as f64, 0.005 * i as f64)),
        );
        wfc.inverse()
    }

    /// Frames of `scene` along `pose`, with a camera head that says the camera stands still.
    fn still_head(scene: &[Surface], n: usize) -> (Vec<FrameGeometry>, Vec<FrameGeometry>) {
        let truth: Vec<FrameGeometry> = (0..n).map(|i| render(scene, i, pose(i))).collect();
        let head = truth.iter().map(|f| FrameGeometry { cam_from_world: pose(0), ..f.clone() }).collect();
        (truth, head)
    }

    fn centre_error(a: &FrameGeometry, b: &FrameGeometry) -> Vector3<f64> {
        a.center() - b.center()
    }

    #[test]
    fn tracking_recovers_the_motion_in_a_room() {
        let (truth, mut frames) = still_head(&room(), 12);
        let report = track_frames(&mut frames, &TrackOptions::default());
        assert_eq!((report.tracked, report.degenerate, report.kept_head), (11, 0, 0), "{report:?}");
        for (f, t) in frames.iter().zip(&truth) {
            let e = centre_error(f, t).norm();
            let r = (f.cam_from_world.rotation * t.cam_from_world.rotation.inverse()).angle();
            assert!(e < 0.02 && r < 0.2f64.to_radians(), "frame {}: centre off by {e:.4} m, rotation by {:.3} deg", f.index, r.to_degrees());
        }
        let [median, lo, hi] = report.scale.unwrap();
        assert!((median - 1.0).abs() < 1e-3 && lo > 0.995 && hi < 1.005, "scales {median} {lo} {hi}");
    }

    /// 3 % multiplicative depth noise per pixel (independent from pixel to pixel: a hash of
    /// frame and pixel) and a 5 % depth scale jitter per frame, frame 0 exact: the app test's
    /// corruption, on the room. Without smoothing and the unbiased scale the centres drifted
    /// 10 cm in 17 frames.
    #[test]
    fn tracking_survives_noisy_depth_in_a_room() {
        let (truth, mut frames) = still_head(&room(), 18);
        for f in frames.iter_mut() {
            let k = f.index;
            let jitter = if k == 0 { 1.0 } else { 1.0 + 0.05 * (((k * 7919) % 11) as f32 / 5.0 - 1.0) };
            for (p, d) in f.depth.iter_mut().enumerate() {
                *d *= jitter * (1.0 + 0.03 * (2.0 * hash_unit(k, p) - 1.0));
            }
        }
        let report = track_frames(&mut frames, &TrackOptions::default());
        assert_eq!((report.tracked, report.kept_head), (17, 0), "{report:?}");
        for (f, t) in frames.iter().zip(&truth) {
            let e = centre_error(f, t).norm();
            assert!(e < 0.05, "frame {}: centre off by {e:.4} m", f.index);
        }
        let noise = depth_noise(&frames[3]);
        assert!((noise - 0.03 / 3f64.sqrt()).abs() < 0.003, "noise estimate {noise:.4} against 0.0173");
    }

    /// A number in [0, 1) from (frame, pixel), independent between neighbours (splitmix64's
    /// finaliser).
    fn hash_unit(k: usize, p: usize) -> f32 {
        let mut z = (k as u64 * 1_000_003 + p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^= z >> 31;
        (z >> 40) as f32 / (1u64 << 24) as f32
    }

    #[test]
    fn exact_depth_has_no_noise() {
        let frame = render(&room(), 0, pose(0));
        assert!(depth_noise(&frame) < 1e-4, "{}", depth_noise(&frame));
    }

    #[test]
    fn a_per_frame_depth_scale_is_taken_out() {
        let (truth, mut frames) = still_head(&room(), 8);
        for f in frames.iter_mut().skip(1) {
            let s = 1.0 + 0.05 * if f.index % 2 == 0 { 1.0 } else { -1.0 };
            f.depth.iter_mut().for_each(|d| *d *= s);
        }
        track_frames(&mut frames, &TrackOptions::default());
        for (f, t) in frames.iter().zip(&truth) {
            let e = centre_error(f, t).norm();
            let depth_error = f.depth.iter().zip(&t.depth).filter(|(_, b)| **b > 0.0).map(|(a, b)| (a / b - 1.0).abs()).fold(0f32, f32::max);
            assert!(e < 0.02 && depth_error < 0.003, "frame {}: centre off by {e:.4} m, depth by {depth_error:.4}", f.index);
        }
    }

    #[test]
    fn a_corridor_is_degenerate_and_the_head_keeps_its_length() {
        let (truth, mut frames) = still_head(&corridor(), 6);
        let report = track_frames(&mut frames, &TrackOptions::default());
        assert!(report.tracked == 5 && report.degenerate == 5, "{report:?}");
        for (f, t) in frames.iter().zip(&truth).skip(1) {
            // Along the corridor the head (standing still) is kept: no sliding either way.
            let along = f.center().z - pose(0).inverse().translation.vector.z;
            assert!(along.abs() < 1e-3, "frame {}: slid {along:.4} m along the corridor", f.index);
            // Across it the depth does fix the motion.
            let e = centre_error(f, t);
            assert!(e.x.abs() < 0.01 && e.y.abs() < 0.01, "frame {}: off by {e:?} across the corridor", f.index);
        }
    }

    #[test]
    fn a_single_plane_is_degenerate() {
        let plane = [Surface::Plane { normal: Vector3::new(-0.2, 0.0, 1.0).normalize(), offset: 4.0 }];
        let (_, mut frames) = still_head(&plane, 4);
        let report = track_frames(&mut frames, &TrackOptions::default());
        assert_eq!(report.degenerate, report.tracked, "{report:?}");
        assert!(report.tracked >= 2);
    }

    #[test]
    fn reference_frames_reach_back_to_keyframes_and_frame_0() {
        assert_eq!(reference_frames(1), vec![0]);
        assert_eq!(reference_frames(5), vec![0, 2, 3, 4]);
        assert_eq!(reference_frames(20), vec![0, 8, 16, 17, 18, 19]);
    }
}
