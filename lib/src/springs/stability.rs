//! How fast a spring lattice can oscillate: the bound on omega_max^2 that
//! limits the time step of the explicit schemes.
//!
//! The tangent stiffness of one spring is k u u^T + k (1 - L/l) (I - u u^T)
//! (u the unit direction, l the length, L the rest length). Its eigenvalues
//! are k and k (1 - L/l) <= k, so for any deformation and any velocity
//! field w, w^T K(x) w <= sum_s k_s |w_a - w_b|^2 = w^T (L_k (x) I_3) w, with
//! L_k the lattice's weighted graph Laplacian (one row per node). Hence
//! omega_max^2 of M^-1 K(x) never exceeds lambda_max(M^-1 L_k), at rest or
//! deformed, stretched or compressed (compression only adds negative,
//! buckling, eigenvalues). Pinned nodes remove rows and columns, which
//! cannot raise it (interlacing).
//!
//! lambda_max(M^-1 L_k) is computed by Lanczos on M^-1/2 L_k M^-1/2 from a
//! pseudo-random start: its largest Ritz value theta converges from below,
//! until its residual |beta_m s_m| is below 1e-4 theta. On a lattice the top
//! of the spectrum is clustered, so theta + residual can still sit a few
//! 1e-5 below lambda_max (a test shows it); a 1 % margin covers that. The
//! result, capped by Gershgorin's bound max_i 2 sum_{s at i} k_s / m_i
//! (rigorous, but 1.3 to 2 times too high on a lattice, as an interior node
//! cannot move against all 26 neighbours at once), is what the schemes use.

use crate::model::SpringSystem;

/// Lanczos steps at most, and the relative residual that ends the
/// iteration earlier.
const MAX_STEPS: usize = 300;
const CHECK_EVERY: usize = 10;
const TOLERANCE: f64 = 1e-4;
const MARGIN: f64 = 1.01;

/// Bound on the squared highest angular frequency of a lattice, rad^2/s^2.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrequencyBound {
    /// The bound used: min(1.01 (ritz + residual), gershgorin).
    pub omega_max_squared: f64,
    /// Gershgorin's bound and the node where it is reached.
    pub gershgorin: f64,
    pub gershgorin_node: usize,
    /// Largest Ritz value of the Laplacian and its residual.
    pub ritz: f64,
    pub residual: f64,
    pub lanczos_steps: usize,
}

/// Gershgorin's bound on omega_max^2 (max over nodes of 2 sum k / m), with
/// the node where it is reached.
pub fn gershgorin(sys: &SpringSystem) -> (f64, usize) {
    let mut sum_k = vec![0.0; sys.nodes.len()];
    for (s, [a, b]) in sys.pairs.iter().enumerate() {
        sum_k[*a as usize] += sys.stiffness[s];
        sum_k[*b as usize] += sys.stiffness[s];
    }
    let mut best = (0.0, 0);
    for (i, k) in sum_k.iter().enumerate() {
        let w2 = 2.0 * k / sys.masses[i];
        if w2 > best.0 {
            best = (w2, i);
        }
    }
    best
}

/// y = M^-1/2 L_k M^-1/2 x.
fn laplacian_mul(sys: &SpringSystem, inv_sqrt_m: &[f64], x: &[f64], y: &mut [f64]) {
    y.fill(0.0);
    for (s, [a, b]) in sys.pairs.iter().enumerate() {
        let (a, b) = (*a as usize, *b as usize);
        let t = sys.stiffness[s] * (x[a] * inv_sqrt_m[a] - x[b] * inv_sqrt_m[b]);
        y[a] += t;
        y[b] -= t;
    }
    for (yi, w) in y.iter_mut().zip(inv_sqrt_m) {
        *yi *= w;
    }
}

/// Largest eigenvalue of the symmetric tridiagonal matrix (alpha, beta) and
/// the last component of its unit eigenvector.
fn top_ritz(alpha: &[f64], beta: &[f64]) -> (f64, f64) {
    let m = alpha.len();
    let mut t = nalgebra::DMatrix::<f64>::zeros(m, m);
    for i in 0..m {
        t[(i, i)] = alpha[i];
        if i + 1 < m {
            t[(i, i + 1)] = beta[i];
            t[(i + 1, i)] = beta[i];
        }
    }
    let eig = t.symmetric_eigen();
    let (top, _) =
        eig.eigenvalues
            .iter()
            .enumerate()
            .fold((0, f64::NEG_INFINITY), |best, (i, v)| {
                if *v > best.1 {
                    (i, *v)
                } else {
                    best
                }
            });
    (eig.eigenvalues[top], eig.eigenvectors[(m - 1, top)])
}

/// The frequency bound of `sys` (deterministic: a fixed start vector and a
/// serial matrix product).
pub fn frequency_bound(sys: &SpringSystem) -> FrequencyBound {
    let (gersh, node) = gershgorin(sys);
    let n = sys.nodes.len();
    let mut bound = FrequencyBound {
        omega_max_squared: gersh,
        gershgorin: gersh,
        gershgorin_node: node,
        ritz: gersh,
        residual: 0.0,
        lanczos_steps: 0,
    };
    if n == 0 || gersh <= 0.0 {
        return bound;
    }
    let inv_sqrt_m: Vec<f64> = sys.masses.iter().map(|m| 1.0 / m.sqrt()).collect();
    // A pseudo-random start vector (splitmix64 of the node index): it has a
    // component along every eigenvector, where a patterned one can be
    // orthogonal to the top mode by symmetry and stop early.
    let mut q: Vec<f64> = (0..n as u64)
        .map(|i| {
            let mut z = i.wrapping_add(1).wrapping_mul(0x9E37_79B9_7F4A_7C15);
            z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
            z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
            z ^= z >> 31;
            (z >> 11) as f64 / (1u64 << 53) as f64 - 0.5
        })
        .collect();
    let norm = dot(&q, &q).sqrt();
    q.iter_mut().for_each(|v| *v /= norm);
    let mut q_prev = vec![0.0; n];
    let mut w = vec![0.0; n];
    let (mut alpha, mut beta) = (Vec::new(), Vec::new());
    let mut beta_prev = 0.0;
    for step in 1..=MAX_STEPS.min(n) {
        laplacian_mul(sys, &inv_sqrt_m, &q, &mut w);
        let a = dot(&w, &q);
        for i in 0..n {
            w[i] -= a * q[i] + beta_prev * q_prev[i];
        }
        let b = dot(&w, &w).sqrt();
        alpha.push(a);
        let exhausted = b <= 1e-12 * a.abs().max(f64::MIN_POSITIVE);
        if exhausted || step % CHECK_EVERY == 0 || step == MAX_STEPS.min(n) {
            let (theta, last) = top_ritz(&alpha, &beta);
            let residual = if exhausted { 0.0 } else { (b * last).abs() };
            bound.ritz = theta;
            bound.residual = residual;
            bound.lanczos_steps = step;
            if exhausted || residual <= TOLERANCE * theta {
                break;
            }
        }
        beta.push(b);
        for i in 0..n {
            q_prev[i] = q[i];
            q[i] = w[i] / b;
        }
        beta_prev = b;
    }
    bound.omega_max_squared = (MARGIN * (bound.ritz + bound.residual)).min(gersh);
    bound
}

fn dot(a: &[f64], b: &[f64]) -> f64 {
    a.iter().zip(b).map(|(x, y)| x * y).sum()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::springs::lattice::{block_level, build, LatticeSettings, Stiffness};

    fn block(n: [i32; 3]) -> SpringSystem {
        build(
            &block_level(n, 0.01),
            &LatticeSettings {
                density: 1e3,
                stiffness: Stiffness::Youngs(1e5),
                damping: 0.0,
            },
        )
        .unwrap()
    }

    /// Dense M^-1/2 K M^-1/2 of the tangent stiffness at positions x.
    fn dense_tangent(sys: &SpringSystem, x: &[[f64; 3]]) -> nalgebra::DMatrix<f64> {
        let n = sys.nodes.len();
        let mut k = nalgebra::DMatrix::<f64>::zeros(3 * n, 3 * n);
        for (s, [a, b]) in sys.pairs.iter().enumerate() {
            let (a, b) = (*a as usize, *b as usize);
            let d: Vec<f64> = (0..3).map(|c| x[b][c] - x[a][c]).collect();
            let l = d.iter().map(|v| v * v).sum::<f64>().sqrt();
            let g = 1.0 - sys.rest_length[s] / l;
            for i in 0..3 {
                for j in 0..3 {
                    let uu = d[i] * d[j] / (l * l);
                    let eye = if i == j { 1.0 } else { 0.0 };
                    let v = sys.stiffness[s] * (uu + g * (eye - uu));
                    k[(3 * a + i, 3 * a + j)] += v;
                    k[(3 * b + i, 3 * b + j)] += v;
                    k[(3 * a + i, 3 * b + j)] -= v;
                    k[(3 * b + i, 3 * a + j)] -= v;
                }
            }
        }
        for i in 0..3 * n {
            for j in 0..3 * n {
                k[(i, j)] /= (sys.masses[i / 3] * sys.masses[j / 3]).sqrt();
            }
        }
        k
    }

    fn top(m: nalgebra::DMatrix<f64>) -> f64 {
        m.symmetric_eigenvalues().max()
    }

    #[test]
    fn lanczos_matches_the_dense_top_eigenvalue_from_above() {
        for n in [[1, 1, 1], [3, 2, 2], [5, 4, 3]] {
            let sys = block(n);
            let b = frequency_bound(&sys);
            // The Laplacian's top eigenvalue, densely.
            let nn = sys.nodes.len();
            let mut l = nalgebra::DMatrix::<f64>::zeros(nn, nn);
            for (s, [a, c]) in sys.pairs.iter().enumerate() {
                let (a, c) = (*a as usize, *c as usize);
                let k = sys.stiffness[s];
                l[(a, a)] += k;
                l[(c, c)] += k;
                l[(a, c)] -= k;
                l[(c, a)] -= k;
            }
            for i in 0..nn {
                for j in 0..nn {
                    l[(i, j)] /= (sys.masses[i] * sys.masses[j]).sqrt();
                }
            }
            let exact = top(l);
            assert!(
                b.omega_max_squared >= exact * (1.0 - 1e-12),
                "{n:?}: {b:?} < {exact}"
            );
            assert!(
                b.omega_max_squared <= exact * 1.012,
                "{n:?}: {b:?} vs {exact}"
            );
            // The Ritz value itself is close: the margin is not hiding a
            // poor estimate.
            assert!(b.ritz >= exact * (1.0 - 1e-3), "{n:?}: {b:?} vs {exact}");
            assert!(b.omega_max_squared <= b.gershgorin);
        }
    }

    #[test]
    fn the_bound_holds_for_deformed_stretched_and_compressed_lattices() {
        let sys = block([3, 3, 2]);
        let b = frequency_bound(&sys);
        // Clearly below Gershgorin on a block with interior nodes.
        assert!(b.omega_max_squared < 0.9 * b.gershgorin, "{b:?}");
        for (scale, wobble) in [(1.0, 0.0), (1.3, 0.2), (0.6, 0.3), (1.0, 0.45)] {
            let x: Vec<[f64; 3]> = sys
                .nodes
                .iter()
                .enumerate()
                .map(|(i, p)| {
                    let r = |k: usize| (((i * 7 + k * 13) % 11) as f64 / 11.0 - 0.5) * 0.01;
                    [0, 1, 2].map(|c| scale * p[c] + wobble * r(c))
                })
                .collect();
            let w2 = top(dense_tangent(&sys, &x));
            assert!(
                w2 <= b.omega_max_squared * (1.0 + 1e-12),
                "scale {scale} wobble {wobble}: {w2} > {}",
                b.omega_max_squared
            );
        }
    }

    #[test]
    fn one_spring_is_exact() {
        let sys = block([1, 1, 1]);
        let mut one = sys.clone();
        one.pairs.truncate(1);
        one.stiffness.truncate(1);
        one.rest_length.truncate(1);
        let b = frequency_bound(&one);
        let [a, c] = one.pairs[0];
        let exact =
            one.stiffness[0] * (1.0 / one.masses[a as usize] + 1.0 / one.masses[c as usize]);
        assert!(
            (b.omega_max_squared - exact).abs() <= 1e-12 * exact,
            "{b:?} vs {exact}"
        );
    }
}
