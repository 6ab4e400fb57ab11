//! `evrecon reconstruct` and `evrecon eval` end to end on the shipped samples.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_evrecon"))
}

fn samples() -> PathBuf {
    evrecon_tests::samples_dir()
}

fn shared() -> PathBuf {
    evrecon_tests::shared_root("fixtures/vggt-tiny-a")
}

fn run(args: &[&str], extra: &[&Path]) -> std::process::Output {
    let mut c = bin();
    c.args(args);
    for p in extra {
        c.arg(p);
    }
    c.output().unwrap()
}

fn json_of(out: &std::process::Output) -> serde_json::Value {
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    serde_json::from_slice(&out.stdout).unwrap_or_else(|e| panic!("not JSON ({e}): {}", String::from_utf8_lossy(&out.stdout)))
}

#[test]
fn ground_truth_geometry_reconstructs_the_scene_and_evaluates_perfectly() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("street");
    let out = run(&["reconstruct", "-q", "--geometry", "gt", "--json"], &[&samples().join("street"), Path::new("--out"), &out_dir]);
    let summary = json_of(&out);
    assert_eq!(summary["frames"], 13);
    for f in [
        "scene.ply",
        "scene.glb",
        "mesh.ply",
        "scene.rrd",
        "predictions.safetensors",
        "poses.txt",
        "report.json",
        "colmap/cameras.txt",
        "colmap/images.txt",
        "colmap/points3D.txt",
        "colmap/images/000000.png",
    ] {
        assert!(out_dir.join(f).is_file(), "{f} missing");
    }
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    for k in ["settings", "timings_s", "fusion", "alignment", "warnings", "geometry_source", "mesh", "outputs"] {
        assert!(report.get(k).is_some(), "report.json lacks {k}");
    }
    assert!(report["geometry_source"].as_str().unwrap().contains("ground truth"));
    // The GT poses written back are the simulator's.
    assert_eq!(std::fs::read_to_string(out_dir.join("poses.txt")).unwrap().lines().count(), 14);
    let eval = json_of(&run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &samples().join("street")]));
    assert_eq!(eval["frames_matched"], 13);
    assert!(eval["geometry"]["fscore"].as_f64().unwrap() >= 0.98, "{eval}");
    assert!(eval["depth"]["abs_30"].as_f64().unwrap() < 1e-6, "{eval}");
    assert!(eval["trajectory"]["ate"].as_f64().unwrap() < 1e-9, "{eval}");
    for k in ["abs_10", "abs_20", "abs_30", "delta1", "delta2", "delta3", "absrel", "rmse"] {
        assert!(eval["depth"].get(k).is_some(), "depth.{k}");
    }
    for k in ["accuracy", "completeness", "chamfer", "precision", "recall", "fscore", "tau"] {
        assert!(eval["geometry"].get(k).is_some(), "geometry.{k}");
    }
}

#[test]
fn same_input_gives_the_same_bytes() {
    let tmp = tempfile::tempdir().unwrap();
    let (a, b) = (tmp.path().join("a"), tmp.path().join("b"));
    for d in [&a, &b] {
        let out = run(&["reconstruct", "-q", "--geometry", "gt", "--threads", "2"], &[&samples().join("orbit"), Path::new("--out"), d]);
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    }
    for f in ["scene.ply", "scene.glb", "mesh.ply", "predictions.safetensors", "poses.txt", "colmap/points3D.txt", "colmap/images.txt"] {
        assert!(std::fs::read(a.join(f)).unwrap() == std::fs::read(b.join(f)).unwrap(), "{f} differs between two runs");
    }
}

#[test]
fn without_a_model_it_says_how_to_get_one_and_writes_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("x");
    // No shipped model to fall back on (EVRECON_MODEL points nowhere).
    let out = bin()
        .env("EVRECON_MODEL", tmp.path().join("none"))
        .args(["reconstruct"])
        .arg(samples().join("street/events.raw"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("--model") && err.contains("--weights") && err.contains("--geometry gt"), "{err}");
    assert!(!out_dir.exists());
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0, "nothing left behind");
    // --geometry gt on a plain recording, an existing folder, bad settings: exit 2 as well.
    let out = run(&["reconstruct", "--geometry", "gt"], &[&samples().join("street/events.raw"), Path::new("--out"), &out_dir]);
    assert_eq!(out.status.code(), Some(2), "{}", String::from_utf8_lossy(&out.stderr));
    std::fs::create_dir(&out_dir).unwrap();
    let out = run(&["reconstruct", "--geometry", "gt"], &[&samples().join("street"), Path::new("--out"), &out_dir]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--force"));
    let out =
        run(&["reconstruct", "--geometry", "gt", "--force", "--chunk", "4", "--overlap", "4"], &[&samples().join("street"), Path::new("--out"), &out_dir]);
    assert_eq!(out.status.code(), Some(2));
}

#[test]
fn settings_file_is_read_and_flags_win() {
    let tmp = tempfile::tempdir().unwrap();
    let cfg = tmp.path().join("run.toml");
    std::fs::write(&cfg, "geometry = \"gt\"\nvoxel = 0.5\nmesh = false\n[tsdf]\ntrunc_voxels = 4.0\n[align]\nhuber_relative = 0.2\n").unwrap();
    let out_dir = tmp.path().join("o");
    let out = run(&["reconstruct", "-q", "--voxel", "0.25", "--config"], &[&cfg, &samples().join("orbit"), Path::new("--out"), &out_dir]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["settings"]["voxel"], 0.25, "the flag wins over the file");
    assert_eq!(report["fusion"]["voxel"], 0.25);
    assert_eq!(report["settings"]["mesh"], false, "the file's setting is used");
    assert_eq!(report["settings"]["tsdf"]["trunc_voxels"], 4.0, "a partial table keeps the other defaults");
    assert_eq!(report["settings"]["tsdf"]["allocation_stride"], 4);
    assert_eq!(report["settings"]["align"]["huber_relative"], 0.2);
    assert!(!out_dir.join("mesh.ply").exists());
    // --scale multiplies the geometry (a known metric scale) and the report says so.
    let scaled = tmp.path().join("scaled");
    let out = run(
        &["reconstruct", "-q", "--geometry", "gt", "--no-mesh", "--no-rrd", "--scale", "2", "--voxel", "0.5"],
        &[&samples().join("orbit"), Path::new("--out"), &scaled],
    );
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let r2: serde_json::Value = serde_json::from_slice(&std::fs::read(scaled.join("report.json")).unwrap()).unwrap();
    assert!(r2["scale"].as_str().unwrap().contains("--scale 2"), "{}", r2["scale"]);
    let (e1, e2) = (report["fusion"]["scene_extent"].as_f64().unwrap(), r2["fusion"]["scene_extent"].as_f64().unwrap());
    assert!((e2 / e1 - 2.0).abs() < 1e-3, "extent {e1} -> {e2}");
    std::fs::write(&cfg, "voxle = 1\n").unwrap();
    let out = run(&["reconstruct", "--geometry", "gt", "--config"], &[&cfg, &samples().join("orbit"), Path::new("--out"), &tmp.path().join("p")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("voxle"), "{}", String::from_utf8_lossy(&out.stderr));
}

#[test]
fn the_network_path_runs_chunks_and_reports_every_link() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("net");
    let model = shared().join("fixtures/vggt-tiny-a");
    let out =
        run(&["reconstruct", "-q", "--json", "--chunk", "8", "--overlap", "3", "--model"], &[&model, &samples().join("street"), Path::new("--out"), &out_dir]);
    let summary = json_of(&out);
    assert_eq!(summary["frames"], 25, "1.25 s in 50 ms windows");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    // 25 frames, chunks of 8 overlapping by 3: starts 0, 5, 10, 15, 20 -> 5 chunks, 4 links.
    assert_eq!(report["chunks"], 5);
    assert_eq!(report["alignment"].as_array().unwrap().len(), 4);
    assert_eq!(report["network_input"], serde_json::json!([126, 98]));
    assert!(report["events"].as_u64().unwrap() > 10_000);
    // Random weights give inconsistent chunks: the links must be flagged, not silently chained.
    assert!(report["warnings"].as_array().unwrap().iter().any(|w| w.as_str().unwrap().contains("chunk link")), "{}", report["warnings"]);
    // Every output exists, the report agrees with the files, and the GLB validates.
    for f in report["outputs"].as_array().unwrap() {
        let f = f.as_str().unwrap();
        assert!(out_dir.join(f).exists(), "report lists {f} but it is missing");
    }
    for f in ["scene.ply", "scene.glb", "mesh.ply", "scene.rrd", "predictions.safetensors", "poses.txt", "colmap/points3D.txt", "preview.png"] {
        assert!(out_dir.join(f).is_file(), "{f} missing");
    }
    assert_eq!(std::fs::read_to_string(out_dir.join("poses.txt")).unwrap().lines().count(), 1 + 25);
    assert_eq!(std::fs::read_dir(out_dir.join("colmap/images")).unwrap().count(), 25);
    let links = report["alignment"].as_array().unwrap();
    for (k, l) in links.iter().enumerate() {
        assert_eq!(l["from_chunk"], k);
        assert_eq!(l["to_chunk"], k + 1);
        assert_eq!(l["shared_frames"], 3);
    }
    let validator = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../target/validators/node/validate.js");
    assert!(validator.is_file(), "glTF validator missing: run scripts/install-validators");
    let v = Command::new("node").arg(&validator).arg(out_dir.join("scene.glb")).output().unwrap();
    let text = String::from_utf8_lossy(&v.stdout);
    assert!(text.starts_with("errors=0 warnings=0"), "glTF-Validator on the reconstruct output: {text}");
    let eval = json_of(&run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &samples().join("street")]));
    // The point-head branch runs the same pipeline.
    let ph = tmp.path().join("ph");
    let out = run(
        &["reconstruct", "-q", "--json", "--no-mesh", "--no-rrd", "--points", "point-head", "--chunk", "8", "--overlap", "3", "--model"],
        &[&model, &samples().join("street"), Path::new("--out"), &ph],
    );
    assert_eq!(json_of(&out)["frames"], 25);
    let r: serde_json::Value = serde_json::from_slice(&std::fs::read(ph.join("report.json")).unwrap()).unwrap();
    assert_eq!(r["settings"]["points"], "point-head");
    let out = run(&["reconstruct", "--points", "pointmap", "--model"], &[&model, &samples().join("street"), Path::new("--out"), &tmp.path().join("bad")]);
    assert_eq!(out.status.code(), Some(2));
    // Windows end at 50, 100, ... 1250 ms; GT frames are at 0, 100, ... 1200 ms.
    assert_eq!(eval["frames_matched"], 12, "GT frames at 10 Hz match every other 50 ms window");
}

#[test]
fn batch_reports_each_recording_and_a_failure_does_not_stop_the_others() {
    let tmp = tempfile::tempdir().unwrap();
    let inputs = tmp.path().join("in");
    std::fs::create_dir(&inputs).unwrap();
    // A simulator folder (works with --geometry gt) and a plain recording (cannot: no GT).
    let sim = inputs.join("orbit");
    std::fs::create_dir(&sim).unwrap();
    copy_dir(&samples().join("orbit"), &sim);
    std::fs::copy(samples().join("street/events.raw"), inputs.join("a_plain.raw")).unwrap();
    // A file of garbage named like a recording is listed with its error, not passed over.
    std::fs::write(inputs.join("bad.raw"), b"\x00\x01garbage, not events").unwrap();
    std::fs::write(inputs.join("notes.md"), b"not a recording").unwrap();
    let out_dir = tmp.path().join("out");
    let out =
        run(&["batch", "-q"], &[&inputs, Path::new("--out"), &out_dir, Path::new("--"), Path::new("--geometry"), Path::new("gt"), Path::new("--no-mesh")]);
    assert_eq!(out.status.code(), Some(1), "failures -> exit 1: {}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    let rows = summary["recordings"].as_array().unwrap();
    assert_eq!(rows.iter().map(|r| r["recording"].as_str().unwrap()).collect::<Vec<_>>(), ["a_plain", "bad", "orbit"]);
    assert_eq!(rows[0]["status"], "failed");
    assert!(rows[0]["error"].as_str().unwrap().contains("simulator folder"), "{}", rows[0]);
    assert_eq!(rows[1]["status"], "failed");
    assert!(rows[1]["error"].as_str().unwrap().contains("bad.raw"), "{}", rows[1]);
    assert_eq!(summary["failed"], 2);
    assert_eq!(rows[2]["status"], "ok");
    assert!(out_dir.join("orbit/report.json").is_file());
    assert!(std::fs::read_to_string(out_dir.join("summary.md")).unwrap().contains("| orbit | ok |"));
    let out = run(&["batch", "-q", "--resume"], &[&inputs, Path::new("--out"), &out_dir, Path::new("--"), Path::new("--geometry"), Path::new("gt")]);
    assert_eq!(out.status.code(), Some(1));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["recordings"][2]["status"], "skipped (done)");
}

/// A recording whose `reconstruct` is killed (SIGKILL, as the OOM killer does) is reported
/// failed with the signal, the others go on, and `batch --resume` redoes only that one,
/// removing the staging folder the killed run left.
#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn batch_resume_after_a_killed_child_redoes_only_that_recording() {
    let tmp = tempfile::tempdir().unwrap();
    let inputs = tmp.path().join("in");
    for name in ["a", "b"] {
        std::fs::create_dir_all(inputs.join(name)).unwrap();
        copy_dir(&samples().join("orbit"), &inputs.join(name));
    }
    let out_dir = tmp.path().join("out");
    let mut batch = bin().args(["batch", "-q"]).arg(&inputs).arg("--out").arg(&out_dir).spawn().unwrap();
    // b's child, found by its staging folder `.b.partial-PID`.
    let t0 = std::time::Instant::now();
    let pid = loop {
        let found = std::fs::read_dir(&out_dir)
            .into_iter()
            .flatten()
            .flatten()
            .find_map(|e| e.file_name().to_str().and_then(|n| n.strip_prefix(".b.partial-")).and_then(|p| p.parse::<i32>().ok()));
        if let Some(pid) = found {
            break pid;
        }
        assert!(t0.elapsed().as_secs() < 120, "b never started");
        std::thread::sleep(std::time::Duration::from_millis(20));
    };
    // SAFETY: kill(2) on a pid read from a staging folder that exists: the child of our batch
    // run, which is waiting for it, so the pid cannot have been reused.
    assert_eq!(unsafe { libc::kill(pid, libc::SIGKILL) }, 0, "kill failed");
    let status = batch.wait().unwrap();
    assert_eq!(status.code(), Some(1), "a killed recording fails the batch");
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["recordings"][0]["status"], "ok");
    assert_eq!(summary["recordings"][1]["status"], "failed");
    assert!(summary["recordings"][1]["error"].as_str().unwrap().contains("killed by signal 9"), "{}", summary["recordings"][1]);
    assert!(out_dir.join(format!(".b.partial-{pid}")).exists(), "SIGKILL leaves the staging folder (nothing can remove it)");
    let a_report = std::fs::read(out_dir.join("a/report.json")).unwrap();
    let out = run(&["batch", "-q", "--resume"], &[&inputs, Path::new("--out"), &out_dir]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    assert_eq!(summary["recordings"][0]["status"], "skipped (done)");
    assert_eq!(summary["recordings"][1]["status"], "ok");
    assert_eq!(std::fs::read(out_dir.join("a/report.json")).unwrap(), a_report, "a was redone");
    assert!(!out_dir.join(format!(".b.partial-{pid}")).exists(), "the killed run's staging folder is still there");
}

/// A run that gives no points is a failure of the batch, with the reason.
#[test]
fn batch_counts_an_empty_result_as_a_failure() {
    let tmp = tempfile::tempdir().unwrap();
    let inputs = tmp.path().join("in");
    std::fs::create_dir_all(inputs.join("orbit")).unwrap();
    copy_dir(&samples().join("orbit"), &inputs.join("orbit"));
    // Every depth outside the kept range: the run finishes with an empty cloud.
    let cfg = tmp.path().join("far.toml");
    std::fs::write(&cfg, "[fusion]\ndepth_range = [1000.0, 2000.0]\n").unwrap();
    let out_dir = tmp.path().join("out");
    let out = run(
        &["batch", "-q"],
        &[
            &inputs,
            Path::new("--out"),
            &out_dir,
            Path::new("--"),
            Path::new("--geometry"),
            Path::new("gt"),
            Path::new("--no-mesh"),
            Path::new("--config"),
            &cfg,
        ],
    );
    assert_eq!(out.status.code(), Some(1), "{}", String::from_utf8_lossy(&out.stderr));
    let summary: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("summary.json")).unwrap()).unwrap();
    let row = &summary["recordings"][0];
    assert_eq!(row["status"], "failed", "{row}");
    assert!(row["error"].as_str().unwrap().starts_with("no points: "), "{row}");
}

fn copy_dir(from: &Path, to: &Path) {
    for e in std::fs::read_dir(from).unwrap() {
        let e = e.unwrap();
        let target = to.join(e.file_name());
        if e.path().is_dir() {
            std::fs::create_dir_all(&target).unwrap();
            copy_dir(&e.path(), &target);
        } else {
            std::fs::copy(e.path(), &target).unwrap();
        }
    }
}

#[test]
fn a_real_recording_streams_through_the_network_path() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("real");
    // A real DAVIS recording (AEDAT4, 0.59 s) in 10 ms windows.
    let rec = shared().join("data/tonic/sample.aedat4");
    let model = shared().join("fixtures/vggt-tiny-a");
    let out = run(&["reconstruct", "-q", "--json", "--no-mesh", "--no-rrd", "--window-ms", "10", "--model"], &[&model, &rec, Path::new("--out"), &out_dir]);
    let summary = json_of(&out);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    let frames = summary["frames"].as_u64().unwrap();
    assert!((58..=60).contains(&frames), "0.59 s in 10 ms windows: {frames}");
    assert_eq!(report["chunks"], 4, "59 frames in chunks of 24 overlapping by 8 (starts 0, 16, 32, 48)");
    let binned = report["events"].as_u64().unwrap();
    let cropped = report["events_outside_frame"].as_u64().unwrap();
    assert_eq!(binned + cropped, 111_954, "every event of the file is binned or counted as cropped");
    assert!(cropped < 2_000, "the 4:3 sensor loses only its side columns to the crop: {cropped}");
    assert_eq!(report["network_input"], serde_json::json!([126, 98]));
    assert_eq!(report["sensor"], serde_json::json!([320, 240]));
}

/// With the `hdf5` feature: a simulator folder with DSEC-layout events.h5 goes through the
/// network path like any other; without it, `--events-format h5` says how to get it.
#[test]
fn hdf5_simulator_output_reconstructs_or_says_how_to_build_it() {
    let tmp = tempfile::tempdir().unwrap();
    let sim = tmp.path().join("sim");
    let out = run(
        &["simulate", "-q", "--scene", "orbit", "--seed", "3", "--duration", "0.3", "--sensor", "168x126", "--fps", "10", "--events-format", "h5", "--out"],
        &[&sim],
    );
    if cfg!(feature = "hdf5") {
        assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(sim.join("events.h5").is_file());
        let out_dir = tmp.path().join("rec");
        let model = shared().join("fixtures/vggt-tiny-a");
        let summary = json_of(&run(&["reconstruct", "-q", "--json", "--no-mesh", "--no-rrd", "--model"], &[&model, &sim, Path::new("--out"), &out_dir]));
        assert_eq!(summary["frames"], 6, "0.3 s in 50 ms windows");
        let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
        assert_eq!(report["sensor"], serde_json::json!([168, 126]), "the sensor size comes from the file");
    } else {
        assert_eq!(out.status.code(), Some(2));
        assert!(String::from_utf8_lossy(&out.stderr).contains("--features hdf5"), "{}", String::from_utf8_lossy(&out.stderr));
        assert!(!sim.exists());
    }
}

#[test]
fn the_shipped_model_reconstructs_the_street_sample() {
    // The README's main job: no model flags, so the shipped eventvggt-world runs (with the
    // chunking, head poses and consistency tolerance of its reconstruct.toml). samples/street
    // (seed 7, contrast 0.4) was never trained on. Measured when it shipped: AbsRel 0.171,
    // delta1 0.747, ATE 0.110 m (static cameras 2.07), trajectory / depth scale 0.91.
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("street");
    let out = run(&["reconstruct", "-q", "--json"], &[&samples().join("street"), Path::new("--out"), &out_dir]);
    let summary = json_of(&out);
    assert_eq!(summary["frames"], 25);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert!(report["model"]["source"].as_str().unwrap().contains("eventvggt-world"), "{}", report["model"]);
    assert_eq!(report["settings"]["chunk"], 8, "the model directory's reconstruct.toml applies");
    assert_eq!(report["settings"]["poses"], "head");
    // With the 1 % default only 2,602 points passed the consistency check; the model's 5 % 48,126.
    assert!(report["fusion"]["points"].as_u64().unwrap() > 20_000, "{}", report["fusion"]);
    let eval = json_of(&run(&["eval", "--json", "--pred"], &[&out_dir, Path::new("--gt"), &samples().join("street")]));
    let d1 = eval["depth"]["delta1"].as_f64().unwrap();
    let absrel = eval["depth"]["absrel"].as_f64().unwrap();
    let ate = eval["trajectory"]["ate"].as_f64().unwrap();
    let scale_ratio = eval["trajectory"]["scale"].as_f64().unwrap() / eval["depth"]["scale"].as_f64().unwrap();
    assert!(d1 >= 0.7, "depth delta1 {d1}");
    assert!(absrel < 0.2, "depth AbsRel {absrel}");
    assert!(ate < 0.2, "ATE {ate}");
    assert!((1.0 / 1.33..1.33).contains(&scale_ratio), "trajectory / depth scale {scale_ratio}");
    // The baselines beside it, on the same frames: the same model on blank and on shuffled
    // event frames (re-run with this output's settings), the per-pixel prior, static cameras
    // and constant velocity.
    let base = json_of(&run(&["eval", "--json", "--baselines", "--pred"], &[&out_dir, Path::new("--gt"), &samples().join("street")]));
    assert_eq!(base["depth"], eval["depth"], "the model's own numbers do not change with --baselines");
    let b = &base["baselines"];
    for k in ["zero_input", "shuffled_input"] {
        assert_eq!(b[k]["frames_matched"], eval["frames_matched"], "{k} on the same frames: {b}");
        assert!(b[k]["depth"]["absrel"].as_f64().unwrap().is_finite(), "{k}: {b}");
        assert!(b[k]["trajectory"]["ate"].as_f64().unwrap().is_finite(), "{k}: {b}");
    }
    assert_ne!(b["zero_input"]["depth"], eval["depth"], "the zero-input run fed the events after all");
    assert!(b["depth_prior"]["depth"]["absrel"].as_f64().unwrap() > 0.0, "{b}");
    assert!(b["depth_prior"]["source"].as_str().unwrap().contains("depth_prior.npy"), "the shipped model's training-set prior: {b}");
    // samples/street drives straight at 6 m/s with a sway: static cameras are far off, constant
    // velocity from the first two poses close.
    let static_ate = b["static_cameras"]["trajectory"]["ate"].as_f64().unwrap();
    let cv_ate = b["constant_velocity"]["trajectory"]["ate"].as_f64().unwrap();
    assert!(static_ate > 1.0 && cv_ate < static_ate / 3.0, "static {static_ate} / constant velocity {cv_ate}");
    assert!(ate < 0.1 * static_ate, "ATE {ate} against static cameras' {static_ate}");
    // Frames went through the spill file, which is gone from the output.
    assert!(!out_dir.join(".frames.spill").exists(), "the frame spill file is left in the output");
    assert_eq!(std::fs::read_dir(&out_dir).unwrap().filter(|e| e.as_ref().unwrap().file_name().to_string_lossy().starts_with('.')).count(), 0);

    // With loop closure: the straight drive has no loop, and with cameras that move with the
    // drive no two chunks are close enough to be a candidate, so nothing changes.
    let lc_dir = tmp.path().join("street-loops");
    run(&["reconstruct", "-q", "--loop-closure"], &[&samples().join("street"), Path::new("--out"), &lc_dir]);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(lc_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["loop_closure"]["edges"].as_array().unwrap().len(), 0, "a loop on a straight drive: {}", report["loop_closure"]);
    let lc_eval = json_of(&run(&["eval", "--json", "--pred"], &[&lc_dir, Path::new("--gt"), &samples().join("street")]));
    assert_eq!(lc_eval["trajectory"], eval["trajectory"], "loop closure without a loop moved the cameras");
    // eventvggt-small's cameras hardly move, so its chunks two apart look like a return to the
    // same road: every candidate is reported, each verified one is an edge, and the result stays
    // as good (measured: ATE 0.565 -> 0.588 m, delta1 unchanged).
    let small = samples().join("models/eventvggt-small");
    let lc_dir = tmp.path().join("street-loops-small");
    run(&["reconstruct", "-q", "--loop-closure", "--model"], &[&small, &samples().join("street"), Path::new("--out"), &lc_dir]);
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(lc_dir.join("report.json")).unwrap()).unwrap();
    let lc = &report["loop_closure"];
    let edges = lc["edges"].as_array().unwrap();
    assert!(!edges.is_empty(), "no loop candidate on a sequence whose chunks overlap: {lc}");
    for e in edges {
        assert!(e["chunk_b"].as_u64().unwrap() >= e["chunk_a"].as_u64().unwrap() + 2, "{e}");
        assert_eq!(e["accepted"].as_bool().unwrap(), e["residual_after"].is_number(), "{e}");
    }
    assert_eq!(lc["corrections"].as_array().unwrap().len(), report["chunks"].as_u64().unwrap() as usize);
    assert_eq!(lc["corrections"][0], serde_json::json!([0.0, 0.0, 1.0]), "chunk 0 is fixed");
    let eval = json_of(&run(&["eval", "--json", "--pred"], &[&lc_dir, Path::new("--gt"), &samples().join("street")]));
    assert!(eval["depth"]["delta1"].as_f64().unwrap() >= 0.85, "{eval}");
    assert!(eval["trajectory"]["ate"].as_f64().unwrap() < 0.8, "{eval}");
}

#[test]
fn settings_out_of_range_name_the_setting_and_write_nothing() {
    let tmp = tempfile::tempdir().unwrap();
    for (toml, setting) in [
        ("[tsdf]\nvoxel = 0.0\n", "[tsdf] voxel = 0"),
        ("[align]\nmax_correspondences = 0\n", "[align] max_correspondences = 0"),
        ("[fusion]\nconf_percentile = 150.0\n", "[fusion] conf_percentile = 150"),
        ("[loops]\nmax_chunks = 0\n", "[loops] max_chunks = 0"),
        ("[fusion.consistency]\nneighbours = 0\n", "[fusion.consistency] neighbours = 0"),
        // Named choices are typed: a word that is none of them names the choices.
        ("repr = \"tencodex\"\n", "use tencode, tencode-raw, voxel, histogram or stacked"),
        ("points = \"pointmap\"\n", "expected `depth` or `point-head`"),
        ("geometry = \"truth\"\n", "expected `model` or `gt`"),
    ] {
        let cfg = tmp.path().join("run.toml");
        std::fs::write(&cfg, toml).unwrap();
        let out_dir = tmp.path().join("out");
        let out = run(&["reconstruct", "-q", "--geometry", "gt", "--config"], &[&cfg, &samples().join("street"), Path::new("--out"), &out_dir]);
        assert_eq!(out.status.code(), Some(2), "{toml}");
        let msg = String::from_utf8_lossy(&out.stderr);
        assert!(msg.contains(setting) && msg.contains("run.toml"), "{toml}: {msg}");
        assert!(!out_dir.exists());
    }
    let out = run(&["reconstruct", "-q", "--repr", "voxels"], &[&samples().join("street"), Path::new("--out"), &tmp.path().join("r")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--repr"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = run(&["reconstruct", "-q", "--geometry", "gt", "--threads", "0"], &[&samples().join("street"), Path::new("--out"), &tmp.path().join("t")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--threads 0"));
    // A window that rounds to 0 us would never advance: refused, in reconstruct and frames.
    let out = run(&["reconstruct", "-q", "--window-ms", "1e-9"], &[&samples().join("street"), Path::new("--out"), &tmp.path().join("w")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--window-ms 0.000000001"), "{}", String::from_utf8_lossy(&out.stderr));
    let out = run(&["frames", "-q", "--window-ms", "1e-9"], &[&samples().join("street"), Path::new("--out"), &tmp.path().join("f")]);
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--window-ms"), "{}", String::from_utf8_lossy(&out.stderr));
}

mod random_settings {
    use super::*;
    use proptest::prelude::*;

    /// (table, key, integer?) of settings a user may write into run.toml.
    const KEYS: &[(&str, &str, bool)] = &[
        ("", "chunk", true),
        ("", "overlap", true),
        ("", "conf_percentile", false),
        ("", "voxel", false),
        ("", "max_points", true),
        ("", "scale", false),
        ("align", "huber_relative", false),
        ("align", "max_iterations", true),
        ("align", "gate_percentile", false),
        ("align", "max_correspondences", true),
        ("align", "min_inlier_ratio", false),
        ("fusion", "conf_percentile", false),
        ("fusion", "min_confidence", false),
        ("fusion", "voxel", false),
        ("fusion.consistency", "neighbours", true),
        ("fusion.consistency", "max_relative_depth", false),
        ("fusion.consistency", "min_views", true),
        ("fusion.outliers", "neighbours", true),
        ("fusion.outliers", "std_ratio", false),
        ("tsdf", "voxel", false),
        ("tsdf", "trunc_voxels", false),
        ("tsdf", "min_observations", false),
        ("tsdf", "allocation_stride", true),
        ("tsdf", "depth_max", false),
        ("loops", "max_chunks", true),
    ];
    const FLOATS: &[&str] = &["-1.0", "0.0", "1e-12", "0.01", "0.5", "1.0", "3.0", "100.0", "1e12"];
    const INTS: &[&str] = &["0", "1", "2", "3", "50", "1000000000"];

    fn settings_file() -> impl Strategy<Value = String> {
        proptest::collection::vec((0..KEYS.len(), 0..FLOATS.len().max(INTS.len())), 1..5).prop_map(|picks| {
            let mut tables: std::collections::BTreeMap<&str, Vec<String>> = Default::default();
            for (k, v) in picks {
                let (table, key, int) = KEYS[k];
                let value = if int { INTS[v % INTS.len()] } else { FLOATS[v % FLOATS.len()] };
                let lines = tables.entry(table).or_default();
                if !lines.iter().any(|l| l.starts_with(&format!("{key} ="))) {
                    lines.push(format!("{key} = {value}"));
                }
            }
            let mut text = tables.remove("").map(|l| l.join("\n") + "\n").unwrap_or_default();
            for (table, lines) in tables {
                text += &format!("[{table}]\n{}\n", lines.join("\n"));
            }
            text
        })
    }

    /// One to three numeric flags of `reconstruct`, each with a value from the edges of what a
    /// person (or a script) might type.
    fn flag_values() -> impl Strategy<Value = Vec<String>> {
        let flag = prop::sample::select(vec![
            "--window-ms",
            "--chunk",
            "--overlap",
            "--conf-percentile",
            "--voxel",
            "--threads",
            "--max-points",
            "--scale",
            "--t-start",
            "--t-end",
            "--max-gap-s",
        ]);
        let value = prop::sample::select(vec![
            "0",
            "-1",
            "1",
            "2",
            "3",
            "0.5",
            "1e-12",
            "1e300",
            "NaN",
            "inf",
            "-inf",
            "18446744073709551615",
            "9223372036854775807",
            "-9223372036854775808",
            "abc",
            "",
        ]);
        proptest::collection::vec((flag, value), 1..4).prop_map(|v| v.into_iter().map(|(f, x)| format!("{f}={x}")).collect())
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]
        /// Whatever numeric flags are given, `reconstruct` finishes (exit 0) or refuses them
        /// (exit 2 with a message) — never a panic, a hang or a crash — and writes nothing on
        /// refusal.
        #[test]
        fn reconstruct_exits_0_or_2_on_any_flag_values(flags in flag_values()) {
            let tmp = tempfile::tempdir().unwrap();
            let out_dir = tmp.path().join("out");
            let mut args: Vec<&str> = vec!["reconstruct", "-q", "--geometry", "gt", "--no-rrd"];
            args.extend(flags.iter().map(String::as_str));
            let out = run(&args, &[&samples().join("orbit"), Path::new("--out"), &out_dir]);
            let code = out.status.code();
            prop_assert!(code == Some(0) || code == Some(2), "exit {code:?} for {flags:?}\n{}", String::from_utf8_lossy(&out.stderr));
            if code == Some(2) {
                prop_assert!(!out_dir.exists());
                prop_assert!(!String::from_utf8_lossy(&out.stderr).trim().is_empty());
            }
        }
    }

    proptest! {
        #![proptest_config(ProptestConfig { cases: 24, failure_persistence: None, ..ProptestConfig::default() })]
        /// Whatever a settings file says, `reconstruct` finishes (exit 0) or refuses it (exit 2
        /// with a message) — never a panic (101) or a crash — and leaves no partial folder.
        #[test]
        fn reconstruct_exits_0_or_2_on_any_settings_file(text in settings_file()) {
            let tmp = tempfile::tempdir().unwrap();
            let cfg = tmp.path().join("run.toml");
            std::fs::write(&cfg, &text).unwrap();
            let out_dir = tmp.path().join("out");
            let out = run(&["reconstruct", "-q", "--geometry", "gt", "--no-rrd", "--config"], &[&cfg, &samples().join("orbit"), Path::new("--out"), &out_dir]);
            let code = out.status.code();
            prop_assert!(code == Some(0) || code == Some(2), "exit {code:?} for\n{text}\n{}", String::from_utf8_lossy(&out.stderr));
            if code == Some(2) {
                prop_assert!(!out_dir.exists());
                prop_assert!(!String::from_utf8_lossy(&out.stderr).trim().is_empty());
            }
            let left: Vec<_> = std::fs::read_dir(tmp.path()).unwrap().filter_map(|e| e.ok()).filter(|e| e.file_name().to_string_lossy().contains(".partial-")).collect();
            prop_assert!(left.is_empty(), "staging left behind");
        }
    }
}

#[test]
fn a_simulator_folder_with_text_events_takes_its_sensor_size_from_the_intrinsics() {
    let tmp = tempfile::tempdir().unwrap();
    let rec = tmp.path().join("txt");
    let out = run(&["simulate", "-q", "--scene", "orbit", "--duration", "0.4", "--sensor", "112x84", "--events-format", "txt", "--out"], &[&rec]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(rec.join("events.txt").is_file());
    let out_dir = tmp.path().join("out");
    let summary = json_of(&run(&["reconstruct", "-q", "--json", "--no-rrd", "--no-mesh"], &[&rec, Path::new("--out"), &out_dir]));
    assert_eq!(summary["frames"], 8, "0.4 s in 50 ms windows");
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    assert_eq!(report["sensor"], serde_json::json!([112, 84]));
    // inspect and frames take the folder too.
    let info = json_of(&run(&["inspect", "--json"], &[&rec]));
    assert_eq!((info["width"].as_u64(), info["height"].as_u64()), (Some(112), Some(84)));
    let frames_dir = tmp.path().join("frames");
    let out = run(&["frames", "-q"], &[&rec, Path::new("--out"), &frames_dir]);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(frames_dir.join("frames.safetensors").is_file());
}

/// `reconstruct` of the orbit sample with a shipped model, then `eval --baselines`: the
/// report and the evaluation.
fn orbit_sample_with(model: &Path, out_dir: &Path) -> (serde_json::Value, serde_json::Value) {
    let out = run(&["reconstruct", "-q", "--no-rrd", "--model"], &[model, &samples().join("orbit"), Path::new("--out"), out_dir]);
    assert!(out.status.success(), "failed: {}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(out_dir.join("report.json")).unwrap()).unwrap();
    let eval = json_of(&run(&["eval", "--json", "--baselines", "--pred"], &[out_dir, Path::new("--gt"), &samples().join("orbit")]));
    (report, eval)
}

#[test]
fn the_scaled_model_moves_its_cameras_at_the_scale_of_its_depth() {
    // samples/models/eventvggt-scaled (the translation-magnitude term, MODEL_CARD.md's seventh
    // run) on the orbit sample, never trained on. Measured when it was added: trajectory scale
    // over depth scale 1.57 (eventvggt-timed: 9.28), ATE 0.111 against 0.855 for static cameras.
    let tmp = tempfile::tempdir().unwrap();
    let (report, e) = orbit_sample_with(&samples().join("models/eventvggt-scaled"), &tmp.path().join("orbit"));
    assert_eq!(report["settings"]["poses"], "head", "the model directory's reconstruct.toml applies");
    let ratio = e["trajectory"]["scale"].as_f64().unwrap() / e["depth"]["scale"].as_f64().unwrap();
    assert!((0.5..2.0).contains(&ratio), "trajectory / depth scale {ratio}");
    let ate = e["trajectory"]["ate"].as_f64().unwrap();
    let static_ate = e["baselines"]["static_cameras"]["trajectory"]["ate"].as_f64().unwrap();
    assert!(ate < 0.3 * static_ate, "ATE {ate} against static cameras' {static_ate}");
}

#[test]
fn the_timed_model_moves_its_cameras_with_the_events() {
    // samples/models/eventvggt-timed (frame-time embedding, MODEL_CARD.md's sixth run) on the
    // orbit sample, never trained on. Measured when it was added: ATE 0.123 m against 0.855 for
    // static cameras and 0.832 for the same model on pixel-shuffled events.
    let tmp = tempfile::tempdir().unwrap();
    let model = samples().join("models/eventvggt-timed");
    let (report, base) = orbit_sample_with(&model, &tmp.path().join("orbit"));
    assert_eq!(report["settings"]["chunk"], 8, "the model directory's reconstruct.toml applies");
    let ate = base["trajectory"]["ate"].as_f64().unwrap();
    let b = &base["baselines"];
    let static_ate = b["static_cameras"]["trajectory"]["ate"].as_f64().unwrap();
    let shuffled_ate = b["shuffled_input"]["trajectory"]["ate"].as_f64().unwrap();
    assert!(ate < 0.3 * static_ate, "ATE {ate} against static cameras' {static_ate}");
    assert!(ate < 0.5 * shuffled_ate, "ATE {ate} against shuffled events' {shuffled_ate}");
    // Chunks longer than the embedding knows are refused, and nothing is written.
    let refused = tmp.path().join("refused");
    let out =
        bin().args(["reconstruct", "-q", "--chunk", "12", "--model"]).arg(&model).arg(samples().join("orbit")).arg("--out").arg(&refused).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&out.stderr).contains("--chunk 8 or fewer"), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(!refused.exists());
}
