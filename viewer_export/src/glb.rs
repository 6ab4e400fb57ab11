//! glTF 2.0 binary (GLB): the fused cloud (POINTS + COLOR_0), the mesh (TRIANGLES + NORMAL +
//! COLOR_0), camera frustums and the trajectory (LINES), each a named node. The JSON is built
//! with `gltf-json`, the container by `gltf::binary::Glb`. Coordinates go from the OpenCV world
//! (y down, z forward) to glTF's y-up by `W = diag(1, -1, -1)`, a proper rotation (180 deg
//! about x), so the first camera looks along -Z with +Y up, as glTF cameras do.

use std::borrow::Cow;
use std::collections::BTreeMap;
use std::path::Path;

use evrecon_core::frame_store::FrameHeader;
use evrecon_core::geometry::PointCloud;
use evrecon_core::mesh::TriangleMesh;
use gltf_json as json;
use json::validation::Checked::Valid;
use json::validation::USize64;

use crate::{ExportError, write_atomic};

/// What goes into the GLB.
#[derive(Clone, Copy, Debug, Default)]
pub struct GlbContent<'a> {
    /// The fused point cloud.
    pub cloud: Option<&'a PointCloud>,
    /// The mesh.
    pub mesh: Option<&'a TriangleMesh>,
    /// Cameras (frustums and trajectory), in frame order.
    pub cameras: &'a [FrameHeader],
    /// Frustum depth in scene units (e.g. 5 % of the scene extent).
    pub frustum_size: f64,
    /// Write at most this many points (uniform stride, deterministic); `None` = all.
    pub max_points: Option<usize>,
}

/// OpenCV world -> glTF world.
fn to_gltf(p: [f32; 3]) -> [f32; 3] {
    [p[0], -p[1], -p[2]]
}

struct Builder {
    root: json::Root,
    bin: Vec<u8>,
}

impl Builder {
    fn view(&mut self, bytes: &[u8], stride: Option<usize>, target: json::buffer::Target) -> json::Index<json::buffer::View> {
        while !self.bin.len().is_multiple_of(4) {
            self.bin.push(0);
        }
        let offset = self.bin.len();
        self.bin.extend_from_slice(bytes);
        self.root.push(json::buffer::View {
            buffer: json::Index::new(0),
            byte_length: USize64(bytes.len() as u64),
            byte_offset: Some(USize64(offset as u64)),
            byte_stride: stride.map(json::buffer::Stride),
            name: None,
            target: Some(Valid(target)),
            extensions: None,
            extras: Default::default(),
        })
    }

    fn accessor(
        &mut self,
        view: json::Index<json::buffer::View>,
        count: usize,
        component: json::accessor::ComponentType,
        type_: json::accessor::Type,
        normalized: bool,
        min_max: Option<([f32; 3], [f32; 3])>,
    ) -> json::Index<json::Accessor> {
        self.root.push(json::Accessor {
            buffer_view: Some(view),
            byte_offset: Some(USize64(0)),
            count: USize64(count as u64),
            component_type: Valid(json::accessor::GenericComponentType(component)),
            extensions: None,
            extras: Default::default(),
            type_: Valid(type_),
            min: min_max.map(|m| json::Value::from(m.0.to_vec())),
            max: min_max.map(|m| json::Value::from(m.1.to_vec())),
            name: None,
            normalized,
            sparse: None,
        })
    }

    fn positions(&mut self, pts: &[[f32; 3]]) -> json::Index<json::Accessor> {
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in pts {
            for k in 0..3 {
                lo[k] = lo[k].min(p[k]);
                hi[k] = hi[k].max(p[k]);
            }
        }
        let v = self.view(bytemuck::cast_slice(pts), Some(12), json::buffer::Target::ArrayBuffer);
        self.accessor(v, pts.len(), json::accessor::ComponentType::F32, json::accessor::Type::Vec3, false, Some((lo, hi)))
    }

    fn colors(&mut self, rgb: impl Iterator<Item = [u8; 3]>) -> json::Index<json::Accessor> {
        let rgba: Vec<u8> = rgb.flat_map(|c| [c[0], c[1], c[2], 255]).collect();
        let v = self.view(&rgba, Some(4), json::buffer::Target::ArrayBuffer);
        self.accessor(v, rgba.len() / 4, json::accessor::ComponentType::U8, json::accessor::Type::Vec4, true, None)
    }

    fn indices(&mut self, idx: &[u32]) -> json::Index<json::Accessor> {
        let v = self.view(bytemuck::cast_slice(idx), None, json::buffer::Target::ElementArrayBuffer);
        self.accessor(v, idx.len(), json::accessor::ComponentType::U32, json::accessor::Type::Scalar, false, None)
    }

    fn node(&mut self, name: &str, primitive: json::mesh::Primitive) -> json::Index<json::Node> {
        let mesh = self.root.push(json::Mesh {
            extensions: None,
            extras: Default::default(),
            name: Some(name.to_string()),
            primitives: vec![primitive],
            weights: None,
        });
        self.root.push(json::Node { mesh: Some(mesh), name: Some(name.to_string()), ..Default::default() })
    }
}

fn primitive(
    mode: json::mesh::Mode,
    attributes: Vec<(json::mesh::Semantic, json::Index<json::Accessor>)>,
    indices: Option<json::Index<json::Accessor>>,
) -> json::mesh::Primitive {
    json::mesh::Primitive {
        attributes: attributes.into_iter().map(|(s, a)| (Valid(s), a)).collect::<BTreeMap<_, _>>(),
        extensions: None,
        extras: Default::default(),
        indices,
        material: None,
        mode: Valid(mode),
        targets: None,
    }
}

/// Frustum line segments (apex to the four image corners, and the image rectangle) per camera.
fn frustum_lines(cameras: &[FrameHeader], size: f64) -> (Vec<[f32; 3]>, Vec<u32>) {
    let mut pos = Vec::new();
    let mut idx = Vec::new();
    for f in cameras {
        let wfc = f.world_from_cam();
        let c = &f.camera;
        let (w, h) = (c.width as f64 - 1.0, c.height as f64 - 1.0);
        let base = pos.len() as u32;
        let apex = wfc * nalgebra::Point3::origin();
        pos.push(to_gltf([apex.x as f32, apex.y as f32, apex.z as f32]));
        for (u, v) in [(0.0, 0.0), (w, 0.0), (w, h), (0.0, h)] {
            let p = wfc * c.unproject_pinhole(u, v, size);
            pos.push(to_gltf([p.x as f32, p.y as f32, p.z as f32]));
        }
        for k in 1..=4u32 {
            idx.extend([base, base + k, base + k, base + 1 + k % 4]);
        }
    }
    (pos, idx)
}

/// Writes a GLB file (streamed into the file: no second copy of the binary chunk).
pub fn write_glb(path: &Path, content: &GlbContent) -> Result<(), ExportError> {
    let (json_bytes, bin) = build(content).map_err(|e| ExportError::output(path, e))?;
    let glb = gltf::binary::Glb {
        header: gltf::binary::Header { magic: *b"glTF", version: 2, length: 0 },
        json: Cow::Borrowed(&json_bytes),
        bin: Some(Cow::Borrowed(&bin)),
    };
    write_atomic(path, |w| glb.to_writer(w).map_err(|e| std::io::Error::other(e.to_string())))
}

/// The JSON chunk and the binary chunk.
fn build(content: &GlbContent) -> Result<(Vec<u8>, Vec<u8>), String> {
    let points = content.cloud.map_or(0, |c| c.len());
    let mut b = Builder {
        root: json::Root::default(),
        bin: Vec::with_capacity(points * 16 + content.mesh.map_or(0, |m| m.vertices.len() * 28 + m.triangles.len() * 12)),
    };
    b.root.asset = json::Asset { generator: Some(format!("evrecon {}", env!("CARGO_PKG_VERSION"))), version: "2.0".into(), ..Default::default() };
    let mut nodes = Vec::new();
    if let Some(cloud) = content.cloud.filter(|c| !c.is_empty()) {
        let stride = content.max_points.map_or(1, |m| cloud.len().div_ceil(m.max(1)));
        let pts: Vec<[f32; 3]> = cloud.positions.iter().step_by(stride).map(|p| to_gltf(*p)).collect();
        let pos = b.positions(&pts);
        let col = b.colors(cloud.colors.iter().step_by(stride).copied());
        nodes.push(b.node(
            "point_cloud",
            primitive(json::mesh::Mode::Points, vec![(json::mesh::Semantic::Positions, pos), (json::mesh::Semantic::Colors(0), col)], None),
        ));
    }
    if let Some(mesh) = content.mesh.filter(|m| !m.triangles.is_empty()) {
        mesh.validate()?;
        let pts: Vec<[f32; 3]> = mesh.vertices.iter().map(|p| to_gltf(*p)).collect();
        let normals: Vec<[f32; 3]> = mesh.vertex_normals().into_iter().map(|n| if n == [0.0; 3] { [0.0, 1.0, 0.0] } else { to_gltf(n) }).collect();
        let pos = b.positions(&pts);
        let nv = b.view(bytemuck::cast_slice(&normals), Some(12), json::buffer::Target::ArrayBuffer);
        let nrm = b.accessor(nv, normals.len(), json::accessor::ComponentType::F32, json::accessor::Type::Vec3, false, None);
        let mut attrs = vec![(json::mesh::Semantic::Positions, pos), (json::mesh::Semantic::Normals, nrm)];
        if let Some(c) = &mesh.colors {
            attrs.push((json::mesh::Semantic::Colors(0), b.colors(c.iter().copied())));
        }
        let flat: Vec<u32> = mesh.triangles.iter().flatten().copied().collect();
        let ind = b.indices(&flat);
        nodes.push(b.node("mesh", primitive(json::mesh::Mode::Triangles, attrs, Some(ind))));
    }
    if !content.cameras.is_empty() {
        let (pos, idx) = frustum_lines(content.cameras, content.frustum_size);
        let p = b.positions(&pos);
        let i = b.indices(&idx);
        nodes.push(b.node("cameras", primitive(json::mesh::Mode::Lines, vec![(json::mesh::Semantic::Positions, p)], Some(i))));
        if content.cameras.len() >= 2 {
            let centers: Vec<[f32; 3]> = content
                .cameras
                .iter()
                .map(|f| {
                    let c = f.world_from_cam().translation.vector;
                    to_gltf([c.x as f32, c.y as f32, c.z as f32])
                })
                .collect();
            let p = b.positions(&centers);
            nodes.push(b.node("trajectory", primitive(json::mesh::Mode::LineStrip, vec![(json::mesh::Semantic::Positions, p)], None)));
        }
    }
    if nodes.is_empty() {
        return Err("nothing to write: no points, mesh or cameras".into());
    }
    let scene = b.root.push(json::Scene { extensions: None, extras: Default::default(), name: Some("evrecon".into()), nodes });
    b.root.scene = Some(scene);
    while !b.bin.len().is_multiple_of(4) {
        b.bin.push(0);
    }
    b.root.push(json::Buffer { byte_length: USize64(b.bin.len() as u64), name: None, uri: None, extensions: None, extras: Default::default() });
    let json_bytes = json::serialize::to_vec(&b.root).map_err(|e| e.to_string())?;
    Ok((json_bytes, b.bin))
}
