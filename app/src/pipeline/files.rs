//! The frames stage without a network (`--predictions`): a previous run's
//! predictions.safetensors, VGGT demo `.npz` chunks or depth folders, chained as network
//! chunks are.

use std::path::{Path, PathBuf};

use evrecon_core::geometry::FrameGeometry;
use evrecon_export::depth_folder::read_depth_folder;
use evrecon_export::predictions::{PointMapData, read_predictions, read_vggt_npz};
use evrecon_recon::align::{ChunkChainer, LinkReport};
use evrecon_recon::poses::PoseSource;

use super::poses::{ChunkPoses, choose_poses, settle_pose_source};
use super::settings::Settings;
use crate::error::user_error;

/// A `--predictions` path that is one chunk of a chained run (a VGGT .npz or a depth folder),
/// not a whole scene (our predictions.safetensors).
pub fn is_chunk_input(p: &Path) -> bool {
    p.is_dir() || p.extension().is_some_and(|e| e.eq_ignore_ascii_case("npz"))
}

/// Reads `--frame-times`: one integer time in microseconds per non-empty line.
pub fn read_frame_times(path: &Path) -> anyhow::Result<Vec<i64>> {
    let text = std::fs::read_to_string(path).map_err(|e| user_error(format!("{}: {e}", path.display())))?;
    text.lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty())
        .map(|(i, l)| {
            l.trim().parse::<i64>().map_err(|_| user_error(format!("{}: line {}: {:?} is not a time in microseconds", path.display(), i + 1, l.trim())))
        })
        .collect()
}

/// The image COLMAP gets for a frame: its colours, or (a file without any) its inverse depth
/// as grey, so that the model stays complete and a viewer shows something true.
pub fn frame_image(f: &FrameGeometry) -> Vec<u8> {
    if let Some(c) = &f.colors {
        return c.iter().flatten().copied().collect();
    }
    let inv: Vec<f32> = f.depth.iter().map(|d| if *d > 0.0 && d.is_finite() { 1.0 / d } else { 0.0 }).collect();
    let max = inv.iter().copied().fold(0f32, f32::max).max(1e-12);
    inv.iter().flat_map(|v| [(v / max * 255.0).round() as u8; 3]).collect()
}

/// What reading predictions files made.
pub struct FilesRun {
    /// The checks of every link between consecutive chunks.
    pub links: Vec<LinkReport>,
    /// Where each chunk's cameras came from.
    pub poses: Vec<ChunkPoses>,
    /// Chunks read (a predictions.safetensors counts as one).
    pub chunks: usize,
    /// The frames' size, WIDTH x HEIGHT.
    pub net_size: [u32; 2],
}

/// Geometry from `--predictions`: one evrecon predictions.safetensors (already one aligned
/// scene: its frames go to `keep` as they are), or VGGT .npz chunks chained as network chunks
/// are (shared frames found by equal frame times, else `--overlap`), each through `--poses`.
pub fn from_prediction_files(
    files: &[PathBuf],
    times: Option<&[i64]>,
    s: &Settings,
    warnings: &mut Vec<String>,
    keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<FilesRun> {
    if !files.iter().any(|p| is_chunk_input(p)) {
        return whole_scene(files, times, keep);
    }
    if let Some(p) = files.iter().find(|p| !is_chunk_input(p)) {
        return Err(user_error(format!(
            "{}: chunks must all be .npz files or depth folders (a predictions.safetensors is a whole scene: give it alone)",
            p.display()
        )));
    }
    if times.is_none() && !files.iter().all(|p| p.is_dir()) {
        warnings.push(format!("--predictions without --frame-times: frames are timed by index x {} ms, which no ground truth matches", s.window_ms));
    }
    let (chunks, net_size) = load_chunks(files, times, s)?;
    chain_chunks(chunks, s, keep, net_size)
}

/// One predictions.safetensors: a whole scene, its frames as they are.
fn whole_scene(files: &[PathBuf], times: Option<&[i64]>, keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>) -> anyhow::Result<FilesRun> {
    let [file] = files else {
        return Err(user_error("--predictions: give one predictions.safetensors (a whole scene), or .npz chunks / depth folders"));
    };
    if times.is_some() {
        return Err(user_error("--frame-times: a predictions.safetensors carries its frame times"));
    }
    let (frames, _) = read_predictions(file).map_err(|e| user_error(e.to_string()))?;
    let first = frames.first().map(|f| [f.camera.width, f.camera.height]).unwrap_or_default();
    for f in frames {
        let image = frame_image(&f);
        keep(f, &image)?;
    }
    Ok(FilesRun { links: Vec::new(), poses: Vec::new(), chunks: 1, net_size: first })
}

/// One chunk file, read and numbered into the run's frames.
struct LoadedChunk {
    file: PathBuf,
    frames: Vec<FrameGeometry>,
    /// Its point maps (a VGGT .npz with world points; a depth folder has none).
    maps: Option<Vec<PointMapData>>,
    /// Frames it shares with the chunk before it.
    shared: usize,
}

/// Reads every chunk file, gives each frame its time (`--frame-times`, a depth folder's
/// pose times, else index x window) and its index in the run (shared frames keep the index
/// they had in the chunk before). Returns the chunks and the frames' size.
fn load_chunks(files: &[PathBuf], times: Option<&[i64]>, s: &Settings) -> anyhow::Result<(Vec<LoadedChunk>, [u32; 2])> {
    let (mut next_time, mut first_index) = (0usize, 0usize);
    let mut previous: Vec<(usize, i64)> = Vec::new(); // (index, time) of the last chunk's frames
    let mut net_size = [0u32; 2];
    let window_us = (s.window_ms * 1000.0).round() as i64;
    let mut loaded = Vec::new();
    for file in files {
        let (mut frames, maps, file_times) = if file.is_dir() {
            let frames = read_depth_folder(file).map_err(|e| user_error(e.to_string()))?;
            let t = frames.iter().map(|f| f.t_us).collect();
            (frames, None, Some(t))
        } else {
            let (frames, maps) = read_vggt_npz(file, None).map_err(|e| user_error(e.to_string()))?;
            (frames, maps, None)
        };
        let n = frames.len();
        // The file's own times: the next n of --frame-times, else a depth folder's pose times.
        let own: Option<Vec<i64>> = match times {
            Some(t) => {
                let slice = t.get(next_time..next_time + n).ok_or_else(|| {
                    user_error(format!("--frame-times holds {} times; {} needs {} more from line {}", t.len(), file.display(), n, next_time + 1))
                })?;
                next_time += n;
                Some(slice.to_vec())
            }
            None => file_times,
        };
        if let Some(t) = &own
            && let Some(k) = (1..t.len()).find(|&k| t[k] <= t[k - 1])
        {
            return Err(user_error(format!(
                "--frame-times: the times of {} are not increasing ({} then {} at its frames {} and {})",
                file.display(),
                t[k - 1],
                t[k],
                k - 1,
                k
            )));
        }
        let shared = shared_frames(&previous, own.as_deref(), n, s.overlap);
        let start_of_shared = previous.len() - shared;
        if !previous.is_empty() && shared == 0 {
            return Err(user_error(format!(
                "{}: shares no frame with the previous file (equal --frame-times, or --overlap): chunks cannot be chained without shared frames",
                file.display()
            )));
        }
        for (k, f) in frames.iter_mut().enumerate() {
            f.index = if k < shared { previous[start_of_shared + k].0 } else { first_index + k - shared };
            f.t_us = own.as_ref().map_or(f.index as i64 * window_us, |t| t[k]);
        }
        first_index += n - shared;
        previous = frames.iter().map(|f| (f.index, f.t_us)).collect();
        net_size = frames.first().map(|f| [f.camera.width, f.camera.height]).unwrap_or(net_size);
        loaded.push(LoadedChunk { file: file.clone(), frames, maps, shared });
    }
    if let Some(t) = times
        && next_time != t.len()
    {
        return Err(user_error(format!("--frame-times holds {} times but the files have {next_time} frames", t.len())));
    }
    Ok((loaded, net_size))
}

/// Frames a chunk of `n` shares with the one before (`previous`: its frames' indices and
/// times): the longest tail of the previous chunk whose times begin this one, else
/// `--overlap`.
fn shared_frames(previous: &[(usize, i64)], own: Option<&[i64]>, n: usize, overlap: usize) -> usize {
    match (own, previous.is_empty()) {
        (_, true) => 0,
        (Some(t), false) => (1..=previous.len().min(n)).rev().find(|&k| previous[previous.len() - k..].iter().zip(t).all(|((_, p), q)| p == q)).unwrap_or(0),
        (None, false) => overlap.min(n.saturating_sub(1)).min(previous.len()),
    }
}

/// Poses each chunk (`--poses`) and chains it onto the ones before, as network chunks are.
fn chain_chunks(
    mut loaded: Vec<LoadedChunk>,
    s: &Settings,
    keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>,
    net_size: [u32; 2],
) -> anyhow::Result<FilesRun> {
    let mut chainer = ChunkChainer::new(s.align.clone());
    let mut poses = Vec::new();
    let mut pose_source = s.poses;
    let count = loaded.len();
    for k in 0..count {
        let next_shared = loaded.get(k + 1).map_or(0, |l| l.shared);
        let LoadedChunk { file, frames, maps, .. } =
            std::mem::replace(&mut loaded[k], LoadedChunk { file: PathBuf::new(), frames: Vec::new(), maps: None, shared: 0 });
        let (frames, report) = match &maps {
            Some(m) => choose_poses(frames, m, pose_source, &s.align),
            None => {
                if s.poses == PoseSource::PointMap {
                    return Err(user_error(format!(
                        "{}: --poses point-map needs world_points and world_points_conf in the file (a depth folder has none)",
                        file.display()
                    )));
                }
                // Without point maps auto weighs the head against ICP only.
                choose_poses(frames, &[], pose_source, &s.align)
            }
        };
        pose_source = settle_pose_source(pose_source, &report);
        poses.push(report);
        for f in chainer.push(frames, next_shared).map_err(|e| user_error(format!("{}: {e}", file.display())))? {
            let image = frame_image(&f);
            keep(f, &image)?;
        }
    }
    for f in chainer.finish() {
        let image = frame_image(&f);
        keep(f, &image)?;
    }
    Ok(FilesRun { links: std::mem::take(&mut chainer.links), poses, chunks: count, net_size })
}
