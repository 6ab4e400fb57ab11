//! Every flag of every subcommand, defined once, one file per group of commands; the doc
//! comments are the `--help` text. This file: the command line itself and the input flags
//! every reader command shares.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use evrecon_core::events::{ColumnOrder, Format, Geometry, MAX_SENSOR_SIDE, TimeUnit};

mod model;
mod reconstruct;
mod recordings;
mod train;

pub use model::*;
pub use reconstruct::*;
pub use recordings::*;
pub use train::*;

/// Event-camera recordings to 3D with EventVGGT: depth, camera poses, fused point clouds and
/// meshes, written as files other tools open. Runs offline, with no screen.
#[derive(Debug, Parser)]
#[command(name = "evrecon", version, propagate_version = true)]
pub struct Cli {
    /// Print nothing but errors (no progress bars, no summary).
    #[arg(long, short, global = true)]
    pub quiet: bool,
    /// More log output (-v info, -vv debug); EVRECON_LOG overrides.
    #[arg(long, short, global = true, action = clap::ArgAction::Count)]
    pub verbose: u8,
    #[command(subcommand)]
    pub command: Command,
}

/// The subcommands.
#[derive(Debug, Subcommand)]
pub enum Command {
    /// Describe a recording: format, sensor size, event count, time span, polarity counts,
    /// event rate, and everything the decoder skipped.
    Inspect(InspectArgs),
    /// Cut a recording into time windows and write each as an event frame: PNGs to look at
    /// and one safetensors file of model input.
    Frames(FramesArgs),
    /// Simulate an event camera in a procedural or loaded scene, with ground truth (depth,
    /// poses, intrinsics, mesh): writes a simulator folder.
    Simulate(SimulateArgs),
    /// Run, inspect or feed the VGGT / EventVGGT network on its own (one chunk of frames).
    /// The track head is not included: it needs query points and is not used for
    /// reconstruction.
    #[command(subcommand)]
    Model(ModelCommand),
    /// The whole job: a recording (or a simulator folder) to event frames, network chunks,
    /// aligned trajectory, fused point cloud and mesh, written as PLY, GLB, rerun .rrd,
    /// COLMAP, predictions.safetensors, poses.txt and report.json.
    Reconstruct(Box<ReconstructArgs>),
    /// Reconstruct every recording (and simulator folder) in a folder, one output folder and
    /// report each plus a summary table; a failure in one does not stop the others.
    Batch(BatchArgs),
    /// Compare a `reconstruct` output with ground truth (a simulator folder): depth,
    /// trajectory, geometry and temporal metrics.
    Eval(EvalArgs),
    /// Train a (small) VGGT-architecture teacher from scratch on simulator RGB frames with
    /// their ground-truth depth, cameras and points (VGGT's losses). Only needed because no
    /// VGGT-1B weights can be had here: with them, distil from VGGT-1B directly.
    TrainTeacher(TrainTeacherArgs),
    /// Distil an event student from a frozen RGB teacher as EventVGGT does (CMFM + STFD +
    /// TCD), with LoRA (r 16, alpha 32) or full fine-tuning; writes the adapter and/or a model
    /// directory `reconstruct --model` loads.
    Distill(DistillArgs),
}

/// How to read a recording (shared by every subcommand that reads one).
#[derive(Debug, Args, Clone)]
pub struct InputArgs {
    /// The recording (EVT3/EVT2 .raw, .dat, .aedat4, .aedat, DSEC/MVSEC/Monash .h5,
    /// .txt/.csv, N-MNIST .bin, .npy/.npz), or a simulator folder (its events file).
    pub file: PathBuf,
    /// Force the format instead of detecting it: evt3, evt2, dat, aedat4, aedat2, dsec, mvsec,
    /// monash, text, nmnist, npy, npz.
    #[arg(long, value_parser = parse_format)]
    pub format: Option<Format>,
    /// Sensor size WIDTHxHEIGHT, for files that do not store it (or to override the header).
    #[arg(long, value_parser = parse_size)]
    pub sensor: Option<Geometry>,
    /// The old name of --sensor here (before `reconstruct --geometry` meant model or gt):
    /// accepted with a warning, since scripts use it.
    #[arg(long = "geometry", hide = true, value_parser = parse_size)]
    pub geometry_renamed: Option<Geometry>,
    /// Column order of text files: auto (from a header row, else t x y p), txyp, xytp, xypt.
    #[arg(long, default_value = "auto", value_parser = parse_columns)]
    pub columns: ColumnOrder,
    /// Time unit of text files: auto (seconds if the value has a decimal point), s, us, ns.
    #[arg(long, default_value = "auto", value_parser = parse_time_unit)]
    pub time_unit: TimeUnit,
    #[command(flatten)]
    pub read_policy: ReadPolicyArgs,
}

/// The value of a flag that was renamed: the new spelling, else the old one with a warning
/// (users have scripts); both at once is an error.
pub fn renamed<T: Clone>(new: &Option<T>, old: &Option<T>, new_name: &str, old_name: &str) -> anyhow::Result<Option<T>> {
    match (new, old) {
        (Some(_), Some(_)) => Err(crate::user_error(format!("{old_name} is the old name of {new_name}: give {new_name} alone"))),
        (None, Some(v)) => {
            tracing::warn!("{old_name} is deprecated here: it is now {new_name} (the old spelling will go in a later release)");
            Ok(Some(v.clone()))
        }
        (v, None) => Ok(v.clone()),
    }
}

/// How a damaged recording is read: stretches without events (a paused recording, a corrupt
/// timestamp; the work stays bounded by the events, not by their timestamps) and a file cut
/// off mid-write.
#[derive(Debug, Args, Clone)]
pub struct ReadPolicyArgs {
    /// A recording cut off mid-write (ending inside a record or packet) is an error; without
    /// it, the complete events before the cut are read and the cut is reported.
    #[arg(long)]
    pub strict: bool,
    /// Skip stretches without events longer than --max-gap-s (and forward jumps of any size)
    /// instead of stopping with an error; the skipped gaps are reported.
    #[arg(long)]
    pub skip_gaps: bool,
    /// The longest stretch without events, in seconds, that is cut into empty windows.
    #[arg(long, default_value_t = 10.0)]
    pub max_gap_s: f64,
}

impl ReadPolicyArgs {
    /// The windows' gap policy.
    pub fn policy(&self) -> anyhow::Result<evrecon_core::repr::GapPolicy> {
        use evrecon_core::repr::GapPolicy;
        if !(self.max_gap_s > 0.0 && self.max_gap_s <= 1e9) {
            return Err(crate::user_error(format!("--max-gap-s {}: must be a number of seconds in (0, 1e9]", self.max_gap_s)));
        }
        let max_empty_us = (self.max_gap_s * 1e6).round() as i64;
        Ok(if self.skip_gaps { GapPolicy::Skip { max_empty_us } } else { GapPolicy::Fail { max_empty_us } })
    }

    /// The largest forward step between events the reader accepts: any with --skip-gaps (the
    /// windows skip it), else the library's default.
    pub fn max_forward_gap_us(&self) -> i64 {
        if self.skip_gaps { i64::MAX } else { evrecon_core::events::DEFAULT_MAX_FORWARD_GAP_US }
    }
}

impl InputArgs {
    /// The library's open options for these flags.
    pub fn open_options(&self) -> anyhow::Result<evrecon_core::events::OpenOptions> {
        use evrecon_core::events::{OpenOptions, TextOptions};
        Ok(OpenOptions {
            format: self.format,
            geometry: renamed(&self.sensor, &self.geometry_renamed, "--sensor", "--geometry")?,
            text: TextOptions { columns: self.columns, time_unit: self.time_unit },
            max_forward_gap_us: self.read_policy.max_forward_gap_us(),
            strict: self.read_policy.strict,
            ..OpenOptions::default()
        })
    }

    /// Opens the recording.
    pub fn open(&self) -> anyhow::Result<evrecon_core::events::EventStream> {
        // A simulator folder stands for its events file, with its intrinsics' sensor size
        // (a text events file does not store it).
        if evrecon_core::sim_folder::SimFolder::is_sim_folder(&self.file) {
            let sim = evrecon_core::sim_folder::SimFolder::open(&self.file)?;
            let inner = InputArgs {
                file: sim.events_file()?,
                sensor: renamed(&self.sensor, &self.geometry_renamed, "--sensor", "--geometry")?
                    .or(Geometry::checked(sim.camera.width.into(), sim.camera.height.into())),
                geometry_renamed: None,
                ..self.clone()
            };
            return inner.open();
        }
        Ok(evrecon_core::events::open_with(&self.file, &self.open_options()?)?)
    }
}

/// `--format`: a format's name or alias.
pub(crate) fn parse_format(name: &str) -> Result<Format, String> {
    Format::from_name(name).ok_or_else(|| format!("{name:?}: use one of {}", Format::ALL.map(|f| f.name()).join(", ")))
}

/// A size flag, `WIDTHxHEIGHT` (`--sensor`, `frames --resolution`).
pub(crate) fn parse_size(s: &str) -> Result<Geometry, String> {
    Geometry::parse(s).ok_or_else(|| format!("{s:?} is not WIDTHxHEIGHT (two sides from 1 to {MAX_SENSOR_SIDE})"))
}

/// `--columns`.
pub(crate) fn parse_columns(s: &str) -> Result<ColumnOrder, String> {
    ColumnOrder::from_name(s).ok_or_else(|| format!("{s:?}: use auto, txyp, xytp or xypt"))
}

/// `--time-unit`.
pub(crate) fn parse_time_unit(s: &str) -> Result<TimeUnit, String> {
    TimeUnit::from_name(s).ok_or_else(|| format!("{s:?}: use auto, s, us or ns"))
}
