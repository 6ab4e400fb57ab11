//! A folder of per-frame depth maps with their poses and intrinsics, the layout depth networks
//! and RGB-D datasets (TUM RGB-D, ScanNet exports, Depth Anything / Metric3D runs) leave
//! behind, read as geometry for `reconstruct --predictions DIR`:
//!
//! - depth: the `.npy` (metres, any numeric dtype, `[H,W]`, `[H,W,1]` or `[1,H,W]`) or 16-bit
//!   `.png` (millimetres) files in `DIR/depth/`, else in `DIR` itself, one per frame, in name
//!   order (numbers in names compare as numbers: `2.png` before `10.png`); 0 or non-finite
//!   means no depth;
//! - poses: `DIR/poses.txt`, `DIR/groundtruth.txt` or the folder's one `.tum` file, in the TUM
//!   format (`t tx ty tz qx qy qz qw`, world-from-camera, t in seconds), one line per depth
//!   file in the same order; its times become the frames' times;
//! - intrinsics: `DIR/intrinsics.toml` (evrecon's camera TOML) or `DIR/cameras.txt` (COLMAP,
//!   one camera), at the depth maps' size.

use std::cmp::Ordering;
use std::path::{Path, PathBuf};

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::geometry::{FrameGeometry, parse_tum};

use crate::ExportError;

/// No depth map this project reads holds more values (a 16k x 16k map is 2^28).
const MAX_DEPTH_VALUES: u64 = 1 << 28;

/// Reads a depth folder (see the module) into frames with indices from 0, times from the
/// pose file, confidence 1 where there is depth, and no colours.
pub fn read_depth_folder(dir: &Path) -> Result<Vec<FrameGeometry>, ExportError> {
    let depth_dir = if dir.join("depth").is_dir() { dir.join("depth") } else { dir.to_path_buf() };
    let mut files: Vec<PathBuf> = std::fs::read_dir(&depth_dir)
        .map_err(|e| ExportError::input(&depth_dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && matches!(extension(p).as_str(), "npy" | "png"))
        .collect();
    files.sort_by(|a, b| natural_order(&a.file_name().unwrap_or_default().to_string_lossy(), &b.file_name().unwrap_or_default().to_string_lossy()));
    if files.is_empty() {
        return Err(ExportError::input(&depth_dir, "holds no depth maps (.npy in metres or 16-bit .png in millimetres, one per frame)"));
    }
    let poses_path = pose_file(dir)?;
    let text = std::fs::read_to_string(&poses_path).map_err(|e| ExportError::input(&poses_path, e))?;
    let poses = parse_tum(&text).map_err(|e| ExportError::input(&poses_path, e))?;
    if poses.len() != files.len() {
        return Err(ExportError::input(
            &poses_path,
            format!("holds {} poses for {} depth maps in {}: one TUM line per depth map, in name order", poses.len(), files.len(), depth_dir.display()),
        ));
    }
    if let Some(k) = (1..poses.len()).find(|&k| poses[k].0 <= poses[k - 1].0) {
        return Err(ExportError::input(&poses_path, format!("times are not increasing at lines {} and {} (data lines)", k, k + 1)));
    }
    let intrinsics = [dir.join("intrinsics.toml"), dir.join("cameras.txt")]
        .into_iter()
        .find(|p| p.is_file())
        .ok_or_else(|| ExportError::input(dir, "has no intrinsics.toml (evrecon camera TOML) or cameras.txt (COLMAP) beside the depth maps"))?;
    let camera = CameraModel::from_file(&intrinsics, None).map_err(|e| ExportError::input(&intrinsics, e.why))?;
    if camera.distortion != Distortion::None {
        return Err(ExportError::input(
            &intrinsics,
            "has lens distortion: depth maps are read as pinhole images (undistort them, or give the undistorted camera)",
        ));
    }
    files
        .iter()
        .zip(&poses)
        .enumerate()
        .map(|(index, (file, (t_us, world_from_cam)))| {
            let ((w, h), depth) = read_depth(file)?;
            if (w, h) != (camera.width as usize, camera.height as usize) {
                return Err(ExportError::input(file, format!("is {w}x{h}, the intrinsics ({}) {}x{}", intrinsics.display(), camera.width, camera.height)));
            }
            let confidence = depth.iter().map(|d| if d.is_finite() && *d > 0.0 { 1.0 } else { 0.0 }).collect();
            Ok(FrameGeometry { index, t_us: *t_us, camera, cam_from_world: world_from_cam.inverse(), depth, confidence, colors: None })
        })
        .collect()
}

/// The folder's TUM pose file.
fn pose_file(dir: &Path) -> Result<PathBuf, ExportError> {
    for name in ["poses.txt", "groundtruth.txt"] {
        if dir.join(name).is_file() {
            return Ok(dir.join(name));
        }
    }
    let tum: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| ExportError::input(dir, e))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && extension(p) == "tum")
        .collect();
    match tum.as_slice() {
        [one] => Ok(one.clone()),
        [] => Err(ExportError::input(dir, "has no poses.txt, groundtruth.txt or .tum file (TUM `t tx ty tz qx qy qz qw`, world-from-camera)")),
        _ => Err(ExportError::input(dir, format!("has {} .tum files: name the one to use poses.txt", tum.len()))),
    }
}

fn extension(p: &Path) -> String {
    p.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase()
}

/// One depth map: its size and depth in metres.
fn read_depth(file: &Path) -> Result<((usize, usize), Vec<f32>), ExportError> {
    let err = |why: String| ExportError::input(file, why);
    if extension(file) == "png" {
        let image = image::ImageReader::open(file).map_err(|e| err(e.to_string()))?.decode().map_err(|e| err(format!("not a readable PNG: {e}")))?;
        let image::DynamicImage::ImageLuma16(gray) = image else {
            return Err(err(format!("is a {:?} PNG; depth PNGs are 16-bit grayscale in millimetres", image.color())));
        };
        let (w, h) = (gray.width() as usize, gray.height() as usize);
        return Ok(((w, h), gray.into_raw().into_iter().map(|mm| mm as f32 / 1000.0).collect()));
    }
    let mut reader = std::io::BufReader::new(std::fs::File::open(file).map_err(|e| err(e.to_string()))?);
    let bound = std::fs::metadata(file).map_err(|e| err(e.to_string()))?.len().min(MAX_DEPTH_VALUES);
    let (shape, values) = evrecon_core::events::read_float_array(&mut reader, "depth", bound).map_err(err)?;
    let (h, w) = match shape.as_slice() {
        [h, w] | [h, w, 1] | [1, h, w] => (*h, *w),
        s => return Err(err(format!("depth has shape {s:?}, expected [H,W] (or [H,W,1], [1,H,W])"))),
    };
    Ok(((w, h), values))
}

/// Name order with digit runs compared as numbers (`frame2` < `frame10`), so that unpadded
/// frame numbers sort as the frames ran.
fn natural_order(a: &str, b: &str) -> Ordering {
    let (mut a, mut b) = (a, b);
    loop {
        match (a.chars().next(), b.chars().next()) {
            (None, None) => return Ordering::Equal,
            (None, Some(_)) => return Ordering::Less,
            (Some(_), None) => return Ordering::Greater,
            (Some(x), Some(y)) if x.is_ascii_digit() && y.is_ascii_digit() => {
                let da = a.len() - a.trim_start_matches(|c: char| c.is_ascii_digit()).len();
                let db = b.len() - b.trim_start_matches(|c: char| c.is_ascii_digit()).len();
                let (na, nb) = (a[..da].trim_start_matches('0'), b[..db].trim_start_matches('0'));
                let order = na.len().cmp(&nb.len()).then_with(|| na.cmp(nb));
                if order != Ordering::Equal {
                    return order;
                }
                (a, b) = (&a[da..], &b[db..]);
            }
            (Some(x), Some(y)) => {
                if x != y {
                    return x.cmp(&y);
                }
                (a, b) = (&a[x.len_utf8()..], &b[y.len_utf8()..]);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion};

    #[test]
    fn natural_order_compares_numbers_as_numbers() {
        let mut names = vec!["10.png", "2.png", "1.png", "frame_002.npy", "frame_1.npy", "a.png"];
        names.sort_by(|a, b| natural_order(a, b));
        assert_eq!(names, ["1.png", "2.png", "10.png", "a.png", "frame_1.npy", "frame_002.npy"]);
    }

    fn write_npy(path: &Path, h: usize, w: usize, data: &[f32]) {
        let header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({h}, {w}), }}");
        let pad = 64 - (10 + header.len() + 1) % 64;
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend(((header.len() + pad + 1) as u16).to_le_bytes());
        bytes.extend(header.as_bytes());
        bytes.extend(std::iter::repeat_n(b' ', pad));
        bytes.push(b'\n');
        bytes.extend(data.iter().flat_map(|v| v.to_le_bytes()));
        std::fs::write(path, bytes).unwrap();
    }

    /// A folder of 16-bit PNGs and one of .npy read to the same frames: depth in metres, poses
    /// inverted to camera-from-world, times from the TUM file; bad folders name what is wrong.
    #[test]
    fn reads_png_and_npy_depth_folders() {
        let tmp = tempfile::tempdir().unwrap();
        let (w, h) = (8usize, 6usize);
        let depth_mm: Vec<u16> = (0..w * h).map(|i| if i == 5 { 0 } else { 1000 + 10 * i as u16 }).collect();
        let poses = [Isometry3::identity(), Isometry3::from_parts(Translation3::new(0.1, -0.2, 0.3), UnitQuaternion::from_euler_angles(0.01, 0.02, 0.03))];
        let tum: String = poses
            .iter()
            .enumerate()
            .map(|(k, p)| {
                let (t, q) = (p.translation.vector, p.rotation.coords);
                format!("{}.05 {} {} {} {} {} {} {}\n", k, t.x, t.y, t.z, q.x, q.y, q.z, q.w)
            })
            .collect();
        let intrinsics = "width = 8\nheight = 6\nfx = 10.0\nfy = 10.0\ncx = 3.5\ncy = 2.5\n[distortion]\nmodel = \"none\"\n";
        let png_dir = tmp.path().join("png");
        std::fs::create_dir_all(png_dir.join("depth")).unwrap();
        for name in ["0.png", "1.png"] {
            image::ImageBuffer::<image::Luma<u16>, _>::from_raw(w as u32, h as u32, depth_mm.clone()).unwrap().save(png_dir.join("depth").join(name)).unwrap();
        }
        std::fs::write(png_dir.join("poses.txt"), &tum).unwrap();
        std::fs::write(png_dir.join("intrinsics.toml"), intrinsics).unwrap();
        let npy_dir = tmp.path().join("npy");
        std::fs::create_dir_all(&npy_dir).unwrap();
        let metres: Vec<f32> = depth_mm.iter().map(|mm| *mm as f32 / 1000.0).collect();
        for name in ["frame_0.npy", "frame_1.npy"] {
            write_npy(&npy_dir.join(name), h, w, &metres);
        }
        std::fs::write(npy_dir.join("run.tum"), &tum).unwrap();
        // COLMAP puts pixel centres at +0.5.
        std::fs::write(npy_dir.join("cameras.txt"), "1 PINHOLE 8 6 10 10 4 3\n").unwrap();
        let from_png = read_depth_folder(&png_dir).unwrap();
        let from_npy = read_depth_folder(&npy_dir).unwrap();
        for frames in [&from_png, &from_npy] {
            assert_eq!(frames.len(), 2);
            assert_eq!((frames[1].index, frames[1].t_us), (1, 1_050_000));
            assert_eq!(frames[0].depth, metres);
            assert_eq!((frames[0].confidence[5], frames[0].confidence[6]), (0.0, 1.0));
            assert!((frames[1].world_from_cam().translation.vector - poses[1].translation.vector).norm() < 1e-9);
            assert!(frames[1].world_from_cam().rotation.angle_to(&poses[1].rotation) < 1e-9);
        }
        assert_eq!(from_png[0].camera, from_npy[0].camera);

        std::fs::write(npy_dir.join("run.tum"), tum.lines().next().unwrap()).unwrap();
        let err = read_depth_folder(&npy_dir).unwrap_err();
        assert!(err.path.ends_with("run.tum") && err.why.contains("1 poses for 2 depth maps"), "{err:?}");
        std::fs::write(npy_dir.join("run.tum"), &tum).unwrap();
        std::fs::write(npy_dir.join("cameras.txt"), "1 PINHOLE 9 6 10 10 4 3\n").unwrap();
        let err = read_depth_folder(&npy_dir).unwrap_err();
        assert!(err.path.ends_with("frame_0.npy") && err.why.contains("is 8x6") && err.why.contains("9x6"), "{err:?}");
        std::fs::remove_file(npy_dir.join("cameras.txt")).unwrap();
        let err = read_depth_folder(&npy_dir).unwrap_err();
        assert!(err.why.contains("no intrinsics.toml"), "{err:?}");
        let eight_bit = png_dir.join("depth").join("1.png");
        image::GrayImage::new(w as u32, h as u32).save(&eight_bit).unwrap();
        let err = read_depth_folder(&png_dir).unwrap_err();
        assert!(err.path.ends_with("1.png") && err.why.contains("16-bit"), "{err:?}");
    }
}
