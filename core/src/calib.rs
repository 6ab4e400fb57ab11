//! Calibration and camera models: pinhole intrinsics with radial-tangential (plumb-bob) or
//! equidistant (fisheye) distortion, the calibration files that ship beside recordings, and
//! the sensor-to-model-input pixel map (undistortion + resize + centre crop) used to bin
//! events straight into network-sized frames with consistent intrinsics.

use std::path::Path;

use nalgebra::{Matrix3, Point2};

use crate::repr::PixelMap;

/// Lens distortion.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(tag = "model", rename_all = "snake_case")]
pub enum Distortion {
    /// No distortion.
    None,
    /// OpenCV radial-tangential: k1, k2, p1, p2, k3.
    RadTan {
        /// Radial k1.
        k1: f64,
        /// Radial k2.
        k2: f64,
        /// Tangential p1.
        p1: f64,
        /// Tangential p2.
        p2: f64,
        /// Radial k3.
        #[serde(default)]
        k3: f64,
    },
    /// Kannala-Brandt / OpenCV fisheye: k1..k4 on the angle.
    Equidistant {
        /// k1.
        k1: f64,
        /// k2.
        k2: f64,
        /// k3.
        k3: f64,
        /// k4.
        k4: f64,
    },
}

impl Distortion {
    /// Applies the distortion to a normalised image point.
    pub fn distort(&self, p: Point2<f64>) -> Point2<f64> {
        let (x, y) = (p.x, p.y);
        match *self {
            Distortion::None => p,
            Distortion::RadTan { k1, k2, p1, p2, k3 } => {
                let r2 = x * x + y * y;
                let radial = 1.0 + r2 * (k1 + r2 * (k2 + r2 * k3));
                Point2::new(x * radial + 2.0 * p1 * x * y + p2 * (r2 + 2.0 * x * x), y * radial + p1 * (r2 + 2.0 * y * y) + 2.0 * p2 * x * y)
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let r = (x * x + y * y).sqrt();
                if r < 1e-12 {
                    return p;
                }
                let th = r.atan();
                let th2 = th * th;
                let thd = th * (1.0 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4))));
                Point2::new(x * thd / r, y * thd / r)
            }
        }
    }

    /// Inverts [`Distortion::distort`] by fixed-point / Newton iteration; `None` when it does
    /// not converge (far outside the calibrated field of view).
    pub fn undistort(&self, d: Point2<f64>) -> Option<Point2<f64>> {
        match *self {
            Distortion::None => Some(d),
            Distortion::RadTan { .. } => {
                // Gauss-Newton on distort(p) = d with a numeric Jacobian: robust for strong
                // barrel distortion where the fixed-point scheme diverges.
                let mut p = d;
                for _ in 0..50 {
                    let f = self.distort(p);
                    let r = Point2::new(f.x - d.x, f.y - d.y);
                    if r.x.abs() < 1e-12 && r.y.abs() < 1e-12 {
                        return Some(p);
                    }
                    let h = 1e-7;
                    let fx = self.distort(Point2::new(p.x + h, p.y));
                    let fy = self.distort(Point2::new(p.x, p.y + h));
                    let j = nalgebra::Matrix2::new((fx.x - f.x) / h, (fy.x - f.x) / h, (fx.y - f.y) / h, (fy.y - f.y) / h);
                    let step = j.try_inverse()? * nalgebra::Vector2::new(r.x, r.y);
                    p = Point2::new(p.x - step.x, p.y - step.y);
                    if !p.x.is_finite() || !p.y.is_finite() {
                        return None;
                    }
                }
                let f = self.distort(p);
                ((f.x - d.x).abs() < 1e-6 && (f.y - d.y).abs() < 1e-6).then_some(p)
            }
            Distortion::Equidistant { k1, k2, k3, k4 } => {
                let thd = (d.x * d.x + d.y * d.y).sqrt();
                if thd < 1e-12 {
                    return Some(d);
                }
                let mut th = thd;
                for _ in 0..30 {
                    let th2 = th * th;
                    let f = th * (1.0 + th2 * (k1 + th2 * (k2 + th2 * (k3 + th2 * k4)))) - thd;
                    let df = 1.0 + th2 * (3.0 * k1 + th2 * (5.0 * k2 + th2 * (7.0 * k3 + 9.0 * th2 * k4)));
                    let step = f / df;
                    th -= step;
                    if step.abs() < 1e-14 {
                        break;
                    }
                }
                if !th.is_finite() || !(0.0..std::f64::consts::FRAC_PI_2).contains(&th) {
                    return None;
                }
                let r = th.tan();
                Some(Point2::new(d.x * r / thd, d.y * r / thd))
            }
        }
    }
}

/// A calibrated pinhole camera of a given sensor size.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CameraModel {
    /// Sensor width in pixels.
    pub width: u32,
    /// Sensor height in pixels.
    pub height: u32,
    /// Focal length x (pixels).
    pub fx: f64,
    /// Focal length y (pixels).
    pub fy: f64,
    /// Principal point x (pixels).
    pub cx: f64,
    /// Principal point y (pixels).
    pub cy: f64,
    /// Lens distortion.
    pub distortion: Distortion,
}

/// A calibration file that could not be used (always the user's: made with
/// [`FileError::input`](crate::file_error::FileError::input)).
pub type CalibError = crate::file_error::FileError;

impl CameraModel {
    /// Camera-frame point of pixel (u, v) at depth d, ignoring distortion (depth maps are of
    /// undistorted or network-space images; integer pixel centres, as VGGT unprojects).
    #[inline]
    pub fn unproject_pinhole(&self, u: f64, v: f64, d: f64) -> nalgebra::Point3<f64> {
        nalgebra::Point3::new((u - self.cx) * d / self.fx, (v - self.cy) * d / self.fy, d)
    }

    /// The 3x3 intrinsic matrix K.
    pub fn k(&self) -> Matrix3<f64> {
        Matrix3::new(self.fx, 0.0, self.cx, 0.0, self.fy, self.cy, 0.0, 0.0, 1.0)
    }

    /// A distortion-free camera with the same K.
    pub fn undistorted(&self) -> CameraModel {
        CameraModel { distortion: Distortion::None, ..*self }
    }

    /// Projects a point in camera coordinates (OpenCV: x right, y down, z forward) to pixels.
    pub fn project(&self, p: &nalgebra::Point3<f64>) -> Option<Point2<f64>> {
        if p.z <= 0.0 {
            return None;
        }
        let d = self.distortion.distort(Point2::new(p.x / p.z, p.y / p.z));
        Some(Point2::new(self.fx * d.x + self.cx, self.fy * d.y + self.cy))
    }

    /// The undistorted normalised coordinates of a (distorted) pixel.
    pub fn unproject_normalized(&self, px: Point2<f64>) -> Option<Point2<f64>> {
        self.distortion.undistort(Point2::new((px.x - self.cx) / self.fx, (px.y - self.cy) / self.fy))
    }

    /// Checks the intrinsics are usable and match a sensor.
    pub fn validate(&self, path: &Path, sensor: Option<(u32, u32)>) -> Result<(), CalibError> {
        let bad = |why: String| CalibError::input(path, why);
        let all = [self.fx, self.fy, self.cx, self.cy];
        if all.iter().any(|v| !v.is_finite()) || self.fx <= 0.0 || self.fy <= 0.0 {
            return Err(bad(format!("intrinsics fx={} fy={} cx={} cy={} are not positive finite numbers", self.fx, self.fy, self.cx, self.cy)));
        }
        if self.width == 0 || self.height == 0 || self.width > 16384 || self.height > 16384 {
            return Err(bad(format!("resolution {}x{} is impossible", self.width, self.height)));
        }
        if let Some((w, h)) = sensor
            && (w, h) != (self.width, self.height)
        {
            return Err(bad(format!(
                "calibration is for a {}x{} sensor but the recording is {w}x{h}; pass the calibration of this camera",
                self.width, self.height
            )));
        }
        Ok(())
    }

    /// Reads a calibration file: ECD `calib.txt` (`fx fy cx cy k1 k2 p1 p2 k3`, needs the
    /// sensor size), DSEC `cam_to_cam.yaml` (the left event camera, `cam0`), Kalibr / MVSEC
    /// camchain yaml (`cam0`), COLMAP `cameras.txt` (its one camera, or several that agree),
    /// or our TOML (`width height fx fy cx cy` + `[distortion]`).
    pub fn from_file(path: &Path, sensor: Option<(u32, u32)>) -> Result<CameraModel, CalibError> {
        let bad = |why: String| CalibError::input(path, why);
        let text = std::fs::read_to_string(path).map_err(|e| bad(e.to_string()))?;
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let model = match ext.as_str() {
            "toml" => toml::from_str::<CameraModel>(&text).map_err(|e| bad(format!("not an evrecon intrinsics TOML: {e}")))?,
            "yaml" | "yml" => parse_yaml(&text).map_err(bad)?,
            _ if looks_like_colmap(&text) => {
                let cameras = parse_colmap_cameras(&text).map_err(bad)?;
                let first = cameras[0];
                if let Some(other) = cameras.iter().find(|c| **c != first) {
                    return Err(bad(format!("holds {} cameras that differ ({first:?} and {other:?}); one camera is supported", cameras.len())));
                }
                first
            }
            _ => {
                let values: Vec<f64> = text
                    .split_whitespace()
                    .map(str::parse)
                    .collect::<Result<_, _>>()
                    .map_err(|e| bad(format!("expected `fx fy cx cy k1 k2 p1 p2 k3` numbers (ECD calib.txt): {e}")))?;
                if values.len() != 4 && values.len() != 8 && values.len() != 9 {
                    return Err(bad(format!("{} numbers; ECD calib.txt has 4, 8 or 9 (fx fy cx cy k1 k2 p1 p2 [k3])", values.len())));
                }
                let Some((width, height)) = sensor else {
                    return Err(bad("calib.txt has no resolution; the recording must give the sensor size (or use --sensor)".into()));
                };
                let distortion = if values.len() == 4 {
                    Distortion::None
                } else {
                    Distortion::RadTan { k1: values[4], k2: values[5], p1: values[6], p2: values[7], k3: *values.get(8).unwrap_or(&0.0) }
                };
                CameraModel { width, height, fx: values[0], fy: values[1], cx: values[2], cy: values[3], distortion }
            }
        };
        model.validate(path, sensor)?;
        Ok(model)
    }
}

/// Whether a text file is a COLMAP `cameras.txt`: its first data line is
/// `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...` with a model name (ECD calib.txt is all numbers).
fn looks_like_colmap(text: &str) -> bool {
    let line = text.lines().map(str::trim).find(|l| !l.is_empty() && !l.starts_with('#'));
    line.and_then(|l| l.split_whitespace().nth(1)).is_some_and(|model| model.chars().next().is_some_and(|c| c.is_ascii_alphabetic()))
}

/// The cameras of a COLMAP `cameras.txt` (models SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL,
/// RADIAL, OPENCV, OPENCV_FISHEYE), in file order.
fn parse_colmap_cameras(text: &str) -> Result<Vec<CameraModel>, String> {
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.trim();
        if line.is_empty() || line.starts_with('#') {
            continue;
        }
        let at = |why: String| format!("line {}: {why}", n + 1);
        let tokens: Vec<&str> = line.split_whitespace().collect();
        let [_, model, width, height, params @ ..] = tokens.as_slice() else {
            return Err(at("expected `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`".into()));
        };
        let size = |v: &str, what: &str| v.parse::<u32>().map_err(|e| at(format!("{what} `{v}`: {e}")));
        let (width, height) = (size(width, "WIDTH")?, size(height, "HEIGHT")?);
        let p: Vec<f64> = params.iter().map(|v| v.parse::<f64>().map_err(|e| at(format!("parameter `{v}`: {e}")))).collect::<Result<_, _>>()?;
        let want = |k: usize| if p.len() == k { Ok(()) } else { Err(at(format!("{model} has {k} parameters, the line {}", p.len()))) };
        let (fx, fy, cx, cy, distortion) = match *model {
            "SIMPLE_PINHOLE" => {
                want(3)?;
                (p[0], p[0], p[1], p[2], Distortion::None)
            }
            "PINHOLE" => {
                want(4)?;
                (p[0], p[1], p[2], p[3], Distortion::None)
            }
            "SIMPLE_RADIAL" => {
                want(4)?;
                (p[0], p[0], p[1], p[2], Distortion::RadTan { k1: p[3], k2: 0.0, p1: 0.0, p2: 0.0, k3: 0.0 })
            }
            "RADIAL" => {
                want(5)?;
                (p[0], p[0], p[1], p[2], Distortion::RadTan { k1: p[3], k2: p[4], p1: 0.0, p2: 0.0, k3: 0.0 })
            }
            "OPENCV" => {
                want(8)?;
                (p[0], p[1], p[2], p[3], Distortion::RadTan { k1: p[4], k2: p[5], p1: p[6], p2: p[7], k3: 0.0 })
            }
            "OPENCV_FISHEYE" => {
                want(8)?;
                (p[0], p[1], p[2], p[3], Distortion::Equidistant { k1: p[4], k2: p[5], k3: p[6], k4: p[7] })
            }
            other => {
                return Err(at(format!("camera model {other} is not supported (SIMPLE_PINHOLE, PINHOLE, SIMPLE_RADIAL, RADIAL, OPENCV, OPENCV_FISHEYE)")));
            }
        };
        // COLMAP's pixel centres are at +0.5 (the image's corner is 0,0); ours at integers.
        out.push(CameraModel { width, height, fx, fy, cx: cx - 0.5, cy: cy - 0.5, distortion });
    }
    if out.is_empty() {
        return Err("no camera line (COLMAP cameras.txt: `CAMERA_ID MODEL WIDTH HEIGHT PARAMS...`)".into());
    }
    Ok(out)
}

fn parse_yaml(text: &str) -> Result<CameraModel, String> {
    use yaml_rust2::{Yaml, YamlLoader};
    let docs = YamlLoader::load_from_str(text).map_err(|e| format!("not valid YAML: {e}"))?;
    let doc = docs.first().ok_or("empty YAML")?;
    let floats = |y: &Yaml| -> Option<Vec<f64>> { y.as_vec().map(|v| v.iter().filter_map(|e| e.as_f64().or_else(|| e.as_i64().map(|i| i as f64))).collect()) };
    // DSEC cam_to_cam.yaml: intrinsics/cam0 {camera_matrix [fx fy cx cy], distortion_coeffs, resolution}.
    // Kalibr: cam0 {intrinsics [fu fv pu pv], distortion_model, distortion_coeffs, resolution}.
    let cam = if !doc["intrinsics"]["cam0"].is_badvalue() { &doc["intrinsics"]["cam0"] } else { &doc["cam0"] };
    if cam.is_badvalue() {
        return Err("no cam0 entry (expected DSEC cam_to_cam.yaml or a Kalibr camchain)".into());
    }
    let k = floats(&cam["camera_matrix"]).or_else(|| floats(&cam["intrinsics"])).ok_or("cam0 has no camera_matrix/intrinsics")?;
    if k.len() != 4 {
        return Err(format!("cam0 intrinsics have {} values, expected fx fy cx cy", k.len()));
    }
    let res = floats(&cam["resolution"]).ok_or("cam0 has no resolution")?;
    if res.len() != 2 {
        return Err("cam0 resolution is not [width, height]".into());
    }
    let d = floats(&cam["distortion_coeffs"]).unwrap_or_default();
    let model = cam["distortion_model"].as_str().unwrap_or("radtan").to_ascii_lowercase();
    let distortion = match (model.as_str(), d.as_slice()) {
        (_, []) => Distortion::None,
        ("equidistant" | "fisheye", [k1, k2, k3, k4]) => Distortion::Equidistant { k1: *k1, k2: *k2, k3: *k3, k4: *k4 },
        ("radtan" | "plumb_bob" | "pinhole", [k1, k2, p1, p2]) => Distortion::RadTan { k1: *k1, k2: *k2, p1: *p1, p2: *p2, k3: 0.0 },
        ("radtan" | "plumb_bob" | "pinhole", [k1, k2, p1, p2, k3]) => Distortion::RadTan { k1: *k1, k2: *k2, p1: *p1, p2: *p2, k3: *k3 },
        (m, c) => return Err(format!("distortion model {m:?} with {} coefficients is not supported", c.len())),
    };
    Ok(CameraModel { width: res[0] as u32, height: res[1] as u32, fx: k[0], fy: k[1], cx: k[2], cy: k[3], distortion })
}

/// How sensor pixels become model-input pixels.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize)]
pub struct InputMapping {
    /// Output width (a multiple of the patch size for the network).
    pub width: u32,
    /// Output height.
    pub height: u32,
    /// Scale from (undistorted) sensor pixels to output pixels.
    pub scale: f64,
    /// Output-pixel offset of the centre crop (subtracted after scaling).
    pub crop_x: f64,
    /// Output-pixel offset of the centre crop (subtracted after scaling).
    pub crop_y: f64,
}

impl InputMapping {
    /// Resize so the sensor covers `width x height`, then centre-crop (no padding, no
    /// stretching: both axes scale alike).
    pub fn cover(sensor_w: u32, sensor_h: u32, width: u32, height: u32) -> InputMapping {
        let scale = (width as f64 / sensor_w as f64).max(height as f64 / sensor_h as f64);
        let crop_x = (sensor_w as f64 * scale - width as f64) / 2.0;
        let crop_y = (sensor_h as f64 * scale - height as f64) / 2.0;
        InputMapping { width, height, scale, crop_x, crop_y }
    }

    /// The camera the output frames see: intrinsics scaled and shifted with the crop, no
    /// distortion when the map undistorts.
    pub fn output_camera(&self, camera: &CameraModel, undistort: bool) -> CameraModel {
        // Pixel centres: u' + 0.5 = (u + 0.5) * s - crop.
        CameraModel {
            width: self.width,
            height: self.height,
            fx: camera.fx * self.scale,
            fy: camera.fy * self.scale,
            cx: (camera.cx + 0.5) * self.scale - self.crop_x - 0.5,
            cy: (camera.cy + 0.5) * self.scale - self.crop_y - 0.5,
            distortion: if undistort { Distortion::None } else { camera.distortion },
        }
    }

    /// The lookup table from sensor pixels to output pixels: each sensor pixel is undistorted
    /// (when a camera is given), scaled, cropped and rounded to the nearest output pixel;
    /// pixels that land outside map to nothing (events there are dropped and counted).
    pub fn pixel_map(&self, sensor_w: u32, sensor_h: u32, camera: Option<&CameraModel>) -> PixelMap {
        let (sw, sh) = (sensor_w as usize, sensor_h as usize);
        let mut lut = vec![u32::MAX; sw * sh];
        for y in 0..sh {
            for x in 0..sw {
                let (u, v) = match camera {
                    Some(cam) if cam.distortion != Distortion::None => match cam.unproject_normalized(Point2::new(x as f64, y as f64)) {
                        Some(n) => (cam.fx * n.x + cam.cx, cam.fy * n.y + cam.cy),
                        None => continue,
                    },
                    _ => (x as f64, y as f64),
                };
                let ou = ((u + 0.5) * self.scale - self.crop_x - 0.5).round();
                let ov = ((v + 0.5) * self.scale - self.crop_y - 0.5).round();
                if ou >= 0.0 && ov >= 0.0 && (ou as u32) < self.width && (ov as u32) < self.height {
                    lut[y * sw + x] = ov as u32 * self.width + ou as u32;
                }
            }
        }
        PixelMap::from_lut(sw, sh, self.width as usize, self.height as usize, lut)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn radtan_undistort_inverts_distort() {
        // DAVIS240C calibration of ECD shapes_rotation: strong barrel distortion.
        let d = Distortion::RadTan { k1: -0.36844, k2: 0.15095, p1: -0.000296, p2: -0.000759, k3: 0.0 };
        for &(x, y) in &[(0.0, 0.0), (0.3, -0.2), (-0.55, 0.4), (0.6, 0.45)] {
            let p = Point2::new(x, y);
            let back = d.undistort(d.distort(p)).unwrap();
            assert!((back - p).norm() < 1e-9, "{p:?} -> {back:?}");
        }
    }

    #[test]
    fn equidistant_undistort_inverts_distort() {
        let d = Distortion::Equidistant { k1: 0.01, k2: -0.005, k3: 0.001, k4: 0.0 };
        for &(x, y) in &[(0.1, 0.2), (-0.8, 0.5), (1.2, -0.3)] {
            let p = Point2::new(x, y);
            let back = d.undistort(d.distort(p)).unwrap();
            assert!((back - p).norm() < 1e-9);
        }
    }

    #[test]
    fn cover_crop_keeps_intrinsics_consistent() {
        let cam = CameraModel { width: 640, height: 480, fx: 500.0, fy: 500.0, cx: 320.0, cy: 240.0, distortion: Distortion::None };
        let m = InputMapping::cover(640, 480, 504, 252);
        let out = m.output_camera(&cam, true);
        // A 3D point projects to the same place through the LUT and through the new camera.
        let p = nalgebra::Point3::new(0.3, -0.1, 2.0);
        let src = cam.project(&p).unwrap();
        let dst = out.project(&p).unwrap();
        let map = m.pixel_map(640, 480, Some(&cam));
        let k = map.map(src.x.round() as u16, src.y.round() as u16).unwrap();
        let (u, v) = ((k % 504) as f64, (k / 504) as f64);
        assert!((u - dst.x).abs() <= 0.51 + m.scale && (v - dst.y).abs() <= 0.51 + m.scale, "{u},{v} vs {dst:?}");
        assert_eq!(out.width, 504);
        assert!((m.scale - 504.0 / 640.0).abs() < 1e-12);
        // Rows above and below the crop map to nothing.
        assert!(map.map(320, 0).is_none());
    }
}

#[cfg(test)]
mod yaml_tests {
    use super::*;

    #[test]
    fn reads_dsec_and_kalibr_yaml() {
        let dir = tempfile::tempdir().unwrap();
        let dsec = dir.path().join("cam_to_cam.yaml");
        std::fs::write(
            &dsec,
            "intrinsics:\n  cam0:\n    camera_matrix: [553.47, 553.27, 313.42, 237.25]\n    distortion_coeffs: [-0.0969, 0.1846, 0.0007, 0.0006]\n    distortion_model: radtan\n    resolution: [640, 480]\n  camRect0:\n    camera_matrix: [569.8, 569.8, 336.0, 222.9]\n    resolution: [640, 480]\n",
        )
        .unwrap();
        let m = CameraModel::from_file(&dsec, Some((640, 480))).unwrap();
        assert_eq!((m.width, m.height, m.fx, m.cy), (640, 480, 553.47, 237.25));
        assert!(matches!(m.distortion, Distortion::RadTan { k1, .. } if k1 == -0.0969));
        let err = CameraModel::from_file(&dsec, Some((346, 260))).unwrap_err().to_string();
        assert!(err.contains("640x480") && err.contains("346x260"), "{err}");
        let kalibr = dir.path().join("camchain.yml");
        std::fs::write(&kalibr, "cam0:\n  camera_model: pinhole\n  intrinsics: [226.38, 226.15, 173.6, 133.73]\n  distortion_model: equidistant\n  distortion_coeffs: [-0.048, 0.0085, -0.0098, 0.0045]\n  resolution: [346, 260]\n").unwrap();
        let m = CameraModel::from_file(&kalibr, None).unwrap();
        assert!(matches!(m.distortion, Distortion::Equidistant { .. }));
        let toml_path = dir.path().join("intrinsics.toml");
        std::fs::write(&toml_path, toml::to_string(&m).unwrap()).unwrap();
        assert_eq!(CameraModel::from_file(&toml_path, None).unwrap(), m);
        let ecd = dir.path().join("calib.txt");
        std::fs::write(&ecd, "199.0924 198.8288 132.1921 110.7127 -0.36844 0.15095 -0.000296 -0.000759 0").unwrap();
        let m = CameraModel::from_file(&ecd, Some((240, 180))).unwrap();
        assert_eq!((m.width, m.fx), (240, 199.0924));
        assert!(CameraModel::from_file(&ecd, None).unwrap_err().to_string().contains("sensor size"));
    }

    #[test]
    fn reads_colmap_cameras_txt_with_its_half_pixel_shift() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("cameras.txt");
        std::fs::write(&path, "# Camera list\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n1 PINHOLE 504 252 250 251 252 126\n").unwrap();
        let m = CameraModel::from_file(&path, None).unwrap();
        assert_eq!((m.width, m.height, m.fx, m.fy, m.cx, m.cy, m.distortion), (504, 252, 250.0, 251.0, 251.5, 125.5, Distortion::None));
        std::fs::write(&path, "1 SIMPLE_RADIAL 640 480 500 320 240 -0.1\n").unwrap();
        let m = CameraModel::from_file(&path, None).unwrap();
        assert_eq!(m.fy, 500.0);
        assert!(matches!(m.distortion, Distortion::RadTan { k1, .. } if k1 == -0.1));
        for (text, expect) in [
            ("1 PINHOLE 504 252 250 251 252\n", "PINHOLE has 4 parameters"),
            ("1 FOV 504 252 250 251 252 126 0.1\n", "FOV is not supported"),
            ("1 PINHOLE 504 252 250 251 252 126\n2 PINHOLE 640 480 250 251 252 126\n", "cameras that differ"),
            ("1 PINHOLE wide 252 250 251 252 126\n", "WIDTH `wide`"),
        ] {
            std::fs::write(&path, text).unwrap();
            let err = CameraModel::from_file(&path, None).unwrap_err().to_string();
            assert!(err.contains(expect) && err.contains("cameras.txt"), "{text}: {err}");
        }
    }
}
