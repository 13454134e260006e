//! The FEM system restricted to its free DOFs: the one type every solve
//! works on (static, modes, direct integration, modal superposition).
//!
//! It owns the restriction (free DOFs ascending, fixed DOFs held at zero),
//! the stiffness on the free DOFs (assembled, or matrix-free for the
//! multigrid solver), the lumped mass, the Rayleigh damping, and the
//! fill-reducing ordering the sparse Cholesky uses ([`FreeSystem::factor`]).

use std::sync::Arc;

use anyhow::{bail, Result};
use sprs::CsMat;

use super::solver::{Ordering, SparseCholesky};
use crate::dynamics::{csr_mul_into, dot};
use crate::mg::ElementOperator;
use crate::model::FemSystem;

/// The stiffness of a [`FreeSystem`]: assembled (the system file's K on
/// the free DOFs) or matrix-free (rebuilt element by element, for the
/// multigrid solver; no CSR of K is held).
#[derive(Debug, Clone)]
pub enum Stiffness {
    Csr(CsMat<f64>),
    MatrixFree(Arc<ElementOperator>),
}

/// The FEM system restricted to its free DOFs.
#[derive(Debug, Clone)]
pub struct FreeSystem {
    pub n_nodes: usize,
    /// Full DOF index of each free DOF, ascending.
    pub free: Vec<usize>,
    /// Free index of each full DOF (`usize::MAX` where fixed).
    pub free_of_dof: Vec<usize>,
    /// Stiffness on the free DOFs.
    pub k: Stiffness,
    /// Lumped mass per free DOF, kg.
    pub m: Vec<f64>,
    /// Rayleigh damping C = alpha M + beta K.
    pub alpha: f64,
    pub beta: f64,
    pub loaded_nodes: Vec<u32>,
    /// Per loaded node, its share of the loaded surface (m^2; empty: even).
    pub load_weights: Vec<f64>,
    /// Fill-reducing ordering of the free rows for the sparse Cholesky:
    /// nested dissection of the mesh for an assembled system.
    pub ordering: Ordering,
}

impl FreeSystem {
    /// Eliminate the fixed DOFs of `sys`; `alpha`/`beta` override the file's
    /// damping when given.
    pub fn new(sys: &FemSystem, alpha: Option<f64>, beta: Option<f64>) -> Result<Self> {
        Self::with_fixed(sys, &sys.fixed_dofs, alpha, beta)
    }

    /// [`FreeSystem::new`] holding `fixed` (sorted or not, in range) instead
    /// of the system's own fixed DOFs (e.g. a region's boundary).
    pub fn with_fixed(
        sys: &FemSystem,
        fixed: &[u32],
        alpha: Option<f64>,
        beta: Option<f64>,
    ) -> Result<Self> {
        let ndof = sys.ndof();
        if sys.stiffness.rows() != ndof || sys.stiffness.cols() != ndof {
            bail!(
                "system: K is {}x{}, expected {ndof}x{ndof} (3 x {} nodes)",
                sys.stiffness.rows(),
                sys.stiffness.cols(),
                sys.nodes.len()
            );
        }
        let mut fs = Self::without_stiffness(sys, fixed, alpha, beta)?;
        fs.k = Stiffness::Csr(sub_matrix(&sys.stiffness, &fs.free, &fs.free_of_dof));
        let (perm, perm_inv) =
            crate::fem::ordering::free_dof_ordering(&sys.nodes, sys.voxel_size, &fs.free);
        fs.ordering = Ordering::Custom { perm, perm_inv };
        Ok(fs)
    }

    /// The free system with a matrix-free stiffness (`op` built from `sys`).
    pub fn matrix_free(
        sys: &FemSystem,
        op: Arc<ElementOperator>,
        alpha: Option<f64>,
        beta: Option<f64>,
    ) -> Result<Self> {
        let mut fs = Self::without_stiffness(sys, &sys.fixed_dofs, alpha, beta)?;
        if op.ndof() != sys.ndof() || fs.free.iter().any(|&d| !op.free[d]) {
            bail!("system: the matrix-free operator does not match the system's DOFs");
        }
        fs.k = Stiffness::MatrixFree(op);
        Ok(fs)
    }

    fn without_stiffness(
        sys: &FemSystem,
        fixed_dofs: &[u32],
        alpha: Option<f64>,
        beta: Option<f64>,
    ) -> Result<Self> {
        let ndof = sys.ndof();
        if sys.mass.len() != ndof {
            bail!(
                "system: M has {} entries, expected {ndof} (3 x {} nodes)",
                sys.mass.len(),
                sys.nodes.len()
            );
        }
        let mut fixed = vec![false; ndof];
        for &d in fixed_dofs {
            match fixed.get_mut(d as usize) {
                Some(f) => *f = true,
                None => bail!("system: fixed DOF {d} out of range ({ndof} DOFs)"),
            }
        }
        let free: Vec<usize> = (0..ndof).filter(|&d| !fixed[d]).collect();
        let mut free_of_dof = vec![usize::MAX; ndof];
        for (i, &d) in free.iter().enumerate() {
            free_of_dof[d] = i;
        }
        let m: Vec<f64> = free.iter().map(|&d| sys.mass[d]).collect();
        if let Some(i) = m.iter().position(|&x| !(x > 0.0 && x.is_finite())) {
            bail!(
                "system: mass of free DOF {} is {} (expected positive)",
                free[i],
                m[i]
            );
        }
        Ok(FreeSystem {
            n_nodes: sys.nodes.len(),
            free,
            free_of_dof,
            k: Stiffness::Csr(CsMat::zero((0, 0))),
            m,
            alpha: alpha.unwrap_or(sys.alpha),
            beta: beta.unwrap_or(sys.beta),
            loaded_nodes: sys.loaded_nodes.clone(),
            load_weights: sys.load_weights.clone(),
            ordering: Ordering::Amd,
        })
    }

    /// Factor a matrix of the free DOFs (the free stiffness, or e.g.
    /// K - sigma M) with this system's ordering, refusing before the
    /// numeric factorization when it would not fit in memory.
    pub fn factor(&self, a: &CsMat<f64>) -> Result<SparseCholesky> {
        SparseCholesky::factor_within_memory(a, &self.ordering)
    }

    /// Restrict any full-size matrix with K's numbering to the free DOFs.
    pub fn restrict_matrix(&self, a: &CsMat<f64>) -> CsMat<f64> {
        sub_matrix(a, &self.free, &self.free_of_dof)
    }

    /// Full DOF vector (zeros at fixed DOFs) of free values.
    pub fn expand_dofs(&self, u: &[f64]) -> Vec<f64> {
        let mut full = vec![0.0; 3 * self.n_nodes];
        for (i, &d) in self.free.iter().enumerate() {
            full[d] = u[i];
        }
        full
    }

    /// Free values of a full DOF vector.
    pub fn restrict_dofs(&self, full: &[f64]) -> Vec<f64> {
        self.free.iter().map(|&d| full[d]).collect()
    }

    /// Move the assembled free K out, for a caller that shifts it in place
    /// (no second copy of K beside its factor).
    pub fn take_k_csr(&mut self) -> Result<CsMat<f64>> {
        self.k_csr()?;
        match std::mem::replace(&mut self.k, Stiffness::Csr(CsMat::zero((0, 0)))) {
            Stiffness::Csr(k) => Ok(k),
            Stiffness::MatrixFree(_) => unreachable!("checked by k_csr above"),
        }
    }

    /// The assembled free stiffness (direct solvers need it).
    pub fn k_csr(&self) -> Result<&CsMat<f64>> {
        match &self.k {
            Stiffness::Csr(k) => Ok(k),
            Stiffness::MatrixFree(_) => Err(crate::advice::Failure::new(
                "this run holds K matrix-free (multigrid): a direct solver or the central scheme's bound needs the assembled K; use "
            )
            .setting(crate::advice::Setting::DirectSolver)
            .into()),
        }
    }

    pub fn n(&self) -> usize {
        self.free.len()
    }

    /// y = K x (rows in parallel; each row's sum is sequential, so the
    /// result does not depend on the thread count).
    pub fn k_mul_into(&self, x: &[f64], y: &mut [f64]) {
        match &self.k {
            Stiffness::Csr(k) => csr_mul_into(k, x, y),
            Stiffness::MatrixFree(op) => {
                let full = self.expand_dofs(x);
                let mut ky = vec![0.0; full.len()];
                op.apply(1.0, 0.0, &full, &mut ky);
                for (i, &d) in self.free.iter().enumerate() {
                    y[i] = ky[d];
                }
            }
        }
    }

    /// `k K + m M` as CSR with K's sparsity (diagonal entries must exist).
    pub fn k_scaled_plus_mass(&self, k: f64, m: f64) -> Result<CsMat<f64>> {
        let mut out = self.k_csr()?.map(|v| k * v);
        for (i, &mi) in self.m.iter().enumerate() {
            if let Some(v) = out.get_mut(i, i) {
                *v += m * mi;
            }
        }
        Ok(out)
    }

    /// Scatter free values into per-node vectors (fixed DOFs zero).
    pub fn expand(&self, u: &[f64]) -> Vec<[f64; 3]> {
        let mut out = vec![[0.0; 3]; self.n_nodes];
        for (i, &d) in self.free.iter().enumerate() {
            out[d / 3][d % 3] = u[i];
        }
        out
    }

    /// Gather the free values of per-node vectors.
    pub fn restrict(&self, v: &[[f64; 3]]) -> Vec<f64> {
        self.free.iter().map(|&d| v[d / 3][d % 3]).collect()
    }

    /// Kinetic energy 0.5 v^T M v.
    pub fn kinetic(&self, v: &[f64]) -> f64 {
        0.5 * v.iter().zip(&self.m).map(|(v, m)| m * v * v).sum::<f64>()
    }

    /// Strain energy 0.5 u^T K u (`scratch` gets K u).
    pub fn strain(&self, u: &[f64], scratch: &mut [f64]) -> f64 {
        self.k_mul_into(u, scratch);
        0.5 * dot(u, scratch)
    }

    /// v^T C v (`scratch` gets K v when beta > 0).
    pub fn damping_power(&self, v: &[f64], scratch: &mut [f64]) -> f64 {
        let mut p = self.alpha * v.iter().zip(&self.m).map(|(v, m)| m * v * v).sum::<f64>();
        if self.beta != 0.0 {
            self.k_mul_into(v, scratch);
            p += self.beta * dot(v, scratch);
        }
        p
    }
}

/// The rows/columns `keep` of a CSR matrix.
fn sub_matrix(a: &CsMat<f64>, keep: &[usize], new_index: &[usize]) -> CsMat<f64> {
    let a = if a.is_csr() { a.clone() } else { a.to_csr() };
    let mut indptr = Vec::with_capacity(keep.len() + 1);
    let mut indices = Vec::new();
    let mut data = Vec::new();
    indptr.push(0);
    for &r in keep {
        if let Some(row) = a.outer_view(r) {
            let mut entries: Vec<(usize, f64)> = row
                .iter()
                .filter_map(|(c, &v)| {
                    new_index
                        .get(c)
                        .filter(|&&j| j != usize::MAX)
                        .map(|&j| (j, v))
                })
                .collect();
            entries.sort_by_key(|e| e.0);
            for (j, v) in entries {
                indices.push(j);
                data.push(v);
            }
        }
        indptr.push(indices.len());
    }
    CsMat::new((keep.len(), keep.len()), indptr, indices, data)
}
