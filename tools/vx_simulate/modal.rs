//! --method modal: modal superposition, with local (region) modes over a
//! --base trajectory.

use std::path::PathBuf;

use anyhow::{bail, Context as _};
use voxsim::dynamics::direct::Output;
use voxsim::dynamics::modal::{self, ModalBasis, ModalSettings};
use voxsim::dynamics::scenario::Scenario;
use voxsim::dynamics::{Factorizer, FrameSink, FreeSystem, LoadSet, RunStats};
use voxsim::model::{FemSystem, Modes, Trajectory};

use crate::Args;

/// The modes of --modes read, and mapped on the free system.
pub struct ModesInput {
    pub path: PathBuf,
    pub modes: Modes,
    pub basis: ModalBasis,
}

impl ModesInput {
    /// Read `path`, checked to be of the system's level.
    pub fn read(
        path: &std::path::Path,
        sys: &FemSystem,
        free: &FreeSystem,
        system_path: &std::path::Path,
    ) -> anyhow::Result<Self> {
        let modes = voxsim::io::modes::read(path)?;
        if modes.level != sys.level {
            bail!(
                "{}: modes of level {}, but {} is level {}",
                path.display(),
                modes.level,
                system_path.display(),
                sys.level
            );
        }
        let basis = ModalBasis::new(&modes, free).with_context(|| path.display().to_string())?;
        Ok(ModesInput {
            path: path.to_path_buf(),
            modes,
            basis,
        })
    }
}

/// Superpose the modes of --modes under the loads.
#[allow(clippy::too_many_arguments)]
pub fn run(
    args: &Args,
    sys: &FemSystem,
    free: &FreeSystem,
    input: &ModesInput,
    loads: &LoadSet,
    sc: &Scenario,
    factorizer: &dyn Factorizer,
    out: Output,
    sink: &mut dyn FrameSink,
) -> anyhow::Result<RunStats> {
    let s = &args.shared;
    if args.region && input.modes.region_nodes.is_none() {
        voxsim_cli::usage_bail!(
            "--region: {} holds modes of the whole mesh; compute region modes with vx-modes --region",
            input.path.display()
        );
    }
    let basis = &input.basis;
    let base_traj = match &args.base {
        Some(p) => Some(load_base(p, sys, args.hierarchy.as_ref())?),
        None => None,
    };
    let base_fn = base_traj
        .as_ref()
        .map(|t| move |time: f64| modal::interpolate_frames(t, time));
    let settings = ModalSettings {
        static_correction: args.static_correction,
        force_recurrence: false,
    };
    let base = base_fn
        .as_ref()
        .map(|f| f as &(dyn Fn(f64) -> Vec<[f64; 3]> + Sync));
    modal::simulate(
        free, basis, loads, sc, settings, factorizer, base, out, sink,
    )
    .with_context(|| s.input.display().to_string())
}

/// The --base trajectory at this system's level (refined through the
/// hierarchy when it is coarser).
fn load_base(
    path: &std::path::Path,
    sys: &FemSystem,
    hierarchy: Option<&PathBuf>,
) -> anyhow::Result<Trajectory> {
    let mut t = voxsim::io::trajectory::read(path)?;
    if t.header.level == sys.level {
        if t.header.n_nodes != sys.nodes.len() {
            bail!(
                "{}: {} nodes, the system has {}",
                path.display(),
                t.header.n_nodes,
                sys.nodes.len()
            );
        }
        return Ok(t);
    }
    let h = hierarchy.ok_or_else(|| {
        voxsim_cli::usage_err!(
            "--base {} is level {} but the system is level {}: give --hierarchy to map it",
            path.display(),
            t.header.level,
            sys.level
        )
    })?;
    let hier = voxsim::io::hierarchy::read(h)?;
    let r = voxsim::refine::Refiner::new(&hier, t.header.level, sys.level)
        .with_context(|| h.display().to_string())?;
    if r.n_fine_nodes != sys.nodes.len() {
        bail!(
            "{}: level {} has {} nodes, the system {}",
            h.display(),
            sys.level,
            r.n_fine_nodes,
            sys.nodes.len()
        );
    }
    for f in &mut t.frames {
        f.displacement = r
            .map(&f.displacement)
            .with_context(|| path.display().to_string())?;
    }
    t.header.n_nodes = sys.nodes.len();
    t.header.level = sys.level;
    Ok(t)
}
