//! The alternating-attention aggregator: DINOv2 patch tokens plus per-frame camera and
//! register tokens (frame 0 gets its own variants), then `depth` rounds of frame attention
//! (each frame alone) and global attention (all frames' tokens as one sequence), both with
//! 2D RoPE and QK-norm.

use candle_core::{Result, Tensor};
use candle_nn::VarBuilder;

use super::config::VggtConfig;
use super::dino::{DinoOutput, DinoVisionTransformer};
use super::layers::{Block, BlockSpec, Rope2d};

/// ImageNet mean and std the aggregator normalises [0,1] images with.
pub const RESNET_MEAN: [f32; 3] = [0.485, 0.456, 0.406];
/// See [`RESNET_MEAN`].
pub const RESNET_STD: [f32; 3] = [0.229, 0.224, 0.225];

/// The aggregator.
pub struct Aggregator {
    /// DINOv2 patch embed.
    pub patch_embed: DinoVisionTransformer,
    camera_token: Tensor,
    register_token: Tensor,
    /// [1, T, 1, C] when the config has `frame_time_embed` T.
    frame_time: Option<Tensor>,
    /// Frame-attention blocks.
    pub frame_blocks: Vec<Block>,
    /// Global-attention blocks.
    pub global_blocks: Vec<Block>,
    patch: usize,
    rope_freq: f64,
    head_dim: usize,
    registers: usize,
}

/// What the aggregator returns.
pub struct AggregatorOutput {
    /// Per layer, `concat(frame_out, global_out)` [B, S, P', 2C], for the layers asked for.
    pub layers: Vec<Option<Tensor>>,
    /// Index of the first patch token (1 + registers).
    pub patch_start_idx: usize,
    /// The DINOv2 outputs (for parity checks); `None` when the tokens came from outside.
    pub dino: Option<DinoOutput>,
}

impl Aggregator {
    /// Loads `aggregator.*`.
    pub fn new(cfg: &VggtConfig, vb: VarBuilder) -> Result<Self> {
        let a = &cfg.aggregator;
        let c = cfg.embed_dim;
        let spec = BlockSpec {
            dim: c,
            num_heads: a.num_heads,
            mlp_ratio: a.mlp_ratio,
            qkv_bias: a.qkv_bias,
            proj_bias: a.proj_bias,
            ffn_bias: a.ffn_bias,
            qk_norm: a.qk_norm,
            eps: 1e-5,
        };
        let blocks = |name: &str| (0..a.depth).map(|i| Block::new(spec, vb.pp(name).pp(i))).collect::<Result<Vec<_>>>();
        Ok(Self {
            patch_embed: DinoVisionTransformer::new(cfg, vb.pp("patch_embed"))?,
            camera_token: vb.get((1, 2, 1, c), "camera_token")?,
            register_token: vb.get((1, 2, a.num_register_tokens, c), "register_token")?,
            frame_time: (a.frame_time_embed > 0).then(|| vb.get((1, a.frame_time_embed, 1, c), "frame_time_embed")).transpose()?,
            frame_blocks: blocks("frame_blocks")?,
            global_blocks: blocks("global_blocks")?,
            patch: cfg.patch_size,
            rope_freq: a.rope_freq,
            head_dim: c / a.num_heads,
            registers: a.num_register_tokens,
        })
    }

    /// Tokens of one frame's special slot, frame 0's variant or the others'.
    fn special(&self, t: &Tensor, s: usize) -> Result<Tensor> {
        // t: (1, 2, K, C) -> (S, K, C): index 0 for frame 0, index 1 for frames 1..S-1.
        let first = t.narrow(1, 0, 1)?.squeeze(0)?;
        if s == 1 {
            return Ok(first);
        }
        let (k, c) = (t.dim(2)?, t.dim(3)?);
        let rest = t.narrow(1, 1, 1)?.squeeze(0)?.broadcast_as((s - 1, k, c))?;
        Tensor::cat(&[&first, &rest], 0)
    }

    /// images: [B, S, 3, H, W] in [0, 1]. `keep[i]` says whether layer i's output is returned.
    pub fn forward(&self, images: &Tensor, keep: &[bool]) -> Result<AggregatorOutput> {
        let (b, s, _, hh, ww) = images.dims5()?;
        let dino = self.embed(images)?;
        let mut out = self.attend(&dino.patch_tokens, b, s, hh, ww, keep)?;
        out.dino = Some(dino);
        Ok(out)
    }

    /// The DINOv2 patch embed of [B, S, 3, H, W] images in [0, 1]: the per-frame features
    /// `f_i` that cross-modal mixing swaps between modalities.
    pub fn embed(&self, images: &Tensor) -> Result<DinoOutput> {
        let (b, s, ch, hh, ww) = images.dims5()?;
        let dev = images.device();
        let mean = Tensor::new(&RESNET_MEAN, dev)?.reshape((1, 1, 3, 1, 1))?.to_dtype(images.dtype())?;
        let std = Tensor::new(&RESNET_STD, dev)?.reshape((1, 1, 3, 1, 1))?.to_dtype(images.dtype())?;
        let x = images.broadcast_sub(&mean)?.broadcast_div(&std)?.reshape((b * s, ch, hh, ww))?;
        self.patch_embed.forward(&x)
    }

    /// Alternating attention over patch tokens [B*S, P, C] of `b` sequences of `s` frames of
    /// `hh x ww` pixels (camera and register tokens are prepended here).
    pub fn attend(&self, patches: &Tensor, b: usize, s: usize, hh: usize, ww: usize, keep: &[bool]) -> Result<AggregatorOutput> {
        let dev = patches.device();
        let (_, p, c) = patches.dims3()?;
        let cam = self.special(&self.camera_token, s)?; // (S, 1, C)
        let reg = self.special(&self.register_token, s)?; // (S, R, C)
        let special = Tensor::cat(&[&cam, &reg], 1)?; // (S, 1+R, C)
        let special = special.unsqueeze(0)?.broadcast_as((b, s, 1 + self.registers, c))?.reshape((b * s, 1 + self.registers, c))?;
        let mut tokens = Tensor::cat(&[&special, patches], 1)?.contiguous()?; // (B*S, P', C)
        let pp = p + 1 + self.registers;
        if let Some(time) = &self.frame_time {
            let known = time.dim(1)?;
            if s > known {
                candle_core::bail!(
                    "this model knows the times of at most {known} frames (aggregator.frame_time_embed) and was given a sequence of {s}; use chunks of at most {known} frames"
                );
            }
            let time = time.narrow(1, 0, s)?.to_dtype(tokens.dtype())?;
            tokens = tokens.reshape((b, s, pp, c))?.broadcast_add(&time)?.reshape((b * s, pp, c))?;
        }
        let (h, w) = (hh / self.patch, ww / self.patch);
        let rope = if self.rope_freq > 0.0 {
            let mut pos = vec![(0u32, 0u32); 1 + self.registers];
            for r in 0..h {
                for cc in 0..w {
                    pos.push((r as u32 + 1, cc as u32 + 1));
                }
            }
            let frame = Rope2d::new(&pos, self.head_dim, self.rope_freq, dev)?;
            let global = frame.repeat(s)?;
            Some((frame, global))
        } else {
            None
        };
        let mut layers = Vec::with_capacity(self.frame_blocks.len());
        for (i, (fb, gb)) in self.frame_blocks.iter().zip(&self.global_blocks).enumerate() {
            let f = fb.forward(&tokens, rope.as_ref().map(|r| &r.0))?; // (B*S, P', C)
            let g = gb.forward(&f.reshape((b, s * pp, c))?, rope.as_ref().map(|r| &r.1))?; // (B, S*P', C)
            tokens = g.reshape((b * s, pp, c))?;
            layers.push(if keep.get(i).copied().unwrap_or(false) {
                Some(Tensor::cat(&[&f.reshape((b, s, pp, c))?, &g.reshape((b, s, pp, c))?], 3)?)
            } else {
                None
            });
        }
        Ok(AggregatorOutput { layers, patch_start_idx: 1 + self.registers, dino: None })
    }
}
