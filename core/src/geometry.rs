//! The geometry types every stage shares: one frame's depth + camera (what the network or the
//! simulator's ground truth gives), fused point clouds and trajectories. They live here so that
//! evrecon-recon (which makes them) and evrecon-export (which writes them) never import each
//! other. Conventions: OpenCV camera axes (x right, y down, z forward), poses as
//! `cam_from_world` isometries, depth along the optical axis, 0 = no depth (sky, invalid).

use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, UnitQuaternion, Vector3};

use crate::calib::CameraModel;

/// One frame's geometry: a depth map with its confidence and the camera that saw it.
#[derive(Clone, Debug)]
pub struct FrameGeometry {
    /// Global frame index in the sequence.
    pub index: usize,
    /// Frame timestamp (microseconds, the recording's clock).
    pub t_us: i64,
    /// Pinhole intrinsics at the depth map's resolution (distortion ignored: depth maps are of
    /// undistorted or network-space images).
    pub camera: CameraModel,
    /// World-to-camera pose.
    pub cam_from_world: Isometry3<f64>,
    /// Depth along z, row-major `height x width`; 0 or non-finite = none.
    pub depth: Vec<f32>,
    /// Per-pixel confidence (VGGT: `1 + exp(x)`, >= 1; ground truth: 1).
    pub confidence: Vec<f32>,
    /// Colour per pixel for the fused cloud (the event frame or an RGB frame), if any.
    pub colors: Option<Vec<[u8; 3]>>,
}

impl FrameGeometry {
    /// Width of the depth map.
    #[inline]
    pub fn width(&self) -> usize {
        self.camera.width as usize
    }

    /// Height of the depth map.
    #[inline]
    pub fn height(&self) -> usize {
        self.camera.height as usize
    }

    /// Camera-to-world pose.
    #[inline]
    pub fn world_from_cam(&self) -> Isometry3<f64> {
        self.cam_from_world.inverse()
    }

    /// Camera centre in world coordinates.
    pub fn center(&self) -> Point3<f64> {
        self.world_from_cam() * Point3::origin()
    }

    /// The depth at pixel (u, v) when it is valid.
    #[inline]
    pub fn depth_at(&self, u: usize, v: usize) -> Option<f32> {
        let d = self.depth[v * self.width() + u];
        (d.is_finite() && d > 0.0).then_some(d)
    }

    /// Camera-frame point of pixel (u, v) at depth d (integer pixel centres, as VGGT unprojects).
    #[inline]
    pub fn unproject_cam(&self, u: f64, v: f64, d: f64) -> Point3<f64> {
        self.camera.unproject_pinhole(u, v, d)
    }

    /// Checks sizes and values; says what is wrong.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.width() * self.height();
        if n == 0 {
            return Err(format!("frame {}: empty depth map", self.index));
        }
        if self.depth.len() != n || self.confidence.len() != n {
            return Err(format!(
                "frame {}: depth has {} values and confidence {}, expected {n} ({}x{})",
                self.index,
                self.depth.len(),
                self.confidence.len(),
                self.width(),
                self.height()
            ));
        }
        if let Some(c) = &self.colors
            && c.len() != n
        {
            return Err(format!("frame {}: {} colours for {n} pixels", self.index, c.len()));
        }
        if self.confidence.iter().any(|c| c.is_nan() || *c < 0.0) {
            return Err(format!("frame {}: confidence has NaN or negative values", self.index));
        }
        let c = &self.camera;
        if !(c.fx.is_finite() && c.fy.is_finite() && c.fx > 0.0 && c.fy > 0.0 && c.cx.is_finite() && c.cy.is_finite()) {
            return Err(format!("frame {}: bad intrinsics fx {} fy {} cx {} cy {}", self.index, c.fx, c.fy, c.cx, c.cy));
        }
        let p = self.cam_from_world.translation.vector;
        if !(p.iter().all(|v| v.is_finite()) && self.cam_from_world.rotation.coords.iter().all(|v| v.is_finite())) {
            return Err(format!("frame {}: pose is not finite", self.index));
        }
        Ok(())
    }
}

/// A fused, coloured point cloud with per-point provenance (struct of arrays, one entry per point).
#[derive(Clone, Debug, Default, PartialEq)]
pub struct PointCloud {
    /// Positions (world frame).
    pub positions: Vec<[f32; 3]>,
    /// Colours.
    pub colors: Vec<[u8; 3]>,
    /// Unit normals (zero where unknown).
    pub normals: Vec<[f32; 3]>,
    /// Confidence (mean over the merged observations).
    pub confidence: Vec<f32>,
    /// Number of views that agreed on the point (1 = only the frame it came from).
    pub views: Vec<u8>,
    /// The frame the point (or the first point merged into it) came from.
    pub frame: Vec<u32>,
}

impl PointCloud {
    /// Number of points.
    pub fn len(&self) -> usize {
        self.positions.len()
    }

    /// True when there are no points.
    pub fn is_empty(&self) -> bool {
        self.positions.is_empty()
    }

    /// Keeps the points where `keep` is true.
    pub fn retain_mask(&mut self, keep: &[bool]) {
        assert_eq!(keep.len(), self.len(), "mask length");
        fn filt<T: Copy>(v: &mut Vec<T>, keep: &[bool]) {
            let mut i = 0;
            v.retain(|_| {
                i += 1;
                keep[i - 1]
            });
        }
        filt(&mut self.positions, keep);
        filt(&mut self.colors, keep);
        filt(&mut self.normals, keep);
        filt(&mut self.confidence, keep);
        filt(&mut self.views, keep);
        filt(&mut self.frame, keep);
    }

    /// The scene-size statistic of the design note: `|p95 - p5|` of the per-axis percentiles.
    pub fn robust_extent(&self) -> f64 {
        robust_extent(self.positions.iter().map(|p| Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)))
    }
}

/// `|p95 - p5|` over per-axis percentiles of points (0 when empty).
pub fn robust_extent(points: impl Iterator<Item = Point3<f64>>) -> f64 {
    let mut axes: [Vec<f64>; 3] = [Vec::new(), Vec::new(), Vec::new()];
    for p in points {
        for k in 0..3 {
            axes[k].push(p[k]);
        }
    }
    if axes[0].is_empty() {
        return 0.0;
    }
    let mut d = Vector3::zeros();
    for k in 0..3 {
        let v = &mut axes[k];
        v.sort_by(f64::total_cmp);
        let at = |q: f64| v[((v.len() - 1) as f64 * q).round() as usize];
        d[k] = at(0.95) - at(0.05);
    }
    d.norm()
}

/// A camera trajectory: one timestamped world-to-camera pose per frame.
#[derive(Clone, Debug, Default)]
pub struct Trajectory {
    /// `(t_us, cam_from_world)` in frame order.
    pub poses: Vec<(i64, Isometry3<f64>)>,
}

impl Trajectory {
    /// TUM text (`t tx ty tz qx qy qz qw`, world-from-camera, seconds), one pose per line.
    pub fn to_tum(&self) -> String {
        let mut s = String::from("# t tx ty tz qx qy qz qw (world-from-camera, t in seconds)\n");
        for (t, cfw) in &self.poses {
            s.push_str(&tum_line(*t, &cfw.inverse()));
        }
        s
    }
}

/// One TUM trajectory line for a world-from-camera pose at `t_us`.
pub fn tum_line(t_us: i64, world_from_cam: &Isometry3<f64>) -> String {
    let p = world_from_cam.translation.vector;
    let q = world_from_cam.rotation.into_inner();
    format!("{:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}\n", t_us as f64 * 1e-6, p.x, p.y, p.z, q.i, q.j, q.k, q.w)
}

/// The rotation of a 3x3 matrix read from a file, or `None` unless the matrix is finite and a
/// rotation to within `tolerance` (largest entry of `R^T R - I`, and `|det R - 1|`). The
/// projection onto the rotations is capped at 100 iterations: nalgebra's `from_matrix` iterates
/// until it converges, which on some near-rotations (found by fuzzing the VGGT `.npz` reader)
/// is never.
pub fn rotation_from_matrix(r: &Matrix3<f64>, tolerance: f64) -> Option<UnitQuaternion<f64>> {
    if !r.iter().all(|v| v.is_finite()) {
        return None;
    }
    let off = (r.transpose() * r - Matrix3::identity()).abs().max();
    if off > tolerance || (r.determinant() - 1.0).abs() > tolerance {
        return None;
    }
    let rot = Rotation3::from_matrix_eps(r, 1e-12, 100, Rotation3::identity());
    Some(UnitQuaternion::from_rotation_matrix(&rot))
}

/// A TUM pose file's line that is not a pose (`line` 0: the file as a whole).
#[derive(Debug, thiserror::Error)]
#[error("line {line}: {why}")]
pub struct TumError {
    /// The line (1-based; 0 for the file as a whole).
    pub line: usize,
    /// What is wrong with it.
    pub why: String,
}

/// Parses TUM text into `(t_us, world_from_cam)` rows (comments and blank lines skipped).
pub fn parse_tum(text: &str) -> Result<Vec<(i64, Isometry3<f64>)>, TumError> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |why: String| TumError { line: n + 1, why };
        let v: Vec<f64> = line.split_whitespace().map(str::parse).collect::<Result<_, _>>().map_err(|e: std::num::ParseFloatError| at(e.to_string()))?;
        if v.len() != 8 || v.iter().any(|x| !x.is_finite()) {
            return Err(at(format!("expected 8 finite numbers `t tx ty tz qx qy qz qw`, got {line:?}")));
        }
        // Times beyond what microseconds in an i64 hold (about 292,000 years).
        if v[0].abs() > 9.2e12 {
            return Err(at(format!("time {} s is out of range", v[0])));
        }
        let q = nalgebra::Quaternion::new(v[7], v[4], v[5], v[6]);
        if q.norm() < 1e-6 {
            return Err(at("zero quaternion".into()));
        }
        let pose = Isometry3::from_parts(nalgebra::Translation3::new(v[1], v[2], v[3]), nalgebra::UnitQuaternion::from_quaternion(q));
        out.push(((v[0] * 1e6).round() as i64, pose));
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn retain_mask_keeps_fields_in_step() {
        let mut pc = PointCloud {
            positions: vec![[0.0; 3], [1.0; 3], [2.0; 3]],
            colors: vec![[0; 3], [1; 3], [2; 3]],
            normals: vec![[0.0; 3]; 3],
            confidence: vec![0.5, 1.5, 2.5],
            views: vec![1, 2, 3],
            frame: vec![7, 8, 9],
        };
        pc.retain_mask(&[true, false, true]);
        assert_eq!(pc.positions, vec![[0.0; 3], [2.0; 3]]);
        assert_eq!(pc.views, vec![1, 3]);
        assert_eq!(pc.frame, vec![7, 9]);
    }
}
