//! DINOv2 ViT with register tokens (`aggregator.patch_embed.*`): patch conv, cls token,
//! position embedding (bicubic-antialias interpolated to the input's patch grid), registers,
//! pre-norm blocks (LayerNorm eps 1e-6), final norm.

use candle_core::{Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};

use super::config::VggtConfig;
use super::layers::{Block, BlockSpec, LayerNorm};

/// Outputs of the patch embed that the parity fixture records.
pub struct DinoOutput {
    /// Normed patch tokens [N, P, C] (what the aggregator uses).
    pub patch_tokens: Tensor,
    /// Normed cls token [N, C].
    pub cls: Tensor,
    /// Normed register tokens [N, R, C].
    pub registers: Tensor,
    /// Tokens before the final norm [N, 1 + R + P, C].
    pub prenorm: Tensor,
}

/// The DINOv2 patch embed.
pub struct DinoVisionTransformer {
    proj: Conv2d,
    cls_token: Tensor,
    pos_embed: Tensor,
    register_tokens: Tensor,
    /// Transformer blocks.
    pub blocks: Vec<Block>,
    norm: LayerNorm,
    patch: usize,
    grid: usize,
    registers: usize,
}

/// The Keys cubic kernel with a = -0.5 (PIL's and PyTorch-antialias's).
pub(crate) fn cubic(t: f64) -> f64 {
    let a = -0.5;
    let t = t.abs();
    if t < 1.0 {
        ((a + 2.0) * t - (a + 3.0)) * t * t + 1.0
    } else if t < 2.0 {
        (((t - 5.0) * t + 8.0) * t - 4.0) * a
    } else {
        0.0
    }
}

/// Row-stochastic [out, in] weights of PyTorch's `interpolate(mode="bicubic", antialias=True,
/// align_corners=False)` along one axis.
pub(crate) fn bicubic_aa_weights(input: usize, output: usize) -> Vec<f64> {
    let scale = input as f64 / output as f64;
    let support = 2.0 * scale.max(1.0);
    let invscale = 1.0 / scale.max(1.0);
    let mut w = vec![0.0; output * input];
    for i in 0..output {
        let center = scale * (i as f64 + 0.5);
        let xmin = ((center - support + 0.5).trunc() as i64).max(0) as usize;
        let xmax = ((center + support + 0.5).trunc() as i64).min(input as i64).max(0) as usize;
        let mut total = 0.0;
        for j in xmin..xmax {
            let v = cubic((j as f64 - center + 0.5) * invscale);
            w[i * input + j] = v;
            total += v;
        }
        if total != 0.0 {
            for j in xmin..xmax {
                w[i * input + j] /= total;
            }
        }
    }
    w
}

impl DinoVisionTransformer {
    /// Loads the patch embed from `aggregator.patch_embed`.
    pub fn new(cfg: &VggtConfig, vb: VarBuilder) -> Result<Self> {
        let (c, p, d) = (cfg.embed_dim, cfg.patch_size, &cfg.dino);
        let grid = cfg.img_size / p;
        let conv = Conv2dConfig { stride: p, ..Default::default() };
        let proj = candle_nn::conv2d(d.in_chans, c, p, conv, vb.pp("patch_embed").pp("proj"))?;
        let spec = BlockSpec {
            dim: c,
            num_heads: d.num_heads,
            mlp_ratio: d.mlp_ratio,
            qkv_bias: d.qkv_bias,
            proj_bias: d.proj_bias,
            ffn_bias: d.ffn_bias,
            qk_norm: false,
            eps: 1e-6,
        };
        let blocks = (0..d.depth).map(|i| Block::new(spec, vb.pp("blocks").pp(i))).collect::<Result<Vec<_>>>()?;
        Ok(Self {
            proj,
            cls_token: vb.get((1, 1, c), "cls_token")?,
            pos_embed: vb.get((1, 1 + grid * grid, c), "pos_embed")?,
            register_tokens: vb.get((1, d.num_register_tokens, c), "register_tokens")?,
            blocks,
            norm: LayerNorm::new(c, 1e-6, vb.pp("norm"))?,
            patch: p,
            grid,
            registers: d.num_register_tokens,
        })
    }

    /// The position embedding for an `h x w` patch grid: [1, 1 + h*w, C].
    fn pos_embed_for(&self, h: usize, w: usize) -> Result<Tensor> {
        let g = self.grid;
        if h * w == g * g && h == w {
            return Ok(self.pos_embed.clone());
        }
        let c = self.pos_embed.dim(2)?;
        let cls = self.pos_embed.narrow(1, 0, 1)?;
        let grid = self.pos_embed.narrow(1, 1, g * g)?.reshape((g, g, c))?.permute((2, 0, 1))?.contiguous()?; // (C, g, g)
        let dev = grid.device();
        let to_t = |v: Vec<f64>, r: usize, k: usize| Tensor::from_vec(v.into_iter().map(|x| x as f32).collect::<Vec<_>>(), (r, k), dev)?.to_dtype(grid.dtype());
        let wr = to_t(bicubic_aa_weights(g, h), h, g)?; // (h, g)
        let wc = to_t(bicubic_aa_weights(g, w), w, g)?; // (w, g)
        let out = wr.broadcast_matmul(&grid)?.broadcast_matmul(&wc.t()?)?; // (C, h, w)
        let out = out.permute((1, 2, 0))?.reshape((1, h * w, c))?;
        Tensor::cat(&[&cls, &out], 1)
    }

    /// The patch conv (kernel = stride = patch) as a reshape and one matmul, for training:
    /// candle's conv2d backward pass runs direct loops.
    fn patchify(&self, x: &Tensor, h: usize, w: usize) -> Result<Tensor> {
        let (n, ci, _, _) = x.dims4()?;
        let p = self.patch;
        let wt = self.proj.weight();
        let co = wt.dim(0)?;
        let cols = x.reshape((n, ci, h, p, w, p))?.permute((0, 2, 4, 1, 3, 5))?.reshape((n * h * w, ci * p * p))?;
        let mut y = cols.matmul(&wt.reshape((co, ci * p * p))?.t()?)?;
        if let Some(b) = self.proj.bias() {
            y = y.broadcast_add(b)?;
        }
        y.reshape((n, h, w, co))?.permute((0, 3, 1, 2))
    }

    /// x: normalised images [N, 3, H, W].
    pub fn forward(&self, x: &Tensor) -> Result<DinoOutput> {
        let (n, _, hh, ww) = x.dims4()?;
        let (h, w) = (hh / self.patch, ww / self.patch);
        let t = if x.track_op() || self.proj.weight().track_op() { self.patchify(x, h, w)? } else { self.proj.forward(x)? }; // (N, C, h, w)
        let c = t.dim(1)?;
        let t = t.flatten_from(2)?.transpose(1, 2)?; // (N, P, C)
        let cls = self.cls_token.broadcast_as((n, 1, c))?;
        let t = Tensor::cat(&[&cls, &t], 1)?.broadcast_add(&self.pos_embed_for(h, w)?)?;
        let reg = self.register_tokens.broadcast_as((n, self.registers, c))?;
        let mut t = Tensor::cat(&[&t.narrow(1, 0, 1)?, &reg, &t.narrow(1, 1, h * w)?], 1)?.contiguous()?;
        for b in &self.blocks {
            t = b.forward(&t, None)?;
        }
        let normed = self.norm.forward(&t)?;
        let r = self.registers;
        Ok(DinoOutput {
            patch_tokens: normed.narrow(1, 1 + r, h * w)?,
            cls: normed.narrow(1, 0, 1)?.squeeze(1)?,
            registers: normed.narrow(1, 1, r)?,
            prenorm: t,
        })
    }
}
