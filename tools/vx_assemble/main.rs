//! vx-assemble: build the mass-spring lattice (or, with the FEM module, the
//! finite-element system) of one hierarchy level. Implements: the paper's
//! section 4.1 (mass-spring lattice).
//!
//! Minimal springs-only main of the springs branch; the lead merges it with
//! the FEM helper's main.rs.

mod shared;
mod springs;

use anyhow::bail;
use clap::Parser;
use voxsim::app::{self, CommonArgs, Context};

use shared::{AssembleShared, Model};

/// Assemble a level of a voxsim/hierarchy into a simulation model.
#[derive(Parser, Debug)]
#[command(
    name = "vx-assemble",
    version,
    about,
    long_about = "Assemble one level of a voxsim/hierarchy. With --model springs: the paper's \
mass-spring lattice (section 4.1): lumped masses rho V / 8 per node per voxel and structural, shear \
and flexion springs, written as voxsim/springs."
)]
struct Args {
    #[command(flatten)]
    shared: AssembleShared,
    #[command(flatten)]
    springs: springs::SpringArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim::impl_has_common!(Args);

fn main() {
    app::run("vx-assemble", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    match args.shared.model {
        Model::Springs => springs::run(&args.shared, &args.springs, ctx),
        Model::Fem => bail!("--model fem is not built into this vx-assemble (springs branch)"),
    }
}
