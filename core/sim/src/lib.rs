//! The event-camera simulator: procedural or loaded scenes, a camera trajectory, ray-cast
//! renders at an adaptive rate and the ESIM-style event model; writes a "simulator folder"
//! with events, RGB frames, metric depth, poses, intrinsics, the ground-truth mesh and the
//! settings that regenerate it.

pub mod bvh;
pub mod esim;
pub mod motion;
pub mod render;
pub mod scene;
pub mod trajectory;
pub mod world;

use std::io::Write;
use std::path::{Path, PathBuf};

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use esim::{EventModel, EventSimulator};
use evrecon_core::calib::{CameraModel, Distortion};
use evrecon_core::events::{EventBatch, Evt3Writer};
use evrecon_core::mesh::TriangleMesh;
use motion::Motion;
use scene::{Material, Pattern, SceneBuilder};
use trajectory::{CameraPath, Shake};
use world::Family;

/// Which scene to simulate.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum SceneKind {
    /// Street canyon: random width, facades, gaps, side streets, parked objects, poles, trees.
    Street,
    /// Objects on a ground plane with a ring of far objects, camera orbit.
    Orbit,
    /// Indoors: walls, floor, ceiling 3-12 m apart and furniture-like boxes and cylinders.
    Room,
    /// 30-200 random primitives at 0.5-30 m before a textured backdrop, on a ground plane.
    Clutter,
    /// A family and every parameter drawn from the seed.
    Random,
    /// The first street layout (fixed width, one facade row per side, 6 m/s drive): what the
    /// shipped samples and the first shipped model were made from.
    StreetV1,
    /// The first orbit layout (4-6 objects, a 3.2 m orbit): the shipped orbit sample's.
    OrbitV1,
    /// A mesh file (PLY/OBJ) seen from an orbit around its bounding box.
    Mesh(PathBuf),
    /// A textured plane with a vertical step edge, camera translating sideways (tests).
    Edge,
}

/// Output event file format.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "snake_case")]
pub enum EventsFormat {
    /// Prophesee EVT 3.0 (`events.raw`).
    Raw,
    /// Text `t x y p`, t in seconds (`events.txt`).
    Txt,
    /// DSEC-layout HDF5 (`events.h5`; needs the `hdf5-write` feature).
    H5,
}

/// Everything that defines a simulated recording (written as `scene.toml`).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SimConfig {
    /// The scene.
    pub scene: SceneKind,
    /// Seed for layout, textures, trajectory noise and sensor noise.
    pub seed: u64,
    /// Seconds.
    pub duration_s: f64,
    /// Sensor and intrinsics.
    pub camera: CameraModel,
    /// Event model.
    pub events: EventModel,
    /// RGB / depth frame rate.
    pub frame_rate_hz: f64,
    /// Hand-held shake amplitude (radians); 0 = none.
    pub shake_rad: f64,
    /// A TUM pose file to follow instead of the scene's default path.
    pub trajectory_file: Option<PathBuf>,
    /// How the camera moves in a procedural scene; `None` = the family's default.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub motion: Option<Motion>,
    /// Largest log-intensity change between renders (at the 99th percentile of pixels) as a
    /// fraction of the threshold.
    pub max_step_fraction: f64,
    /// Shortest interval between renders (microseconds): bounds the timing error of events
    /// from point-sampled texture edges.
    pub min_render_interval_us: i64,
    /// Longest interval between renders (microseconds); `None` = a quarter frame interval.
    pub max_render_interval_us: Option<i64>,
    /// Event file format.
    pub events_format: EventsFormat,
}

impl SimConfig {
    /// Defaults for a scene: DAVIS346-like 346 x 260 sensor, ~80 deg horizontal FoV, 20 Hz frames.
    pub fn new(scene: SceneKind, seed: u64, duration_s: f64) -> Self {
        // The v1 layouts keep the finer render steps they were made with (their textures are
        // point-sampled, so a step changes more pixels by more).
        let max_step_fraction = if matches!(scene, SceneKind::StreetV1 | SceneKind::OrbitV1) { 0.5 } else { 1.0 };
        SimConfig {
            scene,
            seed,
            duration_s,
            camera: CameraModel { width: 346, height: 260, fx: 206.0, fy: 206.0, cx: 172.5, cy: 129.5, distortion: Distortion::None },
            events: EventModel::default(),
            frame_rate_hz: 20.0,
            shake_rad: 0.004,
            trajectory_file: None,
            motion: None,
            max_step_fraction,
            min_render_interval_us: 250,
            max_render_interval_us: None,
            events_format: EventsFormat::Raw,
        }
    }

    /// The sensor presets `randomize_sensor` draws from (common event-camera sizes).
    pub const RESOLUTION_PRESETS: [(u32, u32); 3] = [(240, 180), (346, 260), (640, 480)];

    /// Draws the sensor from the seed for varied training data: a resolution preset, a
    /// horizontal field of view of 55-100 deg, ON / OFF thresholds of 0.1-0.5 (10 % apart at
    /// most), their per-pixel spread, the refractory period and the noise rates. The scene and
    /// path do not change (they have their own streams of the seed).
    pub fn randomize_sensor(mut self) -> Self {
        use rand::{Rng, SeedableRng};
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(self.seed ^ 0x7365_6e73_6f72);
        let (w, h) = Self::RESOLUTION_PRESETS[rng.random_range(0..Self::RESOLUTION_PRESETS.len())];
        let hfov = rng.random_range(55f64..100.0).to_radians();
        let f = w as f64 / 2.0 / (hfov / 2.0).tan();
        self.camera = CameraModel { width: w, height: h, fx: f, fy: f, cx: (w as f64 - 1.0) / 2.0, cy: (h as f64 - 1.0) / 2.0, distortion: Distortion::None };
        let c = rng.random_range(0.1..0.5);
        self.events.c_pos = c;
        self.events.c_neg = (c * rng.random_range(0.9..1.1)).clamp(0.1, 0.5);
        self.events.c_sigma = rng.random_range(0.0..0.05);
        self.events.refractory_us = rng.random_range(0..1000);
        self.events.shot_noise_hz = rng.random_range(0.0..2.0);
        self.events.leak_hz = rng.random_range(0.0..0.5);
        self
    }

    /// Changes the sensor size, scaling the intrinsics.
    pub fn with_resolution(mut self, width: u32, height: u32) -> Self {
        let s = width as f64 / self.camera.width as f64;
        self.camera = CameraModel {
            width,
            height,
            fx: self.camera.fx * s,
            fy: self.camera.fy * s,
            cx: (width as f64 - 1.0) / 2.0,
            cy: (height as f64 - 1.0) / 2.0,
            distortion: self.camera.distortion,
        };
        self
    }
}

/// What a simulation produced.
#[derive(Clone, Debug, Serialize)]
pub struct SimSummary {
    /// Events written.
    pub events: u64,
    /// Renders made (adaptive rate).
    pub renders: u64,
    /// RGB / depth frames written.
    pub frames: u64,
    /// Triangles of the scene.
    pub triangles: usize,
}

/// evrecon-sim's error: what went wrong simulating.
#[derive(Debug, thiserror::Error)]
pub enum SimError {
    /// Bad settings or inputs.
    #[error("{0}")]
    Config(String),
    /// Writing failed.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The error.
        source: std::io::Error,
    },
}

impl SimError {
    /// Whether the user can fix it (exit code 2 in the CLI): bad settings or inputs are
    /// theirs, an output that cannot be written is the machine's.
    pub fn is_user_error(&self) -> bool {
        matches!(self, SimError::Config(_))
    }

    /// What `cause`, if it is this crate's error or evrecon-core's, says about who can fix
    /// it; `None` for other crates' errors.
    pub fn user_fault(cause: &(dyn std::error::Error + 'static)) -> Option<bool> {
        match cause.downcast_ref::<SimError>() {
            Some(e) => Some(e.is_user_error()),
            None => evrecon_core::Error::user_fault(cause),
        }
    }
}

fn io(path: &Path) -> impl Fn(std::io::Error) -> SimError + '_ {
    move |source| SimError::Io { path: path.to_path_buf(), source }
}

impl SceneKind {
    /// The procedural family this scene is, for a seed (`Random` draws one).
    pub fn family(&self, seed: u64) -> Option<Family> {
        match self {
            SceneKind::Street => Some(Family::Street),
            SceneKind::Orbit => Some(Family::Orbit),
            SceneKind::Room => Some(Family::Room),
            SceneKind::Clutter => Some(Family::Clutter),
            SceneKind::Random => Some(world::random_family(seed)),
            SceneKind::StreetV1 | SceneKind::OrbitV1 | SceneKind::Mesh(_) | SceneKind::Edge => None,
        }
    }
}

/// Builds the scene and the camera path of a config.
pub fn build(config: &SimConfig) -> Result<(scene::Scene, CameraPath), SimError> {
    let given = match &config.trajectory_file {
        Some(p) => {
            let text = std::fs::read_to_string(p).map_err(io(p))?;
            Some(CameraPath::from_tum(&text).map_err(|e| SimError::Config(format!("{}: {e}", p.display())))?)
        }
        None => None,
    };
    if let Some(family) = config.scene.family(config.seed) {
        let motion = match (config.motion, config.scene == SceneKind::Random) {
            (None, true) => Some(Motion::Random),
            (m, _) => m,
        };
        let w = world::build(family, config.seed, config.duration_s, motion, given);
        let scene = w.builder.build([0.85, 0.9, 1.0])?;
        return Ok((scene, w.path));
    }
    let (builder, default_path): (SceneBuilder, CameraPath) = match &config.scene {
        SceneKind::StreetV1 => {
            (scene::street(config.seed), CameraPath::Forward { speed: 6.0, height: 1.5, sway: 0.4, phase: (config.seed % 628) as f64 / 100.0 })
        }
        SceneKind::OrbitV1 => (
            scene::orbit(config.seed),
            CameraPath::Orbit { radius: 3.2, height: 1.6, target: [0.0, 0.0, 0.4], period: 8.0, phase: (config.seed % 628) as f64 / 100.0 },
        ),
        SceneKind::Mesh(path) => {
            let mesh = TriangleMesh::read(path).map_err(|e| SimError::Config(e.to_string()))?;
            let (mut lo, mut hi) = ([f32::MAX; 3], [f32::MIN; 3]);
            for v in &mesh.vertices {
                for k in 0..3 {
                    lo[k] = lo[k].min(v[k]);
                    hi[k] = hi[k].max(v[k]);
                }
            }
            let center = [0, 1, 2].map(|k| ((lo[k] + hi[k]) / 2.0) as f64);
            let size = (0..3).map(|k| (hi[k] - lo[k]) as f64).fold(0.0, f64::max).max(1e-3);
            let mut b = SceneBuilder::default();
            b.mesh(&mesh, Material { color: [0.9, 0.85, 0.8], pattern: Pattern::Noise { scale: (size / 20.0) as f32 }, seed: config.seed as u32 });
            let path = match config.motion {
                None => CameraPath::Orbit { radius: 1.6 * size, height: center[2] + 0.6 * size, target: center, period: 10.0, phase: 0.0 },
                Some(Motion::Orbit) => {
                    let target = nalgebra::Point3::from(center);
                    // The orbit's own circle is the free space (it is not clamped in x, y).
                    let stage = motion::Stage {
                        start: target + nalgebra::Vector3::new(1.6 * size, 0.0, 0.6 * size),
                        heading: std::f64::consts::FRAC_PI_2,
                        free_lo: target - nalgebra::Vector3::repeat(2.0 * size),
                        free_hi: target + nalgebra::Vector3::repeat(2.0 * size),
                        speed: std::f64::consts::TAU * 1.6 * size / 10.0,
                        orbit_target: target,
                        orbit_radius: 1.6 * size,
                    };
                    motion::generate(Motion::Orbit, &stage, config.duration_s, config.seed)
                }
                Some(m) => {
                    return Err(SimError::Config(format!(
                        "--motion {}: a mesh scene knows no free space to move in; use --motion orbit or a --trajectory file",
                        m.name()
                    )));
                }
            };
            (b, path)
        }
        SceneKind::Edge => {
            let mut b = SceneBuilder::default();
            // A plane at y = 4 m facing -y, step edge at x = 0.
            b.quad(
                [[-20.0, 4.0, -20.0], [-20.0, 4.0, 20.0], [20.0, 4.0, 20.0], [20.0, 4.0, -20.0]],
                Material { color: [1.0, 1.0, 1.0], pattern: Pattern::Step, seed: 0 },
            );
            let start = trajectory::look_at(nalgebra::Point3::new(-1.0, 0.0, 0.0), nalgebra::Point3::new(-1.0, 1.0, 0.0));
            let end = trajectory::look_at(nalgebra::Point3::new(1.0, 0.0, 0.0), nalgebra::Point3::new(1.0, 1.0, 0.0));
            (b, CameraPath::Samples(vec![(0.0, start), (config.duration_s.max(1e-3), end)]))
        }
        SceneKind::Street | SceneKind::Orbit | SceneKind::Room | SceneKind::Clutter | SceneKind::Random => unreachable!("procedural families handled above"),
    };
    if config.motion.is_some() && !matches!(config.scene, SceneKind::Mesh(_)) {
        return Err(SimError::Config("--motion applies to the procedural families (street, orbit, room, clutter, random) and meshes".into()));
    }
    let scene = builder.build([0.85, 0.9, 1.0])?;
    Ok((scene, given.unwrap_or(default_path)))
}

fn srgb8(c: f32) -> u8 {
    let c = c.clamp(0.0, 1.0);
    let s = if c <= 0.003_130_8 { 12.92 * c } else { 1.055 * c.powf(1.0 / 2.4) - 0.055 };
    (s * 255.0).round() as u8
}

/// Runs a simulation into `out` (an existing, empty folder); `progress(t_s)` is called after
/// every render.
pub fn simulate(config: &SimConfig, out: &Path, mut progress: impl FnMut(f64)) -> Result<SimSummary, SimError> {
    if !(config.duration_s > 0.0 && config.duration_s <= 3600.0) {
        return Err(SimError::Config(format!("duration {} s must be in (0, 3600]", config.duration_s)));
    }
    if !(config.frame_rate_hz > 0.0 && config.frame_rate_hz <= 1000.0) {
        return Err(SimError::Config(format!("frame rate {} Hz must be in (0, 1000]", config.frame_rate_hz)));
    }
    config.camera.validate(Path::new("simulator camera"), None).map_err(|e| SimError::Config(e.to_string()))?;
    let (scene, path) = build(config)?;
    let shake = (config.shake_rad > 0.0).then(|| Shake::new(config.shake_rad, config.seed));
    let cam = config.camera;
    let (w, h) = (cam.width as usize, cam.height as usize);
    let rays = render::pixel_rays(&cam);
    let model = config.events;
    let logs = |v: &render::View| -> Vec<f64> { v.rgb.iter().map(|&c| EventSimulator::log_intensity(&model, render::luminance(c))).collect() };

    std::fs::create_dir_all(out.join("frames")).map_err(io(out))?;
    std::fs::create_dir_all(out.join("depth")).map_err(io(out))?;
    let events_path = out.join(match config.events_format {
        EventsFormat::Raw => "events.raw",
        EventsFormat::Txt => "events.txt",
        EventsFormat::H5 => "events.h5",
    });
    #[cfg(not(feature = "hdf5-write"))]
    if config.events_format == EventsFormat::H5 {
        return Err(SimError::Config("HDF5 output needs evrecon built with the `hdf5` feature (cargo build --features hdf5; apt install libhdf5-dev)".into()));
    }
    let mut sink = EventSink::create(config.events_format, &events_path, &cam)?;

    let frame_dt_us = (1e6 / config.frame_rate_hz).round() as i64;
    let end_us = (config.duration_s * 1e6).round() as i64;
    let mut frames = FrameWriter::new(out, w, h);

    let t_of = |t_us: i64| t_us as f64 * 1e-6;
    let pose0 = path.pose(0.0, shake.as_ref());
    let view0 = render::render(&scene, &cam, &rays, &pose0);
    let mut esim = EventSimulator::new(model, w, logs(&view0), 0, config.seed);
    frames.save(&view0, 0, &pose0)?;
    let (mut t, mut renders, mut events) = (0i64, 1u64, 0u64);
    let min_dt = config.min_render_interval_us.max(1);
    let max_dt = config.max_render_interval_us.unwrap_or(frame_dt_us / 4).max(min_dt);
    let mut dt = max_dt;
    while t < end_us {
        let next_frame = frames.count as i64 * frame_dt_us;
        let mut step = dt.min(end_us - t);
        if next_frame > t && next_frame <= end_us {
            step = step.min(next_frame - t);
        }
        // `dt` is the step controller's interval; `step` may be cut shorter by the next frame
        // or the end. The controller learns only from its own decisions: fed back a step that
        // a frame boundary had cut to a few microseconds, it once shrank to 1 us and stayed
        // there (integer 3/2 growth of 1 is 1), and the simulation crawled at 1 us a render.
        let mut halved = false;
        let (view, pose, l) = loop {
            let pose = path.pose(t_of(t + step), shake.as_ref());
            let view = render::render(&scene, &cam, &rays, &pose);
            renders += 1;
            let l = logs(&view);
            let frac = esim.step_fraction(&l, 0.99);
            if frac > config.max_step_fraction && step > min_dt {
                step = (step / 2).max(min_dt);
                halved = true;
                continue;
            }
            if halved {
                dt = step.max(min_dt);
            } else if frac < 0.5 * config.max_step_fraction {
                // Grow again when the scene changes slowly.
                dt = (dt * 3 / 2).max(dt + 1).min(max_dt);
            }
            break (view, pose, l);
        };
        t += step;
        let batch = esim.advance(&l, t);
        events += batch.len() as u64;
        sink.write(&batch)?;
        if t == frames.count as i64 * frame_dt_us {
            frames.save(&view, t, &pose)?;
        }
        progress(t_of(t));
    }
    sink.finish()?;
    let write = |name: &str, text: &str| -> Result<(), SimError> {
        let p = out.join(name);
        std::fs::write(&p, text).map_err(io(&p))
    };
    write("frames.txt", &frames.frames_txt)?;
    write("poses.txt", &frames.poses_txt)?;
    write("intrinsics.toml", &toml::to_string(&cam).map_err(|e| SimError::Config(e.to_string()))?)?;
    write("scene.toml", &toml::to_string(config).map_err(|e| SimError::Config(e.to_string()))?)?;
    let mesh_path = out.join("mesh.ply");
    let mesh = ground_truth_mesh(&scene);
    let mut f = std::io::BufWriter::new(std::fs::File::create(&mesh_path).map_err(io(&mesh_path))?);
    mesh.write_ply(&mut f).map_err(io(&mesh_path))?;
    f.flush().map_err(io(&mesh_path))?;
    Ok(SimSummary { events, renders, frames: frames.count, triangles: scene.mesh.triangles.len() })
}

/// Where the simulated events go: `events.raw` (EVT3), `events.txt`, or DSEC-layout
/// `events.h5`.
struct EventSink {
    path: PathBuf,
    writer: EventWriter,
}

enum EventWriter {
    Raw(Evt3Writer<std::io::BufWriter<std::fs::File>>),
    Txt(std::io::BufWriter<std::fs::File>),
    #[cfg(feature = "hdf5-write")]
    H5(evrecon_core::events::DsecWriter),
}

impl EventSink {
    /// Creates the file (an H5 `format` needs the `hdf5-write` feature: checked by the caller).
    fn create(format: EventsFormat, path: &Path, cam: &CameraModel) -> Result<Self, SimError> {
        let open_file = || -> Result<std::io::BufWriter<std::fs::File>, SimError> {
            Ok(std::io::BufWriter::with_capacity(1 << 20, std::fs::File::create(path).map_err(io(path))?))
        };
        let writer = match format {
            EventsFormat::Raw => EventWriter::Raw(Evt3Writer::new(open_file()?, cam.width as u16, cam.height as u16).map_err(io(path))?),
            EventsFormat::Txt => EventWriter::Txt(open_file()?),
            #[cfg(feature = "hdf5-write")]
            EventsFormat::H5 => EventWriter::H5(evrecon_core::events::DsecWriter::create(path, cam.width as u16, cam.height as u16).map_err(io(path))?),
            #[cfg(not(feature = "hdf5-write"))]
            EventsFormat::H5 => unreachable!("rejected by the caller"),
        };
        Ok(EventSink { path: path.to_path_buf(), writer })
    }

    fn write(&mut self, b: &EventBatch) -> Result<(), SimError> {
        match &mut self.writer {
            EventWriter::Raw(wr) => wr.write_batch(b).map_err(io(&self.path)),
            #[cfg(feature = "hdf5-write")]
            EventWriter::H5(wr) => wr.write_batch(b).map_err(io(&self.path)),
            EventWriter::Txt(f) => {
                let mut s = String::with_capacity(b.len() * 24);
                for i in 0..b.len() {
                    s.push_str(&format!("{:.6} {} {} {}\n", b.t[i] as f64 * 1e-6, b.x[i], b.y[i], b.p[i]));
                }
                f.write_all(s.as_bytes()).map_err(io(&self.path))
            }
        }
    }

    fn finish(self) -> Result<(), SimError> {
        match self.writer {
            EventWriter::Raw(wr) => {
                wr.finish().map_err(io(&self.path))?;
            }
            EventWriter::Txt(mut f) => f.flush().map_err(io(&self.path))?,
            #[cfg(feature = "hdf5-write")]
            EventWriter::H5(wr) => wr.finish().map_err(io(&self.path))?,
        }
        Ok(())
    }
}

/// Writes the ground-truth frames (RGB PNG, depth as .npy metres and 16-bit PNG millimetres)
/// and collects frames.txt and poses.txt.
struct FrameWriter<'a> {
    out: &'a Path,
    width: usize,
    height: usize,
    frames_txt: String,
    poses_txt: String,
    /// Frames written so far.
    count: u64,
}

impl<'a> FrameWriter<'a> {
    fn new(out: &'a Path, width: usize, height: usize) -> Self {
        let poses_txt = String::from("# t tx ty tz qx qy qz qw (world-from-camera, t in seconds)\n");
        FrameWriter { out, width, height, frames_txt: String::new(), poses_txt, count: 0 }
    }

    fn save(&mut self, view: &render::View, t_us: i64, pose: &Isometry3<f64>) -> Result<(), SimError> {
        let (w, h, out) = (self.width, self.height, self.out);
        let name = format!("{:06}", self.count);
        let rgb: Vec<u8> = view.rgb.iter().flat_map(|c| c.map(srgb8)).collect();
        let png = out.join("frames").join(format!("{name}.png"));
        image::save_buffer(&png, &rgb, w as u32, h as u32, image::ColorType::Rgb8)
            .map_err(|e| SimError::Io { path: png.clone(), source: std::io::Error::other(e) })?;
        let npy = out.join("depth").join(format!("{name}.npy"));
        let mut f = std::io::BufWriter::new(std::fs::File::create(&npy).map_err(io(&npy))?);
        evrecon_core::sim_folder::write_npy_f32(&mut f, &view.depth, h, w).map_err(io(&npy))?;
        let mm: Vec<u16> = view.depth.iter().map(|&d| (d * 1000.0).round().clamp(0.0, 65535.0) as u16).collect();
        let dpng = out.join("depth").join(format!("{name}.png"));
        image::save_buffer(&dpng, bytemuck::cast_slice(&mm), w as u32, h as u32, image::ColorType::L16)
            .map_err(|e| SimError::Io { path: dpng.clone(), source: std::io::Error::other(e) })?;
        self.frames_txt.push_str(&format!("{t_us} frames/{name}.png\n"));
        self.poses_txt.push_str(&evrecon_core::geometry::tum_line(t_us, pose));
        self.count += 1;
        Ok(())
    }
}

/// The scene's mesh for mesh.ply, coloured by material (when it has no colours of its own)
/// so it reads in a viewer.
fn ground_truth_mesh(scene: &scene::Scene) -> TriangleMesh {
    let mut mesh = scene.mesh.clone();
    if mesh.colors.is_none() {
        let mut colors = vec![[200u8; 3]; mesh.vertices.len()];
        for (ti, tri) in mesh.triangles.iter().enumerate() {
            let m = scene.triangle_material[ti];
            if let Some(mat) = scene.materials.get(m as usize) {
                for &v in tri {
                    colors[v as usize] = mat.color.map(srgb8);
                }
            }
        }
        mesh.colors = Some(colors);
    }
    mesh
}
