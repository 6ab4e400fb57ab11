//! The flags of `train-teacher` and `distill`.

use std::path::PathBuf;

use clap::Args;
use evrecon_core::repr::Representation;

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
    /// Number format of the transformer blocks' Linear products, forward and backward: auto
    /// (bf16 where the CPU has AMX), f32, bf16 (PyTorch autocast's split: the weights, the
    /// optimizer, norms, softmax and attention stay f32).
    #[arg(long, value_enum, default_value_t)]
    pub dtype: crate::device::DtypeChoice,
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
    /// Weight of the translation-magnitude term inside --geometry-weight: the log ratio of the
    /// relative translations' mean length to the truth's, at the scale of the depth (not in
    /// pi3; the Huber term alone lets a camera head that is unsure of the direction under-move).
    #[arg(long, default_value_t = 0.0)]
    pub translation_magnitude: f64,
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
    /// Give the student a learned embedding of each frame's place in its sequence, for
    /// sequences of up to this many frames (0: none, the teacher's layout; needs --full):
    /// VGGT reads views as an unordered set, and event windows that look alike otherwise get
    /// one pose. Starts silent; `reconstruct` then refuses chunks longer than this.
    #[arg(long, default_value_t = 0)]
    pub frame_time_embed: usize,
    /// CMFM confidence regulariser alpha.
    #[arg(long, default_value_t = 0.2)]
    pub conf_alpha: f64,
}
