//! vx-simulate: time integration of an assembled model. Implements: the
//! paper's section 4.2-4.4 (mass-spring dynamics, eqs. 1-13).
//!
//! Minimal springs-only main of the springs branch; the lead merges it with
//! the dynamics helper's main.rs.

mod shared;
mod springs;

use anyhow::bail;
use clap::Parser;
use voxsim::app::{self, CommonArgs, Context};

use shared::SimShared;

/// Simulate a voxsim/springs (mass-spring) model.
#[derive(Parser, Debug)]
#[command(
    name = "vx-simulate",
    version,
    about,
    long_about = "Simulate an assembled model and write a voxsim/trajectory. A voxsim/springs \
lattice falls under gravity onto the ground plane z = 0 (restitution, Coulomb friction), \
integrated by symplectic Euler (the paper's eqs. 8-9), the modified midpoint method (eqs. 10-13) \
or linearly implicit Euler; explicit schemes refuse a dt above the stiffest-spring limit."
)]
struct Args {
    #[command(flatten)]
    shared: SimShared,
    #[command(flatten)]
    springs: springs::SpringArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim::impl_has_common!(Args);

fn main() {
    app::run("vx-simulate", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let schema = voxsim::io::open_any(&args.shared.input)?
        .schema
        .unwrap_or_default();
    match schema.as_str() {
        "voxsim/springs" => springs::run(&args.shared, &args.springs, ctx),
        other => bail!(
            "{}: schema {other:?}: this vx-simulate (springs branch) simulates voxsim/springs only",
            args.shared.input.display()
        ),
    }
}
