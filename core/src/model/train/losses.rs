//! Training losses: VGGT's supervised losses (camera Huber, confidence-weighted depth / point
//! regression with gradient terms) and EventVGGT's distillation losses (CMFM, STFD, TCD) as
//! `../shared/design/eventvggt-method.md` writes them. Every loss is a scalar tensor built
//! from differentiable candle ops.

use candle_core::{D, Result, Tensor};

/// Mean of `values * mask` over the mask (0 when the mask is empty).
fn masked_mean(values: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let count = mask.sum_all()?.to_dtype(candle_core::DType::F64)?.to_scalar::<f64>()?;
    (values * mask)?.sum_all()? / count.max(1.0)
}

/// Confidence-weighted regression with a gradient term (VGGT's depth and point loss, and the
/// CMFM term of EventVGGT):
/// `mean_valid(conf * |p - t|_1) + mean_valid(conf * |grad_x (p - t)|_1 + conf * |grad_y (p - t)|_1) - alpha * mean_valid(log conf)`.
///
/// `pred` and `target` are [S, H, W, K] (K = 1 for depth, 3 for points), `conf` [S, H, W]
/// (> 0), `mask` [S, H, W] with 1 where the target is valid. Channel errors are summed (L1).
pub fn conf_regression(pred: &Tensor, target: &Tensor, conf: &Tensor, mask: &Tensor, alpha: f64) -> Result<Tensor> {
    let diff = (pred - target)?; // (S, H, W, K)
    let (_, h, w, _) = diff.dims4()?;
    let abs = diff.abs()?.sum(D::Minus1)?; // (S, H, W)
    let value = masked_mean(&(&abs * conf)?, mask)?;
    // Gradients of the error along x and y, where both neighbours are valid.
    let gx = (diff.narrow(2, 1, w - 1)? - diff.narrow(2, 0, w - 1)?)?.abs()?.sum(D::Minus1)?;
    let mx = (mask.narrow(2, 1, w - 1)? * mask.narrow(2, 0, w - 1)?)?;
    let gy = (diff.narrow(1, 1, h - 1)? - diff.narrow(1, 0, h - 1)?)?.abs()?.sum(D::Minus1)?;
    let my = (mask.narrow(1, 1, h - 1)? * mask.narrow(1, 0, h - 1)?)?;
    let grad = (masked_mean(&(gx * conf.narrow(2, 0, w - 1)?)?, &mx)? + masked_mean(&(gy * conf.narrow(1, 0, h - 1)?)?, &my)?)?;
    let log_conf = masked_mean(&conf.log()?, mask)?;
    (value + grad)? - (log_conf * alpha)?
}

/// Huber loss with threshold `delta`, averaged over all elements.
pub fn huber(pred: &Tensor, target: &Tensor, delta: f64) -> Result<Tensor> {
    let d = (pred - target)?.abs()?;
    // 0.5 d^2 where d <= delta, delta (d - delta / 2) beyond: min(d, delta) carries both.
    let clipped = d.clamp(0.0, delta)?;
    let quad = (clipped.sqr()? * 0.5)?;
    let lin = ((&d - &clipped)? * delta)?;
    (quad + lin)?.mean_all()
}

/// VGGT's camera loss over the refinement iterations: `sum_k gamma^(K-1-k) huber(enc_k, gt) / delta`
/// (VGGT: delta 1). Divided by delta, a small delta is smooth L1: errors beyond it pull with
/// unit force however small the motion (with delta 1, translations of a few hundredths of the
/// normalised scene pull with a few hundredths, and the network learns to under-move).
pub fn camera_loss(pose_encodings: &[Tensor], target: &Tensor, gamma: f64, delta: f64) -> Result<Tensor> {
    let k = pose_encodings.len();
    let mut total: Option<Tensor> = None;
    for (i, p) in pose_encodings.iter().enumerate() {
        let term = (huber(p, target, delta)? * (gamma.powi((k - 1 - i) as i32) / delta))?;
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    total.ok_or_else(|| candle_core::Error::Msg("no camera iterations".into()))
}

/// Channel-wise cosine similarity of [.., C] tensors: [..].
fn cosine(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    let dot = (a * b)?.sum(D::Minus1)?;
    let na = (a.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?;
    let nb = (b.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?;
    dot / (na * nb)?
}

/// STFD, spatial and temporal feature distillation:
/// `sum_i (1 - cos(f_evt_i, f_img_i)) + sum_i (1 - cos(f_evt_{i+1} - f_evt_i, f_img_{i+1} - f_img_i))`,
/// cosine over channels per token, averaged over tokens (and over the layers given).
/// Features are [B, S, P, C] per layer (the aggregator's patch tokens).
pub fn stfd(student: &[Tensor], teacher: &[Tensor]) -> Result<Tensor> {
    let mut total: Option<Tensor> = None;
    for (fe, fi) in student.iter().zip(teacher) {
        let s = fe.dim(1)?;
        // Mean over batch and tokens, sum over frames.
        let spatial = ((1.0 - cosine(fe, fi)?)?.mean(2)?.mean(0)?).sum_all()?;
        let mut term = spatial;
        if s > 1 {
            let de = (fe.narrow(1, 1, s - 1)? - fe.narrow(1, 0, s - 1)?)?;
            let di = (fi.narrow(1, 1, s - 1)? - fi.narrow(1, 0, s - 1)?)?;
            let temporal = ((1.0 - cosine(&de, &di)?)?.mean(2)?.mean(0)?).sum_all()?;
            term = (term + temporal)?;
        }
        total = Some(match total {
            None => term,
            Some(t) => (t + term)?,
        });
    }
    let n = student.len().max(1) as f64;
    total.ok_or_else(|| candle_core::Error::Msg("STFD needs at least one feature layer".into()))? / n
}

/// TCD, temporal consistency distillation over depth sequences [S, H, W]:
/// `1/(S-1) sum_i mean_px | |d_mix_{i+1} - d_mix_i| - |d_img_{i+1} - d_img_i| |`.
pub fn tcd(d_mix: &Tensor, d_img: &Tensor) -> Result<Tensor> {
    let s = d_mix.dim(0)?;
    if s < 2 {
        return d_mix.zeros_like()?.sum_all();
    }
    let dm = (d_mix.narrow(0, 1, s - 1)? - d_mix.narrow(0, 0, s - 1)?)?.abs()?;
    let di = (d_img.narrow(0, 1, s - 1)? - d_img.narrow(0, 0, s - 1)?)?.abs()?;
    (dm - di)?.abs()?.mean_all()
}
