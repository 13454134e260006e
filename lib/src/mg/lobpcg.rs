//! The lowest eigenpairs of K phi = lambda M phi without a factorization of
//! the fine K: LOBPCG (Knyazev 2001; Knyazev & Neymeyr 2003) with one
//! multigrid V-cycle as the preconditioner (Arbenz et al. 2005 compare it
//! with shift-invert Lanczos on elasticity).
//!
//! - Start: the Rayleigh-Ritz vectors of a Galerkin coarse level (its
//!   eigenvectors by shift-invert Lanczos on its small factor), prolonged
//!   to the fine level: Galerkin levels are Ritz spaces of the fine
//!   problem, so the start is already close.
//! - Basis: [X, W, P] (block, preconditioned residuals, the implicit
//!   search directions P = X_new - X_old (X_old^T M X_new)), orthonormalized
//!   in the M inner product by SVQB (Stathopoulos & Wu 2002), which drops
//!   near-dependent directions instead of breaking down.
//! - Soft locking: converged vectors stay in X but get no W or P.
//! - Residual of a pair: ||K x - lambda M x|| / max(||K x||, lambda_ref ||M x||)
//!   with lambda_ref the largest |lambda| (the same definition as the ARPACK
//!   path of `eigen::modes`).

use crate::advice::{Failure, Setting};
use std::sync::Arc;
use std::time::Instant;

use anyhow::{bail, Result};
use faer::linalg::matmul::matmul;
use faer::{Accum, Mat, MatMut, MatRef, Par};
use rayon::prelude::*;

use super::{MgHierarchy, MgSolver};
use crate::eigen::arpack::{shift_invert, ShiftInvertParams};

/// Settings of a LOBPCG run.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LobpcgSettings {
    /// Eigenpairs wanted.
    pub k: usize,
    /// Block size (>= k; the extra vectors speed up the last wanted ones).
    pub block: usize,
    /// Residual every wanted pair must reach.
    pub tol: f64,
    pub max_iter: usize,
}

/// Eigenpairs found, ascending.
#[derive(Debug, Clone)]
pub struct Eigenpairs {
    pub values: Vec<f64>,
    /// M-orthonormal full DOF vectors (zero at fixed DOFs).
    pub vectors: Vec<Vec<f64>>,
    pub residuals: Vec<f64>,
    pub iterations: usize,
    /// V-cycles applied.
    pub preconditioner_applications: usize,
}

/// Rows per task of the tall-skinny products. The blocks are n x (a few
/// dozen): faer's own parallel GEMM spun in its barriers for half the CPU
/// time of a run here, so the rows are split over rayon instead, each
/// piece a sequential GEMM.
const GEMM_ROWS: usize = 8192;

/// Row chunks of the tall-skinny products: fixed by n alone, so sums come
/// in the same order for any thread count.
fn chunks(n: usize) -> impl IndexedParallelIterator<Item = (usize, usize)> {
    (0..n.div_ceil(GEMM_ROWS).max(1))
        .into_par_iter()
        .map(move |c| {
            let r0 = (c * GEMM_ROWS).min(n);
            (r0, GEMM_ROWS.min(n - r0))
        })
}

/// A^T diag(w) B (B alone without w): sequential products of fixed row
/// chunks, summed in order (the same bits for any thread count).
fn gram_weighted(a: MatRef<'_, f64>, w: Option<&[f64]>, b: MatRef<'_, f64>) -> Mat<f64> {
    let parts: Vec<Mat<f64>> = chunks(a.nrows())
        .map(|(r0, rows)| {
            let mut g = Mat::<f64>::zeros(a.ncols(), b.ncols());
            let b_rows = b.subrows(r0, rows);
            let scaled;
            let rhs = match w {
                Some(w) => {
                    let w = &w[r0..r0 + rows];
                    scaled = Mat::from_fn(rows, b.ncols(), |i, j| b_rows[(i, j)] * w[i]);
                    scaled.as_ref()
                }
                None => b_rows,
            };
            matmul(
                g.as_mut(),
                Accum::Replace,
                a.subrows(r0, rows).transpose(),
                rhs,
                1.0,
                Par::Seq,
            );
            g
        })
        .collect();
    let mut g = Mat::<f64>::zeros(a.ncols(), b.ncols());
    for part in &parts {
        g += part;
    }
    g
}

/// A^T B.
fn gram(a: MatRef<'_, f64>, b: MatRef<'_, f64>) -> Mat<f64> {
    gram_weighted(a, None, b)
}

/// A^T M B with the lumped mass M.
fn mgram(a: MatRef<'_, f64>, mass: &[f64], b: MatRef<'_, f64>) -> Mat<f64> {
    gram_weighted(a, Some(mass), b)
}

/// out = sum of A_i C_i over the pieces (`Accum::Replace`), or out += it
/// (`Accum::Add`), by halves of the rows in parallel; each leaf chunk of the
/// output is formed whole (all pieces) while it is in cache.
fn combine_rows(
    mut out: MatMut<'_, f64>,
    pieces: &[(MatRef<'_, f64>, MatRef<'_, f64>)],
    alpha: f64,
    accum: Accum,
) {
    let rows = out.nrows();
    if rows <= GEMM_ROWS {
        let mut accum = accum;
        for (a, c) in pieces {
            if a.ncols() > 0 {
                matmul(out.as_mut(), accum, *a, *c, alpha, Par::Seq);
                accum = Accum::Add;
            }
        }
        if matches!(accum, Accum::Replace) {
            out.fill(0.0);
        }
        return;
    }
    let mid = (rows / 2).div_ceil(GEMM_ROWS) * GEMM_ROWS;
    let (top, bottom) = out.split_at_row_mut(mid);
    let (tops, bottoms): (Vec<_>, Vec<_>) = pieces
        .iter()
        .map(|(a, c)| {
            let (at, ab) = a.split_at_row(mid);
            ((at, *c), (ab, *c))
        })
        .unzip();
    rayon::join(
        || combine_rows(top, &tops, alpha, accum),
        || combine_rows(bottom, &bottoms, alpha, accum),
    );
}

/// Give `m` the shape n x q, keeping its allocation: the blocks are tens
/// of MB, and a fresh one per product cost a page fault per 4 KiB (3M
/// faults, 9 s of system time, in a 20-mode run at the phantom's finest
/// level). Entries are left for the caller to overwrite.
fn reshape(m: &mut Mat<f64>, n: usize, q: usize) {
    m.resize_with(n, q, |_, _| 0.0);
}

/// out = sum of A_i C_i: the blocks [A_1 A_2 ...] times the coefficients
/// stacked in the same order, into out's allocation.
fn combine_into(out: &mut Mat<f64>, pieces: &[(MatRef<'_, f64>, MatRef<'_, f64>)]) {
    reshape(out, pieces[0].0.nrows(), pieces[0].1.ncols());
    combine_rows(out.as_mut(), pieces, 1.0, Accum::Replace);
}

/// sum of A_i C_i in a new matrix.
fn combine(pieces: &[(MatRef<'_, f64>, MatRef<'_, f64>)]) -> Mat<f64> {
    let mut out = Mat::<f64>::new();
    combine_into(&mut out, pieces);
    out
}

/// A -= B C.
fn subtract_times(a: &mut Mat<f64>, b: MatRef<'_, f64>, c: &Mat<f64>) {
    combine_rows(a.as_mut(), &[(b, c.as_ref())], -1.0, Accum::Add);
}

/// Every column of `m` as a mutable slice, in parallel.
fn par_columns(m: &mut Mat<f64>) -> impl IndexedParallelIterator<Item = &mut [f64]> {
    m.par_col_iter_mut().map(|c| {
        c.try_as_col_major_mut()
            .expect("the columns of an owned matrix are contiguous")
            .as_slice_mut()
    })
}

fn column(m: MatRef<'_, f64>, j: usize) -> &[f64] {
    m.col(j)
        .try_as_col_major()
        .expect("the columns of an owned matrix are contiguous")
        .as_slice()
}

fn to_na(m: &Mat<f64>) -> nalgebra::DMatrix<f64> {
    nalgebra::DMatrix::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)])
}

fn from_na(m: &nalgebra::DMatrix<f64>) -> Mat<f64> {
    Mat::from_fn(m.nrows(), m.ncols(), |i, j| m[(i, j)])
}

/// Eigenpairs of a small symmetric matrix, ascending.
fn sym_eig(h: &nalgebra::DMatrix<f64>) -> (Vec<f64>, nalgebra::DMatrix<f64>) {
    let sym = 0.5 * (h + h.transpose());
    let e = nalgebra::SymmetricEigen::new(sym);
    let mut order: Vec<usize> = (0..e.eigenvalues.len()).collect();
    order.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let vals = order.iter().map(|&i| e.eigenvalues[i]).collect();
    let vecs =
        nalgebra::DMatrix::from_fn(h.nrows(), order.len(), |r, c| e.eigenvectors[(r, order[c])]);
    (vals, vecs)
}

/// SVQB on a Gram matrix G = S^T M S: a transform Q with
/// (S Q)^T M (S Q) = I, dropping directions whose scaled Gram eigenvalue
/// is below `drop` of the largest.
fn svqb_of_gram(g: &nalgebra::DMatrix<f64>, drop: f64) -> Result<nalgebra::DMatrix<f64>> {
    let q = g.nrows();
    let d: Vec<f64> = (0..q)
        .map(|i| {
            let v = g[(i, i)];
            if v > 0.0 {
                1.0 / v.sqrt()
            } else {
                0.0
            }
        })
        .collect();
    let scaled = nalgebra::DMatrix::from_fn(q, q, |i, j| d[i] * g[(i, j)] * d[j]);
    let (vals, vecs) = sym_eig(&scaled);
    let top = vals.iter().fold(0.0f64, |m, &v| m.max(v));
    if top.is_nan() || top <= 0.0 {
        bail!("LOBPCG: the search basis collapsed (zero M-norm)");
    }
    let keep: Vec<usize> = (0..q).filter(|&i| vals[i] > drop * top).collect();
    Ok(nalgebra::DMatrix::from_fn(q, keep.len(), |i, c| {
        d[i] * vecs[(i, keep[c])] / vals[keep[c]].sqrt()
    }))
}

/// SVQB of the columns of S in the M inner product.
fn svqb(s: MatRef<'_, f64>, mass: &[f64], drop: f64) -> Result<Mat<f64>> {
    Ok(from_na(&svqb_of_gram(&to_na(&mgram(s, mass, s)), drop)?))
}

/// Where a run spent its time, seconds.
#[derive(Debug, Clone, Copy, Default)]
struct PhaseTimes {
    precondition: f64,
    apply: f64,
    residuals: f64,
    orthogonalize: f64,
    rayleigh_ritz: f64,
    update: f64,
    /// The V-cycle's setup and the coarse-level start.
    start: f64,
}

fn timed<T>(acc: &mut f64, f: impl FnOnce() -> T) -> T {
    let t = Instant::now();
    let out = f();
    *acc += t.elapsed().as_secs_f64();
    out
}

/// Start vectors: the lowest `m` eigenvectors of a Galerkin coarse level,
/// prolonged to the fine level; pseudo-random vectors without one.
fn coarse_start(hier: &MgHierarchy, m: usize) -> Result<Mat<f64>> {
    let n = hier.fine.ndof();
    // The finest coarse level of at most 10,000 DOFs: at the phantom's
    // finest level the 31k-DOF level's start took 4.3 s and saved no
    // iteration over the 5.7k-DOF level's (0.4 s).
    let level = (1..hier.n_levels())
        .find(|&l| 3 * hier.grids[l].n_nodes() <= 10_000 && 3 * hier.grids[l].n_nodes() > 4 * m);
    let Some(l) = level else {
        let r = super::pseudo_random(n * m, 1);
        return Ok(Mat::from_fn(n, m, |i, j| {
            if hier.fine.free[i] {
                r[j * n + i]
            } else {
                0.0
            }
        }));
    };
    let t0 = Instant::now();
    let csr = &hier.coarse[l - 1];
    let kvals = csr.combine(1.0, 0.0);
    let chol = super::factor_coarse(&csr.to_csmat(&kvals))
        .map_err(|e| anyhow::anyhow!("LOBPCG start on coarse level {l}: {e}"))?;
    let nc = csr.n();
    let params = ShiftInvertParams {
        nev: m,
        ncv: Some((2 * m + 1).min(nc)),
        sigma: 0.0,
        tol: 1e-6,
        max_iter: 300,
    };
    let pairs = shift_invert(
        nc,
        params,
        |x| chol.solve_in_place(x),
        |x, y| csr.mul_into(&csr.m, x, y),
    )?;
    log::debug!(
        "LOBPCG start: {m} eigenvectors of coarse level {l} ({nc} DOFs) in {:.2} s",
        t0.elapsed().as_secs_f64()
    );
    let mut start = Mat::<f64>::zeros(n, m);
    for (j, v) in pairs.vectors.iter().enumerate().take(m) {
        let mut cur = v.clone();
        for below in (0..l).rev() {
            let p = &hier.prolongations[below];
            let mut fine = vec![0.0; 3 * hier.grids[below].n_nodes()];
            let mask = if below == 0 {
                &hier.fine.free
            } else {
                &hier.active[below - 1]
            };
            p.prolong_add(&cur, &mut fine, Some(mask));
            cur = fine;
        }
        start.col_as_slice_mut(j).copy_from_slice(&cur);
    }
    Ok(start)
}

/// The `k` lowest eigenpairs of the hierarchy's fine K and M.
///
/// The basis of each Rayleigh-Ritz step is S = [X, P, W], kept
/// M-orthonormal (Hetmaniuk & Lehoucq 2006; Duersch et al. 2018): X and P
/// come out of the previous step as S times orthonormal coefficients (P's
/// orthogonalized against X's in that small space), so only W has to be made
/// M-orthogonal to [X, P] on the long vectors, and the [X, P] block of
/// S^T K S is known from the small space.
pub fn lowest_modes(hier: Arc<MgHierarchy>, settings: LobpcgSettings) -> Result<Eigenpairs> {
    let LobpcgSettings {
        k,
        block,
        tol,
        max_iter,
    } = settings;
    let n = hier.fine.ndof();
    let n_free = hier.fine.free.iter().filter(|&&f| f).count();
    let m = block.max(k).min(n_free);
    if k == 0 || k > n_free {
        bail!("cannot compute {k} modes of a system with {n_free} free DOFs");
    }
    let t_start = Instant::now();
    let prec = MgSolver::single_precision(hier.clone(), 1.0, 0.0, 1e-8, 1)?;
    log::debug!("LOBPCG: V-cycle set up in {:.2} s", prec.setup_seconds);
    let fine = &hier.fine;
    let mass: Vec<f64> = (0..n)
        .map(|d| if fine.free[d] { fine.mass[d] } else { 0.0 })
        .collect();
    let mut times = PhaseTimes::default();
    // Columns are independent: applied in parallel (each apply is itself
    // parallel, and its bits do not depend on the threads).
    let apply_k_into = |x: MatRef<'_, f64>, y: &mut Mat<f64>| {
        reshape(y, n, x.ncols());
        par_columns(y)
            .enumerate()
            .for_each(|(j, yj)| fine.apply(1.0, 0.0, column(x, j), yj));
    };
    let apply_k = |x: MatRef<'_, f64>| -> Mat<f64> {
        let mut y = Mat::<f64>::new();
        apply_k_into(x, &mut y);
        y
    };
    // Initial Rayleigh-Ritz.
    let x0 = coarse_start(&hier, m)?;
    let q = svqb(x0.as_ref(), &mass, 1e-14)?;
    let x1 = combine(&[(x0.as_ref(), q.as_ref())]);
    drop(x0);
    let kx1 = apply_k(x1.as_ref());
    let (vals, vecs) = sym_eig(&to_na(&gram(x1.as_ref(), kx1.as_ref())));
    let c = from_na(&vecs.columns(0, m.min(vecs.ncols())).into_owned());
    // [X, P] side by side: X the first nx columns.
    let mut xp = combine(&[(x1.as_ref(), c.as_ref())]);
    let mut kxp = combine(&[(kx1.as_ref(), c.as_ref())]);
    drop((x1, kx1));
    let nx = xp.ncols();
    let mut lambda: Vec<f64> = vals[..nx].to_vec();
    if nx < k {
        bail!(
            "LOBPCG: the start block spans only {nx} directions, fewer than the {k} modes asked for"
        );
    }
    times.start = t_start.elapsed().as_secs_f64();
    // [X, P]^T K [X, P], from the small space.
    let mut h_xp = nalgebra::DMatrix::from_diagonal(&nalgebra::DVector::from_vec(lambda.clone()));
    // K X and K P are carried along the basis updates, and only K W is
    // applied; both are rebuilt every REFRESH iterations and before
    // convergence is accepted (the carried ones drift by rounding, and
    // residuals near 1e-9 then stall).
    const REFRESH: usize = 6;
    let mut applications = 0usize;
    let mut iterations = 0usize;
    let mut fresh = true;
    let mut since_refresh = 0usize;
    // Convergence was seen on carried images: check it on fresh ones.
    let mut confirm = false;
    let mut residuals: Vec<f64>;
    // Work blocks kept across iterations (see `reshape`).
    let (mut r, mut w, mut w_orth, mut kw) = (Mat::new(), Mat::new(), Mat::new(), Mat::new());
    let (mut xp_next, mut kxp_next) = (Mat::new(), Mat::new());
    loop {
        if (since_refresh >= REFRESH || confirm) && !fresh {
            timed(&mut times.apply, || apply_k_into(xp.as_ref(), &mut kxp));
            h_xp = to_na(&timed(&mut times.rayleigh_ritz, || {
                gram(xp.as_ref(), kxp.as_ref())
            }));
            fresh = true;
            since_refresh = 0;
            confirm = false;
        }
        let np = xp.ncols() - nx;
        let lambda_ref = lambda.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        reshape(&mut r, n, nx);
        residuals = timed(&mut times.residuals, || {
            par_columns(&mut r)
                .enumerate()
                .map(|(j, rj)| {
                    let (kxj, xj) = (column(kxp.as_ref(), j), column(xp.as_ref(), j));
                    let mut mx2 = 0.0;
                    for (((r, a), x), mi) in rj.iter_mut().zip(kxj).zip(xj).zip(&mass) {
                        let mxi = mi * x;
                        *r = a - lambda[j] * mxi;
                        mx2 += mxi * mxi;
                    }
                    let num = super::dot(rj, rj).sqrt();
                    let den = super::dot(kxj, kxj)
                        .sqrt()
                        .max(lambda_ref * mx2.sqrt())
                        .max(f64::MIN_POSITIVE);
                    num / den
                })
                .collect()
        });
        let active: Vec<usize> = (0..nx).filter(|&j| residuals[j] > tol).collect();
        log::debug!(
            "LOBPCG iteration {iterations}: {} active vectors, largest residual of the wanted {:.2e}",
            active.len(),
            residuals[..k].iter().fold(0.0f64, |a, &v| a.max(v))
        );
        if active.iter().all(|&j| j >= k) {
            if fresh {
                break;
            }
            confirm = true;
            continue;
        }
        if iterations >= max_iter {
            let worst = residuals[..k].iter().fold(0.0f64, |a, &v| a.max(v));
            return Err(Failure::new("LOBPCG did not converge: after ")
                .setting(Setting::MaxIter)
                .text(format!(
                    " {max_iter} iterations the largest residual of the {k} wanted modes is {worst:.2e} ("
                ))
                .setting(Setting::Tol)
                .text(format!(" {tol:.1e}); raise "))
                .setting(Setting::MaxIter)
                .text(", or use ")
                .setting(Setting::DirectSolver)
                .text(format!(
                    " if the system is small enough to factor ({n_free} free DOFs)"
                ))
                .into());
        }
        iterations += 1;
        since_refresh += 1;
        fresh = false;
        // W = T R on the active columns, one V-cycle each, in parallel.
        reshape(&mut w, n, active.len());
        timed(&mut times.precondition, || {
            par_columns(&mut w)
                .zip(active.par_iter())
                .for_each(|(wc, &j)| prec.precondition(column(r.as_ref(), j), wc))
        });
        applications += active.len();
        // W M-orthogonal to [X, P] (classical Gram-Schmidt twice), then
        // M-orthonormal by SVQB.
        timed(&mut times.orthogonalize, || -> Result<()> {
            for _ in 0..2 {
                let c = mgram(xp.as_ref(), &mass, w.as_ref());
                subtract_times(&mut w, xp.as_ref(), &c);
            }
            let q = svqb(w.as_ref(), &mass, 1e-14)?;
            combine_into(&mut w_orth, &[(w.as_ref(), q.as_ref())]);
            Ok(())
        })?;
        std::mem::swap(&mut w, &mut w_orth);
        timed(&mut times.apply, || apply_k_into(w.as_ref(), &mut kw));
        // Rayleigh-Ritz on S = [X, P, W].
        let nw = w.ncols();
        let nxp = nx + np;
        let s = nxp + nw;
        let (h, vals, vecs) = timed(&mut times.rayleigh_ritz, || {
            let hs = to_na(&gram(xp.as_ref(), kw.as_ref()));
            let hww = to_na(&gram(w.as_ref(), kw.as_ref()));
            let h = nalgebra::DMatrix::from_fn(s, s, |i, j| match (i < nxp, j < nxp) {
                (true, true) => h_xp[(i, j)],
                (true, false) => hs[(i, j - nxp)],
                (false, true) => hs[(j, i - nxp)],
                (false, false) => hww[(i - nxp, j - nxp)],
            });
            let (vals, vecs) = sym_eig(&h);
            (h, vals, vecs)
        });
        let cx = vecs.columns(0, nx).into_owned();
        // P: the new active vectors' component in [P, W], made orthonormal
        // to X's coefficients (twice) and among itself in the small space.
        let mut y = nalgebra::DMatrix::from_fn(s, active.len(), |i, c| {
            if i < nx {
                0.0
            } else {
                vecs[(i, active[c])]
            }
        });
        let before: Vec<f64> = y.column_iter().map(|c| c.norm()).collect();
        for _ in 0..2 {
            let proj = cx.transpose() * &y;
            y -= &cx * proj;
        }
        for (c, b) in before.iter().enumerate() {
            // A column left with nothing outside X (to rounding) is dropped.
            if y.column(c).norm() <= 1e-12 * b {
                y.column_mut(c).fill(0.0);
            }
        }
        let y = if y.ncols() > 0 && y.iter().any(|v| *v != 0.0) {
            &y * svqb_of_gram(&(y.transpose() * &y), 1e-14)?
        } else {
            nalgebra::DMatrix::zeros(s, 0)
        };
        let coef = nalgebra::DMatrix::from_fn(s, nx + y.ncols(), |i, j| {
            if j < nx {
                cx[(i, j)]
            } else {
                y[(i, j - nx)]
            }
        });
        h_xp = coef.transpose() * &h * &coef;
        let coef = from_na(&coef);
        let (c_xp, c_w) = coef.as_ref().split_at_row(nxp);
        timed(&mut times.update, || {
            rayon::join(
                || combine_into(&mut xp_next, &[(xp.as_ref(), c_xp), (w.as_ref(), c_w)]),
                || combine_into(&mut kxp_next, &[(kxp.as_ref(), c_xp), (kw.as_ref(), c_w)]),
            )
        });
        std::mem::swap(&mut xp, &mut xp_next);
        std::mem::swap(&mut kxp, &mut kxp_next);
        lambda = vals[..nx].to_vec();
    }
    log::debug!(
        "LOBPCG time, s: setup and start {:.2}, preconditioner {:.2}, K applies {:.2}, residuals {:.2}, orthogonalization {:.2}, Rayleigh-Ritz {:.2}, basis update {:.2}",
        times.start,
        times.precondition,
        times.apply,
        times.residuals,
        times.orthogonalize,
        times.rayleigh_ritz,
        times.update
    );
    let vectors = (0..k).map(|j| column(xp.as_ref(), j).to_vec()).collect();
    Ok(Eigenpairs {
        values: lambda[..k].to_vec(),
        vectors,
        residuals: residuals[..k].to_vec(),
        iterations,
        preconditioner_applications: applications,
    })
}
