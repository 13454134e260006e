//! The whole small pipeline through the Makefile: both case studies on a
//! reduced phantom, incremental re-runs, and a stage replaced by a script.

use std::path::{Path, PathBuf};

use crate::util::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn make(out: &Path, args: &[&str]) -> (i32, String) {
    let bin_dir = bin("vx-info").parent().unwrap().to_path_buf();
    let output = crate::util::command("make")
        .current_dir(repo())
        .arg("-j2")
        .arg(format!("OUT={}", out.display()))
        .arg(format!("BIN={}", bin_dir.display()))
        .arg("NO_BUILD=1")
        .arg("MUSCLE_PHANTOM_OPTS=--scale 2")
        .args(args)
        .env("SOURCE_DATE_EPOCH", "1700000000")
        .output()
        .expect("make runs");
    let text = format!(
        "make {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
        args.join(" "),
        String::from_utf8_lossy(&output.stdout),
        String::from_utf8_lossy(&output.stderr)
    );
    (output.status.code().unwrap_or(-1), text)
}

fn lines(p: &Path) -> usize {
    std::fs::read_to_string(p)
        .map(|s| s.lines().count())
        .unwrap_or(0)
}

#[test]
fn demo_pipelines_run_and_rerun_incrementally() {
    let d = TestDir::new("pipeline");
    let (code, log) = make(&d.path, &["muscle", "chair"]);
    assert_eq!(code, 0, "{log}");
    let muscle = d.join("muscle");
    let chair = d.join("chair");
    let summary = std::fs::read_to_string(muscle.join("summary.md")).unwrap();
    for needle in [
        "Table 1",
        "voxel size",
        "Modes",
        "frequency",
        "refined_s2",
        "render/global_s8.gif",
        "Time steps of the direct runs",
        "time_step_rule=\"accuracy\"",
    ] {
        assert!(
            summary.contains(needle),
            "muscle summary lacks {needle:?}:\n{summary}"
        );
    }
    for f in [
        "render/static_1000N.png",
        "render/global_s8.gif",
        "render/local_s2.gif",
        "compare_s2.txt",
        "compare_static.txt",
        "render/convergence.png",
    ] {
        assert!(muscle.join(f).is_file(), "missing {f}\n{log}");
    }
    for f in [
        "render/wireframe.gif",
        "render/volume.gif",
        "trajectory.h5",
        "summary.md",
    ] {
        assert!(chair.join(f).is_file(), "missing chair {f}\n{log}");
    }
    // The chair run has the paper's 936 frames.
    let info = run(
        "vx-info",
        &[&chair.join("trajectory.h5").display().to_string()],
    )
    .ok();
    assert!(info.stdout().contains("936 frames"), "{}", info.stdout());
    // The convergence table over the levels: the static case's error
    // against level 1 and the loaded-surface mean's error both shrink
    // monotonically from level 8 to level 2. (This half-resolution phantom's
    // level 16 has 2 voxels along the muscle, and its 32 mm layer holds the
    // whole 4 mm support: it is out of order here; on the full phantom the
    // errors shrink from 16, docs/dynamics.md.)
    let table = std::fs::read_to_string(muscle.join("compare_static.txt")).unwrap();
    let rows: Vec<Vec<&str>> = table
        .lines()
        .skip(1)
        .map(|l| l.split('\t').collect())
        .collect();
    let levels: Vec<&str> = rows.iter().map(|r| r[1]).collect();
    assert_eq!(levels, ["16", "8", "4", "2", "1"], "{table}");
    let num = |r: &Vec<&str>, c: usize| r[c].parse::<f64>().unwrap();
    let reference_mean = num(&rows[4], 10);
    for w in rows[1..4].windows(2) {
        assert!(
            num(&w[1], 2) < num(&w[0], 2),
            "rel L2 not shrinking:\n{table}"
        );
        let (e0, e1) = (
            num(&w[0], 10) - reference_mean,
            num(&w[1], 10) - reference_mean,
        );
        assert!(e1.abs() < e0.abs(), "loaded mean not converging:\n{table}");
    }
    assert_eq!(num(&rows[4], 2), 0.0);
    // The level-8 run refined to level 2 answers the same load: vx-refine
    // finds the loaded area and centroid equal on both levels.
    let refine = run(
        "vx-refine",
        &[
            &muscle.join("global_s8.h5").display().to_string(),
            "--hierarchy",
            &muscle.join("hierarchy.h5").display().to_string(),
            "--to",
            "2",
            "--system",
            &muscle.join("system_2.h5").display().to_string(),
            "-o",
            &d.join("refined_check.h5").display().to_string(),
            "-v",
        ],
    )
    .ok();
    assert!(
        refine.stderr().contains("loaded surface: level 8")
            && !refine.stderr().contains("different loads"),
        "{}",
        refine.stderr()
    );
    // Its energy ledger closes: kinetic + spring + gravitational + the
    // damping and contact losses stay within 1 % of the initial total over
    // the fall, the bounces, the friction and the rest (issue 23).
    let traj = voxsim::io::trajectory::read(&chair.join("trajectory.h5")).unwrap();
    let total = |e: &voxsim::model::Energy| {
        e.kinetic + e.strain + e.gravitational + e.damping_loss - e.external_work
    };
    let e0 = total(&traj.frames[0].energy);
    let worst = traj
        .frames
        .iter()
        .map(|f| (total(&f.energy) - e0).abs() / e0)
        .fold(0.0, f64::max);
    let lost = traj.frames.last().unwrap().energy.damping_loss;
    assert!(worst < 0.01, "chair ledger off by {:.2} %", 100.0 * worst);
    assert!(
        lost > 0.5 * e0,
        "the chair dissipated only {lost} J of {e0} J"
    );

    // Nothing is out of date: a second run re-runs no stage.
    let before = lines(&muscle.join("timings.tsv")) + lines(&chair.join("timings.tsv"));
    let (code, log) = make(&d.path, &["muscle", "chair"]);
    assert_eq!(code, 0, "{log}");
    let after = lines(&muscle.join("timings.tsv")) + lines(&chair.join("timings.tsv"));
    assert_eq!(before, after, "a second run re-ran stages:\n{log}");

    // A changed input re-runs only what depends on it: the chair mesh.
    let muscle_runs = lines(&muscle.join("timings.tsv"));
    let chair_runs = lines(&chair.join("timings.tsv"));
    std::thread::sleep(std::time::Duration::from_millis(1100));
    let obj = chair.join("chair.obj");
    let text = std::fs::read_to_string(&obj).unwrap();
    std::fs::write(&obj, text).unwrap();
    let (code, log) = make(&d.path, &["muscle", "chair"]);
    assert_eq!(code, 0, "{log}");
    assert_eq!(
        lines(&muscle.join("timings.tsv")),
        muscle_runs,
        "muscle stages re-ran:\n{log}"
    );
    assert!(
        lines(&chair.join("timings.tsv")) > chair_runs,
        "chair stages did not re-run:\n{log}"
    );
    assert!(
        log.contains("vx-voxelize") && !log.contains("vx-segment"),
        "{log}"
    );

    // A changed variable re-runs the stages that use it and what depends on
    // them: the chair's drop, not its lattice, and no muscle stage.
    let muscle_runs = lines(&muscle.join("timings.tsv"));
    let flags = "CHAIR_SIM_FLAGS=--scheme euler --height 0.3 --tilt 1,1,0,20 --spin 0,2,0 --restitution 0.4 --friction 0.5";
    // A dry run first: it shows the drop that would re-run and changes
    // nothing, so the real run below still re-runs it.
    let settings = std::fs::read_to_string(chair.join(".settings/simulate")).unwrap();
    let (code, log) = make(&d.path, &["-n", "chair", flags]);
    assert_eq!(code, 0, "{log}");
    assert!(log.contains("--restitution 0.4"), "{log}");
    assert_eq!(
        std::fs::read_to_string(chair.join(".settings/simulate")).unwrap(),
        settings,
        "make -n rewrote a settings file\n{log}"
    );
    let (code, log) = make(&d.path, &["muscle", "chair", flags]);
    assert_eq!(code, 0, "{log}");
    assert!(log.contains("--restitution 0.4"), "{log}");
    assert!(
        log.contains("vx-render") && !log.contains("vx-assemble") && !log.contains("vx-voxelize"),
        "{log}"
    );
    assert_eq!(lines(&muscle.join("timings.tsv")), muscle_runs, "{log}");
    // The same value again: nothing to do.
    let before = lines(&chair.join("timings.tsv"));
    let (code, log) = make(&d.path, &["muscle", "chair", flags]);
    assert_eq!(code, 0, "{log}");
    assert_eq!(lines(&chair.join("timings.tsv")), before, "{log}");
}

#[test]
fn a_stage_can_be_replaced_by_a_script_writing_the_documented_layout() {
    let d = TestDir::new("pipeline-swap");
    // The "segmenter": ignores the slices and writes the phantom's ground
    // truth, which is a voxsim/labels file as docs/formats.md documents it.
    let script = d.join("my-segmenter.sh");
    let truth = d.join("muscle/truth.h5");
    std::fs::write(
        &script,
        format!(
            "#!/bin/sh\n# usage: my-segmenter SLICES -o OUT ...\nout=\"\"\nwhile [ $# -gt 0 ]; do [ \"$1\" = -o ] && out=\"$2\"; shift; done\ncp \"{}\" \"$out\"\n",
            truth.display()
        ),
    )
    .unwrap();
    let status = crate::util::command("chmod")
        .arg("+x")
        .arg(&script)
        .status()
        .unwrap();
    assert!(status.success());
    let seg = format!("SEGMENT={}", script.display());
    let target = d.join("muscle/hierarchy.h5").display().to_string();
    let (code, log) = make(&d.path, &[&seg, &target]);
    assert_eq!(code, 0, "{log}");
    assert!(log.contains("my-segmenter.sh"), "{log}");
    let info = run("vx-info", &[&target]).ok();
    // The hierarchy was built from the ground truth: its history starts with vx-phantom.
    assert!(
        info.stdout().contains("vx-phantom muscle"),
        "{}",
        info.stdout()
    );
    assert!(
        info.stdout().contains("voxsim/hierarchy"),
        "{}",
        info.stdout()
    );
}
