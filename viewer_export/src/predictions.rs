//! `predictions.safetensors`: the per-frame geometry the scene was fused from (depth,
//! confidence, world-to-camera extrinsics, intrinsics, timestamps, frame indices, all frames
//! stacked), so that re-fusing, re-exporting or evaluating never re-runs the network.
//!
//! Tensors: `depth` f32 [N,H,W], `confidence` f32 [N,H,W], `extrinsic` f64 [N,3,4]
//! (cam_from_world, OpenCV), `intrinsic` f64 [N,3,3], `t_us` i64 [N], `frame_index` i64 [N].
//! Metadata: one key, `evrecon`, holding `{"format": "evrecon-predictions-1", "source": ...}`
//! (one key because safetensors writes its metadata map in hash order, and one entry keeps
//! the bytes deterministic).

use std::collections::HashMap;
use std::path::Path;

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::geometry::FrameGeometry;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{ExportError, write_atomic};

const FORMAT: &str = "evrecon-predictions-1";

/// Writes the frames' geometry (all frames must share one size).
pub fn write_predictions(path: &Path, frames: &[FrameGeometry], source: &str) -> Result<(), ExportError> {
    let first = frames.first().ok_or_else(|| ExportError::new(path, "no frames to write"))?;
    let (w, h) = (first.width(), first.height());
    if let Some(f) = frames.iter().find(|f| f.width() != w || f.height() != h) {
        return Err(ExportError::new(path, format!("frame {} is {}x{}, the others {w}x{h}", f.index, f.width(), f.height())));
    }
    let n = frames.len();
    let mut depth = Vec::with_capacity(n * w * h * 4);
    let mut conf = Vec::with_capacity(n * w * h * 4);
    let mut ext = Vec::with_capacity(n * 12 * 8);
    let mut intr = Vec::with_capacity(n * 9 * 8);
    let mut t = Vec::with_capacity(n * 8);
    let mut idx = Vec::with_capacity(n * 8);
    for f in frames {
        depth.extend_from_slice(bytemuck::cast_slice(&f.depth));
        conf.extend_from_slice(bytemuck::cast_slice(&f.confidence));
        let m = f.cam_from_world.to_homogeneous();
        for r in 0..3 {
            for c in 0..4 {
                ext.extend_from_slice(&m[(r, c)].to_le_bytes());
            }
        }
        let k = f.camera.k();
        for r in 0..3 {
            for c in 0..3 {
                intr.extend_from_slice(&k[(r, c)].to_le_bytes());
            }
        }
        t.extend_from_slice(&f.t_us.to_le_bytes());
        idx.extend_from_slice(&(f.index as i64).to_le_bytes());
    }
    fn view<'a>(path: &Path, dtype: Dtype, shape: Vec<usize>, data: &'a [u8]) -> Result<TensorView<'a>, ExportError> {
        TensorView::new(dtype, shape, data).map_err(|e| ExportError::new(path, e))
    }
    let tensors = vec![
        ("confidence", view(path, Dtype::F32, vec![n, h, w], &conf)?),
        ("depth", view(path, Dtype::F32, vec![n, h, w], &depth)?),
        ("extrinsic", view(path, Dtype::F64, vec![n, 3, 4], &ext)?),
        ("frame_index", view(path, Dtype::I64, vec![n], &idx)?),
        ("intrinsic", view(path, Dtype::F64, vec![n, 3, 3], &intr)?),
        ("t_us", view(path, Dtype::I64, vec![n], &t)?),
    ];
    let info = serde_json::json!({ "format": FORMAT, "source": source }).to_string();
    let meta = HashMap::from([("evrecon".to_string(), info)]);
    let bytes = safetensors::serialize(tensors, Some(meta)).map_err(|e| ExportError::new(path, e))?;
    write_atomic(path, |w| std::io::Write::write_all(w, &bytes))
}

/// Reads a predictions file back (colours are not stored).
pub fn read_predictions(path: &Path) -> Result<(Vec<FrameGeometry>, String), ExportError> {
    let err = |why: String| ExportError::new(path, why);
    let bytes = std::fs::read(path).map_err(|e| err(e.to_string()))?;
    let (_, meta) = SafeTensors::read_metadata(&bytes).map_err(|e| err(format!("not a safetensors file: {e}")))?;
    let info: serde_json::Value = meta.metadata().as_ref().and_then(|m| m.get("evrecon")).and_then(|v| serde_json::from_str(v).ok()).unwrap_or_default();
    if info["format"].as_str() != Some(FORMAT) {
        return Err(err(format!("not an evrecon predictions file (metadata format {}, expected {FORMAT})", info["format"])));
    }
    let st = SafeTensors::deserialize(&bytes).map_err(|e| err(e.to_string()))?;
    let get = |name: &str, dtype: Dtype| -> Result<TensorView<'_>, ExportError> {
        let t = st.tensor(name).map_err(|_| err(format!("tensor `{name}` is missing")))?;
        if t.dtype() != dtype {
            return Err(err(format!("tensor `{name}` is {:?}, expected {dtype:?}", t.dtype())));
        }
        Ok(t)
    };
    let depth = get("depth", Dtype::F32)?;
    let conf = get("confidence", Dtype::F32)?;
    let ext = get("extrinsic", Dtype::F64)?;
    let intr = get("intrinsic", Dtype::F64)?;
    let t = get("t_us", Dtype::I64)?;
    let idx = get("frame_index", Dtype::I64)?;
    let [n, h, w] = depth.shape() else { return Err(err(format!("depth has shape {:?}, expected [N,H,W]", depth.shape()))) };
    let (n, h, w) = (*n, *h, *w);
    if conf.shape() != [n, h, w] || ext.shape() != [n, 3, 4] || intr.shape() != [n, 3, 3] || t.shape() != [n] || idx.shape() != [n] {
        return Err(err("tensor shapes do not agree on the frame count / size".into()));
    }
    let f32s = |v: &TensorView| -> Vec<f32> { v.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().expect("4 bytes"))).collect() };
    let f64s = |v: &TensorView| -> Vec<f64> { v.data().chunks_exact(8).map(|c| f64::from_le_bytes(c.try_into().expect("8 bytes"))).collect() };
    let i64s = |v: &TensorView| -> Vec<i64> { v.data().chunks_exact(8).map(|c| i64::from_le_bytes(c.try_into().expect("8 bytes"))).collect() };
    let (depth, conf, ext, intr, t, idx) = (f32s(&depth), f32s(&conf), f64s(&ext), f64s(&intr), i64s(&t), i64s(&idx));
    let px = h * w;
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let e = &ext[i * 12..(i + 1) * 12];
        let r = Matrix3::new(e[0], e[1], e[2], e[4], e[5], e[6], e[8], e[9], e[10]);
        let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
        let k = &intr[i * 9..(i + 1) * 9];
        let camera = CameraModel { width: w as u32, height: h as u32, fx: k[0], fy: k[4], cx: k[2], cy: k[5], distortion: Distortion::None };
        let frame = FrameGeometry {
            index: idx[i] as usize,
            t_us: t[i],
            camera,
            cam_from_world: Isometry3::from_parts(Translation3::new(e[3], e[7], e[11]), rot),
            depth: depth[i * px..(i + 1) * px].to_vec(),
            confidence: conf[i * px..(i + 1) * px].to_vec(),
            colors: None,
        };
        frame.validate().map_err(err)?;
        frames.push(frame);
    }
    Ok((frames, info["source"].as_str().unwrap_or_default().to_string()))
}
