//! Verification of the FEM and modal code against analytic solutions (the
//! issue's test list): patch test, cantilever vs Timoshenko, bar and beam
//! frequencies, mode properties, static linearity and equilibrium.

use super::assemble::{assemble, box_level, MaterialTable};
use super::element::{elasticity_matrix, gather, CentreStress, CORNERS};
use super::free::FreeSystem;
use super::solver::SparseCholesky;
use super::statics::{solve, solve_load_vector, Load};
use crate::eigen::modes::{compute_modes, ModeSettings, Region};
use crate::model::{FemSystem, Level, Material};

fn material(e: f64, nu: f64, rho: f64) -> Material {
    Material {
        name: "test".into(),
        label: 1,
        youngs_modulus: e,
        poisson_ratio: nu,
        density: rho,
    }
}

fn system(level: &Level, m: Material) -> FemSystem {
    assemble(level, &MaterialTable::homogeneous(m), 0.0, 0.0).unwrap()
}

fn nodes_where(level: &Level, f: impl Fn([i32; 3]) -> bool) -> Vec<u32> {
    (0..level.nodes.len() as u32)
        .filter(|&n| f(level.node_grid[n as usize]))
        .collect()
}

/// Remove voxels from a level and renumber (keeps only used nodes).
fn carve(level: &Level, keep: impl Fn([i32; 3]) -> bool) -> Level {
    let mut out = level.clone();
    let mut used = vec![false; level.nodes.len()];
    let kept: Vec<usize> = (0..level.voxels.len())
        .filter(|&e| keep(level.voxels[e]))
        .collect();
    for &e in &kept {
        for &n in &level.elements[e] {
            used[n as usize] = true;
        }
    }
    let mut new_index = vec![u32::MAX; level.nodes.len()];
    let mut next = 0u32;
    for n in 0..level.nodes.len() {
        if used[n] {
            new_index[n] = next;
            next += 1;
        }
    }
    out.nodes = (0..level.nodes.len())
        .filter(|&n| used[n])
        .map(|n| level.nodes[n])
        .collect();
    out.node_grid = (0..level.nodes.len())
        .filter(|&n| used[n])
        .map(|n| level.node_grid[n])
        .collect();
    out.voxels = kept.iter().map(|&e| level.voxels[e]).collect();
    out.elements = kept
        .iter()
        .map(|&e| level.elements[e].map(|n| new_index[n as usize]))
        .collect();
    out.material = vec![1; kept.len()];
    out.intensity = vec![1.0; kept.len()];
    out
}

#[test]
fn patch_test_affine_field_gives_uniform_hooke_stress() {
    // An irregular (L-shaped, notched) block of non-cubic voxels.
    let base = box_level([4, 3, 3], [1.0e-3, 0.7e-3, 1.3e-3]);
    let level = carve(&base, |[i, j, k]| {
        !(i >= 2 && k >= 2 || i == 0 && j == 2 && k == 0)
    });
    let m = material(3.0e4, 0.3, 1000.0);
    let sys = system(&level, m.clone());
    // Boundary nodes = nodes with fewer than 8 incident elements.
    let mut count = vec![0; sys.nodes.len()];
    for el in &sys.elements {
        for &n in el {
            count[n as usize] += 1;
        }
    }
    let boundary: Vec<u32> = (0..sys.nodes.len() as u32)
        .filter(|&n| count[n as usize] < 8)
        .collect();
    assert!(boundary.len() < sys.nodes.len(), "needs interior nodes");
    // Affine field u = A x + c.
    let a = [
        [1e-3, 2e-4, -3e-4],
        [5e-4, -2e-3, 1e-4],
        [-1e-4, 3e-4, 1.5e-3],
    ];
    let c = [1e-5, -2e-5, 3e-5];
    let exact: Vec<f64> = sys
        .nodes
        .iter()
        .flat_map(|x| (0..3).map(move |r| c[r] + (0..3).map(|k| a[r][k] * x[k]).sum::<f64>()))
        .collect();
    let fixed: Vec<u32> = boundary
        .iter()
        .flat_map(|&n| [3 * n, 3 * n + 1, 3 * n + 2])
        .collect();
    let free = FreeSystem::with_fixed(&sys, &fixed, None, None).unwrap();
    // K_ff u_f = -K_fb u_b
    let mut rhs = vec![0.0; free.n()];
    for (i, &d) in free.free.iter().enumerate() {
        let row = sys.stiffness.outer_view(d).unwrap();
        rhs[i] = -row
            .iter()
            .filter(|(j, _)| free.free_of_dof[*j] == usize::MAX)
            .map(|(j, v)| v * exact[j])
            .sum::<f64>();
    }
    let chol = SparseCholesky::factor(free.k_csr().unwrap()).unwrap();
    chol.solve_in_place(&mut rhs);
    let mut u = exact.clone();
    for (i, &d) in free.free.iter().enumerate() {
        u[d] = rhs[i];
    }
    let umax = exact.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    for d in 0..u.len() {
        assert!(
            (u[d] - exact[d]).abs() < 1e-10 * umax,
            "dof {d}: {} vs {}",
            u[d],
            exact[d]
        );
    }
    // Uniform strain and Hooke stress.
    let eps = [
        a[0][0],
        a[1][1],
        a[2][2],
        a[1][2] + a[2][1],
        a[0][2] + a[2][0],
        a[0][1] + a[1][0],
    ];
    let dmat = elasticity_matrix(m.youngs_modulus, m.poisson_ratio);
    let sigma: Vec<f64> = (0..6)
        .map(|i| (0..6).map(|k| dmat[i][k] * eps[k]).sum())
        .collect();
    let smax = sigma.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    let cs = CentreStress::new(sys.voxel_size, &m);
    for el in &sys.elements {
        let s = cs.stress(&gather(el, &u));
        for i in 0..6 {
            assert!((s[i] - sigma[i]).abs() < 1e-10 * smax, "{s:?} vs {sigma:?}");
        }
    }
    // Also at the Gauss points, not just the centre: strain is uniform.
    let g = 1.0 / 3f64.sqrt();
    let b =
        super::element::strain_matrix(&super::element::shape_gradients(sys.voxel_size, [g, -g, g]));
    let ue = gather(&sys.elements[0], &u);
    for i in 0..6 {
        let e: f64 = (0..24).map(|j| b[i][j] * ue[j]).sum();
        assert!((e - eps[i]).abs() < 1e-10 * 2e-3);
    }
    let _ = CORNERS;
}

/// A cantilever along x: length 10 t, square section t x t with `n` voxels
/// through the thickness, clamped at x = 0.
fn cantilever(n: usize, t: f64, m: Material) -> (Level, FemSystem) {
    let h = t / n as f64;
    let mut level = box_level([10 * n, n, n], [h; 3]);
    level.fixed_nodes = nodes_where(&level, |[i, _, _]| i == 0);
    let tip = 10 * n as i32;
    level.loaded_nodes = nodes_where(&level, |[i, _, _]| i == tip);
    let sys = system(&level, m);
    (level, sys)
}

#[test]
fn cantilever_tip_deflection_converges_to_timoshenko() {
    let (e, nu, t, p): (f64, f64, f64, f64) = (1.0e5, 0.0, 0.01, 0.01);
    let l = 10.0 * t;
    let i_area = t.powi(4) / 12.0;
    let g = e / (2.0 * (1.0 + nu));
    let kappa = 5.0 / 6.0;
    let timoshenko = p * l.powi(3) / (3.0 * e * i_area) + p * l / (kappa * g * t * t);
    let mut errors = Vec::new();
    for n in [1, 2, 4, 6] {
        let (_, sys) = cantilever(n, t, material(e, nu, 1000.0));
        let sol = solve(&sys, &Load::Total([0.0, 0.0, p])).unwrap();
        let tip: f64 = sys
            .loaded_nodes
            .iter()
            .map(|&a| sol.displacement[3 * a as usize + 2])
            .sum::<f64>()
            / sys.loaded_nodes.len() as f64;
        errors.push((tip - timoshenko).abs() / timoshenko);
    }
    for w in errors.windows(2) {
        assert!(
            w[1] < w[0],
            "error must shrink at every refinement: {errors:?}"
        );
    }
    assert!(errors[errors.len() - 1] < 0.03, "finest error {errors:?}");
}

#[test]
fn fixed_free_bar_longitudinal_frequencies() {
    // nu = 0: longitudinal motion decouples; hold the lateral DOFs so the
    // lowest modes are the longitudinal ones.
    let (e, rho, l) = (2.0e5, 1000.0, 1.0);
    let nx = 60;
    let mut level = box_level([nx, 1, 1], [l / nx as f64, 0.05, 0.05]);
    level.fixed_nodes = nodes_where(&level, |[i, _, _]| i == 0);
    let mut sys = system(&level, material(e, 0.0, rho));
    let mut fixed: Vec<u32> = sys.fixed_dofs.clone();
    for n in 0..sys.nodes.len() as u32 {
        fixed.extend([3 * n + 1, 3 * n + 2]);
    }
    fixed.sort_unstable();
    fixed.dedup();
    sys.fixed_dofs = fixed;
    let settings = ModeSettings {
        k: 3,
        ..Default::default()
    };
    let (modes, _) = compute_modes(&sys, &settings).unwrap();
    let c = (e / rho).sqrt();
    for (i, f) in modes.frequencies_hz().iter().enumerate() {
        let exact = (2.0 * (i + 1) as f64 - 1.0) / (4.0 * l) * c;
        assert!((f - exact).abs() < 0.01 * exact, "mode {i}: {f} vs {exact}");
    }
}

#[test]
fn cantilever_bending_frequency_converges_to_euler_bernoulli() {
    let (e, rho, t): (f64, f64, f64) = (1.0e5, 1000.0, 0.01);
    let l = 10.0 * t;
    let a = t * t;
    let i_area = t.powi(4) / 12.0;
    let beta_l: f64 = 1.875_104_068_711_961;
    let exact =
        beta_l.powi(2) / (2.0 * std::f64::consts::PI * l * l) * (e * i_area / (rho * a)).sqrt();
    let mut errors = Vec::new();
    for n in [1, 2, 4] {
        let (_, sys) = cantilever(n, t, material(e, 0.0, rho));
        let (modes, _) = compute_modes(
            &sys,
            &ModeSettings {
                k: 2,
                ..Default::default()
            },
        )
        .unwrap();
        // The square section has a double first bending frequency.
        let f = modes.frequencies_hz()[0];
        errors.push((f - exact).abs() / exact);
        assert!(
            modes.residuals.iter().all(|&r| r < 1e-8),
            "{:?}",
            modes.residuals
        );
    }
    for w in errors.windows(2) {
        assert!(w[1] < w[0], "error must shrink: {errors:?}");
    }
    assert!(errors[2] < 0.05, "{errors:?}");
}

fn check_modes(sys: &FemSystem, modes: &crate::model::Modes) {
    let k = modes.eigenvalues.len();
    for i in 0..k {
        assert!(
            modes.residuals[i] < 1e-8,
            "residual {i}: {}",
            modes.residuals[i]
        );
        for j in 0..k {
            let mij: f64 = (0..sys.ndof())
                .map(|d| modes.vectors[[i, d]] * sys.mass[d] * modes.vectors[[j, d]])
                .sum();
            let want = if i == j { 1.0 } else { 0.0 };
            assert!(
                (mij - want).abs() < 1e-10,
                "M-orthonormality ({i},{j}): {mij}"
            );
        }
        for &d in &sys.fixed_dofs {
            assert_eq!(modes.vectors[[i, d as usize]], 0.0);
        }
    }
}

#[test]
fn constrained_block_modes_are_accurate_and_shift_invariant() {
    let mut level = box_level([4, 3, 5], [1e-3; 3]);
    level.fixed_nodes = nodes_where(&level, |[_, _, k]| k == 0);
    let sys = system(&level, material(2.5e4, 0.45, 1060.0));
    let (a, _) = compute_modes(
        &sys,
        &ModeSettings {
            k: 6,
            ..Default::default()
        },
    )
    .unwrap();
    check_modes(&sys, &a);
    assert_eq!(a.sigma, 0.0);
    let shifted = ModeSettings {
        k: 6,
        sigma: Some(-0.01 * a.eigenvalues[0]),
        ..Default::default()
    };
    let (b, _) = compute_modes(&sys, &shifted).unwrap();
    for i in 0..6 {
        assert!((a.eigenvalues[i] - b.eigenvalues[i]).abs() < 1e-9 * a.eigenvalues[i]);
    }
    // Independent check: dense generalized eigenvalues of the free problem.
    let free = FreeSystem::new(&sys, None, None).unwrap();
    let n = free.n();
    let dense = nalgebra::DMatrix::from_fn(n, n, |i, j| {
        free.k_csr().unwrap().get(i, j).copied().unwrap_or(0.0) / (free.m[i] * free.m[j]).sqrt()
    });
    let mut ev: Vec<f64> = dense
        .symmetric_eigen()
        .eigenvalues
        .iter()
        .copied()
        .collect();
    ev.sort_by(|x, y| x.total_cmp(y));
    for i in 0..6 {
        assert!(
            (a.eigenvalues[i] - ev[i]).abs() < 1e-8 * ev[i],
            "{i}: {} vs {}",
            a.eigenvalues[i],
            ev[i]
        );
    }
}

#[test]
fn free_cube_has_six_zero_modes() {
    let level = box_level([3, 3, 3], [1e-3; 3]);
    let sys = system(&level, material(2.5e4, 0.3, 1000.0));
    let (modes, _) = compute_modes(
        &sys,
        &ModeSettings {
            k: 9,
            ..Default::default()
        },
    )
    .unwrap();
    assert!(modes.sigma < 0.0);
    let first_elastic = modes.eigenvalues[6];
    for i in 0..6 {
        assert!(
            modes.eigenvalues[i].abs() < 1e-8 * first_elastic,
            "{:?}",
            modes.eigenvalues
        );
    }
    assert!(first_elastic > 0.0);
    check_modes(&sys, &modes);
    // Same with a different negative shift.
    let (b, _) = compute_modes(
        &sys,
        &ModeSettings {
            k: 9,
            sigma: Some(2.0 * modes.sigma),
            ..Default::default()
        },
    )
    .unwrap();
    for i in 6..9 {
        assert!((b.eigenvalues[i] - modes.eigenvalues[i]).abs() < 1e-9 * first_elastic);
    }
    // A zero shift on a free body is refused with advice.
    let err = compute_modes(
        &sys,
        &ModeSettings {
            k: 3,
            sigma: Some(0.0),
            ..Default::default()
        },
    )
    .unwrap_err();
    assert!(err.to_string().contains("negative shift"), "{err}");
}

#[test]
fn region_modes_live_inside_the_region() {
    let mut level = box_level([6, 3, 3], [1e-3; 3]);
    level.fixed_nodes = nodes_where(&level, |[i, _, _]| i == 0);
    let sys = system(&level, material(2.5e4, 0.3, 1000.0));
    let region = Region::Box {
        min: [2.9e-3, -1.0, -1.0],
        max: [1.0, 1.0, 1.0],
    };
    let (modes, _) = compute_modes(
        &sys,
        &ModeSettings {
            k: 4,
            region: Some(region),
            ..Default::default()
        },
    )
    .unwrap();
    let nodes = modes.region_nodes.clone().unwrap();
    assert!(nodes.iter().all(|&n| sys.nodes[n as usize][0] >= 2.9e-3));
    for (n, x) in sys.nodes.iter().enumerate() {
        // Region boundary (x = 3 mm plane) and everything left of it hold still.
        if x[0] < 3.5e-3 {
            for c in 0..3 {
                assert_eq!(modes.vectors[[0, 3 * n + c]], 0.0);
            }
        }
    }
    assert!(modes.residuals.iter().all(|&r| r < 1e-8));
}

#[test]
fn static_solution_is_linear_and_reactions_balance() {
    let mut level = box_level([4, 4, 8], [1e-3; 3]);
    level.fixed_nodes = nodes_where(&level, |[_, _, k]| k == 0);
    level.loaded_nodes = nodes_where(&level, |[_, _, k]| k == 8);
    let sys = system(&level, material(2.5e4, 0.45, 1060.0));
    let a = solve(&sys, &Load::Total([0.0, 0.0, 500.0])).unwrap();
    let b = solve(&sys, &Load::Total([0.0, 0.0, 1000.0])).unwrap();
    let umax = b.displacement.iter().fold(0.0f64, |m, v| m.max(v.abs()));
    assert!(umax > 0.0);
    for (x, y) in a.displacement.iter().zip(&b.displacement) {
        assert!((2.0 * x - y).abs() <= 1e-12 * umax);
    }
    for sol in [&a, &b] {
        let mut total = [0.0; 3];
        for r in &sol.reactions {
            for c in 0..3 {
                total[c] += r[c];
            }
        }
        let load = sol.applied[2].abs();
        for c in 0..3 {
            assert!(
                (total[c] + sol.applied[c]).abs() < 1e-8 * load,
                "{total:?} vs {:?}",
                sol.applied
            );
        }
        assert!(sol.von_mises.iter().all(|v| v.is_finite() && *v >= 0.0));
    }
    // Per-node loads give the same result as the equivalent total.
    let share = 1000.0 / sys.loaded_nodes.len() as f64;
    let per_node: Vec<(u32, [f64; 3])> = sys
        .loaded_nodes
        .iter()
        .map(|&n| (n, [0.0, 0.0, share]))
        .collect();
    let c = solve(&sys, &Load::PerNode(per_node)).unwrap();
    for (x, y) in c.displacement.iter().zip(&b.displacement) {
        assert!((x - y).abs() <= 1e-12 * umax);
    }
    // A wrong-length load vector is an error, not a panic.
    assert!(solve_load_vector(&sys, &[0.0; 3]).is_err());
}
