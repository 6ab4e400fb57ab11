//! The bf16 kernels against f32 on the shapes of VGGT-1B at 2 x 518 x 518 (2,748 tokens of
//! width 1,024): the four Linear layers of a block (f32 also through a system BLAS with
//! `EVRECON_BLAS=auto` or a library's path), and one global attention (16 heads) in f32
//! (candle's ops in query tiles, and the flash kernel) and, with AMX, bf16; then the same
//! attention forward and backward as a training step runs it (candle's autograd through the
//! composed ops, and the flash kernel's own backward pass).
//!
//! Then the passes of one aggregator block other than its products (the qkv split, the q / k
//! norms, RoPE, the attention output's transpose, LayerNorm, LayerScale + residual, GELU), each
//! as the f32 forward pass runs it.
//!
//! `cargo bench -p evrecon-model --bench bf16 [-- linear | elementwise]` (`linear`: the Linear
//! table only; `elementwise`: up to the element-wise table).
//! Threads: rayon's default (RAYON_NUM_THREADS).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::time::Instant;

use candle_core::{Device, Tensor};
use evrecon_model::bf16::{self, Kernel, PackedWeight};

fn best_of(runs: usize, mut f: impl FnMut()) -> f64 {
    f();
    (0..runs)
        .map(|_| {
            let t = Instant::now();
            f();
            t.elapsed().as_secs_f64()
        })
        .fold(f64::INFINITY, f64::min)
}

fn main() {
    let tokens = 2748;
    println!("rayon threads: {}; AMX: {}", rayon::current_num_threads(), bf16::amx_available());
    let blas = evrecon_model::blas::active();
    println!("f32 BLAS: {} (EVRECON_BLAS)", blas.map_or("none", |b| b.name()));
    println!("| work | f32 (candle / gemm) ms | f32 BLAS ms | bf16 {:?} ms | speed-up over gemm | bf16 GFLOP/s |", Kernel::best());
    println!("|---|---|---|---|---|---|");
    for (name, k, n) in
        [("qkv 1024 -> 3072", 1024, 3072), ("proj 1024 -> 1024", 1024, 1024), ("fc1 1024 -> 4096", 1024, 4096), ("fc2 4096 -> 1024", 4096, 1024)]
    {
        let x = Tensor::randn(0f32, 1.0, (tokens, k), &Device::Cpu).unwrap();
        let w = Tensor::randn(0f32, 0.02, (n, k), &Device::Cpu).unwrap();
        let f32_s = best_of(5, || {
            let _ = x.matmul(&w.t().unwrap()).unwrap();
        });
        let ws = w.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let packed = PackedWeight::new(&ws, n, k, Kernel::best());
        let xs = x.flatten_all().unwrap().to_vec1::<f32>().unwrap();
        let mut out = vec![0f32; tokens * n];
        let blas_ms = match blas {
            Some(b) => format!("{:.1}", 1e3 * best_of(5, || b.matmul_transposed(&xs, &ws, (tokens, n, k), &mut out, false))),
            None => "-".into(),
        };
        let bf16_s = best_of(5, || packed.matmul(&xs, tokens, None, &mut out));
        let flop = 2.0 * (tokens * k * n) as f64;
        println!("| {name} | {:.1} | {blas_ms} | {:.1} | {:.2}x | {:.0} |", f32_s * 1e3, bf16_s * 1e3, f32_s / bf16_s, flop / bf16_s / 1e9);
    }
    if std::env::args().any(|a| a == "linear") {
        return;
    }
    elementwise(tokens);
    if std::env::args().any(|a| a == "elementwise") {
        return;
    }
    let (heads, d) = (16, 64);
    let q = Tensor::randn(0f32, 1.0, (1, heads, tokens, d), &Device::Cpu).unwrap();
    let k = Tensor::randn(0f32, 1.0, (1, heads, tokens, d), &Device::Cpu).unwrap();
    let v = Tensor::randn(0f32, 1.0, (1, heads, tokens, d), &Device::Cpu).unwrap();
    let flop = 4.0 * (heads * tokens * tokens * d) as f64;
    let composed_s = best_of(3, || {
        let _ = evrecon_model::layers::attention_composed(&q, &k, &v).unwrap();
    });
    let [qs, ks, vs] = [&q, &k, &v].map(|t| t.flatten_all().unwrap().to_vec1::<f32>().unwrap());
    let mut out = vec![0f32; qs.len()];
    let flash_s = best_of(3, || evrecon_model::flash::attention(&qs, &ks, &vs, (heads, tokens, d), 0.125, &mut out));
    println!();
    println!("| global attention, 16 heads x 64, {tokens} tokens | ms | GFLOP/s |");
    println!("|---|---|---|");
    println!("| f32, candle ops in query tiles of {} | {:.1} | {:.0} |", evrecon_model::layers::QUERY_TILE, composed_s * 1e3, flop / composed_s / 1e9);
    println!(
        "| f32 flash ({} x {} blocks) | {:.1} | {:.0} |",
        evrecon_model::flash::QUERY_BLOCK,
        evrecon_model::flash::KEY_BLOCK,
        flash_s * 1e3,
        flop / flash_s / 1e9
    );
    if bf16::attention_available() {
        let bf16_s = best_of(3, || bf16::attention(&qs, &ks, &vs, (heads, tokens, d), 0.125, &mut out));
        println!("| bf16 flash on AMX | {:.1} | {:.0} |", bf16_s * 1e3, flop / bf16_s / 1e9);
    }
    // Forward + backward: 2 products forward, 4 backward in the composed graph; the flash
    // backward recomputes the scores and the row sums, 6 in all (8 with the forward pass's 2).
    let [qv, kv, vv] = [&q, &k, &v].map(|t| candle_core::Var::from_tensor(t).unwrap());
    let weight = Tensor::randn(0f32, 1.0, (1, heads, tokens, d), &Device::Cpu).unwrap();
    let train_step = |attend: fn(&Tensor, &Tensor, &Tensor) -> candle_core::Result<Tensor>| {
        best_of(2, || {
            let out = attend(qv.as_tensor(), kv.as_tensor(), vv.as_tensor()).unwrap();
            let _ = (out * &weight).unwrap().sum_all().unwrap().backward().unwrap();
        })
    };
    let composed_s = train_step(evrecon_model::layers::attention_composed);
    let flash_s = train_step(evrecon_model::layers::attention);
    println!();
    println!("| the same attention, forward + backward (a training step's) | ms |");
    println!("|---|---|");
    println!("| f32, candle's autograd through the ops in query tiles | {:.1} |", composed_s * 1e3);
    println!("| f32 flash forward + flash backward | {:.1} |", flash_s * 1e3);
}

/// One aggregator block's passes besides its matmuls and attention, on VGGT-1B's shapes at
/// 2 x 518 (`tokens` rows of 1,024; 16 heads of 64), each through the code the f32 forward runs.
fn elementwise(tokens: usize) {
    use candle_core::{DType, Module};
    use candle_nn::VarBuilder;
    use evrecon_model::layers::{LayerNorm, Rope2d};
    let dev = Device::Cpu;
    let (c, heads) = (1024usize, 16usize);
    let d = c / heads;
    let x = Tensor::randn(0f32, 1.0, (1, tokens, c), &dev).unwrap();
    let qkv = Tensor::randn(0f32, 1.0, (1, tokens, 3 * c), &dev).unwrap();
    let hidden = Tensor::randn(0f32, 1.0, (tokens, 4 * c), &dev).unwrap();
    let gamma = Tensor::randn(0f32, 0.1, c, &dev).unwrap();
    let bias4 = Tensor::randn(0f32, 0.1, 4 * c, &dev).unwrap();
    let ones = |n: usize| Tensor::ones(n, DType::F32, &dev).unwrap();
    let tensors = std::collections::HashMap::from([
        ("norm.weight".to_string(), ones(c)),
        ("norm.bias".to_string(), Tensor::zeros(c, DType::F32, &dev).unwrap()),
        ("qn.weight".to_string(), ones(d)),
        ("qn.bias".to_string(), Tensor::zeros(d, DType::F32, &dev).unwrap()),
    ]);
    let vb = VarBuilder::from_tensors(tensors, DType::F32, &dev);
    let norm = LayerNorm::new(c, 1e-6, vb.pp("norm")).unwrap();
    let q_norm = LayerNorm::new(d, 1e-5, vb.pp("qn")).unwrap();
    let side = (tokens as f64).sqrt().ceil() as u32;
    let positions: Vec<(u32, u32)> = (0..tokens as u32).map(|i| (i / side, i % side)).collect();
    let rope = Rope2d::new(&positions, d, 100.0, &dev).unwrap();
    let q = Tensor::randn(0f32, 1.0, (1, heads, tokens, d), &dev).unwrap();
    let attn = evrecon_model::layers::Attention::new(
        c,
        heads,
        true,
        true,
        true,
        evrecon_model::weights::Checkpoint::random(0.02).var_builder(DType::F32, &dev).pp("attn"),
    )
    .unwrap();
    let rows: Vec<(&str, usize, f64)> = vec![
        (
            "qkv split into q, k, v (permute + 3 copies; before the one pass below)",
            0,
            best_of(5, || {
                let t = qkv.reshape((1, tokens, 3, heads, d)).unwrap().permute((2, 0, 3, 1, 4)).unwrap();
                for i in 0..3 {
                    let _ = t.get(i).unwrap().contiguous().unwrap();
                }
            }),
        ),
        ("q / k LayerNorm over the head dim (before the one pass below)", 0, best_of(5, || drop(q_norm.forward(&q).unwrap()))),
        ("qkv split + q / k LayerNorms in one pass (what the forward runs)", 1, best_of(5, || drop(attn.split_heads(&qkv, heads).unwrap()))),
        ("2D RoPE on q / k", 2, best_of(5, || drop(rope.apply(&q).unwrap()))),
        ("attention output (B, H, N, D) -> (B, N, C)", 1, best_of(5, || drop(q.transpose(1, 2).unwrap().reshape((1, tokens, c)).unwrap()))),
        ("LayerNorm (norm1 / norm2)", 2, best_of(5, || drop(norm.forward(&x).unwrap()))),
        ("LayerScale + residual", 2, best_of(5, || drop((&x + x.broadcast_mul(&gamma).unwrap()).unwrap()))),
        ("fc1's bias, candle's broadcast_add (now added in the GELU's pass)", 0, best_of(5, || drop(hidden.broadcast_add(&bias4).unwrap()))),
        ("exact GELU on fc1's output, candle's gelu_erf (libm erff)", 0, best_of(5, || drop(hidden.gelu_erf().unwrap()))),
        (
            "exact GELU on fc1's output, in place (what the forward runs)",
            1,
            best_of(5, || {
                assert!(evrecon_model::layers::gelu_in_place(&hidden).unwrap());
            }),
        ),
    ];
    println!();
    println!("| one block's other passes, {tokens} tokens x {c} | ms each | times a block | ms a block |");
    println!("|---|---|---|---|");
    let mut total = 0.0;
    for (name, times, s) in rows {
        total += s * times as f64;
        println!("| {name} | {:.2} | {times} | {:.2} |", s * 1e3, s * 1e3 * times as f64);
    }
    println!("| all, one aggregator block (DINO's 24 have no RoPE and no q / k norm) | | | {:.1} |", total * 1e3);
    // The block whole, to compare with its parts: the four Linear layers and the attention in
    // the tables above plus the passes here.
    let spec = evrecon_model::layers::BlockSpec {
        dim: c,
        num_heads: heads,
        mlp_ratio: 4.0,
        qkv_bias: true,
        proj_bias: true,
        ffn_bias: true,
        qk_norm: true,
        eps: 1e-6,
    };
    let block = evrecon_model::layers::Block::new(spec, evrecon_model::weights::Checkpoint::random(0.02).var_builder(DType::F32, &dev)).unwrap();
    let block_s = best_of(3, || drop(block.forward(&x, Some(&rope)).unwrap()));
    println!("| one aggregator block's forward, whole (random weights, global attention over {tokens} tokens) | {:.1} | | |", block_s * 1e3);
}
