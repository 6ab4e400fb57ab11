//! PLY point clouds and meshes. The header is written by `ply-rs-bw` (so it is the format's
//! own grammar); the bodies are packed here because ply-rs's per-property name lookups run at
//! a few tens of MB/s, far below the 200 MB/s a 10 M-point cloud needs.

use std::io::Write;
use std::path::Path;

use evrecon_core::geometry::PointCloud;
use evrecon_core::mesh::TriangleMesh;
use ply_rs_bw::ply::{Addable, ElementDef, Encoding, Header, PropertyDef, PropertyType, ScalarType};

use crate::{ExportError, write_atomic};

/// PLY body encoding.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum PlyEncoding {
    /// `binary_little_endian` (default: compact, fast).
    Binary,
    /// `ascii` (human-readable, large).
    Ascii,
}

fn header(encoding: PlyEncoding, elements: Vec<(&str, usize, Vec<(&str, PropertyType)>)>) -> Header {
    let mut h = Header::new();
    h.encoding = match encoding {
        PlyEncoding::Binary => Encoding::BinaryLittleEndian,
        PlyEncoding::Ascii => Encoding::Ascii,
    };
    h.comments.push("written by evrecon (OpenCV world axes: x right, y down, z forward of the first camera)".into());
    for (name, count, props) in elements {
        let mut e = ElementDef::new(name.to_string());
        e.count = count;
        for (p, t) in props {
            e.properties.add(PropertyDef::new(p.to_string(), t));
        }
        h.elements.add(e);
    }
    h
}

fn scalar(t: ScalarType) -> PropertyType {
    PropertyType::Scalar(t)
}

fn write_header(out: &mut impl Write, h: &Header) -> std::io::Result<()> {
    ply_rs_bw::writer::Writer::<ply_rs_bw::ply::DefaultElement>::new().write_header(out, h).map(|_| ())
}

/// Writes a point cloud: `x y z nx ny nz` float, `red green blue` uchar, `confidence` float,
/// `views` uchar, `frame` uint.
pub fn write_point_cloud(path: &Path, cloud: &PointCloud, encoding: PlyEncoding) -> Result<(), ExportError> {
    let n = cloud.len();
    if [cloud.colors.len(), cloud.normals.len(), cloud.confidence.len(), cloud.views.len(), cloud.frame.len()].iter().any(|&l| l != n) {
        return Err(ExportError::output(path, "point cloud fields differ in length"));
    }
    use ScalarType::*;
    let props = vec![
        ("x", scalar(Float)),
        ("y", scalar(Float)),
        ("z", scalar(Float)),
        ("nx", scalar(Float)),
        ("ny", scalar(Float)),
        ("nz", scalar(Float)),
        ("red", scalar(UChar)),
        ("green", scalar(UChar)),
        ("blue", scalar(UChar)),
        ("confidence", scalar(Float)),
        ("views", scalar(UChar)),
        ("frame", scalar(UInt)),
    ];
    let h = header(encoding, vec![("vertex", n, props)]);
    write_atomic(path, |w| {
        write_header(w, &h)?;
        const CHUNK: usize = 65536;
        let mut buf = Vec::with_capacity(CHUNK * 37);
        for start in (0..n).step_by(CHUNK) {
            buf.clear();
            for i in start..(start + CHUNK).min(n) {
                let (p, nv, c) = (cloud.positions[i], cloud.normals[i], cloud.colors[i]);
                match encoding {
                    PlyEncoding::Binary => {
                        buf.extend_from_slice(bytemuck::cast_slice(&p));
                        buf.extend_from_slice(bytemuck::cast_slice(&nv));
                        buf.extend_from_slice(&c);
                        buf.extend_from_slice(&cloud.confidence[i].to_le_bytes());
                        buf.push(cloud.views[i]);
                        buf.extend_from_slice(&cloud.frame[i].to_le_bytes());
                    }
                    PlyEncoding::Ascii => {
                        writeln!(
                            buf,
                            "{} {} {} {} {} {} {} {} {} {} {} {}",
                            p[0], p[1], p[2], nv[0], nv[1], nv[2], c[0], c[1], c[2], cloud.confidence[i], cloud.views[i], cloud.frame[i]
                        )?;
                    }
                }
            }
            w.write_all(&buf)?;
        }
        Ok(())
    })
}

/// Writes a triangle mesh: `x y z nx ny nz [red green blue]`, faces as `list uchar int`.
pub fn write_mesh(path: &Path, mesh: &TriangleMesh, encoding: PlyEncoding) -> Result<(), ExportError> {
    mesh.validate().map_err(|e| ExportError::output(path, e))?;
    use ScalarType::*;
    let mut props = vec![("x", scalar(Float)), ("y", scalar(Float)), ("z", scalar(Float)), ("nx", scalar(Float)), ("ny", scalar(Float)), ("nz", scalar(Float))];
    if mesh.colors.is_some() {
        props.extend([("red", scalar(UChar)), ("green", scalar(UChar)), ("blue", scalar(UChar))]);
    }
    let h = header(
        encoding,
        vec![("vertex", mesh.vertices.len(), props), ("face", mesh.triangles.len(), vec![("vertex_indices", PropertyType::List(UChar, Int))])],
    );
    let normals = mesh.vertex_normals();
    write_atomic(path, |w| {
        write_header(w, &h)?;
        let mut buf = Vec::with_capacity(1 << 20);
        for (i, v) in mesh.vertices.iter().enumerate() {
            let nv = normals[i];
            match encoding {
                PlyEncoding::Binary => {
                    buf.extend_from_slice(bytemuck::cast_slice(v));
                    buf.extend_from_slice(bytemuck::cast_slice(&nv));
                    if let Some(c) = &mesh.colors {
                        buf.extend_from_slice(&c[i]);
                    }
                }
                PlyEncoding::Ascii => {
                    write!(buf, "{} {} {} {} {} {}", v[0], v[1], v[2], nv[0], nv[1], nv[2])?;
                    if let Some(c) = &mesh.colors {
                        write!(buf, " {} {} {}", c[i][0], c[i][1], c[i][2])?;
                    }
                    buf.push(b'\n');
                }
            }
            if buf.len() > (1 << 20) - 64 {
                w.write_all(&buf)?;
                buf.clear();
            }
        }
        for t in &mesh.triangles {
            match encoding {
                PlyEncoding::Binary => {
                    buf.push(3);
                    for &i in t {
                        buf.extend_from_slice(&(i as i32).to_le_bytes());
                    }
                }
                PlyEncoding::Ascii => writeln!(buf, "3 {} {} {}", t[0], t[1], t[2])?,
            }
            if buf.len() > (1 << 20) - 64 {
                w.write_all(&buf)?;
                buf.clear();
            }
        }
        w.write_all(&buf)
    })
}
