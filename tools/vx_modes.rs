//! vx-modes: vibration modes K phi = lambda M phi of an assembled FEM system.
//! Implements: modal analysis for modal superposition (the paper's section
//! 4.3, eqs. 19-25) by ARPACK's implicitly restarted Lanczos method in
//! shift-invert mode (Lehoucq, Sorensen & Yang 1998, ARPACK Users' Guide).
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use voxsim::eigen::modes::{compute_modes, compute_modes_mg, MgModeSettings, ModeSettings, Region};
use voxsim_cli::{self as app, CommonArgs, Context, RegionArg};

/// Compute the lowest vibration modes of a voxsim/system.
#[derive(Parser, Debug)]
#[command(
    name = "vx-modes",
    after_help = "Examples:\n  vx-modes system_4.h5 --modes 20 -o modes_4.h5\n  vx-modes system_1.h5 --modes 20 --solver mg -o modes_1.h5",
    version,
    about,
    long_about = "Compute the k eigenpairs of K phi = lambda M phi nearest the shift sigma (ARPACK dsaupd/dseupd, \
bmat = G, mode 3: OP = (K - sigma M)^-1 M with a sparse Cholesky of K - sigma M) on the free DOFs of a \
voxsim/system, and write voxsim/modes: eigenvalues (rad^2/s^2), omega, frequencies_hz, M-normalized vectors \
(zero at fixed DOFs) and residuals ||K phi - lambda M phi|| / ||K phi||. A body without fixed nodes has 6 \
zero-frequency rigid-body modes; the default shift is then slightly negative. --region limits the modes to \
the elements inside a box (or a node set), with the region's boundary nodes held fixed (local deformation); \
the box is in world coordinates (the scan's orientation, the system's world_from_grid attribute, as \
vx-pyramid's selectors are; the grid frame for a scan without one).\n\n\
--solver mg computes the lowest k modes of a held body without factoring the fine K: LOBPCG (Knyazev & \
Neymeyr 2003) preconditioned by one geometric multigrid V-cycle over the voxel lattice, started from the \
eigenvectors of a Galerkin coarse level; the file's method attribute says which solver ran."
)]
struct Args {
    /// Input voxsim/system file.
    input: PathBuf,
    /// Output voxsim/modes file.
    #[arg(short, long)]
    output: PathBuf,
    /// Number of modes.
    #[arg(long = "modes", short = 'k', default_value_t = 20)]
    modes: usize,
    /// Shift sigma, rad^2/s^2 (default 0 for a constrained body, -1e-6 max(K_ii/M_ii) for a free one).
    #[arg(long, allow_hyphen_values = true, value_parser = voxsim_cli::finite)]
    sigma: Option<f64>,
    /// Eigen solver: ARPACK shift-invert on a sparse Cholesky of K (direct),
    /// LOBPCG preconditioned by a multigrid V-cycle, without a factor of the
    /// fine K (mg), or mg above 100,000 free DOFs for a held body without
    /// --region and direct otherwise (auto).
    #[arg(long, value_enum, default_value_t = SolverArg::Auto)]
    solver: SolverArg,
    /// direct: relative accuracy of ARPACK's Ritz values (0 = machine
    /// precision; default 1e-12). mg: the residual every mode must reach
    /// (default 1e-9).
    #[arg(long, value_parser = voxsim_cli::positive)]
    tol: Option<f64>,
    /// direct: most implicit restarts of ARPACK (default 1000). mg: most
    /// LOBPCG iterations (default 300).
    #[arg(long)]
    max_iter: Option<usize>,
    /// mg: LOBPCG block size (default modes + max(modes/10, 2)).
    #[arg(long)]
    block: Option<usize>,
    /// Lanczos basis size (default max(2k+1, 20)).
    #[arg(long)]
    ncv: Option<usize>,
    /// Region: a box "XMIN,YMIN,ZMIN,XMAX,YMAX,ZMAX" in metres, or "nodes:FILE"
    /// with node indices (whitespace or comma separated).
    #[arg(long, allow_hyphen_values = true, value_parser = voxsim_cli::region)]
    region: Option<RegionArg>,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq, Eq)]
enum SolverArg {
    Direct,
    Mg,
    Auto,
}

fn main() {
    app::run("vx-modes", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    if args.modes == 0 {
        voxsim_cli::usage_bail!("--modes must be at least 1");
    }
    let (region, region_file) = match &args.region {
        Some(RegionArg::Box { min, max }) => (
            Some(Region::Box {
                min: *min,
                max: *max,
            }),
            None,
        ),
        Some(RegionArg::NodeFile(path)) => (
            Some(Region::Nodes(voxsim::io::read_node_list(path)?)),
            Some(path.clone()),
        ),
        None => (None, None),
    };
    let mut inputs = vec![args.input.as_path()];
    if let Some(f) = &region_file {
        inputs.push(f.as_path());
    }
    let prov = ctx.provenance(&inputs)?;
    // K is read only for ARPACK's factor; multigrid checks some of its rows.
    let (mut system, k_rows) = voxsim::io::system::read_without_stiffness(&args.input, 256)?;
    let n_free = system.ndof() - system.fixed_dofs.len();
    let use_mg = match args.solver {
        SolverArg::Mg => true,
        SolverArg::Direct => false,
        SolverArg::Auto => {
            region.is_none()
                && args.sigma.is_none()
                && !system.fixed_dofs.is_empty()
                && n_free > voxsim::mg::AUTO_THRESHOLD_DOFS
        }
    };
    if use_mg {
        for (flag, given) in [
            ("--region", region.is_some()),
            ("--sigma", args.sigma.is_some()),
            ("--ncv", args.ncv.is_some()),
        ] {
            if given {
                voxsim_cli::usage_bail!(
                    "{flag} applies to --solver direct only (ARPACK shift-invert)"
                );
            }
        }
        let settings = MgModeSettings {
            k: args.modes,
            tol: args.tol.unwrap_or(1e-9),
            max_iter: args.max_iter.unwrap_or(300),
            block: args.block,
        };
        let spinner = ctx.spinner("modes (mg)");
        let (modes, t) = compute_modes_mg(&system, &k_rows, &settings)
            .with_context(|| args.input.display().to_string())?;
        spinner.finish_and_clear();
        log::info!(
            "{} free DOFs, {} multigrid levels: hierarchy {:.3} s, LOBPCG {:.3} s ({} iterations, {} V-cycles)",
            t.n_free,
            t.levels,
            t.hierarchy,
            t.lobpcg,
            modes.iterations,
            modes.operations
        );
        log_modes(&modes);
        return voxsim::io::modes::write(&args.output, &modes, &prov);
    }
    if args.block.is_some() {
        voxsim_cli::usage_bail!("--block applies to --solver mg only (LOBPCG)");
    }
    system.stiffness = voxsim::io::system::read_stiffness(&args.input, system.ndof())?;
    let settings = ModeSettings {
        k: args.modes,
        sigma: args.sigma,
        tol: args.tol.unwrap_or(1e-12),
        max_iter: args.max_iter.unwrap_or(1000),
        ncv: args.ncv,
        region,
    };
    let spinner = ctx.spinner("modes");
    let (modes, t) =
        compute_modes(&system, &settings).with_context(|| args.input.display().to_string())?;
    spinner.finish_and_clear();
    log::info!(
        "{} free DOFs, sigma {:.6e}; ordering {:.3} s, symbolic {:.3} s, numeric {:.3} s, nnz(L) {}; ARPACK {:.3} s ({} iterations, {} OP x, {:.3} s in solves)",
        t.n_free,
        modes.sigma,
        t.factor.ordering,
        t.factor.symbolic,
        t.factor.numeric,
        t.nnz_l,
        t.arpack,
        modes.iterations,
        modes.operations,
        t.solves
    );
    log_modes(&modes);
    let worst = modes.residuals.iter().fold(0.0f64, |m, r| m.max(*r));
    if worst > 1e-8 {
        log::warn!("largest residual {worst:.2e} exceeds 1e-8: tighten --tol or raise --ncv");
    }
    voxsim::io::modes::write(&args.output, &modes, &prov)
}

fn log_modes(modes: &voxsim::model::Modes) {
    for (i, (f, r)) in modes
        .frequencies_hz()
        .iter()
        .zip(&modes.residuals)
        .enumerate()
    {
        log::info!("mode {:2}: {:12.6} Hz  residual {:.2e}", i + 1, f, r);
    }
}
