//! bf16 x bf16 -> f32 products for `--dtype bf16`, the way PyTorch's CPU autocast runs them:
//! both operands rounded to bf16 (round to nearest even), products accumulated in f32,
//! everything around them (LayerNorm, softmax, residuals) left in f32. Three users: the
//! Linear layers ([`PackedWeight`], with the MLP's GELU fused into the store), the attention
//! ([`attention`], flash style) and the DPT heads' 3 x 3 convolutions ([`PackedConv3x3`]).
//!
//! Two kernels compute the Linear products:
//! - **AMX** (Intel Sapphire Rapids and later): `tdpbf16ps` on 16 x 16 f32 tiles. Written by
//!   hand because neither candle nor gemm has a bf16 path for x86 (candle's CPU bf16 matmul
//!   converts to f32), and Rust's AMX intrinsics are unstable on 1.95: the few instructions are
//!   inline assembly (stable), the CPU feature comes from CPUID and Linux's permission request
//!   (`arch_prctl(ARCH_REQ_XCOMP_PERM)`), and everything else is plain Rust.
//! - **portable**: the operands rounded to bf16 and kept as f32, multiplied by gemm. bf16
//!   products are exact in f32, so the two kernels differ only in the order of the f32 sums;
//!   the tests run the portable one everywhere and compare the AMX one with it where the CPU
//!   has AMX. The attention and the convolution exist only on AMX (elsewhere they stay f32).
//!
//! The weights are converted and packed once, when the model is prepared for bf16
//! ([`PackedWeight::new`]); activations are rounded per call, in parallel with the product.
//! Every output is summed in one fixed order whatever the thread count: same bytes out.

use std::sync::OnceLock;

use rayon::prelude::*;

/// Rounds an f32 to bf16 (round to nearest, ties to even; NaN stays NaN), as PyTorch does.
#[inline(always)]
pub fn bf16_bits(x: f32) -> u16 {
    let b = x.to_bits();
    let round = 0x7fff + ((b >> 16) & 1);
    let rounded = (b.wrapping_add(round) >> 16) as u16;
    let quiet_nan = ((b >> 16) | 0x40) as u16; // sign kept
    // A select, not a branch: loops over it vectorise.
    if x.is_nan() { quiet_nan } else { rounded }
}

/// [`bf16_bits`] for values known not to be NaN (probabilities): one select fewer in the
/// softmax's inner loop.
#[inline(always)]
pub fn bf16_bits_finite(x: f32) -> u16 {
    let b = x.to_bits();
    (b.wrapping_add(0x7fff + ((b >> 16) & 1)) >> 16) as u16
}

/// The f32 value of bf16 bits.
#[inline]
pub fn bf16_value(bits: u16) -> f32 {
    f32::from_bits((bits as u32) << 16)
}

/// `x` rounded to the nearest bf16, as an f32.
#[inline]
pub fn round_to_bf16(x: f32) -> f32 {
    bf16_value(bf16_bits(x))
}

/// Which kernel computes the products.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Kernel {
    /// AMX tiles (`tdpbf16ps`).
    Amx,
    /// gemm on bf16-rounded f32 operands; runs on any CPU.
    Portable,
}

impl Kernel {
    /// AMX where the CPU has it and Linux grants it, else the portable kernel.
    pub fn best() -> Kernel {
        if amx_available() { Kernel::Amx } else { Kernel::Portable }
    }
}

/// Whether this CPU has AMX-BF16 and the kernel lets this process use the tile registers.
/// Asked once; the permission holds for every thread of the process.
pub fn amx_available() -> bool {
    static AVAILABLE: OnceLock<bool> = OnceLock::new();
    *AVAILABLE.get_or_init(amx::request)
}

/// What happens to each output of a product as it is stored.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Epilogue {
    /// Nothing.
    None,
    /// Exact (erf) GELU, as `fc1 -> gelu` in the MLP.
    Gelu,
}

impl Epilogue {
    /// Applies the epilogue to one value.
    #[inline(always)]
    pub fn apply(self, x: f32) -> f32 {
        match self {
            Epilogue::None => x,
            Epilogue::Gelu => 0.5 * x * (1.0 + erf(x * std::f32::consts::FRAC_1_SQRT_2)),
        }
    }
}

/// erf to 5e-7 absolute in f32 (Abramowitz & Stegun 7.1.26: 1.5e-7, plus f32 rounding),
/// branch-free so that it vectorises;
/// libm's erff is a call per element (3 % of a VGGT-1B forward pass).
#[inline(always)]
pub fn erf(x: f32) -> f32 {
    let a = x.abs();
    let t = 1.0 / (1.0 + 0.327_591_1 * a);
    let poly = t * (0.254_829_6 + t * (-0.284_496_72 + t * (1.421_413_8 + t * (-1.453_152_1 + t * 1.061_405_4))));
    let y = 1.0 - poly * exp_nonpositive(-a * a);
    if x < 0.0 { -y } else { y }
}

/// Columns of B per AMX tile and rows of A / C per tile.
const TILE: usize = 16;
/// bf16 values along K per tile row (64 bytes).
const TILE_K: usize = 32;
/// C is computed in blocks of 2 x 2 tiles.
const BLOCK: usize = 2 * TILE;

/// A Linear weight `W` [n, k] (y = x W^T), converted to bf16 once and laid out for one kernel.
#[derive(Clone, Debug)]
pub struct PackedWeight {
    n: usize,
    k: usize,
    layout: Layout,
}

#[derive(Clone, Debug)]
enum Layout {
    /// Tiles of 16 (k pairs) x 16 (columns) x 2 bf16 ("VNNI" order: the two k of a pair side
    /// by side), for column blocks of 16 and k blocks of 32, column block major; n padded to
    /// a multiple of 32 and k to a multiple of 32 with zeros.
    Amx { tiles: Vec<u16>, k_blocks: usize, n_padded: usize },
    /// `W^T` [k, n] rounded to bf16, as f32.
    Portable { wt: Vec<f32> },
}

impl PackedWeight {
    /// Packs `weight` ([n, k], row-major f32) for `kernel`.
    pub fn new(weight: &[f32], n: usize, k: usize, kernel: Kernel) -> PackedWeight {
        assert_eq!(weight.len(), n * k, "weight is not [n, k]");
        let kernel = if kernel == Kernel::Amx && !amx_available() { Kernel::Portable } else { kernel };
        let layout = match kernel {
            Kernel::Amx => {
                let k_blocks = k.div_ceil(TILE_K);
                let n_padded = n.div_ceil(BLOCK) * BLOCK;
                let mut tiles = vec![0u16; n_padded * k_blocks * TILE_K];
                tiles.par_chunks_mut(k_blocks * TILE_K * TILE).enumerate().for_each(|(column_block, panel)| {
                    for kb in 0..k_blocks {
                        let tile = &mut panel[kb * TILE_K * TILE..(kb + 1) * TILE_K * TILE];
                        for c in 0..TILE {
                            let col = column_block * TILE + c;
                            if col >= n {
                                continue;
                            }
                            let row = &weight[col * k..(col + 1) * k];
                            for pair in 0..TILE_K / 2 {
                                for half in 0..2 {
                                    let kk = kb * TILE_K + 2 * pair + half;
                                    if kk < k {
                                        tile[pair * 2 * TILE + 2 * c + half] = bf16_bits(row[kk]);
                                    }
                                }
                            }
                        }
                    }
                });
                Layout::Amx { tiles, k_blocks, n_padded }
            }
            Kernel::Portable => {
                let mut wt = vec![0f32; k * n];
                for (col, row) in weight.chunks_exact(k).enumerate() {
                    for (kk, v) in row.iter().enumerate() {
                        wt[kk * n + col] = round_to_bf16(*v);
                    }
                }
                Layout::Portable { wt }
            }
        };
        PackedWeight { n, k, layout }
    }

    /// Output width.
    pub fn n(&self) -> usize {
        self.n
    }

    /// Input width.
    pub fn k(&self) -> usize {
        self.k
    }

    /// The kernel this weight was packed for.
    pub fn kernel(&self) -> Kernel {
        match self.layout {
            Layout::Amx { .. } => Kernel::Amx,
            Layout::Portable { .. } => Kernel::Portable,
        }
    }

    /// `out = x W^T (+ bias)` for `x` [m, k] row-major; `out` is [m, n].
    pub fn matmul(&self, x: &[f32], m: usize, bias: Option<&[f32]>, out: &mut [f32]) {
        self.matmul_then(x, m, bias, Epilogue::None, out)
    }

    /// [`PackedWeight::matmul`] with `epilogue` applied to each output as it is stored (the
    /// MLP's GELU without a pass of its own over the activations).
    pub fn matmul_then(&self, x: &[f32], m: usize, bias: Option<&[f32]>, epilogue: Epilogue, out: &mut [f32]) {
        let (n, k) = (self.n, self.k);
        assert_eq!(x.len(), m * k, "x is not [m, k]");
        assert_eq!(out.len(), m * n, "out is not [m, n]");
        if let Some(b) = bias {
            assert_eq!(b.len(), n, "bias is not [n]");
        }
        if m == 0 || n == 0 {
            return;
        }
        match &self.layout {
            Layout::Portable { wt } => {
                let xr: Vec<f32> = x.par_iter().map(|v| round_to_bf16(*v)).collect();
                let threads = rayon::current_num_threads();
                let parallelism = if threads > 1 && m * n * k > 1 << 16 { gemm::Parallelism::Rayon(threads) } else { gemm::Parallelism::None };
                // SAFETY: the pointers and strides describe the [m, k], [k, n] and [m, n]
                // row-major buffers checked above, which outlive the call; dst is written
                // without being read (read_dst false).
                unsafe {
                    gemm::gemm(
                        m,
                        n,
                        k,
                        out.as_mut_ptr(),
                        1,
                        n as isize,
                        false,
                        xr.as_ptr(),
                        1,
                        k as isize,
                        wt.as_ptr(),
                        1,
                        n as isize,
                        0.0,
                        1.0,
                        false,
                        false,
                        false,
                        parallelism,
                    );
                }
                if bias.is_some() || epilogue != Epilogue::None {
                    out.par_chunks_mut(n).for_each(|row| {
                        for (j, o) in row.iter_mut().enumerate() {
                            *o = epilogue.apply(*o + bias.map_or(0.0, |b| b[j]));
                        }
                    });
                }
            }
            Layout::Amx { tiles, k_blocks, n_padded } => {
                // Row blocks of 32 spread over the threads; each task rounds its own rows.
                let blocks = m.div_ceil(BLOCK);
                let tasks = (rayon::current_num_threads() * 4).clamp(1, blocks);
                let blocks_per_task = blocks.div_ceil(tasks);
                out.par_chunks_mut(blocks_per_task * BLOCK * n).enumerate().for_each(|(task, out_rows)| {
                    let row0 = task * blocks_per_task * BLOCK;
                    let rows = out_rows.len() / n;
                    amx::rows(&x[row0 * k..(row0 + rows) * k], rows, k, tiles, (*k_blocks, *n_padded, n), bias, epilogue, out_rows);
                });
            }
        }
    }
}

/// Keys per step of [`attention`]'s online softmax (64: 1.5x slower than 256; 512: slower
/// again, the scores leave L1).
const KEY_BLOCK: usize = 256;

/// Whether [`attention`] can run here (it needs AMX; elsewhere the f32 attention runs).
pub fn attention_available() -> bool {
    amx_available()
}

/// Softmax attention `softmax(scale q k^T) v` in bf16 x bf16 -> f32 products, flash style:
/// per head and block of 32 queries, the keys pass in blocks of 256 with an online softmax
/// (running maximum and sum in f32), so no score block beyond 32 x 256 floats ever exists,
/// whatever the sequence length. `q`, `k`, `v` and `out` are contiguous `(heads, n, d)`.
/// The scores are scaled and exponentiated in f32; the probabilities are rounded to bf16 for
/// the second product, as a bf16 autocast attention does.
///
/// # Panics
/// Where [`attention_available`] is false, or on buffers of the wrong length.
pub fn attention(q: &[f32], k: &[f32], v: &[f32], (heads, n, d): (usize, usize, usize), scale: f32, out: &mut [f32]) {
    assert!(attention_available(), "bf16 attention needs AMX");
    for (name, len) in [("q", q.len()), ("k", k.len()), ("v", v.len()), ("out", out.len())] {
        assert_eq!(len, heads * n * d, "{name} is not (heads, n, d)");
    }
    if heads == 0 || n == 0 || d == 0 {
        return;
    }
    let d_padded = d.div_ceil(TILE_K) * TILE_K;
    let n_padded = n.div_ceil(KEY_BLOCK) * KEY_BLOCK;
    // K as the B operand of q k^T (columns = keys, k = d) and V as the B operand of p v
    // (columns = d, k = keys), both in the tile layout of PackedWeight.
    let k_tiles_len = n_padded * d_padded;
    let v_tiles_len = d_padded.div_ceil(BLOCK) * BLOCK * n_padded;
    let mut k_tiles = vec![0u16; heads * k_tiles_len];
    let mut v_tiles = vec![0u16; heads * v_tiles_len];
    k_tiles.par_chunks_mut(k_tiles_len).zip(v_tiles.par_chunks_mut(v_tiles_len)).enumerate().for_each(|(h, (kt, vt))| {
        let kh = &k[h * n * d..(h + 1) * n * d];
        let vh = &v[h * n * d..(h + 1) * n * d];
        pack_keys(kt, kh, n, d, d_padded / TILE_K);
        pack_values(vt, vh, n, d, n_padded / TILE_K);
    });
    let blocks = out.par_chunks_mut(n * d).enumerate().flat_map(|(h, head)| head.par_chunks_mut(BLOCK * d).enumerate().map(move |(qb, o)| (h, qb, o)));
    blocks.for_each(|(h, qb, o)| {
        let rows = o.len() / d;
        let q0 = h * n * d + qb * BLOCK * d;
        let kt = &k_tiles[h * k_tiles_len..(h + 1) * k_tiles_len];
        let vt = &v_tiles[h * v_tiles_len..(h + 1) * v_tiles_len];
        let shape = BlockShape { rows, n, d, d_padded, n_padded, scale };
        amx::attention_block(&q[q0..q0 + rows * d], &shape, kt, vt, o);
    });
}

/// Packs K (n x d, row-major) as the B operand of q k^T: columns are keys, depth is d;
/// column blocks of 16 keys, `depth_blocks` tiles each. `tiles` is zero-filled.
fn pack_keys(tiles: &mut [u16], k: &[f32], n: usize, d: usize, depth_blocks: usize) {
    for (key, row) in k.chunks_exact(d).enumerate().take(n) {
        let column = (key / TILE) * depth_blocks * TILE_K * TILE + 2 * (key % TILE);
        for (kb, chunk) in row.chunks(TILE_K).enumerate() {
            let tile = &mut tiles[column + kb * TILE_K * TILE..];
            for (i, v) in chunk.iter().enumerate() {
                tile[(i / 2) * 2 * TILE + i % 2] = bf16_bits(*v);
            }
        }
    }
}

/// Packs V (n x d, row-major) as the B operand of p v: columns are d, depth is keys; column
/// blocks of 16, `depth_blocks` tiles of 32 keys each. `tiles` is zero-filled.
fn pack_values(tiles: &mut [u16], v: &[f32], n: usize, d: usize, depth_blocks: usize) {
    for (key, row) in v.chunks_exact(d).enumerate().take(n) {
        let (kb, pair, half) = (key / TILE_K, (key % TILE_K) / 2, key % 2);
        for (block, chunk) in row.chunks(TILE).enumerate() {
            let tile = &mut tiles[(block * depth_blocks + kb) * TILE_K * TILE + pair * 2 * TILE + half..];
            for (c, value) in chunk.iter().enumerate() {
                tile[2 * c] = bf16_bits(*value);
            }
        }
    }
}

/// exp(x) for x <= 0 to ~2 ulp, branch-free so that loops over it vectorise (glibc's expf is
/// a call per element: a sixth of a VGGT-1B forward pass went into it). Cody-Waite reduction
/// to |r| <= ln2 / 2, a degree-6 polynomial, the power of two put into the exponent bits.
#[inline(always)]
pub fn exp_nonpositive(x: f32) -> f32 {
    // 1.5 * 2^23: adding it rounds to an integer (to nearest even) and leaves that integer in
    // the low mantissa bits, without a float-to-int conversion.
    const SHIFTER: f32 = 12_582_912.0;
    let x = if x > -87.0 { x } else { -87.0 };
    let shifted = x * std::f32::consts::LOG2_E + SHIFTER;
    let n = shifted - SHIFTER;
    let exponent = (shifted.to_bits() as i32).wrapping_sub(SHIFTER.to_bits() as i32);
    let r = x - n * 0.693_145_75 - n * 1.428_606_8e-6;
    let p = 1.0 + r * (1.0 + r * (0.5 + r * (0.166_666_67 + r * (0.041_666_42 + r * (0.008_333_4 + r * 0.001_398_2)))));
    f32::from_bits((exponent.wrapping_add(127) << 23) as u32) * p
}

/// A 3 x 3, stride-1, padding-1 convolution in bf16 x bf16 -> f32 on AMX: the nine taps are
/// nine products of the weight slice with the padded image shifted by `dy * (W + 2) + dx`
/// (the f32 path's scheme in `dpt.rs`), accumulated in the tiles; the image is packed once
/// per frame with channel pairs side by side, so every shift is a plain tile load.
#[derive(Clone, Debug)]
pub struct PackedConv3x3 {
    co: usize,
    c: usize,
    co_padded: usize,
    c_padded: usize,
    /// [9][co_padded][c_padded] bf16.
    taps: Vec<u16>,
}

impl PackedConv3x3 {
    /// Packs `weight` [co, c, 3, 3]; `None` where the CPU has no AMX.
    pub fn new(weight: &[f32], co: usize, c: usize) -> Option<PackedConv3x3> {
        assert_eq!(weight.len(), co * c * 9, "weight is not [co, c, 3, 3]");
        if !amx_available() {
            return None;
        }
        let co_padded = co.div_ceil(BLOCK) * BLOCK;
        let c_padded = c.div_ceil(TILE_K) * TILE_K;
        let mut taps = vec![0u16; 9 * co_padded * c_padded];
        for o in 0..co {
            for i in 0..c {
                for t in 0..9 {
                    taps[(t * co_padded + o) * c_padded + i] = bf16_bits(weight[(o * c + i) * 9 + t]);
                }
            }
        }
        Some(PackedConv3x3 { co, c, co_padded, c_padded, taps })
    }

    /// `out` [n, co, h, w] = conv(`x` [n, c, h, w]) + bias.
    pub fn forward(&self, x: &[f32], (n, h, w): (usize, usize, usize), bias: Option<&[f32]>, out: &mut [f32]) {
        let (co, c) = (self.co, self.c);
        assert_eq!(x.len(), n * c * h * w, "x is not [n, c, h, w]");
        assert_eq!(out.len(), n * co * h * w, "out is not [n, co, h, w]");
        let row = w + 2;
        let blocks = (h * row).div_ceil(BLOCK);
        let plane = blocks * BLOCK + 2 * row + 2;
        let pairs = self.c_padded / 2;
        let mut image = vec![0u16; pairs * plane * 2];
        let mut acc = vec![0f32; blocks * self.co_padded * BLOCK];
        for f in 0..n {
            let frame = &x[f * c * h * w..(f + 1) * c * h * w];
            image.par_chunks_mut(plane * 2).enumerate().for_each(|(pair, packed)| {
                for half in 0..2 {
                    let ch = 2 * pair + half;
                    if ch >= c {
                        continue;
                    }
                    for r in 0..h {
                        let src = &frame[(ch * h + r) * w..(ch * h + r + 1) * w];
                        for (xx, v) in src.iter().enumerate() {
                            packed[((r + 1) * row + xx + 1) * 2 + half] = bf16_bits(*v);
                        }
                    }
                }
            });
            acc.par_chunks_mut(self.co_padded * BLOCK).enumerate().for_each(|(block, chunk)| {
                amx::conv_block(&self.taps, self.co_padded, self.c_padded, &image, plane, row, block * BLOCK, chunk);
            });
            out[f * co * h * w..(f + 1) * co * h * w].par_chunks_mut(h * w).enumerate().for_each(|(o, plane_out)| {
                let b = bias.map_or(0.0, |b| b[o]);
                for r in 0..h {
                    for xx in 0..w {
                        let position = r * row + xx;
                        plane_out[r * w + xx] = acc[((position / BLOCK) * self.co_padded + o) * BLOCK + position % BLOCK] + b;
                    }
                }
            });
        }
    }
}

/// The sizes one block of [`attention`] works with.
struct BlockShape {
    /// Queries in this block (<= 32).
    rows: usize,
    /// Keys.
    n: usize,
    /// Head dimension.
    d: usize,
    /// Head dimension rounded up to 32.
    d_padded: usize,
    /// Keys rounded up to the key block.
    n_padded: usize,
    /// Score scale (1 / sqrt(d)).
    scale: f32,
}

#[cfg(target_arch = "x86_64")]
mod amx {
    use std::arch::asm;

    use super::{BLOCK, BlockShape, Epilogue, TILE, TILE_K, bf16_bits, bf16_bits_finite};

    /// Linux's arch_prctl codes (asm/prctl.h) and the tile-data state component.
    const ARCH_REQ_XCOMP_PERM: libc::c_ulong = 0x1023;
    const XFEATURE_XTILEDATA: libc::c_ulong = 18;

    /// CPUID.(EAX=7, ECX=0):EDX bits 22 (AMX-BF16) and 24 (AMX-TILE), then the permission.
    pub(super) fn request() -> bool {
        let leaf7 = std::arch::x86_64::__cpuid_count(7, 0);
        let has = (leaf7.edx >> 22) & 1 == 1 && (leaf7.edx >> 24) & 1 == 1;
        // SAFETY: arch_prctl with ARCH_REQ_XCOMP_PERM only asks for a permission; it touches
        // no memory of this process.
        has && unsafe { libc::syscall(libc::SYS_arch_prctl, ARCH_REQ_XCOMP_PERM, XFEATURE_XTILEDATA) } == 0
    }

    /// The 64-byte tile configuration of palette 1.
    #[repr(C, align(64))]
    struct TileConfig {
        palette: u8,
        start_row: u8,
        reserved: [u8; 14],
        column_bytes: [u16; 16],
        rows: [u8; 16],
    }

    impl TileConfig {
        /// Eight tiles of 16 rows x 64 bytes.
        fn all_full() -> TileConfig {
            let mut config = TileConfig { palette: 1, start_row: 0, reserved: [0; 14], column_bytes: [0; 16], rows: [0; 16] };
            for t in 0..8 {
                config.column_bytes[t] = 64;
                config.rows[t] = TILE as u8;
            }
            config
        }
    }

    /// C (2 x 2 tiles, f32, row stride `c_stride` bytes) = A (32 rows, row stride `a_stride`
    /// bytes) x B over `depth_blocks` k blocks, B's two column blocks at `b0` and `b1` (1024
    /// bytes a tile, consecutive along k).
    ///
    /// # Safety
    /// The tile configuration of [`TileConfig::all_full`] is loaded; A has 32 rows of
    /// `depth_blocks * 64` readable bytes, B `depth_blocks` tiles at each of `b0`, `b1`, and C
    /// 32 rows of 128 writable bytes.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn block_product(a: *const u16, a_stride: usize, b0: *const u16, b1: *const u16, depth_blocks: usize, c: *mut f32, c_stride: usize) {
        // SAFETY: as the function's contract says.
        unsafe {
            tiles_zero();
            tiles_accumulate(a, a_stride, b0, b1, 64, TILE_K * TILE, depth_blocks);
            tiles_store(c, c_stride);
        }
    }

    /// Clears the four C tiles.
    ///
    /// # Safety
    /// A tile configuration is loaded.
    #[inline(always)]
    unsafe fn tiles_zero() {
        // SAFETY: tilezero touches only tile registers.
        unsafe { asm!("tilezero tmm0", "tilezero tmm1", "tilezero tmm2", "tilezero tmm3", options(nostack, nomem)) }
    }

    /// C += A x B over `depth_blocks` k blocks of 32: A is 32 rows (row stride `a_stride`
    /// bytes, 32 bf16 further per k block), B two column blocks at `b0`, `b1` (16 rows of
    /// `b_stride` bytes, `b_step` bf16 further per k block).
    ///
    /// # Safety
    /// [`TileConfig::all_full`] is loaded and every row those addresses name is readable.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    unsafe fn tiles_accumulate(a: *const u16, a_stride: usize, b0: *const u16, b1: *const u16, b_stride: usize, b_step: usize, depth_blocks: usize) {
        // SAFETY: as the function's contract says.
        unsafe {
            let a1 = a.byte_add(TILE * a_stride);
            for kb in 0..depth_blocks {
                asm!(
                    "tileloadd tmm4, [{a0} + {sa}*1]",
                    "tileloadd tmm5, [{a1} + {sa}*1]",
                    "tileloadd tmm6, [{b0} + {sb}*1]",
                    "tileloadd tmm7, [{b1} + {sb}*1]",
                    "tdpbf16ps tmm0, tmm4, tmm6",
                    "tdpbf16ps tmm1, tmm4, tmm7",
                    "tdpbf16ps tmm2, tmm5, tmm6",
                    "tdpbf16ps tmm3, tmm5, tmm7",
                    a0 = in(reg) a.add(kb * TILE_K),
                    a1 = in(reg) a1.add(kb * TILE_K),
                    b0 = in(reg) b0.add(kb * b_step),
                    b1 = in(reg) b1.add(kb * b_step),
                    sa = in(reg) a_stride,
                    sb = in(reg) b_stride,
                    options(nostack, readonly),
                );
            }
        }
    }

    /// Stores the four C tiles as 32 x 32 f32 at `c` (row stride `c_stride` bytes).
    ///
    /// # Safety
    /// 32 rows of 128 bytes at `c` are writable.
    #[inline(always)]
    unsafe fn tiles_store(c: *mut f32, c_stride: usize) {
        // SAFETY: as the function's contract says.
        unsafe {
            asm!(
                "tilestored [{c00} + {s}*1], tmm0",
                "tilestored [{c01} + {s}*1], tmm1",
                "tilestored [{c10} + {s}*1], tmm2",
                "tilestored [{c11} + {s}*1], tmm3",
                c00 = in(reg) c,
                c01 = in(reg) c.add(TILE),
                c10 = in(reg) c.byte_add(TILE * c_stride),
                c11 = in(reg) c.byte_add(TILE * c_stride).add(TILE),
                s = in(reg) c_stride,
                options(nostack),
            );
        }
    }

    /// One block of 32 output positions of [`super::PackedConv3x3::forward`], every output
    /// channel: `acc` is [co_padded][32].
    #[allow(clippy::too_many_arguments)]
    pub(super) fn conv_block(taps: &[u16], co_padded: usize, c_padded: usize, image: &[u16], plane: usize, row: usize, position0: usize, acc: &mut [f32]) {
        let config = TileConfig::all_full();
        assert!(acc.len() == co_padded * BLOCK && taps.len() == 9 * co_padded * c_padded);
        assert!(image.len() >= c_padded * plane && position0 + BLOCK + 2 * row + 2 <= plane, "image plane too small");
        // SAFETY: AMX was granted (PackedConv3x3 is built only then). A rows: tap t, output
        // channel co0..co0 + 32, 32 channels per k block inside `taps` (9 x co_padded x
        // c_padded). B rows: 16 channel pairs of the image (pair stride plane * 2 bf16) at
        // positions position0 + offset .. + 32, inside each pair's plane (asserted above).
        // C: 32 rows of 32 f32 of `acc`. tilerelease runs before returning.
        unsafe {
            asm!("ldtilecfg [{0}]", in(reg) &config as *const TileConfig, options(nostack, readonly));
            for co0 in (0..co_padded).step_by(BLOCK) {
                tiles_zero();
                for tap in 0..9 {
                    let offset = (tap / 3) * row + tap % 3;
                    let a = taps.as_ptr().add((tap * co_padded + co0) * c_padded);
                    let b0 = image.as_ptr().add((position0 + offset) * 2);
                    tiles_accumulate(a, c_padded * 2, b0, b0.add(2 * TILE), plane * 4, TILE * plane * 2, c_padded / TILE_K);
                }
                tiles_store(acc.as_mut_ptr().add(co0 * BLOCK), BLOCK * 4);
            }
            asm!("tilerelease", options(nostack, nomem));
        }
    }

    /// One block of up to 32 queries of [`super::attention`] against every key of its head.
    pub(super) fn attention_block(q: &[f32], shape: &BlockShape, k_tiles: &[u16], v_tiles: &[u16], out: &mut [f32]) {
        // SAFETY: attention() asserts attention_available() (AMX, hence AVX-512) first.
        unsafe { attention_block_avx512(q, shape, k_tiles, v_tiles, out) }
    }

    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    fn attention_block_avx512(q: &[f32], shape: &BlockShape, k_tiles: &[u16], v_tiles: &[u16], out: &mut [f32]) {
        let &BlockShape { rows, n, d, d_padded, n_padded, scale } = shape;
        const KB: usize = super::KEY_BLOCK;
        let mut a_q = [0u16; BLOCK * 256];
        assert!(d_padded <= 256, "head dimension above 256");
        for r in 0..rows {
            for c in 0..d {
                a_q[r * d_padded + c] = bf16_bits(q[r * d + c]);
            }
        }
        let mut scores = [0f32; BLOCK * KB];
        let mut p = [0u16; BLOCK * KB];
        let mut pv = [0f32; BLOCK * BLOCK];
        let mut acc = vec![0f32; BLOCK * d_padded];
        let mut max = [f32::NEG_INFINITY; BLOCK];
        let mut sum = [0f32; BLOCK];
        let config = TileConfig::all_full();
        let d_blocks = d_padded / TILE_K;
        let key_blocks = n_padded / TILE_K;
        let tile_elems = TILE_K * TILE;
        // SAFETY: ldtilecfg reads the 64-byte config. Every block_product call reads 32 rows
        // of a_q (BLOCK x d_padded, stride d_padded * 2) or p (BLOCK x KB, stride KB * 2), two
        // runs of tiles inside k_tiles (n_padded / 16 column blocks of d_blocks tiles) or
        // v_tiles (d_padded / 16 rounded up to pairs, key_blocks tiles each), and writes 32
        // rows of 128 bytes inside scores (stride KB * 4) or pv (stride 128). tilerelease
        // runs before returning.
        unsafe {
            asm!("ldtilecfg [{0}]", in(reg) &config as *const TileConfig, options(nostack, readonly));
            for kb0 in (0..n_padded).step_by(KB) {
                for g in (0..KB).step_by(BLOCK) {
                    let b0 = k_tiles.as_ptr().add(((kb0 + g) / TILE) * d_blocks * tile_elems);
                    let b1 = b0.add(d_blocks * tile_elems);
                    block_product(a_q.as_ptr(), d_padded * 2, b0, b1, d_blocks, scores.as_mut_ptr().add(g), KB * 4);
                }
                let valid = KB.min(n - kb0.min(n));
                // Sixteen lanes side by side, so that the maximum, the exponentials and the
                // sum vectorise (a single running f32 sum or max would not).
                const LANES: usize = 16;
                for r in 0..BLOCK {
                    let row = &mut scores[r * KB..(r + 1) * KB];
                    row[valid..].fill(f32::NEG_INFINITY);
                    let mut lane_max = [f32::NEG_INFINITY; LANES];
                    for chunk in row.chunks_exact_mut(LANES) {
                        for l in 0..LANES {
                            chunk[l] *= scale;
                            lane_max[l] = if chunk[l] > lane_max[l] { chunk[l] } else { lane_max[l] };
                        }
                    }
                    let block_max = lane_max.iter().copied().fold(f32::NEG_INFINITY, f32::max);
                    let new_max = max[r].max(block_max);
                    let correction = if max[r] == f32::NEG_INFINITY { 0.0 } else { super::exp_nonpositive(max[r] - new_max) };
                    let mut lane_sum = [0f32; LANES];
                    let prow = &mut p[r * KB..(r + 1) * KB];
                    // Keys past the end score -inf: exp_nonpositive clamps them to e^-87
                    // (1.6e-38, nothing beside the row maximum's 1) and their values are zero.
                    for (pc, xc) in prow.chunks_exact_mut(LANES).zip(row.chunks_exact(LANES)) {
                        for l in 0..LANES {
                            let e = super::exp_nonpositive(xc[l] - new_max);
                            lane_sum[l] += e;
                            pc[l] = bf16_bits_finite(e);
                        }
                    }
                    let block_sum: f32 = lane_sum.iter().sum();
                    sum[r] = sum[r] * correction + block_sum;
                    max[r] = new_max;
                    for a in &mut acc[r * d_padded..(r + 1) * d_padded] {
                        *a *= correction;
                    }
                }
                for dc in (0..d_padded).step_by(BLOCK) {
                    let b0 = v_tiles.as_ptr().add(((dc / TILE) * key_blocks + kb0 / TILE_K) * tile_elems);
                    let b1 = b0.add(key_blocks * tile_elems);
                    block_product(p.as_ptr(), KB * 2, b0, b1, KB / TILE_K, pv.as_mut_ptr(), BLOCK * 4);
                    let width = BLOCK.min(d_padded - dc);
                    for r in 0..BLOCK {
                        for (a, x) in acc[r * d_padded + dc..r * d_padded + dc + width].iter_mut().zip(&pv[r * BLOCK..r * BLOCK + width]) {
                            *a += x;
                        }
                    }
                }
            }
            asm!("tilerelease", options(nostack, nomem));
        }
        for r in 0..rows {
            let inv = 1.0 / sum[r];
            for (o, a) in out[r * d..(r + 1) * d].iter_mut().zip(&acc[r * d_padded..]) {
                *o = a * inv;
            }
        }
    }

    /// `out` [rows, n] = `x` [rows, k] W^T + bias for one task's rows.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn rows(
        x: &[f32],
        rows: usize,
        k: usize,
        tiles: &[u16],
        sizes: (usize, usize, usize),
        bias: Option<&[f32]>,
        epilogue: Epilogue,
        out: &mut [f32],
    ) {
        // SAFETY: weights are packed for AMX only where amx_available() (AMX implies AVX-512).
        unsafe {
            match epilogue {
                Epilogue::None => rows_avx512::<false>(x, rows, k, tiles, sizes, bias, out),
                Epilogue::Gelu => rows_avx512::<true>(x, rows, k, tiles, sizes, bias, out),
            }
        }
    }

    #[allow(clippy::too_many_arguments)]
    #[target_feature(enable = "avx512f,avx512bw,avx512vl,fma")]
    fn rows_avx512<const GELU: bool>(
        x: &[f32],
        rows: usize,
        k: usize,
        tiles: &[u16],
        (k_blocks, n_padded, n): (usize, usize, usize),
        bias: Option<&[f32]>,
        out: &mut [f32],
    ) {
        let epilogue = if GELU { Epilogue::Gelu } else { Epilogue::None };
        let k_padded = k_blocks * TILE_K;
        let rows_padded = rows.div_ceil(BLOCK) * BLOCK;
        let mut a = vec![0u16; rows_padded * k_padded];
        for (src, dst) in x.chunks_exact(k).zip(a.chunks_exact_mut(k_padded)) {
            for (d, s) in dst.iter_mut().zip(src) {
                *d = bf16_bits(*s);
            }
        }
        let config = TileConfig::all_full();
        let tile_elems = TILE_K * TILE;
        let mut c = [0f32; BLOCK * BLOCK];
        // Column panels of 256 keep their weights in L2 while every row block of this task
        // passes over them.
        const PANEL: usize = 256;
        // SAFETY: the tile permission was granted (see rows). Every block_product reads 32
        // rows of `a` (rows_padded x k_padded, stride k_padded * 2) and k_blocks tiles at each
        // of two column blocks inside `tiles` (n_padded / 16 column blocks of k_blocks tiles),
        // and writes 32 rows of 128 bytes of `c`. tilerelease runs before returning.
        unsafe {
            asm!("ldtilecfg [{0}]", in(reg) &config as *const TileConfig, options(nostack, readonly));
            for panel in (0..n_padded).step_by(PANEL) {
                for r0 in (0..rows_padded).step_by(BLOCK) {
                    for c0 in (panel..(panel + PANEL).min(n_padded)).step_by(BLOCK) {
                        let b0 = tiles.as_ptr().add((c0 / TILE) * k_blocks * tile_elems);
                        block_product(a.as_ptr().add(r0 * k_padded), k_padded * 2, b0, b0.add(k_blocks * tile_elems), k_blocks, c.as_mut_ptr(), BLOCK * 4);
                        let valid_rows = BLOCK.min(rows.saturating_sub(r0));
                        let valid_cols = BLOCK.min(n.saturating_sub(c0));
                        for i in 0..valid_rows {
                            let dst = &mut out[(r0 + i) * n + c0..(r0 + i) * n + c0 + valid_cols];
                            let src = &c[i * BLOCK..i * BLOCK + valid_cols];
                            match bias {
                                Some(b) => dst.iter_mut().zip(src).zip(&b[c0..c0 + valid_cols]).for_each(|((d, s), b)| *d = epilogue.apply(s + b)),
                                None => dst.iter_mut().zip(src).for_each(|(d, s)| *d = epilogue.apply(*s)),
                            }
                        }
                    }
                }
            }
            asm!("tilerelease", options(nostack, nomem));
        }
    }
}

#[cfg(not(target_arch = "x86_64"))]
mod amx {
    pub(super) fn request() -> bool {
        false
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn rows(_: &[f32], _: usize, _: usize, _: &[u16], _: (usize, usize, usize), _: Option<&[f32]>, _: super::Epilogue, _: &mut [f32]) {
        unreachable!("AMX weights are packed only where amx_available()")
    }

    pub(super) fn attention_block(_: &[f32], _: &super::BlockShape, _: &[u16], _: &[u16], _: &mut [f32]) {
        unreachable!("attention() asserts attention_available()")
    }

    #[allow(clippy::too_many_arguments)]
    pub(super) fn conv_block(_: &[u16], _: usize, _: usize, _: &[u16], _: usize, _: usize, _: usize, _: &mut [f32]) {
        unreachable!("PackedConv3x3 exists only where amx_available()")
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn data(len: usize, seed: u32) -> Vec<f32> {
        let mut s = seed.wrapping_mul(2654435761).wrapping_add(1);
        (0..len)
            .map(|_| {
                s ^= s << 13;
                s ^= s >> 17;
                s ^= s << 5;
                (s as f32 / u32::MAX as f32) * 2.0 - 1.0
            })
            .collect()
    }

    /// f64 reference of x W^T + b on the bf16-rounded operands.
    fn reference(x: &[f32], w: &[f32], bias: &[f32], m: usize, n: usize, k: usize) -> Vec<f32> {
        let mut out = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                let mut acc = bias[j] as f64;
                for t in 0..k {
                    acc += round_to_bf16(x[i * k + t]) as f64 * round_to_bf16(w[j * k + t]) as f64;
                }
                out[i * n + j] = acc as f32;
            }
        }
        out
    }

    #[test]
    fn rounding_is_to_nearest_even() {
        assert_eq!(bf16_bits(1.0), 0x3f80);
        // 1 + 2^-8 is halfway between 1 and 1 + 2^-7: ties go to the even mantissa (1.0).
        assert_eq!(bf16_bits(1.0 + 2f32.powi(-8)), 0x3f80);
        // 1 + 3 * 2^-8 is halfway between 1 + 2^-7 and 1 + 2^-6: to the even one (1 + 2^-6).
        assert_eq!(bf16_bits(1.0 + 3.0 * 2f32.powi(-8)), 0x3f82);
        assert_eq!(bf16_value(bf16_bits(-2.5)), -2.5);
        assert!(bf16_value(bf16_bits(f32::NAN)).is_nan());
        assert_eq!(bf16_value(bf16_bits(f32::INFINITY)), f32::INFINITY);
        assert_eq!(bf16_value(bf16_bits(f32::MAX)), f32::INFINITY, "f32::MAX rounds up past bf16's largest finite value");
    }

    fn check(kernel: Kernel, m: usize, n: usize, k: usize) {
        let x = data(m * k, 1);
        let w = data(n * k, 2);
        let bias = data(n, 3);
        let packed = PackedWeight::new(&w, n, k, kernel);
        let mut out = vec![f32::NAN; m * n];
        packed.matmul(&x, m, Some(&bias), &mut out);
        let want = reference(&x, &w, &bias, m, n, k);
        let worst = out.iter().zip(&want).map(|(a, b)| (a - b).abs()).fold(0f32, f32::max);
        // Only the order of the f32 sums differs from the f64 reference: ~k * 2^-24 * |terms|.
        assert!(worst < 2e-5 * (k as f32).sqrt() * 4.0, "{kernel:?} {m}x{n}x{k}: worst error {worst}");
    }

    #[test]
    fn portable_kernel_is_the_bf16_product() {
        for (m, n, k) in [(1, 1, 1), (7, 5, 3), (33, 47, 65), (64, 96, 128)] {
            check(Kernel::Portable, m, n, k);
        }
    }

    #[test]
    fn amx_kernel_matches_the_reference_where_the_cpu_has_it() {
        if !amx_available() {
            eprintln!("NOTE: this CPU has no AMX-BF16 (or Linux denied it); only the portable kernel was checked");
            return;
        }
        for (m, n, k) in [(1, 1, 1), (7, 5, 3), (33, 47, 65), (64, 96, 128), (100, 300, 1030)] {
            check(Kernel::Amx, m, n, k);
        }
    }

    #[test]
    fn exp_is_accurate_on_the_softmax_range() {
        let mut worst = 0f64;
        for i in 0..=200_000 {
            let x = -87.0 * i as f32 / 200_000.0;
            let want = (x as f64).exp();
            worst = worst.max(((exp_nonpositive(x) as f64 - want) / want).abs());
        }
        assert!(worst < 4e-7, "worst relative error {worst}");
        assert_eq!(exp_nonpositive(0.0), 1.0);
    }

    /// f64 softmax attention on bf16-rounded q and k.
    fn attention_reference(q: &[f32], k: &[f32], v: &[f32], heads: usize, n: usize, d: usize, scale: f32) -> Vec<f32> {
        let mut out = vec![0f32; heads * n * d];
        for h in 0..heads {
            let base = h * n * d;
            for i in 0..n {
                let scores: Vec<f64> = (0..n)
                    .map(|j| (0..d).map(|c| round_to_bf16(q[base + i * d + c]) as f64 * round_to_bf16(k[base + j * d + c]) as f64).sum::<f64>() * scale as f64)
                    .collect();
                let max = scores.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                let weights: Vec<f64> = scores.iter().map(|s| (s - max).exp()).collect();
                let total: f64 = weights.iter().sum();
                for c in 0..d {
                    let value: f64 = (0..n).map(|j| weights[j] * v[base + j * d + c] as f64).sum();
                    out[base + i * d + c] = (value / total) as f32;
                }
            }
        }
        out
    }

    #[test]
    fn flash_attention_matches_softmax_attention_where_the_cpu_has_amx() {
        if !attention_available() {
            eprintln!("NOTE: this CPU has no AMX-BF16 (or Linux denied it); the bf16 attention was not run");
            return;
        }
        // Sequence lengths around the 32-query and 256-key blocks; head sizes of the small
        // model (24), VGGT-1B (64) and one above a tile pair (96).
        for (heads, n, d) in [(1, 1, 24), (2, 31, 24), (3, 129, 64), (1, 257, 64), (2, 300, 96), (1, 520, 64)] {
            let q: Vec<f32> = data(heads * n * d, 4).iter().map(|x| x * 3.0).collect();
            let k = data(heads * n * d, 5);
            let v = data(heads * n * d, 6);
            let scale = 1.0 / (d as f32).sqrt();
            let mut out = vec![f32::NAN; heads * n * d];
            attention(&q, &k, &v, (heads, n, d), scale, &mut out);
            let want = attention_reference(&q, &k, &v, heads, n, d, scale);
            let err: f64 = out.iter().zip(&want).map(|(a, b)| ((a - b) as f64).powi(2)).sum::<f64>().sqrt();
            let norm: f64 = want.iter().map(|b| (*b as f64).powi(2)).sum::<f64>().sqrt();
            // What is left is bf16's rounding of the probabilities and of v: ~2^-9 relative.
            assert!(err / norm < 4e-3, "{heads}x{n}x{d}: relative L2 error {}", err / norm);
        }
    }

    #[test]
    fn conv3x3_matches_the_direct_sum_where_the_cpu_has_amx() {
        let Some(_) = PackedConv3x3::new(&[0.0; 9], 1, 1) else {
            eprintln!("NOTE: this CPU has no AMX-BF16 (or Linux denied it); the bf16 convolution was not run");
            return;
        };
        for (n, c, co, h, w) in [(1, 1, 1, 1, 1), (2, 3, 5, 7, 9), (1, 40, 33, 12, 20), (1, 64, 64, 30, 41)] {
            let x = data(n * c * h * w, 7);
            let weight = data(co * c * 9, 8);
            let bias = data(co, 9);
            let conv = PackedConv3x3::new(&weight, co, c).unwrap();
            let mut out = vec![f32::NAN; n * co * h * w];
            conv.forward(&x, (n, h, w), Some(&bias), &mut out);
            let mut worst = 0f64;
            for f in 0..n {
                for o in 0..co {
                    for y in 0..h {
                        for xx in 0..w {
                            let mut acc = bias[o] as f64;
                            for i in 0..c {
                                for t in 0..9 {
                                    let (sy, sx) = (y as i64 + (t / 3) as i64 - 1, xx as i64 + (t % 3) as i64 - 1);
                                    if sy < 0 || sx < 0 || sy >= h as i64 || sx >= w as i64 {
                                        continue;
                                    }
                                    let v = x[((f * c + i) * h + sy as usize) * w + sx as usize];
                                    acc += round_to_bf16(v) as f64 * round_to_bf16(weight[(o * c + i) * 9 + t]) as f64;
                                }
                            }
                            worst = worst.max((out[((f * co + o) * h + y) * w + xx] as f64 - acc).abs());
                        }
                    }
                }
            }
            assert!(worst < 1e-4, "{n}x{c}->{co} {h}x{w}: worst error {worst}");
        }
    }

    #[test]
    fn erf_and_the_gelu_epilogue_are_accurate() {
        let mut worst = 0f64;
        for i in -60_000..=60_000 {
            let x = i as f64 / 10_000.0;
            worst = worst.max((erf(x as f32) as f64 - libm_erf(x)).abs());
        }
        assert!(worst < 6e-7, "erf worst absolute error {worst}");
        let (m, n, k) = (37, 70, 96);
        let x = data(m * k, 10);
        let w = data(n * k, 11);
        let bias = data(n, 12);
        for kernel in [Kernel::Portable, Kernel::best()] {
            let packed = PackedWeight::new(&w, n, k, kernel);
            let (mut plain, mut fused) = (vec![0f32; m * n], vec![0f32; m * n]);
            packed.matmul(&x, m, Some(&bias), &mut plain);
            packed.matmul_then(&x, m, Some(&bias), Epilogue::Gelu, &mut fused);
            for (p, f) in plain.iter().zip(&fused) {
                let exact = 0.5 * *p as f64 * (1.0 + libm_erf(*p as f64 / std::f64::consts::SQRT_2));
                assert!((*f as f64 - exact).abs() < 1e-6 * (1.0 + p.abs() as f64), "{kernel:?}: gelu({p}) = {f}, not {exact}");
            }
        }
    }

    /// erf in f64 from its Taylor series (|x| < 3) and continued fraction, for the check above.
    fn libm_erf(x: f64) -> f64 {
        if x.abs() < 3.0 {
            let (mut term, mut sum, mut k) = (x, x, 0.0);
            while term.abs() > 1e-17 {
                k += 1.0;
                term *= -x * x / k;
                sum += term / (2.0 * k + 1.0);
            }
            sum * 2.0 / std::f64::consts::PI.sqrt()
        } else {
            // erfc(x) by Lentz's continued fraction, accurate far beyond f32 for |x| >= 3.
            let a = x.abs();
            let mut f = a;
            for n in (1..60).rev() {
                f = a + (n as f64 / 2.0) / f;
            }
            let erfc = (-a * a).exp() / (std::f64::consts::PI.sqrt() * f);
            (1.0 - erfc).copysign(x)
        }
    }
}
