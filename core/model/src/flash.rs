//! f32 softmax attention, flash style (issue 18): per head and block of [`QUERY_BLOCK`]
//! queries, the keys pass in blocks of [`KEY_BLOCK`] with an online softmax (running maximum
//! and sum), so no score block beyond 64 x 256 floats (64 KB, in L2) exists whatever the
//! sequence length — the 24-frame chunk's 15,672 tokens included. The two products of a step go
//! through gemm's f32 kernels (one thread each; the blocks run in parallel on rayon) and the
//! exponentials through [`crate::bf16::exp_nonpositive`], a polynomial that the compiler
//! vectorises (built for AVX2 + FMA where the CPU has them), where candle's softmax calls
//! libm's `expf` once a score.
//!
//! Written here rather than taken from a crate: candle's CPU backend has no fused attention,
//! and the flash-attention crates are CUDA kernels.

use rayon::prelude::*;

/// Queries per task.
pub const QUERY_BLOCK: usize = 64;
/// Keys per step of the online softmax.
pub const KEY_BLOCK: usize = 256;

/// `softmax(scale q k^T) v` for contiguous `(heads, n, d)` buffers, written to `out` (same
/// shape). Each output row is computed in the same order whatever the number of threads.
///
/// # Panics
/// On buffers that are not `heads * n * d` long.
pub fn attention(q: &[f32], k: &[f32], v: &[f32], (heads, n, d): (usize, usize, usize), scale: f32, out: &mut [f32]) {
    for (name, len) in [("q", q.len()), ("k", k.len()), ("v", v.len()), ("out", out.len())] {
        assert_eq!(len, heads * n * d, "{name} is not (heads, n, d)");
    }
    if heads == 0 || n == 0 || d == 0 {
        return;
    }
    let exp = Exp::best();
    let tasks = out.par_chunks_mut(n * d).enumerate().flat_map(|(h, head)| head.par_chunks_mut(QUERY_BLOCK * d).enumerate().map(move |(qb, o)| (h, qb, o)));
    tasks.for_each_init(
        || vec![0f32; QUERY_BLOCK * KEY_BLOCK + 2 * QUERY_BLOCK],
        |scratch, (h, qb, o)| {
            let rows = o.len() / d;
            let head = h * n * d;
            let q0 = head + qb * QUERY_BLOCK * d;
            let heads_keys = (&k[head..head + n * d], &v[head..head + n * d]);
            query_block(&q[q0..q0 + rows * d], heads_keys, (rows, n, d), scale, exp, scratch, o);
        },
    );
}

/// One block of `rows` queries against all `n` keys of their head.
fn query_block(q: &[f32], (k, v): (&[f32], &[f32]), (rows, n, d): (usize, usize, usize), scale: f32, exp: Exp, scratch: &mut [f32], out: &mut [f32]) {
    let (scores, rest) = scratch.split_at_mut(QUERY_BLOCK * KEY_BLOCK);
    let (max, sum) = rest.split_at_mut(QUERY_BLOCK);
    max[..rows].fill(f32::NEG_INFINITY);
    sum[..rows].fill(0.0);
    out.fill(0.0);
    for k0 in (0..n).step_by(KEY_BLOCK) {
        let keys = KEY_BLOCK.min(n - k0);
        let s = &mut scores[..rows * keys];
        // SAFETY: s is rows x keys; q is rows x d; the rhs is the key block read transposed in
        // place (element (depth i, key j) at k[(k0 + j) * d + i]), all inside the slices above.
        unsafe { product((rows, keys, d), s.as_mut_ptr(), keys as isize, (q.as_ptr(), 1, d as isize), (k[k0 * d..].as_ptr(), d as isize, 1), scale, false) };
        for r in 0..rows {
            let row = &mut s[r * keys..(r + 1) * keys];
            let new_max = max[r].max(row_max(row));
            // exp(-inf) = 0 on the first block, where out and sum are still 0.
            let correction = (max[r] - new_max).exp();
            let row_sum = exp.shifted(row, new_max);
            sum[r] = sum[r] * correction + row_sum;
            if correction != 1.0 {
                out[r * d..(r + 1) * d].iter_mut().for_each(|o| *o *= correction);
            }
            max[r] = new_max;
        }
        // SAFETY: out is rows x d, s rows x keys and the value block keys x d, all row-major
        // inside the slices above; out is accumulated into.
        unsafe { product((rows, d, keys), out.as_mut_ptr(), d as isize, (s.as_ptr(), 1, keys as isize), (v[k0 * d..].as_ptr(), 1, d as isize), 1.0, true) };
    }
    for (r, row) in out.chunks_exact_mut(d).enumerate() {
        let inverse = 1.0 / sum[r];
        row.iter_mut().for_each(|o| *o *= inverse);
    }
}

/// Row-major `m x n` product `dst = beta * lhs * rhs (+ dst when accumulate)` on one thread,
/// with each operand given by its (column, row) strides so that a transposed block is read
/// in place.
///
/// # Safety
/// Every element the strides reach must lie inside the buffers behind the pointers, `dst`
/// must not overlap the operands, and all must outlive the call.
#[allow(clippy::too_many_arguments)] // gemm's own signature: sizes, then three strided operands
unsafe fn product(
    (m, n, k): (usize, usize, usize),
    dst: *mut f32,
    dst_stride: isize,
    (lhs, lhs_cs, lhs_rs): (*const f32, isize, isize),
    (rhs, rhs_cs, rhs_rs): (*const f32, isize, isize),
    beta: f32,
    accumulate: bool,
) {
    // SAFETY: the caller's contract.
    unsafe {
        gemm::gemm(m, n, k, dst, 1, dst_stride, accumulate, lhs, lhs_cs, lhs_rs, rhs, rhs_cs, rhs_rs, 1.0, beta, false, false, false, gemm::Parallelism::None);
    }
}

/// The gradients of [`attention`] with respect to `q`, `k` and `v`, given its output `out` and
/// the loss's gradient `grad_out` (all contiguous `(heads, n, d)`), written to `grad_q`,
/// `grad_k`, `grad_v`: FlashAttention-2's backward pass, blocks of [`QUERY_BLOCK`] x
/// [`KEY_BLOCK`] scores recomputed from each row's log-sum-exp, so that no score block beyond
/// that exists, as in the forward pass. Heads run in parallel, each one's blocks in a fixed
/// order, so the result does not depend on the number of threads.
///
/// # Panics
/// On buffers that are not `heads * n * d` long.
#[allow(clippy::too_many_arguments)] // the forward pass's operands, its output and the three gradients
pub fn attention_backward(
    (q, k, v): (&[f32], &[f32], &[f32]),
    out: &[f32],
    grad_out: &[f32],
    (heads, n, d): (usize, usize, usize),
    scale: f32,
    (grad_q, grad_k, grad_v): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let lens = [("q", q.len()), ("k", k.len()), ("v", v.len()), ("out", out.len()), ("grad_out", grad_out.len())];
    for (name, len) in lens.into_iter().chain([("grad_q", grad_q.len()), ("grad_k", grad_k.len()), ("grad_v", grad_v.len())]) {
        assert_eq!(len, heads * n * d, "{name} is not (heads, n, d)");
    }
    if heads == 0 || n == 0 || d == 0 {
        return;
    }
    let exp = Exp::best();
    let size = n * d;
    let grads = grad_q.par_chunks_mut(size).zip(grad_k.par_chunks_mut(size)).zip(grad_v.par_chunks_mut(size)).enumerate();
    grads.for_each(|(h, ((dq, dk), dv))| {
        let head = h * size..(h + 1) * size;
        let operands = (&q[head.clone()], &k[head.clone()], &v[head.clone()]);
        head_backward(operands, &out[head.clone()], &grad_out[head], (n, d), scale, exp, (dq, dk, dv));
    });
}

/// [`attention_backward`] for one head.
#[allow(clippy::too_many_arguments)] // as attention_backward, plus the exponential's build
fn head_backward(
    (q, k, v): (&[f32], &[f32], &[f32]),
    out: &[f32],
    grad_out: &[f32],
    (n, d): (usize, usize),
    scale: f32,
    exp: Exp,
    (dq, dk, dv): (&mut [f32], &mut [f32], &mut [f32]),
) {
    let mut scores = vec![0f32; QUERY_BLOCK * KEY_BLOCK];
    let mut grad_scores = vec![0f32; QUERY_BLOCK * KEY_BLOCK];
    // Each query row's log-sum-exp of its scores (online over key blocks, as the forward pass)
    // and the row sum D_i = dO_i . O_i of dS = P (dP - D).
    let mut lse = vec![0f32; n];
    for q0 in (0..n).step_by(QUERY_BLOCK) {
        let rows = QUERY_BLOCK.min(n - q0);
        let (mut max, mut sum) = ([f32::NEG_INFINITY; QUERY_BLOCK], [0f32; QUERY_BLOCK]);
        for k0 in (0..n).step_by(KEY_BLOCK) {
            let keys = KEY_BLOCK.min(n - k0);
            let s = &mut scores[..rows * keys];
            // SAFETY: s is rows x keys; q's rows q0.. and k's rows k0.. (read transposed) lie
            // inside their head's n x d buffers.
            unsafe {
                product(
                    (rows, keys, d),
                    s.as_mut_ptr(),
                    keys as isize,
                    (q[q0 * d..].as_ptr(), 1, d as isize),
                    (k[k0 * d..].as_ptr(), d as isize, 1),
                    scale,
                    false,
                )
            };
            for r in 0..rows {
                let row = &mut s[r * keys..(r + 1) * keys];
                let new_max = max[r].max(row_max(row));
                sum[r] = sum[r] * (max[r] - new_max).exp() + exp.shifted(row, new_max);
                max[r] = new_max;
            }
        }
        for r in 0..rows {
            lse[q0 + r] = max[r] + sum[r].ln();
        }
    }
    let delta: Vec<f32> = out.chunks_exact(d).zip(grad_out.chunks_exact(d)).map(|(o, g)| o.iter().zip(g).map(|(a, b)| a * b).sum()).collect();
    dq.fill(0.0);
    dk.fill(0.0);
    dv.fill(0.0);
    for k0 in (0..n).step_by(KEY_BLOCK) {
        let keys = KEY_BLOCK.min(n - k0);
        for q0 in (0..n).step_by(QUERY_BLOCK) {
            let rows = QUERY_BLOCK.min(n - q0);
            let p = &mut scores[..rows * keys];
            let dp = &mut grad_scores[..rows * keys];
            let (qb, gb) = (q[q0 * d..].as_ptr(), grad_out[q0 * d..].as_ptr());
            // P and dP are rows x keys; the q / grad_out / dq blocks are rows x d from row q0,
            // the k / v / dk / dv blocks keys x d from row k0, all inside their head's n x d
            // buffers; a transposed operand swaps its strides.
            // SAFETY: the five products below read and write only those blocks.
            unsafe {
                // P = exp(scale q k^T - lse), dP = dO v^T.
                product((rows, keys, d), p.as_mut_ptr(), keys as isize, (qb, 1, d as isize), (k[k0 * d..].as_ptr(), d as isize, 1), scale, false);
                product((rows, keys, d), dp.as_mut_ptr(), keys as isize, (gb, 1, d as isize), (v[k0 * d..].as_ptr(), d as isize, 1), 1.0, false);
            }
            for r in 0..rows {
                let (pr, dpr) = (&mut p[r * keys..(r + 1) * keys], &mut dp[r * keys..(r + 1) * keys]);
                exp.shifted(pr, lse[q0 + r]);
                let dr = delta[q0 + r];
                pr.iter().zip(dpr.iter_mut()).for_each(|(p, g)| *g = p * (*g - dr));
            }
            // SAFETY: as above.
            unsafe {
                // dV += P^T dO, dK += scale dS^T q, dQ += scale dS k.
                product((keys, d, rows), dv[k0 * d..].as_mut_ptr(), d as isize, (p.as_ptr(), keys as isize, 1), (gb, 1, d as isize), 1.0, true);
                product((keys, d, rows), dk[k0 * d..].as_mut_ptr(), d as isize, (dp.as_ptr(), keys as isize, 1), (qb, 1, d as isize), scale, true);
                product(
                    (rows, d, keys),
                    dq[q0 * d..].as_mut_ptr(),
                    d as isize,
                    (dp.as_ptr(), 1, keys as isize),
                    (k[k0 * d..].as_ptr(), 1, d as isize),
                    scale,
                    true,
                );
            }
        }
    }
}

/// The largest value (NaN-free input assumed; a NaN score gives a NaN row either way), in eight
/// lanes so that it vectorises.
fn row_max(row: &[f32]) -> f32 {
    let mut lanes = [f32::NEG_INFINITY; 8];
    let chunks = row.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l = if *x > *l { *x } else { *l };
        }
    }
    tail.iter().chain(&lanes).fold(f32::NEG_INFINITY, |a, &b| if b > a { b } else { a })
}

/// Which build of the exponential loop runs (chosen once per call by CPU feature detection).
#[derive(Clone, Copy, Debug)]
enum Exp {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2Fma,
}

impl Exp {
    fn best() -> Self {
        #[cfg(target_arch = "x86_64")]
        if std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma") {
            return Exp::Avx2Fma;
        }
        Exp::Portable
    }

    /// `row[j] = exp(row[j] - shift)`, returning their sum.
    fn shifted(self, row: &mut [f32], shift: f32) -> f32 {
        match self {
            Exp::Portable => exp_shifted(row, shift),
            // SAFETY: chosen only where the CPU reports AVX2 and FMA.
            #[cfg(target_arch = "x86_64")]
            Exp::Avx2Fma => unsafe { exp_shifted_avx2_fma(row, shift) },
        }
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2,fma")]
unsafe fn exp_shifted_avx2_fma(row: &mut [f32], shift: f32) -> f32 {
    exp_shifted(row, shift)
}

#[inline(always)]
fn exp_shifted(row: &mut [f32], shift: f32) -> f32 {
    row.iter_mut().for_each(|x| *x = crate::bf16::exp_nonpositive(*x - shift));
    let mut lanes = [0f32; 8];
    let chunks = row.chunks_exact(8);
    let tail = chunks.remainder();
    for c in chunks {
        for (l, x) in lanes.iter_mut().zip(c) {
            *l += *x;
        }
    }
    lanes.iter().chain(tail).sum()
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]

    use super::*;

    fn reference(q: &[f32], k: &[f32], v: &[f32], heads: usize, n: usize, d: usize, scale: f32) -> Vec<f32> {
        let mut out = vec![0f32; heads * n * d];
        for h in 0..heads {
            let at = |t: &[f32], i: usize, j: usize| t[h * n * d + i * d + j] as f64;
            for i in 0..n {
                let s: Vec<f64> = (0..n).map(|j| (0..d).map(|c| at(q, i, c) * at(k, j, c)).sum::<f64>() * scale as f64).collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let p: Vec<f64> = s.iter().map(|x| (x - m).exp()).collect();
                let z: f64 = p.iter().sum();
                for c in 0..d {
                    out[h * n * d + i * d + c] = ((0..n).map(|j| p[j] * at(v, j, c)).sum::<f64>() / z) as f32;
                }
            }
        }
        out
    }

    fn noise(len: usize, seed: u64, amplitude: f32) -> Vec<f32> {
        let mut state = seed.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
        (0..len)
            .map(|_| {
                state = state.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                ((state >> 40) as f32 / (1u64 << 24) as f32 - 0.5) * 2.0 * amplitude
            })
            .collect()
    }

    /// Sequence lengths below, at and across block edges (a partial key block, a partial query
    /// block), scores large enough that the running maximum moves between key blocks.
    #[test]
    fn flash_attention_matches_softmax_attention_in_f64() {
        for (heads, n, d, amplitude) in [(1, 1, 8, 1.0), (2, 63, 16, 1.0), (3, 300, 64, 2.0), (1, 700, 32, 4.0)] {
            let (q, k, v) = (noise(heads * n * d, 1, amplitude), noise(heads * n * d, 2, amplitude), noise(heads * n * d, 3, 1.0));
            let scale = 1.0 / (d as f32).sqrt();
            let mut out = vec![0f32; heads * n * d];
            attention(&q, &k, &v, (heads, n, d), scale, &mut out);
            let want = reference(&q, &k, &v, heads, n, d, scale);
            let worst = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
            // f32 sums of up to 700 terms against f64: a few units of 1e-6.
            assert!(worst < 5e-6, "heads {heads} n {n} d {d}: max error {worst}");
        }
    }

    #[test]
    fn every_thread_count_gives_the_same_bits() {
        let (heads, n, d) = (2, 530, 64);
        let (q, k, v) = (noise(heads * n * d, 4, 2.0), noise(heads * n * d, 5, 2.0), noise(heads * n * d, 6, 1.0));
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
            let mut out = vec![0f32; heads * n * d];
            pool.install(|| attention(&q, &k, &v, (heads, n, d), 0.125, &mut out));
            out
        };
        assert_eq!(run(1), run(3));
    }

    /// The gradients of `sum(attention * g)` in f64 from the formulas (dV = P^T g, dP = g V^T,
    /// dS = P (dP - rowsum(dP P)), dQ = scale dS K, dK = scale dS^T Q).
    fn reference_backward([q, k, v, g]: [&[f32]; 4], (heads, n, d): (usize, usize, usize), scale: f32) -> [Vec<f32>; 3] {
        let mut grads = [vec![0f64; heads * n * d], vec![0f64; heads * n * d], vec![0f64; heads * n * d]];
        for h in 0..heads {
            let o = h * n * d;
            let at = |t: &[f32], i: usize, j: usize| t[o + i * d + j] as f64;
            for i in 0..n {
                let s: Vec<f64> = (0..n).map(|j| (0..d).map(|c| at(q, i, c) * at(k, j, c)).sum::<f64>() * scale as f64).collect();
                let m = s.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let z: f64 = s.iter().map(|x| (x - m).exp()).sum();
                let p: Vec<f64> = s.iter().map(|x| (x - m).exp() / z).collect();
                let dp: Vec<f64> = (0..n).map(|j| (0..d).map(|c| at(g, i, c) * at(v, j, c)).sum()).collect();
                let mean: f64 = p.iter().zip(&dp).map(|(a, b)| a * b).sum();
                for j in 0..n {
                    let ds = p[j] * (dp[j] - mean) * scale as f64;
                    for c in 0..d {
                        grads[2][o + j * d + c] += p[j] * at(g, i, c);
                        grads[0][o + i * d + c] += ds * at(k, j, c);
                        grads[1][o + j * d + c] += ds * at(q, i, c);
                    }
                }
            }
        }
        grads.map(|g| g.into_iter().map(|x| x as f32).collect())
    }

    /// Across block edges (partial query and key blocks, several of each), against the formulas
    /// in f64, and the same bits on 1 and 3 threads.
    #[test]
    fn flash_backward_matches_the_gradients_in_f64_on_any_thread_count() {
        for (heads, n, d, amplitude) in [(1, 1, 8, 1.0), (2, 70, 16, 1.0), (2, 300, 32, 2.0)] {
            let len = heads * n * d;
            let (q, k, v, g) = (noise(len, 7, amplitude), noise(len, 8, amplitude), noise(len, 9, 1.0), noise(len, 10, 1.0));
            let scale = 1.0 / (d as f32).sqrt();
            let mut out = vec![0f32; len];
            attention(&q, &k, &v, (heads, n, d), scale, &mut out);
            let run = |threads: usize| {
                let pool = rayon::ThreadPoolBuilder::new().num_threads(threads).build().unwrap();
                let mut grads = [vec![0f32; len], vec![0f32; len], vec![0f32; len]];
                let [dq, dk, dv] = &mut grads;
                pool.install(|| attention_backward((&q, &k, &v), &out, &g, (heads, n, d), scale, (dq, dk, dv)));
                grads
            };
            let grads = run(1);
            assert!(grads == run(3), "heads {heads} n {n}: the thread count changes the gradients");
            let want = reference_backward([&q, &k, &v, &g], (heads, n, d), scale);
            for (name, (got, want)) in ["q", "k", "v"].iter().zip(grads.iter().zip(&want)) {
                let worst = got.iter().zip(want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
                let size = want.iter().map(|x| x.abs()).fold(0f32, f32::max);
                assert!(worst < 2e-5 * size.max(1.0), "heads {heads} n {n} d {d}: d{name} max error {worst} (largest {size})");
            }
        }
    }
}
