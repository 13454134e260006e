//! vx-simulate on voxsim/springs lattices (the falling chair).

use crate::util::*;
use voxsim::io::Provenance;
use voxsim::springs::lattice::{build, chair_level, LatticeSettings, Stiffness};

fn springs_file(dir: &TestDir) -> String {
    let ls = LatticeSettings {
        density: 600.0,
        stiffness: Stiffness::Youngs(2e5),
        damping: 1.0,
    };
    let sys = build(&chair_level(4, 3, 3, 0.02), &ls).unwrap();
    let p = dir.join("springs.h5");
    voxsim::io::springs::write(&p, &sys, &Provenance::default()).unwrap();
    p.display().to_string()
}

#[test]
fn simulate_chair_writes_a_trajectory_above_the_ground() {
    let dir = TestDir::new("springs-sim");
    let input = springs_file(&dir);
    let out = dir.arg("traj.h5");
    for scheme in ["euler", "midpoint", "implicit"] {
        run(
            "vx-simulate",
            &[
                &input, "-o", &out, "--scheme", scheme, "--frames", "60", "--height", "0.05",
                "--tilt", "x,20",
            ],
        )
        .ok();
        let t = voxsim::io::trajectory::read(std::path::Path::new(&out)).unwrap();
        assert_eq!(t.frames.len(), 60);
        assert_eq!(t.header.method, "springs");
        assert_eq!(t.header.scheme, scheme);
        let sys = voxsim::io::springs::read(&dir.join("springs.h5")).unwrap();
        for f in &t.frames {
            for (u, x) in f.displacement.iter().zip(&sys.nodes) {
                // f32 storage: allow its rounding at the plane.
                assert!(x[2] + u[2] > -1e-6, "{scheme}: node below the ground");
            }
        }
        assert!(dir.join("traj.xmf").exists());
    }
}

#[test]
fn simulate_refuses_an_unstable_dt_and_bad_flags() {
    let dir = TestDir::new("springs-bad");
    let input = springs_file(&dir);
    let out = dir.arg("traj.h5");
    run(
        "vx-simulate",
        &[
            &input,
            "-o",
            &out,
            "--dt",
            "0.01",
            "--frame-every",
            "1",
            "--frames",
            "3",
        ],
    )
    .one_line_error(&["stability limit", "--dt"]);
    run("vx-simulate", &[&input, "-o", &out, "--tilt", "w,10"]).usage_error(&["--tilt"]);
    run("vx-simulate", &[&input, "-o", &out, "--scheme", "newmark"])
        .usage_error(&["--scheme", "euler"]);
    run("vx-simulate", &[&input, "-o", &out, "--substeps", "3"])
        .usage_error(&["--substeps", "midpoint"]);
    run("vx-simulate", &[&input, "-o", &out, "--deflate", "0"])
        .usage_error(&["--deflate", "1 to 9"]);
    // The same rules broken by a scenario file name the file and the key
    // (exit 1), and a flag that fixes the value wins over the file.
    let scenario = dir.arg("bad.toml");
    std::fs::write(&scenario, "scheme = \"newmark\"\nframes = 3\n").unwrap();
    run(
        "vx-simulate",
        &[&input, "-o", &out, "--scenario", &scenario],
    )
    .one_line_error(&["bad.toml", "scheme", "euler, midpoint or implicit"]);
    run(
        "vx-simulate",
        &[
            &input,
            "-o",
            &out,
            "--scenario",
            &scenario,
            "--scheme",
            "midpoint",
            "--substeps",
            "0",
        ],
    )
    .usage_error(&["--substeps 0", "at least 1"]);
    assert_eq!(leftovers(&dir.path), Vec::<String>::new());
}

#[test]
fn simulate_deflate_stores_the_same_frames_in_fewer_bytes() {
    let dir = TestDir::new("springs-deflate");
    let input = springs_file(&dir);
    let plain = dir.arg("plain.h5");
    let packed = dir.arg("packed.h5");
    let common = [
        "--frames",
        "300",
        "--height",
        "0.05",
        "--tilt",
        "x,20",
        "--with-velocity",
    ];
    run(
        "vx-simulate",
        &[&[input.as_str(), "-o", plain.as_str()][..], &common].concat(),
    )
    .ok();
    run(
        "vx-simulate",
        &[
            &[input.as_str(), "-o", packed.as_str(), "--deflate", "6"][..],
            &common,
        ]
        .concat(),
    )
    .ok();
    let a = voxsim::io::trajectory::read(std::path::Path::new(&plain)).unwrap();
    let b = voxsim::io::trajectory::read(std::path::Path::new(&packed)).unwrap();
    assert_eq!(a.frames.len(), 300);
    assert_eq!(a, b);
    let size = |p: &str| std::fs::metadata(p).unwrap().len();
    assert!(
        size(&packed) < size(&plain),
        "{} vs {}",
        size(&packed),
        size(&plain)
    );
}

#[test]
fn assemble_chair_chain_and_bad_level() {
    let dir = TestDir::new("springs-asm");
    let (obj, labels, hier, springs) = (
        dir.arg("chair.obj"),
        dir.arg("labels.h5"),
        dir.arg("h.h5"),
        dir.arg("s.h5"),
    );
    run("vx-phantom", &["chair", "-o", &obj]).ok();
    run("vx-voxelize", &[&obj, "-o", &labels, "--resolution", "21"]).ok();
    run(
        "vx-pyramid",
        &[
            &labels, "-o", &hier, "--levels", "1", "--fixed", "none", "--loaded", "none",
        ],
    )
    .ok();
    run(
        "vx-assemble",
        &[&hier, "-o", &springs, "--level", "1", "--model", "springs"],
    )
    .ok();
    let sys = voxsim::io::springs::read(std::path::Path::new(&springs)).unwrap();
    let counts = voxsim::springs::lattice::kind_counts(&sys);
    // Every voxel has its four diagonals; the default chair is near the paper's 888 nodes.
    assert_eq!(counts[1], 4 * sys.elements.len());
    assert!(
        (800..1000).contains(&sys.nodes.len()),
        "{} nodes",
        sys.nodes.len()
    );
    let mass: f64 = sys.masses.iter().sum();
    let h = sys.voxel_size[0];
    assert!((mass - 600.0 * h * h * h * sys.elements.len() as f64).abs() < 1e-9 * mass);
    run(
        "vx-assemble",
        &[
            &hier,
            "-o",
            &dir.arg("x.h5"),
            "--level",
            "4",
            "--model",
            "springs",
        ],
    )
    .one_line_error(&["--level", "4"]);
    run(
        "vx-assemble",
        &[
            &hier,
            "-o",
            &dir.arg("x.h5"),
            "--level",
            "1",
            "--model",
            "springs",
            "--k-shear=-1",
        ],
    )
    .usage_error(&["--k-shear"]);
    assert!(!dir.join("x.h5").exists());
    assert_eq!(leftovers(&dir.path), Vec::<String>::new());
}
