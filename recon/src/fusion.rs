//! Fusion of globally aligned depth maps into one point cloud, with the checks of the design
//! note, each counted: confidence (absolute and per-frame percentile), depth range / sky,
//! multi-view geometric consistency (MVSNet's rule: reproject into neighbour frames, pixel
//! error, relative depth error, number of agreeing views), then voxel averaging and
//! statistical outlier removal. Memory is bounded by the voxel grid: frames are fused in
//! small batches into the grid, never as one list of all pixels.

use std::collections::HashMap;

use foldhash::fast::FixedState;

use evrecon_core::geometry::{FrameGeometry, PointCloud, robust_extent};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Point3, Vector3};
use rayon::prelude::*;

/// Multi-view geometric consistency settings (MVSNet defaults).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ConsistencyOptions {
    /// Source frames checked per reference frame (nearest in the sequence).
    pub neighbours: usize,
    /// Largest forward-backward reprojection error (pixels).
    pub max_reprojection_px: f64,
    /// Largest relative depth error.
    pub max_relative_depth: f64,
    /// Agreeing source views needed to keep a pixel.
    pub min_views: usize,
}

impl Default for ConsistencyOptions {
    fn default() -> Self {
        ConsistencyOptions { neighbours: 8, max_reprojection_px: 1.0, max_relative_depth: 0.01, min_views: 3 }
    }
}

/// Statistical outlier removal settings (Open3D semantics).
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OutlierOptions {
    /// Neighbours (the point itself included).
    pub neighbours: usize,
    /// Keep points whose mean neighbour distance is below mean + ratio x std.
    pub std_ratio: f64,
}

impl Default for OutlierOptions {
    fn default() -> Self {
        OutlierOptions { neighbours: 20, std_ratio: 2.0 }
    }
}

/// Fusion settings.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct FusionOptions {
    /// Drop pixels below this percentile of their frame's confidence (0 = off).
    pub conf_percentile: f64,
    /// Drop pixels with confidence below this absolute value.
    pub min_confidence: f32,
    /// Keep depths inside this range (scene units); `None` = any positive depth.
    pub depth_range: Option<[f32; 2]>,
    /// Multi-view consistency; `None` = off.
    pub consistency: Option<ConsistencyOptions>,
    /// Voxel size for averaging; `None` = scene extent / 1024, `Some(0)` = no downsampling.
    pub voxel: Option<f64>,
    /// Statistical outlier removal; `None` = off.
    pub outliers: Option<OutlierOptions>,
}

impl Default for FusionOptions {
    fn default() -> Self {
        FusionOptions {
            conf_percentile: 50.0,
            min_confidence: 1e-5,
            depth_range: None,
            consistency: Some(ConsistencyOptions::default()),
            voxel: None,
            outliers: Some(OutlierOptions::default()),
        }
    }
}

impl FusionOptions {
    /// Settings for ground-truth geometry (`--geometry gt`): every check off but the depth
    /// validity, since GT is consistent by construction and its sparse far points are real.
    pub fn ground_truth() -> Self {
        FusionOptions { conf_percentile: 0.0, consistency: None, outliers: None, ..Default::default() }
    }
}

/// What each check removed.
#[derive(Clone, Debug, Default, serde::Serialize)]
pub struct FusionReport {
    /// Frames fused.
    pub frames: usize,
    /// Pixels looked at.
    pub pixels: u64,
    /// Pixels without depth (sky, invalid).
    pub no_depth: u64,
    /// Removed by the confidence checks.
    pub low_confidence: u64,
    /// Removed by the depth range.
    pub out_of_range: u64,
    /// Removed by the multi-view consistency check.
    pub inconsistent: u64,
    /// Points entering the voxel grid.
    pub points_before_voxel: u64,
    /// Voxel size used (scene units; 0 = none).
    pub voxel: f64,
    /// Robust scene extent `|p95 - p5|` the automatic sizes derive from.
    pub scene_extent: f64,
    /// Points after voxel averaging.
    pub points_after_voxel: u64,
    /// Removed by statistical outlier removal.
    pub outliers: u64,
    /// Points written.
    pub points: u64,
    /// Per frame: fraction of its depth pixels that passed the consistency check.
    pub consistent_ratio: Vec<f32>,
}

#[derive(Clone, Copy, Default)]
struct VoxelSum {
    pos: [f64; 3],
    color: [u32; 3],
    normal: [f32; 3],
    conf: f64,
    views: u8,
    frame: u32,
    count: u32,
}

/// The scene extent from a sparse sample of back-projected valid depths.
pub fn sample_extent(frames: &[FrameGeometry]) -> f64 {
    let mut pts = Vec::new();
    for f in frames {
        extent_sample(f, &mut pts);
    }
    robust_extent(pts.into_iter())
}

/// Adds a frame's share of the [`sample_extent`] sample (every 8th pixel of every 8th row,
/// in world coordinates), for callers that read frames one at a time.
pub fn extent_sample(f: &FrameGeometry, out: &mut Vec<Point3<f64>>) {
    let wfc = f.world_from_cam();
    for v in (0..f.height()).step_by(8) {
        for u in (0..f.width()).step_by(8) {
            if let Some(d) = f.depth_at(u, v) {
                out.push(wfc * f.unproject_cam(u as f64, v as f64, d as f64));
            }
        }
    }
}

/// The `q`-th percentile (0..100) of the finite values; -inf when there are none or `q <= 0`
/// (so a gate at it keeps everything).
pub(crate) fn percentile(values: &[f32], q: f64) -> f32 {
    let mut v: Vec<f32> = values.iter().copied().filter(|c| c.is_finite()).collect();
    if v.is_empty() || q <= 0.0 {
        return f32::NEG_INFINITY;
    }
    let k = ((v.len() - 1) as f64 * q / 100.0).round() as usize;
    *v.select_nth_unstable_by(k, f32::total_cmp).1
}

/// Bilinear depth at sub-pixel (x, y); `None` unless all four neighbours have depth.
fn bilinear_depth(f: &FrameGeometry, x: f64, y: f64) -> Option<f64> {
    let (x0, y0) = (x.floor(), y.floor());
    if x0 < 0.0 || y0 < 0.0 || x0 + 1.0 >= f.width() as f64 || y0 + 1.0 >= f.height() as f64 {
        return None;
    }
    let (u, v) = (x0 as usize, y0 as usize);
    let (ax, ay) = (x - x0, y - y0);
    let d00 = f.depth_at(u, v)? as f64;
    let d10 = f.depth_at(u + 1, v)? as f64;
    let d01 = f.depth_at(u, v + 1)? as f64;
    let d11 = f.depth_at(u + 1, v + 1)? as f64;
    Some((d00 * (1.0 - ax) + d10 * ax) * (1.0 - ay) + (d01 * (1.0 - ax) + d11 * ax) * ay)
}

/// A voxel's integer coordinates. i32 (saturating far outside +-2^31 voxels, 43,000 km at
/// 2 cm) hashes as one short write, where [i64; 3] took foldhash's long path.
type VoxelKey = [i32; 3];

type VoxelMap = HashMap<VoxelKey, VoxelSum, FixedState>;

/// The global grid is split into this many maps by key hash so frames merge into it in
/// parallel (each shard takes its keys from every frame, in frame order: same sums, same bits).
const SHARDS: usize = 64;

fn shard_of(key: &VoxelKey) -> usize {
    // A multiplicative mix of the three coordinates; any spread works, it is not the map's hash.
    let h = (key[0] as u32 as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (key[1] as u32 as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (key[2] as u32 as u64).wrapping_mul(0x1656_67B1_9E37_79F9);
    (h >> 58) as usize % SHARDS
}

/// floor(x) as i32 without libm's floor (a call on baseline x86-64); saturating.
fn floor_i32(x: f64) -> i32 {
    let t = x as i32;
    t.saturating_sub((x < t as f64) as i32)
}

fn voxel_key(p: &Point3<f64>, inv_voxel: f64) -> VoxelKey {
    [floor_i32(p.x * inv_voxel), floor_i32(p.y * inv_voxel), floor_i32(p.z * inv_voxel)]
}

/// Per-frame result: points with attributes (or, with a voxel size, each with its voxel key,
/// sorted by shard of the global grid, where the shards average them in parallel), and the
/// counters.
struct FramePoints {
    points: Vec<(Point3<f64>, [u8; 3], [f32; 3], f32, u8)>,
    /// The frame's points by shard of the global grid, as one-point voxel sums.
    voxels: Vec<Vec<(VoxelKey, VoxelSum)>>,
    kept: u64,
    no_depth: u64,
    low_confidence: u64,
    out_of_range: u64,
    inconsistent: u64,
    consistent_ratio: f32,
}

/// A source frame of the consistency check with the pixel maps to it and back.
struct SourceView<'a> {
    frame: &'a FrameGeometry,
    to_source: Matrix3<f64>,
    to_source_offset: Vector3<f64>,
    to_reference: Matrix3<f64>,
    to_reference_offset: Vector3<f64>,
}

/// The consistency check's sources for frame `r`: its nearest `neighbours` frames in index
/// (none without the check).
fn source_views<'a>(frames: &'a [FrameGeometry], r: usize, opts: &FusionOptions) -> Vec<SourceView<'a>> {
    let Some(c) = &opts.consistency else { return Vec::new() };
    let mut sources: Vec<usize> = (0..frames.len()).filter(|&j| j != r).collect();
    sources.sort_by_key(|&j| (j.abs_diff(r), j));
    sources.truncate(c.neighbours);
    // Reference pixel (u d, v d, d) -> source pixel (x z, y z, z) and back, as 3x3 maps plus
    // offsets (K_s R K_r^-1, K_s t): quaternion products and unprojections per pixel and
    // source would dominate the check.
    let pixel_map = |from: &FrameGeometry, to: &FrameGeometry| {
        let motion = to.cam_from_world * from.world_from_cam();
        let (k_from, k_to) = (from.camera.k(), to.camera.k());
        let k_from_inv = k_from.try_inverse().expect("focal lengths are positive");
        (k_to * motion.rotation.to_rotation_matrix().into_inner() * k_from_inv, k_to * motion.translation.vector)
    };
    let f = &frames[r];
    sources
        .iter()
        .map(|&s| {
            let fs = &frames[s];
            let (to_source, to_source_offset) = pixel_map(f, fs);
            let (to_reference, to_reference_offset) = pixel_map(fs, f);
            SourceView { frame: fs, to_source, to_source_offset, to_reference, to_reference_offset }
        })
        .collect()
}

/// The sources that confirm the reference pixel (u, v) at depth `d` (it reprojects there and
/// back within the tolerances) and the sum of `d` and their depths; `None` when fewer than
/// `min_views` do.
#[inline]
fn confirming_views(rel: &[SourceView], c: &ConsistencyOptions, u: usize, v: usize, d: f32) -> Option<(usize, f64)> {
    let reference = Vector3::new(u as f64 * d as f64, v as f64 * d as f64, d as f64);
    let max_err2 = c.max_reprojection_px * c.max_reprojection_px;
    let (mut agreeing, mut depth_sum) = (0usize, d as f64);
    for (k, view) in rel.iter().enumerate() {
        // Too few sources left to reach min_views: the pixel fails whatever they say.
        if agreeing + (rel.len() - k) < c.min_views {
            break;
        }
        let hs = view.to_source * reference + view.to_source_offset;
        if hs.z <= 0.0 {
            continue;
        }
        let (qx, qy) = (hs.x / hs.z, hs.y / hs.z);
        let Some(ds) = bilinear_depth(view.frame, qx, qy) else { continue };
        let back = view.to_reference * Vector3::new(qx * ds, qy * ds, ds) + view.to_reference_offset;
        if back.z <= 0.0 {
            continue;
        }
        let (px, py) = (back.x / back.z, back.y / back.z);
        let err2 = (px - u as f64).powi(2) + (py - v as f64).powi(2);
        let rel_depth = (back.z - d as f64).abs() / d as f64;
        if err2 < max_err2 && rel_depth < c.max_relative_depth {
            agreeing += 1;
            depth_sum += back.z;
        }
    }
    (agreeing >= c.min_views).then_some((agreeing, depth_sum))
}

fn frame_points(frames: &[FrameGeometry], r: usize, opts: &FusionOptions, voxel: f64) -> FramePoints {
    let f = &frames[r];
    let (w, h) = (f.width(), f.height());
    let inv_voxel = 1.0 / voxel;
    let camera_points = camera_points(f);
    let gate = percentile(&f.confidence, opts.conf_percentile).max(opts.min_confidence);
    let wfc_r = f.world_from_cam();
    let rot_r_m = wfc_r.rotation.to_rotation_matrix().into_inner();
    let t_r = wfc_r.translation.vector;
    let rel = source_views(frames, r, opts);
    let mut out = FramePoints {
        points: Vec::new(),
        voxels: if voxel > 0.0 { (0..SHARDS).map(|_| Vec::with_capacity(2 * w * h / SHARDS)).collect() } else { Vec::new() },
        kept: 0,
        no_depth: 0,
        low_confidence: 0,
        out_of_range: 0,
        inconsistent: 0,
        consistent_ratio: 1.0,
    };
    let mut with_depth = 0u64;
    for v in 0..h {
        for u in 0..w {
            let i = v * w + u;
            let Some(d) = f.depth_at(u, v) else {
                out.no_depth += 1;
                continue;
            };
            with_depth += 1;
            let conf = f.confidence[i];
            if conf < gate {
                out.low_confidence += 1;
                continue;
            }
            if let Some([lo, hi]) = opts.depth_range
                && (d < lo || d > hi)
            {
                out.out_of_range += 1;
                continue;
            }
            let (agreeing, depth_sum) = match &opts.consistency {
                Some(c) => match confirming_views(&rel, c, u, v, d) {
                    Some(found) => found,
                    None => {
                        out.inconsistent += 1;
                        continue;
                    }
                },
                None => (0, d as f64),
            };
            let fused = depth_sum / (agreeing + 1) as f64;
            let p = Point3::from(rot_r_m * f.unproject_cam(u as f64, v as f64, fused).coords + t_r);
            let normal = normal_at(&camera_points, w, h, u, v).map(|n| {
                let n = rot_r_m * n.cast::<f64>();
                [n.x as f32, n.y as f32, n.z as f32]
            });
            let color = f.colors.as_ref().map_or([128, 128, 128], |c| c[i]);
            let views = (agreeing + 1).min(255) as u8;
            out.kept += 1;
            let normal = normal.unwrap_or([0.0; 3]);
            if voxel > 0.0 {
                // One hash-map insert per point, in the shard's own map during the merge (a
                // per-frame map first was a second insert per point).
                let key = voxel_key(&p, inv_voxel);
                let sum = VoxelSum {
                    pos: [p.x, p.y, p.z],
                    color: [color[0] as u32, color[1] as u32, color[2] as u32],
                    normal,
                    conf: conf as f64,
                    views,
                    frame: f.index as u32,
                    count: 1,
                };
                out.voxels[shard_of(&key)].push((key, sum));
            } else {
                out.points.push((p, color, normal, conf, views));
            }
        }
    }
    if opts.consistency.is_some() && with_depth > 0 {
        out.consistent_ratio = (with_depth - out.inconsistent) as f32 / with_depth as f32;
    }
    out
}

/// Every pixel's camera-frame point (NaN where there is no depth), computed once per frame
/// for the normals, which read each pixel's four neighbours.
fn camera_points(f: &FrameGeometry) -> Vec<Vector3<f32>> {
    let (w, h) = (f.width(), f.height());
    let mut out = Vec::with_capacity(w * h);
    for v in 0..h {
        for u in 0..w {
            out.push(match f.depth_at(u, v) {
                Some(d) => f.unproject_cam(u as f64, v as f64, d as f64).coords.cast::<f32>(),
                None => Vector3::repeat(f32::NAN),
            });
        }
    }
    out
}

/// Camera-frame normal from the depth map (cross product of central differences), facing the camera.
fn normal_at(points: &[Vector3<f32>], w: usize, h: usize, u: usize, v: usize) -> Option<Vector3<f32>> {
    if u == 0 || v == 0 || u + 1 >= w || v + 1 >= h {
        return None;
    }
    let p = |u: usize, v: usize| points[v * w + u];
    let dx = p(u + 1, v) - p(u - 1, v);
    let dy = p(u, v + 1) - p(u, v - 1);
    let mut n = dx.cross(&dy);
    let len = n.norm();
    // NaN (a neighbour without depth) fails this too.
    if !(len > 0.0) {
        return None;
    }
    n /= len;
    if n.dot(&p(u, v)) > 0.0 {
        n = -n;
    }
    Some(n)
}

/// Fuses frames (already in one global frame) into a point cloud, with the automatic voxel
/// size from all frames' extent. The same bytes as streaming them through [`Fusion`].
pub fn fuse(frames: &[FrameGeometry], opts: &FusionOptions, mut progress: impl FnMut(usize)) -> (PointCloud, FusionReport) {
    let mut acc = Accumulator::new(opts.clone(), sample_extent(frames));
    let reach = acc.reach();
    let batch = batch_size();
    for start in (0..frames.len()).step_by(batch) {
        acc.fuse_positions(frames, 0, start..(start + batch).min(frames.len()), reach);
        progress(acc.report.frames);
    }
    acc.finish()
}

/// Frames fused per parallel step.
fn batch_size() -> usize {
    (rayon::current_num_threads() * 2).max(2)
}

/// Streaming fusion: frames arrive in sequence order; each is checked against its
/// `neighbours` nearest frames once those have arrived, merged into the voxel grid, and
/// dropped when no later frame needs it. Memory: the voxel grid plus `2 x neighbours + batch`
/// frames, whatever the sequence length. Gives the same bytes as [`fuse`] with the same voxel.
pub struct Fusion {
    /// Frames not yet dropped; `window[0]` is the frame at sequence position `front`.
    window: std::collections::VecDeque<FrameGeometry>,
    front: usize,
    received: usize,
    acc: Accumulator,
}

/// The voxel grid (or the raw points without one) and the counters, fed frame positions in
/// order.
struct Accumulator {
    opts: FusionOptions,
    voxel: f64,
    /// Sequence position of the next frame to fuse.
    next: usize,
    shards: Vec<VoxelMap>,
    raw: PointCloud,
    report: FusionReport,
}

impl Accumulator {
    fn new(opts: FusionOptions, scene_extent: f64) -> Self {
        let voxel = match opts.voxel {
            Some(v) => v.max(0.0),
            None => scene_extent / 1024.0,
        };
        let report = FusionReport { scene_extent, voxel, ..Default::default() };
        let shards = (0..SHARDS).map(|_| HashMap::with_hasher(FixedState::default())).collect();
        Accumulator { opts, voxel, next: 0, shards, raw: PointCloud::default(), report }
    }

    fn reach(&self) -> usize {
        self.opts.consistency.as_ref().map_or(0, |c| c.neighbours)
    }

    /// Fuses the frames at sequence positions `range` (which must start at `next`);
    /// `window[k]` is the frame at position `front + k` and holds every frame within `reach`.
    fn fuse_positions(&mut self, window: &[FrameGeometry], front: usize, range: std::ops::Range<usize>, reach: usize) {
        debug_assert_eq!(range.start, self.next);
        let (opts, voxel) = (&self.opts, self.voxel);
        let results: Vec<FramePoints> = range
            .clone()
            .into_par_iter()
            .map(|p| {
                // The frames within `reach` of p: its nearest neighbours are among them.
                let lo = p.saturating_sub(reach).max(front);
                let hi = (p + reach + 1).min(front + window.len());
                frame_points(&window[lo - front..hi - front], p - lo, opts, voxel)
            })
            .collect();
        // Each shard takes its voxels from the frames in order.
        self.shards.par_iter_mut().enumerate().for_each(|(s, shard)| {
            for fp in &results {
                if let Some(cells) = fp.voxels.get(s) {
                    for (key, v) in cells {
                        let e = shard.entry(*key).or_insert(VoxelSum { frame: v.frame, ..Default::default() });
                        for a in 0..3 {
                            e.pos[a] += v.pos[a];
                            e.color[a] += v.color[a];
                            e.normal[a] += v.normal[a];
                        }
                        e.conf += v.conf;
                        e.views = e.views.max(v.views);
                        e.count += v.count;
                    }
                }
            }
        });
        for (k, fp) in results.into_iter().enumerate() {
            let f = &window[range.start + k - front];
            let report = &mut self.report;
            report.frames += 1;
            report.pixels += f.depth.len() as u64;
            report.no_depth += fp.no_depth;
            report.low_confidence += fp.low_confidence;
            report.out_of_range += fp.out_of_range;
            report.inconsistent += fp.inconsistent;
            report.consistent_ratio.push(fp.consistent_ratio);
            report.points_before_voxel += fp.kept;
            for (p, color, normal, conf, views) in fp.points {
                let raw = &mut self.raw;
                raw.positions.push([p.x as f32, p.y as f32, p.z as f32]);
                raw.colors.push(color);
                raw.normals.push(normal);
                raw.confidence.push(conf);
                raw.views.push(views);
                raw.frame.push(f.index as u32);
            }
        }
        self.next = range.end;
    }

    /// The cloud (voxel-averaged, outliers removed) and the counters.
    fn finish(self) -> (PointCloud, FusionReport) {
        let mut report = self.report;
        let mut cloud = if self.voxel > 0.0 {
            let mut cells: Vec<(VoxelKey, VoxelSum)> = self.shards.into_iter().flatten().collect();
            cells.par_sort_unstable_by_key(|c| c.0);
            let mut pc = PointCloud::default();
            for (_, c) in cells {
                let n = c.count as f64;
                pc.positions.push([(c.pos[0] / n) as f32, (c.pos[1] / n) as f32, (c.pos[2] / n) as f32]);
                pc.colors.push([(c.color[0] as f64 / n).round() as u8, (c.color[1] as f64 / n).round() as u8, (c.color[2] as f64 / n).round() as u8]);
                let nv = Vector3::new(c.normal[0], c.normal[1], c.normal[2]);
                let len = nv.norm();
                pc.normals.push(if len > 0.0 { [nv.x / len, nv.y / len, nv.z / len] } else { [0.0; 3] });
                pc.confidence.push((c.conf / n) as f32);
                pc.views.push(c.views);
                pc.frame.push(c.frame);
            }
            pc
        } else {
            self.raw
        };
        report.points_after_voxel = cloud.len() as u64;
        if let Some(o) = &self.opts.outliers {
            let keep = statistical_inliers(&cloud.positions, o);
            report.outliers = keep.iter().filter(|k| !**k).count() as u64;
            cloud.retain_mask(&keep);
        }
        report.points = cloud.len() as u64;
        (cloud, report)
    }
}

impl Fusion {
    /// A fusion with these settings; `scene_extent` sizes the automatic voxel (extent / 1024)
    /// when `opts.voxel` is `None` (estimate it from the first frames when streaming).
    pub fn new(opts: FusionOptions, scene_extent: f64) -> Self {
        Fusion { window: std::collections::VecDeque::new(), front: 0, received: 0, acc: Accumulator::new(opts, scene_extent) }
    }

    /// Counters so far (`frames` counts frames fused).
    pub fn report(&self) -> &FusionReport {
        &self.acc.report
    }

    /// Frames currently held (bounded by `2 x neighbours + 2 x threads`, not by the sequence).
    pub fn frames_held(&self) -> usize {
        self.window.len()
    }

    /// Adds the next frame of the sequence.
    pub fn push(&mut self, frame: FrameGeometry) {
        self.window.push_back(frame);
        self.received += 1;
        // Frame p is ready once frame p + reach has arrived: its nearest neighbours are then known.
        let ready = self.received.saturating_sub(self.acc.reach()).saturating_sub(self.acc.next);
        if ready >= batch_size() {
            self.process(self.acc.next + ready);
        }
    }

    /// Fuses what is left and returns the cloud (voxel-averaged, outliers removed).
    pub fn finish(mut self) -> (PointCloud, FusionReport) {
        self.process(self.received);
        self.acc.finish()
    }

    /// Fuses the frames at positions `next..until` (in parallel batches), then drops the
    /// frames no later frame can have as a neighbour.
    fn process(&mut self, until: usize) {
        let reach = self.acc.reach();
        let batch = batch_size();
        let window: &[FrameGeometry] = self.window.make_contiguous();
        while self.acc.next < until {
            let start = self.acc.next;
            self.acc.fuse_positions(window, self.front, start..(start + batch).min(until), reach);
        }
        let keep_from = self.acc.next.saturating_sub(reach);
        while self.front < keep_from && !self.window.is_empty() {
            self.window.pop_front();
            self.front += 1;
        }
    }
}

/// Open3D's `remove_statistical_outlier`: mean distance to the k nearest points (the point
/// itself included); keep `0 < a_i < mean + ratio * std` (sample std). All kept when there are
/// too few points.
pub fn statistical_inliers(points: &[[f32; 3]], opts: &OutlierOptions) -> Vec<bool> {
    let k = opts.neighbours;
    if k < 2 || points.len() <= k {
        return vec![true; points.len()];
    }
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(points) else {
        return vec![true; points.len()];
    };
    let nk = std::num::NonZero::new(k).expect("k >= 2");
    let mean_dist: Vec<f64> = points
        .par_iter()
        .map(|p| {
            let nn = tree.query(p).nearest_n::<SquaredEuclidean<f32>>(nk).execute();
            nn.iter().map(|n| (n.distance as f64).sqrt()).sum::<f64>() / nn.len() as f64
        })
        .collect();
    let n = mean_dist.len() as f64;
    let mu = mean_dist.iter().sum::<f64>() / n;
    let var = mean_dist.iter().map(|a| (a - mu).powi(2)).sum::<f64>() / (n - 1.0);
    let limit = mu + opts.std_ratio * var.sqrt();
    mean_dist.iter().map(|a| *a > 0.0 && *a < limit).collect()
}
