//! The paper's modified midpoint method (eqs. 10-13, Gragg's method).

use super::*;

/// One step of the modified midpoint method (eqs. 10-13) on (x, v):
/// z0 = y, z1 = z0 + h f(z0), z_{q+1} = z_{q-1} + 2 h f(z_q),
/// y(t + dt) = (z_n + z_{n-1} + h f(z_n)) / 2.
pub(super) fn midpoint_step(
    model: &Model,
    st: &mut State,
    dt: f64,
    n_sub: usize,
    scratch: &mut Scratch,
) {
    let n = st.x.len();
    let h = dt / n_sub as f64;
    let mut b = scratch.take(5, n);
    let [xp, vp, xc, vc, acc] = &mut b[..] else {
        unreachable!()
    };
    // z_{q-1} = (xp, vp), z_q = (xc, vc).
    xp.copy_from_slice(&st.x);
    vp.copy_from_slice(&st.v);
    model.accel_into(xp, vp, acc);
    for i in 0..n {
        for c in 0..3 {
            xc[i][c] = xp[i][c] + h * vp[i][c];
            vc[i][c] = vp[i][c] + h * acc[i][c];
        }
    }
    for _q in 1..n_sub {
        model.accel_into(xc, vc, acc);
        for i in 0..n {
            for c in 0..3 {
                let xn = xp[i][c] + 2.0 * h * vc[i][c];
                let vn = vp[i][c] + 2.0 * h * acc[i][c];
                xp[i][c] = xc[i][c];
                vp[i][c] = vc[i][c];
                xc[i][c] = xn;
                vc[i][c] = vn;
            }
        }
    }
    model.accel_into(xc, vc, acc);
    for i in 0..n {
        for c in 0..3 {
            st.x[i][c] = 0.5 * (xc[i][c] + xp[i][c] + h * vc[i][c]);
            st.v[i][c] = 0.5 * (vc[i][c] + vp[i][c] + h * acc[i][c]);
        }
    }
    scratch.give(b);
}
