//! `evrecon simulate`: a synthetic recording with ground truth.

use evrecon_sim::{self as sim, EventsFormat, SceneKind, SimConfig};

use crate::cli::SimulateArgs;
use crate::output::StagedDir;
use crate::{progress, user_error};

/// Entry point of `evrecon simulate`.
pub fn simulate(args: SimulateArgs, quiet: bool) -> anyhow::Result<()> {
    let scene = match args.scene.as_str() {
        "street" => SceneKind::Street,
        "orbit" => SceneKind::Orbit,
        "room" => SceneKind::Room,
        "clutter" => SceneKind::Clutter,
        "random" => SceneKind::Random,
        "street-v1" | "street_v1" => SceneKind::StreetV1,
        "orbit-v1" | "orbit_v1" => SceneKind::OrbitV1,
        "edge" => SceneKind::Edge,
        file => {
            let p = std::path::PathBuf::from(file);
            if !p.is_file() {
                return Err(user_error(format!("--scene {file:?}: not street, orbit, room, clutter, random, street-v1, orbit-v1 or a mesh file")));
            }
            SceneKind::Mesh(p)
        }
    };
    let mut config = SimConfig::new(scene, args.seed, args.duration);
    if args.randomize_sensor {
        config = config.randomize_sensor();
    }
    if let Some(g) = crate::cli::renamed(&args.sensor, &args.resolution_renamed, "--sensor", "--resolution")? {
        config = config.with_resolution(g.width as u32, g.height as u32);
    }
    if let Some(c) = args.contrast {
        if !(c > 0.0 && c < 5.0) {
            return Err(user_error(format!("--contrast {c} must be in (0, 5)")));
        }
        config.events.c_pos = c;
        config.events.c_neg = c;
    }
    if !(args.shake_deg >= 0.0 && args.shake_deg <= 10.0) {
        return Err(user_error(format!("--shake-deg {} must be in [0, 10]", args.shake_deg)));
    }
    config.motion = args.motion;
    config.frame_rate_hz = args.fps;
    config.trajectory_file = args.trajectory.clone();
    config.shake_rad = args.shake_deg.to_radians();
    if args.events_format == EventsFormat::H5 && !cfg!(feature = "hdf5") {
        return Err(user_error(
            "--events-format h5 needs evrecon built with the `hdf5` feature (cargo build --features hdf5, with apt libhdf5-dev); use raw or txt",
        ));
    }
    config.events_format = args.events_format;
    let staged = StagedDir::create(&args.out, args.force)?;
    let bar = progress::counter(quiet, "ms simulated");
    // Bad settings exit 2 and a failed write 1: the error says which (`SimError::is_user_error`).
    let summary = sim::simulate(&config, staged.path(), |t| bar.set_position((t * 1000.0) as u64))?;
    bar.finish_and_clear();
    let out = staged.commit()?;
    if !quiet {
        println!("{} events, {} frames ({} renders, {} triangles) -> {}", summary.events, summary.frames, summary.renders, summary.triangles, out.display());
    }
    Ok(())
}
