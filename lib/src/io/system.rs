//! Schema `voxsim/system`: an assembled FEM system (see docs/formats.md).

use std::path::Path;

use anyhow::Result;
use ndarray::ArrayView;
use sprs::CsMat;

use super::{
    ensure_group, open, write_array_parallel, write_f64_attr, write_f64s_attr, write_matrix4_attr,
    write_rows, write_str_attr, write_str_list_attr, write_u64_attr, write_u64s_attr, write_vec,
    H5Reader, H5Writer, Provenance, SYSTEM,
};
use crate::fem::element::ElementKind;
use crate::model::{FemSystem, Material};

/// Write a sparse CSR matrix as a group with `indptr`, `indices`, `data` and
/// attribute `shape`.
pub fn write_csr(file: &hdf5::File, path: &str, a: &CsMat<f64>, units: &str) -> Result<()> {
    let g = ensure_group(file, path)?;
    let indptr: Vec<u64> = a.indptr().raw_storage().iter().map(|&v| v as u64).collect();
    let indices: Vec<u64> = a.indices().iter().map(|&v| v as u64).collect();
    // K at voxel size 1 is ~0.45 GB: compress its chunks on all threads.
    write_array_parallel(&g, "indptr", ArrayView::from(&indptr[..]), None)?;
    write_array_parallel(&g, "indices", ArrayView::from(&indices[..]), None)?;
    write_array_parallel(&g, "data", ArrayView::from(a.data()), Some(units))?;
    write_u64s_attr(&g, "shape", &[a.rows() as u64, a.cols() as u64])?;
    Ok(())
}

/// Read and validate a CSR matrix group.
pub fn read_csr(r: &H5Reader, path: &str) -> Result<CsMat<f64>> {
    let shape = r.attr_u64s(path, "shape", Some(2))?;
    let (rows, cols) = (shape[0] as usize, shape[1] as usize);
    let indptr: Vec<u64> = r.vec(&format!("{path}/indptr"), Some(rows + 1))?;
    let nnz = indptr.last().copied().unwrap_or(0) as usize;
    let indices: Vec<u64> = r.vec(&format!("{path}/indices"), Some(nnz))?;
    let data: Vec<f64> = r.vec(&format!("{path}/data"), Some(nnz))?;
    if indptr.first() != Some(&0) || indptr.windows(2).any(|w| w[0] > w[1]) {
        return Err(r.err(format!(
            "dataset {path}/indptr: expected non-decreasing offsets starting at 0"
        )));
    }
    if let Some(bad) = indices.iter().find(|&&j| j as usize >= cols) {
        return Err(r.err(format!(
            "dataset {path}/indices: column {bad} out of range (matrix has {cols} columns)"
        )));
    }
    if data.iter().any(|v| !v.is_finite()) {
        return Err(r.err(format!(
            "dataset {path}/data: expected finite values, found NaN or infinity"
        )));
    }
    let indptr: Vec<usize> = indptr.into_iter().map(|v| v as usize).collect();
    let indices: Vec<usize> = indices.into_iter().map(|v| v as usize).collect();
    CsMat::try_new((rows, cols), indptr, indices, data)
        .map_err(|(_, _, _, e)| r.err(format!("group {path}: not a valid CSR matrix ({e}); column indices must be sorted and unique per row")))
}

pub fn write(path: &Path, s: &FemSystem, prov: &Provenance) -> Result<()> {
    let w = H5Writer::create(path, SYSTEM, prov)?;
    let f = &w.file;
    let root = f.as_group()?;
    write_u64_attr(f, "level", s.level as u64)?;
    write_f64s_attr(f, "voxel_size", &s.voxel_size)?;
    write_f64_attr(f, "alpha", s.alpha)?;
    write_f64_attr(f, "beta", s.beta)?;
    write_str_attr(f, "element", s.element.name())?;
    write_matrix4_attr(f, "world_from_grid", &s.world_from_grid)?;
    if let [m] = s.materials.as_slice() {
        write_f64_attr(f, "youngs_modulus", m.youngs_modulus)?;
        write_f64_attr(f, "poisson_ratio", m.poisson_ratio)?;
        write_f64_attr(f, "density", m.density)?;
    }
    write_csr(f, "K", &s.stiffness, "N/m")?;
    let mg = ensure_group(f, "M")?;
    write_vec(&mg, "diagonal", &s.mass, Some("kg"))?;
    write_rows(&root, "nodes", &s.nodes, Some("m"))?;
    write_rows(&root, "elements", &s.elements, None)?;
    write_vec(&root, "element_material", &s.element_material, None)?;
    write_vec(&root, "fixed_dofs", &s.fixed_dofs, None)?;
    write_vec(&root, "fixed_nodes", &s.fixed_nodes, None)?;
    write_vec(&root, "loaded_nodes", &s.loaded_nodes, None)?;
    write_vec(&root, "load_weights", &s.load_weights, Some("m^2"))?;
    let mat = ensure_group(f, "materials")?;
    let names: Vec<String> = s.materials.iter().map(|m| m.name.clone()).collect();
    write_str_list_attr(&mat, "names", &names)?;
    let labels: Vec<u8> = s.materials.iter().map(|m| m.label).collect();
    write_vec(&mat, "label", &labels, None)?;
    let col = |g: fn(&Material) -> f64| s.materials.iter().map(g).collect::<Vec<f64>>();
    write_vec(
        &mat,
        "youngs_modulus",
        &col(|m| m.youngs_modulus),
        Some("Pa"),
    )?;
    write_vec(&mat, "poisson_ratio", &col(|m| m.poisson_ratio), Some("1"))?;
    write_vec(&mat, "density", &col(|m| m.density), Some("kg/m^3"))?;
    w.finish()
}

pub fn read(path: &Path) -> Result<FemSystem> {
    let r = open(path, SYSTEM)?;
    let mut sys = read_parts(&r)?;
    sys.stiffness = read_stiffness_of(&r, sys.ndof())?;
    Ok(sys)
}

/// Some rows of K as stored: `(row, [(column, value)])`, to check a
/// matrix-free K against the file without reading all of it.
pub type StiffnessRows = Vec<(usize, Vec<(usize, f64)>)>;

/// The system without K (an empty 0 x 0 `stiffness`), plus three runs of
/// `rows_per_run` rows of K (start, middle and end of the matrix).
pub fn read_without_stiffness(
    path: &Path,
    rows_per_run: usize,
) -> Result<(FemSystem, StiffnessRows)> {
    let r = open(path, SYSTEM)?;
    let sys = read_parts(&r)?;
    let ndof = sys.ndof();
    let shape = r.attr_u64s("K", "shape", Some(2))?;
    if shape != [ndof as u64, ndof as u64] {
        return Err(r.err(format!(
            "group K: expected shape [{ndof}, {ndof}] (3 DOFs per node, {} nodes), found {shape:?}",
            sys.nodes.len()
        )));
    }
    let indptr: Vec<u64> = r.vec("K/indptr", Some(ndof + 1))?;
    if indptr.first() != Some(&0) || indptr.windows(2).any(|w| w[0] > w[1]) {
        return Err(r.err("dataset K/indptr: expected non-decreasing offsets starting at 0"));
    }
    let run = rows_per_run.min(ndof);
    let mut starts = vec![0, ndof / 2 - run.min(ndof / 2), ndof - run];
    starts.dedup();
    let mut rows = Vec::new();
    for s0 in starts {
        let (a, b) = (indptr[s0] as usize, indptr[s0 + run] as usize);
        let idx: Vec<u64> = r.vec_range("K/indices", a, b)?;
        let val: Vec<f64> = r.vec_range("K/data", a, b)?;
        for row in s0..s0 + run {
            let (p, q) = (indptr[row] as usize - a, indptr[row + 1] as usize - a);
            let mut entries = Vec::with_capacity(q - p);
            for t in p..q {
                let j = idx[t] as usize;
                if j >= ndof || !val[t].is_finite() {
                    return Err(r.err(format!(
                        "group K: row {row} holds column {j} or a non-finite value (matrix has {ndof} columns)"
                    )));
                }
                entries.push((j, val[t]));
            }
            rows.push((row, entries));
        }
    }
    Ok((sys, rows))
}

/// K of a system file (for a system first read without it).
pub fn read_stiffness(path: &Path, ndof: usize) -> Result<CsMat<f64>> {
    let r = open(path, SYSTEM)?;
    read_stiffness_of(&r, ndof)
}

fn read_stiffness_of(r: &H5Reader, ndof: usize) -> Result<CsMat<f64>> {
    let stiffness = read_csr(r, "K")?;
    if stiffness.rows() != ndof || stiffness.cols() != ndof {
        return Err(r.err(format!(
            "group K: expected shape [{ndof}, {ndof}] (3 DOFs per node, {} nodes), found [{}, {}]",
            ndof / 3,
            stiffness.rows(),
            stiffness.cols()
        )));
    }
    check_symmetric(r, &stiffness)?;
    Ok(stiffness)
}

/// The element matrices assume axis-aligned bricks of `voxel_size`: every
/// element's corners must sit at corner 0 plus the corner offsets times the
/// voxel size (to 1e-6 of a voxel), so a damaged coordinate is named here
/// rather than turned into a wrong K.
fn check_bricks(
    r: &H5Reader,
    nodes: &[[f64; 3]],
    elements: &[[u32; 8]],
    voxel_size: [f64; 3],
) -> Result<()> {
    if let Some(a) = (0..3).find(|&a| voxel_size[a] <= 0.0) {
        return Err(r.err(format!(
            "root attribute voxel_size: expected positive lengths, found {voxel_size:?} (axis {a})"
        )));
    }
    let mut used = vec![false; nodes.len()];
    for el in elements {
        for &i in el {
            used[i as usize] = true;
        }
    }
    if let Some(i) = used.iter().position(|&u| !u) {
        return Err(r.err(format!(
            "dataset nodes: node {i} belongs to no element (its rows of K would be empty)"
        )));
    }
    for (e, el) in elements.iter().enumerate() {
        let p0 = nodes[el[0] as usize];
        for (k, off) in crate::fem::element::CORNERS.iter().enumerate() {
            let p = nodes[el[k] as usize];
            for a in 0..3 {
                let want = p0[a] + off[a] as f64 * voxel_size[a];
                if (p[a] - want).abs() > 1e-6 * voxel_size[a] {
                    return Err(r.err(format!(
                        "dataset nodes: node {} (corner {k} of element {e}) is at {:?}, not on a brick of voxel_size {voxel_size:?}",
                        el[k], p
                    )));
                }
            }
        }
    }
    Ok(())
}

/// A randomized symmetry test: x'Ky = y'Kx for pseudo-random x and y holds
/// for every symmetric K and fails for almost every other (one SpMV each).
fn check_symmetric(r: &H5Reader, k: &CsMat<f64>) -> Result<()> {
    let n = k.rows();
    let (x, y) = (
        crate::mg::pseudo_random(n, 1),
        crate::mg::pseudo_random(n, 2),
    );
    let (mut xky, mut ykx, mut scale) = (0.0, 0.0, 0.0);
    for (i, row) in k.outer_iterator().enumerate() {
        for (j, &v) in row.iter() {
            xky += x[i] * v * y[j];
            ykx += y[i] * v * x[j];
            scale += (x[i] * v * y[j]).abs();
        }
    }
    if (xky - ykx).abs() > 1e-10 * scale {
        return Err(r.err(format!(
            "group K: the stiffness matrix is not symmetric (x'Ky = {xky:.6e}, y'Kx = {ykx:.6e} for random x, y); a linear-elastic K must be"
        )));
    }
    Ok(())
}

fn read_parts(r: &H5Reader) -> Result<FemSystem> {
    let level = r.attr_u64("/", "level")? as u32;
    let vs = r.attr_f64s("/", "voxel_size", Some(3))?;
    let voxel_size = [vs[0], vs[1], vs[2]];
    let alpha = r.attr_f64("/", "alpha")?;
    let beta = r.attr_f64("/", "beta")?;
    let nodes: Vec<[f64; 3]> = r.rows("nodes", None)?;
    let n = nodes.len();
    let ndof = 3 * n;
    let stiffness = CsMat::zero((0, 0));
    let mass: Vec<f64> = r.vec("M/diagonal", Some(ndof))?;
    if mass.iter().any(|m| !(m.is_finite() && *m >= 0.0)) {
        return Err(r.err("dataset M/diagonal: expected non-negative finite masses"));
    }
    let elements: Vec<[u32; 8]> = r.rows("elements", None)?;
    if let Some((e, el)) = elements
        .iter()
        .enumerate()
        .find(|(_, el)| el.iter().any(|&a| a as usize >= n))
    {
        return Err(r.err(format!(
            "dataset elements: element {e} refers to node {el:?}, but there are {n} nodes"
        )));
    }
    check_bricks(r, &nodes, &elements, voxel_size)?;
    let element_material: Vec<u16> = r.vec("element_material", Some(elements.len()))?;
    let names = r.attr_strs("materials", "names")?;
    let nm = names.len();
    let labels: Vec<u8> = r.vec("materials/label", Some(nm))?;
    let youngs: Vec<f64> = r.vec("materials/youngs_modulus", Some(nm))?;
    let poisson: Vec<f64> = r.vec("materials/poisson_ratio", Some(nm))?;
    let density: Vec<f64> = r.vec("materials/density", Some(nm))?;
    let materials: Vec<Material> = (0..nm)
        .map(|i| Material {
            name: names[i].clone(),
            label: labels[i],
            youngs_modulus: youngs[i],
            poisson_ratio: poisson[i],
            density: density[i],
        })
        .collect();
    for m in &materials {
        // (Every value read is finite: the reader checks.)
        let bad = if m.youngs_modulus <= 0.0 {
            Some(("youngs_modulus", m.youngs_modulus, "a positive modulus, Pa"))
        } else if !(m.poisson_ratio > -1.0 && m.poisson_ratio < 0.5) {
            Some(("poisson_ratio", m.poisson_ratio, "a ratio in (-1, 0.5)"))
        } else if m.density <= 0.0 {
            Some(("density", m.density, "a positive density, kg/m^3"))
        } else {
            None
        };
        if let Some((what, v, expected)) = bad {
            return Err(r.err(format!(
                "dataset materials/{what}: material {:?} has {v}; expected {expected}",
                m.name
            )));
        }
    }
    for (name, v) in [("alpha", alpha), ("beta", beta)] {
        if v < 0.0 {
            return Err(r.err(format!(
                "root attribute {name}: expected a non-negative Rayleigh coefficient, found {v}"
            )));
        }
    }
    if let Some(bad) = element_material.iter().find(|&&m| m as usize >= nm) {
        return Err(r.err(format!(
            "dataset element_material: material {bad} out of range ({nm} materials)"
        )));
    }
    let fixed_dofs: Vec<u32> = r.vec("fixed_dofs", None)?;
    if let Some(bad) = fixed_dofs.iter().find(|&&d| d as usize >= ndof) {
        return Err(r.err(format!(
            "dataset fixed_dofs: DOF {bad} out of range ({ndof} DOFs)"
        )));
    }
    if fixed_dofs.windows(2).any(|w| w[0] >= w[1]) {
        return Err(r.err("dataset fixed_dofs: expected strictly ascending DOF indices"));
    }
    let check_nodes = |name: &str| -> Result<Vec<u32>> {
        let v: Vec<u32> = r.vec(name, None)?;
        if let Some(bad) = v.iter().find(|&&a| a as usize >= n) {
            return Err(r.err(format!(
                "dataset {name}: node {bad} out of range ({n} nodes)"
            )));
        }
        Ok(v)
    };
    let fixed_nodes = check_nodes("fixed_nodes")?;
    let loaded_nodes = check_nodes("loaded_nodes")?;
    let load_weights = super::hierarchy::load_weights(r, "", loaded_nodes.len())?;
    let world_from_grid = if r.has_attr("/", "world_from_grid") {
        let v = r.attr_f64s("/", "world_from_grid", Some(16))?;
        let a: crate::geom::affine::Affine =
            std::array::from_fn(|i| std::array::from_fn(|j| v[4 * i + j]));
        if a[3] != [0.0, 0.0, 0.0, 1.0] || crate::geom::affine::det3(&a) == 0.0 {
            return Err(r.err(
                "attribute world_from_grid: expected an invertible affine with last row 0 0 0 1"
                    .to_string(),
            ));
        }
        a
    } else {
        crate::geom::affine::IDENTITY
    };
    // Files written before the attribute (or by other programs) are of
    // the trilinear brick.
    let element = if r.has_attr("/", "element") {
        let name = r.attr_str("/", "element")?;
        ElementKind::from_name(&name).ok_or_else(|| {
            let known: Vec<String> = ElementKind::ALL
                .iter()
                .map(|k| format!("{:?}", k.name()))
                .collect();
            r.err(format!(
                "root attribute element: expected {}, found {name:?}",
                known.join(" or ")
            ))
        })?
    } else {
        ElementKind::Trilinear
    };
    Ok(FemSystem {
        level,
        voxel_size,
        nodes,
        elements,
        element_material,
        materials,
        stiffness,
        mass,
        alpha,
        beta,
        element,
        fixed_nodes,
        fixed_dofs,
        loaded_nodes,
        load_weights,
        world_from_grid,
    })
}
