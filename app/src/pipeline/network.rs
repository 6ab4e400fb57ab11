//! The network stage: the recording streamed through windows, event frames and network
//! chunks, each chunk posed (`--poses`) and chained onto the ones before it as it comes.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::Context;
use candle_core::Tensor;
use evrecon_core::calib::{CameraModel, InputMapping};
use evrecon_core::events::{EventStream, Geometry};
use evrecon_core::geometry::FrameGeometry;
use evrecon_core::repr::{EventFrame, FrameBuilder, GapPolicy, PixelMap, WindowSchedule, Windows};
use evrecon_export::predictions::PointMapData;
use evrecon_model::Vggt;
use evrecon_model::geometry::PredictedCamera;
use evrecon_recon::align::ChunkChainer;

use super::poses::{choose_poses, settle_pose_source};
use super::progress::Progress;
use super::settings::{InputAblation, PointsSource, Settings};
use super::{FramesRun, ImageSource, Stopwatch};
use crate::error::user_error;

/// A recording opened for the network: its events, the camera model that maps its pixels
/// (`None`: an ideal pinhole over the sensor) and how stretches without events are read.
pub struct EventInput {
    /// The events.
    pub stream: EventStream,
    /// The sensor size, WIDTH x HEIGHT.
    pub sensor: (u32, u32),
    /// The calibrated camera, if any.
    pub camera: Option<CameraModel>,
    /// What a gap in the recording does.
    pub gap_policy: GapPolicy,
}

impl EventInput {
    /// The input for `stream`: its camera from the calibration file `calib` if given, else
    /// `known` (a simulator folder's intrinsics). The stream must know its sensor size.
    pub fn new(stream: EventStream, calib: Option<&Path>, known: Option<CameraModel>, gap_policy: GapPolicy) -> anyhow::Result<Self> {
        let g = stream
            .info()
            .geometry
            .ok_or_else(|| user_error(format!("{}: the file does not give the sensor size; pass --sensor WIDTHxHEIGHT", stream.info().path.display())))?;
        let sensor = (g.width as u32, g.height as u32);
        let camera = match calib {
            Some(p) => Some(CameraModel::from_file(p, Some(sensor))?),
            None => known,
        };
        Ok(EventInput { stream, sensor, camera, gap_policy })
    }
}

/// The settings the network cannot run with: input that is not 3-channel frames, chunks longer
/// than the model's frame-time embedding knows.
fn check_model_takes(s: &Settings, model: &Vggt) -> anyhow::Result<()> {
    if s.repr.channels() != 3 {
        return Err(user_error(format!("--repr {}: the network takes 3-channel frames (tencode or tencode-raw)", s.repr.name())));
    }
    let known_frames = model.config.aggregator.frame_time_embed;
    if known_frames > 0 && s.chunk > known_frames {
        return Err(user_error(format!(
            "--chunk {}: this model knows the times of at most {known_frames} frames in a sequence (aggregator.frame_time_embed); give --chunk {known_frames} or fewer",
            s.chunk
        )));
    }
    Ok(())
}

/// Streams the recording through windows, event frames and network chunks, chaining the
/// chunks as they come; each frame, once aligned, goes to `keep` with the event frame image
/// it was predicted from.
pub fn run_network(
    s: &Settings,
    events: EventInput,
    model: &Vggt,
    progress: &dyn Progress,
    clock: &mut Stopwatch,
    warnings: &mut Vec<String>,
    keep: &mut dyn FnMut(FrameGeometry, &[u8]) -> anyhow::Result<()>,
) -> anyhow::Result<FramesRun> {
    let representation = s.repr;
    check_model_takes(s, model)?;
    let EventInput { mut stream, sensor, camera, gap_policy } = events;
    let patch = model.config.patch_size as u32;
    let (width, height) = match &s.resolution {
        Some(r) => {
            let g = Geometry::parse(r).ok_or_else(|| user_error(format!("--resolution {r:?} is not WIDTHxHEIGHT")))?;
            (g.width as u32, g.height as u32)
        }
        None => model.config.input_size(sensor.0, sensor.1),
    };
    if width % patch != 0 || height % patch != 0 {
        return Err(user_error(format!("--resolution {width}x{height}: both sides must be multiples of the patch size {patch}")));
    }
    let mapping = InputMapping::cover(sensor.0, sensor.1, width, height);
    let map: PixelMap = mapping.pixel_map(sensor.0, sensor.1, camera.as_ref());
    if let Some(t) = s.t_start {
        stream.seek(t)?;
    }
    let window_us = (s.window_ms * 1000.0).round() as i64;
    let schedule = WindowSchedule::FixedRate { length_us: window_us, start_us: s.t_start, end_us: s.t_end };
    let mut builder = FrameBuilder::new(representation, map);
    let mut windows = Windows::new(stream, schedule).with_gap_policy(gap_policy);
    let mut chainer = ChunkChainer::new(s.align.clone());
    let mut pose_reports = Vec::new();
    let mut pose_source = s.poses;
    let mut buffer: Vec<EventFrame> = Vec::new();
    let mut first_index = 0usize;
    // Event frame images by frame index, until their frame leaves the chainer.
    let mut images: BTreeMap<usize, Vec<u8>> = BTreeMap::new();
    let mut windows_seen = 0usize;
    let mut chunks = 0usize;
    let mut pending_new = 0usize;
    let mut events = 0u64;
    let bar = progress.stage("frames", None);
    let mut emit = |frames: Vec<FrameGeometry>, images: &mut BTreeMap<usize, Vec<u8>>| -> anyhow::Result<()> {
        for f in frames {
            let image = images.remove(&f.index).expect("every frame has its event image");
            keep(f, &image)?;
        }
        Ok(())
    };
    let mut run_chunk =
        |buffer: &[EventFrame], first: usize, next_overlap: usize, images: &mut BTreeMap<usize, Vec<u8>>, clock: &mut Stopwatch| -> anyhow::Result<()> {
            clock.lap("event_frames");
            let (raw, points) = predict_chunk(model, buffer, first, width, height, s.points == PointsSource::PointHead, s.input_ablation)?;
            clock.lap("network");
            let (geoms, report) = choose_poses(raw, &points, pose_source, &s.align);
            pose_source = settle_pose_source(pose_source, &report);
            pose_reports.push(report);
            clock.lap("poses");
            let aligned = chainer.push(geoms, next_overlap)?;
            clock.lap("alignment");
            emit(aligned, images)
        };
    while let Some(window) = windows.next_window()? {
        let frame = builder.build(&window.events, window.t_start_us, window.t_end_us);
        events += frame.events as u64;
        images.insert(windows_seen, frame.to_rgb8());
        windows_seen += 1;
        buffer.push(frame);
        pending_new += 1;
        bar.set_position(windows_seen as u64);
        if buffer.len() == s.chunk {
            bar.set_message(format!("network chunk {}", chunks + 1));
            run_chunk(&buffer, first_index, s.overlap, &mut images, clock)?;
            chunks += 1;
            let drop = s.chunk - s.overlap;
            buffer.drain(..drop);
            first_index += drop;
            pending_new = 0;
        }
    }
    if pending_new > 0 {
        if chunks > 0 && buffer.len() < 3 {
            warnings.push(format!("the last chunk has only {} frames", buffer.len()));
        }
        bar.set_message(format!("network chunk {}", chunks + 1));
        run_chunk(&buffer, first_index, 0, &mut images, clock)?;
        chunks += 1;
    }
    drop(bar);
    let links = std::mem::take(&mut chainer.links);
    emit(chainer.finish(), &mut images)?;
    let cropped = builder.dropped_outside;
    warnings.extend(damage_warnings(&windows));
    Ok(FramesRun {
        links,
        poses: pose_reports,
        events,
        events_outside_frame: cropped,
        chunks,
        sensor: Some([sensor.0, sensor.1]),
        network_input: Some([width, height]),
        images: ImageSource::Stored,
    })
}

/// One network pass over a chunk of event frames: per frame, depth, confidence and camera
/// (with `point_head`, depth = z of the point map in the frame's predicted camera and the
/// point map's confidence), and per frame the point map with its confidence.
pub fn predict_chunk(
    model: &Vggt,
    frames: &[EventFrame],
    first: usize,
    width: u32,
    height: u32,
    point_head: bool,
    ablation: InputAblation,
) -> anyhow::Result<(Vec<FrameGeometry>, Vec<PointMapData>)> {
    let (w, h) = (width as usize, height as usize);
    let mut data = Vec::with_capacity(frames.len() * 3 * w * h);
    for (k, f) in frames.iter().enumerate() {
        let start = data.len();
        data.extend_from_slice(&f.data);
        match ablation {
            InputAblation::None => {}
            InputAblation::Zero => data[start..].fill(0.0),
            // Seeded by the frame's index: a frame gets the same permutation in every chunk.
            InputAblation::Shuffle => evrecon_recon::baselines::shuffle_pixels(&mut data[start..], w * h, (first + k) as u64),
        }
    }
    let images = Tensor::from_vec(data, (frames.len(), 3, h, w), model.device())?;
    let p = model.forward(&images, false)?;
    let s = frames.len();
    let depth: Vec<f32> = p.depth.flatten_all()?.to_vec1()?;
    let point_conf: Vec<f32> = p.world_points_conf.flatten_all()?.to_vec1()?;
    let conf: Vec<f32> = if point_head { point_conf.clone() } else { p.depth_conf.flatten_all()?.to_vec1()? };
    let points: Vec<f32> = p.world_points.flatten_all()?.to_vec1()?;
    let enc: Vec<f32> = p.pose_enc_list.last().context("no pose encoding")?.flatten_all()?.to_vec1()?;
    let px = w * h;
    let mut out = Vec::with_capacity(s);
    for (k, f) in frames.iter().enumerate() {
        let e: [f32; 9] = enc[k * 9..k * 9 + 9].try_into().expect("9 values");
        let cam = PredictedCamera::from_encoding(&e, h, w)
            .ok_or_else(|| user_error(format!("the network predicted an invalid camera for frame {} (pose encoding {e:?}, a field of view must be in (0, pi)): the model does not fit this input; an RGB model (VGGT-1B, a train-teacher run) needs an event student (evrecon distill) for event frames", first + k)))?;
        let d: Vec<f32> = if point_head {
            (0..px)
                .map(|i| {
                    let o = (k * px + i) * 3;
                    let xw = nalgebra::Point3::new(points[o] as f64, points[o + 1] as f64, points[o + 2] as f64);
                    (cam.cam_from_world * xw).z as f32
                })
                .collect()
        } else {
            depth[k * px..(k + 1) * px].to_vec()
        };
        if d.iter().any(|v| !v.is_finite()) {
            anyhow::bail!("the network's depth for frame {} has non-finite values (broken weights?)", first + k);
        }
        out.push(FrameGeometry {
            index: first + k,
            t_us: f.t_end_us,
            camera: cam.intrinsics,
            cam_from_world: cam.cam_from_world,
            depth: d,
            confidence: conf[k * px..(k + 1) * px].to_vec(),
            colors: Some(f.to_rgb8().chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect()),
        });
    }
    let maps = (0..s)
        .map(|k| PointMapData {
            points: points[k * px * 3..(k + 1) * px * 3].chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect(),
            confidence: point_conf[k * px..(k + 1) * px].to_vec(),
        })
        .collect();
    Ok((out, maps))
}

/// What the read policy let through, once the windows are read: the stretches without events
/// that `--skip-gaps` skipped and where the recording is cut off.
pub fn damage_warnings(windows: &Windows) -> Vec<String> {
    let mut out = Vec::new();
    let gaps = windows.gaps();
    if let Some(&(from, to)) = gaps.first() {
        let total: f64 = gaps.iter().map(|(a, b)| (*b as f64 - *a as f64) / 1e6).sum();
        out.push(format!("--skip-gaps skipped {} stretch(es) without events, {total:.1} s in all (the first from t = {from} us to {to} us)", gaps.len()));
    }
    if let Some(t) = windows.stream().truncation() {
        let file = windows.stream().info().path.display();
        out.push(format!("{file}: the recording is cut off ({t}); the events before the cut were used (--strict: an error)"));
    }
    out
}
