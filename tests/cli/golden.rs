//! Golden-file tests: every stage runs on its fixture (the previous stage's
//! golden output) and its output is compared with its golden file by
//! vx-diff at a stated tolerance. `make golden` (VOXSIM_UPDATE_GOLDEN=1)
//! rewrites the golden files instead; do that only after a deliberate change
//! of results, and say why in the commit.
//!
//! Tolerances: outputs are deterministic for a fixed thread count, so on the
//! same kind of machine they match to the bit; the tolerances only absorb
//! last-bit differences of a different libm or CPU. They are stated once, in
//! [`TOLERANCES`], per golden file.

use std::path::{Path, PathBuf};

use crate::util::*;

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden")
}

fn updating() -> bool {
    std::env::var_os("VOXSIM_UPDATE_GOLDEN").is_some()
}

/// The fixture a stage reads, as a name relative to the test directory: the
/// golden file copied in (or, while updating, the output just made). Tools
/// run inside the test directory with relative names, so the provenance in
/// the golden files names no path of the machine that made them.
fn fixture(d: &TestDir, name: &str) -> String {
    if updating() {
        name.to_string()
    } else {
        let local = format!("golden_{name}");
        std::fs::copy(golden_dir().join(name), d.join(&local)).unwrap();
        local
    }
}

/// (file, absolute, relative) tolerance of each golden file, for vx-diff:
/// - 0: integer labels and masks, exact;
/// - f64 geometry and matrices: relative 1e-9 (rounding of another libm,
///   amplified a little by sums), absolute 1e-12 for values near zero;
/// - mode shapes: absolute 1e-9, relative 1e-7 (eigenvectors from an
///   iterative solve to its tolerance; their sign is fixed by ARPACK's
///   fixed starting vector);
/// - trajectories, stored as f32: relative 1e-6 (a few f32 ulps, 1.2e-7
///   each); the chair's absolute 1e-9 covers f32 rounding of coordinates
///   near zero after a bounce.
const TOLERANCES: &[(&str, &str, &str)] = &[
    ("truth.h5", "0", "0"),
    ("labels.h5", "1e-12", "1e-9"),
    ("hierarchy.h5", "1e-12", "1e-9"),
    ("system.h5", "1e-12", "1e-9"),
    ("modes.h5", "1e-9", "1e-7"),
    ("static.h5", "1e-12", "1e-6"),
    ("direct.h5", "1e-12", "1e-6"),
    ("modal.h5", "1e-12", "1e-6"),
    ("refined.h5", "1e-12", "1e-6"),
    ("chair_labels.h5", "0", "0"),
    ("chair_hierarchy.h5", "1e-12", "1e-9"),
    ("chair_springs.h5", "1e-12", "1e-9"),
    ("chair_trajectory.h5", "1e-9", "1e-6"),
];

fn go(d: &TestDir, tool: &str, args: &[&str]) -> Run {
    run_in(tool, args, Some(&d.path)).ok()
}

/// Compare an output with its golden file at its [`TOLERANCES`] (or store
/// it when updating).
fn check(d: &TestDir, name: &str) {
    let &(_, abs, rel) = TOLERANCES
        .iter()
        .find(|(file, _, _)| *file == name)
        .unwrap_or_else(|| panic!("{name} has no entry in TOLERANCES"));
    let out = d.join(name);
    let gold = golden_dir().join(name);
    if updating() {
        std::fs::create_dir_all(golden_dir()).unwrap();
        std::fs::copy(&out, &gold).unwrap();
        return;
    }
    assert!(
        gold.is_file(),
        "golden file {} missing: run `make golden`",
        gold.display()
    );
    let r = run(
        "vx-diff",
        &[
            &out.display().to_string(),
            &gold.display().to_string(),
            "--abs",
            abs,
            "--rel",
            rel,
        ],
    );
    assert_eq!(
        r.code(),
        0,
        "{name} differs from its golden file:\n{}\n{}",
        r.stdout(),
        r.stderr()
    );
}

fn size_of_dir(p: &Path) -> u64 {
    std::fs::read_dir(p)
        .map(|r| {
            r.filter_map(|e| e.ok())
                .filter_map(|e| e.metadata().ok())
                .map(|m| m.len())
                .sum()
        })
        .unwrap_or(0)
}

#[test]
fn golden_muscle_chain() {
    let d = TestDir::new("golden-muscle");
    let t = "--threads=2";
    let p = go(
        &d,
        "vx-phantom",
        &[
            "muscle", "--scale", "4", "-o", "slices", "--truth", "truth.h5", t,
        ],
    )
    .ok();
    check(&d, "truth.h5");
    let spacing = p
        .stdout()
        .lines()
        .find_map(|l| l.strip_prefix("spacing "))
        .unwrap()
        .trim()
        .to_string();
    let seed = p
        .stdout()
        .lines()
        .find_map(|l| l.strip_prefix("seed "))
        .unwrap()
        .trim()
        .to_string();
    go(
        &d,
        "vx-segment",
        &[
            "slices",
            "-o",
            "labels.h5",
            "--spacing",
            &spacing,
            "--seed",
            &seed,
            t,
        ],
    )
    .ok();
    check(&d, "labels.h5");
    let labels = fixture(&d, "labels.h5");
    go(
        &d,
        "vx-pyramid",
        &[
            &labels,
            "-o",
            "hierarchy.h5",
            "--levels",
            "1,2,4",
            "--fixed",
            "bottom:long:4mm",
            "--loaded",
            "top:long:4mm",
            t,
        ],
    )
    .ok();
    check(&d, "hierarchy.h5");
    let hier = fixture(&d, "hierarchy.h5");
    go(
        &d,
        "vx-assemble",
        &[
            &hier,
            "--level",
            "2",
            "-o",
            "system.h5",
            "--youngs",
            "1e8",
            "--alpha",
            "8",
            t,
        ],
    )
    .ok();
    check(&d, "system.h5");
    let sys = fixture(&d, "system.h5");
    go(&d, "vx-modes", &[&sys, "--modes", "6", "-o", "modes.h5", t]).ok();
    check(&d, "modes.h5");
    let modes = fixture(&d, "modes.h5");
    go(
        &d,
        "vx-simulate",
        &[
            &sys,
            "--method",
            "static",
            "--force",
            "0,0,100",
            "-o",
            "static.h5",
            t,
        ],
    )
    .ok();
    check(&d, "static.h5");
    go(
        &d,
        "vx-simulate",
        &[
            &sys,
            "--method",
            "direct",
            "--force",
            "0,0,100",
            "--duration",
            "0.02",
            "--dt",
            "1e-3",
            "--frame-every",
            "4",
            "-o",
            "direct.h5",
            t,
        ],
    )
    .ok();
    check(&d, "direct.h5");
    go(
        &d,
        "vx-simulate",
        &[
            &sys,
            "--method",
            "modal",
            "--modes",
            &modes,
            "--force",
            "0,0,100",
            "--duration",
            "0.02",
            "--dt",
            "1e-3",
            "--frame-every",
            "4",
            "-o",
            "modal.h5",
            t,
        ],
    )
    .ok();
    check(&d, "modal.h5");
    let direct = fixture(&d, "direct.h5");
    go(
        &d,
        "vx-refine",
        &[
            &direct,
            "--hierarchy",
            &hier,
            "--to",
            "1",
            "-o",
            "refined.h5",
            t,
        ],
    )
    .ok();
    check(&d, "refined.h5");
}

#[test]
fn golden_chair_chain() {
    let d = TestDir::new("golden-chair");
    let t = "--threads=2";
    go(&d, "vx-phantom", &["chair", "-o", "chair.obj", t]).ok();
    go(
        &d,
        "vx-voxelize",
        &[
            "chair.obj",
            "-o",
            "chair_labels.h5",
            "--resolution",
            "12",
            t,
        ],
    )
    .ok();
    check(&d, "chair_labels.h5");
    let labels = fixture(&d, "chair_labels.h5");
    go(
        &d,
        "vx-pyramid",
        &[
            &labels,
            "-o",
            "chair_hierarchy.h5",
            "--levels",
            "1",
            "--fixed",
            "none",
            "--loaded",
            "none",
            t,
        ],
    )
    .ok();
    check(&d, "chair_hierarchy.h5");
    let hier = fixture(&d, "chair_hierarchy.h5");
    go(
        &d,
        "vx-assemble",
        &[
            &hier,
            "--level",
            "1",
            "--model",
            "springs",
            "-o",
            "chair_springs.h5",
            "--spring-youngs",
            "1e6",
            t,
        ],
    )
    .ok();
    check(&d, "chair_springs.h5");
    let springs = fixture(&d, "chair_springs.h5");
    go(
        &d,
        "vx-simulate",
        &[
            &springs,
            "-o",
            "chair_trajectory.h5",
            "--frames",
            "20",
            "--height",
            "0.2",
            "--tilt",
            "x,10",
            t,
        ],
    )
    .ok();
    check(&d, "chair_trajectory.h5");
}

#[test]
fn golden_files_stay_small() {
    if updating() {
        return;
    }
    let total = size_of_dir(&golden_dir());
    assert!(total > 0, "no golden files: run `make golden`");
    assert!(
        total < 4 << 20,
        "fixtures/golden is {total} bytes; keep it under 4 MiB"
    );
}

#[test]
fn every_golden_file_has_a_stated_tolerance() {
    let mut files: Vec<String> = std::fs::read_dir(golden_dir())
        .unwrap()
        .map(|e| e.unwrap().file_name().to_string_lossy().into_owned())
        .collect();
    files.sort();
    let mut listed: Vec<String> = TOLERANCES.iter().map(|t| t.0.to_string()).collect();
    listed.sort();
    assert_eq!(files, listed, "fixtures/golden and TOLERANCES disagree");
}
