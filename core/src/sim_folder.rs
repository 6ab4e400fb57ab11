//! Reading a simulator folder back: the ground truth (`frames.txt`, `depth/*.npy`, `poses.txt`,
//! `intrinsics.toml`, `mesh.ply`) as [`FrameGeometry`] for fusion checks and evaluation.

use std::path::{Path, PathBuf};

use crate::calib::CameraModel;
use crate::geometry::{FrameGeometry, parse_tum};

/// A simulator output folder, opened (file list and poses read; depth maps load per frame).
#[derive(Clone, Debug)]
pub struct SimFolder {
    /// The folder.
    pub dir: PathBuf,
    /// Intrinsics of the frames and depth maps.
    pub camera: CameraModel,
    /// Per frame: timestamp, RGB PNG path, depth `.npy` path, world-to-camera pose.
    pub frames: Vec<SimFrame>,
}

/// One ground-truth frame of a simulator folder.
#[derive(Clone, Debug)]
pub struct SimFrame {
    /// Timestamp (microseconds).
    pub t_us: i64,
    /// RGB frame.
    pub rgb: PathBuf,
    /// Metric depth, f32 `.npy` (0 = sky).
    pub depth: PathBuf,
    /// World-to-camera pose.
    pub cam_from_world: nalgebra::Isometry3<f64>,
}

/// A simulator folder that could not be read (the user's input).
pub type FolderError = crate::file_error::FileError;

fn err(path: &Path, why: impl std::fmt::Display) -> FolderError {
    FolderError::input(path, why)
}

impl SimFolder {
    /// True when `dir` looks like a simulator folder (has `frames.txt`, `poses.txt`, `intrinsics.toml`).
    pub fn is_sim_folder(dir: &Path) -> bool {
        dir.is_dir() && ["frames.txt", "poses.txt", "intrinsics.toml"].iter().all(|f| dir.join(f).is_file())
    }

    /// Opens a simulator folder.
    pub fn open(dir: &Path) -> Result<SimFolder, FolderError> {
        let read = |name: &str| -> Result<String, FolderError> {
            let p = dir.join(name);
            std::fs::read_to_string(&p).map_err(|e| err(&p, format!("{e} (is {} a simulator folder?)", dir.display())))
        };
        let intr_path = dir.join("intrinsics.toml");
        let camera: CameraModel = toml::from_str(&read("intrinsics.toml")?).map_err(|e| err(&intr_path, e))?;
        camera.validate(&intr_path, None).map_err(|e| err(&intr_path, e.why))?;
        let poses_path = dir.join("poses.txt");
        let poses = parse_tum(&read("poses.txt")?).map_err(|e| err(&poses_path, e))?;
        let frames_path = dir.join("frames.txt");
        let mut frames = Vec::new();
        for (n, line) in read("frames.txt")?.lines().enumerate() {
            let line = line.trim();
            if line.is_empty() || line.starts_with('#') {
                continue;
            }
            let mut it = line.split_whitespace();
            let (Some(t), Some(rel), None) = (it.next(), it.next(), it.next()) else {
                return Err(err(&frames_path, format!("line {}: expected `t_us path`", n + 1)));
            };
            let t_us: i64 = t.parse().map_err(|e| err(&frames_path, format!("line {}: {e}", n + 1)))?;
            let rgb = dir.join(rel);
            let stem = Path::new(rel).file_stem().ok_or_else(|| err(&frames_path, format!("line {}: no file name", n + 1)))?;
            let depth = dir.join("depth").join(stem).with_extension("npy");
            let k = frames.len();
            let Some(&(pt, pose)) = poses.get(k) else {
                return Err(err(&poses_path, format!("has {} poses but frames.txt lists more frames", poses.len())));
            };
            if pt != t_us {
                return Err(err(&poses_path, format!("pose {k} is at {pt} us but frame {k} at {t_us} us")));
            }
            frames.push(SimFrame { t_us, rgb, depth, cam_from_world: pose.inverse() });
        }
        if frames.is_empty() {
            return Err(err(&frames_path, "lists no frames"));
        }
        Ok(SimFolder { dir: dir.to_path_buf(), camera, frames })
    }

    /// The folder's event file (`events.raw`, `events.txt` or `events.h5`, the first present).
    pub fn events_file(&self) -> Result<PathBuf, FolderError> {
        ["events.raw", "events.txt", "events.h5"]
            .iter()
            .map(|n| self.dir.join(n))
            .find(|p| p.is_file())
            .ok_or_else(|| err(&self.dir, "no events.raw, events.txt or events.h5"))
    }

    /// The ground-truth geometry of frame `i`: metric depth, confidence 1 where depth is valid,
    /// RGB colours.
    pub fn load_frame(&self, i: usize) -> Result<FrameGeometry, FolderError> {
        let f = &self.frames[i];
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let depth = read_npy_f32(&f.depth, h, w)?;
        let img = image::open(&f.rgb).map_err(|e| err(&f.rgb, e))?.to_rgb8();
        if img.width() as usize != w || img.height() as usize != h {
            return Err(err(&f.rgb, format!("is {}x{}, intrinsics say {w}x{h}", img.width(), img.height())));
        }
        let colors = img.pixels().map(|p| p.0).collect();
        let confidence = depth.iter().map(|d| if d.is_finite() && *d > 0.0 { 1.0 } else { 0.0 }).collect();
        Ok(FrameGeometry { index: i, t_us: f.t_us, camera: self.camera, cam_from_world: f.cam_from_world, depth, confidence, colors: Some(colors) })
    }
}

/// Reads a `.npy` of shape (h, w) (as [`write_npy_f32`] writes it; any numeric dtype, as f32)
/// through the one npy reader, [`crate::events::read_float_array`].
pub fn read_npy_f32(path: &Path, h: usize, w: usize) -> Result<Vec<f32>, FolderError> {
    let file = std::fs::File::open(path).map_err(|e| err(path, e))?;
    let mut r = std::io::BufReader::new(file);
    let (shape, values) = crate::events::read_float_array(&mut r, "depth", (h * w) as u64).map_err(|e| err(path, e))?;
    if shape != [h, w] {
        return Err(err(path, format!("expected shape ({h}, {w}), the file holds {shape:?}")));
    }
    let mut rest = [0u8; 1];
    if std::io::Read::read(&mut r, &mut rest).map_err(|e| err(path, e))? != 0 {
        return Err(err(path, format!("bytes after the ({h}, {w}) array: a cut or concatenated file")));
    }
    Ok(values)
}

/// Writes a little-endian f32 `.npy` of shape (h, w).
pub fn write_npy_f32(out: &mut impl std::io::Write, data: &[f32], h: usize, w: usize) -> std::io::Result<()> {
    let mut header = format!("{{'descr': '<f4', 'fortran_order': False, 'shape': ({h}, {w}), }}");
    while (10 + header.len() + 1) % 64 != 0 {
        header.push(' ');
    }
    header.push('\n');
    out.write_all(b"\x93NUMPY\x01\x00")?;
    out.write_all(&(header.len() as u16).to_le_bytes())?;
    out.write_all(header.as_bytes())?;
    let mut bytes = Vec::with_capacity(data.len() * 4);
    for v in data {
        bytes.extend_from_slice(&v.to_le_bytes());
    }
    out.write_all(&bytes)
}
