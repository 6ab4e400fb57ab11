//! `evrecon frames`: a recording as event frames (PNGs and one safetensors tensor).

use anyhow::Context;
use evrecon_core::calib::{CameraModel, InputMapping};
use evrecon_core::repr::{FrameBuilder, PixelMap, WindowSchedule, Windows};
use evrecon_core::tensor_file::FrameTensorWriter;
use tracing::{info, warn};

use crate::cli::FramesArgs;
use crate::output::StagedDir;
use crate::{progress, user_error};

/// Reads `t_us ...` lines (first column, integer microseconds or decimal seconds).
fn read_frame_times(path: &std::path::Path) -> anyhow::Result<Vec<i64>> {
    let text = std::fs::read_to_string(path).map_err(|e| user_error(format!("{}: {e}", path.display())))?;
    let mut times = Vec::new();
    for (i, line) in text.lines().enumerate() {
        let Some(tok) = line.split_whitespace().next() else { continue };
        if tok.starts_with('#') {
            continue;
        }
        let t = if tok.contains('.') { tok.parse::<f64>().map(|s| (s * 1e6).round() as i64).ok() } else { tok.parse::<i64>().ok() };
        times.push(t.ok_or_else(|| user_error(format!("{}: line {}: {tok:?} is not a time", path.display(), i + 1)))?);
    }
    if times.windows(2).any(|w| w[1] < w[0]) {
        return Err(user_error(format!("{}: frame times are not ascending", path.display())));
    }
    Ok(times)
}

/// Entry point of `evrecon frames`.
pub fn frames(args: FramesArgs, quiet: bool) -> anyhow::Result<()> {
    let representation = args.repr;
    // Windows are whole microseconds: a length that rounds to 0 would never advance.
    if !((0.001..=3.6e6).contains(&args.window_ms)) {
        return Err(user_error(format!("--window-ms {}: must be a number of milliseconds in [0.001, 3600000]", args.window_ms)));
    }
    let window_us = (args.window_ms * 1000.0).round() as i64;
    let mut stream = args.input.open()?;
    let geometry = stream
        .info()
        .geometry
        .ok_or_else(|| user_error(format!("{}: the file does not give the sensor size; pass --sensor WIDTHxHEIGHT", args.input.file.display())))?;
    let sensor = (geometry.width as u32, geometry.height as u32);
    let camera = match &args.calib {
        Some(p) => Some(CameraModel::from_file(p, Some(sensor))?),
        None => None,
    };
    let (width, height) = args.resolution.map_or(sensor, |g| (g.width as u32, g.height as u32));
    let mapping = InputMapping::cover(sensor.0, sensor.1, width, height);
    let map = if camera.is_none() && (width, height) == sensor {
        PixelMap::identity(sensor.0 as usize, sensor.1 as usize)
    } else {
        mapping.pixel_map(sensor.0, sensor.1, camera.as_ref())
    };
    if let Some(t) = args.t_start {
        stream.seek(t)?;
    }
    let schedule = match &args.frame_times {
        Some(p) => WindowSchedule::EndingAt { length_us: window_us, frame_times_us: read_frame_times(p)? },
        None => WindowSchedule::FixedRate { length_us: window_us, start_us: args.t_start, end_us: args.t_end },
    };
    let staged = StagedDir::create(&args.out, args.force)?;
    let png_dir = staged.path().join("frames");
    if !args.no_png {
        std::fs::create_dir_all(&png_dir)?;
    }
    let mut builder = FrameBuilder::new(representation, map);
    let shape = [representation.channels(), height as usize, width as usize];
    let mut writer = FrameTensorWriter::create(&staged.path().join("frames.safetensors"), "frames", &shape)?;
    writer.set_metadata("representation", representation.name());
    writer.set_metadata("source", &args.input.file.display().to_string());
    writer.set_metadata("window_us", &window_us.to_string());
    if let Some(cam) = &camera {
        let out_cam = mapping.output_camera(cam, true);
        writer.set_metadata("intrinsics", &serde_json::to_string(&out_cam)?);
    }
    let bar = progress::counter(quiet, "frames");
    let mut windows = Windows::new(stream, schedule).with_gap_policy(args.input.read_policy.policy()?);
    let mut count = 0usize;
    while let Some(window) = windows.next_window()? {
        let frame = builder.build(&window.events, window.t_start_us, window.t_end_us);
        writer.push(&frame.data, &[("t_start_us", frame.t_start_us), ("t_end_us", frame.t_end_us), ("events", frame.events as i64)])?;
        if !args.no_png {
            let png = png_dir.join(format!("{:06}.png", window.index));
            image::save_buffer(&png, &frame.to_rgb8(), width, height, image::ColorType::Rgb8).with_context(|| format!("writing {}", png.display()))?;
        }
        count += 1;
        bar.set_position(count as u64);
    }
    bar.finish_and_clear();
    let stats = windows.stream().stats();
    for w in evrecon::pipeline::damage_warnings(&windows) {
        warn!("{w}");
    }
    writer.finish()?;
    let out = staged.commit()?;
    info!(frames = count, dropped_by_map = builder.dropped_outside, "frames written");
    if !quiet {
        println!(
            "{count} {} frames of {}x{} written to {} ({} events outside the frame, {} outside the sensor)",
            representation.name(),
            width,
            height,
            out.display(),
            builder.dropped_outside,
            stats.outside_sensor
        );
    }
    Ok(())
}
