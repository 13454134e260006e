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
    voxsim::io::trajectory::write(path, &traj, None, &Provenance::default()).unwrap();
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

/// A small clamped block (3 x 2 x 4 voxels of 1 mm, soft tissue), loaded on top.
fn write_block(dir: &TestDir, name: &str) -> String {
    use voxsim::fem::assemble::{assemble, box_level, MaterialTable};
    let mut level = box_level([3, 2, 4], [1e-3; 3]);
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0)
        .collect();
    level.loaded_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 4)
        .collect();
    let material = voxsim::model::Material {
        name: "muscle".into(),
        label: 1,
        youngs_modulus: 25e3,
        poisson_ratio: 0.45,
        density: 1060.0,
    };
    let sys = assemble(&level, &MaterialTable::homogeneous(material), 0.5, 1e-4).unwrap();
    let path = dir.join(name);
    voxsim::io::system::write(&path, &sys, &Provenance::default()).unwrap();
    path.display().to_string()
}

fn read(path: &str) -> Trajectory {
    voxsim::io::trajectory::read(Path::new(path)).unwrap()
}

#[test]
fn static_direct_and_modal_runs_of_a_block() {
    let d = TestDir::new("simulate-block");
    let sys = write_block(&d, "sys.h5");
    // Static: linear in the load, one frame, stresses > 0.
    run(
        "vx-simulate",
        &[
            &sys,
            "--method",
            "static",
            "--force",
            "0.01,0,0.02",
            "-o",
            &d.arg("s1.h5"),
        ],
    )
    .ok();
    run(
        "vx-simulate",
        &[
            &sys,
            "--method",
            "static",
            "--force",
            "0.005,0,0.01",
            "-o",
            &d.arg("s2.h5"),
        ],
    )
    .ok();
    let (s1, s2) = (read(&d.arg("s1.h5")), read(&d.arg("s2.h5")));
    assert_eq!(s1.frames.len(), 1);
    assert_eq!(s1.header.method, "static");
    let top = s1.frames[0]
        .displacement
        .iter()
        .map(|u| u[2])
        .fold(0.0, f64::max);
    assert!(top > 0.0);
    for (a, b) in s1.frames[0]
        .displacement
        .iter()
        .flatten()
        .zip(s2.frames[0].displacement.iter().flatten())
    {
        assert!((a - 2.0 * b).abs() <= 1e-9 * top, "{a} vs 2 x {b}");
    }
    assert!(s1.frames[0].stress.iter().all(|&s| s > 0.0));
    // Direct (default Newmark): 22 frames, heavily damped run settles to static.
    run(
        "vx-simulate",
        &[
            &sys,
            "--force",
            "0.01,0,0.02",
            "--alpha",
            "400",
            "--duration",
            "0.3",
            "--dt",
            "1e-3",
            "--frame-every",
            "100",
            "-o",
            &d.arg("d.h5"),
        ],
    )
    .ok();
    let dt = read(&d.arg("d.h5"));
    assert_eq!(dt.frames.len(), 4);
    assert_eq!(dt.header.scheme, "newmark");
    let last = &dt.frames[3];
    let err = last
        .displacement
        .iter()
        .flatten()
        .zip(s1.frames[0].displacement.iter().flatten())
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(err < 1e-3 * top, "{err} vs {top}");
    // Modal with modes from vx-modes.
    run("vx-modes", &[&sys, "-o", &d.arg("m.h5"), "--modes", "6"]).ok();
    run(
        "vx-simulate",
        &[
            &sys,
            "--method",
            "modal",
            "--modes",
            &d.arg("m.h5"),
            "--static-correction",
            "--force",
            "0.01,0,0.02",
            "-o",
            &d.arg("mo.h5"),
        ],
    )
    .ok();
    let mo = read(&d.arg("mo.h5"));
    assert_eq!(mo.frames.len(), 22);
    assert!(mo
        .frames
        .iter()
        .all(|f| f.displacement.iter().flatten().all(|x| x.is_finite())));
    // Self-comparison through the tool.
    run("vx-compare", &[&d.arg("mo.h5"), &d.arg("mo.h5")]).ok();
    assert!(d.join("mo.xmf").exists());
}

#[test]
fn simulate_refuses_unstable_central_dt_and_unknown_scenario_keys() {
    let d = TestDir::new("simulate-refuse");
    let sys = write_block(&d, "sys.h5");
    let out = d.arg("o.h5");
    run(
        "vx-simulate",
        &[
            &sys, "--scheme", "central", "--dt", "1e-2", "--force", "0,0,1", "-o", &out,
        ],
    )
    .one_line_error(&["stability limit", "--dt"]);
    std::fs::write(d.join("s.toml"), "duration = 0.1\ndt_step = 0.001\n").unwrap();
    run(
        "vx-simulate",
        &[&sys, "--scenario", &d.arg("s.toml"), "-o", &out],
    )
    .one_line_error(&["dt_step", "s.toml"]);
    std::fs::write(
        d.join("r.toml"),
        "[[load]]\nkind = \"step\"\nforce = [0, 0, 1]\nrise = 0.1\n",
    )
    .unwrap();
    run(
        "vx-simulate",
        &[&sys, "--scenario", &d.arg("r.toml"), "-o", &out],
    )
    .one_line_error(&["rise", "step"]);
    run("vx-simulate", &[&sys, "--method", "modal", "-o", &out]).usage_error(&["--modes"]);
    run(
        "vx-simulate",
        &[&sys, "--method", "static", "--modes", &sys, "-o", &out],
    )
    .usage_error(&["--modes"]);
    assert!(!d.join("o.h5").exists());
    assert!(leftovers(&d.path).is_empty());
}

/// Two levels of one 4 mm cube: scale 2 (2^3 voxels of 2 mm) and scale 1
/// (4^3 voxels of 1 mm) with the fine level's map into the coarse one.
fn write_two_level_hierarchy(path: &Path) -> voxsim::model::Hierarchy {
    use voxsim::fem::assemble::box_level;
    let mut coarse = box_level([2, 2, 2], [2e-3; 3]);
    coarse.scale = 2;
    let mut fine = box_level([4, 4, 4], [1e-3; 3]);
    let (mut element, mut local) = (Vec::new(), Vec::new());
    for p in &fine.nodes {
        let cell = |x: f64| ((x / 2e-3).floor() as usize).min(1);
        let (i, j, k) = (cell(p[0]), cell(p[1]), cell(p[2]));
        element.push((i + 2 * (j + 2 * k)) as u32);
        local.push([
            p[0] / 2e-3 - i as f64,
            p[1] / 2e-3 - j as f64,
            p[2] / 2e-3 - k as f64,
        ]);
    }
    let inside = vec![true; element.len()];
    fine.maps = vec![voxsim::model::LevelMap {
        coarse_scale: 2,
        element,
        local,
        inside,
    }];
    let h = voxsim::model::Hierarchy {
        spacing: [1e-3; 3],
        origin: [0.0; 3],
        affine: voxsim::geom::affine::grid([1e-3; 3], [0.0; 3]),
        dims: [4; 3],
        levels: vec![fine, coarse],
    };
    voxsim::io::hierarchy::write(path, &h, &Provenance::default()).unwrap();
    h
}

#[test]
fn refine_is_exact_for_linear_fields_and_identity_on_the_same_level() {
    let d = TestDir::new("refine");
    let h = write_two_level_hierarchy(&d.join("h.h5"));
    let field = |p: &[f64; 3]| {
        [
            1e-4 + 0.01 * p[0] - 0.02 * p[2],
            0.03 * p[1],
            -2e-4 + 0.005 * p[0] + 0.04 * p[2],
        ]
    };
    let coarse_nodes = &h.levels[1].nodes;
    let frames = (0..3)
        .map(|i| Frame {
            time: i as f64 * 0.01,
            displacement: coarse_nodes
                .iter()
                .map(|p| field(p).map(|x| x * i as f64))
                .collect(),
            velocity: None,
            stress: vec![0.0; 8],
            energy: Energy::default(),
        })
        .collect();
    let traj = Trajectory {
        header: TrajectoryHeader {
            level: 2,
            method: "direct".into(),
            scheme: "newmark".into(),
            n_nodes: coarse_nodes.len(),
            n_elements: 8,
            stress_field: StressField::VonMises,
            precision: Precision::F64,
            with_velocity: false,
        },
        frames,
    };
    let input = d.join("coarse.h5");
    voxsim::io::trajectory::write(&input, &traj, None, &Provenance::default()).unwrap();
    run(
        "vx-refine",
        &[
            &d.arg("coarse.h5"),
            "--hierarchy",
            &d.arg("h.h5"),
            "--to",
            "1",
            "-o",
            &d.arg("fine.h5"),
        ],
    )
    .ok();
    let fine = read(&d.arg("fine.h5"));
    assert_eq!(fine.header.level, 1);
    assert_eq!(fine.frames.len(), 3);
    for (p, u) in h.levels[0].nodes.iter().zip(&fine.frames[2].displacement) {
        let e = field(p).map(|x| 2.0 * x);
        for c in 0..3 {
            assert!((u[c] - e[c]).abs() < 1e-12, "{p:?}: {u:?} vs {e:?}");
        }
    }
    run(
        "vx-refine",
        &[
            &d.arg("coarse.h5"),
            "--hierarchy",
            &d.arg("h.h5"),
            "--to",
            "2",
            "-o",
            &d.arg("same.h5"),
        ],
    )
    .ok();
    let same = read(&d.arg("same.h5"));
    for (a, b) in same.frames.iter().zip(&traj.frames) {
        assert_eq!(a.displacement, b.displacement);
    }
    run(
        "vx-refine",
        &[
            &d.arg("coarse.h5"),
            "--hierarchy",
            &d.arg("h.h5"),
            "--to",
            "4",
            "-o",
            &d.arg("x.h5"),
        ],
    )
    .one_line_error(&["--to 4", "levels"]);
    assert!(!d.join("x.h5").exists());
}

/// Issue 18's accuracy step: `--dt accuracy` fits the step to the frame
/// interval from the modes, the run records it, and the printed estimate
/// of the scheme's time-discretization error matches the error measured
/// against modal superposition with every mode (exact in time for a step
/// load), for Newmark and for the seed scheme.
#[test]
fn the_accuracy_step_and_its_error_estimate_match_an_exact_modal_run() {
    let d = TestDir::new("simulate-accuracy");
    let sys = write_block(&d, "sys.h5");
    let modes = d.arg("m.h5");
    // 48 free nodes: 144 DOFs; 140 modes leave out only a trace of the
    // response (with 60, the error of the unresolved rest is missing from
    // the estimate: 1.7 % against 2.2 % measured).
    run("vx-modes", &[&sys, "-o", &modes, "--modes", "140"]).ok();
    let common = [
        "--force",
        "0.01,0,0.02",
        "--duration",
        "0.05",
        "--frame-interval",
        "0.0025",
    ];
    let exact = d.arg("exact.h5");
    let mut args = vec![
        &sys[..],
        "--method",
        "modal",
        "--modes",
        &modes,
        "--dt",
        "1e-4",
    ];
    args.extend(common);
    args.extend(["-o", &exact]);
    run("vx-simulate", &args).ok();
    let measured_and_estimated = |scheme: &str, dt: &str, out: &str| -> (f64, f64, String) {
        let path = d.arg(out);
        let mut args = vec![&sys[..], "--scheme", scheme, "--modes", &modes, "--dt", dt];
        args.extend(common);
        args.extend(["-o", &path]);
        let r = run("vx-simulate", &args).ok();
        let text = r.stdout();
        let estimate: f64 = text
            .split("at this step: ")
            .nth(1)
            .and_then(|s| s.split(" %").next())
            .unwrap_or_else(|| panic!("no estimate in {text}"))
            .parse()
            .unwrap();
        let cmp = run("vx-compare", &[&exact, &path, "--table"]).ok();
        // vx-compare warns where the step dominates a run's error (> 5 %).
        let warned = cmp.stderr().contains("measure the time step");
        assert_eq!(warned, estimate > 5.0, "{}", cmp.stderr());
        let table = cmp.stdout();
        let row: Vec<&str> = table.lines().nth(1).unwrap().split('\t').collect();
        (row[2].parse::<f64>().unwrap(), estimate / 100.0, text)
    };
    let (measured, estimate, text) = measured_and_estimated("newmark", "accuracy", "nm.h5");
    assert!(text.contains("for accuracy: omega dt <= 0.2"), "{text}");
    let t = read(&d.arg("nm.h5"));
    assert_eq!(t.frames.len(), 21);
    assert!(t
        .frames
        .iter()
        .enumerate()
        .all(|(i, f)| (f.time - 0.0025 * i as f64).abs() < 1e-12));
    let f = hdf5::File::open(d.arg("nm.h5")).unwrap();
    let rule: hdf5::types::VarLenUnicode = f.attr("time_step_rule").unwrap().read_scalar().unwrap();
    assert_eq!(rule.as_str(), "accuracy");
    let dt: f64 = f.attr("dt").unwrap().read_scalar().unwrap();
    // 0.2 / (2 pi 123.3 Hz) = 2.58e-4 s for mode 2 (the rule's last),
    // fitted to 10 steps per frame.
    assert!(
        dt <= 2.6e-4 && (0.0025 / dt - (0.0025 / dt).round()).abs() < 1e-9,
        "{dt}"
    );
    let recorded: f64 = f
        .attr("time_step_error_estimate")
        .unwrap()
        .read_scalar()
        .unwrap();
    assert!((recorded - estimate).abs() < 1e-4, "{recorded} {estimate}");
    for (m, e) in [
        (measured, estimate),
        (
            measured_and_estimated("seed", "1e-4", "seed.h5").0,
            measured_and_estimated("seed", "1e-4", "seed.h5").1,
        ),
    ] {
        assert!(m > 1e-3, "a visible error: {m}");
        eprintln!("estimate {e} against measured {m}");
        assert!(
            (e - m).abs() < 0.15 * m,
            "estimate {e} against measured {m}"
        );
    }
    // The rule needs the modes.
    run(
        "vx-simulate",
        &[
            &sys,
            "--dt",
            "accuracy",
            "--force",
            "0,0,1",
            "-o",
            &d.arg("x.h5"),
        ],
    )
    .usage_error(&["--modes"]);
    // A given dt must divide the frame interval.
    run(
        "vx-simulate",
        &[
            &sys,
            "--dt",
            "3e-4",
            "--frame-interval",
            "0.001",
            "--force",
            "0,0,1",
            "-o",
            &d.arg("x.h5"),
        ],
    )
    .one_line_error(&["frame_interval", "whole number"]);
    assert!(!d.join("x.h5").exists());
}
