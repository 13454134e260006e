//! vx-simulate: dynamic (and static) response of a voxel model. Implements
//! the paper's section 5: direct integration (eqs. 15-18, plus Newmark and
//! central difference), modal superposition (eqs. 20-25) with local
//! deformation, Stern's muscle force (eq. 26); and section 4 for
//! mass-spring lattices (springs module).
use std::path::PathBuf;

use anyhow::bail;
use clap::Parser;
use voxsim::dynamics::solvers::SolverKind;
use voxsim_cli::{self as app, CommonArgs, Context};

mod fem;
mod modal;
mod shared;
mod springs;

use shared::SimShared;

/// Simulate a voxsim/system (FEM) or voxsim/springs (mass-spring) model.
#[derive(Parser, Debug)]
#[command(
    name = "vx-simulate",
    after_help = "Examples:\n  vx-simulate system_4.h5 --method static --force 0,0,1000 -o static_1000N.h5\n  vx-simulate system_4.h5 --method direct --force 0,0,1000 --duration 0.21 -o direct_4.h5\n  vx-simulate system_4.h5 --method modal --modes modes_4.h5 --scenario muscle.toml -o m.h5\n  vx-simulate springs.h5 --height 0.3 --tilt 1,1,0,20 -o drop.h5",
    version,
    about,
    long_about = "Simulate the response of an assembled model and write a voxsim/trajectory \
(with an XDMF sidecar for ParaView).\n\n\
FEM systems (voxsim/system): --method static solves K u = f (one frame); --method direct \
integrates M x'' + C x' + K x = f(t) with one factorization (--scheme newmark: average \
acceleration, the default; seed: the paper's eqs. 15-18; central: explicit, refuses a dt above \
its stability limit); --method modal superposes the modes of --modes (closed form for step \
loads from rest, exact piecewise-linear recurrence otherwise; --static-correction adds the \
truncated modes' static part; region modes animate only their region on top of --base).\n\n\
Time step: a direct run given --modes prints its scheme's estimated time-discretization error; \
--dt accuracy (or dt = \"accuracy\" in the scenario) chooses the step from those modes, fitted to \
--frame-interval (docs/dynamics.md, \"Time step\").\n\n\
Loads: --force FX,FY,FZ is a step of that total force (N) on the loaded nodes from t = 0; a \
--scenario TOML file gives ramps, sinusoids, tables, Stern's muscle force, gravity, damping and \
initial conditions (docs/formats.md). Flags override the file.\n\n\
Linear solves (static, Newmark, seed, the modal static correction): --solver direct factors with a \
sparse Cholesky (refused when the factor would not fit in memory); --solver mg runs conjugate \
gradients preconditioned by a geometric multigrid V-cycle over the voxel lattice, matrix-free, to \
--tol (relative residual); auto picks mg above 100,000 free DOFs (docs/dynamics.md)."
)]
struct Args {
    #[command(flatten)]
    shared: SimShared,
    /// Solution method for FEM systems.
    #[arg(long, value_enum, default_value_t = Method::Direct)]
    method: Method,
    /// Step load: total force (N) on the loaded nodes from t = 0; replaces
    /// the scenario's loads.
    #[arg(long, value_name = "FX,FY,FZ", allow_hyphen_values = true, value_parser = voxsim_cli::vec3)]
    force: Option<[f64; 3]>,
    /// voxsim/modes file of this system: the modes --method modal
    /// superposes; for --method direct, the modes the time step is chosen
    /// from (--dt accuracy) and its error estimated over.
    #[arg(long, value_name = "MODES")]
    modes: Option<PathBuf>,
    /// Add the mode-acceleration static correction for truncated modes.
    #[arg(long)]
    static_correction: bool,
    /// Local deformation: the modes must live on a region of the mesh; only
    /// the region moves by modal superposition, the rest follows --base.
    #[arg(long)]
    region: bool,
    /// Global trajectory (same level, or coarser with --hierarchy) under
    /// the local modal deformation.
    #[arg(long, value_name = "TRAJECTORY")]
    base: Option<PathBuf>,
    /// Hierarchy file, to map a coarser --base onto this system's level.
    #[arg(long, value_name = "HIERARCHY")]
    hierarchy: Option<PathBuf>,
    /// Rayleigh damping alpha (1/s), overriding the system and scenario.
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    alpha: Option<f64>,
    /// Rayleigh damping beta (s), overriding the system and scenario.
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    beta: Option<f64>,
    /// Linear solver of the implicit FEM solves: sparse Cholesky (direct),
    /// multigrid-preconditioned CG on the voxel hierarchy (mg, matrix-free),
    /// or mg above 100,000 free DOFs and direct below (auto); for direct
    /// integration auto keeps the sparse Cholesky above 100,000 too when its
    /// factor fits in half the available memory (one factor serves every
    /// step, faster there than a PCG solve per step).
    #[arg(long, value_enum, default_value_t = SolverArg::Auto)]
    solver: SolverArg,
    /// mg: relative residual ||b - A x|| / ||b|| each solve must reach.
    #[arg(long, default_value_t = 1e-8, value_parser = voxsim_cli::positive)]
    tol: f64,
    /// mg: most PCG iterations per solve.
    #[arg(long, default_value_t = 500)]
    max_iter: usize,
    /// mg, direct integration: earlier solutions kept to start each step's
    /// solve from their best combination (Fischer 1998); 0 turns it off.
    /// Default 256, fewer where they would take more than 1 GiB.
    #[arg(long)]
    projection: Option<usize>,
    #[command(
        flatten,
        next_help_heading = "Mass-spring options (voxsim/springs input)"
    )]
    springs: springs::SpringArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum Method {
    Static,
    Direct,
    Modal,
}

impl Method {
    fn name(self) -> &'static str {
        match self {
            Method::Static => "static",
            Method::Direct => "direct",
            Method::Modal => "modal",
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum SolverArg {
    Direct,
    Mg,
    Auto,
}

impl SolverArg {
    fn kind(self) -> SolverKind {
        match self {
            SolverArg::Direct => SolverKind::Direct,
            SolverArg::Mg => SolverKind::Mg,
            SolverArg::Auto => SolverKind::Auto,
        }
    }
}

fn main() {
    app::run("vx-simulate", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let input = &args.shared.input;
    let schema = voxsim::io::open_any(input)?.schema.unwrap_or_default();
    match schema.as_str() {
        "voxsim/system" => fem::simulate(&args, ctx),
        "voxsim/springs" => springs::run(&args.shared, &args.springs, ctx),
        "" => bail!(
            "{}: root attribute schema: missing (not a voxsim file)",
            input.display()
        ),
        other => bail!(
            "{}: schema {other} cannot be simulated: expected voxsim/system or voxsim/springs",
            input.display()
        ),
    }
}
