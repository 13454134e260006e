//! vx-assemble --model springs: the mass-spring lattice of the paper's
//! section 4.1 from one hierarchy level (voxsim/springs).

use std::path::PathBuf;

use anyhow::{anyhow, Context as _, Result};
use serde::Deserialize;
use voxsim::model::SpringKind;
use voxsim::springs::lattice::{self, LatticeSettings, Stiffness};
use voxsim_cli::Context;

use crate::shared::AssembleShared;

/// Mass-spring options (used with --model springs).
#[derive(clap::Args, Debug, Clone)]
pub struct SpringArgs {
    /// Springs: Young's modulus (Pa) from which the stiffness per kind is
    /// derived (k_structural = 8/15 E h, k_shear = 3/10 E h, k_flexion =
    /// 1/15 E h; default 2e5, a soft rubbery chair).
    #[arg(long, value_name = "PA", value_parser = voxsim_cli::positive)]
    pub spring_youngs: Option<f64>,
    /// Springs: stiffness of the structural springs, N/m (overrides E).
    #[arg(long, value_name = "N_PER_M", value_parser = voxsim_cli::non_negative)]
    pub k_structural: Option<f64>,
    /// Springs: stiffness of the shear springs, N/m (overrides E).
    #[arg(long, value_name = "N_PER_M", value_parser = voxsim_cli::non_negative)]
    pub k_shear: Option<f64>,
    /// Springs: stiffness of the flexion springs, N/m (overrides E).
    #[arg(long, value_name = "N_PER_M", value_parser = voxsim_cli::non_negative)]
    pub k_flexion: Option<f64>,
    /// Springs: density, kg/m^3 (default 600, wood); each voxel adds
    /// rho V / 8 to each corner node.
    #[arg(long, value_name = "KG_M3", value_parser = voxsim_cli::positive)]
    pub spring_density: Option<f64>,
    /// Springs: velocity damping b of eq. 2 per unit mass, 1/s (default 1).
    #[arg(long, value_name = "PER_S", value_parser = voxsim_cli::non_negative)]
    pub spring_damping: Option<f64>,
    /// Springs: TOML file with any of youngs_modulus, k_structural, k_shear,
    /// k_flexion, density, damping; flags override it.
    #[arg(long, value_name = "TOML")]
    pub spring_params: Option<PathBuf>,
}

#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct ParamFile {
    youngs_modulus: Option<f64>,
    k_structural: Option<f64>,
    k_shear: Option<f64>,
    k_flexion: Option<f64>,
    density: Option<f64>,
    damping: Option<f64>,
}

const DEFAULT_YOUNGS: f64 = 2e5;
const DEFAULT_DENSITY: f64 = 600.0;
const DEFAULT_DAMPING: f64 = 1.0;

fn settings(args: &SpringArgs, voxel_size: [f64; 3]) -> Result<LatticeSettings> {
    let file = match &args.spring_params {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read --spring-params", p.display()))?;
            toml::from_str::<ParamFile>(&text)
                .map_err(|e| anyhow!("{}: --spring-params: {}", p.display(), e.message()))?
        }
        None => ParamFile::default(),
    };
    let youngs = args
        .spring_youngs
        .or(file.youngs_modulus)
        .unwrap_or(DEFAULT_YOUNGS);
    if !(youngs.is_finite() && youngs > 0.0) {
        voxsim_cli::usage_bail!(
            "--spring-youngs: expected a positive modulus in Pa, found {youngs}"
        );
    }
    let derived = lattice::derived_stiffness(youngs, voxel_size);
    let given = [
        args.k_structural.or(file.k_structural),
        args.k_shear.or(file.k_shear),
        args.k_flexion.or(file.k_flexion),
    ];
    let mut k = derived;
    for (i, kind) in SpringKind::ALL.iter().enumerate() {
        if let Some(v) = given[i] {
            if !(v.is_finite() && v >= 0.0) {
                voxsim_cli::usage_bail!(
                    "--k-{}: expected a stiffness >= 0 N/m, found {v}",
                    kind.name()
                );
            }
            k[i] = v;
        }
    }
    let density = args
        .spring_density
        .or(file.density)
        .unwrap_or(DEFAULT_DENSITY);
    if !(density.is_finite() && density > 0.0) {
        voxsim_cli::usage_bail!(
            "--spring-density: expected a positive density in kg/m^3, found {density}"
        );
    }
    let damping = args
        .spring_damping
        .or(file.damping)
        .unwrap_or(DEFAULT_DAMPING);
    if !(damping.is_finite() && damping >= 0.0) {
        voxsim_cli::usage_bail!(
            "--spring-damping: expected a damping rate >= 0 (1/s), found {damping}"
        );
    }
    Ok(LatticeSettings {
        density,
        stiffness: Stiffness::PerKind(k),
        damping,
    })
}

/// Build the lattice of the chosen level and write it.
pub fn run(shared: &AssembleShared, args: &SpringArgs, ctx: &Context) -> Result<()> {
    let mut inputs = vec![shared.input.as_path()];
    if let Some(p) = &args.spring_params {
        inputs.push(p.as_path());
    }
    let prov = ctx.provenance(&inputs)?;
    let hierarchy = voxsim::io::hierarchy::read(&shared.input)?;
    let level = hierarchy.level(shared.level).ok_or_else(|| {
        let have: Vec<String> = hierarchy
            .levels
            .iter()
            .map(|l| l.scale.to_string())
            .collect();
        anyhow!(
            "{}: --level {}: no such level (the file has levels {})",
            shared.input.display(),
            shared.level,
            have.join(", ")
        )
    })?;
    let settings = settings(args, level.voxel_size)?;
    let sys =
        lattice::build(level, &settings).with_context(|| shared.input.display().to_string())?;
    let c = lattice::kind_counts(&sys);
    log::info!(
        "level {}: {} nodes, {} springs ({} structural, {} shear, {} flexion)",
        sys.level,
        sys.nodes.len(),
        sys.pairs.len(),
        c[0],
        c[1],
        c[2]
    );
    voxsim::io::springs::write(&shared.output, &sys, &prov)
}
