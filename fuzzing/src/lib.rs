//! The fuzz targets of evrecon: every reader of a file a user can hand the application, as a
//! function of the file's bytes.
//!
//! The bodies live here, in a plain library of the workspace, so that two runners share them:
//! cargo-fuzz (`fuzz/`, libFuzzer, coverage-guided, nightly or `RUSTC_BOOTSTRAP=1`) and this
//! crate's smoke test, which replays the committed corpora (`fuzz/corpus/TARGET/`) and a few
//! seconds of random mutations of them on the stable toolchain, inside the test command.
//!
//! A target must never panic, abort, hang or allocate without bound, whatever the bytes: an
//! error is the right answer to a bad file. The readers open paths (as the application does,
//! with the extension choosing the parser), so each input is written to a per-thread scratch
//! file first.

use std::cell::RefCell;
use std::io::Write;
use std::path::{Path, PathBuf};

use evrecon_core::events::{self, EventBatch, Format, OpenOptions};
use evrecon_core::repr::{WindowSchedule, Windows};

/// One fuzz target: a reader and the file name its input is written to.
pub struct Target {
    /// The target's name (`fuzz/fuzz_targets/NAME.rs`, `fuzz/corpus/NAME/`).
    pub name: &'static str,
    /// The scratch file's name: its extension picks the reader, as for a user's file.
    pub file_name: &'static str,
    /// Reads the file; errors are fine, panics are findings.
    pub read: fn(&Path),
}

/// Every target.
pub const TARGETS: &[Target] = &[
    Target { name: "evt3", file_name: "input.raw", read: |p| stream(p, Some(Format::Evt3)) },
    Target { name: "evt2", file_name: "input.raw", read: |p| stream(p, Some(Format::Evt2)) },
    Target { name: "sniff", file_name: "input", read: |p| stream(p, None) },
    Target { name: "dat", file_name: "input.dat", read: |p| stream(p, Some(Format::Dat)) },
    Target { name: "aedat4", file_name: "input.aedat4", read: |p| stream(p, Some(Format::Aedat4)) },
    Target { name: "aedat2", file_name: "input.aedat", read: |p| stream(p, Some(Format::Aedat2)) },
    Target { name: "dsec", file_name: "input.h5", read: |p| stream(p, Some(Format::Dsec)) },
    Target { name: "mvsec", file_name: "input.hdf5", read: |p| stream(p, Some(Format::Mvsec)) },
    Target { name: "monash", file_name: "input.h5", read: |p| stream(p, Some(Format::Monash)) },
    Target { name: "text", file_name: "input.txt", read: |p| stream(p, Some(Format::Text)) },
    Target { name: "nmnist", file_name: "input.bin", read: |p| stream(p, Some(Format::Nmnist)) },
    Target { name: "npy", file_name: "input.npy", read: |p| stream(p, Some(Format::Npy)) },
    Target { name: "npz", file_name: "input.npz", read: |p| stream(p, Some(Format::Npz)) },
    Target { name: "windows", file_name: "input.txt", read: windows },
    Target { name: "calib_txt", file_name: "calib.txt", read: |p| drop(evrecon_core::calib::CameraModel::from_file(p, Some((640, 480)))) },
    Target { name: "calib_yaml", file_name: "cam_to_cam.yaml", read: |p| drop(evrecon_core::calib::CameraModel::from_file(p, None)) },
    Target { name: "calib_toml", file_name: "intrinsics.toml", read: |p| drop(evrecon_core::calib::CameraModel::from_file(p, None)) },
    Target { name: "mesh_ply", file_name: "mesh.ply", read: mesh },
    Target { name: "mesh_obj", file_name: "mesh.obj", read: mesh },
    Target { name: "mesh_gltf", file_name: "mesh.gltf", read: mesh },
    Target { name: "mesh_glb", file_name: "mesh.glb", read: mesh },
    Target { name: "weights_safetensors", file_name: "weights.safetensors", read: weights },
    Target { name: "weights_pt", file_name: "weights.pt", read: weights },
    Target { name: "lora_adapter", file_name: "adapter_model.safetensors", read: lora },
    Target { name: "predictions", file_name: "predictions.safetensors", read: |p| drop(evrecon_export::predictions::read_predictions(p)) },
    Target { name: "vggt_npz", file_name: "predictions.npz", read: |p| drop(evrecon_export::predictions::read_vggt_npz(p, None)) },
    Target { name: "depth_prior", file_name: "prior.npy", read: |p| drop(evrecon_recon::baselines::DepthPrior::read(p)) },
    Target { name: "tum", file_name: "poses.txt", read: tum },
    Target { name: "settings", file_name: "run.toml", read: settings },
];

/// The target named `name`.
pub fn target(name: &str) -> Option<&'static Target> {
    TARGETS.iter().find(|t| t.name == name)
}

thread_local! {
    static SCRATCH: RefCell<Option<tempfile::TempDir>> = const { RefCell::new(None) };
}

/// Runs `target` on `data`: writes it to the scratch file and reads it.
pub fn run(target: &Target, data: &[u8]) {
    let path = scratch_path(target.file_name);
    // A fresh file each time, so a reader that memory-maps it never sees it shrink.
    let _ = std::fs::remove_file(&path);
    std::fs::File::create(&path).and_then(|mut f| f.write_all(data)).expect("write the fuzz input to the scratch directory");
    (target.read)(&path);
}

fn scratch_path(file_name: &str) -> PathBuf {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        // /dev/shm where there is one: libFuzzer runs millions of inputs through this file.
        let dir = s.get_or_insert_with(|| {
            let builder = tempfile::Builder::new().prefix("evrecon-fuzz-").tempdir_in("/dev/shm");
            builder.or_else(|_| tempfile::Builder::new().prefix("evrecon-fuzz-").tempdir()).expect("a scratch directory for fuzz inputs")
        });
        dir.path().join(file_name)
    })
}

/// Decodes the whole file in batches, as `inspect` and `reconstruct` do.
fn stream(path: &Path, format: Option<Format>) {
    let Ok(mut s) = events::open_with(path, &OpenOptions { format, batch_events: Some(4096), ..OpenOptions::default() }) else { return };
    let mut batch = EventBatch::default();
    while let Ok(true) = s.next_batch(&mut batch) {}
}

/// Cuts a text recording into 50 ms windows, as `frames` and `reconstruct` do: the work must
/// be bounded by the events, not by their timestamps.
fn windows(path: &Path) {
    let Ok(s) = events::open_with(path, &OpenOptions { format: Some(Format::Text), ..OpenOptions::default() }) else { return };
    let mut windows = Windows::new(s, WindowSchedule::FixedRate { length_us: 50_000, start_us: None, end_us: None });
    while let Some(Ok(_)) = windows.next() {}
}

fn mesh(path: &Path) {
    let _ = evrecon_core::mesh::TriangleMesh::read_vertices(path);
}

/// Opens a checkpoint and loads the tiny network from it (shapes checked against the config).
fn weights(path: &Path) {
    let Ok(ckpt) = evrecon_model::weights::Checkpoint::open(path) else { return };
    let _ = evrecon_model::Vggt::new(evrecon_model::VggtConfig::tiny(), &ckpt, &candle_core::Device::Cpu);
}

fn lora(path: &Path) {
    let _ = evrecon_model::weights::LoraAdapter::load(path, &candle_core::Device::Cpu);
}

fn tum(path: &Path) {
    let text = String::from_utf8_lossy(&std::fs::read(path).unwrap_or_default()).into_owned();
    let _ = evrecon_core::geometry::parse_tum(&text);
}

/// The reconstruction settings tables of a `run.toml`, parsed and range-checked.
#[derive(serde::Deserialize)]
struct SettingsTables {
    align: Option<evrecon_recon::align::AlignOptions>,
    loops: Option<evrecon_recon::loops::LoopOptions>,
    fusion: Option<evrecon_recon::fusion::FusionOptions>,
    tsdf: Option<evrecon_recon::tsdf::TsdfOptions>,
}

fn settings(path: &Path) {
    let text = String::from_utf8_lossy(&std::fs::read(path).unwrap_or_default()).into_owned();
    let Ok(tables) = toml::from_str::<SettingsTables>(&text) else { return };
    let _ = tables.align.map(|a| a.validate());
    let _ = tables.loops.map(|l| l.validate());
    let _ = tables.fusion.map(|f| f.validate());
    let _ = tables.tsdf.map(|t| t.validate());
}
