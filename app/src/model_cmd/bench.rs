//! `evrecon model bench`: the network's forward pass timed, with bf16 measured against f32.

use candle_core::Tensor;
use evrecon_model::{Checkpoint, Vggt};

use super::read_config;
use crate::cli::ModelBenchArgs;
use crate::user_error;

/// `evrecon model bench`: the forward pass of an architecture with random weights, timed on
/// the chosen device after one warm-up (the best of `--repeat`; GPU work is synchronised
/// before the clock stops).
pub(super) fn bench(args: ModelBenchArgs, quiet: bool) -> anyhow::Result<()> {
    let device = args.device.open()?;
    let architecture = args.architecture()?;
    let config = read_config(&architecture)?;
    let (h, w) = (args.size[0], args.size[1]);
    let patch = config.patch_size;
    if args.frames == 0 || h == 0 || w == 0 || h % patch != 0 || w % patch != 0 {
        return Err(user_error(format!("--frames {} --size {h} {w}: need at least one frame and sizes that are positive multiples of {patch}", args.frames)));
    }
    if args.repeat == 0 {
        return Err(user_error("--repeat 0: time at least one pass"));
    }
    let t = std::time::Instant::now();
    let mut model = Vggt::new(config, &Checkpoint::random(0.02), &device)?;
    let build_s = t.elapsed().as_secs_f64();
    let precision = args.dtype.resolve(args.device)?;
    let images = Tensor::rand(0f32, 1.0, (args.frames, 3, h, w), &device)?;
    // The f32 reference first: after set_precision(bf16) the model keeps bf16 weights only.
    let against_f32 = args.against_f32 && precision != evrecon_model::Precision::F32;
    let exact = if against_f32 { Some(model.forward(&images, false)?) } else { None };
    let t = std::time::Instant::now();
    model.set_precision(precision)?;
    let pack_s = t.elapsed().as_secs_f64();
    let mut times = Vec::with_capacity(args.repeat + 1);
    let mut stages = Vec::with_capacity(args.repeat + 1);
    for _ in 0..=args.repeat {
        let t = std::time::Instant::now();
        let p = model.forward(&images, false)?;
        device.synchronize()?;
        times.push(t.elapsed().as_secs_f64());
        stages.push(p.timings);
    }
    let (best_run, best) = times.iter().copied().enumerate().skip(1).fold((0, f64::INFINITY), |b, t| if t.1 < b.1 { t } else { b });
    // bf16 beside f32 on the same weights and input: relative L2 of what the heads return.
    let against_f32 = if let Some(exact) = exact {
        let low = model.forward(&images, false)?;
        let rel = |a: &Tensor, b: &Tensor| -> anyhow::Result<f64> {
            let diff = (a - b)?.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            let norm = b.sqr()?.sum_all()?.to_scalar::<f32>()? as f64;
            Ok((diff / norm).sqrt())
        };
        Some(serde_json::json!({
            "depth": rel(&low.depth, &exact.depth)?,
            "world_points": rel(&low.world_points, &exact.world_points)?,
            "pose_enc": rel(low.pose_enc(), exact.pose_enc())?,
        }))
    } else {
        None
    };
    let result = serde_json::json!({
        "config": architecture, "device": args.device.to_string(), "precision": precision,
        "blas": evrecon_model::blas::active().map(|b| b.name()), "frames": args.frames, "size": [h, w],
        "build_s": build_s, "pack_s": pack_s, "warm_up_s": times[0], "best_s": best, "runs_s": &times[1..],
        "best_stages_s": stages[best_run], "relative_l2_vs_f32": against_f32,
    });
    if let Some(path) = &args.json {
        evrecon_core::tensor_file::write_atomic(path, serde_json::to_string(&result)?.as_bytes())?;
    }
    if !quiet {
        println!("{}", serde_json::to_string_pretty(&result)?);
    }
    Ok(())
}
