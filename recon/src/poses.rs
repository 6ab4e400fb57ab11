//! Camera poses from the predicted geometry instead of the camera head. A VGGT-style network
//! predicts each frame's depth (in its camera) and its point map (in the chunk's frame); when
//! the camera head disagrees with them, the depth maps still hold the motion. DUSt3R
//! initialises its poses the same way: a weighted Procrustes fit with scale between the depth
//! back-projected in the camera frame and the point map.

use evrecon_core::geometry::FrameGeometry;
use nalgebra::{Isometry3, Matrix3, Point3, Similarity3, Translation3, Vector3};

use crate::align::{AlignOptions, RobustFit, robust_similarity};

/// Where `reconstruct` takes each frame's camera from.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum PoseSource {
    /// The camera head's poses, as predicted.
    Head,
    /// Each frame's pose fitted from its own depth onto its point map.
    PointMap,
    /// Frame-to-model tracking on the depth: each frame's surface fitted onto the chunk's
    /// already tracked frames by projective point-to-plane ICP (see
    /// [`crate::tracking::track_frames`]); frames whose fit fails keep the head's relative pose.
    Icp,
    /// The camera head's (or the pose file's) rotations and directions of motion with one
    /// translation scale per chunk fitted to the depth (see [`fit_translation_scale`]): for
    /// poses in other units than the depth.
    HeadScaled,
    /// Whichever of head, point-map and icp agrees best with the depth across frames
    /// (`reconstruct` decides on the first chunk and keeps it; see [`multiview_agreement`]).
    #[default]
    Auto,
}

impl PoseSource {
    /// Parses `head | head-scaled | point-map | icp | auto`.
    pub fn parse(s: &str) -> Option<Self> {
        match s {
            "head" => Some(PoseSource::Head),
            "head-scaled" | "head_scaled" => Some(PoseSource::HeadScaled),
            "point-map" | "point_map" => Some(PoseSource::PointMap),
            "icp" => Some(PoseSource::Icp),
            "auto" => Some(PoseSource::Auto),
            _ => None,
        }
    }

    /// The flag spelling.
    pub fn name(self) -> &'static str {
        match self {
            PoseSource::Head => "head",
            PoseSource::HeadScaled => "head-scaled",
            PoseSource::PointMap => "point-map",
            PoseSource::Icp => "icp",
            PoseSource::Auto => "auto",
        }
    }
}

/// One frame's pose fitted onto its point map.
#[derive(Clone, Debug, serde::Serialize)]
pub struct PointMapFit {
    /// Frame index.
    pub frame: usize,
    /// The fitted scale (point map / depth): 1 where the depth and point heads agree on scale,
    /// the free check DUSt3R's initialisation gives.
    pub scale: f64,
    /// The robust fit's diagnostics (residuals relative to the point map's radius).
    #[serde(flatten)]
    pub fit: RobustFit,
}

/// Back-projects every `stride`-th valid pixel of a frame's depth into its camera frame:
/// (pixel index, point).
fn camera_points(frame: &FrameGeometry, stride: usize) -> Vec<(usize, Point3<f64>)> {
    let w = frame.width();
    (0..frame.depth.len())
        .step_by(stride.max(1))
        .filter_map(|i| {
            let (u, v) = (i % w, i / w);
            frame.depth_at(u, v).map(|d| (i, frame.unproject_cam(u as f64, v as f64, d as f64)))
        })
        .collect()
}

/// Pixels per frame a point-map fit uses at most: seven parameters need no more than 20k
/// (uniformly strided) points, and all 127k of a 504 x 252 map took 3.2 s for 240 frames
/// (the fusion bench's `point-map` stage, which also reports the fits' worst centre error).
const POINT_MAP_SAMPLES: usize = 20_000;

/// Fits the frame's `world_from_cam` (with scale) mapping its depth, back-projected in its
/// camera, onto `world_points` (the point map, row-major `[x, y, z]` per pixel, in the frame
/// the chunk's poses use), weighted by `confidence` (the point map's). `None` when fewer than
/// `opts.min_correspondences / 10` pixels are valid in both or the fit is degenerate.
pub fn fit_point_map(frame: &FrameGeometry, world_points: &[[f32; 3]], confidence: &[f32], opts: &AlignOptions) -> Option<PointMapFit> {
    if world_points.len() != frame.depth.len() || confidence.len() != frame.depth.len() {
        return None;
    }
    let stride = frame.depth.len().div_ceil(opts.max_correspondences.clamp(1, POINT_MAP_SAMPLES));
    let (mut src, mut dst, mut weight) = (Vec::new(), Vec::new(), Vec::new());
    for (i, p) in camera_points(frame, stride) {
        let q = world_points[i];
        let c = confidence[i] as f64;
        if q.iter().all(|v| v.is_finite()) && c > 0.0 && c.is_finite() {
            src.push(p);
            dst.push(Point3::new(q[0] as f64, q[1] as f64, q[2] as f64));
            weight.push(c);
        }
    }
    if src.len() < (opts.min_correspondences / 10).max(3) {
        return None;
    }
    let fit = robust_similarity(&src, &dst, &weight, opts)?;
    Some(PointMapFit { frame: frame.index, scale: fit.transform.scaling(), fit })
}

/// Gives `frame` the pose of a point-map fit: `world_from_cam` becomes the fit's rotation and
/// translation and the depth is multiplied by its scale, so the frame's points land on the
/// point map.
pub fn apply_point_map_fit(frame: &mut FrameGeometry, world_from_cam: &Similarity3<f64>) {
    frame.cam_from_world = world_from_cam.isometry.inverse();
    let s = world_from_cam.scaling() as f32;
    for d in &mut frame.depth {
        *d *= s;
    }
}

/// How well a chunk's frames agree with each other under the fusion's multi-view check:
/// the fraction of (sampled pixel of frame a, other frame b) pairs where the pixel's point,
/// projected into b, lands inside b on a valid depth within `max_relative_depth` of it. A
/// point that leaves b's view or lands behind it counts as disagreeing, so poses that scatter
/// the frames cannot score well by overlapping nowhere. Scale-free; larger is better. `None`
/// with fewer than two frames or no valid pixel.
pub fn multiview_agreement(frames: &[FrameGeometry], stride: usize, max_relative_depth: f64) -> Option<f64> {
    if frames.len() < 2 {
        return None;
    }
    let (mut agree, mut total) = (0usize, 0usize);
    for (a, fa) in frames.iter().enumerate() {
        let world_from_a = fa.world_from_cam();
        let points: Vec<Point3<f64>> = camera_points(fa, stride).into_iter().map(|(_, p)| world_from_a * p).collect();
        for (b, fb) in frames.iter().enumerate() {
            if a == b {
                continue;
            }
            let cam = &fb.camera;
            let (w, h) = (fb.width() as f64, fb.height() as f64);
            total += points.len();
            for p in &points {
                let q = fb.cam_from_world * p;
                if !(q.z > 1e-12) {
                    continue;
                }
                let (u, v) = (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
                if !(u >= -0.5 && v >= -0.5 && u < w - 0.5 && v < h - 0.5) {
                    continue;
                }
                let d = fb.depth[(v.round() as usize) * fb.width() + u.round() as usize] as f64;
                if d > 0.0 && d.is_finite() && (q.z - d).abs() <= max_relative_depth * d {
                    agree += 1;
                }
            }
        }
    }
    (total > 0).then(|| agree as f64 / total as f64)
}

/// What [`fit_translation_scale`] found for one chunk.
#[derive(Clone, Copy, Debug, serde::Serialize)]
pub struct TranslationScaleFit {
    /// The factor the camera centres' offsets from the first frame were multiplied by.
    pub scale: f64,
    /// Mean transfer cost (see [`fit_translation_scale`]) at the head's own scale.
    pub cost_before: f64,
    /// The same at `scale`.
    pub cost_after: f64,
}

/// Relative depth error at which a transferred pixel stops counting more: the cost saturates
/// there, so pixels on another surface, out of view or behind the camera weigh the same and
/// the fit follows the pixels that can agree.
const TRANSFER_COST_CAP: f64 = 0.2;

/// Frames either side of a frame that its pixels are moved into: neighbours see the same
/// surfaces, frames far apart along a long sequence see none of them and would only add the
/// cap (and quadratic time).
const TRANSFER_REACH: usize = 4;

/// How much better than cameras that stand still a fitted scale must make the transfer cost.
const STATIC_MARGIN: f64 = 0.8;

/// Search range of the translation scale, in octaves either side of the head's: a camera head
/// that moves 64x too little (or too much) is further off than any rescaling repairs.
const SCALE_SEARCH_OCTAVES: f64 = 6.0;

/// A chunk's frames' sampled pixels seen from their neighbours (up to [`TRANSFER_REACH`] frames
/// either side), separated into the part a rescaling of the translations leaves alone and the
/// part it multiplies: pixel `p` of frame a lands in frame b at `rotated + s * offset` when
/// every camera centre's offset from the first frame is multiplied by `s`
/// (`rotated = R_b R_a^T p`, `offset = R_b (c_a - c_b)`).
struct TransferSamples {
    /// Per (frame a, frame b) pair: b's index, the pair's `offset` and the samples' `rotated`.
    pairs: Vec<(usize, Vector3<f64>, Vec<Vector3<f64>>)>,
    samples: usize,
}

impl TransferSamples {
    fn new(frames: &[FrameGeometry], stride: usize) -> Self {
        let rotations: Vec<Matrix3<f64>> = frames.iter().map(|f| f.cam_from_world.rotation.to_rotation_matrix().into_inner()).collect();
        let centers: Vec<Vector3<f64>> = frames.iter().map(|f| f.center().coords).collect();
        let mut pairs = Vec::new();
        let mut samples = 0;
        for (a, fa) in frames.iter().enumerate() {
            let points = camera_points(fa, stride);
            for b in a.saturating_sub(TRANSFER_REACH)..(a + TRANSFER_REACH + 1).min(frames.len()) {
                if b == a {
                    continue;
                }
                let to_b = rotations[b] * rotations[a].transpose();
                let offset = rotations[b] * (centers[a] - centers[b]);
                let rotated: Vec<_> = points.iter().map(|(_, p)| to_b * p.coords).collect();
                samples += rotated.len();
                pairs.push((b, offset, rotated));
            }
        }
        TransferSamples { pairs, samples }
    }

    /// Mean over all samples of the capped relative depth error between the transferred point
    /// and the target frame's depth at the nearest pixel.
    fn cost(&self, frames: &[FrameGeometry], scale: f64) -> f64 {
        let mut total = 0.0;
        for (b, offset, rotated) in &self.pairs {
            let fb = &frames[*b];
            let cam = &fb.camera;
            let (w, h) = (fb.width() as f64, fb.height() as f64);
            let shift = offset * scale;
            for r in rotated {
                let q = r + shift;
                let mut cost = TRANSFER_COST_CAP;
                if q.z > 1e-12 {
                    let (u, v) = (cam.fx * q.x / q.z + cam.cx, cam.fy * q.y / q.z + cam.cy);
                    if u >= -0.5
                        && v >= -0.5
                        && u < w - 0.5
                        && v < h - 0.5
                        && let Some(d) = fb.depth_at(u.round() as usize, v.round() as usize)
                    {
                        cost = ((q.z - d as f64).abs() / d as f64).min(TRANSFER_COST_CAP);
                    }
                }
                total += cost;
            }
        }
        total / self.samples as f64
    }
}

/// Multiplies every camera centre's offset from the first frame's by `scale`, keeping the
/// rotations: the head's motion, lengthened or shortened.
fn scale_translations(frames: &mut [FrameGeometry], scale: f64) {
    let Some(origin) = frames.first().map(|f| f.center().coords) else { return };
    for f in frames.iter_mut() {
        let rotation = f.cam_from_world.rotation;
        let center = origin + (f.center().coords - origin) * scale;
        f.cam_from_world = Isometry3::from_parts(Translation3::from(-(rotation * center)), rotation);
    }
}

/// Minimises `cost(log2 scale)` over 2^-6 .. 2^6: a grid in quarter octaves, then golden-section
/// search in the best cell's neighbourhood (the cost sums nearest-pixel lookups: not smooth
/// enough for gradients). Returns the best log2 scale and its cost; log2 scale 0 (the scale as
/// given) wins ties.
fn search_log2_scale(mut cost: impl FnMut(f64) -> f64) -> (f64, f64) {
    let step = 0.25;
    let cells = (2.0 * SCALE_SEARCH_OCTAVES / step).round() as i32;
    let (mut best, mut best_cost) = (0.0, cost(0.0));
    for k in 0..=cells {
        let x = -SCALE_SEARCH_OCTAVES + k as f64 * step;
        let c = cost(x);
        if c < best_cost {
            (best, best_cost) = (x, c);
        }
    }
    let ratio = (5f64.sqrt() - 1.0) / 2.0;
    let (mut lo, mut hi) = (best - step, best + step);
    let (mut x1, mut x2) = (hi - ratio * (hi - lo), lo + ratio * (hi - lo));
    let (mut c1, mut c2) = (cost(x1), cost(x2));
    for _ in 0..20 {
        if c1 <= c2 {
            (hi, x2, c2) = (x2, x1, c1);
            x1 = hi - ratio * (hi - lo);
            c1 = cost(x1);
        } else {
            (lo, x1, c1) = (x1, x2, c2);
            x2 = lo + ratio * (hi - lo);
            c2 = cost(x2);
        }
    }
    for (x, c) in [(x1, c1), (x2, c2)] {
        if c < best_cost {
            (best, best_cost) = (x, c);
        }
    }
    (best, best_cost)
}

/// Fits one scale for a chunk's camera translations so that its frames' depth maps agree with
/// each other: every `stride`-th valid pixel of each frame is moved into its neighbours (up to
/// 4 frames either side) and compared with their depth (relative error, capped at 20 %). The
/// rotations and the directions of motion are kept; only the length of the motion changes:
/// poses in other units than the depth (a monocular SLAM trajectory beside a metric depth
/// network, a camera head trained apart from its depth head). It needs depth maps that move
/// with the cameras: on eventvggt-timed's, which hardly change from frame to frame, no scale
/// beats standing still and nothing is fitted. The scale is searched over 2^-6 .. 2^6 (see
/// [`search_log2_scale`]) and applied about the first frame's centre when it lowers the cost
/// by at least 5 % and beats cameras that stand still by 20 %; otherwise (static cameras, no
/// overlap, a scale that buys nothing, depth maps that do not move with the cameras) the
/// frames are left alone and the answer is `None`.
pub fn fit_translation_scale(frames: &mut [FrameGeometry], stride: usize) -> Option<TranslationScaleFit> {
    if frames.len() < 2 {
        return None;
    }
    let samples = TransferSamples::new(frames, stride);
    if samples.samples == 0 {
        return None;
    }
    let cost_before = samples.cost(frames, 1.0);
    let (best, best_cost) = search_log2_scale(|log2_scale| samples.cost(frames, log2_scale.exp2()));
    // Depth maps that do not move with the cameras (a network that predicts the same depth for
    // every frame) agree best when nothing moves: a scale that is no better than standing still
    // says nothing about the motion's length.
    let cost_static = samples.cost(frames, 0.0);
    if best_cost > 0.95 * cost_before || best_cost > STATIC_MARGIN * cost_static {
        return None;
    }
    let scale = best.exp2();
    scale_translations(frames, scale);
    Some(TranslationScaleFit { scale, cost_before, cost_after: best_cost })
}

#[cfg(test)]
mod tests {
    use super::*;
    use evrecon_core::calib::{CameraModel, Distortion};
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};

    // A small frame: the point-map fit and the agreement check need a few hundred pixels.
    const W: usize = 80;
    const H: usize = 60;

    fn camera() -> CameraModel {
        CameraModel { width: W as u32, height: H as u32, fx: 60.0, fy: 60.0, cx: 39.5, cy: 29.5, distortion: Distortion::None }
    }

    /// A frame looking at the tilted plane `z = 3 + 0.2 x` (world), and its exact point map.
    fn frame(index: usize, cam_from_world: Isometry3<f64>) -> (FrameGeometry, Vec<[f32; 3]>) {
        let cam = camera();
        let wfc = cam_from_world.inverse();
        let n = Vector3::new(-0.2, 0.0, 1.0);
        let c = wfc.translation.vector;
        let depth: Vec<f32> = (0..W * H)
            .map(|i| {
                let ray = wfc.rotation * Vector3::new(((i % W) as f64 - cam.cx) / cam.fx, ((i / W) as f64 - cam.cy) / cam.fy, 1.0);
                ((3.0 - n.dot(&c)) / n.dot(&ray)) as f32
            })
            .collect();
        let f = FrameGeometry { index, t_us: index as i64, camera: cam, cam_from_world, depth, confidence: vec![1.0; W * H], colors: None };
        let points = camera_points(&f, 1).into_iter().map(|(_, p)| (wfc * p).coords.map(|v| v as f32).into()).collect();
        (f, points)
    }

    fn pose(i: usize) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::new(0.1 * i as f64, 0.02 * i as f64, -0.05 * i as f64),
            UnitQuaternion::from_scaled_axis(Vector3::new(0.01, 0.03 * i as f64, 0.0)),
        )
    }

    #[test]
    fn the_point_map_gives_back_the_pose_and_the_scale() {
        let opts = AlignOptions::default();
        let (truth, points) = frame(3, pose(3));
        // A wrong camera-head pose and depth at half the point map's scale.
        let mut f = truth.clone();
        f.cam_from_world = Isometry3::identity();
        f.depth.iter_mut().for_each(|d| *d *= 0.5);
        let fit = fit_point_map(&f, &points, &f.confidence.clone(), &opts).expect("a fit");
        assert!((fit.scale - 2.0).abs() < 1e-6, "scale {}", fit.scale);
        assert!(fit.fit.median_residual < 1e-6);
        apply_point_map_fit(&mut f, &fit.fit.transform);
        let d = f.cam_from_world.inverse() * truth.cam_from_world;
        assert!(d.translation.vector.norm() < 1e-6 && d.rotation.angle() < 1e-6, "pose off by {d:?}");
        assert!(f.depth.iter().zip(&truth.depth).all(|(a, b)| (a - b).abs() < 1e-5));
        // Mismatched sizes are no fit.
        assert!(fit_point_map(&f, &points[1..], &f.confidence.clone(), &opts).is_none());
    }

    /// Frames with the head's translations shrunk by `factor` about the first frame.
    fn shrunk(frames: &[FrameGeometry], factor: f64) -> Vec<FrameGeometry> {
        let mut frames = frames.to_vec();
        scale_translations(&mut frames, factor);
        frames
    }

    #[test]
    fn the_translation_scale_is_recovered_from_the_depth() {
        let truth: Vec<FrameGeometry> = (0..5).map(|i| frame(i, pose(i)).0).collect();
        for factor in [0.3, 3.0] {
            let mut frames = shrunk(&truth, factor);
            let fit = fit_translation_scale(&mut frames, 3).expect("a scale that helps");
            assert!((fit.scale * factor - 1.0).abs() < 0.05, "head x{factor}: fitted scale {} (want {})", fit.scale, 1.0 / factor);
            assert!(fit.cost_after < 0.7 * fit.cost_before, "{fit:?}");
            for (f, t) in frames.iter().zip(&truth) {
                assert!((f.center() - t.center()).norm() < 0.05 * (t.center() - truth[0].center()).norm().max(0.01), "frame {}", f.index);
                assert!(f.cam_from_world.rotation.angle_to(&t.cam_from_world.rotation) < 1e-9);
            }
        }
        // Already right: nothing to gain, frames untouched.
        let mut frames = truth.clone();
        assert!(fit_translation_scale(&mut frames, 3).is_none());
        assert!(frames.iter().zip(&truth).all(|(f, t)| f.cam_from_world == t.cam_from_world));
        // Cameras that do not move: no scale to fit.
        let mut still: Vec<FrameGeometry> = truth.iter().map(|f| FrameGeometry { cam_from_world: pose(0), ..f.clone() }).collect();
        assert!(fit_translation_scale(&mut still, 3).is_none());
        assert!(fit_translation_scale(&mut frames[..1], 3).is_none());
        // Every frame predicting the same depth map: the depth cannot tell how far the cameras
        // moved (it agrees best when they stand still), so the head's motion is kept.
        let mut copied: Vec<FrameGeometry> = truth.iter().map(|f| FrameGeometry { depth: truth[0].depth.clone(), ..f.clone() }).collect();
        assert!(fit_translation_scale(&mut copied, 3).is_none());
    }

    #[test]
    fn agreement_prefers_the_true_poses() {
        let frames: Vec<FrameGeometry> = (0..4).map(|i| frame(i, pose(i)).0).collect();
        let good = multiview_agreement(&frames, 3, 0.01).unwrap();
        // Cameras that barely move although the depth says they do (today's camera head).
        let still: Vec<FrameGeometry> = frames.iter().map(|f| FrameGeometry { cam_from_world: pose(0), ..f.clone() }).collect();
        let bad = multiview_agreement(&still, 3, 0.01).unwrap();
        assert!(good > 0.3 && bad < 0.5 * good, "true poses {good:.3} vs static {bad:.3}");
        assert!(multiview_agreement(&frames[..1], 3, 0.01).is_none());
    }
}
