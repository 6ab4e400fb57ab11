//! The step loop of a training run: optimizer steps with progress, `losses.csv` (one line a
//! step), `losses.png`, and checkpoints that a later session resumes from (`--resume`), also
//! when a run is cut into sessions (`--stop-after`).

use std::io::Write;
use std::path::Path;

use anyhow::Context;
use candle_core::Var;
use evrecon_model::train::{self, Trainer};

use crate::pipeline::progress::Progress;

/// Where and how long a run trains.
#[derive(Clone, Debug)]
pub struct RunPlan<'a> {
    /// The run folder: `checkpoint/`, `losses.csv`, `losses.png`.
    pub out: &'a Path,
    /// Optimizer steps of the whole run (the schedule follows them).
    pub steps: usize,
    /// End this session after this step (a checkpoint is written); `None`: run to the end.
    pub stop_after: Option<usize>,
    /// Steps between checkpoints.
    pub checkpoint_every: usize,
    /// Continue from the run folder's checkpoint.
    pub resume: bool,
    /// The run's seed, kept in the checkpoint.
    pub seed: u64,
}

/// How a session of a run ended.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum RunEnd {
    /// The last step is done, after this many seconds of this session.
    Finished {
        /// Seconds this session trained.
        seconds: f64,
    },
    /// `stop_after` ended the session at this step; resume to go on.
    Stopped {
        /// The step of the checkpoint.
        step: usize,
    },
}

/// Runs the plan's steps with `trainer` on `vars`, one stage of `progress` named `name`.
pub fn run_steps(trainer: &mut Trainer, vars: &[(String, Var)], plan: &RunPlan, progress: &dyn Progress, name: &str) -> anyhow::Result<RunEnd> {
    let ckpt_dir = plan.out.join("checkpoint");
    let csv_path = plan.out.join("losses.csv");
    let png_path = plan.out.join("losses.png");
    if plan.resume {
        let step = train::load_checkpoint(&ckpt_dir, vars, &mut trainer.opt)?;
        tracing::info!("resuming {} at step {step}", plan.out.display());
        // Drop log lines past the checkpoint (written before an interruption).
        if let Ok(text) = std::fs::read_to_string(&csv_path) {
            let kept: Vec<&str> = text.lines().filter(|l| l.split(',').next().and_then(|s| s.parse::<usize>().ok()).is_none_or(|s| s <= step)).collect();
            std::fs::write(&csv_path, kept.join("\n") + "\n")?;
        }
    }
    let clock = std::time::Instant::now();
    let save = |trainer: &Trainer| -> anyhow::Result<()> {
        train::save_checkpoint(&ckpt_dir, vars, &trainer.opt, serde_json::json!({"steps": plan.steps, "seed": plan.seed}))?;
        write_plot(&csv_path, &png_path)
    };
    let last = plan.stop_after.unwrap_or(plan.steps).min(plan.steps);
    {
        let bar = progress.stage(name, Some(plan.steps as u64));
        bar.set_position(trainer.opt.step as u64);
        let mut csv: Option<std::fs::File> = None;
        while trainer.opt.step < last {
            let r = trainer.step()?;
            let csv = match &mut csv {
                Some(f) => f,
                None => {
                    let fresh = !csv_path.exists() || std::fs::metadata(&csv_path)?.len() == 0;
                    let mut f =
                        std::fs::OpenOptions::new().create(true).append(true).open(&csv_path).with_context(|| format!("opening {}", csv_path.display()))?;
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
            if r.step % plan.checkpoint_every.max(1) == 0 || r.step == last {
                save(trainer)?;
            }
        }
    }
    if trainer.opt.step == last && last > 0 && !png_path.exists() {
        write_plot(&csv_path, &png_path)?;
    }
    if trainer.opt.step < plan.steps {
        return Ok(RunEnd::Stopped { step: trainer.opt.step });
    }
    Ok(RunEnd::Finished { seconds: clock.elapsed().as_secs_f64() })
}

/// `losses.png` from `losses.csv`: the total and every loss term (not step, lr, grad_norm).
fn write_plot(csv: &Path, png: &Path) -> anyhow::Result<()> {
    let text = std::fs::read_to_string(csv).with_context(|| format!("reading {}", csv.display()))?;
    let mut lines = text.lines();
    let Some(header) = lines.next() else { return Ok(()) };
    let names: Vec<&str> = header.split(',').collect();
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
    super::plot::write_loss_plot(png, &series)
}

/// The plot's legend for `train.json`: each loss column of `csv` with its line colour.
pub fn plot_legend(csv: &Path) -> serde_json::Value {
    let header = std::fs::read_to_string(csv).ok().and_then(|t| t.lines().next().map(str::to_string)).unwrap_or_default();
    let names: Vec<&str> = header.split(',').skip(2).filter(|n| *n != "grad_norm").collect();
    let colours = super::plot::COLOUR_NAMES;
    names.iter().enumerate().map(|(i, n)| (n.to_string(), serde_json::Value::from(colours[i % colours.len()]))).collect::<serde_json::Map<_, _>>().into()
}
