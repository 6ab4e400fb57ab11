//! Confidence-weighted TSDF fusion in sparse voxel blocks (Open3D's VoxelBlockGrid update:
//! `sdf = d - z` along the optical axis, truncated, running weighted mean) and marching-cubes
//! extraction with shared vertices and per-vertex colour. Memory is bounded by the blocks
//! near observed surfaces, not by the number of frames.

use std::collections::HashMap;

use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use marching_cubes::tables::TRI_TABLE;
use rayon::prelude::*;

/// Voxels per block side.
const BLOCK: i64 = 8;
const BLOCK_VOXELS: usize = (BLOCK * BLOCK * BLOCK) as usize;

/// TSDF settings.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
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
        TsdfOptions { voxel: None, trunc_voxels: 6.0, confidence_weighted: true, min_observations: 3.0, depth_max: None, allocation_stride: 2 }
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
    index: HashMap<[i64; 3], usize>,
    blocks: Vec<Block>,
    keys: Vec<[i64; 3]>,
    /// Median pixel confidence of each integrated frame (for the extraction threshold).
    frame_conf: Vec<f32>,
}

impl TsdfVolume {
    /// An empty volume with a voxel size (scene units).
    pub fn new(voxel: f64, options: TsdfOptions) -> Self {
        assert!(voxel > 0.0, "voxel size must be positive");
        TsdfVolume { voxel, trunc: options.trunc_voxels * voxel, options, index: HashMap::new(), blocks: Vec::new(), keys: Vec::new(), frame_conf: Vec::new() }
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
        let mut touched: Vec<[i64; 3]> = Vec::new();
        let stride = self.options.allocation_stride.max(1);
        for v in (0..h).step_by(stride) {
            for u in (0..w).step_by(stride) {
                let i = v * w + u;
                let d = frame.depth[i];
                if !depth_ok(d) || frame.confidence[i] <= 0.0 {
                    continue;
                }
                let p = wfc * frame.unproject_cam(u as f64, v as f64, d as f64);
                let lo = [((p.x - self.trunc) / block_len).floor() as i64, ((p.y - self.trunc) / block_len).floor() as i64, ((p.z - self.trunc) / block_len).floor() as i64];
                let hi = [((p.x + self.trunc) / block_len).floor() as i64, ((p.y + self.trunc) / block_len).floor() as i64, ((p.z + self.trunc) / block_len).floor() as i64];
                for bx in lo[0]..=hi[0] {
                    for by in lo[1]..=hi[1] {
                        for bz in lo[2]..=hi[2] {
                            touched.push([bx, by, bz]);
                        }
                    }
                }
            }
        }
        touched.sort_unstable();
        touched.dedup();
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
        self.blocks.par_iter_mut().enumerate().filter(|(i, _)| active[*i]).for_each(|(bi, block)| {
            let key = keys[bi];
            for lz in 0..BLOCK {
                for ly in 0..BLOCK {
                    for lx in 0..BLOCK {
                        let g = [key[0] * BLOCK + lx, key[1] * BLOCK + ly, key[2] * BLOCK + lz];
                        let pw = nalgebra::Point3::new(g[0] as f64 * voxel, g[1] as f64 * voxel, g[2] as f64 * voxel);
                        let pc = cfw * pw;
                        if pc.z <= 0.0 {
                            continue;
                        }
                        let u = (cam.fx * pc.x / pc.z + cam.cx).round();
                        let v = (cam.fy * pc.y / pc.z + cam.cy).round();
                        if u < 0.0 || v < 0.0 || u >= w as f64 || v >= h as f64 {
                            continue;
                        }
                        let i = v as usize * w + u as usize;
                        let d = frame.depth[i];
                        let c = frame.confidence[i];
                        if !depth_ok(d) || c <= 0.0 {
                            continue;
                        }
                        let sdf = d as f64 - pc.z;
                        if sdf < -trunc {
                            continue;
                        }
                        let t_new = (sdf / trunc).min(1.0) as f32;
                        let w_new = if weighted { c } else { 1.0 };
                        let vi = ((lz * BLOCK + ly) * BLOCK + lx) as usize;
                        let w_old = block.weight[vi];
                        let w_sum = w_old + w_new;
                        block.tsdf[vi] = (block.tsdf[vi] * w_old + t_new * w_new) / w_sum;
                        let col = frame.colors.as_ref().map_or([128u8; 3], |cs| cs[i]);
                        for k in 0..3 {
                            block.color[vi][k] = (block.color[vi][k] * w_old + col[k] as f32 * w_new) / w_sum;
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
