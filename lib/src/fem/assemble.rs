//! Global assembly of the stiffness K and lumped mass M of one hierarchy
//! level into a [`FemSystem`].
//!
//! The sparsity pattern is computed once from the element-node incidence
//! ([`Pattern::new`]); values are filled after ([`Pattern::fill_stiffness_into`]).
//! Each node owns the three consecutive CSR rows of its DOFs and sums the
//! contributions of its elements in ascending element order, so the result is
//! bit-for-bit the same for any thread count.
//!
//! Mass is lumped by row sum: every element gives rho*V/8 to each of its 8
//! nodes, so the total equals rho times the occupied volume. (The paper's
//! M_ii = rho V / 3 does not conserve mass for this element.)

use anyhow::{bail, Result};
use rayon::prelude::*;
use sprs::CsMat;

use super::element::ElementMatrix;
use crate::model::{FemSystem, Level, Material};

pub use super::material::MaterialTable;

/// The (element, corner) pairs of each node, ascending element, as CSR over
/// the nodes (a counting sort). Every node index must be below `n_nodes`.
pub fn node_corners(n_nodes: usize, elements: &[[u32; 8]]) -> (Vec<usize>, Vec<(u32, u8)>) {
    let mut ptr = vec![0usize; n_nodes + 1];
    for el in elements {
        for &n in el {
            ptr[n as usize + 1] += 1;
        }
    }
    for i in 0..n_nodes {
        ptr[i + 1] += ptr[i];
    }
    let mut fill = ptr.clone();
    let mut corners = vec![(0u32, 0u8); ptr[n_nodes]];
    for (e, el) in elements.iter().enumerate() {
        for (a, &n) in el.iter().enumerate() {
            corners[fill[n as usize]] = (e as u32, a as u8);
            fill[n as usize] += 1;
        }
    }
    (ptr, corners)
}

/// Node-level adjacency and the DOF-level CSR pattern of K.
#[derive(Debug, Clone)]
pub struct Pattern {
    pub n_nodes: usize,
    /// (element, local corner) of each node, ascending element (CSR over
    /// nodes, from [`node_corners`]).
    pub node_elem_ptr: Vec<usize>,
    pub node_elems: Vec<(u32, u8)>,
    /// Neighbour nodes of each node (sharing an element, itself included),
    /// ascending (CSR over nodes).
    pub node_nbr_ptr: Vec<usize>,
    pub node_nbrs: Vec<u32>,
    /// Beside each `node_elems` entry (e, a) of node n: for each corner b
    /// of element e, the position of its node in n's neighbour list, so
    /// filling K needs no search.
    pub corner_slots: Vec<[u16; 8]>,
    /// DOF-level CSR pattern of K.
    pub indptr: Vec<usize>,
    pub indices: Vec<usize>,
}

impl Pattern {
    /// Build the pattern for `elements` over `n_nodes` nodes. Node indices
    /// must be `< n_nodes` (checked).
    pub fn new(n_nodes: usize, elements: &[[u32; 8]]) -> Result<Self> {
        if let Some((e, el)) = elements
            .iter()
            .enumerate()
            .find(|(_, el)| el.iter().any(|&n| n as usize >= n_nodes))
        {
            bail!(
                "element {e} refers to node {:?} but there are only {n_nodes} nodes",
                el
            );
        }
        let (node_elem_ptr, node_elems) = node_corners(n_nodes, elements);
        // Node neighbours: union of the element nodes, sorted, deduplicated.
        let nbr_lists: Vec<Vec<u32>> = (0..n_nodes)
            .into_par_iter()
            .map(|n| {
                let mut v: Vec<u32> = node_elems[node_elem_ptr[n]..node_elem_ptr[n + 1]]
                    .iter()
                    .flat_map(|&(e, _)| elements[e as usize])
                    .collect();
                if v.is_empty() {
                    // An isolated node still gets its diagonal block.
                    v.push(n as u32);
                }
                v.sort_unstable();
                v.dedup();
                v
            })
            .collect();
        let mut node_nbr_ptr = Vec::with_capacity(n_nodes + 1);
        node_nbr_ptr.push(0);
        for l in &nbr_lists {
            node_nbr_ptr.push(node_nbr_ptr.last().copied().unwrap_or(0) + l.len());
        }
        let node_nbrs: Vec<u32> = nbr_lists.into_iter().flatten().collect();
        let mut corner_slots = vec![[0u16; 8]; node_elems.len()];
        let mut too_many = None;
        for n in 0..n_nodes {
            let nbrs = &node_nbrs[node_nbr_ptr[n]..node_nbr_ptr[n + 1]];
            if nbrs.len() > u16::MAX as usize {
                too_many = Some((n, nbrs.len()));
                break;
            }
            for i in node_elem_ptr[n]..node_elem_ptr[n + 1] {
                let el = &elements[node_elems[i].0 as usize];
                for (slot, nb) in corner_slots[i].iter_mut().zip(el) {
                    // Every corner is in the list: it was built from them.
                    *slot = nbrs.partition_point(|&m| m < *nb) as u16;
                }
            }
        }
        if let Some((n, count)) = too_many {
            bail!("node {n} shares elements with {count} nodes, more than a voxel mesh can (at most 27): the elements overlap");
        }
        // DOF pattern: a dense 3x3 block per neighbouring node pair.
        let ndof = 3 * n_nodes;
        let mut indptr = Vec::with_capacity(ndof + 1);
        indptr.push(0usize);
        for n in 0..n_nodes {
            let row_len = 3 * (node_nbr_ptr[n + 1] - node_nbr_ptr[n]);
            for _ in 0..3 {
                indptr.push(indptr.last().copied().unwrap_or(0) + row_len);
            }
        }
        let mut indices = vec![0usize; indptr[ndof]];
        let node_rows: Vec<(usize, &mut [usize])> = split_by_node(&indptr, &mut indices);
        node_rows.into_par_iter().for_each(|(n, rows)| {
            let nbrs = &node_nbrs[node_nbr_ptr[n]..node_nbr_ptr[n + 1]];
            let len = 3 * nbrs.len();
            for r in 0..3 {
                for (k, &m) in nbrs.iter().enumerate() {
                    for d in 0..3 {
                        rows[r * len + 3 * k + d] = 3 * m as usize + d;
                    }
                }
            }
        });
        Ok(Pattern {
            n_nodes,
            node_elem_ptr,
            node_elems,
            node_nbr_ptr,
            node_nbrs,
            corner_slots,
            indptr,
            indices,
        })
    }

    pub fn ndof(&self) -> usize {
        3 * self.n_nodes
    }

    pub fn nnz(&self) -> usize {
        self.indices.len()
    }

    /// Fill the CSR values of K (length `nnz`) from one element matrix per
    /// material; `element_material[e]` indexes `matrices`.
    pub fn fill_stiffness_into(
        &self,
        elements: &[[u32; 8]],
        element_material: &[u16],
        matrices: &[Box<ElementMatrix>],
        values: &mut [f64],
    ) {
        self.fill_stiffness_with(
            elements,
            |e| &*matrices[element_material[e] as usize],
            values,
        )
    }

    /// Fill the CSR values of K from the matrix `matrix(e)` of each element.
    ///
    /// Panics when an element's node is missing from the pattern, which
    /// only a pattern built from other elements can cause.
    pub fn fill_stiffness_with<'m>(
        &self,
        elements: &[[u32; 8]],
        matrix: impl Fn(usize) -> &'m ElementMatrix + Sync,
        values: &mut [f64],
    ) {
        assert_eq!(values.len(), self.nnz());
        let node_rows = split_by_node(&self.indptr, values);
        node_rows.into_par_iter().for_each(|(n, rows)| {
            rows.iter_mut().for_each(|v| *v = 0.0);
            let nbrs = &self.node_nbrs[self.node_nbr_ptr[n]..self.node_nbr_ptr[n + 1]];
            let len = 3 * nbrs.len();
            let entries = self.node_elem_ptr[n]..self.node_elem_ptr[n + 1];
            for (&(e, a), slots) in self.node_elems[entries.clone()]
                .iter()
                .zip(&self.corner_slots[entries])
            {
                let el = &elements[e as usize];
                let ke = matrix(e as usize);
                let a = a as usize;
                for (b, (&nb, &slot)) in el.iter().zip(slots).enumerate() {
                    // A pattern built from other elements would add
                    // stiffness into the wrong entry: that is a bug.
                    let k = slot as usize;
                    assert!(
                        nbrs.get(k) == Some(&nb),
                        "element node missing from the sparsity pattern: the pattern was built from other elements"
                    );
                    for r in 0..3 {
                        let krow = &ke[3 * a + r];
                        let out = &mut rows[r * len + 3 * k..r * len + 3 * k + 3];
                        out[0] += krow[3 * b];
                        out[1] += krow[3 * b + 1];
                        out[2] += krow[3 * b + 2];
                    }
                }
            }
        });
    }

    /// Lumped mass per DOF: each element adds `element_mass[e] / 8` to each
    /// of its nodes (summed in ascending element order).
    pub fn lumped_mass(&self, element_mass: &[f64]) -> Vec<f64> {
        let per_node: Vec<f64> = (0..self.n_nodes)
            .into_par_iter()
            .map(|n| {
                self.node_elems[self.node_elem_ptr[n]..self.node_elem_ptr[n + 1]]
                    .iter()
                    .map(|&(e, _)| element_mass[e as usize] / 8.0)
                    .sum()
            })
            .collect();
        per_node.iter().flat_map(|&m| [m, m, m]).collect()
    }
}

/// Split a CSR array (values or indices) into the three-row chunk of each node.
fn split_by_node<'a, T>(indptr: &[usize], mut data: &'a mut [T]) -> Vec<(usize, &'a mut [T])> {
    let n_nodes = (indptr.len() - 1) / 3;
    let mut out = Vec::with_capacity(n_nodes);
    for n in 0..n_nodes {
        let len = indptr[3 * n + 3] - indptr[3 * n];
        let (head, tail) = std::mem::take(&mut data).split_at_mut(len);
        out.push((n, head));
        data = tail;
    }
    out
}

/// Timings of one assembly, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct AssemblyTimings {
    pub pattern: f64,
    pub values: f64,
}

/// Assemble the FEM system of `level`: K, lumped M, fixed DOFs, materials.
pub fn assemble(level: &Level, table: &MaterialTable, alpha: f64, beta: f64) -> Result<FemSystem> {
    assemble_timed(level, table, alpha, beta).map(|(s, _)| s)
}

/// [`assemble`] that also reports where the time went.
pub fn assemble_timed(
    level: &Level,
    table: &MaterialTable,
    alpha: f64,
    beta: f64,
) -> Result<(FemSystem, AssemblyTimings)> {
    table.validate()?;
    if !(alpha.is_finite() && alpha >= 0.0 && beta.is_finite() && beta >= 0.0) {
        bail!("Rayleigh damping must be non-negative: found alpha = {alpha}, beta = {beta}");
    }
    let h = level.voxel_size;
    if !h.iter().all(|v| v.is_finite() && *v > 0.0) {
        bail!(
            "level {}: voxel size must be positive, found {:?}",
            level.scale,
            h
        );
    }
    if level.elements.is_empty() {
        bail!("level {}: no elements to assemble", level.scale);
    }
    let n_nodes = level.nodes.len();
    // Element materials; only materials in use are kept, in table order.
    let n_el = level.elements.len();
    if level.material.len() != n_el {
        bail!(
            "level {}: {} class labels for {n_el} elements (one per element expected)",
            level.scale,
            level.material.len()
        );
    }
    let mut raw = Vec::with_capacity(n_el);
    for e in 0..n_el {
        let label = level.material[e];
        let Some(i) = table.lookup(label) else {
            bail!(
                "level {}: element {e} has class label {label} but the material table has no entry for it (add a material with label = {label}, or a default)",
                level.scale
            );
        };
        raw.push(i);
    }
    // A partly occupied coarse voxel (the level's `fraction`) keeps the
    // scan's mass and stiffness by the volume-fraction rule: its density
    // and Young's modulus times the fraction, one derived material per
    // (table entry, fraction) in use, in table order, then by fraction
    // descending.
    if !level.fraction.is_empty() && level.fraction.len() != n_el {
        bail!(
            "level {}: {} volume fractions for {n_el} elements",
            level.scale,
            level.fraction.len()
        );
    }
    // Positive floats order as their bits: MAX - bits sorts descending.
    let key = |e: usize| {
        let f = level.fraction.get(e).copied().unwrap_or(1.0);
        (raw[e], u64::MAX - f.to_bits())
    };
    let mut keys: Vec<(usize, u64)> = (0..n_el).map(key).collect();
    keys.sort_unstable();
    keys.dedup();
    if keys.len() > u16::MAX as usize {
        bail!(
            "level {}: {} (material, volume fraction) pairs do not fit u16 material indices",
            level.scale,
            keys.len()
        );
    }
    let materials: Vec<Material> = keys
        .iter()
        .map(|&(i, _)| &table.materials[i])
        .zip(&keys)
        .map(|(m, &(_, bits))| {
            let f = f64::from_bits(u64::MAX - bits);
            if f == 1.0 {
                m.clone()
            } else {
                Material {
                    name: format!("{} (volume fraction {f})", m.name),
                    youngs_modulus: m.youngs_modulus * f,
                    density: m.density * f,
                    ..m.clone()
                }
            }
        })
        .collect();
    let element_material: Vec<u16> = (0..n_el)
        .map(|e| keys.binary_search(&key(e)).expect("every key is listed") as u16)
        .collect();

    let t0 = std::time::Instant::now();
    let pattern = Pattern::new(n_nodes, &level.elements)?;
    let t1 = std::time::Instant::now();
    let matrices: Vec<Box<ElementMatrix>> = materials
        .iter()
        .map(|m| {
            table
                .element
                .stiffness(h, m.youngs_modulus, m.poisson_ratio)
        })
        .collect();
    let mut values = vec![0.0; pattern.nnz()];
    pattern.fill_stiffness_into(&level.elements, &element_material, &matrices, &mut values);
    let volume = h[0] * h[1] * h[2];
    let element_mass: Vec<f64> = element_material
        .iter()
        .map(|&m| materials[m as usize].density * volume)
        .collect();
    let mass = pattern.lumped_mass(&element_mass);
    let t2 = std::time::Instant::now();

    let ndof = pattern.ndof();
    let Pattern {
        indptr, indices, ..
    } = pattern;
    let stiffness = CsMat::new((ndof, ndof), indptr, indices, values);

    let mut fixed_nodes = level.fixed_nodes.clone();
    fixed_nodes.sort_unstable();
    fixed_nodes.dedup();
    if let Some(&bad) = fixed_nodes.iter().find(|&&n| n as usize >= n_nodes) {
        bail!(
            "level {}: fixed node {bad} out of range ({n_nodes} nodes)",
            level.scale
        );
    }
    if let Some(&bad) = level.loaded_nodes.iter().find(|&&n| n as usize >= n_nodes) {
        bail!(
            "level {}: loaded node {bad} out of range ({n_nodes} nodes)",
            level.scale
        );
    }
    let fixed_dofs: Vec<u32> = fixed_nodes
        .iter()
        .flat_map(|&n| [3 * n, 3 * n + 1, 3 * n + 2])
        .collect();
    let system = FemSystem {
        level: level.scale,
        voxel_size: h,
        nodes: level.nodes.clone(),
        elements: level.elements.clone(),
        element_material,
        materials,
        stiffness,
        mass,
        alpha,
        beta,
        element: table.element,
        fixed_nodes,
        fixed_dofs,
        loaded_nodes: level.loaded_nodes.clone(),
        load_weights: level.load_weights.clone(),
        world_from_grid: crate::geom::affine::IDENTITY,
    };
    Ok((
        system,
        AssemblyTimings {
            pattern: (t1 - t0).as_secs_f64(),
            values: (t2 - t1).as_secs_f64(),
        },
    ))
}

/// [`assemble`] with composite coarse elements ([`super::composite`]): the
/// stiffness and mass of each element of `level` condensed from the scan
/// voxels of `scan` (the hierarchy's scale-1 level) under it. Materials are
/// the table's, by label (stresses use the full material).
pub fn assemble_composite(
    level: &Level,
    scan: &Level,
    table: &MaterialTable,
    alpha: f64,
    beta: f64,
) -> Result<(FemSystem, AssemblyTimings)> {
    let plain = Level {
        fraction: Vec::new(),
        ..level.clone()
    };
    let (mut system, mut timings) = assemble_timed(&plain, table, alpha, beta)?;
    let t0 = std::time::Instant::now();
    let (matrices, corner_mass) = super::composite::composite_elements(level, scan, table)?;
    let pattern = Pattern::new(level.nodes.len(), &level.elements)?;
    let mut values = vec![0.0; pattern.nnz()];
    pattern.fill_stiffness_with(&level.elements, |e| &matrices[e], &mut values);
    let mut node_mass = vec![0.0; level.nodes.len()];
    for (el, m) in level.elements.iter().zip(&corner_mass) {
        for (c, &n) in el.iter().enumerate() {
            node_mass[n as usize] += m[c];
        }
    }
    let ndof = pattern.ndof();
    let Pattern {
        indptr, indices, ..
    } = pattern;
    system.stiffness = CsMat::new((ndof, ndof), indptr, indices, values);
    system.mass = node_mass.iter().flat_map(|&m| [m, m, m]).collect();
    timings.values += t0.elapsed().as_secs_f64();
    Ok((system, timings))
}

pub use crate::geom::box_level;

#[cfg(test)]
mod tests {
    use super::*;

    pub(crate) fn steel() -> Material {
        Material {
            name: "test".into(),
            label: 1,
            youngs_modulus: 2e5,
            poisson_ratio: 0.3,
            density: 7800.0,
        }
    }

    fn spmv(a: &CsMat<f64>, x: &[f64]) -> Vec<f64> {
        let mut y = vec![0.0; a.rows()];
        for (i, row) in a.outer_iterator().enumerate() {
            y[i] = row.iter().map(|(j, v)| v * x[j]).sum();
        }
        y
    }

    #[test]
    fn a_level_without_a_label_per_element_is_refused() {
        // Once a missing label silently became label 0.
        let mut level = box_level([2, 1, 1], [1e-3; 3]);
        level.material.pop();
        let table = MaterialTable::homogeneous(steel());
        let err = assemble(&level, &table, 0.0, 0.0).unwrap_err().to_string();
        assert!(err.contains("1 class labels for 2 elements"), "{err}");
    }

    #[test]
    fn partly_filled_voxels_scale_density_and_modulus_by_their_fraction() {
        let mut level = box_level([2, 1, 1], [1e-3; 3]);
        level.fraction = vec![0.25, 1.0];
        let table = MaterialTable::homogeneous(steel());
        let sys = assemble(&level, &table, 0.0, 0.0).unwrap();
        assert_eq!(sys.materials.len(), 2);
        assert_eq!(sys.element_material, [1, 0]);
        let m = &sys.materials[1];
        assert_eq!(m.youngs_modulus, 0.25 * steel().youngs_modulus);
        assert_eq!(m.density, 0.25 * steel().density);
        assert!(m.name.contains("volume fraction 0.25"), "{}", m.name);
        let mass: f64 = sys.mass.iter().sum::<f64>() / 3.0;
        let want = 1.25 * steel().density * 1e-9;
        assert!((mass - want).abs() <= 1e-12 * want);
        // The element stiffness is a quarter of the full one.
        let full = assemble(&box_level([2, 1, 1], [1e-3; 3]), &table, 0.0, 0.0).unwrap();
        let (a, b) = (
            sys.stiffness.get(0, 0).unwrap(),
            full.stiffness.get(0, 0).unwrap(),
        );
        assert!((a - 0.25 * b).abs() <= 1e-12 * b);
    }

    #[test]
    fn rigid_motions_are_in_the_kernel_and_mass_is_conserved() {
        let level = box_level([3, 2, 4], [1e-3, 2e-3, 1.5e-3]);
        let sys = assemble(&level, &MaterialTable::homogeneous(steel()), 0.0, 0.0).unwrap();
        let k = &sys.stiffness;
        // Symmetric.
        let kt = k.transpose_view().to_csr();
        let max = k.data().iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for (i, row) in k.outer_iterator().enumerate() {
            for (j, v) in row.iter() {
                let w = kt.get(i, j).copied().unwrap_or(0.0);
                assert!((v - w).abs() <= 1e-14 * max);
            }
        }
        let n = sys.nodes.len();
        let w = [0.2, -0.7, 0.4];
        let mut motions: Vec<Vec<f64>> = Vec::new();
        for c in 0..3 {
            let mut t = vec![0.0; 3 * n];
            for i in 0..n {
                t[3 * i + c] = 1.0;
            }
            motions.push(t);
        }
        let mut r = vec![0.0; 3 * n];
        for (i, x) in sys.nodes.iter().enumerate() {
            r[3 * i] = w[1] * x[2] - w[2] * x[1];
            r[3 * i + 1] = w[2] * x[0] - w[0] * x[2];
            r[3 * i + 2] = w[0] * x[1] - w[1] * x[0];
        }
        motions.push(r);
        for u in &motions {
            let f = spmv(k, u);
            let scale = max * u.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(f.iter().all(|v| v.abs() < 1e-11 * scale));
        }
        let total: f64 = sys.mass.iter().step_by(3).sum();
        let vol = 3.0 * 2.0 * 4.0 * 1e-3 * 2e-3 * 1.5e-3;
        assert!((total - 7800.0 * vol).abs() < 1e-12 * total);
    }

    #[test]
    fn free_block_has_exactly_six_zero_eigenvalues() {
        let level = box_level([2, 2, 3], [1.0, 1.0, 1.0]);
        let sys = assemble(&level, &MaterialTable::homogeneous(steel()), 0.0, 0.0).unwrap();
        let n = sys.ndof();
        let dense = nalgebra::DMatrix::from_fn(n, n, |i, j| {
            sys.stiffness.get(i, j).copied().unwrap_or(0.0)
        });
        let mut ev: Vec<f64> = dense
            .symmetric_eigen()
            .eigenvalues
            .iter()
            .copied()
            .collect();
        ev.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let max = ev[n - 1];
        assert_eq!(
            ev.iter().filter(|v| v.abs() < 1e-10 * max).count(),
            6,
            "{:?}",
            &ev[..8]
        );
        assert!(ev[6] > 1e-6 * max);
    }

    #[test]
    fn assembly_is_identical_for_any_thread_count() {
        let mut level = box_level([5, 4, 6], [1e-3; 3]);
        // Two materials to exercise the per-material matrices.
        for (e, m) in level.material.iter_mut().enumerate() {
            *m = if e % 3 == 0 { 2 } else { 1 };
        }
        let mut soft = steel();
        soft.label = 2;
        soft.youngs_modulus = 1e3;
        let table = MaterialTable {
            materials: vec![steel(), soft],
            fallback: None,
            element: Default::default(),
        };
        let run = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| assemble(&level, &table, 0.0, 0.0).unwrap())
        };
        let a = run(1);
        let b = run(3);
        assert_eq!(
            a.stiffness.indptr().raw_storage(),
            b.stiffness.indptr().raw_storage()
        );
        assert_eq!(a.stiffness.indices(), b.stiffness.indices());
        let bits = |s: &FemSystem| {
            s.stiffness
                .data()
                .iter()
                .map(|v| v.to_bits())
                .collect::<Vec<_>>()
        };
        assert_eq!(bits(&a), bits(&b));
        assert_eq!(a.mass, b.mass);
        assert_eq!(a.materials.len(), 2);
    }

    #[test]
    fn missing_material_is_reported_by_label() {
        let level = box_level([1, 1, 1], [1.0; 3]);
        let table = MaterialTable {
            materials: vec![Material {
                label: 7,
                ..steel()
            }],
            fallback: None,
            element: Default::default(),
        };
        let err = assemble(&level, &table, 0.0, 0.0).unwrap_err().to_string();
        assert!(err.contains("label 1"), "{err}");
    }
}
