//! `evrecon reconstruct`: read -> windows -> event frames -> network chunks -> alignment ->
//! fusion -> mesh -> exports, plus a report of every setting, timing, check and warning.
//! Events are streamed; per-frame geometry (depth + camera, a few hundred kB a frame) is kept
//! for the multi-view checks.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use candle_core::Tensor;
use evrecon_core::calib::{CameraModel, InputMapping};
use evrecon_core::events::Geometry;
use evrecon_core::frame_store::{FrameHeader, FrameSequence, FrameStore};
use evrecon_core::geometry::{FrameGeometry, Trajectory, robust_extent};
use evrecon_core::repr::{EventFrame, FrameBuilder, PixelMap, Representation, WindowSchedule, Windows};
use evrecon_core::sim_folder::SimFolder;
use evrecon_export::colmap::{ColmapFormat, build_model, write_model};
use evrecon_export::depth_folder::read_depth_folder;
use evrecon_export::glb::{GlbContent, write_glb};
use evrecon_export::ply::{PlyEncoding, write_mesh, write_point_cloud};
use evrecon_export::predictions::{PointMapData, read_predictions, read_vggt_npz, write_predictions};
use evrecon_model::Vggt;
use evrecon_model::geometry::PredictedCamera;
use evrecon_recon::align::{AlignOptions, ChunkChainer, LinkReport};
use evrecon_recon::fusion::{Fusion, FusionOptions, FusionReport, extent_sample};
use evrecon_recon::loops::{CorrectedFrames, LoopOptions, LoopReport, chunk_of_frames, close_loops};
use evrecon_recon::poses::{PoseSource, apply_point_map_fit, fit_point_map, multiview_agreement};
use evrecon_recon::tracking::{TrackOptions, TrackReport, track_frames};
use evrecon_recon::tsdf::{TsdfOptions, TsdfVolume};
use rayon::prelude::*;
use serde::{Deserialize, Serialize};
use tracing::{info, warn};

use crate::cli::{InputArgs, ModelSourceArgs, ReconstructArgs};
use crate::output::StagedDir;
use crate::{progress, user_error};

/// A baseline input for the network (`--input-ablation`): a model that scores as well on
/// these as on the events has learnt a prior, not to read events.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum InputAblation {
    /// The event frames as they are.
    #[default]
    None,
    /// All-zero frames.
    Zero,
    /// Each frame's pixels permuted (all channels alike, a different permutation per frame).
    Shuffle,
}

/// Where a run's geometry comes from (`--geometry`, `geometry` in a settings file).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum GeometrySource {
    /// The network's predictions.
    #[default]
    Model,
    /// A simulator folder's ground-truth depth and poses (to check fusion and exports).
    Gt,
}

/// Where per-pixel geometry comes from (`--points`, `points`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum PointsSource {
    /// The depth head and the cameras, as VGGT recommends.
    #[default]
    Depth,
    /// The point map, turned into depth along each predicted camera's axis so that alignment,
    /// checks and meshing work the same.
    PointHead,
}

/// Every setting of a run: defaults, then the `--config` TOML file, then the flags.
#[derive(Clone, Debug, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct Settings {
    /// Where the geometry comes from.
    pub geometry: GeometrySource,
    /// Window length (ms).
    pub window_ms: f64,
    /// Event representation.
    #[serde(with = "evrecon_core::repr::by_name")]
    pub repr: Representation,
    /// Frames per chunk.
    pub chunk: usize,
    /// Frames shared by consecutive chunks.
    pub overlap: usize,
    /// Network input WIDTHxHEIGHT (None = from the model and the sensor).
    pub resolution: Option<String>,
    /// Time range.
    pub t_start: Option<i64>,
    /// Time range end.
    pub t_end: Option<i64>,
    /// Confidence percentile gate (None = 50 for the model, 0 for gt).
    pub conf_percentile: Option<f64>,
    /// Voxel size (None = automatic).
    pub voxel: Option<f64>,
    /// Worker threads (None = all cores).
    pub threads: Option<usize>,
    /// GLB point cap.
    pub max_points: Option<usize>,
    /// Known metric scale applied to the network's geometry.
    pub scale: Option<f64>,
    /// Where per-pixel geometry comes from.
    pub points: PointsSource,
    /// Write the mesh.
    pub mesh: bool,
    /// Chunk alignment.
    pub align: AlignOptions,
    /// Close loops over chunks (off by default: a wrong loop bends a good trajectory).
    pub loop_closure: bool,
    /// Loop-closure settings.
    pub loops: LoopOptions,
    /// Fusion (the gate and voxel above override its fields).
    pub fusion: Option<FusionOptions>,
    /// TSDF meshing.
    pub tsdf: TsdfOptions,
    /// Baseline input instead of the events.
    pub input_ablation: InputAblation,
    /// Where the cameras come from (head, point-map, auto).
    pub poses: PoseSource,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            geometry: GeometrySource::Model,
            window_ms: 50.0,
            repr: Representation::default(),
            chunk: 24,
            overlap: 8,
            resolution: None,
            t_start: None,
            t_end: None,
            conf_percentile: None,
            voxel: None,
            threads: None,
            max_points: None,
            scale: None,
            points: PointsSource::Depth,
            mesh: true,
            align: AlignOptions::default(),
            loop_closure: false,
            loops: LoopOptions::default(),
            fusion: None,
            tsdf: TsdfOptions::default(),
            input_ablation: InputAblation::None,
            poses: PoseSource::default(),
        }
    }
}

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
    // Windows are whole microseconds: a length that rounds to 0 would never advance.
    if !((0.001..=3.6e6).contains(&s.window_ms)) {
        return Err(user_error(format!("--window-ms {}: must be a number of milliseconds in [0.001, 3600000]", s.window_ms)));
    }
    if s.chunk < 2 || s.overlap == 0 || s.overlap >= s.chunk {
        return Err(user_error(format!("--chunk {} / --overlap {}: need chunk >= 2 and 1 <= overlap < chunk", s.chunk, s.overlap)));
    }
    if let Some(p) = s.conf_percentile
        && !(0.0..100.0).contains(&p)
    {
        return Err(user_error(format!("--conf-percentile {p} must be in [0, 100)")));
    }
    if let Some(k) = s.scale
        && !(k > 0.0 && k.is_finite())
    {
        return Err(user_error(format!("--scale {k} must be a positive number")));
    }
    if let Some(v) = s.voxel
        && !(v >= 0.0 && v.is_finite())
    {
        return Err(user_error(format!("--voxel {v} must be >= 0 (0 = no downsampling)")));
    }
    if s.threads == Some(0) {
        return Err(user_error("--threads 0: give at least 1 (leave it out for all cores)"));
    }
    // rayon starts every thread asked for: 2^64 - 1 of them drove a machine's load to thousands.
    if let Some(n) = s.threads.filter(|n| *n > MAX_THREADS) {
        return Err(user_error(format!("--threads {n}: at most {MAX_THREADS} (leave it out for all cores)")));
    }
    if s.max_points == Some(0) {
        return Err(user_error("--max-points 0: give at least 1 (leave it out for no cap)"));
    }
    // The tables: a bad value names its setting and where it came from.
    let from = if sources.is_empty() { "the flags".to_string() } else { sources.join(" + ") };
    let tables = [s.align.validate(), s.loops.validate(), s.tsdf.validate(), s.fusion.as_ref().map_or(Ok(()), |f| f.validate())];
    if let Some(e) = tables.into_iter().find_map(Result::err) {
        return Err(user_error(format!("{from}: {e}")));
    }
    Ok((s, model_dir))
}

#[derive(Serialize)]
struct Report {
    evrecon_version: &'static str,
    input: String,
    geometry_source: String,
    model: Option<serde_json::Value>,
    settings: Settings,
    sensor: Option<[u32; 2]>,
    network_input: Option<[u32; 2]>,
    frames: usize,
    chunks: usize,
    events: u64,
    /// Events the centre crop to the network size cut off.
    events_outside_frame: u64,
    timings_s: serde_json::Map<String, serde_json::Value>,
    alignment: Vec<LinkReport>,
    /// Per network chunk, where its cameras came from (`--poses`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    poses: Vec<ChunkPoses>,
    /// Loop closure (absent unless asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    loop_closure: Option<LoopReport>,
    fusion: FusionReport,
    mesh: Option<serde_json::Value>,
    scale: String,
    outputs: Vec<String>,
    warnings: Vec<String>,
}

struct Stopwatch(serde_json::Map<String, serde_json::Value>, Instant);

impl Stopwatch {
    fn lap(&mut self, name: &str) {
        let now = Instant::now();
        let s = (now - self.1).as_secs_f64();
        let total = self.0.get(name).and_then(|v| v.as_f64()).unwrap_or(0.0) + s;
        self.0.insert(name.to_string(), total.into());
        self.1 = now;
    }
}

const NO_MODEL: &str = "no model given, and neither $EVRECON_MODEL nor the shipped samples/models/eventvggt-small is a model directory (config.json + weights). Pass --model DIR (config.json + weights.safetensors \
[+ LoRA adapter]) or --weights FILE (e.g. facebook/VGGT-1B's model.pt, which you download yourself; \
--model-config vggt-1b is the default) [--lora adapter_model.safetensors]. For a simulator folder, \
--geometry gt fuses its ground truth instead";

/// Optional file in a model directory with the `reconstruct` settings it was made for.
pub const MODEL_SETTINGS: &str = "reconstruct.toml";

/// Where the shipped model lives in a checkout (committed with its model card).
pub const SHIPPED_MODEL: &str = "samples/models/eventvggt-small";

/// The most worker threads a setting may ask for.
pub const MAX_THREADS: usize = 1024;

/// A `--predictions` path that is one chunk of a chained run (a VGGT .npz or a depth folder),
/// not a whole scene (our predictions.safetensors).
fn is_chunk_input(p: &Path) -> bool {
    p.is_dir() || p.extension().is_some_and(|e| e.eq_ignore_ascii_case("npz"))
}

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
    let model_src = match (&args.model, &args.weights) {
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
    };
    if s.geometry == GeometrySource::Model && model_src.is_none() && !from_files {
        return Err(user_error(NO_MODEL));
    }
    let frame_times = args.frame_times.as_deref().map(read_frame_times).transpose()?;
    let staged = StagedDir::create(&args.out, args.force)?;
    let mut clock = Stopwatch(serde_json::Map::new(), Instant::now());
    let mut warnings = Vec::new();
    let mut report_model = None;
    let mut pose_reports = Vec::new();
    // Frames go to a spill file in the staged folder as they are made, and every later pass
    // reads them back one at a time: memory does not grow with the recording.
    let mut store = FrameStore::create(&staged.path().join(".frames.spill")).map_err(user_error)?;
    // A previous run's predictions.safetensors holds its frames after --scale: applying it again
    // would scale twice.
    let already_scaled = from_files && !args.predictions.iter().any(|p| is_chunk_input(p));
    if already_scaled && s.scale.is_some() {
        warnings.push("--scale is not applied to a predictions.safetensors: its frames are as the run that wrote it scaled them".into());
    }
    let scale = s.scale.filter(|_| !already_scaled).map(nalgebra::Similarity3::from_scaling);
    let source = if s.geometry == GeometrySource::Gt {
        "the ground truth"
    } else if from_files {
        "the predictions file"
    } else {
        "the network's output"
    };
    let keep = |store: &mut FrameStore, mut f: FrameGeometry, image: Option<&[u8]>| -> anyhow::Result<()> {
        // NaN confidences or a non-finite pose mean broken weights or ground truth: say so
        // here, naming the input, rather than fuse garbage.
        f.validate().map_err(|e| user_error(format!("{}: {e} in {source}", input.display())))?;
        if let Some(g) = &scale {
            evrecon_recon::align::transform_frame(&mut f, g);
        }
        store.push(&f, image).map_err(anyhow::Error::msg)
    };
    let (links, events, cropped, chunks, sensor, net_size, images) = if s.geometry == GeometrySource::Gt {
        let sim = sim.as_ref().expect("checked");
        let bar = progress::stage(quiet, "load gt", sim.frames.len() as u64);
        for i in 0..sim.frames.len() {
            keep(&mut store, sim.load_frame(i)?, None)?;
            bar.inc(1);
        }
        bar.finish_and_clear();
        clock.lap("load_ground_truth");
        let images: Vec<PathBuf> = sim.frames.iter().map(|f| f.rgb.clone()).collect();
        (Vec::new(), 0u64, 0u64, 0usize, Some([sim.camera.width, sim.camera.height]), None, ImageSource::Files(images))
    } else if from_files {
        let run = from_prediction_files(&args.predictions, frame_times.as_deref(), &s, &mut warnings, &mut |f, image| keep(&mut store, f, Some(image)))?;
        clock.lap("read_predictions");
        pose_reports = run.poses;
        (run.links, 0, 0, run.chunks, None, Some(run.net_size), ImageSource::Stored)
    } else {
        let src = model_src.as_ref().expect("checked");
        // Opened only here: runs without the network (--geometry gt, --predictions) need no
        // device, whatever --device says.
        let device = args.device.open()?;
        let t = Instant::now();
        let mut model = crate::model_cmd::load_model(src, &device)?;
        let precision = args.dtype.resolve(args.device)?;
        model.set_precision(precision)?;
        info!(seconds = t.elapsed().as_secs_f64(), ?precision, "model loaded");
        report_model = Some(serde_json::json!({
            "source": src.model.as_ref().or(src.weights.as_ref()).map(|p| p.display().to_string()),
            "kind": if src.model.is_some() { "directory" } else { "weights" },
            "config": src.weights.as_ref().map(|_| src.architecture()).transpose()?,
            "lora": src.lora.as_ref().map(|p| p.display().to_string()),
            "img_size": model.config.img_size,
            "patch_size": model.config.patch_size,
            "embed_dim": model.config.embed_dim,
            "device": args.device.to_string(),
            "precision": precision,
        }));
        clock.lap("load_model");
        let run = run_network(&args, &s, sim.as_ref(), &model, quiet, &mut clock, &mut warnings, &mut |f, image| keep(&mut store, f, Some(image)))?;
        pose_reports = run.poses;
        (run.links, run.events, run.cropped, run.chunks, Some(run.sensor), Some(run.net_size), ImageSource::Stored)
    };
    store.finish_writing().map_err(anyhow::Error::msg)?;
    store.sort_by_index();
    if store.is_empty() {
        return Err(user_error(format!("{}: no frames in the selected time range", input.display())));
    }
    let mut loop_report = None;
    let corrected;
    let frames: &dyn FrameSequence = if s.loop_closure && chunks >= 3 {
        let chunk_of = chunk_of_frames(store.len(), s.chunk - s.overlap, chunks);
        let (corrections, report) = close_loops(&store, &chunk_of, &s.loops).map_err(user_error)?;
        let accepted = report.edges.iter().filter(|e| e.accepted).count();
        info!(candidates = report.edges.len(), accepted, "loop closure");
        if accepted == 0 {
            warnings.push(format!("loop closure: {} candidate(s), none verified; the trajectory is as chained", report.edges.len()));
        }
        loop_report = Some(report);
        clock.lap("loop_closure");
        corrected = CorrectedFrames::new(&store, chunk_of, corrections);
        &corrected
    } else {
        if s.loop_closure {
            warnings.push(format!("loop closure needs at least 3 network chunks; this run has {chunks}"));
        }
        &store
    };
    for l in &links {
        for f in &l.flags {
            warnings.push(format!("chunk link {}->{}: {f}", l.from_chunk, l.to_chunk));
        }
    }

    // Fusion.
    let mut fusion_opts =
        s.fusion.clone().unwrap_or_else(|| if s.geometry == GeometrySource::Gt { FusionOptions::ground_truth() } else { FusionOptions::default() });
    if let Some(p) = s.conf_percentile {
        fusion_opts.conf_percentile = p;
    }
    if s.voxel.is_some() {
        fusion_opts.voxel = s.voxel;
    }
    let bar = progress::stage(quiet, "fuse", frames.len() as u64);
    // The extent sample (every 8th pixel of every 8th row) from every frame up to ~1 M
    // points, from every k-th frame beyond, so it does not grow with the recording.
    let first = frames.header(0).camera;
    let per_frame = (first.width as usize).div_ceil(8) * (first.height as usize).div_ceil(8);
    let frame_step = (frames.len() * per_frame).div_ceil(1_000_000).max(1);
    let mut sample = Vec::new();
    for i in (0..frames.len()).step_by(frame_step) {
        extent_sample(&*frames.frame(i).map_err(anyhow::Error::msg)?, &mut sample);
    }
    let mut fusion = Fusion::new(fusion_opts.clone(), robust_extent(sample.into_iter()));
    for i in 0..frames.len() {
        fusion.push(frames.frame(i).map_err(anyhow::Error::msg)?.into_owned());
        bar.set_position(fusion.report().frames as u64);
    }
    let (cloud, fusion_report) = fusion.finish();
    bar.finish_and_clear();
    clock.lap("fusion");
    info!(points = cloud.len(), "fused");
    if cloud.is_empty() {
        warnings.push("the fused cloud is empty: every pixel failed a check (see fusion counters)".into());
    }
    let extent = fusion_report.scene_extent.max(1e-9);

    // Mesh.
    let mut mesh = None;
    let mut mesh_report = None;
    if s.mesh {
        let voxel = s.tsdf.voxel.unwrap_or(extent / 512.0);
        // The volume's work and memory grow with (extent / voxel)^2 and more: a voxel that is
        // valid on its own but absurd for this scene is an error, not hours of meshing.
        if extent / voxel > MAX_TSDF_VOXELS_ACROSS {
            return Err(user_error(format!(
                "[tsdf] voxel = {voxel}: too fine for this scene (extent {extent:.3}, {:.0} voxels across, at most {MAX_TSDF_VOXELS_ACROSS}); give a larger voxel or leave it out (extent / 512)",
                extent / voxel
            )));
        }
        let mut vol = TsdfVolume::new(voxel, s.tsdf.clone());
        let bar = progress::stage(quiet, "mesh", frames.len() as u64);
        for start in (0..frames.len()).step_by(16) {
            let batch = (start..(start + 16).min(frames.len()))
                .map(|i| frames.frame(i).map(|f| f.into_owned()))
                .collect::<Result<Vec<_>, _>>()
                .map_err(anyhow::Error::msg)?;
            vol.integrate_batch(&batch);
            bar.inc(batch.len() as u64);
        }
        let m = vol.extract_mesh();
        bar.finish_and_clear();
        mesh_report = Some(
            serde_json::json!({ "voxel": voxel, "blocks": vol.block_count(), "min_weight": vol.min_weight(), "vertices": m.vertices.len(), "triangles": m.triangles.len() }),
        );
        if m.triangles.is_empty() {
            warnings.push("the TSDF mesh is empty (too few agreeing observations)".into());
        }
        mesh = Some(m);
        clock.lap("mesh");
    }

    // Exports.
    let dir = staged.path().to_path_buf();
    let mut outputs = vec!["scene.ply".to_string()];
    write_point_cloud(&dir.join("scene.ply"), &cloud, PlyEncoding::Binary)?;
    if let Some(m) = mesh.as_ref().filter(|m| !m.triangles.is_empty()) {
        write_mesh(&dir.join("mesh.ply"), m, PlyEncoding::Binary)?;
        write_glb(&dir.join("mesh.glb"), &GlbContent { cloud: None, mesh: Some(m), cameras: &[], frustum_size: 0.0, max_points: None })?;
        outputs.push("mesh.ply".into());
        outputs.push("mesh.glb".into());
    }
    let headers: Vec<FrameHeader> = (0..frames.len()).map(|i| frames.header(i)).collect();
    let content = GlbContent { cloud: Some(&cloud), mesh: mesh.as_ref(), cameras: &headers, frustum_size: 0.03 * extent, max_points: s.max_points };
    write_glb(&dir.join("scene.glb"), &content)?;
    outputs.push("scene.glb".into());
    evrecon_export::preview::write_preview(&dir.join("preview.png"), &cloud, Some(&*frames.frame(0).map_err(anyhow::Error::msg)?), 960, 540)?;
    outputs.push("preview.png".into());
    let colmap = dir.join("colmap");
    std::fs::create_dir_all(colmap.join("images")).with_context(|| format!("creating {}", colmap.display()))?;
    let names = images.write(&colmap.join("images"), &store)?;
    let colmap_cloud = subsample(&cloud, 200_000);
    write_model(&colmap, &build_model(frames, &names, &colmap_cloud).map_err(anyhow::Error::msg)?, ColmapFormat::Text)?;
    outputs.push("colmap/".into());
    write_predictions(&dir.join("predictions.safetensors"), frames, if s.geometry == GeometrySource::Gt { "ground-truth" } else { "model" })?;
    outputs.push("predictions.safetensors".into());
    let trajectory = Trajectory { poses: headers.iter().map(|f| (f.t_us, f.cam_from_world)).collect() };
    evrecon_export::write_atomic(&dir.join("poses.txt"), |w| std::io::Write::write_all(w, trajectory.to_tum().as_bytes()))?;
    outputs.push("poses.txt".into());
    if !args.no_rrd {
        let bar = progress::counter(quiet, "frames to scene.rrd");
        evrecon_export::rrd::write_rrd(&dir.join("scene.rrd"), frames, Some(&cloud), mesh.as_ref(), (fusion_report.voxel.max(extent / 2048.0) * 0.5) as f32)?;
        bar.finish_and_clear();
        outputs.push("scene.rrd".into());
    }
    clock.lap("export");
    outputs.push("report.json".into());
    let report = Report {
        evrecon_version: env!("CARGO_PKG_VERSION"),
        input: input.display().to_string(),
        geometry_source: if s.geometry == GeometrySource::Gt {
            "ground truth depth and poses of the simulator folder (no network)".into()
        } else if from_files {
            format!("predictions files (no network): {}", args.predictions.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))
        } else {
            "network".into()
        },
        model: report_model,
        sensor,
        network_input: net_size,
        frames: frames.len(),
        chunks,
        events,
        events_outside_frame: cropped,
        timings_s: clock.0.clone(),
        alignment: links,
        poses: pose_reports,
        loop_closure: loop_report,
        fusion: fusion_report,
        mesh: mesh_report,
        scale: match (s.geometry, s.scale) {
            (GeometrySource::Gt, None) => "metric (ground truth)".into(),
            (_, Some(k)) => format!("metric: the given --scale {k} applied"),
            _ if from_files => "as in the predictions files (chained into the first file's frame)".into(),
            _ => "up to scale: chunk 0's first camera, the network's normalised units (give --scale for metres)".into(),
        },
        outputs,
        warnings: warnings.clone(),
        settings: s,
    };
    let json = serde_json::to_string_pretty(&report)?;
    evrecon_export::write_atomic(&dir.join("report.json"), |w| std::io::Write::write_all(w, json.as_bytes()))?;
    drop(store); // removes the spill file before the folder goes into place
    let out = staged.commit()?;
    for w in &warnings {
        warn!("{w}");
    }
    if args.json {
        let summary = serde_json::json!({
            "out": out.display().to_string(),
            "frames": report.frames,
            "points": report.fusion.points,
            "mesh_triangles": mesh.as_ref().map(|m| m.triangles.len()),
            "warnings": report.warnings,
            "timings_s": report.timings_s,
        });
        println!("{summary}");
    } else if !quiet {
        println!(
            "{} frames -> {} points{} in {} ({} warnings; see report.json)",
            report.frames,
            report.fusion.points,
            mesh.as_ref().map_or(String::new(), |m| format!(", mesh of {} triangles", m.triangles.len())),
            out.display(),
            report.warnings.len()
        );
    }
    Ok(())
}

/// Every k-th point so that at most `max` remain (COLMAP tracks cost points x frames).
fn subsample(cloud: &evrecon_core::geometry::PointCloud, max: usize) -> evrecon_core::geometry::PointCloud {
    let step = cloud.len().div_ceil(max.max(1)).max(1);
    let pick = |i: usize| i.is_multiple_of(step);
    let keep: Vec<bool> = (0..cloud.len()).map(pick).collect();
    let mut c = cloud.clone();
    c.retain_mask(&keep);
    c
}

/// The images COLMAP gets: the event frames the network saw (kept in the frame store beside
/// their frames), or a simulator folder's RGB frames.
enum ImageSource {
    Stored,
    Files(Vec<PathBuf>),
}

impl ImageSource {
    fn write(&self, dir: &Path, frames: &FrameStore) -> anyhow::Result<Vec<String>> {
        let mut names = Vec::with_capacity(frames.len());
        for k in 0..frames.len() {
            let f = frames.header(k);
            let name = format!("{:06}.png", f.index);
            let path = dir.join(&name);
            match self {
                ImageSource::Stored => {
                    image::save_buffer(&path, &frames.image(k).map_err(anyhow::Error::msg)?, f.camera.width, f.camera.height, image::ColorType::Rgb8)
                        .with_context(|| format!("writing {}", path.display()))?
                }
                ImageSource::Files(files) => {
                    std::fs::copy(&files[k], &path).with_context(|| format!("copying {} to {}", files[k].display(), path.display()))?;
                }
            }
            names.push(name);
        }
        Ok(names)
    }
}

struct NetworkRun {
    links: Vec<LinkReport>,
    poses: Vec<ChunkPoses>,
    events: u64,
    cropped: u64,
    chunks: usize,
    sensor: [u32; 2],
    net_size: [u32; 2],
}

/// Streams the recording through windows, event frames and network chunks, chaining the
/// chunks as they come; each frame, once aligned, goes to `keep` with the event frame image
/// it was predicted from.
#[allow(clippy::too_many_arguments)]
fn run_network(
    args: &ReconstructArgs,
    s: &Settings,
    sim: Option<&SimFolder>,
    model: &Vggt,
    quiet: bool,
    clock: &mut Stopwatch,
    warnings: &mut Vec<String>,
    keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<NetworkRun> {
    let representation = s.repr;
    if representation.channels() != 3 {
        return Err(user_error(format!("--repr {}: the network takes 3-channel frames (tencode or tencode-raw)", representation.name())));
    }
    let file = match sim {
        Some(sim) => sim.events_file()?,
        None => args.input.clone().ok_or_else(|| user_error("no recording given"))?,
    };
    // A simulator folder's intrinsics.toml gives the sensor size that a text events file lacks.
    let sensor_size = args.sensor.clone().or_else(|| sim.map(|s| format!("{}x{}", s.camera.width, s.camera.height)));
    let input = InputArgs {
        file: file.clone(),
        format: args.format.clone(),
        sensor: sensor_size,
        geometry_renamed: None,
        columns: "auto".into(),
        time_unit: "auto".into(),
        read_policy: args.read_policy.clone(),
    };
    let mut stream = input.open()?;
    let g =
        stream.info().geometry.ok_or_else(|| user_error(format!("{}: the file does not give the sensor size; pass --sensor WIDTHxHEIGHT", file.display())))?;
    let sensor = (g.width as u32, g.height as u32);
    let camera: Option<CameraModel> = match (&args.calib, sim) {
        (Some(p), _) => Some(CameraModel::from_file(p, Some(sensor))?),
        (None, Some(sim)) => Some(sim.camera),
        (None, None) => None,
    };
    let patch = model.config.patch_size as u32;
    let (width, height) = match &s.resolution {
        Some(r) => {
            let g = Geometry::parse(r).ok_or_else(|| user_error(format!("--resolution {r:?} is not WIDTHxHEIGHT")))?;
            (g.width as u32, g.height as u32)
        }
        None => model.config.input_size(sensor.0, sensor.1),
    };
    if width % patch != 0 || height % patch != 0 {
        return Err(user_error(format!("--resolution {width}x{height}: both sides must be multiples of the patch size {patch}")));
    }
    let mapping = InputMapping::cover(sensor.0, sensor.1, width, height);
    let map: PixelMap = mapping.pixel_map(sensor.0, sensor.1, camera.as_ref());
    if let Some(t) = s.t_start {
        stream.seek(t)?;
    }
    let window_us = (s.window_ms * 1000.0).round() as i64;
    let schedule = WindowSchedule::FixedRate { length_us: window_us, start_us: s.t_start, end_us: s.t_end };
    let mut builder = FrameBuilder::new(representation, map);
    let mut windows = Windows::new(stream, schedule).with_gap_policy(args.read_policy.policy()?);
    let mut chainer = ChunkChainer::new(s.align.clone());
    let mut pose_reports = Vec::new();
    let mut pose_source = s.poses;
    let mut buffer: Vec<EventFrame> = Vec::new();
    let mut first_index = 0usize;
    // Event frame images by frame index, until their frame leaves the chainer.
    let mut images: std::collections::BTreeMap<usize, Vec<u8>> = std::collections::BTreeMap::new();
    let mut windows_seen = 0usize;
    let mut chunks = 0usize;
    let mut pending_new = 0usize;
    let mut events = 0u64;
    let bar = progress::counter(quiet, "frames");
    let mut emit = |frames: Vec<FrameGeometry>, images: &mut std::collections::BTreeMap<usize, Vec<u8>>| -> anyhow::Result<()> {
        for f in frames {
            let image = images.remove(&f.index).expect("every frame has its event image");
            keep(f, &image)?;
        }
        Ok(())
    };
    let mut run_chunk = |buffer: &[EventFrame],
                         first: usize,
                         next_overlap: usize,
                         images: &mut std::collections::BTreeMap<usize, Vec<u8>>,
                         clock: &mut Stopwatch|
     -> anyhow::Result<()> {
        clock.lap("event_frames");
        let (raw, points) = predict_chunk(model, buffer, first, width, height, s.points == PointsSource::PointHead, s.input_ablation)?;
        clock.lap("network");
        let (geoms, report) = choose_poses(raw, &points, pose_source, &s.align);
        pose_source = settle_pose_source(pose_source, &report);
        pose_reports.push(report);
        clock.lap("poses");
        let aligned = chainer.push(geoms, next_overlap)?;
        clock.lap("alignment");
        emit(aligned, images)
    };
    while let Some(window) = windows.next_window()? {
        let frame = builder.build(&window.events, window.t_start_us, window.t_end_us);
        events += frame.events as u64;
        images.insert(windows_seen, frame.to_rgb8());
        windows_seen += 1;
        buffer.push(frame);
        pending_new += 1;
        bar.set_position(windows_seen as u64);
        if buffer.len() == s.chunk {
            bar.set_message(format!("network chunk {}", chunks + 1));
            run_chunk(&buffer, first_index, s.overlap, &mut images, clock)?;
            chunks += 1;
            let drop = s.chunk - s.overlap;
            buffer.drain(..drop);
            first_index += drop;
            pending_new = 0;
        }
    }
    if pending_new > 0 {
        if chunks > 0 && buffer.len() < 3 {
            warnings.push(format!("the last chunk has only {} frames", buffer.len()));
        }
        bar.set_message(format!("network chunk {}", chunks + 1));
        run_chunk(&buffer, first_index, 0, &mut images, clock)?;
        chunks += 1;
    }
    bar.finish_and_clear();
    let links = std::mem::take(&mut chainer.links);
    emit(chainer.finish(), &mut images)?;
    let cropped = builder.dropped_outside;
    warnings.extend(crate::cli::damage_warnings(&windows));
    Ok(NetworkRun { links, poses: pose_reports, events, cropped, chunks, sensor: [sensor.0, sensor.1], net_size: [width, height] })
}

/// One network pass over a chunk of event frames: per frame, depth, confidence and camera
/// (with `point_head`, depth = z of the point map in the frame's predicted camera and the
/// point map's confidence), and per frame the point map with its confidence.
fn predict_chunk(
    model: &Vggt,
    frames: &[EventFrame],
    first: usize,
    width: u32,
    height: u32,
    point_head: bool,
    ablation: InputAblation,
) -> anyhow::Result<(Vec<FrameGeometry>, Vec<PointMapData>)> {
    let (w, h) = (width as usize, height as usize);
    let mut data = Vec::with_capacity(frames.len() * 3 * w * h);
    for (k, f) in frames.iter().enumerate() {
        let start = data.len();
        data.extend_from_slice(&f.data);
        match ablation {
            InputAblation::None => {}
            InputAblation::Zero => data[start..].fill(0.0),
            // Seeded by the frame's index: a frame gets the same permutation in every chunk.
            InputAblation::Shuffle => evrecon_recon::baselines::shuffle_pixels(&mut data[start..], w * h, (first + k) as u64),
        }
    }
    let images = Tensor::from_vec(data, (frames.len(), 3, h, w), model.device())?;
    let p = model.forward(&images, false)?;
    let s = frames.len();
    let depth: Vec<f32> = p.depth.flatten_all()?.to_vec1()?;
    let point_conf: Vec<f32> = p.world_points_conf.flatten_all()?.to_vec1()?;
    let conf: Vec<f32> = if point_head { point_conf.clone() } else { p.depth_conf.flatten_all()?.to_vec1()? };
    let points: Vec<f32> = p.world_points.flatten_all()?.to_vec1()?;
    let enc: Vec<f32> = p.pose_enc_list.last().context("no pose encoding")?.flatten_all()?.to_vec1()?;
    let px = w * h;
    let mut out = Vec::with_capacity(s);
    for (k, f) in frames.iter().enumerate() {
        let e: [f32; 9] = enc[k * 9..k * 9 + 9].try_into().expect("9 values");
        let cam = PredictedCamera::from_encoding(&e, h, w)
            .ok_or_else(|| user_error(format!("the network predicted an invalid camera for frame {} (pose encoding {e:?}, a field of view must be in (0, pi)): the model does not fit this input; an RGB model (VGGT-1B, a train-teacher run) needs an event student (evrecon distill) for event frames", first + k)))?;
        let d: Vec<f32> = if point_head {
            (0..px)
                .map(|i| {
                    let o = (k * px + i) * 3;
                    let xw = nalgebra::Point3::new(points[o] as f64, points[o + 1] as f64, points[o + 2] as f64);
                    (cam.cam_from_world * xw).z as f32
                })
                .collect()
        } else {
            depth[k * px..(k + 1) * px].to_vec()
        };
        if d.iter().any(|v| !v.is_finite()) {
            anyhow::bail!("the network's depth for frame {} has non-finite values (broken weights?)", first + k);
        }
        out.push(FrameGeometry {
            index: first + k,
            t_us: f.t_end_us,
            camera: cam.intrinsics,
            cam_from_world: cam.cam_from_world,
            depth: d,
            confidence: conf[k * px..(k + 1) * px].to_vec(),
            colors: Some(f.to_rgb8().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()),
        });
    }
    let maps = (0..s)
        .map(|k| PointMapData {
            points: points[k * px * 3..(k + 1) * px * 3].chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            confidence: point_conf[k * px..(k + 1) * px].to_vec(),
        })
        .collect();
    Ok((out, maps))
}

/// What `--poses` made of one chunk (report.json's `poses`).
#[derive(Clone, Debug, Serialize)]
struct ChunkPoses {
    /// First frame of the chunk.
    first_frame: usize,
    /// The pose source used for the chunk's frames.
    chosen: &'static str,
    /// Multi-view agreement (fraction of sampled pixels that another frame of the chunk
    /// confirms within the fusion's relative depth tolerance) of the head's poses.
    agreement_head: Option<f64>,
    /// The same for the point-map poses (absent when not computed).
    agreement_point_map: Option<f64>,
    /// The same for the ICP-tracked poses (absent when not computed).
    agreement_icp: Option<f64>,
    /// Median, min and max over the frames of the point-map fit's scale (point map / depth;
    /// 1 where the depth and point heads agree on scale).
    point_map_scale: Option<[f64; 3]>,
    /// Median of the fits' median residuals (relative to the point map's radius).
    point_map_median_residual: Option<f64>,
    /// Frames whose point-map fit failed (too few valid pixels, degenerate) and kept the
    /// head's pose.
    point_map_failed: usize,
    /// What tracking made of the chunk (absent when not computed).
    icp: Option<TrackReport>,
}

/// Relative depth tolerance of the pose choice: the fusion check's default (1 %) is too strict
/// for a small network's depth, and the choice needs a signal for both candidates.
const POSE_AGREEMENT_TOLERANCE: f64 = 0.05;

/// Sampling stride of the agreement check: about 600 pixels a frame.
fn agreement_stride(frame: &FrameGeometry) -> usize {
    (frame.depth.len() / 600).max(1)
}

/// Applies `--poses` to one chunk: the head's frames as predicted, every frame's pose fitted
/// onto its point map, the frames tracked on their depth (ICP), or (auto) whichever of these
/// the multi-view check prefers.
fn choose_poses(head: Vec<FrameGeometry>, maps: &[PointMapData], source: PoseSource, align: &AlignOptions) -> (Vec<FrameGeometry>, ChunkPoses) {
    let first_frame = head.first().map_or(0, |f| f.index);
    let stride = head.first().map_or(1, agreement_stride);
    let mut report = ChunkPoses {
        first_frame,
        chosen: PoseSource::Head.name(),
        agreement_head: None,
        agreement_point_map: None,
        agreement_icp: None,
        point_map_scale: None,
        point_map_median_residual: None,
        point_map_failed: 0,
        icp: None,
    };
    if source == PoseSource::Head {
        return (head, report);
    }
    let mut candidates: Vec<(&'static str, Vec<FrameGeometry>, Option<f64>)> = Vec::new();
    if matches!(source, PoseSource::PointMap | PoseSource::Auto) && maps.len() == head.len() {
        let mut fitted = head.clone();
        let (mut scales, mut residuals) = (Vec::new(), Vec::new());
        // Frames fit independently: in parallel, applied in order.
        let fits: Vec<_> = fitted.par_iter().zip(maps).map(|(f, m)| fit_point_map(f, &m.points, &m.confidence, align)).collect();
        for (f, fit) in fitted.iter_mut().zip(fits) {
            match fit {
                Some(fit) => {
                    scales.push(fit.scale);
                    residuals.push(fit.fit.median_residual);
                    apply_point_map_fit(f, &fit.fit.transform);
                }
                None => report.point_map_failed += 1,
            }
        }
        let median = |v: &mut Vec<f64>| -> Option<f64> {
            v.sort_by(f64::total_cmp);
            (!v.is_empty()).then(|| v[v.len() / 2])
        };
        report.point_map_median_residual = median(&mut residuals);
        if let Some(m) = median(&mut scales) {
            report.point_map_scale = Some([m, scales[0], scales[scales.len() - 1]]);
        }
        report.agreement_point_map = multiview_agreement(&fitted, stride, POSE_AGREEMENT_TOLERANCE);
        candidates.push((PoseSource::PointMap.name(), fitted, report.agreement_point_map));
    }
    if matches!(source, PoseSource::Icp | PoseSource::Auto) {
        let mut tracked = head.clone();
        report.icp = Some(track_frames(&mut tracked, &TrackOptions::default()));
        report.agreement_icp = multiview_agreement(&tracked, stride, POSE_AGREEMENT_TOLERANCE);
        candidates.push((PoseSource::Icp.name(), tracked, report.agreement_icp));
    }
    if source != PoseSource::Auto {
        if let Some((name, frames, _)) = candidates.pop() {
            report.chosen = name;
            return (frames, report);
        }
        return (head, report);
    }
    report.agreement_head = multiview_agreement(&head, stride, POSE_AGREEMENT_TOLERANCE);
    // Ties (or no signal) keep the head: it is what the network was trained to predict.
    let mut best = (report.agreement_head.unwrap_or(0.0), None);
    for (k, (_, _, a)) in candidates.iter().enumerate() {
        if a.unwrap_or(0.0) > best.0 {
            best = (a.unwrap_or(0.0), Some(k));
        }
    }
    match best.1 {
        Some(k) => {
            let (name, frames, _) = candidates.swap_remove(k);
            report.chosen = name;
            (frames, report)
        }
        None => (head, report),
    }
}

/// `--poses auto` decides on the first chunk and keeps that source for the rest of the run:
/// chunks posed by different sources disagree on the frames they share, and the link fit
/// between them collapses (on samples/street a head-posed chunk linked to a tracked one got a
/// scale of 0.03).
fn settle_pose_source(current: PoseSource, report: &ChunkPoses) -> PoseSource {
    if current != PoseSource::Auto {
        return current;
    }
    PoseSource::parse(report.chosen).unwrap_or(PoseSource::Head)
}

/// Finest TSDF voxel relative to the scene extent (8x the default of 512).
const MAX_TSDF_VOXELS_ACROSS: f64 = 4096.0;

/// Reads `--frame-times`: one integer time in microseconds per non-empty line.
fn read_frame_times(path: &Path) -> anyhow::Result<Vec<i64>> {
    let text = std::fs::read_to_string(path).map_err(|e| user_error(format!("{}: {e}", path.display())))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.trim().parse::<i64>().map_err(|_| user_error(format!("{}: line {}: {:?} is not a time in microseconds", path.display(), i + 1, l.trim())))
        })
        .collect()
}

/// The image COLMAP gets for a frame: its colours, or (a file without any) its inverse depth
/// as grey, so that the model stays complete and a viewer shows something true.
fn frame_image(f: &FrameGeometry) -> Vec<u8> {
    if let Some(c) = &f.colors {
        return c.iter().flatten().copied().collect();
    }
    let inv: Vec<f32> = f.depth.iter().map(|d| if *d > 0.0 && d.is_finite() { 1.0 / d } else { 0.0 }).collect();
    let max = inv.iter().copied().fold(0f32, f32::max).max(1e-12);
    inv.iter().flat_map(|v| [(v / max * 255.0).round() as u8; 3]).collect()
}

/// What reading predictions files made.
struct FilesRun {
    links: Vec<LinkReport>,
    poses: Vec<ChunkPoses>,
    chunks: usize,
    net_size: [u32; 2],
}

/// Geometry from `--predictions`: one evrecon predictions.safetensors (already one aligned
/// scene: its frames go to `keep` as they are), or VGGT .npz chunks chained as network chunks
/// are (shared frames found by equal frame times, else `--overlap`), each through `--poses`.
fn from_prediction_files(
    files: &[PathBuf],
    times: Option<&[i64]>,
    s: &Settings,
    warnings: &mut Vec<String>,
    keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<FilesRun> {
    if !files.iter().any(|p| is_chunk_input(p)) {
        let [file] = files else {
            return Err(user_error("--predictions: give one predictions.safetensors (a whole scene), or .npz chunks / depth folders"));
        };
        if times.is_some() {
            return Err(user_error("--frame-times: a predictions.safetensors carries its frame times"));
        }
        let (frames, _) = read_predictions(file).map_err(|e| user_error(e.to_string()))?;
        let first = frames.first().map(|f| [f.camera.width, f.camera.height]).unwrap_or_default();
        for f in frames {
            let image = frame_image(&f);
            keep(f, &image)?;
        }
        return Ok(FilesRun { links: Vec::new(), poses: Vec::new(), chunks: 1, net_size: first });
    }
    if let Some(p) = files.iter().find(|p| !is_chunk_input(p)) {
        return Err(user_error(format!(
            "{}: chunks must all be .npz files or depth folders (a predictions.safetensors is a whole scene: give it alone)",
            p.display()
        )));
    }
    if times.is_none() && !files.iter().all(|p| p.is_dir()) {
        warnings.push(format!("--predictions without --frame-times: frames are timed by index x {} ms, which no ground truth matches", s.window_ms));
    }
    let mut chainer = ChunkChainer::new(s.align.clone());
    let mut poses = Vec::new();
    let mut pose_source = s.poses;
    let (mut next_time, mut first_index) = (0usize, 0usize);
    let mut previous: Vec<(usize, i64)> = Vec::new(); // (index, time) of the last chunk's frames
    let mut net_size = [0u32; 2];
    let window_us = (s.window_ms * 1000.0).round() as i64;
    let mut loaded = Vec::new();
    for file in files {
        let (mut frames, maps, file_times) = if file.is_dir() {
            let frames = read_depth_folder(file).map_err(|e| user_error(e.to_string()))?;
            let t = frames.iter().map(|f| f.t_us).collect();
            (frames, None, Some(t))
        } else {
            let (frames, maps) = read_vggt_npz(file, None).map_err(|e| user_error(e.to_string()))?;
            (frames, maps, None)
        };
        let n = frames.len();
        // The file's own times: the next n of --frame-times, else a depth folder's pose times.
        let own: Option<Vec<i64>> = match times {
            Some(t) => {
                let slice = t.get(next_time..next_time + n).ok_or_else(|| {
                    user_error(format!("--frame-times holds {} times; {} needs {} more from line {}", t.len(), file.display(), n, next_time + 1))
                })?;
                next_time += n;
                Some(slice.to_vec())
            }
            None => file_times,
        };
        if let Some(t) = &own
            && let Some(k) = (1..t.len()).find(|&k| t[k] <= t[k - 1])
        {
            return Err(user_error(format!(
                "--frame-times: the times of {} are not increasing ({} then {} at its frames {} and {})",
                file.display(),
                t[k - 1],
                t[k],
                k - 1,
                k
            )));
        }
        // Shared frames: the longest tail of the previous chunk whose times begin this one,
        // else --overlap.
        let shared = match (&own, previous.is_empty()) {
            (_, true) => 0,
            (Some(t), false) => {
                (1..=previous.len().min(n)).rev().find(|&k| previous[previous.len() - k..].iter().zip(t).all(|((_, p), q)| p == q)).unwrap_or(0)
            }
            (None, false) => s.overlap.min(n.saturating_sub(1)).min(previous.len()),
        };
        let start_of_shared = previous.len() - shared;
        if !previous.is_empty() && shared == 0 {
            return Err(user_error(format!(
                "{}: shares no frame with the previous file (equal --frame-times, or --overlap): chunks cannot be chained without shared frames",
                file.display()
            )));
        }
        for (k, f) in frames.iter_mut().enumerate() {
            f.index = if k < shared { previous[start_of_shared + k].0 } else { first_index + k - shared };
            f.t_us = own.as_ref().map_or(f.index as i64 * window_us, |t| t[k]);
        }
        first_index += n - shared;
        previous = frames.iter().map(|f| (f.index, f.t_us)).collect();
        net_size = frames.first().map(|f| [f.camera.width, f.camera.height]).unwrap_or(net_size);
        loaded.push((file.clone(), frames, maps, shared));
    }
    if let Some(t) = times
        && next_time != t.len()
    {
        return Err(user_error(format!("--frame-times holds {} times but the files have {next_time} frames", t.len())));
    }
    let count = loaded.len();
    for k in 0..count {
        let (file, frames, maps, _) = std::mem::replace(&mut loaded[k], (PathBuf::new(), Vec::new(), None, 0));
        let next_shared = loaded.get(k + 1).map_or(0, |l| l.3);
        let (frames, report) = match &maps {
            Some(m) => choose_poses(frames, m, pose_source, &s.align),
            None => {
                if s.poses == PoseSource::PointMap {
                    return Err(user_error(format!(
                        "{}: --poses point-map needs world_points and world_points_conf in the file (a depth folder has none)",
                        file.display()
                    )));
                }
                // Without point maps auto weighs the head against ICP only.
                choose_poses(frames, &[], pose_source, &s.align)
            }
        };
        pose_source = settle_pose_source(pose_source, &report);
        poses.push(report);
        for f in chainer.push(frames, next_shared).map_err(|e| user_error(format!("{}: {e}", file.display())))? {
            let image = frame_image(&f);
            keep(f, &image)?;
        }
    }
    for f in chainer.finish() {
        let image = frame_image(&f);
        keep(f, &image)?;
    }
    Ok(FilesRun { links: std::mem::take(&mut chainer.links), poses, chunks: count, net_size })
}
