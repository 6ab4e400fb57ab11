//! evrecon-export: writers for what users hand to other tools — PLY (MeshLab, CloudCompare),
//! glTF 2.0 / GLB (Blender, web viewers), COLMAP text/binary models (COLMAP, nerfstudio,
//! gsplat), rerun recordings (.rrd) and raw predictions (safetensors) so re-fusing never re-runs the network. Every
//! file is written to a temporary name and renamed when complete; the same input gives the
//! same bytes.

pub mod atomic;
pub mod colmap;
pub mod depth_folder;
pub mod glb;
pub mod ply;
pub mod predictions;
pub mod preview;
#[cfg(feature = "rrd")]
pub mod rrd;

pub use atomic::{ExportError, write_atomic};
