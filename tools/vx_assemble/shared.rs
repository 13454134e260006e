//! Options of vx-assemble shared by both models.

use std::path::PathBuf;

/// Which physical model to assemble.
#[derive(clap::ValueEnum, Debug, Clone, Copy, PartialEq, Eq)]
pub enum Model {
    /// Linear-elastic finite elements on 8-node voxel bricks (voxsim/system).
    Fem,
    /// The mass-spring lattice of the paper's section 4 (voxsim/springs).
    Springs,
}

#[derive(clap::Args, Debug, Clone)]
pub struct AssembleShared {
    /// Input voxsim/hierarchy file.
    pub input: PathBuf,
    /// Output file (voxsim/system or voxsim/springs).
    #[arg(short, long)]
    pub output: PathBuf,
    /// Level of the hierarchy, as voxel size in scan voxels (1, 2, 4, ...).
    #[arg(long, value_name = "S")]
    pub level: u32,
    /// Model to assemble.
    #[arg(long, value_enum, default_value = "fem")]
    pub model: Model,
}
