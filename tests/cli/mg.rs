//! The multigrid solver behind vx-simulate and vx-modes (--solver mg)
//! against the sparse Cholesky on the phantom's level-4 and level-8 systems.

use std::path::Path;

use crate::util::*;

/// The full-size phantom's systems of levels 4 and 8 (from its ground
/// truth, the pipeline's supports and loads and a 100 MPa muscle).
fn phantom_systems(d: &TestDir) -> (String, String) {
    let t = "--threads=2";
    run(
        "vx-phantom",
        &[
            "muscle",
            "-o",
            &d.arg("slices"),
            "--truth",
            &d.arg("truth.h5"),
            t,
        ],
    )
    .ok();
    run(
        "vx-pyramid",
        &[
            &d.arg("truth.h5"),
            "-o",
            &d.arg("hierarchy.h5"),
            "--levels",
            "4,8",
            "--fixed",
            "bottom:long:4mm",
            "--loaded",
            "top:long:4mm",
            t,
        ],
    )
    .ok();
    let mut out = Vec::new();
    for level in ["4", "8"] {
        let sys = d.arg(&format!("system_{level}.h5"));
        run(
            "vx-assemble",
            &[
                &d.arg("hierarchy.h5"),
                "--level",
                level,
                "-o",
                &sys,
                "--youngs",
                "1e8",
                "--poisson",
                "0.45",
                "--alpha",
                "8",
                t,
            ],
        )
        .ok();
        out.push(sys);
    }
    (out[0].clone(), out[1].clone())
}

fn trajectory(path: &str) -> voxsim::model::Trajectory {
    voxsim::io::trajectory::read(Path::new(path)).unwrap()
}

/// Largest per-frame ||a - b|| over the largest ||b|| of the run.
fn relative_difference(a: &voxsim::model::Trajectory, b: &voxsim::model::Trajectory) -> f64 {
    assert_eq!(a.frames.len(), b.frames.len());
    let norm = |u: &[[f64; 3]]| u.as_flattened().iter().map(|v| v * v).sum::<f64>().sqrt();
    let scale = b
        .frames
        .iter()
        .map(|f| norm(&f.displacement))
        .fold(0.0f64, f64::max);
    let worst = a
        .frames
        .iter()
        .zip(&b.frames)
        .map(|(fa, fb)| {
            fa.displacement
                .as_flattened()
                .iter()
                .zip(fb.displacement.as_flattened())
                .map(|(x, y)| (x - y).powi(2))
                .sum::<f64>()
                .sqrt()
        })
        .fold(0.0f64, f64::max);
    assert!(scale > 0.0);
    worst / scale
}

fn root_attr_u64(path: &str, name: &str) -> u64 {
    {
        let f = hdf5::File::open(path).unwrap();
        f.attr(name).unwrap().read_scalar::<u64>().unwrap()
    }
}

fn root_attr_f64(path: &str, name: &str) -> f64 {
    {
        let f = hdf5::File::open(path).unwrap();
        f.attr(name).unwrap().read_scalar::<f64>().unwrap()
    }
}

/// vx-simulate's static 1000 N case at --tol 1e-10, f64 frames.
fn static_run(sys: &str, solver: &str, out: &str) {
    run(
        "vx-simulate",
        &[
            sys,
            "--method",
            "static",
            "--force",
            "0,0,1000",
            "--solver",
            solver,
            "--tol",
            "1e-10",
            "--precision",
            "f64",
            "-o",
            out,
            "--threads=2",
        ],
    )
    .ok();
}

#[test]
fn mg_matches_direct_on_the_phantom_static_newmark_and_modes() {
    let d = TestDir::new("mg-phantom");
    let (sys4, sys8) = phantom_systems(&d);
    let t = "--threads=2";
    // Static 1000 N at levels 4 and 8: relative error <= 1e-7 at --tol 1e-10.
    for sys in [&sys4, &sys8] {
        let mut paths = Vec::new();
        for solver in ["mg", "direct"] {
            let out = format!("{sys}.static_{solver}.h5");
            static_run(sys, solver, &out);
            paths.push(out);
        }
        let err = relative_difference(&trajectory(&paths[0]), &trajectory(&paths[1]));
        assert!(err <= 1e-7, "{sys}: mg against direct {err:e}");
        assert!(root_attr_u64(&paths[0], "solver_iterations") > 0);
        assert!(root_attr_f64(&paths[0], "solver_residual") <= 1e-10);
        // The same bytes again for the same thread count.
        let again = format!("{sys}.static_mg_again.h5");
        static_run(sys, "mg", &again);
        run("vx-diff", &[&paths[0], &again, "--abs", "0"]).ok();
    }
    // Newmark at level 8 (the pipeline's dynamic level): every step's solve
    // by mg, warm-started; trajectories within 1e-7.
    let mut paths = Vec::new();
    for (solver, projection) in [("mg", "48"), ("direct", "48"), ("mg", "0")] {
        let out = d.arg(&format!("newmark_{solver}_{projection}.h5"));
        run(
            "vx-simulate",
            &[
                &sys8,
                "--projection",
                projection,
                "--method",
                "direct",
                "--scheme",
                "newmark",
                "--force",
                "0,0,1000",
                "--dt",
                "1e-3",
                "--duration",
                "0.03",
                "--frame-every",
                "3",
                "--solver",
                solver,
                "--tol",
                "1e-12",
                "--precision",
                "f64",
                "-o",
                &out,
                t,
            ],
        )
        .ok();
        paths.push(out);
    }
    let err = relative_difference(&trajectory(&paths[0]), &trajectory(&paths[1]));
    assert!(err <= 1e-7, "Newmark mg against direct {err:e}");
    // One solve per step.
    assert_eq!(root_attr_u64(&paths[0], "solver_solves"), 30);
    // Starting from the earlier solutions changes the start, not the
    // answer, and saves iterations.
    let err = relative_difference(&trajectory(&paths[2]), &trajectory(&paths[1]));
    assert!(
        err <= 1e-7,
        "Newmark mg without projection against direct {err:e}"
    );
    assert_eq!(root_attr_u64(&paths[0], "solver_projection"), 48);
    assert_eq!(root_attr_u64(&paths[2], "solver_projection"), 0);
    let (with, without) = (
        root_attr_u64(&paths[0], "solver_iterations"),
        root_attr_u64(&paths[2], "solver_iterations"),
    );
    assert!(
        with < without,
        "{with} PCG iterations with projection, {without} without"
    );
}

#[test]
fn mg_modes_match_arpack_at_level_4() {
    let d = TestDir::new("mg-modes");
    let (sys4, _) = phantom_systems(&d);
    let t = "--threads=2";
    let (mg, direct) = (d.arg("modes_mg.h5"), d.arg("modes_direct.h5"));
    run(
        "vx-modes",
        &[
            &sys4, "--modes", "12", "--solver", "mg", "--tol", "1e-9", "-o", &mg, t,
        ],
    )
    .ok();
    run(
        "vx-modes",
        &[
            &sys4, "--modes", "12", "--solver", "direct", "-o", &direct, t,
        ],
    )
    .ok();
    let (a, b) = {
        (
            voxsim::io::modes::read(Path::new(&mg)).unwrap(),
            voxsim::io::modes::read(Path::new(&direct)).unwrap(),
        )
    };
    assert_eq!(a.method, "lobpcg-mg");
    assert_eq!(b.method, "arpack-shift-invert");
    for (x, y) in a.eigenvalues.iter().zip(&b.eigenvalues) {
        assert!((x - y).abs() <= 1e-8 * y, "eigenvalue {x} against {y}");
    }
    assert!(a.residuals.iter().all(|&r| r <= 1e-8), "{:?}", a.residuals);
    // Principal angles between the two 12-dimensional subspaces (M inner
    // product): the part of each mg vector outside ARPACK's.
    let sys = voxsim::io::system::read(Path::new(&sys4)).unwrap();
    let m = &sys.mass;
    let mdot =
        |p: &[f64], q: &[f64]| -> f64 { p.iter().zip(q).zip(m).map(|((p, q), m)| p * m * q).sum() };
    let mut sin2 = 0.0;
    for i in 0..a.eigenvalues.len() {
        let x = a.vectors.row(i).to_vec();
        let mut z = x.clone();
        for j in 0..b.eigenvalues.len() {
            let y = b.vectors.row(j).to_vec();
            let c = mdot(&y, &x);
            z.iter_mut().zip(&y).for_each(|(z, y)| *z -= c * y);
        }
        sin2 += mdot(&z, &z);
    }
    assert!(
        sin2.sqrt() < 1e-6,
        "principal angles up to {:e}",
        sin2.sqrt()
    );
}

#[test]
fn mg_failures_are_one_line_errors() {
    let d = TestDir::new("mg-errors");
    let (sys4, _) = phantom_systems(&d);
    let out = d.arg("out.h5");
    run(
        "vx-simulate",
        &[
            &sys4,
            "--method",
            "static",
            "--force",
            "0,0,1000",
            "--solver",
            "mg",
            "--max-iter",
            "2",
            "-o",
            &out,
        ],
    )
    .one_line_error(&[
        "did not reach",
        "--max-iter 2",
        "--solver direct",
        "system_4.h5",
    ]);
    assert!(!Path::new(&out).exists());
    run(
        "vx-modes",
        &[&sys4, "--solver", "mg", "--max-iter", "1", "-o", &out],
    )
    .one_line_error(&["LOBPCG did not converge", "--max-iter"]);
    run(
        "vx-modes",
        &[
            &sys4,
            "--solver",
            "mg",
            "--region",
            "-1,-1,0.045,1,1,1",
            "-o",
            &out,
        ],
    )
    .usage_error(&["--region", "--solver direct"]);
    // A free body: no multigrid (K is singular), with the direct path's words.
    let free = d.arg("free.h5");
    {
        let mut s = voxsim::io::system::read(Path::new(&sys4)).unwrap();
        s.fixed_dofs.clear();
        s.fixed_nodes.clear();
        voxsim::io::system::write(Path::new(&free), &s, &voxsim::io::Provenance::default())
            .unwrap();
    };
    run(
        "vx-simulate",
        &[
            &free, "--method", "static", "--force", "0,0,1000", "--solver", "mg", "-o", &out,
        ],
    )
    .one_line_error(&["no fixed DOFs", "singular"]);
    assert!(leftovers(&d.path).iter().all(|f| !f.contains("out.h5")));
}
