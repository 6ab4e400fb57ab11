//! `evrecon model run | preprocess | info | bench`: the network on its own.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use evrecon_model::geometry::encoding_to_matrices;
use evrecon_model::preprocess::load_and_preprocess;
use evrecon_model::{Checkpoint, LoraAdapter, LoraMode, Vggt, VggtConfig};

mod bench;

use crate::cli::{ModelCommand, ModelPreprocessArgs, ModelRunArgs, ModelSourceArgs};
use crate::user_error;

/// Entry point of `evrecon model`.
pub fn model(cmd: ModelCommand, quiet: bool) -> anyhow::Result<()> {
    match cmd {
        ModelCommand::Run(args) => run(args, quiet),
        ModelCommand::Preprocess(args) => preprocess(args, quiet),
        ModelCommand::Info(args) => info(args),
        ModelCommand::Bench(args) => bench::bench(args, quiet),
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
    Ok(evrecon_model::weights::write_safetensors_atomic(path, tensors)?)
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
    let images = load_and_preprocess(&args.images, args.mode, &Device::Cpu)?;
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
