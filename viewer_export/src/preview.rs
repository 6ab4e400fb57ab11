//! A headless preview picture of a fused cloud: z-buffered point splats seen from a virtual
//! camera behind and above the first camera, looking at the cloud's centre. For READMEs and
//! reports, where no viewer is at hand; it is a picture, not a measurement.

use std::path::Path;

use evrecon_core::geometry::{FrameGeometry, PointCloud};
use nalgebra::{Isometry3, Point3, Vector3};

use crate::{ExportError, write_atomic};

/// Renders `cloud` into an RGB image of `width x height` (background dark grey).
pub fn render_preview(cloud: &PointCloud, first: Option<&FrameGeometry>, width: u32, height: u32) -> Vec<u8> {
    let (w, h) = (width as usize, height as usize);
    let mut rgb = vec![32u8; w * h * 3];
    if cloud.is_empty() {
        return rgb;
    }
    let n = cloud.len() as f64;
    let centre = cloud.positions.iter().fold(Vector3::zeros(), |a, p| a + Vector3::new(p[0] as f64, p[1] as f64, p[2] as f64)) / n;
    let extent = cloud.robust_extent().max(1e-9);
    // OpenCV world: the first camera looks along +z with y down; step back and up from it.
    let (eye_base, forward, down) = match first {
        Some(f) => {
            let wfc = f.world_from_cam();
            (f.center(), wfc.rotation * Vector3::z(), wfc.rotation * Vector3::y())
        }
        None => (Point3::from(centre - Vector3::z() * extent), Vector3::z(), Vector3::y()),
    };
    let eye = eye_base - forward * (0.35 * extent) - down * (0.25 * extent);
    let target = Point3::from(centre);
    let z = (target - eye).normalize();
    let x = down.cross(&z).normalize();
    let y = z.cross(&x);
    let rot = nalgebra::Rotation3::from_matrix_unchecked(nalgebra::Matrix3::from_rows(&[x.transpose(), y.transpose(), z.transpose()]));
    let cam_from_world = Isometry3::from_parts(nalgebra::Translation3::from(-(rot * eye.coords)), nalgebra::UnitQuaternion::from_rotation_matrix(&rot));
    let f = 0.9 * w as f64;
    let (cx, cy) = (w as f64 / 2.0, h as f64 / 2.0);
    let mut zbuf = vec![f32::INFINITY; w * h];
    let radius = ((w as f64 / 640.0).round() as i64).max(1);
    for (p, c) in cloud.positions.iter().zip(&cloud.colors) {
        let pc = cam_from_world * Point3::new(p[0] as f64, p[1] as f64, p[2] as f64);
        if pc.z <= 1e-6 {
            continue;
        }
        let (u, v) = ((f * pc.x / pc.z + cx) as i64, (f * pc.y / pc.z + cy) as i64);
        for dv in -radius..=radius {
            for du in -radius..=radius {
                let (uu, vv) = (u + du, v + dv);
                if uu < 0 || vv < 0 || uu >= w as i64 || vv >= h as i64 {
                    continue;
                }
                let i = vv as usize * w + uu as usize;
                if (pc.z as f32) < zbuf[i] {
                    zbuf[i] = pc.z as f32;
                    rgb[3 * i..3 * i + 3].copy_from_slice(c);
                }
            }
        }
    }
    rgb
}

/// Writes the preview as a PNG.
pub fn write_preview(path: &Path, cloud: &PointCloud, first: Option<&FrameGeometry>, width: u32, height: u32) -> Result<(), ExportError> {
    let rgb = render_preview(cloud, first, width, height);
    let mut png = Vec::new();
    image::codecs::png::PngEncoder::new(&mut png).write_image(&rgb, width, height, image::ExtendedColorType::Rgb8).map_err(|e| ExportError::output(path, e))?;
    write_atomic(path, |w| std::io::Write::write_all(w, &png))
}

use image::ImageEncoder;
