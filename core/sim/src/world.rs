//! The procedural scene families (`street`, `orbit`, `room`, `clutter`) and `random`: every
//! size, count, texture and the camera's motion drawn from the seed, so that depth cannot be
//! predicted from pixel position alone (a per-pixel prior from one seed fails on another).
//!
//! A family first lays out its fixed structure and the free space the camera may use (a
//! [`Stage`]); the motion is generated inside it; then the loose objects (cars, poles,
//! furniture, clutter) are placed where they stay clear of the camera's actual path.

use nalgebra::{Point3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::motion::{self, Motion, Stage};
use super::scene::{Material, Pattern, SceneBuilder};
use super::trajectory::CameraPath;

/// A procedural scene family.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Family {
    /// A street canyon: facades of random width, height and setback, gaps and side streets,
    /// parked objects, poles and trees.
    Street,
    /// Objects on a ground plane with a ring of far objects, seen from around.
    Orbit,
    /// Indoors: walls, floor and ceiling 3-12 m apart, furniture-like boxes and cylinders.
    Room,
    /// 30-200 random primitives at 0.5-30 m before a textured backdrop, on a ground plane.
    Clutter,
}

impl Family {
    /// Every family.
    pub const ALL: [Family; 4] = [Family::Street, Family::Orbit, Family::Room, Family::Clutter];

    /// The motion a family uses unless told otherwise.
    pub fn default_motion(self) -> Motion {
        match self {
            Family::Street => Motion::Forward,
            Family::Orbit => Motion::Orbit,
            Family::Room => Motion::Handheld,
            Family::Clutter => Motion::Sideways,
        }
    }

    /// The motions `--motion random` (and `--scene random`) draw from for this family.
    pub fn random_motions(self) -> &'static [Motion] {
        match self {
            Family::Street => &[Motion::Forward, Motion::Sideways, Motion::Turning, Motion::Handheld],
            Family::Orbit => &[Motion::Orbit, Motion::Handheld, Motion::Sideways],
            Family::Room => &[Motion::Handheld, Motion::Turning, Motion::Sideways, Motion::Forward, Motion::Orbit],
            Family::Clutter => &[Motion::Sideways, Motion::Forward, Motion::Turning, Motion::Handheld, Motion::Orbit],
        }
    }

    /// The `--scene` name.
    pub fn name(self) -> &'static str {
        match self {
            Family::Street => "street",
            Family::Orbit => "orbit",
            Family::Room => "room",
            Family::Clutter => "clutter",
        }
    }
}

/// The family `--scene random` uses for a seed.
pub fn random_family(seed: u64) -> Family {
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6661_6d69_6c79);
    Family::ALL[rng.random_range(0..Family::ALL.len())]
}

/// The concrete motion for a family, a requested motion (`None` = the family's default) and a seed.
pub fn resolve_motion(family: Family, requested: Option<Motion>, seed: u64) -> Motion {
    match requested {
        Some(Motion::Random) => {
            let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d6f_7665);
            let m = family.random_motions();
            m[rng.random_range(0..m.len())]
        }
        Some(m) => m,
        None => family.default_motion(),
    }
}

/// A random material: a pattern of a random kind, a random tint, and no detail finer than
/// `feature` metres. The renderer point-samples textures, so detail below a few pixels
/// aliases: every pixel then flickers at every step, the step control renders at its floor
/// and the events are noise. Families pass about 4 pixels' footprint at their typical depth.
fn random_material(rng: &mut ChaCha8Rng, feature: f32) -> Material {
    let f = feature;
    let pattern = match rng.random_range(0..5) {
        0 => Pattern::Bricks { width: rng.random_range(3.0..8.0) * f, height: rng.random_range(1.2..3.0) * f },
        1 => Pattern::Windows { spacing: rng.random_range(8.0..20.0) * f },
        2 => Pattern::Checker { cell: rng.random_range(1.0..5.0) * f },
        // Noise's finer octave is 0.31 of its scale.
        _ => Pattern::Noise { scale: rng.random_range(3.3..10.0) * f },
    };
    let base = rng.random_range(0.35..1.0f32);
    let tint = [base * rng.random_range(0.6..1.0f32), base * rng.random_range(0.6..1.0), base * rng.random_range(0.6..1.0)];
    Material { color: tint, pattern, seed: rng.random() }
}

/// Loose objects are placed only where they keep this far from every camera centre.
struct Clearance {
    centres: Vec<Point3<f64>>,
    distance: f64,
}

impl Clearance {
    /// True when the axis-aligned box [lo, hi] stays `distance` from the whole path.
    fn clear(&self, lo: [f32; 3], hi: [f32; 3]) -> bool {
        self.centres.iter().all(|c| {
            let d2: f64 = (0..3)
                .map(|k| {
                    let v = c[k];
                    let e = if v < lo[k] as f64 {
                        lo[k] as f64 - v
                    } else if v > hi[k] as f64 {
                        v - hi[k] as f64
                    } else {
                        0.0
                    };
                    e * e
                })
                .sum();
            d2 >= self.distance * self.distance
        })
    }
}

/// A box of `half` extents at `centre`, rotated about z by `yaw` and tilted by `tilt` about x:
/// added when it keeps clear of the path. Returns whether it was added.
fn place_box(b: &mut SceneBuilder, clear: &Clearance, centre: [f32; 3], half: [f32; 3], yaw: f32, tilt: f32, m: Material) -> bool {
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw) * UnitQuaternion::from_axis_angle(&Vector3::x_axis(), tilt);
    let corners: Vec<[f32; 3]> = (0..8)
        .map(|i| {
            let v = Vector3::new(
                if i & 1 == 0 { -half[0] } else { half[0] },
                if i & 2 == 0 { -half[1] } else { half[1] },
                if i & 4 == 0 { -half[2] } else { half[2] },
            );
            let p = rot * v;
            [centre[0] + p.x, centre[1] + p.y, centre[2] + p.z]
        })
        .collect();
    let lo = [0, 1, 2].map(|k| corners.iter().map(|c| c[k]).fold(f32::MAX, f32::min));
    let hi = [0, 1, 2].map(|k| corners.iter().map(|c| c[k]).fold(f32::MIN, f32::max));
    if !clear.clear(lo, hi) {
        return false;
    }
    let c = |i: usize| corners[i];
    // Faces counter-clockwise seen from outside (corner bits: x 1, y 2, z 4).
    for face in [[0, 2, 3, 1], [4, 5, 7, 6], [0, 1, 5, 4], [2, 6, 7, 3], [0, 4, 6, 2], [1, 3, 7, 5]] {
        b.quad(face.map(c), m);
    }
    true
}

/// A vertical cylinder, added when it keeps clear of the path.
fn place_cylinder(b: &mut SceneBuilder, clear: &Clearance, centre: [f32; 2], radius: f32, z0: f32, z1: f32, m: Material) -> bool {
    if !clear.clear([centre[0] - radius, centre[1] - radius, z0], [centre[0] + radius, centre[1] + radius, z1]) {
        return false;
    }
    b.cylinder(centre, radius, z0, z1, 12, m);
    true
}

/// A procedural scene and its camera path.
pub struct World {
    /// The scene, ready to build.
    pub builder: SceneBuilder,
    /// The camera path.
    pub path: CameraPath,
}

/// Lays out a family for a seed, with the given motion or an explicit trajectory.
pub fn build(family: Family, seed: u64, duration: f64, motion: Option<Motion>, trajectory: Option<CameraPath>) -> World {
    let mut rng = ChaCha8Rng::seed_from_u64(seed.wrapping_mul(0x9e37_79b9_7f4a_7c15) ^ family as u64);
    let mut b = SceneBuilder::default();
    let stage = match family {
        Family::Street => street_structure(&mut b, &mut rng),
        Family::Orbit => orbit_structure(&mut b, &mut rng),
        Family::Room => room_structure(&mut b, &mut rng),
        Family::Clutter => clutter_structure(&mut b, &mut rng),
    };
    let path = trajectory.unwrap_or_else(|| motion::generate(resolve_motion(family, motion, seed), &stage.stage, duration, seed));
    let clear = Clearance { centres: motion::centres(&path, duration), distance: stage.clearance };
    match family {
        Family::Street => street_objects(&mut b, &mut rng, &stage, &clear),
        Family::Orbit => orbit_objects(&mut b, &mut rng, &stage, &clear),
        Family::Room => room_objects(&mut b, &mut rng, &stage, &clear),
        Family::Clutter => clutter_objects(&mut b, &mut rng, &stage, &clear),
    }
    World { builder: b, path }
}

/// What a family's fixed structure leaves for the objects and the camera.
struct Layout {
    stage: Stage,
    /// How far loose objects keep from the camera path.
    clearance: f64,
    /// Family-specific sizes: the street's half width, the room's inner box, ...
    extent: [f32; 4],
}

fn street_structure(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> Layout {
    let half_width = rng.random_range(3.5..10.0f32);
    let (y0, y1) = (-20.0f32, 160.0f32);
    let road = Material { color: [0.55, 0.55, 0.58], pattern: Pattern::Noise { scale: rng.random_range(0.3..0.8) }, seed: rng.random() };
    b.quad([[-60.0, y0, 0.0], [60.0, y0, 0.0], [60.0, y1, 0.0], [-60.0, y1, 0.0]], road);
    for side in [-1.0f32, 1.0] {
        let mut y = y0;
        while y < y1 {
            let roll = rng.random_range(0.0..1.0f32);
            if roll < 0.12 {
                // A gap between buildings: the next row, further back, shows through.
                let len = rng.random_range(3.0..10.0f32);
                let back = side * (half_width + rng.random_range(8.0..20.0));
                let m = random_material(rng, 0.3);
                let h = rng.random_range(4.0..25.0);
                let (lo, hi) = if side < 0.0 { ([back - 6.0, y, 0.0], [back, y + len, h]) } else { ([back, y, 0.0], [back + 6.0, y + len, h]) };
                b.cuboid(lo, hi, m);
                y += len;
                continue;
            }
            if roll < 0.2 {
                // A side street: a gap of a road's width, closed 25-60 m away.
                let len = rng.random_range(8.0..14.0f32);
                let far = side * (half_width + rng.random_range(25.0..60.0));
                let m = random_material(rng, 0.5);
                let h = rng.random_range(6.0..30.0);
                let (lo, hi) =
                    if side < 0.0 { ([far - 8.0, y - 4.0, 0.0], [far, y + len + 4.0, h]) } else { ([far, y - 4.0, 0.0], [far + 8.0, y + len + 4.0, h]) };
                b.cuboid(lo, hi, m);
                y += len;
                continue;
            }
            let len = rng.random_range(4.0..20.0f32);
            let setback = rng.random_range(0.0..3.0f32);
            let height = rng.random_range(3.0..30.0f32);
            let m = random_material(rng, 0.1);
            let x_face = side * (half_width + setback);
            let x_back = side * (half_width + setback + rng.random_range(4.0..10.0));
            let (lo, hi) = if side < 0.0 { ([x_back, y, 0.0], [x_face, y + len, height]) } else { ([x_face, y, 0.0], [x_back, y + len, height]) };
            b.cuboid(lo, hi, m);
            y += len;
        }
    }
    // Sometimes the street ends in a building, sometimes in open sky.
    let mut free_end = 120.0f64;
    if rng.random_bool(0.6) {
        let yb = rng.random_range(40.0..150.0f32);
        free_end = free_end.min(yb as f64 - 3.0);
        let m = random_material(rng, 0.1 + yb / 100.0);
        b.cuboid([-half_width - 2.0, yb, 0.0], [half_width + 2.0, yb + 8.0, rng.random_range(5.0..30.0)], m);
    }
    let lane = (half_width - 2.5).max(0.6) as f64;
    let z = rng.random_range(1.1..2.2);
    Layout {
        stage: Stage {
            start: Point3::new(rng.random_range(-0.5 * lane..0.5 * lane), 0.0, z),
            heading: std::f64::consts::FRAC_PI_2 + rng.random_range(-0.05..0.05),
            free_lo: Point3::new(-lane, -10.0, 0.8),
            free_hi: Point3::new(lane, free_end, 2.6),
            speed: rng.random_range(2.0..7.0),
            orbit_target: Point3::new(0.0, 8.0, 1.0),
            orbit_radius: lane.min(4.0),
        },
        clearance: 1.0,
        extent: [half_width, 0.0, 0.0, 0.0],
    }
}

fn street_objects(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, l: &Layout, clear: &Clearance) {
    let half_width = l.extent[0];
    for _ in 0..rng.random_range(0..16) {
        let y = rng.random_range(-5.0..80.0f32);
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        let (w, len, h) = (rng.random_range(1.4..2.1f32), rng.random_range(2.0..5.0f32), rng.random_range(0.9..2.2f32));
        let x = side * rng.random_range((half_width - 3.0).max(0.8)..(half_width - 0.9).max(1.0));
        let m = random_material(rng, 0.06);
        place_box(b, clear, [x, y + len / 2.0, h / 2.0], [w / 2.0, len / 2.0, h / 2.0], rng.random_range(-0.15..0.15), 0.0, m);
    }
    for _ in 0..rng.random_range(0..14) {
        let y = rng.random_range(-5.0..80.0f32);
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        let x = side * (half_width - rng.random_range(0.2..0.8));
        let m = Material { color: [0.3, 0.3, 0.32], pattern: Pattern::Noise { scale: 0.1 }, seed: rng.random() };
        place_cylinder(b, clear, [x, y], rng.random_range(0.06..0.2), 0.0, rng.random_range(2.5..7.0), m);
    }
    // Trees: a trunk and a box crown.
    for _ in 0..rng.random_range(0..8) {
        let y = rng.random_range(0.0..80.0f32);
        let side = if rng.random_bool(0.5) { -1.0 } else { 1.0 };
        let x = side * (half_width - rng.random_range(0.3..1.0));
        let trunk = Material { color: [0.35, 0.25, 0.18], pattern: Pattern::Noise { scale: 0.08 }, seed: rng.random() };
        let top = rng.random_range(2.0..3.5f32);
        if place_cylinder(b, clear, [x, y], rng.random_range(0.12..0.25), 0.0, top, trunk) {
            let crown = Material { color: [0.25, 0.45, 0.2], pattern: Pattern::Noise { scale: rng.random_range(0.1..0.3) }, seed: rng.random() };
            let r = rng.random_range(0.8..1.8f32);
            place_box(b, clear, [x, y, top + r * 0.8], [r, r, r * 0.8], rng.random_range(0.0..1.5), 0.0, crown);
        }
    }
}

fn orbit_structure(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> Layout {
    let ground = random_material(rng, 0.25);
    b.quad([[-40.0, -40.0, 0.0], [40.0, -40.0, 0.0], [40.0, 40.0, 0.0], [-40.0, 40.0, 0.0]], ground);
    let radius = rng.random_range(2.5..5.5);
    let height = rng.random_range(0.8..2.6);
    Layout {
        stage: Stage {
            start: Point3::new(radius, 0.0, height),
            heading: std::f64::consts::FRAC_PI_2,
            free_lo: Point3::new(-radius - 1.0, -radius - 1.0, 0.6),
            free_hi: Point3::new(radius + 1.0, radius + 1.0, 3.0),
            speed: std::f64::consts::TAU * radius / rng.random_range(9.0..16.0),
            orbit_target: Point3::new(rng.random_range(-0.3..0.3), rng.random_range(-0.3..0.3), rng.random_range(0.2..0.8)),
            orbit_radius: radius,
        },
        clearance: 0.7,
        extent: [radius as f32, 0.0, 0.0, 0.0],
    }
}

fn orbit_objects(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, l: &Layout, clear: &Clearance) {
    let inner = (l.extent[0] - 1.0).max(0.8);
    for i in 0..rng.random_range(3..13) {
        let a = rng.random_range(0.0..std::f32::consts::TAU);
        let r = rng.random_range(0.0..inner);
        let (x, y) = (r * a.cos(), r * a.sin());
        let m = random_material(rng, 0.06);
        if i % 3 == 2 {
            place_cylinder(b, clear, [x, y], rng.random_range(0.08..0.4), 0.0, rng.random_range(0.3..2.0), m);
        } else {
            let s = [rng.random_range(0.1..0.6f32), rng.random_range(0.1..0.6f32), rng.random_range(0.15..1.0f32)];
            place_box(b, clear, [x, y, s[2]], s, rng.random_range(0.0..1.6), 0.0, m);
        }
    }
    // A ring of far objects: the background is at a different distance for every seed.
    for _ in 0..rng.random_range(4..20) {
        let a = rng.random_range(0.0..std::f32::consts::TAU);
        let r = rng.random_range(l.extent[0] + 2.0..l.extent[0] + 18.0);
        let m = random_material(rng, 0.02 * (r + l.extent[0]));
        let s = [rng.random_range(0.5..3.0f32), rng.random_range(0.5..3.0f32), rng.random_range(0.5..5.0f32)];
        place_box(b, clear, [r * a.cos(), r * a.sin(), s[2]], s, rng.random_range(0.0..1.6), 0.0, m);
    }
}

fn room_structure(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> Layout {
    let (w, len, h) = (rng.random_range(3.0..12.0f32), rng.random_range(3.0..12.0f32), rng.random_range(2.4..4.0f32));
    let (x0, x1, y0, y1) = (-w / 2.0, w / 2.0, 0.0f32, len);
    // Faces counter-clockwise seen from inside.
    b.quad([[x0, y0, 0.0], [x1, y0, 0.0], [x1, y1, 0.0], [x0, y1, 0.0]], random_material(rng, 0.12)); // floor
    b.quad([[x0, y0, h], [x0, y1, h], [x1, y1, h], [x1, y0, h]], random_material(rng, 0.12)); // ceiling
    b.quad([[x0, y0, 0.0], [x0, y0, h], [x1, y0, h], [x1, y0, 0.0]], random_material(rng, 0.12)); // y0 wall
    b.quad([[x0, y1, 0.0], [x1, y1, 0.0], [x1, y1, h], [x0, y1, h]], random_material(rng, 0.12)); // y1 wall
    b.quad([[x0, y0, 0.0], [x0, y1, 0.0], [x0, y1, h], [x0, y0, h]], random_material(rng, 0.12)); // x0 wall
    b.quad([[x1, y0, 0.0], [x1, y0, h], [x1, y1, h], [x1, y1, 0.0]], random_material(rng, 0.12)); // x1 wall
    // Pictures, doors and windows: flat panels a little in front of the walls.
    for _ in 0..rng.random_range(0..6) {
        let m = random_material(rng, 0.08);
        let (pw, ph) = (rng.random_range(0.4..1.6f32), rng.random_range(0.4..2.0f32));
        let z = rng.random_range(0.0..(h - ph).max(0.01));
        match rng.random_range(0..4) {
            0 => {
                let x = rng.random_range(x0..(x1 - pw).max(x0 + 0.01));
                let y = y1 - 0.02;
                b.quad([[x, y, z], [x + pw, y, z], [x + pw, y, z + ph], [x, y, z + ph]], m);
            }
            1 => {
                let x = rng.random_range(x0..(x1 - pw).max(x0 + 0.01));
                let y = y0 + 0.02;
                b.quad([[x, y, z], [x, y, z + ph], [x + pw, y, z + ph], [x + pw, y, z]], m);
            }
            2 => {
                let y = rng.random_range(y0..(y1 - pw).max(y0 + 0.01));
                let x = x0 + 0.02;
                b.quad([[x, y, z], [x, y + pw, z], [x, y + pw, z + ph], [x, y, z + ph]], m);
            }
            _ => {
                let y = rng.random_range(y0..(y1 - pw).max(y0 + 0.01));
                let x = x1 - 0.02;
                b.quad([[x, y, z], [x, y, z + ph], [x, y + pw, z + ph], [x, y + pw, z]], m);
            }
        }
    }
    let margin = 0.6f64;
    let (fx0, fx1) = (x0 as f64 + margin, (x1 as f64 - margin).max(x0 as f64 + margin + 0.01));
    let (fy0, fy1) = (y0 as f64 + margin, (y1 as f64 - margin).max(y0 as f64 + margin + 0.01));
    let z = rng.random_range(1.0..1.8f64).min(h as f64 - 0.4);
    let start = Point3::new(rng.random_range(fx0..fx1), fy0 + rng.random_range(0.0..(fy1 - fy0) * 0.3), z);
    Layout {
        stage: Stage {
            start,
            heading: std::f64::consts::FRAC_PI_2 + rng.random_range(-0.5..0.5),
            free_lo: Point3::new(fx0, fy0, 0.7),
            free_hi: Point3::new(fx1, fy1, (h as f64 - 0.4).max(0.8)),
            speed: rng.random_range(0.5..1.5),
            orbit_target: Point3::new(0.0, len as f64 / 2.0, 0.8),
            orbit_radius: ((w.min(len) as f64) / 2.0 - margin).max(0.5),
        },
        clearance: 0.5,
        extent: [x0, x1, y1, h],
    }
}

fn room_objects(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, l: &Layout, clear: &Clearance) {
    let [x0, x1, y1, h] = l.extent;
    for _ in 0..rng.random_range(3..16) {
        let m = random_material(rng, 0.06);
        let (x, y) = (rng.random_range(x0 + 0.2..x1 - 0.2), rng.random_range(0.2..y1 - 0.2));
        match rng.random_range(0..4) {
            // Tables / beds / sofas: wide and low.
            0 => {
                let s = [rng.random_range(0.3..1.2f32), rng.random_range(0.3..1.0f32), rng.random_range(0.2..0.5f32)];
                place_box(b, clear, [x, y, s[2]], s, rng.random_range(0.0..1.6), 0.0, m);
            }
            // Shelves / wardrobes: tall and thin.
            1 => {
                let s = [rng.random_range(0.2..0.8f32), rng.random_range(0.15..0.4f32), rng.random_range(0.6..(h / 2.0 - 0.05).max(0.61))];
                place_box(b, clear, [x, y, s[2]], s, rng.random_range(0.0..1.6), 0.0, m);
            }
            // Lamps, bins, columns.
            2 => {
                place_cylinder(b, clear, [x, y], rng.random_range(0.08..0.45), 0.0, rng.random_range(0.3..h), m);
            }
            // A box on something, off the floor.
            _ => {
                let s = [rng.random_range(0.1..0.4f32), rng.random_range(0.1..0.4f32), rng.random_range(0.1..0.3f32)];
                place_box(b, clear, [x, y, rng.random_range(0.5..1.6)], s, rng.random_range(0.0..1.6), 0.0, m);
            }
        }
    }
}

fn clutter_structure(b: &mut SceneBuilder, rng: &mut ChaCha8Rng) -> Layout {
    let ground = random_material(rng, 0.3);
    b.quad([[-80.0, -20.0, 0.0], [80.0, -20.0, 0.0], [80.0, 80.0, 0.0], [-80.0, 80.0, 0.0]], ground);
    // The backdrop: a textured wall across the view, 20-40 m ahead, sometimes with a second,
    // nearer one to one side.
    let back = rng.random_range(20.0..40.0f32);
    let hb = rng.random_range(8.0..30.0f32);
    b.quad([[-80.0, back, 0.0], [80.0, back, 0.0], [80.0, back, hb], [-80.0, back, hb]], random_material(rng, 0.02 * back));
    if rng.random_bool(0.5) {
        let x = rng.random_range(-30.0..30.0f32);
        let y = rng.random_range(10.0..back - 2.0);
        b.quad([[x - 10.0, y, 0.0], [x + 10.0, y, 0.0], [x + 10.0, y, hb * 0.6], [x - 10.0, y, hb * 0.6]], random_material(rng, 0.02 * y));
    }
    let z = rng.random_range(0.6..2.0);
    Layout {
        stage: Stage {
            start: Point3::new(0.0, 0.0, z),
            heading: std::f64::consts::FRAC_PI_2 + rng.random_range(-0.3..0.3),
            free_lo: Point3::new(-4.0, -2.0, 0.4),
            free_hi: Point3::new(4.0, 6.0, 2.4),
            speed: rng.random_range(0.6..2.0),
            orbit_target: Point3::new(0.0, 4.0, 0.5),
            orbit_radius: rng.random_range(1.5..3.5),
        },
        clearance: 0.45,
        extent: [back, 0.0, 0.0, 0.0],
    }
}

fn clutter_objects(b: &mut SceneBuilder, rng: &mut ChaCha8Rng, l: &Layout, clear: &Clearance) {
    let back = l.extent[0];
    let start = l.stage.start;
    let n = rng.random_range(30..201);
    for _ in 0..n {
        // Depth from the start drawn log-uniformly in 0.5-30 m (as many near as far), in a
        // wide cone around the initial heading.
        let depth = (rng.random_range(0.5f32.ln()..30f32.ln())).exp().min(back - 0.5);
        let a = l.stage.heading as f32 + rng.random_range(-1.0..1.0f32);
        let (x, y) = (start.x as f32 + depth * a.cos(), start.y as f32 + depth * a.sin());
        let size = rng.random_range(0.04..0.2f32) * depth.max(1.0);
        let m = random_material(rng, (depth / 50.0).max(0.02));
        let z = if rng.random_bool(0.5) { size } else { rng.random_range(0.0..(3.0 + depth * 0.2)) + size * 0.5 };
        match rng.random_range(0..3) {
            0 => {
                place_cylinder(b, clear, [x, y], size * 0.5, (z - size).max(0.0), z + size, m);
            }
            _ => {
                let s = [size * rng.random_range(0.3..1.0), size * rng.random_range(0.3..1.0), size * rng.random_range(0.3..1.0)];
                place_box(b, clear, [x, y, z], s, rng.random_range(0.0..3.2), rng.random_range(-0.6..0.6), m);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn layouts_differ_by_seed_and_repeat_for_a_seed() {
        for family in Family::ALL {
            let tris = |seed| build(family, seed, 1.0, None, None).builder.build([0.5; 3]).unwrap().mesh.triangles.len();
            assert_eq!(tris(3), tris(3));
            let counts: std::collections::BTreeSet<usize> = (0..6).map(tris).collect();
            assert!(counts.len() >= 3, "{family:?}: triangle counts {counts:?} barely vary with the seed");
        }
    }

    #[test]
    fn objects_keep_clear_of_the_camera_path() {
        for family in Family::ALL {
            for seed in 0..4 {
                let w = build(family, seed, 2.0, Some(Motion::Random), None);
                let scene = w.builder.build([0.5; 3]).unwrap();
                let mesh = &scene.mesh;
                let verts: Vec<parry3d::math::Vector> = mesh.vertices.iter().map(|v| parry3d::math::Vector::new(v[0], v[1], v[2])).collect();
                let tri = parry3d::shape::TriMesh::new(verts, mesh.triangles.clone()).unwrap();
                use parry3d::query::PointQuery;
                for c in motion::centres(&w.path, 2.0) {
                    let d = tri.distance_to_local_point(parry3d::math::Vector::new(c.x as f32, c.y as f32, c.z as f32), true);
                    assert!(d > 0.2, "{family:?} seed {seed}: the camera passes {d} m from a surface at {c:?}");
                }
            }
        }
    }
}
