//! Writes the seed inputs of the fuzz targets whose formats evrecon itself writes (EVT 3.0,
//! predictions, meshes, weights, LoRA adapters, depth priors, settings, intrinsics, TUM poses)
//! into `fuzz/corpus/TARGET/`. The seeds of the formats evrecon only reads come from
//! `scripts/fuzz-seeds` (prefixes of the shared recordings, small files made with h5py /
//! numpy). Run through `scripts/fuzz-seeds`; the output is deterministic.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::collections::HashMap;
use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::events::{EventBatch, Evt3Writer};
use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use evrecon_model::train::{LoraTrainer, TrainableModel};
use evrecon_model::{Vggt, VggtConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};

fn corpus(target: &str) -> PathBuf {
    let dir = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/corpus").join(target);
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

fn put(target: &str, name: &str, bytes: &[u8]) {
    std::fs::write(corpus(target).join(name), bytes).unwrap();
}

fn copy(target: &str, name: &str, from: &Path) {
    std::fs::copy(from, corpus(target).join(name)).unwrap();
}

fn main() {
    let scratch = tempfile::tempdir().unwrap();
    let camera = CameraModel { width: 8, height: 6, fx: 7.0, fy: 7.0, cx: 3.5, cy: 2.5, distortion: Distortion::None };

    // EVT 3.0: a few events with a TIME_HIGH wrap-around, and a vector run.
    let mut batch = EventBatch::default();
    for i in 0..40u16 {
        batch.push(i as i64 * 300, i % 8, (i / 8) % 6, (i % 2) as u8);
    }
    for x in 0..12u16 {
        batch.push(20_000, x, 3, 1);
    }
    let mut w = Evt3Writer::new(Vec::new(), 16, 8).unwrap();
    w.write_batch(&batch).unwrap();
    let evt3 = w.finish().unwrap();
    put("evt3", "writer.raw", &evt3);
    put("sniff", "writer.raw", &evt3);

    // Predictions: two frames.
    let frames: Vec<FrameGeometry> = (0..2)
        .map(|i| FrameGeometry {
            index: i,
            t_us: 50_000 * i as i64,
            camera,
            cam_from_world: Isometry3::from_parts(Translation3::new(0.1 * i as f64, 0.0, 0.0), UnitQuaternion::identity()),
            depth: (0..48).map(|k| 1.0 + k as f32 * 0.01).collect(),
            confidence: vec![2.0; 48],
            colors: Some(vec![[10, 20, 30]; 48]),
        })
        .collect();
    let p = scratch.path().join("predictions.safetensors");
    evrecon_export::predictions::write_predictions(&p, &frames, "seed").unwrap();
    copy("predictions", "two-frames.safetensors", &p);

    // Meshes: a tetrahedron in PLY (binary and ASCII), OBJ and GLB.
    let mesh = TriangleMesh {
        vertices: vec![[0.0, 0.0, 0.0], [1.0, 0.0, 0.0], [0.0, 1.0, 0.0], [0.0, 0.0, 1.0]],
        triangles: vec![[0, 2, 1], [0, 1, 3], [0, 3, 2], [1, 2, 3]],
        colors: Some(vec![[255, 0, 0], [0, 255, 0], [0, 0, 255], [255, 255, 255]]),
    };
    for (name, encoding) in [("binary.ply", evrecon_export::ply::PlyEncoding::Binary), ("ascii.ply", evrecon_export::ply::PlyEncoding::Ascii)] {
        let p = scratch.path().join(name);
        evrecon_export::ply::write_mesh(&p, &mesh, encoding).unwrap();
        copy("mesh_ply", name, &p);
    }
    put(
        "mesh_obj",
        "tetrahedron.obj",
        b"# tetrahedron\nv 0 0 0 1 0 0\nv 1 0 0 0 1 0\nv 0 1 0 0 0 1\nv 0 0 1 1 1 1\nf 1 3 2\nf 1 2 4\nf 1/1/1 4/2/2 3/3/3\nf 2 3 4\n",
    );
    let p = scratch.path().join("mesh.glb");
    let content = evrecon_export::glb::GlbContent { cloud: None, mesh: Some(&mesh), cameras: &[], frustum_size: 0.1, max_points: None };
    evrecon_export::glb::write_glb(&p, &content).unwrap();
    copy("mesh_glb", "tetrahedron.glb", &p);

    // Weights of the tiny network (f16 to stay small) and a LoRA adapter for it.
    let config = VggtConfig::tiny();
    let model = TrainableModel::init(&config, 1, DType::F32, &Device::Cpu).unwrap();
    let weights: HashMap<String, Tensor> = model.weights(DType::F16).unwrap();
    let p = scratch.path().join("weights.safetensors");
    candle_core::safetensors::save(&weights, &p).unwrap();
    copy("weights_safetensors", "tiny-f16.safetensors", &p);
    let mut student =
        Vggt::from_var_builder(&config, candle_nn::VarBuilder::from_tensors(model.weights(DType::F32).unwrap(), DType::F32, &Device::Cpu), &Device::Cpu)
            .unwrap();
    let lora = LoraTrainer::attach(&mut student, 2, 4.0, 1).unwrap();
    let dir = scratch.path().join("adapter");
    std::fs::create_dir_all(&dir).unwrap();
    lora.save(&dir, DType::F16).unwrap();
    copy("lora_adapter", "tiny-r2.safetensors", &dir.join("adapter_model.safetensors"));

    // A depth prior.
    let mut prior = evrecon_recon::baselines::DepthPrior::new(8, 6);
    prior.add(&frames[0].depth, 8, 6);
    let p = scratch.path().join("prior.npy");
    prior.write(&p).unwrap();
    copy("depth_prior", "prior.npy", &p);

    // Intrinsics TOML (as simulate writes it), TUM poses, and a settings file.
    let distorted = CameraModel { distortion: Distortion::RadTan { k1: -0.1, k2: 0.01, p1: 0.001, p2: -0.001, k3: 0.0 }, ..camera };
    put("calib_toml", "pinhole.toml", toml::to_string(&camera).unwrap().as_bytes());
    put("calib_toml", "radtan.toml", toml::to_string(&distorted).unwrap().as_bytes());
    put("tum", "poses.txt", b"# timestamp tx ty tz qx qy qz qw\n0.0 0 0 0 0 0 0 1\n0.05 0.1 0 0 0 0.0998 0 0.995\n0.1 0.2 0.01 0 0 0.198 0 0.980\n");
    let fusion = evrecon_recon::fusion::FusionOptions {
        consistency: Some(Default::default()),
        outliers: Some(Default::default()),
        depth_range: Some([0.1, 50.0]),
        voxel: Some(0.05),
        ..Default::default()
    };
    let mut tables = toml::Table::new();
    tables.insert("align".into(), toml::Value::try_from(evrecon_recon::align::AlignOptions::default()).unwrap());
    tables.insert("loops".into(), toml::Value::try_from(evrecon_recon::loops::LoopOptions::default()).unwrap());
    tables.insert("fusion".into(), toml::Value::try_from(fusion).unwrap());
    tables.insert("tsdf".into(), toml::Value::try_from(evrecon_recon::tsdf::TsdfOptions::default()).unwrap());
    let settings = toml::to_string(&tables).unwrap();
    put("settings", "all-tables.toml", settings.as_bytes());
    println!("seeds written under fuzz/corpus/");
}
