//! vx-assemble (FEM) and vx-modes.

use crate::util::*;
use voxsim::fem::assemble::{assemble, box_level, MaterialTable};
use voxsim::model::Material;

fn muscle() -> Material {
    Material {
        name: "muscle".into(),
        label: 1,
        youngs_modulus: 25e3,
        poisson_ratio: 0.45,
        density: 1060.0,
    }
}

/// Write a small clamped (or free) block as a voxsim/system file.
fn write_block(dir: &TestDir, name: &str, clamped: bool) -> String {
    let mut level = box_level([3, 2, 4], [1e-3; 3]);
    if clamped {
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&n| level.node_grid[n as usize][2] == 0)
            .collect();
    }
    level.loaded_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 4)
        .collect();
    let sys = assemble(&level, &MaterialTable::homogeneous(muscle()), 0.5, 1e-4).unwrap();
    let path = dir.join(name);
    voxsim::io::system::write(&path, &sys, &voxsim::io::Provenance::default()).unwrap();
    path.display().to_string()
}

#[test]
fn system_file_round_trips() {
    let dir = TestDir::new("fem-roundtrip");
    let p = write_block(&dir, "sys.h5", true);
    let back = voxsim::io::system::read(std::path::Path::new(&p)).unwrap();
    assert_eq!(back.stiffness.nnz(), back.stiffness.indices().len());
    assert_eq!(back.ndof(), 3 * 4 * 3 * 5);
    assert_eq!(back.alpha, 0.5);
    assert_eq!(back.materials, vec![muscle()]);
    let total: f64 = back.mass.iter().step_by(3).sum();
    assert!((total - 1060.0 * 24e-9).abs() < 1e-12 * total);
}

#[test]
fn modes_of_a_clamped_block() {
    let dir = TestDir::new("fem-modes");
    let sys = write_block(&dir, "sys.h5", true);
    let out = dir.arg("modes.h5");
    run("vx-modes", &[&sys, "-o", &out, "--modes", "5"]).ok();
    let modes = voxsim::io::modes::read(std::path::Path::new(&out)).unwrap();
    assert_eq!(modes.eigenvalues.len(), 5);
    assert!(
        modes.residuals.iter().all(|&r| r < 1e-8),
        "{:?}",
        modes.residuals
    );
    assert!(modes.eigenvalues.windows(2).all(|w| w[0] <= w[1]));
    assert!(modes.eigenvalues[0] > 0.0);
    // Deterministic: the same numbers again (the files differ only in
    // their command-line attributes).
    let out2 = dir.arg("modes2.h5");
    run("vx-modes", &[&sys, "-o", &out2, "--modes", "5"]).ok();
    let again = voxsim::io::modes::read(std::path::Path::new(&out2)).unwrap();
    assert!(modes == again, "a second run gave different modes");
}

#[test]
fn free_block_needs_negative_shift() {
    let dir = TestDir::new("fem-free");
    let sys = write_block(&dir, "free.h5", false);
    let out = dir.arg("modes.h5");
    run("vx-modes", &[&sys, "-o", &out, "--modes", "8"]).ok();
    let modes = voxsim::io::modes::read(std::path::Path::new(&out)).unwrap();
    assert!(modes.sigma < 0.0);
    assert!(modes.eigenvalues[..6]
        .iter()
        .all(|l| l.abs() < 1e-8 * modes.eigenvalues[6]));
    run(
        "vx-modes",
        &[&sys, "-o", &out, "--modes", "8", "--sigma", "0"],
    )
    .one_line_error(&["--sigma", "negative"]);
}

#[test]
fn modes_bad_inputs() {
    let dir = TestDir::new("fem-bad");
    let sys = write_block(&dir, "sys.h5", true);
    let out = dir.arg("m.h5");
    run("vx-modes", &[&dir.arg("nope.h5"), "-o", &out]).one_line_error(&["nope.h5"]);
    run("vx-modes", &[&sys, "-o", &out, "--modes", "0"]).one_line_error(&["--modes"]);
    run("vx-modes", &[&sys, "-o", &out, "--modes", "1000"]).one_line_error(&["free DOFs"]);
    run("vx-modes", &[&sys, "-o", &out, "--region", "1,2,3"]).one_line_error(&["--region"]);
    run("vx-modes", &[&sys, "-o", &out, "--region", "5,5,5,6,6,6"]).one_line_error(&["region"]);
    // A modes file is not a system.
    run("vx-modes", &[&sys, "-o", &out, "--modes", "2"]).ok();
    run("vx-modes", &[&out, "-o", &dir.arg("x.h5")]).one_line_error(&["schema", "voxsim/system"]);
    assert!(leftovers(&dir.path).is_empty());
}
