//! Schema-specific summaries printed by vx-info (the paper's tables where
//! they exist).

use std::path::Path;

use anyhow::Result;

use super::trajectory::TrajectoryReader;

/// A short text summary of a file of a known schema (None for schemas
/// without one).
pub fn summary(path: &Path, schema: &str) -> Result<Option<String>> {
    Ok(match schema {
        "voxsim/trajectory" => Some(trajectory(path)?),
        "voxsim/springs" => Some(super::springs::summary(path)?),
        "voxsim/hierarchy" => Some(crate::pyramid::summary_table(&super::hierarchy::read(
            path,
        )?)),
        "voxsim/modes" => Some(modes(path)?),
        "voxsim/system" => Some(system(path)?),
        "voxsim/labels" => Some(labels(path)?),
        other if other.starts_with("voxsim/") => anyhow::bail!(
            "{}: root attribute schema: \"{other}\" is not a voxsim schema (expected one of {})",
            path.display(),
            super::ALL_SCHEMAS
                .iter()
                .map(|s| s.name)
                .collect::<Vec<_>>()
                .join(", ")
        ),
        _ => None,
    })
}

fn labels(path: &Path) -> Result<String> {
    let l = super::labels::read(path)?;
    let (nz, ny, nx) = l.mask.dim();
    let object = l.mask.iter().filter(|&&m| m != 0).count();
    let classes = l.labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    Ok(format!(
        "labels: {nx} x {ny} x {nz} voxels of {:.6e} x {:.6e} x {:.6e} m, {object} in the object, {classes} classes, method {}\n",
        l.spacing[0],
        l.spacing[1],
        l.spacing[2],
        if l.method.is_empty() { "?" } else { &l.method }
    ))
}

fn trajectory(path: &Path) -> Result<String> {
    let r = TrajectoryReader::open(path)?;
    let h = &r.header;
    let t0 = r.times.first().copied().unwrap_or(0.0);
    let t1 = r.times.last().copied().unwrap_or(0.0);
    let last = r.frame(r.n_frames() - 1)?;
    let max_u = last
        .displacement
        .iter()
        .map(|u| (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt())
        .fold(0.0, f64::max);
    Ok(format!(
        "trajectory: level {} method {} {}\n  {} frames, t = {t0:.6} .. {t1:.6} s\n  {} nodes, {} elements, field {}\n  last frame: max |u| = {max_u:.6e} m, kinetic {:.6e} J, strain {:.6e} J\n",
        h.level,
        h.method,
        h.scheme,
        r.n_frames(),
        h.n_nodes,
        h.n_elements,
        h.stress_field.dataset(),
        last.energy.kinetic,
        last.energy.strain
    ))
}

fn modes(path: &Path) -> Result<String> {
    let m = super::modes::read(path)?;
    let mut s = format!(
        "modes: level {} k {} sigma {:.6e} rad^2/s^2, {} iterations, {} operations{}\n  mode  frequency (Hz)  omega (rad/s)  residual\n",
        m.level,
        m.eigenvalues.len(),
        m.sigma,
        m.iterations,
        m.operations,
        match &m.region_nodes {
            Some(r) => format!(", region of {} nodes", r.len()),
            None => String::new(),
        }
    );
    for (i, ((f, w), r)) in m
        .frequencies_hz()
        .iter()
        .zip(m.omega())
        .zip(&m.residuals)
        .enumerate()
    {
        s.push_str(&format!("  {:>4}  {f:>14.6}  {w:>13.6}  {r:.2e}\n", i + 1));
    }
    Ok(s)
}

fn system(path: &Path) -> Result<String> {
    let sys = super::system::read(path)?;
    let mass: f64 = sys.mass.iter().step_by(3).sum();
    Ok(format!(
        "system: level {}, {} nodes, {} elements, {} DOF ({} fixed), nnz(K) {}, total mass {mass:.6e} kg, {} loaded nodes\n  materials: {}\n  damping: alpha {:.6e} 1/s, beta {:.6e} s\n",
        sys.level,
        sys.nodes.len(),
        sys.elements.len(),
        sys.ndof(),
        sys.fixed_dofs.len(),
        sys.stiffness.nnz(),
        sys.loaded_nodes.len(),
        sys.materials
            .iter()
            .map(|m| format!("{} (label {}: E {:.4e} Pa, nu {}, rho {} kg/m^3)", m.name, m.label, m.youngs_modulus, m.poisson_ratio, m.density))
            .collect::<Vec<_>>()
            .join("; "),
        sys.alpha,
        sys.beta
    ))
}
