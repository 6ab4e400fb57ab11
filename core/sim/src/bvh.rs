//! Closest-hit ray casting against a triangle soup through a bounding-volume hierarchy.
//!
//! Written here rather than taken from parry3d (which the simulator used first): parry's
//! generic composite-shape ray cast (per-node closures, AABB casts that compute hit normals,
//! dynamic dispatch to the triangle) was two thirds of the simulator's time. This one is
//! specialised for what a renderer asks, the nearest triangle along a ray: a binned-SAH
//! binary tree with small leaves, slab tests on precomputed inverse directions, near child
//! first, and Moller-Trumbore double-sided triangle tests.

/// Triangles per leaf at most.
const LEAF_SIZE: usize = 4;
/// SAH bins per axis.
const BINS: usize = 12;
/// Deepest level of the tree (below the traversal stack's 64 entries).
const MAX_DEPTH: usize = 60;

#[derive(Clone, Copy, Debug)]
struct Aabb {
    lo: [f32; 3],
    hi: [f32; 3],
}

impl Aabb {
    const EMPTY: Aabb = Aabb { lo: [f32::INFINITY; 3], hi: [f32::NEG_INFINITY; 3] };

    fn grow(&mut self, p: [f32; 3]) {
        for k in 0..3 {
            self.lo[k] = self.lo[k].min(p[k]);
            self.hi[k] = self.hi[k].max(p[k]);
        }
    }

    fn merge(&mut self, o: &Aabb) {
        for k in 0..3 {
            self.lo[k] = self.lo[k].min(o.lo[k]);
            self.hi[k] = self.hi[k].max(o.hi[k]);
        }
    }

    fn area(&self) -> f32 {
        let d = [self.hi[0] - self.lo[0], self.hi[1] - self.lo[1], self.hi[2] - self.lo[2]];
        if d[0] < 0.0 {
            return 0.0;
        }
        2.0 * (d[0] * d[1] + d[1] * d[2] + d[2] * d[0])
    }
}

/// A node: an inner node's children are `first` and `first + 1`; a leaf holds `count`
/// triangles of the permuted list from `first`.
#[derive(Clone, Copy, Debug)]
struct Node {
    bounds: Aabb,
    first: u32,
    count: u32,
}

/// The hierarchy over a list of triangles (their corners stored in leaf order).
pub struct Bvh {
    nodes: Vec<Node>,
    /// Corners of every triangle, in leaf order.
    tris: Vec<[[f32; 3]; 3]>,
    /// The caller's index of every triangle, in leaf order.
    ids: Vec<u32>,
}

/// The nearest hit of a ray.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RayHit {
    /// Distance along the ray (in units of the direction's length).
    pub t: f32,
    /// The caller's index of the triangle hit.
    pub triangle: u32,
}

impl Bvh {
    /// Builds the hierarchy over `triangles` (vertex indices into `vertices`).
    pub fn new(vertices: &[[f32; 3]], triangles: &[[u32; 3]]) -> Bvh {
        let tris: Vec<[[f32; 3]; 3]> = triangles.iter().map(|t| t.map(|i| vertices[i as usize])).collect();
        let centroids: Vec<[f32; 3]> = tris.iter().map(|t| [0, 1, 2].map(|k| (t[0][k] + t[1][k] + t[2][k]) / 3.0)).collect();
        let mut order: Vec<u32> = (0..tris.len() as u32).collect();
        let mut nodes = Vec::with_capacity(2 * tris.len().max(1));
        nodes.push(Node { bounds: Aabb::EMPTY, first: 0, count: tris.len() as u32 });
        // (node, depth): nodes at `MAX_DEPTH` become leaves, so the traversal stack (one
        // entry per level at most) cannot overflow.
        let mut stack = vec![(0usize, 0usize)];
        while let Some((ni, depth)) = stack.pop() {
            let (first, count) = (nodes[ni].first as usize, nodes[ni].count as usize);
            let mut bounds = Aabb::EMPTY;
            let mut cbounds = Aabb::EMPTY;
            for &t in &order[first..first + count] {
                for p in tris[t as usize] {
                    bounds.grow(p);
                }
                cbounds.grow(centroids[t as usize]);
            }
            nodes[ni].bounds = bounds;
            if count <= LEAF_SIZE || depth >= MAX_DEPTH {
                continue;
            }
            // Binned SAH over the centroid extent of each axis.
            let mut best: Option<(f32, usize, f32)> = None;
            for axis in 0..3 {
                let (lo, hi) = (cbounds.lo[axis], cbounds.hi[axis]);
                if hi - lo <= 1e-9 {
                    continue;
                }
                let mut bins = [(Aabb::EMPTY, 0usize); BINS];
                let scale = BINS as f32 / (hi - lo);
                for &t in &order[first..first + count] {
                    let b = (((centroids[t as usize][axis] - lo) * scale) as usize).min(BINS - 1);
                    bins[b].1 += 1;
                    for p in tris[t as usize] {
                        bins[b].0.grow(p);
                    }
                }
                let mut right_area = [0f32; BINS];
                let mut right_count = [0usize; BINS];
                let (mut acc, mut n) = (Aabb::EMPTY, 0);
                for b in (1..BINS).rev() {
                    acc.merge(&bins[b].0);
                    n += bins[b].1;
                    right_area[b] = acc.area();
                    right_count[b] = n;
                }
                let (mut acc, mut n) = (Aabb::EMPTY, 0);
                for b in 0..BINS - 1 {
                    acc.merge(&bins[b].0);
                    n += bins[b].1;
                    if n == 0 || right_count[b + 1] == 0 {
                        continue;
                    }
                    let cost = acc.area() * n as f32 + right_area[b + 1] * right_count[b + 1] as f32;
                    if best.is_none_or(|(c, _, _)| cost < c) {
                        best = Some((cost, axis, lo + (b + 1) as f32 / scale));
                    }
                }
            }
            let leaf_cost = bounds.area() * count as f32;
            let split = match best {
                Some((cost, axis, at)) if cost < leaf_cost || count > 4 * LEAF_SIZE => Some((axis, at)),
                _ => None,
            };
            let mid = match split {
                Some((axis, at)) => {
                    let slice = &mut order[first..first + count];
                    let mut i = 0;
                    for j in 0..slice.len() {
                        if centroids[slice[j] as usize][axis] < at {
                            slice.swap(i, j);
                            i += 1;
                        }
                    }
                    i
                }
                None => 0,
            };
            // Degenerate split (all centroids on one side, or no axis to split): halve the list.
            let mid = if split.is_none() && count <= 4 * LEAF_SIZE {
                continue;
            } else if mid == 0 || mid == count {
                count / 2
            } else {
                mid
            };
            let left = nodes.len();
            nodes.push(Node { bounds: Aabb::EMPTY, first: first as u32, count: mid as u32 });
            nodes.push(Node { bounds: Aabb::EMPTY, first: (first + mid) as u32, count: (count - mid) as u32 });
            nodes[ni] = Node { bounds, first: left as u32, count: 0 };
            stack.push((left, depth + 1));
            stack.push((left + 1, depth + 1));
        }
        let tris_sorted = order.iter().map(|&t| tris[t as usize]).collect();
        Bvh { nodes, tris: tris_sorted, ids: order }
    }

    /// The nearest triangle along `origin + t dir`, 0 < t < `max_t` (either side of a triangle).
    pub fn cast(&self, origin: [f32; 3], dir: [f32; 3], max_t: f32) -> Option<RayHit> {
        if self.tris.is_empty() {
            return None;
        }
        // A zero component would give 0 * inf = NaN in the slab test for an origin on a box
        // face; a tiny one gives 0 * 1e30 = 0 there and the right sign elsewhere.
        let inv = dir.map(|d| 1.0 / if d == 0.0 { 1e-30 } else { d });
        let mut best = RayHit { t: max_t, triangle: u32::MAX };
        let mut stack = [0u32; 64];
        let mut sp = 0usize;
        let mut node = 0u32;
        slab(&self.nodes[0].bounds, origin, inv, best.t)?;
        loop {
            let n = &self.nodes[node as usize];
            if n.count > 0 {
                for i in n.first..n.first + n.count {
                    if let Some(t) = intersect(&self.tris[i as usize], origin, dir)
                        && t < best.t
                    {
                        best = RayHit { t, triangle: self.ids[i as usize] };
                    }
                }
            } else {
                let (a, b) = (n.first, n.first + 1);
                let ta = slab(&self.nodes[a as usize].bounds, origin, inv, best.t);
                let tb = slab(&self.nodes[b as usize].bounds, origin, inv, best.t);
                match (ta, tb) {
                    (Some(x), Some(y)) => {
                        let (near, far) = if x <= y { (a, b) } else { (b, a) };
                        // At most one entry per level: MAX_DEPTH < 64.
                        stack[sp] = far;
                        sp += 1;
                        node = near;
                        continue;
                    }
                    (Some(_), None) => {
                        node = a;
                        continue;
                    }
                    (None, Some(_)) => {
                        node = b;
                        continue;
                    }
                    (None, None) => {}
                }
            }
            // Pop the next node whose box the ray still enters before the best hit.
            loop {
                if sp == 0 {
                    return (best.triangle != u32::MAX).then_some(best);
                }
                sp -= 1;
                let cand = stack[sp];
                if slab(&self.nodes[cand as usize].bounds, origin, inv, best.t).is_some() {
                    node = cand;
                    break;
                }
            }
        }
    }
}

/// Entry distance of a ray into a box, if it enters before `max_t`.
#[inline(always)]
fn slab(b: &Aabb, o: [f32; 3], inv: [f32; 3], max_t: f32) -> Option<f32> {
    let mut t0 = 0f32;
    let mut t1 = max_t;
    for k in 0..3 {
        let a = (b.lo[k] - o[k]) * inv[k];
        let c = (b.hi[k] - o[k]) * inv[k];
        t0 = t0.max(a.min(c));
        t1 = t1.min(a.max(c));
    }
    (t0 <= t1).then_some(t0)
}

/// Moller-Trumbore, both sides; `Some(t)` for t > a small epsilon.
#[inline(always)]
fn intersect(tri: &[[f32; 3]; 3], o: [f32; 3], d: [f32; 3]) -> Option<f32> {
    let sub = |a: [f32; 3], b: [f32; 3]| [a[0] - b[0], a[1] - b[1], a[2] - b[2]];
    let cross = |a: [f32; 3], b: [f32; 3]| [a[1] * b[2] - a[2] * b[1], a[2] * b[0] - a[0] * b[2], a[0] * b[1] - a[1] * b[0]];
    let dot = |a: [f32; 3], b: [f32; 3]| a[0] * b[0] + a[1] * b[1] + a[2] * b[2];
    let e1 = sub(tri[1], tri[0]);
    let e2 = sub(tri[2], tri[0]);
    let p = cross(d, e2);
    let det = dot(e1, p);
    if det.abs() < 1e-12 {
        return None;
    }
    let inv = 1.0 / det;
    let s = sub(o, tri[0]);
    let u = dot(s, p) * inv;
    if !(0.0..=1.0).contains(&u) {
        return None;
    }
    let q = cross(s, e1);
    let v = dot(d, q) * inv;
    if v < 0.0 || u + v > 1.0 {
        return None;
    }
    let t = dot(e2, q) * inv;
    (t > 1e-6).then_some(t)
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::{Rng, SeedableRng};

    /// Brute force over every triangle.
    fn nearest(vertices: &[[f32; 3]], triangles: &[[u32; 3]], o: [f32; 3], d: [f32; 3]) -> Option<(f32, u32)> {
        let mut best: Option<(f32, u32)> = None;
        for (i, t) in triangles.iter().enumerate() {
            if let Some(h) = intersect(&t.map(|k| vertices[k as usize]), o, d)
                && best.is_none_or(|(b, _)| h < b)
            {
                best = Some((h, i as u32));
            }
        }
        best
    }

    #[test]
    fn the_tree_finds_what_brute_force_finds() {
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
        let mut vertices = Vec::new();
        let mut triangles = Vec::new();
        for i in 0..3000u32 {
            let c = [rng.random_range(-10.0..10.0f32), rng.random_range(-10.0..10.0f32), rng.random_range(-10.0..10.0f32)];
            for _ in 0..3 {
                vertices.push([c[0] + rng.random_range(-1.0..1.0f32), c[1] + rng.random_range(-1.0..1.0f32), c[2] + rng.random_range(-1.0..1.0f32)]);
            }
            triangles.push([3 * i, 3 * i + 1, 3 * i + 2]);
        }
        // Plus a large axis-aligned quad and rays along the axes (zero direction components).
        let base = vertices.len() as u32;
        vertices.extend([[-20.0, -20.0, 12.0], [20.0, -20.0, 12.0], [20.0, 20.0, 12.0], [-20.0, 20.0, 12.0]]);
        triangles.extend([[base, base + 1, base + 2], [base, base + 2, base + 3]]);
        let bvh = Bvh::new(&vertices, &triangles);
        let mut hits = 0;
        for k in 0..4000 {
            let o = [rng.random_range(-12.0..12.0f32), rng.random_range(-12.0..12.0f32), rng.random_range(-12.0..12.0f32)];
            let d = if k % 10 == 0 {
                [0.0, 0.0, 1.0]
            } else {
                let d = [rng.random_range(-1.0..1.0f32), rng.random_range(-1.0..1.0f32), rng.random_range(-1.0..1.0f32)];
                let n = (d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt();
                d.map(|x| x / n)
            };
            let want = nearest(&vertices, &triangles, o, d);
            let got = bvh.cast(o, d, 1e4).map(|h| (h.t, h.triangle));
            assert_eq!(got.map(|g| g.1), want.map(|w| w.1), "ray {k} from {o:?} along {d:?}");
            if let (Some(g), Some(w)) = (got, want) {
                assert_eq!(g.0, w.0);
                hits += 1;
            }
        }
        assert!(hits > 2000, "{hits} hits");
        assert!(Bvh::new(&[], &[]).cast([0.0; 3], [0.0, 0.0, 1.0], 1.0).is_none());
    }
}
