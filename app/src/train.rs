//! `evrecon train-teacher` and `evrecon distill`: the flags checked, the step loop with
//! progress, `losses.csv` / `losses.png`, resumable checkpoints, the trained model and the
//! printed held-out report; data loading, the evaluation and the baselines are the library's
//! (`evrecon::training`).

use std::io::Write;
use std::path::Path;

use anyhow::Context;
use candle_core::{DType, Tensor, Var};
use evrecon_model::train::optim::AdamWConfig;
use evrecon_model::train::{self, DistillLossConfig, LoraTrainer, Task, TeacherLossConfig, TrainOptions, TrainableModel, Trainer};
use evrecon_model::{Vggt, VggtConfig, WEIGHTS_FILE};
use evrecon_recon::baselines::{DEPTH_PRIOR_FILE, DepthPrior};

use crate::cli::{DistillArgs, TrainRunArgs, TrainTeacherArgs};
use crate::{plot, progress, user_error};
use evrecon::training::{Ablation, EvalSummary, Input, baseline_summary, evaluate, evaluate_on, load_recordings, training_prior, write_model_dir};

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
    Ok(evrecon_core::tensor_file::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())?)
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
    let data = load_recordings(&run.data, &config, run.window_ms, run.repr)?;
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
        p.write(&run.out.join("model").join(DEPTH_PRIOR_FILE))?;
    }
    let mut summary = serde_json::json!({
        "command": "train-teacher", "parameters": params, "steps": run.steps, "frames": run.frames, "seconds_this_session": seconds,
        "options": options(run), "loss": loss, "data": data.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>(),
        "plot_colours": plot_legend(&run.out.join("losses.csv")),
    });
    if !run.eval.is_empty() {
        let held = load_recordings(&run.eval, &config, run.window_ms, run.repr)?;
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
    let held = load_recordings(&run.eval, config, run.window_ms, run.repr)?;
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
    let data = load_recordings(&run.data, &config, run.window_ms, run.repr)?;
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
            Some(p) => Ok(p.write(&dir.join(DEPTH_PRIOR_FILE))?),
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
