//! Triangle meshes shared by the simulator (ground-truth geometry), fusion (meshing) and the
//! exporters, with PLY reading/writing through `ply-rs-bw` and a minimal OBJ reader.

use std::io::{BufRead, Write};
use std::path::Path;

use ply_rs_bw::ply::{Addable, DefaultElement, ElementDef, Encoding, Ply, Property, PropertyDef, PropertyType, ScalarType};

/// A triangle mesh with optional per-vertex colours.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct TriangleMesh {
    /// Vertex positions.
    pub vertices: Vec<[f32; 3]>,
    /// Triangles as vertex indices (counter-clockwise seen from outside).
    pub triangles: Vec<[u32; 3]>,
    /// Per-vertex RGB colours, if any.
    pub colors: Option<Vec<[u8; 3]>>,
}

/// A mesh file that could not be read or written.
pub type MeshError = crate::file_error::FileError;

impl TriangleMesh {
    /// Appends another mesh.
    pub fn append(&mut self, other: &TriangleMesh) {
        let base = self.vertices.len() as u32;
        let had = self.colors.is_some() || self.vertices.is_empty();
        self.vertices.extend_from_slice(&other.vertices);
        self.triangles.extend(other.triangles.iter().map(|t| [t[0] + base, t[1] + base, t[2] + base]));
        match (&mut self.colors, &other.colors) {
            (Some(c), Some(o)) => c.extend_from_slice(o),
            (Some(c), None) => c.extend(std::iter::repeat_n([200, 200, 200], other.vertices.len())),
            (None, Some(o)) if had && base == 0 => self.colors = Some(o.clone()),
            (None, Some(o)) => {
                let mut c = vec![[200, 200, 200]; base as usize];
                c.extend_from_slice(o);
                self.colors = Some(c);
            }
            (None, None) => {}
        }
    }

    /// Area-weighted unit vertex normals from the triangles' winding (zero for unused vertices).
    pub fn vertex_normals(&self) -> Vec<[f32; 3]> {
        let mut acc = vec![[0f64; 3]; self.vertices.len()];
        for t in &self.triangles {
            let p = |i: u32| {
                let v = self.vertices[i as usize];
                [v[0] as f64, v[1] as f64, v[2] as f64]
            };
            let (a, b, c) = (p(t[0]), p(t[1]), p(t[2]));
            let e1 = [b[0] - a[0], b[1] - a[1], b[2] - a[2]];
            let e2 = [c[0] - a[0], c[1] - a[1], c[2] - a[2]];
            let n = [e1[1] * e2[2] - e1[2] * e2[1], e1[2] * e2[0] - e1[0] * e2[2], e1[0] * e2[1] - e1[1] * e2[0]];
            for &i in t {
                for k in 0..3 {
                    acc[i as usize][k] += n[k];
                }
            }
        }
        acc.iter()
            .map(|n| {
                let len = (n[0] * n[0] + n[1] * n[1] + n[2] * n[2]).sqrt();
                if len > 0.0 { [(n[0] / len) as f32, (n[1] / len) as f32, (n[2] / len) as f32] } else { [0.0; 3] }
            })
            .collect()
    }

    /// Checks indices are in range and coordinates finite.
    pub fn validate(&self) -> Result<(), String> {
        let n = self.vertices.len() as u32;
        if let Some(t) = self.triangles.iter().find(|t| t.iter().any(|&i| i >= n)) {
            return Err(format!("triangle {t:?} refers to a vertex beyond the {n} vertices"));
        }
        if self.vertices.iter().flatten().any(|v| !v.is_finite()) {
            return Err("a vertex coordinate is not finite".into());
        }
        if let Some(c) = &self.colors
            && c.len() != self.vertices.len()
        {
            return Err("colour count differs from vertex count".into());
        }
        Ok(())
    }

    /// Writes binary little-endian PLY (`x y z [red green blue]`, `vertex_indices`).
    pub fn write_ply(&self, out: &mut impl Write) -> std::io::Result<()> {
        let mut ply = Ply::<DefaultElement>::new();
        ply.header.encoding = Encoding::BinaryLittleEndian;
        let mut vertex = ElementDef::new("vertex".to_string());
        for n in ["x", "y", "z"] {
            vertex.properties.add(PropertyDef::new(n.to_string(), PropertyType::Scalar(ScalarType::Float)));
        }
        if self.colors.is_some() {
            for n in ["red", "green", "blue"] {
                vertex.properties.add(PropertyDef::new(n.to_string(), PropertyType::Scalar(ScalarType::UChar)));
            }
        }
        ply.header.elements.add(vertex);
        let mut face = ElementDef::new("face".to_string());
        face.properties.add(PropertyDef::new("vertex_indices".to_string(), PropertyType::List(ScalarType::UChar, ScalarType::Int)));
        ply.header.elements.add(face);
        let verts = self
            .vertices
            .iter()
            .enumerate()
            .map(|(i, v)| {
                let mut e = DefaultElement::new();
                e.insert("x".into(), Property::Float(v[0]));
                e.insert("y".into(), Property::Float(v[1]));
                e.insert("z".into(), Property::Float(v[2]));
                if let Some(c) = &self.colors {
                    e.insert("red".into(), Property::UChar(c[i][0]));
                    e.insert("green".into(), Property::UChar(c[i][1]));
                    e.insert("blue".into(), Property::UChar(c[i][2]));
                }
                e
            })
            .collect();
        let faces = self
            .triangles
            .iter()
            .map(|t| {
                let mut e = DefaultElement::new();
                e.insert("vertex_indices".into(), Property::ListInt(t.iter().map(|&i| i as i32).collect()));
                e
            })
            .collect();
        ply.payload.insert("vertex".into(), verts);
        ply.payload.insert("face".into(), faces);
        ply_rs_bw::writer::Writer::new().write_ply(out, &mut ply).map(|_| ())
    }

    /// Reads a PLY (ASCII or binary; vertex x y z, optional red green blue, faces triangulated
    /// as fans), a Wavefront OBJ (`v`, `f`; vertex colours after the coordinates) or a glTF 2.0
    /// / GLB file (TRIANGLES primitives of the default scene, node transforms applied, COLOR_0).
    pub fn read(path: &Path) -> Result<TriangleMesh, MeshError> {
        let mesh = Self::read_vertices(path)?;
        if mesh.triangles.is_empty() {
            return Err(MeshError::input(path, "the mesh has no triangles"));
        }
        Ok(mesh)
    }

    /// Like [`Self::read`] but a file without faces (a point cloud) is fine.
    pub fn read_vertices(path: &Path) -> Result<TriangleMesh, MeshError> {
        let err = |why: String| MeshError::input(path, why);
        let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
        let mesh = match ext.as_str() {
            "ply" => {
                let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
                let size = file.metadata().map_err(|e| err(e.to_string()))?.len();
                let parser = ply_rs_bw::parser::Parser::<DefaultElement>::new();
                let mut r = ply_rs_bw::parser::Reader::new(std::io::BufReader::new(file));
                let header = parser.read_header(&mut r).map_err(|e| err(format!("not a readable PLY: {e}")))?;
                check_ply_counts(&header, size).map_err(err)?;
                let payload = parser.read_payload(&mut r, &header).map_err(|e| err(format!("not a readable PLY: {e}")))?;
                let num = |p: Option<&Property>| -> Option<f32> {
                    Some(match p? {
                        Property::Float(v) => *v,
                        Property::Double(v) => *v as f32,
                        Property::Int(v) => *v as f32,
                        Property::UInt(v) => *v as f32,
                        Property::Short(v) => *v as f32,
                        Property::UShort(v) => *v as f32,
                        Property::UChar(v) => *v as f32,
                        Property::Char(v) => *v as f32,
                        _ => return None,
                    })
                };
                let verts = payload.get("vertex").ok_or_else(|| err("no vertex element".into()))?;
                let mut vertices = Vec::with_capacity(verts.len());
                let mut colors = Vec::new();
                for v in verts {
                    let p = [num(v.get("x")), num(v.get("y")), num(v.get("z"))];
                    let [Some(x), Some(y), Some(z)] = p else { return Err(err("a vertex lacks x, y or z".into())) };
                    vertices.push([x, y, z]);
                    if let (Some(r), Some(g), Some(b)) = (num(v.get("red")), num(v.get("green")), num(v.get("blue"))) {
                        colors.push([r as u8, g as u8, b as u8]);
                    }
                }
                let mut triangles = Vec::new();
                for f in payload.get("face").map(|f| f.as_slice()).unwrap_or(&[]) {
                    let idx: Vec<u32> = match f.get("vertex_indices").or_else(|| f.get("vertex_index")) {
                        Some(Property::ListInt(v)) => v.iter().map(|&i| i.max(0) as u32).collect(),
                        Some(Property::ListUInt(v)) => v.clone(),
                        Some(Property::ListUChar(v)) => v.iter().map(|&i| i as u32).collect(),
                        Some(Property::ListUShort(v)) => v.iter().map(|&i| i as u32).collect(),
                        Some(Property::ListShort(v)) => v.iter().map(|&i| i.max(0) as u32).collect(),
                        _ => return Err(err("a face lacks vertex_indices".into())),
                    };
                    for k in 1..idx.len().saturating_sub(1) {
                        triangles.push([idx[0], idx[k], idx[k + 1]]);
                    }
                }
                let colors = (colors.len() == vertices.len() && !colors.is_empty()).then_some(colors);
                TriangleMesh { vertices, triangles, colors }
            }
            "obj" => {
                let file = std::fs::File::open(path).map_err(|e| err(e.to_string()))?;
                let mut vertices = Vec::new();
                let mut colors = Vec::new();
                let mut triangles = Vec::new();
                for (ln, line) in std::io::BufReader::new(file).lines().enumerate() {
                    let line = line.map_err(|e| err(e.to_string()))?;
                    let mut it = line.split_whitespace();
                    match it.next() {
                        Some("v") => {
                            let v: Vec<f32> = it.map(|s| s.parse().map_err(|_| err(format!("line {}: bad number {s:?}", ln + 1)))).collect::<Result<_, _>>()?;
                            if v.len() < 3 {
                                return Err(err(format!("line {}: a vertex needs 3 coordinates", ln + 1)));
                            }
                            vertices.push([v[0], v[1], v[2]]);
                            if v.len() >= 6 {
                                colors.push([v[3], v[4], v[5]].map(|c| (c.clamp(0.0, 1.0) * 255.0).round() as u8));
                            }
                        }
                        Some("f") => {
                            let n = vertices.len() as i64;
                            let idx: Vec<u32> = it
                                .map(|s| {
                                    let i: i64 =
                                        s.split('/').next().unwrap_or("").parse().map_err(|_| err(format!("line {}: bad face index {s:?}", ln + 1)))?;
                                    let i = if i < 0 { n + i } else { i - 1 };
                                    Ok(i.max(0) as u32)
                                })
                                .collect::<Result<_, MeshError>>()?;
                            for k in 1..idx.len().saturating_sub(1) {
                                triangles.push([idx[0], idx[k], idx[k + 1]]);
                            }
                        }
                        _ => {}
                    }
                }
                let colors = (colors.len() == vertices.len() && !colors.is_empty()).then_some(colors);
                TriangleMesh { vertices, triangles, colors }
            }
            "glb" | "gltf" => read_gltf(path).map_err(err)?,
            other => return Err(err(format!("mesh format {other:?} is not supported (PLY, OBJ, glTF/GLB)"))),
        };
        mesh.validate().map_err(err)?;
        Ok(mesh)
    }
}
/// The header's element counts against the file's size: each record takes at least its
/// scalars' bytes (binary) or a character per property and a line end (ASCII). A header that
/// declares more records than that (the fuzzer's: 4 billion records of an element without
/// properties, read as 0 bytes each for minutes) is refused before the payload is read.
fn check_ply_counts(header: &ply_rs_bw::ply::Header, file_size: u64) -> Result<(), String> {
    let bytes = |t: &ScalarType| -> u64 {
        match t {
            ScalarType::Char | ScalarType::UChar => 1,
            ScalarType::Short | ScalarType::UShort => 2,
            ScalarType::Int | ScalarType::UInt | ScalarType::Float => 4,
            ScalarType::Double => 8,
        }
    };
    let mut total: u64 = 0;
    for (name, e) in header.elements.iter() {
        let record = match header.encoding {
            Encoding::Ascii => e.properties.len() as u64 + 1,
            Encoding::BinaryBigEndian | Encoding::BinaryLittleEndian => e
                .properties
                .iter()
                .map(|(_, p)| match &p.data_type {
                    PropertyType::Scalar(t) => bytes(t),
                    PropertyType::List(count, _) => bytes(count),
                })
                .sum::<u64>()
                .max(1),
        };
        total = total.saturating_add((e.count as u64).saturating_mul(record));
        if total > file_size {
            return Err(format!("the header declares {} `{name}` records, more than the file's {file_size} bytes can hold", e.count));
        }
    }
    Ok(())
}

/// Every TRIANGLES primitive of a glTF 2.0 / GLB file's default scene, with node transforms
/// applied and COLOR_0 as vertex colours. Buffers: the GLB's binary chunk or external files
/// beside a .gltf (embedded base64 data URIs are not read).
fn read_gltf(path: &Path) -> Result<TriangleMesh, String> {
    // The gltf crate (1.4) panics on some malformed files instead of returning an error (found
    // by fuzzing: an accessor index past the end in its own validation, a GLB length below the
    // header size, reads past a buffer's end): a panic there is a bad file, reported as one.
    std::panic::catch_unwind(|| read_gltf_unguarded(path)).unwrap_or_else(|panic| Err(format!("not a readable glTF (malformed: {})", panic_text(&panic))))
}

fn panic_text(panic: &Box<dyn std::any::Any + Send>) -> String {
    panic.downcast_ref::<&str>().map(|s| s.to_string()).or_else(|| panic.downcast_ref::<String>().cloned()).unwrap_or_else(|| "unknown".into())
}

fn read_gltf_unguarded(path: &Path) -> Result<TriangleMesh, String> {
    let bytes = std::fs::read(path).map_err(|e| e.to_string())?;
    // The two crate panics known, checked before the crate sees the file (the fuzzers abort on
    // any panic, caught or not).
    if bytes.starts_with(b"glTF") && bytes.get(8..12).is_none_or(|l| u32::from_le_bytes([l[0], l[1], l[2], l[3]]) < 12) {
        return Err("not a readable GLB: the header's length field is below the 12-byte header".into());
    }
    let unchecked = gltf::Gltf::from_slice_without_validation(&bytes).map_err(|e| format!("not a readable glTF: {e}"))?;
    let root = unchecked.as_json();
    for (m, mesh) in root.meshes.iter().enumerate() {
        for p in &mesh.primitives {
            if let Some(a) = p.attributes.values().chain(&p.indices).find(|a| a.value() >= root.accessors.len()) {
                return Err(format!("not a readable glTF: mesh {m} names accessor {} of {}", a.value(), root.accessors.len()));
            }
            use gltf::json::mesh::Semantic;
            let attribute = |s: Semantic| p.attributes.get(&gltf::json::validation::Checked::Valid(s));
            for (accessor, what) in [(attribute(Semantic::Positions), "POSITION"), (attribute(Semantic::Colors(0)), "COLOR_0"), (p.indices.as_ref(), "indices")]
            {
                if let Some(a) = accessor {
                    check_accessor(root, a.value(), what).map_err(|why| format!("not a readable glTF: mesh {m}: {why}"))?;
                }
            }
        }
    }
    // Validated without parsing the file again.
    let document = gltf::Document::from_json(unchecked.document.into_json()).map_err(|e| format!("not a readable glTF: {e}"))?;
    let gltf = gltf::Gltf { document, blob: unchecked.blob };
    let mut buffers = Vec::new();
    for b in gltf.buffers() {
        let data = match b.source() {
            gltf::buffer::Source::Bin => gltf.blob.clone().ok_or("the GLB has no binary chunk")?,
            gltf::buffer::Source::Uri(uri) if uri.starts_with("data:") => {
                return Err("embedded data: URIs are not supported; use a GLB or an external .bin".into());
            }
            gltf::buffer::Source::Uri(uri) => {
                let p = path.parent().unwrap_or(Path::new(".")).join(uri);
                std::fs::read(&p).map_err(|e| format!("buffer {}: {e}", p.display()))?
            }
        };
        if data.len() < b.length() {
            return Err(format!("buffer {} holds {} bytes, the file says {}", b.index(), data.len(), b.length()));
        }
        buffers.push(data);
    }
    let mut mesh = TriangleMesh::default();
    let scene = gltf.default_scene().or_else(|| gltf.scenes().next()).ok_or("the file has no scene")?;
    let mut stack: Vec<(gltf::Node, [[f32; 4]; 4])> = scene.nodes().map(|n| (n, identity4())).collect();
    // glTF nodes form trees (one parent each); a file whose children lead back in a cycle
    // would otherwise be walked forever.
    let (mut visits, nodes) = (0usize, gltf.nodes().count());
    while let Some((node, parent)) = stack.pop() {
        visits += 1;
        if visits > nodes {
            return Err("the node hierarchy is not a tree (a node is reached twice, or children form a cycle)".into());
        }
        let world = mul4(&parent, &node.transform().matrix());
        if let Some(m) = node.mesh() {
            for prim in m.primitives().filter(|p| p.mode() == gltf::mesh::Mode::Triangles) {
                let reader = prim.reader(|b| buffers.get(b.index()).map(|d| d.as_slice()));
                let Some(pos) = reader.read_positions() else { continue };
                let verts: Vec<[f32; 3]> = pos.map(|p| transform_point(&world, p)).collect();
                let n = verts.len();
                let colors: Vec<[u8; 3]> = match reader.read_colors(0) {
                    Some(c) => c.into_rgb_u8().collect(),
                    None => vec![[200, 200, 200]; n],
                };
                let idx: Vec<u32> = match reader.read_indices() {
                    Some(i) => i.into_u32().collect(),
                    None => (0..n as u32).collect(),
                };
                let part = TriangleMesh { vertices: verts, triangles: idx.chunks_exact(3).map(|t| [t[0], t[1], t[2]]).collect(), colors: Some(colors) };
                part.validate()?;
                mesh.append(&part);
            }
        }
        for child in node.children() {
            stack.push((child, world));
        }
    }
    Ok(mesh)
}

/// The element types the glTF spec allows for the attributes read here, and a buffer-view
/// stride no shorter than an element: the gltf crate's reader asserts both (a panic, not an
/// error) when a file breaks them.
fn check_accessor(root: &gltf::json::Root, index: usize, what: &str) -> Result<(), String> {
    use gltf::json::accessor::{ComponentType as C, GenericComponentType, Type as T};
    use gltf::json::validation::Checked::Valid;
    let a = &root.accessors[index];
    let (Valid(ty), Valid(GenericComponentType(ct))) = (&a.type_, &a.component_type) else {
        return Err(format!("{what} accessor {index} has an unknown type"));
    };
    let allowed = match what {
        "POSITION" => matches!((ty, ct), (T::Vec3, C::F32)),
        "COLOR_0" => matches!((ty, ct), (T::Vec3 | T::Vec4, C::F32 | C::U8 | C::U16)),
        _ => matches!((ty, ct), (T::Scalar, C::U8 | C::U16 | C::U32)),
    };
    if !allowed {
        return Err(format!("{what} accessor {index} is {ty:?} of {ct:?}, which the glTF spec does not allow"));
    }
    let element = ty.multiplicity() * ct.size();
    if let Some(view) = a.buffer_view.as_ref() {
        let view = root.buffer_views.get(view.value()).ok_or_else(|| format!("{what} accessor {index} names a missing buffer view"))?;
        if let Some(stride) = view.byte_stride.filter(|s| s.0 < element) {
            return Err(format!("{what} accessor {index}: byte stride {} is shorter than its {element}-byte elements", stride.0));
        }
    }
    Ok(())
}

fn identity4() -> [[f32; 4]; 4] {
    let mut m = [[0.0; 4]; 4];
    for (i, row) in m.iter_mut().enumerate() {
        row[i] = 1.0;
    }
    m
}

/// Column-major 4x4 product (glTF's layout: `m[column][row]`).
fn mul4(a: &[[f32; 4]; 4], b: &[[f32; 4]; 4]) -> [[f32; 4]; 4] {
    let mut out = [[0.0; 4]; 4];
    for c in 0..4 {
        for r in 0..4 {
            out[c][r] = (0..4).map(|k| a[k][r] * b[c][k]).sum();
        }
    }
    out
}

fn transform_point(m: &[[f32; 4]; 4], p: [f32; 3]) -> [f32; 3] {
    let mut out = [0.0; 3];
    for (r, o) in out.iter_mut().enumerate() {
        *o = m[0][r] * p[0] + m[1][r] * p[1] + m[2][r] * p[2] + m[3][r];
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_ply_header_declaring_more_records_than_the_file_holds_is_refused_at_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("absurd.ply");
        let header = "ply\nformat binary_little_endian 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\n\
                      element junk 4000000000\nelement face 1\nproperty list uchar int vertex_indices\nend_header\n";
        let mut bytes = header.as_bytes().to_vec();
        for v in [[0f32, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0]] {
            bytes.extend(v.iter().flat_map(|c| c.to_le_bytes()));
        }
        bytes.push(3);
        bytes.extend([0i32, 1, 2].iter().flat_map(|i| i.to_le_bytes()));
        std::fs::write(&path, &bytes).unwrap();
        let e = TriangleMesh::read(&path).unwrap_err().to_string();
        assert!(e.contains("4000000000 `junk` records") && e.contains("absurd.ply"), "{e}");
        // The same file without the absurd element reads.
        let fine = header.replace("element junk 4000000000\n", "");
        let mut good = fine.into_bytes();
        good.extend(&bytes[header.len()..]);
        std::fs::write(&path, &good).unwrap();
        assert_eq!(TriangleMesh::read(&path).unwrap().triangles, vec![[0, 1, 2]]);
    }

    #[test]
    fn ply_round_trip() {
        let mesh = TriangleMesh {
            vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.5]],
            triangles: vec![[0, 1, 2]],
            colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255]]),
        };
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("m.ply");
        mesh.write_ply(&mut std::fs::File::create(&p).unwrap()).unwrap();
        assert_eq!(TriangleMesh::read(&p).unwrap(), mesh);
    }
}
