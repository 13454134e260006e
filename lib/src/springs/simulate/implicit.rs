//! Linearly implicit (backward) Euler after Baraff and Witkin (1998): one
//! matrix-free Jacobi-preconditioned CG solve per step.

use super::*;

/// Per-spring Jacobian block J (symmetric, 6 entries xx yy zz xy xz yz) of
/// the force on a with respect to the position of b, with the compressive
/// geometric term clamped at zero.
pub(super) fn spring_jacobian(model: &Model, s: usize, x: &[V3]) -> [f64; 6] {
    let sys = model.sys;
    let [a, b] = sys.pairs[s];
    let d = sub(x[b as usize], x[a as usize]);
    let l = dot3(d, d).sqrt();
    let k = sys.stiffness[s];
    let u = d.map(|c| c / l);
    let g = (1.0 - sys.rest_length[s] / l).max(0.0);
    // k [u u^T + g (I - u u^T)] = k [(1 - g) u u^T + g I]
    let p = k * (1.0 - g);
    let q = k * g;
    [
        p * u[0] * u[0] + q,
        p * u[1] * u[1] + q,
        p * u[2] * u[2] + q,
        p * u[0] * u[1],
        p * u[0] * u[2],
        p * u[1] * u[2],
    ]
}

#[inline]
pub(super) fn jmul(j: &[f64; 6], w: V3) -> V3 {
    [
        j[0] * w[0] + j[3] * w[1] + j[4] * w[2],
        j[3] * w[0] + j[1] * w[1] + j[5] * w[2],
        j[4] * w[0] + j[5] * w[1] + j[2] * w[2],
    ]
}

/// out = G(u): per node, sum over springs of +-J (u_a - u_b) (= -K u).
pub(super) fn apply_g(
    model: &Model,
    jac: &[[f64; 6]],
    u: &[V3],
    wbuf: &mut Vec<V3>,
    out: &mut [V3],
) {
    let sys = model.sys;
    wbuf.resize(sys.pairs.len(), [0.0; 3]);
    let one = |s: usize| {
        let [a, b] = sys.pairs[s];
        jmul(&jac[s], sub(u[a as usize], u[b as usize]))
    };
    if model.parallel {
        wbuf.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, w) in chunk.iter_mut().enumerate() {
                    *w = one(c * CHUNK + k);
                }
            });
    } else {
        for (s, w) in wbuf.iter_mut().enumerate() {
            *w = one(s);
        }
    }
    model.gather_into(wbuf, out);
}

/// Deterministic dot product over node vectors (fixed chunks, ordered sum).
pub(super) fn dotv(a: &[V3], b: &[V3], parallel: bool) -> f64 {
    if parallel {
        let parts: Vec<f64> = a
            .par_chunks(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| dot3(*p, *q)).sum::<f64>())
            .collect();
        parts.iter().sum()
    } else {
        a.chunks(CHUNK)
            .zip(b.chunks(CHUNK))
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| dot3(*p, *q)).sum::<f64>())
            .sum()
    }
}

/// One linearly implicit Euler step; returns the CG iterations taken.
pub(super) fn implicit_step(
    model: &Model,
    st: &mut State,
    h: f64,
    settings: &SimSettings,
    scratch: &mut Scratch,
    step: usize,
) -> Result<usize> {
    let sys = model.sys;
    let n = st.x.len();
    let bdamp = sys.damping;
    let mut jac = std::mem::take(&mut scratch.jac);
    jac.resize(sys.pairs.len(), [0.0; 6]);
    if model.parallel {
        jac.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, j) in chunk.iter_mut().enumerate() {
                    *j = spring_jacobian(model, c * CHUNK + k, &st.x);
                }
            });
    } else {
        for (s, j) in jac.iter_mut().enumerate() {
            *j = spring_jacobian(model, s, &st.x);
        }
    }
    let mut b = scratch.take(7, n);
    let [rhs, dv, r, z, p, ap, wbuf] = &mut b[..] else {
        unreachable!()
    };
    // rhs = h (f + h K v) = h (f - h G(v)), f the total force.
    model.accel_into(&st.x, &st.v, r); // r = a = f / m
    apply_g(model, &jac, &st.v, wbuf, ap);
    let mut diag = vec![[0.0; 3]; n];
    for (s, [a, bb]) in sys.pairs.iter().enumerate() {
        let j = &jac[s];
        for node in [*a as usize, *bb as usize] {
            for c in 0..3 {
                diag[node][c] += h * h * j[c];
            }
        }
    }
    for i in 0..n {
        let m = sys.masses[i];
        for c in 0..3 {
            rhs[i][c] = if model.pinned[i] {
                0.0
            } else {
                h * (m * r[i][c] - h * ap[i][c])
            };
            diag[i][c] += m * (1.0 + h * bdamp);
        }
    }
    // PCG from zero.
    dv.fill([0.0; 3]);
    r.copy_from_slice(rhs);
    let par = model.parallel;
    let rhs_norm = dotv(rhs, rhs, par).sqrt();
    let mut its = 0;
    if rhs_norm > 0.0 {
        for i in 0..n {
            for c in 0..3 {
                z[i][c] = r[i][c] / diag[i][c];
            }
        }
        p.copy_from_slice(z);
        let mut rz = dotv(r, z, par);
        loop {
            if dotv(r, r, par).sqrt() <= settings.cg_tolerance * rhs_norm {
                break;
            }
            if its >= settings.cg_max_iterations {
                bail!(Failure::new(format!(
                    "implicit step {step}: conjugate gradients did not converge in {} iterations (relative residual {:.3e} > {:.1e}); reduce ",
                    settings.cg_max_iterations,
                    dotv(r, r, par).sqrt() / rhs_norm,
                    settings.cg_tolerance
                ))
                .setting(Setting::Field("dt")));
            }
            its += 1;
            apply_g(model, &jac, p, wbuf, ap);
            for i in 0..n {
                let m = sys.masses[i] * (1.0 + h * bdamp);
                for c in 0..3 {
                    ap[i][c] = if model.pinned[i] {
                        0.0
                    } else {
                        m * p[i][c] + h * h * ap[i][c]
                    };
                }
            }
            let pap = dotv(p, ap, par);
            if !(pap.is_finite() && pap > 0.0) {
                bail!(Failure::new(format!(
                    "implicit step {step}: system matrix not positive definite or non-finite (p.Ap = {pap:e}); reduce "
                ))
                .setting(Setting::Field("dt")));
            }
            let alpha = rz / pap;
            for i in 0..n {
                for c in 0..3 {
                    dv[i][c] += alpha * p[i][c];
                    r[i][c] -= alpha * ap[i][c];
                    z[i][c] = r[i][c] / diag[i][c];
                }
            }
            let rz_new = dotv(r, z, par);
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n {
                for c in 0..3 {
                    p[i][c] = z[i][c] + beta * p[i][c];
                }
            }
        }
    }
    for i in 0..n {
        for c in 0..3 {
            st.v[i][c] += dv[i][c];
            st.x[i][c] += h * st.v[i][c];
        }
    }
    scratch.give(b);
    scratch.jac = jac;
    Ok(its)
}
