//! A small safe wrapper of ARPACK's symmetric reverse-communication solver
//! (`dsaupd`/`dseupd`, arpack-ng's ISO C binding) for the generalized problem
//! A x = lambda B x in shift-invert mode (bmat = 'G', mode 3):
//! OP = (A - sigma B)^-1 B, so the eigenvalues nearest sigma converge first.
//!
//! ARPACK keeps state in Fortran SAVE variables and is not reentrant: every
//! call is serialized by a process-wide lock.

use std::os::raw::c_int;
use std::sync::Mutex;

use anyhow::{anyhow, bail, Result};

use crate::advice::{Failure, Setting::*};

static ARPACK_LOCK: Mutex<()> = Mutex::new(());

/// Settings of one shift-invert solve.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ShiftInvertParams {
    /// Number of eigenpairs wanted.
    pub nev: usize,
    /// Lanczos basis size (default `max(2 nev + 1, 20)`, capped at n).
    pub ncv: Option<usize>,
    /// The shift sigma.
    pub sigma: f64,
    /// Relative accuracy of the Ritz values (0 = machine precision).
    pub tol: f64,
    /// Maximum implicit restarts.
    pub max_iter: usize,
}

/// Converged eigenpairs, ascending eigenvalue.
#[derive(Debug, Clone, PartialEq)]
pub struct EigenPairs {
    pub values: Vec<f64>,
    /// One eigenvector per row, each of length n (B-orthonormal).
    pub vectors: Vec<Vec<f64>>,
    /// Implicit restarts taken.
    pub iterations: usize,
    /// OP x applications.
    pub operations: usize,
    /// ncv used.
    pub ncv: usize,
}

/// Meaning of a dsaupd info code, with advice naming the settings.
pub fn dsaupd_failure(info: i32, ncv: usize, max_iter: usize) -> Failure {
    let head = |text: &str| Failure::new(format!("ARPACK dsaupd info {info}: {text}"));
    match info {
        1 => head(&format!(
            "maximum number of iterations ({max_iter}) reached before all wanted eigenvalues converged; raise "
        ))
        .setting(MaxIter)
        .text(", raise ")
        .setting(Ncv)
        .text(format!(" (now {ncv}), or loosen "))
        .setting(Tol),
        3 => head("no shifts could be applied during an implicit restart; raise ")
            .setting(Ncv)
            .text(format!(" (now {ncv}) relative to the number of modes")),
        -1 => head("the problem size must be positive (no free DOFs)"),
        -2 => head("the number of modes must be positive"),
        -3 => head(&format!("ncv ({ncv}) must be greater than the number of modes and at most the number of free DOFs; ask for fewer modes or change "))
            .setting(Ncv),
        -4 => head("the maximum number of iterations must be positive (")
            .setting(MaxIter)
            .text(")"),
        -7 => head("workspace too small (internal error)"),
        -8 => head("the LAPACK tridiagonal eigen solve failed; try another ")
            .setting(Sigma)
            .text(" or a larger ")
            .setting(Ncv),
        -9 => head("the starting vector is zero"),
        -9999 => head("could not build a Lanczos factorization; try another ")
            .setting(Sigma)
            .text(" or a larger ")
            .setting(Ncv)
            .text(format!(" (now {ncv})")),
        _ => head("invalid parameter (internal error)"),
    }
}

/// Meaning of a dseupd info code, with advice naming the settings.
pub fn dseupd_failure(info: i32) -> Failure {
    let head = |text: &str| Failure::new(format!("ARPACK dseupd info {info}: {text}"));
    match info {
        -14 => head("no eigenvalue converged to the requested accuracy; raise ")
            .setting(MaxIter)
            .text(" or ")
            .setting(Ncv)
            .text(", or loosen ")
            .setting(Tol),
        -17 => {
            head("the number of converged Ritz values changed between dsaupd and dseupd; loosen ")
                .setting(Tol)
                .text(" or change ")
                .setting(Ncv)
        }
        -8 => head("the LAPACK tridiagonal eigen solve failed; try another ").setting(Sigma),
        -9 => head("the LAPACK dsteqr eigen solve failed; try another ").setting(Sigma),
        _ => head("invalid parameter (internal error)"),
    }
}

/// Deterministic starting vector (a fixed pseudo-random sequence, so no
/// wanted mode is orthogonal to it by symmetry).
pub fn starting_vector(n: usize) -> Vec<f64> {
    crate::mg::pseudo_random(n, 0x9E37_79B9_7F4A_7C15)
}

/// Solve A x = lambda B x for the `nev` eigenvalues nearest `sigma`.
///
/// - `shifted_solve(x)` overwrites x with (A - sigma B)^-1 x;
/// - `apply_b(x, y)` writes y = B x.
pub fn shift_invert<S, Bm>(
    n: usize,
    params: ShiftInvertParams,
    mut shifted_solve: S,
    mut apply_b: Bm,
) -> Result<EigenPairs>
where
    S: FnMut(&mut [f64]),
    Bm: FnMut(&[f64], &mut [f64]),
{
    let nev = params.nev;
    if n == 0 {
        bail!("no free DOFs: nothing to compute modes of");
    }
    if nev == 0 {
        bail!("the number of modes must be at least 1");
    }
    if nev >= n {
        bail!(
            "asked for {nev} modes but the problem has only {n} free DOFs: ask for at most {}",
            n - 1
        );
    }
    let ncv = params.ncv.unwrap_or((2 * nev + 1).max(20)).min(n);
    if ncv <= nev {
        bail!("ncv ({ncv}) must exceed the number of modes ({nev})");
    }
    if n > c_int::MAX as usize / ncv.max(3) {
        bail!("problem too large for ARPACK's 32-bit indices ({n} DOFs)");
    }
    let _guard = ARPACK_LOCK
        .lock()
        .map_err(|_| anyhow!("ARPACK lock poisoned"))?;
    let bmat = c"G".as_ptr();
    let which = c"LM".as_ptr();
    let mut ido: c_int = 0;
    let mut info: c_int = 1; // use `resid` as the starting vector
    let mut resid = starting_vector(n);
    let mut v = vec![0.0f64; n * ncv];
    let mut iparam = [0 as c_int; 11];
    iparam[0] = 1; // exact shifts
    iparam[2] = params.max_iter.min(c_int::MAX as usize) as c_int;
    iparam[6] = 3; // shift-invert mode
    let mut ipntr = [0 as c_int; 14];
    let mut workd = vec![0.0f64; 3 * n];
    let lworkl = ncv * (ncv + 8);
    let mut workl = vec![0.0f64; lworkl];
    let mut tmp = vec![0.0f64; n];
    let nn = n as c_int;
    loop {
        // SAFETY: every array has the length ARPACK documents for these
        // n, ncv, lworkl; the strings are NUL-terminated.
        unsafe {
            arpack_ng_sys::dsaupd_c(
                &mut ido,
                bmat,
                nn,
                which,
                nev as c_int,
                params.tol,
                resid.as_mut_ptr(),
                ncv as c_int,
                v.as_mut_ptr(),
                nn,
                iparam.as_mut_ptr(),
                ipntr.as_mut_ptr(),
                workd.as_mut_ptr(),
                workl.as_mut_ptr(),
                lworkl as c_int,
                &mut info,
            );
        }
        let slot = |k: usize| -> Result<usize> {
            let p = ipntr[k] as isize - 1;
            if p < 0 || p as usize + n > 3 * n {
                bail!("ARPACK returned an invalid work pointer (internal error)");
            }
            Ok(p as usize)
        };
        match ido {
            -1 => {
                // y = (A - sigma B)^-1 B x
                let (x, y) = (slot(0)?, slot(1)?);
                apply_b(&workd[x..x + n], &mut tmp);
                shifted_solve(&mut tmp);
                workd[y..y + n].copy_from_slice(&tmp);
            }
            1 => {
                // B x is already at ipntr[2].
                let (bx, y) = (slot(2)?, slot(1)?);
                tmp.copy_from_slice(&workd[bx..bx + n]);
                shifted_solve(&mut tmp);
                workd[y..y + n].copy_from_slice(&tmp);
            }
            2 => {
                let (x, y) = (slot(0)?, slot(1)?);
                apply_b(&workd[x..x + n], &mut tmp);
                workd[y..y + n].copy_from_slice(&tmp);
            }
            99 => break,
            other => bail!("ARPACK requested unsupported operation ido = {other} (internal error)"),
        }
    }
    if info != 0 {
        return Err(dsaupd_failure(info, ncv, params.max_iter).into());
    }
    let iterations = iparam[2].max(0) as usize;
    let operations = iparam[8].max(0) as usize;
    let select = vec![0 as c_int; ncv];
    let mut d = vec![0.0f64; nev];
    let mut z = vec![0.0f64; n * nev];
    let howmny = c"A".as_ptr();
    let mut info2: c_int = 0;
    // SAFETY: as above; z is n x nev, d has nev entries, select ncv.
    unsafe {
        arpack_ng_sys::dseupd_c(
            1,
            howmny,
            select.as_ptr(),
            d.as_mut_ptr(),
            z.as_mut_ptr(),
            nn,
            params.sigma,
            bmat,
            nn,
            which,
            nev as c_int,
            params.tol,
            resid.as_mut_ptr(),
            ncv as c_int,
            v.as_mut_ptr(),
            nn,
            iparam.as_mut_ptr(),
            ipntr.as_mut_ptr(),
            workd.as_mut_ptr(),
            workl.as_mut_ptr(),
            lworkl as c_int,
            &mut info2,
        );
    }
    if info2 != 0 {
        return Err(dseupd_failure(info2).into());
    }
    let nconv = (iparam[4].max(0) as usize).min(nev);
    if nconv < nev {
        return Err(Failure::new(format!(
            "ARPACK converged only {nconv} of {nev} modes; raise "
        ))
        .setting(MaxIter)
        .text(format!(" (now {}) or ", params.max_iter))
        .setting(Ncv)
        .text(format!(" (now {ncv}), or loosen "))
        .setting(Tol)
        .into());
    }
    let mut order: Vec<usize> = (0..nev).collect();
    order.sort_by(|&a, &b| d[a].total_cmp(&d[b]));
    Ok(EigenPairs {
        values: order.iter().map(|&i| d[i]).collect(),
        vectors: order
            .iter()
            .map(|&i| z[i * n..(i + 1) * n].to_vec())
            .collect(),
        iterations,
        operations,
        ncv,
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::{DMatrix, DVector};

    /// A random-ish SPD tridiagonal-plus A and a diagonal SPD B.
    fn problem(n: usize) -> (DMatrix<f64>, DVector<f64>) {
        let mut a = DMatrix::zeros(n, n);
        for i in 0..n {
            a[(i, i)] = 2.0 + (i % 5) as f64 * 0.1;
            if i + 1 < n {
                a[(i, i + 1)] = -1.0;
                a[(i + 1, i)] = -1.0;
            }
            if i + 3 < n {
                a[(i, i + 3)] = 0.05;
                a[(i + 3, i)] = 0.05;
            }
        }
        let b = DVector::from_fn(n, |i, _| 1.0 + (i % 3) as f64 * 0.5);
        (a, b)
    }

    /// Reference: eigenvalues of B^-1/2 A B^-1/2, ascending.
    fn reference(a: &DMatrix<f64>, b: &DVector<f64>) -> Vec<f64> {
        let n = b.len();
        let s = DMatrix::from_fn(n, n, |i, j| a[(i, j)] / (b[i] * b[j]).sqrt());
        let mut ev: Vec<f64> = s.symmetric_eigen().eigenvalues.iter().copied().collect();
        ev.sort_by(|x, y| x.total_cmp(y));
        ev
    }

    fn solve(a: &DMatrix<f64>, b: &DVector<f64>, sigma: f64, nev: usize) -> EigenPairs {
        let n = b.len();
        let shifted = a - DMatrix::from_diagonal(b) * sigma;
        let chol = shifted.cholesky().unwrap();
        let params = ShiftInvertParams {
            nev,
            ncv: None,
            sigma,
            tol: 0.0,
            max_iter: 300,
        };
        shift_invert(
            n,
            params,
            |x| {
                let y = chol.solve(&DVector::from_column_slice(x));
                x.copy_from_slice(y.as_slice());
            },
            |x, y| {
                for i in 0..n {
                    y[i] = b[i] * x[i];
                }
            },
        )
        .unwrap()
    }

    #[test]
    fn matches_dense_generalized_eigenvalues() {
        let (a, b) = problem(120);
        let ev = reference(&a, &b);
        let got = solve(&a, &b, 0.0, 6);
        for i in 0..6 {
            assert!(
                (got.values[i] - ev[i]).abs() < 1e-10 * ev[i],
                "{i}: {} vs {}",
                got.values[i],
                ev[i]
            );
        }
        // B-orthonormal vectors with small residuals.
        for i in 0..6 {
            let x = DVector::from_column_slice(&got.vectors[i]);
            let r = &a * &x - x.component_mul(&b) * got.values[i];
            assert!(r.norm() < 1e-9 * (&a * &x).norm());
            for j in 0..6 {
                let y = DVector::from_column_slice(&got.vectors[j]);
                let bij: f64 = x.component_mul(&b).dot(&y);
                let want = if i == j { 1.0 } else { 0.0 };
                assert!((bij - want).abs() < 1e-10, "({i},{j}) {bij}");
            }
        }
        assert!(got.operations > 0);
    }

    #[test]
    fn interior_shift_finds_nearest_eigenvalues() {
        let (a, b) = problem(80);
        let ev = reference(&a, &b);
        // Shift below the spectrum but not at zero: same lowest eigenvalues.
        let got = solve(&a, &b, -0.01, 4);
        for i in 0..4 {
            assert!((got.values[i] - ev[i]).abs() < 1e-10 * ev[i]);
        }
    }

    #[test]
    fn too_many_modes_is_a_clear_error() {
        let params = ShiftInvertParams {
            nev: 10,
            ncv: None,
            sigma: 0.0,
            tol: 0.0,
            max_iter: 10,
        };
        let err = shift_invert(5, params, |_| {}, |x, y| y.copy_from_slice(x))
            .unwrap_err()
            .to_string();
        assert!(err.contains("only 5 free DOFs"), "{err}");
    }

    #[test]
    fn info_codes_have_advice() {
        use crate::advice::Setting;
        assert_eq!(dsaupd_failure(1, 20, 300).settings(), [MaxIter, Ncv, Tol]);
        assert!(dsaupd_failure(1, 20, 300)
            .to_string()
            .contains("raise max_iter"));
        assert_eq!(dsaupd_failure(3, 20, 300).settings(), [Ncv]);
        assert_eq!(dseupd_failure(-14).settings(), [MaxIter, Ncv, Tol]);
        let flags = |s: Setting| format!("--{}", s.name().replace('_', "-"));
        assert!(dsaupd_failure(1, 20, 300)
            .render(flags)
            .contains("raise --max-iter, raise --ncv (now 20)"));
    }
}
