//! The camera head: adaLN-modulated trunk over the frames' camera tokens, refined iteratively
//! (4 times for VGGT-1B), predicting the 9-number pose encoding [T(3), quat xyzw(4), fov_h, fov_w].

use candle_core::{Module, Result, Tensor};
use candle_nn::VarBuilder;

use super::config::VggtConfig;
use super::layers::{Block, BlockSpec, LayerNorm, Linear, Mlp};

/// Attention pooling over one frame's patch tokens (`camera_head.patch_pool.*`, see
/// `CameraHeadConfig::patch_pool_heads`): per head, a softmax over the patches of a learned
/// score, the values summed with those weights, then a projection that starts at zero so a
/// camera head fine-tuned with it starts as the one without.
struct PatchPool {
    norm: LayerNorm,
    score: Linear,
    value: Linear,
    proj: Linear,
    heads: usize,
}

impl PatchPool {
    fn new(d: usize, heads: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            norm: LayerNorm::new(d, 1e-5, vb.pp("norm"))?,
            score: Linear::new(d, heads, true, vb.pp("score"))?,
            value: Linear::new(d, d, true, vb.pp("value"))?,
            proj: Linear::new(d, d, true, vb.pp("proj"))?,
            heads,
        })
    }

    /// patches: [B, S, P, 2C] -> [B, S, 2C].
    fn forward(&self, patches: &Tensor) -> Result<Tensor> {
        let (b, s, p, d) = patches.dims4()?;
        let (h, dh) = (self.heads, d / self.heads);
        let x = self.norm.forward(&patches.contiguous()?)?;
        // (B, S, P, H) -> (B*S*H, 1, P), softmax over the patches.
        let weights = self.score.forward(&x)?.permute((0, 1, 3, 2))?.contiguous()?.reshape((b * s * h, 1, p))?;
        let weights = candle_nn::ops::softmax_last_dim(&weights)?;
        // (B, S, P, H, dh) -> (B*S*H, P, dh).
        let values = self.value.forward(&x)?.reshape((b, s, p, h, dh))?.permute((0, 1, 3, 2, 4))?.contiguous()?.reshape((b * s * h, p, dh))?;
        let pooled = weights.matmul(&values)?.reshape((b, s, d))?;
        self.proj.forward(&pooled)
    }
}

/// The camera head.
pub struct CameraHead {
    /// Trunk blocks (attention across frames).
    pub trunk: Vec<Block>,
    token_norm: LayerNorm,
    trunk_norm: LayerNorm,
    empty_pose_tokens: Tensor,
    embed_pose: Linear,
    pose_ln_modulation: Linear,
    adaln_norm: LayerNorm,
    pose_branch: Mlp,
    patch_pool: Option<PatchPool>,
    patch_start: usize,
    iterations: usize,
}

impl CameraHead {
    /// Loads `camera_head.*`.
    pub fn new(cfg: &VggtConfig, vb: VarBuilder) -> Result<Self> {
        let d = 2 * cfg.embed_dim;
        let h = &cfg.camera_head;
        let spec =
            BlockSpec { dim: d, num_heads: h.num_heads, mlp_ratio: h.mlp_ratio, qkv_bias: true, proj_bias: true, ffn_bias: true, qk_norm: false, eps: 1e-5 };
        Ok(Self {
            trunk: (0..h.trunk_depth).map(|i| Block::new(spec, vb.pp("trunk").pp(i))).collect::<Result<_>>()?,
            token_norm: LayerNorm::new(d, 1e-5, vb.pp("token_norm"))?,
            trunk_norm: LayerNorm::new(d, 1e-5, vb.pp("trunk_norm"))?,
            empty_pose_tokens: vb.get((1, 1, 9), "empty_pose_tokens")?,
            embed_pose: Linear::new(9, d, true, vb.pp("embed_pose"))?,
            pose_ln_modulation: Linear::new(d, 3 * d, true, vb.pp("poseLN_modulation").pp(1))?,
            adaln_norm: LayerNorm::no_affine(d, 1e-6),
            pose_branch: Mlp::new(d, d / 2, 9, true, vb.pp("pose_branch"))?,
            patch_pool: (h.patch_pool_heads > 0).then(|| PatchPool::new(d, h.patch_pool_heads, vb.pp("patch_pool"))).transpose()?,
            patch_start: 1 + cfg.aggregator.num_register_tokens,
            iterations: cfg.camera_num_iterations,
        })
    }

    /// last_layer: [B, S, P', 2C]. Returns the activated encoding of every iteration [B, S, 9].
    pub fn forward(&self, last_layer: &Tensor) -> Result<Vec<Tensor>> {
        let (b, s, _, d) = last_layer.dims4()?;
        let tokens = last_layer.narrow(2, 0, 1)?.squeeze(2)?.contiguous()?; // (B, S, 2C)
        let mut tokens = self.token_norm.forward(&tokens)?;
        if let Some(pool) = &self.patch_pool {
            let patches = last_layer.narrow(2, self.patch_start, last_layer.dim(2)? - self.patch_start)?;
            tokens = (tokens + pool.forward(&patches)?)?;
        }
        let mut raw: Option<Tensor> = None;
        let mut out = Vec::with_capacity(self.iterations);
        for _ in 0..self.iterations {
            let m = match &raw {
                None => self.embed_pose.forward(&self.empty_pose_tokens.broadcast_as((b, s, 9))?.contiguous()?)?,
                Some(p) => self.embed_pose.forward(p)?,
            };
            let mod_ = self.pose_ln_modulation.forward(&m.silu()?)?;
            let shift = mod_.narrow(2, 0, d)?;
            let scale = mod_.narrow(2, d, d)?;
            let gate = mod_.narrow(2, 2 * d, d)?;
            let normed = self.adaln_norm.forward(&tokens)?;
            let z = (gate * (normed * (scale + 1.0)? + shift)?)?.add(&tokens)?;
            let mut z = z.contiguous()?;
            for blk in &self.trunk {
                z = blk.forward(&z, None)?;
            }
            let delta = self.pose_branch.forward(&self.trunk_norm.forward(&z)?)?;
            let p = match raw {
                None => delta,
                Some(p) => (p + delta)?,
            };
            // Activations: translation and quaternion linear, FoV relu.
            let act = Tensor::cat(&[&p.narrow(2, 0, 7)?, &p.narrow(2, 7, 2)?.relu()?], 2)?;
            out.push(act);
            raw = Some(p);
        }
        Ok(out)
    }
}
