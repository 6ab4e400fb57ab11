//! `evrecon train-teacher` and `evrecon distill`: the flags checked, the step loop's progress
//! bar, the trained model written and the held-out report printed. Data loading, the step loop
//! with its log and checkpoints, the evaluation and the baselines are the library's
//! (`evrecon::training`).

mod distill;
mod teacher;

use std::path::Path;

use anyhow::Context;
use candle_core::Var;
use evrecon::training::EvalSummary;
use evrecon::training::run::{RunEnd, RunPlan, run_steps};
use evrecon_model::train::optim::AdamWConfig;
use evrecon_model::train::{self, TrainOptions, Trainer};

use crate::cli::TrainRunArgs;
use crate::user_error;

pub use distill::distill;
pub use teacher::train_teacher;

/// The trainer's options from the flags every training command shares.
pub(crate) fn options(run: &TrainRunArgs) -> TrainOptions {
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
pub(crate) fn check_geometry(run: &TrainRunArgs) -> anyhow::Result<f64> {
    let geometry = crate::cli::renamed(&run.geometry_weight, &run.geometry_renamed, "--geometry-weight", "--geometry")?.unwrap_or(0.0);
    for (name, v) in
        [("--geometry-weight", geometry), ("--relative-translation", run.relative_translation), ("--translation-magnitude", run.translation_magnitude)]
    {
        if !(v >= 0.0 && v.is_finite()) {
            return Err(user_error(format!("{name} {v}: must be a number >= 0")));
        }
    }
    if run.translation_magnitude != 0.0 && geometry == 0.0 {
        return Err(user_error("--translation-magnitude: the term is one of the camera-geometry losses; give --geometry-weight W too"));
    }
    Ok(geometry)
}

/// Checks `--out` against `--resume` and `--threads`, creates the run folder and sizes the
/// thread pool.
pub(crate) fn prepare_out(run: &TrainRunArgs) -> anyhow::Result<()> {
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

/// Runs the steps of `run` with a progress bar; returns the seconds spent, or `None` when
/// `--stop-after` ended the session before the last step (said on stderr).
pub(crate) fn run_loop(trainer: &mut Trainer, vars: &[(String, Var)], run: &TrainRunArgs, what: &str, quiet: bool) -> anyhow::Result<Option<f64>> {
    let plan =
        RunPlan { out: &run.out, steps: run.steps, stop_after: run.stop_after, checkpoint_every: run.checkpoint_every, resume: run.resume, seed: run.seed };
    match run_steps(trainer, vars, &plan, &crate::progress::Bars { quiet }, what)? {
        RunEnd::Finished { seconds } => Ok(Some(seconds)),
        RunEnd::Stopped { step } => {
            if !quiet {
                eprintln!("stopped after step {step} of {}; continue with --resume", run.steps);
            }
            Ok(None)
        }
    }
}

/// One line of the held-out report.
pub(crate) fn print_eval(name: &str, e: &EvalSummary) {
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

/// The trivial baselines' line of the held-out report.
pub(crate) fn print_baselines(b: &serde_json::Value) {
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

/// Writes `train.json` (atomically).
pub(crate) fn write_json(path: &Path, value: &serde_json::Value) -> anyhow::Result<()> {
    Ok(evrecon_core::tensor_file::write_atomic(path, serde_json::to_string_pretty(value)?.as_bytes())?)
}
