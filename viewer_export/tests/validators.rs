//! Every export is read back by an independent reader: Khronos glTF-Validator (npm), Python
//! `plyfile` and `pycolmap` (PyPI), plus our own readers (gltf crate, ply-rs). The tools live
//! in `target/validators/`, installed by `scripts/install-validators` (the README's test
//! command runs it first); without them these tests fail and say how to install them.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};
use std::process::Command;

use evrecon_core::frame_store::FrameHeader;
use evrecon_core::geometry::{FrameGeometry, PointCloud};
use evrecon_core::mesh::TriangleMesh;
use evrecon_core::sim_folder::SimFolder;
use evrecon_export::colmap::{ColmapFormat, build_model, write_model};
use evrecon_export::glb::{GlbContent, write_glb};
use evrecon_export::ply::{PlyEncoding, write_mesh, write_point_cloud};
use evrecon_export::predictions::{read_predictions, write_predictions};

fn validators() -> PathBuf {
    evrecon_tests::validators_dir()
}

fn python(script: &str) -> String {
    evrecon_tests::python(script)
}

/// The orbit sample's GT frames, a cloud back-projected from every 3rd pixel, and the GT mesh.
fn scene() -> (Vec<FrameGeometry>, PointCloud, TriangleMesh) {
    let dir = evrecon_tests::sample("orbit");
    let folder = SimFolder::open(&dir).expect("shipped sample");
    let frames: Vec<FrameGeometry> = (0..folder.frames.len()).map(|i| folder.load_frame(i).unwrap()).collect();
    let mut cloud = PointCloud::default();
    for f in frames.iter().step_by(4) {
        let wfc = f.world_from_cam();
        for v in (0..f.height()).step_by(3) {
            for u in (0..f.width()).step_by(3) {
                if let Some(d) = f.depth_at(u, v) {
                    let p = wfc * f.unproject_cam(u as f64, v as f64, d as f64);
                    cloud.positions.push([p.x as f32, p.y as f32, p.z as f32]);
                    cloud.colors.push(f.colors.as_ref().unwrap()[v * f.width() + u]);
                    cloud.normals.push([0.0, 0.0, 1.0]);
                    cloud.confidence.push(1.0 + u as f32 / 100.0);
                    cloud.views.push((v % 7) as u8);
                    cloud.frame.push(f.index as u32);
                }
            }
        }
    }
    let mesh = TriangleMesh::read(&dir.join("mesh.ply")).unwrap();
    (frames, cloud, mesh)
}

fn no_temp_files(dir: &Path) {
    let left: Vec<_> = std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".tmp-")).collect();
    assert!(left.is_empty(), "temporary files left: {left:?}");
}

#[test]
fn ply_is_read_back_by_plyfile_and_ply_rs() {
    let (_, cloud, mesh) = scene();
    let tmp = tempfile::tempdir().unwrap();
    for (enc, name) in [(PlyEncoding::Binary, "cloud.ply"), (PlyEncoding::Ascii, "cloud_ascii.ply")] {
        let path = tmp.path().join(name);
        write_point_cloud(&path, &cloud, enc).unwrap();
        let k = cloud.len() / 2;
        let out = python(&format!(
            "import plyfile; d = plyfile.PlyData.read('{}'); v = d['vertex']; print(d.text, v.count, ','.join(p.name for p in v.properties)); r = v[{k}]; print(' '.join(repr(float(r[n])) for n in ('x','y','z','confidence','red','views','frame')))",
            path.display()
        ));
        let mut lines = out.lines();
        let head: Vec<&str> = lines.next().unwrap().split(' ').collect();
        assert_eq!(head[0], if enc == PlyEncoding::Ascii { "True" } else { "False" });
        assert_eq!(head[1].parse::<usize>().unwrap(), cloud.len());
        assert_eq!(head[2], "x,y,z,nx,ny,nz,red,green,blue,confidence,views,frame");
        let vals: Vec<f64> = lines.next().unwrap().split(' ').map(|v| v.parse().unwrap()).collect();
        let want = [
            cloud.positions[k][0] as f64,
            cloud.positions[k][1] as f64,
            cloud.positions[k][2] as f64,
            cloud.confidence[k] as f64,
            cloud.colors[k][0] as f64,
            cloud.views[k] as f64,
            cloud.frame[k] as f64,
        ];
        for (a, b) in vals.iter().zip(want) {
            assert!((a - b).abs() <= 1e-6 * b.abs().max(1.0), "plyfile read {vals:?}, wrote {want:?}");
        }
    }
    let mesh_path = tmp.path().join("mesh.ply");
    write_mesh(&mesh_path, &mesh, PlyEncoding::Binary).unwrap();
    let back = TriangleMesh::read(&mesh_path).unwrap();
    assert_eq!(back.vertices, mesh.vertices);
    assert_eq!(back.triangles, mesh.triangles);
    let out = python(&format!("import plyfile; d = plyfile.PlyData.read('{}'); print(d['vertex'].count, d['face'].count)", mesh_path.display()));
    assert_eq!(out.trim(), format!("{} {}", mesh.vertices.len(), mesh.triangles.len()));
    no_temp_files(tmp.path());
}

#[test]
fn glb_passes_the_khronos_validator_and_reads_back() {
    let (frames, cloud, mesh) = scene();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("scene.glb");
    let cameras: Vec<FrameHeader> = frames.iter().map(FrameHeader::of).collect();
    let content = GlbContent { cloud: Some(&cloud), mesh: Some(&mesh), cameras: &cameras, frustum_size: 0.3, max_points: None };
    write_glb(&path, &content).unwrap();
    let out = Command::new("node").arg(validators().join("node/validate.js")).arg(&path).output().expect("run node");
    let report = String::from_utf8_lossy(&out.stdout);
    assert!(out.status.success(), "validator failed: {report}{}", String::from_utf8_lossy(&out.stderr));
    assert!(report.starts_with("errors=0 warnings=0"), "glTF-Validator: {report}");
    // Our own reader: node names, counts, positions (y-up) and colours.
    let bytes = std::fs::read(&path).unwrap();
    let gltf = gltf::Gltf::from_slice(&bytes).unwrap();
    let blob = gltf.blob.clone().unwrap();
    let names: Vec<&str> = gltf.nodes().filter_map(|n| n.name()).collect();
    assert_eq!(names, ["point_cloud", "mesh", "cameras", "trajectory"]);
    let node = gltf.nodes().next().unwrap();
    let prim = node.mesh().unwrap().primitives().next().unwrap();
    let reader = prim.reader(|_| Some(&blob));
    let pos: Vec<[f32; 3]> = reader.read_positions().unwrap().collect();
    assert_eq!(pos.len(), cloud.len());
    let p = cloud.positions[17];
    assert_eq!(pos[17], [p[0], -p[1], -p[2]]);
    let col: Vec<[u8; 4]> = reader.read_colors(0).unwrap().into_rgba_u8().collect();
    assert_eq!(&col[17][..3], &cloud.colors[17]);
    // --max-points caps explicitly.
    let capped = tmp.path().join("capped.glb");
    write_glb(&capped, &GlbContent { max_points: Some(1000), ..content }).unwrap();
    let g = gltf::Gltf::from_slice(&std::fs::read(&capped).unwrap()).unwrap();
    let n = g.nodes().next().unwrap().mesh().unwrap().primitives().next().unwrap().get(&gltf::Semantic::Positions).unwrap().count();
    assert!((900..=1000).contains(&n), "{n} points for --max-points 1000");
    // Our mesh reader (the simulator's `--scene FILE.glb`) reads the mesh node back, skipping
    // points and lines; coordinates come back in glTF's y-up frame.
    let back = TriangleMesh::read(&path).unwrap();
    assert_eq!(back.triangles, mesh.triangles);
    assert_eq!(back.vertices.len(), mesh.vertices.len());
    assert!(back.vertices.iter().zip(&mesh.vertices).all(|(a, b)| *a == [b[0], -b[1], -b[2]]));
    // Deterministic bytes.
    let again = tmp.path().join("again.glb");
    write_glb(&again, &content).unwrap();
    assert_eq!(std::fs::read(&again).unwrap(), bytes);
    no_temp_files(tmp.path());
}

#[test]
fn colmap_model_is_read_by_pycolmap() {
    let (frames, cloud, _) = scene();
    let names: Vec<String> = (0..frames.len()).map(|i| format!("{i:06}.png")).collect();
    let sub = PointCloud {
        positions: cloud.positions.iter().step_by(10).copied().collect(),
        colors: cloud.colors.iter().step_by(10).copied().collect(),
        ..Default::default()
    };
    let model = build_model(&frames, &names, &sub).unwrap();
    assert_eq!(model.cameras.len(), 1, "one shared intrinsics");
    let tracked = model.points.iter().filter(|p| p.3.len() >= 2).count();
    assert!(tracked * 2 > model.points.len(), "most points are seen by several frames ({tracked} of {})", model.points.len());
    for format in [ColmapFormat::Text, ColmapFormat::Binary] {
        let tmp = tempfile::tempdir().unwrap();
        write_model(tmp.path(), &model, format).unwrap();
        let out = python(&format!(
            "import pycolmap; r = pycolmap.Reconstruction('{}'); im = r.images[3]; p = im.cam_from_world() if callable(im.cam_from_world) else im.cam_from_world; print(r.num_cameras(), r.num_images(), r.num_points3D()); print(' '.join(repr(float(v)) for v in list(p.rotation.quat) + list(p.translation))); pt = r.points3D[5]; print(pt.track.length(), ' '.join(repr(float(v)) for v in pt.xyz))",
            tmp.path().display()
        ));
        let mut lines = out.lines();
        assert_eq!(lines.next().unwrap(), format!("1 {} {}", frames.len(), sub.len()), "{format:?}");
        let pose: Vec<f64> = lines.next().unwrap().split(' ').map(|v| v.parse().unwrap()).collect();
        let f = &frames[2];
        let q = f.cam_from_world.rotation.into_inner();
        let t = f.cam_from_world.translation.vector;
        let want = [q.i, q.j, q.k, q.w, t.x, t.y, t.z]; // pycolmap quat is xyzw
        for (a, b) in pose.iter().zip(want) {
            assert!((a - b).abs() < 1e-9, "{format:?}: pose {pose:?} vs {want:?}");
        }
        let pt: Vec<f64> = lines.next().unwrap().split(' ').map(|v| v.parse().unwrap()).collect();
        assert_eq!(pt[0] as usize, model.points[4].3.len());
        for k in 0..3 {
            assert!((pt[1 + k] - model.points[4].1[k]).abs() < 1e-6);
        }
        no_temp_files(tmp.path());
    }
}

#[test]
fn predictions_round_trip_and_bad_files_are_named() {
    let (frames, _, _) = scene();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("predictions.safetensors");
    write_predictions(&path, &frames, "ground-truth").unwrap();
    let (back, source) = read_predictions(&path).unwrap();
    assert_eq!(source, "ground-truth");
    assert_eq!(back.len(), frames.len());
    for (a, b) in back.iter().zip(&frames) {
        assert_eq!(a.depth, b.depth);
        assert_eq!(a.t_us, b.t_us);
        assert!((a.center() - b.center()).norm() < 1e-12);
        assert!(a.cam_from_world.rotation.angle_to(&b.cam_from_world.rotation) < 1e-12);
        assert_eq!(a.camera.fx, b.camera.fx);
    }
    std::fs::write(tmp.path().join("bad.safetensors"), b"12345678junk").unwrap();
    let e = read_predictions(&tmp.path().join("bad.safetensors")).unwrap_err().to_string();
    assert!(e.contains("bad.safetensors") && e.contains("not a safetensors"), "{e}");
    // A write that cannot complete leaves nothing behind.
    let missing = tmp.path().join("no/such/dir/p.safetensors");
    assert!(write_predictions(&missing, &frames, "x").is_err());
    no_temp_files(tmp.path());
}

#[test]
fn rrd_is_verified_and_read_by_the_rerun_sdk_of_the_same_version() {
    let (frames, cloud, mesh) = scene();
    let tmp = tempfile::tempdir().unwrap();
    let path = tmp.path().join("scene.rrd");
    evrecon_export::rrd::write_rrd(&path, &frames, Some(&cloud), Some(&mesh), 0.01).unwrap();
    let rerun = validators().join("venv/bin/rerun");
    assert!(rerun.is_file(), "rerun CLI missing: run scripts/install-validators");
    let out = Command::new(&rerun).args(["rrd", "verify"]).arg(&path).output().unwrap();
    assert!(out.status.success(), "rerun rrd verify: {}{}", String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
    let out = python(&format!(
        "import rerun as rr, collections\nrows = collections.Counter()\nfor c in rr.experimental.RrdReader('{}').store().stream().to_chunks(): rows[str(c.entity_path)] += c.num_rows\nfor k in sorted(rows): print(k, rows[k])",
        path.display()
    ));
    let rows: std::collections::HashMap<&str, usize> = out.lines().filter_map(|l| l.rsplit_once(' ')).map(|(k, v)| (k, v.parse().unwrap())).collect();
    for e in ["/world/camera", "/world/camera/image", "/world/camera/image/depth", "/world/camera/image/frame", "/world/camera/image/confidence"] {
        assert_eq!(rows.get(e).copied(), Some(frames.len()), "{e}: {out}");
    }
    for e in ["/world/points", "/world/mesh", "/world/trajectory"] {
        assert!(rows.contains_key(e), "{e} missing: {out}");
    }
    no_temp_files(tmp.path());
}
