//! `evrecon reconstruct`: the flags and settings files layered into [`Settings`], the inputs
//! opened (model, recording, predictions files, simulator folder), then the library's
//! pipeline ([`Reconstruction::run`]) into a staged folder that goes into place when it is
//! complete; progress, warnings and the summary line are printed here.

use std::path::{Path, PathBuf};
use std::time::Instant;

use evrecon::pipeline::{EventInput, ExportOptions, GeometryInput, GeometrySource, Reconstruction, Settings, read_frame_times};
use evrecon_core::sim_folder::SimFolder;
use tracing::{info, warn};

mod settings;

use crate::cli::{InputArgs, ModelSourceArgs, ReconstructArgs};
use crate::output::StagedDir;
use crate::{progress, user_error};
use settings::{NO_MODEL, settings};

/// Entry point of `evrecon reconstruct`.
pub fn reconstruct(args: ReconstructArgs, quiet: bool) -> anyhow::Result<()> {
    let (s, model_dir) = settings(&args)?;
    if let Some(n) = s.threads {
        // Fails only if the pool was already built, which nothing before this does.
        let _ = rayon::ThreadPoolBuilder::new().num_threads(n.max(1)).build_global();
    }
    // What the run reads: the recording, or the first predictions file.
    let input: PathBuf =
        args.input.clone().or_else(|| args.predictions.first().cloned()).ok_or_else(|| user_error("give a recording or --predictions FILE"))?;
    let from_files = !args.predictions.is_empty();
    if from_files && s.geometry == GeometrySource::Gt {
        return Err(user_error("--predictions replaces the network; --geometry gt reads a simulator folder instead: give one of them"));
    }
    let sim = (!from_files && SimFolder::is_sim_folder(&input)).then(|| SimFolder::open(&input)).transpose()?;
    if s.geometry == GeometrySource::Gt && sim.is_none() {
        return Err(user_error(format!("--geometry gt needs a simulator folder; {} is not one (no frames.txt, poses.txt, intrinsics.toml)", input.display())));
    }
    let model_src = model_source(&args, &s, model_dir);
    if s.geometry == GeometrySource::Model && model_src.is_none() && !from_files {
        return Err(user_error(NO_MODEL));
    }
    let frame_times = args.frame_times.as_deref().map(read_frame_times).transpose()?;
    let staged = StagedDir::create(&args.out, args.force)?;
    let model;
    let geometry = if s.geometry == GeometrySource::Gt {
        GeometryInput::GroundTruth(sim.as_ref().expect("checked"))
    } else if from_files {
        GeometryInput::Predictions { files: &args.predictions, frame_times: frame_times.as_deref() }
    } else {
        let src = model_src.as_ref().expect("checked");
        // Opened only here: runs without the network (--geometry gt, --predictions) need no
        // device, whatever --device says.
        let device = args.device.open()?;
        let t = Instant::now();
        let mut loaded = crate::model_cmd::load_model(src, &device)?;
        let precision = args.dtype.resolve(args.device)?;
        loaded.set_precision(precision)?;
        info!(seconds = t.elapsed().as_secs_f64(), ?precision, "model loaded");
        let about = serde_json::json!({
            "source": src.model.as_ref().or(src.weights.as_ref()).map(|p| p.display().to_string()),
            "kind": if src.model.is_some() { "directory" } else { "weights" },
            "config": src.weights.as_ref().map(|_| src.architecture()).transpose()?,
            "lora": src.lora.as_ref().map(|p| p.display().to_string()),
            "img_size": loaded.config.img_size,
            "patch_size": loaded.config.patch_size,
            "embed_dim": loaded.config.embed_dim,
            "device": args.device.to_string(),
            "precision": precision,
        });
        model = loaded;
        GeometryInput::Network { model: &model, about, events: Box::new(open_events(&args, &input, sim.as_ref())?) }
    };
    let bars = progress::Bars { quiet };
    let report = Reconstruction::new(s, &bars).run(&input, geometry, staged.path(), ExportOptions { rrd: !args.no_rrd })?;
    let out = staged.commit()?;
    for w in &report.warnings {
        warn!("{w}");
    }
    let triangles = report.mesh.as_ref().map(|m| m.triangles);
    if args.json {
        let summary = serde_json::json!({
            "out": out.display().to_string(),
            "frames": report.frames,
            "points": report.fusion.points,
            "mesh_triangles": triangles,
            "warnings": report.warnings,
            "timings_s": report.timings_s,
        });
        println!("{summary}");
    } else if !quiet {
        println!(
            "{} frames -> {} points{} in {} ({} warnings; see report.json)",
            report.frames,
            report.fusion.points,
            triangles.map_or(String::new(), |t| format!(", mesh of {t} triangles")),
            out.display(),
            report.warnings.len()
        );
    }
    Ok(())
}

/// The model the flags name, else (geometry from the network, no model flag) the default one.
fn model_source(args: &ReconstructArgs, s: &Settings, model_dir: Option<PathBuf>) -> Option<ModelSourceArgs> {
    match (&args.model, &args.weights) {
        (None, None) if s.geometry == GeometrySource::Model => model_dir.map(|dir| {
            info!(model = %dir.display(), "no --model given: using the shipped model");
            ModelSourceArgs { model: Some(dir), weights: None, model_config: Some(args.model_config.clone()), config_renamed: None, lora: None }
        }),
        (None, None) => None,
        _ => Some(ModelSourceArgs {
            model: args.model.clone(),
            weights: args.weights.clone(),
            model_config: Some(args.model_config.clone()),
            config_renamed: None,
            lora: args.lora.clone(),
        }),
    }
}

/// The recording (a simulator folder stands for its events file, with its intrinsics' sensor
/// size and camera), opened as every command that reads one opens it.
fn open_events(args: &ReconstructArgs, input: &Path, sim: Option<&SimFolder>) -> anyhow::Result<EventInput> {
    let recording = InputArgs {
        file: input.to_path_buf(),
        format: args.format,
        sensor: args.sensor,
        geometry_renamed: None,
        columns: args.columns,
        time_unit: args.time_unit,
        read_policy: args.read_policy.clone(),
    };
    EventInput::new(recording.open()?, args.calib.as_deref(), sim.map(|s| s.camera), args.read_policy.policy()?)
}
