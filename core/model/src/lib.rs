//! The VGGT / EventVGGT network in candle: DINOv2 patch embed, alternating frame/global
//! attention, camera head and DPT depth/point heads, loading the reference checkpoint layout
//! (VGGT-1B) and PEFT LoRA adapters (EventVGGT). The track head is not ported (it needs query
//! points and is not used for reconstruction).
//!
//! Module names mirror the checkpoint keys (`aggregator.frame_blocks.3.attn.qkv`), so the
//! loader is the architecture.

pub mod aggregator;
pub mod bf16;
pub mod blas;
pub mod camera_head;
pub mod config;
pub mod dino;
pub mod dpt;
pub mod flash;
pub mod geometry;
pub mod layers;
pub mod preprocess;
pub mod train;
pub mod weights;

use std::path::{Path, PathBuf};

use candle_core::{DType, Device, Tensor};
use candle_nn::VarBuilder;

pub use config::VggtConfig;
pub use weights::{Checkpoint, LoraAdapter, LoraMode, WeightError};

use aggregator::{Aggregator, AggregatorOutput};
use camera_head::CameraHead;
use dpt::DptHead;

/// evrecon-model's error: what went wrong loading, running or training the network. Every
/// fallible function of the crate returns it (or [`WeightError`], one of its variants).
#[derive(Debug, thiserror::Error)]
pub enum ModelError {
    /// Loading failed.
    #[error(transparent)]
    Weights(#[from] WeightError),
    /// The input cannot be run.
    #[error("bad network input: {0}")]
    Input(String),
    /// A file (an image, a checkpoint, training data, a model written out) that cannot be
    /// read, used or written.
    #[error(transparent)]
    File(#[from] evrecon_core::file_error::FileError),
    /// Saved state (a checkpoint's parameters or optimizer moments) that does not fit the
    /// model it is restored into.
    #[error("{0}")]
    Mismatch(String),
    /// The config is inconsistent.
    #[error("{path}: {why}")]
    Config {
        /// The config file.
        path: PathBuf,
        /// What is wrong.
        why: String,
    },
    /// candle failed.
    #[error("network: {0}")]
    Candle(#[from] candle_core::Error),
}

impl ModelError {
    /// Whether the user can fix it (exit code 2): the weights, the config and the input
    /// are theirs (see [`WeightError::is_user_error`]).
    pub fn is_user_error(&self) -> bool {
        match self {
            ModelError::Weights(e) => e.is_user_error(),
            ModelError::File(e) => e.is_user_error(),
            ModelError::Input(_) | ModelError::Mismatch(_) | ModelError::Config { .. } | ModelError::Candle(_) => true,
        }
    }

    /// What `cause`, if it is one of this crate's errors or evrecon-core's, says about who
    /// can fix it (see [`evrecon_core::Error::user_fault`]); `None` for other crates' errors.
    pub fn user_fault(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
        if let Some(e) = cause.downcast_ref::<ModelError>() {
            return Some(e.is_user_error());
        }
        if let Some(e) = cause.downcast_ref::<WeightError>() {
            return Some(e.is_user_error());
        }
        evrecon_core::Error::user_fault(cause)
    }
}

/// Everything one forward pass predicts, batch first, as the reference returns it.
pub struct Predictions {
    /// Pose encoding of every camera-head iteration, each [B, S, 9]; the last is `pose_enc`.
    pub pose_enc_list: Vec<Tensor>,
    /// Depth [B, S, H, W, 1].
    pub depth: Tensor,
    /// Depth confidence [B, S, H, W].
    pub depth_conf: Tensor,
    /// Point map [B, S, H, W, 3].
    pub world_points: Tensor,
    /// Point-map confidence [B, S, H, W].
    pub world_points_conf: Tensor,
    /// The aggregator's outputs (layers kept as asked).
    pub aggregated: AggregatorOutput,
    /// Seconds spent per stage.
    pub timings: StageTimings,
}

/// Wall-clock seconds of each stage of one forward pass.
#[derive(Clone, Copy, Debug, Default, serde::Serialize)]
pub struct StageTimings {
    /// Aggregator (DINOv2 + alternating attention).
    pub aggregator_s: f64,
    /// Camera head.
    pub camera_head_s: f64,
    /// Depth head.
    pub depth_head_s: f64,
    /// Point head.
    pub point_head_s: f64,
}

impl Predictions {
    /// The last camera-head iteration [B, S, 9].
    pub fn pose_enc(&self) -> &Tensor {
        self.pose_enc_list.last().expect("at least one iteration")
    }
}

/// The network.
pub struct Vggt {
    /// Sizes.
    pub config: VggtConfig,
    /// Aggregator.
    pub aggregator: Aggregator,
    /// Camera head.
    pub camera_head: CameraHead,
    /// Depth head.
    pub depth_head: DptHead,
    /// Point head.
    pub point_head: DptHead,
    device: Device,
    dtype: DType,
    precision: Precision,
}

/// The number format of the Linear layers' products.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Precision {
    /// f32 throughout (parity with the reference; what the tests pin).
    #[default]
    F32,
    /// bf16 x bf16 -> f32 products ([`bf16`]): AMX where the CPU has it.
    Bf16,
}

impl Precision {
    /// bf16 where the CPU multiplies bf16 natively (AMX), else f32: bf16 without AMX is
    /// slower than f32 and less accurate.
    pub fn best_for_this_cpu() -> Precision {
        if bf16::amx_available() { Precision::Bf16 } else { Precision::F32 }
    }
}

/// File names of a model directory.
pub const CONFIG_FILE: &str = "config.json";
/// See [`CONFIG_FILE`].
pub const WEIGHTS_FILE: &str = "weights.safetensors";
/// See [`CONFIG_FILE`].
pub const ADAPTER_FILE: &str = "adapter_model.safetensors";

impl Vggt {
    /// Builds the network from a checkpoint; fails with every key problem at once.
    pub fn new(config: VggtConfig, checkpoint: &Checkpoint, device: &Device) -> Result<Self, ModelError> {
        config.validate().map_err(|why| ModelError::Config { path: checkpoint.path().to_path_buf(), why })?;
        let vb = checkpoint.var_builder(DType::F32, device);
        let build = || Self::from_var_builder(&config, vb, device);
        let mut model = build()?;
        checkpoint.finish()?;
        if let Some(adapter) = checkpoint.separate_lora() {
            model.attach_lora(adapter);
        }
        Ok(model)
    }

    /// Builds the network from any VarBuilder, unchecked: training builds it over a `VarMap`
    /// (the variables are the weights, named as the checkpoint keys) and in f64 for gradient
    /// checks. The dtype is the VarBuilder's.
    pub fn from_var_builder(config: &VggtConfig, vb: VarBuilder, device: &Device) -> candle_core::Result<Self> {
        let dim_in = 2 * config.embed_dim;
        Ok(Vggt {
            aggregator: Aggregator::new(config, vb.pp("aggregator"))?,
            camera_head: CameraHead::new(config, vb.pp("camera_head"))?,
            depth_head: DptHead::new(&config.depth_head, dim_in, config.patch_size, vb.pp("depth_head"))?,
            point_head: DptHead::new(&config.point_head, dim_in, config.patch_size, vb.pp("point_head"))?,
            config: config.clone(),
            device: device.clone(),
            dtype: vb.dtype(),
            precision: Precision::F32,
        })
    }

    /// Loads a model directory: `config.json` + `weights.safetensors` (or `weights.pt`)
    /// [+ `adapter_model.safetensors` with `adapter_config.json`, merged].
    pub fn load_dir(dir: &Path, device: &Device) -> Result<Self, ModelError> {
        let cfg_path = dir.join(CONFIG_FILE);
        let text = std::fs::read_to_string(&cfg_path)
            .map_err(|e| ModelError::Config { path: cfg_path.clone(), why: format!("{e}; a model directory holds config.json and weights.safetensors") })?;
        let config: VggtConfig =
            serde_json::from_str(&text).map_err(|e| ModelError::Config { path: cfg_path.clone(), why: format!("not a VGGT config: {e}") })?;
        let weights = [WEIGHTS_FILE, "model.safetensors", "weights.pt", "model.pt"].iter().map(|n| dir.join(n)).find(|p| p.exists()).ok_or_else(|| {
            ModelError::Config { path: dir.to_path_buf(), why: format!("no {WEIGHTS_FILE} (or model.safetensors / model.pt) in the model directory") }
        })?;
        let mut ckpt = Checkpoint::open(&weights)?;
        let adapter = dir.join(ADAPTER_FILE);
        if adapter.exists() {
            ckpt = ckpt.with_lora(LoraAdapter::load(&adapter, device)?, LoraMode::Merge);
        }
        Self::new(config, &ckpt, device)
    }

    /// Attaches LoRA pairs kept beside the weights (adapter switching and training).
    pub fn attach_lora(&mut self, adapter: &LoraAdapter) {
        let attach = |prefix: String, blocks: &mut Vec<layers::Block>| {
            for (i, b) in blocks.iter_mut().enumerate() {
                for (name, lin) in b.linears_mut() {
                    if let Some(pair) = adapter.pairs.get(&format!("{prefix}.{i}.{name}.weight")) {
                        lin.lora = Some(pair.clone());
                    }
                }
            }
        };
        attach("aggregator.frame_blocks".into(), &mut self.aggregator.frame_blocks);
        attach("aggregator.global_blocks".into(), &mut self.aggregator.global_blocks);
        attach("aggregator.patch_embed.blocks".into(), &mut self.aggregator.patch_embed.blocks);
    }

    /// Sets the number format of the transformer blocks' Linear layers (every block of the
    /// patch embed, the aggregator and the camera trunk: nearly all of the network's work).
    /// bf16 packs the weights once, here, for the best kernel of this CPU; LayerNorm,
    /// softmax and residuals stay f32, as under PyTorch's autocast; where the CPU has AMX the
    /// attention products (flash style) and the DPT heads' 3 x 3 convolutions run in bf16 too.
    /// The blocks' weights are kept in bf16 from then on (memory as in f32, not 1.5x), so
    /// going back to f32 computes in f32 on bf16-rounded weights: load the model again for
    /// the exact ones.
    pub fn set_precision(&mut self, precision: Precision) -> Result<(), ModelError> {
        self.precision = precision;
        let kernel = bf16::Kernel::best();
        for block in self.blocks_mut() {
            block.use_bf16(precision == Precision::Bf16, kernel)?;
        }
        self.depth_head.set_bf16(precision == Precision::Bf16)?;
        self.point_head.set_bf16(precision == Precision::Bf16)?;
        Ok(())
    }

    /// Sets the number format of the transformer blocks' Linear layers in training graphs
    /// ([`layers::Linear::train_in_bf16`]): bf16 runs their products, forward and backward,
    /// in bf16 x bf16 -> f32 through the best kernel of this CPU, on the f32 weights the
    /// optimizer updates (packed on every call). The attention's score products, LayerNorm,
    /// softmax and the heads stay f32: the bf16 flash kernel has no backward pass. Inference
    /// keeps [`Vggt::set_precision`]'s format.
    pub fn set_training_precision(&mut self, precision: Precision) {
        let kernel = (precision == Precision::Bf16).then(bf16::Kernel::best);
        for block in self.blocks_mut() {
            for (_, linear) in block.linears_mut() {
                linear.train_in_bf16(kernel);
            }
        }
    }

    /// Every transformer block: the patch embed's, the aggregator's and the camera trunk's.
    fn blocks_mut(&mut self) -> impl Iterator<Item = &mut layers::Block> {
        self.aggregator
            .frame_blocks
            .iter_mut()
            .chain(self.aggregator.global_blocks.iter_mut())
            .chain(self.aggregator.patch_embed.blocks.iter_mut())
            .chain(self.camera_head.trunk.iter_mut())
    }

    /// The number format of the Linear layers ([`Vggt::set_precision`]).
    pub fn precision(&self) -> Precision {
        self.precision
    }

    /// The dtype the network computes in (its VarBuilder's).
    pub fn dtype(&self) -> DType {
        self.dtype
    }

    /// The device the weights live on.
    pub fn device(&self) -> &Device {
        &self.device
    }

    /// Runs the network on [S, 3, H, W] or [B, S, 3, H, W] images in [0, 1]. `keep_all_layers`
    /// returns every aggregator layer (parity tests); otherwise only those the heads read.
    pub fn forward(&self, images: &Tensor, keep_all_layers: bool) -> Result<Predictions, ModelError> {
        let images = match images.rank() {
            4 => images.unsqueeze(0)?,
            5 => images.clone(),
            r => return Err(ModelError::Input(format!("images must be [S,3,H,W] or [B,S,3,H,W], got rank {r}"))),
        };
        let (b, s, c, h, w) = images.dims5()?;
        let p = self.config.patch_size;
        if c != 3 {
            return Err(ModelError::Input(format!("images have {c} channels, expected 3")));
        }
        if h == 0 || w == 0 || h % p != 0 || w % p != 0 {
            return Err(ModelError::Input(format!("image size {w}x{h} is not a multiple of the patch size {p}")));
        }
        if s == 0 {
            return Err(ModelError::Input("no frames".into()));
        }
        let finite = images.flatten_all()?.to_dtype(DType::F32)?.to_vec1::<f32>()?.iter().all(|v| v.is_finite());
        if !finite {
            return Err(ModelError::Input("images contain NaN or infinite values".into()));
        }
        let depth = self.config.aggregator.depth;
        let mut keep = vec![keep_all_layers; depth];
        keep[depth - 1] = true;
        for i in self.config.depth_head.intermediate_layer_idx.iter().chain(&self.config.point_head.intermediate_layer_idx) {
            keep[*i] = true;
        }
        let clock = std::time::Instant::now();
        let mut timings = StageTimings::default();
        let agg = self.aggregator.forward(&images.to_dtype(self.dtype)?, &keep)?;
        timings.aggregator_s = clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let pose_enc_list = self.camera_head.forward(agg.layers[depth - 1].as_ref().expect("last layer kept"))?;
        timings.camera_head_s = clock.elapsed().as_secs_f64();
        let chunk = self.config.dpt_frames_chunk_size.max(1);
        let run = |head: &DptHead| -> Result<(Tensor, Tensor), ModelError> {
            let mut values = Vec::new();
            let mut confs = Vec::new();
            let mut s0 = 0;
            while s0 < s {
                let n = chunk.min(s - s0);
                let o = head.forward(&agg.layers, agg.patch_start_idx, h, w, s0, n)?;
                let k = o.value.dim(3)?;
                values.push(o.value.reshape((b, n, h, w, k))?);
                confs.push(o.conf.reshape((b, n, h, w))?);
                s0 += n;
            }
            Ok((Tensor::cat(&values, 1)?, Tensor::cat(&confs, 1)?))
        };
        let clock = std::time::Instant::now();
        let (depth_map, depth_conf) = run(&self.depth_head)?;
        timings.depth_head_s = clock.elapsed().as_secs_f64();
        let clock = std::time::Instant::now();
        let (world_points, world_points_conf) = run(&self.point_head)?;
        timings.point_head_s = clock.elapsed().as_secs_f64();
        Ok(Predictions { pose_enc_list, depth: depth_map, depth_conf, world_points, world_points_conf, aggregated: agg, timings })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A checkpoint that is not there is the user's; one that cannot be written is the
    /// machine's; both say so through the crate's `user_fault`, bare or wrapped.
    #[test]
    fn model_errors_say_whose_they_are() {
        let dir = tempfile::tempdir().unwrap();
        let vars: Vec<(String, candle_core::Var)> = Vec::new();
        let mut opt = train::optim::AdamW::new(Vec::new(), Default::default()).unwrap();
        let missing = train::load_checkpoint(&dir.path().join("nowhere"), &vars, &mut opt).unwrap_err();
        assert!(missing.to_string().contains("nowhere") && missing.to_string().contains("not a training checkpoint"), "{missing}");
        assert_eq!(ModelError::user_fault(&missing), Some(true));
        let blocked = dir.path().join("a-file");
        std::fs::write(&blocked, b"not a folder").unwrap();
        let unwritable = train::save_checkpoint(&blocked.join("checkpoint"), &vars, &opt, serde_json::Value::Null).unwrap_err();
        assert_eq!(ModelError::user_fault(&unwritable), Some(false), "{unwritable}");
        let weights = WeightError::File { path: "w.safetensors".into(), why: "truncated".into() };
        assert_eq!(ModelError::user_fault(&weights), Some(true));
        assert_eq!(ModelError::user_fault(&std::fmt::Error), None);
    }
}
