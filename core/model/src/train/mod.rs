//! Training the network in candle: supervised training of a (small) teacher on simulator RGB
//! frames with VGGT's losses, and EventVGGT's cross-modal distillation of an event student
//! from a frozen teacher (CMFM + STFD + TCD), with LoRA or full fine-tuning.
//!
//! The model trains through the same modules that run inference: the layers switch to their
//! differentiable forms when a tensor is part of a training graph.

pub mod data;
pub mod losses;
pub mod optim;

use std::collections::HashMap;
use std::path::Path;

use candle_core::{D, DType, Device, Result, Tensor, Var};
use candle_nn::{VarBuilder, VarMap};
use evrecon_core::file_error::FileError;
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

use super::weights::{LoraAdapter, LoraPair};
use super::{Vggt, VggtConfig};
use data::SequenceBatch;
use optim::{AdamW, AdamWConfig};

/// A network whose weights are variables, named exactly as the checkpoint keys.
pub struct TrainableModel {
    /// The variables.
    pub varmap: VarMap,
    /// The network reading them.
    pub model: Vggt,
}

/// Deterministic per-purpose random stream: (seed, step, purpose) -> RNG, so a resumed run
/// draws what an uninterrupted one would.
pub fn rng_for(seed: u64, step: u64, purpose: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed ^ step.wrapping_mul(0x9E37_79B9_7F4A_7C15) ^ purpose.wrapping_mul(0xD6E8_FEB8_6659_FD93))
}

fn normal(rng: &mut ChaCha8Rng, n: usize, std: f64) -> Vec<f64> {
    let dist = rand_distr::Normal::new(0.0, std).expect("finite std");
    (0..n).map(|_| rng.sample(dist)).collect()
}

/// The initial value of one parameter, chosen by its key (VGGT / DINOv2 / PyTorch defaults,
/// LayerScale 0.1 so small models from scratch learn in few steps).
fn initial_value(name: &str, dims: &[usize], rng: &mut ChaCha8Rng) -> Vec<f64> {
    let n: usize = dims.iter().product();
    let leaf = name.rsplit('.').next().unwrap_or("");
    let module = name.rsplit('.').nth(1).unwrap_or("");
    if leaf == "gamma" {
        return vec![0.1; n];
    }
    // The camera head's patch pooling and the frame-time embedding start silent (see
    // `CameraHeadConfig::patch_pool_heads`, `AggregatorConfig::frame_time_embed`).
    if leaf == "bias" || name.ends_with("empty_pose_tokens") || name.ends_with("patch_pool.proj.weight") || leaf == "frame_time_embed" {
        return vec![0.0; n];
    }
    if leaf == "weight" && dims.len() == 1 && module.contains("norm") {
        return vec![1.0; n];
    }
    if leaf == "weight" && dims.len() == 4 {
        // PyTorch's default conv init: U(-1/sqrt(fan_in), 1/sqrt(fan_in)).
        let fan_in = (dims[1] * dims[2] * dims[3]).max(1) as f64;
        let b = 1.0 / fan_in.sqrt();
        return (0..n).map(|_| rng.random_range(-b..b)).collect();
    }
    // Linear weights, tokens and position embeddings: truncated-normal-like N(0, 0.02^2).
    normal(rng, n, 0.02).into_iter().map(|v| v.clamp(-0.04, 0.04)).collect()
}

impl TrainableModel {
    /// The network over a fresh VarMap (every variable zero until set).
    fn zeroed(config: &VggtConfig, dtype: DType, device: &Device) -> Result<Self> {
        config.validate().map_err(candle_core::Error::Msg)?;
        let varmap = VarMap::new();
        let model = Vggt::from_var_builder(config, VarBuilder::from_varmap(&varmap, dtype, device), device)?;
        Ok(TrainableModel { varmap, model })
    }

    /// A freshly initialised network of `config` (deterministic in `seed`).
    pub fn init(config: &VggtConfig, seed: u64, dtype: DType, device: &Device) -> Result<Self> {
        let t = Self::zeroed(config, dtype, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, var) in t.named_vars() {
            let values = initial_value(&name, var.dims(), &mut rng);
            var.set(&Tensor::from_vec(values, var.dims(), device)?.to_dtype(dtype)?)?;
        }
        Ok(t)
    }

    /// A network of `config` whose variables start from `weights` (full fine-tuning). A camera
    /// head's patch pooling or a frame-time embedding the weights do not have starts fresh
    /// (deterministic in `seed`) and silent, so the start computes what `weights` do.
    pub fn from_weights(config: &VggtConfig, weights: &HashMap<String, Tensor>, seed: u64, dtype: DType, device: &Device) -> Result<Self> {
        let t = Self::zeroed(config, dtype, device)?;
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        for (name, var) in t.named_vars() {
            let added_by_evrecon = name.starts_with("camera_head.patch_pool.") || name == "aggregator.frame_time_embed";
            if added_by_evrecon && !weights.contains_key(&name) {
                let values = initial_value(&name, var.dims(), &mut rng);
                var.set(&Tensor::from_vec(values, var.dims(), device)?.to_dtype(dtype)?)?;
                continue;
            }
            let w = weights.get(&name).ok_or_else(|| candle_core::Error::Msg(format!("the starting weights have no {name}")))?;
            if w.dims() != var.dims() {
                candle_core::bail!("starting weight {name} has shape {:?}, the network {:?}", w.dims(), var.dims());
            }
            var.set(&w.to_dtype(dtype)?.to_device(device)?)?;
        }
        Ok(t)
    }

    /// Variables by name, sorted.
    pub fn named_vars(&self) -> Vec<(String, Var)> {
        let mut v: Vec<(String, Var)> =
            self.varmap.data().lock().unwrap_or_else(std::sync::PoisonError::into_inner).iter().map(|(k, v)| (k.clone(), v.clone())).collect();
        v.sort_by(|a, b| a.0.cmp(&b.0));
        v
    }

    /// The weights as named tensors (checkpoint keys) in `dtype`.
    pub fn weights(&self, dtype: DType) -> Result<HashMap<String, Tensor>> {
        self.named_vars().into_iter().map(|(k, v)| Ok((k, v.as_tensor().detach().to_dtype(dtype)?))).collect()
    }
}

/// LoRA variables attached to a frozen base network.
pub struct LoraTrainer {
    /// The A/B variables, named as PEFT saves them (without the `base_model.model.` prefix).
    pub vars: Vec<(String, Var)>,
    /// Rank.
    pub r: usize,
    /// Alpha.
    pub alpha: f64,
}

impl LoraTrainer {
    /// Attaches fresh LoRA pairs (A Kaiming-uniform, B zero, so the start equals the base) to
    /// the attention and MLP Linears of the aggregator's patch-embed, frame and global blocks.
    pub fn attach(model: &mut Vggt, r: usize, alpha: f64, seed: u64) -> Result<Self> {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut adapter = LoraAdapter { pairs: HashMap::new(), r, alpha };
        let mut vars = Vec::new();
        let dev = model.device().clone();
        let groups: [(&str, &Vec<super::layers::Block>); 3] = [
            ("aggregator.patch_embed.blocks", &model.aggregator.patch_embed.blocks),
            ("aggregator.frame_blocks", &model.aggregator.frame_blocks),
            ("aggregator.global_blocks", &model.aggregator.global_blocks),
        ];
        for (prefix, blocks) in groups {
            for (i, block) in blocks.iter().enumerate() {
                let linears = [("attn.qkv", &block.attn.qkv), ("attn.proj", &block.attn.proj), ("mlp.fc1", &block.mlp.fc1), ("mlp.fc2", &block.mlp.fc2)];
                for (name, lin) in linears {
                    let (out_dim, in_dim) = lin.weight.dims2()?;
                    let dtype = lin.weight.dtype();
                    let bound = (1.0 / in_dim as f64).sqrt();
                    let a: Vec<f64> = (0..r * in_dim).map(|_| rng.random_range(-bound..bound)).collect();
                    let a = Var::from_tensor(&Tensor::from_vec(a, (r, in_dim), &dev)?.to_dtype(dtype)?)?;
                    let b = Var::from_tensor(&Tensor::zeros((out_dim, r), dtype, &dev)?)?;
                    let key = format!("{prefix}.{i}.{name}");
                    adapter.pairs.insert(format!("{key}.weight"), LoraPair { a: a.as_tensor().clone(), b: b.as_tensor().clone(), scale: alpha / r as f64 });
                    vars.push((format!("{key}.lora_A.weight"), a));
                    vars.push((format!("{key}.lora_B.weight"), b));
                }
            }
        }
        model.attach_lora(&adapter);
        vars.sort_by(|a, b| a.0.cmp(&b.0));
        Ok(LoraTrainer { vars, r, alpha })
    }

    /// Writes `adapter_model.safetensors` (PEFT key layout, `base_model.model.` prefix) and
    /// `adapter_config.json` into `dir`.
    pub fn save(&self, dir: &Path, dtype: DType) -> std::result::Result<(), super::ModelError> {
        let tensors: HashMap<String, Tensor> =
            self.vars.iter().map(|(k, v)| Ok((format!("base_model.model.{k}"), v.as_tensor().detach().to_dtype(dtype)?))).collect::<Result<_>>()?;
        let targets = ["qkv", "proj", "fc1", "fc2"];
        let cfg = serde_json::json!({"peft_type": "LORA", "r": self.r, "lora_alpha": self.alpha, "target_modules": targets, "bias": "none"});
        crate::weights::write_safetensors_atomic(&dir.join(super::ADAPTER_FILE), &tensors)?;
        evrecon_core::tensor_file::write_atomic(
            &dir.join("adapter_config.json"),
            serde_json::to_string_pretty(&cfg).expect("a JSON value serialises").as_bytes(),
        )?;
        Ok(())
    }
}

/// One loss evaluation: the weighted total and every term (unweighted) for logs and checks.
pub struct LossTerms {
    /// What the optimizer minimises.
    pub total: Tensor,
    /// (name, unweighted term).
    pub terms: Vec<(&'static str, Tensor)>,
}

impl LossTerms {
    /// Term values as numbers.
    pub fn values(&self) -> Result<Vec<(&'static str, f64)>> {
        self.terms.iter().map(|(n, t)| Ok((*n, t.to_dtype(DType::F64)?.to_scalar::<f64>()?))).collect()
    }
}

/// Weights of the supervised (teacher) losses.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub struct TeacherLossConfig {
    /// Camera loss weight (VGGT: 5).
    pub camera: f64,
    /// Depth loss weight.
    pub depth: f64,
    /// Point-map loss weight.
    pub points: f64,
    /// Confidence regulariser alpha.
    pub alpha: f64,
    /// Camera iteration discount.
    pub gamma: f64,
    /// Huber threshold of the camera loss, which is divided by it (VGGT: 1; small = smooth L1).
    #[serde(default = "one")]
    pub camera_delta: f64,
    /// Weight of the camera-geometry terms ([`losses::pose_geometry`]: world points composed
    /// from the predicted depth and poses, all-pairs relative poses, one fitted scale shared
    /// by points and translations, as pi3 trains). Not in VGGT (0 there), whose losses never
    /// tie the translation to the depth.
    #[serde(default)]
    pub geometry: f64,
    /// Weight of the relative-translation term inside the geometry terms (pi3: 100).
    #[serde(default = "hundred")]
    pub relative_translation: f64,
    /// Weight of the translation-magnitude term inside the geometry terms (the log ratio of
    /// the relative translations' length to the truth's, [`losses::PoseGeometry::magnitude`]);
    /// 0, the earlier runs' loss, leaves it out.
    #[serde(default)]
    pub translation_magnitude: f64,
}

fn one() -> f64 {
    1.0
}

fn five() -> f64 {
    5.0
}

fn hundred() -> f64 {
    100.0
}

impl Default for TeacherLossConfig {
    fn default() -> Self {
        TeacherLossConfig {
            camera: 5.0,
            depth: 1.0,
            points: 1.0,
            alpha: 0.2,
            gamma: 0.6,
            camera_delta: 1.0,
            geometry: 0.0,
            relative_translation: 100.0,
            translation_magnitude: 0.0,
        }
    }
}

fn per_frame(t: &Tensor) -> Result<Tensor> {
    // [1, S, H, W, ...] -> [S, H, W, ...]
    t.squeeze(0)
}

/// VGGT's supervised loss of `model` on the RGB frames of `batch`.
pub fn teacher_loss(model: &Vggt, batch: &SequenceBatch, cfg: &TeacherLossConfig) -> std::result::Result<LossTerms, super::ModelError> {
    let (total, [camera, depth, points], geometry) = supervised_loss(model, &batch.rgb, batch, cfg)?;
    let mut terms = vec![("camera", camera), ("depth", depth), ("points", points)];
    if let Some(g) = geometry {
        geometry_terms(&mut terms, g, cfg.translation_magnitude);
    }
    Ok(LossTerms { total, terms })
}

/// The camera-geometry terms as losses.csv columns; the magnitude only where it is trained
/// (so that runs begun without it resume with the same columns).
fn geometry_terms(terms: &mut Vec<(&'static str, Tensor)>, g: losses::PoseGeometry, magnitude_weight: f64) {
    terms.extend([("geo_points", g.points), ("rel_rotation", g.rotation), ("rel_translation", g.translation)]);
    if magnitude_weight != 0.0 {
        terms.push(("rel_magnitude", g.magnitude));
    }
}

/// VGGT's supervised loss of `model` on `images` (a batch's RGB or event frames) against the
/// batch's ground truth: the weighted total, the camera, depth and point terms, and the
/// camera-geometry terms when `cfg.geometry` is not 0.
fn supervised_loss(
    model: &Vggt,
    images: &Tensor,
    batch: &SequenceBatch,
    cfg: &TeacherLossConfig,
) -> std::result::Result<(Tensor, [Tensor; 3], Option<losses::PoseGeometry>), super::ModelError> {
    let p = model.forward(images, false)?;
    let camera = losses::camera_loss(&p.pose_enc_list, &batch.pose_enc, cfg.gamma, cfg.camera_delta)?;
    let depth = losses::conf_regression(&per_frame(&p.depth)?, &batch.depth, &per_frame(&p.depth_conf)?, &batch.mask, cfg.alpha)?;
    let points = losses::conf_regression(&per_frame(&p.world_points)?, &batch.points, &per_frame(&p.world_points_conf)?, &batch.mask, cfg.alpha)?;
    let mut total = (((&camera * cfg.camera)? + (&depth * cfg.depth)?)? + (&points * cfg.points)?)?;
    let mut geometry = None;
    if cfg.geometry != 0.0 {
        let last = p.pose_enc_list.last().ok_or_else(|| candle_core::Error::Msg("no camera iterations".into()))?;
        let g = losses::pose_geometry(&per_frame(&p.depth)?, &last.squeeze(0)?, &batch.rays, &batch.points, &batch.pose_enc.squeeze(0)?, &batch.mask)?;
        let sum = ((&g.points + &g.rotation)? + (&g.translation * cfg.relative_translation)?)?;
        let sum = (sum + (&g.magnitude * cfg.translation_magnitude)?)?;
        total = (total + (sum * cfg.geometry)?)?;
        geometry = Some(g);
    }
    Ok((total, [camera, depth, points], geometry))
}

/// Weights and switches of the distillation losses.
#[derive(Clone, Copy, Debug, serde::Serialize, serde::Deserialize)]
pub struct DistillLossConfig {
    /// Fraction of frames whose RGB features are replaced by event features in CMFM.
    pub mix_rate: f64,
    /// CMFM weight (paper: 1).
    pub cmfm: f64,
    /// STFD weight (paper: 0.1).
    pub stfd: f64,
    /// TCD weight (paper: 0.2).
    pub tcd: f64,
    /// Confidence regulariser alpha of CMFM.
    pub alpha: f64,
    /// Camera distillation (Huber between the student's pose encoding on events and the
    /// teacher's on RGB). Not in the paper (weight 0 there): the paper's losses never reach
    /// the camera head, which a small student trained from scratch needs.
    pub camera: f64,
    /// Huber threshold of the camera term, which is divided by it (1: VGGT's loss).
    #[serde(default = "one")]
    pub camera_delta: f64,
    /// Weight of VGGT's supervised losses on the student's own event predictions against the
    /// ground truth (camera x5 + depth + points, as the teacher's). Not in the paper, which
    /// has no ground truth for its events; a simulator has it exactly, and the paper's losses
    /// alone let a small student copy the teacher's prior instead of reading the events.
    #[serde(default)]
    pub supervised: f64,
    /// Weight of the camera term inside the supervised loss (VGGT's: 5).
    #[serde(default = "five")]
    pub supervised_camera: f64,
    /// Weight of the camera-geometry terms inside the supervised loss (see
    /// [`TeacherLossConfig::geometry`]); only with `supervised` > 0.
    #[serde(default)]
    pub geometry: f64,
    /// See [`TeacherLossConfig::relative_translation`].
    #[serde(default = "hundred")]
    pub relative_translation: f64,
    /// See [`TeacherLossConfig::translation_magnitude`].
    #[serde(default)]
    pub translation_magnitude: f64,
}

impl Default for DistillLossConfig {
    fn default() -> Self {
        DistillLossConfig {
            mix_rate: 0.25,
            cmfm: 1.0,
            stfd: 0.1,
            tcd: 0.2,
            alpha: 0.2,
            camera: 0.0,
            camera_delta: 1.0,
            supervised: 0.0,
            supervised_camera: 5.0,
            geometry: 0.0,
            relative_translation: 100.0,
            translation_magnitude: 0.0,
        }
    }
}

impl DistillLossConfig {
    /// Whether any term reads the teacher (with none, the run is supervised training of the
    /// student alone and the teacher's forward pass is skipped).
    pub fn uses_teacher(&self) -> bool {
        self.cmfm != 0.0 || self.stfd != 0.0 || self.tcd != 0.0 || self.camera != 0.0
    }
}

/// The patch tokens of the layers the depth head reads: [B, S, P, 2C] each.
fn patch_features(layers: &[Option<Tensor>], idx: &[usize], patch_start: usize) -> Result<Vec<Tensor>> {
    let mut out = Vec::new();
    for &i in idx {
        let l = layers[i].as_ref().ok_or_else(|| candle_core::Error::Msg(format!("layer {i} not kept")))?;
        let p = l.dim(2)?;
        out.push(l.narrow(2, patch_start, p - patch_start)?);
    }
    Ok(out)
}

/// Which frames CMFM gives event features: `round(rate * S)` of them (at least one),
/// uniformly at random.
pub fn mixed_frames(s: usize, rate: f64, rng: &mut ChaCha8Rng) -> Vec<bool> {
    let k = ((rate * s as f64).round() as usize).clamp(1, s);
    let mut order: Vec<usize> = (0..s).collect();
    for i in (1..s).rev() {
        let j = rng.random_range(0..=i);
        order.swap(i, j);
    }
    let mut mask = vec![false; s];
    for &i in &order[..k] {
        mask[i] = true;
    }
    mask
}

/// EventVGGT's distillation loss of `student` (events) against the frozen `teacher` (RGB) on
/// `batch`; `mixed[i]` marks the frames whose features CMFM takes from the events.
pub fn distill_loss(
    student: &Vggt,
    teacher: &Vggt,
    batch: &SequenceBatch,
    cfg: &DistillLossConfig,
    mixed: &[bool],
) -> std::result::Result<LossTerms, super::ModelError> {
    let mut terms = Vec::new();
    let mut total: Option<Tensor> = None;
    if cfg.uses_teacher() {
        let (t, distilled) = distillation_terms(student, teacher, batch, cfg, mixed)?;
        total = Some(t);
        terms = distilled;
    }
    if cfg.supervised != 0.0 {
        let sup_cfg = TeacherLossConfig {
            alpha: cfg.alpha,
            camera_delta: cfg.camera_delta,
            geometry: cfg.geometry,
            relative_translation: cfg.relative_translation,
            translation_magnitude: cfg.translation_magnitude,
            camera: cfg.supervised_camera,
            ..TeacherLossConfig::default()
        };
        let (sup, [camera, depth, points], geometry) = supervised_loss(student, &batch.events, batch, &sup_cfg)?;
        let sup = (sup * cfg.supervised)?;
        total = Some(match total {
            Some(t) => (t + sup)?,
            None => sup,
        });
        terms.extend([("sup_camera", camera), ("sup_depth", depth), ("sup_points", points)]);
        if let Some(g) = geometry {
            geometry_terms(&mut terms, g, cfg.translation_magnitude);
        }
    }
    let total = total.ok_or_else(|| super::ModelError::Input("every distillation and supervised loss weight is 0: nothing to train".into()))?;
    Ok(LossTerms { total, terms })
}

/// The paper's distillation terms (and the camera distillation): the weighted sum and the terms.
fn distillation_terms(
    student: &Vggt,
    teacher: &Vggt,
    batch: &SequenceBatch,
    cfg: &DistillLossConfig,
    mixed: &[bool],
) -> std::result::Result<(Tensor, Vec<(&'static str, Tensor)>), super::ModelError> {
    let (b, s, _, h, w) = batch.rgb.dims5()?;
    let depth_layers = student.config.depth_head.intermediate_layer_idx;
    let last = student.config.aggregator.depth - 1;
    let mut keep = vec![false; student.config.aggregator.depth];
    for i in depth_layers.iter().chain([&last]) {
        keep[*i] = true;
    }
    // The teacher: a constant graph (its weights are not variables).
    let t = teacher.forward(&batch.rgb, false)?;
    let f_img = &t.aggregated.dino.as_ref().expect("forward from images keeps the DINO outputs").patch_tokens; // (S, P, C)
    let d_img = per_frame(&t.depth)?; // (S, H, W, 1)
    let conf_img = per_frame(&t.depth_conf)?; // (S, H, W)
    let start = student.config.patch_start_idx();
    // Student event features, then the mixed sequence through the student's aggregator and depth head.
    let f_evt = student.aggregator.embed(&batch.events)?.patch_tokens;
    let frames: Vec<Tensor> = (0..b * s).map(|i| if mixed[i % s] { f_evt.narrow(0, i, 1) } else { f_img.narrow(0, i, 1) }).collect::<Result<_>>()?;
    let f_mix = Tensor::cat(&frames, 0)?;
    let agg_mix = student.aggregator.attend(&f_mix, b, s, h, w, &keep)?;
    let mix = student.depth_head.forward(&agg_mix.layers, start, h, w, 0, b * s)?;
    // Sky / invalid pixels (no ground-truth depth) are kept out of supervision, as the paper
    // masks the sky; without any ground truth every pixel counts.
    let has_mask = batch.mask.sum_all()?.to_dtype(DType::F64)?.to_scalar::<f64>()? > 0.0;
    let mask = if has_mask { batch.mask.clone() } else { conf_img.ones_like()? };
    let cmfm = losses::conf_regression(&mix.value, &d_img, &conf_img, &mask, cfg.alpha)?;
    let tcd = losses::tcd(&mix.value.squeeze(D::Minus1)?, &d_img.squeeze(D::Minus1)?)?;
    let mut terms = vec![("cmfm", cmfm.clone()), ("tcd", tcd.clone())];
    let mut total = ((cmfm * cfg.cmfm)? + (tcd * cfg.tcd)?)?;
    if cfg.stfd != 0.0 || cfg.camera != 0.0 {
        let agg_evt = student.aggregator.attend(&f_evt, b, s, h, w, &keep)?;
        let stfd = losses::stfd(&patch_features(&agg_evt.layers, &depth_layers, start)?, &patch_features(&t.aggregated.layers, &depth_layers, start)?)?;
        total = (total + (&stfd * cfg.stfd)?)?;
        terms.push(("stfd", stfd));
        if cfg.camera != 0.0 {
            let poses = student.camera_head.forward(agg_evt.layers[last].as_ref().expect("last layer kept"))?;
            let camera = losses::camera_loss(&poses, t.pose_enc(), 0.6, cfg.camera_delta)?;
            total = (total + (&camera * cfg.camera)?)?;
            terms.push(("camera", camera));
        }
    }
    Ok((total, terms))
}

/// What a training run optimises.
pub enum Task<'a> {
    /// Supervised training on RGB frames with ground truth.
    Teacher(TeacherLossConfig),
    /// Distillation of an event student from a frozen teacher.
    Distill {
        /// The frozen RGB teacher.
        teacher: &'a Vggt,
        /// Loss weights.
        loss: DistillLossConfig,
    },
}

/// Settings of a training run.
#[derive(Clone, Debug, serde::Serialize, serde::Deserialize)]
pub struct TrainOptions {
    /// Optimizer steps in all.
    pub steps: usize,
    /// Frames per sequence.
    pub frames: usize,
    /// Frames between the starts of consecutive training sequences of a recording.
    pub stride: usize,
    /// AdamW (its `lr` is the peak learning rate).
    pub optimizer: AdamWConfig,
    /// Linear warm-up steps, then cosine decay to 10 % of the peak.
    pub warmup: usize,
    /// Seed of sequence order and CMFM frame choice.
    pub seed: u64,
    /// Mirror half of the sequences left-right (drawn per step from the seed).
    #[serde(default)]
    pub mirror: bool,
    /// Turn half of the sequences upside down (drawn per step from the seed).
    #[serde(default)]
    pub flip_vertical: bool,
    /// Swap the event polarities of half of the sequences (drawn per step from the seed).
    #[serde(default)]
    pub swap_polarity: bool,
}

/// One step's numbers.
#[derive(Clone, Debug, serde::Serialize)]
pub struct StepReport {
    /// Step number (1-based, after the update).
    pub step: usize,
    /// Learning rate used.
    pub lr: f64,
    /// Weighted total loss.
    pub total: f64,
    /// Unweighted terms.
    pub terms: Vec<(&'static str, f64)>,
    /// Gradient norm before clipping.
    pub grad_norm: f64,
}

/// Drives training one step at a time (the caller shows progress and writes checkpoints).
pub struct Trainer<'a> {
    model: &'a Vggt,
    /// The optimizer (its state goes into checkpoints).
    pub opt: AdamW,
    task: Task<'a>,
    data: &'a [data::TrainingRecording],
    sequences: Vec<(usize, usize)>,
    /// The run's settings.
    pub options: TrainOptions,
}

impl<'a> Trainer<'a> {
    /// A trainer of `vars` (the parameters `model` reads) over the sequences of `data`.
    pub fn new(
        model: &'a Vggt,
        vars: Vec<(String, Var)>,
        task: Task<'a>,
        data: &'a [data::TrainingRecording],
        options: TrainOptions,
    ) -> std::result::Result<Self, super::ModelError> {
        let sequences: Vec<(usize, usize)> =
            data.iter().enumerate().flat_map(|(r, rec)| rec.sequence_starts(options.frames, options.stride).into_iter().map(move |s| (r, s))).collect();
        if sequences.is_empty() {
            return Err(super::ModelError::Input(format!("no recording has {} frames for a training sequence", options.frames)));
        }
        let opt = AdamW::new(vars, options.optimizer)?;
        Ok(Trainer { model, opt, task, data, sequences, options })
    }

    /// Training sequences available.
    pub fn sequences(&self) -> usize {
        self.sequences.len()
    }

    /// The learning rate at (0-based) step `step`.
    pub fn lr_at(&self, step: usize) -> f64 {
        let peak = self.options.optimizer.lr;
        let warm = self.options.warmup.max(1);
        if step < warm {
            return peak * (step + 1) as f64 / warm as f64;
        }
        let span = self.options.steps.saturating_sub(warm).max(1) as f64;
        let progress = ((step - warm) as f64 / span).min(1.0);
        peak * (0.1 + 0.9 * 0.5 * (1.0 + (std::f64::consts::PI * progress).cos()))
    }

    /// The loss of (0-based) step `step` on the sequence that step draws, without an update.
    pub fn loss(&self, step: usize) -> std::result::Result<LossTerms, super::ModelError> {
        let i = rng_for(self.options.seed, step as u64, 1).random_range(0..self.sequences.len());
        let (r, start) = self.sequences[i];
        let aug = data::Augmentation {
            flip_x: self.options.mirror && rng_for(self.options.seed, step as u64, 3).random_bool(0.5),
            flip_y: self.options.flip_vertical && rng_for(self.options.seed, step as u64, 4).random_bool(0.5),
            swap_polarity: self.options.swap_polarity && rng_for(self.options.seed, step as u64, 5).random_bool(0.5),
        };
        let batch = SequenceBatch::augmented(&self.data[r], start, self.options.frames, aug, self.model.dtype(), self.model.device())?;
        match &self.task {
            Task::Teacher(cfg) => teacher_loss(self.model, &batch, cfg),
            Task::Distill { teacher, loss } => {
                let mixed = mixed_frames(self.options.frames, loss.mix_rate, &mut rng_for(self.options.seed, step as u64, 2));
                distill_loss(self.model, teacher, &batch, loss, &mixed)
            }
        }
    }

    /// One optimizer step (the next one after `self.opt.step`).
    pub fn step(&mut self) -> std::result::Result<StepReport, super::ModelError> {
        let step = self.opt.step;
        let lr = self.lr_at(step);
        self.opt.config.lr = lr;
        let loss = self.loss(step)?;
        let total = loss.total.to_dtype(DType::F64)?.to_scalar::<f64>()?;
        if !total.is_finite() {
            return Err(super::ModelError::Input(format!("step {}: the loss is {total}; lower the learning rate", step + 1)));
        }
        let grads = loss.total.backward()?;
        let grad_norm = self.opt.step(&grads)?;
        Ok(StepReport { step: self.opt.step, lr, total, terms: loss.values()?, grad_norm })
    }
}

/// File names inside a training checkpoint directory.
pub const CHECKPOINT_TENSORS: &str = "checkpoint.safetensors";
/// See [`CHECKPOINT_TENSORS`].
pub const CHECKPOINT_STATE: &str = "checkpoint.json";

/// Writes the variables and the optimizer state to `dir` (atomically, file by file; the JSON
/// with the step goes last so a checkpoint is complete when it exists).
pub fn save_checkpoint(dir: &Path, vars: &[(String, Var)], opt: &AdamW, extra: serde_json::Value) -> std::result::Result<(), super::ModelError> {
    std::fs::create_dir_all(dir).map_err(|e| FileError::output(dir, e))?;
    let mut tensors = opt.state();
    for (k, v) in vars {
        tensors.insert(format!("param.{k}"), v.as_tensor().detach());
    }
    crate::weights::write_safetensors_atomic(&dir.join(CHECKPOINT_TENSORS), &tensors)?;
    let state = serde_json::json!({"step": opt.step, "run": extra});
    evrecon_core::tensor_file::write_atomic(&dir.join(CHECKPOINT_STATE), serde_json::to_string_pretty(&state).expect("a JSON value serialises").as_bytes())?;
    Ok(())
}

/// Restores variables and optimizer state saved by [`save_checkpoint`]; returns the step.
pub fn load_checkpoint(dir: &Path, vars: &[(String, Var)], opt: &mut AdamW) -> std::result::Result<usize, super::ModelError> {
    let state_path = dir.join(CHECKPOINT_STATE);
    let text = std::fs::read_to_string(&state_path).map_err(|e| FileError::input(&state_path, format!("{e} (not a training checkpoint?)")))?;
    let state: serde_json::Value = serde_json::from_str(&text).map_err(|e| FileError::input(&state_path, e))?;
    let step = state["step"].as_u64().ok_or_else(|| FileError::input(&state_path, "no step"))? as usize;
    let path = dir.join(CHECKPOINT_TENSORS);
    let dev = vars.first().map(|(_, v)| v.device().clone()).unwrap_or(Device::Cpu);
    let tensors = candle_core::safetensors::load(&path, &dev).map_err(|e| FileError::input(&path, e))?;
    for (k, v) in vars {
        let t = tensors.get(&format!("param.{k}")).ok_or_else(|| FileError::input(&path, format!("no parameter {k} (a checkpoint of another model?)")))?;
        if t.dims() != v.dims() {
            return Err(FileError::input(&path, format!("parameter {k} has shape {:?}, the model {:?}", t.dims(), v.dims())).into());
        }
        v.set(&t.to_dtype(v.dtype())?)?;
    }
    opt.restore(&tensors, step).map_err(|e| FileError::input(&path, e))?;
    Ok(step)
}

impl LoraTrainer {
    /// The base weights with the adapter merged: `W + (alpha / r) B A` on every target.
    pub fn merged(&self, base: &HashMap<String, Tensor>) -> Result<HashMap<String, Tensor>> {
        let mut out = base.clone();
        let scale = self.alpha / self.r as f64;
        for (k, a) in self.vars.iter().filter(|(k, _)| k.ends_with(".lora_A.weight")) {
            let m = k.trim_end_matches(".lora_A.weight");
            let b = &self.vars.iter().find(|(kb, _)| kb == &format!("{m}.lora_B.weight")).expect("A and B come in pairs").1;
            let key = format!("{m}.weight");
            let w = out.get(&key).ok_or_else(|| candle_core::Error::Msg(format!("base has no {key}")))?;
            let delta = (b.as_tensor().matmul(a.as_tensor())? * scale)?.to_dtype(w.dtype())?;
            out.insert(key, (w + delta)?);
        }
        Ok(out)
    }
}
