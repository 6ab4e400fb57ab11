//! `evrecon distill`: an event student from a frozen teacher, EventVGGT's losses (CMFM, STFD,
//! TCD) and the supervised ones, LoRA or full fine-tuning.

use std::path::Path;

use anyhow::Context;
use candle_core::{DType, Tensor, Var};
use evrecon::training::run::plot_legend;
use evrecon::training::{Ablation, Input, baseline_summary, evaluate, evaluate_on, load_recordings, training_prior, write_model_dir};
use evrecon_model::train::{DistillLossConfig, LoraTrainer, Task, TrainableModel, Trainer};
use evrecon_model::{Vggt, VggtConfig, WEIGHTS_FILE};
use evrecon_recon::baselines::{DEPTH_PRIOR_FILE, DepthPrior};

use super::{check_geometry, options, prepare_out, print_baselines, print_eval, run_loop, write_json};
use crate::cli::{DistillArgs, TrainRunArgs};
use crate::user_error;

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
        translation_magnitude: run.translation_magnitude,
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
    let precision = run.dtype.resolve(run.device)?;
    // The teacher only infers: its products in `precision` at inference.
    let mut teacher = Vggt::load_dir(&args.teacher, &device)?;
    teacher.set_precision(precision)?;
    let mut config = teacher.config.clone();
    if args.camera_patch_pool > 0 {
        if !args.full {
            return Err(user_error("--camera-patch-pool: the pooling is new weights, which LoRA does not train; give --full too"));
        }
        config.camera_head.patch_pool_heads = args.camera_patch_pool;
        config.validate().map_err(|e| user_error(format!("--camera-patch-pool {}: {e}", args.camera_patch_pool)))?;
    }
    if args.frame_time_embed > 0 {
        if !args.full {
            return Err(user_error("--frame-time-embed: the embedding is new weights, which LoRA does not train; give --full too"));
        }
        if args.frame_time_embed < run.frames {
            return Err(user_error(format!("--frame-time-embed {} is shorter than the training sequences (--frames {})", args.frame_time_embed, run.frames)));
        }
        config.aggregator.frame_time_embed = args.frame_time_embed;
        config.validate().map_err(|e| user_error(format!("--frame-time-embed {}: {e}", args.frame_time_embed)))?;
    }
    let data = load_recordings(&run.data, &config, run.window_ms, run.repr)?;
    let weights_path = args.teacher.join(WEIGHTS_FILE);
    // The student: a trainable copy of the teacher (full) or the teacher plus LoRA variables.
    let (student_full, student_lora) = if args.full {
        let base = candle_core::safetensors::load(&weights_path, &device).with_context(|| format!("reading {}", weights_path.display()))?;
        let mut student = TrainableModel::from_weights(&config, &base, run.seed, DType::F32, &device)?;
        student.model.set_training_precision(precision);
        (Some(student), None)
    } else {
        let mut m = Vggt::load_dir(&args.teacher, &device)?;
        let lora = LoraTrainer::attach(&mut m, args.rank, args.alpha, run.seed)?;
        m.set_training_precision(precision);
        (None, Some((m, lora)))
    };
    let (student, vars): (&Vggt, Vec<(String, Var)>) = match (&student_full, &student_lora) {
        (Some(m), _) => (&m.model, m.named_vars()),
        (None, Some((m, lora))) => (m, lora.vars.clone()),
        _ => unreachable!("one student kind"),
    };
    let params: usize = vars.iter().map(|(_, v)| v.elem_count()).sum();
    let mut trainer = Trainer::new(student, vars.clone(), Task::Distill { teacher: &teacher, loss }, &data, options(run))?;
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
            lora.save(&dir, dtype)?;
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
        "trainable_parameters": params, "steps": run.steps, "frames": run.frames, "seconds_this_session": seconds, "precision": precision, "options": options(run), "loss": loss,
        "data": data.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>(), "plot_colours": plot_legend(&run.out.join("losses.csv")),
    });
    if !run.eval.is_empty() {
        summary["eval"] = held_out(student, &teacher, &config, run, prior.as_ref())?;
    }
    write_json(&run.out.join("train.json"), &summary)
}
