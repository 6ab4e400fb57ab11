//! From the network's pose encoding to cameras, and from depth to points
//! (`pose_encoding_to_extri_intri`, `unproject_depth_map_to_point_map`).

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};

use evrecon_core::calib::{CameraModel, Distortion};

/// One frame's predicted camera.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct PredictedCamera {
    /// Camera-from-world (OpenCV axes), as the network's extrinsic `[R | T]`.
    pub cam_from_world: Isometry3<f64>,
    /// Pinhole intrinsics at the network input size, principal point at the centre.
    pub intrinsics: CameraModel,
}

/// Rotation of a non-unit quaternion (x, y, z, w) exactly as the reference: `s = 2 / |q|^2`.
pub fn quat_to_matrix(x: f64, y: f64, z: f64, w: f64) -> Matrix3<f64> {
    let s = 2.0 / (x * x + y * y + z * z + w * w);
    Matrix3::new(
        1.0 - s * (y * y + z * z),
        s * (x * y - z * w),
        s * (x * z + y * w),
        s * (x * y + z * w),
        1.0 - s * (x * x + z * z),
        s * (y * z - x * w),
        s * (x * z - y * w),
        s * (y * z + x * w),
        1.0 - s * (x * x + y * y),
    )
}

/// The reference's float32 `[R | T]` rows and K for one encoding at an `h x w` input.
pub fn encoding_to_matrices(enc: &[f32; 9], h: usize, w: usize) -> ([[f32; 4]; 3], [[f32; 3]; 3]) {
    let e = enc.map(|v| v as f64);
    let r = quat_to_matrix(e[3], e[4], e[5], e[6]);
    let mut ext = [[0f32; 4]; 3];
    for i in 0..3 {
        for j in 0..3 {
            ext[i][j] = r[(i, j)] as f32;
        }
        ext[i][3] = enc[i];
    }
    let fy = (h as f32 / 2.0) / (enc[7] / 2.0).tan();
    let fx = (w as f32 / 2.0) / (enc[8] / 2.0).tan();
    let k = [[fx, 0.0, w as f32 / 2.0], [0.0, fy, h as f32 / 2.0], [0.0, 0.0, 1.0]];
    (ext, k)
}

impl PredictedCamera {
    /// Decodes `[T(3), quat xyzw(4), fov_h, fov_w]` for an `h x w` network input. `None` when
    /// a field of view is not in (0, pi) (a focal length would be infinite or negative).
    pub fn from_encoding(enc: &[f32; 9], h: usize, w: usize) -> Option<Self> {
        let fov_ok = |f: f32| f.is_finite() && f > 0.0 && f < std::f32::consts::PI;
        if !fov_ok(enc[7]) || !fov_ok(enc[8]) || enc.iter().any(|v| !v.is_finite()) {
            return None;
        }
        let (ext, k) = encoding_to_matrices(enc, h, w);
        let r = Matrix3::from_fn(|i, j| ext[i][j] as f64);
        let rot = UnitQuaternion::from_matrix(&r);
        let t = Translation3::new(ext[0][3] as f64, ext[1][3] as f64, ext[2][3] as f64);
        Some(PredictedCamera {
            cam_from_world: Isometry3::from_parts(t, rot),
            intrinsics: CameraModel {
                width: w as u32,
                height: h as u32,
                fx: k[0][0] as f64,
                fy: k[1][1] as f64,
                cx: k[0][2] as f64,
                cy: k[1][2] as f64,
                distortion: Distortion::None,
            },
        })
    }
}

/// World points of a depth map, the reference's way (float64): pixel (u, v) at integer
/// indices, `X_c = ((u - cx) d / fx, (v - cy) d / fy, d)`, `X_w = R^T (X_c - t)`.
/// `ext` is camera-from-world `[R | t]`, `k` the intrinsics; returns [H*W] points row-major.
pub fn unproject_depth(depth: &[f32], h: usize, w: usize, ext: &[[f32; 4]; 3], k: &[[f32; 3]; 3]) -> Vec<Point3<f64>> {
    let r = Matrix3::from_fn(|i, j| ext[i][j] as f64);
    let t = Vector3::new(ext[0][3] as f64, ext[1][3] as f64, ext[2][3] as f64);
    let rt = r.transpose();
    let (fx, fy, cx, cy) = (k[0][0] as f64, k[1][1] as f64, k[0][2] as f64, k[1][2] as f64);
    let mut out = Vec::with_capacity(h * w);
    for v in 0..h {
        for u in 0..w {
            let d = depth[v * w + u] as f64;
            let xc = Vector3::new((u as f64 - cx) * d / fx, (v as f64 - cy) * d / fy, d);
            out.push(Point3::from(rt * (xc - t)));
        }
    }
    out
}
