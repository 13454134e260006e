//! vx-info and vx-diff on files written through the library's io module.

use crate::util::*;
use voxsim::io::{self, Provenance};
use voxsim::model::*;

fn trajectory(scale: f64) -> Trajectory {
    let header = TrajectoryHeader {
        level: 8,
        method: "direct".into(),
        scheme: "newmark".into(),
        n_nodes: 8,
        n_elements: 1,
        stress_field: StressField::VonMises,
        precision: Precision::F64,
        with_velocity: false,
    };
    let frames = (0..3)
        .map(|t| Frame {
            time: t as f64 * 0.1,
            displacement: (0..8)
                .map(|i| [scale * (i + t) as f64 * 1e-3, 0.0, 1e-3])
                .collect(),
            velocity: None,
            stress: vec![1000.0 * t as f64],
            energy: Energy {
                kinetic: t as f64,
                ..Default::default()
            },
        })
        .collect();
    Trajectory { header, frames }
}

fn write(dir: &TestDir, name: &str, t: &Trajectory, prov: &Provenance) -> String {
    let p = dir.join(name);
    io::trajectory::write(&p, t, None, prov).unwrap();
    p.display().to_string()
}

fn prov(cmd: &str) -> Provenance {
    Provenance {
        creator: "test".into(),
        command_line: cmd.into(),
        created: "x".into(),
        inputs: vec![],
        history: vec![cmd.into()],
    }
}

#[test]
fn diff_equal_files_ignore_provenance() {
    let d = TestDir::new("diff-equal");
    let a = write(&d, "a.h5", &trajectory(1.0), &prov("made a"));
    let b = write(&d, "b.h5", &trajectory(1.0), &prov("made b"));
    let r = run("vx-diff", &[&a, &b]).ok();
    assert!(r.stdout().contains("equal"), "{}", r.stdout());
}

#[test]
fn diff_beyond_and_within_tolerance() {
    let d = TestDir::new("diff-tol");
    let a = write(&d, "a.h5", &trajectory(1.0), &prov("a"));
    let b = write(&d, "b.h5", &trajectory(1.0 + 1e-6), &prov("b"));
    let r = run("vx-diff", &[&a, &b]).fails_with(1);
    assert!(r.stdout().contains("/displacement"), "{}", r.stdout());
    assert!(r.stdout().contains("max rel"), "{}", r.stdout());
    run("vx-diff", &[&a, &b, "--rel", "1e-5"]).ok();
    run("vx-diff", &[&a, &b, "--abs", "1e-7"]).ok();
    run("vx-diff", &[&a, &b, "--abs", "1e-12"]).fails_with(1);
}

#[test]
fn diff_reports_schema_mismatch_and_errors() {
    let d = TestDir::new("diff-err");
    let a = write(&d, "a.h5", &trajectory(1.0), &prov("a"));
    std::fs::write(d.join("junk.h5"), b"not hdf5 at all").unwrap();
    run("vx-diff", &[&a, &d.arg("junk.h5")]).fails_with(2);
    run("vx-diff", &[&a, &d.arg("missing.h5")]).fails_with(2);
    run("vx-diff", &[&a]).fails_with(2);
}

#[test]
fn info_shows_schema_history_datasets_and_summary() {
    let d = TestDir::new("info");
    let a = write(
        &d,
        "a.h5",
        &trajectory(1.0),
        &prov("vx-simulate sys.h5 -o a.h5"),
    );
    let r = run("vx-info", &[&a]).ok();
    let out = r.stdout();
    for needle in [
        "voxsim/trajectory 1.0",
        "vx-simulate sys.h5 -o a.h5",
        "/displacement",
        "[m]",
        "3 frames",
    ] {
        assert!(out.contains(needle), "missing {needle:?} in\n{out}");
    }
    let j = run("vx-info", &["--json", &a]).ok();
    let v: serde_json::Value = serde_json::from_str(&j.stdout()).unwrap();
    assert_eq!(v["schema"], "voxsim/trajectory");
    let ds = v["datasets"].as_array().unwrap();
    let disp = ds.iter().find(|d| d["name"] == "/displacement").unwrap();
    assert_eq!(disp["shape"], serde_json::json!([3, 8, 3]));
    assert!((disp["max"].as_f64().unwrap() - 9e-3).abs() < 1e-15);
}

#[test]
fn info_rejects_non_hdf5_with_one_line() {
    let d = TestDir::new("info-bad");
    std::fs::write(d.join("x.h5"), b"hello").unwrap();
    run("vx-info", &[&d.arg("x.h5")]).one_line_error(&["x.h5", "not an HDF5 file"]);
    run("vx-info", &[]).fails_with(2);
}

#[test]
fn every_tool_has_help_and_version() {
    // Every [[bin]] of the manifest, so a new tool is covered too.
    let manifest =
        std::fs::read_to_string(concat!(env!("CARGO_MANIFEST_DIR"), "/Cargo.toml")).unwrap();
    let mut tools = Vec::new();
    let mut in_bin = false;
    for line in manifest.lines().map(str::trim) {
        if line.starts_with('[') {
            in_bin = line == "[[bin]]";
        } else if in_bin {
            if let Some(name) = line.strip_prefix("name = \"") {
                tools.push(name.trim_end_matches('"').to_string());
            }
        }
    }
    // Every entry of tools/ but cli.rs and cli/ (the tools' shared
    // library) is one executable.
    let entries = std::fs::read_dir(concat!(env!("CARGO_MANIFEST_DIR"), "/tools"))
        .unwrap()
        .filter(|e| !["cli.rs", "cli"].contains(&e.as_ref().unwrap().file_name().to_str().unwrap()))
        .count();
    assert!(manifest.contains("path = \"tools/cli.rs\""));
    assert_eq!(
        tools.len(),
        entries,
        "one [[bin]] per entry of tools/: {tools:?}"
    );
    for tool in tools.iter().map(String::as_str) {
        let h = run(tool, &["--help"]).ok();
        assert!(
            h.stdout().contains("Usage"),
            "{tool} --help:\n{}",
            h.stdout()
        );
        let v = run(tool, &["--version"]).ok();
        assert!(
            v.stdout().contains(env!("CARGO_PKG_VERSION")),
            "{tool} --version: {}",
            v.stdout()
        );
    }
}

#[test]
fn truncated_file_gives_one_line_and_no_hdf5_diagnostics() {
    let d = TestDir::new("info-trunc");
    let a = write(&d, "a.h5", &trajectory(1.0), &prov("a"));
    let bytes = std::fs::read(&a).unwrap();
    std::fs::write(d.join("cut.h5"), &bytes[..bytes.len() / 2]).unwrap();
    let r = run("vx-info", &[&d.arg("cut.h5")]).one_line_error(&["cut.h5"]);
    assert!(!r.stderr().contains("HDF5-DIAG"), "{}", r.stderr());
}
