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
        _ => None,
    })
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
