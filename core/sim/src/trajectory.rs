//! Camera paths (what the simulator's camera does; `evrecon_core::geometry::Trajectory` is a
//! recorded list of poses): world-from-camera poses over time (world z up; camera OpenCV axes:
//! x right, y down, z forward).

use evrecon_core::geometry::{TumError, parse_tum};
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

/// A camera path.
#[derive(Clone, Debug)]
pub enum CameraPath {
    /// Drive along +y at `speed` m/s, `height` above the ground, with a gentle sway.
    Forward {
        /// Metres per second.
        speed: f64,
        /// Camera height.
        height: f64,
        /// Lateral sway amplitude (m).
        sway: f64,
        /// Sway phase (from the seed).
        phase: f64,
    },
    /// Circle of `radius` at `height` around the origin, looking at `target`, `period` s per turn.
    Orbit {
        /// Radius.
        radius: f64,
        /// Height.
        height: f64,
        /// Look-at point.
        target: [f64; 3],
        /// Seconds per full turn.
        period: f64,
        /// Starting angle.
        phase: f64,
    },
    /// Timestamped poses (TUM), interpolated linearly / by slerp.
    Samples(Vec<(f64, Isometry3<f64>)>),
}

/// Hand-held shake added to a trajectory: sums of sines with seeded phases.
#[derive(Clone, Debug)]
pub struct Shake {
    /// Rotation amplitude (radians).
    pub amplitude: f64,
    freqs: [[f64; 3]; 3],
    phases: [[f64; 3]; 3],
}

impl Shake {
    /// Shake of `amplitude` radians, deterministic from `seed`.
    pub fn new(amplitude: f64, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed ^ 0x5bd1_e995);
        let mut freqs = [[0.0; 3]; 3];
        let mut phases = [[0.0; 3]; 3];
        for a in 0..3 {
            for k in 0..3 {
                freqs[a][k] = rng.random_range(0.5..4.0) * (k + 1) as f64;
                phases[a][k] = rng.random_range(0.0..std::f64::consts::TAU);
            }
        }
        Shake { amplitude, freqs, phases }
    }

    fn angles(&self, t: f64) -> Vector3<f64> {
        Vector3::from_fn(|a, _| {
            (0..3).map(|k| (std::f64::consts::TAU * self.freqs[a][k] * t + self.phases[a][k]).sin() / (k + 1) as f64).sum::<f64>() * self.amplitude / 1.8
        })
    }
}

/// A world-from-camera pose whose camera looks from `eye` towards `target`, world z up.
pub fn look_at(eye: Point3<f64>, target: Point3<f64>) -> Isometry3<f64> {
    let z = (target - eye).normalize();
    let up = Vector3::z();
    let x = z.cross(&up);
    let x = if x.norm() < 1e-9 { Vector3::x() } else { x.normalize() };
    let y = z.cross(&x);
    let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
    Isometry3::from_parts(Translation3::from(eye.coords), UnitQuaternion::from_rotation_matrix(&r))
}

impl CameraPath {
    /// The world-from-camera pose at `t` seconds.
    pub fn pose(&self, t: f64, shake: Option<&Shake>) -> Isometry3<f64> {
        let base = match self {
            CameraPath::Forward { speed, height, sway, phase } => {
                let y = speed * t;
                let x = sway * (0.6 * t + phase).sin();
                let eye = Point3::new(x, y, *height);
                let target = Point3::new(x + 0.3 * sway * (0.6 * t + phase).cos(), y + 10.0, *height * 0.9);
                look_at(eye, target)
            }
            CameraPath::Orbit { radius, height, target, period, phase } => {
                let a = phase + std::f64::consts::TAU * t / period;
                let eye = Point3::new(radius * a.cos(), radius * a.sin(), *height);
                look_at(eye, Point3::from(*target))
            }
            CameraPath::Samples(s) => {
                let i = s.partition_point(|(ts, _)| *ts <= t);
                if i == 0 {
                    s[0].1
                } else if i >= s.len() {
                    s[s.len() - 1].1
                } else {
                    let (t0, p0) = &s[i - 1];
                    let (t1, p1) = &s[i];
                    let f = ((t - t0) / (t1 - t0).max(1e-12)).clamp(0.0, 1.0);
                    p0.lerp_slerp(p1, f)
                }
            }
        };
        match shake {
            Some(sh) if sh.amplitude > 0.0 => {
                let a = sh.angles(t);
                base * UnitQuaternion::from_euler_angles(a.x, a.y, a.z)
            }
            _ => base,
        }
    }

    /// Reads a TUM trajectory (`t tx ty tz qx qy qz qw`, world-from-camera, t in seconds),
    /// with the checks of the one TUM reader, [`evrecon_core::geometry::parse_tum`].
    pub fn from_tum(text: &str) -> Result<CameraPath, TumError> {
        let poses = parse_tum(text)?;
        if poses.is_empty() {
            return Err(TumError { line: 0, why: "no poses".into() });
        }
        if let Some(k) = (1..poses.len()).find(|&k| poses[k].0 < poses[k - 1].0) {
            return Err(TumError { line: 0, why: format!("pose times are not ascending (pose {} of {})", k + 1, poses.len()) });
        }
        Ok(CameraPath::Samples(poses.into_iter().map(|(t_us, pose)| (t_us as f64 * 1e-6, pose)).collect()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn tum_paths_are_read_with_the_checks_of_the_one_reader() {
        let good = "# t tx ty tz qx qy qz qw\n0 0 0 0 0 0 0 1\n0.5 1 0 0 0 0 0 1\n";
        let CameraPath::Samples(poses) = CameraPath::from_tum(good).unwrap() else { panic!("a TUM file is samples") };
        assert_eq!(poses.len(), 2);
        assert!((poses[1].0 - 0.5).abs() < 1e-9 && (poses[1].1.translation.x - 1.0).abs() < 1e-12);
        // A zero quaternion and a NaN were accepted before this reader and the checked one
        // were one.
        for (bad, line) in [("0 0 0 0 0 0 0 0\n", 1), ("0 0 0 0 0 0 0 1\n1 NaN 0 0 0 0 0 1\n", 2), ("1 0 0 0 0 0 0 1\n0 0 0 0 0 0 0 1\n", 0), ("", 0)] {
            let e = CameraPath::from_tum(bad).expect_err(bad);
            assert_eq!(e.line, line, "{bad:?}: {e}");
        }
    }
}
