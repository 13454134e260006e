//! Sparse Cholesky (LL^T) of symmetric positive definite matrices with faer's
//! supernodal factorization, plus the elimination of fixed DOFs.
//!
//! Ordering: the voxel-mesh systems built by [`reduce`] carry the geometric
//! nested dissection of [`crate::fem::ordering`], which beats minimum
//! degree on 3-D meshes (METIS's graph dissection, measured with
//! `examples/ordering_study.rs`, gave 16-20 % more flops on the phantom). Any other matrix
//! gets approximate minimum degree on the *compressed* graph (rows with
//! identical patterns, i.e. the 3 DOFs of a node, are one vertex), expanded
//! back to DOFs: the same quality as AMD on the scalar graph at about a
//! ninth of the graph size. The symbolic analysis is kept, so
//! [`SparseCholesky::refactor`] only redoes the numeric factorization when
//! only values change (e.g. K* = K + M/dt^2 for a new dt).
//!
//! Cost: the numeric factorization is bound by dense supernode products
//! (compute), a solve streams nnz(L) twice (memory bandwidth); bench/REPORT.md
//! has the figures at each level.

use std::time::Instant;

use anyhow::{anyhow, bail, Result};
use faer::dyn_stack::{MemBuffer, MemStack};
use faer::linalg::cholesky::llt::factor::LltError;
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::amd;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymbolicCholeskyRaw, SymmetricOrdering,
};
use faer::sparse::linalg::SupernodalThreshold;
use faer::sparse::{SparseColMatRef, SymbolicSparseColMatRef};
use faer::{Conj, MatMut, Par, Side};
use sprs::CsMat;

use crate::model::FemSystem;

/// Where the factorization time went, seconds.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct FactorTimings {
    /// Fill-reducing ordering (compressed AMD, or the given one).
    pub ordering: f64,
    /// Symbolic analysis (elimination tree, supernodes, pattern of L).
    pub symbolic: f64,
    /// Numeric factorization (the last one, for `refactor`).
    pub numeric: f64,
}

/// Fill-reducing ordering of a factorization.
#[derive(Debug, Clone, PartialEq, Eq)]
pub enum Ordering {
    /// Approximate minimum degree on the compressed (node) graph.
    Amd,
    /// A given permutation: `perm[new] = old`, `perm_inv[old] = new`.
    Custom {
        perm: Vec<usize>,
        perm_inv: Vec<usize>,
    },
}

/// A Cholesky factorization A = P^T L L^T P of a symmetric positive definite
/// sparse matrix.
#[derive(Debug)]
pub struct SparseCholesky {
    n: usize,
    /// Upper triangle of A as CSC (= lower triangle of the CSR input); the
    /// values only until factored.
    col_ptr: Vec<usize>,
    row_idx: Vec<usize>,
    upper_values: Vec<f64>,
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    timings: FactorTimings,
}

/// faer's parallelism for the current rayon pool (sequential on one thread).
pub(crate) fn par() -> Par {
    let n = rayon::current_num_threads();
    if n <= 1 {
        Par::Seq
    } else {
        Par::rayon(n)
    }
}

impl SparseCholesky {
    /// Order (compressed AMD), analyse and factor the full symmetric CSR
    /// matrix `a` (both triangles stored; only the upper triangle is read).
    pub fn factor(a: &CsMat<f64>) -> Result<Self> {
        Self::factor_with(a, &Ordering::Amd)
    }

    /// [`SparseCholesky::factor`] with a chosen fill-reducing ordering.
    pub fn factor_with(a: &CsMat<f64>, ordering: &Ordering) -> Result<Self> {
        let mut this = Self::analyse(a, ordering)?;
        this.numeric()?;
        Ok(this)
    }

    /// [`SparseCholesky::factor_with`] after checking that the factor's
    /// values plus about as much again for the supernodal workspace and the
    /// matrix fit in the memory the system reports as available; otherwise
    /// an error naming the estimate, the memory and `--solver mg`.
    pub fn factor_within_memory(a: &CsMat<f64>, ordering: &Ordering) -> Result<Self> {
        Self::factor_within(a, ordering, crate::memory::available())
    }

    /// [`SparseCholesky::factor_within_memory`] against `available` bytes.
    pub fn factor_within(
        a: &CsMat<f64>,
        ordering: &Ordering,
        available: Option<u64>,
    ) -> Result<Self> {
        let mut chol = Self::analyse(a, ordering)?;
        let need = 8 * chol.nnz_l() as u64 + 16 * a.nnz() as u64;
        if let Some(avail) = available {
            if need > avail {
                bail!(crate::advice::Failure::new(format!(
                    "the sparse Cholesky factor of these {} free DOFs needs about {:.1} GB ({} values of L), but {:.1} GB of memory are available: use ",
                    a.rows(),
                    need as f64 / 1e9,
                    chol.nnz_l(),
                    avail as f64 / 1e9
                ))
                .setting(crate::advice::Setting::Choice("solver", "mg")));
            }
        }
        chol.refactor(a)?;
        Ok(chol)
    }

    /// Ordering and symbolic analysis only (no numeric factorization): enough
    /// for [`SparseCholesky::nnz_l`] and [`SparseCholesky::flops`]; call
    /// [`SparseCholesky::refactor`] before solving.
    pub fn analyse(a: &CsMat<f64>, ordering: &Ordering) -> Result<Self> {
        let n = check_square(a)?;
        let (col_ptr, row_idx, upper_values) = upper_triangle(a);
        let t0 = Instant::now();
        let (perm, perm_inv) = match ordering {
            Ordering::Amd => compressed_amd(a)?,
            Ordering::Custom { perm, perm_inv } => {
                if perm.len() != n
                    || perm_inv.len() != n
                    || perm
                        .iter()
                        .enumerate()
                        .any(|(i, &p)| p >= n || perm_inv[p] != i)
                {
                    bail!("custom ordering is not a permutation of {n} rows");
                }
                (perm.clone(), perm_inv.clone())
            }
        };
        let t1 = Instant::now();
        let structure = SymbolicSparseColMatRef::new_checked(n, n, &col_ptr, None, &row_idx);
        let ordering = faer::perm::PermRef::new_checked(&perm, &perm_inv, n);
        let params = CholeskySymbolicParams {
            supernodal_flop_ratio_threshold: SupernodalThreshold::AUTO,
            ..Default::default()
        };
        let symbolic = factorize_symbolic_cholesky(
            structure,
            Side::Upper,
            SymmetricOrdering::Custom(ordering),
            params,
        )
        .map_err(|e| anyhow!("sparse Cholesky symbolic analysis failed: {e:?}"))?;
        let t2 = Instant::now();
        Ok(SparseCholesky {
            n,
            l_values: Vec::new(),
            col_ptr,
            row_idx,
            upper_values,
            symbolic,
            timings: FactorTimings {
                ordering: (t1 - t0).as_secs_f64(),
                symbolic: (t2 - t1).as_secs_f64(),
                numeric: 0.0,
            },
        })
    }

    /// Redo only the numeric factorization for a matrix with the same
    /// sparsity pattern as the one first factored.
    pub fn refactor(&mut self, a: &CsMat<f64>) -> Result<()> {
        let n = check_square(a)?;
        let (col_ptr, row_idx, values) = upper_triangle(a);
        if n != self.n || col_ptr != self.col_ptr || row_idx != self.row_idx {
            bail!("refactor: the matrix pattern differs from the analysed one (factor it anew)");
        }
        self.upper_values = values;
        self.numeric()
    }

    fn numeric(&mut self) -> Result<()> {
        let t = Instant::now();
        let n = self.n;
        let par = par();
        let req = self
            .symbolic
            .factorize_numeric_llt_scratch::<f64>(par, Default::default());
        let mut mem = MemBuffer::try_new(req).map_err(|_| {
            anyhow!(
                "out of memory for the Cholesky workspace ({} bytes)",
                req.size_bytes()
            )
        })?;
        let mut l_values = std::mem::take(&mut self.l_values);
        l_values.clear();
        l_values
            .try_reserve_exact(self.symbolic.len_val())
            .map_err(|_| {
                anyhow!(
                    "out of memory for the Cholesky factor ({} values)",
                    self.symbolic.len_val()
                )
            })?;
        l_values.resize(self.symbolic.len_val(), 0.0);
        let structure =
            SymbolicSparseColMatRef::new_checked(n, n, &self.col_ptr, None, &self.row_idx);
        let a = SparseColMatRef::new(structure, &self.upper_values);
        let result = self.symbolic.factorize_numeric_llt(
            &mut l_values,
            a,
            Side::Upper,
            LltRegularization::default(),
            par,
            MemStack::new(&mut mem),
            Default::default(),
        );
        match result {
            Ok(_) => {}
            Err(LltError::NonPositivePivot { index }) => {
                // The pivot index is in the permuted order.
                let dof = self
                    .symbolic
                    .perm()
                    .map(|p| p.arrays().0[index])
                    .unwrap_or(index);
                return Err(NotPositiveDefinite { dof }.into());
            }
        }
        self.l_values = l_values;
        // The values of A are not needed once factored (refactor brings new
        // ones); the pattern stays to check refactor's input.
        self.upper_values = Vec::new();
        self.timings.numeric = t.elapsed().as_secs_f64();
        Ok(())
    }

    /// Solve A x = b in place (`rhs` holds b on entry, x on exit).
    pub fn solve_in_place(&self, rhs: &mut [f64]) {
        assert_eq!(
            rhs.len(),
            self.n,
            "right-hand side length must match the matrix"
        );
        self.solve_many_in_place(rhs, 1);
    }

    /// Solve for `k` right-hand sides stored column after column in `rhs`.
    pub fn solve_many_in_place(&self, rhs: &mut [f64], k: usize) {
        self.solve_many_in_place_with(rhs, k, par());
    }

    /// One right-hand side without faer's threads: for many small factors
    /// solved at once from a rayon loop, where nested parallelism would
    /// only wait in barriers.
    pub fn solve_in_place_sequential(&self, rhs: &mut [f64]) {
        assert_eq!(
            rhs.len(),
            self.n,
            "right-hand side length must match the matrix"
        );
        self.solve_many_in_place_with(rhs, 1, Par::Seq);
    }

    fn solve_many_in_place_with(&self, rhs: &mut [f64], k: usize, par: Par) {
        assert_eq!(rhs.len(), self.n * k);
        assert_eq!(
            self.l_values.len(),
            self.symbolic.len_val(),
            "analysed but not factored: call refactor before solving"
        );
        let req = self.symbolic.solve_in_place_scratch::<f64>(k, par);
        let mut mem = MemBuffer::new(req);
        let llt = LltRef::new(&self.symbolic, &self.l_values);
        let mat = MatMut::from_column_major_slice_mut(rhs, self.n, k);
        llt.solve_in_place_with_conj(Conj::No, mat, par, MemStack::new(&mut mem));
    }

    pub fn n(&self) -> usize {
        self.n
    }

    /// Stored values of L (supernodal blocks count in full).
    pub fn nnz_l(&self) -> usize {
        self.symbolic.len_val()
    }

    /// Nonzeros of the upper triangle of A.
    pub fn nnz_a_upper(&self) -> usize {
        self.row_idx.len()
    }

    /// Floating-point operations of one numeric factorization (multiplies and
    /// adds: the sum over columns of L of count^2), and of one solve with a
    /// single right-hand side (4 nnz(L)): the yardsticks for how fast the
    /// factorization and the solves run.
    pub fn flops(&self) -> (f64, f64) {
        let mut factor = 0.0f64;
        match self.symbolic.raw() {
            SymbolicCholeskyRaw::Supernodal(s) => {
                let begin = s.supernode_begin();
                let end = s.supernode_end();
                for (sn, below) in s.nnz_per_super().iter().enumerate() {
                    let ncols = end[sn] - begin[sn];
                    for t in 0..ncols {
                        let c = (ncols - t + below) as f64;
                        factor += c * c;
                    }
                }
            }
            SymbolicCholeskyRaw::Simplicial(s) => {
                let cp = s.col_ptr();
                for j in 0..s.ncols() {
                    let c = (cp[j + 1] - cp[j]) as f64;
                    factor += c * c;
                }
            }
        }
        (factor, 4.0 * self.nnz_l() as f64)
    }

    pub fn is_supernodal(&self) -> bool {
        matches!(self.symbolic.raw(), SymbolicCholeskyRaw::Supernodal(_))
    }

    pub fn timings(&self) -> FactorTimings {
        self.timings
    }
}

/// The factorization met a non-positive pivot: the matrix is singular or
/// indefinite. `dof` is the row of the original matrix where it showed.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct NotPositiveDefinite {
    pub dof: usize,
}

impl std::fmt::Display for NotPositiveDefinite {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "matrix is not positive definite (non-positive pivot at row {}): the system is singular or indefinite",
            self.dof
        )
    }
}

impl std::error::Error for NotPositiveDefinite {}

fn check_square(a: &CsMat<f64>) -> Result<usize> {
    if a.rows() != a.cols() {
        bail!("matrix must be square, found {} x {}", a.rows(), a.cols());
    }
    if !a.is_csr() {
        bail!("matrix must be stored as CSR");
    }
    Ok(a.rows())
}

/// Upper triangle (row <= col) as CSC arrays, read from the lower triangle of
/// a symmetric CSR matrix (CSR row i, column j <= i is CSC column i, row j).
fn upper_triangle(a: &CsMat<f64>) -> (Vec<usize>, Vec<usize>, Vec<f64>) {
    let n = a.rows();
    let mut col_ptr = Vec::with_capacity(n + 1);
    col_ptr.push(0);
    let mut row_idx = Vec::with_capacity(a.nnz() / 2 + n);
    let mut values = Vec::with_capacity(a.nnz() / 2 + n);
    for (i, row) in a.outer_iterator().enumerate() {
        for (j, &v) in row.iter() {
            if j <= i {
                row_idx.push(j);
                values.push(v);
            }
        }
        col_ptr.push(row_idx.len());
    }
    (col_ptr, row_idx, values)
}

/// AMD on the graph whose vertices are runs of consecutive rows with
/// identical column patterns, expanded back to a row permutation.
fn compressed_amd(a: &CsMat<f64>) -> Result<(Vec<usize>, Vec<usize>)> {
    let n = a.rows();
    let indptr = a.indptr();
    let indptr = indptr.raw_storage();
    let indices = a.indices();
    let row = |i: usize| &indices[indptr[i]..indptr[i + 1]];
    // Block of each row.
    let mut block_start = Vec::new();
    let mut block_of = vec![0usize; n];
    for i in 0..n {
        if i == 0 || row(i) != row(i - 1) {
            block_start.push(i);
        }
        block_of[i] = block_start.len() - 1;
    }
    let nb = block_start.len();
    block_start.push(n);
    // Compressed upper pattern (CSC: column b lists blocks c <= b).
    let mut col_ptr = Vec::with_capacity(nb + 1);
    col_ptr.push(0usize);
    let mut row_idx = Vec::new();
    for b in 0..nb {
        let mut last = usize::MAX;
        for &j in row(block_start[b]) {
            let c = block_of[j];
            if c <= b && c != last {
                row_idx.push(c);
                last = c;
            }
        }
        col_ptr.push(row_idx.len());
    }
    let structure = SymbolicSparseColMatRef::new_checked(nb, nb, &col_ptr, None, &row_idx);
    let mut bperm = vec![0usize; nb];
    let mut bperm_inv = vec![0usize; nb];
    let mut mem = MemBuffer::try_new(amd::order_maybe_unsorted_scratch::<usize>(
        nb,
        row_idx.len(),
    ))
    .map_err(|_| anyhow!("out of memory for the AMD ordering"))?;
    amd::order_maybe_unsorted(
        &mut bperm,
        &mut bperm_inv,
        structure,
        amd::Control::default(),
        MemStack::new(&mut mem),
    )
    .map_err(|e| anyhow!("AMD ordering failed: {e:?}"))?;
    let mut perm = Vec::with_capacity(n);
    for &b in &bperm {
        perm.extend(block_start[b]..block_start[b + 1]);
    }
    let mut perm_inv = vec![0usize; n];
    for (new, &old) in perm.iter().enumerate() {
        perm_inv[old] = new;
    }
    Ok((perm, perm_inv))
}

/// DOFs that belong to a connected piece of the stiffness graph with no fixed
/// DOF (ascending). Empty when every piece is held.
pub fn floating_dofs(k: &CsMat<f64>, fixed: &[u32]) -> Vec<usize> {
    let n = k.rows();
    let mut comp = vec![usize::MAX; n];
    let mut attached = Vec::new();
    let mut is_fixed = vec![false; n];
    for &d in fixed {
        if (d as usize) < n {
            is_fixed[d as usize] = true;
        }
    }
    let mut stack = Vec::new();
    for s in 0..n {
        if comp[s] != usize::MAX {
            continue;
        }
        let c = attached.len();
        let mut held = false;
        comp[s] = c;
        stack.push(s);
        while let Some(i) = stack.pop() {
            held |= is_fixed[i];
            if let Some(row) = k.outer_view(i) {
                for (j, _) in row.iter() {
                    if comp[j] == usize::MAX {
                        comp[j] = c;
                        stack.push(j);
                    }
                }
            }
        }
        attached.push(held);
    }
    (0..n)
        .filter(|&d| !attached[comp[d]] && !is_fixed[d])
        .collect()
}

/// Fail with a clear message when some piece of the body is attached to no
/// fixed node (the static problem K u = f is then singular).
pub fn check_attached(system: &FemSystem) -> Result<()> {
    let floating = floating_dofs(&system.stiffness, &system.fixed_dofs);
    if floating.is_empty() {
        return Ok(());
    }
    if system.fixed_dofs.is_empty() {
        bail!(
            "the system has no fixed DOFs, so all {} DOFs are floating and K u = f is singular: fix some nodes (vx-pyramid --fixed) before a static or constrained solve",
            floating.len()
        );
    }
    bail!(
        "{} DOFs ({} nodes) belong to pieces not attached to any fixed node, so K u = f is singular: fix a node in every piece, or keep only the largest connected component (vx-pyramid without --keep-all)",
        floating.len(),
        floating.len().div_ceil(3)
    )
}

/// Turn a factorization failure of the free stiffness into a message naming
/// the node where it showed.
pub fn explain_singular(err: anyhow::Error, free: &crate::fem::free::FreeSystem) -> anyhow::Error {
    match err.downcast_ref::<NotPositiveDefinite>() {
        Some(npd) => {
            let dof = free.free.get(npd.dof).copied().unwrap_or(npd.dof);
            anyhow!(
                "stiffness matrix is singular (non-positive pivot at DOF {dof}, node {}): some piece can move without strain, e.g. parts joined only at an edge or corner, or a piece held at too few nodes; check the fixed nodes and the mesh connectivity",
                dof / 3
            )
        }
        None => err,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::{assemble, box_level, MaterialTable};
    use crate::fem::free::FreeSystem;
    use crate::model::Material;

    fn material() -> Material {
        Material {
            name: "m".into(),
            label: 1,
            youngs_modulus: 1e4,
            poisson_ratio: 0.3,
            density: 1000.0,
        }
    }

    fn spmv(a: &CsMat<f64>, x: &[f64]) -> Vec<f64> {
        a.outer_iterator()
            .map(|row| row.iter().map(|(j, v)| v * x[j]).sum())
            .collect()
    }

    fn clamped_block() -> FemSystem {
        let mut level = box_level([6, 3, 4], [1e-3; 3]);
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
        assemble(&level, &MaterialTable::homogeneous(material()), 0.0, 0.0).unwrap()
    }

    #[test]
    fn solves_the_free_system_to_rounding() {
        let sys = clamped_block();
        let free = FreeSystem::new(&sys, None, None).unwrap();
        let k = free.k_csr().unwrap();
        let chol = SparseCholesky::factor(k).unwrap();
        assert!(chol.nnz_l() >= chol.nnz_a_upper());
        let b: Vec<f64> = (0..free.n())
            .map(|i| ((i * 37 % 11) as f64) - 5.0)
            .collect();
        let mut x = b.clone();
        chol.solve_in_place(&mut x);
        let r = spmv(k, &x);
        let err = r
            .iter()
            .zip(&b)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm = b.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(err < 1e-10 * norm, "relative residual {}", err / norm);
        // Refactor with scaled values gives the scaled solution.
        let mut scaled = k.clone();
        scaled.data_mut().iter_mut().for_each(|v| *v *= 2.0);
        let mut chol2 = chol;
        chol2.refactor(&scaled).unwrap();
        let mut y = b.clone();
        chol2.solve_in_place(&mut y);
        for (a, b) in x.iter().zip(&y) {
            assert!((a - 2.0 * b).abs() <= 1e-10 * a.abs().max(1e-30));
        }
    }

    #[test]
    fn a_factor_larger_than_the_memory_is_refused_before_it_is_computed() {
        let sys = clamped_block();
        let free = FreeSystem::new(&sys, None, None).unwrap();
        let k = free.k_csr().unwrap();
        let chol = SparseCholesky::factor_within(k, &free.ordering, Some(u64::MAX)).unwrap();
        let need = 8 * chol.nnz_l() as u64 + 16 * k.nnz() as u64;
        let err = SparseCholesky::factor_within(k, &free.ordering, Some(need - 1))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("needs about")
                && err.contains("available")
                && err.contains("use solver = mg"),
            "{err}"
        );
    }

    #[test]
    fn floating_body_is_detected() {
        let level = box_level([2, 2, 2], [1.0; 3]);
        let sys = assemble(&level, &MaterialTable::homogeneous(material()), 0.0, 0.0).unwrap();
        let err = check_attached(&sys).unwrap_err().to_string();
        assert!(err.contains("81 DOFs"), "{err}");
        // Factoring the singular K itself fails with a clear error.
        let err = SparseCholesky::factor(&sys.stiffness).unwrap_err();
        assert!(err.downcast_ref::<NotPositiveDefinite>().is_some());
    }

    #[test]
    fn detached_piece_is_counted() {
        // Two separate cubes; only the first one is fixed.
        let a = box_level([1, 1, 1], [1.0; 3]);
        let mut level = a.clone();
        let off = level.nodes.len() as u32;
        level
            .nodes
            .extend(a.nodes.iter().map(|p| [p[0] + 5.0, p[1], p[2]]));
        level
            .node_grid
            .extend(a.node_grid.iter().map(|g| [g[0] + 5, g[1], g[2]]));
        level.elements.push(a.elements[0].map(|n| n + off));
        level.material.push(1);
        level.fixed_nodes = vec![0, 1, 2, 3];
        let sys = assemble(&level, &MaterialTable::homogeneous(material()), 0.0, 0.0).unwrap();
        assert_eq!(floating_dofs(&sys.stiffness, &sys.fixed_dofs).len(), 24);
        let err = check_attached(&sys).unwrap_err().to_string();
        assert!(err.contains("24 DOFs (8 nodes)"), "{err}");
    }

    #[test]
    fn reduce_and_expand_round_trip() {
        let sys = clamped_block();
        let free = FreeSystem::new(&sys, None, None).unwrap();
        assert_eq!(free.n() + sys.fixed_dofs.len(), sys.ndof());
        let x: Vec<f64> = (0..free.n()).map(|i| i as f64).collect();
        let full = free.expand_dofs(&x);
        assert!(sys.fixed_dofs.iter().all(|&d| full[d as usize] == 0.0));
        assert_eq!(free.restrict_dofs(&full), x);
    }

    #[test]
    fn factorization_is_identical_for_any_thread_count() {
        let sys = clamped_block();
        let free = FreeSystem::new(&sys, None, None).unwrap();
        let b: Vec<f64> = (0..free.n()).map(|i| (i % 7) as f64).collect();
        let solve = |threads: usize| {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(threads)
                .build()
                .unwrap();
            pool.install(|| {
                let c = SparseCholesky::factor(free.k_csr().unwrap()).unwrap();
                let mut x = b.clone();
                c.solve_in_place(&mut x);
                x.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
            })
        };
        assert_eq!(solve(1), solve(2));
    }
}
