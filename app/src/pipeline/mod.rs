//! The reconstruction pipeline: frames (from the network on a recording, from predictions
//! files, or a simulator folder's ground truth) -> poses -> chunk alignment -> loop closure ->
//! fusion -> mesh -> exports -> report. [`Reconstruction::run`] runs every stage into a
//! folder; each stage is also a method of its own, a function of typed inputs, so that a test
//! or another front end can run, check or replace one.
//!
//! Frames are spilled to a [`FrameStore`] as they are made and every later stage reads them
//! back one at a time: memory does not grow with the recording.

mod files;
mod network;
mod poses;
pub mod progress;
mod settings;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::Context;
use evrecon_core::frame_store::{FrameHeader, FrameSequence, FrameStore};
use evrecon_core::geometry::{FrameGeometry, PointCloud, Trajectory, robust_extent};
use evrecon_core::mesh::TriangleMesh;
use evrecon_core::sim_folder::SimFolder;
use evrecon_export::colmap::{ColmapFormat, build_model, write_model};
use evrecon_export::glb::{GlbContent, write_glb};
use evrecon_export::ply::{PlyEncoding, write_mesh, write_point_cloud};
use evrecon_export::predictions::write_predictions;
use evrecon_model::Vggt;
use evrecon_recon::align::LinkReport;
use evrecon_recon::fusion::{Fusion, FusionOptions, FusionReport, extent_sample};
use evrecon_recon::loops::{CorrectedFrames, LoopReport, chunk_of_frames, close_loops};
use evrecon_recon::tsdf::TsdfVolume;
use serde::Serialize;
use tracing::info;

pub use files::{FilesRun, frame_image, from_prediction_files, is_chunk_input, read_frame_times};
pub use network::{EventInput, damage_warnings, predict_chunk, run_network};
pub use poses::{ChunkPoses, choose_poses, settle_pose_source};
use progress::Progress;
pub use settings::{GeometrySource, InputAblation, MAX_THREADS, PointsSource, Settings};

use crate::error::user_error;

/// Where a run's frames come from.
pub enum GeometryInput<'a> {
    /// A simulator folder's ground-truth depth and poses (no network): checks fusion and exports.
    GroundTruth(&'a SimFolder),
    /// Predictions files (no network): one predictions.safetensors, or VGGT `.npz` chunks /
    /// depth folders with their frame times if known.
    Predictions {
        /// The files, in order.
        files: &'a [PathBuf],
        /// One time (us) per frame of the files, in order.
        frame_times: Option<&'a [i64]>,
    },
    /// The network on a recording.
    Network {
        /// The loaded model.
        model: &'a Vggt,
        /// What the report says about the model (where it came from, its size, precision).
        about: serde_json::Value,
        /// The recording (boxed: a stream's buffers dwarf the other inputs).
        events: Box<EventInput>,
    },
}

impl GeometryInput<'_> {
    /// How error messages about a frame name where it came from.
    fn origin(&self) -> &'static str {
        match self {
            GeometryInput::GroundTruth(_) => "the ground truth",
            GeometryInput::Predictions { .. } => "the predictions file",
            GeometryInput::Network { .. } => "the network's output",
        }
    }

    /// report.json's `geometry_source`.
    fn describe(&self) -> String {
        match self {
            GeometryInput::GroundTruth(_) => "ground truth depth and poses of the simulator folder (no network)".into(),
            GeometryInput::Predictions { files, .. } => {
                format!("predictions files (no network): {}", files.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", "))
            }
            GeometryInput::Network { .. } => "network".into(),
        }
    }

    /// A previous run's predictions.safetensors holds its frames after `--scale`: applying it
    /// again would scale twice.
    fn already_scaled(&self) -> bool {
        matches!(self, GeometryInput::Predictions { files, .. } if !files.iter().any(|p| is_chunk_input(p)))
    }
}

/// The images COLMAP gets: the event frames the network saw (kept in the frame store beside
/// their frames), or a simulator folder's RGB frames.
pub enum ImageSource {
    /// The frame store's images.
    Stored,
    /// One image file per frame, in order.
    Files(Vec<PathBuf>),
}

impl ImageSource {
    /// Writes one PNG per frame into `dir`; returns the file names in frame order.
    fn write(&self, dir: &Path, frames: &FrameStore) -> anyhow::Result<Vec<String>> {
        let mut names = Vec::with_capacity(frames.len());
        for k in 0..frames.len() {
            let f = frames.header(k);
            let name = format!("{:06}.png", f.index);
            let path = dir.join(&name);
            match self {
                ImageSource::Stored => image::save_buffer(&path, &frames.image(k)?, f.camera.width, f.camera.height, image::ColorType::Rgb8)
                    .with_context(|| format!("writing {}", path.display()))?,
                ImageSource::Files(files) => {
                    std::fs::copy(&files[k], &path).with_context(|| format!("copying {} to {}", files[k].display(), path.display()))?;
                }
            }
            names.push(name);
        }
        Ok(names)
    }
}

/// What the frames stage made besides the frames themselves (which are in the store).
pub struct FramesRun {
    /// The checks of every link between consecutive chunks.
    pub links: Vec<LinkReport>,
    /// Per network chunk, where its cameras came from.
    pub poses: Vec<ChunkPoses>,
    /// Events read (0 without a network).
    pub events: u64,
    /// Events the crop to the network's input cut off.
    pub events_outside_frame: u64,
    /// Network chunks (or predictions chunks) read.
    pub chunks: usize,
    /// The sensor size, where known.
    pub sensor: Option<[u32; 2]>,
    /// The network's input size, where there is one.
    pub network_input: Option<[u32; 2]>,
    /// The images COLMAP gets.
    pub images: ImageSource,
}

/// The fused scene: the cloud and the mesh, with what their stages report.
pub struct Scene {
    /// The fused point cloud.
    pub cloud: PointCloud,
    /// The fusion's counters and checks.
    pub fusion: FusionReport,
    /// The TSDF mesh (absent with `mesh = false`).
    pub mesh: Option<TriangleMesh>,
    /// What meshing did.
    pub mesh_report: Option<MeshReport>,
}

/// report.json's `mesh`.
#[derive(Clone, Debug, Serialize)]
pub struct MeshReport {
    /// Allocated TSDF blocks.
    pub blocks: usize,
    /// The observation weight a voxel needs to make the surface.
    pub min_weight: f64,
    /// Triangles of the mesh.
    pub triangles: usize,
    /// Vertices of the mesh.
    pub vertices: usize,
    /// The TSDF voxel size.
    pub voxel: f64,
}

/// Everything a run did: report.json.
#[derive(Serialize)]
pub struct Report {
    /// The evrecon version that wrote it.
    pub evrecon_version: &'static str,
    /// The recording or first predictions file.
    pub input: String,
    /// Where the geometry came from, in words.
    pub geometry_source: String,
    /// The model (absent without a network).
    pub model: Option<serde_json::Value>,
    /// Every setting of the run.
    pub settings: Settings,
    /// The sensor size.
    pub sensor: Option<[u32; 2]>,
    /// The network's input size.
    pub network_input: Option<[u32; 2]>,
    /// Frames fused.
    pub frames: usize,
    /// Network chunks.
    pub chunks: usize,
    /// Events read.
    pub events: u64,
    /// Events the centre crop to the network size cut off.
    pub events_outside_frame: u64,
    /// Seconds per stage.
    pub timings_s: serde_json::Map<String, serde_json::Value>,
    /// The checks of every chunk link.
    pub alignment: Vec<LinkReport>,
    /// Per network chunk, where its cameras came from (`--poses`).
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub poses: Vec<ChunkPoses>,
    /// Loop closure (absent unless asked for).
    #[serde(skip_serializing_if = "Option::is_none")]
    pub loop_closure: Option<LoopReport>,
    /// The fusion's counters and checks.
    pub fusion: FusionReport,
    /// What meshing did.
    pub mesh: Option<MeshReport>,
    /// What unit the outputs are in.
    pub scale: String,
    /// The files written.
    pub outputs: Vec<String>,
    /// Everything the user should know about the run.
    pub warnings: Vec<String>,
}

/// Seconds per stage, summed over the laps a stage makes.
pub struct Stopwatch(serde_json::Map<String, serde_json::Value>, Instant);

impl Stopwatch {
    fn start() -> Self {
        Stopwatch(serde_json::Map::new(), Instant::now())
    }

    /// Adds the time since the last lap to `name`.
    pub fn lap(&mut self, name: &str) {
        let now = Instant::now();
        let s = (now - self.1).as_secs_f64();
        let total = self.0.get(name).and_then(|v| v.as_f64()).unwrap_or(0.0) + s;
        self.0.insert(name.to_string(), total.into());
        self.1 = now;
    }
}

/// Finest TSDF voxel relative to the scene extent (8x the default of 512).
const MAX_TSDF_VOXELS_ACROSS: f64 = 4096.0;

/// What gets written besides the always-written files.
#[derive(Clone, Copy, Debug)]
pub struct ExportOptions {
    /// Write scene.rrd (a rerun recording of every frame).
    pub rrd: bool,
}

/// One reconstruction: its settings, how it shows progress, and what its stages have
/// measured and warned about so far.
pub struct Reconstruction<'p> {
    settings: Settings,
    progress: &'p dyn Progress,
    clock: Stopwatch,
    warnings: Vec<String>,
}

impl<'p> Reconstruction<'p> {
    /// A reconstruction with `settings`, which must be valid ([`Settings::validate`]).
    pub fn new(settings: Settings, progress: &'p dyn Progress) -> Self {
        Reconstruction { settings, progress, clock: Stopwatch::start(), warnings: Vec::new() }
    }

    /// The run's settings.
    pub fn settings(&self) -> &Settings {
        &self.settings
    }

    /// What the stages so far warn about.
    pub fn warnings(&self) -> &[String] {
        &self.warnings
    }

    /// Runs every stage on `input` (the recording or first predictions file, named in
    /// messages and the report), writing every output into `dir` (an empty folder: the caller
    /// stages it and puts it into place). Returns the report, also written as report.json.
    pub fn run(mut self, input: &Path, geometry: GeometryInput, dir: &Path, export: ExportOptions) -> anyhow::Result<Report> {
        let mut store = FrameStore::create(&dir.join(".frames.spill"))?;
        let origin = geometry.describe();
        let model = match &geometry {
            GeometryInput::Network { about, .. } => Some(about.clone()),
            _ => None,
        };
        let from_files = matches!(geometry, GeometryInput::Predictions { .. });
        let frames_run = self.frames(input, geometry, &mut store)?;
        let (corrected, loop_report) = self.close_loops(&store, frames_run.chunks)?;
        let frames: &dyn FrameSequence = match &corrected {
            Some(c) => c,
            None => &store,
        };
        for l in &frames_run.links {
            for f in &l.flags {
                self.warnings.push(format!("chunk link {}->{}: {f}", l.from_chunk, l.to_chunk));
            }
        }
        let scene = self.fuse(frames)?;
        let scene = self.mesh(frames, scene)?;
        let mut outputs = self.export(dir, frames, &store, &frames_run.images, &scene, export)?;
        outputs.push("report.json".into());
        let s = &self.settings;
        let report = Report {
            evrecon_version: env!("CARGO_PKG_VERSION"),
            input: input.display().to_string(),
            geometry_source: origin,
            model,
            sensor: frames_run.sensor,
            network_input: frames_run.network_input,
            frames: frames.len(),
            chunks: frames_run.chunks,
            events: frames_run.events,
            events_outside_frame: frames_run.events_outside_frame,
            timings_s: self.clock.0.clone(),
            alignment: frames_run.links,
            poses: frames_run.poses,
            loop_closure: loop_report,
            fusion: scene.fusion,
            mesh: scene.mesh_report,
            scale: match (s.geometry, s.scale) {
                (GeometrySource::Gt, None) => "metric (ground truth)".into(),
                (_, Some(k)) => format!("metric: the given --scale {k} applied"),
                _ if from_files => "as in the predictions files (chained into the first file's frame)".into(),
                _ => "up to scale: chunk 0's first camera, the network's normalised units (give --scale for metres)".into(),
            },
            outputs,
            warnings: self.warnings.clone(),
            settings: self.settings,
        };
        let json = serde_json::to_string_pretty(&report)?;
        evrecon_export::write_atomic(&dir.join("report.json"), |w| std::io::Write::write_all(w, json.as_bytes()))?;
        drop(corrected);
        drop(store); // removes the spill file before the folder goes into place
        Ok(report)
    }
}

impl Reconstruction<'_> {
    /// The frames stage (with the network, poses and chunk alignment, which run chunk by
    /// chunk as the recording streams): every frame, validated, scaled by `--scale` and aligned
    /// into one world, into `store`, sorted by index.
    pub fn frames(&mut self, input: &Path, geometry: GeometryInput, store: &mut FrameStore) -> anyhow::Result<FramesRun> {
        let s = &self.settings;
        let already_scaled = geometry.already_scaled();
        if already_scaled && s.scale.is_some() {
            self.warnings.push("--scale is not applied to a predictions.safetensors: its frames are as the run that wrote it scaled them".into());
        }
        let scale = s.scale.filter(|_| !already_scaled).map(nalgebra::Similarity3::from_scaling);
        let origin = geometry.origin();
        let mut keep = |mut f: FrameGeometry, image: Option<&[u8]>| -> anyhow::Result<()> {
            // NaN confidences or a non-finite pose mean broken weights or ground truth: say so
            // here, naming the input, rather than fuse garbage.
            f.validate().map_err(|e| user_error(format!("{}: {e} in {origin}", input.display())))?;
            if let Some(g) = &scale {
                evrecon_recon::align::transform_frame(&mut f, g);
            }
            Ok(store.push(&f, image)?)
        };
        let run = match geometry {
            GeometryInput::GroundTruth(sim) => {
                let bar = self.progress.stage("load gt", Some(sim.frames.len() as u64));
                for i in 0..sim.frames.len() {
                    keep(sim.load_frame(i)?, None)?;
                    bar.set_position(i as u64 + 1);
                }
                drop(bar);
                self.clock.lap("load_ground_truth");
                let images: Vec<PathBuf> = sim.frames.iter().map(|f| f.rgb.clone()).collect();
                FramesRun {
                    links: Vec::new(),
                    poses: Vec::new(),
                    events: 0,
                    events_outside_frame: 0,
                    chunks: 0,
                    sensor: Some([sim.camera.width, sim.camera.height]),
                    network_input: None,
                    images: ImageSource::Files(images),
                }
            }
            GeometryInput::Predictions { files, frame_times } => {
                let run = from_prediction_files(files, frame_times, s, &mut self.warnings, &mut |f, image| keep(f, Some(image)))?;
                self.clock.lap("read_predictions");
                FramesRun {
                    links: run.links,
                    poses: run.poses,
                    events: 0,
                    events_outside_frame: 0,
                    chunks: run.chunks,
                    sensor: None,
                    network_input: Some(run.net_size),
                    images: ImageSource::Stored,
                }
            }
            GeometryInput::Network { model, events, .. } => {
                run_network(s, *events, model, self.progress, &mut self.clock, &mut self.warnings, &mut |f, image| keep(f, Some(image)))?
            }
        };
        store.finish_writing()?;
        store.sort_by_index();
        if store.is_empty() {
            return Err(user_error(format!("{}: no frames in the selected time range", input.display())));
        }
        Ok(run)
    }

    /// The loop-closure stage (with `loop_closure` and at least 3 chunks): the chunk
    /// corrections as frames to read instead of the store's, and what the stage found.
    pub fn close_loops<'s>(&mut self, store: &'s FrameStore, chunks: usize) -> anyhow::Result<(Option<CorrectedFrames<'s, FrameStore>>, Option<LoopReport>)> {
        let s = &self.settings;
        if !s.loop_closure {
            return Ok((None, None));
        }
        if chunks < 3 {
            self.warnings.push(format!("loop closure needs at least 3 network chunks; this run has {chunks}"));
            return Ok((None, None));
        }
        let chunk_of = chunk_of_frames(store.len(), s.chunk - s.overlap, chunks);
        let (corrections, report) = close_loops(store, &chunk_of, &s.loops)?;
        let accepted = report.edges.iter().filter(|e| e.accepted).count();
        info!(candidates = report.edges.len(), accepted, "loop closure");
        if accepted == 0 {
            self.warnings.push(format!("loop closure: {} candidate(s), none verified; the trajectory is as chained", report.edges.len()));
        }
        self.clock.lap("loop_closure");
        Ok((Some(CorrectedFrames::new(store, chunk_of, corrections)), Some(report)))
    }

    /// The fusion stage: every frame's pixels through the consistency checks into one cloud.
    pub fn fuse(&mut self, frames: &dyn FrameSequence) -> anyhow::Result<Scene> {
        let s = &self.settings;
        let mut fusion_opts =
            s.fusion.clone().unwrap_or_else(|| if s.geometry == GeometrySource::Gt { FusionOptions::ground_truth() } else { FusionOptions::default() });
        if let Some(p) = s.conf_percentile {
            fusion_opts.conf_percentile = p;
        }
        if s.voxel.is_some() {
            fusion_opts.voxel = s.voxel;
        }
        let bar = self.progress.stage("fuse", Some(frames.len() as u64));
        // The extent sample (every 8th pixel of every 8th row) from every frame up to ~1 M
        // points, from every k-th frame beyond, so it does not grow with the recording.
        let first = frames.header(0).camera;
        let per_frame = (first.width as usize).div_ceil(8) * (first.height as usize).div_ceil(8);
        let frame_step = (frames.len() * per_frame).div_ceil(1_000_000).max(1);
        let mut sample = Vec::new();
        for i in (0..frames.len()).step_by(frame_step) {
            extent_sample(&*frames.frame(i)?, &mut sample);
        }
        let mut fusion = Fusion::new(fusion_opts, robust_extent(sample.into_iter()));
        for i in 0..frames.len() {
            fusion.push(frames.frame(i)?.into_owned());
            bar.set_position(fusion.report().frames as u64);
        }
        let (cloud, fusion) = fusion.finish();
        drop(bar);
        self.clock.lap("fusion");
        info!(points = cloud.len(), "fused");
        if cloud.is_empty() {
            self.warnings.push("the fused cloud is empty: every pixel failed a check (see fusion counters)".into());
        }
        Ok(Scene { cloud, fusion, mesh: None, mesh_report: None })
    }

    /// The mesh stage (unless `mesh = false`): the frames' depth into a TSDF, its surface as
    /// a triangle mesh.
    pub fn mesh(&mut self, frames: &dyn FrameSequence, mut scene: Scene) -> anyhow::Result<Scene> {
        let s = &self.settings;
        if !s.mesh {
            return Ok(scene);
        }
        let extent = scene.fusion.scene_extent.max(1e-9);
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
        let bar = self.progress.stage("mesh", Some(frames.len() as u64));
        for start in (0..frames.len()).step_by(16) {
            let batch = (start..(start + 16).min(frames.len())).map(|i| frames.frame(i).map(|f| f.into_owned())).collect::<Result<Vec<_>, _>>()?;
            vol.integrate_batch(&batch);
            bar.set_position((start + batch.len()) as u64);
        }
        let m = vol.extract_mesh();
        drop(bar);
        scene.mesh_report = Some(MeshReport {
            blocks: vol.block_count(),
            min_weight: vol.min_weight() as f64,
            triangles: m.triangles.len(),
            vertices: m.vertices.len(),
            voxel,
        });
        if m.triangles.is_empty() {
            self.warnings.push("the TSDF mesh is empty (too few agreeing observations)".into());
        }
        scene.mesh = Some(m);
        self.clock.lap("mesh");
        Ok(scene)
    }

    /// The export stage: scene.ply / .glb, mesh.ply / .glb, preview.png, colmap/,
    /// predictions.safetensors, poses.txt and (with `rrd`) scene.rrd, into `dir`. Returns the
    /// names written.
    pub fn export(
        &mut self,
        dir: &Path,
        frames: &dyn FrameSequence,
        store: &FrameStore,
        images: &ImageSource,
        scene: &Scene,
        options: ExportOptions,
    ) -> anyhow::Result<Vec<String>> {
        let s = &self.settings;
        let (cloud, mesh) = (&scene.cloud, scene.mesh.as_ref());
        let extent = scene.fusion.scene_extent.max(1e-9);
        let mut outputs = vec!["scene.ply".to_string()];
        write_point_cloud(&dir.join("scene.ply"), cloud, PlyEncoding::Binary)?;
        if let Some(m) = mesh.filter(|m| !m.triangles.is_empty()) {
            write_mesh(&dir.join("mesh.ply"), m, PlyEncoding::Binary)?;
            write_glb(&dir.join("mesh.glb"), &GlbContent { cloud: None, mesh: Some(m), cameras: &[], frustum_size: 0.0, max_points: None })?;
            outputs.push("mesh.ply".into());
            outputs.push("mesh.glb".into());
        }
        let headers: Vec<FrameHeader> = (0..frames.len()).map(|i| frames.header(i)).collect();
        let content = GlbContent { cloud: Some(cloud), mesh, cameras: &headers, frustum_size: 0.03 * extent, max_points: s.max_points };
        write_glb(&dir.join("scene.glb"), &content)?;
        outputs.push("scene.glb".into());
        evrecon_export::preview::write_preview(&dir.join("preview.png"), cloud, Some(&*frames.frame(0)?), 960, 540)?;
        outputs.push("preview.png".into());
        let colmap = dir.join("colmap");
        std::fs::create_dir_all(colmap.join("images")).with_context(|| format!("creating {}", colmap.display()))?;
        let names = images.write(&colmap.join("images"), store)?;
        let colmap_cloud = subsample(cloud, 200_000);
        write_model(&colmap, &build_model(frames, &names, &colmap_cloud)?, ColmapFormat::Text)?;
        outputs.push("colmap/".into());
        write_predictions(&dir.join("predictions.safetensors"), frames, if s.geometry == GeometrySource::Gt { "ground-truth" } else { "model" })?;
        outputs.push("predictions.safetensors".into());
        let trajectory = Trajectory { poses: headers.iter().map(|f| (f.t_us, f.cam_from_world)).collect() };
        evrecon_export::write_atomic(&dir.join("poses.txt"), |w| std::io::Write::write_all(w, trajectory.to_tum().as_bytes()))?;
        outputs.push("poses.txt".into());
        if options.rrd {
            let bar = self.progress.stage("frames to scene.rrd", None);
            evrecon_export::rrd::write_rrd(&dir.join("scene.rrd"), frames, Some(cloud), mesh, (scene.fusion.voxel.max(extent / 2048.0) * 0.5) as f32)?;
            drop(bar);
            outputs.push("scene.rrd".into());
        }
        self.clock.lap("export");
        Ok(outputs)
    }
}

/// Every k-th point so that at most `max` remain (COLMAP tracks cost points x frames).
fn subsample(cloud: &PointCloud, max: usize) -> PointCloud {
    let step = cloud.len().div_ceil(max.max(1)).max(1);
    let keep: Vec<bool> = (0..cloud.len()).map(|i| i.is_multiple_of(step)).collect();
    let mut c = cloud.clone();
    c.retain_mask(&keep);
    c
}
