//! evrecon-core: event formats, streaming windows, event frames, calibration and camera
//! models — the parts of evrecon every other crate builds on. No CLI, no terminal.

pub mod calib;
pub mod events;
pub mod frame_store;
pub mod geometry;
pub mod mesh;
pub mod model;
pub mod repr;
pub mod sim;
pub mod tensor_file;
