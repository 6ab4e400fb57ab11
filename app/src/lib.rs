//! evrecon as a library: the reconstruction pipeline that `evrecon reconstruct` runs, stage by
//! stage ([`Reconstruction`]), with its typed [`Settings`], the evaluation against ground
//! truth and its baselines ([`evaluation`]), what training runs share ([`training`]), and the
//! error for input the user can fix ([`UserError`]). The `evrecon` binary on top only parses flags, opens the inputs,
//! draws progress and picks exit codes; a second front end (bindings, a service) calls this.
//!
//! ```no_run
//! use evrecon::pipeline::{ExportOptions, GeometryInput, Reconstruction, Settings, progress::NoProgress};
//! use evrecon_core::sim_folder::SimFolder;
//! # fn main() -> anyhow::Result<()> {
//! let sim = SimFolder::open("samples/street".as_ref())?;
//! let settings = Settings { geometry: evrecon::pipeline::GeometrySource::Gt, ..Settings::default() };
//! settings.validate("the example")?;
//! let out = std::path::Path::new("/tmp/street-gt");
//! std::fs::create_dir_all(out)?;
//! let report = Reconstruction::new(settings, &NoProgress).run("samples/street".as_ref(), GeometryInput::GroundTruth(&sim), out, ExportOptions { rrd: false })?;
//! println!("{} points", report.fusion.points);
//! # Ok(()) }
//! ```

pub mod error;
pub mod evaluation;
pub mod pipeline;
pub mod training;

pub use error::{UserError, user_error};
pub use pipeline::{Reconstruction, Settings};
