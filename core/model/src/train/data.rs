//! Training data from simulator folders: per frame the RGB image (teacher input), the event
//! frame of the window that ends at the frame (student input), metric depth and the camera,
//! all at the network's input size through the same resize-and-crop mapping `reconstruct`
//! uses, so the model trains on what it will see.

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use nalgebra::{Isometry3, Point3};

use crate::preprocess::{Rgb8, open_rgb, resize_bicubic};
use evrecon_core::calib::{CameraModel, InputMapping};
use evrecon_core::repr::{FrameBuilder, Representation, WindowSchedule, Windows};
use evrecon_core::sim_folder::{SimFolder, read_npy_f32};

/// One frame at network size.
#[derive(Clone, Debug)]
pub struct TrainingFrame {
    /// RGB in [0, 1], channel-major [3, H, W].
    pub rgb: Vec<f32>,
    /// Event frame, channel-major [3, H, W].
    pub events: Vec<f32>,
    /// Metric depth [H, W], 0 where invalid (sky).
    pub depth: Vec<f32>,
    /// World-to-camera pose.
    pub cam_from_world: Isometry3<f64>,
}

/// The frames of one recording (simulator folder) at network size.
#[derive(Clone, Debug)]
pub struct TrainingRecording {
    /// Where it came from.
    pub dir: PathBuf,
    /// Intrinsics at network size.
    pub camera: CameraModel,
    /// Frames in time order.
    pub frames: Vec<TrainingFrame>,
}

/// Training data that cannot be read, naming the file (the user's input).
pub type DataError = evrecon_core::file_error::FileError;

fn data_err(path: &Path, why: impl std::fmt::Display) -> DataError {
    DataError::input(path, why)
}

/// Resizes and centre-crops an RGB image with [`InputMapping::cover`]'s geometry (bicubic,
/// PIL's filter), to [3, H, W] in [0, 1].
pub fn map_rgb(img: &Rgb8, mapping: &InputMapping) -> Vec<f32> {
    let rw = (img.width as f64 * mapping.scale).round().max(mapping.width as f64) as usize;
    let rh = (img.height as f64 * mapping.scale).round().max(mapping.height as f64) as usize;
    let r = resize_bicubic(img, rw, rh);
    let (w, h) = (mapping.width as usize, mapping.height as usize);
    let (x0, y0) = ((rw - w) / 2, (rh - h) / 2);
    let mut out = vec![0f32; 3 * w * h];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                out[(c * h + y) * w + x] = r.data[((y0 + y) * rw + x0 + x) * 3 + c] as f32 / 255.0;
            }
        }
    }
    out
}

/// Nearest-neighbour depth at each output pixel's centre under `mapping`.
pub fn map_depth(depth: &[f32], src_w: usize, src_h: usize, mapping: &InputMapping) -> Vec<f32> {
    let (w, h) = (mapping.width as usize, mapping.height as usize);
    let mut out = vec![0f32; w * h];
    for y in 0..h {
        let sy = (((y as f64 + 0.5 + mapping.crop_y) / mapping.scale).floor() as usize).min(src_h - 1);
        for x in 0..w {
            let sx = (((x as f64 + 0.5 + mapping.crop_x) / mapping.scale).floor() as usize).min(src_w - 1);
            let d = depth[sy * src_w + sx];
            out[y * w + x] = if d.is_finite() && d > 0.0 { d } else { 0.0 };
        }
    }
    out
}

impl TrainingRecording {
    /// Loads a simulator folder at `width x height`: frame k (k >= 1) pairs the RGB image and
    /// depth at `t_k` with the event frame of the window `[t_k - window, t_k)`.
    pub fn from_sim_folder(dir: &Path, width: u32, height: u32, window_us: i64, representation: Representation) -> Result<Self, DataError> {
        let sim = SimFolder::open(dir).map_err(|e| data_err(&e.path, e.why))?;
        let (sw, sh) = (sim.camera.width, sim.camera.height);
        let mapping = InputMapping::cover(sw, sh, width, height);
        let camera = mapping.output_camera(&sim.camera, true);
        let events_path = sim.events_file().map_err(|e| data_err(&e.path, e.why))?;
        let stream = evrecon_core::events::open(&events_path).map_err(|e| data_err(&events_path, e))?;
        let map = mapping.pixel_map(sw, sh, Some(&sim.camera));
        let mut builder = FrameBuilder::new(representation, map);
        let t0 = sim.frames[0].t_us;
        let schedule = WindowSchedule::FixedRate { length_us: window_us, start_us: Some(t0), end_us: None };
        let mut windows = Windows::new(stream, schedule);
        let mut event_frames = Vec::new();
        while let Some(w) = windows.next_window().map_err(|e| data_err(&events_path, e))? {
            event_frames.push(builder.build(&w.events, w.t_start_us, w.t_end_us));
        }
        let mut frames = Vec::new();
        for f in sim.frames.iter().skip(1) {
            // The window that ends at this frame.
            let Some(ev) = event_frames.iter().find(|e| e.t_end_us == f.t_us) else { continue };
            let rgb = open_rgb(&f.rgb)?;
            let depth = read_npy_f32(&f.depth, sh as usize, sw as usize).map_err(|e| data_err(&e.path, e.why))?;
            frames.push(TrainingFrame {
                rgb: map_rgb(&rgb, &mapping),
                events: ev.data.clone(),
                depth: map_depth(&depth, sw as usize, sh as usize, &mapping),
                cam_from_world: f.cam_from_world,
            });
        }
        if frames.is_empty() {
            return Err(data_err(
                dir,
                format!("no frame time matches the end of a {} ms event window: simulate with --fps {}", window_us / 1000, 1e6 / window_us as f64),
            ));
        }
        Ok(TrainingRecording { dir: dir.to_path_buf(), camera, frames })
    }

    /// Start indices of the sequences of `len` frames, `stride` apart.
    pub fn sequence_starts(&self, len: usize, stride: usize) -> Vec<usize> {
        if self.frames.len() < len {
            return Vec::new();
        }
        (0..=self.frames.len() - len).step_by(stride.max(1)).collect()
    }
}

/// One training sequence as tensors, with the ground truth in VGGT's convention: the first
/// camera is the world, and the scene is scaled so the mean distance of valid points to it
/// is 1.
pub struct SequenceBatch {
    /// [1, S, 3, H, W].
    pub rgb: Tensor,
    /// [1, S, 3, H, W].
    pub events: Tensor,
    /// Normalised depth [S, H, W, 1].
    pub depth: Tensor,
    /// Normalised points in the first camera's frame [S, H, W, 3].
    pub points: Tensor,
    /// 1 where depth is valid [S, H, W].
    pub mask: Tensor,
    /// Pose encodings [1, S, 9] (T, quaternion xyzw, fov_h, fov_w).
    pub pose_enc: Tensor,
    /// Pixel rays of the intrinsics `((x - cx) / fx, (y - cy) / fy, 1)` [H, W, 3], to compose
    /// points from depth.
    pub rays: Tensor,
    /// The metric-to-normalised scale divisor.
    pub scale: f64,
}

/// How a training sequence is transformed before it reaches the network: augmentations that
/// keep a network from learning depth from pixel position alone (a street's road is always at
/// the bottom) or from one contrast sign.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct Augmentation {
    /// Mirrored left-right.
    pub flip_x: bool,
    /// Upside down.
    pub flip_y: bool,
    /// Event polarities swapped (a scene of inverted contrast; RGB unchanged).
    pub swap_polarity: bool,
}

/// Frame `f` reflected along x and / or y, as seen by a reflected camera in a reflected world:
/// images and depth flipped, the pose conjugated by the reflection `F = diag(+-1, +-1, 1)`
/// (`R' = F R F`, `t' = F t`, still a rotation), so points, depth and poses stay consistent.
/// Both flips together are the rotation by 180 degrees about the optical axis.
fn reflected(f: &TrainingFrame, w: usize, h: usize, aug: Augmentation) -> TrainingFrame {
    let flip = |data: &[f32], channels: usize| -> Vec<f32> {
        let mut out = vec![0f32; data.len()];
        for c in 0..channels {
            for y in 0..h {
                let sy = if aug.flip_y { h - 1 - y } else { y };
                let (dst, src) = ((c * h + y) * w, (c * h + sy) * w);
                for x in 0..w {
                    let sx = if aug.flip_x { w - 1 - x } else { x };
                    out[dst + x] = data[src + sx];
                }
            }
        }
        out
    };
    let sign = |flipped: bool| if flipped { -1.0 } else { 1.0 };
    let reflect = nalgebra::Matrix3::from_diagonal(&nalgebra::Vector3::new(sign(aug.flip_x), sign(aug.flip_y), 1.0));
    let r = f.cam_from_world.rotation.to_rotation_matrix().into_inner();
    let r = nalgebra::Rotation3::from_matrix_unchecked(reflect * r * reflect);
    let t = reflect * f.cam_from_world.translation.vector;
    let mut events = flip(&f.events, 3);
    if aug.swap_polarity {
        // Tencode and the polarity-split representations keep positive events in the first
        // channel and negative ones in the third.
        let n = w * h;
        let (first, rest) = events.split_at_mut(n);
        first.swap_with_slice(&mut rest[n..2 * n]);
    }
    TrainingFrame {
        rgb: flip(&f.rgb, 3),
        events,
        depth: flip(&f.depth, 1),
        cam_from_world: Isometry3::from_parts(nalgebra::Translation3::from(t), nalgebra::UnitQuaternion::from_rotation_matrix(&r)),
    }
}

/// VGGT's `extri_intri_to_pose_encoding` for one camera.
pub fn pose_encoding(cam_from_world: &Isometry3<f64>, camera: &CameraModel) -> [f64; 9] {
    let t = cam_from_world.translation.vector;
    let q = cam_from_world.rotation.quaternion();
    let fov_h = 2.0 * ((camera.height as f64 / 2.0) / camera.fy).atan();
    let fov_w = 2.0 * ((camera.width as f64 / 2.0) / camera.fx).atan();
    [t.x, t.y, t.z, q.i, q.j, q.k, q.w, fov_h, fov_w]
}

impl SequenceBatch {
    /// Frames `[start, start + len)` of a recording, in `dtype`.
    pub fn new(rec: &TrainingRecording, start: usize, len: usize, dtype: DType, device: &Device) -> candle_core::Result<Self> {
        Self::augmented(rec, start, len, Augmentation::default(), dtype, device)
    }

    /// As [`SequenceBatch::new`], transformed by `aug` (see [`Augmentation`]).
    pub fn augmented(rec: &TrainingRecording, start: usize, len: usize, aug: Augmentation, dtype: DType, device: &Device) -> candle_core::Result<Self> {
        let mut cam = rec.camera;
        let (w, h) = (cam.width as usize, cam.height as usize);
        let transformed: Vec<TrainingFrame>;
        let frames = if aug == Augmentation::default() {
            &rec.frames[start..start + len]
        } else {
            // x' = w - 1 - x maps the principal point to w - 1 - cx (and y alike).
            if aug.flip_x {
                cam.cx = (w - 1) as f64 - cam.cx;
            }
            if aug.flip_y {
                cam.cy = (h - 1) as f64 - cam.cy;
            }
            transformed = rec.frames[start..start + len].iter().map(|f| reflected(f, w, h, aug)).collect();
            &transformed[..]
        };
        let cam = &cam;
        let first_from_world = frames[0].cam_from_world;
        // Points of every frame in the first camera's frame, and their mean distance.
        let mut points = vec![0f32; len * h * w * 3];
        let mut mask = vec![0f32; len * h * w];
        let (mut sum, mut n) = (0f64, 0usize);
        for (i, f) in frames.iter().enumerate() {
            let first_from_cam = first_from_world * f.cam_from_world.inverse();
            for y in 0..h {
                for x in 0..w {
                    let d = f.depth[y * w + x] as f64;
                    if d <= 0.0 {
                        continue;
                    }
                    let pc = Point3::new((x as f64 - cam.cx) / cam.fx * d, (y as f64 - cam.cy) / cam.fy * d, d);
                    let p = first_from_cam * pc;
                    let k = (i * h + y) * w + x;
                    points[k * 3..k * 3 + 3].copy_from_slice(&[p.x as f32, p.y as f32, p.z as f32]);
                    mask[k] = 1.0;
                    sum += p.coords.norm();
                    n += 1;
                }
            }
        }
        let scale = if n > 0 && sum > 0.0 { sum / n as f64 } else { 1.0 };
        let depth: Vec<f32> = frames.iter().flat_map(|f| f.depth.iter().map(|d| (*d as f64 / scale) as f32)).collect();
        for p in &mut points {
            *p = (*p as f64 / scale) as f32;
        }
        let mut enc = Vec::with_capacity(len * 9);
        for f in frames {
            let mut rel = f.cam_from_world * first_from_world.inverse();
            rel.translation.vector /= scale;
            enc.extend(pose_encoding(&rel, cam).map(|v| v as f32));
        }
        let rays: Vec<f32> = (0..h * w).flat_map(|k| [((k % w) as f64 - cam.cx) / cam.fx, ((k / w) as f64 - cam.cy) / cam.fy, 1.0].map(|v| v as f32)).collect();
        let image = |pick: fn(&TrainingFrame) -> &Vec<f32>| -> candle_core::Result<Tensor> {
            let data: Vec<f32> = frames.iter().flat_map(|f| pick(f).iter().copied()).collect();
            Tensor::from_vec(data, (1, len, 3, h, w), device)?.to_dtype(dtype)
        };
        Ok(SequenceBatch {
            rgb: image(|f| &f.rgb)?,
            events: image(|f| &f.events)?,
            depth: Tensor::from_vec(depth, (len, h, w, 1), device)?.to_dtype(dtype)?,
            points: Tensor::from_vec(points, (len, h, w, 3), device)?.to_dtype(dtype)?,
            mask: Tensor::from_vec(mask, (len, h, w), device)?.to_dtype(dtype)?,
            pose_enc: Tensor::from_vec(enc, (1, len, 9), device)?.to_dtype(dtype)?,
            rays: Tensor::from_vec(rays, (h, w, 3), device)?.to_dtype(dtype)?,
            scale,
        })
    }
}
