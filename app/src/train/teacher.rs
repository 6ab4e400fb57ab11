//! `evrecon train-teacher`: the RGB teacher trained from scratch (or from `--init`) on
//! simulator folders with VGGT's losses.

use candle_core::DType;
use evrecon::training::run::plot_legend;
use evrecon::training::{Ablation, Input, baseline_summary, evaluate, evaluate_on, load_recordings, training_prior, write_model_dir};
use evrecon_model::WEIGHTS_FILE;
use evrecon_model::train::{Task, TeacherLossConfig, TrainableModel, Trainer};
use evrecon_recon::baselines::DEPTH_PRIOR_FILE;

use super::{check_geometry, options, prepare_out, print_baselines, print_eval, run_loop, write_json};
use crate::cli::TrainTeacherArgs;
use crate::user_error;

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
    let precision = run.dtype.resolve(run.device)?;
    let mut model = match &args.init {
        Some(dir) => {
            let path = dir.join(WEIGHTS_FILE);
            let weights = candle_core::safetensors::load(&path, &device).map_err(|e| user_error(format!("{}: {e}", path.display())))?;
            TrainableModel::from_weights(&config, &weights, run.seed, DType::F32, &device).map_err(|e| user_error(format!("{}: {e}", path.display())))?
        }
        None => TrainableModel::init(&config, run.seed, DType::F32, &device)?,
    };
    model.model.set_training_precision(precision);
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
        translation_magnitude: run.translation_magnitude,
        ..Default::default()
    };
    let mut trainer = Trainer::new(&model.model, vars.clone(), Task::Teacher(loss), &data, options(run))?;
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
        "precision": precision, "options": options(run), "loss": loss, "data": data.iter().map(|d| d.dir.display().to_string()).collect::<Vec<_>>(),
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
