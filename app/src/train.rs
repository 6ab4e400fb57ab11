//! `evrecon train-teacher` and `evrecon distill`: data loading, the step loop with progress,
//! `losses.csv` / `losses.png`, resumable checkpoints, the trained model, and the held-out
//! evaluation (depth metrics after per-sequence median scaling, ATE) in `eval.json`.

use std::io::Write;
use std::path::{Path, PathBuf};

use anyhow::Context;
use candle_core::{DType, Tensor, Var};
use evrecon_core::sim_folder::SimFolder;
use evrecon_model::geometry::PredictedCamera;
use evrecon_model::train::data::TrainingRecording;
use evrecon_model::train::optim::AdamWConfig;
use evrecon_model::train::{self, DistillLossConfig, LoraTrainer, Task, TeacherLossConfig, TrainOptions, TrainableModel, Trainer};
use evrecon_model::{CONFIG_FILE, Vggt, VggtConfig, WEIGHTS_FILE};
use evrecon_recon::baselines::{DEPTH_PRIOR_FILE, DepthPrior, constant_velocity_ate, static_camera_ate};
use evrecon_recon::metrics::{DepthMetrics, DepthProtocol, ScaleAlign, depth_metrics, mean_metrics, scale_factors, trajectory_metrics};

use crate::cli::{DistillArgs, TrainRunArgs, TrainTeacherArgs};
use crate::{plot, progress, user_error};

/// Simulator folders named by `paths`: each path itself, or its sub-folders that are ones.
fn sim_folders(paths: &[PathBuf]) -> anyhow::Result<Vec<PathBuf>> {
    let mut out = Vec::new();
    for p in paths {
        if SimFolder::is_sim_folder(p) {
            out.push(p.clone());
            continue;
        }
        let entries = std::fs::read_dir(p).map_err(|e| user_error(format!("{}: {e}", p.display())))?;
        // Hidden entries are skipped: `.NAME.partial-PID` is a simulation still being written.
        let mut found: Vec<PathBuf> = entries
            .filter_map(|e| e.ok())
            .filter(|e| !e.file_name().to_string_lossy().starts_with('.'))
            .map(|e| e.path())
            .filter(|d| SimFolder::is_sim_folder(d))
            .collect();
        if found.is_empty() {
            return Err(user_error(format!("{}: neither a simulator folder nor a folder of them (make some with `evrecon simulate --fps 20`)", p.display())));
        }
        found.sort();
        out.extend(found);
    }
    Ok(out)
}

fn load_recordings(paths: &[PathBuf], config: &VggtConfig, run: &TrainRunArgs) -> anyhow::Result<Vec<TrainingRecording>> {
    let repr = run.repr;
    if repr.channels() != 3 {
        return Err(user_error(format!("--repr {}: use a 3-channel representation (tencode, tencode-raw)", repr.name())));
    }
    let window_us = (run.window_ms * 1000.0).round() as i64;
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

fn options(run: &TrainRunArgs) -> TrainOptions {
    TrainOptions {
        steps: run.steps,
        frames: run.frames,
        stride: run.stride,
        optimizer: AdamWConfig { lr: run.lr, weight_decay: run.weight_decay, clip_norm: run.clip, ..Default::default() },
        warmup: run.warmup,
        seed: run.seed,
        mirror: run.mirror,
        flip_vertical: run.flip_vertical,
        swap_polarity: run.swap_polarity,
    }
}

/// Checks the loss weights every training command shares; returns the camera-geometry weight.
fn check_geometry(run: &TrainRunArgs) -> anyhow::Result<f64> {
    let geometry = crate::cli::renamed(&run.geometry_weight, &run.geometry_renamed, "--geometry-weight", "--geometry")?.unwrap_or(0.0);
    for (name, v) in [("--geometry-weight", geometry), ("--relative-translation", run.relative_translation)] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(user_error(format!("{name} {v}: must be a number >= 0")));
        }
    }
    Ok(geometry)
}

fn prepare_out(run: &TrainRunArgs) -> anyhow::Result<()> {
    let ckpt = run.out.join("checkpoint").join(train::CHECKPOINT_STATE);
    if ckpt.exists() && !run.resume {
        return Err(user_error(format!("{} holds a training run; pass --resume to continue it or choose another --out", run.out.display())));
    }
    if run.resume && !ckpt.exists() {
        return Err(user_error(format!("--resume: {} has no checkpoint", run.out.display())));
    }
    std::fs::create_dir_all(&run.out).with_context(|| format!("creating {}", run.out.display()))?;
    if run.threads > evrecon::pipeline::MAX_THREADS {
        return Err(user_error(format!("--threads {}: at most {} (0: all cores)", run.threads, evrecon::pipeline::MAX_THREADS)));
    }
    if run.threads > 0 {
        let _ = rayon::ThreadPoolBuilder::new().num_threads(run.threads).build_global();
    }
    Ok(())
}

/// Runs the steps with progress, CSV log, plot and checkpoints; returns the seconds spent, or
/// `None` when `--stop-after` ended the session before the last step.
fn run_loop(trainer: &mut Trainer, vars: &[(String, Var)], run: &TrainRunArgs, what: &str, quiet: bool) -> anyhow::Result<Option<f64>> {
    let ckpt_dir = run.out.join("checkpoint");
    let csv_path = run.out.join("losses.csv");
    if run.resume {
        let step = train::load_checkpoint(&ckpt_dir, vars, &mut trainer.opt).map_err(user_error)?;
        tracing::info!("resuming {} at step {step}", run.out.display());
        // Drop log lines past the checkpoint (written before an interruption).
        if let Ok(text) = std::fs::read_to_string(&csv_path) {
            let kept: Vec<&str> = text.lines().filter(|l| l.split(',').next().and_then(|s| s.parse::<usize>().ok()).is_none_or(|s| s <= step)).collect();
            std::fs::write(&csv_path, kept.join("\n") + "\n")?;
        }
    }
    let bar = progress::stage(quiet, what, run.steps as u64);
    bar.set_position(trainer.opt.step as u64);
    let mut csv: Option<std::fs::File> = None;
    let clock = std::time::Instant::now();
    let save = |trainer: &Trainer| -> anyhow::Result<()> {
        train::save_checkpoint(&ckpt_dir, vars, &trainer.opt, serde_json::json!({"steps": run.steps, "seed": run.seed})).map_err(anyhow::Error::msg)?;
        write_plot(&csv_path, &run.out.join("losses.png"))
    };
    let last = run.stop_after.unwrap_or(run.steps).min(run.steps);
    while trainer.opt.step < last {
        let r = trainer.step()?;
        let csv = match &mut csv {
            Some(f) => f,
            None => {
                let fresh = !csv_path.exists() || std::fs::metadata(&csv_path)?.len() == 0;
                let mut f = std::fs::OpenOptions::new().create(true).append(true).open(&csv_path).with_context(|| format!("opening {}", csv_path.display()))?;
                if fresh {
                    let names: Vec<&str> = r.terms.iter().map(|(n, _)| *n).collect();
                    writeln!(f, "step,lr,total,{},grad_norm", names.join(","))?;
                }
                csv.insert(f)
            }
        };
        let terms: Vec<String> = r.terms.iter().map(|(_, v)| format!("{v:.6}")).collect();
        writeln!(csv, "{},{:.3e},{:.6},{},{:.4}", r.step, r.lr, r.total, terms.join(","), r.grad_norm)?;
        bar.set_position(r.step as u64);
        bar.set_message(format!("loss {:.4} ({})", r.total, r.terms.iter().map(|(n, v)| format!("{n} {v:.3}")).collect::<Vec<_>>().join(", ")));
        if r.step % run.checkpoint_every.max(1) == 0 || r.step == last {
            save(trainer)?;
        }
    }
    bar.finish_and_clear();
    if trainer.opt.step == last && last > 0 && !run.out.join("losses.png").exists() {
        write_plot(&csv_path, &run.out.join("losses.png"))?;
    }
    if trainer.opt.step < run.steps {
        if !quiet {
            eprintln!("stopped after step {} of {}; continue with --resume", trainer.opt.step, run.steps);
        }
        return Ok(None);
    }
    Ok(Some(clock.elapsed().as_secs_f64()))
}

fn write_plot(csv: &Path, png: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Ok(()) };
    let names: Vec<&str> = header.split(',').collect();
    // total and the loss terms (not step, lr, grad_norm).
    let cols: Vec<usize> = (2..names.len()).filter(|&i| names[i] != "grad_norm").collect();
    let mut series: Vec<(String, Vec<(f64, f64)>)> = cols.iter().map(|&i| (names[i].to_string(), Vec::new())).collect();
    for l in lines {
        let v: Vec<f64> = l.split(',').map(|x| x.parse().unwrap_or(f64::NAN)).collect();
        for (k, &i) in cols.iter().enumerate() {
            if let (Some(s), Some(y)) = (v.first(), v.get(i)) {
                series[k].1.push((*s, *y));
            }
        }
    }
    plot::write_loss_plot(png, &series)
}

/// Writes `config.json` + `weights.safetensors` (f16 with `half`) into `dir`.
fn write_model_dir(dir: &Path, config: &VggtConfig, weights: &std::collections::HashMap<String, Tensor>) -> anyhow::Result<()> {
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    evrecon_core::tensor_file::write_atomic(&dir.join(CONFIG_FILE), serde_json::to_string_pretty(config)?.as_bytes()).map_err(anyhow::Error::msg)?;
    evrecon_model::weights::write_safetensors_atomic(&dir.join(WEIGHTS_FILE), weights).map_err(anyhow::Error::msg)
}

/// Which input a model is evaluated on.
#[derive(Clone, Copy, PartialEq)]
enum Input {
    Rgb,
    Events,
}

/// Held-out metrics: depth at 10/20/30 m after per-sequence median scaling, ATE after Sim(3).
#[derive(serde::Serialize)]
struct EvalSummary {
    sequences: usize,
    abs_10: f64,
    abs_20: f64,
    abs_30: f64,
    delta1: f64,
    delta2: f64,
    delta3: f64,
    absrel: f64,
    ate: Option<f64>,
}

/// The training set's per-pixel prior (mean median-normalised depth), on the first
/// recording's grid.
fn training_prior(data: &[TrainingRecording]) -> Option<DepthPrior> {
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
enum Ablation {
    None,
    Zero,
    Shuffle,
}

/// The baselines on the held-out sequences the model is evaluated on: the training set's
/// per-pixel prior (sequence-median scaled like the model), static cameras and constant
/// velocity (mean ATE over sequences, as the model's).
fn baseline_summary(prior: Option<&DepthPrior>, recordings: &[TrainingRecording], frames: usize) -> serde_json::Value {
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

fn evaluate(model: &Vggt, recordings: &[TrainingRecording], frames: usize, input: Input) -> anyhow::Result<EvalSummary> {
    evaluate_on(model, recordings, frames, input, Ablation::None)
}

fn evaluate_on(model: &Vggt, recordings: &[TrainingRecording], frames: usize, input: Input, ablation: Ablation) -> anyhow::Result<EvalSummary> {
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

fn print_eval(name: &str, e: &EvalSummary) {
    println!(
        "{name:<22} seqs {:>3}  abs@10 {:.3}  abs@20 {:.3}  abs@30 {:.3}  d1 {:.3}  d2 {:.3}  d3 {:.3}  absrel {:.3}  ATE {}",
        e.sequences,
        e.abs_10,
        e.abs_20,
        e.abs_30,
        e.delta1,
        e.delta2,
        e.delta3,
        e.absrel,
        e.ate.map(|a| format!("{a:.4}")).unwrap_or("-".into())
    );
}

fn print_baselines(b: &serde_json::Value) {
    let f = |v: &serde_json::Value| v.as_f64().map_or("-".to_string(), |x| format!("{x:.3}"));
    println!(
        "{:<22} prior d1 {}  absrel {}   static-camera ATE {}   constant-velocity ATE {}",
        "baselines",
        f(&b["depth_prior"]["delta1"]),
        f(&b["depth_prior"]["absrel"]),
        f(&b["static_cameras_ate"]),
        f(&b["constant_velocity_ate"])
    );
}

fn write_json(path: &Path, value: &serde_json::Value) -> anyhow::Result<()> {
    evrecon_core::tensor_file::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes()).map_err(anyhow::Error::msg)
}

/// `evrecon train-teacher`.
pub fn train_teacher(args: TrainTeacherArgs, quiet: bool) -> anyhow::Result<()> {
    let run = &args.run;
    let config = match &args.init {
        Some(dir) => crate::model_cmd::read_config(&dir.join("config.json").display().to_string())?,
        None => crate::model_cmd::read_config(&args.model_config)?,
    };
    config.validate().map_err(|e| user_error(format!("{}: {e}", args.model_config)))?;
    if !(args.camera_delta > 0.0 && args.camera_delta.is_finite()) {
        return Err(user_error(format!("--camera-delta {}: must be a positive number", args.camera_delta)));
    }
    let geometry = check_geometry(run)?;
    let device = run.device.open()?;
    prepare_out(run)?;
    let data = load_recordings(&run.data, &config, run)?;
    let model = match &args.init {
        Some(dir) => {
            let path = dir.join(WEIGHTS_FILE);
            let weights = candle_core::safetensors::load(&path, &device).map_err(|e| user_error(format!("{}: {e}", path.display())))?;
            TrainableModel::from_weights(&config, &weights, run.seed, DType::F32, &device).map_err(|e| user_error(format!("{}: {e}", path.display())))?
        }
        None => TrainableModel::init(&config, run.seed, DType::F32, &device)?,
    };
    let vars = model.named_vars();
    let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let loss = TeacherLossConfig {
        camera: args.camera_weight,
        depth: args.depth_weight,
        points: args.point_weight,
        alpha: args.conf_alpha,
        camera_delta: args.camera_delta,
        geometry,
        relative_translation: run.relative_translation,
        ..Default::default()
    };
    let mut trainer = Trainer::new(&model.model, vars.clone(), Task::Teacher(loss), &data, options(run)).map_err(user_error)?;
    if !quiet {
        eprintln!("train-teacher: {} recordings, {} sequences of {} frames, {params} parameters", data.len(), trainer.sequences(), run.frames);
    }
    let Some(seconds) = run_loop(&mut trainer, &vars, run, "teacher", quiet)? else { return Ok(()) };
    let dtype = if run.half { DType::F16 } else { DType::F32 };
    write_model_dir(&run.out.join("model"), &config, &model.weights(dtype)?)?;
    let prior = training_prior(&data);
    if let Some(p) = &prior {
        p.write(&run.out.join("model").join(DEPTH_PRIOR_FILE)).map_err(anyhow::Error::msg)?;
    }
    let mut summary = serde_json::json!({
        "command": "train-teacher", "parameters": params, "steps": run.steps, "frames": run.frames, "seconds_this_session": seconds,
        "options": options(run), "loss": loss, "data": data.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>(),
        "plot_colours": plot_legend(&run.out.join("losses.csv")),
    });
    if !run.eval.is_empty() {
        let held = load_recordings(&run.eval, &config, run)?;
        let e = evaluate(&model.model, &held, run.frames, Input::Rgb)?;
        let zero = evaluate_on(&model.model, &held, run.frames, Input::Rgb, Ablation::Zero)?;
        let shuffled = evaluate_on(&model.model, &held, run.frames, Input::Rgb, Ablation::Shuffle)?;
        print_eval("teacher (RGB)", &e);
        print_eval("  on all-zero frames", &zero);
        print_eval("  on shuffled pixels", &shuffled);
        let base = baseline_summary(prior.as_ref(), &held, run.frames);
        print_baselines(&base);
        summary["eval"] = serde_json::json!({"teacher_rgb": e, "baselines": {"zero_input": zero, "shuffled_input": shuffled, "trivial": base},
            "folders": held.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>()});
    }
    write_json(&run.out.join("train.json"), &summary)
}

fn plot_legend(csv: &Path) -> serde_json::Value {
    let header = std::fs::read_to_string(csv).ok().and_then(|t| t.lines().next().map(str::to_string)).unwrap_or_default();
    let names: Vec<&str> = header.split(',').skip(2).filter(|n| *n != "grad_norm").collect();
    names
        .iter()
        .enumerate()
        .map(|(i, n)| (n.to_string(), serde_json::Value::from(plot::COLOUR_NAMES[i % plot::COLOUR_NAMES.len()])))
        .collect::<serde_json::Map<_, _>>()
        .into()
}

/// The distillation's loss weights from the flags, each checked.
fn distill_loss(args: &DistillArgs) -> anyhow::Result<DistillLossConfig> {
    let run = &args.run;
    let geometry = check_geometry(run)?;
    let loss = DistillLossConfig {
        mix_rate: args.mix_rate,
        cmfm: args.cmfm,
        stfd: args.stfd,
        tcd: args.tcd,
        alpha: args.conf_alpha,
        camera: args.camera,
        camera_delta: args.camera_delta,
        supervised: args.supervised,
        supervised_camera: args.supervised_camera,
        geometry,
        relative_translation: run.relative_translation,
    };
    if geometry != 0.0 && args.supervised == 0.0 {
        return Err(user_error("--geometry-weight: the camera-geometry losses are part of the supervised terms; give --supervised W too"));
    }
    if !loss.uses_teacher() && args.supervised == 0.0 {
        return Err(user_error("every loss weight is 0 (--cmfm, --stfd, --tcd, --camera, --supervised): nothing to train"));
    }
    if !(args.supervised_camera >= 0.0 && args.supervised_camera.is_finite()) {
        return Err(user_error(format!("--supervised-camera {}: must be a number >= 0", args.supervised_camera)));
    }
    if !(args.supervised >= 0.0 && args.supervised.is_finite()) {
        return Err(user_error(format!("--supervised {}: must be a number >= 0", args.supervised)));
    }
    if !(0.0..=1.0).contains(&args.mix_rate) {
        return Err(user_error(format!("--mix-rate {}: must be in [0, 1]", args.mix_rate)));
    }
    for (name, v) in [("--cmfm", args.cmfm), ("--stfd", args.stfd), ("--tcd", args.tcd), ("--camera", args.camera)] {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(user_error(format!("{name} {v}: must be a number >= 0")));
        }
    }
    Ok(loss)
}

/// The student on the held-out recordings (`--eval`) beside the teacher and the baselines,
/// printed and as train.json's `eval`.
fn held_out(student: &Vggt, teacher: &Vggt, config: &VggtConfig, run: &TrainRunArgs, prior: Option<&DepthPrior>) -> anyhow::Result<serde_json::Value> {
    let held = load_recordings(&run.eval, config, run)?;
    let s = evaluate(student, &held, run.frames, Input::Events)?;
    let t = evaluate(teacher, &held, run.frames, Input::Rgb)?;
    let te = evaluate(teacher, &held, run.frames, Input::Events)?;
    let zero = evaluate_on(student, &held, run.frames, Input::Events, Ablation::Zero)?;
    let shuffled = evaluate_on(student, &held, run.frames, Input::Events, Ablation::Shuffle)?;
    print_eval("student (events)", &s);
    print_eval("  on all-zero frames", &zero);
    print_eval("  on shuffled events", &shuffled);
    print_eval("teacher (RGB)", &t);
    print_eval("teacher on events", &te);
    let base = baseline_summary(prior, &held, run.frames);
    print_baselines(&base);
    Ok(serde_json::json!({"student_events": s, "teacher_rgb": t, "teacher_events": te,
        "baselines": {"zero_input": zero, "shuffled_input": shuffled, "trivial": base},
        "folders": held.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>()}))
}

/// `evrecon distill`.
pub fn distill(args: DistillArgs, quiet: bool) -> anyhow::Result<()> {
    let run = &args.run;
    let loss = distill_loss(&args)?;
    let device = run.device.open()?;
    prepare_out(run)?;
    let teacher = Vggt::load_dir(&args.teacher, &device)?;
    let mut config = teacher.config.clone();
    if args.camera_patch_pool > 0 {
        if !args.full {
            return Err(user_error("--camera-patch-pool: the pooling is new weights, which LoRA does not train; give --full too"));
        }
        config.camera_head.patch_pool_heads = args.camera_patch_pool;
        config.validate().map_err(|e| user_error(format!("--camera-patch-pool {}: {e}", args.camera_patch_pool)))?;
    }
    let data = load_recordings(&run.data, &config, run)?;
    let weights_path = args.teacher.join(WEIGHTS_FILE);
    // The student: a trainable copy of the teacher (full) or the teacher plus LoRA variables.
    let (student_full, student_lora) = if args.full {
        let base = candle_core::safetensors::load(&weights_path, &device).with_context(|| format!("reading {}", weights_path.display()))?;
        (Some(TrainableModel::from_weights(&config, &base, run.seed, DType::F32, &device)?), None)
    } else {
        let mut m = Vggt::load_dir(&args.teacher, &device)?;
        let lora = LoraTrainer::attach(&mut m, args.rank, args.alpha, run.seed)?;
        (None, Some((m, lora)))
    };
    let (student, vars): (&Vggt, Vec<(String, Var)>) = match (&student_full, &student_lora) {
        (Some(m), _) => (&m.model, m.named_vars()),
        (None, Some((m, lora))) => (m, lora.vars.clone()),
        _ => unreachable!("one student kind"),
    };
    let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let mut trainer = Trainer::new(student, vars.clone(), Task::Distill { teacher: &teacher, loss }, &data, options(run)).map_err(user_error)?;
    if !quiet {
        eprintln!(
            "distill: {} recordings, {} sequences of {} frames, {params} trainable parameters ({})",
            data.len(),
            trainer.sequences(),
            run.frames,
            if args.full { "full fine-tuning" } else { "LoRA" }
        );
    }
    let Some(seconds) = run_loop(&mut trainer, &vars, run, "distill", quiet)? else { return Ok(()) };
    let dtype = if run.half { DType::F16 } else { DType::F32 };
    let prior = training_prior(&data);
    let write_prior = |dir: &Path| -> anyhow::Result<()> {
        match &prior {
            Some(p) => p.write(&dir.join(DEPTH_PRIOR_FILE)).map_err(anyhow::Error::msg),
            None => Ok(()),
        }
    };
    match (&student_full, &student_lora) {
        (Some(m), _) => {
            write_model_dir(&run.out.join("model"), &config, &m.weights(dtype)?)?;
            write_prior(&run.out.join("model"))?;
        }
        (None, Some((_, lora))) => {
            let dir = run.out.join("adapter");
            std::fs::create_dir_all(&dir)?;
            lora.save(&dir, dtype).map_err(anyhow::Error::msg)?;
            if args.merged {
                let base = candle_core::safetensors::load(&weights_path, &device).with_context(|| format!("reading {}", weights_path.display()))?;
                let merged: std::collections::HashMap<String, Tensor> =
                    lora.merged(&base)?.into_iter().map(|(k, v)| Ok((k, v.to_dtype(dtype)?))).collect::<candle_core::Result<_>>()?;
                write_model_dir(&run.out.join("merged"), &config, &merged)?;
                write_prior(&run.out.join("merged"))?;
            }
        }
        _ => unreachable!("one student kind"),
    }
    let mut summary = serde_json::json!({
        "command": "distill", "teacher": args.teacher.display().to_string(), "full": args.full, "rank": args.rank, "alpha": args.alpha,
        "trainable_parameters": params, "steps": run.steps, "frames": run.frames, "seconds_this_session": seconds, "options": options(run), "loss": loss,
        "data": data.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>(), "plot_colours": plot_legend(&run.out.join("losses.csv")),
    });
    if !run.eval.is_empty() {
        summary["eval"] = held_out(student, &teacher, &config, run, prior.as_ref())?;
    }
    write_json(&run.out.join("train.json"), &summary)
}
