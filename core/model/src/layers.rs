//! Transformer building blocks shared by the DINOv2 patch embed, the aggregator and the camera
//! trunk: Linear (with optional unmerged LoRA), LayerNorm, MLP, attention (QK-norm, 2D RoPE;
//! flash-style at inference, query-tiled in training graphs, so long global sequences never
//! materialise all score matrices), LayerScale and the pre-norm block. Module and key names
//! follow the reference exactly.

use std::sync::Arc;

use candle_core::{CpuStorage, CustomOp1, CustomOp2, CustomOp3, D, DType, InplaceOp1, Layout, Module, Result, Shape, Tensor};
use candle_nn::VarBuilder;
use rayon::prelude::*;

use super::bf16::{Epilogue, Kernel, PackedWeight};
use super::blas::{self, Blas};
use super::weights::LoraPair;

/// A Linear layer, `y = x W^T + b`, optionally with an unmerged LoRA `+ s (x A^T) B^T`.
#[derive(Clone, Debug)]
pub struct Linear {
    /// [out, in].
    pub weight: Tensor,
    /// [out].
    pub bias: Option<Tensor>,
    /// LoRA kept beside the weight (training / adapter switching).
    pub lora: Option<LoraPair>,
    /// The weight in bf16, packed for the bf16 kernels ([`Linear::use_bf16`]); inference only.
    bf16: Option<Arc<Bf16Linear>>,
    /// The kernel of this layer's bf16 product in training graphs ([`Linear::train_in_bf16`]).
    training_bf16: Option<Kernel>,
}

impl Linear {
    /// Loads `weight` [out, in] and, if `bias`, `bias` [out] under `vb`.
    pub fn new(in_dim: usize, out_dim: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        let weight = vb.get((out_dim, in_dim), "weight")?;
        let bias = if bias { Some(vb.get(out_dim, "bias")?) } else { None };
        Ok(Linear { weight, bias, lora: None, bf16: None, training_bf16: None })
    }

    /// Runs this layer's product in bf16 x bf16 -> f32 from now on (f32 inputs on the CPU
    /// that record no gradient; anything else takes the f32 path). The weight is rounded and
    /// packed once here, and `weight` itself is kept in bf16 from then on, so that the layer
    /// holds 4 bytes a parameter as in f32, not 6 (VGGT-1B: 2.4 GB less). A layer with an
    /// unmerged LoRA pair stays f32: its weight changes.
    pub fn use_bf16(&mut self, kernel: Kernel) -> Result<()> {
        if self.lora.is_some() || !self.weight.device().is_cpu() || self.bf16.is_some() {
            return Ok(());
        }
        let (n, k) = self.weight.dims2()?;
        let w = self.weight.to_dtype(DType::F32)?.flatten_all()?.to_vec1::<f32>()?;
        let bias = match &self.bias {
            Some(b) => Some(b.to_dtype(DType::F32)?.to_vec1::<f32>()?),
            None => None,
        };
        self.bf16 = Some(Arc::new(Bf16Linear { weight: PackedWeight::new(&w, n, k, kernel), bias }));
        self.weight = self.weight.to_dtype(DType::BF16)?;
        Ok(())
    }

    /// Back to the f32 product, on the bf16-rounded weight [`Linear::use_bf16`] kept (load
    /// the model again for the original f32 weights).
    pub fn use_f32(&mut self) -> Result<()> {
        if self.bf16.take().is_some() {
            self.weight = self.weight.to_dtype(DType::F32)?;
        }
        Ok(())
    }

    /// In training graphs (an input or a weight that records gradients, f32 on the CPU), runs
    /// the product `x W^T` as bf16 x bf16 -> f32 through `kernel` (`None`: f32), the way
    /// PyTorch's autocast trains: both operands rounded to bf16, and in the backward pass the
    /// input's gradient `g W` and the weight's `g^T x` likewise, on bf16-rounded operands.
    /// The bias, an unmerged LoRA pair and the GELU stay f32. The weight is packed on every
    /// call, as it changes every step (a pass over the weight, against the product's
    /// `rows` passes).
    pub fn train_in_bf16(&mut self, kernel: Option<Kernel>) {
        self.training_bf16 = kernel;
    }

    /// `gelu(self(x))` (exact GELU): in the bf16 kernel's store where that kernel runs; at f32
    /// inference on the CPU in place on the product's output ([`gelu_in_place`]).
    pub fn forward_gelu(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_then(x, Epilogue::Gelu)
    }

    /// `epilogue(x W^T + b)` for `x` (..., in): the bf16 kernel, the BLAS or candle's matmul.
    fn forward_then(&self, x: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
        if let Some(y) = self.forward_bf16(x, epilogue) {
            return y;
        }
        if let Some(y) = self.forward_bf16_training(x, epilogue) {
            return y;
        }
        // (..., in) -> (..., out), flattening leading dims for one matmul.
        let dims = x.dims().to_vec();
        let in_dim = *dims.last().expect("a Linear's input has a last dimension");
        let rows: usize = dims[..dims.len() - 1].iter().product();
        let x2 = x.reshape((rows, in_dim))?;
        let y = match blas::active().and_then(|b| self.forward_blas(&x2, rows, in_dim, b)) {
            Some(y) => epilogue_in_place(y?, epilogue)?,
            None => self.forward_candle(&x2, epilogue)?,
        };
        let mut out = dims;
        *out.last_mut().expect("a Linear's input has a last dimension") = self.weight.dim(0)?;
        y.reshape(out)
    }

    /// The bf16 product (..., in) -> (..., out) with `epilogue`, where this layer runs it on
    /// this input; `None` where the f32 path must run.
    fn forward_bf16(&self, x: &Tensor, epilogue: Epilogue) -> Option<Result<Tensor>> {
        let op = self.bf16.as_ref()?;
        if x.dtype() != DType::F32 || !x.device().is_cpu() || x.track_op() {
            return None;
        }
        let mut dims = x.dims().to_vec();
        let in_dim = *dims.last()?;
        let rows: usize = dims[..dims.len() - 1].iter().product();
        *dims.last_mut()? = op.weight.n();
        let run = || -> Result<Tensor> {
            let x2 = x.reshape((rows, in_dim))?.contiguous()?;
            let y = match epilogue {
                Epilogue::None => x2.apply_op1_no_bwd(op.as_ref())?,
                Epilogue::Gelu => x2.apply_op1_no_bwd(&Bf16LinearGelu(op.as_ref()))?,
            };
            y.reshape(dims)
        };
        Some(run())
    }

    /// The bf16 product of a training graph ([`Linear::train_in_bf16`]), or `None` where the
    /// f32 path must run.
    fn forward_bf16_training(&self, x: &Tensor, epilogue: Epilogue) -> Option<Result<Tensor>> {
        let kernel = self.training_bf16?;
        let graph = x.track_op() || self.weight.track_op();
        if !graph || x.dtype() != DType::F32 || self.weight.dtype() != DType::F32 || !x.device().is_cpu() {
            return None;
        }
        let run = || -> Result<Tensor> {
            let mut dims = x.dims().to_vec();
            let in_dim = *dims.last().expect("a Linear's input has a last dimension");
            let rows: usize = dims[..dims.len() - 1].iter().product();
            let x2 = x.reshape((rows, in_dim))?.contiguous()?;
            let mut y = x2.apply_op2(&self.weight.contiguous()?, Bf16Product { kernel })?;
            if let Some(low) = self.lora_term(&x2)? {
                y = (y + low)?;
            }
            if let Some(b) = &self.bias {
                y = y.broadcast_add(b)?;
            }
            if epilogue == Epilogue::Gelu {
                y = y.gelu_erf()?;
            }
            *dims.last_mut().expect("a Linear's input has a last dimension") = self.weight.dim(0)?;
            y.reshape(dims)
        };
        Some(run())
    }

    /// The unmerged LoRA pair's `s (x A^T) B^T` for `x` [rows, in], in f32 (where there is one).
    fn lora_term(&self, x: &Tensor) -> Result<Option<Tensor>> {
        let Some(l) = &self.lora else { return Ok(None) };
        Ok(Some((x.matmul(&l.a.t()?)?.matmul(&l.b.t()?)? * l.scale)?))
    }

    /// `x W^T + b` for `x` [rows, in] through `blas` ([`crate::blas`]) where this is an f32
    /// product at inference big enough to gain; `None` where candle's matmul must run
    /// (training graphs, LoRA kept beside the weight, other dtypes, small products).
    fn forward_blas(&self, x: &Tensor, rows: usize, in_dim: usize, blas: &'static Blas) -> Option<Result<Tensor>> {
        let n = self.weight.dim(0).ok()?;
        if self.lora.is_some() || !host_f32_inference(&self.weight) || !self.bias.as_ref().is_none_or(host_f32_inference) {
            return None;
        }
        if x.dtype() != DType::F32 || !x.device().is_cpu() || x.track_op() || !blas::worth_it(rows, n, in_dim) {
            return None;
        }
        let op = BlasLinear(blas);
        let run = || -> Result<Tensor> {
            let x = x.contiguous()?;
            match &self.bias {
                Some(b) => x.apply_op3_no_bwd(&self.weight, b, &op),
                None => x.apply_op2_no_bwd(&self.weight, &op),
            }
        };
        Some(run())
    }

    /// `epilogue(x W^T (+ LoRA) + b)` for `x` [rows, in] through candle's matmul: training
    /// graphs, LoRA kept beside the weight, and every product the bf16 kernel and the BLAS do
    /// not take. At f32 inference the bias and the epilogue go over the product in place, in
    /// one pass ([`BiasInPlace`]).
    fn forward_candle(&self, x: &Tensor, epilogue: Epilogue) -> Result<Tensor> {
        // After use_bf16 the weight is stored in bf16; an input the bf16 kernel does not take
        // (another dtype, a training graph) multiplies it in its own dtype.
        let weight = if self.weight.dtype() == x.dtype() { self.weight.clone() } else { self.weight.to_dtype(x.dtype())? };
        let mut y = x.matmul(&weight.t()?)?;
        if let Some(low) = self.lora_term(x)? {
            y = (y + low)?;
        }
        let Some(b) = &self.bias else { return epilogue_in_place(y, epilogue) };
        if host_f32_inference(&y) && host_f32_inference(b) && b.rank() == 1 && b.dim(0)? > 0 && y.rank() == 2 && y.dim(1)? == b.dim(0)? {
            // `y` is the product's own new buffer: nothing else shares it.
            y.inplace_op2(b, &BiasInPlace(epilogue))?;
            return Ok(y);
        }
        epilogue_in_place(y.broadcast_add(b)?, epilogue)
    }
}

/// The custom op of an f32 Linear through the system BLAS: `x W^T (+ b)`, the bias written
/// into the output first and the product added to it (no second pass over the output).
struct BlasLinear(&'static Blas);

impl BlasLinear {
    fn run(&self, x: (&CpuStorage, &Layout), weight: (&CpuStorage, &Layout), bias: Option<(&CpuStorage, &Layout)>) -> Result<(CpuStorage, Shape)> {
        fn dense<'a>(what: &str, (storage, layout): (&'a CpuStorage, &Layout)) -> Result<&'a [f32]> {
            let CpuStorage::F32(data) = storage else { candle_core::bail!("blas-linear: {what} is not f32") };
            let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("blas-linear: {what} is not contiguous") };
            Ok(&data[start..end])
        }
        let (m, k) = x.1.shape().dims2()?;
        let (n, weight_k) = weight.1.shape().dims2()?;
        if k != weight_k {
            candle_core::bail!("blas-linear: input width {k}, weight takes {weight_k}");
        }
        let (a, w) = (dense("the input", x)?, dense("the weight", weight)?);
        let mut out = match bias {
            Some(b) => {
                let b = dense("the bias", b)?;
                if b.len() != n {
                    candle_core::bail!("blas-linear: bias of {} for {n} outputs", b.len());
                }
                b.repeat(m)
            }
            None => vec![0f32; m * n],
        };
        self.0.matmul_transposed(a, w, (m, n, k), &mut out, bias.is_some());
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

impl CustomOp2 for BlasLinear {
    fn name(&self) -> &'static str {
        "blas-linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), None)
    }
}

impl CustomOp3 for BlasLinear {
    fn name(&self) -> &'static str {
        "blas-linear"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout, s3: &CpuStorage, l3: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run((s1, l1), (s2, l2), Some((s3, l3)))
    }
}

/// Whether `t` is a contiguous f32 CPU tensor outside a training graph: what the host-buffer
/// kernels of inference (BLAS, in-place bias and GELU, one-pass RoPE) take.
fn host_f32_inference(t: &Tensor) -> bool {
    t.dtype() == DType::F32 && t.device().is_cpu() && !t.track_op() && t.is_contiguous()
}

/// Exact GELU of `t` written over `t`'s own storage where `t` is a contiguous f32 CPU tensor
/// outside a training graph (returns `false`, changing nothing, otherwise): every tensor that
/// shares the storage sees the change, so call it only on a tensor just computed. Inference's
/// GELU after `fc1` ([`Linear::forward_gelu`]).
pub fn gelu_in_place(t: &Tensor) -> Result<bool> {
    if !host_f32_inference(t) {
        return Ok(false);
    }
    t.inplace_op1(&GeluInPlace)?;
    Ok(true)
}

/// Exact GELU over an f32 CPU buffer in place, the rows split over rayon's threads, with the
/// bf16 path's vectorising erf ([`Epilogue::Gelu`], 5e-7 from libm's): candle's `gelu_erf` calls
/// libm's `erff` once an element into a new buffer, 72 ms of VGGT-1B's fc1 output at 2 x 518 on
/// two threads (the `bf16` bench's element-wise table).
struct GeluInPlace;

/// Elements per rayon task: large enough that splitting costs nothing next to the work.
const GELU_CHUNK: usize = 1 << 14;

impl InplaceOp1 for GeluInPlace {
    fn name(&self) -> &'static str {
        "gelu-erf-in-place"
    }

    fn cpu_fwd(&self, storage: &mut CpuStorage, layout: &Layout) -> Result<()> {
        let (CpuStorage::F32(data), Some((start, end))) = (storage, layout.contiguous_offsets()) else {
            candle_core::bail!("gelu-erf-in-place: takes a contiguous f32 tensor");
        };
        let gelu: fn(&mut [f32]) = gelu_kernel();
        data[start..end].par_chunks_mut(GELU_CHUNK).for_each(gelu);
        Ok(())
    }
}

/// The GELU loop compiled for AVX2 + FMA where the CPU has them, else for the baseline.
fn gelu_kernel() -> fn(&mut [f32]) {
    #[cfg(target_arch = "x86_64")]
    if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
        // SAFETY: chosen only where the CPU reports AVX2 and FMA.
        return |values| unsafe { gelu_avx2_fma(values) };
    }
    gelu_slice
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn gelu_avx2_fma(values: &mut [f32]) {
    gelu_slice(values)
}

#[inline(always)]
fn gelu_slice(values: &mut [f32]) {
    values.iter_mut().for_each(|v| *v = Epilogue::Gelu.apply(*v));
}

/// [`Bf16Linear`] with the GELU epilogue.
struct Bf16LinearGelu<'a>(&'a Bf16Linear);

impl CustomOp1 for Bf16LinearGelu<'_> {
    fn name(&self) -> &'static str {
        "bf16-linear-gelu"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        self.0.run(storage, layout, Epilogue::Gelu)
    }
}

/// The custom op of a bf16 Linear: `x W^T + b` through [`PackedWeight::matmul`].
#[derive(Debug)]
struct Bf16Linear {
    weight: PackedWeight,
    bias: Option<Vec<f32>>,
}

impl CustomOp1 for Bf16Linear {
    fn name(&self) -> &'static str {
        "bf16-linear"
    }

    fn cpu_fwd(&self, storage: &CpuStorage, layout: &Layout) -> Result<(CpuStorage, Shape)> {
        self.run(storage, layout, Epilogue::None)
    }
}

impl Bf16Linear {
    fn run(&self, storage: &CpuStorage, layout: &Layout, epilogue: Epilogue) -> Result<(CpuStorage, Shape)> {
        let CpuStorage::F32(data) = storage else { candle_core::bail!("bf16-linear takes f32 input") };
        let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("bf16-linear takes contiguous input") };
        let (m, k) = layout.shape().dims2()?;
        if k != self.weight.k() {
            candle_core::bail!("bf16-linear: input width {k}, weight takes {}", self.weight.k());
        }
        let n = self.weight.n();
        let mut out = vec![0f32; m * n];
        self.weight.matmul_then(&data[start..end], m, self.bias.as_deref(), epilogue, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }
}

/// The product `a b^T` of f32 matrices `a` [m, k] and `b` [n, k] in bf16 x bf16 -> f32
/// ([`PackedWeight`], `b` packed per call), with its backward pass in the same kernel: the
/// training graphs' Linear ([`Linear::train_in_bf16`]).
struct Bf16Product {
    kernel: Kernel,
}

impl Bf16Product {
    /// `a b^T` outside the graph: the backward pass's products.
    fn apply(&self, a: &Tensor, b: &Tensor) -> Result<Tensor> {
        a.contiguous()?.apply_op2_no_bwd(&b.contiguous()?, self)
    }
}

impl CustomOp2 for Bf16Product {
    fn name(&self) -> &'static str {
        "bf16-product"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        fn dense<'a>(what: &str, storage: &'a CpuStorage, layout: &Layout) -> Result<&'a [f32]> {
            let CpuStorage::F32(data) = storage else { candle_core::bail!("bf16-product: {what} is not f32") };
            let Some((start, end)) = layout.contiguous_offsets() else { candle_core::bail!("bf16-product: {what} is not contiguous") };
            Ok(&data[start..end])
        }
        let ((m, k), (n, b_k)) = (l1.shape().dims2()?, l2.shape().dims2()?);
        if k != b_k {
            candle_core::bail!("bf16-product: [{m}, {k}] times [{n}, {b_k}]^T");
        }
        let packed = PackedWeight::new(dense("the weight", s2, l2)?, n, k, self.kernel);
        let mut out = vec![0f32; m * n];
        packed.matmul(dense("the input", s1, l1)?, m, None, &mut out);
        Ok((CpuStorage::F32(out), Shape::from((m, n))))
    }

    /// `y = a b^T`: `da = g b`, `db = g^T a`, each a bf16 product; a gradient nobody records
    /// is not computed.
    fn bwd(&self, a: &Tensor, b: &Tensor, _y: &Tensor, g: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let da = if a.track_op() { Some(self.apply(g, &b.t()?)?) } else { None };
        let db = if b.track_op() { Some(self.apply(&g.t()?, &a.t()?)?) } else { None };
        Ok((da, db))
    }
}

impl Module for Linear {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.forward_then(x, Epilogue::None)
    }
}

/// `epilogue(y)` for a product `y` that no other tensor shares: in place at f32 inference
/// ([`gelu_in_place`]), else candle's exact GELU.
fn epilogue_in_place(y: Tensor, epilogue: Epilogue) -> Result<Tensor> {
    match epilogue {
        Epilogue::None => Ok(y),
        Epilogue::Gelu if gelu_in_place(&y)? => Ok(y),
        Epilogue::Gelu => y.gelu_erf(),
    }
}

/// `y[r, j] = epilogue(y[r, j] + b[j])` over a contiguous f32 [rows, n] product in place, the
/// rows split over rayon: one pass instead of candle's `broadcast_add` into a new buffer and the
/// GELU's own pass. The sum is the one rounding `broadcast_add` makes, so the bits are its.
struct BiasInPlace(Epilogue);

impl candle_core::InplaceOp2 for BiasInPlace {
    fn name(&self) -> &'static str {
        "bias-in-place"
    }

    fn cpu_fwd(&self, s1: &mut CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<()> {
        let (CpuStorage::F32(y), CpuStorage::F32(b), Some((y0, y1)), Some((b0, b1))) = (s1, s2, l1.contiguous_offsets(), l2.contiguous_offsets()) else {
            candle_core::bail!("bias-in-place: takes contiguous f32 tensors");
        };
        let bias = &b[b0..b1];
        let gelu = (self.0 == Epilogue::Gelu).then(gelu_kernel);
        y[y0..y1].par_chunks_mut(bias.len()).with_min_len(16).for_each(|row| {
            row.iter_mut().zip(bias).for_each(|(v, b)| *v += *b);
            if let Some(gelu) = gelu {
                gelu(row);
            }
        });
        Ok(())
    }
}

/// LayerNorm over the last dimension, with or without affine parameters.
#[derive(Clone, Debug)]
pub struct LayerNorm {
    weight: Option<Tensor>,
    bias: Option<Tensor>,
    eps: f64,
    dim: usize,
}

impl LayerNorm {
    /// Affine LayerNorm (`weight`, `bias`).
    pub fn new(dim: usize, eps: f64, vb: VarBuilder) -> Result<Self> {
        Ok(LayerNorm { weight: Some(vb.get(dim, "weight")?), bias: Some(vb.get(dim, "bias")?), eps, dim })
    }

    /// LayerNorm without parameters.
    pub fn no_affine(dim: usize, eps: f64) -> Self {
        LayerNorm { weight: None, bias: None, eps, dim }
    }
}

impl Module for LayerNorm {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        if let (Some(w), Some(b)) = (&self.weight, &self.bias) {
            // The fused kernel has no backward pass: training takes the composed ops below.
            if x.dtype() == DType::F32 && x.is_contiguous() && !x.track_op() && !w.track_op() {
                return candle_nn::ops::layer_norm(x, w, b, self.eps as f32);
            }
        }
        debug_assert_eq!(x.dim(D::Minus1)?, self.dim);
        let mean = x.mean_keepdim(D::Minus1)?;
        let xc = x.broadcast_sub(&mean)?;
        let var = xc.sqr()?.mean_keepdim(D::Minus1)?;
        let mut y = xc.broadcast_div(&(var + self.eps)?.sqrt()?)?;
        if let (Some(w), Some(b)) = (&self.weight, &self.bias) {
            y = y.broadcast_mul(w)?.broadcast_add(b)?;
        }
        Ok(y)
    }
}

/// `fc1` -> exact GELU -> `fc2`.
#[derive(Clone, Debug)]
pub struct Mlp {
    /// First Linear.
    pub fc1: Linear,
    /// Second Linear.
    pub fc2: Linear,
}

impl Mlp {
    /// Loads `fc1` [hidden, dim] and `fc2` [out, hidden].
    pub fn new(dim: usize, hidden: usize, out: usize, bias: bool, vb: VarBuilder) -> Result<Self> {
        Ok(Mlp { fc1: Linear::new(dim, hidden, bias, vb.pp("fc1"))?, fc2: Linear::new(hidden, out, bias, vb.pp("fc2"))? })
    }
}

impl Module for Mlp {
    fn forward(&self, x: &Tensor) -> Result<Tensor> {
        self.fc2.forward(&self.fc1.forward_gelu(x)?)
    }
}

/// cos/sin tables of 2D RoPE for a sequence of (y, x) positions.
#[derive(Clone, Debug)]
pub struct Rope2d {
    /// [N, head_dim/2] for the y half and the x half: cos.
    cos_y: Tensor,
    sin_y: Tensor,
    cos_x: Tensor,
    sin_x: Tensor,
    /// The four tables side by side, [N, 4 * head_dim/2] (cos y, sin y, cos x, sin x): what
    /// inference's one-pass kernel ([`RopeOp`]) reads.
    packed: Tensor,
}

impl Rope2d {
    /// Tables for integer positions `(y, x)` of every token, head dimension `head_dim`,
    /// frequencies `base^(-4k/head_dim)` (rotate-half pairs within each half).
    pub fn new(positions: &[(u32, u32)], head_dim: usize, base: f64, device: &candle_core::Device) -> Result<Self> {
        let half = head_dim / 2;
        let q = half / 2;
        // f32 tables as the reference builds them: inv_freq in f32, angle cast before cos/sin.
        let inv: Vec<f32> = (0..q).map(|k| (1.0 / base.powf((2 * k) as f64 / half as f64)) as f32).collect();
        let table = |pick: fn(&(u32, u32)) -> u32| -> Result<(Tensor, Tensor)> {
            let mut c = Vec::with_capacity(positions.len() * half);
            let mut s = Vec::with_capacity(positions.len() * half);
            for p in positions {
                let pos = pick(p) as f32;
                for rep in 0..2 {
                    let _ = rep;
                    for f in &inv {
                        let a = pos * f;
                        c.push(a.cos());
                        s.push(a.sin());
                    }
                }
            }
            Ok((Tensor::from_vec(c, (positions.len(), half), device)?, Tensor::from_vec(s, (positions.len(), half), device)?))
        };
        let (cos_y, sin_y) = table(|p| p.0)?;
        let (cos_x, sin_x) = table(|p| p.1)?;
        Self::from_tables(cos_y, sin_y, cos_x, sin_x)
    }

    fn from_tables(cos_y: Tensor, sin_y: Tensor, cos_x: Tensor, sin_x: Tensor) -> Result<Self> {
        let packed = Tensor::cat(&[&cos_y, &sin_y, &cos_x, &sin_x], 1)?;
        Ok(Rope2d { cos_y, sin_y, cos_x, sin_x, packed })
    }

    /// The tables for `times` repetitions of the sequence (global attention over frames).
    pub fn repeat(&self, times: usize) -> Result<Self> {
        let r = |t: &Tensor| t.repeat((times, 1));
        Self::from_tables(r(&self.cos_y)?, r(&self.sin_y)?, r(&self.cos_x)?, r(&self.sin_x)?)
    }

    fn rotate(u: &Tensor, cos: &Tensor, sin: &Tensor) -> Result<Tensor> {
        // u: (B, H, N, m); rotate-half pairs (j, j + m/2). Tables are f32 (as the reference
        // builds them) and follow u's dtype for f64 gradient checks.
        let (cos, sin) = (&cos.to_dtype(u.dtype())?, &sin.to_dtype(u.dtype())?);
        let m = u.dim(D::Minus1)?;
        let a = u.narrow(D::Minus1, 0, m / 2)?;
        let b = u.narrow(D::Minus1, m / 2, m / 2)?;
        let rot = Tensor::cat(&[&b.neg()?, &a], D::Minus1)?;
        u.broadcast_mul(cos)?.add(&rot.broadcast_mul(sin)?)
    }

    /// Applies the rotation to q or k of shape (B, H, N, head_dim): y on the first half, x on
    /// the second.
    pub fn apply(&self, t: &Tensor) -> Result<Tensor> {
        let d = t.dim(D::Minus1)?;
        if t.rank() == 4
            && d > 0
            && d % 4 == 0
            && t.elem_count() > 0
            && host_f32_inference(t)
            && host_f32_inference(&self.packed)
            && t.dim(2)? == self.packed.dim(0)?
            && self.packed.dim(1)? == 2 * d
        {
            return t.apply_op2_no_bwd(&self.packed, &RopeOp);
        }
        self.apply_composed(t)
    }

    /// [`Rope2d::apply`] through candle's differentiable ops (training graphs, other dtypes).
    fn apply_composed(&self, t: &Tensor) -> Result<Tensor> {
        let d = t.dim(D::Minus1)?;
        let y = Self::rotate(&t.narrow(D::Minus1, 0, d / 2)?, &self.cos_y, &self.sin_y)?;
        let x = Self::rotate(&t.narrow(D::Minus1, d / 2, d / 2)?, &self.cos_x, &self.sin_x)?;
        Tensor::cat(&[&y, &x], D::Minus1)
    }
}

/// The two inputs of a host-buffer [`CustomOp2`] as f32 slices; an error naming `op` unless
/// both are contiguous f32.
fn contiguous_f32_pair<'a>(op: &str, (s1, l1): (&'a CpuStorage, &Layout), (s2, l2): (&'a CpuStorage, &Layout)) -> Result<(&'a [f32], &'a [f32])> {
    let (CpuStorage::F32(a), CpuStorage::F32(b), Some((a0, a1)), Some((b0, b1))) = (s1, s2, l1.contiguous_offsets(), l2.contiguous_offsets()) else {
        candle_core::bail!("{op}: takes contiguous f32 tensors");
    };
    Ok((&a[a0..a1], &b[b0..b1]))
}

/// [`Rope2d::apply`] at f32 inference on the CPU: one pass over (B, H, N, D) instead of the
/// composed ops' ten (2 x narrow, negate, concatenate, two products, a sum, then the halves
/// concatenated: 14.6 ms of q and k in each aggregator block of VGGT-1B at 2 x 518 on two
/// threads, against 2.9 in one pass). Each output is computed with the composed ops' roundings in their order
/// (`u * cos + (-v) * sin`), so the bits are theirs.
struct RopeOp;

impl CustomOp2 for RopeOp {
    fn name(&self) -> &'static str {
        "rope-2d"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, tables) = contiguous_f32_pair("rope-2d", (s1, l1), (s2, l2))?;
        let (_, _, n, d) = l1.shape().dims4()?;
        // Each half of the head dimension rotates pairs (j, j + m/2) of its own m = d/2 values.
        let (half, quarter) = (d / 2, d / 4);
        let mut out = vec![0f32; x.len()];
        out.par_chunks_mut(d).zip(x.par_chunks(d)).enumerate().with_min_len(256).for_each(|(row, (o, u))| {
            let t = &tables[(row % n) * 4 * half..][..4 * half];
            for (axis, (o, u)) in o.chunks_exact_mut(half).zip(u.chunks_exact(half)).enumerate() {
                let (cos, sin) = (&t[2 * axis * half..][..half], &t[(2 * axis + 1) * half..][..half]);
                for j in 0..quarter {
                    let (a, b) = (u[j], u[j + quarter]);
                    o[j] = a * cos[j] + (-b) * sin[j];
                    o[j + quarter] = b * cos[j + quarter] + a * sin[j + quarter];
                }
            }
        });
        Ok((CpuStorage::F32(out), l1.shape().clone()))
    }
}

/// Softmax over the last dimension: candle's fused kernel at inference, the composed
/// (differentiable) form when the scores are part of a training graph.
fn softmax_last_dim(s: &Tensor) -> Result<Tensor> {
    if s.track_op() { candle_nn::ops::softmax(s, D::Minus1) } else { candle_nn::ops::softmax_last_dim(s) }
}

/// Rows of queries processed at once: bounds the score matrix of one head to
/// `QUERY_TILE x N` floats (15,672 tokens -> 64 MB at 1024 rows).
pub const QUERY_TILE: usize = 1024;

/// Softmax attention `softmax(q k^T / sqrt(d)) v` for (B, H, N, D) tensors. On the CPU in f32,
/// flash style ([`crate::flash::attention`]: no score block beyond 64 x 256), in training graphs
/// too (the backward pass is [`crate::flash::attention_backward`]); otherwise (f64 gradient
/// checks, other devices) candle's ops in query tiles per (batch, head), so memory stays
/// `O(tile x N)` instead of `O(H x N^2)`.
pub fn attention(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let self_attention = q.dims() == k.dims() && k.dims() == v.dims();
    if self_attention && q.dtype() == DType::F32 && q.device().is_cpu() {
        let inference = !(q.track_op() || k.track_op() || v.track_op());
        let (q, k, v) = (q.contiguous()?, k.contiguous()?, v.contiguous()?);
        let op = FlashAttention { bf16: false };
        return if inference { q.apply_op3_no_bwd(&k, &v, &op) } else { q.apply_op3(&k, &v, op) };
    }
    attention_composed(q, k, v)
}

/// [`attention`] from candle's differentiable ops, in query tiles per (batch, head): what
/// training graphs outside f32 on the CPU run (and the f32 path before the flash kernel, kept
/// comparable in the `bf16` and `train` benches).
pub fn attention_composed(q: &Tensor, k: &Tensor, v: &Tensor) -> Result<Tensor> {
    let (b, h, n, d) = q.dims4()?;
    let scale = 1.0 / (d as f64).sqrt();
    let q = (q * scale)?;
    if n <= QUERY_TILE {
        let s = q.matmul(&k.t()?.contiguous()?)?;
        let p = softmax_last_dim(&s)?;
        return p.matmul(v);
    }
    let kt = k.t()?.contiguous()?;
    let mut heads = Vec::with_capacity(b * h);
    for bi in 0..b {
        for hi in 0..h {
            let qh = q.narrow(0, bi, 1)?.narrow(1, hi, 1)?.squeeze(0)?.squeeze(0)?; // (N, D)
            let kh = kt.narrow(0, bi, 1)?.narrow(1, hi, 1)?.squeeze(0)?.squeeze(0)?; // (D, N)
            let vh = v.narrow(0, bi, 1)?.narrow(1, hi, 1)?.squeeze(0)?.squeeze(0)?.contiguous()?; // (N, D)
            let mut tiles = Vec::with_capacity(n.div_ceil(QUERY_TILE));
            let mut start = 0;
            while start < n {
                let len = QUERY_TILE.min(n - start);
                let s = qh.narrow(0, start, len)?.contiguous()?.matmul(&kh)?; // (tile, N)
                let p = softmax_last_dim(&s)?;
                tiles.push(p.matmul(&vh)?);
                start += len;
            }
            heads.push(Tensor::cat(&tiles, 0)?);
        }
    }
    Tensor::stack(&heads, 0)?.reshape((b, h, n, d))
}

/// Multi-head self-attention with fused `qkv`, optional per-head QK LayerNorm and RoPE.
#[derive(Clone, Debug)]
pub struct Attention {
    /// Fused [q | k | v] projection.
    pub qkv: Linear,
    /// Output projection.
    pub proj: Linear,
    q_norm: Option<LayerNorm>,
    k_norm: Option<LayerNorm>,
    num_heads: usize,
    /// Attention scores and values through the bf16 flash kernel ([`Attention::use_bf16`]).
    bf16: bool,
}

impl Attention {
    /// Loads `qkv`, `proj` and (with `qk_norm`) `q_norm`/`k_norm` (eps 1e-5).
    pub fn new(dim: usize, num_heads: usize, qkv_bias: bool, proj_bias: bool, qk_norm: bool, vb: VarBuilder) -> Result<Self> {
        let head_dim = dim / num_heads;
        let (q_norm, k_norm) = if qk_norm {
            (Some(LayerNorm::new(head_dim, 1e-5, vb.pp("q_norm"))?), Some(LayerNorm::new(head_dim, 1e-5, vb.pp("k_norm"))?))
        } else {
            (None, None)
        };
        Ok(Attention {
            qkv: Linear::new(dim, 3 * dim, qkv_bias, vb.pp("qkv"))?,
            proj: Linear::new(dim, dim, proj_bias, vb.pp("proj"))?,
            q_norm,
            k_norm,
            num_heads,
            bf16: false,
        })
    }

    /// Runs `qkv` and `proj` in bf16 and, where the CPU has AMX, the scores and the weighted
    /// sum too (flash style, [`crate::bf16::attention`]); `false` goes back to f32.
    pub fn use_bf16(&mut self, on: bool, kernel: Kernel) -> Result<()> {
        self.bf16 = on && crate::bf16::attention_available();
        for linear in [&mut self.qkv, &mut self.proj] {
            if on { linear.use_bf16(kernel)? } else { linear.use_f32()? }
        }
        Ok(())
    }

    /// x: (B, N, C) -> (B, N, C).
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        let (b, n, c) = x.dims3()?;
        let h = self.num_heads;
        let (mut q, mut k, v) = self.split_heads(&self.qkv.forward(x)?, h)?;
        if let Some(r) = rope {
            q = r.apply(&q)?;
            k = r.apply(&k)?;
        }
        let inference = !(q.track_op() || k.track_op() || v.track_op());
        let o = if self.bf16 && inference && q.dtype() == DType::F32 && q.device().is_cpu() {
            q.contiguous()?.apply_op3_no_bwd(&k.contiguous()?, &v, &FlashAttention { bf16: true })?
        } else {
            attention(&q, &k, &v)? // (B, H, N, D)
        };
        let o = o.transpose(1, 2)?.reshape((b, n, c))?;
        self.proj.forward(&o)
    }

    /// `qkv`'s output (B, N, 3C) as q, k, v of shape (B, H, N, D), q and k through their
    /// LayerNorms where the block has them. At f32 inference on the CPU one pass
    /// ([`QkvSplitOp`]); otherwise candle's ops. `h` is the number of heads.
    pub fn split_heads(&self, qkv: &Tensor, h: usize) -> Result<(Tensor, Tensor, Tensor)> {
        let (b, n, c3) = qkv.dims3()?;
        let d = c3 / 3 / h;
        let norms = match (&self.q_norm, &self.k_norm) {
            (Some(qn), Some(kn)) => Some((qn, kn)),
            _ => None,
        };
        let norm_params = match norms {
            Some((qn, kn)) => match (&qn.weight, &qn.bias, &kn.weight, &kn.bias) {
                (Some(qw), Some(qb), Some(kw), Some(kb))
                    if qn.eps == kn.eps && [qw, qb, kw, kb].iter().all(|t| host_f32_inference(t) && t.elem_count() == d) =>
                {
                    Some((Tensor::cat(&[qw, qb, kw, kb], 0)?, qn.eps as f32))
                }
                _ => None,
            },
            None => None,
        };
        if host_f32_inference(qkv) && qkv.elem_count() > 0 && c3 == 3 * h * d && (norms.is_none() || norm_params.is_some()) {
            let out = match norm_params {
                Some((params, eps)) => qkv.apply_op2_no_bwd(&params, &QkvSplitOp { heads: h, norm_eps: Some(eps) })?,
                None => qkv.apply_op2_no_bwd(&Tensor::zeros(0, DType::F32, qkv.device())?, &QkvSplitOp { heads: h, norm_eps: None })?,
            };
            return Ok((out.get(0)?, out.get(1)?, out.get(2)?));
        }
        let qkv = qkv.reshape((b, n, 3, h, d))?.permute((2, 0, 3, 1, 4))?; // (3, B, H, N, D)
        let mut q = qkv.get(0)?.contiguous()?;
        let mut k = qkv.get(1)?.contiguous()?;
        let v = qkv.get(2)?.contiguous()?;
        if let Some((qn, kn)) = norms {
            q = qn.forward(&q)?;
            k = kn.forward(&k)?;
        }
        Ok((q, k, v))
    }
}

/// [`Attention`]'s head split at f32 inference on the CPU: `qkv`'s output (B, N, 3C) read once
/// into (3, B, H, N, D), q and k normalised on the way (the second input packs the q / k
/// LayerNorms' weight, bias, weight, bias; empty without them). Before, three strided copies
/// and two LayerNorm passes, each into a new buffer (11 ms an aggregator block of VGGT-1B at
/// 2 x 518). The LayerNorm is candle's fused kernel's arithmetic in its order (f32 sums, `var
/// = E[x^2] - mean^2`, `(x - mean) * inv_std * w + b`), so the bits are the same.
struct QkvSplitOp {
    heads: usize,
    norm_eps: Option<f32>,
}

/// The output buffer of [`QkvSplitOp`], shared by its tasks, which write disjoint rows.
#[derive(Clone, Copy)]
struct PlanesPtr(*mut f32);

// SAFETY: the tasks write disjoint ranges (see the one use) of a buffer that outlives them.
unsafe impl Send for PlanesPtr {}
// SAFETY: as above.
unsafe impl Sync for PlanesPtr {}

impl PlanesPtr {
    /// The pointer; a method, so that closures capture the Sync wrapper, not the raw field.
    fn get(self) -> *mut f32 {
        self.0
    }
}

impl CustomOp2 for QkvSplitOp {
    fn name(&self) -> &'static str {
        "qkv-split"
    }

    fn cpu_fwd(&self, s1: &CpuStorage, l1: &Layout, s2: &CpuStorage, l2: &Layout) -> Result<(CpuStorage, Shape)> {
        let (x, params) = contiguous_f32_pair("qkv-split", (s1, l1), (s2, l2))?;
        let (b, n, c3) = l1.shape().dims3()?;
        let h = self.heads;
        let d = c3 / 3 / h;
        if self.norm_eps.is_some() && params.len() != 4 * d {
            candle_core::bail!("qkv-split: {} norm parameters for heads of {d}", params.len());
        }
        let mut out = vec![0f32; x.len()];
        // Token-major: each task reads its tokens' rows of 3C floats in order and scatters
        // them to 3H rows of the planes. (Plane-major tasks read D floats at a stride of 3C,
        // a new page per row: 3-5x slower than the strided copies they replaced.)
        let planes = PlanesPtr(out.as_mut_ptr());
        x.par_chunks(c3).enumerate().with_min_len(16).for_each(|(row, src_row)| {
            let (bi, ni) = (row / n, row % n);
            for (group, src) in src_row.chunks_exact(d).enumerate() {
                let (part, hi) = (group / h, group % h);
                let at = (((part * b + bi) * h + hi) * n + ni) * d;
                // SAFETY: `at..at + d` lies inside `out` (part < 3, bi < b, hi < h, ni < n)
                // and is written by this token's task only: (part, bi, hi, ni) is unique to
                // it, and `out` outlives the loop.
                let o = unsafe { std::slice::from_raw_parts_mut(planes.get().add(at), d) };
                match self.norm_eps.filter(|_| part < 2) {
                    None => o.copy_from_slice(src),
                    Some(eps) => {
                        let (w, bias) = (&params[2 * part * d..][..d], &params[(2 * part + 1) * d..][..d]);
                        let (mut sum, mut sum2) = (0f32, 0f32);
                        for &v in src {
                            sum += v;
                            sum2 += v * v;
                        }
                        let mean = sum / d as f32;
                        let var = sum2 / d as f32 - mean * mean;
                        let inv_std = (var + eps).sqrt().recip();
                        for (((o, &s), &w), &bias) in o.iter_mut().zip(src).zip(w).zip(bias) {
                            *o = (s - mean) * inv_std * w + bias;
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(out), Shape::from((3, b, h, n, d))))
    }
}

/// The custom op of the flash attentions over (B, H, N, D) f32 tensors: bf16 products on AMX
/// ([`crate::bf16::attention`]) or f32 ([`crate::flash::attention`]).
struct FlashAttention {
    bf16: bool,
}

impl CustomOp3 for FlashAttention {
    fn name(&self) -> &'static str {
        if self.bf16 { "bf16-flash-attention" } else { "f32-flash-attention" }
    }

    fn cpu_fwd(&self, q: &CpuStorage, lq: &Layout, k: &CpuStorage, lk: &Layout, v: &CpuStorage, lv: &Layout) -> Result<(CpuStorage, Shape)> {
        fn slice<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
            let CpuStorage::F32(data) = s else { candle_core::bail!("flash attention takes f32 input") };
            let Some((start, end)) = l.contiguous_offsets() else { candle_core::bail!("flash attention takes contiguous input") };
            Ok(&data[start..end])
        }
        let (b, h, n, d) = lq.shape().dims4()?;
        if lk.shape() != lq.shape() || lv.shape() != lq.shape() {
            candle_core::bail!("flash attention: q {:?}, k {:?}, v {:?} differ", lq.shape(), lk.shape(), lv.shape());
        }
        let (q, k, v) = (slice(q, lq)?, slice(k, lk)?, slice(v, lv)?);
        let mut out = vec![0f32; q.len()];
        let scale = 1.0 / (d as f32).sqrt();
        if self.bf16 {
            crate::bf16::attention(q, k, v, (b * h, n, d), scale, &mut out);
        } else {
            crate::flash::attention(q, k, v, (b * h, n, d), scale, &mut out);
        }
        Ok((CpuStorage::F32(out), Shape::from((b, h, n, d))))
    }

    /// The f32 kernel's gradients ([`crate::flash::attention_backward`]); the bf16 kernel is only
    /// ever applied without a backward pass.
    fn bwd(&self, q: &Tensor, k: &Tensor, v: &Tensor, out: &Tensor, grad_out: &Tensor) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        if self.bf16 {
            candle_core::bail!("the bf16 flash attention has no backward pass");
        }
        let (b, h, n, d) = q.dims4()?;
        let flat = |t: &Tensor| -> Result<Vec<f32>> { t.flatten_all()?.to_vec1::<f32>() };
        let (qv, kv, vv, ov, gv) = (flat(q)?, flat(k)?, flat(v)?, flat(out)?, flat(grad_out)?);
        let (mut dq, mut dk, mut dv) = (vec![0f32; qv.len()], vec![0f32; qv.len()], vec![0f32; qv.len()]);
        let scale = 1.0 / (d as f32).sqrt();
        crate::flash::attention_backward((&qv, &kv, &vv), &ov, &gv, (b * h, n, d), scale, (&mut dq, &mut dk, &mut dv));
        let tensor = |g: Vec<f32>| Tensor::from_vec(g, (b, h, n, d), q.device());
        Ok((Some(tensor(dq)?), Some(tensor(dk)?), Some(tensor(dv)?)))
    }
}

/// Pre-norm transformer block with LayerScale:
/// `x += ls1 * attn(norm1(x)); x += ls2 * mlp(norm2(x))`.
#[derive(Clone, Debug)]
pub struct Block {
    norm1: LayerNorm,
    /// Attention.
    pub attn: Attention,
    ls1: Tensor,
    norm2: LayerNorm,
    /// MLP.
    pub mlp: Mlp,
    ls2: Tensor,
}

/// Sizes and switches of one [`Block`].
#[derive(Clone, Copy, Debug)]
pub struct BlockSpec {
    /// Token width.
    pub dim: usize,
    /// Heads.
    pub num_heads: usize,
    /// MLP ratio.
    pub mlp_ratio: f64,
    /// Biases on qkv.
    pub qkv_bias: bool,
    /// Bias on proj.
    pub proj_bias: bool,
    /// Biases on the MLP.
    pub ffn_bias: bool,
    /// QK-norm.
    pub qk_norm: bool,
    /// LayerNorm eps (DINO 1e-6, others 1e-5).
    pub eps: f64,
}

impl Block {
    /// Loads `norm1`, `attn`, `ls1.gamma`, `norm2`, `mlp`, `ls2.gamma`.
    pub fn new(s: BlockSpec, vb: VarBuilder) -> Result<Self> {
        let hidden = (s.dim as f64 * s.mlp_ratio) as usize;
        Ok(Block {
            norm1: LayerNorm::new(s.dim, s.eps, vb.pp("norm1"))?,
            attn: Attention::new(s.dim, s.num_heads, s.qkv_bias, s.proj_bias, s.qk_norm, vb.pp("attn"))?,
            ls1: vb.pp("ls1").get(s.dim, "gamma")?,
            norm2: LayerNorm::new(s.dim, s.eps, vb.pp("norm2"))?,
            mlp: Mlp::new(s.dim, hidden, s.dim, s.ffn_bias, vb.pp("mlp"))?,
            ls2: vb.pp("ls2").get(s.dim, "gamma")?,
        })
    }

    /// x: (B, N, C).
    pub fn forward(&self, x: &Tensor, rope: Option<&Rope2d>) -> Result<Tensor> {
        let a = self.attn.forward(&self.norm1.forward(x)?, rope)?;
        let x = (x + a.broadcast_mul(&self.ls1)?)?;
        let m = self.mlp.forward(&self.norm2.forward(&x)?)?;
        x + m.broadcast_mul(&self.ls2)?
    }

    /// Runs the block's products in bf16 (`true`) or f32 ([`Attention::use_bf16`]).
    pub fn use_bf16(&mut self, on: bool, kernel: Kernel) -> Result<()> {
        self.attn.use_bf16(on, kernel)?;
        for linear in [&mut self.mlp.fc1, &mut self.mlp.fc2] {
            if on { linear.use_bf16(kernel)? } else { linear.use_f32()? }
        }
        Ok(())
    }

    /// Every Linear of the block (attention and MLP), for LoRA.
    pub fn linears_mut(&mut self) -> [(&'static str, &mut Linear); 4] {
        [("attn.qkv", &mut self.attn.qkv), ("attn.proj", &mut self.attn.proj), ("mlp.fc1", &mut self.mlp.fc1), ("mlp.fc2", &mut self.mlp.fc2)]
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    /// The one-pass RoPE of f32 inference gives the composed ops' bits, per frame and over
    /// repeated frames (global attention); a training graph's tensor takes the composed ops.
    #[test]
    fn one_pass_rope_matches_the_composed_ops_bit_for_bit() {
        let positions: Vec<(u32, u32)> = (0..7u32).map(|i| (i / 3, i % 3 + 1)).collect();
        let rope = Rope2d::new(&positions, 16, 100.0, &Device::Cpu).unwrap();
        for (rope, frames) in [(rope.clone(), 2), (rope.repeat(3).unwrap(), 1)] {
            let n = rope.packed.dim(0).unwrap();
            let t = Tensor::randn(0f32, 1.0, (frames, 3, n, 16), &Device::Cpu).unwrap();
            let fast = rope.apply(&t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            let composed = rope.apply_composed(&t).unwrap().flatten_all().unwrap().to_vec1::<f32>().unwrap();
            assert_eq!(fast.iter().map(|v| v.to_bits()).collect::<Vec<_>>(), composed.iter().map(|v| v.to_bits()).collect::<Vec<_>>());
            let var = candle_core::Var::from_tensor(&t).unwrap();
            let traced = rope.apply(var.as_tensor()).unwrap();
            assert!(traced.track_op(), "a training graph lost its gradient through RoPE");
        }
    }

    /// The one-pass head split of f32 inference gives the bits of the strided copies and
    /// candle's fused LayerNorm, with and without q / k norms; a training graph's tensor
    /// takes candle's ops.
    #[test]
    fn one_pass_head_split_matches_candles_ops_bit_for_bit() {
        let (b, n, h, d) = (2, 37, 3, 16);
        let dev = Device::Cpu;
        let mut weights = std::collections::HashMap::new();
        for name in ["q_norm.weight", "q_norm.bias", "k_norm.weight", "k_norm.bias"] {
            weights.insert(name.to_string(), (Tensor::randn(0f32, 1.0, d, &dev).unwrap() + 1.0).unwrap());
        }
        weights.insert("qkv.weight".into(), Tensor::randn(0f32, 0.1, (3 * h * d, h * d), &dev).unwrap());
        weights.insert("qkv.bias".into(), Tensor::randn(0f32, 0.1, 3 * h * d, &dev).unwrap());
        weights.insert("proj.weight".into(), Tensor::randn(0f32, 0.1, (h * d, h * d), &dev).unwrap());
        weights.insert("proj.bias".into(), Tensor::randn(0f32, 0.1, h * d, &dev).unwrap());
        // Rows with a large mean, where E[x^2] - mean^2 loses the most.
        let qkv = (Tensor::randn(0f32, 1.0, (b, n, 3 * h * d), &dev).unwrap() * 3.0).unwrap().broadcast_add(&Tensor::new(5f32, &dev).unwrap()).unwrap();
        for qk_norm in [true, false] {
            let vb = VarBuilder::from_tensors(weights.clone(), DType::F32, &dev);
            let attn = Attention::new(h * d, h, true, true, qk_norm, vb).unwrap();
            let (q, k, v) = attn.split_heads(&qkv, h).unwrap();
            let parts = qkv.reshape((b, n, 3, h, d)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
            let mut want: Vec<Tensor> = (0..3).map(|i| parts.get(i).unwrap().contiguous().unwrap()).collect();
            if qk_norm {
                want[0] = attn.q_norm.as_ref().unwrap().forward(&want[0]).unwrap();
                want[1] = attn.k_norm.as_ref().unwrap().forward(&want[1]).unwrap();
            }
            for (got, want) in [q, k, v].iter().zip(&want) {
                assert_eq!(got.dims(), &[b, h, n, d]);
                let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
                assert_eq!(bits(got), bits(want), "qk_norm {qk_norm}");
            }
            let var = candle_core::Var::from_tensor(&qkv).unwrap();
            let (q, _, _) = attn.split_heads(var.as_tensor(), h).unwrap();
            assert!(q.track_op(), "a training graph lost its gradient through the head split");
        }
    }

    /// The in-place GELU of f32 inference against candle's (libm's erff), across the range
    /// where GELU bends and its tails, on a buffer that splits into several rayon tasks; a
    /// training graph's tensor is left to candle.
    #[test]
    fn gelu_in_place_matches_candles_exact_gelu() {
        let n = 3 * GELU_CHUNK + 17;
        let values: Vec<f32> = (0..n).map(|i| -12.0 + 24.0 * i as f32 / n as f32).collect();
        let x = Tensor::from_vec(values, n, &Device::Cpu).unwrap();
        let reference = x.gelu_erf().unwrap().to_vec1::<f32>().unwrap();
        let y = x.copy().unwrap();
        assert!(gelu_in_place(&y).unwrap());
        let worst = y.to_vec1::<f32>().unwrap().iter().zip(&reference).map(|(a, b)| (a - b).abs() / (1.0 + b.abs())).fold(0f32, f32::max);
        assert!(worst < 1e-6, "worst relative error {worst}");
        let var = candle_core::Var::from_tensor(&x).unwrap();
        assert!(!gelu_in_place(var.as_tensor()).unwrap());
        assert!(!gelu_in_place(&x.to_dtype(DType::F64).unwrap()).unwrap());
    }

    /// At f32 inference the bias goes over candle's product in place with `broadcast_add`'s
    /// bits, and with the GELU in the same pass within 2e-6 of candle's; a training graph keeps
    /// candle's ops.
    #[test]
    fn f32_inference_adds_the_bias_and_gelu_in_place_with_candles_bits() {
        let (rows, k, n) = (300, 64, 96);
        let x = Tensor::randn(0f32, 1.0, (2, rows / 2, k), &Device::Cpu).unwrap();
        let weight = Tensor::randn(0f32, 0.2, (n, k), &Device::Cpu).unwrap();
        let bias = Tensor::randn(0f32, 1.0, n, &Device::Cpu).unwrap();
        let product = x.reshape((rows, k)).unwrap().matmul(&weight.t().unwrap()).unwrap().broadcast_add(&bias).unwrap();
        let linear = Linear { weight: weight.clone(), bias: Some(bias.clone()), lora: None, bf16: None, training_bf16: None };
        let bits = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap().iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        let got = linear.forward_candle(&x.reshape((rows, k)).unwrap(), Epilogue::None).unwrap();
        assert_eq!(bits(&got), bits(&product), "the bias added in place differs from broadcast_add");
        let want = product.gelu_erf().unwrap().reshape((2, rows / 2, n)).unwrap();
        let got = linear.forward_gelu(&x).unwrap();
        assert_eq!(got.dims(), want.dims());
        let err = (got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
        assert!(err < 2e-6, "bias + GELU in place: max error {err} against candle's");
        // A training graph keeps candle's ops (and its gradient).
        let w = candle_core::Var::from_tensor(&weight).unwrap();
        let traced = Linear { weight: w.as_tensor().clone(), bias: Some(bias), lora: None, bf16: None, training_bf16: None };
        assert!(traced.forward_gelu(&x).unwrap().track_op());
    }

    /// A training graph's bf16 Linear trains as PyTorch's autocast does: its output (plain and
    /// with the GELU) and its gradients for the input, the weight and the bias equal f32
    /// products of bf16-rounded operands (to the f32 sums' order), and stay within bf16's
    /// rounding of f32's; a LoRA pair beside it gets its f32 gradient.
    #[test]
    fn bf16_training_linear_is_autocast() {
        let dev = Device::Cpu;
        let (m, k, n) = (150, 45, 70);
        let var = |shape: &[usize], std: f32| candle_core::Var::from_tensor(&Tensor::randn(0f32, std, shape, &dev).unwrap()).unwrap();
        let (x, w, b) = (var(&[2, m / 2, k], 1.0), var(&[n, k], 0.3), var(&[n], 1.0));
        let upstream = Tensor::randn(0f32, 1.0, (2, m / 2, n), &dev).unwrap();
        let round = |t: &Tensor| t.to_dtype(DType::BF16).unwrap().to_dtype(DType::F32).unwrap();
        let values = |t: &Tensor| t.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let relative_l2 = |a: &Tensor, b: &Tensor| {
            let (a, b) = (values(a), values(b));
            let d: f32 = a.iter().zip(&b).map(|(x, y)| (x - y) * (x - y)).sum();
            (d / b.iter().map(|y| y * y).sum::<f32>()).sqrt()
        };
        let worst = |a: &Tensor, b: &Tensor| {
            let (a, b) = (values(a), values(b));
            let size = b.iter().map(|v| v.abs()).fold(0f32, f32::max);
            a.iter().zip(&b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max) / size
        };
        let mut linear = Linear { weight: w.as_tensor().clone(), bias: Some(b.as_tensor().clone()), lora: None, bf16: None, training_bf16: None };
        let gradients = |linear: &Linear, gelu: bool| {
            let y = if gelu { linear.forward_gelu(x.as_tensor()).unwrap() } else { linear.forward(x.as_tensor()).unwrap() };
            let g = (&y * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
            let [gx, gw, gb] = [&x, &w, &b].map(|v| g.get(v.as_tensor()).expect("a gradient").clone());
            (y, gx, gw, gb)
        };
        let f32_run = gradients(&linear, false);
        let kernels = if crate::bf16::amx_available() { vec![Kernel::Portable, Kernel::Amx] } else { vec![Kernel::Portable] };
        for kernel in kernels {
            linear.train_in_bf16(Some(kernel));
            let (y, gx, gw, gb) = gradients(&linear, false);
            let x2 = x.as_tensor().reshape((m, k)).unwrap();
            let up2 = upstream.reshape((m, n)).unwrap();
            let y_want = round(&x2).matmul(&round(w.as_tensor()).t().unwrap()).unwrap().broadcast_add(b.as_tensor()).unwrap();
            let gx_want = round(&up2).matmul(&round(w.as_tensor())).unwrap();
            let gw_want = round(&up2).t().unwrap().matmul(&round(&x2)).unwrap();
            let gb_want = up2.sum(0).unwrap();
            for (what, got, want) in
                [("output", &y, &y_want), ("input gradient", &gx, &gx_want), ("weight gradient", &gw, &gw_want), ("bias gradient", &gb, &gb_want)]
            {
                let err = worst(got, want);
                assert!(err < 1e-5, "{kernel:?} {what}: {err} of its largest value off the rounded operands' product");
            }
            for (what, got, want) in [("output", &y, &f32_run.0), ("input gradient", &gx, &f32_run.1), ("weight gradient", &gw, &f32_run.2)] {
                let err = relative_l2(got, want);
                assert!(err > 1e-5 && err < 1e-2, "{kernel:?} {what}: relative L2 {err} from f32 (bf16 rounds at 4e-3)");
            }
            let (y, gx, ..) = gradients(&linear, true);
            let gelu_want = y_want.gelu_erf().unwrap();
            assert!(worst(&y, &gelu_want) < 1e-5, "{kernel:?}: the GELU output");
            assert!(relative_l2(&gx, &gradients(&Linear { training_bf16: None, ..linear.clone() }, true).1) < 1e-2, "{kernel:?}: the GELU's input gradient");
        }
        // With a LoRA pair beside it the pair trains in f32 beside the bf16 product.
        let (a, bb) = (var(&[4, k], 0.3), var(&[n, 4], 0.3));
        linear.lora = Some(LoraPair { a: a.as_tensor().clone(), b: bb.as_tensor().clone(), scale: 2.0 });
        let y = linear.forward(x.as_tensor()).unwrap();
        let g = (&y * &upstream).unwrap().sum_all().unwrap().backward().unwrap();
        let up2 = upstream.reshape((m, n)).unwrap();
        let x2 = x.as_tensor().reshape((m, k)).unwrap();
        let gb_want = (up2.t().unwrap().matmul(&x2.matmul(&a.as_tensor().t().unwrap()).unwrap()).unwrap() * 2.0).unwrap();
        assert!(worst(g.get(bb.as_tensor()).expect("the LoRA B gradient"), &gb_want) < 1e-5, "LoRA B's gradient");
    }

    /// Where Debian's OpenBLAS is installed (CI installs it), a Linear big enough for it runs
    /// through it, with and without a bias, and agrees with candle's matmul.
    #[test]
    fn blas_linear_matches_candle_matmul() {
        let Ok(blas) = Blas::open(std::ffi::OsStr::new("libopenblas.so.0")) else {
            eprintln!("libopenblas.so.0 not installed: the BLAS path is not tested here (apt-get install libopenblas0)");
            return;
        };
        let blas: &'static Blas = Box::leak(Box::new(blas));
        let (rows, k, n) = (1200, 256, 240);
        let x = Tensor::randn(0f32, 1.0, (rows, k), &Device::Cpu).unwrap();
        let weight = Tensor::randn(0f32, 0.05, (n, k), &Device::Cpu).unwrap();
        let bias = Tensor::randn(0f32, 1.0, n, &Device::Cpu).unwrap();
        let want = x.matmul(&weight.t().unwrap()).unwrap();
        for bias in [None, Some(bias)] {
            let want = match &bias {
                Some(b) => want.broadcast_add(b).unwrap(),
                None => want.clone(),
            };
            let linear = Linear { weight: weight.clone(), bias, lora: None, bf16: None, training_bf16: None };
            let got = linear.forward_blas(&x, rows, k, blas).expect("a product this size takes the BLAS").unwrap();
            assert_eq!(got.dims(), &[rows, n]);
            let err = (got - &want).unwrap().abs().unwrap().max_all().unwrap().to_scalar::<f32>().unwrap();
            assert!(err < 1e-5, "max error {err}");
        }
        let small = Linear { weight: weight.narrow(1, 0, 16).unwrap().contiguous().unwrap(), bias: None, lora: None, bf16: None, training_bf16: None };
        assert!(small.forward_blas(&x.narrow(1, 0, 16).unwrap(), rows, 16, blas).is_none(), "a small product went to the BLAS");
    }
}
