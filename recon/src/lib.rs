//! evrecon-recon: from per-frame network outputs (or ground truth) to one globally aligned
//! scene — chunk alignment with Sim(3) diagnostics, fusion with consistency checks, TSDF
//! meshing, and the evaluation metrics.

pub mod align;
pub mod baselines;
pub mod error;
pub mod fusion;
pub mod loops;
pub mod metrics;
pub mod poses;
pub mod settings;
pub mod tracking;
pub mod tsdf;

pub use error::Error;
