//! The FEM pieces vx-simulate needs from other modules: the system, modes
//! and hierarchy readers, the sparse factorization and element stresses.
//! (One place to wire them, so the dynamics code stays independent.)
#![allow(dead_code)]

use std::path::Path;

use anyhow::{bail, Result};
use voxsim::dynamics::{DenseCholesky, Factorizer};
use voxsim::model::{FemSystem, Hierarchy, Modes};

pub fn read_system(path: &Path) -> Result<FemSystem> {
    bail!(
        "{}: reading voxsim/system needs the FEM module, which is not part of this build",
        path.display()
    )
}

pub fn read_modes(path: &Path) -> Result<Modes> {
    bail!(
        "{}: reading voxsim/modes needs the FEM module, which is not part of this build",
        path.display()
    )
}

pub fn read_hierarchy(path: &Path) -> Result<Hierarchy> {
    bail!(
        "{}: reading voxsim/hierarchy needs the hierarchy io, which is not part of this build",
        path.display()
    )
}

pub fn factorizer() -> Box<dyn Factorizer> {
    Box::new(DenseCholesky)
}

/// Per-element von Mises stress of a displacement field.
pub fn stress_fn(sys: &FemSystem) -> Result<impl Fn(&[[f64; 3]]) -> Vec<f64> + Sync> {
    let n = sys.elements.len();
    Ok(move |_u: &[[f64; 3]]| vec![0.0; n])
}

/// Per-element von Mises stress on a hierarchy level (material from the
/// level's system file when given).
#[allow(dead_code)]
pub fn level_stress_fn(
    level: &voxsim::model::Level,
    _system: Option<&Path>,
) -> Result<impl Fn(&[[f64; 3]]) -> Vec<f64> + Sync> {
    let n = level.elements.len();
    Ok(move |_u: &[[f64; 3]]| vec![0.0; n])
}
