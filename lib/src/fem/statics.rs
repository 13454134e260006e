//! Static equilibrium K u = f on the free DOFs (the paper's Fig. 4: the
//! muscle under a load on its top nodes), with reactions at the fixed nodes
//! and the von Mises stress per element.

use std::time::Instant;

use anyhow::{bail, Result};

use super::element::von_mises_per_element;
use super::free::FreeSystem;
use super::solver::{check_attached, explain_singular, FactorTimings};
use crate::model::FemSystem;

/// An applied load.
#[derive(Debug, Clone, PartialEq)]
pub enum Load {
    /// Total force (N, x y z) spread evenly over the system's loaded nodes.
    Total([f64; 3]),
    /// Force per node (N), node index and vector; repeated nodes add up.
    PerNode(Vec<(u32, [f64; 3])>),
}

/// The full DOF load vector (N) of a load.
pub fn load_vector(system: &FemSystem, load: &Load) -> Result<Vec<f64>> {
    let n = system.nodes.len();
    let mut f = vec![0.0; 3 * n];
    match load {
        Load::Total(total) => {
            if !total.iter().all(|v| v.is_finite()) {
                bail!("force must be finite, found {total:?}");
            }
            if system.loaded_nodes.is_empty() {
                bail!(
                    "the system has no loaded nodes to spread the force over: select them in vx-pyramid (--loaded) or give per-node loads"
                );
            }
            let shares = crate::model::load_shares(system.loaded_nodes.len(), &system.load_weights);
            for (&node, &share) in system.loaded_nodes.iter().zip(&shares) {
                let node = node as usize;
                if node >= n {
                    bail!("loaded node {node} out of range ({n} nodes)");
                }
                for c in 0..3 {
                    f[3 * node + c] += total[c] * share;
                }
            }
        }
        Load::PerNode(list) => {
            for &(node, force) in list {
                let node = node as usize;
                if node >= n {
                    bail!("per-node load on node {node}, but the system has {n} nodes");
                }
                if !force.iter().all(|v| v.is_finite()) {
                    bail!("per-node load on node {node} must be finite, found {force:?}");
                }
                for c in 0..3 {
                    f[3 * node + c] += force[c];
                }
            }
        }
    }
    Ok(f)
}

/// Result of a static solve.
#[derive(Debug, Clone)]
pub struct StaticSolution {
    /// Displacement per DOF (3*node + component), m; zero at fixed DOFs.
    pub displacement: Vec<f64>,
    /// Reaction force per fixed node (same order as `system.fixed_nodes`), N.
    pub reactions: Vec<[f64; 3]>,
    /// von Mises stress at each element centre, Pa.
    pub von_mises: Vec<f64>,
    /// Sum of the applied loads, N.
    pub applied: [f64; 3],
    /// Strain energy u^T K u / 2, J.
    pub strain_energy: f64,
    pub timings: StaticTimings,
}

impl StaticSolution {
    /// Displacement per node as rows (x, y, z).
    pub fn node_displacements(&self) -> Vec<[f64; 3]> {
        self.displacement
            .chunks_exact(3)
            .map(|c| [c[0], c[1], c[2]])
            .collect()
    }
}

/// Where the static solve spent its time, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct StaticTimings {
    pub reduce: f64,
    pub factor: FactorTimings,
    pub solve: f64,
}

/// Solve K u = f for one load (factorizes the free stiffness).
pub fn solve(system: &FemSystem, load: &Load) -> Result<StaticSolution> {
    let f = load_vector(system, load)?;
    solve_load_vector(system, &f)
}

/// Solve K u = f for a full DOF load vector (loads at fixed DOFs go straight
/// into the reactions).
pub fn solve_load_vector(system: &FemSystem, f: &[f64]) -> Result<StaticSolution> {
    if f.len() != system.ndof() {
        bail!(
            "load vector has {} entries, expected {} (3 per node)",
            f.len(),
            system.ndof()
        );
    }
    check_attached(system)?;
    let t0 = Instant::now();
    let free = FreeSystem::new(system, None, None)?;
    let t1 = Instant::now();
    let chol = free
        .factor(free.k_csr()?)
        .map_err(|e| explain_singular(e, &free))?;
    let t2 = Instant::now();
    let mut u_free = free.restrict_dofs(f);
    chol.solve_in_place(&mut u_free);
    let displacement = free.expand_dofs(&u_free);
    let t3 = Instant::now();
    // Residual force K u - f is the reaction at the fixed DOFs.
    let ku: Vec<f64> = system
        .stiffness
        .outer_iterator()
        .map(|row| row.iter().map(|(j, v)| v * displacement[j]).sum())
        .collect();
    let reactions = system
        .fixed_nodes
        .iter()
        .map(|&n| {
            let b = 3 * n as usize;
            [ku[b] - f[b], ku[b + 1] - f[b + 1], ku[b + 2] - f[b + 2]]
        })
        .collect();
    let mut applied = [0.0; 3];
    for (d, v) in f.iter().enumerate() {
        applied[d % 3] += v;
    }
    let strain_energy = 0.5
        * ku.iter()
            .zip(&displacement)
            .map(|(a, b)| a * b)
            .sum::<f64>();
    let von_mises = von_mises_per_element(system, &displacement);
    Ok(StaticSolution {
        displacement,
        reactions,
        von_mises,
        applied,
        strain_energy,
        timings: StaticTimings {
            reduce: (t1 - t0).as_secs_f64(),
            factor: chol.timings(),
            solve: (t3 - t2).as_secs_f64(),
        },
    })
}
