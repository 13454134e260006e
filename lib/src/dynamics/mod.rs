//! Dynamics of the voxel-brick FEM system `M x'' + C x' + K x = f(t)`
//! (the paper's section 5): direct time integration ([`direct`]), modal
//! superposition ([`modal`]), Stern's muscle force ([`muscle`]) and the
//! scenario that describes a run ([`scenario`]).
//!
//! Everything works on the free DOFs: fixed DOFs are eliminated once
//! ([`FreeSystem`]) and re-inserted as zeros when a frame is written.
//! Frames are streamed to a [`FrameSink`] (a `Vec<Frame>` in memory, or the
//! trajectory writer), so a long run never holds more than one frame.

pub mod direct;
pub mod modal;
pub mod muscle;
pub mod scenario;
pub mod solvers;

use anyhow::{bail, Result};
use rayon::prelude::*;
use sprs::CsMat;

use std::sync::Arc;

use crate::mg::ElementOperator;
use crate::model::{FemSystem, Frame};
use scenario::{Law, Scenario};

// ---------------------------------------------------------------------------
// Linear solvers

/// A prepared solver for one matrix `A = k K + m M` of the free DOFs.
pub trait Factorized: Send + Sync {
    /// x = A^-1 b. On entry x holds a starting guess: iterative solvers
    /// start from it, direct ones ignore it.
    fn solve(&self, b: &[f64], x: &mut [f64]) -> Result<()>;
}

/// Prepares solvers for `k K + m M` on a system's free DOFs (the sparse
/// Cholesky and the multigrid of [`solvers`]; [`DenseCholesky`] for small
/// systems and tests).
pub trait Factorizer {
    fn factor(&self, sys: &FreeSystem, k: f64, m: f64) -> Result<Box<dyn Factorized + '_>>;
}

/// x = A^-1 b from a zero guess.
pub fn solve_fresh(fac: &dyn Factorized, b: &[f64]) -> Result<Vec<f64>> {
    let mut x = vec![0.0; b.len()];
    fac.solve(b, &mut x)?;
    Ok(x)
}

/// Dense Cholesky (nalgebra): small systems only.
#[derive(Debug, Clone, Copy, Default)]
pub struct DenseCholesky;

struct DenseFactor(nalgebra::Cholesky<f64, nalgebra::Dyn>);

impl Factorized for DenseFactor {
    fn solve(&self, b: &[f64], x: &mut [f64]) -> Result<()> {
        let mut v = nalgebra::DVector::from_column_slice(b);
        self.0.solve_mut(&mut v);
        x.copy_from_slice(v.as_slice());
        Ok(())
    }
}

impl Factorizer for DenseCholesky {
    fn factor(&self, sys: &FreeSystem, k: f64, m: f64) -> Result<Box<dyn Factorized + '_>> {
        let a = sys.k_scaled_plus_mass(k, m)?;
        let n = a.rows();
        if n > 6000 {
            bail!("dense Cholesky refused for {n} unknowns (use the sparse solver)");
        }
        let mut d = nalgebra::DMatrix::<f64>::zeros(n, n);
        for (v, (i, j)) in a.iter() {
            d[(i, j)] += *v;
        }
        match nalgebra::Cholesky::new(d) {
            Some(c) => Ok(Box::new(DenseFactor(c))),
            None => bail!("matrix is not positive definite (singular system: is the body fixed?)"),
        }
    }
}

// ---------------------------------------------------------------------------
// The reduced system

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
}

impl FreeSystem {
    /// Eliminate the fixed DOFs of `sys`; `alpha`/`beta` override the file's
    /// damping when given.
    pub fn new(sys: &FemSystem, alpha: Option<f64>, beta: Option<f64>) -> Result<Self> {
        let ndof = sys.ndof();
        if sys.stiffness.rows() != ndof || sys.stiffness.cols() != ndof {
            bail!(
                "system: K is {}x{}, expected {ndof}x{ndof} (3 x {} nodes)",
                sys.stiffness.rows(),
                sys.stiffness.cols(),
                sys.nodes.len()
            );
        }
        let mut fs = Self::without_stiffness(sys, alpha, beta)?;
        fs.k = Stiffness::Csr(sub_matrix(&sys.stiffness, &fs.free, &fs.free_of_dof));
        Ok(fs)
    }

    /// The free system with a matrix-free stiffness (`op` built from `sys`).
    pub fn matrix_free(
        sys: &FemSystem,
        op: Arc<ElementOperator>,
        alpha: Option<f64>,
        beta: Option<f64>,
    ) -> Result<Self> {
        let mut fs = Self::without_stiffness(sys, alpha, beta)?;
        if op.ndof() != sys.ndof() || fs.free.iter().any(|&d| !op.free[d]) {
            bail!("system: the matrix-free operator does not match the system's DOFs");
        }
        fs.k = Stiffness::MatrixFree(op);
        Ok(fs)
    }

    fn without_stiffness(sys: &FemSystem, alpha: Option<f64>, beta: Option<f64>) -> Result<Self> {
        let ndof = sys.ndof();
        if sys.mass.len() != ndof {
            bail!(
                "system: M has {} entries, expected {ndof} (3 x {} nodes)",
                sys.mass.len(),
                sys.nodes.len()
            );
        }
        let mut fixed = vec![false; ndof];
        for &d in &sys.fixed_dofs {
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
        })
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

    /// The assembled free stiffness (direct solvers need it).
    pub fn k_csr(&self) -> Result<&CsMat<f64>> {
        match &self.k {
            Stiffness::Csr(k) => Ok(k),
            Stiffness::MatrixFree(_) => bail!(
                "this run holds K matrix-free (--solver mg): a direct solver or the central scheme's bound needs the assembled K; use --solver direct"
            ),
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

/// y = A x for a CSR matrix, rows in parallel.
pub fn csr_mul_into(a: &CsMat<f64>, x: &[f64], y: &mut [f64]) {
    let ip = a.indptr();
    let ip = ip.raw_storage();
    let base = ip.first().copied().unwrap_or(0);
    let idx = a.indices();
    let val = a.data();
    y.par_chunks_mut(4096).enumerate().for_each(|(c, chunk)| {
        for (k, yi) in chunk.iter_mut().enumerate() {
            let r = c * 4096 + k;
            let (s, e) = (ip[r] - base, ip[r + 1] - base);
            let mut acc = 0.0;
            for p in s..e {
                acc += val[p] * x[idx[p]];
            }
            *yi = acc;
        }
    });
}

pub fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

// ---------------------------------------------------------------------------
// Loads

/// The scenario's loads resolved on a system: `f(t) = sum_l g_l(t) F_l`
/// with a spatial pattern `F_l` (free DOFs, per unit magnitude) and a law
/// `g_l`. Gravity is one more load with pattern `M g` and a unit step.
#[derive(Debug, Clone)]
pub struct LoadSet {
    pub shapes: Vec<Vec<f64>>,
    pub laws: Vec<Law>,
}

impl LoadSet {
    pub fn new(sys: &FreeSystem, sc: &Scenario) -> Result<Self> {
        let mut shapes = Vec::new();
        let mut laws = Vec::new();
        for (li, load) in sc.loads.iter().enumerate() {
            let nodes: &[u32] = load.nodes.as_deref().unwrap_or(&sys.loaded_nodes);
            if nodes.is_empty() {
                bail!(
                    "load {}: the system has no loaded nodes (give nodes = [...] in the scenario)",
                    li + 1
                );
            }
            let mut shape = vec![0.0; sys.n()];
            let share = 1.0 / nodes.len() as f64;
            for &node in nodes {
                if node as usize >= sys.n_nodes {
                    bail!(
                        "load {}: node {node} does not exist (the system has {} nodes)",
                        li + 1,
                        sys.n_nodes
                    );
                }
                for c in 0..3 {
                    let f = sys.free_of_dof[3 * node as usize + c];
                    if f != usize::MAX {
                        shape[f] += share * load.direction[c];
                    }
                }
            }
            shapes.push(shape);
            laws.push(load.law.clone());
        }
        if sc.gravity.iter().any(|&g| g != 0.0) {
            let shape: Vec<f64> = sys
                .free
                .iter()
                .zip(&sys.m)
                .map(|(&d, &m)| m * sc.gravity[d % 3])
                .collect();
            shapes.push(shape);
            laws.push(Law::Step {
                magnitude: 1.0,
                start: f64::NEG_INFINITY,
            });
        }
        Ok(LoadSet { shapes, laws })
    }

    /// Magnitudes g_l(t).
    pub fn magnitudes(&self, t: f64) -> Vec<f64> {
        self.laws.iter().map(|l| l.eval(t)).collect()
    }

    /// f(t) into `out`.
    pub fn force_into(&self, t: f64, out: &mut [f64]) {
        out.iter_mut().for_each(|x| *x = 0.0);
        for (shape, law) in self.shapes.iter().zip(&self.laws) {
            let g = law.eval(t);
            if g != 0.0 {
                out.iter_mut().zip(shape).for_each(|(o, s)| *o += g * s);
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Output

/// Where frames go.
pub trait FrameSink {
    fn push(&mut self, frame: Frame) -> Result<()>;
}

impl FrameSink for Vec<Frame> {
    fn push(&mut self, frame: Frame) -> Result<()> {
        Vec::push(self, frame);
        Ok(())
    }
}

/// Per-element stress of a displacement field (per node), for colouring.
pub type StressFn<'a> = &'a (dyn Fn(&[[f64; 3]]) -> Vec<f64> + Sync);

/// A stress function giving no stress (zero elements).
pub fn no_stress(_: &[[f64; 3]]) -> Vec<f64> {
    Vec::new()
}

/// What every method reports besides the frames.
#[derive(Debug, Clone, Default)]
pub struct RunStats {
    pub steps: usize,
    pub frames: usize,
    /// Seconds in setup (factorization, projections).
    pub setup_seconds: f64,
    /// Seconds in the time loop (excluding frame output).
    pub step_seconds: f64,
    /// Seconds producing frames (expansion, stress).
    pub frame_seconds: f64,
    /// Stable time step of the explicit scheme, s (central only).
    pub stable_dt: Option<f64>,
}

/// The initial state on the free DOFs (uniform displacement/velocity plus
/// an optional static pre-deformation).
pub fn initial_state(
    sys: &FreeSystem,
    sc: &Scenario,
    factorizer: &dyn Factorizer,
) -> Result<(Vec<f64>, Vec<f64>)> {
    let mut u: Vec<f64> = sys
        .free
        .iter()
        .map(|&d| sc.initial.displacement[d % 3])
        .collect();
    let v: Vec<f64> = sys
        .free
        .iter()
        .map(|&d| sc.initial.velocity[d % 3])
        .collect();
    if let Some(f) = sc.initial.static_force {
        let pluck = Scenario {
            loads: vec![scenario::Load::step_total(f)],
            gravity: [0.0; 3],
            ..Scenario::default()
        };
        let ls = LoadSet::new(sys, &pluck)?;
        let mut x = vec![0.0; sys.n()];
        ls.force_into(0.0, &mut x);
        let x = solve_fresh(factorizer.factor(sys, 1.0, 0.0)?.as_ref(), &x)?;
        u.iter_mut().zip(&x).for_each(|(a, b)| *a += b);
    }
    Ok((u, v))
}

/// Static solve K u = f(t) on the free DOFs, the loads evaluated at `t`.
pub fn static_solve(
    sys: &FreeSystem,
    loads: &LoadSet,
    t: f64,
    factorizer: &dyn Factorizer,
) -> Result<Vec<f64>> {
    let mut f = vec![0.0; sys.n()];
    loads.force_into(t, &mut f);
    solve_fresh(factorizer.factor(sys, 1.0, 0.0)?.as_ref(), &f)
}

#[cfg(test)]
pub(crate) mod testing {
    //! Small systems with known answers.
    use super::*;
    use crate::model::Material;

    /// A chain of `n` masses along x (3 DOFs per node, spring in every
    /// component) fixed at node 0, loaded at the last node: a 1-D bar.
    pub fn chain(n: usize, k: f64, m: f64, alpha: f64, beta: f64) -> FemSystem {
        let ndof = 3 * n;
        let mut tri = sprs::TriMat::new((ndof, ndof));
        for e in 0..n - 1 {
            for c in 0..3 {
                let (a, b) = (3 * e + c, 3 * (e + 1) + c);
                // Distinct stiffness per component so the modes are distinct.
                let kc = k * (1.0 + 0.5 * c as f64);
                tri.add_triplet(a, a, kc);
                tri.add_triplet(b, b, kc);
                tri.add_triplet(a, b, -kc);
                tri.add_triplet(b, a, -kc);
            }
        }
        FemSystem {
            level: 1,
            voxel_size: [1.0; 3],
            nodes: (0..n).map(|i| [i as f64, 0.0, 0.0]).collect(),
            elements: Vec::new(),
            element_material: Vec::new(),
            materials: vec![Material {
                name: "test".into(),
                label: 1,
                youngs_modulus: 1.0,
                poisson_ratio: 0.0,
                density: 1.0,
            }],
            stiffness: tri.to_csr(),
            mass: vec![m; ndof],
            alpha,
            beta,
            fixed_nodes: vec![0],
            fixed_dofs: vec![0, 1, 2],
            loaded_nodes: vec![n as u32 - 1],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::testing::chain;
    use super::*;

    #[test]
    fn static_solve_of_a_chain_matches_springs_in_series() {
        let sys = chain(5, 100.0, 1.0, 0.0, 0.0);
        let fs = FreeSystem::new(&sys, None, None).unwrap();
        assert_eq!(fs.n(), 12);
        let sc = Scenario::default()
            .with_overrides(&scenario::Overrides {
                force: Some([10.0, 0.0, 0.0]),
                ..Default::default()
            })
            .unwrap();
        let loads = LoadSet::new(&fs, &sc).unwrap();
        let u = fs.expand(&static_solve(&fs, &loads, 0.0, &DenseCholesky).unwrap());
        // Four springs of 100 N/m in series: tip moves 10 * 4 / 100.
        assert!((u[4][0] - 0.4).abs() < 1e-12);
        assert!((u[2][0] - 0.2).abs() < 1e-12);
        assert_eq!(u[0], [0.0; 3]);
        assert!(u[4][1].abs() < 1e-15);
    }
}
