//! `eval`'s work: a `reconstruct` output against a simulator folder's ground truth (depth,
//! trajectory, fused geometry, temporal consistency), and the baselines every number is read
//! beside.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::Context;
use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use evrecon_core::sim_folder::SimFolder;
use evrecon_export::predictions::read_predictions;
use evrecon_recon::baselines::{DEPTH_PRIOR_FILE, DepthPrior, constant_velocity_ate, static_camera_ate};
use evrecon_recon::metrics::{
    DepthMetrics, DepthProtocol, ScaleAlign, depth_metrics, geometry_metrics, mean_metrics, scale_factors, temporal_alignment_error, trajectory_metrics,
    visible_samples,
};
use serde_json::{Value, json};

use crate::error::user_error;
use crate::pipeline::{InputAblation, Settings};

/// How the metrics are taken.
#[derive(Clone, Copy, Debug)]
pub struct EvalOptions {
    /// Largest ground-truth depth evaluated (metres).
    pub max_depth: f32,
    /// How the predicted depth is scaled to the ground truth first.
    pub align: ScaleAlign,
    /// Distance threshold of precision / recall / F-score (ground-truth units).
    pub tau: f64,
}

impl EvalOptions {
    /// Checks the values, naming the flag at fault.
    pub fn validate(&self) -> Result<(), crate::UserError> {
        if !(self.max_depth > 0.0 && self.max_depth.is_finite()) {
            return Err(crate::UserError(format!("--max-depth {}: must be a positive number of metres", self.max_depth)));
        }
        if !(self.tau > 0.0 && self.tau.is_finite()) {
            return Err(crate::UserError(format!("--tau {}: must be a positive distance", self.tau)));
        }
        Ok(())
    }
}

/// The model a baseline's reconstruct runs: as the output's report.json names it.
pub enum ModelFiles<'a> {
    /// A model directory.
    Directory(&'a Path),
    /// A weights file with its architecture (a config.json or a preset name).
    Weights {
        /// The weights.
        file: &'a Path,
        /// The architecture.
        config: &'a str,
    },
}

/// One baseline's reconstruct: the output's own input, settings file and model, with an
/// ablated input, into `out`.
pub struct Rerun<'a> {
    /// The recording.
    pub input: &'a Path,
    /// The output folder to make.
    pub out: &'a Path,
    /// A settings file holding the output's settings.
    pub settings: &'a Path,
    /// What the network sees instead of the events.
    pub ablation: InputAblation,
    /// The model.
    pub model: ModelFiles<'a>,
    /// Its LoRA adapter.
    pub lora: Option<&'a Path>,
}

/// The prediction's depth resampled onto the GT pixel grid (nearest pixel through the same
/// cover-and-crop mapping `reconstruct` used); GT pixels outside the crop get 0 (invalid).
fn resample(pred: &FrameGeometry, gt_w: usize, gt_h: usize) -> Vec<f32> {
    let (pw, ph) = (pred.width(), pred.height());
    if (pw, ph) == (gt_w, gt_h) {
        return pred.depth.clone();
    }
    let m = evrecon_core::calib::InputMapping::cover(gt_w as u32, gt_h as u32, pw as u32, ph as u32);
    let mut out = vec![0f32; gt_w * gt_h];
    for y in 0..gt_h {
        for x in 0..gt_w {
            let u = ((x as f64 + 0.5) * m.scale - m.crop_x - 0.5).round();
            let v = ((y as f64 + 0.5) * m.scale - m.crop_y - 0.5).round();
            if u >= 0.0 && v >= 0.0 && (u as usize) < pw && (v as usize) < ph {
                out[y * gt_w + x] = pred.depth[v as usize * pw + u as usize];
            }
        }
    }
    out
}

/// The depth section of the report: mean absolute error within 10 / 20 / 30 m and the
/// metrics over all pixels.
fn depth_json(m: &BTreeMap<&str, DepthMetrics>) -> Value {
    let all = m.get("all");
    json!({
        "abs_10": m.get("10").map(|d| d.mean_abs),
        "abs_20": m.get("20").map(|d| d.mean_abs),
        "abs_30": m.get("30").map(|d| d.mean_abs),
        "delta1": all.map(|d| d.delta[0]),
        "delta2": all.map(|d| d.delta[1]),
        "delta3": all.map(|d| d.delta[2]),
        "absrel": all.map(|d| d.abs_rel),
        "rmse": all.map(|d| d.rmse),
    })
}

/// A `reconstruct` output's frames paired with the ground truth's by timestamp (within 1 ms).
pub fn matched_pairs(pred_dir: &Path, sim: &SimFolder, only: Option<&[i64]>) -> anyhow::Result<(Vec<(FrameGeometry, FrameGeometry)>, usize)> {
    let pred_file = pred_dir.join("predictions.safetensors");
    if !pred_file.is_file() {
        return Err(user_error(format!("{}: no predictions.safetensors (is it an `evrecon reconstruct` output folder?)", pred_dir.display())));
    }
    let (pred, _) = read_predictions(&pred_file)?;
    let mut pairs = Vec::new();
    for p in &pred {
        if only.is_some_and(|times| !times.contains(&p.t_us)) {
            continue;
        }
        if let Some(k) = sim.frames.iter().position(|g| (g.t_us - p.t_us).abs() <= 1000) {
            pairs.push((p.clone(), sim.load_frame(k)?));
        }
    }
    Ok((pairs, pred.len()))
}

/// Depth metrics (all, and at 10 / 20 / 30 m) of per-frame predictions on the GT grid, after
/// the chosen scale alignment.
fn depth_section(gts: &[&[f32]], preds: &[Vec<f32>], options: &EvalOptions) -> Option<Value> {
    let pr: Vec<&[f32]> = preds.iter().map(|v| v.as_slice()).collect();
    let scales = scale_factors(gts, &pr, options.max_depth, options.align);
    let mut sections: BTreeMap<&str, DepthMetrics> = BTreeMap::new();
    for (name, cut) in [("all", None), ("10", Some(10.0)), ("20", Some(20.0)), ("30", Some(30.0))] {
        let per: Vec<DepthMetrics> = (0..gts.len())
            .filter_map(|i| {
                let scaled: Vec<f32> = preds[i].iter().map(|d| (*d as f64 * scales[i]) as f32).collect();
                depth_metrics(gts[i], &scaled, options.max_depth, cut, DepthProtocol::Metric)
            })
            .collect();
        if let Some(m) = mean_metrics(&per) {
            sections.insert(name, m);
        }
    }
    if sections.is_empty() {
        return None;
    }
    let mut d = depth_json(&sections);
    d["scale_align"] = json!(options.align);
    d["scale"] = json!(scales.first());
    Some(d)
}

/// Every metric of one `reconstruct` output against the simulator folder.
/// `only`: evaluate just the frames at these times (a baseline on the model's frames).
pub fn evaluate_output(pred_dir: &Path, sim: &SimFolder, options: &EvalOptions, only: Option<&[i64]>) -> anyhow::Result<serde_json::Map<String, Value>> {
    let (pairs, predicted) = matched_pairs(pred_dir, sim, only)?;
    let mut out = serde_json::Map::new();
    out.insert("frames_matched".into(), json!(pairs.len()));
    out.insert("frames_predicted".into(), json!(predicted));
    if pairs.is_empty() {
        return Ok(out);
    }
    let (gw, gh) = (sim.camera.width as usize, sim.camera.height as usize);
    let preds: Vec<Vec<f32>> = pairs.iter().map(|(p, _)| resample(p, gw, gh)).collect();
    let gts: Vec<&[f32]> = pairs.iter().map(|(_, g)| g.depth.as_slice()).collect();
    if let Some(d) = depth_section(&gts, &preds, options) {
        out.insert("depth".into(), d);
    }
    // Trajectory (world-from-camera), Sim(3)-aligned to GT.
    let est: Vec<_> = pairs.iter().map(|(p, _)| p.world_from_cam()).collect();
    let gt: Vec<_> = pairs.iter().map(|(_, g)| g.world_from_cam()).collect();
    let traj = trajectory_metrics(&est, &gt);
    if let Some(t) = &traj {
        out.insert("trajectory".into(), json!({ "ate": t.ate, "rpe_trans": t.rpe_trans, "rpe_rot": t.rpe_rot, "scale": t.scale, "poses": t.poses }));
    }
    // Geometry: the fused cloud mapped into GT coordinates by the trajectory alignment.
    let cloud_path = pred_dir.join("scene.ply");
    let mesh_path = sim.dir.join("mesh.ply");
    if cloud_path.is_file()
        && mesh_path.is_file()
        && let Some(sim3) = traj.as_ref().map(|t| t.alignment)
    {
        let cloud = TriangleMesh::read_vertices(&cloud_path).map_err(|e| user_error(e.to_string()))?;
        let gt_mesh = TriangleMesh::read(&mesh_path).map_err(|e| user_error(e.to_string()))?;
        let pts: Vec<[f32; 3]> = cloud
            .vertices
            .iter()
            .map(|v| {
                let p = sim3 * nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                [p.x as f32, p.y as f32, p.z as f32]
            })
            .collect();
        let gt_frames: Vec<FrameGeometry> = pairs.iter().map(|(_, g)| g.clone()).collect();
        let samples = visible_samples(&gt_frames, options.tau / 2.0);
        if let Some(g) = geometry_metrics(&pts, &gt_mesh, &samples, options.tau) {
            out.insert(
                    "geometry".into(),
                    json!({ "accuracy": g.accuracy, "completeness": g.completeness, "chamfer": g.chamfer, "precision": g.precision, "recall": g.recall, "fscore": g.fscore, "tau": g.tau }),
                );
        }
    }
    let own: Vec<FrameGeometry> = pairs.iter().map(|(p, _)| p.clone()).collect();
    let gt_frames: Vec<FrameGeometry> = pairs.iter().map(|(_, g)| g.clone()).collect();
    out.insert("temporal".into(), json!({ "tae_self": temporal_alignment_error(&own), "tae_ground_truth": temporal_alignment_error(&gt_frames) }));
    Ok(out)
}

/// The five baselines on the frames the model's output matched: (a) / (b) the output's
/// reconstruct again on all-zero and on pixel-shuffled event frames (through `rerun`, which
/// writes a reconstruct output folder for the given ablation), (c) the per-pixel depth prior,
/// (d) static cameras, (e) constant velocity.
pub fn baselines(pred_dir: &Path, sim: &SimFolder, options: &EvalOptions, rerun: &mut dyn FnMut(&Rerun) -> anyhow::Result<()>) -> anyhow::Result<Value> {
    let report_path = pred_dir.join("report.json");
    let report: Value = std::fs::read_to_string(&report_path)
        .map_err(|e| user_error(format!("{}: {e} (--baselines re-runs the output's reconstruct and needs its report.json)", report_path.display())))
        .and_then(|t| serde_json::from_str(&t).map_err(|e| user_error(format!("{}: {e}", report_path.display()))))?;
    let (pairs, _) = matched_pairs(pred_dir, sim, None)?;
    let model_times: Vec<i64> = pairs.iter().map(|(p, _)| p.t_us).collect();
    let mut out = serde_json::Map::new();
    let model = report.get("model").filter(|m| !m.is_null());
    // (a), (b): the same reconstruct on all-zero and on pixel-shuffled event frames.
    if let Some(model) = model {
        let input = report["input"].as_str().map(PathBuf::from).ok_or_else(|| user_error(format!("{}: no input", report_path.display())))?;
        if !input.exists() {
            return Err(user_error(format!("{}: its input {} is not here (run eval where reconstruct ran)", report_path.display(), input.display())));
        }
        let source = model["source"].as_str().map(PathBuf::from).ok_or_else(|| user_error(format!("{}: no model source", report_path.display())))?;
        if !source.exists() {
            return Err(user_error(format!("{}: the model {} is not here (run eval where reconstruct ran)", report_path.display(), source.display())));
        }
        let work = tempfile::tempdir()?;
        // Through the typed settings: TOML has no null, and unset settings are left out.
        let mut settings: Settings =
            serde_json::from_value(report["settings"].clone()).map_err(|e| user_error(format!("{}: settings: {e}", report_path.display())))?;
        settings.input_ablation = InputAblation::None;
        let config = work.path().join("settings.toml");
        std::fs::write(&config, toml::to_string(&settings)?)?;
        for (name, ablation) in [("zero_input", InputAblation::Zero), ("shuffled_input", InputAblation::Shuffle)] {
            let dir = work.path().join(name);
            rerun(&Rerun {
                input: &input,
                out: &dir,
                settings: &config,
                ablation,
                model: if model["kind"].as_str() == Some("weights") {
                    ModelFiles::Weights { file: &source, config: model["config"].as_str().unwrap_or("vggt-1b") }
                } else {
                    ModelFiles::Directory(&source)
                },
                lora: model["lora"].as_str().map(Path::new),
            })
            .with_context(|| format!("the {} baseline's reconstruct", ablation.name()))?;
            let mut m = evaluate_output(&dir, sim, options, Some(&model_times))?;
            m.remove("temporal");
            out.insert(name.into(), Value::Object(m));
        }
    }
    if pairs.is_empty() {
        return Ok(Value::Object(out));
    }
    // (c) the per-pixel prior: the model's training set's, else the recording's other frames'.
    let (gw, gh) = (sim.camera.width as usize, sim.camera.height as usize);
    let gts: Vec<&[f32]> = pairs.iter().map(|(_, g)| g.depth.as_slice()).collect();
    let model_prior = model
        .and_then(|m| m["source"].as_str())
        .map(|s| Path::new(s).join(DEPTH_PRIOR_FILE))
        .filter(|p| p.is_file())
        .map(|p| DepthPrior::read(&p).map(|prior| (prior, p)))
        .transpose()?;
    let (preds, source): (Vec<Vec<f32>>, String) = match &model_prior {
        Some((prior, path)) => (vec![prior.predict(gw, gh); pairs.len()], format!("the training set's ({})", path.display())),
        None => {
            // Frames within 0.5 s of the one predicted are near-copies of it: leave them out
            // too, unless that leaves nothing.
            let times: Vec<i64> = pairs.iter().map(|(_, g)| g.t_us).collect();
            let priors: Vec<Vec<f32>> = (0..pairs.len())
                .map(|i| {
                    let far = |j: usize| (times[j] - times[i]).abs() > 500_000;
                    let any_far = (0..pairs.len()).any(far);
                    let mut p = DepthPrior::new(gw, gh);
                    for (j, g) in gts.iter().enumerate() {
                        if j != i && (far(j) || !any_far) {
                            p.add(g, gw, gh);
                        }
                    }
                    p.predict(gw, gh)
                })
                .collect();
            (priors, "the mean of the recording's other frames more than 0.5 s away (the model has no depth_prior.npy)".into())
        }
    };
    let mut prior = serde_json::Map::new();
    prior.insert("source".into(), json!(source));
    if let Some(d) = depth_section(&gts, &preds, options) {
        prior.insert("depth".into(), d);
    }
    out.insert("depth_prior".into(), Value::Object(prior));
    // (d), (e): cameras that never move; constant velocity from the first two GT poses.
    let gt: Vec<_> = pairs.iter().map(|(_, g)| g.world_from_cam()).collect();
    out.insert("static_cameras".into(), json!({ "trajectory": { "ate": static_camera_ate(&gt) } }));
    out.insert("constant_velocity".into(), json!({ "trajectory": { "ate": constant_velocity_ate(&gt) } }));
    Ok(Value::Object(out))
}
