//! The settings of a reconstruction: every one typed, with its default, and checked in one
//! place ([`Settings::validate`]) so that a bad value from a flag or a settings file is an
//! error naming it, never a panic deep in a stage.

use evrecon_core::repr::Representation;
use evrecon_recon::align::AlignOptions;
use evrecon_recon::fusion::FusionOptions;
use evrecon_recon::loops::LoopOptions;
use evrecon_recon::poses::PoseSource;
use evrecon_recon::tsdf::TsdfOptions;
use serde::{Deserialize, Serialize};

use crate::error::UserError;

/// The most worker threads a setting may ask for.
pub const MAX_THREADS: usize = 1024;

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

impl InputAblation {
    /// The name flags and settings files use.
    pub fn name(self) -> &'static str {
        match self {
            InputAblation::None => "none",
            InputAblation::Zero => "zero",
            InputAblation::Shuffle => "shuffle",
        }
    }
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
    /// Where the cameras come from (head, head-scaled, point-map, icp, auto).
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

impl Settings {
    /// Checks every value; `origin` names where the settings came from (the settings files
    /// or "the flags") in the message of a bad table value.
    pub fn validate(&self, origin: &str) -> Result<(), UserError> {
        let s = self;
        let fail = |msg: String| Err(UserError(msg));
        // Windows are whole microseconds: a length that rounds to 0 would never advance.
        if !((0.001..=3.6e6).contains(&s.window_ms)) {
            return fail(format!("--window-ms {}: must be a number of milliseconds in [0.001, 3600000]", s.window_ms));
        }
        if s.chunk < 2 || s.overlap == 0 || s.overlap >= s.chunk {
            return fail(format!("--chunk {} / --overlap {}: need chunk >= 2 and 1 <= overlap < chunk", s.chunk, s.overlap));
        }
        if let Some(p) = s.conf_percentile
            && !(0.0..100.0).contains(&p)
        {
            return fail(format!("--conf-percentile {p} must be in [0, 100)"));
        }
        if let Some(k) = s.scale
            && !(k > 0.0 && k.is_finite())
        {
            return fail(format!("--scale {k} must be a positive number"));
        }
        if let Some(v) = s.voxel
            && !(v >= 0.0 && v.is_finite())
        {
            return fail(format!("--voxel {v} must be >= 0 (0 = no downsampling)"));
        }
        if s.threads == Some(0) {
            return fail("--threads 0: give at least 1 (leave it out for all cores)".into());
        }
        // rayon starts every thread asked for: 2^64 - 1 of them drove a machine's load to thousands.
        if let Some(n) = s.threads.filter(|n| *n > MAX_THREADS) {
            return fail(format!("--threads {n}: at most {MAX_THREADS} (leave it out for all cores)"));
        }
        if let Some(r) = &s.resolution
            && evrecon_core::events::Geometry::parse(r).is_none()
        {
            return fail(format!("--resolution {r:?} (resolution in a settings file): not WIDTHxHEIGHT"));
        }
        if s.max_points == Some(0) {
            return fail("--max-points 0: give at least 1 (leave it out for no cap)".into());
        }
        // The tables: a bad value names its setting and where it came from.
        let tables = [s.align.validate(), s.loops.validate(), s.tsdf.validate(), s.fusion.as_ref().map_or(Ok(()), |f| f.validate())];
        if let Some(e) = tables.into_iter().find_map(Result::err) {
            return fail(format!("{origin}: {e}"));
        }
        Ok(())
    }
}
