//! Successive solves with one matrix: start each from the best combination
//! of the previous solutions (Fischer 1998, "Projection techniques for
//! iterative solution of Ax = b with successive right-hand sides").
//!
//! A time integrator solves with the same A = a K + b M at every step. The
//! space keeps an A-orthonormal basis Q of the earlier solves' corrections;
//! once it holds a vector, a solve starts from x0 = Q Q^T b, the A-norm
//! best point in span(Q), instead of the caller's guess. Every solution so
//! far lies in that span (each is its start plus its correction), so the
//! earlier ones and any combination of them cost no iterations. PCG then
//! runs from x0 with its true residual b - A x0 to the same tolerance on
//! ||b|| as without a space, and the correction x - x0, A-orthogonalized
//! against Q with its image A (x - x0) applied afresh, joins Q. The answer
//! meets the same residual test; only the start differs.
//!
//! Both passes over Q a solve makes (Q^T b, then Q c) are shared with the
//! orthogonalization of the previous solve's correction, which joins the
//! basis at the start of the next solve: the cost that grows with the
//! space is two reads of Q per solve.
//!
//! Why the images are applied and not taken from the PCG recursion
//! (A d = r0 - r): for a small correction the recursion's drift is of the
//! size of d's image itself, the basis then loses A-orthogonality, and a
//! start built from it was measured to diverge a Newmark run.
//!
//! A full space drops the vector that has carried the least of the recent
//! solutions: q_i^T b is the A-inner product of q_i with the solution, so
//! its square is the solution's A-energy along q_i, and each vector keeps a
//! decaying sum of it. On a Newmark run each step's new direction is small
//! but needed later, so no rule keeps the iterations down once vectors are
//! dropped (measured on the level-2 phantom: 1-2 PCG iterations a step
//! while the space fills, rising to 11 after). The default capacity is
//! therefore large: 256 vectors, fewer where they would pass 1 GiB.
//!
//! The basis stays in f64 although its two reads per solve are a large
//! part of a Newmark step's cost: stored in f32, the earlier solutions lie
//! in its span only to 1e-7, and a 1e-8 solve needs iterations again
//! (measured at the phantom's level 1: 2,860 PCG iterations over 210 steps
//! against 377).

use std::time::Instant;

use anyhow::Result;
use rayon::prelude::*;

use super::{dot, dot_serial, MgSolver, SolveStats, CHUNK};

/// Most vectors a default space keeps (one vector of the fine DOFs each).
pub const DEFAULT_CAPACITY: usize = 256;

/// Per-solve decay of the energy scores: about the last ten solves count.
const ENERGY_DECAY: f64 = 0.9;

/// The earlier corrections of one matrix's solves, A-orthonormal.
#[derive(Debug, Default)]
pub struct SolutionSpace {
    capacity: usize,
    /// q_i, in the order they were added, the dropped ones left out.
    basis: Vec<Vec<f64>>,
    /// Per basis vector: the solutions' A-energy along it, decayed per solve.
    energy: Vec<f64>,
    /// The last solve's correction d and its image A d, joined to the
    /// basis by the next solve.
    pending: Option<(Vec<f64>, Vec<f64>)>,
}

/// Basis vectors a pass over the rows takes at once: one read of a row
/// chunk of u (or x and d) serves four of them, and the four running sums
/// per vector are independent. Taking them one at a time, with one
/// running sum, a Newmark run's basis passes on the phantom's level 1
/// read 12-14 GB/s; four at a time 16-23 GB/s.
const GROUP: usize = 4;

/// The four vectors of a group, cut to `rows`.
fn group_rows<'a>(group: &'a [Vec<f64>], rows: &std::ops::Range<usize>) -> [&'a [f64]; GROUP] {
    std::array::from_fn(|j| &group[j][rows.clone()])
}

/// q_j . u for the four q_j, each in four running sums combined in a
/// fixed order.
fn dot_group(q: [&[f64]; GROUP], u: &[f64]) -> [f64; GROUP] {
    let split = u.len() / 4 * 4;
    let mut s = [[0.0f64; 4]; GROUP];
    for r in (0..split).step_by(4) {
        let u = &u[r..r + 4];
        for (s, q) in s.iter_mut().zip(&q) {
            let q = &q[r..r + 4];
            for k in 0..4 {
                s[k] += q[k] * u[k];
            }
        }
    }
    std::array::from_fn(|j| {
        ((s[j][0] + s[j][2]) + (s[j][1] + s[j][3])) + dot_serial(&q[j][split..], &u[split..])
    })
}

/// q_j . u and q_j . v for the four q_j, each q read once for both.
fn dot_group_pair(q: [&[f64]; GROUP], u: &[f64], v: &[f64]) -> ([f64; GROUP], [f64; GROUP]) {
    let split = u.len() / 2 * 2;
    let (mut su, mut sv) = ([[0.0f64; 2]; GROUP], [[0.0f64; 2]; GROUP]);
    for r in (0..split).step_by(2) {
        let (u, v) = (&u[r..r + 2], &v[r..r + 2]);
        for j in 0..GROUP {
            let q = &q[j][r..r + 2];
            for k in 0..2 {
                su[j][k] += q[k] * u[k];
                sv[j][k] += q[k] * v[k];
            }
        }
    }
    let finish = |s: &[[f64; 2]; GROUP], w: &[f64]| -> [f64; GROUP] {
        std::array::from_fn(|j| (s[j][0] + s[j][1]) + dot_serial(&q[j][split..], &w[split..]))
    };
    (finish(&su, u), finish(&sv, v))
}

/// Q^T u (and Q^T v, when given) on one row chunk, pushed to `pu` (`pv`).
fn chunk_dots(
    basis: &[Vec<f64>],
    rows: &std::ops::Range<usize>,
    (u, pu): (&[f64], &mut Vec<f64>),
    v: Option<(&[f64], &mut Vec<f64>)>,
) {
    let u = &u[rows.clone()];
    let mut groups = basis.chunks_exact(GROUP);
    match v {
        None => {
            for group in &mut groups {
                pu.extend(dot_group(group_rows(group, rows), u));
            }
            for q in groups.remainder() {
                pu.push(dot_serial(&q[rows.clone()], u));
            }
        }
        Some((v, pv)) => {
            let v = &v[rows.clone()];
            for group in &mut groups {
                let (a, b) = dot_group_pair(group_rows(group, rows), u, v);
                pu.extend(a);
                pv.extend(b);
            }
            for q in groups.remainder() {
                pu.push(dot_serial(&q[rows.clone()], u));
                pv.push(dot_serial(&q[rows.clone()], v));
            }
        }
    }
}

/// (Q^T u, Q^T v) in one pass over the rows: fixed row chunks, their
/// partial sums added in order (the same bits for any thread count).
fn basis_dots(basis: &[Vec<f64>], u: &[f64], v: Option<&[f64]>) -> (Vec<f64>, Vec<f64>) {
    let k = basis.len();
    let parts: Vec<(Vec<f64>, Vec<f64>)> = (0..u.len().div_ceil(CHUNK))
        .into_par_iter()
        .map(|c| {
            let rows = c * CHUNK..((c + 1) * CHUNK).min(u.len());
            let (mut pu, mut pv) = (Vec::with_capacity(k), Vec::with_capacity(k));
            chunk_dots(basis, &rows, (u, &mut pu), v.map(|v| (v, &mut pv)));
            (pu, pv)
        })
        .collect();
    let (mut cu, mut cv) = (vec![0.0; k], vec![0.0; if v.is_some() { k } else { 0 }]);
    for (pu, pv) in &parts {
        cu.iter_mut().zip(pu).for_each(|(o, p)| *o += p);
        cv.iter_mut().zip(pv).for_each(|(o, p)| *o += p);
    }
    (cu, cv)
}

/// y += Q w on one row chunk and, when given, z += Q v, each group of
/// four basis vectors read once for both.
fn chunk_combine(
    basis: &[Vec<f64>],
    rows: &std::ops::Range<usize>,
    (y, w): (&mut [f64], &[f64]),
    mut z: Option<(&mut [f64], &[f64])>,
) {
    let add = |y: &mut [f64], w: &[f64], q: &[&[f64]; GROUP]| {
        for (r, y) in y.iter_mut().enumerate() {
            *y += (w[0] * q[0][r] + w[1] * q[1][r]) + (w[2] * q[2][r] + w[3] * q[3][r]);
        }
    };
    let full = basis.len() / GROUP * GROUP;
    for (g, group) in basis[..full].chunks_exact(GROUP).enumerate() {
        let q = group_rows(group, rows);
        let at = g * GROUP..(g + 1) * GROUP;
        add(y, &w[at.clone()], &q);
        if let Some((z, v)) = z.as_mut() {
            add(z, &v[at], &q);
        }
    }
    for (i, q) in basis.iter().enumerate().skip(full) {
        let q = &q[rows.clone()];
        y.iter_mut().zip(q).for_each(|(y, q)| *y += w[i] * q);
        if let Some((z, v)) = z.as_mut() {
            z.iter_mut().zip(q).for_each(|(z, q)| *z += v[i] * q);
        }
    }
}

/// x = Q cx + sx d and, when `orth` is given as (cd, s), d = (d - Q cd) s,
/// in one pass over the rows.
fn combine(
    basis: &[Vec<f64>],
    cx: &[f64],
    sx: f64,
    x: &mut [f64],
    d: Option<(&mut [f64], &[f64], f64)>,
) {
    match d {
        Some((d, cd, s)) => {
            let minus_cd: Vec<f64> = cd.iter().map(|c| -c).collect();
            x.par_chunks_mut(CHUNK)
                .zip(d.par_chunks_mut(CHUNK))
                .enumerate()
                .for_each(|(ci, (xc, dc))| {
                    let rows = ci * CHUNK..ci * CHUNK + xc.len();
                    xc.iter_mut().zip(dc.iter()).for_each(|(x, d)| *x = sx * d);
                    chunk_combine(basis, &rows, (xc, cx), Some((&mut *dc, &minus_cd)));
                    dc.iter_mut().for_each(|d| *d *= s);
                })
        }
        None => x.par_chunks_mut(CHUNK).enumerate().for_each(|(ci, xc)| {
            let rows = ci * CHUNK..ci * CHUNK + xc.len();
            xc.iter_mut().for_each(|x| *x = 0.0);
            chunk_combine(basis, &rows, (xc, cx), None);
        }),
    }
}

impl SolutionSpace {
    pub fn new(capacity: usize) -> Self {
        SolutionSpace {
            capacity,
            basis: Vec::with_capacity(capacity.min(64)),
            energy: Vec::with_capacity(capacity.min(64)),
            pending: None,
        }
    }

    /// Vectors the next solve starts from (at most the capacity).
    pub fn len(&self) -> usize {
        (self.basis.len() + self.pending.is_some() as usize).min(self.capacity)
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Solve A x = rhs with `solver` (whose A must be this space's), x
    /// holding the caller's guess on entry (used while the space is empty).
    pub fn solve(&mut self, solver: &MgSolver, rhs: &[f64], x: &mut [f64]) -> Result<SolveStats> {
        let t0 = Instant::now();
        if !self.basis.is_empty() || self.pending.is_some() {
            self.start_from_span(rhs, x);
        }
        let mut projection_seconds = t0.elapsed().as_secs_f64();
        let Some((mut r, bnorm)) = solver.start(rhs, x)? else {
            return Ok(SolveStats {
                seconds: t0.elapsed().as_secs_f64(),
                projection_seconds,
                ..Default::default()
            });
        };
        let x0 = x.to_vec();
        let mut stats = solver.pcg(x, &mut r, bnorm)?;
        drop(r);
        if stats.iterations > 0 && self.capacity > 0 {
            let t1 = Instant::now();
            let d: Vec<f64> = x.par_iter().zip(&x0).map(|(a, b)| a - b).collect();
            drop(x0);
            let mut ad = vec![0.0; d.len()];
            solver.apply_fine(&d, &mut ad);
            self.pending = Some((d, ad));
            projection_seconds += t1.elapsed().as_secs_f64();
        }
        stats.projection_seconds = projection_seconds;
        stats.seconds = t0.elapsed().as_secs_f64();
        Ok(stats)
    }

    /// x = the A-norm best point for rhs in the span of the basis and the
    /// pending correction, which joins the basis A-orthonormalized (the
    /// vector of least energy dropped when full). The basis vectors vanish
    /// at the fixed DOFs, so Q^T rhs needs no mask.
    fn start_from_span(&mut self, rhs: &[f64], x: &mut [f64]) {
        let pending = self.pending.take();
        let (cb, cd) = basis_dots(&self.basis, rhs, pending.as_ref().map(|(_, ad)| &ad[..]));
        for (e, &c) in self.energy.iter_mut().zip(&cb) {
            *e = ENERGY_DECAY * *e + c * c;
        }
        // With A-orthonormal q_i: cd_i = q_i^T A d, and d - Q cd has the
        // energy d^T A d - |cd|^2 and the coefficient
        // gamma = (d^T b - cd . cb) / sqrt(that) for rhs.
        let joined = pending.and_then(|(d, ad)| {
            let before = dot(&d, &ad);
            let left = before - cd.iter().map(|c| c * c).sum::<f64>();
            // A direction already (nearly) in the span adds nothing but noise.
            (before.is_finite() && left.is_finite() && left > 1e-12 * before).then(|| {
                let s = left.sqrt();
                let gamma =
                    (dot(&d, rhs) - cd.iter().zip(&cb).map(|(a, b)| a * b).sum::<f64>()) / s;
                (d, left, s, gamma)
            })
        });
        match joined {
            None => combine(&self.basis, &cb, 0.0, x, None),
            Some((mut d, left, s, gamma)) => {
                // x = Q cb + gamma q_new, q_new = (d - Q cd) / s.
                let g = gamma / s;
                let cx: Vec<f64> = cb.iter().zip(&cd).map(|(b, c)| b - g * c).collect();
                combine(&self.basis, &cx, g, x, Some((&mut d, &cd, 1.0 / s)));
                if self.basis.len() == self.capacity {
                    // The first of equal minima, so the choice is deterministic.
                    let mut weakest = 0;
                    for (i, &e) in self.energy.iter().enumerate() {
                        if e < self.energy[weakest] {
                            weakest = i;
                        }
                    }
                    self.basis.remove(weakest);
                    self.energy.remove(weakest);
                }
                self.basis.push(d);
                self.energy.push(ENERGY_DECAY * left + gamma * gamma);
            }
        }
    }
}
