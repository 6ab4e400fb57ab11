//! The flags of `reconstruct`, `batch` and `eval`.

use std::path::PathBuf;

use clap::Args;
use evrecon_core::events::{ColumnOrder, Format, Geometry, TimeUnit};
use evrecon_core::repr::Representation;

use evrecon::pipeline::{GeometrySource, PointsSource};

use super::ReadPolicyArgs;

/// `evrecon reconstruct`.
#[derive(Debug, Args)]
pub struct ReconstructArgs {
    /// A recording (any supported format) or a simulator folder (events.raw|txt + ground truth).
    #[arg(required_unless_present = "predictions", conflicts_with = "predictions")]
    pub input: Option<PathBuf>,
    /// Geometry from files instead of the network (alignment, checks, fusion, meshing and every
    /// export still run): a previous run's predictions.safetensors, or the official VGGT demo's
    /// predictions.npz (depth, depth_conf, extrinsic, intrinsic [, images, world_points,
    /// world_points_conf]), or a folder of per-frame depth (depth/*.npy in metres or 16-bit
    /// *.png in millimetres, poses.txt in TUM format, intrinsics.toml or COLMAP cameras.txt);
    /// several .npz files / folders are chunks, chained as network chunks are (consecutive
    /// files share frames: those with equal times, else --overlap).
    #[arg(long, num_args = 1..)]
    pub predictions: Vec<PathBuf>,
    /// With --predictions of .npz files: the frames' times, one per line in microseconds, per
    /// frame in file order (shared frames listed again in each file); without it frames are
    /// timed by their index x --window-ms, which `eval` cannot match to ground truth.
    #[arg(long, requires = "predictions")]
    pub frame_times: Option<PathBuf>,
    /// Output folder (must not exist unless --force).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Where the geometry comes from: model (the network: --model / --weights, else the
    /// shipped samples/models/eventvggt-world or $EVRECON_MODEL) or gt (a simulator folder's
    /// ground-truth depth and poses, to check fusion and exports).
    #[arg(long, value_enum, default_value_t = GeometrySource::Model)]
    pub geometry: GeometrySource,
    /// Model directory: config.json + weights.safetensors [+ LoRA adapter].
    #[arg(long)]
    pub model: Option<PathBuf>,
    /// A weights file instead of a directory (safetensors or PyTorch .pt, e.g. VGGT-1B's model.pt).
    #[arg(long, conflicts_with = "model")]
    pub weights: Option<PathBuf>,
    /// With --weights: a config.json or the preset `vggt-1b` (default).
    #[arg(long, default_value = "vggt-1b")]
    pub model_config: String,
    /// A PEFT LoRA adapter merged into the weights.
    #[arg(long)]
    pub lora: Option<PathBuf>,
    /// Settings file (TOML, the long flag names with `_`): every setting below can be given
    /// there; flags win.
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Calibration file (as `frames --calib`); a simulator folder's intrinsics.toml is used by default.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Force the recording's format (as `inspect --format`).
    #[arg(long, value_parser = super::parse_format)]
    pub format: Option<Format>,
    /// Sensor size WIDTHxHEIGHT for files that do not store it.
    #[arg(long, value_parser = super::parse_size)]
    pub sensor: Option<Geometry>,
    /// Column order of text files (as `inspect --columns`): auto, txyp, xytp, xypt.
    #[arg(long, default_value = "auto", value_parser = super::parse_columns)]
    pub columns: ColumnOrder,
    /// Time unit of text files (as `inspect --time-unit`): auto, s, us, ns.
    #[arg(long, default_value = "auto", value_parser = super::parse_time_unit)]
    pub time_unit: TimeUnit,
    #[command(flatten)]
    pub read_policy: ReadPolicyArgs,
    /// Window length in milliseconds [50].
    #[arg(long)]
    pub window_ms: Option<f64>,
    /// Event representation (3 channels for the network) [tencode].
    #[arg(long)]
    pub repr: Option<Representation>,
    /// Frames per network chunk [24].
    #[arg(long)]
    pub chunk: Option<usize>,
    /// Frames shared by consecutive chunks [8].
    #[arg(long)]
    pub overlap: Option<usize>,
    /// Network input size WIDTHxHEIGHT (multiples of the patch size) [width = the model's
    /// img_size, height from the sensor's aspect].
    #[arg(long)]
    pub resolution: Option<String>,
    /// Start time (microseconds, the file's clock).
    #[arg(long)]
    pub t_start: Option<i64>,
    /// End time (microseconds, exclusive).
    #[arg(long)]
    pub t_end: Option<i64>,
    /// Drop pixels below this per-frame confidence percentile [50; 0 with --geometry gt].
    #[arg(long)]
    pub conf_percentile: Option<f64>,
    /// Voxel size of the fused cloud (scene units) [scene extent / 1024].
    #[arg(long)]
    pub voxel: Option<f64>,
    /// Geometry source: depth (depth head + cameras) or point-head (the point map) [depth].
    #[arg(long, value_enum)]
    pub points: Option<PointsSource>,
    /// A known metric scale: multiply the network's geometry by this (e.g. true camera height
    /// / predicted height). Without it the output is up to scale.
    #[arg(long)]
    pub scale: Option<f64>,
    /// Worker threads [all cores].
    #[arg(long)]
    pub threads: Option<usize>,
    /// Where the network runs: cpu, cuda or cuda:N (CUDA needs a build with the `cuda`
    /// feature: README, "On a GPU").
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::ComputeDevice,
    /// Number format of the network's Linear layers: auto (bf16 where the CPU has AMX), f32
    /// (parity with the reference), bf16.
    #[arg(long, value_enum, default_value_t = crate::device::DtypeChoice::Auto)]
    pub dtype: crate::device::DtypeChoice,
    /// Write at most this many points into scene.glb (PLY always has all).
    #[arg(long)]
    pub max_points: Option<usize>,
    /// Skip the TSDF mesh.
    #[arg(long)]
    pub no_mesh: bool,
    /// Skip the rerun recording (scene.rrd).
    #[arg(long)]
    pub no_rrd: bool,
    /// Close loops: where the trajectory comes back to a place it saw chunks earlier, fit the
    /// two frames' surfaces (point-to-plane Sim(3) ICP) and spread the error over the chunk
    /// links (Sim(3) pose graph); settings in the `[loops]` table of --config.
    #[arg(long)]
    pub loop_closure: bool,
    /// Feed the network a baseline input instead of the events: zero (all-zero event frames)
    /// or shuffle (each frame's pixels permuted: the same values, no layout). What `eval
    /// --baselines` runs to show whether a model reads its input [none].
    #[arg(long, value_enum)]
    pub input_ablation: Option<evrecon::pipeline::InputAblation>,
    /// Where each frame's camera comes from: head (the camera head, or the pose file),
    /// head-scaled (those rotations and directions of motion with one translation scale per
    /// chunk fitted so that neighbouring frames' depth maps agree: poses in other units than
    /// the depth), point-map (fitted from
    /// the frame's depth onto its point map, as DUSt3R initialises poses; the fitted scale is
    /// a check that the two heads agree), icp (each frame tracked onto the previous one's depth
    /// by point-to-plane ICP from the head's relative pose), or auto (whichever agrees best
    /// with the depth under the multi-view check on the first chunk, kept for the run: mixing
    /// sources between chunks breaks the links) [auto].
    #[arg(long, value_parser = parse_pose_source)]
    pub poses: Option<evrecon_recon::poses::PoseSource>,
    /// Print a JSON summary on stdout.
    #[arg(long)]
    pub json: bool,
    /// Replace the output folder if it exists.
    #[arg(long)]
    pub force: bool,
}

/// `evrecon batch`.
#[derive(Debug, Args)]
pub struct BatchArgs {
    /// Folder of recordings (files in any supported format) and/or simulator folders.
    pub input: PathBuf,
    /// Output folder: one subfolder per recording, summary.json and summary.md.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Skip recordings whose output folder already holds a report.json.
    #[arg(long)]
    pub resume: bool,
    /// Flags passed to every `reconstruct` (after `--`), e.g. `-- --geometry gt --chunk 16`.
    #[arg(last = true)]
    pub reconstruct_args: Vec<String>,
}

/// `evrecon eval`.
#[derive(Debug, Args)]
pub struct EvalArgs {
    /// A `reconstruct` output folder (predictions.safetensors, scene.ply).
    #[arg(long)]
    pub pred: PathBuf,
    /// Ground truth: a simulator folder (depth/, poses.txt, intrinsics.toml, mesh.ply).
    #[arg(long)]
    pub gt: PathBuf,
    /// Largest GT depth evaluated (metres).
    #[arg(long, default_value_t = 80.0)]
    pub max_depth: f32,
    /// Depth scale alignment: none, frame-median, sequence-median, frame-lsq, sequence-lsq.
    #[arg(long, default_value = "sequence-median", value_parser = parse_align)]
    pub align: evrecon_recon::metrics::ScaleAlign,
    /// Distance threshold for precision / recall / F-score (GT units).
    #[arg(long, default_value_t = 0.05)]
    pub tau: f64,
    /// Report the baselines beside the model, on the same frames: the model on all-zero and on
    /// pixel-shuffled event frames (two more `reconstruct` runs with the output's own settings),
    /// the per-pixel depth prior (the model directory's depth_prior.npy, else the mean of the
    /// recording's other frames), static cameras and constant velocity.
    #[arg(long)]
    pub baselines: bool,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

fn parse_pose_source(s: &str) -> Result<evrecon_recon::poses::PoseSource, String> {
    evrecon_recon::poses::PoseSource::parse(s).ok_or_else(|| format!("{s:?}: use head, head-scaled, point-map, icp or auto"))
}

fn parse_align(name: &str) -> Result<evrecon_recon::metrics::ScaleAlign, String> {
    use evrecon_recon::metrics::ScaleAlign;
    Ok(match name {
        "none" => ScaleAlign::None,
        "frame-median" => ScaleAlign::FrameMedian,
        "sequence-median" => ScaleAlign::SequenceMedian,
        "frame-lsq" => ScaleAlign::FrameLsq,
        "sequence-lsq" => ScaleAlign::SequenceLsq,
        other => return Err(format!("{other:?}: use none, frame-median, sequence-median, frame-lsq or sequence-lsq")),
    })
}
