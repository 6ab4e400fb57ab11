//! `--dtype bf16` against f32 on the shipped small model (its trained weights, 8 frames of
//! 112 x 84): the relative L2 error of depth, world points and pose encoding stays within
//! PyTorch's own bf16-autocast error on VGGT-1B (depth 0.0072, world points 0.022, pose
//! encoding 0.0116, `issue 18`), with AMX (Linear layers and flash attention) where the CPU
//! has it and the portable kernel (Linear layers only) everywhere.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::Path;

use candle_core::{Device, Tensor};
use evrecon_model::{Precision, Vggt};

fn relative_l2(a: &Tensor, b: &Tensor) -> f64 {
    let diff = (a - b).unwrap().sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
    let norm = b.sqr().unwrap().sum_all().unwrap().to_scalar::<f32>().unwrap() as f64;
    (diff / norm).sqrt()
}

/// Smooth stripes plus a hash: structured enough for the heads to produce real output.
fn images(frames: usize, h: usize, w: usize) -> Tensor {
    let mut data = Vec::with_capacity(frames * 3 * h * w);
    for f in 0..frames {
        for c in 0..3 {
            for y in 0..h {
                for x in 0..w {
                    let hash = ((f * 7919 + c * 104729 + y * 1299709 + x * 15485863) % 1000) as f32 / 1000.0;
                    let wave = (0.5 + 0.5 * ((x as f32 + 3.0 * f as f32) * 0.3 + y as f32 * 0.1 * (c + 1) as f32).sin()) * 0.8;
                    data.push((wave + 0.2 * hash).min(1.0));
                }
            }
        }
    }
    Tensor::from_vec(data, (frames, 3, h, w), &Device::Cpu).unwrap()
}

#[test]
fn bf16_is_as_close_to_f32_as_pytorch_autocast_is() {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../samples/models/eventvggt-small");
    let mut model = Vggt::load_dir(&dir, &Device::Cpu).expect("the shipped model loads");
    let input = images(8, 84, 112);
    let exact = model.forward(&input, false).unwrap();
    model.set_precision(Precision::Bf16).unwrap();
    let low = model.forward(&input, false).unwrap();
    let depth = relative_l2(&low.depth, &exact.depth);
    let points = relative_l2(&low.world_points, &exact.world_points);
    let pose = relative_l2(low.pose_enc(), exact.pose_enc());
    let kernel = if evrecon_model::bf16::amx_available() { "AMX" } else { "portable" };
    eprintln!("bf16 ({kernel}) vs f32: depth {depth:.5}, world points {points:.5}, pose encoding {pose:.5}");
    assert!(depth > 0.0, "bf16 changed nothing: the bf16 path did not run");
    assert!(depth <= 0.0072, "depth relative L2 {depth}");
    assert!(points <= 0.022, "world points relative L2 {points}");
    assert!(pose <= 0.0116, "pose encoding relative L2 {pose}");
    // And back: f32 arithmetic on the bf16-rounded weights the model kept, which is not the
    // bf16 path (its activations are not rounded) and is as close to the exact weights.
    model.set_precision(Precision::F32).unwrap();
    let again = model.forward(&input, false).unwrap();
    let back = relative_l2(&again.depth, &exact.depth);
    assert!(back > 0.0 && back <= 0.0072, "f32 on bf16-rounded weights: depth relative L2 {back}");
    assert_ne!(relative_l2(&again.depth, &low.depth), 0.0, "back in f32, the bf16 kernels no longer run");
}
