//! voxsim: physically-based animation of volumetric (voxel) objects.
//!
//! See ARCHITECTURE.md for the code map. Physics and image code never touch
//! files; `io` owns every file layout; `app` holds what the tools share.

pub mod advice;
pub mod compare;
pub mod dynamics;
pub mod eigen;
pub mod fem;
pub mod geom;
pub mod io;
pub mod memory;
pub mod mg;
pub mod model;
pub mod phantom;
pub mod plot;
pub mod pyramid;
pub mod refine;
pub mod render;
pub mod segment;
pub mod springs;
pub mod voxelize;

/// The library (and tool) version.
pub fn version() -> &'static str {
    env!("CARGO_PKG_VERSION")
}
