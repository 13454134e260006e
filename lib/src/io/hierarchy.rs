//! Schema `voxsim/hierarchy` (see docs/formats.md): the multiresolution
//! voxel meshes written by vx-pyramid.
//!
//! Layout:
//! - root attributes `spacing`, `origin` (f64[3], metres), `dims` (u64[3]),
//!   `levels` (u64[], the scales, ascending);
//! - `/levels/<s>/` per level (s = voxel size in scan voxels) with datasets
//!   `voxels` (E x 3 i32), `elements` (E x 8 u32), `nodes` (N x 3 f64, m),
//!   `node_grid` (N x 3 i32), `intensity` (E f32), `material` (E u8),
//!   `fixed_nodes`, `loaded_nodes` (u32), `load_weights` (f64 per loaded
//!   node, m^2; absent or empty: the load is spread evenly), `fraction` (E
//!   f64, the occupied volume fraction per voxel; absent: 1), the derived per-node flags
//!   `fixed_mask`, `loaded_mask` (N u8, for viewers; not read back) and attributes `scale` (u64),
//!   `voxel_size` (f64[3], m), `grid_dims` (u64[3]);
//! - `/levels/<s>/maps/<c>/` per coarser level c: `element` (N u32),
//!   `local` (N x 3 f64), `inside` (N u8).

use std::path::Path;

use anyhow::{Context as _, Result};

use super::{
    ensure_group, open, write_f64s_attr, write_rows, write_u64_attr, write_u64s_attr, write_vec,
    H5Reader, H5Writer, Provenance, HIERARCHY,
};
use crate::model::{Hierarchy, Level, LevelMap};

/// Write a hierarchy atomically.
pub fn write(path: &Path, h: &Hierarchy, prov: &Provenance) -> Result<()> {
    let w = H5Writer::create(path, HIERARCHY, prov)?;
    write_into(&w, h).with_context(|| format!("{}: writing hierarchy", path.display()))?;
    w.finish()
}

fn write_into(w: &H5Writer, h: &Hierarchy) -> Result<()> {
    let root = w.file.as_group()?;
    write_f64s_attr(&root, "spacing", &h.spacing)?;
    write_f64s_attr(&root, "origin", &h.origin)?;
    super::write_affine_attr(&root, &h.affine)?;
    write_u64s_attr(&root, "dims", &h.dims.map(|d| d as u64))?;
    let scales: Vec<u64> = h.levels.iter().map(|l| l.scale as u64).collect();
    write_u64s_attr(&root, "levels", &scales)?;
    ensure_group(&w.file, "levels")?;
    for level in &h.levels {
        let g = ensure_group(&w.file, &format!("levels/{}", level.scale))?;
        write_u64_attr(&g, "scale", level.scale as u64)?;
        write_f64s_attr(&g, "voxel_size", &level.voxel_size)?;
        write_u64s_attr(&g, "grid_dims", &level.grid_dims.map(|d| d as u64))?;
        write_rows(&g, "voxels", &level.voxels, None)?;
        write_rows(&g, "elements", &level.elements, None)?;
        write_rows(&g, "nodes", &level.nodes, Some("m"))?;
        write_rows(&g, "node_grid", &level.node_grid, None)?;
        write_vec(&g, "intensity", &level.intensity, None)?;
        write_vec(&g, "material", &level.material, None)?;
        write_vec(&g, "fixed_nodes", &level.fixed_nodes, None)?;
        write_vec(&g, "loaded_nodes", &level.loaded_nodes, None)?;
        write_vec(&g, "load_weights", &level.load_weights, Some("m^2"))?;
        write_vec(&g, "fraction", &level.fraction, Some("1"))?;
        // Derived 0/1 flags per node, for viewers (the XDMF sidecar).
        write_vec(
            &g,
            "fixed_mask",
            &node_flags(level.nodes.len(), &level.fixed_nodes),
            None,
        )?;
        write_vec(
            &g,
            "loaded_mask",
            &node_flags(level.nodes.len(), &level.loaded_nodes),
            None,
        )?;
        for map in &level.maps {
            let m = ensure_group(
                &w.file,
                &format!("levels/{}/maps/{}", level.scale, map.coarse_scale),
            )?;
            write_vec(&m, "element", &map.element, None)?;
            write_rows(&m, "local", &map.local, None)?;
            let inside: Vec<u8> = map.inside.iter().map(|&b| b as u8).collect();
            write_vec(&m, "inside", &inside, None)?;
        }
    }
    Ok(())
}

fn node_flags(n: usize, set: &[u32]) -> Vec<u8> {
    let mut flags = vec![0u8; n];
    for &i in set {
        if let Some(f) = flags.get_mut(i as usize) {
            *f = 1;
        }
    }
    flags
}

/// Read and validate a hierarchy: shapes, index ranges (element node
/// indices < N, node sets < N, map elements < E of the coarse level), map
/// lengths and finite coordinates. Every problem is a one-line error naming
/// the file and dataset.
pub fn read(path: &Path) -> Result<Hierarchy> {
    let r = open(path, HIERARCHY)?;
    let spacing = vec3(&r, "/", "spacing")?;
    if spacing.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(r.err(format!(
            "attribute spacing: expected 3 positive lengths (m), found {spacing:?}"
        )));
    }
    let origin = vec3(&r, "/", "origin")?;
    if origin.iter().any(|v| !v.is_finite()) {
        return Err(r.err(format!(
            "attribute origin: expected 3 finite coordinates (m), found {origin:?}"
        )));
    }
    let dims = dims3(&r, "/", "dims")?;

    let group = r.group("levels")?;
    let mut scales: Vec<u32> = Vec::new();
    for name in group
        .member_names()
        .map_err(|e| r.err(format!("group levels: cannot list: {e}")))?
    {
        match name.parse::<u32>() {
            Ok(s) if s >= 1 && s.to_string() == name => scales.push(s),
            _ => {
                return Err(r.err(format!(
                    "group levels/{name}: expected a level named by its scale (a positive integer)"
                )))
            }
        }
    }
    if scales.is_empty() {
        return Err(r.err("group levels: expected at least one level, found none"));
    }
    scales.sort_unstable();

    let mut levels = Vec::with_capacity(scales.len());
    for &s in &scales {
        levels.push(read_level(&r, s)?);
    }
    // Maps refer to coarser levels: check element indices against them.
    for level in &levels {
        for map in &level.maps {
            let Some(coarse) = levels.iter().find(|l| l.scale == map.coarse_scale) else {
                return Err(r.err(format!(
                    "group levels/{}/maps/{}: no level {} in the file",
                    level.scale, map.coarse_scale, map.coarse_scale
                )));
            };
            let ne = coarse.elements.len();
            if let Some((i, e)) = map
                .element
                .iter()
                .enumerate()
                .find(|(_, &e)| e as usize >= ne)
            {
                return Err(r.err(format!(
                    "dataset levels/{}/maps/{}/element: entry {i} is {e}, expected < {ne} (elements of level {})",
                    level.scale, map.coarse_scale, map.coarse_scale
                )));
            }
        }
    }
    Ok(Hierarchy {
        spacing,
        origin,
        affine: r.affine_attr("/", spacing, origin)?,
        dims,
        levels,
    })
}

fn read_level(r: &H5Reader, scale: u32) -> Result<Level> {
    let base = format!("levels/{scale}");
    let attr_scale = r.attr_u64(&base, "scale")?;
    if attr_scale != scale as u64 {
        return Err(r.err(format!(
            "attribute scale of {base}: expected {scale}, found {attr_scale}"
        )));
    }
    let voxel_size = vec3(r, &base, "voxel_size")?;
    if voxel_size.iter().any(|v| !(v.is_finite() && *v > 0.0)) {
        return Err(r.err(format!(
            "attribute voxel_size of {base}: expected 3 positive lengths (m), found {voxel_size:?}"
        )));
    }
    let grid_dims = dims3(r, &base, "grid_dims")?;

    let voxels: Vec<[i32; 3]> = r.rows(&format!("{base}/voxels"), None)?;
    let ne = voxels.len();
    for (e, v) in voxels.iter().enumerate() {
        if (0..3).any(|a| v[a] < 0 || v[a] as usize >= grid_dims[a]) {
            return Err(r.err(format!(
                "dataset {base}/voxels: row {e} is {v:?}, expected indices inside grid_dims {grid_dims:?}"
            )));
        }
    }
    let elements: Vec<[u32; 8]> = r.rows(&format!("{base}/elements"), Some(ne))?;
    let nodes: Vec<[f64; 3]> = r.rows(&format!("{base}/nodes"), None)?;
    let nn = nodes.len();
    if let Some(i) = nodes.iter().position(|p| p.iter().any(|c| !c.is_finite())) {
        return Err(r.err(format!("dataset {base}/nodes: row {i} is not finite")));
    }
    for (e, el) in elements.iter().enumerate() {
        if let Some(&n) = el.iter().find(|&&n| n as usize >= nn) {
            return Err(r.err(format!(
                "dataset {base}/elements: element {e} refers to node {n}, expected < {nn} (rows of {base}/nodes)"
            )));
        }
    }
    let node_grid: Vec<[i32; 3]> = r.rows(&format!("{base}/node_grid"), Some(nn))?;
    for (i, g) in node_grid.iter().enumerate() {
        if (0..3).any(|a| g[a] < 0 || g[a] as usize > grid_dims[a]) {
            return Err(r.err(format!(
                "dataset {base}/node_grid: row {i} is {g:?}, expected lattice indices within 0..=grid_dims {grid_dims:?}"
            )));
        }
    }
    let intensity: Vec<f32> = r.vec(&format!("{base}/intensity"), Some(ne))?;
    let material: Vec<u8> = r.vec(&format!("{base}/material"), Some(ne))?;
    let fixed_nodes = node_set(r, &base, "fixed_nodes", nn)?;
    let loaded_nodes = node_set(r, &base, "loaded_nodes", nn)?;
    let load_weights = load_weights(r, &base, loaded_nodes.len())?;
    let fraction_path = format!("{base}/fraction");
    let fraction: Vec<f64> = if r.has(&fraction_path) {
        r.vec(&fraction_path, None)?
    } else {
        Vec::new()
    };
    if !fraction.is_empty() && fraction.len() != ne {
        return Err(r.err(format!(
            "dataset {fraction_path}: {} entries, expected {ne} (one per element) or none",
            fraction.len()
        )));
    }
    if let Some(i) = fraction.iter().position(|f| !(*f > 0.0 && *f <= 1.0)) {
        return Err(r.err(format!(
            "dataset {fraction_path}: entry {i} is {}, expected a volume fraction in (0, 1]",
            fraction[i]
        )));
    }

    let mut maps = Vec::new();
    let maps_path = format!("{base}/maps");
    if r.has(&maps_path) {
        let g = r.group(&maps_path)?;
        let mut coarse: Vec<u32> = Vec::new();
        for name in g
            .member_names()
            .map_err(|e| r.err(format!("group {maps_path}: cannot list: {e}")))?
        {
            match name.parse::<u32>() {
                Ok(c) if c > scale && c.to_string() == name => coarse.push(c),
                _ => {
                    return Err(r.err(format!(
                        "group {maps_path}/{name}: expected a coarser level's scale (an integer > {scale})"
                    )))
                }
            }
        }
        coarse.sort_unstable();
        for c in coarse {
            let mp = format!("{maps_path}/{c}");
            let element: Vec<u32> = r.vec(&format!("{mp}/element"), Some(nn))?;
            let local: Vec<[f64; 3]> = r.rows(&format!("{mp}/local"), Some(nn))?;
            let inside_raw: Vec<u8> = r.vec(&format!("{mp}/inside"), Some(nn))?;
            if let Some(i) = inside_raw.iter().position(|&b| b > 1) {
                return Err(r.err(format!(
                    "dataset {mp}/inside: entry {i} is {}, expected 0 or 1",
                    inside_raw[i]
                )));
            }
            // Inside nodes lie in their element; outside ones extrapolate
            // the nearest element's trilinear field.
            if let Some(i) = local.iter().zip(&inside_raw).position(|(l, &ins)| {
                l.iter()
                    .any(|x| !(x.is_finite() && (ins == 0 || (-1e-9..=1.0 + 1e-9).contains(x))))
            }) {
                return Err(r.err(format!(
                    "dataset {mp}/local: row {i} is {:?}, expected local coordinates in [0, 1] for a node inside its element (inside = 1)",
                    local[i]
                )));
            }
            let inside = inside_raw.iter().map(|&b| b == 1).collect();
            maps.push(LevelMap {
                coarse_scale: c,
                element,
                local,
                inside,
            });
        }
    }

    Ok(Level {
        scale,
        voxel_size,
        grid_dims,
        voxels,
        elements,
        nodes,
        node_grid,
        intensity,
        material,
        fixed_nodes,
        loaded_nodes,
        load_weights,
        fraction,
        maps,
    })
}

/// The optional per-loaded-node surface shares (m^2) at `base`: none or one
/// per loaded node, finite and >= 0, with a positive sum.
pub(crate) fn load_weights(r: &H5Reader, base: &str, loaded: usize) -> Result<Vec<f64>> {
    let path = if base.is_empty() {
        "load_weights".to_string()
    } else {
        format!("{base}/load_weights")
    };
    if !r.has(&path) {
        return Ok(Vec::new());
    }
    let w: Vec<f64> = r.vec(&path, None)?;
    if w.is_empty() {
        return Ok(w);
    }
    if w.len() != loaded {
        return Err(r.err(format!(
            "dataset {path}: {} entries, expected {loaded} (one per loaded node) or none",
            w.len()
        )));
    }
    if let Some(i) = w.iter().position(|x| x.is_nan() || *x < 0.0) {
        return Err(r.err(format!(
            "dataset {path}: entry {i} is {}, expected a surface share >= 0 m^2",
            w[i]
        )));
    }
    if w.iter().sum::<f64>() <= 0.0 {
        return Err(r.err(format!(
            "dataset {path}: the shares sum to 0, expected a positive area"
        )));
    }
    Ok(w)
}

fn node_set(r: &H5Reader, base: &str, name: &str, nn: usize) -> Result<Vec<u32>> {
    let path = format!("{base}/{name}");
    let v: Vec<u32> = r.vec(&path, None)?;
    if let Some(&n) = v.iter().find(|&&n| n as usize >= nn) {
        return Err(r.err(format!(
            "dataset {path}: node {n} out of range, expected < {nn} (rows of {base}/nodes)"
        )));
    }
    Ok(v)
}

fn vec3(r: &H5Reader, obj: &str, name: &str) -> Result<[f64; 3]> {
    let v = r.attr_f64s(obj, name, Some(3))?;
    Ok([v[0], v[1], v[2]])
}

fn dims3(r: &H5Reader, obj: &str, name: &str) -> Result<[usize; 3]> {
    let v = r.attr_u64s(obj, name, Some(3))?;
    if v.contains(&0) {
        return Err(r.err(format!(
            "attribute {name} of {obj}: expected 3 positive sizes, found {v:?}"
        )));
    }
    Ok([v[0] as usize, v[1] as usize, v[2] as usize])
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A two-level hierarchy of a 2x1x1 bar, built by hand.
    pub(crate) fn sample() -> Hierarchy {
        let h = 0.001;
        let mut nodes = Vec::new();
        let mut node_grid = Vec::new();
        for k in 0..2 {
            for j in 0..2 {
                for i in 0..3 {
                    node_grid.push([i, j, k]);
                    nodes.push([i as f64 * h, j as f64 * h, k as f64 * h]);
                }
            }
        }
        let id = |i: u32, j: u32, k: u32| i + 3 * j + 6 * k;
        let el = |i: u32| {
            [
                id(i, 0, 0),
                id(i + 1, 0, 0),
                id(i + 1, 1, 0),
                id(i, 1, 0),
                id(i, 0, 1),
                id(i + 1, 0, 1),
                id(i + 1, 1, 1),
                id(i, 1, 1),
            ]
        };
        let fine = Level {
            scale: 1,
            voxel_size: [h; 3],
            grid_dims: [2, 1, 1],
            voxels: vec![[0, 0, 0], [1, 0, 0]],
            elements: vec![el(0), el(1)],
            nodes,
            node_grid,
            intensity: vec![1.0, 2.0],
            material: vec![3, 3],
            fixed_nodes: vec![0, 3, 6, 9],
            loaded_nodes: vec![],
            load_weights: Vec::new(),
            fraction: Vec::new(),
            maps: vec![LevelMap {
                coarse_scale: 2,
                element: vec![0; 12],
                local: (0..12).map(|n| [(n % 3) as f64 / 2.0, 0.0, 0.0]).collect(),
                inside: vec![true; 12],
            }],
        };
        let coarse = Level {
            scale: 2,
            voxel_size: [2.0 * h; 3],
            grid_dims: [1, 1, 1],
            voxels: vec![[0, 0, 0]],
            elements: vec![[0, 1, 3, 2, 4, 5, 7, 6]],
            nodes: (0..8)
                .map(|n| {
                    [
                        (n & 1) as f64 * 2.0 * h,
                        ((n >> 1) & 1) as f64 * 2.0 * h,
                        (n >> 2) as f64 * 2.0 * h,
                    ]
                })
                .collect(),
            node_grid: (0..8).map(|n| [n & 1, (n >> 1) & 1, n >> 2]).collect(),
            intensity: vec![1.5],
            material: vec![3],
            fixed_nodes: vec![0],
            loaded_nodes: vec![7],
            load_weights: Vec::new(),
            fraction: Vec::new(),
            maps: vec![],
        };
        Hierarchy {
            spacing: [h; 3],
            origin: [0.0; 3],
            affine: crate::geom::affine::grid([h; 3], [0.0; 3]),
            dims: [2, 1, 1],
            levels: vec![fine, coarse],
        }
    }

    #[test]
    fn round_trip() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.h5");
        let h = sample();
        write(&path, &h, &Provenance::default()).unwrap();
        let back = read(&path).unwrap();
        assert_eq!(back, h);
    }

    #[test]
    fn rejects_bad_node_index() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.h5");
        let mut h = sample();
        h.levels[0].elements[1][6] = 99;
        write(&path, &h, &Provenance::default()).unwrap();
        let err = format!("{:#}", read(&path).unwrap_err());
        assert!(
            err.contains("levels/1/elements") && err.contains("99"),
            "{err}"
        );
        assert_eq!(err.lines().count(), 1);
    }

    #[test]
    fn rejects_bad_map() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.h5");
        let mut h = sample();
        h.levels[0].maps[0].element[5] = 1;
        write(&path, &h, &Provenance::default()).unwrap();
        let err = format!("{:#}", read(&path).unwrap_err());
        assert!(err.contains("levels/1/maps/2/element"), "{err}");

        let mut h = sample();
        h.levels[0].maps[0].local.pop();
        h.levels[0].maps[0].element.pop();
        h.levels[0].maps[0].inside.pop();
        write(&path, &h, &Provenance::default()).unwrap();
        let err = format!("{:#}", read(&path).unwrap_err());
        assert!(
            err.contains("levels/1/maps/2/element") && err.contains("12"),
            "{err}"
        );
    }

    #[test]
    fn rejects_wrong_lengths_and_sets() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.h5");
        let mut h = sample();
        h.levels[1].intensity.push(0.0);
        write(&path, &h, &Provenance::default()).unwrap();
        let err = format!("{:#}", read(&path).unwrap_err());
        assert!(err.contains("levels/2/intensity"), "{err}");

        let mut h = sample();
        h.levels[1].loaded_nodes = vec![8];
        write(&path, &h, &Provenance::default()).unwrap();
        let err = format!("{:#}", read(&path).unwrap_err());
        assert!(err.contains("levels/2/loaded_nodes"), "{err}");
    }
}
