//! `evrecon model run | preprocess | info | bench`: the network on its own.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use evrecon_model::geometry::encoding_to_matrices;
use evrecon_model::preprocess::{Mode, load_and_preprocess};
use evrecon_model::{Checkpoint, LoraAdapter, LoraMode, Vggt, VggtConfig};

use crate::cli::{ModelBenchArgs, ModelCommand, ModelPreprocessArgs, ModelRunArgs, ModelSourceArgs};
use crate::user_error;

/// Entry point of `evrecon model`.
pub fn model(cmd: ModelCommand, quiet: bool) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Run(args) => run(args, quiet),
        ModelCommand::Preprocess(args) => preprocess(args, quiet),
        ModelCommand::Info(args) => info(args),
        ModelCommand::Bench(args) => bench(args, quiet),
    }
}

/// Loads the network the flags describe.
pub fn load_model(src: &ModelSourceArgs, device: &Device) -> anyhow::Result<Vggt> {
    if let Some(dir) = &src.model {
        if src.lora.is_some() {
            let config = dir.join(evrecon_model::CONFIG_FILE).display().to_string();
            return load_from_parts(&config, &dir.join(evrecon_model::WEIGHTS_FILE), src.lora.as_deref(), device);
        }
        return Ok(Vggt::load_dir(dir, device)?);
    }
    let weights = src.weights.as_ref().expect("clap requires --model or --weights");
    load_from_parts(&src.architecture()?, weights, src.lora.as_deref(), device)
}

/// A network config: a preset name (`vggt-1b`, `evrecon-small`, `evrecon-tiny`) or a config.json.
pub fn read_config(spec: &str) -> anyhow::Result<VggtConfig> {
    if let Some(c) = VggtConfig::preset(spec) {
        return Ok(c);
    }
    let text = std::fs::read_to_string(spec).map_err(|e| user_error(format!("{spec}: {e} (give a config.json or a preset: vggt-1b, evrecon-small)")))?;
    serde_json::from_str(&text).map_err(|e| user_error(format!("{spec}: not a VGGT config: {e}")))
}

fn load_from_parts(config: &str, weights: &Path, lora: Option<&Path>, device: &Device) -> anyhow::Result<Vggt> {
    let cfg = read_config(config)?;
    let mut ckpt = Checkpoint::open(weights)?;
    if let Some(l) = lora {
        ckpt = ckpt.with_lora(LoraAdapter::load(l, device)?, LoraMode::Merge);
    }
    Ok(Vggt::new(cfg, &ckpt, device)?)
}

/// Writes tensors to `path` through a temporary name.
pub fn save_tensors(tensors: &HashMap<String, Tensor>, path: &Path) -> anyhow::Result<()> {
    evrecon_model::weights::write_safetensors_atomic(path, tensors).map_err(anyhow::Error::msg)
}

fn run(args: ModelRunArgs, quiet: bool) -> anyhow::Result<()> {
    let device = args.device.open()?;
    let inputs = candle_core::safetensors::load(&args.input, &device)
        .map_err(|e| user_error(format!("{}: not a readable safetensors file: {e}", args.input.display())))?;
    let images = inputs.get(&args.key).ok_or_else(|| {
        let mut names: Vec<_> = inputs.keys().cloned().collect();
        names.sort();
        user_error(format!("{}: no tensor {:?}; it has {names:?} (use --key)", args.input.display(), args.key))
    })?;
    let mut model = load_model(&args.source, &device)?;
    model.set_precision(args.dtype.resolve(args.device)?)?;
    let start = std::time::Instant::now();
    let p = model.forward(images, false)?;
    let (h, w) = (p.depth.dim(2)?, p.depth.dim(3)?);
    let enc = p.pose_enc().squeeze(0)?.to_vec2::<f32>()?;
    let (mut ext, mut k) = (Vec::new(), Vec::new());
    for e in &enc {
        let (x, kk) = encoding_to_matrices(&e[..9].try_into().expect("9 values"), h, w);
        ext.extend(x.iter().flatten().copied());
        k.extend(kk.iter().flatten().copied());
    }
    let s = enc.len();
    let mut out = HashMap::new();
    out.insert("pose_enc".to_string(), p.pose_enc().clone());
    out.insert("depth".to_string(), p.depth.clone());
    out.insert("depth_conf".to_string(), p.depth_conf.clone());
    out.insert("world_points".to_string(), p.world_points.clone());
    out.insert("world_points_conf".to_string(), p.world_points_conf.clone());
    out.insert("extrinsic".to_string(), Tensor::from_vec(ext, (1, s, 3, 4), &device)?);
    out.insert("intrinsic".to_string(), Tensor::from_vec(k, (1, s, 3, 3), &device)?);
    save_tensors(&out, &args.out)?;
    if !quiet {
        println!("{s} frames of {w}x{h} in {:.2} s -> {}", start.elapsed().as_secs_f64(), args.out.display());
    }
    Ok(())
}

fn preprocess(args: ModelPreprocessArgs, quiet: bool) -> anyhow::Result<()> {
    let mode = match args.mode.as_str() {
        "crop" => Mode::Crop,
        "pad" => Mode::Pad,
        m => return Err(user_error(format!("--mode {m:?}: use crop or pad"))),
    };
    let images = load_and_preprocess(&args.images, mode, &Device::Cpu).map_err(user_error)?;
    let dims = images.dims().to_vec();
    save_tensors(&HashMap::from([("images".to_string(), images)]), &args.out)?;
    if !quiet {
        println!("images {dims:?} -> {}", args.out.display());
    }
    Ok(())
}

fn info(args: ModelSourceArgs) -> anyhow::Result<()> {
    let device = Device::Cpu;
    let weights = match (&args.model, &args.weights) {
        (Some(dir), _) => dir.join(evrecon_model::WEIGHTS_FILE),
        (None, Some(w)) => w.clone(),
        _ => unreachable!("clap requires --model or --weights"),
    };
    let model = load_model(&args, &device)?;
    let ckpt = Checkpoint::open(&weights)?;
    let (tensors, params) = ckpt.size();
    println!("{}", serde_json::to_string_pretty(&model.config)?);
    println!("weights     {}", weights.display());
    println!("tensors     {tensors}");
    println!("parameters  {params}");
    println!("stored as   {:?}; runs in f32 on {:?}", ckpt.stored_dtype(), device);
    println!("track head  not included (needs query points; not used for reconstruction)");
    Ok(())
}

/// `evrecon model bench`: the forward pass of an architecture with random weights, timed on
/// the chosen device after one warm-up (the best of `--repeat`; GPU work is synchronised
/// before the clock stops).
fn bench(args: ModelBenchArgs, quiet: bool) -> anyhow::Result<()> {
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
        "config": architecture, "device": args.device.to_string(), "precision": precision, "frames": args.frames, "size": [h, w],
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
