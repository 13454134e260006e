//! The matrix-free fine-level operator `a K + b M` of a voxel mesh.
//!
//! Every voxel is the same box, so K u is the sum over elements of one
//! 24x24 matrix per material times the element's 24 displacements (a dense
//! mat-vec the compiler vectorizes). The nodes are cut into contiguous
//! ranges, one parallel task each; a task computes the forces of every
//! element touching its range, in ascending element order, and adds only
//! those on its own nodes. So each node sums its corners in ascending
//! element order whatever the ranges: no CSR of K, no force buffer, no write
//! conflicts, and the same bits for any thread count. Elements on a range's
//! edge are computed by both neighbours (about 5 % more work on the phantom;
//! mesh nodes and elements come in lattice order). Vectors are full DOF
//! vectors (`3 * node + component`); fixed DOFs are held at zero on input
//! and output.

use anyhow::{bail, Result};
use rayon::prelude::*;

use crate::fem::element::{brick_stiffness, ElementMatrix};
use crate::model::FemSystem;

/// Nodes handled per parallel task of the diagonal.
const NODE_CHUNK: usize = 256;
/// Fewest nodes in one range of an apply: smaller ranges repeat more edge
/// elements.
const MIN_RANGE_NODES: usize = 4096;

/// A contiguous node range of an apply and the elements touching it.
#[derive(Debug, Clone)]
struct NodeRange {
    start: usize,
    end: usize,
    /// Ascending.
    elements: Vec<u32>,
}

/// K and the lumped M of a voxel mesh without an assembled K.
#[derive(Debug, Clone)]
pub struct ElementOperator {
    pub n_nodes: usize,
    pub elements: Vec<[u32; 8]>,
    pub element_material: Vec<u16>,
    /// One element stiffness per material, N/m.
    pub matrices: Vec<Box<ElementMatrix>>,
    /// (element, local corner) of each node, ascending element (CSR).
    node_ptr: Vec<usize>,
    node_elem: Vec<(u32, u8)>,
    /// Lumped mass per DOF, kg.
    pub mass: Vec<f64>,
    /// False at fixed DOFs.
    pub free: Vec<bool>,
    /// Diagonal of K per DOF (zero where fixed).
    pub k_diag: Vec<f64>,
    /// The node ranges of an apply (they cover 0..n_nodes in order).
    ranges: Vec<NodeRange>,
}

impl ElementOperator {
    /// The operator of an assembled system (its K is not read: it is
    /// rebuilt from the voxel size and materials, the rule of
    /// `fem::assemble`).
    pub fn new(sys: &FemSystem) -> Result<Self> {
        let n_nodes = sys.nodes.len();
        let ndof = 3 * n_nodes;
        if sys.mass.len() != ndof {
            bail!(
                "mass has {} entries, expected {ndof} (3 x {n_nodes} nodes)",
                sys.mass.len()
            );
        }
        if sys.element_material.len() != sys.elements.len() {
            bail!(
                "element_material has {} entries, expected one per element ({})",
                sys.element_material.len(),
                sys.elements.len()
            );
        }
        if let Some(&m) = sys
            .element_material
            .iter()
            .find(|&&m| m as usize >= sys.materials.len())
        {
            bail!(
                "element material index {m} out of range ({} materials)",
                sys.materials.len()
            );
        }
        let matrices: Vec<Box<ElementMatrix>> = sys
            .materials
            .iter()
            .map(|m| brick_stiffness(sys.voxel_size, m.youngs_modulus, m.poisson_ratio))
            .collect();
        if let Some(n) = sys
            .elements
            .iter()
            .flatten()
            .find(|&&n| n as usize >= n_nodes)
        {
            bail!("an element refers to node {n}, but there are {n_nodes} nodes");
        }
        let (node_ptr, node_elem) = crate::fem::assemble::node_corners(n_nodes, &sys.elements);
        let mut free = vec![true; ndof];
        for &d in &sys.fixed_dofs {
            match free.get_mut(d as usize) {
                Some(f) => *f = false,
                None => bail!("fixed DOF {d} out of range ({ndof} DOFs)"),
            }
        }
        let mut op = ElementOperator {
            n_nodes,
            elements: sys.elements.clone(),
            element_material: sys.element_material.clone(),
            matrices,
            node_ptr,
            node_elem,
            mass: sys.mass.clone(),
            free,
            k_diag: Vec::new(),
            ranges: Vec::new(),
        };
        op.k_diag = op.diagonal_of_k();
        // Two ranges per thread (for balance), each of at least
        // MIN_RANGE_NODES.
        let count = (2 * rayon::current_num_threads())
            .min(n_nodes.div_ceil(MIN_RANGE_NODES))
            .max(1);
        op.ranges = op.node_ranges(count);
        Ok(op)
    }

    /// `count` contiguous ranges of about equal size. The ranges change only
    /// how much edge work is repeated, never the result.
    fn node_ranges(&self, count: usize) -> Vec<NodeRange> {
        let count = count.max(1);
        let size = self.n_nodes.div_ceil(count).max(1);
        (0..self.n_nodes.max(1))
            .step_by(size)
            .map(|start| {
                let end = (start + size).min(self.n_nodes);
                let mut elements: Vec<u32> = (start..end)
                    .flat_map(|n| self.node_elements(n).iter().map(|&(e, _)| e))
                    .collect();
                elements.sort_unstable();
                elements.dedup();
                NodeRange {
                    start,
                    end,
                    elements,
                }
            })
            .collect()
    }

    pub fn ndof(&self) -> usize {
        3 * self.n_nodes
    }

    /// (element, local corner) pairs of node `n`.
    pub fn node_elements(&self, n: usize) -> &[(u32, u8)] {
        &self.node_elem[self.node_ptr[n]..self.node_ptr[n + 1]]
    }

    fn diagonal_of_k(&self) -> Vec<f64> {
        let mut d = vec![0.0; self.ndof()];
        d.par_chunks_mut(3 * NODE_CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, out) in chunk.chunks_exact_mut(3).enumerate() {
                    let n = c * NODE_CHUNK + k;
                    for &(e, a) in self.node_elements(n) {
                        let ke = &self.matrices[self.element_material[e as usize] as usize];
                        for r in 0..3 {
                            out[r] += ke[3 * a as usize + r][3 * a as usize + r];
                        }
                    }
                    for r in 0..3 {
                        if !self.free[3 * n + r] {
                            out[r] = 0.0;
                        }
                    }
                }
            });
        d
    }

    /// y = a K x + b M x on the free DOFs (x must be zero at fixed DOFs; y
    /// is zero there).
    pub fn apply(&self, a: f64, b: f64, x: &[f64], y: &mut [f64]) {
        assert_eq!(x.len(), self.ndof());
        assert_eq!(y.len(), self.ndof());
        let mut parts: Vec<&mut [f64]> = Vec::with_capacity(self.ranges.len());
        let mut rest = y;
        for r in &self.ranges {
            let (head, tail) = rest.split_at_mut(3 * (r.end - r.start));
            parts.push(head);
            rest = tail;
        }
        parts
            .into_par_iter()
            .zip(self.ranges.par_iter())
            .for_each(|(out, range)| self.apply_range(a, b, x, range, out));
    }

    /// One range of an apply: `out` is y on the range's nodes.
    fn apply_range(&self, a: f64, b: f64, x: &[f64], range: &NodeRange, out: &mut [f64]) {
        apply_range_dispatch(self, a, b, x, range, out);
    }

    #[inline(always)]
    fn apply_range_body(&self, a: f64, b: f64, x: &[f64], range: &NodeRange, out: &mut [f64]) {
        out.iter_mut().for_each(|v| *v = 0.0);
        let (lo, hi) = (range.start as u32, range.end as u32);
        for &e in &range.elements {
            let el = &self.elements[e as usize];
            let ke = &self.matrices[self.element_material[e as usize] as usize];
            let mut ue = [0.0; 24];
            for (q, &nb) in el.iter().enumerate() {
                let s = 3 * nb as usize;
                ue[3 * q..3 * q + 3].copy_from_slice(&x[s..s + 3]);
            }
            // K_e is symmetric: its row j is its column j.
            let mut acc = [0.0; 24];
            for (j, row) in ke.iter().enumerate() {
                let uj = ue[j];
                for i in 0..24 {
                    acc[i] += uj * row[i];
                }
            }
            for (q, &nb) in el.iter().enumerate() {
                if (lo..hi).contains(&nb) {
                    let s = 3 * (nb - lo) as usize;
                    out[s] += acc[3 * q];
                    out[s + 1] += acc[3 * q + 1];
                    out[s + 2] += acc[3 * q + 2];
                }
            }
        }
        let first = 3 * range.start;
        for (i, v) in out.iter_mut().enumerate() {
            let d = first + i;
            *v = if self.free[d] {
                a * *v + b * self.mass[d] * x[d]
            } else {
                0.0
            };
        }
    }

    /// Y = a K X + b M X for `k` vectors stored one after another.
    pub fn apply_block(&self, a: f64, b: f64, x: &[f64], y: &mut [f64], k: usize) {
        let n = self.ndof();
        assert_eq!(x.len(), n * k);
        assert_eq!(y.len(), n * k);
        y.par_chunks_mut(n)
            .zip(x.par_chunks(n))
            .for_each(|(yv, xv)| self.apply(a, b, xv, yv));
    }

    /// Connected pieces of the mesh that hold no fixed DOF: their DOF count
    /// (zero when every piece is held).
    pub fn floating_dofs(&self) -> usize {
        // Union-find over the element connectivity.
        let mut parent: Vec<u32> = (0..self.n_nodes as u32).collect();
        fn find(p: &mut [u32], mut i: u32) -> u32 {
            while p[i as usize] != i {
                p[i as usize] = p[p[i as usize] as usize];
                i = p[i as usize];
            }
            i
        }
        for el in &self.elements {
            let r0 = find(&mut parent, el[0]);
            for &n in &el[1..] {
                let r = find(&mut parent, n);
                if r != r0 {
                    parent[r as usize] = r0;
                }
            }
        }
        let mut held = vec![false; self.n_nodes];
        for n in 0..self.n_nodes {
            if (0..3).any(|c| !self.free[3 * n + c]) {
                let r = find(&mut parent, n as u32);
                held[r as usize] = true;
            }
        }
        (0..self.n_nodes)
            .filter(|&n| !held[find(&mut parent, n as u32) as usize])
            .map(|n| (0..3).filter(|&c| self.free[3 * n + c]).count())
            .sum()
    }
}

/// The element loop compiled for AVX2 too and picked at run time by the
/// multiversion crate (4-wide vectors; Rust never fuses a multiply and an
/// add, so the results have the same bits as the SSE2 baseline).
#[multiversion::multiversion(targets("x86_64+avx2"))]
fn apply_range_dispatch(
    op: &ElementOperator,
    a: f64,
    b: f64,
    x: &[f64],
    range: &NodeRange,
    out: &mut [f64],
) {
    op.apply_range_body(a, b, x, range, out);
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::{assemble, box_level, MaterialTable};
    use crate::model::Material;

    fn material(label: u8, e: f64) -> Material {
        Material {
            name: format!("m{label}"),
            label,
            youngs_modulus: e,
            poisson_ratio: 0.3,
            density: 1000.0 + label as f64,
        }
    }

    fn check_against_csr(two_materials: bool) {
        let mut level = box_level([5, 4, 3], [2e-3, 2e-3, 3e-3]);
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
        let table = if two_materials {
            for (e, v) in level.voxels.iter().enumerate() {
                level.material[e] = if v[0] < 2 { 1 } else { 2 };
            }
            MaterialTable {
                materials: vec![material(1, 1e4), material(2, 7e5)],
                fallback: None,
            }
        } else {
            MaterialTable::homogeneous(material(1, 3e4))
        };
        let sys = assemble(&level, &table, 0.0, 0.0).unwrap();
        let op = ElementOperator::new(&sys).unwrap();
        let mut x = crate::mg::pseudo_random(sys.ndof(), 3);
        for &d in &sys.fixed_dofs {
            x[d as usize] = 0.0;
        }
        let (a, b) = (1.7, 2.5e3);
        let mut y = vec![0.0; sys.ndof()];
        op.apply(a, b, &x, &mut y);
        let mut fixed = vec![false; sys.ndof()];
        for &d in &sys.fixed_dofs {
            fixed[d as usize] = true;
        }
        let mut err = 0.0f64;
        let mut norm = 0.0f64;
        for (i, row) in sys.stiffness.outer_iterator().enumerate() {
            let want = if fixed[i] {
                0.0
            } else {
                a * row.iter().map(|(j, v)| v * x[j]).sum::<f64>() + b * sys.mass[i] * x[i]
            };
            err = err.max((y[i] - want).abs());
            norm = norm.max(want.abs());
            if !fixed[i] {
                let kd = sys.stiffness.get(i, i).copied().unwrap();
                assert!((op.k_diag[i] - kd).abs() <= 1e-12 * kd);
            }
        }
        assert!(err <= 1e-12 * norm, "max error {err:e} against {norm:e}");
        // The block form applies the same operator to each vector.
        let x2: Vec<f64> = x.iter().chain(x.iter()).map(|v| 2.0 * v).collect();
        let mut y2 = vec![0.0; x2.len()];
        op.apply_block(a, b, &x2, &mut y2, 2);
        for i in 0..sys.ndof() {
            assert!((y2[i] - 2.0 * y[i]).abs() <= 1e-12 * norm);
            assert_eq!(y2[i], y2[i + sys.ndof()]);
        }
    }

    #[test]
    fn the_vector_kernel_gives_the_baseline_bits() {
        let mut level = box_level([7, 5, 6], [2e-3, 2e-3, 3e-3]);
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
        let sys = assemble(
            &level,
            &MaterialTable::homogeneous(material(1, 3e4)),
            0.0,
            0.0,
        )
        .unwrap();
        let mut op = ElementOperator::new(&sys).unwrap();
        // Several ranges, so edges are exercised too.
        op.ranges = op.node_ranges(5);
        let mut x = crate::mg::pseudo_random(sys.ndof(), 5);
        for &d in &sys.fixed_dofs {
            x[d as usize] = 0.0;
        }
        let mut y = vec![0.0; sys.ndof()];
        op.apply(1.3, 7.0, &x, &mut y);
        let mut base = vec![0.0; sys.ndof()];
        for r in &op.ranges {
            op.apply_range_body(1.3, 7.0, &x, r, &mut base[3 * r.start..3 * r.end]);
        }
        assert!(y.iter().zip(&base).all(|(a, b)| a.to_bits() == b.to_bits()));
        // And one range gives the same bits as five.
        op.ranges = op.node_ranges(1);
        let mut one = vec![0.0; sys.ndof()];
        op.apply(1.3, 7.0, &x, &mut one);
        assert!(y.iter().zip(&one).all(|(a, b)| a.to_bits() == b.to_bits()));
    }

    #[test]
    fn matrix_free_apply_equals_assembled_k_one_material() {
        check_against_csr(false);
    }

    #[test]
    fn matrix_free_apply_equals_assembled_k_two_materials() {
        check_against_csr(true);
    }

    #[test]
    fn a_free_body_is_counted_as_floating() {
        let level = box_level([2, 2, 2], [1.0; 3]);
        let sys = assemble(
            &level,
            &MaterialTable::homogeneous(material(1, 1e4)),
            0.0,
            0.0,
        )
        .unwrap();
        let op = ElementOperator::new(&sys).unwrap();
        assert_eq!(op.floating_dofs(), 81);
    }
}
