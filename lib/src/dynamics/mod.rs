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
pub mod timestep;

use anyhow::{bail, Result};
use rayon::prelude::*;
use sprs::CsMat;

pub use crate::fem::free::{FreeSystem, Stiffness};
use crate::model::{Energy, Frame};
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

/// y = A x for a CSR matrix, rows in parallel. Kept beside sprs: its
/// `mul_acc_mat_vec_csr` runs on one thread and gives the same bits.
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
                    "load {}: dataset loaded_nodes of the system is empty; select loaded nodes with vx-pyramid --loaded, or give nodes = [...] in a scenario",
                    li + 1
                );
            }
            let mut shape = vec![0.0; sys.n()];
            // The system's own loaded surface carries a uniform traction;
            // a scenario's node list, equal shares.
            let shares = match load.nodes {
                None => crate::model::load_shares(nodes.len(), &sys.load_weights),
                Some(_) => crate::model::load_shares(nodes.len(), &[]),
            };
            for (&node, &share) in nodes.iter().zip(&shares) {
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
            // A load on fixed DOFs does nothing: refuse it when nothing of
            // it acts, say so when part of it is lost.
            let is_held =
                |n: u32| (0..3).all(|c| sys.free_of_dof[3 * n as usize + c] == usize::MAX);
            let held = nodes.iter().filter(|&&n| is_held(n)).count();
            let held_share: f64 = nodes
                .iter()
                .zip(&shares)
                .filter(|(&n, _)| is_held(n))
                .map(|(_, s)| s)
                .sum();
            if shape.iter().all(|&v| v == 0.0) && load.direction.iter().any(|&d| d != 0.0) {
                bail!(
                    "load {}: all {} of its nodes are fixed along its direction, so it would do nothing; load nodes that are free (vx-pyramid --loaded, or nodes = [...] in the scenario)",
                    li + 1,
                    nodes.len()
                );
            }
            if held > 0 {
                log::warn!(
                    "load {}: {held} of its {} nodes are fixed; their share of the force ({:.1} %) does not act",
                    li + 1,
                    nodes.len(),
                    100.0 * held_share
                );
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

impl std::fmt::Display for RunStats {
    /// One log line: counts, and where the time went.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "{} steps, {} frames: setup {:.3} s, steps {:.3} s ({:.3e} s/step), frames {:.3} s ({:.3e} s/frame)",
            self.steps,
            self.frames,
            self.setup_seconds,
            self.step_seconds,
            self.step_seconds / self.steps.max(1) as f64,
            self.frame_seconds,
            self.frame_seconds / self.frames.max(1) as f64,
        )?;
        if let Some(d) = self.stable_dt {
            write!(f, ", stable dt {d:.3e} s")?;
        }
        Ok(())
    }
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

/// The static response to the loads at t = 0 as one frame at rest: full
/// node displacements, their stress, and the strain energy (equal to the
/// work of a quasi-static load).
pub fn static_frame(
    sys: &FreeSystem,
    loads: &LoadSet,
    factorizer: &dyn Factorizer,
    out: &direct::Output,
) -> Result<Frame> {
    let u = static_solve(sys, loads, 0.0, factorizer)?;
    let mut scratch = vec![0.0; sys.n()];
    let strain = sys.strain(&u, &mut scratch);
    let displacement = sys.expand(&u);
    Ok(Frame {
        time: 0.0,
        stress: (out.stress)(&displacement),
        velocity: out
            .with_velocity
            .then(|| vec![[0.0; 3]; displacement.len()]),
        displacement,
        energy: Energy {
            strain,
            external_work: strain,
            ..Default::default()
        },
    })
}

#[cfg(test)]
pub(crate) mod testing {
    //! Small systems with known answers.
    use super::FreeSystem;
    use crate::model::{FemSystem, Material};

    /// All modes of a small free system by a dense symmetric eigensolve.
    pub fn all_modes(fs: &FreeSystem) -> crate::model::Modes {
        let n = fs.n();
        let mut d = nalgebra::DMatrix::<f64>::zeros(n, n);
        for (v, (i, j)) in fs.k_csr().unwrap().iter() {
            d[(i, j)] = v / (fs.m[i] * fs.m[j]).sqrt();
        }
        let eig = d.symmetric_eigen();
        let mut order: Vec<usize> = (0..n).collect();
        order.sort_by(|&a, &b| eig.eigenvalues[a].total_cmp(&eig.eigenvalues[b]));
        let ndof = 3 * fs.n_nodes;
        let mut vectors = ndarray::Array2::zeros((n, ndof));
        for (r, &c) in order.iter().enumerate() {
            for f in 0..n {
                vectors[[r, fs.free[f]]] = eig.eigenvectors[(f, c)] / fs.m[f].sqrt();
            }
        }
        crate::model::Modes {
            level: 1,
            eigenvalues: order.iter().map(|&c| eig.eigenvalues[c]).collect(),
            vectors,
            residuals: vec![0.0; n],
            sigma: 0.0,
            region_nodes: None,
            iterations: 0,
            operations: 0,
            method: "dense".into(),
        }
    }

    /// A scenario of `dt` steps over `duration`, a frame every `every`
    /// steps, with an optional constant force on the loaded nodes.
    pub fn scenario(
        dt: f64,
        duration: f64,
        every: usize,
        force: Option<[f64; 3]>,
    ) -> super::scenario::Scenario {
        super::scenario::Scenario::default()
            .with_overrides(&super::scenario::Overrides {
                dt: Some(super::scenario::StepSpec::Seconds(dt)),
                duration: Some(duration),
                frame_every: Some(every),
                force,
                ..Default::default()
            })
            .unwrap()
    }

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
            element: Default::default(),
            fixed_nodes: vec![0],
            fixed_dofs: vec![0, 1, 2],
            loaded_nodes: vec![n as u32 - 1],
            load_weights: Vec::new(),
            world_from_grid: crate::geom::affine::IDENTITY,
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
