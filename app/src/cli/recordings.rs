//! The flags of `inspect`, `frames` and `simulate`.

use std::path::PathBuf;

use clap::Args;
use evrecon_core::events::Geometry;
use evrecon_core::repr::Representation;
use evrecon_sim::EventsFormat;
use evrecon_sim::motion::Motion;

use super::InputArgs;

/// `evrecon inspect`.
#[derive(Debug, Args)]
pub struct InspectArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Print one JSON object instead of a table.
    #[arg(long)]
    pub json: bool,
}

/// `evrecon frames`.
#[derive(Debug, Args)]
pub struct FramesArgs {
    #[command(flatten)]
    pub input: InputArgs,
    /// Output folder (must not exist unless --force): frames/NNNNNN.png and frames.safetensors.
    #[arg(long, short)]
    pub out: PathBuf,
    /// Window length in milliseconds.
    #[arg(long, default_value_t = 50.0)]
    pub window_ms: f64,
    /// Event representation: tencode (from the 5-bin voxel grid; the model's input),
    /// tencode-raw, voxel (5 bins), histogram, stacked.
    #[arg(long, default_value = "tencode")]
    pub repr: Representation,
    /// Calibration file (ECD calib.txt, DSEC cam_to_cam.yaml, Kalibr yaml, COLMAP cameras.txt, evrecon TOML):
    /// events are undistorted through a lookup table before binning.
    #[arg(long)]
    pub calib: Option<PathBuf>,
    /// Frame size WIDTHxHEIGHT (e.g. 504x252, multiples of 14 for the network): the sensor is
    /// resized to cover it and centre-cropped. Default: the sensor size.
    #[arg(long, value_parser = super::parse_size)]
    pub resolution: Option<Geometry>,
    /// Windows ending at these timestamps (a text file, one time in microseconds per line,
    /// first column), instead of back-to-back windows.
    #[arg(long)]
    pub frame_times: Option<PathBuf>,
    /// Start time in microseconds (absolute, as the file's clock).
    #[arg(long)]
    pub t_start: Option<i64>,
    /// End time in microseconds (exclusive).
    #[arg(long)]
    pub t_end: Option<i64>,
    /// Skip the PNGs (write only the safetensors file).
    #[arg(long)]
    pub no_png: bool,
    /// Replace the output folder if it exists.
    #[arg(long)]
    pub force: bool,
}

/// `evrecon simulate`.
#[derive(Debug, Args)]
pub struct SimulateArgs {
    /// Scene: a procedural family (street, orbit, room, clutter; random draws one and every
    /// parameter from the seed), street-v1 / orbit-v1 (the first layouts, which the shipped
    /// samples were made from), or a mesh file (PLY / OBJ / glTF / GLB with vertex colours or
    /// a noise texture).
    #[arg(long, default_value = "street")]
    pub scene: String,
    /// Camera motion in a procedural scene: forward, sideways, turning, handheld, orbit or
    /// random (drawn from the seed); default: the family's own (street forward, orbit orbit,
    /// room handheld, clutter sideways; random: drawn).
    #[arg(long, value_parser = parse_motion)]
    pub motion: Option<Motion>,
    /// Seed of layout, textures, trajectory noise and sensor noise.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Seconds to simulate.
    #[arg(long, default_value_t = 2.0)]
    pub duration: f64,
    /// Output folder (must not exist unless --force).
    #[arg(long, short)]
    pub out: PathBuf,
    /// Sensor size WIDTHxHEIGHT (intrinsics scale with it); default 346x260, or drawn with
    /// --randomize-sensor.
    #[arg(long, value_parser = super::parse_size)]
    pub sensor: Option<Geometry>,
    /// The old name of --sensor here (elsewhere --resolution is the network's input size):
    /// accepted with a warning.
    #[arg(long = "resolution", hide = true, value_parser = super::parse_size)]
    pub resolution_renamed: Option<Geometry>,
    /// Draw the sensor from the seed: resolution (240x180, 346x260, 640x480), field of view
    /// (55-100 deg), contrast thresholds (0.1-0.5), threshold spread, refractory period and
    /// noise rates. --sensor and --contrast, when given, still win.
    #[arg(long)]
    pub randomize_sensor: bool,
    /// RGB / depth frame rate.
    #[arg(long, default_value_t = 20.0)]
    pub fps: f64,
    /// Event file: raw (EVT 3.0), txt (t x y p, seconds) or h5 (DSEC layout; needs the `hdf5` build feature).
    #[arg(long, default_value = "raw", value_parser = parse_events_format)]
    pub events_format: EventsFormat,
    /// Follow a TUM pose file (t tx ty tz qx qy qz qw, world-from-camera) instead of the
    /// scene's default path.
    #[arg(long)]
    pub trajectory: Option<PathBuf>,
    /// Mean contrast threshold (log intensity) for ON and OFF events (default 0.2).
    #[arg(long)]
    pub contrast: Option<f64>,
    /// Hand-held shake amplitude in degrees (0 = steady).
    #[arg(long, default_value_t = 0.23)]
    pub shake_deg: f64,
    /// Replace the output folder if it exists.
    #[arg(long)]
    pub force: bool,
}

/// `--motion`.
fn parse_motion(name: &str) -> Result<Motion, String> {
    Motion::parse(name).ok_or_else(|| format!("{name:?}: use forward, sideways, turning, handheld, orbit or random"))
}

/// `--events-format`.
fn parse_events_format(name: &str) -> Result<EventsFormat, String> {
    match name {
        "raw" => Ok(EventsFormat::Raw),
        "txt" => Ok(EventsFormat::Txt),
        "h5" => Ok(EventsFormat::H5),
        other => Err(format!("{other:?}: use raw, txt or h5")),
    }
}
