//! vx-assemble (FEM) and vx-modes.

use std::path::Path;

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
    run("vx-modes", &[&sys, "-o", &out, "--modes", "0"]).usage_error(&["--modes"]);
    run("vx-modes", &[&sys, "-o", &out, "--modes", "1000"]).one_line_error(&["free DOFs"]);
    run("vx-modes", &[&sys, "-o", &out, "--region", "1,2,3"]).usage_error(&["--region"]);
    run("vx-modes", &[&sys, "-o", &out, "--region", "5,5,5,6,6,6"]).one_line_error(&["region"]);
    run("vx-modes", &[&sys, "-o", &out, "--region", "0,0,2,1,1,1"])
        .usage_error(&["--region", "exceeds"]);
    std::fs::write(dir.join("set.txt"), "0 1, 2\nthree\n").unwrap();
    let set = format!("nodes:{}", dir.arg("set.txt"));
    run("vx-modes", &[&sys, "-o", &out, "--region", &set])
        .one_line_error(&["set.txt", "\"three\""]);
    std::fs::write(dir.join("empty.txt"), " \n").unwrap();
    let empty = format!("nodes:{}", dir.arg("empty.txt"));
    run("vx-modes", &[&sys, "-o", &out, "--region", &empty])
        .one_line_error(&["empty.txt", "no node"]);
    // A modes file is not a system.
    run("vx-modes", &[&sys, "-o", &out, "--modes", "2"]).ok();
    run("vx-modes", &[&out, "-o", &dir.arg("x.h5")]).one_line_error(&["schema", "voxsim/system"]);
    assert!(leftovers(&dir.path).is_empty());
}

/// A two-level hierarchy of a clamped column (levels 1 and 2).
fn write_hierarchy(dir: &TestDir) -> String {
    let mut levels = Vec::new();
    for (scale, n) in [(1u32, [4usize, 4, 8]), (2, [2, 2, 4])] {
        let h = 1e-3 * scale as f64;
        let mut level = box_level(n, [h; 3]);
        level.scale = scale;
        let top = n[2] as i32;
        level.fixed_nodes = (0..level.nodes.len() as u32)
            .filter(|&i| level.node_grid[i as usize][2] == 0)
            .collect();
        level.loaded_nodes = (0..level.nodes.len() as u32)
            .filter(|&i| level.node_grid[i as usize][2] == top)
            .collect();
        levels.push(level);
    }
    let h = voxsim::model::Hierarchy {
        spacing: [1e-3; 3],
        origin: [0.0; 3],
        affine: voxsim::geom::affine::grid([1e-3; 3], [0.0; 3]),
        dims: [4, 4, 8],
        levels,
    };
    let path = dir.join("hierarchy.h5");
    voxsim::io::hierarchy::write(&path, &h, &voxsim::io::Provenance::default()).unwrap();
    path.display().to_string()
}

#[test]
fn assemble_with_default_material_and_flags() {
    let dir = TestDir::new("fem-assemble");
    let hier = write_hierarchy(&dir);
    let out = dir.arg("system_2.h5");
    run("vx-assemble", &[&hier, "--level", "2", "-o", &out]).ok();
    let sys = voxsim::io::system::read(std::path::Path::new(&out)).unwrap();
    assert_eq!(sys.level, 2);
    assert_eq!(sys.materials.len(), 1);
    assert_eq!(sys.materials[0].youngs_modulus, 25e3);
    assert_eq!(sys.fixed_dofs.len(), 3 * 9);
    // Total mass = rho * volume (16 voxels of 2 mm).
    let total: f64 = sys.mass.iter().step_by(3).sum();
    assert!((total - 1060.0 * 16.0 * 8e-9).abs() < 1e-12 * total);
    // Flags change the material; threads do not change the matrix.
    let out1 = dir.arg("a.h5");
    let out2 = dir.arg("b.h5");
    let flags = [
        "--youngs",
        "1e5",
        "--poisson",
        "0.3",
        "--density",
        "1000",
        "--alpha",
        "2",
    ];
    let mut args1 = vec![hier.as_str(), "--level", "1", "-o", &out1, "--threads", "1"];
    args1.extend(flags);
    run("vx-assemble", &args1).ok();
    let mut args2 = vec![hier.as_str(), "--level", "1", "-o", &out2, "--threads", "2"];
    args2.extend(flags);
    run("vx-assemble", &args2).ok();
    let a = voxsim::io::system::read(std::path::Path::new(&out1)).unwrap();
    let b = voxsim::io::system::read(std::path::Path::new(&out2)).unwrap();
    assert_eq!(a.materials[0].youngs_modulus, 1e5);
    assert_eq!(a.alpha, 2.0);
    assert!(a.stiffness == b.stiffness && a.mass == b.mass);
    // And modes of the assembled file.
    run("vx-modes", &[&out1, "-o", &dir.arg("m.h5"), "--modes", "3"]).ok();
}

#[test]
fn assemble_with_material_file() {
    let dir = TestDir::new("fem-material");
    let hier = write_hierarchy(&dir);
    let toml = dir.join("mat.toml");
    std::fs::write(
        &toml,
        "[[material]]\nname = \"soft\"\nlabel = 1\nyoungs_modulus = 5e3\npoisson_ratio = 0.4\ndensity = 1100.0\n",
    )
    .unwrap();
    let out = dir.arg("s.h5");
    let toml_arg = toml.display().to_string();
    run(
        "vx-assemble",
        &[&hier, "--level", "1", "-o", &out, "--material", &toml_arg],
    )
    .ok();
    let sys = voxsim::io::system::read(std::path::Path::new(&out)).unwrap();
    assert_eq!(sys.materials[0].name, "soft");
    assert_eq!(sys.materials[0].density, 1100.0);
    // A table without the level's label is refused, naming the label.
    std::fs::write(
        &toml,
        "[[material]]\nname = \"bone\"\nlabel = 3\nyoungs_modulus = 1e9\npoisson_ratio = 0.3\ndensity = 1900.0\n",
    )
    .unwrap();
    run(
        "vx-assemble",
        &[&hier, "--level", "1", "-o", &out, "--material", &toml_arg],
    )
    .one_line_error(&["label 1"]);
    std::fs::write(&toml, "[[material]]\nname = \"x\"\nlabel = 1\nyoung = 1\n").unwrap();
    run(
        "vx-assemble",
        &[
            &hier,
            "--level",
            "1",
            "-o",
            &dir.arg("t.h5"),
            "--material",
            &toml_arg,
        ],
    )
    .one_line_error(&["mat.toml"]);
}

#[test]
fn assemble_bad_inputs() {
    let dir = TestDir::new("fem-assemble-bad");
    let hier = write_hierarchy(&dir);
    let out = dir.arg("s.h5");
    run("vx-assemble", &[&hier, "--level", "4", "-o", &out]).one_line_error(&["level 4", "1, 2"]);
    run(
        "vx-assemble",
        &[&hier, "--level", "1", "-o", &out, "--poisson", "0.5"],
    )
    .usage_error(&["Poisson"]);
    run(
        "vx-assemble",
        &[&hier, "--level", "1", "-o", &out, "--youngs=-3"],
    )
    .usage_error(&["--youngs"]);
    run(
        "vx-assemble",
        &[&hier, "--level", "1", "-o", &out, "--alpha=-1"],
    )
    .usage_error(&["--alpha"]);
    run(
        "vx-assemble",
        &[&dir.arg("missing.h5"), "--level", "1", "-o", &out],
    )
    .one_line_error(&["missing.h5"]);
    assert!(!dir.join("s.h5").exists());
    assert!(leftovers(&dir.path).is_empty());
}

/// Mean x displacement of a system's loaded nodes in a static run.
fn loaded_mean_x(system: &str, trajectory: &str) -> f64 {
    let sys = voxsim::io::system::read(std::path::Path::new(system)).unwrap();
    let traj = voxsim::io::trajectory::read(std::path::Path::new(trajectory)).unwrap();
    let u = &traj.frames[0].displacement;
    sys.loaded_nodes
        .iter()
        .map(|&n| u[n as usize][0])
        .sum::<f64>()
        / sys.loaded_nodes.len() as f64
}

#[test]
fn the_incompatible_modes_brick_bends_like_the_fine_level_and_mg_agrees() {
    let dir = TestDir::new("fem-element");
    let hier = write_hierarchy(&dir);
    // A 4 x 4 x 8 mm column clamped at its foot, pushed sideways at its
    // top: bending, where the trilinear brick locks on the coarse level.
    let mut mean = std::collections::HashMap::new();
    for element in ["trilinear", "incompatible-modes"] {
        for level in ["1", "2"] {
            let sys = dir.arg(&format!("{element}_{level}.h5"));
            run(
                "vx-assemble",
                &[&hier, "--level", level, "-o", &sys, "--element", element],
            )
            .ok();
            let f = hdf5::File::open(&sys).unwrap();
            let attr: hdf5::types::VarLenUnicode =
                f.attr("element").unwrap().read_scalar().unwrap();
            assert_eq!(attr.as_str(), element);
            let out = dir.arg(&format!("{element}_{level}_static.h5"));
            run(
                "vx-simulate",
                &[
                    &sys, "--method", "static", "--force", "0.01,0,0", "--solver", "direct", "-o",
                    &out,
                ],
            )
            .ok();
            mean.insert((element, level), loaded_mean_x(&sys, &out));
        }
    }
    let rel = |e: &str| (mean[&(e, "2")] - mean[&(e, "1")]).abs() / mean[&(e, "1")];
    // Softer on both levels, and the coarse level nearer the fine one.
    for level in ["1", "2"] {
        assert!(
            mean[&("incompatible-modes", level)] > mean[&("trilinear", level)],
            "{mean:?}"
        );
    }
    assert!(
        rel("incompatible-modes") < 0.5 * rel("trilinear"),
        "{mean:?}"
    );
    // The matrix-free multigrid builds the same element from the file.
    let sys = dir.arg("incompatible-modes_1.h5");
    let mg = dir.arg("mg.h5");
    run(
        "vx-simulate",
        &[
            &sys, "--method", "static", "--force", "0.01,0,0", "--solver", "mg", "--tol", "1e-12",
            "-o", &mg,
        ],
    )
    .ok();
    let (a, b) = (loaded_mean_x(&sys, &mg), mean[&("incompatible-modes", "1")]);
    assert!((a - b).abs() <= 1e-9 * b.abs(), "mg {a} vs direct {b}");
    // An element the reader does not know is a one-line error.
    let bad = dir.join("bad.h5");
    std::fs::copy(&sys, &bad).unwrap();
    {
        let f = hdf5::File::open_rw(&bad).unwrap();
        f.delete_attr("element").unwrap();
        let v: hdf5::types::VarLenUnicode = "hex20".parse().unwrap();
        f.new_attr::<hdf5::types::VarLenUnicode>()
            .create("element")
            .unwrap()
            .write_scalar(&v)
            .unwrap();
    }
    run(
        "vx-simulate",
        &[
            &bad.display().to_string(),
            "--method",
            "static",
            "-o",
            &dir.arg("x.h5"),
        ],
    )
    .one_line_error(&["bad.h5", "element", "incompatible-modes", "hex20"]);
}

/// Issue 18's targets on the phantom as `make muscle` builds it (segmented
/// slices, its supports, loads, material and brick), in vx-compare's
/// measures: each level's loaded-surface mean displacement at most 10 % off
/// level 1's at level 4 and 20 % at level 8, shrinking from level 16 on;
/// level 8 refined against a level-2 run within 15 % relative L2; the first
/// 6 frequencies of level 8 within 10 % of level 1's. The trilinear brick
/// misses the first (10.8 % at level 4).
#[test]
fn coarse_levels_predict_the_finest_static_response() {
    let d = TestDir::new("mg-levels");
    let t = "--threads=2";
    // The pipeline's segmentation of the noisy slices (the ground truth's
    // smoother surface lets the trilinear brick pass too).
    let phantom = run(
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
    .ok()
    .stdout();
    let (spacing, seed) = (
        stdout_value(&phantom, "spacing"),
        stdout_value(&phantom, "seed"),
    );
    run(
        "vx-segment",
        &[
            &d.arg("slices"),
            "-o",
            &d.arg("labels.h5"),
            "--spacing",
            &spacing,
            "--seed",
            &seed,
            t,
        ],
    )
    .ok();
    run(
        "vx-pyramid",
        &[
            &d.arg("labels.h5"),
            "-o",
            &d.arg("hierarchy.h5"),
            "--levels",
            "1,2,4,8,16",
            "--fixed",
            "bottom:long:4mm",
            "--loaded",
            "top:long:4mm",
            t,
        ],
    )
    .ok();
    let material = Path::new(env!("CARGO_MANIFEST_DIR")).join("pipelines/muscle-material.toml");
    let levels = ["16", "8", "4", "2", "1"];
    for level in levels {
        let sys = d.arg(&format!("system_{level}.h5"));
        run(
            "vx-assemble",
            &[
                &d.arg("hierarchy.h5"),
                "--level",
                level,
                "-o",
                &sys,
                "--material",
                &material.display().to_string(),
                "--element",
                "incompatible-modes",
                t,
            ],
        )
        .ok();
        let out = d.arg(&format!("static_{level}.h5"));
        run(
            "vx-simulate",
            &[
                &sys, "--method", "static", "--force", "0,0,1000", "--solver", "auto", "-o", &out,
                t,
            ],
        )
        .ok();
    }
    // vx-compare's measures, as the pipeline's summary reads them: each
    // level refined to a reference level.
    let compare = |reference: &str, candidates: &[&str]| -> Vec<(f64, f64)> {
        let json = d.arg(&format!("compare_{reference}.json"));
        let mut args = vec![d.arg(&format!("static_{reference}.h5"))];
        args.extend(candidates.iter().map(|l| d.arg(&format!("static_{l}.h5"))));
        args.extend([
            "--hierarchy".into(),
            d.arg("hierarchy.h5"),
            "--table".into(),
            "--json".into(),
            json.clone(),
        ]);
        let args: Vec<&str> = args.iter().map(|a| a.as_str()).collect();
        run("vx-compare", &args).ok();
        let v: serde_json::Value =
            serde_json::from_str(&std::fs::read_to_string(&json).unwrap()).unwrap();
        v["candidates"]
            .as_array()
            .unwrap()
            .iter()
            .map(|c| {
                (
                    c["loaded_mean_m"].as_f64().unwrap(),
                    c["max_rel_l2"].as_f64().unwrap(),
                )
            })
            .collect()
    };
    let rows = compare("1", &levels);
    let fine = rows[4].0;
    let error: Vec<f64> = rows.iter().map(|r| (r.0 - fine).abs() / fine).collect();
    let (_, l2_8_vs_2) = compare("2", &["8"])[0];
    eprintln!(
        "levels 16 8 4 2 1 against 1: loaded mean {rows:?}, relative error {error:?}; level 8 against 2: {l2_8_vs_2}"
    );
    assert!(error[2] <= 0.10, "level 4 off by {:.3}", error[2]);
    assert!(error[1] <= 0.20, "level 8 off by {:.3}", error[1]);
    assert!(
        error[..4].windows(2).all(|e| e[1] < e[0]),
        "not monotone: {error:?}"
    );
    assert!(
        l2_8_vs_2 <= 0.15,
        "level 8 refined against level 2: {l2_8_vs_2:.3}"
    );
    // The first 6 frequencies of level 8 within 10 % of level 1's.
    let freqs = |level: &str| -> Vec<f64> {
        let out = d.arg(&format!("modes_{level}.h5"));
        let sys = d.arg(&format!("system_{level}.h5"));
        run(
            "vx-modes",
            &[&sys, "--modes", "6", "--solver", "auto", "-o", &out, t],
        )
        .ok();
        let m = voxsim::io::modes::read(Path::new(&out)).unwrap();
        m.eigenvalues
            .iter()
            .map(|l| l.sqrt() / std::f64::consts::TAU)
            .collect()
    };
    let (coarse, fine) = (freqs("8"), freqs("1"));
    let worst = coarse
        .iter()
        .zip(&fine)
        .map(|(c, f)| (c - f).abs() / f)
        .fold(0.0f64, f64::max);
    eprintln!("frequencies, Hz: level 8 {coarse:?}, level 1 {fine:?}");
    assert!(worst <= 0.10, "level 8 frequencies off by {worst:.3}");
}
