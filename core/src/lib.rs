//! evrecon-core: the data layer every other evrecon crate builds on — atomic file writes
//! (`atomic`), event formats and
//! streaming windows (`events`, `repr`), calibration and camera models (`calib`), typed
//! geometry and frame poses (`geometry`), the frame store the fusion reads (`frame_store`),
//! mesh files (`mesh`), tensor files (`tensor_file`) and the simulator folder layout
//! (`sim_folder`). No network, no renderer, no CLI, no terminal: the network is
//! `evrecon-model`, the simulator `evrecon-sim` (see ARCHITECTURE.md).

pub mod atomic;
pub mod calib;
pub mod error;
pub mod events;
pub mod file_error;
pub mod frame_store;
pub mod geometry;
pub mod mesh;
pub mod repr;
pub mod sim_folder;
pub mod tensor_file;

pub use error::Error;
