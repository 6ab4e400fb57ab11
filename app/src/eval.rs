//! `evrecon eval`: a `reconstruct` output against a simulator folder's ground truth, printed
//! as a table or JSON; the metrics and baselines are the library's (`evrecon::evaluation`).

use anyhow::Context;
use evrecon::evaluation::{EvalOptions, ModelFiles, Rerun, baselines, evaluate_output};
use evrecon_core::sim_folder::SimFolder;
use serde_json::Value;

use crate::cli::EvalArgs;
use crate::user_error;

/// Entry point of `evrecon eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let options = EvalOptions { max_depth: args.max_depth, align: args.align, tau: args.tau };
    options.validate()?;
    if !SimFolder::is_sim_folder(&args.gt) {
        return Err(user_error(format!("{}: not a simulator folder (frames.txt, poses.txt, intrinsics.toml)", args.gt.display())));
    }
    let sim = SimFolder::open(&args.gt)?;
    let mut out = evaluate_output(&args.pred, &sim, &options, None)?;
    if args.baselines {
        out.insert("baselines".into(), baselines(&args.pred, &sim, &options, &mut reconstruct_again)?);
    }
    let value = Value::Object(out);
    if args.json {
        println!("{value}");
    } else {
        print_table(&value);
    }
    Ok(())
}

/// A baseline's reconstruct, run as a child of this binary so that it is exactly what a user
/// gets from the same flags.
fn reconstruct_again(run: &Rerun) -> anyhow::Result<()> {
    let exe = std::env::current_exe()?;
    let mut cmd = std::process::Command::new(&exe);
    cmd.arg("reconstruct").arg(run.input).arg("--out").arg(run.out).arg("--config").arg(run.settings);
    cmd.args(["--input-ablation", run.ablation.name(), "--no-rrd", "--no-mesh", "--quiet"]);
    match run.model {
        ModelFiles::Weights { file, config } => cmd.arg("--weights").arg(file).arg("--model-config").arg(config),
        ModelFiles::Directory(dir) => cmd.arg("--model").arg(dir),
    };
    if let Some(l) = run.lora {
        cmd.arg("--lora").arg(l);
    }
    let status = cmd.status().with_context(|| format!("running {}", exe.display()))?;
    if !status.success() {
        anyhow::bail!("failed ({status})");
    }
    Ok(())
}

fn print_table(v: &Value) {
    println!("frames matched: {} of {}", v["frames_matched"], v["frames_predicted"]);
    for section in ["depth", "trajectory", "geometry", "temporal"] {
        let Some(obj) = v.get(section).and_then(|s| s.as_object()) else {
            println!("{section:<11} (no ground truth)");
            continue;
        };
        println!("{section}");
        for (k, val) in obj {
            match val.as_f64() {
                Some(x) => println!("  {k:<18} {x:.6}"),
                None => println!("  {k:<18} {val}"),
            }
        }
    }
    // The depth and the trajectory are aligned to the ground truth with their own scales; a
    // model whose cameras move as far as its depth says they should gets a ratio near 1.
    if let (Some(d), Some(t)) = (v["depth"]["scale"].as_f64(), v["trajectory"]["scale"].as_f64()) {
        println!("scales to the ground truth: depth {d:.4}, trajectory {t:.4} (ratio {:.3})", t / d);
    }
    if let Some(b) = v.get("baselines") {
        println!("beside the baselines (same frames)");
        println!("  {:<22} {:>9} {:>9} {:>9}", "", "absrel", "delta1", "ATE");
        let row = |name: &str, x: &Value| {
            let f = |s: &str, k: &str| x.get(s).and_then(|d| d.get(k)).and_then(|d| d.as_f64()).map_or("-".to_string(), |d| format!("{d:.4}"));
            println!("  {name:<22} {:>9} {:>9} {:>9}", f("depth", "absrel"), f("depth", "delta1"), f("trajectory", "ate"));
        };
        row("model", v);
        for (key, name) in [
            ("zero_input", "(a) all-zero input"),
            ("shuffled_input", "(b) shuffled events"),
            ("depth_prior", "(c) per-pixel prior"),
            ("static_cameras", "(d) static cameras"),
            ("constant_velocity", "(e) constant velocity"),
        ] {
            if let Some(x) = b.get(key) {
                row(name, x);
            }
        }
        if let Some(s) = b.get("depth_prior").and_then(|p| p.get("source")).and_then(|s| s.as_str()) {
            println!("  prior: {s}");
        }
    }
}
