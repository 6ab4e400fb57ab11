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

#[derive(Clone)]
struct Block {
    tsdf: Vec<f32>,
    weight: Vec<f32>,
    color: Vec<[f32; 3]>,
}

impl Block {
    fn new() -> Self {
        Block { tsdf: vec![0.0; BLOCK_VOXELS], weight: vec![0.0; BLOCK_VOXELS], color: vec![[0.0; 3]; BLOCK_VOXELS] }
    }
}

/// A sparse TSDF volume.
pub struct TsdfVolume {
    voxel: f64,
    trunc: f64,
    options: TsdfOptions,
    index: HashMap<[i64; 3], usize, FixedState>,
    blocks: Vec<Block>,
    keys: Vec<[i64; 3]>,
    /// Median pixel confidence of each integrated frame (for the extraction threshold).
    frame_conf: Vec<f32>,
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
        let (w, h) = (frame.width(), frame.height());
        let wfc = frame.world_from_cam();
        let block_len = self.voxel * BLOCK as f64;
        let depth_ok = |d: f32| d.is_finite() && d > 0.0 && self.options.depth_max.is_none_or(|m| d <= m);
        // Blocks within the truncation band of the observed points.
        let mut touched: HashSet<[i64; 3], FixedState> = HashSet::with_hasher(FixedState::default());
        let stride = self.options.allocation_stride.max(1);
        let focal = frame.camera.fx.min(frame.camera.fy);
        let trunc = self.trunc;
        let mut last = [i64::MIN; 3];
        // Blocks along the viewing ray within the truncation band (widened by the gap to the
        // next sampled pixel), stepping half a block at a time.
        let mut allocate = |u: usize, v: usize, radius: f64| -> bool {
            let i = v * w + u;
            let d = frame.depth[i];
            if !depth_ok(d) || frame.confidence[i] <= 0.0 {
                return false;
            }
            let band = trunc + radius * d as f64 / focal;
            let ray = frame.unproject_cam(u as f64, v as f64, 1.0).coords;
            let ray_len = ray.norm();
            let (t0, t1) = ((d as f64 - band / ray_len * 1.0).max(1e-6), d as f64 + band / ray_len);
            let steps = ((t1 - t0) / (0.5 * block_len / ray_len)).ceil().max(1.0) as usize;
            for k in 0..=steps {
                let t = t0 + (t1 - t0) * k as f64 / steps as f64;
                let p = wfc * nalgebra::Point3::from(ray * t);
                let key = [(p.x / block_len).floor() as i64, (p.y / block_len).floor() as i64, (p.z / block_len).floor() as i64];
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
                if spacing <= 0.5 * block_len && allocate(u0, v0, 0.0) {
                    continue;
                }
                for v in v0..(v0 + stride).min(h) {
                    for u in u0..(u0 + stride).min(w) {
                        allocate(u, v, 0.0);
                    }
                }
            }
        }
        let mut touched: Vec<[i64; 3]> = touched.into_iter().collect();
        touched.sort_unstable();
        let mut active = vec![false; self.blocks.len()];
        for key in touched {
            let idx = *self.index.entry(key).or_insert_with(|| {
                self.blocks.push(Block::new());
                self.keys.push(key);
                self.blocks.len() - 1
            });
            if idx >= active.len() {
                active.resize(idx + 1, false);
            }
            active[idx] = true;
        }
        let mut confs: Vec<f32> = frame.confidence.iter().copied().filter(|c| *c > 0.0).collect();
        if !confs.is_empty() {
            let mid = confs.len() / 2;
            self.frame_conf.push(*confs.select_nth_unstable_by(mid, f32::total_cmp).1);
        }
        let (voxel, trunc, weighted) = (self.voxel, self.trunc, self.options.confidence_weighted);
        let cam = frame.camera;
        let cfw = frame.cam_from_world;
        let keys = &self.keys;
        // Voxel centres step through the block incrementally in camera coordinates (f32: a
        // block spans a few hundred voxels at most, far inside f32's precision).
        let r = cfw.rotation.to_rotation_matrix().into_inner();
        let (dx, dy, dz) = (r.column(0) * voxel, r.column(1) * voxel, r.column(2) * voxel);
        let (dx, dy, dz) = ([dx.x as f32, dx.y as f32, dx.z as f32], [dy.x as f32, dy.y as f32, dy.z as f32], [dz.x as f32, dz.y as f32, dz.z as f32]);
        let (fx, fy, cx, cy) = (cam.fx as f32, cam.fy as f32, cam.cx as f32, cam.cy as f32);
        let (wf, hf) = (w as f32, h as f32);
        let trunc_f = trunc as f32;
        let depth_max = self.options.depth_max.unwrap_or(f32::MAX);
        let colors = frame.colors.as_deref();
        self.blocks.par_iter_mut().enumerate().filter(|(i, _)| active[*i]).for_each(|(bi, block)| {
            let key = keys[bi];
            let origin = nalgebra::Point3::new((key[0] * BLOCK) as f64 * voxel, (key[1] * BLOCK) as f64 * voxel, (key[2] * BLOCK) as f64 * voxel);
            let o = cfw * origin;
            let o = [o.x as f32, o.y as f32, o.z as f32];
            for lz in 0..BLOCK as usize {
                for ly in 0..BLOCK as usize {
                    let (fz, fy_) = (lz as f32, ly as f32);
                    let mut pc = [o[0] + dz[0] * fz + dy[0] * fy_, o[1] + dz[1] * fz + dy[1] * fy_, o[2] + dz[2] * fz + dy[2] * fy_];
                    let row = (lz * BLOCK as usize + ly) * BLOCK as usize;
                    for lx in 0..BLOCK as usize {
                        if lx > 0 {
                            pc = [pc[0] + dx[0], pc[1] + dx[1], pc[2] + dx[2]];
                        }
                        let z = pc[2];
                        if z <= 0.0 {
                            continue;
                        }
                        // Nearest pixel; `+ 0.5` then truncation instead of round() (a libm call
                        // on baseline x86-64), after ruling out negatives.
                        let inv_z = 1.0 / z;
                        let uf = fx * pc[0] * inv_z + cx + 0.5;
                        let vf = fy * pc[1] * inv_z + cy + 0.5;
                        if !(uf >= 0.0 && vf >= 0.0 && uf < wf && vf < hf) {
                            continue;
                        }
                        let i = vf as usize * w + uf as usize;
                        let d = frame.depth[i];
                        let c = frame.confidence[i];
                        if !(d > 0.0 && d <= depth_max) || c <= 0.0 {
                            continue;
                        }
                        let sdf = d - z;
                        if sdf < -trunc_f {
                            continue;
                        }
                        let t_new = (sdf / trunc_f).min(1.0);
                        let w_new = if weighted { c } else { 1.0 };
                        let vi = row + lx;
                        let w_old = block.weight[vi];
                        let w_sum = w_old + w_new;
                        let inv = 1.0 / w_sum;
                        block.tsdf[vi] = (block.tsdf[vi] * w_old + t_new * w_new) * inv;
                        let col = match colors {
                            Some(cs) => cs[i],
                            None => [128u8; 3],
                        };
                        for k in 0..3 {
                            block.color[vi][k] = (block.color[vi][k] * w_old + col[k] as f32 * w_new) * inv;
                        }
                        block.weight[vi] = w_sum;
                    }
                }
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

    fn voxel_at(&self, g: [i64; 3]) -> Option<(f32, f32, [f32; 3])> {
        let key = [g[0].div_euclid(BLOCK), g[1].div_euclid(BLOCK), g[2].div_euclid(BLOCK)];
        let b = &self.blocks[*self.index.get(&key)?];
        let l = [g[0].rem_euclid(BLOCK), g[1].rem_euclid(BLOCK), g[2].rem_euclid(BLOCK)];
        let vi = ((l[2] * BLOCK + l[1]) * BLOCK + l[0]) as usize;
        Some((b.tsdf[vi], b.weight[vi], b.color[vi]))
    }

    /// Marching cubes over every cube whose eight corners are observed well enough, vertices
    /// shared between neighbouring cubes, triangles facing the free space (positive TSDF).
    pub fn extract_mesh(&self) -> TriangleMesh {
        // Corner offsets and edge endpoints in Paul Bourke's numbering (the tables' layout).
        const CORNERS: [[i64; 3]; 8] = [[0, 0, 0], [1, 0, 0], [1, 1, 0], [0, 1, 0], [0, 0, 1], [1, 0, 1], [1, 1, 1], [0, 1, 1]];
        const EDGES: [[usize; 2]; 12] = [[0, 1], [1, 2], [2, 3], [3, 0], [4, 5], [5, 6], [6, 7], [7, 4], [0, 4], [1, 5], [2, 6], [3, 7]];
        let min_w = self.min_weight();
        let mut order: Vec<usize> = (0..self.blocks.len()).collect();
        order.sort_unstable_by_key(|&i| self.keys[i]);
        // Per block, in parallel: triangles as edge keys with their vertex data.
        type EdgeKey = ([i64; 3], u8);
        let per_block: Vec<Vec<[(EdgeKey, [f32; 3], [f32; 3]); 3]>> = order
            .par_iter()
            .map(|&bi| {
                let key = self.keys[bi];
                let block = &self.blocks[bi];
                let mut tris = Vec::new();
                for lz in 0..BLOCK {
                    for ly in 0..BLOCK {
                        for lx in 0..BLOCK {
                            let vi = ((lz * BLOCK + ly) * BLOCK + lx) as usize;
                            if block.weight[vi] < min_w {
                                continue;
                            }
                            let g0 = [key[0] * BLOCK + lx, key[1] * BLOCK + ly, key[2] * BLOCK + lz];
                            let mut vals = [0f32; 8];
                            let mut cols = [[0f32; 3]; 8];
                            let mut ok = true;
                            for (c, off) in CORNERS.iter().enumerate() {
                                match self.voxel_at([g0[0] + off[0], g0[1] + off[1], g0[2] + off[2]]) {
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
                            if !ok {
                                continue;
                            }
                            let mut case = 0usize;
                            for (c, v) in vals.iter().enumerate() {
                                if *v < 0.0 {
                                    case |= 1 << c;
                                }
                            }
                            if case == 0 || case == 255 {
                                continue;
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
                                let ek = ([g0[0] + low[0], g0[1] + low[1], g0[2] + low[2]], axis as u8);
                                let f = vals[a] / (vals[a] - vals[b]);
                                let mut p = [0f32; 3];
                                let mut col = [0f32; 3];
                                for k in 0..3 {
                                    let pa = (g0[k] + oa[k]) as f64 * self.voxel;
                                    let pb = (g0[k] + ob[k]) as f64 * self.voxel;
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
                    }
                }
                tris
            })
            .collect();
        let mut mesh = TriangleMesh { colors: Some(Vec::new()), ..Default::default() };
        let mut vertex_of: HashMap<EdgeKey, u32> = HashMap::new();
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
