//! Ray-cast rendering of a scene from a camera pose: radiance, log intensity and metric depth
//! (z in the camera frame) per pixel, rows in parallel.

use nalgebra::{Isometry3, Point2, Vector3};
use rayon::prelude::*;

use super::scene::Scene;
use evrecon_core::calib::CameraModel;

/// One rendered view.
#[derive(Clone, Debug)]
pub struct View {
    /// Linear RGB per pixel.
    pub rgb: Vec<[f32; 3]>,
    /// Depth along the optical axis in metres; 0 where the ray hit nothing (sky).
    pub depth: Vec<f32>,
}

/// Luminance of linear RGB.
pub fn luminance(c: [f32; 3]) -> f32 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// Unit ray directions in the camera frame for every pixel centre, undistorting when the
/// camera has distortion (so the rendered image is the distorted one the sensor would see).
pub fn pixel_rays(camera: &CameraModel) -> Vec<Vector3<f64>> {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let mut rays = Vec::with_capacity(w * h);
    for y in 0..h {
        for x in 0..w {
            let n = camera
                .unproject_normalized(Point2::new(x as f64, y as f64))
                .unwrap_or_else(|| Point2::new((x as f64 - camera.cx) / camera.fx, (y as f64 - camera.cy) / camera.fy));
            rays.push(Vector3::new(n.x, n.y, 1.0));
        }
    }
    rays
}

/// Renders `scene` from `world_from_cam` through precomputed `rays` (z = 1 camera-frame
/// directions).
pub fn render(scene: &Scene, camera: &CameraModel, rays: &[Vector3<f64>], world_from_cam: &Isometry3<f64>) -> View {
    let (w, h) = (camera.width as usize, camera.height as usize);
    let origin = world_from_cam.translation.vector;
    let o = [origin.x as f32, origin.y as f32, origin.z as f32];
    let rot = world_from_cam.rotation.to_rotation_matrix();
    // The angle one pixel subtends (at the centre), for texture filtering.
    let pixel_angle = (1.0 / camera.fx.min(camera.fy)) as f32;
    let mut rgb = vec![[0f32; 3]; w * h];
    let mut depth = vec![0f32; w * h];
    rgb.par_chunks_mut(w).zip(depth.par_chunks_mut(w)).enumerate().for_each(|(y, (rgb_row, depth_row))| {
        for x in 0..w {
            let r = rays[y * w + x];
            let len = r.norm();
            let d = rot * (r / len);
            let dir = [d.x as f32, d.y as f32, d.z as f32];
            match scene.cast(o, dir, 1.0e4, pixel_angle) {
                Some(hit) => {
                    rgb_row[x] = hit.color;
                    // Distance along the unit ray -> z in the camera frame.
                    depth_row[x] = (hit.distance as f64 / len) as f32;
                }
                None => rgb_row[x] = scene.sky,
            }
        }
    });
    View { rgb, depth }
}
