//! `reconstruct`'s settings: defaults, the model directory's `reconstruct.toml` (what the model
//! was trained for), `--config`, then the flags, later wins; and which model runs when none is
//! named.

use std::path::{Path, PathBuf};

use evrecon::pipeline::{GeometrySource, Settings};

use crate::cli::ReconstructArgs;
use crate::user_error;

/// The run's settings, and the model directory they were looked up for (`--model`, or the
/// default model when no model flag is given and the geometry comes from the network).
pub(super) fn settings(args: &ReconstructArgs) -> anyhow::Result<(Settings, Option<PathBuf>)> {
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

pub(super) const NO_MODEL: &str = "no model given, and neither $EVRECON_MODEL nor the shipped samples/models/eventvggt-world is a model directory (config.json + weights). Pass --model DIR (config.json + weights.safetensors \
[+ LoRA adapter]) or --weights FILE (e.g. facebook/VGGT-1B's model.pt, which you download yourself; \
--model-config vggt-1b is the default) [--lora adapter_model.safetensors]. For a simulator folder, \
--geometry gt fuses its ground truth instead";

/// Optional file in a model directory with the `reconstruct` settings it was made for.
pub const MODEL_SETTINGS: &str = "reconstruct.toml";

/// Where the shipped model lives in a checkout (committed with its model card).
pub const SHIPPED_MODEL: &str = "samples/models/eventvggt-world";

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
