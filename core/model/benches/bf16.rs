//! The bf16 kernels against f32 on the shapes of VGGT-1B at 2 x 518 x 518 (2,748 tokens of
//! width 1,024): the four Linear layers of a block (f32 also through a system BLAS with
//! `EVRECON_BLAS=auto` or a library's path), and one global attention (16 heads) in f32
//! (candle's ops in query tiles, and the flash kernel) and, with AMX, bf16; then the same
//! attention forward and backward as a training step runs it (candle's autograd through the
//! composed ops, and the flash kernel's own backward pass).
//!
//! `cargo bench -p evrecon-model --bench bf16 [-- linear]` (`linear`: the Linear table only).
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
