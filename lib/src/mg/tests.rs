use super::*;
use crate::fem::assemble::{assemble, box_level, MaterialTable};
use crate::fem::free::FreeSystem;
use crate::fem::solver::SparseCholesky;
use crate::model::{FemSystem, Material};

fn material(e: f64) -> Material {
    Material {
        name: "m".into(),
        label: 1,
        youngs_modulus: e,
        poisson_ratio: 0.3,
        density: 1100.0,
    }
}

/// A block of `dims` voxels of 1 mm, clamped at z = 0 (or free).
fn block(dims: [usize; 3], clamped: bool) -> FemSystem {
    block_h(dims, [1e-3; 3], clamped)
}

fn block_h(dims: [usize; 3], h: [f64; 3], clamped: bool) -> FemSystem {
    let mut level = box_level(dims, h);
    if clamped {
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
    }
    assemble(&level, &MaterialTable::homogeneous(material(1e5)), 0.0, 0.0).unwrap()
}

fn settings(coarsest: usize) -> MgSettings {
    MgSettings {
        coarsest_dofs: coarsest,
        ..Default::default()
    }
}

/// The load of a top face pulled sideways and up.
/// f run on a rayon pool of `threads` threads.
fn with_threads<T: Send>(threads: usize, f: impl FnOnce() -> T + Send) -> T {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

fn top_load(sys: &FemSystem) -> Vec<f64> {
    let ztop = sys.nodes.iter().fold(0.0f64, |m, p| m.max(p[2]));
    let mut f = vec![0.0; sys.ndof()];
    for (n, p) in sys.nodes.iter().enumerate() {
        if (p[2] - ztop).abs() < 1e-9 {
            f[3 * n] = 0.3;
            f[3 * n + 2] = 1.0;
        }
    }
    f
}

/// Keep the voxels (and their elements) of a box level that `keep` picks.
fn keep_voxels(level: &mut crate::model::Level, keep: impl Fn(&[i32; 3]) -> bool) {
    let kept: Vec<bool> = level.voxels.iter().map(&keep).collect();
    let mut k = kept.iter();
    level.voxels.retain(|_| *k.next().unwrap());
    let mut k = kept.iter();
    level.elements.retain(|_| *k.next().unwrap());
    level.material.truncate(level.elements.len());
    level.intensity.truncate(level.elements.len());
}

/// A fork clamped at z = 0: two prongs two cells wide on a base two cells
/// tall, a one-cell slot between them (x = 2, z >= 2), so coarse nodes at
/// the slot are doubled.
pub(super) fn fork() -> FemSystem {
    let mut level = box_level([5, 2, 8], [1e-3; 3]);
    keep_voxels(&mut level, |v| !(v[0] == 2 && v[2] >= 2));
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0)
        .collect();
    assemble(&level, &MaterialTable::homogeneous(material(1e5)), 0.0, 0.0).unwrap()
}

#[test]
fn galerkin_coarse_operator_equals_dense_triple_product() {
    // An odd-sized block clamped on one face: masked and partial cells;
    // anisotropic voxels, so the first level coarsens x and y only. And the
    // fork, whose coarse level doubles the nodes at its slot.
    galerkin_equals_dense_triple_product(block_h([5, 3, 4], [1e-3, 1e-3, 2.5e-3], true));
    galerkin_equals_dense_triple_product(fork());
}

fn galerkin_equals_dense_triple_product(sys: FemSystem) {
    let hier = MgHierarchy::new(&sys, settings(1)).unwrap();
    assert!(hier.n_levels() >= 2);
    let p = &hier.prolongations[0];
    let (nf, nc) = (sys.ndof(), 3 * p.n_coarse);
    let fine = &hier.fine;
    // Dense P with the fixed fine rows zeroed.
    let mut pd = nalgebra::DMatrix::<f64>::zeros(nf, nc);
    for f in 0..p.n_fine() {
        for (m, w) in p.row(f) {
            for c in 0..3 {
                if fine.free[3 * f + c] {
                    pd[(3 * f + c, 3 * m + c)] = w;
                }
            }
        }
    }
    let mut kd = nalgebra::DMatrix::<f64>::zeros(nf, nf);
    for (v, (i, j)) in sys.stiffness.iter() {
        if fine.free[i] && fine.free[j] {
            kd[(i, j)] = *v;
        }
    }
    let md = nalgebra::DMatrix::from_diagonal(&nalgebra::DVector::from_iterator(
        nf,
        (0..nf).map(|d| if fine.free[d] { sys.mass[d] } else { 0.0 }),
    ));
    let kc = pd.transpose() * &kd * &pd;
    let mc = pd.transpose() * &md * &pd;
    let csr = &hier.coarse[0];
    let mut kc_csr = nalgebra::DMatrix::<f64>::zeros(nc, nc);
    let mut mc_csr = nalgebra::DMatrix::<f64>::zeros(nc, nc);
    for r in 0..nc {
        for q in csr.indptr[r]..csr.indptr[r + 1] {
            kc_csr[(r, csr.indices[q] as usize)] = csr.k[q];
            mc_csr[(r, csr.indices[q] as usize)] = csr.m[q];
        }
    }
    let kscale = kc.abs().max();
    assert!((&kc - &kc_csr).abs().max() <= 1e-12 * kscale);
    assert!((&kc_csr - kc_csr.transpose()).abs().max() <= 1e-12 * kscale);
    let mscale = mc.abs().max();
    assert!((&mc - &mc_csr).abs().max() <= 1e-12 * mscale);
    // Total mass is kept: 1^T Mc 1 per component equals the free fine mass.
    let ones = nalgebra::DVector::from_element(nc, 1.0);
    let fine_mass: f64 = (0..nf).filter(|&d| fine.free[d]).map(|d| sys.mass[d]).sum();
    let coarse_mass = (ones.transpose() * &mc_csr * &ones)[(0, 0)];
    assert!((coarse_mass - fine_mass).abs() <= 1e-12 * fine_mass);
}

#[test]
fn coarse_operators_of_a_free_body_keep_the_rigid_modes() {
    let sys = block([6, 5, 4], false);
    let hier = MgHierarchy::from_operator(
        Arc::new(ElementOperator::new(&sys).unwrap()),
        &sys.nodes,
        sys.voxel_size,
        settings(1),
    );
    // A free body is refused as a solver, so build through the parts.
    assert!(hier.is_err());
    let op = ElementOperator::new(&sys).unwrap();
    let grid = Grid::from_mesh(&sys.nodes, sys.voxel_size, &op.elements).unwrap();
    let (g1, parent1, _) = grid.coarsen().unwrap();
    let c1 = galerkin::first_coarse_cells(&op, &grid, &g1, &parent1);
    let (g2, parent2, _) = g1.coarsen().unwrap();
    let c2 = galerkin::next_coarse_cells(&c1, &g1, &g2, &parent2);
    for (g, cells) in [(&g1, &c1), (&g2, &c2)] {
        let h = g.h;
        let csr = galerkin::assemble(g, cells);
        let n = csr.n();
        let scale = csr.k.iter().fold(0.0f64, |m, v| m.max(v.abs()));
        for mode in 0..6 {
            let x: Vec<f64> = (0..n)
                .map(|d| {
                    let gi = g.nodes[d / 3];
                    let p = [
                        gi[0] as f64 * h[0],
                        gi[1] as f64 * h[1],
                        gi[2] as f64 * h[2],
                    ];
                    crate::mg::rigid_motion(mode, p, d % 3)
                })
                .collect();
            let mut y = vec![0.0; n];
            csr.mul_into(&csr.k, &x, &mut y);
            // The block layout the cycle uses is the same matrix with each
            // entry rounded to single precision.
            let rounded: Vec<f64> = csr.k.iter().map(|&v| v as f32 as f64).collect();
            let mut want = vec![0.0; n];
            csr.mul_into(&rounded, &x, &mut want);
            let mut yb = vec![0.0; n];
            csr.block_mul_into(&csr.to_blocks(&csr.k), &x, &mut yb);
            let wmax = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let err = yb
                .iter()
                .zip(&want)
                .fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
            assert!(err <= 1e-13 * wmax.max(1.0), "block rows off by {err:e}");
            let xmax = x.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let ymax = y.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            assert!(
                ymax <= 1e-10 * scale * xmax,
                "mode {mode}: |K x| = {ymax:e}"
            );
        }
    }
}

#[test]
fn mg_pcg_matches_the_direct_solve() {
    let sys = block([9, 7, 12], true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(300)).unwrap());
    assert!(hier.n_levels() >= 3, "levels {:?}", hier.level_dofs());
    let f = top_load(&sys);
    let solver = MgSolver::new(hier.clone(), 1.0, 0.0, 1e-10, 100).unwrap();
    let mut x = vec![0.0; sys.ndof()];
    let stats = solver.solve(&f, &mut x).unwrap();
    assert!(stats.relative_residual <= 1e-10);
    let free = FreeSystem::new(&sys, None, None).unwrap();
    let chol = SparseCholesky::factor(free.k_csr().unwrap()).unwrap();
    let mut u = free.restrict_dofs(&f);
    chol.solve_in_place(&mut u);
    let u = free.expand_dofs(&u);
    let err = x
        .iter()
        .zip(&u)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let norm = u.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(err <= 1e-7 * norm, "relative error {:e}", err / norm);
    // A shifted operator (Newmark's K + c M) too.
    let c = 4.0 / (1e-3f64 * 1e-3);
    let shifted = MgSolver::new(hier.clone(), 1.0, c, 1e-10, 100).unwrap();
    let mut y = vec![0.0; sys.ndof()];
    shifted.solve(&f, &mut y).unwrap();
    let mut ay = vec![0.0; sys.ndof()];
    shifted.apply_fine(&y, &mut ay);
    let r = ay
        .iter()
        .zip(&f)
        .enumerate()
        .filter(|(d, _)| hier_free(&sys, *d))
        .map(|(_, (a, b))| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let fnorm = f.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(r <= 1e-10 * fnorm * 1.0001);
    // The time integrators' cycle, its fine smoother in f32, reaches the
    // same tolerance on the same answer (PCG itself stays in f64).
    let single = MgSolver::single_precision(hier, 1.0, c, 1e-10, 100).unwrap();
    let mut z = vec![0.0; sys.ndof()];
    let stats = single.solve(&f, &mut z).unwrap();
    assert!(stats.relative_residual <= 1e-10);
    let diff = z
        .iter()
        .zip(&y)
        .map(|(a, b)| (a - b).powi(2))
        .sum::<f64>()
        .sqrt();
    let ynorm = y.iter().map(|v| v * v).sum::<f64>().sqrt();
    assert!(
        diff <= 1e-8 * ynorm,
        "relative difference {:e}",
        diff / ynorm
    );
}

fn hier_free(sys: &FemSystem, d: usize) -> bool {
    sys.fixed_dofs.binary_search(&(d as u32)).is_err()
}

fn iterations_to(dims: [usize; 3], tol: f64) -> usize {
    let sys = block(dims, true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(500)).unwrap());
    let solver = MgSolver::new(hier, 1.0, 0.0, tol, 200).unwrap();
    let mut x = vec![0.0; sys.ndof()];
    solver.solve(&top_load(&sys), &mut x).unwrap().iterations
}

#[test]
fn pcg_iterations_do_not_grow_with_the_grid() {
    let its: Vec<usize> = [8, 16, 32]
        .iter()
        .map(|&n| iterations_to([n, n, n], 1e-8))
        .collect();
    let (lo, hi) = (
        *its.iter().min().unwrap() as f64,
        *its.iter().max().unwrap() as f64,
    );
    assert!(hi <= 1.3 * lo, "iterations {its:?} vary by more than 30 %");
}

#[test]
fn two_grid_cycle_contracts_the_error_by_more_than_3() {
    let sys = block([12, 12, 12], true);
    // Two levels: the coarse one (7^3 nodes) solved exactly.
    let hier = Arc::new(MgHierarchy::new(&sys, settings(3 * 7 * 7 * 7)).unwrap());
    assert_eq!(hier.n_levels(), 2);
    let solver = MgSolver::new(hier.clone(), 1.0, 0.0, 1e-12, 1).unwrap();
    let n = sys.ndof();
    let free = &hier.fine.free;
    // Iterate e <- (I - B A) e from a random error; measure in the A norm.
    let mut e: Vec<f64> = pseudo_random(n, 11)
        .into_iter()
        .zip(free)
        .map(|(v, &f)| if f { v } else { 0.0 })
        .collect();
    let anorm = |v: &[f64]| {
        let mut av = vec![0.0; n];
        solver.apply_fine(v, &mut av);
        dot(v, &av).sqrt()
    };
    let mut factors = Vec::new();
    for _ in 0..6 {
        let before = anorm(&e);
        let mut ae = vec![0.0; n];
        solver.apply_fine(&e, &mut ae);
        let mut z = vec![0.0; n];
        solver.precondition(&ae, &mut z);
        e.iter_mut().zip(&z).for_each(|(e, z)| *e -= z);
        factors.push(anorm(&e) / before);
    }
    let rate = *factors.last().unwrap();
    assert!(rate < 0.3, "two-grid convergence factors {factors:?}");
}

#[test]
fn solves_are_bit_for_bit_repeatable_and_thread_count_independent() {
    let sys = block([10, 6, 9], true);
    let f = top_load(&sys);
    let run = |threads: usize| {
        with_threads(threads, || {
            let hier = Arc::new(MgHierarchy::new(&sys, settings(200)).unwrap());
            let solver = MgSolver::new(hier, 1.0, 0.0, 1e-9, 100).unwrap();
            let mut x = vec![0.0; sys.ndof()];
            solver.solve(&f, &mut x).unwrap();
            x.iter().map(|v| v.to_bits()).collect::<Vec<_>>()
        })
    };
    let one = run(1);
    assert_eq!(one, run(1));
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
}

#[test]
fn unreachable_tolerance_fails_with_what_to_change() {
    let sys = block([6, 6, 6], true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(100)).unwrap());
    let solver = MgSolver::new(hier, 1.0, 0.0, 1e-14, 2).unwrap();
    let mut x = vec![0.0; sys.ndof()];
    let err = solver.solve(&top_load(&sys), &mut x).unwrap_err();
    let failure = err
        .downcast_ref::<crate::advice::Failure>()
        .expect("a typed failure");
    use crate::advice::Setting::*;
    assert_eq!(failure.settings(), [Tol, MaxIter, MaxIter, DirectSolver]);
    let text = err.to_string();
    assert!(
        text.contains("max_iter 2 iterations") && text.contains("the direct solver"),
        "{text}"
    );
}

#[test]
fn a_free_body_is_refused_before_iterating() {
    let sys = block([3, 3, 3], false);
    let err = MgHierarchy::new(&sys, settings(10))
        .err()
        .unwrap()
        .to_string();
    assert!(err.contains("no fixed DOFs"), "{err}");
}

#[test]
fn lobpcg_modes_match_arpack_shift_invert() {
    use crate::eigen::modes::{compute_modes, ModeSettings};
    // No symmetry, so no degenerate pair straddles the k-th mode.
    let sys = block_h([7, 5, 11], [1e-3, 1.2e-3, 1e-3], true);
    let k = 6;
    let (reference, _) = compute_modes(
        &sys,
        &ModeSettings {
            k,
            ..Default::default()
        },
    )
    .unwrap();
    let hier = Arc::new(MgHierarchy::new(&sys, settings(400)).unwrap());
    assert!(hier.n_levels() >= 3);
    let found = lobpcg::lowest_modes(
        hier,
        lobpcg::LobpcgSettings {
            k,
            block: 10,
            tol: 1e-9,
            max_iter: 200,
        },
    )
    .unwrap();
    for (a, b) in found.values.iter().zip(&reference.eigenvalues) {
        assert!((a - b).abs() <= 1e-8 * b, "eigenvalue {a} against {b}");
    }
    assert!(
        found.residuals.iter().all(|&r| r <= 1e-9),
        "{:?}",
        found.residuals
    );
    // Principal angles: the part of each found vector outside the ARPACK
    // subspace, in the M norm.
    let n = sys.ndof();
    let y: Vec<Vec<f64>> = (0..k).map(|i| reference.vectors.row(i).to_vec()).collect();
    let mdot = |a: &[f64], b: &[f64]| -> f64 { (0..n).map(|d| a[d] * sys.mass[d] * b[d]).sum() };
    let mut sin2 = 0.0;
    for x in &found.vectors {
        let mut z = x.clone();
        for yi in &y {
            let c = mdot(yi, x);
            z.iter_mut().zip(yi).for_each(|(z, y)| *z -= c * y);
        }
        sin2 += mdot(&z, &z);
    }
    assert!(
        sin2.sqrt() < 1e-6,
        "largest principal angle up to {:e}",
        sin2.sqrt()
    );
}

#[test]
fn a_semidefinite_coarse_matrix_is_factored_and_consistent_systems_solved() {
    // Two coarse DOFs that reach only the same fine DOF: equal columns.
    // P = [1, 1, 0; 0, 0, 1] (fine x coarse), A = diag(0.1, 3) on the fine.
    let p = [[1.0, 1.0, 0.0], [0.0, 0.0, 1.0]];
    let a = [0.1, 3.0];
    let mut tri = sprs::TriMat::new((3, 3));
    for i in 0..3 {
        for j in 0..3 {
            let v: f64 = (0..2).map(|f| p[f][i] * a[f] * p[f][j]).sum();
            if v != 0.0 {
                tri.add_triplet(i, j, v);
            }
        }
    }
    let m: sprs::CsMat<f64> = tri.to_csr();
    // Rounding leaves the second pivot 0.1 - 0.1^2 / 0.1 slightly negative.
    assert!(
        SparseCholesky::factor(&m).is_err(),
        "plain Cholesky refuses"
    );
    let chol = super::factor_coarse(&m).unwrap();
    // A consistent right-hand side P^T r: the correction P x on the fine
    // DOFs solves A (P x) = r there.
    let r = [0.4, 6.0];
    let mut x: Vec<f64> = (0..3)
        .map(|i| (0..2).map(|f| p[f][i] * r[f]).sum())
        .collect();
    chol.solve_in_place(&mut x);
    for f in 0..2 {
        let px: f64 = (0..3).map(|i| p[f][i] * x[i]).sum();
        assert!(
            (a[f] * px - r[f]).abs() < 1e-6 * r[f],
            "fine DOF {f}: {}",
            a[f] * px
        );
    }
}

#[test]
fn projected_solves_reach_the_same_answer_and_reuse_earlier_ones() {
    use super::projection::SolutionSpace;
    let sys = block([8, 6, 10], true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(300)).unwrap());
    let c = 4.0 / (1e-3f64 * 1e-3);
    let solver = MgSolver::new(hier, 1.0, c, 1e-10, 100).unwrap();
    let f = top_load(&sys);
    let n = sys.ndof();
    // Pseudo-random right-hand sides, zero at the fixed DOFs.
    let random_free = |seed| -> Vec<f64> {
        crate::mg::pseudo_random(n, seed)
            .iter()
            .enumerate()
            .map(|(d, v)| if hier_free(&sys, d) { *v } else { 0.0 })
            .collect()
    };
    let g = random_free(11);
    // Six: a full group of four basis vectors and a remainder on one pass.
    let mut space = SolutionSpace::new(6);
    let solve_both = |space: &mut SolutionSpace, b: &[f64]| {
        let mut plain = vec![0.0; n];
        let plain_stats = solver.solve(b, &mut plain).unwrap();
        let mut projected = vec![0.0; n];
        let stats = space.solve(&solver, b, &mut projected).unwrap();
        let err = plain
            .iter()
            .zip(&projected)
            .map(|(a, b)| (a - b).powi(2))
            .sum::<f64>()
            .sqrt();
        let norm = plain.iter().map(|v| v * v).sum::<f64>().sqrt();
        assert!(err <= 1e-8 * norm, "relative difference {:e}", err / norm);
        assert!(stats.relative_residual <= 1e-10);
        (plain_stats.iterations, stats.iterations)
    };
    let (plain, first) = solve_both(&mut space, &f);
    assert_eq!(first, plain, "an empty space changes nothing");
    assert!(plain > 3);
    assert_eq!(space.len(), 1);
    // A multiple of a solved right-hand side lies in the span: no iterations.
    let f3: Vec<f64> = f.iter().map(|v| -3.0 * v).collect();
    let (_, again) = solve_both(&mut space, &f3);
    assert_eq!(again, 0);
    // A combination of two solved ones too, once both are in.
    solve_both(&mut space, &g);
    assert_eq!(space.len(), 2);
    let mix: Vec<f64> = f.iter().zip(&g).map(|(a, b)| 0.7 * a - 2.0 * b).collect();
    let (plain_mix, projected_mix) = solve_both(&mut space, &mix);
    assert!(plain_mix > 3);
    assert!(projected_mix <= 1, "{projected_mix} iterations");
    // The capacity bounds the space.
    for seed in 20..28 {
        solve_both(&mut space, &random_free(seed));
    }
    assert_eq!(space.len(), 6);
}

#[test]
fn a_full_space_keeps_the_direction_that_carries_the_solutions() {
    use super::projection::SolutionSpace;
    let sys = block([8, 6, 10], true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(300)).unwrap());
    let solver = MgSolver::new(hier, 1.0, 4e6, 1e-10, 100).unwrap();
    let f = top_load(&sys);
    let n = sys.ndof();
    let norm = |v: &[f64]| v.iter().map(|x| x * x).sum::<f64>().sqrt();
    // Small changes of one large load, as a time step sees them: more
    // solves than the space holds.
    let mut space = SolutionSpace::new(3);
    let mut x = vec![0.0; n];
    space.solve(&solver, &f, &mut x).unwrap();
    for seed in 40..48 {
        let g = crate::mg::pseudo_random(n, seed);
        let scale = 1e-3 * norm(&f) / norm(&g);
        let b: Vec<f64> = (0..n)
            .map(|d| {
                if hier_free(&sys, d) {
                    f[d] + scale * g[d]
                } else {
                    0.0
                }
            })
            .collect();
        let stats = space.solve(&solver, &b, &mut x).unwrap();
        // Every answer meets the residual test on its true residual.
        let mut ax = vec![0.0; n];
        solver.apply_fine(&x, &mut ax);
        let r: Vec<f64> = b.iter().zip(&ax).map(|(b, a)| b - a).collect();
        assert!(
            norm(&r) <= 1.0001e-10 * norm(&b),
            "residual {:e}",
            norm(&r) / norm(&b)
        );
        assert!(stats.iterations > 0);
        assert!(space.len() <= 3);
    }
    // The large load's direction was kept, though it is the oldest.
    let f2: Vec<f64> = f.iter().map(|v| 2.0 * v).collect();
    let stats = space.solve(&solver, &f2, &mut x).unwrap();
    let plain = solver.solve(&f2, &mut vec![0.0; n]).unwrap().iterations;
    assert!(
        stats.iterations * 2 <= plain,
        "{} iterations from the space, {plain} from zero",
        stats.iterations
    );
}

#[test]
fn lobpcg_is_bit_for_bit_repeatable_for_a_thread_count() {
    // Over 2 x 8192 DOFs, so the tall-skinny products split into several
    // row chunks. (Across thread counts the start differs in its last bits:
    // the coarse level's sparse Cholesky splits its dense updates by
    // threads.)
    let sys = block_h([24, 14, 16], [1e-3, 1.1e-3, 1.3e-3], true);
    assert!(sys.ndof() > 2 * 8192);
    let run = |threads: usize| {
        with_threads(threads, || {
            let hier = Arc::new(MgHierarchy::new(&sys, settings(400)).unwrap());
            let found = lobpcg::lowest_modes(
                hier,
                lobpcg::LobpcgSettings {
                    k: 4,
                    block: 6,
                    tol: 1e-8,
                    max_iter: 100,
                },
            )
            .unwrap();
            let mut bits: Vec<u64> = found.values.iter().map(|v| v.to_bits()).collect();
            for v in &found.vectors {
                bits.extend(v.iter().map(|x| x.to_bits()));
            }
            bits
        })
    };
    let same = |a: &[u64], b: &[u64]| -> Result<(), String> {
        match a.iter().zip(b).position(|(x, y)| x != y) {
            None if a.len() == b.len() => Ok(()),
            None => Err(format!("lengths {} and {}", a.len(), b.len())),
            Some(i) => Err(format!(
                "first difference at {i}: {} against {}",
                f64::from_bits(a[i]),
                f64::from_bits(b[i])
            )),
        }
    };
    same(&run(1), &run(1)).unwrap();
    same(&run(2), &run(2)).unwrap();
    same(&run(3), &run(3)).unwrap();
}

#[test]
fn node_block_inverse_inverts_the_active_dofs_and_zeroes_the_rest() {
    let b = [4.0, 1.0, 0.5, 1.0, 3.0, -0.2, 0.5, -0.2, 2.0];
    let inv = super::block_inverse(&b);
    for r in 0..3 {
        for c in 0..3 {
            let p: f64 = (0..3).map(|k| inv[3 * r + k] * b[3 * k + c]).sum();
            assert!((p - (r == c) as u8 as f64).abs() < 1e-14, "({r}, {c}): {p}");
        }
    }
    // DOF 1 inactive (zero row and column): the inverse of the 0/2 block.
    let masked = [4.0, 0.0, 0.5, 0.0, 0.0, 0.0, 0.5, 0.0, 2.0];
    let inv = super::block_inverse(&masked);
    let det = 4.0 * 2.0 - 0.25;
    let want = [
        2.0 / det,
        0.0,
        -0.5 / det,
        0.0,
        0.0,
        0.0,
        -0.5 / det,
        0.0,
        4.0 / det,
    ];
    for (v, w) in inv.iter().zip(want) {
        assert!((v - w).abs() < 1e-15, "{inv:?}");
    }
}

#[test]
fn coarse_band_rows_equal_the_assembled_galerkin_rows() {
    // 20 x 16 x 14 voxels with a shaft along z, two materials split at
    // x = 10, clamped at z = 0: coarse levels with interior runs of two
    // classes, partial cells, material interfaces and masked supports.
    let mut voxels = Vec::new();
    for k in 0..14 {
        for j in 0..16 {
            for i in 0..20 {
                if !((13..16).contains(&i) && (6..9).contains(&j)) {
                    voxels.push([i, j, k]);
                }
            }
        }
    }
    let mut level =
        crate::springs::lattice::level_from_voxels(&voxels, [1e-3, 1e-3, 1.2e-3], [0.0; 3]);
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0)
        .collect();
    for (e, v) in level.voxels.iter().enumerate() {
        level.material[e] = if v[0] < 10 { 1 } else { 2 };
    }
    let mut soft = material(1e4);
    soft.label = 1;
    let mut stiff = material(6e5);
    stiff.label = 2;
    let table = MaterialTable {
        materials: vec![soft, stiff],
        fallback: None,
        element: Default::default(),
    };
    let sys = assemble(&level, &table, 0.0, 0.0).unwrap();
    let hier = Arc::new(MgHierarchy::new(&sys, settings(200)).unwrap());
    assert!(hier.n_levels() >= 3, "{} levels", hier.n_levels());
    let band = hier.band_nodes();
    assert!(
        band[1] > 0 && band[1] < hier.grids[1].n_nodes(),
        "level 1: {} of {} nodes in the band",
        band[1],
        hier.grids[1].n_nodes()
    );
    for (a, b) in [(1.0, 0.0), (0.5, 3e7)] {
        let solver = MgSolver::new(hier.clone(), a, b, 1e-8, 10).unwrap();
        for l in 1..hier.n_levels() {
            let csr = &hier.coarse[l - 1];
            let x = pseudo_random(csr.n(), l as u64);
            let values = csr.combine(a, b);
            let mut want = vec![0.0; csr.n()];
            csr.mul_into(&values, &x, &mut want);
            // The rows outside the band hold single-precision values
            // (`BlockCsr::to_blocks`): those of the rounded matrix.
            let rounded: Vec<f64> = values.iter().map(|&v| v as f32 as f64).collect();
            let mut want_rounded = vec![0.0; csr.n()];
            csr.mul_into(&rounded, &x, &mut want_rounded);
            let mut in_band = vec![false; csr.n()];
            for range in &hier.coarse_bands[l - 1].ranges {
                for run in &range.runs {
                    let first = 3 * run.first as usize;
                    in_band[first..first + 3 * run.len as usize].fill(true);
                }
            }
            let mut got = vec![0.0; csr.n()];
            solver.apply_level(l, &x, &mut got);
            let scale = want.iter().fold(0.0f64, |m, v| m.max(v.abs()));
            let err = |reference: &[f64], band: bool| {
                (0..csr.n())
                    .filter(|&i| in_band[i] == band)
                    .fold(0.0f64, |m, i| m.max((got[i] - reference[i]).abs()))
            };
            let (err_band, err_rest) = (err(&want, true), err(&want_rounded, false));
            assert!(
                err_band <= 1e-12 * scale && err_rest <= 1e-12 * scale,
                "level {l}, shift ({a}, {b}): error {err_band:e} in the band, {err_rest:e} outside, of {scale:e}"
            );
        }
    }
}

#[test]
fn the_smoothed_interval_follows_the_poisson_ratio() {
    let with_nu = |nu: f64| Material {
        poisson_ratio: nu,
        ..material(1e5)
    };
    let lower = |nus: &[f64]| {
        let mats: Vec<Material> = nus.iter().map(|&nu| with_nu(nu)).collect();
        MgSettings::for_materials(&mats).lower
    };
    assert!((lower(&[0.3]) - 2.0 / 21.0).abs() < 1e-15);
    // The largest ratio decides.
    assert!((lower(&[0.3, 0.45]) - 1.0 / 33.0).abs() < 1e-15);
    // On a nearly incompressible block, the interval for its ratio takes
    // fewer iterations than the one for 0.3.
    // The phantom's anisotropic voxels, so that there are 4 levels.
    let mut level = box_level([32, 32, 10], [0.33e-3, 0.33e-3, 1e-3]);
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0)
        .collect();
    let sys = assemble(&level, &MaterialTable::homogeneous(with_nu(0.45)), 0.0, 0.0).unwrap();
    let iterations = |s: MgSettings| {
        let hier = Arc::new(
            MgHierarchy::new(
                &sys,
                MgSettings {
                    coarsest_dofs: 500,
                    ..s
                },
            )
            .unwrap(),
        );
        let solver = MgSolver::new(hier, 1.0, 0.0, 1e-8, 200).unwrap();
        let mut x = vec![0.0; sys.ndof()];
        solver.solve(&top_load(&sys), &mut x).unwrap().iterations
    };
    let own = iterations(MgSettings::for_materials(&sys.materials));
    let generic = iterations(MgSettings::default());
    assert!(own < generic, "{own} iterations against {generic}");
}

/// A clamped 8^3 block, with or without a one-voxel column six voxels
/// tall standing on a corner of its top.
fn block_with_spike(spike: bool) -> FemSystem {
    let mut level = box_level([8, 8, 14], [1e-3; 3]);
    keep_voxels(&mut level, |v| {
        v[2] < 8 || (spike && v[0] == 0 && v[1] == 0)
    });
    // The box's empty upper nodes are fixed with the clamped base.
    let mut used = vec![false; level.nodes.len()];
    level
        .elements
        .iter()
        .flatten()
        .for_each(|&n| used[n as usize] = true);
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0 || !used[n as usize])
        .collect();
    assemble(&level, &MaterialTable::homogeneous(material(1e5)), 0.0, 0.0).unwrap()
}

#[test]
fn the_slowest_error_of_the_cycle_sits_on_a_slender_spike() {
    let slow = |spike| {
        let sys = block_with_spike(spike);
        // The cycle without the patch smoother, which takes this error.
        let plain = MgSettings {
            thin_fraction: 0.0,
            ..settings(200)
        };
        let hier = Arc::new(MgHierarchy::new(&sys, plain).unwrap());
        let solver = MgSolver::new(hier, 1.0, 0.0, 1e-8, 100).unwrap();
        (sys, solver.slowest_error(40))
    };
    let (_, plain) = slow(false);
    let (sys, spiked) = slow(true);
    assert!(
        plain.factor < 0.3,
        "factor {:.3} on the plain block",
        plain.factor
    );
    // Measured 0.82: the column's bending is a low-energy error that the
    // smoother barely touches and the coarse trilinear cells represent
    // too stiffly.
    assert!(
        spiked.factor > 0.6,
        "factor {:.3} with the spike",
        spiked.factor
    );
    let on_spike = spiked
        .nodes_holding(0.5)
        .iter()
        .all(|&n| sys.nodes[n][2] > 8e-3 - 1e-9);
    assert!(on_spike, "half the slow error's energy is not on the spike");
    let total: f64 = spiked.node_energy.iter().sum();
    assert!((total - 1.0).abs() < 1e-9, "energy sums to {total}");
}

#[test]
fn patches_on_the_spike_take_its_slow_error() {
    let sys = block_with_spike(true);
    let slow = |thin_fraction| {
        let s = MgSettings {
            thin_fraction,
            ..settings(200)
        };
        let hier = Arc::new(MgHierarchy::new(&sys, s).unwrap());
        let thin: Vec<usize> = (0..hier.thin.len()).filter(|&c| hier.thin[c]).collect();
        let solver = MgSolver::new(hier.clone(), 1.0, 0.0, 1e-8, 100).unwrap();
        (thin, solver.patch_counts(), solver.slowest_error(40).factor)
    };
    let (none, counts, plain) = slow(0.0);
    assert!(none.is_empty() && counts == (0, 0));
    // Measured 0.82 without patches.
    assert!(plain > 0.6, "factor {plain:.3} without patches");
    let cells = sys.elements.len();
    let corner = |e: usize| {
        let mut lo = [f64::INFINITY; 3];
        for &n in &sys.elements[e] {
            for c in 0..3 {
                lo[c] = lo[c].min(sys.nodes[n as usize][c]);
            }
        }
        lo.map(|x| (x / 1e-3).round() as i64)
    };
    let spike_cells: Vec<usize> = (0..cells).filter(|&e| corner(e)[2] >= 8).collect();
    assert_eq!(spike_cells.len(), 6);
    // Cells two voxels or more inside the 8^3 block: their parents' 27
    // coarse neighbours are all full, so no threshold calls them thin.
    let deep: Vec<usize> = (0..cells)
        .filter(|&e| corner(e).iter().all(|&i| (2..=5).contains(&i)))
        .collect();
    assert_eq!(deep.len(), 64);
    // 0.35 takes the spike's 6 cells and the block corner under it and
    // leaves the rest of the block to the cycle (measured 0.22); the
    // default 0.5 also takes the block's faces where the coarse cells
    // overhang it.
    for fraction in [0.35, MgSettings::default().thin_fraction] {
        let (thin, (patches, nodes), patched) = slow(fraction);
        assert!(
            patched < 0.3,
            "factor {patched:.3} with patches at {fraction}"
        );
        assert!(
            spike_cells.iter().all(|c| thin.contains(c)),
            "spike cells not all thin at {fraction}"
        );
        assert!(
            deep.iter().all(|c| !thin.contains(c)),
            "a cell deep inside the block is thin at {fraction}"
        );
        assert!(patches >= 1, "no patches at {fraction}");
        if fraction == 0.35 {
            assert!(
                thin.len() < cells / 5,
                "{} of {cells} cells thin",
                thin.len()
            );
            assert!(nodes < sys.nodes.len() / 5, "{nodes} patch nodes");
        }
    }
    // The eigensolver's cycle has no patch stage.
    let hier = Arc::new(MgHierarchy::new(&sys, settings(200)).unwrap());
    let bare = MgSolver::single_precision(hier, 1.0, 0.0, 1e-8, 1).unwrap();
    assert_eq!(bare.patch_counts(), (0, 0));
}

#[test]
fn the_patched_cycle_stays_a_symmetric_positive_preconditioner() {
    let sys = block_with_spike(true);
    let hier = Arc::new(MgHierarchy::new(&sys, settings(200)).unwrap());
    // Plain and shifted (Newmark's K + c M) operators.
    for b in [0.0, 4e6] {
        let solver = MgSolver::new(hier.clone(), 1.0, b, 1e-8, 100).unwrap();
        assert!(solver.patch_counts().0 >= 1, "no patches");
        let free = |v: Vec<f64>| -> Vec<f64> {
            v.into_iter()
                .enumerate()
                .map(|(d, x)| if hier_free(&sys, d) { x } else { 0.0 })
                .collect()
        };
        let r1 = free(crate::mg::pseudo_random(sys.ndof(), 3));
        let r2 = free(crate::mg::pseudo_random(sys.ndof(), 5));
        let (mut z1, mut z2) = (vec![0.0; sys.ndof()], vec![0.0; sys.ndof()]);
        solver.precondition(&r1, &mut z1);
        solver.precondition(&r2, &mut z2);
        let dot = |a: &[f64], b: &[f64]| a.iter().zip(b).map(|(x, y)| x * y).sum::<f64>();
        let (a, c) = (dot(&r2, &z1), dot(&r1, &z2));
        let scale = (dot(&r1, &z1) * dot(&r2, &z2)).sqrt();
        assert!(
            (a - c).abs() <= 1e-12 * scale,
            "r2.Br1 {a:e} vs r1.Br2 {c:e}"
        );
        assert!(dot(&r1, &z1) > 0.0 && dot(&r2, &z2) > 0.0);
    }
}
