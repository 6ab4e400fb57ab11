//! `evrecon train-teacher` and `evrecon distill` end to end on the shipped samples with a tiny
//! network: outputs, finite falling losses, resumed runs identical to uninterrupted ones,
//! LoRA adapter + merged model loadable, bad input refused.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};
use std::process::Command;

use evrecon_model::VggtConfig;

fn samples() -> PathBuf {
    evrecon_tests::samples_dir()
}

fn evrecon(args: &[&str]) -> std::process::Output {
    Command::new(env!("CARGO_BIN_EXE_evrecon")).args(args).output().unwrap()
}

fn ok(out: std::process::Output) -> std::process::Output {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    out
}

fn tiny_config(dir: &Path) -> PathBuf {
    let path = dir.join("tiny.json");
    std::fs::write(&path, serde_json::to_string(&VggtConfig::tiny()).unwrap()).unwrap();
    path
}

fn s(p: &Path) -> &str {
    p.to_str().unwrap()
}

fn losses(run: &Path) -> Vec<Vec<f64>> {
    let text = std::fs::read_to_string(run.join("losses.csv")).unwrap();
    text.lines().skip(1).map(|l| l.split(',').map(|v| v.parse::<f64>().unwrap()).collect()).collect()
}

/// A finished train-teacher run's files, its 12 finite, falling losses (returned), and its
/// held-out report with baselines.
fn assert_teacher_outputs(teacher: &Path) -> Vec<Vec<f64>> {
    for f in [
        "model/config.json",
        "model/weights.safetensors",
        "losses.csv",
        "losses.png",
        "train.json",
        "checkpoint/checkpoint.safetensors",
        "checkpoint/checkpoint.json",
    ] {
        assert!(teacher.join(f).is_file(), "teacher run lacks {f}");
    }
    let rows = losses(teacher);
    assert_eq!(rows.len(), 12);
    assert!(rows.iter().all(|r| r.iter().all(|v| v.is_finite())), "non-finite loss: {rows:?}");
    let first3: f64 = rows[..3].iter().map(|r| r[2]).sum();
    let last3: f64 = rows[9..].iter().map(|r| r[2]).sum();
    assert!(last3 < first3, "the teacher's loss did not fall: {first3} -> {last3}");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(teacher.join("train.json")).unwrap()).unwrap();
    let d1 = summary["eval"]["teacher_rgb"]["delta1"].as_f64().unwrap();
    assert!((0.0..=1.0).contains(&d1), "delta1 {d1}");
    assert!(summary["eval"]["baselines"]["zero_input"]["delta1"].is_number(), "{}", summary["eval"]);
    assert!(teacher.join("model/depth_prior.npy").is_file(), "the teacher's model directory lacks depth_prior.npy");
    assert!(std::fs::read(teacher.join("losses.png")).unwrap().starts_with(b"\x89PNG"));
    rows
}

/// The run in `f32_run` again with the blocks' Linear products in bf16: it trains (its total
/// loss stays within 5 % of f32's over the 12 steps) and says it ran in bf16.
fn assert_bf16_run_tracks(cfg: &Path, street: &Path, f32_run: &Path, tmp: &Path, common: &[&str]) {
    let bf16 = tmp.join("bf16");
    let mut a = vec!["train-teacher", "--model-config", s(cfg), "--data", s(street), "--out", s(&bf16), "--steps", "12", "--dtype", "bf16"];
    a.extend(common);
    ok(evrecon(&a));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(bf16.join("train.json")).unwrap()).unwrap();
    assert_eq!(summary["precision"], "bf16");
    let (f32_rows, bf16_rows) = (losses(f32_run), losses(&bf16));
    assert_eq!(f32_rows.len(), bf16_rows.len());
    for (a, b) in bf16_rows.iter().zip(&f32_rows) {
        // step, lr, total, ...
        assert!((a[2] - b[2]).abs() <= 0.05 * b[2].abs(), "step {}: bf16 loss {} against f32's {}", b[0], a[2], b[2]);
    }
    assert_ne!(bf16_rows, f32_rows, "the bf16 run gave f32's losses bit for bit");
}

#[test]
fn teacher_then_student_train_resume_and_load() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tiny_config(tmp.path());
    let street = samples().join("street");
    let orbit = samples().join("orbit");
    let teacher = tmp.path().join("teacher");
    let common = ["--frames", "4", "--stride", "2", "--lr", "3e-3", "--warmup", "2", "--checkpoint-every", "3", "--threads", "2", "-q"];
    let mut args = vec!["train-teacher", "--model-config", s(&cfg), "--data", s(&street), "--eval", s(&orbit), "--out", s(&teacher), "--steps", "12"];
    args.extend(common);
    ok(evrecon(&args));
    let rows = assert_teacher_outputs(&teacher);

    // A run stopped after 7 steps and resumed ends with the same bytes as the uninterrupted one.
    let split = tmp.path().join("split");
    let mut a = vec!["train-teacher", "--model-config", s(&cfg), "--data", s(&street), "--out", s(&split), "--steps", "12", "--stop-after", "7"];
    a.extend(common);
    ok(evrecon(&a));
    assert!(!split.join("model").exists(), "a stopped run writes no final model");
    let mut again = vec!["train-teacher", "--model-config", s(&cfg), "--data", s(&street), "--out", s(&split)];
    let refused = evrecon(&again);
    assert_eq!(refused.status.code(), Some(2), "an existing run without --resume is refused");
    again.extend(["--steps", "12", "--resume"]);
    again.extend(common);
    ok(evrecon(&again));
    assert_eq!(
        std::fs::read(teacher.join("model/weights.safetensors")).unwrap(),
        std::fs::read(split.join("model/weights.safetensors")).unwrap(),
        "resumed training differs from uninterrupted training"
    );
    assert_eq!(losses(&split), rows);

    assert_bf16_run_tracks(&cfg, &street, &split, tmp.path(), &common);

    // Distillation with LoRA, merged model written, loadable by the model loader.
    let student = tmp.path().join("student");
    let teacher_model = teacher.join("model");
    let mut d = vec![
        "distill",
        "--teacher",
        s(&teacher_model),
        "--data",
        s(&street),
        "--eval",
        s(&orbit),
        "--out",
        s(&student),
        "--steps",
        "6",
        "--rank",
        "4",
        "--alpha",
        "8",
        "--merged",
        "--camera",
        "1",
    ];
    d.extend(common);
    ok(evrecon(&d));
    for f in ["adapter/adapter_model.safetensors", "adapter/adapter_config.json", "merged/config.json", "merged/weights.safetensors", "train.json"] {
        assert!(student.join(f).is_file(), "student run lacks {f}");
    }
    let header = std::fs::read_to_string(student.join("losses.csv")).unwrap().lines().next().unwrap().to_string();
    assert_eq!(header, "step,lr,total,cmfm,tcd,stfd,camera,grad_norm");
    let merged = student.join("merged");
    ok(evrecon(&["model", "info", "--model", s(&merged)]));
    ok(evrecon(&["model", "info", "--model", s(&teacher_model), "--lora", s(&student.join("adapter/adapter_model.safetensors"))]));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(student.join("train.json")).unwrap()).unwrap();
    for k in ["student_events", "teacher_rgb", "teacher_events"] {
        assert!(summary["eval"][k]["abs_30"].as_f64().unwrap().is_finite(), "{k} has no 30 m error");
    }
    // The five baselines beside the student, on the same held-out sequences.
    let b = &summary["eval"]["baselines"];
    for k in ["zero_input", "shuffled_input"] {
        assert_eq!(b[k]["sequences"], summary["eval"]["student_events"]["sequences"], "{k}: {b}");
        assert!(b[k]["absrel"].as_f64().unwrap().is_finite(), "{k}: {b}");
    }
    assert!(b["trivial"]["depth_prior"]["absrel"].as_f64().unwrap() > 0.0, "{b}");
    assert!(b["trivial"]["static_cameras_ate"].as_f64().unwrap() > 0.0, "{b}");
    assert!(b["trivial"]["constant_velocity_ate"].as_f64().unwrap().is_finite(), "{b}");
    // The training set's prior travels with the model, for `eval --baselines`.
    assert!(merged.join("depth_prior.npy").is_file(), "merged/ lacks depth_prior.npy");

    // Full fine-tuning with f16 weights, supervised on the ground truth as well.
    let full = tmp.path().join("full");
    // With a frame-time embedding for the 4-frame sequences: reconstruct then refuses longer chunks.
    // And the camera-geometry terms with the translation magnitude, each logged.
    let mut f: Vec<&str> =
        "distill --steps 3 --full --half --supervised 1 --frame-time-embed 4 --geometry-weight 1 --translation-magnitude 1".split(' ').collect();
    f.extend(["--teacher", s(&teacher_model), "--data", s(&street), "--out", s(&full)]);
    f.extend(common);
    ok(evrecon(&f));
    let bytes = std::fs::read(full.join("model/weights.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    assert!(st.tensors().iter().all(|(_, t)| t.dtype() == safetensors::Dtype::F16));
    ok(evrecon(&["model", "info", "--model", s(&full.join("model"))]));
    let header = std::fs::read_to_string(full.join("losses.csv")).unwrap().lines().next().unwrap().to_string();
    assert_eq!(
        header, "step,lr,total,cmfm,tcd,stfd,sup_camera,sup_depth,sup_points,geo_points,rel_rotation,rel_translation,rel_magnitude,grad_norm",
        "the supervised terms are logged"
    );
    assert!(losses(&full).iter().all(|r| r.iter().all(|v| v.is_finite())));
    assert!(st.names().contains(&"aggregator.frame_time_embed"), "the embedding is not in the weights");
    let r =
        evrecon(&["reconstruct", s(&street), "--model", s(&full.join("model")), "--out", s(&tmp.path().join("rec")), "--chunk", "6", "--overlap", "2", "-q"]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--chunk 4 or fewer"), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(!tmp.path().join("rec").exists(), "a refused reconstruction left its output folder");
}

#[test]
fn training_refuses_bad_input() {
    let tmp = tempfile::tempdir().unwrap();
    let out = tmp.path().join("run");
    // Not a simulator folder.
    let r = evrecon(&["train-teacher", "--data", s(tmp.path()), "--out", s(&out), "--steps", "1", "-q"]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("simulator folder"), "{}", String::from_utf8_lossy(&r.stderr));
    // Sequences longer than the recordings.
    let r = evrecon(&["train-teacher", "--data", s(&samples().join("street")), "--out", s(&out), "--steps", "1", "--frames", "50", "-q"]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("50 frames"), "{}", String::from_utf8_lossy(&r.stderr));
    // The translation magnitude is one of the camera-geometry terms: refused without them.
    let r = evrecon(&[
        "distill",
        "--teacher",
        s(&samples().join("models/eventvggt-small")),
        "--data",
        s(&samples().join("street")),
        "--out",
        s(&out),
        "--supervised",
        "1",
        "--translation-magnitude",
        "1",
        "-q",
    ]);
    assert_eq!(r.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&r.stderr).contains("--translation-magnitude"), "{}", String::from_utf8_lossy(&r.stderr));
    assert!(!out.join("checkpoint").exists(), "a refused run wrote a checkpoint");
    // A teacher directory without weights.
    let r = evrecon(&["distill", "--teacher", s(tmp.path()), "--data", s(&samples().join("street")), "--out", s(&out), "-q"]);
    assert_eq!(r.status.code(), Some(2));
}
