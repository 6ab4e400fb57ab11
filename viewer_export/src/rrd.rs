//! rerun recordings (`.rrd`, written by the rerun SDK to a file: no viewer, no server). On the
//! `frame` (sequence) and `event_time` (seconds) timelines, per frame: the camera
//! (`world/camera`: Transform3D camera-to-world + Pinhole, RDF), its image (the event frame or
//! RGB frame), depth (DepthImage, meter = 1 scene unit) and confidence (Image, scaled to the
//! frame's 99th percentile); over the whole run (static): the trajectory (LineStrips3D), the
//! fused cloud (Points3D with colours) and the mesh (Mesh3D). The world is OpenCV's (RDF).
//!
//! Opens in the rerun viewer 0.36 (the crate's version). Not byte-deterministic: rerun stamps
//! every chunk and row with time-based ids.

use std::path::Path;

use evrecon_core::frame_store::FrameSequence;
use evrecon_core::geometry::PointCloud;
use evrecon_core::mesh::TriangleMesh;
use re_sdk::RecordingStreamBuilder;
use re_sdk_types::archetypes::{DepthImage, Image, LineStrips3D, Mesh3D, Pinhole, Points3D, Transform3D, ViewCoordinates};
use re_sdk_types::components::Color;
use re_sdk_types::datatypes::{ChannelDatatype, Quaternion};

use crate::ExportError;

/// Writes a recording of the run to `path` (through a temporary name).
pub fn write_rrd<S: FrameSequence + ?Sized>(
    path: &Path,
    frames: &S,
    cloud: Option<&PointCloud>,
    mesh: Option<&TriangleMesh>,
    point_radius: f32,
) -> Result<(), ExportError> {
    evrecon_core::atomic::create_with(path, |tmp| log_all(tmp, frames, cloud, mesh, point_radius).map_err(RrdFailure))
        .map_err(|e| ExportError::output(path, e.0))
}

/// What went wrong in rerun's writer (or in the rename after it).
struct RrdFailure(String);

impl From<std::io::Error> for RrdFailure {
    fn from(e: std::io::Error) -> Self {
        RrdFailure(e.to_string())
    }
}

fn log_all<S: FrameSequence + ?Sized>(
    path: &Path,
    frames: &S,
    cloud: Option<&PointCloud>,
    mesh: Option<&TriangleMesh>,
    point_radius: f32,
) -> Result<(), String> {
    let err = |e: re_sdk::RecordingStreamError| e.to_string();
    let rec = RecordingStreamBuilder::new("evrecon").recording_id("evrecon-scene").save(path).map_err(err)?;
    rec.set_log_time_enabled(false);
    rec.log_static("world", &ViewCoordinates::RDF()).map_err(err)?;
    if let Some(c) = cloud.filter(|c| !c.is_empty()) {
        let colors: Vec<Color> = c.colors.iter().map(|k| Color::from_rgb(k[0], k[1], k[2])).collect();
        rec.log_static("world/points", &Points3D::new(c.positions.iter().copied()).with_colors(colors).with_radii([point_radius])).map_err(err)?;
    }
    if let Some(m) = mesh.filter(|m| !m.triangles.is_empty()) {
        let mut arch = Mesh3D::new(m.vertices.iter().copied()).with_triangle_indices(m.triangles.iter().copied()).with_vertex_normals(m.vertex_normals());
        if let Some(cols) = &m.colors {
            arch = arch.with_vertex_colors(cols.iter().map(|k| Color::from_rgb(k[0], k[1], k[2])).collect::<Vec<_>>());
        }
        rec.log_static("world/mesh", &arch).map_err(err)?;
    }
    if frames.len() >= 2 {
        let strip: Vec<[f32; 3]> = (0..frames.len())
            .map(|i| {
                let c = frames.header(i).world_from_cam().translation.vector;
                [c.x as f32, c.y as f32, c.z as f32]
            })
            .collect();
        rec.log_static("world/trajectory", &LineStrips3D::new([strip])).map_err(err)?;
    }
    for i in 0..frames.len() {
        let f = frames.frame(i).map_err(|e| e.to_string())?;
        rec.set_time_sequence("frame", f.index as i64);
        rec.set_duration_secs("event_time", f.t_us as f64 * 1e-6);
        let wfc = f.world_from_cam();
        let q = wfc.rotation.into_inner();
        let t = wfc.translation.vector;
        rec.log(
            "world/camera",
            &Transform3D::from_translation_rotation(
                [t.x as f32, t.y as f32, t.z as f32],
                Quaternion::from_xyzw([q.i as f32, q.j as f32, q.k as f32, q.w as f32]),
            ),
        )
        .map_err(err)?;
        let (w, h) = (f.camera.width, f.camera.height);
        // rerun puts pixel centres at +0.5 (image corner at 0), like COLMAP.
        let pinhole = Pinhole::from_focal_length_and_resolution([f.camera.fx as f32, f.camera.fy as f32], [w as f32, h as f32])
            .with_principal_point([f.camera.cx as f32 + 0.5, f.camera.cy as f32 + 0.5]);
        rec.log("world/camera/image", &pinhole).map_err(err)?;
        if let Some(c) = &f.colors {
            let rgb: Vec<u8> = c.iter().flatten().copied().collect();
            rec.log("world/camera/image/frame", &Image::from_rgb24(rgb, [w, h])).map_err(err)?;
        }
        let depth: Vec<f32> = f.depth.iter().map(|d| if d.is_finite() && *d > 0.0 { *d } else { 0.0 }).collect();
        rec.log(
            "world/camera/image/depth",
            &DepthImage::from_data_type_and_bytes(bytemuck::cast_slice(&depth).to_vec(), [w, h], ChannelDatatype::F32).with_meter(1.0),
        )
        .map_err(err)?;
        let mut sorted: Vec<f32> = f.confidence.iter().copied().filter(|c| c.is_finite()).collect();
        let top = if sorted.is_empty() {
            1.0
        } else {
            let k = (sorted.len() - 1) * 99 / 100;
            *sorted.select_nth_unstable_by(k, f32::total_cmp).1
        };
        let conf: Vec<u8> = f.confidence.iter().map(|c| ((c / top.max(1e-12)).clamp(0.0, 1.0) * 255.0).round() as u8).collect();
        rec.log("world/camera/image/confidence", &Image::from_l8(conf, [w, h])).map_err(err)?;
    }
    rec.flush_blocking().map_err(|e| e.to_string())?;
    drop(rec);
    Ok(())
}
