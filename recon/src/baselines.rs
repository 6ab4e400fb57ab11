//! The trivial predictors every model number is reported beside (`model-training.md`): a
//! per-pixel depth prior (the mean normalised depth map of a training set), static cameras and
//! constant velocity. A model that does not beat them on the same frames does not read its
//! input, however good its metrics look.

use std::path::Path;

use evrecon_core::file_error::FileError;
use nalgebra::Isometry3;

use crate::metrics::trajectory_metrics;

/// File name of a model directory's depth prior (the training set's mean normalised depth).
pub const DEPTH_PRIOR_FILE: &str = "depth_prior.npy";

/// The mean of normalised depth maps per pixel: each frame divided by the median of its valid
/// depths (so a prior carries layout, not scale), then averaged over the frames where the pixel
/// is valid. As a prediction it is scaled like any model's (median alignment).
#[derive(Clone, Debug)]
pub struct DepthPrior {
    width: usize,
    height: usize,
    sum: Vec<f64>,
    count: Vec<u32>,
    frames: usize,
}

/// The median of the positive finite values (`None` if there are none).
fn median_valid(depth: &[f32]) -> Option<f64> {
    let mut v: Vec<f32> = depth.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
    if v.is_empty() {
        return None;
    }
    let k = v.len() / 2;
    let (_, m, _) = v.select_nth_unstable_by(k, f32::total_cmp);
    Some(*m as f64)
}

/// Nearest-pixel resampling of a `sw` x `sh` map to `dw` x `dh` through normalised image
/// coordinates (a prior is a layout, so aspect changes stretch it).
fn resample(src: &[f32], sw: usize, sh: usize, dw: usize, dh: usize) -> Vec<f32> {
    if (sw, sh) == (dw, dh) {
        return src.to_vec();
    }
    let mut out = Vec::with_capacity(dw * dh);
    for y in 0..dh {
        let sy = (((y as f64 + 0.5) * sh as f64 / dh as f64) as usize).min(sh - 1);
        for x in 0..dw {
            let sx = (((x as f64 + 0.5) * sw as f64 / dw as f64) as usize).min(sw - 1);
            out.push(src[sy * sw + sx]);
        }
    }
    out
}

impl DepthPrior {
    /// An empty prior on a `width` x `height` grid.
    pub fn new(width: usize, height: usize) -> Self {
        assert!(width > 0 && height > 0, "a depth prior needs a non-empty grid");
        DepthPrior { width, height, sum: vec![0.0; width * height], count: vec![0; width * height], frames: 0 }
    }

    /// Grid width.
    pub fn width(&self) -> usize {
        self.width
    }

    /// Grid height.
    pub fn height(&self) -> usize {
        self.height
    }

    /// Frames averaged so far.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Adds one metric depth map of `w` x `h` (0 or non-finite = no depth), resampled to the
    /// prior's grid. Frames without any valid depth are skipped (returns false).
    pub fn add(&mut self, depth: &[f32], w: usize, h: usize) -> bool {
        assert_eq!(depth.len(), w * h, "depth map size");
        let Some(med) = median_valid(depth) else { return false };
        let d = resample(depth, w, h, self.width, self.height);
        for (i, v) in d.iter().enumerate() {
            if v.is_finite() && *v > 0.0 {
                self.sum[i] += *v as f64 / med;
                self.count[i] += 1;
            }
        }
        self.frames += 1;
        true
    }

    /// Merges another prior of the same grid.
    pub fn merge(&mut self, other: &DepthPrior) {
        assert_eq!((self.width, self.height), (other.width, other.height), "prior grids differ");
        for i in 0..self.sum.len() {
            self.sum[i] += other.sum[i];
            self.count[i] += other.count[i];
        }
        self.frames += other.frames;
    }

    /// The mean map on the prior's grid; pixels never valid (sky in every frame) get 0, so a
    /// prediction made from it leaves them out like the sky.
    pub fn mean_map(&self) -> Vec<f32> {
        self.sum.iter().zip(&self.count).map(|(s, &n)| if n == 0 { 0.0 } else { (s / n as f64) as f32 }).collect()
    }

    /// The prior as a prediction for a `w` x `h` frame (normalised units: scale it like a
    /// model's prediction before scoring).
    pub fn predict(&self, w: usize, h: usize) -> Vec<f32> {
        resample(&self.mean_map(), self.width, self.height, w, h)
    }

    /// Writes the mean map as an `[H, W]` float32 `.npy` (numpy reads it), atomically.
    pub fn write(&self, path: &Path) -> Result<(), FileError> {
        let mut bytes = Vec::new();
        evrecon_core::sim_folder::write_npy_f32(&mut bytes, &self.mean_map(), self.height, self.width).map_err(|e| FileError::output(path, e))?;
        evrecon_core::tensor_file::write_atomic(path, &bytes)
    }

    /// Reads a prior written by [`DepthPrior::write`] (one frame's weight per pixel).
    pub fn read(path: &Path) -> Result<DepthPrior, FileError> {
        let file = std::fs::File::open(path).map_err(|e| FileError::input(path, e))?;
        // Through the one npy reader; a prior is at most 2^24 pixels.
        let (shape, map) =
            evrecon_core::events::read_float_array(&mut std::io::BufReader::new(file), "depth prior", 1 << 24).map_err(|e| FileError::input(path, e))?;
        let [h, w] = shape[..] else {
            return Err(FileError::input(path, format!("a depth prior is a 2-D array, this one has shape {shape:?}")));
        };
        if h == 0 || w == 0 {
            return Err(FileError::input(path, format!("an empty depth prior ({h} x {w})")));
        }
        if map.iter().any(|v| !v.is_finite() || *v < 0.0) {
            return Err(FileError::input(path, "a depth prior holds negative or non-finite values"));
        }
        let count: Vec<u32> = map.iter().map(|&v| (v > 0.0) as u32).collect();
        Ok(DepthPrior { width: w, height: h, sum: map.iter().map(|&v| v as f64).collect(), count, frames: 1 })
    }
}

/// ATE of cameras that never move: the RMS distance of the ground-truth centres to their mean
/// (the best a single position can do). `None` for no poses.
pub fn static_camera_ate(gt_world_from_cam: &[Isometry3<f64>]) -> Option<f64> {
    if gt_world_from_cam.is_empty() {
        return None;
    }
    let n = gt_world_from_cam.len() as f64;
    let mean = gt_world_from_cam.iter().fold(nalgebra::Vector3::zeros(), |a, p| a + p.translation.vector) / n;
    Some((gt_world_from_cam.iter().map(|p| (p.translation.vector - mean).norm_squared()).sum::<f64>() / n).sqrt())
}

/// Constant velocity from the first two ground-truth poses: pose i = pose 0 * (pose 0^-1 pose 1)^i.
pub fn constant_velocity(gt_world_from_cam: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    let Some(first) = gt_world_from_cam.first() else { return Vec::new() };
    let Some(second) = gt_world_from_cam.get(1) else { return vec![*first] };
    let step = first.inverse() * second;
    let mut pose = *first;
    let mut out = Vec::with_capacity(gt_world_from_cam.len());
    for _ in 0..gt_world_from_cam.len() {
        out.push(pose);
        pose *= step;
    }
    out
}

/// ATE (after the same Sim(3) alignment as a model's) of the constant-velocity baseline; when
/// the first two poses coincide it is the static baseline.
pub fn constant_velocity_ate(gt_world_from_cam: &[Isometry3<f64>]) -> Option<f64> {
    let est = constant_velocity(gt_world_from_cam);
    let moved = est.windows(2).any(|w| (w[1].translation.vector - w[0].translation.vector).norm() > 1e-12);
    if !moved {
        return static_camera_ate(gt_world_from_cam);
    }
    trajectory_metrics(&est, gt_world_from_cam).map(|t| t.ate).or_else(|| static_camera_ate(gt_world_from_cam))
}

/// A pixel permutation of a frame (same seed, same permutation): the "shuffled events"
/// baseline input keeps each frame's event counts and values but none of their layout.
pub fn shuffle_pixels(channels: &mut [f32], pixels: usize, seed: u64) {
    use rand::SeedableRng;
    use rand::seq::SliceRandom;
    assert!(pixels > 0 && channels.len().is_multiple_of(pixels), "channels x pixels");
    let mut perm: Vec<usize> = (0..pixels).collect();
    perm.shuffle(&mut rand_chacha::ChaCha8Rng::seed_from_u64(seed));
    for plane in channels.chunks_mut(pixels) {
        let src = plane.to_vec();
        for (dst, &s) in plane.iter_mut().zip(&perm) {
            *dst = src[s];
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn the_prior_is_the_mean_of_median_normalised_maps() {
        let mut p = DepthPrior::new(2, 1);
        // Frame A: [2, 4] (median of {2, 4} picks 4: k = 1) -> [0.5, 1]; frame B: [3, 0] -> [1, -].
        assert!(p.add(&[2.0, 4.0], 2, 1));
        assert!(p.add(&[3.0, 0.0], 2, 1));
        assert!(!p.add(&[0.0, f32::NAN], 2, 1), "a frame without depth is skipped");
        assert_eq!(p.frames(), 2);
        assert_eq!(p.mean_map(), vec![0.75, 1.0]);
        // Resampled to 4 x 2: each prior pixel covers a 2 x 2 block.
        assert_eq!(p.predict(4, 2), vec![0.75, 0.75, 1.0, 1.0, 0.75, 0.75, 1.0, 1.0]);
        let dir = std::env::temp_dir().join(format!("evrecon-prior-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join(DEPTH_PRIOR_FILE);
        p.write(&f).unwrap();
        let back = DepthPrior::read(&f).unwrap();
        assert_eq!(back.mean_map(), p.mean_map());
        std::fs::write(&f, b"\x93NUMPY garbage").unwrap();
        assert!(DepthPrior::read(&f).is_err());
        std::fs::remove_dir_all(&dir).unwrap();
    }

    #[test]
    fn static_and_constant_velocity_baselines_on_known_paths() {
        let line: Vec<Isometry3<f64>> = (0..5).map(|i| Isometry3::from_parts(Translation3::new(i as f64, 0.0, 0.0), UnitQuaternion::identity())).collect();
        // Centres 0..4 around 2: RMS of (4 + 1 + 0 + 1 + 4) / 5 = 2.
        assert!((static_camera_ate(&line).unwrap() - 2f64.sqrt()).abs() < 1e-12);
        // A straight line at constant speed is what constant velocity predicts exactly.
        assert!(constant_velocity_ate(&line).unwrap() < 1e-9);
        // A path that turns back: constant velocity overshoots.
        let mut back = line.clone();
        back[3] = line[1];
        back[4] = line[0];
        assert!(constant_velocity_ate(&back).unwrap() > 0.3);
        // Constant velocity composes the first step, rotation included.
        let turn = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.1);
        let gt = vec![Isometry3::identity(), Isometry3::from_parts(Translation3::new(1.0, 0.0, 0.0), turn), Isometry3::identity()];
        let cv = constant_velocity(&gt);
        assert!((cv[2].rotation.angle() - 0.2).abs() < 1e-12);
        // A camera that does not move: both baselines are 0.
        let still = vec![Isometry3::identity(); 4];
        assert_eq!(static_camera_ate(&still), Some(0.0));
        assert_eq!(constant_velocity_ate(&still), Some(0.0));
    }

    #[test]
    fn shuffling_keeps_values_and_moves_pixels() {
        let mut frame: Vec<f32> = (0..200).map(|i| i as f32).collect(); // 2 channels x 100 pixels
        shuffle_pixels(&mut frame, 100, 7);
        let mut sorted = frame[..100].to_vec();
        sorted.sort_by(f32::total_cmp);
        assert_eq!(sorted, (0..100).map(|i| i as f32).collect::<Vec<_>>());
        // The same permutation in both channels.
        assert!((0..100).all(|i| frame[100 + i] == frame[i] + 100.0));
        assert!((0..100).filter(|&i| frame[i] == i as f32).count() < 10);
    }
}
