//! The matrix-free fine-level operator `a K + b M` of a voxel mesh.
//!
//! Every voxel is the same box, so K is one 24x24 matrix per material.
//! Interior nodes (8 cells of one material) apply it as the band of their
//! common 27-point stencil (`stencil`); the other nodes, on surfaces and
//! material interfaces, sum their cells' K_e rows times the cells'
//! displacements, in ascending element order. The nodes are cut into
//! contiguous ranges, one parallel task each, and every node is written by
//! the task that owns it: no CSR of K, no force buffer, no write conflicts,
//! and the same bits for any thread count. Vectors are full DOF vectors
//! (`3 * node + component`); fixed DOFs are held at zero on input and
//! output.

use anyhow::{bail, Result};
use rayon::prelude::*;

use super::stencil::{self, Band, Band32, BandOf, Lanes, NodeRange, Real};
use crate::fem::element::ElementMatrix;
use crate::model::FemSystem;

/// A node range of an apply: its runs (the band of `stencil`) and, for the
/// other nodes (the element sum), the elements with a corner among them,
/// ascending, with the mask of those corners.
#[derive(Debug, Clone)]
struct ElementRange {
    nodes: NodeRange,
    rest_elements: Vec<(u32, u8)>,
}

/// The element matrices and bands of one precision.
type Kernels<'a, S, const B: usize> = (&'a [Box<[[S; 24]; 24]>], &'a [BandOf<S, B>]);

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
    /// The node ranges of an apply (they cover 0..n_nodes in order).
    ranges: Vec<ElementRange>,
    /// The lattice axis interior runs follow.
    row_axis: usize,
    /// One band per material.
    bands: Vec<Band>,
    /// The element matrices and bands rounded to single precision, for
    /// [`ElementOperator::apply_f32`]. Boxed as `matrices` is, so one
    /// kernel takes either.
    #[allow(clippy::vec_box)]
    matrices32: Vec<Box<[[f32; 24]; 24]>>,
    bands32: Vec<Band32>,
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
            .map(|m| {
                sys.element
                    .stiffness(sys.voxel_size, m.youngs_modulus, m.poisson_ratio)
            })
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
            ranges: Vec::new(),
            row_axis: 0,
            bands: Vec::new(),
            matrices32: Vec::new(),
            bands32: Vec::new(),
        };
        op.row_axis = stencil::row_axis(op.n_nodes, &|n| op.interior(n));
        op.bands = op
            .matrices
            .iter()
            .map(|ke| Band::new(ke, op.row_axis))
            .collect();
        op.bands32 = op
            .matrices
            .iter()
            .map(|ke| Band32::new(ke, op.row_axis))
            .collect();
        op.matrices32 = op
            .matrices
            .iter()
            .map(|ke| Box::new(ke.map(|row| row.map(|v| v as f32))))
            .collect();
        op.ranges = op.node_ranges(stencil::range_count(n_nodes));
        Ok(op)
    }

    /// `count` contiguous ranges ([`stencil::node_ranges`]).
    fn node_ranges(&self, count: usize) -> Vec<ElementRange> {
        stencil::node_ranges(self.n_nodes, count, self.row_axis, &|n| self.interior(n))
            .into_iter()
            .map(|nodes| {
                let mut masks = std::collections::BTreeMap::<u32, u8>::new();
                for &n in &nodes.rest {
                    for &(e, corner) in self.node_elements(n as usize) {
                        *masks.entry(e).or_default() |= 1 << corner;
                    }
                }
                ElementRange {
                    nodes,
                    rest_elements: masks.into_iter().collect(),
                }
            })
            .collect()
    }

    /// Node n's 27 neighbours and material when its 8 cells all exist with
    /// one material.
    fn interior(&self, n: usize) -> Option<([u32; 27], u16)> {
        stencil::interior_neighbours(
            &self.elements,
            &self.element_material,
            self.node_elements(n),
        )
    }

    /// Nodes whose K rows the band applies.
    pub fn band_nodes(&self) -> usize {
        stencil::band_nodes(self.ranges.iter().map(|r| &r.nodes))
    }

    pub fn ndof(&self) -> usize {
        3 * self.n_nodes
    }

    /// (element, local corner) pairs of node `n`.
    pub fn node_elements(&self, n: usize) -> &[(u32, u8)] {
        &self.node_elem[self.node_ptr[n]..self.node_ptr[n + 1]]
    }

    /// The 3x3 diagonal block of a K + b M per node, row-major, with the
    /// rows and columns of fixed DOFs zero.
    pub fn diagonal_blocks(&self, a: f64, b: f64) -> Vec<[f64; 9]> {
        (0..self.n_nodes)
            .into_par_iter()
            .map(|n| {
                let mut out = [0.0; 9];
                for &(e, c) in self.node_elements(n) {
                    let ke = &self.matrices[self.element_material[e as usize] as usize];
                    let c = 3 * c as usize;
                    for r in 0..3 {
                        for s in 0..3 {
                            out[3 * r + s] += a * ke[c + r][c + s];
                        }
                    }
                }
                for r in 0..3 {
                    out[4 * r] += b * self.mass[3 * n + r];
                    for s in 0..3 {
                        if !self.free[3 * n + r] || !self.free[3 * n + s] {
                            out[3 * r + s] = 0.0;
                        }
                    }
                }
                out
            })
            .collect()
    }

    /// y = a K x + b M x on the free DOFs (x must be zero at fixed DOFs; y
    /// is zero there).
    pub fn apply(&self, a: f64, b: f64, x: &[f64], y: &mut [f64]) {
        assert_eq!(x.len(), self.ndof());
        assert_eq!(y.len(), self.ndof());
        stencil::split_by_ranges(self.ranges.iter().map(|r| &r.nodes), y)
            .into_par_iter()
            .zip(self.ranges.par_iter())
            .for_each(|(out, range)| self.apply_range(a, b, x, range, out));
    }

    /// One range of an apply: `out` is y on the range's nodes.
    fn apply_range(&self, a: f64, b: f64, x: &[f64], range: &ElementRange, out: &mut [f64]) {
        let kernels = (&self.matrices[..], &self.bands[..]);
        #[cfg(target_arch = "x86_64")]
        if let Some(simd) = pulp::x86::V3::try_new() {
            let lanes = stencil::Avx2(simd);
            return simd.vectorize(|| {
                self.apply_range_with::<_, 12, 24>(lanes, kernels, a, b, x, range, out)
            });
        }
        self.apply_range_with::<_, 12, 24>(stencil::Plain, kernels, a, b, x, range, out)
    }

    /// `apply_range` without FMA.
    #[cfg(test)]
    fn apply_range_plain(&self, a: f64, b: f64, x: &[f64], range: &ElementRange, out: &mut [f64]) {
        let kernels = (&self.matrices[..], &self.bands[..]);
        self.apply_range_with::<_, 12, 24>(stencil::Plain, kernels, a, b, x, range, out)
    }

    /// y = a K x + b M x in single precision (the element matrices, the
    /// band and the sums rounded to f32), the same rules as `apply`: the
    /// eigensolver's smoother, where the rounding only makes the
    /// preconditioner a little different.
    pub fn apply_f32(&self, a: f64, b: f64, x: &[f32], y: &mut [f32]) {
        assert_eq!(x.len(), self.ndof());
        assert_eq!(y.len(), self.ndof());
        let kernels = (&self.matrices32[..], &self.bands32[..]);
        stencil::split_by_ranges(self.ranges.iter().map(|r| &r.nodes), y)
            .into_par_iter()
            .zip(self.ranges.par_iter())
            .for_each(|(out, range)| {
                #[cfg(target_arch = "x86_64")]
                if let Some(simd) = pulp::x86::V3::try_new() {
                    let lanes = stencil::Avx2F32(simd);
                    return simd.vectorize(|| {
                        self.apply_range_with::<_, 24, 48>(lanes, kernels, a, b, x, range, out)
                    });
                }
                self.apply_range_with::<_, 24, 48>(stencil::Plain32, kernels, a, b, x, range, out)
            });
    }

    /// One range in the precision of `lanes`, with that precision's element
    /// matrices and bands (B outputs per block, P per pass).
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn apply_range_with<L: Lanes, const B: usize, const P: usize>(
        &self,
        lanes: L,
        (matrices, bands): Kernels<'_, L::S, B>,
        a: f64,
        b: f64,
        x: &[L::S],
        range: &ElementRange,
        out: &mut [L::S],
    ) {
        let zero = L::S::ZERO;
        let lo = range.nodes.start as u32;
        for &n in &range.nodes.rest {
            let s = 3 * (n - lo) as usize;
            out[s..s + 3].fill(zero);
        }
        // The rest: each node sums, in ascending element order, its cells'
        // K_e rows of its corner times the cells' displacements.
        for &(e, mask) in &range.rest_elements {
            let el = &self.elements[e as usize];
            let ke = &matrices[self.element_material[e as usize] as usize];
            let mut ue = [zero; 24];
            for (q, &nb) in el.iter().enumerate() {
                let s = 3 * nb as usize;
                ue[3 * q..3 * q + 3].copy_from_slice(&x[s..s + 3]);
            }
            for (q, &nb) in el.iter().enumerate() {
                if mask & (1 << q) != 0 {
                    let s = 3 * (nb - lo) as usize;
                    for r in 0..3 {
                        out[s + r] += stencil::dot24(lanes, &ke[3 * q + r], &ue);
                    }
                }
            }
        }
        for run in &range.nodes.runs {
            let s = 3 * (run.first - lo) as usize;
            let len = 3 * run.len as usize;
            bands[run.material as usize].apply::<L, P>(lanes, run, x, &mut out[s..s + len]);
        }
        let first = 3 * range.nodes.start;
        let (a, b) = (L::S::from_f64(a), L::S::from_f64(b));
        for (i, v) in out.iter_mut().enumerate() {
            let d = first + i;
            *v = if self.free[d] {
                a * *v + b * L::S::from_f64(self.mass[d]) * x[d]
            } else {
                zero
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::{assemble, box_level, MaterialTable};
    use crate::fem::element::{brick_stiffness, ElementKind};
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

    /// A 10 x 8 x 7 block with a 3 x 2 shaft through it along z (so
    /// inner surfaces too), clamped at z = 0; with two materials split at
    /// x = 4. Nodes z slowest, x fastest, as the hierarchy numbers them.
    fn holed_block(two_materials: bool) -> (FemSystem, MaterialTable) {
        holed_block_of(two_materials, ElementKind::Trilinear)
    }

    fn holed_block_of(two_materials: bool, element: ElementKind) -> (FemSystem, MaterialTable) {
        let mut voxels = Vec::new();
        for k in 0..7 {
            for j in 0..8 {
                for i in 0..10 {
                    if !((4..7).contains(&i) && (3..5).contains(&j)) {
                        voxels.push([i, j, k]);
                    }
                }
            }
        }
        let mut level =
            crate::springs::lattice::level_from_voxels(&voxels, [2e-3, 2.5e-3, 3e-3], [0.0; 3]);
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
        let table = if two_materials {
            for (e, v) in level.voxels.iter().enumerate() {
                level.material[e] = if v[0] < 4 { 1 } else { 2 };
            }
            MaterialTable {
                materials: vec![material(1, 1e4), material(2, 7e5)],
                fallback: None,
                element,
            }
        } else {
            MaterialTable {
                element,
                ..MaterialTable::homogeneous(material(1, 3e4))
            }
        };
        let sys = assemble(&level, &table, 0.0, 0.0).unwrap();
        (sys, table)
    }

    /// max |y - (a K + b M) x| over the free DOFs against max |y|, with the
    /// file's CSR K.
    fn error_against_csr(
        sys: &FemSystem,
        op: &ElementOperator,
        x: &[f64],
        y: &[f64],
        a: f64,
        b: f64,
    ) -> f64 {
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
        }
        // The node blocks of the smoother: a K + b M's 3x3 diagonal blocks
        // on the free DOFs.
        for (n, block) in op.diagonal_blocks(a, b).iter().enumerate() {
            for r in 0..3 {
                for c in 0..3 {
                    let (i, j) = (3 * n + r, 3 * n + c);
                    let want = if fixed[i] || fixed[j] {
                        0.0
                    } else {
                        a * sys.stiffness.get(i, j).copied().unwrap_or(0.0)
                            + if i == j { b * sys.mass[i] } else { 0.0 }
                    };
                    let scale = a * sys.stiffness.get(i, i).copied().unwrap();
                    assert!((block[3 * r + c] - want).abs() <= 1e-12 * scale, "node {n}");
                }
            }
        }
        err / norm
    }

    fn free_random(sys: &FemSystem, seed: u64) -> Vec<f64> {
        let mut x = crate::mg::pseudo_random(sys.ndof(), seed);
        for &d in &sys.fixed_dofs {
            x[d as usize] = 0.0;
        }
        x
    }

    fn check_against_csr(two_materials: bool) {
        check_against_csr_of(two_materials, ElementKind::Trilinear);
    }

    fn check_against_csr_of(two_materials: bool, element: ElementKind) {
        let (sys, _) = holed_block_of(two_materials, element);
        assert_eq!(sys.element, element);
        let op = ElementOperator::new(&sys).unwrap();
        // Both paths are exercised: the band on interior rows of one
        // material, the element sum on the surfaces and the interface.
        // (Interior rows whose last pass would read past the last node stay
        // with the element sum: a few on the top layer.)
        let interior = (0..op.n_nodes)
            .filter(|&n| op.interior(n).is_some())
            .count();
        assert!(op.band_nodes() <= interior && 10 * op.band_nodes() >= 9 * interior);
        assert_eq!(op.row_axis, 0);
        let x = free_random(&sys, 3);
        let (a, b) = (1.7, 2.5e3);
        let mut y = vec![0.0; sys.ndof()];
        op.apply(a, b, &x, &mut y);
        let err = error_against_csr(&sys, &op, &x, &y, a, b);
        assert!(err <= 1e-12, "relative error {err:e}");
        // The block form applies the same operator to each vector.
        let x2: Vec<f64> = x.iter().chain(x.iter()).map(|v| 2.0 * v).collect();
        let mut y2 = vec![0.0; x2.len()];
        op.apply_block(a, b, &x2, &mut y2, 2);
        let norm = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for i in 0..sys.ndof() {
            assert!((y2[i] - 2.0 * y[i]).abs() <= 1e-12 * norm);
            assert_eq!(y2[i], y2[i + sys.ndof()]);
        }
    }

    #[test]
    fn the_result_does_not_depend_on_the_ranges_and_the_lanes_agree() {
        let (sys, _) = holed_block(true);
        let mut op = ElementOperator::new(&sys).unwrap();
        let x = free_random(&sys, 5);
        let apply_with = |op: &ElementOperator, plain: bool| {
            let mut y = vec![0.0; sys.ndof()];
            for r in &op.ranges {
                let out = &mut y[3 * r.nodes.start..3 * r.nodes.end];
                if plain {
                    op.apply_range_plain(1.3, 7.0, &x, r, out);
                } else {
                    op.apply_range(1.3, 7.0, &x, r, out);
                }
            }
            y
        };
        // Ranges cut runs and share elements: the bits stay.
        op.ranges = op.node_ranges(5);
        let five = apply_with(&op, false);
        let mut y = vec![0.0; sys.ndof()];
        op.apply(1.3, 7.0, &x, &mut y);
        assert!(y.iter().zip(&five).all(|(a, b)| a.to_bits() == b.to_bits()));
        op.ranges = op.node_ranges(1);
        let one = apply_with(&op, false);
        assert!(one
            .iter()
            .zip(&five)
            .all(|(a, b)| a.to_bits() == b.to_bits()));
        // Plain lanes (no FMA) give the same sums to rounding.
        let plain = apply_with(&op, true);
        let norm = one.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = one
            .iter()
            .zip(&plain)
            .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        assert!(diff <= 1e-14 * norm, "{diff:e} against {norm:e}");
    }

    #[test]
    fn rows_along_z_are_found_when_z_is_numbered_fastest() {
        let (mut sys, _) = holed_block(false);
        // Renumber the nodes x slowest, z fastest.
        let grid: Vec<[i64; 3]> = sys
            .nodes
            .iter()
            .map(|p| [0, 1, 2].map(|a| (p[a] / sys.voxel_size[a]).round() as i64))
            .collect();
        let mut order: Vec<usize> = (0..grid.len()).collect();
        order.sort_by_key(|&n| (grid[n][0], grid[n][1], grid[n][2]));
        let mut new_index = vec![0u32; order.len()];
        for (new, &old) in order.iter().enumerate() {
            new_index[old] = new as u32;
        }
        let perm_dof = |d: usize| 3 * new_index[d / 3] as usize + d % 3;
        sys.nodes = order.iter().map(|&o| sys.nodes[o]).collect();
        for el in &mut sys.elements {
            *el = el.map(|n| new_index[n as usize]);
        }
        let mut mass = vec![0.0; sys.mass.len()];
        for (d, &m) in sys.mass.iter().enumerate() {
            mass[perm_dof(d)] = m;
        }
        sys.mass = mass;
        let mut fixed: Vec<u32> = sys
            .fixed_dofs
            .iter()
            .map(|&d| perm_dof(d as usize) as u32)
            .collect();
        fixed.sort_unstable();
        sys.fixed_dofs = fixed;
        let mut tri = sprs::TriMat::new((sys.ndof(), sys.ndof()));
        for (v, (i, j)) in sys.stiffness.iter() {
            tri.add_triplet(perm_dof(i), perm_dof(j), *v);
        }
        sys.stiffness = tri.to_csr();
        let op = ElementOperator::new(&sys).unwrap();
        assert_eq!(op.row_axis, 2);
        assert!(op.band_nodes() > 0);
        let x = free_random(&sys, 9);
        let mut y = vec![0.0; sys.ndof()];
        op.apply(0.9, 40.0, &x, &mut y);
        let err = error_against_csr(&sys, &op, &x, &y, 0.9, 40.0);
        assert!(err <= 1e-12, "relative error {err:e}");
    }

    #[test]
    fn rigid_motions_give_no_force_on_a_free_body() {
        let (mut sys, _) = holed_block(true);
        sys.fixed_dofs.clear();
        let op = ElementOperator::new(&sys).unwrap();
        assert!(op.band_nodes() > 0);
        let scale = op
            .diagonal_blocks(1.0, 0.0)
            .iter()
            .fold(0.0f64, |m, b| m.max(b[0]).max(b[4]).max(b[8]));
        for mode in 0..6 {
            let x: Vec<f64> = (0..sys.ndof())
                .map(|d| crate::mg::rigid_motion(mode, sys.nodes[d / 3], d % 3))
                .collect();
            let mut y = vec![0.0; sys.ndof()];
            op.apply(1.0, 0.0, &x, &mut y);
            let xmax = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let ymax = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(
                ymax <= 1e-12 * scale * xmax,
                "mode {mode}: |K x| = {ymax:e}"
            );
        }
    }

    #[test]
    fn the_band_keeps_the_stencil_entries_that_do_not_cancel() {
        // 153 of the 243 stencil entries are nonzero for a box of any edge
        // lengths; they fill 75 of the 99 band diagonals.
        for h in [[1e-3; 3], [3.3e-4, 3.3e-4, 1e-3]] {
            let ke = brick_stiffness(h, 1e5, 0.45);
            for axis in 0..3 {
                let band = Band::new(&ke, axis);
                assert_eq!(band.terms(), 75);
                assert_eq!(band.nonzeros(), 153);
            }
        }
    }

    /// max |a - b| over max |b|.
    fn relative_gap(a: &[f64], b: &[f64]) -> f64 {
        let norm = b.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        let diff = a
            .iter()
            .zip(b)
            .fold(0.0f64, |m, (p, q)| m.max((p - q).abs()));
        diff / norm
    }

    #[test]
    fn the_single_precision_band_reads_past_no_end() {
        // Runs are cut so that double-precision passes (24 outputs) stay
        // inside x; single-precision passes are 48 long, and the last one
        // of a run ending at x's end must read zero padding, not panic.
        let ke = brick_stiffness([1e-3, 1.2e-3, 0.9e-3], 1e5, 0.45);
        let band = Band::new(&ke, 0);
        let band32 = Band32::new(&ke, 0);
        for len in [1u32, 5, 8, 9, 17, 23] {
            // Neighbour rows 40 nodes apart, the last one at x's end for
            // the double-precision passes.
            let lines: [u32; 9] = std::array::from_fn(|l| 2 + 40 * l as u32);
            let passes = (3 * len as usize).div_ceil(24);
            let n = 3 * lines[8] as usize - 5 + 24 * passes + 10;
            let x: Vec<f64> = (0..n).map(|i| ((i * 37) % 11) as f64 - 5.0).collect();
            let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let run = stencil::Run {
                first: 1,
                len,
                material: 0,
                lines,
            };
            let mut y = vec![0.0; 3 * len as usize];
            band.apply::<_, 24>(stencil::Plain, &run, &x, &mut y);
            let mut y32 = vec![0.0f32; 3 * len as usize];
            band32.apply::<_, 48>(stencil::Plain32, &run, &x32, &mut y32);
            let y32: Vec<f64> = y32.iter().map(|&v| v as f64).collect();
            let gap = relative_gap(&y32, &y);
            assert!(gap <= 1e-6, "run of {len}: {gap:e}");
        }
    }

    #[test]
    fn single_precision_apply_equals_double_to_its_rounding() {
        for element in [ElementKind::Trilinear, ElementKind::IncompatibleModes] {
            let (sys, _) = holed_block_of(true, element);
            let op = ElementOperator::new(&sys).unwrap();
            assert!(op.band_nodes() > 0);
            let x = free_random(&sys, 11);
            let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
            let mut y = vec![0.0; sys.ndof()];
            op.apply(0.8, 30.0, &x, &mut y);
            let mut y32 = vec![0.0f32; sys.ndof()];
            op.apply_f32(0.8, 30.0, &x32, &mut y32);
            let y32: Vec<f64> = y32.iter().map(|&v| v as f64).collect();
            let gap = relative_gap(&y32, &y);
            // f32's unit roundoff is 6e-8; a row sums about 80 terms.
            assert!(gap <= 2e-6, "{element:?}: {gap:e}");
            assert!(gap > 0.0, "f32 rounding must show");
            for (d, v) in y32.iter().enumerate() {
                if !op.free[d] {
                    assert_eq!(*v, 0.0);
                }
            }
        }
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
    fn matrix_free_apply_equals_assembled_k_of_incompatible_modes() {
        check_against_csr_of(true, ElementKind::IncompatibleModes);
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
