//! Schema `voxsim/springs`: a mass-spring lattice (see docs/formats.md).
//!
//! Layout: root datasets `nodes` (N x 3 f64, m), `node_grid` (N x 3 i32),
//! `elements` (E x 8 u32), `masses` (N f64, kg), `fixed_nodes`,
//! `loaded_nodes` (u32); group `springs` with `pairs` (S x 2 u32), `kind`
//! (S u8, attribute `kind_names`), `rest_length` (S f64, m) and `stiffness`
//! (S f64, N/m); root attributes `level` (u64), `voxel_size` (f64[3], m) and
//! `damping` (f64, 1/s: b of eq. 2 per unit mass).

use std::path::Path;

use anyhow::Result;

use crate::io::{self, H5Writer, Provenance, SPRINGS};
use crate::model::{SpringKind, SpringSystem};

/// Write `sys` to `path`.
pub fn write(path: &Path, sys: &SpringSystem, prov: &Provenance) -> Result<()> {
    let w = H5Writer::create(path, SPRINGS, prov)?;
    let root = w.file.as_group()?;
    io::write_u64_attr(&root, "level", sys.level as u64)?;
    io::write_f64s_attr(&root, "voxel_size", &sys.voxel_size)?;
    io::write_f64_attr(&root, "damping", sys.damping)?;
    io::write_rows(&root, "nodes", &sys.nodes, Some("m"))?;
    io::write_rows(&root, "node_grid", &sys.node_grid, None)?;
    io::write_rows(&root, "elements", &sys.elements, None)?;
    io::write_vec(&root, "masses", &sys.masses, Some("kg"))?;
    io::write_vec(&root, "fixed_nodes", &sys.fixed_nodes, None)?;
    io::write_vec(&root, "loaded_nodes", &sys.loaded_nodes, None)?;
    let g = io::ensure_group(&w.file, "springs")?;
    io::write_rows(&g, "pairs", &sys.pairs, None)?;
    let codes: Vec<u8> = sys.kind.iter().map(|k| *k as u8).collect();
    let kind = io::write_vec(&g, "kind", &codes, None)?;
    let names: Vec<String> = SpringKind::ALL
        .iter()
        .map(|k| k.name().to_string())
        .collect();
    io::write_str_list_attr(&kind, "kind_names", &names)?;
    io::write_vec(&g, "rest_length", &sys.rest_length, Some("m"))?;
    io::write_vec(&g, "stiffness", &sys.stiffness, Some("N/m"))?;
    w.finish()
}

/// Read and validate a `voxsim/springs` file.
pub fn read(path: &Path) -> Result<SpringSystem> {
    let r = io::open(path, SPRINGS)?;
    let level = r.attr_u64("/", "level")?;
    let level =
        u32::try_from(level).map_err(|_| r.err(format!("attribute level: {level} too large")))?;
    let voxel_size = r.attr_f64s("/", "voxel_size", Some(3))?;
    let voxel_size = [voxel_size[0], voxel_size[1], voxel_size[2]];
    if !voxel_size.iter().all(|h| h.is_finite() && *h > 0.0) {
        return Err(r.err(format!(
            "attribute voxel_size: expected 3 positive lengths, found {voxel_size:?}"
        )));
    }
    let damping = r.attr_f64("/", "damping")?;
    if !(damping.is_finite() && damping >= 0.0) {
        return Err(r.err(format!(
            "attribute damping: expected a number >= 0 (1/s), found {damping}"
        )));
    }
    let nodes: Vec<[f64; 3]> = r.rows("nodes", None)?;
    let n = nodes.len();
    if n == 0 {
        return Err(r.err("dataset nodes: expected at least one node, found 0"));
    }
    let node_grid: Vec<[i32; 3]> = r.rows("node_grid", Some(n))?;
    let elements: Vec<[u32; 8]> = r.rows("elements", None)?;
    let masses: Vec<f64> = r.vec("masses", Some(n))?;
    let fixed_nodes: Vec<u32> = r.vec("fixed_nodes", None)?;
    let loaded_nodes: Vec<u32> = r.vec("loaded_nodes", None)?;
    let pairs: Vec<[u32; 2]> = r.rows("springs/pairs", None)?;
    let s = pairs.len();
    let codes: Vec<u8> = r.vec("springs/kind", Some(s))?;
    let rest_length: Vec<f64> = r.vec("springs/rest_length", Some(s))?;
    let stiffness: Vec<f64> = r.vec("springs/stiffness", Some(s))?;

    if let Some(i) = nodes.iter().position(|p| !p.iter().all(|c| c.is_finite())) {
        return Err(r.err(format!(
            "dataset nodes: row {i} is not finite: {:?}",
            nodes[i]
        )));
    }
    if let Some(i) = masses.iter().position(|m| !(m.is_finite() && *m > 0.0)) {
        return Err(r.err(format!(
            "dataset masses: expected positive masses (kg), found {} at node {i}",
            masses[i]
        )));
    }
    let in_range = |name: &str, v: &[u32]| -> Result<()> {
        match v.iter().position(|x| *x as usize >= n) {
            Some(i) => Err(r.err(format!(
                "dataset {name}: entry {i} is node {} but there are {n} nodes",
                v[i]
            ))),
            None => Ok(()),
        }
    };
    in_range("elements", elements.as_flattened())?;
    in_range("springs/pairs", pairs.as_flattened())?;
    in_range("fixed_nodes", &fixed_nodes)?;
    in_range("loaded_nodes", &loaded_nodes)?;
    if let Some(i) = pairs.iter().position(|[a, b]| a == b) {
        return Err(r.err(format!(
            "dataset springs/pairs: spring {i} links node {} to itself",
            pairs[i][0]
        )));
    }
    let mut kind = Vec::with_capacity(s);
    for (i, c) in codes.iter().enumerate() {
        match SpringKind::from_code(*c) {
            Some(k) => kind.push(k),
            None => {
                return Err(r.err(format!(
                    "dataset springs/kind: spring {i} has kind {c}, expected 0 (structural), 1 (shear) or 2 (flexion)"
                )))
            }
        }
    }
    if let Some(i) = rest_length
        .iter()
        .position(|l| !(l.is_finite() && *l > 0.0))
    {
        return Err(r.err(format!(
            "dataset springs/rest_length: expected positive lengths (m), found {} at spring {i}",
            rest_length[i]
        )));
    }
    if let Some(i) = stiffness.iter().position(|k| !(k.is_finite() && *k >= 0.0)) {
        return Err(r.err(format!(
            "dataset springs/stiffness: expected stiffness >= 0 (N/m), found {} at spring {i}",
            stiffness[i]
        )));
    }
    Ok(SpringSystem {
        level,
        voxel_size,
        nodes,
        node_grid,
        elements,
        masses,
        pairs,
        kind,
        rest_length,
        stiffness,
        damping,
        fixed_nodes,
        loaded_nodes,
    })
}

/// vx-info summary: node, voxel and per-kind spring counts, mass, stiffness.
pub fn summary(path: &Path) -> Result<(String, serde_json::Value)> {
    let sys = read(path)?;
    let mut count = [0usize; 3];
    let mut k = [f64::NAN; 3];
    for (s, kind) in sys.kind.iter().enumerate() {
        count[*kind as usize] += 1;
        k[*kind as usize] = sys.stiffness[s];
    }
    let mass: f64 = sys.masses.iter().sum();
    let text = format!(
        "springs: level {}, voxel size {:?} m\n  {} nodes, {} voxels, {} springs ({} structural, {} shear, {} flexion)\n  total mass {:.6e} kg, stiffness (structural, shear, flexion) {:.4e} {:.4e} {:.4e} N/m, damping {} 1/s\n  {} fixed, {} loaded nodes\n",
        sys.level,
        sys.voxel_size,
        sys.nodes.len(),
        sys.elements.len(),
        sys.pairs.len(),
        count[0],
        count[1],
        count[2],
        mass,
        k[0],
        k[1],
        k[2],
        sys.damping,
        sys.fixed_nodes.len(),
        sys.loaded_nodes.len()
    );
    // A kind without springs has no stiffness: null, not NaN.
    let stiffness = |i: usize| (count[i] > 0).then_some(k[i]);
    let data = serde_json::json!({
        "level": sys.level,
        "voxel_size_m": sys.voxel_size,
        "nodes": sys.nodes.len(),
        "voxels": sys.elements.len(),
        "springs": {"structural": count[0], "shear": count[1], "flexion": count[2]},
        "stiffness_n_per_m": {
            "structural": stiffness(0),
            "shear": stiffness(1),
            "flexion": stiffness(2),
        },
        "total_mass_kg": mass,
        "damping_per_s": sys.damping,
        "fixed_nodes": sys.fixed_nodes.len(),
        "loaded_nodes": sys.loaded_nodes.len(),
    });
    Ok((text, data))
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::springs::lattice::{build, chair_level, LatticeSettings, Stiffness};

    #[test]
    fn round_trip_and_bad_indices() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("s.h5");
        let ls = LatticeSettings {
            density: 700.0,
            stiffness: Stiffness::Youngs(1e5),
            damping: 0.5,
        };
        let mut sys = build(&chair_level(4, 3, 3, 0.02), &ls).unwrap();
        sys.fixed_nodes = vec![0, 3];
        write(&p, &sys, &Provenance::default()).unwrap();
        assert_eq!(read(&p).unwrap(), sys);
        let good = sys.pairs[5][1];
        sys.pairs[5][1] = sys.nodes.len() as u32;
        write(&p, &sys, &Provenance::default()).unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(e.contains("springs/pairs") && e.contains("nodes"), "{e}");
        assert!(!e.contains('\n'));
        sys.pairs[5][1] = good;
        write(&p, &sys, &Provenance::default()).unwrap();
        let (text, data) = summary(&p).unwrap();
        assert!(text.contains("springs"));
        assert_eq!(data["nodes"], serde_json::json!(sys.nodes.len()));
        crate::io::bad_input::check_reader(&p, SPRINGS, "springs/rest_length", read);
    }
}
