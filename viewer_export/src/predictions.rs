//! `predictions.safetensors`: the per-frame geometry the scene was fused from (depth,
//! confidence, world-to-camera extrinsics, intrinsics, timestamps, frame indices, all frames
//! stacked), so that re-fusing, re-exporting or evaluating never re-runs the network.
//!
//! Tensors: `depth` f32 [N,H,W], `confidence` f32 [N,H,W], `extrinsic` f64 [N,3,4]
//! (cam_from_world, OpenCV), `intrinsic` f64 [N,3,3], `t_us` i64 [N], `frame_index` i64 [N],
//! `rotation_xyzw` f64 [N,4] (the extrinsic's rotation as the quaternion it came from, so that
//! reading back is exact), and `colors` u8 [N,H,W,3] when every frame has colours.
//! Metadata: one key, `evrecon`, holding `{"format": "evrecon-predictions-1", "source": ...}`
//! (one key because safetensors writes its metadata map in hash order, and one entry keeps
//! the bytes deterministic).

use std::path::Path;

use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::frame_store::FrameSequence;
use evrecon_core::geometry::FrameGeometry;
use evrecon_core::tensor_file::safetensors_prefix;
use nalgebra::{Isometry3, Matrix3, Translation3, UnitQuaternion};
use safetensors::{Dtype, SafeTensors, tensor::TensorView};

use crate::{ExportError, write_atomic};

const FORMAT: &str = "evrecon-predictions-1";

/// Writes the frames' geometry (all frames must share one size), streaming: each frame is
/// read twice (confidence, then depth) and never all at once, behind a header from
/// `safetensors_prefix`; the tests read it back with the `safetensors` crate.
pub fn write_predictions<S: FrameSequence + ?Sized>(path: &Path, frames: &S, source: &str) -> Result<(), ExportError> {
    if frames.is_empty() {
        return Err(ExportError::output(path, "no frames to write"));
    }
    let first = frames.header(0).camera;
    let (w, h) = (first.width as usize, first.height as usize);
    if let Some(f) = (0..frames.len()).map(|i| frames.header(i)).find(|f| f.camera.width as usize != w || f.camera.height as usize != h) {
        return Err(ExportError::output(path, format!("frame {} is {}x{}, the others {w}x{h}", f.index, f.camera.width, f.camera.height)));
    }
    let n = frames.len();
    // Colours (the event frame or RGB image each pixel was coloured with) when every frame
    // has them, so that re-fusing gives the same coloured cloud and COLMAP images.
    let mut has_colors = true;
    for i in 0..n {
        has_colors &= frames.frame(i).map_err(|e| ExportError::output(path, e))?.colors.is_some();
    }
    // Data order: the pixel tensors, the per-frame ones, then the colours (last, so that every
    // wider value stays aligned).
    let mut layout: Vec<(&str, &str, Vec<usize>)> = Vec::new();
    layout.extend([
        ("confidence", "F32", vec![n, h, w]),
        ("depth", "F32", vec![n, h, w]),
        ("extrinsic", "F64", vec![n, 3, 4]),
        ("intrinsic", "F64", vec![n, 3, 3]),
        ("frame_index", "I64", vec![n]),
        ("t_us", "I64", vec![n]),
        ("rotation_xyzw", "F64", vec![n, 4]),
    ]);
    if has_colors {
        layout.push(("colors", "U8", vec![n, h, w, 3]));
    }
    let info = serde_json::json!({ "format": FORMAT, "source": source }).to_string();
    let metadata = std::collections::BTreeMap::from([("evrecon".to_string(), info)]);
    let prefix = safetensors_prefix(&metadata, &layout).map_err(|e| ExportError::output(path, e))?;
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
        // The quaternion itself: a rotation matrix does not give back the same quaternion to
        // the last bit, and re-fusing must give the same bytes.
        for f in &headers {
            let q = f.cam_from_world.rotation.quaternion();
            for v in [q.i, q.j, q.k, q.w] {
                out.write_all(&v.to_le_bytes())?;
            }
        }
        if has_colors {
            for i in 0..n {
                for c in read(i)?.colors.as_deref().unwrap_or_default() {
                    out.write_all(c)?;
                }
            }
        }
        Ok(())
    })
}

/// Reads a predictions file back (with its colours when it stores them).
pub fn read_predictions(path: &Path) -> Result<(Vec<FrameGeometry>, String), ExportError> {
    let err = |why: String| ExportError::input(path, why);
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
    let colors = match st.tensor("colors") {
        Ok(c) if c.dtype() == Dtype::U8 && c.shape() == [n, h, w, 3] => Some(c.data().to_vec()),
        Ok(c) => return Err(err(format!("tensor `colors` is {:?} {:?}, expected U8 [{n}, {h}, {w}, 3]", c.dtype(), c.shape()))),
        Err(_) => None,
    };
    let (depth, conf, ext, intr, t, idx) = (f32s(&depth), f32s(&conf), f64s(&ext), f64s(&intr), i64s(&t), i64s(&idx));
    let quats = match st.tensor("rotation_xyzw") {
        Ok(q) if q.dtype() == Dtype::F64 && q.shape() == [n, 4] => Some(f64s(&q)),
        Ok(q) => return Err(err(format!("tensor `rotation_xyzw` is {:?} {:?}, expected F64 [{n}, 4]", q.dtype(), q.shape()))),
        Err(_) => None,
    };
    let px = h * w;
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let e = &ext[i * 12..(i + 1) * 12];
        let r = Matrix3::new(e[0], e[1], e[2], e[4], e[5], e[6], e[8], e[9], e[10]);
        let rot = match &quats {
            Some(q) => {
                let q = nalgebra::Quaternion::new(q[i * 4 + 3], q[i * 4], q[i * 4 + 1], q[i * 4 + 2]);
                if !((q.norm() - 1.0).abs() < 1e-6) {
                    return Err(err(format!("`rotation_xyzw` of frame {i} is not a unit quaternion (norm {})", q.norm())));
                }
                UnitQuaternion::new_unchecked(q)
            }
            None => evrecon_core::geometry::rotation_from_matrix(&r, 1e-4)
                .ok_or_else(|| err(format!("`extrinsic` of frame {i} is not a rotation (determinant {:.6})", r.determinant())))?,
        };
        let k = &intr[i * 9..(i + 1) * 9];
        let camera = CameraModel { width: w as u32, height: h as u32, fx: k[0], fy: k[4], cx: k[2], cy: k[5], distortion: Distortion::None };
        let frame = FrameGeometry {
            index: idx[i] as usize,
            t_us: t[i],
            camera,
            cam_from_world: Isometry3::from_parts(Translation3::new(e[3], e[7], e[11]), rot),
            depth: depth[i * px..(i + 1) * px].to_vec(),
            confidence: conf[i * px..(i + 1) * px].to_vec(),
            colors: colors.as_ref().map(|c| c[i * px * 3..(i + 1) * px * 3].chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect()),
        };
        frame.validate().map_err(err)?;
        frames.push(frame);
    }
    Ok((frames, info["source"].as_str().unwrap_or_default().to_string()))
}

/// Largest array a predictions file may hold (values), so an absurd header is an error, not
/// an allocation: 24 frames of 518 x 518 x 3 are 19 M; this allows chunks of ~1,000 such frames.
const MAX_NPZ_VALUES: u64 = 1 << 30;

/// Reads the official VGGT demo's `predictions.npz` (numpy `savez` of the model's outputs with
/// the batch dimension squeezed): `depth` [S,H,W,1] (or [S,H,W]), `depth_conf` [S,H,W],
/// `extrinsic` [S,3,4] camera-from-world, `intrinsic` [S,3,3], and `images` [S,3,H,W] in
/// [0, 1] for colours when present (other members, e.g. `world_points`, are not needed).
/// Frames get indices from 0 and times from `frame_times` (microseconds, one per frame) when
/// given, else none (`t_us` = the index; the caller says so).
/// With `world_points` [S,H,W,3] and `world_points_conf` [S,H,W] in the file, each frame's point
/// map and its confidence come back too (for `--poses point-map`).
pub fn read_vggt_npz(path: &Path, frame_times: Option<&[i64]>) -> Result<(Vec<FrameGeometry>, Option<Vec<PointMapData>>), ExportError> {
    let err = |why: String| ExportError::input(path, why);
    let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
    let mut zip = zip::ZipArchive::new(std::io::BufReader::new(file)).map_err(|e| err(format!("not an .npz (zip) archive: {e}")))?;
    let mut member = |name: &str, required: bool| -> Result<Option<(Vec<usize>, Vec<f32>)>, ExportError> {
        let entry = format!("{name}.npy");
        match zip.by_name(&entry) {
            // A header cannot claim more values than the member has bytes: nothing is
            // allocated for a crafted shape.
            Ok(mut f) => {
                let bound = f.size().min(MAX_NPZ_VALUES);
                evrecon_core::events::read_float_array(&mut f, &format!("member `{name}`"), bound).map(Some).map_err(err)
            }
            Err(zip::result::ZipError::FileNotFound) if !required => Ok(None),
            Err(zip::result::ZipError::FileNotFound) => {
                Err(err(format!("has no `{name}` array (a VGGT predictions.npz holds depth, depth_conf, extrinsic, intrinsic)")))
            }
            Err(e) => Err(err(format!("member `{name}`: {e}"))),
        }
    };
    let (ds, depth) = member("depth", true)?.expect("required");
    let (cs, conf) = member("depth_conf", true)?.expect("required");
    let (es, ext) = member("extrinsic", true)?.expect("required");
    let (is, intr) = member("intrinsic", true)?.expect("required");
    let images = member("images", false)?;
    let world_points = member("world_points", false)?;
    let world_points_conf = member("world_points_conf", false)?;
    let (n, h, w) = match ds.as_slice() {
        [n, h, w, 1] | [n, h, w] => (*n, *h, *w),
        s => return Err(err(format!("`depth` has shape {s:?}, expected [S,H,W,1]"))),
    };
    if n == 0 || h == 0 || w == 0 {
        return Err(err(format!("`depth` has shape {ds:?}: no frames")));
    }
    let expect = |name: &str, got: &[usize], want: &[usize]| -> Result<(), ExportError> {
        if got != want { Err(err(format!("`{name}` has shape {got:?}, expected {want:?} (from depth {ds:?})"))) } else { Ok(()) }
    };
    expect("depth_conf", &cs, &[n, h, w])?;
    expect("extrinsic", &es, &[n, 3, 4])?;
    expect("intrinsic", &is, &[n, 3, 3])?;
    if let Some((s, _)) = &images {
        expect("images", s, &[n, 3, h, w])?;
    }
    if let Some((s, _)) = &world_points {
        expect("world_points", s, &[n, h, w, 3])?;
    }
    if let Some((s, _)) = &world_points_conf {
        expect("world_points_conf", s, &[n, h, w])?;
    }
    if let Some(t) = frame_times
        && t.len() != n
    {
        return Err(err(format!("holds {n} frames but {} frame times were given", t.len())));
    }
    let px = h * w;
    let mut frames = Vec::with_capacity(n);
    for i in 0..n {
        let e: Vec<f64> = ext[i * 12..(i + 1) * 12].iter().map(|v| *v as f64).collect();
        let r = Matrix3::new(e[0], e[1], e[2], e[4], e[5], e[6], e[8], e[9], e[10]);
        let rot = evrecon_core::geometry::rotation_from_matrix(&r, 1e-2)
            .ok_or_else(|| err(format!("`extrinsic` of frame {i} is not a rotation (determinant {:.4}, or not orthonormal to 1e-2)", r.determinant())))?;
        let k = &intr[i * 9..(i + 1) * 9];
        let camera =
            CameraModel { width: w as u32, height: h as u32, fx: k[0] as f64, fy: k[4] as f64, cx: k[2] as f64, cy: k[5] as f64, distortion: Distortion::None };
        let colors = images.as_ref().map(|(_, img)| {
            let base = i * 3 * px;
            (0..px).map(|p| [0, 1, 2].map(|c| (img[base + c * px + p].clamp(0.0, 1.0) * 255.0).round() as u8)).collect()
        });
        let frame = FrameGeometry {
            index: i,
            t_us: frame_times.map_or(i as i64, |t| t[i]),
            camera,
            cam_from_world: Isometry3::from_parts(Translation3::new(e[3], e[7], e[11]), rot),
            depth: depth[i * px..(i + 1) * px].to_vec(),
            confidence: conf[i * px..(i + 1) * px].to_vec(),
            colors,
        };
        frame.validate().map_err(|why| err(format!("frame {i}: {why}")))?;
        frames.push(frame);
    }
    let maps = match (world_points, world_points_conf) {
        (Some((_, p)), Some((_, c))) => Some(
            (0..n)
                .map(|i| PointMapData {
                    points: p[i * px * 3..(i + 1) * px * 3].chunks_exact(3).map(|v| [v[0], v[1], v[2]]).collect(),
                    confidence: c[i * px..(i + 1) * px].to_vec(),
                })
                .collect(),
        ),
        _ => None,
    };
    Ok((frames, maps))
}

/// One frame's point map (row-major `[x, y, z]` per pixel, in the chunk's world) and its
/// confidence, as a VGGT-style point head predicts them.
#[derive(Clone, Debug)]
pub struct PointMapData {
    /// Points, one per pixel.
    pub points: Vec<[f32; 3]>,
    /// Confidence, one per pixel.
    pub confidence: Vec<f32>,
}
