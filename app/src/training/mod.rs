//! What training runs share: the simulator folders they learn from, the step loop with its
//! log, plot and resumable checkpoints ([`run`]), the held-out evaluation (depth after
//! per-sequence median scaling, ATE) on the model's input or a baseline made from it, the
//! trivial baselines beside it, and writing a model directory.

pub mod plot;
pub mod run;

use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Tensor};
use evrecon_core::repr::Representation;
use evrecon_core::sim_folder::SimFolder;
use evrecon_model::geometry::PredictedCamera;
use evrecon_model::train::data::TrainingRecording;
use evrecon_model::{CONFIG_FILE, Vggt, VggtConfig, WEIGHTS_FILE};
use evrecon_recon::baselines::{DepthPrior, constant_velocity_ate, static_camera_ate};
use evrecon_recon::metrics::{DepthMetrics, DepthProtocol, ScaleAlign, depth_metrics, mean_metrics, scale_factors, trajectory_metrics};

/// Simulator folders named by `paths`: each path itself, or its sub-folders that are ones.
pub fn sim_folders(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if SimFolder::is_sim_folder(p) {
            out.push(p.clone());
            continue;
        }
        let entries = std::fs::read_dir(p).map_err(|e| crate::user_error(format!("{}: {e}", p.display())))?;
        // Hidden entries are skipped: `.NAME.partial-PID` is a simulation still being written.
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok())
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .map(|e| e.path())
            .filter(|d| SimFolder::is_sim_folder(d))
            .collect();
        if found.is_empty() {
            return Err(crate::user_error(format!(
                "{}: neither a simulator folder nor a folder of them (make some with `evrecon simulate --fps 20`)",
                p.display()
            )));
        }
        found.sort();
        out.extend(found);
    }
    Ok(out)
}

/// The training recordings of the simulator folders under `paths`, at the network input size
/// of `config` for each one's sensor, with event frames of `window_ms` windows in `repr`.
pub fn load_recordings(paths: &[PathBuf], config: &VggtConfig, window_ms: f64, repr: Representation) -> anyhow::Result<Vec<TrainingRecording>> {
    if repr.channels() != 3 {
        return Err(crate::user_error(format!("--repr {}: use a 3-channel representation (tencode, tencode-raw)", repr.name())));
    }
    let window_us = (window_ms * 1000.0).round() as i64;
    let mut out = Vec::new();
    for dir in sim_folders(paths)? {
        let sim = SimFolder::open(&dir)?;
        let (w, h) = config.input_size(sim.camera.width, sim.camera.height);
        let rec = TrainingRecording::from_sim_folder(&dir, w, h, window_us, repr)?;
        tracing::info!("{}: {} frames at {w}x{h}", dir.display(), rec.frames.len());
        out.push(rec);
    }
    Ok(out)
}

/// Writes `config.json` + `weights.safetensors` (f16 with `half`) into `dir`.
pub fn write_model_dir(dir: &Path, config: &VggtConfig, weights: &std::collections::HashMap<String, Tensor>) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    evrecon_core::tensor_file::write_atomic(&dir.join(CONFIG_FILE), serde_json::to_string_pretty(config)?.as_bytes())?;
    Ok(evrecon_model::weights::write_safetensors_atomic(&dir.join(WEIGHTS_FILE), weights)?)
}

/// Which input a model is evaluated on.
#[derive(Clone, Copy, PartialEq)]
pub enum Input {
    /// The RGB frames (a teacher).
    Rgb,
    /// The event frames (a student).
    Events,
}

/// Held-out metrics: depth at 10/20/30 m after per-sequence median scaling, ATE after Sim(3).
#[derive(serde::Serialize)]
pub struct EvalSummary {
    /// Held-out sequences evaluated.
    pub sequences: usize,
    /// Mean absolute depth error within 10 m.
    pub abs_10: f64,
    /// Within 20 m.
    pub abs_20: f64,
    /// Within 30 m.
    pub abs_30: f64,
    /// Fraction of pixels within 1.25x.
    pub delta1: f64,
    /// Within 1.25^2.
    pub delta2: f64,
    /// Within 1.25^3.
    pub delta3: f64,
    /// Mean absolute relative error.
    pub absrel: f64,
    /// Mean ATE of the sequences after Sim(3) alignment.
    pub ate: Option<f64>,
}

/// The training set's per-pixel prior (mean median-normalised depth), on the first
/// recording's grid.
pub fn training_prior(data: &[TrainingRecording]) -> Option<DepthPrior> {
    let first = data.first()?;
    let mut prior = DepthPrior::new(first.camera.width as usize, first.camera.height as usize);
    for rec in data {
        let (w, h) = (rec.camera.width as usize, rec.camera.height as usize);
        for f in &rec.frames {
            prior.add(&f.depth, w, h);
        }
    }
    (prior.frames() > 0).then_some(prior)
}

/// What the model is fed in an evaluation: its input as it is, or a baseline made from it.
#[derive(Clone, Copy, PartialEq)]
pub enum Ablation {
    /// The input as it is.
    None,
    /// All-zero frames.
    Zero,
    /// Each frame's pixels permuted.
    Shuffle,
}

/// The baselines on the held-out sequences the model is evaluated on: the training set's
/// per-pixel prior (sequence-median scaled like the model), static cameras and constant
/// velocity (mean ATE over sequences, as the model's).
pub fn baseline_summary(prior: Option<&DepthPrior>, recordings: &[TrainingRecording], frames: usize) -> serde_json::Value {
    let d_max = 80.0f32;
    let mut per = Vec::new();
    let (mut static_ate, mut cv_ate) = (Vec::new(), Vec::new());
    for rec in recordings {
        let (w, h) = (rec.camera.width as usize, rec.camera.height as usize);
        let pred = prior.map(|p| p.predict(w, h));
        for start in rec.sequence_starts(frames, frames) {
            let seq = &rec.frames[start..start + frames];
            if let Some(pred) = &pred {
                let gts: Vec<&[f32]> = seq.iter().map(|f| f.depth.as_slice()).collect();
                let preds: Vec<&[f32]> = vec![pred.as_slice(); gts.len()];
                let scales = scale_factors(&gts, &preds, d_max, ScaleAlign::SequenceMedian);
                for (gt, k) in gts.iter().zip(&scales) {
                    let scaled: Vec<f32> = pred.iter().map(|v| (*v as f64 * k) as f32).collect();
                    per.extend(depth_metrics(gt, &scaled, d_max, None, DepthProtocol::Metric));
                }
            }
            let gt: Vec<_> = seq.iter().map(|f| f.cam_from_world.inverse()).collect();
            static_ate.extend(static_camera_ate(&gt));
            cv_ate.extend(constant_velocity_ate(&gt));
        }
    }
    let mean = |v: &[f64]| (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64);
    let prior_json =
        mean_metrics(&per).map(|m| serde_json::json!({"delta1": m.delta[0], "absrel": m.abs_rel, "abs": m.mean_abs, "frames": prior.map(|p| p.frames())}));
    serde_json::json!({
        "depth_prior": prior_json,
        "static_cameras_ate": mean(&static_ate),
        "constant_velocity_ate": mean(&cv_ate),
    })
}

/// [`evaluate_on`] with the input as it is.
pub fn evaluate(model: &Vggt, recordings: &[TrainingRecording], frames: usize, input: Input) -> anyhow::Result<EvalSummary> {
    evaluate_on(model, recordings, frames, input, Ablation::None)
}

/// The model on `recordings`' sequences of `frames`: depth after per-sequence median scaling
/// and ATE after Sim(3), on `input` (ablated as asked).
pub fn evaluate_on(model: &Vggt, recordings: &[TrainingRecording], frames: usize, input: Input, ablation: Ablation) -> anyhow::Result<EvalSummary> {
    let d_max = 80.0f32;
    let mut per_cut: [Vec<DepthMetrics>; 4] = Default::default();
    let mut ates = Vec::new();
    let mut sequences = 0;
    for rec in recordings {
        for start in rec.sequence_starts(frames, frames) {
            let batch = evrecon_model::train::data::SequenceBatch::new(rec, start, frames, DType::F32, model.device())?;
            let images = if input == Input::Rgb { &batch.rgb } else { &batch.events };
            let (w, h) = (rec.camera.width as usize, rec.camera.height as usize);
            let ablated;
            let images = match ablation {
                Ablation::None => images,
                Ablation::Zero => {
                    ablated = images.zeros_like()?;
                    &ablated
                }
                Ablation::Shuffle => {
                    let mut v: Vec<f32> = images.flatten_all()?.to_vec1()?;
                    let per_frame = v.len() / frames;
                    for (k, f) in v.chunks_mut(per_frame).enumerate() {
                        evrecon_recon::baselines::shuffle_pixels(f, w * h, (start + k) as u64);
                    }
                    ablated = Tensor::from_vec(v, images.shape(), images.device())?;
                    &ablated
                }
            };
            let p = model.forward(images, false)?;
            let depth: Vec<f32> = p.depth.flatten_all()?.to_vec1()?;
            let preds: Vec<&[f32]> = depth.chunks(w * h).collect();
            let gts: Vec<&[f32]> = rec.frames[start..start + frames].iter().map(|f| f.depth.as_slice()).collect();
            let scales = scale_factors(&gts, &preds, d_max, ScaleAlign::SequenceMedian);
            for (i, (gt, pred)) in gts.iter().zip(&preds).enumerate() {
                let scaled: Vec<f32> = pred.iter().map(|v| (*v as f64 * scales[i]) as f32).collect();
                for (k, cut) in [None, Some(10.0), Some(20.0), Some(30.0)].into_iter().enumerate() {
                    if let Some(m) = depth_metrics(gt, &scaled, d_max, cut, DepthProtocol::Metric) {
                        per_cut[k].push(m);
                    }
                }
            }
            let enc: Vec<f32> = p.pose_enc().flatten_all()?.to_vec1()?;
            let est: Option<Vec<_>> =
                enc.chunks(9).map(|e| PredictedCamera::from_encoding(&e.try_into().expect("chunks of 9"), h, w).map(|c| c.cam_from_world.inverse())).collect();
            let gt: Vec<_> = rec.frames[start..start + frames].iter().map(|f| f.cam_from_world.inverse()).collect();
            if let Some(t) = est.and_then(|est| trajectory_metrics(&est, &gt)) {
                ates.push(t.ate);
            }
            sequences += 1;
        }
    }
    let mean = |k: usize| mean_metrics(&per_cut[k]).unwrap_or_default();
    let all = mean(0);
    Ok(EvalSummary {
        sequences,
        abs_10: mean(1).mean_abs,
        abs_20: mean(2).mean_abs,
        abs_30: mean(3).mean_abs,
        delta1: all.delta[0],
        delta2: all.delta[1],
        delta3: all.delta[2],
        absrel: all.abs_rel,
        ate: (!ates.is_empty()).then(|| ates.iter().sum::<f64>() / ates.len() as f64),
    })
}
