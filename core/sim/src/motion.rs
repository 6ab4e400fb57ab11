//! Seeded camera motions for the procedural scenes: smooth 6-DoF paths whose speed varies
//! along the way, with yaw turns, look-arounds and stops, kept inside the free space a scene
//! gives. Paths are sampled densely once and then interpolated (`CameraPath::Samples`), so a
//! motion is as cheap to evaluate as a TUM file.

use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::trajectory::CameraPath;

/// How the camera moves (`simulate --motion`).
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum Motion {
    /// Travel along the view direction (a car, a walking person), gentle wander.
    Forward,
    /// Travel at right angles to the view direction (a camera looking out of a side window).
    Sideways,
    /// Travel while the view yaws in turns of 20-70 deg/s (looking around, cornering).
    Turning,
    /// Slow hand-held walk: random direction changes, larger rotations, stops.
    Handheld,
    /// A circle around a look-at point.
    Orbit,
    /// One of the above, drawn from the seed.
    Random,
}

impl Motion {
    /// Every motion a path can have (not `Random`).
    pub const CONCRETE: [Motion; 5] = [Motion::Forward, Motion::Sideways, Motion::Turning, Motion::Handheld, Motion::Orbit];

    /// The name `--motion` takes.
    pub fn name(self) -> &'static str {
        match self {
            Motion::Forward => "forward",
            Motion::Sideways => "sideways",
            Motion::Turning => "turning",
            Motion::Handheld => "handheld",
            Motion::Orbit => "orbit",
            Motion::Random => "random",
        }
    }

    /// Parses a `--motion` value.
    pub fn parse(s: &str) -> Option<Motion> {
        Self::CONCRETE.into_iter().chain([Motion::Random]).find(|m| m.name() == s)
    }
}

/// The room a scene leaves for the camera: where it starts, which way it faces, the box its
/// centre must stay in and how fast things move at this scale.
#[derive(Clone, Copy, Debug)]
pub struct Stage {
    /// Start position (world, z up).
    pub start: Point3<f64>,
    /// Initial heading: yaw of the direction of travel, radians from +x towards +y.
    pub heading: f64,
    /// Lower corner of the free space for the camera centre.
    pub free_lo: Point3<f64>,
    /// Upper corner of the free space for the camera centre.
    pub free_hi: Point3<f64>,
    /// Typical speed (m/s).
    pub speed: f64,
    /// Look-at point of orbits.
    pub orbit_target: Point3<f64>,
    /// Orbit radius (m).
    pub orbit_radius: f64,
}

/// Sum of three sines with seeded frequencies (0.1-`max_hz`) and phases: smooth noise in
/// about [-1, 1].
#[derive(Clone, Copy, Debug)]
struct Wave {
    freq: [f64; 3],
    phase: [f64; 3],
}

impl Wave {
    fn new(rng: &mut ChaCha8Rng, max_hz: f64) -> Wave {
        let mut freq = [0.0; 3];
        let mut phase = [0.0; 3];
        for k in 0..3 {
            freq[k] = rng.random_range(0.1..max_hz.max(0.11)) * (1.0 + k as f64 * 0.7);
            phase[k] = rng.random_range(0.0..std::f64::consts::TAU);
        }
        Wave { freq, phase }
    }

    fn at(&self, t: f64) -> f64 {
        (0..3).map(|k| (std::f64::consts::TAU * self.freq[k] * t + self.phase[k]).sin() / (k + 1) as f64).sum::<f64>() / 1.83
    }
}

/// A smooth dip of a speed profile to 0 (a stop): 1 outside [t0, t0 + len], 0 in its middle
/// third, raised-cosine ramps between.
fn stop_factor(t: f64, t0: f64, len: f64) -> f64 {
    if len <= 0.0 || t <= t0 || t >= t0 + len {
        return 1.0;
    }
    let ramp = len / 3.0;
    let x = t - t0;
    // f: how far into the stop, 0 at the ramps' outer ends, 1 in the middle third.
    let f = if x < ramp {
        x / ramp
    } else if x > 2.0 * ramp {
        (len - x) / ramp
    } else {
        1.0
    };
    0.5 + 0.5 * (std::f64::consts::PI * f).cos()
}

/// World-from-camera rotation for a camera whose optical axis has `yaw` (radians from +x
/// towards +y) and `pitch` (up positive), rolled by `roll` about the axis; OpenCV camera axes.
fn camera_rotation(yaw: f64, pitch: f64, roll: f64) -> UnitQuaternion<f64> {
    let z = Vector3::new(yaw.cos() * pitch.cos(), yaw.sin() * pitch.cos(), pitch.sin());
    let x = Vector3::new(yaw.sin(), -yaw.cos(), 0.0); // right of the view, horizontal
    let y = z.cross(&x);
    let base = UnitQuaternion::from_rotation_matrix(&nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_columns(&[x, y, z])));
    base * UnitQuaternion::from_axis_angle(&Vector3::z_axis(), roll)
}

/// Samples every 5 ms.
const SAMPLE_DT: f64 = 0.005;

/// Builds a path of `motion` (not `Random`: resolve it first) in `stage`, `duration` seconds
/// long, deterministic from `seed`.
pub fn generate(motion: Motion, stage: &Stage, duration: f64, seed: u64) -> CameraPath {
    let duration = if duration.is_finite() { duration.clamp(0.0, 3600.0) } else { 0.0 };
    let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x6d6f_7469_6f6e);
    let wave = |rng: &mut ChaCha8Rng, hz: f64| Wave::new(rng, hz);
    let speed_wave = wave(&mut rng, 0.6);
    let yaw_wave = wave(&mut rng, 0.5);
    let pitch_wave = wave(&mut rng, 0.7);
    let roll_wave = wave(&mut rng, 0.7);
    let height_wave = wave(&mut rng, 0.4);
    // Speeds vary along the path (x0.35 .. x1.65) and about half the paths stop once.
    let speed = stage.speed * rng.random_range(0.7..1.3);
    let stop = if rng.random_bool(0.5) {
        let len = rng.random_range(0.25..0.6f64).min(duration * 0.4);
        (rng.random_range(0.0..(duration - len).max(1e-3)), len)
    } else {
        (0.0, 0.0)
    };
    let side = if rng.random_bool(0.5) { 1.0 } else { -1.0 };
    let turns = turn_schedule(&mut rng, duration);
    let (amp_yaw, amp_pitch, amp_roll, amp_travel) = wobble_amplitudes(motion);
    let speed = if motion == Motion::Handheld { speed * 0.5 } else { speed };
    let base_pitch = rng.random_range(-6f64..3.0).to_radians();
    let orbit_dir = side;
    let orbit_phase = rng.random_range(0.0..std::f64::consts::TAU);
    let orbit_height = stage.start.z;

    let lo = stage.free_lo;
    let hi = stage.free_hi;
    let mut p = stage.start;
    let mut travel_yaw = stage.heading;
    let mut view_yaw_turn = 0.0f64;
    let mut orbit_angle = orbit_phase;
    let mut turn_index = 0usize;
    let n = (duration / SAMPLE_DT).ceil() as usize + 2;
    let mut samples = Vec::with_capacity(n);
    for i in 0..n {
        let t = i as f64 * SAMPLE_DT;
        let v = speed * (1.0 + 0.65 * speed_wave.at(t)).max(0.0) * stop_factor(t, stop.0, stop.1);
        let pose = if motion == Motion::Orbit {
            let eye = Point3::new(
                stage.orbit_target.x + stage.orbit_radius * orbit_angle.cos(),
                stage.orbit_target.y + stage.orbit_radius * orbit_angle.sin(),
                (orbit_height + 0.15 * stage.orbit_radius * height_wave.at(t)).clamp(stage.free_lo.z, stage.free_hi.z),
            );
            let d = stage.orbit_target - eye;
            let yaw = d.y.atan2(d.x) + amp_yaw * yaw_wave.at(t);
            let pitch = (d.z / d.norm()).asin() + amp_pitch * pitch_wave.at(t);
            orbit_angle += orbit_dir * v / stage.orbit_radius.max(0.1) * SAMPLE_DT;
            Isometry3::from_parts(Translation3::from(eye.coords), camera_rotation(yaw, pitch, amp_roll * roll_wave.at(t)))
        } else {
            while turn_index + 1 < turns.len() && turns[turn_index + 1].0 <= t {
                turn_index += 1;
            }
            let turn = turns.get(turn_index).map_or(0.0, |x| x.1);
            let dir = match motion {
                Motion::Handheld => travel_yaw + amp_travel * yaw_wave.at(0.37 * t + 3.0),
                Motion::Turning => travel_yaw + view_yaw_turn,
                _ => travel_yaw + amp_travel * yaw_wave.at(0.5 * t + 7.0),
            };
            let view_yaw = match motion {
                Motion::Sideways => travel_yaw + side * std::f64::consts::FRAC_PI_2 + amp_yaw * yaw_wave.at(t),
                Motion::Turning => travel_yaw + view_yaw_turn,
                _ => dir + amp_yaw * yaw_wave.at(t),
            };
            let pitch = base_pitch + amp_pitch * pitch_wave.at(t);
            let pose = Isometry3::from_parts(Translation3::from(p.coords), camera_rotation(view_yaw, pitch, amp_roll * roll_wave.at(t)));
            // The position is clamped to the free space as a last resort.
            travel_yaw += steer_from_walls(p, lo, hi, dir, travel_yaw);
            let mut step = Vector3::new(dir.cos(), dir.sin(), 0.0) * v * SAMPLE_DT;
            step.z = 0.1 * v * SAMPLE_DT * height_wave.at(t);
            p = Point3::from((p + step).coords.zip_zip_map(&lo.coords, &hi.coords, |x, a, b| x.clamp(a, b)));
            if motion == Motion::Turning {
                view_yaw_turn += turn * SAMPLE_DT;
            }
            pose
        };
        samples.push((t, pose));
    }
    CameraPath::Samples(samples)
}

/// Turning: piecewise-constant yaw rates, 20-70 deg/s, each for 0.3-1 s, some straight, as
/// `(start time, rate)` until past `duration`.
fn turn_schedule(rng: &mut ChaCha8Rng, duration: f64) -> Vec<(f64, f64)> {
    let mut turns: Vec<(f64, f64)> = Vec::new();
    let mut tt = 0.0;
    while tt < duration + 1.0 {
        let len = rng.random_range(0.3..1.0);
        let rate = if rng.random_bool(0.25) { 0.0 } else { rng.random_range(20f64..70.0).to_radians() * if rng.random_bool(0.5) { 1.0 } else { -1.0 } };
        turns.push((tt, rate));
        tt += len;
    }
    turns
}

/// How far `motion` wobbles (radians): yaw, pitch, roll of the view, and of the direction of
/// travel.
fn wobble_amplitudes(motion: Motion) -> (f64, f64, f64, f64) {
    match motion {
        Motion::Forward => (4f64.to_radians(), 2.5f64.to_radians(), 1.5f64.to_radians(), 4f64.to_radians()),
        Motion::Sideways => (8f64.to_radians(), 3f64.to_radians(), 2f64.to_radians(), 3f64.to_radians()),
        Motion::Turning => (0.0, 4f64.to_radians(), 2f64.to_radians(), 0.0),
        Motion::Handheld => (20f64.to_radians(), 8f64.to_radians(), 5f64.to_radians(), 60f64.to_radians()),
        Motion::Orbit | Motion::Random => (3f64.to_radians(), 3f64.to_radians(), 1.5f64.to_radians(), 0.0),
    }
}

/// Steering away from the free-space walls (`lo`..`hi`) at `p`: within a margin of one, the
/// direction of travel turns towards the free space's centre, at most 120 deg/s so the view
/// stays smooth. Returns the change of the travel yaw for one sample.
fn steer_from_walls(p: Point3<f64>, lo: Point3<f64>, hi: Point3<f64>, dir: f64, travel_yaw: f64) -> f64 {
    let centre = Point3::from((lo.coords + hi.coords) / 2.0);
    let mut near = 0.0f64;
    for k in 0..2 {
        let margin = (0.25 * (hi[k] - lo[k])).clamp(1e-3, 1.5);
        let gap = (p[k] - lo[k]).min(hi[k] - p[k]);
        near = near.max((1.0 - gap / margin).clamp(0.0, 1.0));
    }
    if near <= 0.0 {
        return 0.0;
    }
    let to_c = centre - p;
    let desired = to_c.y.atan2(to_c.x) - (dir - travel_yaw);
    let diff = (desired - travel_yaw + std::f64::consts::PI).rem_euclid(std::f64::consts::TAU) - std::f64::consts::PI;
    let max_turn = near * 120f64.to_radians() * SAMPLE_DT;
    diff.clamp(-max_turn, max_turn)
}

/// The path's camera centres every 20 ms (for placing obstacles clear of it).
pub fn centres(path: &CameraPath, duration: f64) -> Vec<Point3<f64>> {
    let n = (duration / 0.02).ceil() as usize + 1;
    (0..=n).map(|i| Point3::from(path.pose(i as f64 * 0.02, None).translation.vector)).collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn stage() -> Stage {
        Stage {
            start: Point3::new(0.0, 0.0, 1.5),
            heading: std::f64::consts::FRAC_PI_2,
            free_lo: Point3::new(-1.0, -5.0, 1.0),
            free_hi: Point3::new(1.0, 100.0, 2.0),
            speed: 5.0,
            orbit_target: Point3::new(0.0, 5.0, 0.5),
            orbit_radius: 4.0,
        }
    }

    #[test]
    fn paths_stay_in_the_free_space_and_are_smooth() {
        for motion in Motion::CONCRETE {
            for seed in 0..6 {
                let s = stage();
                let CameraPath::Samples(poses) = generate(motion, &s, 2.0, seed) else { panic!("samples") };
                for w in poses.windows(2) {
                    let (a, b) = (&w[0].1, &w[1].1);
                    let dp = (b.translation.vector - a.translation.vector).norm();
                    assert!(dp < 0.1, "{motion:?} seed {seed}: {dp} m in 5 ms");
                    let da = (a.rotation.inverse() * b.rotation).angle().to_degrees();
                    assert!(da < 2.0, "{motion:?} seed {seed}: {da} deg in 5 ms");
                }
                {
                    for (_, p) in &poses {
                        let c = p.translation.vector;
                        // An orbit keeps its circle; only its height is held in the free space.
                        let axes = if motion == Motion::Orbit { 2..3 } else { 0..3 };
                        for k in axes {
                            assert!(c[k] >= s.free_lo[k] - 1e-9 && c[k] <= s.free_hi[k] + 1e-9, "{motion:?} left the free space: {c:?}");
                        }
                    }
                }
            }
        }
    }

    #[test]
    fn motions_differ_and_are_deterministic() {
        let s = stage();
        let end = |m, seed| generate(m, &s, 2.0, seed).pose(2.0, None);
        assert_eq!(end(Motion::Forward, 3), end(Motion::Forward, 3));
        assert_ne!(end(Motion::Forward, 3).translation, end(Motion::Forward, 4).translation);
        let fwd = end(Motion::Forward, 1);
        // Forward: the view direction and the travel agree; sideways: at right angles.
        let start = s.start.coords;
        let travel = (fwd.translation.vector - start).normalize();
        let axis = fwd.rotation * Vector3::z();
        assert!(travel.dot(&axis) > 0.8, "forward travel {travel:?} vs view {axis:?}");
        let side = end(Motion::Sideways, 1);
        let travel = (side.translation.vector - start).normalize();
        assert!(travel.dot(&(side.rotation * Vector3::z())).abs() < 0.4);
    }
}
