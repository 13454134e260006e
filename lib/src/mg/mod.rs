//! Geometric multigrid over the voxel lattice: the solver for FEM systems
//! too large for a direct factor.
//!
//! - Levels: the system's own voxel lattice coarsened by 2 per level (a
//!   coarse cell exists where any fine cell under it does, see [`grid`])
//!   until the coarsest has at most [`MgSettings::coarsest_dofs`] DOFs.
//! - Prolongation: trilinear interpolation of coarse-node displacements;
//!   restriction its transpose. Fixed DOFs stay zero on every level.
//! - Operators: matrix-free on the fine level ([`operator`]: one 24x24
//!   matrix per material, no CSR of the fine K); Galerkin P^T A P on the
//!   coarse levels, assembled sparse once per system from cell matrices
//!   ([`galerkin`]), their interior rows applied as bands like the fine
//!   level's ([`coarse_band`]), the other rows by 3x3 blocks stored in
//!   single precision (exactly symmetric; vectors and sums stay double). K and M are kept apart, so `a K + b M` for any shift
//!   (Newmark's K_eff, the paper's K*) costs no new setup but the
//!   smoother's eigenvalue estimate and the coarsest factor.
//! - Smoother: Chebyshev polynomial in D^-1 A, D the 3x3 diagonal block
//!   of each node (degree 3, on [lower, 1.1] x the Lanczos estimate of its
//!   top eigenvalue, lower 0.03 for the muscle): symmetric, so
//!   a V-cycle with the same smoother before and after is a valid CG
//!   preconditioner; thread-parallel and the same bits for any thread
//!   count (every reduction sums fixed-size chunks in order).
//!
//!   At Poisson's ratio 0.45 (the muscle) the near-divergence-free error
//!   sits low in D^-1 A's spectrum, about mu / (lambda + 2 mu) = 0.09 of
//!   its top, and a smoother whose interval starts at 0.1 leaves it to
//!   the coarse levels, which see it poorly: PCG took 19 iterations on the
//!   phantom's level 2 against 10 with nu = 0.3, and 19 on its finest
//!   level. The wide interval needs degree 3: 13 iterations on the finest
//!   level, and 19 at `--scale 0.5` (2.7M DOFs)
//!   where degree 2 on [0.1, 1.1] took 29; the scalar diagonal instead of
//!   the node blocks took 22 at the finest level. So the interval's lower
//!   end follows the largest Poisson ratio ([`MgSettings::for_materials`]):
//!   at nu = 0.3 the wide interval would smooth the high frequencies less
//!   (after 6 two-grid cycles on a cube, a factor of 0.40 against 0.14 at
//!   0.095).
//! - Coarsest level: the supernodal sparse Cholesky of `fem::solver`.
//! - Solve: PCG with one V-cycle as the preconditioner ([`MgSolver::solve`]).
//!
//! Every loop runs over whole node ranges of one level's lattice with
//! read-only neighbours, so a box partition with a halo (a later
//! distributed run) wraps these kernels rather than rewriting them.

mod coarse_band;
pub mod galerkin;
pub mod grid;
pub mod lobpcg;
pub mod operator;
pub mod patch;
pub mod projection;
mod stencil;

use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use rayon::prelude::*;

use crate::advice::{Failure, Setting};
use crate::fem::solver::SparseCholesky;
use crate::model::{FemSystem, Material};
use coarse_band::CoarseBand;
use galerkin::BlockCsr;
use grid::{Grid, Prolongation};
pub use operator::ElementOperator;
use stencil::Band;
pub use stencil::Real;

/// Free DOFs above which `--solver auto` picks multigrid.
pub const AUTO_THRESHOLD_DOFS: usize = 100_000;

/// How the hierarchy is built and the V-cycle run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MgSettings {
    /// Stop coarsening once a level has at most this many DOFs.
    pub coarsest_dofs: usize,
    /// Chebyshev degree of the pre- and post-smoother.
    pub degree: usize,
    /// Lower end of the smoothed interval, as a fraction of the top
    /// eigenvalue estimate of D^-1 A.
    pub lower: f64,
    /// Lanczos steps of that estimate.
    pub lanczos_steps: usize,
    /// Fine cells whose coarse neighbourhood holds less than this fraction
    /// of fine voxels get exact patch solves ([`patch`]); 0 turns them off.
    pub thin_fraction: f64,
    /// Shifted systems (K + c M, c > 0: the time integrators') of at most
    /// this many fine DOFs use the cheaper cycle without patches
    /// ([`MgSolver::single_precision`]); larger ones the patched cycle.
    pub patched_shifted_dofs: usize,
}

impl Default for MgSettings {
    /// The settings for Poisson's ratio 0.3.
    fn default() -> Self {
        MgSettings {
            coarsest_dofs: 4000,
            degree: 3,
            lower: lower_for_poisson_ratio(0.3),
            lanczos_steps: 12,
            // Measured on the phantom at full and half voxel size
            // (docs/dynamics.md): 0.5 also takes the fingers a few voxels
            // across, with the patches holding about 5 % of the nodes.
            thin_fraction: 0.5,
            // Newmark, 1 ms steps: at the phantom's level 1 (0.37M DOFs)
            // the unpatched f32 cycle took 377 PCG iterations against
            // 342 and was a quarter faster; at the `--scale 0.5` phantom's
            // (2.8M DOFs) 345 against 183, and 12 % slower. The unpatched
            // cycle's slowest error grows with the lattice (0.67 -> 0.89
            // between them), the patches' share of the work does not.
            patched_shifted_dofs: 1_000_000,
        }
    }
}

impl MgSettings {
    /// The settings for these materials: the smoothed interval reaches
    /// down to a third of mu / (lambda + 2 mu) of the largest Poisson
    /// ratio, where near-divergence-free error sits in D^-1 A's spectrum.
    pub fn for_materials(materials: &[Material]) -> Self {
        let nu = materials
            .iter()
            .map(|m| m.poisson_ratio)
            .fold(0.0f64, f64::max);
        MgSettings {
            lower: lower_for_poisson_ratio(nu),
            ..Default::default()
        }
    }
}

/// (1 - 2 nu) / (6 (1 - nu)): a third of mu / (lambda + 2 mu); 0.095 at
/// nu = 0.3, 0.03 at nu = 0.45, kept at least 0.005.
fn lower_for_poisson_ratio(nu: f64) -> f64 {
    let nu = nu.clamp(0.0, 0.499);
    ((1.0 - 2.0 * nu) / (6.0 * (1.0 - nu))).max(0.005)
}

/// The levels of one system: grids, transfers and coarse operators.
pub struct MgHierarchy {
    pub fine: Arc<ElementOperator>,
    /// grids[0] is the system's own lattice.
    pub grids: Vec<Grid>,
    /// prolongations[l]: level l+1 to level l.
    pub prolongations: Vec<Prolongation>,
    /// coarse[l - 1]: the Galerkin K and M of level l >= 1.
    pub coarse: Vec<BlockCsr>,
    /// coarse_bands[l - 1]: the interior runs of level l.
    coarse_bands: Vec<CoarseBand>,
    /// Active DOFs of each coarse level (reached by some free fine DOF).
    active: Vec<Vec<bool>>,
    /// Fine cells on slender features ([`patch::thin_cells`]).
    thin: Vec<bool>,
    pub settings: MgSettings,
    pub setup_seconds: f64,
}

impl MgHierarchy {
    /// Build the hierarchy of a voxel-mesh system.
    pub fn new(sys: &FemSystem, settings: MgSettings) -> Result<Self> {
        let op = ElementOperator::new(sys)?;
        Self::from_operator(Arc::new(op), &sys.nodes, sys.voxel_size, settings)
    }

    pub fn from_operator(
        fine: Arc<ElementOperator>,
        positions: &[[f64; 3]],
        h: [f64; 3],
        settings: MgSettings,
    ) -> Result<Self> {
        let t0 = Instant::now();
        let floating = fine.floating_dofs();
        if floating > 0 {
            if fine.free.iter().all(|&f| f) {
                bail!(
                    "the system has no fixed DOFs, so all {floating} DOFs are floating and K u = f is singular: fix some nodes (vx-pyramid --fixed) before a static or constrained solve"
                );
            }
            bail!(
                "{floating} DOFs belong to pieces not attached to any fixed node, so K u = f is singular: fix a node in every piece, or keep only the largest connected component (vx-pyramid without --keep-all)"
            );
        }
        let mut grids = vec![Grid::from_mesh(positions, h, &fine.elements)?];
        let mut prolongations = Vec::new();
        let mut coarse = Vec::new();
        let mut coarse_bands = Vec::new();
        let mut active = Vec::new();
        let mut thin = vec![false; grids[0].n_cells()];
        let mut cells: Option<galerkin::CellMatrices> = None;
        loop {
            let g = grids.last().expect("at least the fine grid");
            if 3 * g.n_nodes() <= settings.coarsest_dofs {
                break;
            }
            let (cg, parent, p) = g.coarsen()?;
            if cg.n_nodes() as f64 > 0.7 * g.n_nodes() as f64 {
                // The lattice no longer shrinks (a thin sheet or line).
                break;
            }
            let next = match &cells {
                None => {
                    thin = patch::thin_cells(g, &cg, &parent, settings.thin_fraction);
                    galerkin::first_coarse_cells(&fine, g, &cg, &parent)
                }
                Some(c) => galerkin::next_coarse_cells(c, g, &cg, &parent),
            };
            let csr = galerkin::assemble(&cg, &next);
            coarse_bands.push(CoarseBand::new(&cg, &next));
            let diag = csr.diagonal(&csr.k);
            active.push(diag.iter().map(|&d| d != 0.0).collect());
            coarse.push(csr);
            cells = Some(next);
            prolongations.push(p);
            grids.push(cg);
        }
        Ok(MgHierarchy {
            fine,
            grids,
            prolongations,
            coarse,
            coarse_bands,
            active,
            thin,
            settings,
            setup_seconds: t0.elapsed().as_secs_f64(),
        })
    }

    pub fn n_levels(&self) -> usize {
        self.grids.len()
    }

    /// Per level, the nodes whose rows the band applies (the rest sum
    /// element or block rows).
    pub fn band_nodes(&self) -> Vec<usize> {
        std::iter::once(self.fine.band_nodes())
            .chain(self.coarse_bands.iter().map(|b| b.band_nodes()))
            .collect()
    }

    /// DOFs per level, finest first.
    pub fn level_dofs(&self) -> Vec<usize> {
        self.grids.iter().map(|g| 3 * g.n_nodes()).collect()
    }

    /// Free fine DOFs, ascending.
    pub fn free_dofs(&self) -> Vec<usize> {
        (0..self.fine.ndof())
            .filter(|&d| self.fine.free[d])
            .collect()
    }
}

/// One level's operator and smoother data for a given shift.
struct ShiftedLevel {
    /// Coarse levels: values of a K + b M on the level's pattern (during
    /// setup only).
    values: Vec<f64>,
    /// The same values by node blocks (`BlockCsr::to_blocks`), for the
    /// cycle's products.
    blocks: Vec<f32>,
    /// Coarse levels: the bands of the interior runs.
    bands: Vec<Band>,
    /// The smoother's D: each node's 3x3 diagonal block (rows and columns
    /// of inactive DOFs zero), and its inverse.
    dblocks: Vec<[f64; 9]>,
    dinv: Vec<[f64; 9]>,
    lambda_max: f64,
}

/// Multigrid-preconditioned CG for `a K + b M` on one hierarchy.
pub struct MgSolver {
    hier: Arc<MgHierarchy>,
    a: f64,
    b: f64,
    levels: Vec<ShiftedLevel>,
    coarsest: Option<SparseCholesky>,
    /// Exact solves on the fine level's slender parts, if any.
    patches: Option<patch::Patches>,
    /// The fine level's smoother D^-1 in single precision, when the fine
    /// level is smoothed in f32 ([`MgSolver::single_precision`]).
    fine_dinv32: Option<Vec<[f32; 9]>>,
    pub tol: f64,
    pub max_iter: usize,
    pub setup_seconds: f64,
}

/// The V-cycle's slowest error, from [`MgSolver::slowest_error`].
#[derive(Debug, Clone)]
pub struct SlowError {
    /// A-norm reduction of the last stationary step: approaches the
    /// cycle's convergence factor from below.
    pub factor: f64,
    /// The error, A-normalized (full DOF vector).
    pub error: Vec<f64>,
    /// Its energy e_i^T (A e)_i per fine node (sums to 1).
    pub node_energy: Vec<f64>,
}

impl SlowError {
    /// The fewest nodes that hold `fraction` of the energy, largest first.
    pub fn nodes_holding(&self, fraction: f64) -> Vec<usize> {
        let mut order: Vec<usize> = (0..self.node_energy.len()).collect();
        order.sort_by(|&a, &b| {
            self.node_energy[b]
                .total_cmp(&self.node_energy[a])
                .then(a.cmp(&b))
        });
        let total: f64 = self.node_energy.iter().sum();
        let mut acc = 0.0;
        let mut out = Vec::new();
        for k in order {
            if acc >= fraction * total {
                break;
            }
            acc += self.node_energy[k];
            out.push(k);
        }
        out
    }
}

/// What one solve did.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct SolveStats {
    pub iterations: usize,
    /// Final ||b - A x|| / ||b||.
    pub relative_residual: f64,
    pub seconds: f64,
    /// Of `seconds`, the time spent starting from and adding to a
    /// solution space (zero for a plain solve).
    pub projection_seconds: f64,
}

pub(crate) const CHUNK: usize = 4096;

/// Deterministic pseudo-random numbers in [-0.5, 0.5) from a 64-bit linear
/// congruential generator: start vectors and test data.
pub(crate) fn pseudo_random(n: usize, seed: u64) -> Vec<f64> {
    let mut s = seed;
    (0..n)
        .map(|_| {
            s = s
                .wrapping_mul(6364136223846793005)
                .wrapping_add(1442695040888963407);
            ((s >> 11) as f64 / (1u64 << 53) as f64) - 0.5
        })
        .collect()
}

/// Component c at point p of rigid motion `mode`: translations along x,
/// y, z (0-2), then rotations about them (3-5). For the null-space tests.
#[cfg(test)]
pub(crate) fn rigid_motion(mode: usize, p: [f64; 3], c: usize) -> f64 {
    match mode {
        0..=2 => (c == mode) as u8 as f64,
        3 => [0.0, -p[2], p[1]][c],
        4 => [p[2], 0.0, -p[0]][c],
        _ => [-p[1], p[0], 0.0][c],
    }
}

/// Sum of a[i] * b[i] in fixed chunks, added in order: the same bits for
/// any thread count.
pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    let parts: Vec<f64> = a
        .par_chunks(CHUNK)
        .zip(b.par_chunks(CHUNK))
        .map(|(x, y)| dot_serial(x, y))
        .collect();
    parts.iter().sum()
}

/// Sum of a[i] * b[i] on one thread, in eight running sums combined in a
/// fixed order. One running sum would chain every add on the one before
/// (an add's latency per entry, about a quarter of the memory's speed);
/// eight independent ones vectorize and keep up with memory.
pub(crate) fn dot_serial(a: &[f64], b: &[f64]) -> f64 {
    assert_eq!(a.len(), b.len());
    let split = a.len() / 8 * 8;
    let mut s = [0.0f64; 8];
    for (x, y) in a[..split].chunks_exact(8).zip(b[..split].chunks_exact(8)) {
        for k in 0..8 {
            s[k] += x[k] * y[k];
        }
    }
    let tail: f64 = a[split..].iter().zip(&b[split..]).map(|(x, y)| x * y).sum();
    ((s[0] + s[4]) + (s[1] + s[5])) + ((s[2] + s[6]) + (s[3] + s[7])) + tail
}

/// y += alpha x.
pub(crate) fn axpy(alpha: f64, x: &[f64], y: &mut [f64]) {
    y.par_chunks_mut(CHUNK)
        .zip(x.par_chunks(CHUNK))
        .for_each(|(yc, xc)| yc.iter_mut().zip(xc).for_each(|(y, x)| *y += alpha * x));
}

/// Relative diagonal shift of a semi-definite coarse matrix.
const COARSE_SHIFT: f64 = 1e-9;

/// The sparse Cholesky factor of a coarse Galerkin matrix. Masking the
/// fixed fine DOFs can leave coarse DOFs that reach the same few free fine
/// DOFs (a free node among fixed ones): the coarse matrix is then only
/// semi-definite, with a null space that vanishes on the free fine DOFs,
/// and the coarse systems the cycle solves are consistent. Such a matrix is
/// factored with its diagonal times 1 + 1e-9, which makes it definite
/// without changing what the correction does on the free fine DOFs.
pub(crate) fn factor_coarse(m: &sprs::CsMat<f64>) -> Result<SparseCholesky> {
    SparseCholesky::factor(m).or_else(|_| {
        let mut shifted = m.clone();
        for (i, mut row) in shifted.outer_iterator_mut().enumerate() {
            for (j, v) in row.iter_mut() {
                if i == j {
                    *v *= 1.0 + COARSE_SHIFT;
                }
            }
        }
        SparseCholesky::factor(&shifted)
    })
}

impl MgSolver {
    /// Prepare the V-cycle for `a K + b M` (a > 0, b >= 0), with the
    /// patch stage where the settings flag slender cells.
    pub fn new(hier: Arc<MgHierarchy>, a: f64, b: f64, tol: f64, max_iter: usize) -> Result<Self> {
        Self::build(hier, a, b, tol, max_iter, true)
    }

    /// The V-cycle without the patch stage, its fine level smoothed in
    /// single precision: the eigensolver's preconditioner (`max_iter` 1),
    /// and the time integrators' on systems up to
    /// [`MgSettings::patched_shifted_dofs`]. LOBPCG's iterations are set
    /// by the gaps of the spectrum, not by the cycle's slowest error (the
    /// same count with and without patches on the phantom), so the patches
    /// would only cost; and a preconditioner only has to be close to
    /// A^-1, so the fine smoother, most of a cycle's time and memory
    /// traffic, runs in f32 (twice the lanes, half the bytes). Residuals,
    /// coarse levels, PCG and all of LOBPCG stay in f64.
    pub fn single_precision(
        hier: Arc<MgHierarchy>,
        a: f64,
        b: f64,
        tol: f64,
        max_iter: usize,
    ) -> Result<Self> {
        let mut solver = Self::build(hier, a, b, tol, max_iter, false)?;
        if solver.levels.len() > 1 {
            let t0 = Instant::now();
            solver.fine_dinv32 = Some(
                solver.levels[0]
                    .dinv
                    .iter()
                    .map(|d| d.map(|v| v as f32))
                    .collect(),
            );
            solver.setup_seconds += t0.elapsed().as_secs_f64();
        }
        Ok(solver)
    }

    /// The cycle for a K + b M with b > 0, the time integrators' solves
    /// ([`MgSettings::patched_shifted_dofs`] says which), or the patched
    /// one of [`MgSolver::new`] for b = 0.
    pub fn for_shift(
        hier: Arc<MgHierarchy>,
        a: f64,
        b: f64,
        tol: f64,
        max_iter: usize,
    ) -> Result<Self> {
        if b > 0.0 && hier.fine.ndof() <= hier.settings.patched_shifted_dofs {
            Self::single_precision(hier, a, b, tol, max_iter)
        } else {
            Self::new(hier, a, b, tol, max_iter)
        }
    }

    fn build(
        hier: Arc<MgHierarchy>,
        a: f64,
        b: f64,
        tol: f64,
        max_iter: usize,
        with_patches: bool,
    ) -> Result<Self> {
        if !(a.is_finite() && a > 0.0 && b.is_finite() && b >= 0.0) {
            bail!("multigrid needs a K + b M with a > 0 and b >= 0, found a = {a}, b = {b}");
        }
        let t0 = Instant::now();
        let mut levels = Vec::with_capacity(hier.n_levels());
        // Fine level: matrix-free.
        let fine = &hier.fine;
        let dblocks = fine.diagonal_blocks(a, b);
        levels.push(ShiftedLevel {
            values: Vec::new(),
            blocks: Vec::new(),
            bands: Vec::new(),
            dinv: dblocks.iter().map(block_inverse).collect(),
            dblocks,
            lambda_max: 0.0,
        });
        for (csr, band) in hier.coarse.iter().zip(&hier.coarse_bands) {
            let values = csr.combine(a, b);
            let blocks = csr.to_blocks(&values);
            let dblocks = csr.diagonal_blocks(&blocks);
            levels.push(ShiftedLevel {
                values,
                blocks,
                bands: band.bands(a, b),
                dinv: dblocks.iter().map(block_inverse).collect(),
                dblocks,
                lambda_max: 0.0,
            });
        }
        let mut solver = MgSolver {
            hier: hier.clone(),
            a,
            b,
            levels,
            coarsest: None,
            patches: if with_patches {
                patch::Patches::new(&hier.fine, &hier.thin, a, b)?
            } else {
                None
            },
            fine_dinv32: None,
            tol,
            max_iter,
            setup_seconds: 0.0,
        };
        let last = solver.levels.len() - 1;
        for l in 0..last {
            solver.levels[l].lambda_max = solver.estimate_lambda_max(l);
        }
        let csr = hier
            .coarse
            .last()
            .map(|c| c.to_csmat(&solver.levels[last].values));
        match csr {
            Some(m) => {
                solver.coarsest = Some(factor_coarse(&m).map_err(|e| {
                    anyhow::anyhow!("multigrid coarsest level ({} DOFs): {e}", m.rows())
                })?);
            }
            None => {
                // A single level: smooth only (tiny systems); still valid.
                solver.levels[0].lambda_max = solver.estimate_lambda_max(0);
            }
        }
        // The cycle reads the block copies only.
        for lv in &mut solver.levels {
            lv.values = Vec::new();
        }
        solver.setup_seconds = t0.elapsed().as_secs_f64();
        Ok(solver)
    }

    /// Patches of the fine level and the nodes they hold.
    pub fn patch_counts(&self) -> (usize, usize) {
        self.patches
            .as_ref()
            .map_or((0, 0), |p| (p.n_patches(), p.n_nodes()))
    }

    pub fn hierarchy(&self) -> &Arc<MgHierarchy> {
        &self.hier
    }

    pub fn shift(&self) -> (f64, f64) {
        (self.a, self.b)
    }

    fn ndof(&self, l: usize) -> usize {
        3 * self.hier.grids[l].n_nodes()
    }

    /// y = A_l x.
    fn apply(&self, l: usize, x: &[f64], y: &mut [f64]) {
        if l == 0 {
            self.hier.fine.apply(self.a, self.b, x, y);
        } else {
            let lv = &self.levels[l];
            self.hier.coarse_bands[l - 1].apply(
                &lv.bands,
                &self.hier.coarse[l - 1],
                &lv.blocks,
                x,
                y,
            );
        }
    }

    /// y = A x on the fine level (full DOF vectors, zero at fixed DOFs).
    pub fn apply_fine(&self, x: &[f64], y: &mut [f64]) {
        self.apply(0, x, y);
    }

    /// y = A_l x on level l (3 values per node of grid l): where a cycle's
    /// time goes, for the benchmarks.
    pub fn apply_level(&self, l: usize, x: &[f64], y: &mut [f64]) {
        assert!(l < self.levels.len(), "level {l} of {}", self.levels.len());
        assert_eq!(x.len(), self.ndof(l));
        assert_eq!(y.len(), self.ndof(l));
        self.apply(l, x, y);
    }

    /// The smoother's estimate of the top eigenvalue of D^-1 A_l.
    pub fn lambda_max(&self, l: usize) -> f64 {
        self.levels[l].lambda_max
    }

    /// Top eigenvalue of D^-1 A_l by Lanczos steps in the D inner
    /// product (the estimate approaches it from below).
    fn estimate_lambda_max(&self, l: usize) -> f64 {
        let n = self.ndof(l);
        let lv = &self.levels[l];
        let steps = self.hier.settings.lanczos_steps.min(n);
        // Deterministic start: a smooth-free pattern on the active DOFs.
        let mut v: Vec<f64> = (0..n)
            .map(|i| {
                if lv.dinv[i / 3][4 * (i % 3)] == 0.0 {
                    0.0
                } else {
                    1.0 + ((i * 7919) % 17) as f64 / 17.0
                }
            })
            .collect();
        // sqrt(x^T D x).
        let dnorm = |x: &[f64]| -> f64 {
            let parts: Vec<f64> = x
                .par_chunks(3 * NODE_CHUNK)
                .zip(lv.dblocks.par_chunks(NODE_CHUNK))
                .map(|(x, blocks)| {
                    x.chunks_exact(3)
                        .zip(blocks)
                        .map(|(x, d)| {
                            let dx = block_mul(d, x);
                            x[0] * dx[0] + x[1] * dx[1] + x[2] * dx[2]
                        })
                        .sum::<f64>()
                })
                .collect();
            parts.iter().sum::<f64>().sqrt()
        };
        let s = dnorm(&v);
        if s == 0.0 {
            return 1.0;
        }
        v.iter_mut().for_each(|x| *x /= s);
        let mut v_prev = vec![0.0; n];
        let mut av = vec![0.0; n];
        let (mut alphas, mut betas) = (Vec::new(), Vec::new());
        let mut beta_prev = 0.0;
        for _ in 0..steps {
            self.apply(l, &v, &mut av);
            let alpha = dot(&av, &v);
            // w = D^-1 A v - alpha v - beta v_prev
            let mut w = vec![0.0; n];
            w.par_chunks_mut(3 * NODE_CHUNK)
                .zip(av.par_chunks(3 * NODE_CHUNK))
                .zip(
                    v.par_chunks(3 * NODE_CHUNK)
                        .zip(v_prev.par_chunks(3 * NODE_CHUNK)),
                )
                .zip(lv.dinv.par_chunks(NODE_CHUNK))
                .for_each(|(((w, av), (v, vp)), dinv)| {
                    for (k, di) in dinv.iter().enumerate() {
                        let z = block_mul(di, &av[3 * k..3 * k + 3]);
                        for c in 0..3 {
                            let i = 3 * k + c;
                            w[i] = z[c] - alpha * v[i] - beta_prev * vp[i];
                        }
                    }
                });
            alphas.push(alpha);
            let beta = dnorm(&w);
            if beta <= 1e-14 * alpha.abs() {
                break;
            }
            w.iter_mut().for_each(|x| *x /= beta);
            betas.push(beta);
            beta_prev = beta;
            v_prev = std::mem::replace(&mut v, w);
        }
        let m = alphas.len();
        let t = nalgebra::DMatrix::from_fn(m, m, |i, j| {
            if i == j {
                alphas[i]
            } else if i + 1 == j {
                betas[i]
            } else if j + 1 == i {
                betas[j]
            } else {
                0.0
            }
        });
        let eig = nalgebra::SymmetricEigen::new(t);
        eig.eigenvalues.iter().fold(0.0f64, |m, &e| m.max(e))
    }

    /// Chebyshev smoothing of A_l x = b. With `zero_start` x is taken as
    /// zero. With `want_residual` r holds b - A x on return.
    fn smooth(
        &self,
        l: usize,
        b: &[f64],
        x: &mut [f64],
        r: &mut [f64],
        zero_start: bool,
        want_residual: bool,
    ) {
        let lv = &self.levels[l];
        self.chebyshev(l, &lv.dinv).run(
            |x: &[f64], y: &mut [f64]| self.apply(l, x, y),
            b,
            x,
            r,
            zero_start,
            want_residual,
        );
    }

    /// Level l's Chebyshev smoother with D^-1 `dinv` (f64, or the fine
    /// level's in f32).
    fn chebyshev<'a, S>(&self, l: usize, dinv: &'a [[S; 9]]) -> Chebyshev<'a, S> {
        Chebyshev {
            dinv,
            lambda_max: self.levels[l].lambda_max,
            lower: self.hier.settings.lower,
            degree: self.hier.settings.degree,
        }
    }

    /// One V-cycle from the fine level with its smoother in f32, the
    /// coarse levels as `vcycle`: x = B b. b is scaled to a largest entry
    /// of 1 first, so no entry of it leaves f32's range.
    fn vcycle_fine_f32(&self, dinv: &[[f32; 9]], b: &[f64], x: &mut [f64]) {
        let n = b.len();
        let scale = b.par_iter().map(|v| v.abs()).reduce(|| 0.0, f64::max);
        if scale == 0.0 {
            x.fill(0.0);
            return;
        }
        if !scale.is_finite() {
            // Let the double-precision cycle carry the NaN to the caller's check.
            return self.vcycle(0, b, x);
        }
        let b32: Vec<f32> = b.par_iter().map(|v| (v / scale) as f32).collect();
        let mut x32 = vec![0.0f32; n];
        let mut r32 = vec![0.0f32; n];
        let smoother = self.chebyshev(0, dinv);
        let apply = |x: &[f32], y: &mut [f32]| self.hier.fine.apply_f32(self.a, self.b, x, y);
        smoother.run(apply, &b32, &mut x32, &mut r32, true, true);
        let p = &self.hier.prolongations[0];
        let nc = 3 * p.n_coarse;
        let mut rc = vec![0.0; nc];
        p.restrict(&r32, &mut rc);
        let mut xc = vec![0.0; nc];
        self.vcycle(1, &rc, &mut xc);
        p.prolong_add(&xc, &mut x32, Some(&self.hier.fine.free));
        smoother.run(apply, &b32, &mut x32, &mut r32, false, false);
        x.par_iter_mut()
            .zip(x32.par_iter())
            .for_each(|(x, v)| *x = scale * *v as f64);
    }

    /// One V-cycle from level l: x = B_l b (x starts at zero).
    fn vcycle(&self, l: usize, b: &[f64], x: &mut [f64]) {
        let last = self.levels.len() - 1;
        if l == last {
            if let Some(chol) = &self.coarsest {
                x.copy_from_slice(b);
                chol.solve_in_place(x);
                if let Some(act) = self.hier.active.get(l - 1) {
                    x.iter_mut().zip(act).for_each(|(v, &a)| {
                        if !a {
                            *v = 0.0
                        }
                    });
                }
            } else {
                let mut r = vec![0.0; b.len()];
                self.smooth(l, b, x, &mut r, true, false);
            }
            return;
        }
        let n = b.len();
        let mut r = vec![0.0; n];
        self.smooth(l, b, x, &mut r, true, true);
        let patches = if l == 0 { self.patches.as_ref() } else { None };
        if let Some(pt) = patches {
            pt.correct_with_residual(&self.hier.fine, self.a, self.b, x, &mut r);
        }
        let p = &self.hier.prolongations[l];
        let nc = 3 * p.n_coarse;
        let mut rc = vec![0.0; nc];
        p.restrict(&r, &mut rc);
        let mut xc = vec![0.0; nc];
        self.vcycle(l + 1, &rc, &mut xc);
        let mask: &[bool] = if l == 0 {
            &self.hier.fine.free
        } else {
            &self.hier.active[l - 1]
        };
        p.prolong_add(&xc, x, Some(mask));
        if let Some(pt) = patches {
            pt.correct(&self.hier.fine, self.a, self.b, b, x);
        }
        self.smooth(l, b, x, &mut r, false, false);
    }

    /// z = B r, one V-cycle on the fine level (full DOF vectors).
    pub fn precondition(&self, r: &[f64], z: &mut [f64]) {
        match &self.fine_dinv32 {
            Some(dinv) => self.vcycle_fine_f32(dinv, r, z),
            None => self.vcycle(0, r, z),
        }
    }

    /// The error the V-cycle reduces least: `iterations` steps of the
    /// stationary iteration e <- (I - B A) e from a fixed start, each
    /// normalized in the A norm. Where PCG needs more iterations than the
    /// bulk of the lattice explains, this says where the cycle is weak.
    pub fn slowest_error(&self, iterations: usize) -> SlowError {
        let n = self.ndof(0);
        let free = &self.hier.fine.free;
        let mut e: Vec<f64> = pseudo_random(n, 7)
            .into_iter()
            .zip(free)
            .map(|(v, &f)| if f { v } else { 0.0 })
            .collect();
        let (mut ae, mut z) = (vec![0.0; n], vec![0.0; n]);
        let mut factor = 0.0;
        for it in 0..=iterations {
            self.apply(0, &e, &mut ae);
            let norm = dot(&e, &ae).sqrt();
            if norm == 0.0 || !norm.is_finite() {
                break;
            }
            if it > 0 {
                // The previous e had A norm 1.
                factor = norm;
            }
            e.iter_mut().chain(ae.iter_mut()).for_each(|v| *v /= norm);
            if it == iterations {
                break;
            }
            self.precondition(&ae, &mut z);
            axpy(-1.0, &z, &mut e);
        }
        let node_energy = e
            .chunks_exact(3)
            .zip(ae.chunks_exact(3))
            .map(|(e, a)| e[0] * a[0] + e[1] * a[1] + e[2] * a[2])
            .collect();
        SlowError {
            factor,
            error: e,
            node_energy,
        }
    }

    /// Solve (a K + b M) x = rhs on the full DOF vectors (zero at fixed
    /// DOFs) by PCG, x holding the initial guess on entry.
    pub fn solve(&self, rhs: &[f64], x: &mut [f64]) -> Result<SolveStats> {
        let t0 = Instant::now();
        let Some((mut r, bnorm)) = self.start(rhs, x)? else {
            return Ok(SolveStats {
                seconds: t0.elapsed().as_secs_f64(),
                ..Default::default()
            });
        };
        let mut stats = self.pcg(x, &mut r, bnorm)?;
        stats.seconds = t0.elapsed().as_secs_f64();
        Ok(stats)
    }

    /// Mask rhs and x to the free DOFs and check them; the residual
    /// rhs - A x and ||rhs||, or None (x zeroed) when rhs is zero.
    pub(crate) fn start(&self, rhs: &[f64], x: &mut [f64]) -> Result<Option<(Vec<f64>, f64)>> {
        let n = self.ndof(0);
        assert_eq!(rhs.len(), n);
        assert_eq!(x.len(), n);
        let free = &self.hier.fine.free;
        let rhs: Vec<f64> = rhs
            .iter()
            .zip(free)
            .map(|(v, &f)| if f { *v } else { 0.0 })
            .collect();
        x.iter_mut().zip(free).for_each(|(v, &f)| {
            if !f {
                *v = 0.0
            }
        });
        if let Some(i) = rhs.iter().chain(x.iter()).position(|v| !v.is_finite()) {
            bail!("multigrid solve: right-hand side or initial guess is not finite at entry {i}");
        }
        let bnorm = dot(&rhs, &rhs).sqrt();
        if bnorm == 0.0 {
            x.iter_mut().for_each(|v| *v = 0.0);
            return Ok(None);
        }
        let mut ap = vec![0.0; n];
        self.apply(0, x, &mut ap);
        let r: Vec<f64> = rhs.iter().zip(&ap).map(|(b, a)| b - a).collect();
        Ok(Some((r, bnorm)))
    }

    /// PCG from x with residual r = b - A x until ||r|| <= tol ||b||
    /// (`bnorm`); r holds the final (recursive) residual on return.
    pub(crate) fn pcg(&self, x: &mut [f64], r: &mut [f64], bnorm: f64) -> Result<SolveStats> {
        let n = self.ndof(0);
        let free = &self.hier.fine.free;
        let mut ap = vec![0.0; n];
        let mut res = dot(r, r).sqrt() / bnorm;
        let mut z = vec![0.0; n];
        let mut it = 0;
        if res > self.tol {
            self.precondition(r, &mut z);
            let mut p = z.clone();
            let mut rz = dot(r, &z);
            while it < self.max_iter {
                it += 1;
                self.apply(0, &p, &mut ap);
                let pap = dot(&p, &ap);
                if pap.is_nan() || pap <= 0.0 {
                    return Err(Failure::new(format!(
                        "multigrid PCG broke down at iteration {it} (p^T A p = {pap:e}): the system matrix is not positive definite; check the fixed nodes, or use "
                    ))
                    .setting(Setting::DirectSolver)
                    .into());
                }
                let alpha = rz / pap;
                axpy(alpha, &p, x);
                axpy(-alpha, &ap, r);
                res = dot(r, r).sqrt() / bnorm;
                if res <= self.tol {
                    break;
                }
                self.precondition(r, &mut z);
                let rz_new = dot(r, &z);
                let beta = rz_new / rz;
                rz = rz_new;
                p.par_iter_mut()
                    .zip(z.par_iter())
                    .for_each(|(p, z)| *p = z + beta * *p);
            }
        }
        if res.is_nan() || res > self.tol {
            return Err(Failure::new("multigrid PCG did not reach ")
                .setting(Setting::Tol)
                .text(format!(" {:.1e} within ", self.tol))
                .setting(Setting::MaxIter)
                .text(format!(
                    " {} iterations (relative residual {res:.3e}): raise ",
                    self.max_iter
                ))
                .setting(Setting::MaxIter)
                .text(", or use ")
                .setting(Setting::DirectSolver)
                .text(format!(
                    " if the system is small enough to factor ({} free DOFs)",
                    free.iter().filter(|&&f| f).count()
                ))
                .into());
        }
        Ok(SolveStats {
            iterations: it,
            relative_residual: res,
            ..Default::default()
        })
    }
}

/// Nodes per task of the smoother's node-block loops.
const NODE_CHUNK: usize = 1024;

/// Chebyshev polynomial in D^-1 A on [lower, 1.1] x lambda_max, in the
/// scalars of its D^-1 (f64, or f32 on the eigensolver's fine level).
struct Chebyshev<'a, S> {
    dinv: &'a [[S; 9]],
    lambda_max: f64,
    /// Lower end as a fraction of lambda_max.
    lower: f64,
    degree: usize,
}

impl<S: Real> Chebyshev<'_, S> {
    /// Smooth A x = b, `apply` giving y = A x. With `zero_start` x is
    /// taken as zero. With `want_residual` r holds b - A x on return.
    fn run(
        &self,
        apply: impl Fn(&[S], &mut [S]),
        b: &[S],
        x: &mut [S],
        r: &mut [S],
        zero_start: bool,
        want_residual: bool,
    ) {
        let n = b.len();
        let upper = 1.1 * self.lambda_max;
        let lower = self.lower * self.lambda_max;
        let theta = 0.5 * (upper + lower);
        let delta = 0.5 * (upper - lower);
        let sigma = theta / delta;
        let mut rho = 1.0 / sigma;
        let zero = S::ZERO;
        let mut ad = vec![zero; n];
        if zero_start {
            r.copy_from_slice(b);
        } else {
            apply(x, &mut ad);
            r.par_iter_mut()
                .zip(b.par_iter().zip(ad.par_iter()))
                .for_each(|(r, (b, a))| *r = *b - *a);
        }
        // The first step; x += d as x = 0 + d when starting from zero.
        let theta_s = S::from_f64(theta);
        let mut d = vec![zero; n];
        d.par_chunks_mut(3 * NODE_CHUNK)
            .zip(x.par_chunks_mut(3 * NODE_CHUNK))
            .zip(
                r.par_chunks(3 * NODE_CHUNK)
                    .zip(self.dinv.par_chunks(NODE_CHUNK)),
            )
            .for_each(|((d, x), (r, dinv))| {
                for (k, di) in dinv.iter().enumerate() {
                    let z = block_mul(di, &r[3 * k..3 * k + 3]);
                    for c in 0..3 {
                        let i = 3 * k + c;
                        d[i] = z[c] / theta_s;
                        x[i] = if zero_start { zero } else { x[i] } + d[i];
                    }
                }
            });
        let degree = self.degree.max(1);
        for i in 1..=degree {
            if i == degree && !want_residual {
                break;
            }
            apply(&d, &mut ad);
            if i == degree {
                r.par_chunks_mut(CHUNK)
                    .zip(ad.par_chunks(CHUNK))
                    .for_each(|(r, a)| r.iter_mut().zip(a).for_each(|(r, a)| *r -= *a));
                break;
            }
            let rho_new = 1.0 / (2.0 * sigma - rho);
            let (c1, c2) = (
                S::from_f64(rho_new * rho),
                S::from_f64(2.0 * rho_new / delta),
            );
            // r -= A d, the next direction, and x += it, in one pass.
            d.par_chunks_mut(3 * NODE_CHUNK)
                .zip(x.par_chunks_mut(3 * NODE_CHUNK))
                .zip(
                    r.par_chunks_mut(3 * NODE_CHUNK)
                        .zip(ad.par_chunks(3 * NODE_CHUNK)),
                )
                .zip(self.dinv.par_chunks(NODE_CHUNK))
                .for_each(|(((d, x), (r, ad)), dinv)| {
                    for i in 0..r.len() {
                        r[i] -= ad[i];
                    }
                    for (k, di) in dinv.iter().enumerate() {
                        let z = block_mul(di, &r[3 * k..3 * k + 3]);
                        for c in 0..3 {
                            let i = 3 * k + c;
                            d[i] = c1 * d[i] + c2 * z[c];
                            x[i] += d[i];
                        }
                    }
                });
            rho = rho_new;
        }
    }
}

/// A 3x3 row-major block times a 3-vector.
fn block_mul<S: Real>(b: &[S; 9], x: &[S]) -> [S; 3] {
    [
        b[0] * x[0] + b[1] * x[1] + b[2] * x[2],
        b[3] * x[0] + b[4] * x[1] + b[5] * x[2],
        b[6] * x[0] + b[7] * x[1] + b[8] * x[2],
    ]
}

/// The inverse of a node's diagonal block on its active DOFs (positive
/// diagonal), zero in the rows and columns of the others. A block that is
/// not invertible there (it never is in a definite system) falls back to
/// the inverse of its diagonal.
fn block_inverse(b: &[f64; 9]) -> [f64; 9] {
    let active = [b[0] > 0.0, b[4] > 0.0, b[8] > 0.0];
    let m = nalgebra::Matrix3::from_fn(|r, c| {
        if active[r] && active[c] {
            b[3 * r + c]
        } else if r == c {
            1.0
        } else {
            0.0
        }
    });
    let mut out = [0.0; 9];
    match m.try_inverse() {
        Some(inv) => {
            for r in 0..3 {
                for c in 0..3 {
                    if active[r] && active[c] {
                        out[3 * r + c] = inv[(r, c)];
                    }
                }
            }
        }
        None => {
            for r in 0..3 {
                if active[r] {
                    out[4 * r] = 1.0 / b[4 * r];
                }
            }
        }
    }
    out
}

#[cfg(test)]
mod tests;
