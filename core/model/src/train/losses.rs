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

/// Rotation matrices [S, 3, 3] of quaternions [S, 4] (x, y, z, w, any norm), as the
/// reference's `quat_to_mat` after normalisation: `s = 2 / |q|^2`.
pub fn quat_to_rotation(q: &Tensor) -> Result<Tensor> {
    let s = q.dim(0)?;
    let c = |i: usize| q.narrow(1, i, 1);
    let (x, y, z, w) = (c(0)?, c(1)?, c(2)?, c(3)?);
    // The epsilon keeps a collapsed (all-zero) quaternion from giving inf / NaN.
    let scale = ((q.sqr()?.sum_keepdim(1)? + 1e-12)?.recip()? * 2.0)?;
    let one = x.ones_like()?;
    let m = |a: &Tensor, b: &Tensor| -> Result<Tensor> { (a * b)? * &scale };
    let entries = [
        (&one - (m(&y, &y)? + m(&z, &z)?)?)?,
        (m(&x, &y)? - m(&z, &w)?)?,
        (m(&x, &z)? + m(&y, &w)?)?,
        (m(&x, &y)? + m(&z, &w)?)?,
        (&one - (m(&x, &x)? + m(&z, &z)?)?)?,
        (m(&y, &z)? - m(&x, &w)?)?,
        (m(&x, &z)? - m(&y, &w)?)?,
        (m(&y, &z)? + m(&x, &w)?)?,
        (&one - (m(&x, &x)? + m(&y, &y)?)?)?,
    ];
    Tensor::cat(&entries, 1)?.reshape((s, 3, 3))
}

/// Rotations [S, 3, 3] and translations [S, 3] of pose encodings [S, 9] (camera-from-world).
pub fn encoding_to_pose(enc: &Tensor) -> Result<(Tensor, Tensor)> {
    Ok((quat_to_rotation(&enc.narrow(1, 3, 4)?)?, enc.narrow(1, 0, 3)?))
}

/// World points [S, H*W, 3] composed from depth [S, H, W, 1], the pixel rays [H, W, 3] of the
/// intrinsics and the cameras (`X_w = R^T (d ray - t)`), so that a point loss on them trains
/// the poses as well as the depth (pi3 composes its world points the same way).
pub fn compose_world_points(depth: &Tensor, rays: &Tensor, rotation: &Tensor, translation: &Tensor) -> Result<Tensor> {
    let (s, h, w, _) = depth.dims4()?;
    let cam = depth.broadcast_mul(&rays.unsqueeze(0)?)?.reshape((s, h * w, 3))?;
    // Row vectors: (X_c - t)^T R = (R^T (X_c - t))^T.
    cam.broadcast_sub(&translation.unsqueeze(1)?)?.matmul(rotation)
}

/// The least-squares scale `s` that brings `pred` [S, N, 3] onto `target` over the mask
/// [S, N]: `sum m <p, t> / sum m |p|^2`, a scalar tensor that stays in the graph (so the
/// losses that use it are exactly invariant to the prediction's global scale).
pub fn alignment_scale(pred: &Tensor, target: &Tensor, mask: &Tensor) -> Result<Tensor> {
    let m = mask.unsqueeze(2)?;
    let num = (pred * target)?.broadcast_mul(&m)?.sum_all()?;
    let den = (pred.sqr()?.broadcast_mul(&m)?.sum_all()? + 1e-9)?;
    num / den
}

/// Relative poses of every ordered pair: `R_ij = R_i R_j^T` [S, S, 3, 3] and
/// `t_ij = t_i - R_ij t_j` [S, S, 3] (camera i from camera j).
pub fn relative_poses(rotation: &Tensor, translation: &Tensor) -> Result<(Tensor, Tensor)> {
    let s = rotation.dim(0)?;
    let r_i = rotation.unsqueeze(1)?.broadcast_as((s, s, 3, 3))?.contiguous()?;
    let r_j_t = rotation.transpose(1, 2)?.unsqueeze(0)?.broadcast_as((s, s, 3, 3))?.contiguous()?;
    let r_ij = r_i.matmul(&r_j_t)?;
    let t_j = translation.unsqueeze(0)?.unsqueeze(3)?.broadcast_as((s, s, 3, 1))?.contiguous()?;
    let rotated = r_ij.matmul(&t_j)?.squeeze(3)?;
    let t_ij = translation.unsqueeze(1)?.broadcast_sub(&rotated)?;
    Ok((r_ij, t_ij))
}

/// The camera-geometry terms of pi3's training on one sequence: the predicted world points
/// composed from depth and poses, one scale fitted to the ground-truth points and applied to
/// the points and to every translation, then
/// - `points`: mean over valid pixels of `|s X_pred - X_gt|_1`;
/// - `rotation`: mean over pairs i != j of `|R_ij - R_ij_gt|_1` (matrix entries);
/// - `translation`: mean over pairs of `huber(s t_ij, t_ij_gt, 0.1)` (pi3's delta), which the
///   caller weighs (pi3: 100 against rotation);
/// - `magnitude`: `|log(mean |s t_ij| + eps) - log(mean |t_ij_gt| + eps)|`, eps 0.01 of the
///   normalised scene, with `s` held fixed (not in pi3).
///
/// Because the scale is shared, what is penalised is the ratio of translation to depth: a
/// camera head that under-moves against its own depth pays for it however the scene is scaled.
/// The Huber term alone still lets it under-move: where the direction of motion is uncertain,
/// the vector that costs least is a short one (the head of eventvggt-timed moves 3-9x too little
/// for its own depth on orbit and clutter). The magnitude term prices the length apart from
/// the direction, in ratio, and its scale comes from the depth alone.
pub struct PoseGeometry {
    /// Composed-points term.
    pub points: Tensor,
    /// All-pairs relative rotation term.
    pub rotation: Tensor,
    /// All-pairs relative translation term (Huber, unweighted).
    pub translation: Tensor,
    /// Log ratio of the mean relative translation's length to the ground truth's (unweighted).
    pub magnitude: Tensor,
}

/// Below this mean length of the relative translations (in units of the normalised scene)
/// the magnitude term stops telling lengths apart: nearly static sequences are not blown up
/// into log ratios of noise.
const MAGNITUDE_FLOOR: f64 = 0.01;

/// Mean length of the vectors [.., 3] over the pairs i != j of an [S, S, 3] tensor.
fn mean_pair_length(t_ij: &Tensor, pairs: f64) -> Result<Tensor> {
    // The diagonal is zero; the small constant keeps the square root's gradient finite there.
    (t_ij.sqr()?.sum(D::Minus1)? + 1e-12)?.sqrt()?.sum_all()? / pairs
}

/// See [`PoseGeometry`]. `depth` [S, H, W, 1], `pose_enc` and `gt_pose_enc` [S, 9], `rays`
/// [H, W, 3], `gt_points` [S, H, W, 3] (the first camera's frame), `mask` [S, H, W].
pub fn pose_geometry(depth: &Tensor, pose_enc: &Tensor, rays: &Tensor, gt_points: &Tensor, gt_pose_enc: &Tensor, mask: &Tensor) -> Result<PoseGeometry> {
    let (s, h, w, _) = depth.dims4()?;
    let (rot, trans) = encoding_to_pose(pose_enc)?;
    let pred = compose_world_points(depth, rays, &rot, &trans)?;
    let target = gt_points.reshape((s, h * w, 3))?;
    let m = mask.reshape((s, h * w))?;
    let scale = alignment_scale(&pred, &target, &m)?;
    let diff = pred.broadcast_mul(&scale)?.sub(&target)?.abs()?.sum(D::Minus1)?;
    let points = masked_mean(&diff, &m)?;
    let (r_ij, t_ij) = relative_poses(&rot, &trans)?;
    let (gt_rot, gt_trans) = encoding_to_pose(gt_pose_enc)?;
    let (gr_ij, gt_ij) = relative_poses(&gt_rot, &gt_trans)?;
    // The diagonal (i = i) is the identity on both sides: mean over the S (S - 1) true pairs.
    let pairs = ((s * s - s).max(1)) as f64;
    let rotation = ((r_ij - gr_ij)?.abs()?.sum_all()? / (pairs * 9.0))?;
    let translation = (huber(&t_ij.broadcast_mul(&scale)?, &gt_ij, 0.1)? * ((s * s) as f64 / pairs))?;
    let predicted_length = (mean_pair_length(&t_ij.broadcast_mul(&scale.detach())?, pairs)? + MAGNITUDE_FLOOR)?.log()?;
    let true_length = (mean_pair_length(&gt_ij, pairs)? + MAGNITUDE_FLOOR)?.log()?;
    let magnitude = (predicted_length - true_length)?.abs()?;
    Ok(PoseGeometry { points, rotation, translation, magnitude })
}
