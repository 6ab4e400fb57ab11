//! evrecon-core: event formats, streaming windows, event frames, calibration and camera
//! models — the parts of evrecon every other crate builds on. No CLI, no terminal.

pub mod events;
pub mod calib;
pub mod repr;
pub mod tensor_file;
pub mod model;
pub mod mesh;
pub mod geometry;
pub mod sim;
