//! Schema `voxsim/modes`: vibration modes (see docs/formats.md).

use std::path::Path;

use anyhow::Result;
use ndarray::Array2;

use super::{
    open, write_array, write_f64_attr, write_u64_attr, write_vec, Dim, H5Writer, Provenance, MODES,
};
use crate::model::Modes;

pub fn write(path: &Path, m: &Modes, prov: &Provenance) -> Result<()> {
    let w = H5Writer::create(path, MODES, prov)?;
    let f = &w.file;
    let root = f.as_group()?;
    write_u64_attr(f, "level", m.level as u64)?;
    write_f64_attr(f, "sigma", m.sigma)?;
    write_u64_attr(f, "iterations", m.iterations as u64)?;
    write_u64_attr(f, "operations", m.operations as u64)?;
    super::write_str_attr(f, "method", &m.method)?;
    write_vec(&root, "eigenvalues", &m.eigenvalues, Some("rad^2/s^2"))?;
    write_vec(&root, "omega", &m.omega(), Some("rad/s"))?;
    write_vec(&root, "frequencies_hz", &m.frequencies_hz(), Some("Hz"))?;
    write_array(&root, "vectors", m.vectors.view(), Some("m kg^-1/2"))?;
    write_vec(&root, "residuals", &m.residuals, Some("1"))?;
    if let Some(nodes) = &m.region_nodes {
        write_vec(&root, "region_nodes", nodes, None)?;
    }
    w.finish()
}

pub fn read(path: &Path) -> Result<Modes> {
    let r = open(path, MODES)?;
    let level = r.attr_u64("/", "level")? as u32;
    let sigma = r.attr_f64("/", "sigma")?;
    let iterations = r.attr_u64("/", "iterations")? as u32;
    let operations = r.attr_u64("/", "operations")? as u32;
    // Files from before the multigrid solver have no method: ARPACK's.
    let method = r
        .attr_str("/", "method")
        .unwrap_or_else(|_| "arpack-shift-invert".to_string());
    let eigenvalues: Vec<f64> = r.vec("eigenvalues", None)?;
    let k = eigenvalues.len();
    if eigenvalues.iter().any(|v| !v.is_finite()) {
        return Err(r.err("dataset eigenvalues: expected finite values"));
    }
    if eigenvalues.windows(2).any(|w| w[0] > w[1]) {
        return Err(r.err("dataset eigenvalues: expected ascending values"));
    }
    let v = r.array::<f64>("vectors", &[Dim::Is(k), Dim::Any])?;
    let ndof = v.shape()[1];
    if ndof % 3 != 0 {
        return Err(r.err(format!(
            "dataset vectors: expected 3 DOFs per node, found {ndof} columns"
        )));
    }
    let vectors: Array2<f64> = super::to_shape(v, [k, ndof])?;
    let residuals: Vec<f64> = r.vec("residuals", Some(k))?;
    let region_nodes = if r.has("region_nodes") {
        let nodes: Vec<u32> = r.vec("region_nodes", None)?;
        if let Some(bad) = nodes.iter().find(|&&a| 3 * a as usize >= ndof) {
            return Err(r.err(format!(
                "dataset region_nodes: node {bad} out of range ({} nodes)",
                ndof / 3
            )));
        }
        Some(nodes)
    } else {
        None
    };
    Ok(Modes {
        method,
        level,
        eigenvalues,
        vectors,
        residuals,
        sigma,
        region_nodes,
        iterations,
        operations,
    })
}
