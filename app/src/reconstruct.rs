//! `evrecon reconstruct`: the flags and settings files layered into [`Settings`], the inputs
//! opened (model, recording, predictions files, simulator folder), then the library's
//! pipeline ([`Reconstruction::run`]) into a staged folder that goes into place when it is
//! complete; progress, warnings and the summary line are printed here.

use std::path::{Path, PathBuf};
use std::time::Instant;

use evrecon::pipeline::{EventInput, ExportOptions, GeometryInput, GeometrySource, Reconstruction, Settings, read_frame_times};
use evrecon_core::sim_folder::SimFolder;
use tracing::{info, warn};

use crate::cli::{InputArgs, ModelSourceArgs, ReconstructArgs};
use crate::output::StagedDir;
use crate::{progress, user_error};

/// The run's settings, and the model directory they were looked up for (`--model`, or the
/// default model when no model flag is given and the geometry comes from the network).
fn settings(args: &ReconstructArgs) -> anyhow::Result<(Settings, Option<PathBuf>)> {
    // Layers, later wins: defaults, the model directory's `reconstruct.toml` (settings the
    // model was trained for, e.g. its sequence length as the chunk), --config, flags.
    let read_table = |p: &Path| -> anyhow::Result<toml::Table> {
        let text = std::fs::read_to_string(p).map_err(|e| user_error(format!("{}: {e}", p.display())))?;
        toml::from_str::<toml::Table>(&text).map_err(|e| user_error(format!("{}: {e}", p.display())))
    };
    let config = args.config.as_deref().map(read_table).transpose()?;
    // A settings file's geometry counts unless the flag says gt; a value that is neither is
    // the settings parse's error below.
    let geometry = match config.as_ref().and_then(|c| c.get("geometry")).and_then(|g| g.as_str()) {
        Some("gt") if args.geometry == GeometrySource::Model => GeometrySource::Gt,
        _ => args.geometry,
    };
    let model_dir =
        if geometry == GeometrySource::Model { args.model.clone().or_else(|| if args.weights.is_none() { default_model_dir() } else { None }) } else { None };
    let mut table = toml::Table::new();
    let mut sources = Vec::new();
    if let Some(p) = model_dir.as_ref().map(|d| d.join(MODEL_SETTINGS)).filter(|p| p.is_file()) {
        table.extend(read_table(&p)?);
        sources.push(p.display().to_string());
    }
    if let (Some(c), Some(p)) = (config, &args.config) {
        table.extend(c);
        sources.push(p.display().to_string());
    }
    let mut s: Settings = table.try_into().map_err(|e| user_error(format!("{}: {e}", sources.join(" + "))))?;
    if args.geometry != GeometrySource::Model || args.config.is_none() {
        s.geometry = args.geometry;
    }
    macro_rules! flag {
        ($($f:ident),*) => { $( if let Some(v) = &args.$f { s.$f = v.clone(); } )* };
    }
    flag!(window_ms, repr, chunk, overlap, points);
    macro_rules! opt_flag {
        ($($f:ident),*) => { $( if args.$f.is_some() { s.$f = args.$f.clone(); } )* };
    }
    opt_flag!(resolution, t_start, t_end, conf_percentile, voxel, threads, max_points, scale);
    if args.no_mesh {
        s.mesh = false;
    }
    if args.loop_closure {
        s.loop_closure = true;
    }
    if let Some(a) = args.input_ablation {
        s.input_ablation = a;
    }
    if let Some(p) = args.poses {
        s.poses = p;
    }
    let from = if sources.is_empty() { "the flags".to_string() } else { sources.join(" + ") };
    s.validate(&from)?;
    Ok((s, model_dir))
}

const NO_MODEL: &str = "no model given, and neither $EVRECON_MODEL nor the shipped samples/models/eventvggt-small is a model directory (config.json + weights). Pass --model DIR (config.json + weights.safetensors \
[+ LoRA adapter]) or --weights FILE (e.g. facebook/VGGT-1B's model.pt, which you download yourself; \
--model-config vggt-1b is the default) [--lora adapter_model.safetensors]. For a simulator folder, \
--geometry gt fuses its ground truth instead";

/// Optional file in a model directory with the `reconstruct` settings it was made for.
pub const MODEL_SETTINGS: &str = "reconstruct.toml";

/// Where the shipped model lives in a checkout (committed with its model card).
pub const SHIPPED_MODEL: &str = "samples/models/eventvggt-small";

/// The model `reconstruct` runs when none is given: `EVRECON_MODEL` if set, else the shipped
/// model of this checkout, looked up beside the binary (`target/<profile>/evrecon`) and at
/// the path the binary was built from.
pub fn default_model_dir() -> Option<PathBuf> {
    if let Some(p) = std::env::var_os("EVRECON_MODEL") {
        let p = PathBuf::from(p);
        return p.join(evrecon_model::CONFIG_FILE).is_file().then_some(p);
    }
    let mut candidates = Vec::new();
    if let Ok(exe) = std::env::current_exe()
        && let Some(root) = exe.parent().and_then(Path::parent).and_then(Path::parent)
    {
        candidates.push(root.join(SHIPPED_MODEL));
    }
    candidates.push(Path::new(env!("CARGO_MANIFEST_DIR")).join("..").join(SHIPPED_MODEL));
    candidates.into_iter().find(|d| d.join(evrecon_model::CONFIG_FILE).is_file())
}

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
        format: args.format.clone(),
        sensor: args.sensor.clone(),
        geometry_renamed: None,
        columns: args.columns.clone(),
        time_unit: args.time_unit.clone(),
        read_policy: args.read_policy.clone(),
    };
    EventInput::new(recording.open()?, args.calib.as_deref(), sim.map(|s| s.camera), args.read_policy.policy()?)
}
