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

use std::sync::Arc;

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

/// A^T B: sequential products of fixed row chunks, summed in order (the
/// same bits for any thread count).
fn gram(a: &Mat<f64>, b: &Mat<f64>) -> Mat<f64> {
    let n = a.nrows();
    let parts: Vec<Mat<f64>> = (0..n.div_ceil(GEMM_ROWS).max(1))
        .into_par_iter()
        .map(|c| {
            let r0 = (c * GEMM_ROWS).min(n);
            let rows = GEMM_ROWS.min(n - r0);
            let mut g = Mat::<f64>::zeros(a.ncols(), b.ncols());
            matmul(
                g.as_mut(),
                Accum::Replace,
                a.subrows(r0, rows).transpose(),
                b.subrows(r0, rows),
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

/// out (+)= alpha A C by halves of the rows in parallel, each output row
/// computed by one sequential GEMM.
fn rows_times(
    out: MatMut<'_, f64>,
    accum: Accum,
    a: MatRef<'_, f64>,
    c: MatRef<'_, f64>,
    alpha: f64,
) {
    if out.nrows() <= GEMM_ROWS {
        matmul(out, accum, a, c, alpha, Par::Seq);
        return;
    }
    let mid = (out.nrows() / 2).div_ceil(GEMM_ROWS) * GEMM_ROWS;
    let (top, bottom) = out.split_at_row_mut(mid);
    let (a_top, a_bottom) = a.split_at_row(mid);
    rayon::join(
        || rows_times(top, accum, a_top, c, alpha),
        || rows_times(bottom, accum, a_bottom, c, alpha),
    );
}

/// A C.
fn times(a: &Mat<f64>, c: &Mat<f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(a.nrows(), c.ncols());
    rows_times(out.as_mut(), Accum::Replace, a.as_ref(), c.as_ref(), 1.0);
    out
}

/// A -= B C.
fn subtract_times(a: &mut Mat<f64>, b: &Mat<f64>, c: &Mat<f64>) {
    rows_times(a.as_mut(), Accum::Add, b.as_ref(), c.as_ref(), -1.0);
}

/// A += B C.
fn add_times(a: &mut Mat<f64>, b: &Mat<f64>, c: &Mat<f64>) {
    rows_times(a.as_mut(), Accum::Add, b.as_ref(), c.as_ref(), 1.0);
}

/// Columns side by side.
fn hcat(blocks: &[&Mat<f64>]) -> Mat<f64> {
    let n = blocks[0].nrows();
    let q: usize = blocks.iter().map(|b| b.ncols()).sum();
    let mut out = Mat::<f64>::zeros(n, q);
    let mut j = 0;
    for b in blocks {
        for c in 0..b.ncols() {
            out.col_as_slice_mut(j).copy_from_slice(b.col_as_slice(c));
            j += 1;
        }
    }
    out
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

/// Columns scaled row-wise by the lumped mass.
fn mass_times(mass: &[f64], s: &Mat<f64>) -> Mat<f64> {
    let mut out = Mat::<f64>::zeros(s.nrows(), s.ncols());
    for j in 0..s.ncols() {
        out.col_as_slice_mut(j)
            .par_iter_mut()
            .zip(s.col_as_slice(j).par_iter().zip(mass.par_iter()))
            .for_each(|(o, (x, m))| *o = x * m);
    }
    out
}

/// SVQB: a transform Q with (S Q)^T M (S Q) = I, dropping directions whose
/// scaled Gram eigenvalue is below `drop` of the largest.
fn svqb(s: &Mat<f64>, mass: &[f64], drop: f64) -> Result<Mat<f64>> {
    let g = to_na(&gram(s, &mass_times(mass, s)));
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
    let out = nalgebra::DMatrix::from_fn(q, keep.len(), |i, c| {
        d[i] * vecs[(i, keep[c])] / vals[keep[c]].sqrt()
    });
    Ok(from_na(&out))
}

/// Start vectors: the lowest `m` eigenvectors of a Galerkin coarse level,
/// prolonged to the fine level; pseudo-random vectors without one.
fn coarse_start(hier: &MgHierarchy, m: usize) -> Result<Mat<f64>> {
    let n = hier.fine.ndof();
    // The finest coarse level small enough to factor at once.
    let level = (1..hier.n_levels())
        .find(|&l| 3 * hier.grids[l].n_nodes() <= 60_000 && 3 * hier.grids[l].n_nodes() > 4 * m);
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
    let prec = MgSolver::new(hier.clone(), 1.0, 0.0, 1e-8, 1)?;
    let fine = &hier.fine;
    let mass: Vec<f64> = (0..n)
        .map(|d| if fine.free[d] { fine.mass[d] } else { 0.0 })
        .collect();
    let apply_k = |x: &Mat<f64>| -> Mat<f64> {
        let mut y = Mat::<f64>::zeros(n, x.ncols());
        for j in 0..x.ncols() {
            fine.apply(1.0, 0.0, x.col_as_slice(j), y.col_as_slice_mut(j));
        }
        y
    };
    // Initial Rayleigh-Ritz.
    let x0 = coarse_start(&hier, m)?;
    let q = svqb(&x0, &mass, 1e-14)?;
    let mut x = times(&x0, &q);
    drop(x0);
    let mut kx = apply_k(&x);
    let (vals, vecs) = sym_eig(&to_na(&gram(&x, &kx)));
    let c = from_na(&vecs.columns(0, m.min(vecs.ncols())).into_owned());
    x = times(&x, &c);
    kx = times(&kx, &c);
    let mut lambda: Vec<f64> = vals[..x.ncols()].to_vec();
    if x.ncols() < k {
        bail!(
            "LOBPCG: the start block spans only {} directions, fewer than the {k} modes asked for",
            x.ncols()
        );
    }
    // K X and K P are carried along the basis updates, and only K W is
    // applied; K X is rebuilt every REFRESH iterations and before
    // convergence is accepted (the carried one drifts by rounding, and
    // residuals near 1e-9 then stall).
    const REFRESH: usize = 6;
    let mut p: Option<(Mat<f64>, Mat<f64>)> = None;
    let mut applications = 0usize;
    let mut iterations = 0usize;
    let mut fresh = true;
    let mut since_refresh = 0usize;
    let mut residuals;
    loop {
        if since_refresh >= REFRESH && !fresh {
            kx = apply_k(&x);
            fresh = true;
            since_refresh = 0;
        }
        let mx = mass_times(&mass, &x);
        let mut r = Mat::<f64>::zeros(n, x.ncols());
        let lambda_ref = lambda.iter().fold(0.0f64, |a, v| a.max(v.abs()));
        residuals = Vec::with_capacity(x.ncols());
        for j in 0..x.ncols() {
            let (kxj, mxj) = (kx.col_as_slice(j), mx.col_as_slice(j));
            let rj = r.col_as_slice_mut(j);
            rj.par_iter_mut()
                .zip(kxj.par_iter().zip(mxj.par_iter()))
                .for_each(|(r, (a, b))| *r = a - lambda[j] * b);
            let num = super::dot(rj, rj).sqrt();
            let den = super::dot(kxj, kxj)
                .sqrt()
                .max(lambda_ref * super::dot(mxj, mxj).sqrt())
                .max(f64::MIN_POSITIVE);
            residuals.push(num / den);
        }
        let active: Vec<usize> = (0..x.ncols()).filter(|&j| residuals[j] > tol).collect();
        log::debug!(
            "LOBPCG iteration {iterations}: {} active vectors, largest residual of the wanted {:.2e}",
            active.len(),
            residuals[..k].iter().fold(0.0f64, |a, &v| a.max(v))
        );
        if active.iter().all(|&j| j >= k) {
            if fresh {
                break;
            }
            // Confirm with a K X applied afresh.
            kx = apply_k(&x);
            fresh = true;
            since_refresh = 0;
            continue;
        }
        if iterations >= max_iter {
            let worst = residuals[..k].iter().fold(0.0f64, |a, &v| a.max(v));
            bail!(
                "LOBPCG did not converge: after --max-iter {max_iter} iterations the largest residual of the {k} wanted modes is {worst:.2e} (--tol {tol:.1e}); raise --max-iter, or use --solver direct if the system is small enough to factor ({n_free} free DOFs)"
            );
        }
        iterations += 1;
        since_refresh += 1;
        fresh = false;
        // W = T R on the active columns.
        let mut w = Mat::<f64>::zeros(n, active.len());
        for (c, &j) in active.iter().enumerate() {
            prec.precondition(r.col_as_slice(j), w.col_as_slice_mut(c));
            applications += 1;
        }
        drop(r);
        let kw = apply_k(&w);
        // [W, P] M-orthogonal to X (twice, for rounding), then
        // M-orthonormal among themselves: X stays as accurate as it is.
        // Their K images follow each transform.
        let (mut b, mut kb) = match p.take() {
            Some((pp, kpp)) => {
                let pair = (hcat(&[&w, &pp]), hcat(&[&kw, &kpp]));
                drop((w, kw));
                pair
            }
            None => (w, kw),
        };
        for _ in 0..2 {
            let c = gram(&mx, &b);
            subtract_times(&mut b, &x, &c);
            subtract_times(&mut kb, &kx, &c);
        }
        let q = svqb(&b, &mass, 1e-14)?;
        let b = times(&b, &q);
        let kb = times(&kb, &q);
        // Rayleigh-Ritz on [X, B] by blocks (no copy of the n x 3m basis).
        drop(mx);
        let (nx, nb) = (x.ncols(), b.ncols());
        let hxx = to_na(&gram(&x, &kx));
        let hxb = to_na(&gram(&x, &kb));
        let hbb = to_na(&gram(&b, &kb));
        let h = nalgebra::DMatrix::from_fn(nx + nb, nx + nb, |i, j| match (i < nx, j < nx) {
            (true, true) => hxx[(i, j)],
            (true, false) => hxb[(i, j - nx)],
            (false, true) => hxb[(j, i - nx)],
            (false, false) => hbb[(i - nx, j - nx)],
        });
        let (vals, vecs) = sym_eig(&h);
        let mm = nx.min(vecs.ncols());
        let cx = Mat::from_fn(nx, mm, |i, j| vecs[(i, j)]);
        let cb_all = Mat::from_fn(nb, mm, |i, j| vecs[(nx + i, j)]);
        // P: the new vectors' component in [W, P], on the active columns.
        let cb = Mat::from_fn(nb, active.len(), |i, col| cb_all[(i, active[col])]);
        let mut x_new = times(&x, &cx);
        add_times(&mut x_new, &b, &cb_all);
        let mut kx_new = times(&kx, &cx);
        add_times(&mut kx_new, &kb, &cb_all);
        p = Some((times(&b, &cb), times(&kb, &cb)));
        x = x_new;
        kx = kx_new;
        lambda = vals[..mm].to_vec();
    }
    let vectors = (0..k).map(|j| x.col_as_slice(j).to_vec()).collect();
    Ok(Eigenpairs {
        values: lambda[..k].to_vec(),
        vectors,
        residuals: residuals[..k].to_vec(),
        iterations,
        preconditioner_applications: applications,
    })
}
