//! Issue 14's camera diagnostic: can the camera head fit one sequence's poses from its event
//! frames, with the camera term as the only loss? Prints the loss and the predicted against
//! the target translations as it goes.
//!
//! `cargo run --release -p evrecon-model --example camera_overfit -- MODEL_DIR SIM_FOLDER [STEPS] [LR] [head|all] [START] [POOL_HEADS] [HELD_OUT_FOLDER]`
//!
//! START `all` cycles through every 8-frame sequence of the folder (starts 2 apart); with a
//! held-out folder, the end prints the mean camera loss there beside a model that did not train.

use std::path::PathBuf;

use candle_core::{DType, Device};
use evrecon_core::repr::Representation;
use evrecon_core::sim_folder::SimFolder;
use evrecon_model::Vggt;
use evrecon_model::train::TrainableModel;
use evrecon_model::train::data::{SequenceBatch, TrainingRecording};
use evrecon_model::train::losses::camera_loss;
use evrecon_model::train::optim::{AdamW, AdamWConfig};

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    if args.len() < 2 {
        return Err("usage: camera_overfit MODEL_DIR SIM_FOLDER [STEPS] [LR] [head|all] [START|all] [POOL_HEADS] [HELD_OUT_FOLDER]".into());
    }
    let model_dir = PathBuf::from(&args[0]);
    let folder = PathBuf::from(&args[1]);
    let steps: usize = args.get(2).map_or(Ok(200), |s| s.parse())?;
    let lr: f64 = args.get(3).map_or(Ok(1e-3), |s| s.parse())?;
    let which = args.get(4).map_or("head", String::as_str).to_string();
    let start_arg = args.get(5).cloned().unwrap_or_else(|| "0".into());
    let pool: usize = args.get(6).map_or(Ok(0), |s| s.parse())?;
    let dev = Device::Cpu;
    let teacher = Vggt::load_dir(&model_dir, &dev)?;
    let mut config = teacher.config.clone();
    config.camera_head.patch_pool_heads = pool;
    let weights = candle_core::safetensors::load(model_dir.join("weights.safetensors"), &dev)?;
    let model = TrainableModel::from_weights(&config, &weights, 0, DType::F32, &dev)?;
    let sim = SimFolder::open(&folder)?;
    let (w, h) = config.input_size(sim.camera.width, sim.camera.height);
    let rec = TrainingRecording::from_sim_folder(&folder, w, h, 50_000, Representation::default())?;
    let starts: Vec<usize> = if start_arg == "all" { rec.sequence_starts(8, 2) } else { vec![start_arg.parse()?] };
    let batches: Vec<SequenceBatch> = starts.iter().map(|&s| SequenceBatch::new(&rec, s, 8, DType::F32, &dev)).collect::<Result<_, _>>()?;
    let held_out: Vec<SequenceBatch> = match args.get(7) {
        Some(dir) => {
            let dir = PathBuf::from(dir);
            let sim = SimFolder::open(&dir)?;
            let (w, h) = config.input_size(sim.camera.width, sim.camera.height);
            let r = TrainingRecording::from_sim_folder(&dir, w, h, 50_000, Representation::default())?;
            r.sequence_starts(8, 8).into_iter().map(|s| SequenceBatch::new(&r, s, 8, DType::F32, &dev)).collect::<Result<_, _>>()?
        }
        None => Vec::new(),
    };
    let mean_loss = |m: &Vggt, set: &[SequenceBatch]| -> Result<f64, Box<dyn std::error::Error>> {
        let mut sum = 0.0;
        for b in set {
            let p = m.forward(&b.events, false)?;
            sum += camera_loss(&p.pose_enc_list, &b.pose_enc, 0.6, 0.1)?.to_scalar::<f32>()? as f64;
        }
        Ok(sum / set.len().max(1) as f64)
    };
    let untrained_held_out = mean_loss(&model.model, &held_out)?;
    let vars: Vec<_> = model.named_vars().into_iter().filter(|(k, _)| which == "all" || k.starts_with("camera_head.")).collect();
    println!("{} variables trained ({which}), input {w}x{h}", vars.len());
    let mut opt = AdamW::new(vars, AdamWConfig { lr, weight_decay: 0.0, ..AdamWConfig::default() })?;
    for step in 0..=steps {
        let batch = &batches[step % batches.len()];
        let target: Vec<f32> = batch.pose_enc.flatten_all()?.to_vec1()?;
        let p = model.model.forward(&batch.events, false)?;
        let loss = camera_loss(&p.pose_enc_list, &batch.pose_enc, 0.6, 0.1)?;
        if step % 25 == 0 || step == steps {
            let enc: Vec<f32> = p.pose_enc().flatten_all()?.to_vec1()?;
            let t = |v: &[f32], k: usize| format!("{:+.3},{:+.3},{:+.3}", v[9 * k], v[9 * k + 1], v[9 * k + 2]);
            println!("step {step:4} loss {:.6}", loss.to_scalar::<f32>()?);
            for k in [1, 3, 5, 7] {
                println!("   frame {k}: predicted {}  target {}", t(&enc, k), t(&target, k));
            }
        }
        if step < steps {
            let grads = loss.backward()?;
            opt.step(&grads)?;
        }
    }
    println!("mean camera loss over the training sequences: {:.6}", mean_loss(&model.model, &batches)?);
    if !held_out.is_empty() {
        println!("held out ({} sequences): {:.6} trained, {:.6} before training", held_out.len(), mean_loss(&model.model, &held_out)?, untrained_held_out);
    }
    Ok(())
}
