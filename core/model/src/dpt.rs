//! DPT dense heads (depth and point maps): four aggregator layers projected, resized to a
//! pyramid, fused by RefineNet blocks, upsampled to the input size; sin/cos position
//! embeddings added at two places; activations exp / inv_log and confidence 1 + exp.

use candle_core::{D, Module, Result, Tensor};
use candle_nn::{Conv2d, Conv2dConfig, VarBuilder};
use rayon::prelude::*;

use super::config::DptConfig;
use super::layers::LayerNorm;

fn conv(i: usize, o: usize, k: usize, stride: usize, padding: usize, bias: bool, vb: VarBuilder) -> Result<Conv> {
    let cfg = Conv2dConfig { stride, padding, ..Default::default() };
    let inner = if bias { candle_nn::conv2d(i, o, k, cfg, vb)? } else { candle_nn::conv2d_no_bias(i, o, k, cfg, vb)? };
    Conv::new(inner, k, stride, padding)
}

/// A Conv2d whose 3 x 3, stride-1, padding-1 case runs as nine shifted matmuls over the
/// flattened padded image (tap (dy, dx) is a column offset of `dy * (W + 2) + dx`), so no
/// im2col matrix is built: candle's CPU convolution spends most of its time building one
/// (gigabytes at 518 x 518 x 128 x 9) and runs thin-output convs at ~12 GFLOP/s.
struct Conv {
    inner: Conv2d,
    stride: usize,
    padding: usize,
    /// Per tap (dy * 3 + dx): the [co, ci] weight slice, for the 3 x 3 path.
    taps: Option<Vec<Tensor>>,
    /// The 3 x 3 path in bf16 on AMX ([`DptHead::set_bf16`]).
    bf16: Option<std::sync::Arc<crate::bf16::PackedConv3x3>>,
}

impl Conv {
    fn new(inner: Conv2d, k: usize, stride: usize, padding: usize) -> Result<Self> {
        let taps = if k == 3 && stride == 1 && padding == 1 {
            let w = inner.weight();
            Some((0..9).map(|t| w.narrow(2, t / 3, 1)?.narrow(3, t % 3, 1)?.squeeze(3)?.squeeze(2)?.contiguous()).collect::<Result<Vec<_>>>()?)
        } else {
            None
        };
        Ok(Conv { inner, taps, stride, padding, bf16: None })
    }

    /// Runs the 3 x 3 path in bf16 where the CPU has AMX (others convs stay f32), or back.
    fn set_bf16(&mut self, on: bool) -> Result<()> {
        self.bf16 = None;
        if on && self.taps.is_some() {
            let w = self.inner.weight();
            let (co, c, _, _) = w.dims4()?;
            let values = w.to_dtype(candle_core::DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
            self.bf16 = crate::bf16::PackedConv3x3::new(&values, co, c).map(std::sync::Arc::new);
        }
        Ok(())
    }

    /// The convolution as shifted views and one matmul (im2col from `narrow`s), for training:
    /// every op has a backward pass that is a copy or a matmul, where candle's conv2d backward
    /// runs direct loops (most of a training step) and returns a wrongly sized input gradient
    /// for strided convs of odd inputs. Strided convs are the stride-1 one, subsampled.
    fn forward_differentiable(&self, x: &Tensor) -> Result<Tensor> {
        let w = self.inner.weight();
        let (co, ci, k, _) = w.dims4()?;
        let (n, _, h, wd) = x.dims4()?;
        let p = self.padding;
        let x = if p > 0 { x.pad_with_zeros(2, p, p)?.pad_with_zeros(3, p, p)? } else { x.clone() };
        let (ho, wo) = (h + 2 * p + 1 - k, wd + 2 * p + 1 - k);
        let cols = if k == 1 {
            x.reshape((n, ci, ho * wo))?
        } else {
            let taps: Vec<Tensor> = (0..k * k).map(|t| x.narrow(2, t / k, ho)?.narrow(3, t % k, wo)).collect::<Result<_>>()?;
            Tensor::stack(&taps, 2)?.reshape((n, ci * k * k, ho * wo))?
        };
        let mut y = w.reshape((co, ci * k * k))?.broadcast_matmul(&cols)?.reshape((n, co, ho, wo))?;
        if let Some(b) = self.inner.bias() {
            y = y.broadcast_add(&b.reshape((1, co, 1, 1))?)?;
        }
        if self.stride > 1 {
            let pick =
                |len: usize| Tensor::from_vec((0..len).step_by(self.stride).map(|i| i as u32).collect::<Vec<_>>(), len.div_ceil(self.stride), x.device());
            y = y.index_select(&pick(ho)?, 2)?.index_select(&pick(wo)?, 3)?;
        }
        Ok(y)
    }
}

impl Module for Conv {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        // The tap path works on f32 host buffers, outside candle's graph: training (a tracked
        // input or weight) takes the differentiable form, other dtypes and devices candle's
        // convolution.
        if x.track_op() || self.inner.weight().track_op() {
            return self.forward_differentiable(x);
        }
        let Some(taps) = self.taps.as_ref().filter(|_| x.dtype() == candle_core::DType::F32 && x.device().is_cpu()) else {
            return self.inner.forward(x);
        };
        let (n, c, h, w) = x.dims4()?;
        let co = taps[0].dim(0)?;
        if n * c * h * w * co == 0 {
            return self.inner.forward(x);
        }
        // The input's own buffer, not a copy of it (at 518 x 518 x 128 a copy is 137 MB).
        let x = x.contiguous()?;
        let (storage, layout) = x.storage_and_layout();
        let (candle_core::Storage::Cpu(candle_core::CpuStorage::F32(all)), Some((start, end))) = (&*storage, layout.contiguous_offsets()) else {
            drop(storage);
            return self.inner.forward(&x);
        };
        let xs = &all[start..end];
        let bias = self.inner.bias().map(|b| b.to_vec1::<f32>()).transpose()?;
        if let Some(packed) = &self.bf16 {
            let mut out = vec![0f32; n * co * h * w];
            packed.forward(xs, (n, h, w), bias.as_deref(), &mut out);
            return Tensor::from_vec(out, (n, co, h, w), x.device());
        }
        let wp = w + 2;
        // Rows: 1 above, 2 below (the extra row keeps the last tap's columns in bounds).
        let plane = (h + 3) * wp;
        let len = h * wp;
        let tap_w: Vec<Vec<f32>> = taps.iter().map(|t| t.flatten_all()?.to_vec1::<f32>()).collect::<Result<_>>()?;
        let mut out = vec![0f32; n * co * h * w];
        // The border of each padded plane stays zero: only the interior rows are written.
        let mut padded = vec![0f32; c * plane];
        let mut acc = vec![0f32; co * len];
        for f in 0..n {
            // The copies in and out run over the channels in parallel, as the products do.
            padded.par_chunks_mut(plane).zip(xs[f * c * h * w..][..c * h * w].par_chunks(h * w)).for_each(|(pad, src)| {
                for (r, row) in src.chunks_exact(w).enumerate() {
                    pad[(r + 1) * wp + 1..][..w].copy_from_slice(row);
                }
            });
            for (t, wt) in tap_w.iter().enumerate() {
                let off = (t / 3) * wp + t % 3;
                // SAFETY: `acc` is co x len (row stride len), `wt` is co x c (row stride c) and
                // the rhs is c rows of `len` columns starting at `off` in planes of `plane`
                // floats; off + len <= 2 * wp + 2 + h * wp <= (h + 3) * wp = plane, so every
                // access is inside the buffers.
                unsafe {
                    gemm::gemm(
                        co,
                        len,
                        c,
                        acc.as_mut_ptr(),
                        1,
                        len as isize,
                        t > 0,
                        wt.as_ptr(),
                        1,
                        c as isize,
                        padded.as_ptr().add(off),
                        1,
                        plane as isize,
                        1.0f32,
                        1.0f32,
                        false,
                        false,
                        false,
                        gemm::Parallelism::Rayon(rayon::current_num_threads()),
                    );
                }
            }
            // The bias is added here, after the nine taps, as candle's broadcast_add did.
            out[f * co * h * w..][..co * h * w].par_chunks_mut(h * w).zip(acc.par_chunks(len)).enumerate().for_each(|(o, (dst, sums))| {
                let b = bias.as_ref().map(|b| b[o]);
                for (d, s) in dst.chunks_exact_mut(w).zip(sums.chunks(wp)) {
                    match b {
                        Some(b) => d.iter_mut().zip(s).for_each(|(d, s)| *d = *s + b),
                        None => d.copy_from_slice(&s[..w]),
                    }
                }
            });
        }
        Tensor::from_vec(out, (n, co, h, w), x.device())
    }
}

/// Bilinear resize with `align_corners = true`: candle's kernel at inference; as two
/// interpolation matmuls (same arithmetic, differentiable) inside a training graph, where
/// candle's upsample has no backward pass.
fn upsample_bilinear(x: &Tensor, th: usize, tw: usize) -> Result<Tensor> {
    if !x.track_op() && x.dtype() == candle_core::DType::F32 {
        if x.device().is_cpu() {
            return x.contiguous()?.apply_op1_no_bwd(&BilinearAlignCorners { th, tw });
        }
        return x.upsample_bilinear2d(th, tw, true);
    }
    let (_, _, h, w) = x.dims4()?;
    let weights = |input: usize, output: usize| -> Result<Tensor> {
        let mut m = vec![0f64; output * input];
        for o in 0..output {
            let src = if output > 1 { o as f64 * (input - 1) as f64 / (output - 1) as f64 } else { 0.0 };
            let i0 = (src.floor() as usize).min(input - 1);
            let i1 = (i0 + 1).min(input - 1);
            let f = src - i0 as f64;
            m[o * input + i0] += 1.0 - f;
            m[o * input + i1] += f;
        }
        Tensor::from_vec(m, (output, input), x.device())?.to_dtype(x.dtype())
    };
    let rows = weights(h, th)?; // (th, h)
    let cols = weights(w, tw)?; // (tw, w)
    rows.broadcast_matmul(&x.contiguous()?)?.broadcast_matmul(&cols.t()?)
}

/// Bilinear resize of (N, C, H, W) f32 with `align_corners = true` on the CPU: candle's
/// arithmetic (f64, the same weights in the same order, so the same bits) with the planes split
/// over rayon's threads; candle's kernel runs on one thread, and the heads' last resize alone
/// writes 34 M values a frame at 518 x 518.
struct BilinearAlignCorners {
    th: usize,
    tw: usize,
}

impl candle_core::CustomOp1 for BilinearAlignCorners {
    fn name(&self) -> &'static str {
        "upsample-bilinear-align-corners"
    }

    fn cpu_fwd(&self, storage: &candle_core::CpuStorage, layout: &candle_core::Layout) -> Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let (candle_core::CpuStorage::F32(all), Some((start, end))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("upsample-bilinear-align-corners: takes a contiguous f32 tensor");
        };
        let (n, c, h, w) = layout.shape().dims4()?;
        let (th, tw) = (self.th, self.tw);
        let shape = candle_core::Shape::from((n, c, th, tw));
        let src = &all[start..end];
        if (h, w) == (th, tw) || n * c * th * tw == 0 {
            return Ok((candle_core::CpuStorage::F32(src.to_vec()), shape));
        }
        if h * w == 0 {
            candle_core::bail!("upsample-bilinear-align-corners: an empty {h} x {w} input cannot be resized to {th} x {tw}");
        }
        // Source index pairs and weights along one axis, as candle computes them.
        let axis = |input: usize, output: usize| -> Vec<(usize, usize, f64)> {
            let scale = if output > 1 { (input - 1) as f64 / (output - 1) as f64 } else { 0.0 };
            (0..output)
                .map(|o| {
                    let src = (scale * o as f64).max(0.0);
                    let i0 = src.floor() as usize;
                    (i0, (i0 + 1).min(input - 1), (src - i0 as f64).clamp(0.0, 1.0))
                })
                .collect()
        };
        let (rows, cols) = (axis(h, th), axis(w, tw));
        let mut dst = vec![0f32; n * c * th * tw];
        dst.par_chunks_mut(th * tw).zip(src.par_chunks(h * w)).for_each(|(out, plane)| {
            for (out_row, &(h0, h1, wh)) in out.chunks_exact_mut(tw).zip(&rows) {
                let (top, bottom) = (&plane[h0 * w..][..w], &plane[h1 * w..][..w]);
                for (o, &(w0, w1, ww)) in out_row.iter_mut().zip(&cols) {
                    let v_top = top[w0] as f64 * (1.0 - ww) + top[w1] as f64 * ww;
                    let v_bottom = bottom[w0] as f64 * (1.0 - ww) + bottom[w1] as f64 * ww;
                    *o = (v_top * (1.0 - wh) + v_bottom * wh) as f32;
                }
            }
        });
        Ok((candle_core::CpuStorage::F32(dst), shape))
    }
}

/// `RCU(x) = relu(x) + conv2(relu(conv1(relu(x))))`: the reference's in-place ReLU overwrites
/// x before the residual add.
struct ResidualConvUnit {
    conv1: Conv,
    conv2: Conv,
}

impl ResidualConvUnit {
    fn new(f: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self { conv1: conv(f, f, 3, 1, 1, true, vb.pp("conv1"))?, conv2: conv(f, f, 3, 1, 1, true, vb.pp("conv2"))? })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let r = x.relu()?;
        let y = self.conv2.forward(&self.conv1.forward(&r)?.relu()?)?;
        r + y
    }
}

struct FeatureFusionBlock {
    res_conf_unit1: Option<ResidualConvUnit>,
    res_conf_unit2: ResidualConvUnit,
    out_conv: Conv,
}

impl FeatureFusionBlock {
    fn set_bf16(&mut self, on: bool) -> Result<()> {
        for unit in self.res_conf_unit1.iter_mut().chain(std::iter::once(&mut self.res_conf_unit2)) {
            unit.conv1.set_bf16(on)?;
            unit.conv2.set_bf16(on)?;
        }
        Ok(())
    }

    fn new(f: usize, has_residual: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            res_conf_unit1: if has_residual { Some(ResidualConvUnit::new(f, vb.pp("resConfUnit1"))?) } else { None },
            res_conf_unit2: ResidualConvUnit::new(f, vb.pp("resConfUnit2"))?,
            out_conv: conv(f, f, 1, 1, 0, true, vb.pp("out_conv"))?,
        })
    }

    fn forward(&self, x0: &Tensor, x1: Option<&Tensor>, size: Option<(usize, usize)>) -> Result<Tensor> {
        let mut y = x0.clone();
        if let (Some(rcu), Some(x1)) = (&self.res_conf_unit1, x1) {
            y = (y + rcu.forward(x1)?)?;
        }
        let y = self.res_conf_unit2.forward(&y)?;
        let (_, _, h, w) = y.dims4()?;
        let (th, tw) = size.unwrap_or((2 * h, 2 * w));
        let y = upsample_bilinear(&y, th, tw)?;
        self.out_conv.forward(&y)
    }
}

/// The sin/cos UV embedding of `create_uv_grid` + `position_grid_to_embed`, times 0.1:
/// [1, C, h, w] for a map of h x w cells of an image with aspect `aspect` = W / H.
fn pos_embed(h: usize, w: usize, c: usize, aspect: f64, dev: &candle_core::Device) -> Result<Tensor> {
    let diag = (aspect * aspect + 1.0).sqrt();
    let (sx, sy) = (aspect / diag, 1.0 / diag);
    // float32 linspace as the reference builds it, then float64 for the trigonometry.
    let lin = |n: usize, span: f64| -> Vec<f64> {
        let start = (-span * (n as f64 - 1.0) / n as f64) as f32;
        let end = (span * (n as f64 - 1.0) / n as f64) as f32;
        if n == 1 {
            return vec![start as f64];
        }
        let step = (end - start) / (n as f32 - 1.0);
        (0..n)
            .map(|i| {
                // torch.linspace fills the first half from start and the second from end.
                let v = if i < n / 2 { start + step * i as f32 } else { end - step * (n - 1 - i) as f32 };
                v as f64
            })
            .collect()
    };
    let xs = lin(w, sx);
    let ys = lin(h, sy);
    let q = c / 4;
    let omega: Vec<f64> = (0..q).map(|k| 1.0 / 100f64.powf(k as f64 / (c as f64 / 4.0))).collect();
    let mut data = vec![0f32; c * h * w];
    for i in 0..h {
        for j in 0..w {
            let (x, y) = (xs[j], ys[i]);
            for k in 0..q {
                let (ax, ay) = (x * omega[k], y * omega[k]);
                let px = i * w + j;
                data[k * h * w + px] = ax.sin() as f32 * 0.1;
                data[(q + k) * h * w + px] = ax.cos() as f32 * 0.1;
                data[(2 * q + k) * h * w + px] = ay.sin() as f32 * 0.1;
                data[(3 * q + k) * h * w + px] = ay.cos() as f32 * 0.1;
            }
        }
    }
    Tensor::from_vec(data, (1, c, h, w), dev)
}

/// ConvTranspose2d with stride == kernel and no padding (non-overlapping), as one matmul:
/// candle's CPU conv-transpose is a direct loop, far slower than gemm for these sizes.
struct PatchUpsample {
    /// [ci, co * k * k].
    weight: Tensor,
    bias: Tensor,
    k: usize,
    co: usize,
}

impl PatchUpsample {
    fn new(c: usize, k: usize, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((c, c, k, k), "weight")?.reshape((c, c * k * k))?;
        Ok(Self { weight, bias: vb.get(c, "bias")?, k, co: c })
    }

    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        let (n, ci, h, w) = x.dims4()?;
        let k = self.k;
        let cols = x.permute((0, 2, 3, 1))?.reshape((n * h * w, ci))?.matmul(&self.weight)?; // (N*h*w, co*k*k)
        let y = cols.reshape((n, h, w, self.co, k, k))?.permute((0, 3, 1, 4, 2, 5))?.reshape((n, self.co, h * k, w * k))?;
        y.broadcast_add(&self.bias.reshape((1, self.co, 1, 1))?)
    }
}

enum Resize {
    Up(PatchUpsample),
    Identity,
    Down(Conv),
}

/// A DPT head.
pub struct DptHead {
    norm: LayerNorm,
    projects: Vec<Conv>,
    resize: Vec<Resize>,
    layer_rn: Vec<Conv>,
    refinenet: Vec<FeatureFusionBlock>,
    output_conv1: Conv,
    output_conv2_0: Conv,
    output_conv2_2: Conv,
    cfg: DptConfig,
    patch: usize,
}

/// The activated outputs of a DPT head.
pub struct DptOutput {
    /// Prediction [N, H, W, output_dim - 1].
    pub value: Tensor,
    /// Confidence [N, H, W].
    pub conf: Tensor,
}

impl DptHead {
    /// Runs the head's 3 x 3 convolutions in bf16 x bf16 -> f32 where the CPU has AMX
    /// ([`crate::bf16::PackedConv3x3`]); `false` (and CPUs without AMX) keeps f32.
    pub fn set_bf16(&mut self, on: bool) -> Result<()> {
        for conv in self.layer_rn.iter_mut().chain([&mut self.output_conv1, &mut self.output_conv2_0]) {
            conv.set_bf16(on)?;
        }
        for block in &mut self.refinenet {
            block.set_bf16(on)?;
        }
        Ok(())
    }

    /// Loads `depth_head.*` or `point_head.*`.
    pub fn new(cfg: &DptConfig, dim_in: usize, patch: usize, vb: VarBuilder) -> Result<Self> {
        let oc = cfg.out_channels;
        let f = cfg.features;
        let projects = (0..4).map(|k| conv(dim_in, oc[k], 1, 1, 0, true, vb.pp("projects").pp(k))).collect::<Result<Vec<_>>>()?;
        let rl = vb.pp("resize_layers");
        let up = |k: usize, s: usize| -> Result<Resize> { Ok(Resize::Up(PatchUpsample::new(oc[k], s, rl.pp(k))?)) };
        let resize = vec![up(0, 4)?, up(1, 2)?, Resize::Identity, Resize::Down(conv(oc[3], oc[3], 3, 2, 1, true, rl.pp(3))?)];
        let sc = vb.pp("scratch");
        let layer_rn = (0..4).map(|k| conv(oc[k], f, 3, 1, 1, false, sc.pp(format!("layer{}_rn", k + 1)))).collect::<Result<Vec<_>>>()?;
        let refinenet = (0..4).map(|k| FeatureFusionBlock::new(f, k != 3, sc.pp(format!("refinenet{}", k + 1)))).collect::<Result<Vec<_>>>()?;
        let oc2 = sc.pp("output_conv2");
        Ok(Self {
            norm: LayerNorm::new(dim_in, 1e-5, vb.pp("norm"))?,
            projects,
            resize,
            layer_rn,
            refinenet,
            output_conv1: conv(f, f / 2, 3, 1, 1, true, sc.pp("output_conv1"))?,
            output_conv2_0: conv(f / 2, 32, 3, 1, 1, true, oc2.pp(0))?,
            output_conv2_2: conv(32, cfg.output_dim, 1, 1, 0, true, oc2.pp(2))?,
            cfg: cfg.clone(),
            patch,
        })
    }

    /// Runs the head on frames `[s0, s0 + n)` of the layers: each [B, S, P', 2C]. The image is
    /// `hh x ww` pixels. Returns activations for B * n frames.
    pub fn forward(&self, layers: &[Option<Tensor>], patch_start: usize, hh: usize, ww: usize, s0: usize, n: usize) -> Result<DptOutput> {
        let (h, w) = (hh / self.patch, ww / self.patch);
        let aspect = ww as f64 / hh as f64;
        let mut feats = Vec::with_capacity(4);
        for k in 0..4 {
            let l = self.cfg.intermediate_layer_idx[k];
            let t = layers[l].as_ref().ok_or_else(|| candle_core::Error::Msg(format!("aggregator layer {l} was not kept")))?;
            let (b, _, pp, c) = t.dims4()?;
            let x = t.narrow(1, s0, n)?.narrow(2, patch_start, pp - patch_start)?.reshape((b * n, h * w, c))?;
            let x = self.norm.forward(&x.contiguous()?)?;
            let x = x.transpose(1, 2)?.reshape((b * n, c, h, w))?;
            let mut x = self.projects[k].forward(&x)?;
            if self.cfg.pos_embed {
                x = x.broadcast_add(&pos_embed(h, w, self.cfg.out_channels[k], aspect, x.device())?.to_dtype(x.dtype())?)?;
            }
            let x = match &self.resize[k] {
                Resize::Up(c) => c.forward(&x)?,
                Resize::Identity => x,
                Resize::Down(c) => c.forward(&x)?,
            };
            feats.push(self.layer_rn[k].forward(&x)?);
        }
        let size = |t: &Tensor| -> Result<(usize, usize)> { Ok((t.dim(2)?, t.dim(3)?)) };
        let y = self.refinenet[3].forward(&feats[3], None, Some(size(&feats[2])?))?;
        let y = self.refinenet[2].forward(&y, Some(&feats[2]), Some(size(&feats[1])?))?;
        let y = self.refinenet[1].forward(&y, Some(&feats[1]), Some(size(&feats[0])?))?;
        let y = self.refinenet[0].forward(&y, Some(&feats[0]), None)?;
        let y = self.output_conv1.forward(&y)?;
        let (oh, ow) = (h * self.patch / self.cfg.down_ratio, w * self.patch / self.cfg.down_ratio);
        let mut y = upsample_bilinear(&y, oh, ow)?;
        if self.cfg.pos_embed {
            y = y.broadcast_add(&pos_embed(oh, ow, self.cfg.features / 2, aspect, y.device())?.to_dtype(y.dtype())?)?;
        }
        let y = self.output_conv2_2.forward(&self.output_conv2_0.forward(&y)?.relu()?)?; // (N, out, H, W)
        let y = y.permute((0, 2, 3, 1))?; // (N, H, W, out)
        let od = self.cfg.output_dim;
        let v = y.narrow(D::Minus1, 0, od - 1)?;
        let conf = y.narrow(D::Minus1, od - 1, 1)?.squeeze(D::Minus1)?;
        let value = match self.cfg.activation.as_str() {
            "exp" => v.exp()?,
            "inv_log" => (v.sign()? * (v.abs()?.exp()? - 1.0)?)?,
            "linear" => v,
            "relu" => v.relu()?,
            other => candle_core::bail!("DPT activation {other:?} is not supported"),
        };
        let conf = match self.cfg.conf_activation.as_str() {
            "expp1" => (conf.exp()? + 1.0)?,
            "expp0" => conf.exp()?,
            other => candle_core::bail!("DPT confidence activation {other:?} is not supported"),
        };
        Ok(DptOutput { value: value.contiguous()?, conf: conf.contiguous()? })
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;
    use candle_core::{DType, Device};

    /// The parallel resize gives candle's bits, up and down, to one row or column.
    #[test]
    fn parallel_bilinear_resize_matches_candles_bit_for_bit() {
        let x = Tensor::randn(0f32, 1.0, (2, 3, 5, 7), &Device::Cpu).unwrap();
        for (th, tw) in [(10, 14), (37, 29), (3, 4), (1, 9), (5, 7)] {
            let want = x.upsample_bilinear2d(th, tw, true).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let got = upsample_bilinear(&x, th, tw).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(got.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), want.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), "{th} x {tw}");
        }
    }

    /// The nine-tap 3 x 3 path (the input read in place, the copies over the channels in
    /// parallel, the bias added after the taps) against candle's own convolution, with and
    /// without a bias, on two frames.
    #[test]
    fn tap_convolution_matches_candles_conv2d() {
        let dev = Device::Cpu;
        let (n, c, co, h, w) = (2, 5, 7, 6, 9);
        for bias in [true, false] {
            let mut tensors = std::collections::HashMap::from([("weight".to_string(), Tensor::randn(0f32, 0.3, (co, c, 3, 3), &dev).unwrap())]);
            if bias {
                tensors.insert("bias".to_string(), Tensor::randn(0f32, 1.0, co, &dev).unwrap());
            }
            let conv = conv(c, co, 3, 1, 1, bias, VarBuilder::from_tensors(tensors, DType::F32, &dev)).unwrap();
            assert!(conv.taps.is_some());
            let x = Tensor::randn(0f32, 1.0, (n, c, h, w), &dev).unwrap();
            let want = conv.inner.forward(&x).unwrap();
            let got = conv.forward(&x).unwrap();
            assert_eq!(got.dims(), want.dims());
            let err = (got - want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "bias {bias}: max error {err}");
        }
    }
}
