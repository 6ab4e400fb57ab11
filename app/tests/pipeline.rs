//! The pipeline as a library: its stages called one by one, as a second front end would, make
//! what `Reconstruction::run` (and so `evrecon reconstruct`) makes; a stage's settings do what
//! they say; bad settings are errors naming them.

use std::path::Path;

use evrecon::pipeline::progress::NoProgress;
use evrecon::pipeline::{ExportOptions, FramesRun, GeometryInput, GeometrySource, Reconstruction, Settings};
use evrecon_core::frame_store::{FrameSequence, FrameStore};
use evrecon_core::sim_folder::SimFolder;

fn ground_truth_settings() -> Settings {
    Settings { geometry: GeometrySource::Gt, threads: Some(2), ..Settings::default() }
}

fn orbit() -> (std::path::PathBuf, SimFolder) {
    let dir = evrecon_tests::sample("orbit");
    let sim = SimFolder::open(&dir).expect("samples/orbit is a simulator folder");
    (dir, sim)
}

/// The frames stage on the orbit sample's ground truth, into a store in `dir`.
fn frames(settings: Settings, dir: &Path) -> (Reconstruction<'static>, FrameStore, FramesRun) {
    let (input, sim) = orbit();
    let mut run = Reconstruction::new(settings, &NoProgress);
    let mut store = FrameStore::create(&dir.join(".frames.spill")).expect("a spill file in a temporary folder");
    let made = run.frames(&input, GeometryInput::GroundTruth(&sim), &mut store).expect("the ground truth loads");
    (run, store, made)
}

#[test]
fn the_stages_one_by_one_make_what_run_makes() {
    let tmp = tempfile::tempdir().unwrap();
    let (whole, staged) = (tmp.path().join("whole"), tmp.path().join("staged"));
    for d in [&whole, &staged] {
        std::fs::create_dir(d).unwrap();
    }
    let (input, sim) = orbit();
    let report =
        Reconstruction::new(ground_truth_settings(), &NoProgress).run(&input, GeometryInput::GroundTruth(&sim), &whole, ExportOptions { rrd: false }).unwrap();
    assert_eq!(report.frames, sim.frames.len());

    let (mut run, store, made) = frames(ground_truth_settings(), &staged);
    assert_eq!(store.len(), sim.frames.len());
    let (corrected, loops) = run.close_loops(&store, made.chunks).unwrap();
    assert!(corrected.is_none() && loops.is_none(), "loop closure is off by default");
    let scene = run.fuse(&store).unwrap();
    assert_eq!(scene.fusion.points, report.fusion.points);
    assert!(scene.fusion.points > 1000, "{} points", scene.fusion.points);
    let scene = run.mesh(&store, scene).unwrap();
    assert_eq!(scene.mesh_report.as_ref().map(|m| m.triangles), report.mesh.as_ref().map(|m| m.triangles));
    let outputs = run.export(&staged, &store, &store, &made.images, &scene, ExportOptions { rrd: false }).unwrap();
    assert_eq!(outputs, report.outputs[..report.outputs.len() - 1], "every output but report.json");
    for f in ["scene.ply", "mesh.ply", "scene.glb", "poses.txt", "predictions.safetensors", "colmap/images.txt", "colmap/points3D.txt"] {
        assert!(std::fs::read(whole.join(f)).unwrap() == std::fs::read(staged.join(f)).unwrap(), "{f} differs between run() and the stages");
    }
}

#[test]
fn the_frames_stage_applies_the_scale_to_every_camera() {
    let tmp = tempfile::tempdir().unwrap();
    let (_, plain, _) = frames(ground_truth_settings(), tmp.path());
    let other = tmp.path().join("scaled");
    std::fs::create_dir(&other).unwrap();
    let (_, scaled, _) = frames(Settings { scale: Some(2.5), ..ground_truth_settings() }, &other);
    assert_eq!(plain.len(), scaled.len());
    let mut moved = 0.0f64;
    for i in 0..plain.len() {
        let (a, b) = (plain.header(i).world_from_cam().translation.vector, scaled.header(i).world_from_cam().translation.vector);
        assert!((b - a * 2.5).norm() < 1e-9 * (1.0 + a.norm()), "frame {i}: centre {b:?}, expected 2.5 x {a:?}");
        moved = moved.max(a.norm());
        let (da, db) = (plain.frame(i).unwrap(), scaled.frame(i).unwrap());
        let k = da.depth.iter().position(|d| *d > 0.0).unwrap();
        assert!((db.depth[k] - 2.5 * da.depth[k]).abs() < 1e-5 * da.depth[k], "frame {i}: depth not scaled");
    }
    assert!(moved > 0.1, "the orbit's cameras move ({moved})");
}

#[test]
fn bad_settings_are_errors_that_name_the_setting() {
    let origin = "run.toml";
    let cases: [(Settings, &str); 5] = [
        (Settings { chunk: 1, ..Settings::default() }, "--chunk 1"),
        (Settings { resolution: Some("504 by 252".into()), ..Settings::default() }, "--resolution \"504 by 252\""),
        (Settings { window_ms: 0.0, ..Settings::default() }, "--window-ms 0"),
        (Settings { threads: Some(0), ..Settings::default() }, "--threads 0"),
        (Settings { tsdf: evrecon_recon::tsdf::TsdfOptions { voxel: Some(0.0), ..Default::default() }, ..Settings::default() }, "voxel"),
    ];
    for (s, named) in cases {
        let e = s.validate(origin).expect_err(named).to_string();
        assert!(e.contains(named), "{e:?} does not name {named}");
    }
    let e = Settings { tsdf: evrecon_recon::tsdf::TsdfOptions { voxel: Some(0.0), ..Default::default() }, ..Settings::default() }.validate(origin).unwrap_err();
    assert!(e.to_string().starts_with(origin), "a table's error says where it came from: {e}");
    Settings::default().validate(origin).unwrap();
}
