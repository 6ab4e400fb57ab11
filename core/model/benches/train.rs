//! Training speed of the shipped architecture (`evrecon-small`, 112 x 84 input): seconds per
//! optimizer step of teacher training (VGGT losses) and of distillation (CMFM + STFD + TCD +
//! camera, full fine-tuning), and the process's peak memory, on synthetic frames.
//!
//! The teacher's step also runs with the blocks' Linear products in bf16 (`--dtype bf16`:
//! AMX where the CPU has it, else the portable kernel).
//!
//! `cargo bench -p evrecon-model --bench train [-- FRAMES]` (default 8 frames per sequence).

use std::time::Instant;

use candle_core::{DType, Device};
use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_model::VggtConfig;
use evrecon_model::train::data::{SequenceBatch, TrainingFrame, TrainingRecording};
use evrecon_model::train::optim::{AdamW, AdamWConfig};
use evrecon_model::train::{self, DistillLossConfig, TeacherLossConfig, TrainableModel};
use nalgebra::{Isometry3, Translation3, UnitQuaternion};
use rand::{Rng, SeedableRng};

fn main() {
    let frames: usize = std::env::args().skip(1).find(|a| !a.starts_with("--")).and_then(|a| a.parse().ok()).unwrap_or(8);
    let (w, h) = (112usize, 84usize);
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(1);
    let camera = CameraModel { width: w as u32, height: h as u32, fx: 66.7, fy: 66.7, cx: 55.5, cy: 41.5, distortion: Distortion::None };
    let rec = TrainingRecording {
        dir: "synthetic".into(),
        camera,
        frames: (0..frames)
            .map(|i| TrainingFrame {
                rgb: (0..3 * w * h).map(|_| rng.random_range(0.0..1.0)).collect(),
                events: (0..3 * w * h).map(|_| rng.random_range(0.0..1.0)).collect(),
                depth: (0..w * h).map(|_| rng.random_range(2.0..30.0)).collect(),
                cam_from_world: Isometry3::from_parts(Translation3::new(0.0, 0.0, -0.3 * i as f64), UnitQuaternion::identity()),
            })
            .collect(),
    };
    let batch = SequenceBatch::new(&rec, 0, frames, DType::F32, &Device::Cpu).expect("batch");
    let cfg = VggtConfig::small();
    println!("rayon threads: {}", rayon::current_num_threads());
    println!("| task | frames | input | parameters | s / step | peak RSS MB |");
    println!("|---|---|---|---|---|---|");
    let steps = 5;
    let teacher = TrainableModel::init(&cfg, 1, DType::F32, &Device::Cpu).expect("init");
    let params: usize = teacher.named_vars().iter().map(|(_, v)| v.elem_count()).sum();
    let mut opt = AdamW::new(teacher.named_vars(), AdamWConfig::default()).expect("optimizer");
    let loss = TeacherLossConfig::default();
    let time = |f: &mut dyn FnMut()| {
        f(); // warm-up
        let t = Instant::now();
        for _ in 0..steps {
            f();
        }
        t.elapsed().as_secs_f64() / steps as f64
    };
    let s = time(&mut || {
        let l = train::teacher_loss(&teacher.model, &batch, &loss).expect("loss");
        opt.step(&l.total.backward().expect("backward")).expect("step");
    });
    println!("| teacher (VGGT losses) | {frames} | {w}x{h} | {params} | {s:.2} | {:.0} |", evrecon_tests::peak_rss_mib());
    // The same step with the blocks' Linear products in bf16, forward and backward.
    let mut teacher = teacher;
    teacher.model.set_training_precision(evrecon_model::Precision::Bf16);
    let s = time(&mut || {
        let l = train::teacher_loss(&teacher.model, &batch, &loss).expect("loss");
        opt.step(&l.total.backward().expect("backward")).expect("step");
    });
    let kernel = evrecon_model::bf16::Kernel::best();
    println!("| teacher, bf16 Linear products ({kernel:?} kernel) | {frames} | {w}x{h} | {params} | {s:.2} | {:.0} |", evrecon_tests::peak_rss_mib());
    teacher.model.set_training_precision(evrecon_model::Precision::F32);
    let frozen = evrecon_model::Vggt::from_var_builder(
        &cfg,
        candle_nn::VarBuilder::from_tensors(teacher.weights(DType::F32).expect("weights"), DType::F32, &Device::Cpu),
        &Device::Cpu,
    )
    .expect("teacher");
    let student = TrainableModel::from_weights(&cfg, &teacher.weights(DType::F32).expect("weights"), 0, DType::F32, &Device::Cpu).expect("student");
    let mut opt = AdamW::new(student.named_vars(), AdamWConfig::default()).expect("optimizer");
    let dl = DistillLossConfig { camera: 1.0, ..Default::default() };
    let mixed = train::mixed_frames(frames, dl.mix_rate, &mut train::rng_for(0, 0, 2));
    let s = time(&mut || {
        let l = train::distill_loss(&student.model, &frozen, &batch, &dl, &mixed).expect("loss");
        opt.step(&l.total.backward().expect("backward")).expect("step");
    });
    println!("| distill (full, CMFM+STFD+TCD+camera) | {frames} | {w}x{h} | {params} | {s:.2} | {:.0} |", evrecon_tests::peak_rss_mib());
}
