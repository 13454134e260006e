//! Schema-specific summaries printed by vx-info (the paper's tables where
//! they exist).

use std::path::Path;

use anyhow::Result;
use serde_json::{json, Value};

use super::trajectory::TrajectoryReader;

/// A schema-specific summary: text for people, the same numbers as JSON.
pub struct Summary {
    pub text: String,
    pub data: serde_json::Value,
}

/// The summary of a file of a known schema (None for files of no voxsim
/// schema).
pub fn summary(path: &Path, schema: &str) -> Result<Option<Summary>> {
    let (text, data) = match schema {
        "voxsim/trajectory" => trajectory(path)?,
        "voxsim/springs" => super::springs::summary(path)?,
        "voxsim/hierarchy" => hierarchy(path)?,
        "voxsim/modes" => modes(path)?,
        "voxsim/system" => system(path)?,
        "voxsim/labels" => labels(path)?,
        other if other.starts_with("voxsim/") => anyhow::bail!(
            "{}: root attribute schema: \"{other}\" is not a voxsim schema (expected one of {})",
            path.display(),
            super::ALL_SCHEMAS
                .iter()
                .map(|s| s.name)
                .collect::<Vec<_>>()
                .join(", ")
        ),
        _ => return Ok(None),
    };
    Ok(Some(Summary { text, data }))
}

fn hierarchy(path: &Path) -> Result<(String, Value)> {
    let h = super::hierarchy::read(path)?;
    let levels: Vec<Value> = h
        .levels
        .iter()
        .rev()
        .map(|l| {
            json!({
                "scale": l.scale,
                "voxel_size_m": l.voxel_size,
                "voxels": l.voxels.len(),
                "nodes": l.nodes.len(),
                "fixed_nodes": l.fixed_nodes.len(),
                "loaded_nodes": l.loaded_nodes.len(),
            })
        })
        .collect();
    Ok((
        crate::pyramid::summary_table(&h),
        json!({ "levels": levels }),
    ))
}

fn labels(path: &Path) -> Result<(String, Value)> {
    let l = super::labels::read(path)?;
    let (nz, ny, nx) = l.mask.dim();
    let object = l.mask.iter().filter(|&&m| m != 0).count();
    let classes = l.labels.iter().copied().max().map_or(0, |m| m as usize + 1);
    let method = if l.method.is_empty() { "?" } else { &l.method };
    let text = format!(
        "labels: {nx} x {ny} x {nz} voxels of {:.6e} x {:.6e} x {:.6e} m, {object} in the object, {classes} classes, method {method}\n",
        l.spacing[0], l.spacing[1], l.spacing[2],
    );
    let data = json!({
        "dims": [nx, ny, nz],
        "spacing_m": l.spacing,
        "object_voxels": object,
        "classes": classes,
        "method": l.method,
    });
    Ok((text, data))
}

fn trajectory(path: &Path) -> Result<(String, Value)> {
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
    let data = json!({
        "level": h.level,
        "method": h.method,
        "scheme": h.scheme,
        "frames": r.n_frames(),
        "t_start_s": t0,
        "t_end_s": t1,
        "nodes": h.n_nodes,
        "elements": h.n_elements,
        "stress_field": h.stress_field.dataset(),
        "last_frame": {
            "max_displacement_m": max_u,
            "kinetic_j": last.energy.kinetic,
            "strain_j": last.energy.strain,
        },
    });
    let text = format!(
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
    );
    Ok((text, data))
}

fn modes(path: &Path) -> Result<(String, Value)> {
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
    let data = json!({
        "level": m.level,
        "modes": m.eigenvalues.len(),
        "sigma_rad2_per_s2": m.sigma,
        "iterations": m.iterations,
        "operations": m.operations,
        "method": m.method,
        "region_nodes": m.region_nodes.as_ref().map(|r| r.len()),
        "frequencies_hz": m.frequencies_hz(),
        "omega_rad_per_s": m.omega(),
        "residuals": m.residuals,
    });
    Ok((s, data))
}

fn system(path: &Path) -> Result<(String, Value)> {
    let sys = super::system::read(path)?;
    let mass: f64 = sys.mass.iter().step_by(3).sum();
    let data = json!({
        "level": sys.level,
        "nodes": sys.nodes.len(),
        "elements": sys.elements.len(),
        "dofs": sys.ndof(),
        "fixed_dofs": sys.fixed_dofs.len(),
        "nnz_k": sys.stiffness.nnz(),
        "total_mass_kg": mass,
        "loaded_nodes": sys.loaded_nodes.len(),
        "materials": sys.materials.iter().map(|m| json!({
            "name": m.name,
            "label": m.label,
            "youngs_modulus_pa": m.youngs_modulus,
            "poisson_ratio": m.poisson_ratio,
            "density_kg_m3": m.density,
        })).collect::<Vec<_>>(),
        "alpha_per_s": sys.alpha,
        "beta_s": sys.beta,
    });
    let text = format!(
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
    );
    Ok((text, data))
}
