//! The linear solvers behind every implicit FEM solve (static, Newmark,
//! the paper's scheme, the modal static correction): the supernodal sparse
//! Cholesky (`direct`) and multigrid-preconditioned CG (`mg`), and the rule
//! `auto` that picks one by size.

use std::sync::{Arc, Mutex};

use anyhow::{bail, Result};

use super::{Factorized, Factorizer, FreeSystem};
use crate::fem::solver::{check_attached, SparseCholesky};
use crate::mg::projection::{SolutionSpace, DEFAULT_CAPACITY};
use crate::mg::{MgHierarchy, MgSettings, MgSolver, AUTO_THRESHOLD_DOFS};
use crate::model::{FemSystem, SolverReport};

/// Which solver a run uses.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SolverKind {
    Direct,
    Mg,
    /// Multigrid above [`AUTO_THRESHOLD_DOFS`] free DOFs, direct below.
    Auto,
}

impl SolverKind {
    /// Direct or Mg for a system of `n_free` free DOFs.
    pub fn resolve(self, n_free: usize) -> SolverKind {
        match self {
            SolverKind::Auto if n_free > AUTO_THRESHOLD_DOFS => SolverKind::Mg,
            SolverKind::Auto => SolverKind::Direct,
            k => k,
        }
    }

    /// Direct or Mg for a run of many solves with one matrix (direct
    /// integration). `auto` then keeps the sparse Cholesky whenever its
    /// factor fits in half of the `available` memory, as one factor serves
    /// every step, and paying for it once beats about 20 PCG iterations a
    /// step (the Newmark columns of `make bench`). Multigrid where the
    /// factor would not fit. `sys.stiffness` must hold
    /// K when `self` is Auto and the system is above the threshold.
    pub fn resolve_for_many_solves(
        self,
        sys: &FemSystem,
        available: Option<u64>,
    ) -> Result<SolverKind> {
        let n_free = sys.ndof() - sys.fixed_dofs.len();
        if self != SolverKind::Auto || n_free <= AUTO_THRESHOLD_DOFS {
            return Ok(self.resolve(n_free));
        }
        let need = direct_factor_bytes(sys)?;
        let fits = available.is_none_or(|a| need <= a / 2);
        log::info!(
            "solver auto, {n_free} free DOFs and one matrix for every step: the sparse Cholesky needs about {}, {} of memory available, so {}",
            crate::memory::format_bytes(need),
            available.map_or("an unknown amount".to_string(), crate::memory::format_bytes),
            if fits { "direct (one factor for all steps)" } else { "mg" }
        );
        Ok(if fits {
            SolverKind::Direct
        } else {
            SolverKind::Mg
        })
    }
}

/// Memory the direct solver's factor of the free K takes, by the symbolic
/// analysis with the solver's own ordering: L's values plus the matrix
/// (the estimate `SparseCholesky::factor_within` refuses by).
pub fn direct_factor_bytes(sys: &FemSystem) -> Result<u64> {
    if sys.stiffness.rows() != sys.ndof() {
        bail!("the factor estimate needs the assembled K (internal: K was not read)");
    }
    let free = FreeSystem::new(sys, None, None)?;
    let k = free.k_csr()?;
    let chol = SparseCholesky::analyse(k, &free.ordering)?;
    Ok(8 * chol.nnz_l() as u64 + 16 * k.nnz() as u64)
}

/// Iteration limits of the multigrid solves.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct IterativeSettings {
    /// Relative residual ||b - A x|| / ||b|| to reach.
    pub tol: f64,
    pub max_iter: usize,
    /// Earlier corrections kept per matrix to start each solve from
    /// (`mg::projection`); None: [`projection_capacity`].
    pub projection: Option<usize>,
}

impl Default for IterativeSettings {
    fn default() -> Self {
        IterativeSettings {
            tol: 1e-8,
            max_iter: 500,
            projection: None,
        }
    }
}

/// Memory the default solution space may take.
const PROJECTION_BYTES: usize = 1 << 30;

/// Corrections a solution space keeps by default for `ndof` DOFs:
/// [`DEFAULT_CAPACITY`], fewer where they would exceed 1 GiB. The space
/// grows one vector per solve up to that.
pub fn projection_capacity(ndof: usize) -> usize {
    DEFAULT_CAPACITY.min(PROJECTION_BYTES / (8 * ndof.max(1)))
}

/// Supernodal sparse Cholesky with the mesh's nested-dissection ordering
/// of the free DOFs, reused for every matrix of the run.
pub struct DirectFactorizer {
    solves: Mutex<usize>,
}

impl DirectFactorizer {
    /// Refuses floating pieces (the message names the count of floating DOFs).
    pub fn new(sys: &FemSystem) -> Result<Self> {
        check_attached(sys)?;
        Ok(DirectFactorizer {
            solves: Mutex::new(0),
        })
    }

    pub fn report(&self) -> SolverReport {
        SolverReport {
            method: "direct".into(),
            solves: *self.solves.lock().unwrap_or_else(|e| e.into_inner()),
            ..Default::default()
        }
    }
}

struct DirectFactor<'a> {
    chol: SparseCholesky,
    solves: &'a Mutex<usize>,
}

impl Factorized for DirectFactor<'_> {
    fn solve(&self, b: &[f64], x: &mut [f64]) -> Result<()> {
        x.copy_from_slice(b);
        self.chol.solve_in_place(x);
        *self.solves.lock().unwrap_or_else(|e| e.into_inner()) += 1;
        Ok(())
    }
}

impl Factorizer for DirectFactorizer {
    fn factor(&self, sys: &FreeSystem, k: f64, m: f64) -> Result<Box<dyn Factorized + '_>> {
        let a = sys.k_scaled_plus_mass(k, m)?;
        let chol = sys.factor(&a)?;
        drop(a);
        Ok(Box::new(DirectFactor {
            chol,
            solves: &self.solves,
        }))
    }
}

/// Multigrid-preconditioned CG on the system's voxel hierarchy; one
/// hierarchy serves every shift of the run.
pub struct MgFactorizer {
    hier: Arc<MgHierarchy>,
    settings: IterativeSettings,
    log: Mutex<SolverReport>,
}

impl MgFactorizer {
    pub fn new(hier: Arc<MgHierarchy>, settings: IterativeSettings) -> Result<Self> {
        crate::advice::check_unit_tol(settings.tol, "a relative residual")?;
        crate::advice::check_max_iter(settings.max_iter)?;
        let log = Mutex::new(SolverReport {
            method: "mg".into(),
            tol: settings.tol,
            projection: settings
                .projection
                .unwrap_or_else(|| projection_capacity(hier.fine.ndof())),
            setup_seconds: hier.setup_seconds,
            ..Default::default()
        });
        Ok(MgFactorizer {
            hier,
            settings,
            log,
        })
    }

    pub fn hierarchy(&self) -> &Arc<MgHierarchy> {
        &self.hier
    }

    /// Iterations and residuals of the solves so far.
    pub fn report(&self) -> SolverReport {
        self.log.lock().unwrap_or_else(|e| e.into_inner()).clone()
    }
}

struct MgFactor<'a> {
    solver: MgSolver,
    /// Earlier solutions with this matrix, to start the next one from.
    space: Mutex<SolutionSpace>,
    free: Vec<usize>,
    log: &'a Mutex<SolverReport>,
}

impl Factorized for MgFactor<'_> {
    fn solve(&self, b: &[f64], x: &mut [f64]) -> Result<()> {
        let n = self.solver.hierarchy().fine.ndof();
        let mut bf = vec![0.0; n];
        let mut xf = vec![0.0; n];
        for (i, &d) in self.free.iter().enumerate() {
            bf[d] = b[i];
            xf[d] = x[i];
        }
        let stats = self.space.lock().unwrap_or_else(|e| e.into_inner()).solve(
            &self.solver,
            &bf,
            &mut xf,
        )?;
        for (i, &d) in self.free.iter().enumerate() {
            x[i] = xf[d];
        }
        let mut log = self.log.lock().unwrap_or_else(|e| e.into_inner());
        log.solves += 1;
        log.iterations += stats.iterations;
        log.max_iterations = log.max_iterations.max(stats.iterations);
        log.residual = log.residual.max(stats.relative_residual);
        log.seconds += stats.seconds;
        log.projection_seconds += stats.projection_seconds;
        Ok(())
    }
}

impl Factorizer for MgFactorizer {
    fn factor(&self, sys: &FreeSystem, k: f64, m: f64) -> Result<Box<dyn Factorized + '_>> {
        let free = self.hier.free_dofs();
        if free != sys.free {
            bail!("the multigrid hierarchy and the free system number the free DOFs differently");
        }
        let solver = MgSolver::for_shift(
            self.hier.clone(),
            k,
            m,
            self.settings.tol,
            self.settings.max_iter,
        )?;
        self.log
            .lock()
            .unwrap_or_else(|e| e.into_inner())
            .setup_seconds += solver.setup_seconds;
        let capacity = self
            .settings
            .projection
            .unwrap_or_else(|| projection_capacity(self.hier.fine.ndof()));
        Ok(Box::new(MgFactor {
            solver,
            space: Mutex::new(SolutionSpace::new(capacity)),
            free,
            log: &self.log,
        }))
    }
}

/// A system's free problem and the factorizer for it, for `kind`: the
/// assembled free K with the sparse Cholesky, or a matrix-free K with the
/// multigrid. With multigrid the file's K is checked against the
/// matrix-free one on a probe vector (a system assembled by another rule
/// must use the direct solver) and then dropped.
pub enum SystemSolver {
    Direct(DirectFactorizer),
    Mg(MgFactorizer),
}

impl SystemSolver {
    pub fn factorizer(&self) -> &dyn Factorizer {
        match self {
            SystemSolver::Direct(d) => d,
            SystemSolver::Mg(m) => m,
        }
    }

    pub fn report(&self) -> SolverReport {
        match self {
            SystemSolver::Direct(d) => d.report(),
            SystemSolver::Mg(m) => m.report(),
        }
    }
}

/// Build the free system and its solver. With `SolverKind::Direct` (or
/// `Auto` resolving to it) `sys.stiffness` must hold K; with multigrid it
/// may be empty, and `k_rows`, rows of K as stored in the system file, are
/// checked against the matrix-free K (a system assembled by another rule
/// must use the direct solver).
pub fn prepare(
    sys: &mut FemSystem,
    kind: SolverKind,
    k_rows: &[(usize, Vec<(usize, f64)>)],
    iterative: IterativeSettings,
    alpha: Option<f64>,
    beta: Option<f64>,
) -> Result<(FreeSystem, SystemSolver)> {
    let n_free = sys.ndof() - sys.fixed_dofs.len();
    match kind.resolve(n_free) {
        SolverKind::Mg => {
            let hier = Arc::new(MgHierarchy::new(
                sys,
                MgSettings::for_materials(&sys.materials),
            )?);
            check_matrix_free_k(&hier, k_rows)?;
            sys.stiffness = sprs::CsMat::zero((0, 0));
            let free = FreeSystem::matrix_free(sys, hier.fine.clone(), alpha, beta)?;
            Ok((free, SystemSolver::Mg(MgFactorizer::new(hier, iterative)?)))
        }
        _ => {
            if sys.stiffness.rows() != sys.ndof() {
                bail!("the direct solver needs the assembled K (internal: K was not read)");
            }
            let free = FreeSystem::new(sys, alpha, beta)?;
            Ok((free, SystemSolver::Direct(DirectFactorizer::new(sys)?)))
        }
    }
}

/// Rows of the file's K against the matrix-free K, on one probe vector.
pub fn check_matrix_free_k(
    hier: &MgHierarchy,
    k_rows: &[(usize, Vec<(usize, f64)>)],
) -> Result<()> {
    let op = &hier.fine;
    let n = op.ndof();
    let x: Vec<f64> = (0..n)
        .map(|d| {
            if op.free[d] {
                1.0 + ((d * 7919) % 23) as f64 / 23.0
            } else {
                0.0
            }
        })
        .collect();
    let mut y = vec![0.0; n];
    op.apply(1.0, 0.0, &x, &mut y);
    let (mut err, mut norm) = (0.0f64, 0.0f64);
    for (row, entries) in k_rows {
        if *row >= n || !op.free[*row] {
            continue;
        }
        let z: f64 = entries
            .iter()
            .map(|&(j, v)| v * x.get(j).copied().unwrap_or(0.0))
            .sum();
        let scale: f64 = entries
            .iter()
            .map(|&(j, v)| (v * x.get(j).copied().unwrap_or(0.0)).abs())
            .sum();
        err = err.max((y[*row] - z).abs());
        norm = norm.max(scale);
    }
    if err > 1e-9 * norm {
        return Err(crate::advice::Failure::new(format!(
            "K differs from the voxel-brick K that multigrid rebuilds from the elements, materials and voxel size (relative difference {:.1e}): the system was assembled by another rule (such as vx-assemble --coarse-material galerkin); use ",
            err / norm.max(f64::MIN_POSITIVE)
        ))
        .setting(crate::advice::Setting::DirectSolver)
        .into());
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::{assemble, box_level, MaterialTable};
    use crate::model::Material;

    #[test]
    fn auto_keeps_one_factor_for_many_steps_only_when_it_fits() {
        // 36 x 36 x 30 voxels, clamped at z = 0: above the mg threshold.
        let mut level = box_level([36, 36, 30], [1e-3; 3]);
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
        let table = MaterialTable::homogeneous(Material {
            name: "m".into(),
            label: 1,
            youngs_modulus: 1e5,
            poisson_ratio: 0.3,
            density: 1000.0,
        });
        let sys = assemble(&level, &table, 0.0, 0.0).unwrap();
        let n_free = sys.ndof() - sys.fixed_dofs.len();
        assert!(n_free > AUTO_THRESHOLD_DOFS);
        let need = direct_factor_bytes(&sys).unwrap();
        // The estimate is the bound the direct solver refuses by.
        let free = FreeSystem::new(&sys, None, None).unwrap();
        let k = free.k_csr().unwrap();
        let refused = SparseCholesky::factor_within(k, &free.ordering, Some(need - 1));
        assert!(refused.is_err_and(|e| e.to_string().contains("use solver = mg")));
        let auto = SolverKind::Auto;
        assert_eq!(auto.resolve(n_free), SolverKind::Mg);
        let pick = |avail| auto.resolve_for_many_solves(&sys, avail).unwrap();
        assert_eq!(pick(None), SolverKind::Direct);
        assert_eq!(pick(Some(2 * need)), SolverKind::Direct);
        assert_eq!(pick(Some(2 * need - 2)), SolverKind::Mg);
        // An explicit choice is kept.
        assert_eq!(
            SolverKind::Mg.resolve_for_many_solves(&sys, None).unwrap(),
            SolverKind::Mg
        );
        assert_eq!(
            SolverKind::Direct
                .resolve_for_many_solves(&sys, Some(1))
                .unwrap(),
            SolverKind::Direct
        );
    }
}
