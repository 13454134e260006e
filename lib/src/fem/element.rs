//! The 8-node trilinear brick ("voxel") element for isotropic linear
//! elasticity.
//!
//! Every voxel of a level is the same axis-aligned box, so its 24x24
//! stiffness is computed once per (voxel size, material) by 2x2x2 Gauss
//! quadrature and reused for every element. Node order is VTK_HEXAHEDRON:
//! (0,0,0) (1,0,0) (1,1,0) (0,1,0) (0,0,1) (1,0,1) (1,1,1) (0,1,1); element DOF
//! `3*a + component` for local node a.
//!
//! Strain and stress use Voigt order `[xx, yy, zz, yz, xz, xy]` with
//! engineering shear strains (gamma = 2 epsilon).

use crate::model::{FemSystem, Material};
use rayon::prelude::*;

pub use crate::geom::hex::CORNERS;

/// 6x6 isotropic elasticity matrix (Voigt, engineering shear).
pub fn elasticity_matrix(youngs: f64, poisson: f64) -> [[f64; 6]; 6] {
    let lambda = youngs * poisson / ((1.0 + poisson) * (1.0 - 2.0 * poisson));
    let mu = youngs / (2.0 * (1.0 + poisson));
    let mut d = [[0.0; 6]; 6];
    for i in 0..3 {
        for j in 0..3 {
            d[i][j] = lambda;
        }
        d[i][i] = lambda + 2.0 * mu;
        d[i + 3][i + 3] = mu;
    }
    d
}

/// Shape-function gradients (d/dx, d/dy, d/dz) of the 8 nodes at natural
/// coordinates `xi` in [-1, 1]^3 of a box with edge lengths `h`.
pub fn shape_gradients(h: [f64; 3], xi: [f64; 3]) -> [[f64; 3]; 8] {
    let mut g = [[0.0; 3]; 8];
    for (a, c) in CORNERS.iter().enumerate() {
        let s = [
            2.0 * c[0] as f64 - 1.0,
            2.0 * c[1] as f64 - 1.0,
            2.0 * c[2] as f64 - 1.0,
        ];
        let f = [1.0 + s[0] * xi[0], 1.0 + s[1] * xi[1], 1.0 + s[2] * xi[2]];
        // dN/dxi_k = s_k/8 * prod_{m != k} f_m; dxi_k/dx_k = 2/h_k.
        g[a][0] = s[0] * f[1] * f[2] / 8.0 * 2.0 / h[0];
        g[a][1] = s[1] * f[0] * f[2] / 8.0 * 2.0 / h[1];
        g[a][2] = s[2] * f[0] * f[1] / 8.0 * 2.0 / h[2];
    }
    g
}

/// Strain-displacement matrix B (6 x 24) from shape gradients.
pub fn strain_matrix(grad: &[[f64; 3]; 8]) -> [[f64; 24]; 6] {
    let mut b = [[0.0; 24]; 6];
    for (a, g) in grad.iter().enumerate() {
        let c = 3 * a;
        b[0][c] = g[0];
        b[1][c + 1] = g[1];
        b[2][c + 2] = g[2];
        // yz
        b[3][c + 1] = g[2];
        b[3][c + 2] = g[1];
        // xz
        b[4][c] = g[2];
        b[4][c + 2] = g[0];
        // xy
        b[5][c] = g[1];
        b[5][c + 1] = g[0];
    }
    b
}

/// A 24x24 element matrix, row-major.
pub type ElementMatrix = [[f64; 24]; 24];

/// Stiffness of one box element with edge lengths `h` by 2x2x2 Gauss
/// quadrature (exact for this element's polynomial integrand).
pub fn brick_stiffness(h: [f64; 3], youngs: f64, poisson: f64) -> Box<ElementMatrix> {
    let d = elasticity_matrix(youngs, poisson);
    let g = 1.0 / 3f64.sqrt();
    let det_j = h[0] * h[1] * h[2] / 8.0;
    let mut ke = Box::new([[0.0; 24]; 24]);
    for gz in [-g, g] {
        for gy in [-g, g] {
            for gx in [-g, g] {
                let b = strain_matrix(&shape_gradients(h, [gx, gy, gz]));
                // DB (6 x 24)
                let mut db = [[0.0; 24]; 6];
                for i in 0..6 {
                    for k in 0..6 {
                        if d[i][k] != 0.0 {
                            for j in 0..24 {
                                db[i][j] += d[i][k] * b[k][j];
                            }
                        }
                    }
                }
                for i in 0..24 {
                    for k in 0..6 {
                        let bki = b[k][i];
                        if bki != 0.0 {
                            for j in 0..24 {
                                ke[i][j] += bki * db[k][j] * det_j;
                            }
                        }
                    }
                }
            }
        }
    }
    // Symmetrize exactly (removes rounding asymmetry of the sum).
    for i in 0..24 {
        for j in 0..i {
            let m = 0.5 * (ke[i][j] + ke[j][i]);
            ke[i][j] = m;
            ke[j][i] = m;
        }
    }
    ke
}

/// Evaluates strain and stress at the element centre from the element's 24
/// displacement values (precomputed B and D for one material).
#[derive(Debug, Clone)]
pub struct CentreStress {
    b: [[f64; 24]; 6],
    d: [[f64; 6]; 6],
}

impl CentreStress {
    pub fn new(h: [f64; 3], material: &Material) -> Self {
        CentreStress {
            b: strain_matrix(&shape_gradients(h, [0.0; 3])),
            d: elasticity_matrix(material.youngs_modulus, material.poisson_ratio),
        }
    }

    /// Voigt strain at the centre.
    pub fn strain(&self, ue: &[f64; 24]) -> [f64; 6] {
        let mut e = [0.0; 6];
        for i in 0..6 {
            e[i] = (0..24).map(|j| self.b[i][j] * ue[j]).sum();
        }
        e
    }

    /// Voigt stress at the centre, Pa.
    pub fn stress(&self, ue: &[f64; 24]) -> [f64; 6] {
        let e = self.strain(ue);
        let mut s = [0.0; 6];
        for i in 0..6 {
            s[i] = (0..6).map(|k| self.d[i][k] * e[k]).sum();
        }
        s
    }
}

/// von Mises equivalent stress of a Voigt stress `[xx, yy, zz, yz, xz, xy]`.
pub fn von_mises(s: &[f64; 6]) -> f64 {
    let dev = (s[0] - s[1]).powi(2) + (s[1] - s[2]).powi(2) + (s[2] - s[0]).powi(2);
    (0.5 * dev + 3.0 * (s[3] * s[3] + s[4] * s[4] + s[5] * s[5])).sqrt()
}

/// Gather the 24 element displacement values from a full DOF vector.
pub fn gather(element: &[u32; 8], displacement: &[f64]) -> [f64; 24] {
    let mut ue = [0.0; 24];
    for (a, &n) in element.iter().enumerate() {
        let base = 3 * n as usize;
        ue[3 * a..3 * a + 3].copy_from_slice(&displacement[base..base + 3]);
    }
    ue
}

/// von Mises stress (Pa) at the centre of every element for a displacement
/// vector of length `system.ndof()` (DOF `3*node + component`; a
/// `&[[f64; 3]]` per-node slice can be passed with `.as_flattened()`).
/// Panics only if `displacement` has the wrong length (a programming error).
pub fn von_mises_per_element(system: &FemSystem, displacement: &[f64]) -> Vec<f64> {
    assert_eq!(
        displacement.len(),
        system.ndof(),
        "displacement length must be ndof"
    );
    let evaluators: Vec<CentreStress> = system
        .materials
        .iter()
        .map(|m| CentreStress::new(system.voxel_size, m))
        .collect();
    system
        .elements
        .par_iter()
        .zip(system.element_material.par_iter())
        .map(|(el, &m)| {
            let ue = gather(el, displacement);
            von_mises(&evaluators[m as usize].stress(&ue))
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::DMatrix;

    fn to_dmatrix(ke: &ElementMatrix) -> DMatrix<f64> {
        DMatrix::from_fn(24, 24, |i, j| ke[i][j])
    }

    #[test]
    fn element_is_symmetric_psd_with_six_rigid_modes() {
        let ke = brick_stiffness([1e-3, 1.5e-3, 0.8e-3], 10e3, 0.3);
        let m = to_dmatrix(&ke);
        assert!((&m - m.transpose()).amax() <= 1e-14 * m.amax());
        let eig = m.symmetric_eigen();
        let mut ev: Vec<f64> = eig.eigenvalues.iter().copied().collect();
        ev.sort_by(|a, b| a.partial_cmp(b).unwrap());
        let max = ev[23];
        let zero = ev.iter().filter(|&&v| v.abs() < 1e-10 * max).count();
        assert_eq!(zero, 6, "eigenvalues {ev:?}");
        assert!(
            ev[6] > 1e-4 * max,
            "7th eigenvalue should be clearly positive: {ev:?}"
        );
        assert!(ev.iter().all(|&v| v > -1e-10 * max));
    }

    #[test]
    fn rigid_motions_give_zero_force_and_strain() {
        let h = [2.0, 1.0, 1.5];
        let ke = brick_stiffness(h, 1e6, 0.25);
        let mat = Material {
            name: "t".into(),
            label: 1,
            youngs_modulus: 1e6,
            poisson_ratio: 0.25,
            density: 1.0,
        };
        let cs = CentreStress::new(h, &mat);
        // A small rotation about an arbitrary axis plus a translation.
        let w = [0.3, -0.2, 0.5];
        let t = [1.0, 2.0, -1.0];
        let mut u = [0.0; 24];
        for (a, c) in CORNERS.iter().enumerate() {
            let x = [c[0] as f64 * h[0], c[1] as f64 * h[1], c[2] as f64 * h[2]];
            let r = [
                w[1] * x[2] - w[2] * x[1],
                w[2] * x[0] - w[0] * x[2],
                w[0] * x[1] - w[1] * x[0],
            ];
            for k in 0..3 {
                u[3 * a + k] = t[k] + r[k];
            }
        }
        let scale = ke[0][0];
        for i in 0..24 {
            let f: f64 = (0..24).map(|j| ke[i][j] * u[j]).sum();
            assert!(f.abs() < 1e-12 * scale, "row {i}: {f}");
        }
        assert!(cs.strain(&u).iter().all(|e| e.abs() < 1e-14));
    }

    #[test]
    fn uniaxial_stress_state_has_von_mises_equal_to_axial_stress() {
        assert!((von_mises(&[5.0, 0.0, 0.0, 0.0, 0.0, 0.0]) - 5.0).abs() < 1e-14);
        // Pure shear tau: von Mises = sqrt(3) tau.
        assert!((von_mises(&[0.0, 0.0, 0.0, 0.0, 0.0, 2.0]) - 2.0 * 3f64.sqrt()).abs() < 1e-14);
        // Hydrostatic: zero.
        assert!(von_mises(&[7.0, 7.0, 7.0, 0.0, 0.0, 0.0]).abs() < 1e-14);
    }
}
