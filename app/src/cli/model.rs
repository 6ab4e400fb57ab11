//! The flags of `model run | preprocess | info | bench` and the model source every network command shares.

use std::path::PathBuf;

use clap::{Args, Subcommand};

use evrecon_model::preprocess::Mode;

use super::renamed;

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
    #[arg(long, default_value = "crop", value_parser = parse_mode)]
    pub mode: Mode,
    /// Output safetensors file.
    #[arg(long, short)]
    pub out: PathBuf,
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

/// `model preprocess --mode`.
fn parse_mode(name: &str) -> Result<Mode, String> {
    match name {
        "crop" => Ok(Mode::Crop),
        "pad" => Ok(Mode::Pad),
        other => Err(format!("{other:?}: use crop or pad")),
    }
}
