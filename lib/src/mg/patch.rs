//! Exact local solves on the object's slender parts, a second smoother
//! stage on the fine level.
//!
//! The V-cycle's slowest error sits on features thinner than a coarse
//! cell (a one-voxel column, a protrusion a few voxels across): their
//! bending is low in D^-1 A's spectrum, so Chebyshev barely touches it,
//! and the coarse trilinear cells shear-lock in bending, so the coarse
//! correction reaches it badly. A fine cell lies on such a feature when
//! the 3x3x3 block of first-coarse-level cells around its parent holds
//! fewer than [`MgSettings::thin_fraction`](super::MgSettings) fine voxels
//! per place (a flat surface holds about a half, an edge 44 %, a corner
//! 30 %, a column one voxel thick a few per cent). At the default of a
//! half, faces whose coarse cells are partly filled count too: the
//! patches then also take the surface layer where the coarse cells
//! overhang the object, and the fingers a few voxels across.
//!
//! The free nodes of those cells form patches: groups that share no
//! element with each other, so one patch's solve does not change another
//! patch's residual and all solve at once. Each patch's matrix (the rows
//! and columns of its DOFs in a K + b M, the rest held) is factored once
//! per shift. The stage x += A_pp^-1 (b - A x)_p is an A-orthogonal
//! projection, so with it after the pre-smoother and before the
//! post-smoother the V-cycle stays symmetric and a valid preconditioner.

use std::collections::HashMap;

use anyhow::{anyhow, Result};
use rayon::prelude::*;

use super::grid::Grid;
use super::operator::ElementOperator;
use crate::fem::solver::SparseCholesky;

/// Fine cells on slender features: true where the 27 cells of the first
/// coarse grid around the cell's parent hold fewer than `fraction` of the
/// fine voxels they could.
pub fn thin_cells(fine: &Grid, coarse: &Grid, parent: &[u32], fraction: f64) -> Vec<bool> {
    if fraction <= 0.0 {
        return vec![false; fine.n_cells()];
    }
    let mut held_by = vec![0u32; coarse.n_cells()];
    for &p in parent {
        held_by[p as usize] += 1;
    }
    let capacity: f64 = (0..3).map(|c| (coarse.h[c] / fine.h[c]).round()).product();
    // One lattice position can hold several coarse cells (split pieces).
    let mut at: HashMap<[i32; 3], u32> = HashMap::with_capacity(coarse.n_cells());
    for (cell, n) in coarse.cells.iter().zip(held_by) {
        *at.entry(*cell).or_default() += n;
    }
    let weak: Vec<bool> = coarse
        .cells
        .par_iter()
        .map(|cell| {
            let mut held = 0u32;
            for dz in -1..=1 {
                for dy in -1..=1 {
                    for dx in -1..=1 {
                        let q = [cell[0] + dx, cell[1] + dy, cell[2] + dz];
                        held += at.get(&q).copied().unwrap_or(0);
                    }
                }
            }
            f64::from(held) < fraction * 27.0 * capacity
        })
        .collect();
    parent.iter().map(|&p| weak[p as usize]).collect()
}

enum Factor {
    Dense(nalgebra::Cholesky<f64, nalgebra::Dyn>),
    Sparse(Box<SparseCholesky>),
}

struct Patch {
    /// Fine DOFs, ascending.
    dofs: Vec<u32>,
    factor: Factor,
}

/// The patches of one fine operator and shift.
pub struct Patches {
    patches: Vec<Patch>,
    /// Fine nodes of the patches, ascending.
    nodes: Vec<u32>,
    /// Fine nodes sharing an element with a patch node, ascending: the rows
    /// a patch correction changes.
    reach: Vec<u32>,
}

/// Patches above this many DOFs are factored sparse.
const DENSE_LIMIT: usize = 90;
/// Patches above this many DOFs are solved with faer's threads too.
const PARALLEL_LIMIT: usize = 20_000;

impl Patches {
    /// Group the free nodes of the `thin` fine cells and factor each
    /// group's a K + b M. None when no cell is thin.
    pub fn new(op: &ElementOperator, thin: &[bool], a: f64, b: f64) -> Result<Option<Self>> {
        let n = op.n_nodes;
        let mut in_patch = vec![false; n];
        for (e, el) in op.elements.iter().enumerate() {
            if thin[e] {
                for &v in el {
                    let v = v as usize;
                    in_patch[v] |= (0..3).any(|c| op.free[3 * v + c]);
                }
            }
        }
        if !in_patch.iter().any(|&p| p) {
            return Ok(None);
        }
        // Patch nodes that share any element are one patch.
        let mut root: Vec<u32> = (0..n as u32).collect();
        fn find(p: &mut [u32], mut i: u32) -> u32 {
            while p[i as usize] != i {
                p[i as usize] = p[p[i as usize] as usize];
                i = p[i as usize];
            }
            i
        }
        for el in &op.elements {
            let mut first = None;
            for &v in el.iter().filter(|&&v| in_patch[v as usize]) {
                match first {
                    None => first = Some(find(&mut root, v)),
                    Some(r) => {
                        let s = find(&mut root, v);
                        let (lo, hi) = (r.min(s), r.max(s));
                        root[hi as usize] = lo;
                        first = Some(lo);
                    }
                }
            }
        }
        let mut groups: HashMap<u32, Vec<u32>> = HashMap::new();
        let mut nodes = Vec::new();
        for v in 0..n as u32 {
            if in_patch[v as usize] {
                groups.entry(find(&mut root, v)).or_default().push(v);
                nodes.push(v);
            }
        }
        let mut members: Vec<Vec<u32>> = groups.into_values().collect();
        members.sort_by_key(|m| m[0]);
        let patches = members
            .par_iter()
            .map(|m| Self::factor_patch(op, m, a, b))
            .collect::<Result<Vec<_>>>()?;
        let mut touched = vec![false; n];
        for &v in &nodes {
            for &(e, _) in op.node_elements(v as usize) {
                for &w in &op.elements[e as usize] {
                    touched[w as usize] = true;
                }
            }
        }
        let reach = (0..n as u32).filter(|&v| touched[v as usize]).collect();
        Ok(Some(Patches {
            patches,
            nodes,
            reach,
        }))
    }

    fn factor_patch(op: &ElementOperator, nodes: &[u32], a: f64, b: f64) -> Result<Patch> {
        let dofs: Vec<u32> = nodes
            .iter()
            .flat_map(|&v| (0..3).map(move |c| 3 * v + c))
            .filter(|&d| op.free[d as usize])
            .collect();
        let local: HashMap<u32, usize> = dofs.iter().enumerate().map(|(i, &d)| (d, i)).collect();
        let m = dofs.len();
        // Rows of the patch DOFs, columns inside the patch: a K + b M.
        let mut entries: Vec<(usize, usize, f64)> = Vec::new();
        for (i, &d) in dofs.iter().enumerate() {
            let (v, r) = (d as usize / 3, d as usize % 3);
            let mut row: Vec<(usize, f64)> = Vec::new();
            for &(e, c) in op.node_elements(v) {
                let el = &op.elements[e as usize];
                let ke = &op.matrices[op.element_material[e as usize] as usize];
                for (q, &w) in el.iter().enumerate() {
                    for s in 0..3 {
                        if let Some(&j) = local.get(&(3 * w + s as u32)) {
                            row.push((j, a * ke[3 * c as usize + r][3 * q + s]));
                        }
                    }
                }
            }
            row.push((i, b * op.mass[d as usize]));
            row.sort_by_key(|&(j, _)| j);
            for group in row.chunk_by(|x, y| x.0 == y.0) {
                entries.push((i, group[0].0, group.iter().map(|x| x.1).sum()));
            }
        }
        let factor =
            if m <= DENSE_LIMIT {
                let mut dense = nalgebra::DMatrix::<f64>::zeros(m, m);
                for &(i, j, v) in &entries {
                    dense[(i, j)] = v;
                }
                Factor::Dense(nalgebra::Cholesky::new(dense).ok_or_else(|| {
                    anyhow!("multigrid patch of {m} DOFs is not positive definite")
                })?)
            } else {
                let mut tri = sprs::TriMat::new((m, m));
                for &(i, j, v) in &entries {
                    tri.add_triplet(i, j, v);
                }
                Factor::Sparse(Box::new(SparseCholesky::factor(&tri.to_csr())?))
            };
        Ok(Patch { dofs, factor })
    }

    pub fn n_patches(&self) -> usize {
        self.patches.len()
    }

    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    /// dx on the patch DOFs = A_pp^-1 r_p per patch (zero elsewhere is
    /// the caller's), added to x and, when asked, written to `dx`.
    fn solve_into(&self, r: &[f64], x: &mut [f64], mut dx: Option<&mut [f64]>) {
        let parts: Vec<Vec<f64>> = self
            .patches
            .par_iter()
            .map(|p| {
                let mut v: Vec<f64> = p.dofs.iter().map(|&d| r[d as usize]).collect();
                match &p.factor {
                    Factor::Dense(ch) => {
                        let mut col = nalgebra::DVector::from_vec(v);
                        ch.solve_mut(&mut col);
                        v = col.data.into();
                    }
                    // One large patch can hold most of the patch DOFs.
                    Factor::Sparse(ch) if v.len() > PARALLEL_LIMIT => ch.solve_in_place(&mut v),
                    Factor::Sparse(ch) => ch.solve_in_place_sequential(&mut v),
                }
                v
            })
            .collect();
        for (p, v) in self.patches.iter().zip(parts) {
            for (&d, dv) in p.dofs.iter().zip(v) {
                x[d as usize] += dv;
                if let Some(dx) = dx.as_deref_mut() {
                    dx[d as usize] = dv;
                }
            }
        }
    }

    /// After the pre-smoother: r = b - A x on entry and on return, x
    /// corrected on the patches.
    pub fn correct_with_residual(
        &self,
        op: &ElementOperator,
        a: f64,
        b: f64,
        x: &mut [f64],
        r: &mut [f64],
    ) {
        let mut dx = vec![0.0; x.len()];
        self.solve_into(r, x, Some(&mut dx));
        let rows = rows_of(op, a, b, &dx, &self.reach);
        for (&v, row) in self.reach.iter().zip(rows) {
            for c in 0..3 {
                r[3 * v as usize + c] -= row[c];
            }
        }
    }

    /// Before the post-smoother: x corrected on the patches from the
    /// residual of `rhs` there.
    pub fn correct(&self, op: &ElementOperator, a: f64, b: f64, rhs: &[f64], x: &mut [f64]) {
        let rows = rows_of(op, a, b, x, &self.nodes);
        let mut r = vec![0.0; x.len()];
        for (&v, row) in self.nodes.iter().zip(rows) {
            for c in 0..3 {
                let d = 3 * v as usize + c;
                r[d] = rhs[d] - row[c];
            }
        }
        self.solve_into(&r, x, None);
    }
}

/// (a K x + b M x) at the free DOFs of `nodes` (zero at fixed DOFs).
fn rows_of(op: &ElementOperator, a: f64, b: f64, x: &[f64], nodes: &[u32]) -> Vec<[f64; 3]> {
    nodes
        .par_iter()
        .map(|&v| {
            let v = v as usize;
            let mut out = [0.0; 3];
            for &(e, c) in op.node_elements(v) {
                let el = &op.elements[e as usize];
                // The element's displacements, gathered once: most elements
                // around a patch's reach carry none and are skipped.
                let mut xe = [0.0; 24];
                for (q, &w) in el.iter().enumerate() {
                    xe[3 * q..3 * q + 3].copy_from_slice(&x[3 * w as usize..3 * w as usize + 3]);
                }
                if xe.iter().all(|&xv| xv == 0.0) {
                    continue;
                }
                let ke = &op.matrices[op.element_material[e as usize] as usize];
                // Four partial sums per row: independent chains the
                // compiler turns into vector FMAs, summed in a fixed order.
                let mut acc = [[0.0f64; 4]; 3];
                for (r, acc_r) in acc.iter_mut().enumerate() {
                    let row = &ke[3 * c as usize + r];
                    for (k4, x4) in row.chunks_exact(4).zip(xe.chunks_exact(4)) {
                        for l in 0..4 {
                            acc_r[l] += k4[l] * x4[l];
                        }
                    }
                }
                for (o, a4) in out.iter_mut().zip(&acc) {
                    *o += (a4[0] + a4[1]) + (a4[2] + a4[3]);
                }
            }
            for (r, o) in out.iter_mut().enumerate() {
                let d = 3 * v + r;
                *o = if op.free[d] {
                    a * *o + b * op.mass[d] * x[d]
                } else {
                    0.0
                };
            }
            out
        })
        .collect()
}
