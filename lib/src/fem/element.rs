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

/// Which brick a system is built of. Both are 24x24 on the 8 corners with
/// the same lumped mass and centre stress; they differ in how stiff a
/// coarse voxel is in bending.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ElementKind {
    /// The trilinear brick of the paper: exact for constant strain, but a
    /// voxel in bending shears too (shear locking), so coarse levels come
    /// out too stiff.
    #[default]
    Trilinear,
    /// The trilinear brick with Wilson's 9 incompatible modes condensed
    /// out ([`brick_stiffness_incompatible`]).
    IncompatibleModes,
}

impl ElementKind {
    /// Every kind, in the order names are listed to users.
    pub const ALL: [ElementKind; 2] = [ElementKind::Trilinear, ElementKind::IncompatibleModes];

    /// The name in files and on the command line.
    pub fn name(self) -> &'static str {
        match self {
            ElementKind::Trilinear => "trilinear",
            ElementKind::IncompatibleModes => "incompatible-modes",
        }
    }

    pub fn from_name(name: &str) -> Option<Self> {
        Self::ALL.into_iter().find(|k| k.name() == name)
    }

    /// The element stiffness of a box with edges `h`.
    pub fn stiffness(self, h: [f64; 3], youngs: f64, poisson: f64) -> Box<ElementMatrix> {
        match self {
            ElementKind::Trilinear => brick_stiffness(h, youngs, poisson),
            ElementKind::IncompatibleModes => brick_stiffness_incompatible(h, youngs, poisson),
        }
    }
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
    symmetrize(&mut ke);
    ke
}

/// Make `ke` exactly symmetric (removes the rounding asymmetry of its sums).
fn symmetrize(ke: &mut ElementMatrix) {
    for i in 0..24 {
        for j in 0..i {
            let m = 0.5 * (ke[i][j] + ke[j][i]);
            ke[i][j] = m;
            ke[j][i] = m;
        }
    }
}

/// Strains (6 x 9) of the 9 incompatible modes (1 - xi_k^2) e_i of Wilson
/// et al. (1973) at natural coordinates `xi`, mode `3 * i + k`: component
/// i, bubble along axis k. On a box the Jacobian is constant, so Taylor et
/// al.'s (1976) centre-Jacobian correction changes nothing and the modes'
/// strains integrate to zero (the patch test holds).
fn incompatible_strain_matrix(h: [f64; 3], xi: [f64; 3]) -> [[f64; 9]; 6] {
    let mut b = [[0.0; 9]; 6];
    for i in 0..3 {
        for k in 0..3 {
            // d/dx_k of (1 - xi_k^2): -2 xi_k * 2 / h_k.
            let g = -4.0 * xi[k] / h[k];
            let col = 3 * i + k;
            // Voigt row of the strain (i, k): normal, or engineering shear.
            let row = match (i, k) {
                (a, b) if a == b => a,
                (1, 2) | (2, 1) => 3,
                (0, 2) | (2, 0) => 4,
                _ => 5,
            };
            b[row][col] = g;
        }
    }
    b
}

/// The box element with the 9 incompatible modes of Wilson et al. (1973)
/// condensed out, K = K_uu - K_ua K_aa^-1 K_au (2x2x2 Gauss, exact here):
/// still a 24x24 matrix on the 8 corners, but a box under pure bending
/// deforms with no parasitic shear, where the trilinear brick locks.
pub fn brick_stiffness_incompatible(h: [f64; 3], youngs: f64, poisson: f64) -> Box<ElementMatrix> {
    let d = elasticity_matrix(youngs, poisson);
    let g = 1.0 / 3f64.sqrt();
    let det_j = h[0] * h[1] * h[2] / 8.0;
    let mut kua = nalgebra::SMatrix::<f64, 24, 9>::zeros();
    let mut kaa = nalgebra::SMatrix::<f64, 9, 9>::zeros();
    let dm = nalgebra::SMatrix::<f64, 6, 6>::from_fn(|i, j| d[i][j]);
    for gz in [-g, g] {
        for gy in [-g, g] {
            for gx in [-g, g] {
                let b = strain_matrix(&shape_gradients(h, [gx, gy, gz]));
                let bi = incompatible_strain_matrix(h, [gx, gy, gz]);
                let bm = nalgebra::SMatrix::<f64, 6, 24>::from_fn(|i, j| b[i][j]);
                let bim = nalgebra::SMatrix::<f64, 6, 9>::from_fn(|i, j| bi[i][j]);
                kua += bm.transpose() * dm * bim * det_j;
                kaa += bim.transpose() * dm * bim * det_j;
            }
        }
    }
    let kaa_inv = kaa
        .cholesky()
        .expect("the incompatible modes' stiffness of a box is positive definite")
        .inverse();
    let correction = kua * kaa_inv * kua.transpose();
    let mut ke = brick_stiffness(h, youngs, poisson);
    for i in 0..24 {
        for j in 0..24 {
            ke[i][j] -= correction[(i, j)];
        }
    }
    symmetrize(&mut ke);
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
    fn incompatible_modes_element_is_symmetric_psd_with_six_rigid_modes() {
        let ke = brick_stiffness_incompatible([1e-3, 1.5e-3, 0.8e-3], 10e3, 0.45);
        let m = to_dmatrix(&ke);
        assert!((&m - m.transpose()).amax() <= 1e-14 * m.amax());
        let mut ev: Vec<f64> = m
            .clone()
            .symmetric_eigen()
            .eigenvalues
            .iter()
            .copied()
            .collect();
        ev.sort_by(|a, b| a.total_cmp(b));
        let max = ev[23];
        assert_eq!(
            ev.iter().filter(|&&v| v.abs() < 1e-10 * max).count(),
            6,
            "{ev:?}"
        );
        assert!(ev[6] > 1e-4 * max && ev[0] > -1e-10 * max, "{ev:?}");
        // Softer than the trilinear brick, never stiffer: K_tri - K_inc is
        // K_ua K_aa^-1 K_au, positive semi-definite.
        let diff = to_dmatrix(&brick_stiffness([1e-3, 1.5e-3, 0.8e-3], 10e3, 0.45)) - m;
        let dmin = diff.symmetric_eigen().eigenvalues.min();
        assert!(dmin > -1e-10 * max, "{dmin}");
    }

    /// Nodal values of the displacement field `f` at the corners of a box
    /// centred on the origin.
    fn nodal(h: [f64; 3], f: impl Fn([f64; 3]) -> [f64; 3]) -> [f64; 24] {
        let mut u = [0.0; 24];
        for (a, c) in CORNERS.iter().enumerate() {
            let x = [0, 1, 2].map(|i| (c[i] as f64 - 0.5) * h[i]);
            u[3 * a..3 * a + 3].copy_from_slice(&f(x));
        }
        u
    }

    fn energy(ke: &ElementMatrix, u: &[f64; 24]) -> f64 {
        0.5 * (0..24)
            .map(|i| u[i] * (0..24).map(|j| ke[i][j] * u[j]).sum::<f64>())
            .sum::<f64>()
    }

    #[test]
    fn incompatible_modes_pass_the_patch_test() {
        // A linear field (constant strain) does not excite the modes: the
        // nodal forces equal the trilinear brick's to rounding.
        let h = [2e-3, 1e-3, 3e-3];
        let (tri, inc) = (
            brick_stiffness(h, 7e4, 0.3),
            brick_stiffness_incompatible(h, 7e4, 0.3),
        );
        let u = nodal(h, |x| {
            [
                1e-3 * x[0] + 2e-3 * x[1] - 1e-3 * x[2],
                -3e-3 * x[0] + 5e-4 * x[1] + 2e-3 * x[2],
                4e-4 * x[0] - 1e-3 * x[1] + 3e-3 * x[2],
            ]
        });
        let scale = tri[0][0] * 1e-5;
        for i in 0..24 {
            let (a, b): (f64, f64) = (
                (0..24).map(|j| tri[i][j] * u[j]).sum(),
                (0..24).map(|j| inc[i][j] * u[j]).sum(),
            );
            assert!((a - b).abs() <= 1e-12 * scale, "row {i}: {a} vs {b}");
        }
    }

    #[test]
    fn incompatible_modes_bend_without_shear_locking() {
        // Pure bending about y at Poisson's ratio 0: u_x = kappa x z with
        // u_z = -kappa x^2 / 2, whose nodal values are u_x = kappa x z and
        // a uniform u_z. Exact strain energy: E kappa^2 I / 2 per length,
        // I = h_y h_z^3 / 12. The trilinear brick adds a parasitic shear
        // strain kappa x; the incompatible modes carry the missing x^2.
        let (h, e, kappa) = ([4e-3, 1e-3, 1e-3], 2e5, 3.0);
        let u = nodal(h, |x| [kappa * x[0] * x[2], 0.0, 0.0]);
        let exact = e * kappa * kappa * h[1] * h[2].powi(3) / 12.0 / 2.0 * h[0];
        let inc = energy(&brick_stiffness_incompatible(h, e, 0.0), &u);
        let tri = energy(&brick_stiffness(h, e, 0.0), &u);
        assert!((inc - exact).abs() <= 1e-12 * exact, "{inc} vs {exact}");
        // Trilinear: + G kappa^2 h_x^3 h_y h_z / 24 of shear, 8x here.
        let shear = e / 2.0 * kappa * kappa * h[0].powi(3) * h[1] * h[2] / 24.0;
        assert!(
            (tri - exact - shear).abs() <= 1e-12 * exact,
            "{tri} vs {}",
            exact + shear
        );
    }

    #[test]
    fn element_kinds_round_trip_their_names() {
        for k in ElementKind::ALL {
            assert_eq!(ElementKind::from_name(k.name()), Some(k));
        }
        assert_eq!(ElementKind::from_name("hex20"), None);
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
