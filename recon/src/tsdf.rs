//! Confidence-weighted TSDF fusion in sparse voxel blocks (Open3D's VoxelBlockGrid update:
//! `sdf = d - z` along the optical axis, truncated, running weighted mean) and marching-cubes
//! extraction with shared vertices and per-vertex colour. Memory is bounded by the blocks
//! near observed surfaces, not by the number of frames.

use std::collections::{HashMap, HashSet};

use foldhash::fast::FixedState;

use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use marching_cubes::tables::TRI_TABLE;
use rayon::prelude::*;

/// Voxels per block side.
const BLOCK: i64 = 8;
const BLOCK_VOXELS: usize = (BLOCK * BLOCK * BLOCK) as usize;

/// TSDF settings.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TsdfOptions {
    /// Voxel size (scene units); `None` = scene extent / 512.
    pub voxel: Option<f64>,
    /// Truncation distance in voxels.
    pub trunc_voxels: f64,
    /// Weight observations by their confidence (else 1 each, Open3D parity).
    pub confidence_weighted: bool,
    /// Extraction needs a voxel weight of at least this many median observations.
    pub min_observations: f32,
    /// Ignore depths beyond this (scene units).
    pub depth_max: Option<f32>,
    /// Pixel stride when finding the blocks a frame touches.
    pub allocation_stride: usize,
}

impl Default for TsdfOptions {
    fn default() -> Self {
        TsdfOptions { voxel: None, trunc_voxels: 6.0, confidence_weighted: true, min_observations: 3.0, depth_max: None, allocation_stride: 4 }
    }
}

/// floor(x) as i64 without libm's floor (a call on baseline x86-64); saturating.
fn floor_i64(x: f64) -> i64 {
    let t = x as i64;
    t.saturating_sub((x < t as f64) as i64)
}

/// One block's voxels, one array per quantity, so a row of 8 voxels is one SIMD register
/// wide in each (the update vectorises where the CPU has gathers).
#[derive(Clone)]
struct Block {
    tsdf: [f32; BLOCK_VOXELS],
    weight: [f32; BLOCK_VOXELS],
    color: [[f32; BLOCK_VOXELS]; 3],
}

fn new_block() -> Box<Block> {
    Box::new(Block { tsdf: [0.0; BLOCK_VOXELS], weight: [0.0; BLOCK_VOXELS], color: [[0.0; BLOCK_VOXELS]; 3] })
}

/// Frames integrated per pass over the blocks: a block is read from memory once per batch,
/// not once per frame (the volume is hundreds of MB; integration is bound by that traffic).
/// At most 64 (the per-block frame mask is a `u64`).
const INTEGRATION_BATCH: usize = 16;

/// A sparse TSDF volume.
pub struct TsdfVolume {
    voxel: f64,
    trunc: f64,
    options: TsdfOptions,
    index: HashMap<[i64; 3], usize, FixedState>,
    blocks: Vec<Box<Block>>,
    keys: Vec<[i64; 3]>,
    /// Median pixel confidence of each integrated frame (for the extraction threshold).
    frame_conf: Vec<f32>,
}

/// What the voxel update needs of one frame, in f32 camera coordinates.
struct FrameProjection<'a> {
    width: usize,
    height: usize,
    depth: &'a [f32],
    /// Observation weight per pixel (0 = not observed: no depth, zero confidence or beyond
    /// `depth_max`).
    weight: Vec<f32>,
    /// Colour per pixel, `r | g << 8 | b << 16`.
    color: Vec<u32>,
    cam_from_world: nalgebra::Isometry3<f64>,
    /// World x / y / z voxel steps in camera coordinates.
    steps: [[f32; 3]; 3],
    intrinsics: [f32; 4],
}

impl TsdfVolume {
    /// An empty volume with a voxel size (scene units).
    pub fn new(voxel: f64, options: TsdfOptions) -> Self {
        assert!(voxel > 0.0, "voxel size must be positive");
        TsdfVolume {
            voxel,
            trunc: options.trunc_voxels * voxel,
            options,
            index: HashMap::with_hasher(FixedState::default()),
            blocks: Vec::new(),
            keys: Vec::new(),
            frame_conf: Vec::new(),
        }
    }

    /// Voxel size.
    pub fn voxel(&self) -> f64 {
        self.voxel
    }

    /// Allocated blocks (each 8^3 voxels).
    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    /// Integrates one frame (global coordinates). Pixels with zero confidence are skipped.
    pub fn integrate(&mut self, frame: &FrameGeometry) {
        self.integrate_batch(std::slice::from_ref(frame));
    }

    /// Integrates frames in sequence order; the same volume, bit for bit, as integrating them
    /// one by one (each voxel sees its updates in frame order), but a block is brought from
    /// memory once per 16 frames instead of once per frame.
    pub fn integrate_batch<F: std::borrow::Borrow<FrameGeometry> + Sync>(&mut self, frames: &[F]) {
        for batch in frames.chunks(INTEGRATION_BATCH) {
            self.integrate_some(batch);
        }
    }

    /// The blocks within the truncation band of a frame's observed points, sorted.
    fn touched_blocks(&self, frame: &FrameGeometry) -> Vec<[i64; 3]> {
        let (w, h) = (frame.width(), frame.height());
        let wfc = frame.world_from_cam();
        let block_len = self.voxel * BLOCK as f64;
        let depth_ok = |d: f32| d.is_finite() && d > 0.0 && self.options.depth_max.is_none_or(|m| d <= m);
        let mut touched: HashSet<[i64; 3], FixedState> = HashSet::with_hasher(FixedState::default());
        let stride = self.options.allocation_stride.max(1);
        let focal = frame.camera.fx.min(frame.camera.fy);
        let trunc = self.trunc;
        let inv_block = 1.0 / block_len;
        let mut last = [i64::MIN; 3];
        // Blocks along the viewing ray within the truncation band, stepping half a block at a time.
        let mut allocate = |u: usize, v: usize| -> bool {
            let i = v * w + u;
            let d = frame.depth[i];
            if !depth_ok(d) || frame.confidence[i] <= 0.0 {
                return false;
            }
            let ray = frame.unproject_cam(u as f64, v as f64, 1.0).coords;
            let ray_len = ray.norm();
            let (t0, t1) = ((d as f64 - trunc / ray_len).max(1e-6), d as f64 + trunc / ray_len);
            let steps = ((t1 - t0) / (0.5 * block_len / ray_len)).ceil().max(1.0) as usize;
            // In block units, stepping linearly along the world ray.
            let start = (wfc * nalgebra::Point3::from(ray * t0)).coords * inv_block;
            let step = (wfc.rotation * (ray * ((t1 - t0) / steps as f64))) * inv_block;
            for k in 0..=steps {
                let p = start + step * k as f64;
                let key = [floor_i64(p.x), floor_i64(p.y), floor_i64(p.z)];
                if key != last {
                    touched.insert(key);
                    last = key;
                }
            }
            true
        };
        // One sample per stride x stride tile where the tile spans less than half a block;
        // every pixel of the tile where it spans more (far surfaces), so no block between
        // samples is missed.
        for v0 in (0..h).step_by(stride) {
            for u0 in (0..w).step_by(stride) {
                let d = frame.depth[v0 * w + u0];
                let spacing = if d.is_finite() && d > 0.0 { d as f64 * stride as f64 / focal } else { f64::INFINITY };
                if spacing <= 0.5 * block_len && allocate(u0, v0) {
                    continue;
                }
                for v in v0..(v0 + stride).min(h) {
                    for u in u0..(u0 + stride).min(w) {
                        allocate(u, v);
                    }
                }
            }
        }
        let mut touched: Vec<[i64; 3]> = touched.into_iter().collect();
        touched.sort_unstable();
        touched
    }

    /// What the voxel update needs of each frame.
    fn project_frames<'a, F: std::borrow::Borrow<FrameGeometry> + Sync>(&self, frames: &'a [F]) -> Vec<FrameProjection<'a>> {
        let voxel = self.voxel;
        let (weighted, depth_max) = (self.options.confidence_weighted, self.options.depth_max.unwrap_or(f32::MAX));
        frames
            .par_iter()
            .map(|f| {
                let frame = f.borrow();
                let weight = frame
                    .depth
                    .iter()
                    .zip(&frame.confidence)
                    .map(|(&d, &c)| {
                        if !(d > 0.0 && d <= depth_max && c > 0.0) {
                            0.0
                        } else if weighted {
                            c
                        } else {
                            1.0
                        }
                    })
                    .collect();
                let color = match &frame.colors {
                    Some(cs) => cs.iter().map(|c| c[0] as u32 | (c[1] as u32) << 8 | (c[2] as u32) << 16).collect(),
                    None => vec![0x808080; frame.depth.len()],
                };
                let r = frame.cam_from_world.rotation.to_rotation_matrix().into_inner();
                let step = |c: usize| {
                    let d = r.column(c) * voxel;
                    [d.x as f32, d.y as f32, d.z as f32]
                };
                let cam = frame.camera;
                FrameProjection {
                    width: frame.width(),
                    height: frame.height(),
                    depth: &frame.depth,
                    weight,
                    color,
                    cam_from_world: frame.cam_from_world,
                    steps: [step(0), step(1), step(2)],
                    intrinsics: [cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32],
                }
            })
            .collect()
    }

    fn integrate_some<F: std::borrow::Borrow<FrameGeometry> + Sync>(&mut self, frames: &[F]) {
        debug_assert!(frames.len() <= 64);
        let touched: Vec<Vec<[i64; 3]>> = frames.par_iter().map(|f| self.touched_blocks(f.borrow())).collect();
        // Blocks are created in frame order, each frame's new ones in key order, so indices do
        // not depend on the batch size.
        let mut frames_of_block: Vec<u64> = vec![0; self.blocks.len()];
        for (k, keys) in touched.iter().enumerate() {
            for key in keys {
                let idx = *self.index.entry(*key).or_insert_with(|| {
                    self.blocks.push(new_block());
                    self.keys.push(*key);
                    self.blocks.len() - 1
                });
                if idx >= frames_of_block.len() {
                    frames_of_block.resize(idx + 1, 0);
                }
                frames_of_block[idx] |= 1 << k;
            }
        }
        for f in frames {
            let mut confs: Vec<f32> = f.borrow().confidence.iter().copied().filter(|c| *c > 0.0).collect();
            if !confs.is_empty() {
                let mid = confs.len() / 2;
                self.frame_conf.push(*confs.select_nth_unstable_by(mid, f32::total_cmp).1);
            }
        }
        let projections = self.project_frames(frames);
        let voxel = self.voxel;
        let keys = &self.keys;
        let trunc = self.trunc as f32;
        self.blocks.par_iter_mut().zip(frames_of_block.par_iter()).enumerate().filter(|(_, (_, m))| **m != 0).for_each(|(bi, (block, mask))| {
            let key = keys[bi];
            let origin = nalgebra::Point3::new((key[0] * BLOCK) as f64 * voxel, (key[1] * BLOCK) as f64 * voxel, (key[2] * BLOCK) as f64 * voxel);
            let mut mask = *mask;
            while mask != 0 {
                let k = mask.trailing_zeros() as usize;
                mask &= mask - 1;
                update_block(block, &projections[k], origin, trunc);
            }
        });
    }

    /// The weight a voxel needs for extraction: `min_observations` x the median per-frame
    /// confidence (or x 1 when unweighted).
    pub fn min_weight(&self) -> f32 {
        if !self.options.confidence_weighted || self.frame_conf.is_empty() {
            return self.options.min_observations;
        }
        let mut c = self.frame_conf.clone();
        let mid = c.len() / 2;
        self.options.min_observations * *c.select_nth_unstable_by(mid, f32::total_cmp).1
    }

    /// The triangles of block `bi`'s cubes (a cube's corners reach one voxel into the +x /
    /// +y / +z neighbours).
    fn block_triangles(&self, bi: usize, min_w: f32) -> Vec<CubeTriangle> {
        let key = self.keys[bi];
        let block = &self.blocks[bi];
        // The block and its +x / +y / +z neighbours, looked up once per block rather than once
        // per corner.
        let neighbours: [Option<&Block>; 8] = std::array::from_fn(|n| {
            let (ox, oy, oz) = ((n & 1) as i64, ((n >> 1) & 1) as i64, ((n >> 2) & 1) as i64);
            self.index.get(&[key[0] + ox, key[1] + oy, key[2] + oz]).map(|&i| &*self.blocks[i])
        });
        let local = |l: [i64; 3]| -> Option<(f32, f32, [f32; 3])> {
            let outside = [(l[0] >= BLOCK) as usize, (l[1] >= BLOCK) as usize, (l[2] >= BLOCK) as usize];
            let b = neighbours[outside[0] | outside[1] << 1 | outside[2] << 2]?;
            let vi = (((l[2] - outside[2] as i64 * BLOCK) * BLOCK + (l[1] - outside[1] as i64 * BLOCK)) * BLOCK + (l[0] - outside[0] as i64 * BLOCK)) as usize;
            Some((b.tsdf[vi], b.weight[vi], [b.color[0][vi], b.color[1][vi], b.color[2][vi]]))
        };
        let mut tris = Vec::new();
        for lz in 0..BLOCK {
            for ly in 0..BLOCK {
                for lx in 0..BLOCK {
                    let vi = ((lz * BLOCK + ly) * BLOCK + lx) as usize;
                    if block.weight[vi] < min_w {
                        continue;
                    }
                    let mut vals = [0f32; 8];
                    let mut cols = [[0f32; 3]; 8];
                    let mut ok = true;
                    for (c, off) in CORNERS.iter().enumerate() {
                        match local([lx + off[0], ly + off[1], lz + off[2]]) {
                            Some((t, w, col)) if w >= min_w && t.abs() < 0.999 => {
                                vals[c] = t;
                                cols[c] = col;
                            }
                            _ => {
                                ok = false;
                                break;
                            }
                        }
                    }
                    if ok {
                        let g0 = [key[0] * BLOCK + lx, key[1] * BLOCK + ly, key[2] * BLOCK + lz];
                        cube_triangles(g0, &vals, &cols, self.voxel, &mut tris);
                    }
                }
            }
        }
        tris
    }

    /// Marching cubes over every cube whose eight corners are observed well enough, vertices
    /// shared between neighbouring cubes, triangles facing the free space (positive TSDF).
    pub fn extract_mesh(&self) -> TriangleMesh {
        let min_w = self.min_weight();
        let mut order: Vec<usize> = (0..self.blocks.len()).collect();
        order.sort_unstable_by_key(|&i| self.keys[i]);
        // Per block, in parallel: triangles as edge keys with their vertex data.
        let per_block: Vec<Vec<CubeTriangle>> = order.par_iter().map(|&bi| self.block_triangles(bi, min_w)).collect();
        let triangles: usize = per_block.iter().map(Vec::len).sum();
        // A closed surface has about half as many vertices as triangles.
        let mut mesh = TriangleMesh {
            vertices: Vec::with_capacity(triangles / 2 + 16),
            triangles: Vec::with_capacity(triangles),
            colors: Some(Vec::with_capacity(triangles / 2 + 16)),
        };
        let mut vertex_of: HashMap<EdgeKey, u32, FixedState> = HashMap::with_capacity_and_hasher(triangles / 2 + 16, FixedState::default());
        for tris in per_block {
            for tri in tris {
                let mut idx = [0u32; 3];
                for (k, (ek, p, col)) in tri.iter().enumerate() {
                    idx[k] = *vertex_of.entry(*ek).or_insert_with(|| {
                        mesh.vertices.push(*p);
                        mesh.colors.as_mut().expect("colours").push([col[0].round() as u8, col[1].round() as u8, col[2].round() as u8]);
                        (mesh.vertices.len() - 1) as u32
                    });
                }
                if idx[0] != idx[1] && idx[1] != idx[2] && idx[0] != idx[2] {
                    mesh.triangles.push(idx);
                }
            }
        }
        mesh
    }
}

/// The TSDF update of one block from one frame (Open3D's VoxelBlockGrid rule). Written by
/// hand because no crate does TSDF on CPU; on x86-64 with AVX2 a row of 8 voxels is one
/// register (the compiler does not vectorise the gathers by itself), elsewhere the portable
/// loop. Both do the same IEEE operations in the same order (no fused multiply-adds), so they
/// give the same bits — a unit test checks it.
fn update_block(block: &mut Block, p: &FrameProjection, origin: nalgebra::Point3<f64>, trunc: f32) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") {
        // SAFETY: the CPU supports AVX2, checked just above.
        unsafe { avx2::update_block(block, p, origin, trunc) };
        return;
    }
    update_block_portable(block, p, origin, trunc);
}

/// Where a block's first voxel lies in camera coordinates, and the row starts.
#[inline(always)]
fn row_start(o: [f32; 3], steps: &[[f32; 3]; 3], ly: usize, lz: usize) -> [f32; 3] {
    let [_, dy, dz] = steps;
    let (fz, fy) = (lz as f32, ly as f32);
    [o[0] + dz[0] * fz + dy[0] * fy, o[1] + dz[1] * fz + dy[1] * fy, o[2] + dz[2] * fz + dy[2] * fy]
}

#[cfg(target_arch = "x86_64")]
mod avx2 {
    use super::{BLOCK, Block, FrameProjection, row_start};
    use std::arch::x86_64::*;

    /// [`super::update_block_portable`], 8 voxels at a time.
    #[target_feature(enable = "avx2")]
    pub(super) fn update_block(block: &mut Block, p: &FrameProjection, origin: nalgebra::Point3<f64>, trunc: f32) {
        const N: usize = BLOCK as usize;
        let o = p.cam_from_world * origin;
        let o = [o.x as f32, o.y as f32, o.z as f32];
        let [fx, fy, cx, cy] = p.intrinsics;
        let dx = p.steps[0];
        let lanes = _mm256_setr_ps(0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0);
        let (zero, one, half) = (_mm256_setzero_ps(), _mm256_set1_ps(1.0), _mm256_set1_ps(0.5));
        let (wf, hf) = (_mm256_set1_ps(p.width as f32), _mm256_set1_ps(p.height as f32));
        let width = _mm256_set1_epi32(p.width as i32);
        let (neg_trunc, inv_trunc) = (_mm256_set1_ps(-trunc), _mm256_set1_ps(1.0 / trunc));
        let (vfx, vfy, vcx, vcy) = (_mm256_set1_ps(fx), _mm256_set1_ps(fy), _mm256_set1_ps(cx), _mm256_set1_ps(cy));
        let byte = _mm256_set1_epi32(0xff);
        assert!(p.depth.len() == p.width * p.height && p.weight.len() == p.depth.len() && p.color.len() == p.depth.len());
        for lz in 0..N {
            for ly in 0..N {
                let start = row_start(o, &p.steps, ly, lz);
                let row = (lz * N + ly) * N;
                // Same expressions as the portable loop: start + step * lane.
                let x = _mm256_add_ps(_mm256_set1_ps(start[0]), _mm256_mul_ps(_mm256_set1_ps(dx[0]), lanes));
                let y = _mm256_add_ps(_mm256_set1_ps(start[1]), _mm256_mul_ps(_mm256_set1_ps(dx[1]), lanes));
                let z = _mm256_add_ps(_mm256_set1_ps(start[2]), _mm256_mul_ps(_mm256_set1_ps(dx[2]), lanes));
                let inv_z = _mm256_div_ps(one, z);
                let uf = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(vfx, x), inv_z), vcx), half);
                let vf = _mm256_add_ps(_mm256_add_ps(_mm256_mul_ps(_mm256_mul_ps(vfy, y), inv_z), vcy), half);
                let inside = _mm256_and_ps(
                    _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(z, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(uf, zero)),
                    _mm256_and_ps(
                        _mm256_cmp_ps::<_CMP_GE_OQ>(vf, zero),
                        _mm256_and_ps(_mm256_cmp_ps::<_CMP_LT_OQ>(uf, wf), _mm256_cmp_ps::<_CMP_LT_OQ>(vf, hf)),
                    ),
                );
                let index = _mm256_add_epi32(_mm256_mullo_epi32(_mm256_cvttps_epi32(vf), width), _mm256_cvttps_epi32(uf));
                // Lanes outside the image read pixel 0 (always in bounds) and are masked out.
                let index = _mm256_and_si256(index, _mm256_castps_si256(inside));
                // SAFETY: every index is 0 or v * width + u with 0 <= u < width, 0 <= v < height
                // (the `inside` mask), and the three arrays have width * height entries (asserted).
                let (d, w_px, c) = unsafe {
                    (
                        _mm256_i32gather_ps::<4>(p.depth.as_ptr(), index),
                        _mm256_i32gather_ps::<4>(p.weight.as_ptr(), index),
                        _mm256_i32gather_epi32::<4>(p.color.as_ptr() as *const i32, index),
                    )
                };
                let sdf = _mm256_sub_ps(d, z);
                let update = _mm256_and_ps(inside, _mm256_and_ps(_mm256_cmp_ps::<_CMP_GT_OQ>(w_px, zero), _mm256_cmp_ps::<_CMP_GE_OQ>(sdf, neg_trunc)));
                let w_new = _mm256_and_ps(update, w_px);
                // SAFETY: row + N <= BLOCK_VOXELS; unaligned loads and stores.
                unsafe {
                    let w_old = _mm256_loadu_ps(block.weight.as_ptr().add(row));
                    let w_sum = _mm256_add_ps(w_old, w_new);
                    let inv = _mm256_and_ps(update, _mm256_div_ps(one, w_sum));
                    let t_new = _mm256_min_ps(_mm256_mul_ps(sdf, inv_trunc), one);
                    let blend = |old: __m256, new: __m256| {
                        let mixed = _mm256_mul_ps(_mm256_add_ps(_mm256_mul_ps(old, w_old), _mm256_mul_ps(new, w_new)), inv);
                        _mm256_blendv_ps(old, mixed, update)
                    };
                    let tsdf = block.tsdf.as_mut_ptr().add(row);
                    _mm256_storeu_ps(tsdf, blend(_mm256_loadu_ps(tsdf), t_new));
                    for (k, channel) in block.color.iter_mut().enumerate() {
                        let value = _mm256_cvtepi32_ps(_mm256_and_si256(_mm256_srlv_epi32(c, _mm256_set1_epi32(8 * k as i32)), byte));
                        let ptr = channel.as_mut_ptr().add(row);
                        _mm256_storeu_ps(ptr, blend(_mm256_loadu_ps(ptr), value));
                    }
                    _mm256_storeu_ps(block.weight.as_mut_ptr().add(row), w_sum);
                }
            }
        }
    }
}

/// Voxel centres step through the block in camera coordinates (f32: a block spans a few
/// voxels, far inside f32's precision); a voxel is updated when it projects into the image
/// onto an observed pixel and lies no more than the truncation behind it.
fn update_block_portable(block: &mut Block, p: &FrameProjection, origin: nalgebra::Point3<f64>, trunc: f32) {
    const N: usize = BLOCK as usize;
    let (w, wf, hf) = (p.width as u32, p.width as f32, p.height as f32);
    let last = p.depth.len() - 1;
    let [fx, fy, cx, cy] = p.intrinsics;
    let dx = p.steps[0];
    let o = p.cam_from_world * origin;
    let o = [o.x as f32, o.y as f32, o.z as f32];
    let inv_trunc = 1.0 / trunc;
    for lz in 0..N {
        for ly in 0..N {
            let start = row_start(o, &p.steps, ly, lz);
            let row = (lz * N + ly) * N;
            let tsdf: &mut [f32; N] = (&mut block.tsdf[row..row + N]).try_into().expect("row of N");
            let weight: &mut [f32; N] = (&mut block.weight[row..row + N]).try_into().expect("row of N");
            let [red, green, blue] = &mut block.color;
            let red: &mut [f32; N] = (&mut red[row..row + N]).try_into().expect("row of N");
            let green: &mut [f32; N] = (&mut green[row..row + N]).try_into().expect("row of N");
            let blue: &mut [f32; N] = (&mut blue[row..row + N]).try_into().expect("row of N");
            for lx in 0..N {
                let t = lx as f32;
                let (x, y, z) = (start[0] + dx[0] * t, start[1] + dx[1] * t, start[2] + dx[2] * t);
                let inv_z = 1.0 / z;
                // Nearest pixel: `+ 0.5` then truncation (negatives ruled out) instead of
                // round(), a libm call on baseline x86-64.
                let uf = fx * x * inv_z + cx + 0.5;
                let vf = fy * y * inv_z + cy + 0.5;
                let inside = z > 0.0 && uf >= 0.0 && vf >= 0.0 && uf < wf && vf < hf;
                let i = if inside { ((vf as u32) * w + uf as u32) as usize } else { 0 }.min(last);
                let (d, w_px, c) = (p.depth[i], p.weight[i], p.color[i]);
                let sdf = d - z;
                let update = inside && w_px > 0.0 && sdf >= -trunc;
                let w_new = if update { w_px } else { 0.0 };
                let w_old = weight[lx];
                let w_sum = w_old + w_new;
                let inv = if update { 1.0 / w_sum } else { 0.0 };
                let t_new = (sdf * inv_trunc).min(1.0);
                let blend = |old: f32, new: f32| if update { (old * w_old + new * w_new) * inv } else { old };
                tsdf[lx] = blend(tsdf[lx], t_new);
                red[lx] = blend(red[lx], (c & 0xff) as f32);
                green[lx] = blend(green[lx], ((c >> 8) & 0xff) as f32);
                blue[lx] = blend(blue[lx], ((c >> 16) & 0xff) as f32);
                weight[lx] = w_sum;
            }
        }
    }
}

/// Corner offsets of a cube in Paul Bourke's numbering (the marching-cubes tables' layout).
const CORNERS: [[i64; 3]; 8] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
/// A cube's edges as pairs of corners, in the same numbering.
const EDGES: [[usize; 2]; 12] = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];

/// A cube edge: its lower corner's voxel coordinates (32 bits each, two's complement) and its
/// axis, packed so the vertex map hashes one 16-byte word.
type EdgeKey = u128;

fn edge_key(corner: [i64; 3], axis: usize) -> EdgeKey {
    (corner[0] as u32 as u128) | (corner[1] as u32 as u128) << 32 | (corner[2] as u32 as u128) << 64 | (axis as u128) << 96
}

/// A triangle's corners: the edge each lies on (vertices are shared by edge), position, colour.
type CubeTriangle = [(EdgeKey, [f32; 3], [f32; 3]); 3];

/// Marching cubes on one cube (lower corner at voxel `g0`; TSDF `vals` and colours `cols` at
/// its corners): its triangles, oriented to face the free space, onto `tris`.
#[inline]
fn cube_triangles(g0: [i64; 3], vals: &[f32; 8], cols: &[[f32; 3]; 8], voxel: f64, tris: &mut Vec<CubeTriangle>) {
    let mut case = 0usize;
    for (c, v) in vals.iter().enumerate() {
        if *v < 0.0 {
            case |= 1 << c;
        }
    }
    if case == 0 || case == 255 {
        return;
    }
    // TSDF gradient (points to free space) to orient the triangles.
    let mut grad = [0f32; 3];
    for (c, off) in CORNERS.iter().enumerate() {
        for k in 0..3 {
            grad[k] += vals[c] * if off[k] == 1 { 1.0 } else { -1.0 };
        }
    }
    let vertex = |e: usize| -> (EdgeKey, [f32; 3], [f32; 3]) {
        let [a, b] = EDGES[e];
        let (oa, ob) = (CORNERS[a], CORNERS[b]);
        let axis = (0..3).find(|&k| oa[k] != ob[k]).expect("edge along one axis");
        let low = if oa[axis] < ob[axis] { oa } else { ob };
        let ek = edge_key([g0[0] + low[0], g0[1] + low[1], g0[2] + low[2]], axis);
        let f = vals[a] / (vals[a] - vals[b]);
        let mut p = [0f32; 3];
        let mut col = [0f32; 3];
        for k in 0..3 {
            let pa = (g0[k] + oa[k]) as f64 * voxel;
            let pb = (g0[k] + ob[k]) as f64 * voxel;
            p[k] = (pa + f as f64 * (pb - pa)) as f32;
            col[k] = cols[a][k] + f * (cols[b][k] - cols[a][k]);
        }
        (ek, p, col)
    };
    let row = &TRI_TABLE[case];
    let mut t = 0;
    while t + 2 < 16 && row[t] >= 0 {
        let mut tri = [vertex(row[t] as usize), vertex(row[t + 1] as usize), vertex(row[t + 2] as usize)];
        let (a, b, c) = (tri[0].1, tri[1].1, tri[2].1);
        let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
        let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
        let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
        if n[0] * grad[0] + n[1] * grad[1] + n[2] * grad[2] < 0.0 {
            tri.swap(1, 2);
        }
        tris.push(tri);
        t += 3;
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use evrecon_core::calib::{CameraModel, Distortion};
    use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion};
    use rand::{Rng, SeedableRng};

    /// The AVX2 kernel and the portable loop give the same bits on random blocks and frames
    /// (blocks straddling the image border, behind the camera, inside and behind the surface).
    #[test]
    fn simd_and_portable_updates_agree_bit_for_bit() {
        #[cfg(target_arch = "x86_64")]
        if !std::arch::is_x86_feature_detected!("avx2") {
            eprintln!("no AVX2 on this CPU: only the portable kernel exists here");
            return;
        }
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(7);
        let (w, h) = (64u32, 48u32);
        let camera = CameraModel { width: w, height: h, fx: 50.0, fy: 52.0, cx: 31.5, cy: 23.5, distortion: Distortion::None };
        let n = (w * h) as usize;
        let frame = FrameGeometry {
            index: 0,
            t_us: 0,
            camera,
            cam_from_world: Isometry3::from_parts(Translation3::new(0.1, -0.2, 0.3), UnitQuaternion::from_euler_angles(0.1, -0.2, 0.05)),
            depth: (0..n).map(|i| if i % 17 == 0 { 0.0 } else { rng.random_range(0.5..2.0) }).collect(),
            confidence: (0..n).map(|i| if i % 13 == 0 { 0.0 } else { rng.random_range(0.1..3.0) }).collect(),
            colors: Some((0..n).map(|_| [rng.random(), rng.random(), rng.random()]).collect()),
        };
        for weighted in [false, true] {
            let vol = TsdfVolume::new(0.05, TsdfOptions { confidence_weighted: weighted, ..Default::default() });
            let projections = vol.project_frames(std::slice::from_ref(&frame));
            let p = &projections[0];
            let mut checked = 0;
            for _ in 0..200 {
                // Blocks around points in front of the camera, some off the image or behind it.
                let z: f64 = rng.random_range(-0.3..2.5);
                let in_cam = Point3::new(rng.random_range(-0.8..0.8) * z.abs(), rng.random_range(-0.6..0.6) * z.abs(), z);
                let origin = frame.world_from_cam() * in_cam - nalgebra::Vector3::repeat(0.2);
                let (mut a, mut b) = (new_block(), new_block());
                for _ in 0..3 {
                    update_block_portable(&mut a, p, origin, 0.3);
                    // SAFETY: AVX2 checked above.
                    unsafe { avx2::update_block(&mut b, p, origin, 0.3) };
                }
                let bits = |blk: &Block| -> Vec<u32> { blk.tsdf.iter().chain(&blk.weight).chain(blk.color.iter().flatten()).map(|v| v.to_bits()).collect() };
                assert_eq!(bits(&a), bits(&b), "block at {origin:?}");
                checked += a.weight.iter().filter(|w| **w > 0.0).count();
            }
            assert!(checked > 10_000, "only {checked} voxels were updated: the test does not exercise the kernel");
        }
    }
}
