//! vx-assemble: build the FEM system (K, M, Rayleigh C) or the mass-spring
//! lattice of one hierarchy level. Implements: linear-elastic FEM on 8-node
//! voxel bricks (the paper's section 4.2, eqs. 10-14), lumped mass.
use std::path::PathBuf;

use anyhow::{anyhow, bail, Context as _};
use clap::Parser;
use voxsim::fem::assemble::assemble_timed;
use voxsim::fem::element::ElementKind;
use voxsim::fem::material::{skeletal_muscle, MaterialTable};
use voxsim_cli::{self as app, CommonArgs, Context};

mod shared;
mod springs;
use shared::{AssembleShared, Model};

/// Assemble the stiffness and mass matrices of one hierarchy level.
#[derive(Parser, Debug)]
#[command(
    name = "vx-assemble",
    after_help = "Examples:\n  vx-assemble hierarchy.h5 --level 4 -o system_4.h5 --material pipelines/muscle-material.toml\n  vx-assemble hierarchy.h5 --level 1 --model springs --spring-youngs 1e6 -o springs.h5",
    version,
    about,
    long_about = "Assemble one level of a voxsim/hierarchy into a voxsim/system (FEM: stiffness K of 8-node \
trilinear bricks, 2x2x2 Gauss, isotropic linear elasticity; lumped mass rho V/8 per node per element; \
Rayleigh damping C = alpha M + beta K stored as alpha, beta) or, with --model springs, a voxsim/springs \
lattice. The default material is relaxed skeletal muscle (E = 25 kPa, nu = 0.45, rho = 1060 kg/m^3; \
Levinson et al. 1995, Mendez & Keys 1960). A coarse voxel the object fills only in part (the \
hierarchy's fraction dataset, vx-pyramid's default levels) gets its material's density and Young's \
modulus times that fraction, as a derived material \"NAME (volume fraction F)\", so every level has \
the scan's mass. --coarse-material galerkin instead condenses each coarse element's stiffness and \
mass from the scan voxels under it (the Galerkin projection of the scan level's K onto the coarse \
trilinear space, Nesme et al. 2009; needs level 1 in the hierarchy; solved by --solver direct \
only); --coarse-material full uses the full material. The mass-spring lattice always uses full \
voxels. A --material TOML file gives a table of materials by class label:\n\n\
  default = \"muscle\"          # optional: material for labels without an entry\n\
  [[material]]\n\
  name = \"muscle\"\n\
  label = 1\n\
  youngs_modulus = 25e3       # Pa\n\
  poisson_ratio = 0.45\n\
  density = 1060.0            # kg/m^3"
)]
struct Args {
    #[command(flatten)]
    shared: AssembleShared,
    #[command(flatten)]
    fem: FemArgs,
    #[command(flatten, next_help_heading = "Mass-spring options (--model springs)")]
    springs: springs::SpringArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(clap::Args, Debug, Clone)]
struct FemArgs {
    /// Young's modulus, Pa (homogeneous material; default 25e3, relaxed muscle).
    #[arg(long, value_name = "PA", value_parser = voxsim_cli::positive)]
    youngs: Option<f64>,
    /// Poisson's ratio (default 0.45).
    #[arg(long, value_name = "NU", value_parser = voxsim_cli::finite)]
    poisson: Option<f64>,
    /// Density, kg/m^3 (default 1060).
    #[arg(long, value_name = "KG_M3", value_parser = voxsim_cli::positive)]
    density: Option<f64>,
    /// Rayleigh mass-proportional damping alpha, 1/s (C = alpha M + beta K).
    #[arg(long, default_value_t = 0.0, value_parser = voxsim_cli::non_negative)]
    alpha: f64,
    /// Rayleigh stiffness-proportional damping beta, s.
    #[arg(long, default_value_t = 0.0, value_parser = voxsim_cli::non_negative)]
    beta: f64,
    /// TOML table of materials by class label (see --help); excludes
    /// --youngs/--poisson/--density.
    #[arg(long, value_name = "TOML", conflicts_with_all = ["youngs", "poisson", "density"])]
    material: Option<PathBuf>,
    /// Coarse voxels: density and Young's modulus times the occupied
    /// fraction (fraction), stiffness and mass condensed from the scan
    /// voxels under each (galerkin; needs level 1 in the hierarchy), or the
    /// full material (full).
    #[arg(long, value_enum, default_value_t = CoarseMaterial::Fraction)]
    coarse_material: CoarseMaterial,
    /// The brick: trilinear (the paper's), or trilinear with Wilson's 9
    /// incompatible modes condensed out (incompatible-modes), which does
    /// not lock in bending, so coarse levels stay close to fine ones. Both
    /// are 24x24 on the 8 corners, with the same mass and centre stress.
    #[arg(long, default_value = "trilinear", value_parser = element_parser())]
    element: ElementKind,
}

/// The library's element names, each mapped back to its kind.
fn element_parser() -> impl clap::builder::TypedValueParser<Value = ElementKind> {
    use clap::builder::TypedValueParser;
    clap::builder::PossibleValuesParser::new(ElementKind::ALL.map(ElementKind::name))
        .map(|name| ElementKind::from_name(&name).expect("a listed element name"))
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
enum CoarseMaterial {
    Galerkin,
    Fraction,
    Full,
}

fn material_table(args: &FemArgs) -> anyhow::Result<MaterialTable> {
    if let Some(path) = &args.material {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read material file", path.display()))?;
        return MaterialTable::from_toml(&text).map_err(|e| anyhow!("{}: {e}", path.display()));
    }
    let muscle = skeletal_muscle();
    let given = args.youngs.is_some() || args.poisson.is_some() || args.density.is_some();
    let table = MaterialTable::homogeneous(voxsim::model::Material {
        name: if given {
            "homogeneous".into()
        } else {
            muscle.name
        },
        youngs_modulus: args.youngs.unwrap_or(muscle.youngs_modulus),
        poisson_ratio: args.poisson.unwrap_or(muscle.poisson_ratio),
        density: args.density.unwrap_or(muscle.density),
        ..muscle
    });
    table
        .validate()
        .map_err(|e| voxsim_cli::usage_err!("--youngs/--poisson/--density: {e}"))?;
    Ok(table)
}

fn main() {
    app::run("vx-assemble", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    match args.shared.model {
        Model::Fem => run_fem(&args, ctx),
        Model::Springs => springs::run(&args.shared, &args.springs, ctx),
    }
}

fn run_fem(args: &Args, ctx: &Context) -> anyhow::Result<()> {
    let s = &args.shared;
    for (name, v) in [("--alpha", args.fem.alpha), ("--beta", args.fem.beta)] {
        if !(v.is_finite() && v >= 0.0) {
            voxsim_cli::usage_bail!("{name} must be a non-negative number, found {v}");
        }
    }
    let table = MaterialTable {
        element: args.fem.element,
        ..material_table(&args.fem)?
    };
    let mut inputs = vec![s.input.as_path()];
    if let Some(p) = &args.fem.material {
        inputs.push(p.as_path());
    }
    let prov = ctx.provenance(&inputs)?;
    let hierarchy = voxsim::io::hierarchy::read(&s.input)?;
    let level = hierarchy
        .require_level(s.level)
        .map_err(|e| anyhow::anyhow!("{}: {e}; choose one with --level", s.input.display()))?;
    let full;
    let level = if args.fem.coarse_material == CoarseMaterial::Full && !level.fraction.is_empty() {
        full = voxsim::model::Level {
            fraction: Vec::new(),
            ..level.clone()
        };
        &full
    } else {
        level
    };
    let t = std::time::Instant::now();
    let composite = args.fem.coarse_material == CoarseMaterial::Galerkin && level.scale > 1;
    let (mut system, timings) = if composite {
        let Some(scan) = hierarchy.level(1) else {
            bail!(
                "{}: --coarse-material galerkin condenses level {} from the scan voxels, but the hierarchy has no level 1; add 1 to vx-pyramid --levels, or use --coarse-material fraction",
                s.input.display(),
                s.level
            );
        };
        voxsim::fem::assemble::assemble_composite(level, scan, &table, args.fem.alpha, args.fem.beta)
    } else {
        assemble_timed(level, &table, args.fem.alpha, args.fem.beta)
    }
    .with_context(|| format!("{}: level {}", s.input.display(), s.level))?;
    log::info!(
        "level {}: {} nodes, {} elements, {} DOFs, nnz(K) = {}; pattern {:.3} s, values {:.3} s, total {:.3} s",
        s.level,
        system.nodes.len(),
        system.elements.len(),
        system.ndof(),
        system.stiffness.nnz(),
        timings.pattern,
        timings.values,
        t.elapsed().as_secs_f64()
    );
    system.world_from_grid = voxsim::geom::affine::world_from_grid(
        &hierarchy.affine,
        hierarchy.spacing,
        hierarchy.origin,
    );
    if system.fixed_dofs.is_empty() {
        log::warn!("level {}: no fixed nodes: static solves will refuse this system (modes need a negative --sigma)", s.level);
    }
    voxsim::io::system::write(&s.output, &system, &prov)
}
