//! `predictions.safetensors`: the per-frame geometry the scene was fused from (depth,
//! confidence, world-to-camera extrinsics, intrinsics, timestamps, frame indices, all frames
//! stacked), so that re-fusing, re-exporting or evaluating never re-runs the network.
//!
//! Tensors: `depth` f32 [N,H,W], `confidence` f32 [N,H,W], `extrinsic` f64 [N,3,4]
//! (cam_from_world, OpenCV), `intrinsic` f64 [N,3,3], `t_us` i64 [N], `frame_index` i64 [N].
//! Metadata: one key, `evrecon`, holding `{"format": "evrecon-predictions-1", "source": ...}`
//! (one key because safetensors writes its metadata map in hash order, and one entry keeps
//! the bytes deterministic).

use std::path::Path;

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::frame_store::FrameSequence;
use evrecon_core::geometry::FrameGeometry;
use evrecon_core::tensor_file::safetensors_prefix;
use nalgebra::{Isometry3, Matrix3, Rotation3, Translation3, UnitQuaternion};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{ExportError, write_atomic};

const FORMAT: &str = "evrecon-predictions-1";

/// Writes the frames' geometry (all frames must share one size), streaming: each frame is
/// read twice (confidence, then depth) and never all at once, behind a header from
/// `safetensors_prefix`; the tests read it back with the `safetensors` crate.
pub fn write_predictions<S: FrameSequence + ?Sized>(path: &Path, frames: &S, source: &str) -> Result<(), ExportError> {
    if frames.is_empty() {
        return Err(ExportError::new(path, "no frames to write"));
    }
    let first = frames.header(0).camera;
    let (w, h) = (first.width as usize, first.height as usize);
    if let Some(f) = (0..frames.len()).map(|i| frames.header(i)).find(|f| f.camera.width as usize != w || f.camera.height as usize != h) {
        return Err(ExportError::new(path, format!("frame {} is {}x{}, the others {w}x{h}", f.index, f.camera.width, f.camera.height)));
    }
    let n = frames.len();
    // Data order: the two pixel tensors, then the per-frame ones.
    let layout: [(&str, &str, Vec<usize>); 6] = [
        ("confidence", "F32", vec![n, h, w]),
        ("depth", "F32", vec![n, h, w]),
        ("extrinsic", "F64", vec![n, 3, 4]),
        ("intrinsic", "F64", vec![n, 3, 3]),
        ("frame_index", "I64", vec![n]),
        ("t_us", "I64", vec![n]),
    ];
    let info = serde_json::json!({ "format": FORMAT, "source": source }).to_string();
    let metadata = std::collections::BTreeMap::from([("evrecon".to_string(), info)]);
    let prefix = safetensors_prefix(&metadata, &layout).map_err(|e| ExportError::new(path, e))?;
    write_atomic(path, |out| {
        use std::io::Write;
        let read = |i: usize| frames.frame(i).map_err(std::io::Error::other);
        out.write_all(&prefix)?;
        for i in 0..n {
            for v in &read(i)?.confidence {
                out.write_all(&v.to_le_bytes())?;
            }
        }
        for i in 0..n {
            for v in &read(i)?.depth {
                out.write_all(&v.to_le_bytes())?;
            }
        }
        let headers: Vec<_> = (0..n).map(|i| frames.header(i)).collect();
        for f in &headers {
            let m = f.cam_from_world.to_homogeneous();
            for r in 0..3 {
                for c in 0..4 {
                    out.write_all(&m[(r, c)].to_le_bytes())?;
                }
            }
        }
        for f in &headers {
            let k = f.camera.k();
            for r in 0..3 {
                for c in 0..3 {
                    out.write_all(&k[(r, c)].to_le_bytes())?;
                }
            }
        }
        for f in &headers {
            out.write_all(&(f.index as i64).to_le_bytes())?;
        }
        for f in &headers {
            out.write_all(&f.t_us.to_le_bytes())?;
        }
        Ok(())
    })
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
