//! vx-simulate (FEM), vx-refine, vx-compare.

use std::path::Path;

use voxsim::io::Provenance;
use voxsim::model::{Energy, Frame, Precision, StressField, Trajectory, TrajectoryHeader};

use crate::util::*;

fn write_trajectory(path: &Path, scale: f64) {
    let frames = (0..30)
        .map(|i| {
            let t = i as f64 * 0.01;
            let x = scale * (1.0 - (2.0 * std::f64::consts::PI * 5.0 * t).cos());
            Frame {
                time: t,
                displacement: vec![[0.0; 3], [x, 0.0, 0.5 * x], [0.0, x, 0.0]],
                velocity: None,
                stress: vec![x],
                energy: Energy::default(),
            }
        })
        .collect();
    let traj = Trajectory {
        header: TrajectoryHeader {
            level: 2,
            method: "direct".into(),
            scheme: "newmark".into(),
            n_nodes: 3,
            n_elements: 1,
            stress_field: StressField::VonMises,
            precision: Precision::F64,
            with_velocity: false,
        },
        frames,
    };
    hdf5_in_process(|| {
        voxsim::io::trajectory::write(path, &traj, None, &Provenance::default()).unwrap()
    });
}

#[test]
fn compare_of_a_trajectory_with_itself_is_zero() {
    let d = TestDir::new("compare-self");
    write_trajectory(&d.join("a.h5"), 1e-3);
    let r = run(
        "vx-compare",
        &[&d.arg("a.h5"), &d.arg("a.h5"), "--json", &d.arg("c.json")],
    )
    .ok();
    let json: serde_json::Value =
        serde_json::from_str(&std::fs::read_to_string(d.join("c.json")).unwrap()).unwrap();
    let c = &json["candidates"][0];
    assert_eq!(c["max_rel_l2"].as_f64().unwrap(), 0.0, "{}", r.stdout());
    assert_eq!(c["max_error_m"].as_f64().unwrap(), 0.0);
    assert!(
        (c["frequency_hz"].as_f64().unwrap() - 5.0).abs() < 0.3,
        "{c}"
    );
    assert!(r.stdout().contains("max rel_l2 0.0000e0"), "{}", r.stdout());
}

#[test]
fn compare_measures_a_scaled_trajectory_and_tabulates() {
    let d = TestDir::new("compare-table");
    write_trajectory(&d.join("ref.h5"), 1e-3);
    write_trajectory(&d.join("a.h5"), 1.2e-3);
    write_trajectory(&d.join("b.h5"), 1.05e-3);
    let r = run(
        "vx-compare",
        &[&d.arg("ref.h5"), &d.arg("a.h5"), &d.arg("b.h5"), "--table"],
    )
    .ok();
    let out = r.stdout();
    let rows: Vec<&str> = out.lines().collect();
    assert_eq!(rows.len(), 3, "{}", r.stdout());
    let rel = |row: &str| row.split('\t').nth(2).unwrap().parse::<f64>().unwrap();
    assert!(
        (rel(rows[1]) - 0.2).abs() < 1e-6 && (rel(rows[2]) - 0.05).abs() < 1e-6,
        "{}",
        r.stdout()
    );
}

#[test]
fn compare_refuses_mismatched_or_bad_inputs() {
    let d = TestDir::new("compare-bad");
    write_trajectory(&d.join("a.h5"), 1e-3);
    std::fs::write(d.join("junk.h5"), b"not hdf5").unwrap();
    run("vx-compare", &[&d.arg("a.h5"), &d.arg("junk.h5")]).one_line_error(&["junk.h5", "HDF5"]);
    run(
        "vx-compare",
        &[&d.arg("a.h5"), &d.arg("a.h5"), &d.arg("a.h5")],
    )
    .one_line_error(&["--table"]);
    assert!(leftovers(&d.path).is_empty());
}

#[test]
fn simulate_reports_bad_scenarios_and_inputs_in_one_line() {
    let d = TestDir::new("simulate-bad");
    write_trajectory(&d.join("t.h5"), 1e-3);
    run("vx-simulate", &[&d.arg("t.h5"), "-o", &d.arg("o.h5")])
        .one_line_error(&["t.h5", "voxsim/trajectory"]);
    run("vx-simulate", &[&d.arg("missing.h5"), "-o", &d.arg("o.h5")])
        .one_line_error(&["missing.h5"]);
    run(
        "vx-simulate",
        &[&d.arg("t.h5"), "-o", &d.arg("o.h5"), "--force", "1,2"],
    )
    .fails_with(2);
    assert!(!d.join("o.h5").exists());
    assert!(leftovers(&d.path).is_empty());
}
