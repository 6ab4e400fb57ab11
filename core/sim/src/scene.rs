//! Scenes for the simulator: triangle meshes with procedural textures, the built-in `street`
//! and `orbit` layouts (varied by seed), and meshes loaded from PLY/OBJ files. Ray casting goes
//! through the closest-hit BVH of [`super::bvh`].

use super::bvh::Bvh;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use evrecon_core::mesh::TriangleMesh;

/// How a surface is textured.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// Flat colour.
    Flat,
    /// Value noise at a feature size (metres).
    Noise {
        /// Feature size.
        scale: f32,
    },
    /// Bricks of a size (metres), mortar darker.
    Bricks {
        /// Brick width.
        width: f32,
        /// Brick height.
        height: f32,
    },
    /// Checkerboard of a cell size.
    Checker {
        /// Cell size.
        cell: f32,
    },
    /// Dark windows on a facade every `spacing` metres.
    Windows {
        /// Window spacing.
        spacing: f32,
    },
    /// Half-plane step: dark for u < 0, bright for u >= 0 (test scenes).
    Step,
}

/// A surface material: base colour and pattern.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// Linear RGB in [0, 1].
    pub color: [f32; 3],
    /// Texture.
    pub pattern: Pattern,
    /// Pattern seed.
    pub seed: u32,
}

/// A scene ready for ray casting.
pub struct Scene {
    /// The geometry (also written as the ground-truth `mesh.ply`).
    pub mesh: TriangleMesh,
    /// Material of each triangle.
    pub materials: Vec<Material>,
    /// Index into `materials` per triangle; `u16::MAX` = vertex colours.
    pub triangle_material: Vec<u16>,
    /// Radiance of rays that hit nothing.
    pub sky: [f32; 3],
    point_sampled: bool,
    bvh: Bvh,
}

/// What a camera ray hit.
#[derive(Clone, Copy, Debug)]
pub struct Hit {
    /// Distance along the (unit) ray.
    pub distance: f32,
    /// World position.
    pub point: [f32; 3],
    /// Radiance (linear RGB).
    pub color: [f32; 3],
}

fn hash(mut x: u32) -> u32 {
    x ^= x >> 16;
    x = x.wrapping_mul(0x7feb_352d);
    x ^= x >> 15;
    x = x.wrapping_mul(0x846c_a68b);
    x ^ (x >> 16)
}

fn lattice(ix: i32, iy: i32, seed: u32) -> f32 {
    let h = hash((ix as u32).wrapping_mul(0x9e37_79b1) ^ (iy as u32).wrapping_mul(0x85eb_ca6b) ^ seed.wrapping_mul(0xc2b2_ae35));
    (h & 0xffff) as f32 / 65535.0
}

/// Smooth 2-D value noise in [0, 1].
fn value_noise(u: f32, v: f32, seed: u32) -> f32 {
    let (iu, iv) = (u.floor(), v.floor());
    let (fu, fv) = (u - iu, v - iv);
    let s = |t: f32| t * t * (3.0 - 2.0 * t);
    let (su, sv) = (s(fu), s(fv));
    let (iu, iv) = (iu as i32, iv as i32);
    let a = lattice(iu, iv, seed);
    let b = lattice(iu + 1, iv, seed);
    let c = lattice(iu, iv + 1, seed);
    let d = lattice(iu + 1, iv + 1, seed);
    let top = a + (b - a) * su;
    let bottom = c + (d - c) * su;
    top + (bottom - top) * sv
}

impl Material {
    /// Radiance at surface coordinates (u, v) (metres in the surface plane) as a pixel
    /// covering `footprint` metres of the surface sees it (0 = point-sampled): the
    /// pattern's contrast fades to its mean as the footprint grows past the pattern's finest
    /// detail (a box-filter level of detail). A real pixel integrates over its footprint;
    /// point-sampled detail finer than a pixel aliases instead, every pixel flickers at every
    /// step, and the simulator's step control renders at its floor.
    pub fn shade(&self, u: f32, v: f32, footprint: f32) -> [f32; 3] {
        let (k, mean, finest) = match self.pattern {
            Pattern::Flat => (1.0, 1.0, f32::INFINITY),
            Pattern::Noise { scale } => {
                let n = 0.6 * value_noise(u / scale, v / scale, self.seed) + 0.4 * value_noise(u / (0.31 * scale), v / (0.31 * scale), self.seed ^ 77);
                (0.25 + 0.9 * n, 0.7, 0.31 * scale)
            }
            Pattern::Bricks { width, height } => {
                let row = (v / height).floor();
                let off = if (row as i32) & 1 == 0 { 0.0 } else { 0.5 * width };
                let bu = ((u + off) / width).fract().abs();
                let bv = (v / height).fract().abs();
                let mortar = bu < 0.06 || bv < 0.1;
                let tone = 0.75 + 0.35 * lattice(((u + off) / width).floor() as i32, row as i32, self.seed);
                (if mortar { 0.35 } else { tone }, 0.85, (0.1 * height).min(0.06 * width))
            }
            Pattern::Checker { cell } => {
                let c = ((u / cell).floor() as i32 + (v / cell).floor() as i32) & 1;
                (if c == 0 { 0.3 } else { 1.0 }, 0.65, cell)
            }
            Pattern::Windows { spacing } => {
                let fu = (u / spacing).fract().abs();
                let fv = (v / spacing).fract().abs();
                let window = (0.25..0.75).contains(&fu) && (0.3..0.8).contains(&fv);
                let n = value_noise(u / 0.7, v / 0.7, self.seed);
                (if window { 0.12 + 0.1 * n } else { 0.7 + 0.3 * n }, 0.6, (0.25 * spacing).min(0.7))
            }
            Pattern::Step => (if u < 0.0 { 0.2 } else { 0.8 }, 0.5, f32::INFINITY),
        };
        // Full contrast while the detail spans >= 2 footprints, none below half a footprint.
        let ratio = finest / footprint.max(1e-9);
        let keep = ((ratio - 0.5) / 1.5).clamp(0.0, 1.0);
        let k = mean + (k - mean) * keep;
        self.color.map(|c| (c * k).clamp(0.0, 1.0))
    }
}

/// Builds meshes and materials piece by piece.
#[derive(Default)]
pub struct SceneBuilder {
    /// Textures point-sampled, not filtered to the pixel footprint (the v1 layouts, kept as
    /// they were made).
    pub point_sampled: bool,
    mesh: TriangleMesh,
    materials: Vec<Material>,
    triangle_material: Vec<u16>,
}

impl SceneBuilder {
    fn material(&mut self, m: Material) -> u16 {
        if let Some(i) = self.materials.iter().position(|x| *x == m) {
            return i as u16;
        }
        self.materials.push(m);
        (self.materials.len() - 1) as u16
    }

    /// A quad from four corners (counter-clockwise seen from the side it faces). Quads with
    /// sides over `MAX_QUAD_SIDE` are split into a grid of smaller ones: a road or a wall as two
    /// huge triangles gives the ray-casting BVH boxes that every ray enters.
    pub fn quad(&mut self, corners: [[f32; 3]; 4], m: Material) {
        const MAX_QUAD_SIDE: f32 = 6.0;
        let id = self.material(m);
        let len = |a: [f32; 3], b: [f32; 3]| ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2) + (a[2] - b[2]).powi(2)).sqrt();
        let side = |a: f32, b: f32| ((a.max(b) / MAX_QUAD_SIDE).ceil() as usize).clamp(1, 64);
        let nu = side(len(corners[0], corners[1]), len(corners[3], corners[2]));
        let nv = side(len(corners[0], corners[3]), len(corners[1], corners[2]));
        let base = self.mesh.vertices.len() as u32;
        for j in 0..=nv {
            let v = j as f32 / nv as f32;
            for i in 0..=nu {
                let u = i as f32 / nu as f32;
                let p = [0, 1, 2].map(|k| {
                    let bottom = corners[0][k] + (corners[1][k] - corners[0][k]) * u;
                    let top = corners[3][k] + (corners[2][k] - corners[3][k]) * u;
                    bottom + (top - bottom) * v
                });
                self.mesh.vertices.push(p);
            }
        }
        let at = |i: usize, j: usize| base + (j * (nu + 1) + i) as u32;
        for j in 0..nv {
            for i in 0..nu {
                let (a, b, c, d) = (at(i, j), at(i + 1, j), at(i + 1, j + 1), at(i, j + 1));
                self.mesh.triangles.push([a, b, c]);
                self.mesh.triangles.push([a, c, d]);
                self.triangle_material.extend([id, id]);
            }
        }
    }

    /// An axis-aligned box from its min and max corners (z up), all six faces.
    pub fn cuboid(&mut self, lo: [f32; 3], hi: [f32; 3], m: Material) {
        let [x0, y0, z0] = lo;
        let [x1, y1, z1] = hi;
        self.quad([[x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]], m); // top
        self.quad([[x0, y0, z0], [x0, y1, z0], [x1, y1, z0], [x1, y0, z0]], m); // bottom
        self.quad([[x0, y0, z0], [x1, y0, z0], [x1, y0, z1], [x0, y0, z1]], m); // -y
        self.quad([[x1, y1, z0], [x0, y1, z0], [x0, y1, z1], [x1, y1, z1]], m); // +y
        self.quad([[x0, y1, z0], [x0, y0, z0], [x0, y0, z1], [x0, y1, z1]], m); // -x
        self.quad([[x1, y0, z0], [x1, y1, z0], [x1, y1, z1], [x1, y0, z1]], m); // +x
    }

    /// A vertical cylinder (pole) of `sides` facets, with a cap.
    pub fn cylinder(&mut self, center: [f32; 2], radius: f32, z0: f32, z1: f32, sides: usize, m: Material) {
        let at = |k: usize| {
            let a = std::f32::consts::TAU * k as f32 / sides as f32;
            [center[0] + radius * a.cos(), center[1] + radius * a.sin()]
        };
        for k in 0..sides {
            let (p, q) = (at(k), at(k + 1));
            self.quad([[p[0], p[1], z0], [q[0], q[1], z0], [q[0], q[1], z1], [p[0], p[1], z1]], m);
        }
        let id = self.material(m);
        let c = self.mesh.vertices.len() as u32;
        self.mesh.vertices.push([center[0], center[1], z1]);
        for k in 0..sides {
            let (p, q) = (at(k), at(k + 1));
            let b = self.mesh.vertices.len() as u32;
            self.mesh.vertices.push([p[0], p[1], z1]);
            self.mesh.vertices.push([q[0], q[1], z1]);
            self.mesh.triangles.push([c, b, b + 1]);
            self.triangle_material.push(id);
        }
    }

    /// Adds a loaded mesh with its vertex colours (or a noise material without them).
    pub fn mesh(&mut self, mesh: &TriangleMesh, fallback: Material) {
        let id = if mesh.colors.is_some() { u16::MAX } else { self.material(fallback) };
        let had_colors = self.mesh.colors.is_some();
        let _ = had_colors;
        self.mesh.append(mesh);
        self.triangle_material.extend(std::iter::repeat_n(id, mesh.triangles.len()));
    }

    /// Finishes the scene (builds the BVH).
    pub fn build(self, sky: [f32; 3]) -> Result<Scene, crate::SimError> {
        self.mesh.validate().map_err(crate::SimError::Config)?;
        let bvh = Bvh::new(&self.mesh.vertices, &self.mesh.triangles);
        Ok(Scene { mesh: self.mesh, materials: self.materials, triangle_material: self.triangle_material, sky, point_sampled: self.point_sampled, bvh })
    }
}

fn sub(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}

fn cross(a: [f32; 3], b: [f32; 3]) -> [f32; 3] {
    [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]]
}

fn dot(a: [f32; 3], b: [f32; 3]) -> f32 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

impl Scene {
    /// Casts a ray (unit direction) for a camera pixel subtending `pixel_angle` radians and
    /// shades the hit, textures filtered to the pixel's footprint on the surface.
    pub fn cast(&self, origin: [f32; 3], dir: [f32; 3], max_dist: f32, pixel_angle: f32) -> Option<Hit> {
        let hit = self.bvh.cast(origin, dir, max_dist)?;
        let tri = hit.triangle as usize;
        let d = hit.t;
        let point = [origin[0] + dir[0] * d, origin[1] + dir[1] * d, origin[2] + dir[2] * d];
        let t = self.mesh.triangles[tri];
        let [a, b, c] = t.map(|i| self.mesh.vertices[i as usize]);
        let n = cross(sub(b, a), sub(c, a));
        let nn = dot(n, n).sqrt().max(1e-12);
        let normal = n.map(|x| x / nn);
        let m = self.triangle_material[tri];
        let base = if m == u16::MAX {
            // Barycentric interpolation of vertex colours.
            let cols = self.mesh.colors.as_ref().expect("vertex-coloured triangle");
            let area = |p: [f32; 3], q: [f32; 3], r: [f32; 3]| dot(cross(sub(q, p), sub(r, p)), normal);
            let total = area(a, b, c).abs().max(1e-12);
            let (wa, wb) = (area(point, b, c) / total, area(a, point, c) / total);
            let wc = 1.0 - wa - wb;
            let [ca, cb, cc] = t.map(|i| cols[i as usize]);
            [0, 1, 2].map(|k| (wa * ca[k] as f32 + wb * cb[k] as f32 + wc * cc[k] as f32) / 255.0)
        } else {
            // Surface coordinates: the two world axes most parallel to the face.
            let ax = normal.map(f32::abs);
            let (u, v) = if ax[2] >= ax[0] && ax[2] >= ax[1] {
                (point[0], point[1])
            } else if ax[0] >= ax[1] {
                (point[1], point[2])
            } else {
                (point[0], point[2])
            };
            // The footprint grows with distance and with the incidence angle.
            let cos = dot(normal, dir).abs().max(0.05);
            let footprint = if self.point_sampled { 0.0 } else { d * pixel_angle / cos };
            self.materials[m as usize].shade(u, v, footprint)
        };
        // Fixed sun plus sky light: static lighting, so brightness changes come from motion.
        let sun = [0.35f32, -0.45, 0.82];
        let sl = dot(sun, sun).sqrt();
        let lambert = (dot(normal, sun) / sl).abs();
        let k = 0.45 + 0.55 * lambert;
        Some(Hit { distance: d, point, color: base.map(|x| (x * k).clamp(0.0, 1.0)) })
    }
}

/// The `street-v1` scene: a canyon of textured facades along +y, a textured road, parked boxes
/// and poles between 5 and 40 m ahead.
pub fn street(seed: u64) -> SceneBuilder {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = SceneBuilder { point_sampled: true, ..SceneBuilder::default() };
    let s = |rng: &mut ChaCha8Rng| rng.random::<u32>();
    let road = Material { color: [0.55, 0.55, 0.58], pattern: Pattern::Noise { scale: 0.35 }, seed: s(&mut rng) };
    b.quad([[-12.0, -10.0, 0.0], [12.0, -10.0, 0.0], [12.0, 80.0, 0.0], [-12.0, 80.0, 0.0]], road);
    let half_width = rng.random_range(5.5..7.5f32);
    // Facades: blocks of different depth, height and texture on both sides.
    for side in [-1.0f32, 1.0] {
        let mut y = -10.0f32;
        while y < 80.0 {
            let len = rng.random_range(6.0..14.0f32);
            let setback = rng.random_range(0.0..1.5f32);
            let height = rng.random_range(6.0..16.0f32);
            let pattern = match rng.random_range(0..3) {
                0 => Pattern::Bricks { width: rng.random_range(0.4..0.7), height: rng.random_range(0.18..0.3) },
                1 => Pattern::Windows { spacing: rng.random_range(1.8..3.0) },
                _ => Pattern::Noise { scale: rng.random_range(0.3..0.8) },
            };
            let tint = [rng.random_range(0.6..1.0f32), rng.random_range(0.55..0.95), rng.random_range(0.5..0.9)];
            let m = Material { color: tint, pattern, seed: s(&mut rng) };
            let x_face = side * (half_width + setback);
            let x_back = side * (half_width + setback + 4.0);
            let (lo, hi) = if side < 0.0 { ([x_back, y, 0.0], [x_face, y + len, height]) } else { ([x_face, y, 0.0], [x_back, y + len, height]) };
            b.cuboid(lo, hi, m);
            y += len;
        }
    }
    // Parked boxes (cars, crates) near the kerbs, 5..40 m ahead.
    let n_boxes = rng.random_range(5..9);
    for _ in 0..n_boxes {
        let y = rng.random_range(5.0..40.0f32);
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        let x = side * rng.random_range(half_width - 2.6..half_width - 1.0);
        let (w, l, h) = (rng.random_range(1.4..2.0f32), rng.random_range(2.0..4.5f32), rng.random_range(1.0..1.8f32));
        let m = Material {
            color: [rng.random_range(0.2..1.0), rng.random_range(0.2..1.0), rng.random_range(0.2..1.0)],
            pattern: Pattern::Checker { cell: rng.random_range(0.2..0.5) },
            seed: s(&mut rng),
        };
        b.cuboid([x - w / 2.0, y, 0.0], [x + w / 2.0, y + l, h], m);
    }
    // Poles along both kerbs.
    let n_poles = rng.random_range(4..8);
    for _ in 0..n_poles {
        let y = rng.random_range(5.0..40.0f32);
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        let x = side * (half_width - 0.4);
        let m = Material { color: [0.3, 0.3, 0.32], pattern: Pattern::Noise { scale: 0.1 }, seed: s(&mut rng) };
        b.cylinder([x, y], rng.random_range(0.06..0.15), 0.0, rng.random_range(2.5..5.0), 10, m);
    }
    b
}

/// The `orbit-v1` scene: boxes and cylinders on a textured ground around the origin.
pub fn orbit(seed: u64) -> SceneBuilder {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    let mut b = SceneBuilder { point_sampled: true, ..SceneBuilder::default() };
    let ground = Material { color: [0.8, 0.75, 0.7], pattern: Pattern::Checker { cell: rng.random_range(0.25..0.5) }, seed: 1 };
    b.quad([[-20.0, -20.0, 0.0], [20.0, -20.0, 0.0], [20.0, 20.0, 0.0], [-20.0, 20.0, 0.0]], ground);
    let n = rng.random_range(4..7);
    for i in 0..n {
        let a = std::f32::consts::TAU * (i as f32 + rng.random_range(0.0..0.5)) / n as f32;
        let r = rng.random_range(0.0..1.2f32);
        let (x, y) = (r * a.cos(), r * a.sin());
        let m = Material {
            color: [rng.random_range(0.3..1.0), rng.random_range(0.3..1.0), rng.random_range(0.3..1.0)],
            pattern: if i % 2 == 0 { Pattern::Noise { scale: rng.random_range(0.05..0.15) } } else { Pattern::Checker { cell: rng.random_range(0.08..0.2) } },
            seed: rng.random(),
        };
        if rng.random_bool(0.6) {
            let s = rng.random_range(0.25..0.6f32);
            b.cuboid([x - s / 2.0, y - s / 2.0, 0.0], [x + s / 2.0, y + s / 2.0, rng.random_range(0.3..1.2)], m);
        } else {
            b.cylinder([x, y], rng.random_range(0.1..0.3), 0.0, rng.random_range(0.4..1.4), 16, m);
        }
    }
    b
}
