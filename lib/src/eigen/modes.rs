//! Vibration modes of an assembled FEM system: the `k` eigenpairs of
//! K phi = lambda M phi nearest a shift sigma, with the fixed DOFs removed.
//!
//! With a `region`, only the sub-mesh of elements whose 8 nodes all lie in
//! the region is animated: region nodes shared with elements outside it (the
//! region boundary) are held fixed, as in the paper's local deformation where
//! part of a fine mesh is animated by modal analysis.

use std::time::Instant;

use anyhow::{bail, Result};
use ndarray::Array2;

use super::arpack::{shift_invert, ShiftInvertParams};
use crate::advice::{Failure, Setting};
use crate::fem::free::FreeSystem;
use crate::fem::solver::{floating_dofs, FactorTimings, NotPositiveDefinite};
use crate::model::{FemSystem, Modes};

/// Where the modes live.
#[derive(Debug, Clone, PartialEq)]
pub enum Region {
    /// Axis-aligned box (min, max corners), metres; a node is inside when
    /// min <= x <= max on every axis.
    Box { min: [f64; 3], max: [f64; 3] },
    /// An explicit node set.
    Nodes(Vec<u32>),
}

/// Fraction of ||K|| ||phi|| below which a residual is measured against
/// ||K|| ||phi|| (see docs/dynamics.md, "Modes").
const RIGID_SCALE: f64 = 1e-8;

/// Settings of a modal analysis.
#[derive(Debug, Clone, PartialEq)]
pub struct ModeSettings {
    pub k: usize,
    /// Shift; `None` picks 0 for a constrained body and a small negative
    /// value for one with floating pieces (see [`default_sigma`]).
    pub sigma: Option<f64>,
    pub tol: f64,
    pub max_iter: usize,
    pub ncv: Option<usize>,
    pub region: Option<Region>,
}

impl Default for ModeSettings {
    fn default() -> Self {
        ModeSettings {
            k: 20,
            sigma: None,
            tol: 1e-12,
            max_iter: 1000,
            ncv: None,
            region: None,
        }
    }
}

/// Where the modal analysis spent its time, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct ModeTimings {
    pub reduce: f64,
    pub factor: FactorTimings,
    pub nnz_l: usize,
    pub arpack: f64,
    /// Time inside the shifted solves (part of `arpack`).
    pub solves: f64,
    pub residuals: f64,
    pub n_free: usize,
}

/// For a body with floating pieces: -1e-6 times the largest K_ii / M_ii (a
/// bound of the order of the top of the spectrum), well below the first
/// elastic eigenvalue yet far from rounding level.
pub fn default_sigma(k_diag: &[f64], mass: &[f64]) -> f64 {
    let top = k_diag
        .iter()
        .zip(mass)
        .filter(|(_, &m)| m > 0.0)
        .fold(0.0f64, |t, (k, m)| t.max(k / m));
    -1e-6 * top
}

fn diagonal(a: &sprs::CsMat<f64>) -> Vec<f64> {
    a.outer_iterator()
        .enumerate()
        .map(|(i, row)| row.get(i).copied().unwrap_or(0.0))
        .collect()
}

/// Region nodes (sorted) and the DOFs to hold fixed for a region analysis.
fn region_constraints(system: &FemSystem, region: &Region) -> Result<(Vec<u32>, Vec<u32>)> {
    let n = system.nodes.len();
    let mut inside = vec![false; n];
    match region {
        Region::Box { min, max } => {
            // In world coordinates, as vx-pyramid's selectors are.
            for (i, p) in system.nodes.iter().enumerate() {
                let w = crate::geom::affine::apply(&system.world_from_grid, *p);
                inside[i] = (0..3).all(|c| w[c] >= min[c] && w[c] <= max[c]);
            }
        }
        Region::Nodes(list) => {
            for &i in list {
                if i as usize >= n {
                    bail!("region node {i} out of range ({n} nodes)");
                }
                inside[i as usize] = true;
            }
        }
    }
    // Sub-mesh: elements with all nodes inside; region nodes are theirs.
    let mut in_sub = vec![false; n];
    let mut touches_outside = vec![false; n];
    let mut count = 0usize;
    for el in &system.elements {
        if el.iter().all(|&a| inside[a as usize]) {
            count += 1;
            for &a in el {
                in_sub[a as usize] = true;
            }
        } else {
            for &a in el {
                touches_outside[a as usize] = true;
            }
        }
    }
    if count == 0 {
        bail!(
            Failure::new("the region contains no whole element: enlarge the ")
                .setting(Setting::Field("region"))
                .text(" box or node set")
        );
    }
    let region_nodes: Vec<u32> = (0..n as u32).filter(|&i| in_sub[i as usize]).collect();
    let mut fixed: Vec<u32> = Vec::new();
    for i in 0..n {
        // Outside the sub-mesh or on its boundary: held.
        if !in_sub[i] || touches_outside[i] {
            fixed.extend([3 * i as u32, 3 * i as u32 + 1, 3 * i as u32 + 2]);
        }
    }
    let mut fixed_all: Vec<u32> = fixed
        .into_iter()
        .chain(system.fixed_dofs.iter().copied())
        .collect();
    fixed_all.sort_unstable();
    fixed_all.dedup();
    Ok((region_nodes, fixed_all))
}

/// Compute vibration modes.
pub fn compute_modes(system: &FemSystem, settings: &ModeSettings) -> Result<(Modes, ModeTimings)> {
    if !(settings.tol.is_finite() && settings.tol >= 0.0) {
        return Err(Failure::new("")
            .setting(Setting::Tol)
            .text(format!(
                " must be a non-negative number, found {}",
                settings.tol
            ))
            .into());
    }
    crate::advice::check_max_iter(settings.max_iter)?;
    let t0 = Instant::now();
    let (region_nodes, fixed) = match &settings.region {
        Some(r) => {
            let (nodes, fixed) = region_constraints(system, r)?;
            (Some(nodes), fixed)
        }
        None => (None, system.fixed_dofs.clone()),
    };
    let mut free = FreeSystem::with_fixed(system, &fixed, None, None)?;
    let mut kf = free.take_k_csr()?;
    let n = free.n();
    if n == 0 {
        bail!(Failure::new(
            "every DOF is fixed: no modes to compute (check the fixed nodes or the "
        )
        .setting(Setting::Field("region"))
        .text(")"));
    }
    // A piece of the free problem floats when none of its rows couples to a
    // fixed DOF (outside a region everything is fixed, so only the animated
    // part counts).
    let held: Vec<bool> = free
        .free
        .iter()
        .map(|&d| {
            system
                .stiffness
                .outer_view(d)
                .is_some_and(|row| row.iter().any(|(j, _)| free.free_of_dof[j] == usize::MAX))
        })
        .collect();
    let has_floating = !floating_dofs_with_held(&kf, &held).is_empty();
    let kdiag = diagonal(&kf);
    let sigma = match settings.sigma {
        Some(s) => {
            if !s.is_finite() {
                return Err(Failure::new("")
                    .setting(Setting::Sigma)
                    .text(format!(" must be a finite number, found {s}"))
                    .into());
            }
            s
        }
        None if has_floating => default_sigma(&kdiag, &free.m),
        None => 0.0,
    };
    // Shift the free stiffness in place (no second copy beside the factor:
    // at voxel size 1 every copy of K is ~0.4 GB); the residuals add sigma M
    // back.
    if sigma != 0.0 {
        for (i, mut row) in kf.outer_iterator_mut().enumerate() {
            if let Some(v) = row.get_mut(i) {
                *v -= sigma * free.m[i];
            }
        }
    }
    let t1 = Instant::now();
    let chol = match free.factor(&kf) {
        Ok(c) => c,
        Err(e) if e.downcast_ref::<NotPositiveDefinite>().is_some() => {
            if has_floating && sigma >= 0.0 {
                return Err(Failure::new("K - sigma M is singular with ")
                    .setting(Setting::Sigma)
                    .text(format!(" {sigma}: the body (or a piece of it) is free to move, so it has zero-frequency rigid-body modes; give a small negative shift, e.g. "))
                    .setting(Setting::Sigma)
                    .text(format!(" {:.3e}", default_sigma(&kdiag, &free.m)))
                    .into());
            }
            return Err(Failure::new("K - sigma M is not positive definite with ")
                .setting(Setting::Sigma)
                .text(format!(" {sigma}: the shift lies at or above the lowest eigenvalue; use a smaller shift (0 for a constrained body, a small negative value for a free one)"))
                .into());
        }
        Err(e) => return Err(e),
    };
    let t2 = Instant::now();
    let mut solve_time = 0.0;
    let params = ShiftInvertParams {
        nev: settings.k,
        ncv: settings.ncv,
        sigma,
        tol: settings.tol,
        max_iter: settings.max_iter,
    };
    let mass = &free.m;
    let pairs = shift_invert(
        n,
        params,
        |x| {
            let t = Instant::now();
            chol.solve_in_place(x);
            solve_time += t.elapsed().as_secs_f64();
        },
        |x, y| {
            for i in 0..x.len() {
                y[i] = mass[i] * x[i];
            }
        },
    )?;
    let t3 = Instant::now();
    // Expand, M-normalize, residuals.
    let k = settings.k;
    let ndof = system.ndof();
    let mut vectors = Array2::<f64>::zeros((k, ndof));
    let lambda_ref = pairs.values.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    // ||K||_inf (bounded through the shifted K - sigma M held here): the
    // scale of a residual whose own terms vanish, as for a rigid-body mode.
    let k_norm = kf
        .outer_iterator()
        .enumerate()
        .map(|(r, row)| row.iter().map(|(_, a)| a.abs()).sum::<f64>() + sigma.abs() * mass[r])
        .fold(0.0f64, f64::max);
    let mut residuals = Vec::with_capacity(k);
    for (i, v) in pairs.vectors.iter().enumerate() {
        let mnorm = v
            .iter()
            .zip(mass)
            .map(|(a, m)| a * a * m)
            .sum::<f64>()
            .sqrt();
        let phi: Vec<f64> = v.iter().map(|a| a / mnorm).collect();
        let lambda = pairs.values[i];
        // K phi = (K - sigma M) phi + sigma M phi.
        let kphi: Vec<f64> = kf
            .outer_iterator()
            .enumerate()
            .map(|(r, row)| {
                row.iter().map(|(j, a)| a * phi[j]).sum::<f64>() + sigma * mass[r] * phi[r]
            })
            .collect();
        let mut num = 0.0;
        let mut kn = 0.0;
        let mut mn = 0.0;
        let mut pn = 0.0;
        for j in 0..n {
            let mp = mass[j] * phi[j];
            num += (kphi[j] - lambda * mp).powi(2);
            kn += kphi[j] * kphi[j];
            mn += mp * mp;
            pn += phi[j] * phi[j];
        }
        // Relative to ||K phi|| or lambda_max ||M phi||; for a mode with
        // |lambda| far below K's scale (rigid-body modes of a free body, where
        // both are round-off) relative to 1e-8 ||K|| ||phi|| instead.
        let denom = kn
            .sqrt()
            .max(lambda_ref * mn.sqrt())
            .max(RIGID_SCALE * k_norm * pn.sqrt())
            .max(f64::MIN_POSITIVE);
        residuals.push(num.sqrt() / denom);
        let mut row = vectors.row_mut(i);
        for (j, &d) in free.free.iter().enumerate() {
            row[d] = phi[j];
        }
    }
    let t4 = Instant::now();
    let modes = Modes {
        level: system.level,
        eigenvalues: pairs.values.clone(),
        vectors,
        residuals,
        sigma,
        region_nodes,
        iterations: pairs.iterations as u32,
        operations: pairs.operations as u32,
        method: "arpack-shift-invert".into(),
    };
    let timings = ModeTimings {
        reduce: (t1 - t0).as_secs_f64(),
        factor: chol.timings(),
        nnz_l: chol.nnz_l(),
        arpack: (t3 - t2).as_secs_f64(),
        solves: solve_time,
        residuals: (t4 - t3).as_secs_f64(),
        n_free: n,
    };
    Ok((modes, timings))
}

/// DOFs of the connected pieces of `k`'s graph none of whose rows is held.
fn floating_dofs_with_held(k: &sprs::CsMat<f64>, held: &[bool]) -> Vec<usize> {
    let fixed: Vec<u32> = held
        .iter()
        .enumerate()
        .filter(|(_, &h)| h)
        .map(|(i, _)| i as u32)
        .collect();
    floating_dofs(k, &fixed)
}

/// Settings of a multigrid modal analysis.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MgModeSettings {
    pub k: usize,
    /// Residual every mode must reach.
    pub tol: f64,
    pub max_iter: usize,
    /// LOBPCG block size (default: k plus a tenth of k, at least 2 extra).
    pub block: Option<usize>,
}

/// Where the multigrid modal analysis spent its time, seconds.
#[derive(Debug, Clone, Copy, Default)]
pub struct MgModeTimings {
    pub hierarchy: f64,
    pub lobpcg: f64,
    pub n_free: usize,
    pub levels: usize,
}

/// The lowest vibration modes by LOBPCG with a multigrid V-cycle as the
/// preconditioner (no factorization of the fine K; `system.stiffness` may
/// be empty, and `k_rows`, rows of the stored K, are checked against the
/// matrix-free one). The body must be held (a free body's rigid modes need
/// the direct solver's negative shift).
pub fn compute_modes_mg(
    system: &FemSystem,
    k_rows: &[(usize, Vec<(usize, f64)>)],
    settings: &MgModeSettings,
) -> Result<(Modes, MgModeTimings)> {
    crate::advice::check_unit_tol(settings.tol, "a residual")
        .map_err(|f| f.text(" for the multigrid eigen solver"))?;
    crate::advice::check_max_iter(settings.max_iter)?;
    let t0 = Instant::now();
    let hier = std::sync::Arc::new(
        crate::mg::MgHierarchy::new(
            system,
            crate::mg::MgSettings::for_materials(&system.materials),
        )
        .map_err(|e| {
            Failure::from_error(&e)
                .text(" (for a free body's rigid-body modes use ")
                .setting(Setting::DirectSolver)
                .text(")")
        })?,
    );
    crate::dynamics::solvers::check_matrix_free_k(&hier, k_rows)?;
    let t1 = Instant::now();
    let k = settings.k;
    // Convergence is set by the preconditioner more than by the gap after
    // the k-th eigenvalue (20 modes at voxel size 2: 28 iterations with 22
    // vectors, 27 with 30, 26 with 40), so the block is small.
    let block = settings.block.unwrap_or(k + (k / 10).max(2));
    let pairs = crate::mg::lobpcg::lowest_modes(
        hier.clone(),
        crate::mg::lobpcg::LobpcgSettings {
            k,
            block,
            tol: settings.tol,
            max_iter: settings.max_iter,
        },
    )?;
    let t2 = Instant::now();
    let ndof = system.ndof();
    let mut vectors = Array2::<f64>::zeros((k, ndof));
    for (i, v) in pairs.vectors.iter().enumerate() {
        vectors
            .row_mut(i)
            .iter_mut()
            .zip(v)
            .for_each(|(a, b)| *a = *b);
    }
    let modes = Modes {
        level: system.level,
        eigenvalues: pairs.values,
        vectors,
        residuals: pairs.residuals,
        sigma: 0.0,
        region_nodes: None,
        iterations: pairs.iterations as u32,
        operations: pairs.preconditioner_applications as u32,
        method: "lobpcg-mg".into(),
    };
    Ok((
        modes,
        MgModeTimings {
            hierarchy: (t1 - t0).as_secs_f64(),
            lobpcg: (t2 - t1).as_secs_f64(),
            n_free: hier.free_dofs().len(),
            levels: hier.n_levels(),
        },
    ))
}
