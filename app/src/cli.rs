//! Every flag of every subcommand, defined once; the doc comments are the `--help` text.

use std::path::PathBuf;

use clap::{Args, Parser, Subcommand};
use evrecon_core::repr::Representation;

use evrecon::pipeline::{GeometrySource, PointsSource};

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

/// Flags every training run shares.
#[derive(Debug, Args)]
pub struct TrainRunArgs {
    /// Training data: simulator folders (RGB frames at the event window rate: `simulate --fps
    /// 20` for 50 ms windows), or folders holding them.
    #[arg(long, required = true, num_args = 1..)]
    pub data: Vec<PathBuf>,
    /// Held-out simulator folders to evaluate on at the end (depth metrics and ATE).
    #[arg(long, num_args = 1..)]
    pub eval: Vec<PathBuf>,
    /// Run folder: checkpoints, losses.csv, losses.png, eval.json and the trained model.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Continue the run in --out from its last checkpoint (same data and flags).
    #[arg(long)]
    pub resume: bool,
    /// Optimizer steps.
    #[arg(long, default_value_t = 2000)]
    pub steps: usize,
    /// Stop this session after this step (checkpoint written); `--resume` continues. For
    /// long runs split across sessions; the schedule still follows --steps.
    #[arg(long)]
    pub stop_after: Option<usize>,
    /// Frames per training sequence (the paper: 24).
    #[arg(long, default_value_t = 24)]
    pub frames: usize,
    /// Frames between consecutive training sequences of a recording.
    #[arg(long, default_value_t = 4)]
    pub stride: usize,
    /// Peak learning rate (AdamW).
    #[arg(long, default_value_t = 1e-4)]
    pub lr: f64,
    /// AdamW weight decay.
    #[arg(long, default_value_t = 0.01)]
    pub weight_decay: f64,
    /// Clip the global gradient norm to this (0: off).
    #[arg(long, default_value_t = 1.0)]
    pub clip: f64,
    /// Linear warm-up steps (then cosine decay to 10 %).
    #[arg(long, default_value_t = 100)]
    pub warmup: usize,
    /// Seed of initialisation, sequence order and CMFM frame choice.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Steps between checkpoints.
    #[arg(long, default_value_t = 250)]
    pub checkpoint_every: usize,
    /// Event window (ms) paired with each RGB frame.
    #[arg(long, default_value_t = 50.0)]
    pub window_ms: f64,
    /// Event representation of the student's input (3 channels: tencode or tencode-raw).
    #[arg(long, default_value = "tencode")]
    pub repr: Representation,
    /// Store the final weights as f16 (half the size; loads as f32).
    #[arg(long)]
    pub half: bool,
    /// Worker threads (0: all cores).
    #[arg(long, default_value_t = 0)]
    pub threads: usize,
    /// Where training runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::ComputeDevice,
    /// Mirror half of the training sequences left-right (images, events, depth and poses), so
    /// that depth cannot be learnt from pixel position alone.
    #[arg(long)]
    pub mirror: bool,
    /// Turn half of the training sequences upside down (images, events, depth and poses):
    /// with --mirror, every sequence is seen in four orientations.
    #[arg(long)]
    pub flip_vertical: bool,
    /// Swap the event polarities of half of the training sequences (a scene of inverted
    /// contrast), so that depth cannot be learnt from one contrast sign.
    #[arg(long)]
    pub swap_polarity: bool,
    /// Weight of the camera-geometry losses of the supervised terms (pi3's: world points
    /// composed from the predicted depth and poses, all-pairs relative poses, one fitted scale
    /// shared by points and translations, which ties the translation to the depth); 0 = off.
    /// In `distill` they join the --supervised terms. [0]
    #[arg(long)]
    pub geometry_weight: Option<f64>,
    /// The old name of --geometry-weight (`reconstruct --geometry` says model or gt): accepted
    /// with a warning.
    #[arg(long = "geometry", hide = true)]
    pub geometry_renamed: Option<f64>,
    /// Weight of the relative-translation term inside --geometry-weight (pi3: 100).
    #[arg(long, default_value_t = 100.0)]
    pub relative_translation: f64,
}

/// `evrecon train-teacher`.
#[derive(Debug, Args)]
pub struct TrainTeacherArgs {
    #[command(flatten)]
    pub run: TrainRunArgs,
    /// Architecture: a config.json or the preset `evrecon-small`.
    #[arg(long, default_value = "evrecon-small")]
    pub model_config: String,
    /// Camera loss weight.
    #[arg(long, default_value_t = 5.0)]
    pub camera_weight: f64,
    /// Huber threshold of the camera loss, which is divided by it: 1 is VGGT's loss; small
    /// (e.g. 0.02) is smooth L1, which keeps small translations from being learnt too short.
    #[arg(long, default_value_t = 1.0)]
    pub camera_delta: f64,
    /// Start from this model directory's weights (config.json + weights) instead of a random
    /// initialisation (fine-tuning); its config replaces --model-config.
    #[arg(long)]
    pub init: Option<PathBuf>,
    /// Depth loss weight.
    #[arg(long, default_value_t = 1.0)]
    pub depth_weight: f64,
    /// Point-map loss weight.
    #[arg(long, default_value_t = 1.0)]
    pub point_weight: f64,
    /// Confidence regulariser alpha.
    #[arg(long, default_value_t = 0.2)]
    pub conf_alpha: f64,
}

/// `evrecon distill`.
#[derive(Debug, Args)]
pub struct DistillArgs {
    #[command(flatten)]
    pub run: TrainRunArgs,
    /// The frozen RGB teacher: a model directory (config.json + weights.safetensors), e.g.
    /// VGGT-1B converted, or a `train-teacher` run's `model/`. The student starts from its
    /// weights; with every distillation weight 0 (--cmfm 0 --stfd 0 --tcd 0, --camera 0) it
    /// is only that starting point and is never run (supervised training of the student).
    #[arg(long)]
    pub teacher: PathBuf,
    /// Train every weight of the student (small models) instead of a LoRA adapter.
    #[arg(long)]
    pub full: bool,
    /// LoRA rank.
    #[arg(long, default_value_t = 16)]
    pub rank: usize,
    /// LoRA alpha.
    #[arg(long, default_value_t = 32.0)]
    pub alpha: f64,
    /// With LoRA: also write `merged/`, a model directory with the adapter merged.
    #[arg(long)]
    pub merged: bool,
    /// Fraction of frames whose RGB features CMFM replaces by event features.
    #[arg(long, default_value_t = 0.25)]
    pub mix_rate: f64,
    /// CMFM weight.
    #[arg(long, default_value_t = 1.0)]
    pub cmfm: f64,
    /// STFD weight.
    #[arg(long, default_value_t = 0.1)]
    pub stfd: f64,
    /// TCD weight.
    #[arg(long, default_value_t = 0.2)]
    pub tcd: f64,
    /// Camera distillation weight (not in the paper; 0 = the paper's losses).
    #[arg(long, default_value_t = 0.0)]
    pub camera: f64,
    /// Huber threshold of the camera term (divided by it; 1 = VGGT's loss, small = smooth L1).
    #[arg(long, default_value_t = 1.0)]
    pub camera_delta: f64,
    /// Weight of VGGT's supervised losses (camera x5, depth, points) on the student's own
    /// predictions from the events against the simulator's ground truth (not in the paper,
    /// which has no ground truth; 0 = the paper's losses).
    #[arg(long, default_value_t = 0.0)]
    pub supervised: f64,
    /// Weight of the camera term inside the supervised losses (VGGT's: 5).
    #[arg(long, default_value_t = 5.0)]
    pub supervised_camera: f64,
    /// Give the student's camera head an attention pooling over each frame's patch tokens with
    /// this many heads (0: the teacher's camera head unchanged; needs --full). The pooling
    /// starts silent, so the first step computes what the teacher does.
    #[arg(long, default_value_t = 0)]
    pub camera_patch_pool: usize,
    /// CMFM confidence regulariser alpha.
    #[arg(long, default_value_t = 0.2)]
    pub conf_alpha: f64,
}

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
    /// shipped samples/models/eventvggt-small or $EVRECON_MODEL) or gt (a simulator folder's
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
    #[arg(long)]
    pub format: Option<String>,
    /// Sensor size WIDTHxHEIGHT for files that do not store it.
    #[arg(long)]
    pub sensor: Option<String>,
    /// Column order of text files (as `inspect --columns`): auto, txyp, xytp, xypt.
    #[arg(long, default_value = "auto")]
    pub columns: String,
    /// Time unit of text files (as `inspect --time-unit`): auto, s, us, ns.
    #[arg(long, default_value = "auto")]
    pub time_unit: String,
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
    /// Where each frame's camera comes from: head (the camera head), point-map (fitted from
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

/// `evrecon model ...`.
#[derive(Debug, Subcommand)]
pub enum ModelCommand {
    /// Run the network on a [S,3,H,W] tensor in [0,1] (H, W multiples of 14) and write
    /// pose_enc, depth, depth_conf, world_points, world_points_conf, extrinsic, intrinsic.
    Run(ModelRunArgs),
    /// The reference preprocessing of images (PIL bicubic, crop or pad to 518): writes
    /// `images` [S,3,H,W].
    Preprocess(ModelPreprocessArgs),
    /// Print a model's config, parameter count and dtype.
    Info(ModelSourceArgs),
    /// Time the network's forward pass with random weights (any architecture, any device).
    Bench(ModelBenchArgs),
}

/// Where the weights come from.
#[derive(Debug, Args, Clone)]
pub struct ModelSourceArgs {
    /// Model directory: config.json + weights.safetensors [+ adapter_model.safetensors and
    /// adapter_config.json, a LoRA merged at load time].
    #[arg(long, required_unless_present = "weights")]
    pub model: Option<PathBuf>,
    /// A weights file instead of a directory (safetensors, or a PyTorch .pt state dict such
    /// as facebook/VGGT-1B's model.pt).
    #[arg(long, conflicts_with = "model")]
    pub weights: Option<PathBuf>,
    /// With --weights: a config.json, or the preset name `vggt-1b` (the default).
    #[arg(long, requires = "weights")]
    pub model_config: Option<String>,
    /// The old name of --model-config (`--config` is a settings file in `reconstruct`):
    /// accepted with a warning.
    #[arg(long = "config", hide = true, requires = "weights")]
    pub config_renamed: Option<String>,
    /// A PEFT LoRA adapter (adapter_model.safetensors; r and alpha from adapter_config.json
    /// beside it, default r=16 alpha=32), merged into the weights.
    #[arg(long)]
    pub lora: Option<PathBuf>,
}

/// `evrecon model run`.
#[derive(Debug, Args)]
pub struct ModelRunArgs {
    #[command(flatten)]
    pub source: ModelSourceArgs,
    /// Input safetensors file.
    #[arg(long)]
    pub input: PathBuf,
    /// Tensor name in the input file.
    #[arg(long, default_value = "images")]
    pub key: String,
    /// Output safetensors file.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Where the network runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::ComputeDevice,
    /// Number format of the network's Linear layers: auto (bf16 where the CPU has AMX), f32
    /// (parity with the reference), bf16.
    #[arg(long, value_enum, default_value_t = crate::device::DtypeChoice::Auto)]
    pub dtype: crate::device::DtypeChoice,
}

/// `evrecon model bench`.
#[derive(Debug, Args)]
pub struct ModelBenchArgs {
    /// The architecture: a config.json or a preset (`vggt-1b`, `evrecon-small`; default
    /// vggt-1b); the weights are random (a timing needs no trained model).
    #[arg(long)]
    pub model_config: Option<String>,
    /// The old name of --model-config: accepted with a warning.
    #[arg(long = "config", hide = true)]
    pub config_renamed: Option<String>,
    /// Frames in the sequence.
    #[arg(long, default_value_t = 2)]
    pub frames: usize,
    /// Input height and width (multiples of the patch size, 14).
    #[arg(long, num_args = 2, value_names = ["H", "W"], default_values_t = [518, 518])]
    pub size: Vec<usize>,
    /// Timed forward passes after one warm-up; the best is reported.
    #[arg(long, default_value_t = 3)]
    pub repeat: usize,
    /// Where the network runs: cpu, cuda or cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: crate::device::ComputeDevice,
    /// Number format of the network's Linear layers: auto (bf16 where the CPU has AMX), f32
    /// (parity with the reference), bf16.
    #[arg(long, value_enum, default_value_t = crate::device::DtypeChoice::Auto)]
    pub dtype: crate::device::DtypeChoice,
    /// Also write the result as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
    /// With a precision other than f32: run once more in f32 and report the relative L2
    /// error of depth, world points and pose encoding against it.
    #[arg(long)]
    pub against_f32: bool,
}

/// `evrecon model preprocess`.
#[derive(Debug, Args)]
pub struct ModelPreprocessArgs {
    /// Image files (PNG, JPEG), in sequence order: the first is the reference frame.
    #[arg(long, required = true, num_args = 1..)]
    pub images: Vec<PathBuf>,
    /// crop (width 518, centre-crop tall images) or pad (long side 518, white padding).
    #[arg(long, default_value = "crop")]
    pub mode: String,
    /// Output safetensors file.
    #[arg(long, short)]
    pub out: PathBuf,
}

/// How to read a recording (shared by every subcommand that reads one).
#[derive(Debug, Args, Clone)]
pub struct InputArgs {
    /// The recording (EVT3/EVT2 .raw, .dat, .aedat4, .aedat, DSEC/MVSEC/Monash .h5,
    /// .txt/.csv, N-MNIST .bin, .npy/.npz), or a simulator folder (its events file).
    pub file: PathBuf,
    /// Force the format instead of detecting it: evt3, evt2, dat, aedat4, aedat2, dsec, mvsec,
    /// monash, text, nmnist, npy, npz.
    #[arg(long)]
    pub format: Option<String>,
    /// Sensor size WIDTHxHEIGHT, for files that do not store it (or to override the header).
    #[arg(long)]
    pub sensor: Option<String>,
    /// The old name of --sensor here (before `reconstruct --geometry` meant model or gt):
    /// accepted with a warning, since scripts use it.
    #[arg(long = "geometry", hide = true)]
    pub geometry_renamed: Option<String>,
    /// Column order of text files: auto (from a header row, else t x y p), txyp, xytp, xypt.
    #[arg(long, default_value = "auto")]
    pub columns: String,
    /// Time unit of text files: auto (seconds if the value has a decimal point), s, us, ns.
    #[arg(long, default_value = "auto")]
    pub time_unit: String,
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

/// `evrecon inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `evrecon frames`.
#[derive(Debug, Args)]
pub struct FramesArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output folder (must not exist unless --force): frames/NNNNNN.png and frames.safetensors.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Window length in milliseconds.
    #[arg(long, default_value_t = 50.0)]
    pub window_ms: f64,
    /// Event representation: tencode (from the 5-bin voxel grid; the model's input),
    /// tencode-raw, voxel (5 bins), histogram, stacked.
    #[arg(long, default_value = "tencode")]
    pub repr: Representation,
    /// Calibration file (ECD calib.txt, DSEC cam_to_cam.yaml, Kalibr yaml, COLMAP cameras.txt, evrecon TOML):
    /// events are undistorted through a lookup table before binning.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Frame size WIDTHxHEIGHT (e.g. 504x252, multiples of 14 for the network): the sensor is
    /// resized to cover it and centre-cropped. Default: the sensor size.
    #[arg(long)]
    pub resolution: Option<String>,
    /// Windows ending at these timestamps (a text file, one time in microseconds per line,
    /// first column), instead of back-to-back windows.
    #[arg(long)]
    pub frame_times: Option<PathBuf>,
    /// Start time in microseconds (absolute, as the file's clock).
    #[arg(long)]
    pub t_start: Option<i64>,
    /// End time in microseconds (exclusive).
    #[arg(long)]
    pub t_end: Option<i64>,
    /// Skip the PNGs (write only the safetensors file).
    #[arg(long)]
    pub no_png: bool,
    /// Replace the output folder if it exists.
    #[arg(long)]
    pub force: bool,
}

impl ModelSourceArgs {
    /// The architecture of --weights: --model-config (or its old name), else `vggt-1b`.
    pub fn architecture(&self) -> anyhow::Result<String> {
        Ok(renamed(&self.model_config, &self.config_renamed, "--model-config", "--config")?.unwrap_or_else(|| "vggt-1b".into()))
    }
}

impl ModelBenchArgs {
    /// The architecture timed: --model-config (or its old name), else `vggt-1b`.
    pub fn architecture(&self) -> anyhow::Result<String> {
        Ok(renamed(&self.model_config, &self.config_renamed, "--model-config", "--config")?.unwrap_or_else(|| "vggt-1b".into()))
    }
}

impl InputArgs {
    /// The library's open options for these flags.
    pub fn open_options(&self) -> anyhow::Result<evrecon_core::events::OpenOptions> {
        use evrecon_core::events::{ColumnOrder, Format, Geometry, OpenOptions, TextOptions, TimeUnit};
        let names = || Format::ALL.map(|f| f.name()).join(", ");
        let format = match &self.format {
            Some(f) => Some(Format::from_name(f).ok_or_else(|| crate::user_error(format!("unknown --format {f:?}; use one of {}", names())))?),
            None => None,
        };
        let geometry = match renamed(&self.sensor, &self.geometry_renamed, "--sensor", "--geometry")? {
            Some(g) => Some(Geometry::parse(&g).ok_or_else(|| crate::user_error(format!("--sensor {g:?} is not WIDTHxHEIGHT")))?),
            None => None,
        };
        let columns =
            ColumnOrder::from_name(&self.columns).ok_or_else(|| crate::user_error(format!("--columns {:?}: use auto, txyp, xytp or xypt", self.columns)))?;
        let time_unit =
            TimeUnit::from_name(&self.time_unit).ok_or_else(|| crate::user_error(format!("--time-unit {:?}: use auto, s, us or ns", self.time_unit)))?;
        Ok(OpenOptions {
            format,
            geometry,
            text: TextOptions { columns, time_unit },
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
                    .or_else(|| Some(format!("{}x{}", sim.camera.width, sim.camera.height))),
                geometry_renamed: None,
                ..self.clone()
            };
            return inner.open();
        }
        Ok(evrecon_core::events::open_with(&self.file, &self.open_options()?)?)
    }
}

/// `evrecon simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scene: a procedural family (street, orbit, room, clutter; random draws one and every
    /// parameter from the seed), street-v1 / orbit-v1 (the first layouts, which the shipped
    /// samples were made from), or a mesh file (PLY / OBJ / glTF / GLB with vertex colours or
    /// a noise texture).
    #[arg(long, default_value = "street")]
    pub scene: String,
    /// Camera motion in a procedural scene: forward, sideways, turning, handheld, orbit or
    /// random (drawn from the seed); default: the family's own (street forward, orbit orbit,
    /// room handheld, clutter sideways; random: drawn).
    #[arg(long)]
    pub motion: Option<String>,
    /// Seed of layout, textures, trajectory noise and sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seconds to simulate.
    #[arg(long, default_value_t = 2.0)]
    pub duration: f64,
    /// Output folder (must not exist unless --force).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Sensor size WIDTHxHEIGHT (intrinsics scale with it); default 346x260, or drawn with
    /// --randomize-sensor.
    #[arg(long)]
    pub sensor: Option<String>,
    /// The old name of --sensor here (elsewhere --resolution is the network's input size):
    /// accepted with a warning.
    #[arg(long = "resolution", hide = true)]
    pub resolution_renamed: Option<String>,
    /// Draw the sensor from the seed: resolution (240x180, 346x260, 640x480), field of view
    /// (55-100 deg), contrast thresholds (0.1-0.5), threshold spread, refractory period and
    /// noise rates. --sensor and --contrast, when given, still win.
    #[arg(long)]
    pub randomize_sensor: bool,
    /// RGB / depth frame rate.
    #[arg(long, default_value_t = 20.0)]
    pub fps: f64,
    /// Event file: raw (EVT 3.0), txt (t x y p, seconds) or h5 (DSEC layout; needs the `hdf5` build feature).
    #[arg(long, default_value = "raw")]
    pub events_format: String,
    /// Follow a TUM pose file (t tx ty tz qx qy qz qw, world-from-camera) instead of the
    /// scene's default path.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
    /// Mean contrast threshold (log intensity) for ON and OFF events (default 0.2).
    #[arg(long)]
    pub contrast: Option<f64>,
    /// Hand-held shake amplitude in degrees (0 = steady).
    #[arg(long, default_value_t = 0.23)]
    pub shake_deg: f64,
    /// Replace the output folder if it exists.
    #[arg(long)]
    pub force: bool,
}

fn parse_pose_source(s: &str) -> Result<evrecon_recon::poses::PoseSource, String> {
    evrecon_recon::poses::PoseSource::parse(s).ok_or_else(|| format!("{s:?}: use head, point-map, icp or auto"))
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
