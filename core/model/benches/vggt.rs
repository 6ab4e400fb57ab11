//! Forward-pass speed of the network on this CPU: the tiny parity config, then VGGT-1B with
//! random weights at 2 and 4 frames of 518 x 518, 8 frames of 252 x 504 and the
//! reconstruction's 24-frame chunk of 252 x 504 (15,672 tokens per global attention).
//!
//! `cargo bench -p evrecon-model --bench vggt [-- CASES] [f32|bf16]` with CASES among `tiny
//! dpt 2x518 4x518 8x252x504 24x252x504` (default: all), each VGGT-1B case in f32 and, where the
//! CPU has AMX, bf16 (default: both). Threads: rayon's default (set RAYON_NUM_THREADS).
//! GFLOP/s counts the aggregator's matmuls (linear layers and attention); peak RSS is the
//! process's VmHWM after each case, cases run in increasing size.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::time::Instant;

use candle_core::{Device, Tensor};
use evrecon_model::{Checkpoint, Precision, Vggt, VggtConfig};

/// Matmul FLOPs of the DINO + aggregator transformer blocks for S frames of h x w patches.
fn aggregator_flops(cfg: &VggtConfig, s: usize, h: usize, w: usize) -> f64 {
    let c = cfg.embed_dim as f64;
    let p = (h * w) as f64;
    let tokens = |n: f64| 2.0 * n * 12.0 * c * c; // qkv 3C^2 + proj C^2 + MLP 8C^2
    let attn = |n: f64, l: f64| 4.0 * n * l * c; // q k^T and p v
    let dino_len = 1.0 + cfg.dino.num_register_tokens as f64 + p;
    let frame_len = 1.0 + cfg.aggregator.num_register_tokens as f64 + p;
    let sf = s as f64;
    let dino = cfg.dino.depth as f64 * (tokens(sf * dino_len) + attn(sf * dino_len, dino_len));
    let frame = cfg.aggregator.depth as f64 * (tokens(sf * frame_len) + attn(sf * frame_len, frame_len));
    let global = cfg.aggregator.depth as f64 * (tokens(sf * frame_len) + attn(sf * frame_len, sf * frame_len));
    dino + frame + global
}

/// (total, aggregator, camera head, depth + point heads) seconds.
fn run_case(model: &Vggt, s: usize, h: usize, w: usize) -> (f64, f64, f64, f64) {
    let images = Tensor::rand(0f32, 1f32, (s, 3, h, w), &Device::Cpu).unwrap();
    let start = Instant::now();
    let p = model.forward(&images, false).unwrap();
    let total = start.elapsed().as_secs_f64();
    assert_eq!(p.depth.dims(), &[1, s, h, w, 1]);
    let t = p.timings;
    (total, t.aggregator_s, t.camera_head_s, t.depth_head_s + t.point_head_s)
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).filter(|a| !a.starts_with("--")).collect();
    let cases_named = args.iter().any(|a| a != "f32" && a != "bf16");
    let want = |name: &str| !cases_named || args.iter().any(|a| a == name);
    println!("rayon threads: {}", rayon::current_num_threads());
    println!("| config | frames | size | total s | aggregator s | camera head s | depth + point heads s | aggregator GFLOP/s | peak RSS GiB |");
    println!("|---|---|---|---|---|---|---|---|---|");
    if want("tiny") {
        let fixture = evrecon_tests::shared_dir().join("fixtures/vggt-tiny-a");
        if let Ok(model) = Vggt::load_dir(&fixture, &Device::Cpu) {
            let _ = run_case(&model, 3, 70, 126);
            let mut best = f64::INFINITY;
            for _ in 0..10 {
                best = best.min(run_case(&model, 3, 70, 126).0);
            }
            println!("| vggt-tiny-a | 3 | 126x70 | {best:.4} | - | - | - | - | {:.2} |", evrecon_tests::peak_rss_mib() / 1024.0);
        } else {
            println!("| vggt-tiny-a | - | - | fixture missing | | | | | |");
        }
    }
    if want("dpt") {
        // One DPT head of VGGT-1B on 2 frames of 518 x 518 (fake aggregator tokens).
        let cfg = VggtConfig::vggt_1b();
        let ck = Checkpoint::random(0.02);
        let head = evrecon_model::dpt::DptHead::new(&cfg.depth_head, 2048, 14, ck.var_builder(candle_core::DType::F32, &Device::Cpu).pp("depth_head")).unwrap();
        let tokens = Tensor::randn(0f32, 1.0, (1, 2, 1374, 2048), &Device::Cpu).unwrap();
        let layers: Vec<Option<Tensor>> = (0..24).map(|_| Some(tokens.clone())).collect();
        let t = Instant::now();
        let o = head.forward(&layers, 5, 518, 518, 0, 2).unwrap();
        assert_eq!(o.conf.dims(), &[2, 518, 518]);
        println!(
            "| VGGT-1B depth head only | 2 | 518x518 | {:.1} | - | - | - | - | {:.2} |",
            t.elapsed().as_secs_f64(),
            evrecon_tests::peak_rss_mib() / 1024.0
        );
    }
    let cases = [("2x518", 2, 518, 518), ("4x518", 4, 518, 518), ("8x252x504", 8, 252, 504), ("24x252x504", 24, 252, 504)];
    if cases.iter().any(|c| want(c.0)) {
        let cfg = VggtConfig::vggt_1b();
        let t = Instant::now();
        let mut model = Vggt::new(cfg.clone(), &Checkpoint::random(0.02), &Device::Cpu).unwrap();
        eprintln!("built VGGT-1B with random weights in {:.1} s", t.elapsed().as_secs_f64());
        // Both precisions where the CPU has AMX (pass `f32` or `bf16` to run one).
        let pick = |p: &str| !args.iter().any(|a| a == "f32" || a == "bf16") || args.iter().any(|a| a == p);
        let mut precisions = Vec::new();
        if pick("f32") {
            precisions.push(Precision::F32);
        }
        if pick("bf16") && evrecon_model::bf16::amx_available() {
            precisions.push(Precision::Bf16);
        }
        for (name, s, h, w) in cases {
            if !want(name) {
                continue;
            }
            for &precision in &precisions {
                model.set_precision(precision).unwrap();
                let (total, agg, cam, heads) = run_case(&model, s, h, w);
                let gflops = aggregator_flops(&cfg, s, h / 14, w / 14) / agg / 1e9;
                println!(
                    "| VGGT-1B {precision:?} | {s} | {w}x{h} | {total:.1} | {agg:.1} | {cam:.2} | {heads:.1} | {gflops:.0} | {:.2} |",
                    evrecon_tests::peak_rss_mib() / 1024.0
                );
            }
        }
    }
}
