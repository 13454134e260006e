//! Successive solves with one matrix: start each from the best combination
//! of the previous solutions (Fischer 1998, "Projection techniques for
//! iterative solution of Ax = b with successive right-hand sides").
//!
//! A time integrator solves with the same A = a K + b M at every step, and
//! its solutions lie close to the span of the earlier ones: a step load's
//! response is carried by the low modes, which a few dozen solutions span
//! well. The space keeps an A-orthonormal basis Q of the last corrections
//! with A Q beside it. A solve projects the error of the caller's guess
//! onto Q, x0 = x_g + Q Q^T (b - A x_g), which is the A-norm best point in
//! x_g + span(Q), runs PCG from x0 to the same tolerance on ||b|| as
//! without a space, and adds the correction x - x0 to Q. The answer meets
//! the same residual test; only the start differs.

use std::collections::VecDeque;
use std::time::Instant;

use anyhow::Result;
use rayon::prelude::*;

use super::{axpy, dot, MgSolver, SolveStats};

/// Corrections kept by default: two vectors of the fine DOFs each.
pub const DEFAULT_CAPACITY: usize = 48;

/// The last corrections of one matrix's solves, A-orthonormal.
#[derive(Debug, Default)]
pub struct SolutionSpace {
    capacity: usize,
    /// (q, A q), oldest first.
    basis: VecDeque<(Vec<f64>, Vec<f64>)>,
}

impl SolutionSpace {
    pub fn new(capacity: usize) -> Self {
        SolutionSpace {
            capacity,
            basis: VecDeque::with_capacity(capacity),
        }
    }

    pub fn len(&self) -> usize {
        self.basis.len()
    }

    pub fn is_empty(&self) -> bool {
        self.basis.is_empty()
    }

    /// Solve A x = rhs with `solver` (whose A must be this space's), x
    /// holding the caller's guess on entry.
    pub fn solve(&mut self, solver: &MgSolver, rhs: &[f64], x: &mut [f64]) -> Result<SolveStats> {
        let t0 = Instant::now();
        let Some((mut r, bnorm)) = solver.start(rhs, x)? else {
            return Ok(SolveStats {
                seconds: t0.elapsed().as_secs_f64(),
                ..Default::default()
            });
        };
        // Classical Gram-Schmidt against an A-orthonormal basis: the
        // coefficients are q_i^T r, independent of each other.
        let coef: Vec<f64> = self.basis.iter().map(|(q, _)| dot(q, &r)).collect();
        for ((q, aq), &c) in self.basis.iter().zip(&coef) {
            axpy(c, q, x);
            axpy(-c, aq, &mut r);
        }
        let x0 = x.to_vec();
        let r0 = r.clone();
        let mut stats = solver.pcg(x, &mut r, bnorm)?;
        if stats.iterations > 0 && self.capacity > 0 {
            // The correction and its image: A (x - x0) = r0 - r.
            let mut d: Vec<f64> = x.par_iter().zip(&x0).map(|(a, b)| a - b).collect();
            let mut ad: Vec<f64> = r0.par_iter().zip(&r).map(|(a, b)| a - b).collect();
            drop((x0, r0));
            self.add(&mut d, &mut ad);
        }
        stats.seconds = t0.elapsed().as_secs_f64();
        Ok(stats)
    }

    /// A-orthogonalize (d, A d) against the basis (a second pass when the
    /// first cancelled most of it: "twice is enough"), normalize and keep
    /// it, dropping the oldest vector when full.
    fn add(&mut self, d: &mut Vec<f64>, ad: &mut Vec<f64>) {
        let before = dot(d, ad);
        if before.is_nan() || before <= 0.0 {
            return;
        }
        let mut norm2 = before;
        for _ in 0..2 {
            let coef: Vec<f64> = self.basis.iter().map(|(_, aq)| dot(aq, d)).collect();
            for ((q, aq), &c) in self.basis.iter().zip(&coef) {
                axpy(-c, q, d);
                axpy(-c, aq, ad);
            }
            let after = dot(d, ad);
            let cancelled = after < 0.25 * norm2;
            norm2 = after;
            if !cancelled {
                break;
            }
        }
        // A direction already (nearly) in the span adds nothing but noise.
        if norm2.is_nan() || norm2 <= 1e-20 * before {
            return;
        }
        let s = 1.0 / norm2.sqrt();
        d.par_iter_mut().for_each(|v| *v *= s);
        ad.par_iter_mut().for_each(|v| *v *= s);
        if self.basis.len() == self.capacity {
            self.basis.pop_front();
        }
        self.basis
            .push_back((std::mem::take(d), std::mem::take(ad)));
    }
}
