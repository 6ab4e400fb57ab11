//! The command line as a user runs it: outputs, JSON keys, exit codes and messages for bad
//! input, and no half-written output.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::PathBuf;
use std::process::Command;

fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_evrecon"))
}

fn shared() -> PathBuf {
    evrecon_tests::shared_root("data")
}

fn samples() -> PathBuf {
    evrecon_tests::samples_dir()
}

#[test]
fn inspect_json_has_the_documented_keys() {
    let out = bin().args(["inspect", "--json"]).arg(shared().join("data/expelliarmus/evt3_sample.raw")).output().unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let v: serde_json::Value = serde_json::from_slice(&out.stdout).unwrap();
    for k in ["format", "width", "height", "events", "t_first_us", "t_last_us", "on", "off"] {
        assert!(v.get(k).is_some(), "missing key {k}");
    }
    assert_eq!(v["events"], 219_596);
    assert_eq!(v["format"], "evt3");
    assert_eq!(v["t_last_us"], 11_727_457);
}

#[test]
fn frames_writes_pngs_and_a_tensor() {
    let dir = tempfile::tempdir().unwrap();
    let out_dir = dir.path().join("f");
    let out = bin()
        .args(["frames", "-q", "--repr", "voxel", "--resolution", "168x126"])
        .arg(samples().join("street/events.raw"))
        .arg("--out")
        .arg(&out_dir)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let bytes = std::fs::read(out_dir.join("frames.safetensors")).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let f = st.tensor("frames").unwrap();
    assert_eq!(&f.shape()[1..], &[5, 126, 168]);
    let n = f.shape()[0];
    assert!(n >= 24, "{n} windows of 50 ms in 1.25 s");
    assert_eq!(std::fs::read_dir(out_dir.join("frames")).unwrap().count(), n);
    // The folder exists now: a second run refuses without --force, exit code 2.
    let again = bin().args(["frames", "-q"]).arg(samples().join("street/events.raw")).arg("--out").arg(&out_dir).output().unwrap();
    assert_eq!(again.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&again.stderr).contains("--force"));
}

#[test]
fn bad_input_exits_2_with_the_file_named_and_leaves_nothing() {
    let dir = tempfile::tempdir().unwrap();
    let bad = dir.path().join("broken.raw");
    std::fs::write(&bad, b"% evt 3.0\n% geometry 100000x100000\n\x00\x80").unwrap();
    let out_dir = dir.path().join("out");
    let out = bin().args(["frames", "-q"]).arg(&bad).arg("--out").arg(&out_dir).output().unwrap();
    assert_eq!(out.status.code(), Some(2));
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.contains("broken.raw") && err.contains("geometry"), "{err}");
    assert!(!out_dir.exists());
    let leftovers: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
    assert_eq!(leftovers.len(), 1, "only the input remains: {leftovers:?}");

    let missing = bin().args(["inspect"]).arg(dir.path().join("nope.raw")).output().unwrap();
    assert_eq!(missing.status.code(), Some(2));
    let unknown = bin().args(["inspect", "--format", "mp4"]).arg(&bad).output().unwrap();
    assert_eq!(unknown.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&unknown.stderr).contains("evt3"));
}

#[test]
fn model_run_matches_the_fixture_and_rejects_bad_weights() {
    let fx = shared().join("fixtures/vggt-tiny-a");
    let dir = tempfile::tempdir().unwrap();
    let out = dir.path().join("pred.safetensors");
    let r = bin().args(["model", "run", "-q", "--model"]).arg(&fx).arg("--input").arg(fx.join("input.safetensors")).arg("--out").arg(&out).output().unwrap();
    assert!(r.status.success(), "{}", String::from_utf8_lossy(&r.stderr));
    let bytes = std::fs::read(&out).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    for (k, shape) in [
        ("pose_enc", vec![1, 3, 9]),
        ("depth", vec![1, 3, 70, 126, 1]),
        ("depth_conf", vec![1, 3, 70, 126]),
        ("world_points", vec![1, 3, 70, 126, 3]),
        ("world_points_conf", vec![1, 3, 70, 126]),
        ("extrinsic", vec![1, 3, 3, 4]),
        ("intrinsic", vec![1, 3, 3, 3]),
    ] {
        assert_eq!(st.tensor(k).unwrap().shape(), shape.as_slice(), "{k}");
    }
    // The VGGT-1B preset against the tiny weights: one clear error, exit code 2, no output.
    let out2 = dir.path().join("pred2.safetensors");
    let r = bin()
        .args(["model", "run", "--weights"])
        .arg(fx.join("weights.safetensors"))
        .arg("--input")
        .arg(fx.join("input.safetensors"))
        .arg("--out")
        .arg(&out2)
        .output()
        .unwrap();
    assert_eq!(r.status.code(), Some(2));
    let err = String::from_utf8_lossy(&r.stderr);
    assert!(err.contains("do not match the model config") && err.contains("another architecture"), "{err}");
    assert!(!out2.exists());
}

#[test]
fn simulate_refuses_bad_flags() {
    let dir = tempfile::tempdir().unwrap();
    let r = bin().args(["simulate", "--scene", "nowhere", "--out"]).arg(dir.path().join("s")).output().unwrap();
    assert_eq!(r.status.code(), Some(2));
    let r = bin().args(["simulate", "--duration", "-1", "--out"]).arg(dir.path().join("s")).output().unwrap();
    assert_eq!(r.status.code(), Some(2));
    assert!(!dir.path().join("s").exists());
}

/// Flags with a fixed set of values (formats, sizes, column orders, motions, ...) are typed:
/// a value outside the set is refused while the flags are parsed, with the flag and the
/// values it takes named, before any file is opened or written.
#[test]
fn typed_flags_refuse_values_outside_their_set() {
    let dir = tempfile::tempdir().unwrap();
    let rec = samples().join("street");
    let out = dir.path().join("o");
    let cases: [(&[&str], &str, &str); 7] = [
        (&["inspect", "--columns", "yxpt"], "--columns", "txyp"),
        (&["inspect", "--time-unit", "hours"], "--time-unit", "us"),
        (&["inspect", "--sensor", "0x480"], "--sensor", "WIDTHxHEIGHT"),
        (&["frames", "--resolution", "504"], "--resolution", "WIDTHxHEIGHT"),
        (&["reconstruct", "--format", "mp4"], "--format", "evt3"),
        (&["simulate", "--motion", "warp"], "--motion", "handheld"),
        (&["simulate", "--events-format", "csv"], "--events-format", "raw"),
    ];
    for (args, flag, hint) in cases {
        let mut c = bin();
        c.args(args);
        if args[0] != "simulate" {
            c.arg(&rec);
        }
        if args[0] != "inspect" {
            c.arg("--out").arg(&out);
        }
        let r = c.output().unwrap();
        let said = String::from_utf8_lossy(&r.stderr);
        assert_eq!(r.status.code(), Some(2), "{args:?}: {said}");
        assert!(said.contains(flag) && said.contains(hint), "{args:?}: {said}");
        assert!(!out.exists(), "{args:?} wrote {}", out.display());
    }
}
/// The staging folders (`.NAME.partial-PID`) of `parent`.
fn staging_folders(parent: &std::path::Path) -> Vec<String> {
    std::fs::read_dir(parent).unwrap().filter_map(|e| e.ok()?.file_name().into_string().ok()).filter(|n| n.contains(".partial-")).collect()
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
#[test]
fn a_stopped_run_leaves_no_partial_output_and_stale_staging_is_cleared() {
    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("sim");
    // A long simulation, stopped with SIGTERM once its staging folder exists.
    let mut child = bin().args(["simulate", "-q", "--scene", "street", "--duration", "60", "--out"]).arg(&out_dir).spawn().unwrap();
    let t0 = std::time::Instant::now();
    while staging_folders(tmp.path()).is_empty() {
        assert!(t0.elapsed().as_secs() < 60, "no staging folder appeared");
        std::thread::sleep(std::time::Duration::from_millis(50));
    }
    std::thread::sleep(std::time::Duration::from_millis(300));
    // A second run writing the same output refuses while the first runs (the staging folders
    // are the lock), and leaves the first's folder alone.
    let second = bin().args(["simulate", "-q", "--scene", "orbit", "--duration", "0.2", "--out"]).arg(&out_dir).output().unwrap();
    let said = String::from_utf8_lossy(&second.stderr);
    assert_eq!(second.status.code(), Some(2), "{said}");
    assert!(said.contains(&format!("pid {}", child.id())) && said.contains("sim"), "{said}");
    assert_eq!(staging_folders(tmp.path()), vec![format!(".sim.partial-{}", child.id())]);
    // SAFETY: kill(2) on the pid of a child this test spawned and has not waited for yet, so
    // the pid cannot have been reused.
    let killed = unsafe { libc::kill(child.id() as libc::pid_t, libc::SIGTERM) };
    assert_eq!(killed, 0, "kill failed");
    let stopped = std::time::Instant::now();
    let status = child.wait().unwrap();
    // The shell's 128 + SIGTERM, within a second.
    assert_eq!(status.code(), Some(143), "a run stopped by SIGTERM exits 143: {status:?}");
    assert!(stopped.elapsed().as_secs_f64() < 1.0, "took {:?} to stop", stopped.elapsed());
    assert!(staging_folders(tmp.path()).is_empty(), "left behind: {:?}", staging_folders(tmp.path()));
    assert!(!out_dir.exists());
    // A staging folder of a process that is gone (SIGKILL, a crash) goes with the next run.
    let stale = tmp.path().join(".sim.partial-4000000000");
    std::fs::create_dir_all(stale.join("frames")).unwrap();
    let out = bin().args(["simulate", "--scene", "orbit", "--duration", "0.2", "--sensor", "64x48", "--out"]).arg(&out_dir).output().unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert!(out.status.success(), "{said}");
    assert!(!stale.exists(), "the stale staging folder is still there");
    assert!(said.contains(".sim.partial-4000000000") && said.contains("no longer runs"), "the removal is not said: {said}");
    assert!(out_dir.join("scene.toml").is_file());
}

/// `--device cuda` in a build without the `cuda` feature (the test build): a run that needs the
/// network refuses with exit 2, says how to build for CUDA and leaves no output; a run that
/// needs no network (`--geometry gt`) is stopped neither by the flag nor by an `EVRECON_BLAS`
/// that does not load.
#[test]
fn cuda_without_the_cuda_build_refuses_only_where_the_network_runs() {
    let tmp = tempfile::tempdir().unwrap();
    let street = samples().join("street");
    let net_out = tmp.path().join("net");
    let out = bin().args(["-q", "reconstruct"]).arg(&street).args(["--device", "cuda", "--out"]).arg(&net_out).output().unwrap();
    let said = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(2), "{said}");
    assert!(said.contains("built without CUDA") && said.contains("--features cuda"), "{said}");
    assert_eq!(std::fs::read_dir(tmp.path()).unwrap().count(), 0, "a refused run left something behind");
    let gt_out = tmp.path().join("gt");
    let out = bin()
        .env("EVRECON_BLAS", "/nonexistent/libopenblas.so.0")
        .args(["-q", "reconstruct"])
        .arg(&street)
        .args(["--geometry", "gt", "--no-mesh", "--device", "cuda", "--out"])
        .arg(&gt_out)
        .output()
        .unwrap();
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    assert!(gt_out.join("scene.ply").is_file());
    let bad = bin().args(["-q", "reconstruct"]).arg(&street).args(["--device", "metal", "--out"]).arg(tmp.path().join("m")).output().unwrap();
    assert_eq!(bad.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&bad.stderr).contains("expected cpu, cuda or cuda:N"));
}

/// `EVRECON_BLAS` naming a library that does not load (or is not a BLAS): exit 2, the variable
/// and the library named; `none` runs on gemm and `auto` on OpenBLAS where it is installed,
/// as the bench's JSON says.
#[test]
fn a_blas_that_does_not_load_is_refused_with_the_variable_named() {
    let tmp = tempfile::tempdir().unwrap();
    let bench = |blas: &str, json: &std::path::Path| {
        bin()
            .env("EVRECON_BLAS", blas)
            .args(["-q", "model", "bench", "--model-config", "evrecon-small", "--frames", "2", "--size", "28", "28", "--repeat", "1", "--json"])
            .arg(json)
            .output()
            .unwrap()
    };
    for bad in ["/nonexistent/libopenblas.so.0", "libc.so.6"] {
        let json = tmp.path().join("bad.json");
        let out = bench(bad, &json);
        let said = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{said}");
        assert!(said.contains("EVRECON_BLAS") && said.contains(bad), "{said}");
        assert!(!json.exists(), "a refused run wrote its JSON");
    }
    let json = tmp.path().join("gemm.json");
    let out = bench("none", &json);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert!(report["blas"].is_null(), "{report}");
    // `auto` takes Debian's OpenBLAS where it is installed (CI installs it).
    let installed = evrecon_model::blas::Blas::open(std::ffi::OsStr::new("libopenblas.so.0")).is_ok();
    let out = bench("auto", &json);
    assert!(out.status.success(), "{}", String::from_utf8_lossy(&out.stderr));
    let report: serde_json::Value = serde_json::from_slice(&std::fs::read(&json).unwrap()).unwrap();
    assert_eq!(report["blas"].as_str(), installed.then_some("libopenblas.so.0"), "{report}");
}

/// Out of disk space at every stage of a run (the frame spill file, the cloud, the mesh): exit
/// 1 naming the file and the cause, nothing left on the full file system, the input untouched.
/// The small file systems are tmpfs mounts in a user + mount namespace (`unshare -rm`, no root
/// needed where the kernel allows user namespaces); where it does not, the test says so and
/// checks nothing.
#[cfg(target_os = "linux")]
#[test]
fn a_full_disk_fails_cleanly_at_every_stage() {
    let tmp = tempfile::tempdir().unwrap();
    let mount = tmp.path().join("small");
    std::fs::create_dir_all(&mount).unwrap();
    let probe = Command::new("unshare")
        .args(["--user", "--map-root-user", "--mount", "sh", "-c"])
        .arg(format!("mount -t tmpfs -o size=1m tmpfs '{}'", mount.display()))
        .output();
    if !probe.is_ok_and(|o| o.status.success()) {
        eprintln!("NOTE: unshare -rm cannot mount a tmpfs here (no user namespaces): the out-of-disk test checks nothing");
        return;
    }
    let input = samples().join("orbit");
    let before: Vec<Vec<u8>> = ["events.raw", "poses.txt", "intrinsics.toml"].iter().map(|f| std::fs::read(input.join(f)).unwrap()).collect();
    // 1 MB fills in the frame spill file, 3 MB in scene.ply, 12 MB in mesh.ply (measured).
    for (size, stage) in [("1m", ".frames.spill"), ("3m", "scene.ply"), ("12m", "mesh.ply")] {
        let script = format!(
            "mount -t tmpfs -o size={size} tmpfs '{m}' && '{bin}' -q reconstruct '{input}' --geometry gt --out '{m}/out'; echo \"exit=$?\"; ls -A '{m}'",
            m = mount.display(),
            bin = env!("CARGO_BIN_EXE_evrecon"),
            input = input.display()
        );
        let out = Command::new("unshare").args(["--user", "--map-root-user", "--mount", "sh", "-c", &script]).output().unwrap();
        let (stdout, stderr) = (String::from_utf8_lossy(&out.stdout), String::from_utf8_lossy(&out.stderr));
        let mut lines = stdout.lines();
        assert_eq!(lines.next(), Some("exit=1"), "{size}: {stdout}{stderr}");
        let left: Vec<&str> = lines.collect();
        assert!(left.is_empty(), "{size}: left on the full disk: {left:?}");
        assert!(stderr.contains(stage) && stderr.contains("No space left on device"), "{size}: {stderr}");
    }
    let after: Vec<Vec<u8>> = ["events.raw", "poses.txt", "intrinsics.toml"].iter().map(|f| std::fs::read(input.join(f)).unwrap()).collect();
    assert!(before == after, "the input changed");
}

/// Renamed flags keep their old spelling with a warning (users have scripts): `--geometry` of
/// `inspect` / `frames` is now `--sensor` (as in `reconstruct`, where `--geometry` says model
/// or gt), `--resolution` of `simulate` is now `--sensor` (elsewhere `--resolution` is the
/// network's input size). Both spellings at once is exit 2.
#[test]
fn renamed_flags_keep_their_old_spelling_with_a_warning() {
    let text = shared().join("data/tub-rip-ecd-rotation/shapes_rotation/events.txt");
    let new = bin().args(["inspect", "--json", "--sensor", "240x180"]).arg(&text).output().unwrap();
    assert!(new.status.success(), "{}", String::from_utf8_lossy(&new.stderr));
    assert!(!String::from_utf8_lossy(&new.stderr).contains("deprecated"));
    let old = bin().args(["inspect", "--json", "--geometry", "240x180"]).arg(&text).output().unwrap();
    assert!(old.status.success(), "{}", String::from_utf8_lossy(&old.stderr));
    assert_eq!(old.stdout, new.stdout, "the old spelling reads the same");
    let said = String::from_utf8_lossy(&old.stderr);
    assert!(said.contains("--geometry is deprecated") && said.contains("--sensor"), "{said}");
    let both = bin().args(["inspect", "--sensor", "240x180", "--geometry", "240x180"]).arg(&text).output().unwrap();
    assert_eq!(both.status.code(), Some(2));
    assert!(String::from_utf8_lossy(&both.stderr).contains("old name of --sensor"));

    let tmp = tempfile::tempdir().unwrap();
    let out_dir = tmp.path().join("sim");
    let old = bin().args(["simulate", "--scene", "orbit", "--duration", "0.1", "--resolution", "64x48", "--out"]).arg(&out_dir).output().unwrap();
    let said = String::from_utf8_lossy(&old.stderr);
    assert!(old.status.success(), "{said}");
    assert!(said.contains("--resolution is deprecated") && said.contains("--sensor"), "{said}");
    let intrinsics = std::fs::read_to_string(out_dir.join("intrinsics.toml")).unwrap();
    assert!(intrinsics.contains("width = 64") && intrinsics.contains("height = 48"), "{intrinsics}");

    // `model run --config` (a network config) is now --model-config, as in reconstruct and
    // train-teacher, where --config is a settings file; the tiny fixture's config.json with its
    // weights runs either way.
    let fx = shared().join("fixtures/vggt-tiny-a");
    let outputs: Vec<Vec<u8>> = ["--model-config", "--config"]
        .iter()
        .map(|flag| {
            let out = tmp.path().join(format!("pred{flag}.safetensors"));
            let r = bin()
                .args(["model", "run", "--weights"])
                .arg(fx.join("weights.safetensors"))
                .arg(flag)
                .arg(fx.join("config.json"))
                .arg("--input")
                .arg(fx.join("input.safetensors"))
                .arg("--out")
                .arg(&out)
                .output()
                .unwrap();
            let said = String::from_utf8_lossy(&r.stderr);
            assert!(r.status.success(), "{flag}: {said}");
            assert_eq!(said.contains("--config is deprecated"), *flag == "--config", "{flag}: {said}");
            std::fs::read(&out).unwrap()
        })
        .collect();
    assert!(outputs[0] == outputs[1], "--config and --model-config ran different models");
}
