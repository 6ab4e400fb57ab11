//! Parity with the reference VGGT implementation on `shared/fixtures/vggt-tiny-a` (random
//! weights in the reference key layout): every recorded tensor within
//! max|diff| / max|ref| <= 1e-4 in f32, for the main, the square and the preprocessed runs,
//! and the preprocessing itself bit-exact.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::collections::HashMap;
use std::path::PathBuf;

use candle_core::{DType, Device, Tensor};
use evrecon_model::geometry::{encoding_to_matrices, unproject_depth};
use evrecon_model::preprocess::{Mode, load_and_preprocess};
use evrecon_model::{Predictions, Vggt};

const TOL: f64 = 1e-4;

fn fixture() -> PathBuf {
    evrecon_tests::shared("fixtures/vggt-tiny-a/weights.safetensors").parent().expect("a file in a folder").to_path_buf()
}

fn load(name: &str) -> HashMap<String, Tensor> {
    candle_core::safetensors::load(fixture().join(name), &Device::Cpu).unwrap()
}

fn values(t: &Tensor) -> Vec<f64> {
    t.to_dtype(DType::F64).unwrap().flatten_all().unwrap().to_vec1::<f64>().unwrap()
}

/// max |a - b| / max |b|; panics on shape mismatch.
fn rel_err(name: &str, got: &Tensor, want: &Tensor) -> f64 {
    assert_eq!(got.dims(), want.dims(), "{name}: shape");
    let (g, w) = (values(got), values(want));
    let max_ref = w.iter().fold(0f64, |m, v| m.max(v.abs()));
    let max_diff = g.iter().zip(&w).fold(0f64, |m, (a, b)| m.max((a - b).abs()));
    max_diff / max_ref.max(1e-30)
}

fn check(report: &mut Vec<String>, name: &str, got: &Tensor, want: &Tensor) {
    let e = rel_err(name, got, want);
    let line = format!("{name:32} {:?} rel {e:.2e}", want.dims());
    println!("{line}");
    if !(e <= TOL) {
        report.push(line);
    }
}

fn cameras(p: &Predictions, h: usize, w: usize) -> (Tensor, Tensor) {
    let enc = p.pose_enc().squeeze(0).unwrap().to_vec2::<f32>().unwrap();
    let mut ext: Vec<f32> = Vec::new();
    let mut k: Vec<f32> = Vec::new();
    for e in &enc {
        let (x, kk) = encoding_to_matrices(&e[..9].try_into().unwrap(), h, w);
        ext.extend(x.iter().flatten());
        k.extend(kk.iter().flatten());
    }
    let s = enc.len();
    (Tensor::from_vec(ext, (1, s, 3, 4), &Device::Cpu).unwrap(), Tensor::from_vec(k, (1, s, 3, 3), &Device::Cpu).unwrap())
}

fn unprojected(p: &Predictions, ext: &Tensor, k: &Tensor, h: usize, w: usize) -> Tensor {
    let s = ext.dim(1).unwrap();
    let depth = p.depth.squeeze(0).unwrap().flatten_from(1).unwrap().to_vec2::<f32>().unwrap();
    let e = ext.squeeze(0).unwrap().flatten_from(1).unwrap().to_vec2::<f32>().unwrap();
    let kk = k.squeeze(0).unwrap().flatten_from(1).unwrap().to_vec2::<f32>().unwrap();
    let mut pts = Vec::new();
    for f in 0..s {
        let em: [[f32; 4]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| e[f][i * 4 + j]));
        let km: [[f32; 3]; 3] = std::array::from_fn(|i| std::array::from_fn(|j| kk[f][i * 3 + j]));
        for p in unproject_depth(&depth[f], h, w, &em, &km) {
            pts.extend([p.x, p.y, p.z]);
        }
    }
    Tensor::from_vec(pts, (s, h, w, 3), &Device::Cpu).unwrap()
}

fn run(model: &Vggt, images: &Tensor, prefix: &str, out: &HashMap<String, Tensor>, report: &mut Vec<String>) {
    let (_, _, h, w) = images.dims4().unwrap();
    let p = model.forward(images, true).unwrap();
    let get = |k: &str| out.get(&format!("{prefix}{k}")).cloned();
    let agg = &p.aggregated;
    let dino = agg.dino.as_ref().expect("forward from images keeps the DINO outputs");
    for (name, t) in [
        ("patch_tokens", dino.patch_tokens.clone()),
        ("patch_embed_cls", dino.cls.clone()),
        ("patch_embed_reg", dino.registers.clone()),
        ("patch_embed_prenorm", dino.prenorm.clone()),
        ("pose_enc", p.pose_enc().clone()),
        ("depth", p.depth.clone()),
        ("depth_conf", p.depth_conf.clone()),
        ("world_points", p.world_points.clone()),
        ("world_points_conf", p.world_points_conf.clone()),
    ] {
        if let Some(want) = get(name) {
            check(report, &format!("{prefix}{name}"), &t, &want);
        }
    }
    for (i, t) in p.pose_enc_list.iter().enumerate() {
        check(report, &format!("{prefix}pose_enc_list.{i}"), t, &get(&format!("pose_enc_list.{i}")).expect("pose_enc_list"));
    }
    for (i, t) in agg.layers.iter().enumerate() {
        if let Some(want) = get(&format!("aggregated_tokens.{i}")) {
            check(report, &format!("{prefix}aggregated_tokens.{i}"), t.as_ref().unwrap(), &want);
        }
    }
    let (ext, k) = cameras(&p, h, w);
    check(report, &format!("{prefix}extrinsic"), &ext, &get("extrinsic").unwrap());
    check(report, &format!("{prefix}intrinsic"), &k, &get("intrinsic").unwrap());
    if let Some(want) = get("world_points_from_depth") {
        check(report, &format!("{prefix}world_points_from_depth"), &unprojected(&p, &ext, &k, h, w), &want);
    }
    let psi = get("patch_start_idx").unwrap().to_vec1::<i64>().unwrap()[0];
    assert_eq!(psi as usize, agg.patch_start_idx);
}

#[test]
fn tiny_vggt_matches_the_reference() {
    let model = Vggt::load_dir(&fixture(), &Device::Cpu).unwrap_or_else(|e| panic!("{e}"));
    let input = load("input.safetensors");
    let out = load("output.safetensors");
    let mut report = Vec::new();
    run(&model, &input["images"], "", &out, &mut report);
    run(&model, &input["square_images"], "sq_", &out, &mut report);
    run(&model, &input["pp_crop_images"], "pp_", &out, &mut report);
    assert!(report.is_empty(), "tensors beyond {TOL}:\n{}", report.join("\n"));
}

#[test]
fn preprocessing_matches_pil_exactly() {
    let input = load("input.safetensors");
    let img = fixture().join("images");
    let crop = load_and_preprocess(&[img.join("a1_rgb_160x40.png"), img.join("a2_rgba_150x34.png")], Mode::Crop, &Device::Cpu).unwrap();
    let pad = load_and_preprocess(&[img.join("a3_gray_40x100.png")], Mode::Pad, &Device::Cpu).unwrap();
    for (name, got) in [("pp_crop_images", crop), ("pp_pad_images", pad)] {
        let want = &input[name];
        assert_eq!(got.dims(), want.dims(), "{name}");
        let (g, w) = (values(&got), values(want));
        let worst = g.iter().zip(&w).map(|(a, b)| ((a - b) * 255.0).abs()).fold(0f64, f64::max);
        let wrong = g.iter().zip(&w).filter(|(a, b)| ((*a - *b) * 255.0).abs() > 0.01).count();
        assert_eq!(wrong, 0, "{name}: {wrong} of {} values differ (worst by {worst:.2}/255)", g.len());
    }
}

mod lora_and_errors {
    use super::*;
    use evrecon_model::{Checkpoint, LoraAdapter, LoraMode, ModelError, VggtConfig};

    fn config() -> VggtConfig {
        serde_json::from_str(&std::fs::read_to_string(fixture().join("config.json")).unwrap()).unwrap()
    }

    /// A PEFT adapter on some aggregator Linears, with random A and B.
    fn write_adapter(dir: &std::path::Path) -> PathBuf {
        let dev = Device::Cpu;
        let r = 4;
        let mut t = HashMap::new();
        for (m, (out, inp)) in [
            ("aggregator.frame_blocks.0.attn.qkv", (192, 64)),
            ("aggregator.global_blocks.2.mlp.fc1", (256, 64)),
            ("aggregator.frame_blocks.3.attn.proj", (64, 64)),
        ] {
            t.insert(format!("base_model.model.{m}.lora_A.weight"), Tensor::randn(0f32, 0.3, (r, inp), &dev).unwrap());
            t.insert(format!("base_model.model.{m}.lora_B.weight"), Tensor::randn(0f32, 0.3, (out, r), &dev).unwrap());
        }
        let path = dir.join("adapter_model.safetensors");
        candle_core::safetensors::save(&t, &path).unwrap();
        std::fs::write(dir.join("adapter_config.json"), r#"{"r": 4, "lora_alpha": 8, "target_modules": ["qkv", "proj", "fc1", "fc2"]}"#).unwrap();
        path
    }

    /// A PyTorch `.pt` state dict of the same weights (written by a stdlib-only script in the
    /// layout torch.save uses) gives bit-identical predictions.
    #[test]
    fn pytorch_pt_state_dict_loads_like_safetensors() {
        let dir = tempfile::tempdir().unwrap();
        let pt = dir.path().join("model.pt");
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/support/safetensors_to_pt.py");
        let out = std::process::Command::new("python3")
            .arg(&script)
            .arg(fixture().join("weights.safetensors"))
            .arg(&pt)
            .output()
            .expect("python3 is needed for this test");
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        let images = &load("input.safetensors")["images"];
        let from = |path: &std::path::Path| {
            let ck = Checkpoint::open(path).unwrap_or_else(|e| panic!("{e}"));
            Vggt::new(config(), &ck, &Device::Cpu).unwrap().forward(images, false).unwrap().depth
        };
        let a = values(&from(&fixture().join("weights.safetensors")));
        let b = values(&from(&pt));
        assert_eq!(a, b, ".pt and safetensors weights must give the same depth");
        assert!(Checkpoint::open(&pt).unwrap().unwrapped().is_none());
    }

    /// Every adapter_config.json option that changes the arithmetic is honoured (rsLoRA,
    /// per-module rank and alpha patterns; fan_in_fan_out is what PEFT turns off for
    /// nn.Linear), and those not implemented are refused with their name.
    #[test]
    fn peft_adapter_config_options() {
        let dir = tempfile::tempdir().unwrap();
        let dev = Device::Cpu;
        let mut t = HashMap::new();
        for (m, r, (out, inp)) in [("aggregator.frame_blocks.0.attn.qkv", 4, (192, 64)), ("aggregator.frame_blocks.1.attn.proj", 2, (64, 64))] {
            t.insert(format!("base_model.model.{m}.lora_A.weight"), Tensor::zeros((r, inp), DType::F32, &dev).unwrap());
            t.insert(format!("base_model.model.{m}.lora_B.weight"), Tensor::zeros((out, r), DType::F32, &dev).unwrap());
        }
        let path = dir.path().join("adapter_model.safetensors");
        candle_core::safetensors::save(&t, &path).unwrap();
        let load = |config: &str| {
            std::fs::write(dir.path().join("adapter_config.json"), config).unwrap();
            LoraAdapter::load(&path, &dev)
        };
        let scales = |a: &LoraAdapter| {
            let s = |m: &str| a.pairs[&format!("aggregator.frame_blocks.{m}.weight")].scale;
            (s("0.attn.qkv"), s("1.attn.proj"))
        };
        let patterns = r#""rank_pattern": {"attn.proj": 2}, "alpha_pattern": {"frame_blocks\\.0\\.attn\\.qkv": 16}"#;
        // Plain: alpha / r with the per-module rank and alpha.
        let a = load(&format!(r#"{{"peft_type": "LORA", "r": 4, "lora_alpha": 8, {patterns}}}"#)).unwrap();
        assert_eq!(scales(&a), (16.0 / 4.0, 8.0 / 2.0));
        // rsLoRA: alpha / sqrt(r).
        let a = load(&format!(r#"{{"r": 4, "lora_alpha": 8, "use_rslora": true, {patterns}}}"#)).unwrap();
        assert_eq!(scales(&a), (16.0 / 2.0, 8.0 / 2f64.sqrt()));
        // fan_in_fan_out: PEFT sets it to False for nn.Linear, so nothing changes.
        let a = load(&format!(r#"{{"r": 4, "lora_alpha": 8, "fan_in_fan_out": true, {patterns}}}"#)).unwrap();
        assert_eq!(scales(&a), (4.0, 4.0));
        // Without the rank pattern the 2-rank pair does not match r.
        let e = load(r#"{"r": 4, "lora_alpha": 8}"#).err().unwrap().to_string();
        assert!(e.contains("frame_blocks.1.attn.proj") && e.contains("r = 4"), "{e}");
        for (config, needle) in [
            (r#"{"r": 4, "lora_alpha": 8, "use_dora": true}"#, "use_dora"),
            (r#"{"peft_type": "IA3"}"#, "IA3"),
            (r#"{"r": 4, "lora_alpha": 8, "lora_bias": true}"#, "lora_bias"),
            (r#"{"r": 4, "lora_alpha": 8, "layer_replication": [[0, 4]]}"#, "layer_replication"),
            (r#"{"r": 0, "lora_alpha": 8}"#, "r = 0"),
            (r#"{"r": 4, "rank_pattern": {"attn\\.proj": 2, "frame_blocks\\.1\\..*": 3}}"#, "matches"),
        ] {
            let e = load(config).err().unwrap_or_else(|| panic!("{config}: accepted")).to_string();
            assert!(e.contains("adapter_config.json") && e.contains(needle), "{config}: {e}");
        }
    }

    /// Checkpoints as training code saves them (`torch.save({"model": state_dict, "epoch":
    /// ...})`, a `state_dict` key, DDP's `module.` prefix) are unwrapped, say so, and give the
    /// same predictions as the plain state dict.
    #[test]
    fn training_checkpoints_are_unwrapped() {
        let dir = tempfile::tempdir().unwrap();
        let script = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("tests/support/safetensors_to_pt.py");
        let images = &load("input.safetensors")["images"];
        let want = values(
            &Vggt::new(config(), &Checkpoint::open(&fixture().join("weights.safetensors")).unwrap(), &Device::Cpu)
                .unwrap()
                .forward(images, false)
                .unwrap()
                .depth,
        );
        for (name, extra, note) in [
            ("wrapped.pt", vec!["--wrap", "model"], "the state dict under `model`"),
            ("state-dict.pt", vec!["--wrap", "state_dict"], "the state dict under `state_dict`"),
            ("ddp.pt", vec!["--wrap", "model", "--prefix", "module."], "without DDP's `module.` prefix"),
            ("ddp-plain.pt", vec!["--prefix", "module."], "without DDP's `module.` prefix"),
        ] {
            let pt = dir.path().join(name);
            let out = std::process::Command::new("python3")
                .arg(&script)
                .arg(fixture().join("weights.safetensors"))
                .arg(&pt)
                .args(&extra)
                .output()
                .expect("python3 is needed for this test");
            assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
            let ck = Checkpoint::open(&pt).unwrap_or_else(|e| panic!("{name}: {e}"));
            let said = ck.unwrapped().unwrap_or_else(|| panic!("{name}: nothing said about the unwrapping")).to_string();
            assert!(said.contains(note), "{name}: {said}");
            let got = values(&Vggt::new(config(), &ck, &Device::Cpu).unwrap().forward(images, false).unwrap().depth);
            assert_eq!(got, want, "{name}: not the same weights");
        }
    }

    #[test]
    fn lora_merged_equals_unmerged_and_changes_the_output() {
        let dir = tempfile::tempdir().unwrap();
        let adapter = write_adapter(dir.path());
        let images = &load("input.safetensors")["images"];
        let weights = fixture().join("weights.safetensors");
        let run = |mode: Option<LoraMode>| {
            let mut ck = Checkpoint::open(&weights).unwrap();
            if let Some(m) = mode {
                let a = LoraAdapter::load(&adapter, &Device::Cpu).unwrap();
                assert_eq!((a.r, a.alpha, a.pairs.len()), (4, 8.0, 3));
                ck = ck.with_lora(a, m);
            }
            Vggt::new(config(), &ck, &Device::Cpu).unwrap().forward(images, false).unwrap().depth
        };
        let base = run(None);
        let merged = run(Some(LoraMode::Merge));
        let separate = run(Some(LoraMode::Separate));
        assert!(rel_err("merged vs separate", &merged, &separate) < 1e-5);
        assert!(rel_err("lora vs base", &merged, &base) > 1e-3, "the adapter must change the prediction");
    }

    #[test]
    fn mismatched_weights_list_every_problem() {
        let ck = Checkpoint::open(&fixture().join("weights.safetensors")).unwrap();
        let mut cfg = config();
        cfg.aggregator.depth = 5;
        let err = Vggt::new(cfg, &ck, &Device::Cpu).err().expect("must fail").to_string();
        assert!(err.contains("missing: aggregator.frame_blocks.4.attn.qkv.weight"), "{err}");
        assert!(err.contains("weights.safetensors") && err.contains("6 more (36 problems in all)"), "{err}");
        let mut cfg = config();
        cfg.depth_head.features = 24;
        let err = Vggt::new(cfg, &ck, &Device::Cpu).err().expect("must fail").to_string();
        assert!(err.contains("wrong shape: depth_head.scratch.layer1_rn.weight is [16, 16, 3, 3], the config needs [24, 16, 3, 3]"), "{err}");
        // Keys the network does not use are reported too.
        let mut cfg = config();
        cfg.aggregator.depth = 3;
        cfg.depth_head.intermediate_layer_idx = [0, 1, 2, 2];
        cfg.point_head.intermediate_layer_idx = [0, 1, 2, 2];
        let err = Vggt::new(cfg, &ck, &Device::Cpu).err().unwrap().to_string();
        assert!(err.contains("unexpected: aggregator.frame_blocks.3."), "{err}");
    }

    #[test]
    fn broken_files_and_inputs_are_clear_errors() {
        let dir = tempfile::tempdir().unwrap();
        let bytes = std::fs::read(fixture().join("weights.safetensors")).unwrap();
        let cut = dir.path().join("cut.safetensors");
        std::fs::write(&cut, &bytes[..bytes.len() / 3]).unwrap();
        let err = Checkpoint::open(&cut).err().expect("truncated").to_string();
        assert!(err.contains("cut.safetensors") && err.contains("truncated or corrupt"), "{err}");
        let junk = dir.path().join("junk.pt");
        std::fs::write(&junk, b"not a pickle").unwrap();
        assert!(Checkpoint::open(&junk).err().unwrap().to_string().contains("junk.pt"));

        let model = Vggt::load_dir(&fixture(), &Device::Cpu).unwrap();
        let odd = Tensor::zeros((2, 3, 70, 120), DType::F32, &Device::Cpu).unwrap();
        assert!(matches!(model.forward(&odd, false), Err(ModelError::Input(m)) if m.contains("multiple of the patch size")));
        let mut v = vec![0.5f32; 2 * 3 * 28 * 28];
        v[17] = f32::NAN;
        let nan = Tensor::from_vec(v, (2, 3, 28, 28), &Device::Cpu).unwrap();
        assert!(matches!(model.forward(&nan, false), Err(ModelError::Input(m)) if m.contains("NaN")));
        let err = Vggt::load_dir(dir.path(), &Device::Cpu).err().unwrap().to_string();
        assert!(err.contains("config.json"), "{err}");
    }
}
