//! The FEM pieces vx-simulate and vx-refine take from other modules: the
//! system, modes and hierarchy readers, the sparse factorization and the
//! element stresses (one place to wire them, so `voxsim::dynamics` stays
//! independent of the solver).
#![allow(dead_code)]

use std::path::Path;

use anyhow::Result;
use voxsim::model::{FemSystem, Hierarchy, Level, Modes};

pub fn read_system(path: &Path) -> Result<FemSystem> {
    voxsim::io::system::read(path)
}

pub fn read_modes(path: &Path) -> Result<Modes> {
    voxsim::io::modes::read(path)
}

pub fn read_hierarchy(path: &Path) -> Result<Hierarchy> {
    voxsim::io::hierarchy::read(path)
}

/// Per-element von Mises stress of a displacement field.
pub fn stress_fn(sys: &FemSystem) -> Result<impl Fn(&[[f64; 3]]) -> Vec<f64> + Sync + '_> {
    Ok(move |u: &[[f64; 3]]| voxsim::fem::element::von_mises_per_element(sys, u.as_flattened()))
}

/// Per-element von Mises stress on a hierarchy level, with the materials of
/// that level's system file (zero stress, with a warning, without one).
pub fn level_stress_fn(
    level: &Level,
    system: Option<&Path>,
) -> Result<Box<dyn Fn(&[[f64; 3]]) -> Vec<f64> + Sync>> {
    let n_elements = level.elements.len();
    let Some(path) = system else {
        log::warn!("no --system given: stresses of the refined trajectory are set to zero");
        return Ok(Box::new(move |_u: &[[f64; 3]]| vec![0.0; n_elements]));
    };
    let sys = read_system(path)?;
    if sys.nodes.len() != level.nodes.len() || sys.elements.len() != n_elements {
        anyhow::bail!(
            "{}: {} nodes / {} elements, but level {} of the hierarchy has {} / {}: give the system of level {}",
            path.display(),
            sys.nodes.len(),
            sys.elements.len(),
            level.scale,
            level.nodes.len(),
            n_elements,
            level.scale
        );
    }
    Ok(Box::new(move |u: &[[f64; 3]]| {
        voxsim::fem::element::von_mises_per_element(&sys, u.as_flattened())
    }))
}
