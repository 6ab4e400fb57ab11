//! COLMAP sparse models (text `cameras.txt` / `images.txt` / `points3D.txt`, or the binary
//! `.bin` trio): one PINHOLE camera per distinct intrinsics, world-to-camera poses, and 3-D
//! points with real tracks — every frame whose depth agrees with the point (1 %) where it
//! projects. COLMAP puts pixel centres at +0.5 (OpenCV/VGGT at integers): intrinsics and 2-D
//! points are shifted accordingly.

use std::io::Write;
use std::path::Path;

use evrecon_core::frame_store::{FrameSequence, FrameStoreError};
use evrecon_core::geometry::PointCloud;

use crate::{ExportError, write_atomic};

/// Text or binary model files.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum ColmapFormat {
    /// `*.txt`.
    Text,
    /// `*.bin`.
    Binary,
}

/// The model in memory (1-based ids as COLMAP uses them).
#[derive(Clone, Debug, Default)]
pub struct ColmapModel {
    /// `(camera_id, width, height, [fx, fy, cx, cy])` (COLMAP pixel convention).
    pub cameras: Vec<(u32, u32, u32, [f64; 4])>,
    /// Images.
    pub images: Vec<ColmapImage>,
    /// `(point_id, xyz, rgb, track of (image_id, point2d index))`.
    pub points: Vec<(u64, [f64; 3], [u8; 3], Vec<(u32, u32)>)>,
}

/// One registered image.
#[derive(Clone, Debug)]
pub struct ColmapImage {
    /// 1-based id.
    pub id: u32,
    /// Camera id.
    pub camera_id: u32,
    /// File name under `images/`.
    pub name: String,
    /// cam_from_world rotation (w, x, y, z).
    pub qvec: [f64; 4],
    /// cam_from_world translation.
    pub tvec: [f64; 3],
    /// 2-D observations `(x, y, point3d_id)`.
    pub points2d: Vec<(f64, f64, u64)>,
}

/// Builds the model: cameras deduplicated, tracks by reprojection with a depth check.
/// `names[i]` is frame i's image file name.
pub fn build_model<S: FrameSequence + ?Sized>(frames: &S, names: &[String], cloud: &PointCloud) -> Result<ColmapModel, FrameStoreError> {
    let mut model = ColmapModel::default();
    let mut camera_of = Vec::with_capacity(frames.len());
    for i in 0..frames.len() {
        let c = frames.header(i).camera;
        let params = [c.fx, c.fy, c.cx + 0.5, c.cy + 0.5];
        let same = |p: &[f64; 4]| p.iter().zip(&params).all(|(a, b)| (a - b).abs() <= 1e-9 * b.abs().max(1.0));
        let id = match model.cameras.iter().find(|cam| cam.1 == c.width && cam.2 == c.height && same(&cam.3)) {
            Some(cam) => cam.0,
            None => {
                let id = model.cameras.len() as u32 + 1;
                model.cameras.push((id, c.width, c.height, params));
                id
            }
        };
        camera_of.push(id);
    }
    for i in 0..frames.len() {
        let h = frames.header(i);
        let q = h.cam_from_world.rotation.into_inner();
        let t = h.cam_from_world.translation.vector;
        model.images.push(ColmapImage {
            id: i as u32 + 1,
            camera_id: camera_of[i],
            name: names[i].clone(),
            qvec: [q.w, q.i, q.j, q.k],
            tvec: [t.x, t.y, t.z],
            points2d: Vec::new(),
        });
    }
    // Frame by frame (each read once), every point checked against the frame's depth: the
    // tracks and each image's points come out in the same order as point by point.
    let world: Vec<nalgebra::Point3<f64>> = cloud.positions.iter().map(|p| nalgebra::Point3::new(p[0] as f64, p[1] as f64, p[2] as f64)).collect();
    let mut tracks: Vec<Vec<(u32, u32)>> = vec![Vec::new(); world.len()];
    for i in 0..frames.len() {
        let f = frames.frame(i)?;
        let img = &mut model.images[i];
        for (pi, pw) in world.iter().enumerate() {
            let pc = f.cam_from_world * pw;
            if pc.z <= 0.0 {
                continue;
            }
            let c = &f.camera;
            let (u, v) = (c.fx * pc.x / pc.z + c.cx, c.fy * pc.y / pc.z + c.cy);
            let (ur, vr) = (u.round(), v.round());
            if ur < 0.0 || vr < 0.0 || ur >= f.width() as f64 || vr >= f.height() as f64 {
                continue;
            }
            let Some(d) = f.depth_at(ur as usize, vr as usize) else { continue };
            if ((d as f64 - pc.z) / pc.z).abs() > 0.01 {
                continue;
            }
            tracks[pi].push((img.id, img.points2d.len() as u32));
            img.points2d.push((u + 0.5, v + 0.5, pi as u64 + 1));
        }
    }
    for (pi, (pw, track)) in world.iter().zip(tracks).enumerate() {
        let rgb = cloud.colors.get(pi).copied().unwrap_or([128; 3]);
        model.points.push((pi as u64 + 1, [pw.x, pw.y, pw.z], rgb, track));
    }
    Ok(model)
}

/// Writes the model's three files into `dir` (which must exist).
pub fn write_model(dir: &Path, model: &ColmapModel, format: ColmapFormat) -> Result<(), ExportError> {
    match format {
        ColmapFormat::Text => write_text(dir, model),
        ColmapFormat::Binary => write_binary(dir, model),
    }
}

fn write_text(dir: &Path, m: &ColmapModel) -> Result<(), ExportError> {
    write_atomic(&dir.join("cameras.txt"), |w| {
        writeln!(
            w,
            "# Camera list with one line of data per camera:\n#   CAMERA_ID, MODEL, WIDTH, HEIGHT, PARAMS[]\n# Number of cameras: {}",
            m.cameras.len()
        )?;
        for (id, wd, ht, p) in &m.cameras {
            writeln!(w, "{id} PINHOLE {wd} {ht} {} {} {} {}", p[0], p[1], p[2], p[3])?;
        }
        Ok(())
    })?;
    write_atomic(&dir.join("images.txt"), |w| {
        let obs: usize = m.images.iter().map(|i| i.points2d.len()).sum();
        writeln!(
            w,
            "# Image list with two lines of data per image:\n#   IMAGE_ID, QW, QX, QY, QZ, TX, TY, TZ, CAMERA_ID, NAME\n#   POINTS2D[] as (X, Y, POINT3D_ID)\n# Number of images: {}, mean observations per image: {}",
            m.images.len(),
            if m.images.is_empty() { 0.0 } else { obs as f64 / m.images.len() as f64 }
        )?;
        for i in &m.images {
            let (q, t) = (i.qvec, i.tvec);
            writeln!(w, "{} {} {} {} {} {} {} {} {} {}", i.id, q[0], q[1], q[2], q[3], t[0], t[1], t[2], i.camera_id, i.name)?;
            let line: Vec<String> = i.points2d.iter().map(|(x, y, p)| format!("{x} {y} {p}")).collect();
            writeln!(w, "{}", line.join(" "))?;
        }
        Ok(())
    })?;
    write_atomic(&dir.join("points3D.txt"), |w| {
        writeln!(
            w,
            "# 3D point list with one line of data per point:\n#   POINT3D_ID, X, Y, Z, R, G, B, ERROR, TRACK[] as (IMAGE_ID, POINT2D_IDX)\n# Number of points: {}",
            m.points.len()
        )?;
        for (id, p, c, track) in &m.points {
            write!(w, "{id} {} {} {} {} {} {} 0", p[0], p[1], p[2], c[0], c[1], c[2])?;
            for (img, idx) in track {
                write!(w, " {img} {idx}")?;
            }
            writeln!(w)?;
        }
        Ok(())
    })
}

fn write_binary(dir: &Path, m: &ColmapModel) -> Result<(), ExportError> {
    const PINHOLE: i32 = 1;
    write_atomic(&dir.join("cameras.bin"), |w| {
        w.write_all(&(m.cameras.len() as u64).to_le_bytes())?;
        for (id, wd, ht, p) in &m.cameras {
            w.write_all(&(*id as i32).to_le_bytes())?;
            w.write_all(&PINHOLE.to_le_bytes())?;
            w.write_all(&(*wd as u64).to_le_bytes())?;
            w.write_all(&(*ht as u64).to_le_bytes())?;
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
        }
        Ok(())
    })?;
    write_atomic(&dir.join("images.bin"), |w| {
        w.write_all(&(m.images.len() as u64).to_le_bytes())?;
        for i in &m.images {
            w.write_all(&i.id.to_le_bytes())?;
            for v in i.qvec.iter().chain(&i.tvec) {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(&i.camera_id.to_le_bytes())?;
            w.write_all(i.name.as_bytes())?;
            w.write_all(&[0])?;
            w.write_all(&(i.points2d.len() as u64).to_le_bytes())?;
            for (x, y, p) in &i.points2d {
                w.write_all(&x.to_le_bytes())?;
                w.write_all(&y.to_le_bytes())?;
                w.write_all(&(*p as i64).to_le_bytes())?;
            }
        }
        Ok(())
    })?;
    write_atomic(&dir.join("points3D.bin"), |w| {
        w.write_all(&(m.points.len() as u64).to_le_bytes())?;
        for (id, p, c, track) in &m.points {
            w.write_all(&id.to_le_bytes())?;
            for v in p {
                w.write_all(&v.to_le_bytes())?;
            }
            w.write_all(c)?;
            w.write_all(&0f64.to_le_bytes())?;
            w.write_all(&(track.len() as u64).to_le_bytes())?;
            for (img, idx) in track {
                w.write_all(&img.to_le_bytes())?;
                w.write_all(&idx.to_le_bytes())?;
            }
        }
        Ok(())
    })
}
