//! Training: every loss's autograd gradient matches central finite differences on a tiny
//! f64 network (relative error < 1e-3), for the teacher's supervised losses and the
//! distillation losses, with full fine-tuning and with LoRA; the optimizer resumes exactly.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::collections::HashMap;

use candle_core::{DType, Device, Tensor, Var};
use candle_nn::VarBuilder;
use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_model::train::data::{SequenceBatch, TrainingFrame, TrainingRecording};
use evrecon_model::train::optim::{AdamW, AdamWConfig};
use evrecon_model::train::{self, DistillLossConfig, LoraTrainer, LossTerms, TeacherLossConfig, TrainableModel};
use evrecon_model::{Vggt, VggtConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

fn tiny_config() -> VggtConfig {
    VggtConfig::tiny()
}

const W: usize = 42;
const H: usize = 28;

fn recording(seed: u64) -> TrainingRecording {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let camera = CameraModel { width: W as u32, height: H as u32, fx: 30.0, fy: 30.0, cx: 20.5, cy: 13.5, distortion: Distortion::None };
    let frames = (0..3)
        .map(|i| TrainingFrame {
            rgb: (0..3 * H * W).map(|_| rng.random_range(0.0..1.0)).collect(),
            events: (0..3 * H * W).map(|_| rng.random_range(0.0..1.0)).collect(),
            depth: (0..H * W).map(|_| if rng.random_range(0.0..1.0) < 0.1 { 0.0 } else { rng.random_range(1.0..5.0) }).collect(),
            cam_from_world: Isometry3::from_parts(
                Translation3::new(0.1 * i as f64, -0.05 * i as f64, 0.2 * i as f64),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.02 * i as f64, -0.03 * i as f64, 0.01)),
            ),
        })
        .collect();
    TrainingRecording { dir: "synthetic".into(), camera, frames }
}

/// Candidate parameters to probe, from every part of the network.
const PROBES: &[&str] = &[
    "aggregator.patch_embed.patch_embed.proj.weight",
    "aggregator.patch_embed.blocks.0.attn.qkv.weight",
    "aggregator.frame_blocks.0.mlp.fc1.weight",
    "aggregator.global_blocks.1.attn.proj.weight",
    "aggregator.frame_blocks.1.attn.q_norm.weight",
    "aggregator.camera_token",
    "camera_head.pose_branch.fc2.weight",
    "camera_head.trunk.0.mlp.fc1.weight",
    "depth_head.projects.0.weight",
    "depth_head.scratch.refinenet2.resConfUnit1.conv1.weight",
    "depth_head.scratch.output_conv2.2.weight",
    "point_head.resize_layers.0.weight",
    "point_head.scratch.output_conv1.bias",
];

fn scalar(t: &Tensor) -> f64 {
    t.to_scalar::<f64>().unwrap()
}

/// Compares autograd with central differences for one loss term over `vars`; returns how
/// many entries were compared (those with a gradient above noise).
fn check_term(name: &str, vars: &[(String, Var)], eval: &dyn Fn() -> LossTerms) -> usize {
    let pick = |terms: &LossTerms| terms.terms.iter().find(|(n, _)| *n == name).map(|(_, t)| t.clone()).unwrap();
    let loss = pick(&eval());
    let grads = loss.backward().unwrap();
    let mut compared = 0;
    let eps = 1e-6;
    for (key, var) in vars {
        let Some(g) = grads.get(var.as_tensor()) else { continue };
        let g: Vec<f64> = g.flatten_all().unwrap().to_vec1().unwrap();
        let base: Vec<f64> = var.as_tensor().flatten_all().unwrap().to_vec1().unwrap();
        // The largest-gradient entry and one from the middle.
        let big = (0..g.len()).max_by(|a, b| g[*a].abs().total_cmp(&g[*b].abs())).unwrap();
        for idx in [big, g.len() / 2] {
            // Below ~1e-5 the central difference's rounding error (1e-16 |L| / eps) is no
            // longer small against the gradient.
            if g[idx].abs() < 1e-5 {
                continue;
            }
            let at = |delta: f64| {
                let mut v = base.clone();
                v[idx] += delta;
                var.set(&Tensor::from_vec(v, var.dims(), &Device::Cpu).unwrap()).unwrap();
                scalar(&pick(&eval()))
            };
            let (plus, minus) = (at(eps), at(-eps));
            var.set(&Tensor::from_vec(base.clone(), var.dims(), &Device::Cpu).unwrap()).unwrap();
            let rel_err = |fd: f64| (fd - g[idx]).abs() / fd.abs().max(g[idx].abs());
            let central = (plus - minus) / (2.0 * eps);
            if rel_err(central) >= 1e-3 {
                // The L1 / Huber terms have kinks: when a residual changes sign within eps of
                // this point, the central difference straddles it and matches neither side.
                // Autograd then gives the derivative of the side the point is on, which is
                // one of the one-sided differences; a real gradient bug matches neither.
                let at_base = scalar(&pick(&eval()));
                let forward = (plus - at_base) / eps;
                let backward = (at_base - minus) / eps;
                let straddles_kink = (forward - backward).abs() / forward.abs().max(backward.abs()) > 1e-3;
                assert!(
                    straddles_kink && (rel_err(forward) < 1e-3 || rel_err(backward) < 1e-3),
                    "{name}: d/d {key}[{idx}]: autograd {} vs finite differences {central} (rel err {:.2e}; one-sided {forward} / {backward})",
                    g[idx],
                    rel_err(central)
                );
            }
            compared += 1;
        }
    }
    compared
}

fn probes(model: &TrainableModel) -> Vec<(String, Var)> {
    let all: HashMap<String, Var> = model.named_vars().into_iter().collect();
    PROBES.iter().map(|k| (k.to_string(), all.get(*k).unwrap_or_else(|| panic!("no parameter {k}")).clone())).collect()
}

#[test]
fn teacher_losses_match_finite_differences() {
    let cfg = tiny_config();
    let model = TrainableModel::init(&cfg, 3, DType::F64, &Device::Cpu).unwrap();
    let batch = SequenceBatch::new(&recording(1), 0, 3, DType::F64, &Device::Cpu).unwrap();
    let loss_cfg = TeacherLossConfig::default();
    let vars = probes(&model);
    let eval = || train::teacher_loss(&model.model, &batch, &loss_cfg).unwrap();
    for term in ["camera", "depth", "points"] {
        let n = check_term(term, &vars, &eval);
        println!("{term}: {n} gradient entries match");
        assert!(n >= 4, "{term}: only {n} entries had a gradient to compare");
    }
    // The smooth-L1 camera loss (a small Huber threshold, divided by it).
    let smooth = TeacherLossConfig { camera_delta: 0.02, ..TeacherLossConfig::default() };
    let eval = || train::teacher_loss(&model.model, &batch, &smooth).unwrap();
    let n = check_term("camera", &vars, &eval);
    assert!(n >= 4, "smooth-L1 camera: only {n} entries had a gradient to compare");
    // The camera-geometry terms (composed points, all-pairs relative poses, fitted scale).
    let geo = TeacherLossConfig { geometry: 1.0, ..TeacherLossConfig::default() };
    let eval = || train::teacher_loss(&model.model, &batch, &geo).unwrap();
    for term in ["geo_points", "rel_rotation", "rel_translation"] {
        let n = check_term(term, &vars, &eval);
        println!("{term}: {n} gradient entries match");
        assert!(n >= 3, "{term}: only {n} entries had a gradient to compare");
    }
}

/// The geometry terms are zero on the ground truth itself, at any global scale, under every
/// augmentation (so a reflected batch's depth, rays, points and poses agree with each other),
/// and not zero when the translations are wrong.
#[test]
fn pose_geometry_is_zero_on_ground_truth_at_any_scale() {
    use evrecon_model::train::data::Augmentation;
    use evrecon_model::train::losses::pose_geometry;
    let rec = recording(4);
    let augmentations =
        [(false, false), (true, false), (false, true), (true, true)].map(|(flip_x, flip_y)| Augmentation { flip_x, flip_y, swap_polarity: flip_x });
    for aug in augmentations {
        let mirror = format!("{aug:?}");
        let b = SequenceBatch::augmented(&rec, 0, 3, aug, DType::F64, &Device::Cpu).unwrap();
        let enc = b.pose_enc.squeeze(0).unwrap();
        for scale in [1.0, 2.5] {
            let t = (enc.narrow(1, 0, 3).unwrap() * scale).unwrap();
            let scaled = Tensor::cat(&[t, enc.narrow(1, 3, 6).unwrap()], 1).unwrap();
            let g = pose_geometry(&(&b.depth * scale).unwrap(), &scaled, &b.rays, &b.points, &enc, &b.mask).unwrap();
            // The batch is built from f32 data: points recomposed from f32 depth, rays and
            // quaternions agree with the f32 ground-truth points to ~1e-7 relative.
            for (name, v, tol) in
                [("points", &g.points, 1e-5), ("rotation", &g.rotation, 1e-9), ("translation", &g.translation, 1e-9), ("magnitude", &g.magnitude, 1e-6)]
            {
                let v = scalar(v);
                assert!(v.abs() < tol, "mirror {mirror}, scale {scale}: {name} term {v} on the ground truth");
            }
        }
        // Translations of the wrong length against the depth: both terms see it.
        let t = (enc.narrow(1, 0, 3).unwrap() * 0.3).unwrap();
        let short = Tensor::cat(&[t, enc.narrow(1, 3, 6).unwrap()], 1).unwrap();
        let g = pose_geometry(&b.depth, &short, &b.rays, &b.points, &enc, &b.mask).unwrap();
        assert!(scalar(&g.points) > 1e-3 && scalar(&g.translation) > 1e-6, "mirror {mirror}: under-moving cameras not penalised");
        // The fitted scale comes from the points, which the (correct) depth dominates, so the
        // magnitude term sees the length off by about 0.3: |log 0.3| = 1.20 without the floor.
        let magnitude = scalar(&g.magnitude);
        assert!((0.5..1.25).contains(&magnitude), "mirror {mirror}: magnitude term {magnitude} for translations 0.3x too short");
    }
    // Reflections keep the normalisation and flip x (and / or y) of every point; a polarity
    // swap exchanges the first and third event channels.
    let plain = SequenceBatch::new(&rec, 0, 3, DType::F64, &Device::Cpu).unwrap();
    let p: Vec<f64> = plain.points.flatten_all().unwrap().to_vec1().unwrap();
    let pe: Vec<f64> = plain.events.flatten_all().unwrap().to_vec1().unwrap();
    let (h, w) = (H, W);
    for aug in augmentations {
        let flipped = SequenceBatch::augmented(&rec, 0, 3, aug, DType::F64, &Device::Cpu).unwrap();
        assert!((plain.scale - flipped.scale).abs() < 1e-12);
        let f: Vec<f64> = flipped.points.flatten_all().unwrap().to_vec1().unwrap();
        let fe: Vec<f64> = flipped.events.flatten_all().unwrap().to_vec1().unwrap();
        let sign = |flipped: bool| if flipped { -1.0 } else { 1.0 };
        for s in 0..3 {
            for y in 0..h {
                let fy = if aug.flip_y { h - 1 - y } else { y };
                for x in 0..w {
                    let fx = if aug.flip_x { w - 1 - x } else { x };
                    let a = ((s * h + y) * w + x) * 3;
                    let b = ((s * h + fy) * w + fx) * 3;
                    assert!(
                        (p[a] - sign(aug.flip_x) * f[b]).abs() < 1e-9
                            && (p[a + 1] - sign(aug.flip_y) * f[b + 1]).abs() < 1e-9
                            && (p[a + 2] - f[b + 2]).abs() < 1e-9
                    );
                    for c in 0..3 {
                        let fc = if aug.swap_polarity { 2 - c } else { c };
                        assert_eq!(pe[((s * 3 + c) * h + y) * w + x], fe[((s * 3 + fc) * h + fy) * w + fx], "{aug:?}: event channel {c}");
                    }
                }
            }
        }
    }
}

/// Normal noise (mean 0) in f64 from a seeded generator, so every run checks the same point
/// (candle's `Tensor::randn` draws from an unseeded one).
fn seeded_normal(rng: &mut rand_chacha::ChaCha8Rng, std: f64, dims: &[usize]) -> Tensor {
    let normal = rand_distr::Normal::new(0.0, std).unwrap();
    let n = dims.iter().product();
    Tensor::from_vec((0..n).map(|_| rng.sample(normal)).collect::<Vec<f64>>(), dims, &Device::Cpu).unwrap()
}

/// A frozen teacher (constant tensors) and a student starting from it, both f64.
fn teacher_and_student() -> (Vggt, TrainableModel) {
    let cfg = tiny_config();
    let t = TrainableModel::init(&cfg, 5, DType::F64, &Device::Cpu).unwrap();
    let weights = t.weights(DType::F64).unwrap();
    let teacher = Vggt::from_var_builder(&cfg, VarBuilder::from_tensors(weights.clone(), DType::F64, &Device::Cpu), &Device::Cpu).unwrap();
    let student = TrainableModel::from_weights(&cfg, &weights, 0, DType::F64, &Device::Cpu).unwrap();
    // Move the student off the teacher so feature and depth differences are not zero. The
    // noise is seeded, so every run checks the same point.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let mut vars = student.named_vars();
    vars.sort_by(|a, b| a.0.cmp(&b.0));
    for (_, v) in vars {
        v.set(&(v.as_tensor() + seeded_normal(&mut rng, 0.01, v.dims())).unwrap()).unwrap();
    }
    (teacher, student)
}

#[test]
fn distillation_losses_match_finite_differences() {
    let (teacher, student) = teacher_and_student();
    let batch = SequenceBatch::new(&recording(2), 0, 3, DType::F64, &Device::Cpu).unwrap();
    let cfg = DistillLossConfig { camera: 1.0, supervised: 1.0, ..Default::default() };
    let mixed = [false, true, false];
    let vars = probes(&student);
    let eval = || train::distill_loss(&student.model, &teacher, &batch, &cfg, &mixed).unwrap();
    for term in ["cmfm", "stfd", "tcd", "camera", "sup_camera", "sup_depth", "sup_points"] {
        let n = check_term(term, &vars, &eval);
        println!("{term}: {n} gradient entries match");
        assert!(n >= 4, "{term}: only {n} entries had a gradient to compare");
    }
}

#[test]
fn lora_distillation_gradients_match_finite_differences() {
    let cfg = tiny_config();
    let t = TrainableModel::init(&cfg, 7, DType::F64, &Device::Cpu).unwrap();
    let weights = t.weights(DType::F64).unwrap();
    let build = || Vggt::from_var_builder(&cfg, VarBuilder::from_tensors(weights.clone(), DType::F64, &Device::Cpu), &Device::Cpu).unwrap();
    let teacher = build();
    let mut student = build();
    let lora = LoraTrainer::attach(&mut student, 4, 8.0, 1).unwrap();
    assert_eq!(lora.vars.len(), (1 + 2 + 2) * 4 * 2, "A and B for 4 Linears of every DINO / frame / global block");
    // B starts at zero (the adapter is the identity): give it values so A has a gradient.
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(13);
    for (k, v) in &lora.vars {
        if k.ends_with("lora_B.weight") {
            v.set(&seeded_normal(&mut rng, 0.5, v.dims())).unwrap();
        }
    }
    let batch = SequenceBatch::new(&recording(3), 0, 3, DType::F64, &Device::Cpu).unwrap();
    let dcfg = DistillLossConfig::default();
    let mixed = [true, false, false];
    let probe: Vec<(String, Var)> = lora.vars.iter().filter(|(k, _)| k.contains("attn.qkv") || k.contains("mlp.fc2")).cloned().collect();
    let eval = || train::distill_loss(&student, &teacher, &batch, &dcfg, &mixed).unwrap();
    for term in ["cmfm", "stfd"] {
        let n = check_term(term, &probe, &eval);
        println!("LoRA {term}: {n} gradient entries match");
        assert!(n >= 4, "{term}: only {n} LoRA entries had a gradient");
    }
}

#[test]
fn optimizer_resumes_exactly() {
    // Two steps in one go equal one step, a save/restore of the state, and another step.
    let cfg = tiny_config();
    let batch = SequenceBatch::new(&recording(4), 0, 3, DType::F32, &Device::Cpu).unwrap();
    let loss_cfg = TeacherLossConfig::default();
    let run = |split: bool| -> Vec<f32> {
        let m = TrainableModel::init(&cfg, 9, DType::F32, &Device::Cpu).unwrap();
        let mut opt = AdamW::new(m.named_vars(), AdamWConfig { lr: 1e-3, ..Default::default() }).unwrap();
        let step = |opt: &mut AdamW| {
            let l = train::teacher_loss(&m.model, &batch, &loss_cfg).unwrap();
            opt.step(&l.total.backward().unwrap()).unwrap();
        };
        step(&mut opt);
        if split {
            let state = opt.state();
            let mut fresh = AdamW::new(m.named_vars(), opt.config).unwrap();
            fresh.restore(&state, opt.step).unwrap();
            opt = fresh;
        }
        step(&mut opt);
        m.named_vars().iter().flat_map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap()).collect()
    };
    let (a, b) = (run(false), run(true));
    assert_eq!(a, b);
    let start: Vec<f32> = TrainableModel::init(&cfg, 9, DType::F32, &Device::Cpu)
        .unwrap()
        .named_vars()
        .iter()
        .flat_map(|(_, v)| v.as_tensor().flatten_all().unwrap().to_vec1::<f32>().unwrap())
        .collect();
    assert_ne!(a, start, "the steps changed the weights");
}

#[test]
fn training_forward_equals_inference_forward() {
    // The differentiable paths (composed softmax / LayerNorm, im2col convs, matmul bilinear,
    // patchify) compute what the inference kernels compute.
    let cfg = tiny_config();
    let trainable = TrainableModel::init(&cfg, 11, DType::F32, &Device::Cpu).unwrap();
    let weights = trainable.weights(DType::F32).unwrap();
    let frozen = Vggt::from_var_builder(&cfg, VarBuilder::from_tensors(weights, DType::F32, &Device::Cpu), &Device::Cpu).unwrap();
    let images = Tensor::rand(0f32, 1f32, (3, 3, H, W), &Device::Cpu).unwrap();
    let a = trainable.model.forward(&images, false).unwrap();
    let b = frozen.forward(&images, false).unwrap();
    for (name, x, y) in [("depth", &a.depth, &b.depth), ("points", &a.world_points, &b.world_points), ("pose", a.pose_enc(), b.pose_enc())] {
        let x: Vec<f32> = x.flatten_all().unwrap().to_vec1().unwrap();
        let y: Vec<f32> = y.flatten_all().unwrap().to_vec1().unwrap();
        let scale = y.iter().fold(0f32, |m, v| m.max(v.abs())).max(1e-6);
        let err = x.iter().zip(&y).fold(0f32, |m, (p, q)| m.max((p - q).abs())) / scale;
        assert!(err < 1e-5, "{name}: training vs inference forward differ by {err:.2e} (relative to the largest value)");
    }
}

#[test]
fn simulator_folders_become_paired_training_frames() {
    use evrecon_core::repr::Representation;
    let dir = evrecon_tests::sample("street");
    let rec = TrainingRecording::from_sim_folder(&dir, 112, 84, 50_000, Representation::from_name("tencode").unwrap()).unwrap();
    // 13 frames at 10 Hz: every frame but the first ends a 50 ms window.
    assert_eq!(rec.frames.len(), 12);
    assert_eq!((rec.camera.width, rec.camera.height), (112, 84));
    // 168x126 -> 112x84 is a pure 2/3 scale: fx scales, the centre moves with pixel centres.
    let sim = evrecon_core::sim_folder::SimFolder::open(&dir).unwrap();
    assert!((rec.camera.fx - sim.camera.fx * 2.0 / 3.0).abs() < 1e-9);
    for f in &rec.frames {
        assert_eq!((f.rgb.len(), f.events.len(), f.depth.len()), (3 * 112 * 84, 3 * 112 * 84, 112 * 84));
        assert!(f.events.iter().any(|v| *v > 0.0), "an event frame with no events");
        assert!(f.depth.iter().filter(|d| **d > 0.0).count() > 112 * 84 / 2, "most pixels have depth");
    }
    let batch = SequenceBatch::new(&rec, 2, 4, DType::F32, &Device::Cpu).unwrap();
    let enc: Vec<f32> = batch.pose_enc.flatten_all().unwrap().to_vec1().unwrap();
    // The first camera is the world: zero translation, identity quaternion.
    for (i, want) in [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0].iter().enumerate() {
        assert!((enc[i] - want).abs() < 1e-6, "pose encoding of frame 0: {:?}", &enc[..9]);
    }
    // Points of valid pixels have mean distance 1 after normalisation.
    let pts: Vec<f32> = batch.points.flatten_all().unwrap().to_vec1().unwrap();
    let mask: Vec<f32> = batch.mask.flatten_all().unwrap().to_vec1().unwrap();
    let (sum, n) = pts
        .chunks(3)
        .zip(&mask)
        .filter(|(_, m)| **m > 0.0)
        .fold((0f64, 0usize), |(s, n), (p, _)| (s + ((p[0] * p[0] + p[1] * p[1] + p[2] * p[2]) as f64).sqrt(), n + 1));
    assert!((sum / n as f64 - 1.0).abs() < 1e-4, "mean point distance {}", sum / n as f64);
    // Frame 0's normalised depth is the z of its points.
    let depth: Vec<f32> = batch.depth.flatten_all().unwrap().to_vec1().unwrap();
    for k in (0..112 * 84).step_by(97) {
        if mask[k] > 0.0 {
            assert!((depth[k] - pts[k * 3 + 2]).abs() < 1e-5);
        }
    }
}

/// The camera head's patch pooling (`patch_pool_heads`) starts silent on weights without it
/// (the student computes what they do), and once it speaks the camera loss's gradients through
/// it match finite differences.
#[test]
fn camera_patch_pooling_starts_silent_and_trains() {
    let cfg = tiny_config();
    let base = TrainableModel::init(&cfg, 5, DType::F64, &Device::Cpu).unwrap();
    let weights = base.weights(DType::F64).unwrap();
    let mut pooled_cfg = cfg.clone();
    pooled_cfg.camera_head.patch_pool_heads = 2;
    let pooled = TrainableModel::from_weights(&pooled_cfg, &weights, 0, DType::F64, &Device::Cpu).unwrap();
    let images = Tensor::rand(0f64, 1f64, (3, 3, H, W), &Device::Cpu).unwrap();
    let a: Vec<f64> = base.model.forward(&images, false).unwrap().pose_enc().flatten_all().unwrap().to_vec1().unwrap();
    let b: Vec<f64> = pooled.model.forward(&images, false).unwrap().pose_enc().flatten_all().unwrap().to_vec1().unwrap();
    assert_eq!(a, b, "a silent pooling changes the pose");

    let all: HashMap<String, Var> = pooled.named_vars().into_iter().collect();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(3);
    let proj = all["camera_head.patch_pool.proj.weight"].clone();
    proj.set(&seeded_normal(&mut rng, 0.5, proj.dims())).unwrap();
    let moved: Vec<f64> = pooled.model.forward(&images, false).unwrap().pose_enc().flatten_all().unwrap().to_vec1().unwrap();
    assert!(moved.iter().zip(&a).any(|(x, y)| (x - y).abs() > 1e-6), "the pooling does not reach the pose");
    let batch = SequenceBatch::new(&recording(1), 0, 3, DType::F64, &Device::Cpu).unwrap();
    let vars: Vec<(String, Var)> = ["camera_head.patch_pool.proj.weight", "camera_head.patch_pool.value.weight", "camera_head.patch_pool.score.weight"]
        .iter()
        .map(|k| (k.to_string(), all[*k].clone()))
        .collect();
    let loss_cfg = TeacherLossConfig::default();
    let eval = || train::teacher_loss(&pooled.model, &batch, &loss_cfg).unwrap();
    let n = check_term("camera", &vars, &eval);
    assert!(n >= 3, "camera through the pooling: only {n} entries had a gradient to compare");
}

/// The frame-time embedding (`frame_time_embed`) starts silent on weights without it; once
/// trained it gives identical frames different poses (VGGT alone cannot: nothing but content
/// tells frames 1..S-1 apart), the camera loss's gradients through it match finite
/// differences, and a sequence longer than it knows is refused.
#[test]
fn frame_time_embedding_starts_silent_orders_frames_and_trains() {
    let cfg = tiny_config();
    let base = TrainableModel::init(&cfg, 5, DType::F64, &Device::Cpu).unwrap();
    let weights = base.weights(DType::F64).unwrap();
    let mut timed_cfg = cfg.clone();
    timed_cfg.aggregator.frame_time_embed = 3;
    let timed = TrainableModel::from_weights(&timed_cfg, &weights, 0, DType::F64, &Device::Cpu).unwrap();
    let frame = Tensor::rand(0f64, 1f64, (1, 1, 3, H, W), &Device::Cpu).unwrap();
    let images = Tensor::cat(&[&frame, &frame, &frame], 1).unwrap();
    let pose = |m: &Vggt| -> Vec<f64> { m.forward(&images, false).unwrap().pose_enc().flatten_all().unwrap().to_vec1().unwrap() };
    let a = pose(&base.model);
    assert_eq!(a, pose(&timed.model), "a silent frame-time embedding changes the pose");
    let d = a.len() / 3;
    assert_eq!(a[d..2 * d], a[2 * d..], "identical frames 1 and 2 got different poses without the embedding");

    let all: HashMap<String, Var> = timed.named_vars().into_iter().collect();
    let embed = all["aggregator.frame_time_embed"].clone();
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(4);
    embed.set(&seeded_normal(&mut rng, 0.5, embed.dims())).unwrap();
    let moved = pose(&timed.model);
    let apart = moved[d..2 * d].iter().zip(&moved[2 * d..]).map(|(x, y)| (x - y).abs()).fold(0.0, f64::max);
    assert!(apart > 1e-4, "with the embedding, identical frames 1 and 2 still get one pose ({apart})");

    let batch = SequenceBatch::new(&recording(1), 0, 3, DType::F64, &Device::Cpu).unwrap();
    let vars = vec![("aggregator.frame_time_embed".to_string(), embed)];
    let loss_cfg = TeacherLossConfig::default();
    let eval = || train::teacher_loss(&timed.model, &batch, &loss_cfg).unwrap();
    let n = check_term("camera", &vars, &eval);
    assert_eq!(n, 2, "camera through the embedding: the largest and the middle entry should both have a gradient");

    let mut absurd = timed_cfg.clone();
    absurd.aggregator.frame_time_embed = 1 << 40;
    assert!(absurd.validate().unwrap_err().contains("frame_time_embed"));
    let four = Tensor::cat(&[&images, &frame], 1).unwrap();
    let err = timed.model.forward(&four, false).err().expect("a 4-frame sequence through a 3-frame embedding");
    assert!(err.to_string().contains("at most 3 frames"), "{err}");
}

/// Training graphs in f32 on the CPU run the flash kernel with its own backward pass: its
/// gradients match those of candle's composed ops through autograd, at a length with partial
/// query and key blocks.
#[test]
fn flash_attention_gradients_match_the_composed_ops() {
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(11);
    let dims = [2, 3, 300, 16];
    let make = |rng: &mut rand_chacha::ChaCha8Rng| Var::from_tensor(&seeded_normal(rng, 1.0, &dims).to_dtype(DType::F32).unwrap()).unwrap();
    let (q, k, v) = (make(&mut rng), make(&mut rng), make(&mut rng));
    let weight = seeded_normal(&mut rng, 1.0, &dims).to_dtype(DType::F32).unwrap();
    let grads = |attend: fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>| {
        let out = attend(q.as_tensor(), k.as_tensor(), v.as_tensor()).unwrap();
        let g = (out * &weight).unwrap().sum_all().unwrap().backward().unwrap();
        [&q, &k, &v].map(|x| g.get(x.as_tensor()).expect("a gradient").flatten_all().unwrap().to_vec1::<f32>().unwrap())
    };
    let flash = grads(evrecon_model::layers::attention);
    let composed = grads(evrecon_model::layers::attention_composed);
    for (name, (a, b)) in ["q", "k", "v"].iter().zip(flash.iter().zip(&composed)) {
        let worst = a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max);
        let size = b.iter().map(|x| x.abs()).fold(0f32, f32::max);
        assert!(worst < 1e-5 * size.max(1.0), "d{name}: flash and composed differ by {worst} (largest {size})");
    }
}

/// A training step in bf16 (`Vggt::set_training_precision`: the blocks' Linear products,
/// forward and backward, as bf16 x bf16 -> f32) stays as close to the f32 step as bf16's
/// rounding allows, on the tiny network's teacher losses: the loss within 0.1 %, every
/// parameter's gradient within a relative L2 of 2.5 % (the blocks' Linear weights within
/// 1.5 %; measured 0.9 % and 0.6 %), and not bit-equal to f32 (the bf16 products ran).
#[test]
fn bf16_training_step_stays_near_the_f32_step() {
    let cfg = tiny_config();
    let mut model = TrainableModel::init(&cfg, 3, DType::F32, &Device::Cpu).unwrap();
    let batch = SequenceBatch::new(&recording(1), 0, 3, DType::F32, &Device::Cpu).unwrap();
    let loss_cfg = TeacherLossConfig { geometry: 1.0, ..Default::default() };
    let step = |model: &TrainableModel| {
        let l = train::teacher_loss(&model.model, &batch, &loss_cfg).unwrap();
        let g = l.total.backward().unwrap();
        let grads: Vec<(String, Vec<f32>)> = model
            .named_vars()
            .into_iter()
            .filter_map(|(name, v)| Some((name, g.get(v.as_tensor())?.flatten_all().unwrap().to_vec1::<f32>().unwrap())))
            .collect();
        (l.total.to_dtype(DType::F64).unwrap().to_scalar::<f64>().unwrap(), grads)
    };
    let (loss_f32, grads_f32) = step(&model);
    model.model.set_training_precision(evrecon_model::Precision::Bf16);
    let (loss_bf16, grads_bf16) = step(&model);
    assert!((loss_bf16 - loss_f32).abs() < 1e-3 * loss_f32.abs(), "loss bf16 {loss_bf16} against f32 {loss_f32}");
    assert_eq!(grads_f32.len(), grads_bf16.len());
    let (mut differ, mut worst, mut worst_block) = (false, (0f64, String::new()), 0f64);
    for ((name, a), (_, b)) in grads_bf16.iter().zip(&grads_f32) {
        let d: f64 = a.iter().zip(b).map(|(x, y)| ((x - y) as f64).powi(2)).sum();
        let n: f64 = b.iter().map(|y| (*y as f64).powi(2)).sum();
        if n < 1e-24 {
            continue;
        }
        let rel = (d / n).sqrt();
        differ |= d > 0.0;
        if rel > worst.0 {
            worst = (rel, name.clone());
        }
        if name.contains("blocks.") && (name.contains(".qkv.") || name.contains(".proj.") || name.contains(".fc")) {
            worst_block = worst_block.max(rel);
        }
    }
    assert!(differ, "the bf16 step gave f32's gradients bit for bit: the bf16 products did not run");
    assert!(worst.0 < 0.025, "gradient of {}: relative L2 {} from f32", worst.1, worst.0);
    assert!(worst_block < 0.015, "a block's Linear gradient: relative L2 {worst_block} from f32");
    eprintln!("bf16 step: loss {loss_bf16} against {loss_f32}; worst gradient {} ({}), blocks' Linear {worst_block}", worst.0, worst.1);
}
