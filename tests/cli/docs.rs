//! Executed docs: every `sh` block of docs/tutorial.md runs, in order, in a
//! fresh directory, and what the text states about the results is checked.
//! A doc that drifts from the program fails here.
//!
//! Blocks of other documents are synopses with placeholders (`TRAJECTORY`)
//! or whole-project commands (`make demo`, `make test`), so they are not
//! run; a `sh` block anywhere must be runnable as written.

use std::path::{Path, PathBuf};

use crate::util::*;

fn repo() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

/// The `sh` blocks of a markdown file, in order.
fn sh_blocks(markdown: &str) -> Vec<String> {
    let mut blocks = vec![];
    let mut current: Option<String> = None;
    for line in markdown.lines() {
        match (&mut current, line.trim_start()) {
            (None, "```sh") => current = Some(String::new()),
            (Some(_), l) if l.starts_with("```") => blocks.push(current.take().unwrap()),
            (Some(b), _) => {
                b.push_str(line);
                b.push('\n');
            }
            _ => {}
        }
    }
    blocks
}

/// vx-info --json of a file, parsed.
fn info(dir: &Path, file: &str) -> serde_json::Value {
    let r = run_in("vx-info", &["--json", file], Some(dir)).ok();
    serde_json::from_str(&r.stdout()).unwrap()
}

#[test]
fn the_tutorial_runs_as_written_and_says_what_it_does() {
    let d = TestDir::new("tutorial");
    // The tutorial runs from the repository root: give it the parts it uses.
    for name in ["target", "pipelines"] {
        std::os::unix::fs::symlink(repo().join(name), d.join(name)).unwrap();
    }
    let text = std::fs::read_to_string(repo().join("docs/tutorial.md")).unwrap();
    let blocks = sh_blocks(&text);
    assert!(blocks.len() >= 8, "{} sh blocks", blocks.len());
    let script = format!("set -euo pipefail\n{}", blocks.concat());
    // Run with the tools this test build made first on PATH (the tutorial
    // adds target/debug itself; they are the same binaries).
    let bin_dir = bin("vx-info").parent().unwrap().to_path_buf();
    let path = format!(
        "{}:{}",
        bin_dir.display(),
        std::env::var("PATH").unwrap_or_default()
    );
    let out = crate::util::command("bash")
        .arg("-c")
        .arg(&script)
        .current_dir(&d.path)
        .env("PATH", path)
        .env("SOURCE_DATE_EPOCH", "1700000000")
        .output()
        .unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "the tutorial failed\n--- script ---\n{script}\n--- stdout ---\n{stdout}\n--- stderr ---\n{}",
        String::from_utf8_lossy(&out.stderr)
    );
    let run = d.join("run");
    // Section 1: the stack's spacing, its 71 slices.
    assert!(stdout.contains("spacing 0.00033,0.00033,0.001"), "{stdout}");
    let slices = std::fs::read_dir(run.join("slices")).unwrap().count();
    assert_eq!(slices, 71, "slices/ holds {slices} files");
    // Section 2: the labels' history has one command, vx-segment's.
    let labels = info(&run, "labels.h5");
    let history = labels["history"].as_array().unwrap();
    assert_eq!(history.len(), 1, "{history:?}");
    assert!(history[0].as_str().unwrap().starts_with("vx-segment"));
    // Section 5: each trajectory has /time, /displacement, /stress_von_mises
    // and the energies; the direct run has its XDMF sidecar.
    for t in ["static_1000N.h5", "direct_4.h5", "modal_4.h5"] {
        let names: Vec<String> = info(&run, t)["datasets"]
            .as_array()
            .unwrap()
            .iter()
            .map(|d| d["name"].as_str().unwrap().to_string())
            .collect();
        for want in [
            "/time",
            "/displacement",
            "/stress_von_mises",
            "/energy/kinetic",
        ] {
            assert!(
                names.iter().any(|n| n == want),
                "{t} lacks {want}: {names:?}"
            );
        }
    }
    assert!(run.join("direct_4.xmf").is_file());
    // Section 7: refined_2's history starts at vx-segment, its direct inputs
    // are the trajectory, the hierarchy and the level-2 system.
    let refined = info(&run, "refined_2.h5");
    let history = refined["history"].as_array().unwrap();
    assert!(history[0].as_str().unwrap().starts_with("vx-segment"));
    assert!(history
        .last()
        .unwrap()
        .as_str()
        .unwrap()
        .starts_with("vx-refine"));
    let inputs: Vec<String> = refined["inputs"]
        .as_array()
        .unwrap()
        .iter()
        .map(|i| i[0].as_str().unwrap().to_string())
        .collect();
    assert_eq!(inputs, ["direct_4.h5", "hierarchy.h5", "system_2.h5"]);
    assert!(run.join("frames_static/frame_00001.png").is_file());
    assert!(run.join("refined.gif").is_file() && run.join("energies.png").is_file());
}

#[test]
fn sh_blocks_elsewhere_are_only_whole_project_commands() {
    // README.md's one sh block is `make demo` / `make test` (not run here:
    // they would run this suite); the other docs use plain synopsis blocks.
    for doc in [
        "README.md",
        "docs/dynamics.md",
        "docs/rendering.md",
        "docs/formats.md",
    ] {
        let text = std::fs::read_to_string(repo().join(doc)).unwrap();
        for b in sh_blocks(&text) {
            for line in b.lines().filter(|l| !l.trim().is_empty()) {
                assert!(
                    line.trim_start().starts_with("make "),
                    "{doc}: a sh block line that is not run by the tests: {line}"
                );
            }
        }
    }
}

#[test]
fn help_examples_use_real_options() {
    // Each tool's --help examples, run where their input files do not
    // exist: a missing file is exit 1, while an unknown option or a bad
    // value would be a usage error (exit 2).
    let d = TestDir::new("help-examples");
    let tools = [
        "vx-assemble",
        "vx-compare",
        "vx-diff",
        "vx-info",
        "vx-modes",
        "vx-plot",
        "vx-pyramid",
        "vx-refine",
        "vx-render",
        "vx-segment",
        "vx-simulate",
        "vx-voxelize",
    ];
    let mut checked = 0;
    for tool in tools {
        let help = run_in(tool, &["--help"], Some(&d.path)).ok().stdout();
        let examples: Vec<&str> = help
            .lines()
            .skip_while(|l| !l.trim_start().starts_with("Example"))
            .map(str::trim)
            .filter(|l| l.starts_with(tool))
            .collect();
        assert!(!examples.is_empty(), "{tool} --help has no example");
        for ex in examples {
            // Shell words without quotes (the examples use none but the
            // python one-liner of vx-info, which is skipped at the pipe).
            let line = ex.split(" | ").next().unwrap();
            let words: Vec<&str> = line.split_whitespace().skip(1).collect();
            let r = run_in(tool, &words, Some(&d.path));
            // vx-diff reports trouble (a missing file) with 2, as diff(1);
            // clap's own usage errors start with "error:", not the tool.
            let own_trouble =
                tool == "vx-diff" && r.code() == 2 && r.stderr().starts_with("vx-diff: error:");
            assert!(
                r.code() == 1 || r.code() == 0 || own_trouble,
                "{ex}: exit {}\n{}",
                r.code(),
                r.stderr()
            );
            checked += 1;
        }
    }
    assert!(checked >= 15, "{checked} examples");
}
