//! vx-render and vx-plot end to end: frames and GIF written atomically,
//! deterministic across thread counts, clear errors for mismatched inputs.

use crate::util::{leftovers, run, run_in, TestDir};
use voxsim::io::Provenance;
use voxsim::model::{
    Energy, Frame, Hierarchy, Precision, StressField, Trajectory, TrajectoryHeader,
};
use voxsim::render::testmesh::block;

fn write_inputs(t: &TestDir, frames: usize) -> (String, String) {
    let mut level = block(2, 2, 4, 0.01);
    level.scale = 2;
    let hier = Hierarchy {
        spacing: [0.005; 3],
        origin: [0.0; 3],
        affine: voxsim::geom::affine::grid([0.005; 3], [0.0; 3]),
        dims: [4, 4, 8],
        levels: vec![level.clone()],
    };
    let prov = Provenance::default();
    voxsim::io::hierarchy::write(&t.join("h.h5"), &hier, &prov).unwrap();
    let header = TrajectoryHeader {
        level: 2,
        method: "direct".into(),
        scheme: "newmark".into(),
        n_nodes: level.nodes.len(),
        n_elements: level.elements.len(),
        stress_field: StressField::VonMises,
        precision: Precision::F64,
        with_velocity: false,
    };
    let frames = (0..frames)
        .map(|f| {
            let a = f as f64 * 0.1;
            Frame {
                time: f as f64 * 0.01,
                displacement: level
                    .nodes
                    .iter()
                    .map(|p| [a * p[2] * p[2] * 10.0, 0.0, 0.0])
                    .collect(),
                velocity: None,
                stress: (0..level.elements.len())
                    .map(|e| 1e3 * (e as f64 + a))
                    .collect(),
                energy: Energy {
                    kinetic: a,
                    strain: 2.0 * a,
                    ..Default::default()
                },
            }
        })
        .collect();
    let traj = Trajectory { header, frames };
    voxsim::io::trajectory::write(&t.join("t.h5"), &traj, None, &prov).unwrap();
    (t.arg("h.h5"), t.arg("t.h5"))
}

#[test]
fn renders_frames_and_gif_deterministically() {
    let t = TestDir::new("render-ok");
    let (h, tr) = write_inputs(&t, 3);
    for mode in ["wireframe", "surface", "volume"] {
        let a = t.arg(&format!("{mode}-a"));
        let b = t.arg(&format!("{mode}-b"));
        run(
            "vx-render",
            &[
                &h,
                &tr,
                "--mode",
                mode,
                "--size",
                "64x48",
                "-o",
                &a,
                "--gif",
                "--threads",
                "1",
            ],
        )
        .ok();
        run(
            "vx-render",
            &[
                &h,
                &tr,
                "--mode",
                mode,
                "--size",
                "64x48",
                "-o",
                &b,
                "--gif",
                "--threads",
                "2",
            ],
        )
        .ok();
        for f in [
            "frame_00001.png",
            "frame_00002.png",
            "frame_00003.png",
            "animation.gif",
        ] {
            let (x, y) = (
                std::fs::read(t.join(&format!("{mode}-a/{f}"))).unwrap(),
                std::fs::read(t.join(&format!("{mode}-b/{f}"))).unwrap(),
            );
            assert_eq!(x, y, "{mode} {f} differs between thread counts");
        }
        assert!(!t.join(&format!("{mode}-a/frame_00004.png")).exists());
    }
    // Frame selection and a separate animation file.
    run(
        "vx-render",
        &[
            &h,
            &tr,
            "--frames",
            "2",
            "--size",
            "32x32",
            "-o",
            &t.arg("sel"),
            "--animation",
            &t.arg("a.gif"),
        ],
    )
    .ok();
    assert!(t.join("sel/frame_00001.png").is_file() && !t.join("sel/frame_00002.png").exists());
    assert!(t.join("a.gif").is_file());
    // Rest shape without a trajectory.
    run("vx-render", &[&h, "--size", "32x32", "-o", &t.arg("rest")]).ok();
    assert!(t.join("rest/frame_00001.png").is_file());
    assert!(leftovers(&t.path).is_empty());
}

#[test]
fn bad_inputs_give_one_line_errors_and_no_output() {
    let t = TestDir::new("render-bad");
    let (h, tr) = write_inputs(&t, 2);
    let out = t.arg("out");
    run("vx-render", &[&h, &tr, "--frames", "5", "-o", &out])
        .one_line_error(&["--frames", "5", "2 frames"]);
    run("vx-render", &[&h, &tr, "--level", "1", "-o", &out]).one_line_error(&["no level 1"]);
    run("vx-render", &[&h, &tr, "--mode", "ray", "-o", &out]).usage_error(&["--mode"]);
    run("vx-render", &[&h, &tr, "--bias", "300", "-o", &out]).usage_error(&["--bias"]);
    run("vx-render", &[&h, &tr, "--size", "0x3", "-o", &out]).usage_error(&["--size"]);
    // Flags outside the renderer's ranges are refused by name before any
    // work.
    run("vx-render", &[&h, &tr, "--fov", "200", "-o", &out]).usage_error(&["--fov", "170"]);
    run("vx-render", &[&h, &tr, "--opacity", "1", "-o", &out]).usage_error(&["--opacity"]);
    run("vx-render", &[&h, &tr, "--step", "3", "-o", &out]).usage_error(&["--step", "2"]);
    run("vx-render", &[&h, &t.arg("missing.h5"), "-o", &out]).one_line_error(&["missing.h5"]);
    // A trajectory of another mesh (more nodes) at the same level number.
    let mut other = block(3, 2, 4, 0.01);
    other.scale = 2;
    let hier = Hierarchy {
        spacing: [0.005; 3],
        origin: [0.0; 3],
        affine: voxsim::geom::affine::grid([0.005; 3], [0.0; 3]),
        dims: [6, 4, 8],
        levels: vec![other],
    };
    { voxsim::io::hierarchy::write(&t.join("h2.h5"), &hier, &Provenance::default()) }.unwrap();
    run("vx-render", &[&t.arg("h2.h5"), &tr, "-o", &out]).one_line_error(&["nodes", "--level"]);
    assert!(!t.join("out").exists());
    assert!(leftovers(&t.path).is_empty());
}

#[test]
fn plots() {
    let t = TestDir::new("plot");
    let (h, tr) = write_inputs(&t, 4);
    run("vx-plot", &["energies", &tr, "-o", &t.arg("e.png")]).ok();
    run(
        "vx-plot",
        &[
            "energies",
            &tr,
            "--size",
            "100x100",
            "-o",
            &t.arg("small.png"),
        ],
    )
    .usage_error(&["--size", "160x120"]);
    assert!(!t.join("small.png").exists());
    run(
        "vx-plot",
        &[
            "displacement",
            &tr,
            "--nodes",
            "0,99999",
            "-o",
            &t.arg("far.png"),
        ],
    )
    .one_line_error(&["--nodes", "99999", "out of range"]);
    assert!(!t.join("far.png").exists());
    run(
        "vx-plot",
        &[
            "displacement",
            &tr,
            "--nodes",
            "0,40",
            "--component",
            "x",
            "-o",
            &t.arg("d.png"),
        ],
    )
    .ok();
    run(
        "vx-plot",
        &[
            "displacement",
            &tr,
            "--set",
            "loaded",
            "--hierarchy",
            &h,
            "-o",
            &t.arg("d2.png"),
        ],
    )
    .ok();
    std::fs::write(t.join("f.txt"), "12.5\n30\n41.2\n").unwrap();
    run(
        "vx-plot",
        &["spectrum", &t.arg("f.txt"), "-o", &t.arg("s.png")],
    )
    .ok();
    std::fs::write(t.join("c.csv"), "h,err\n0.01,0.1\n0.005,0.026\n").unwrap();
    run(
        "vx-plot",
        &["convergence", &t.arg("c.csv"), "-o", &t.arg("c.png")],
    )
    .ok();
    for f in ["e.png", "d.png", "d2.png", "s.png", "c.png"] {
        let img = voxsim::io::image_out::read_png(&t.join(f)).unwrap();
        assert_eq!((img.width, img.height), (800, 500), "{f}");
        let drawn = Curve::new(&t.join(f), voxsim::plot::PALETTE[0]).columns();
        assert!(!drawn.is_empty(), "{f}: no pixel of the first series");
    }
    // The curves where the data puts them: the energies rise linearly from
    // 0, kinetic at half the strain energy's rate (write_inputs), and node
    // 40's displacement rises over most of the plot height.
    let e = t.join("e.png");
    let (kinetic, strain) = (
        Curve::new(&e, voxsim::plot::PALETTE[0]),
        Curve::new(&e, voxsim::plot::PALETTE[1]),
    );
    let (k0, k1) = kinetic.ends();
    assert!(k1[0] - k0[0] > 580.0, "kinetic spans {k0:?} to {k1:?}");
    // Slopes from column 400 to the end (the start is crowded).
    let slope = |c: &Curve| {
        let end = c.ends().1;
        (c.row(400).expect("a curve pixel in column 400") - end[1]) / (end[0] - 400.0)
    };
    let ratio = slope(&kinetic) / slope(&strain);
    assert!(
        (ratio - 0.5).abs() < 0.03,
        "kinetic / strain slope: {ratio:.3}"
    );
    let (n0, n1) = Curve::new(&t.join("d.png"), voxsim::plot::PALETTE[1]).ends();
    assert!(
        n0[1] - n1[1] > 300.0,
        "node 40 rises only from {n0:?} to {n1:?}"
    );
    // Three stems, modes 1, 2, 3 evenly spaced, with their markers at
    // 12.5, 30 and 41.2 Hz: the marker rows on one linear axis.
    let spectrum = Curve::new(&t.join("s.png"), voxsim::plot::PALETTE[0]);
    let stems = runs(&spectrum.columns());
    assert_eq!(stems.len(), 3, "markers at columns {stems:?}");
    assert!(((stems[1] - stems[0]) / (stems[2] - stems[0]) - 0.5).abs() < 0.01);
    let row = |x: f64| spectrum.row(x as u32).unwrap();
    let got = (row(stems[0]) - row(stems[2])) / (row(stems[1]) - row(stems[2]));
    let want = (12.5 - 41.2) / (30.0 - 41.2);
    assert!(
        (got - want).abs() < 0.03,
        "marker rows in ratio {got:.3}, data {want:.3}"
    );
    run(
        "vx-plot",
        &[
            "displacement",
            &tr,
            "--nodes",
            "9999",
            "-o",
            &t.arg("x.png"),
        ],
    )
    .one_line_error(&["9999", "out of range"]);
    assert!(!t.join("x.png").exists());
}

/// A plot image, read to find where a series' colour is drawn: pixels of
/// `color` blended with the white background at least half-way (the lines
/// are antialiased).
struct Curve {
    img: image::RgbImage,
    color: [u8; 3],
}

impl Curve {
    fn new(png: &std::path::Path, color: [u8; 3]) -> Self {
        Curve {
            img: image::open(png).unwrap().to_rgb8(),
            color,
        }
    }

    fn is_tint(&self, p: [u8; 3]) -> bool {
        let w: Vec<f64> = (0..3)
            .map(|k| (255.0 - p[k] as f64) / (255.0 - self.color[k] as f64))
            .collect();
        w[0] > 0.5 && w.iter().all(|&v| (v - w[0]).abs() < 0.08)
    }

    /// The mean row of the colour's pixels in column x.
    fn row(&self, x: u32) -> Option<f64> {
        let rows: Vec<u32> = (0..self.img.height())
            .filter(|&y| self.is_tint(self.img.get_pixel(x, y).0))
            .collect();
        (!rows.is_empty()).then(|| rows.iter().sum::<u32>() as f64 / rows.len() as f64)
    }

    /// The columns holding the colour, ascending.
    fn columns(&self) -> Vec<u32> {
        (0..self.img.width())
            .filter(|&x| self.row(x).is_some())
            .collect()
    }

    /// The first and last [column, row] right of the legend swatches
    /// (x >= 80).
    fn ends(&self) -> ([f64; 2], [f64; 2]) {
        let at = |x: u32| self.row(x).map(|y| [x as f64, y]);
        let first = (80..self.img.width())
            .find_map(at)
            .expect("no curve pixels");
        let last = (80..self.img.width()).rev().find_map(at).unwrap();
        (first, last)
    }
}

/// The centres of runs of consecutive columns.
fn runs(cols: &[u32]) -> Vec<f64> {
    let mut out = Vec::new();
    let mut start = 0;
    for i in 1..=cols.len() {
        if i == cols.len() || cols[i] != cols[i - 1] + 1 {
            out.push(0.5 * (cols[start] + cols[i - 1]) as f64);
            start = i;
        }
    }
    out
}

/// Colour-map bins (tenths of red / (red + green)) among the pixels that
/// differ from the background (the top-left pixel).
fn colour_bins(png: &std::path::Path) -> (usize, usize) {
    let img = image::open(png).unwrap().to_rgb8();
    let bg = *img.get_pixel(0, 0);
    let mut bins = [false; 10];
    let mut body = 0;
    for p in img.pixels() {
        if *p == bg {
            continue;
        }
        body += 1;
        let (r, g) = (p[0] as f64, p[1] as f64);
        if r + g > 0.0 {
            bins[((10.0 * r / (r + g)) as usize).min(9)] = true;
        }
    }
    (bins.iter().filter(|&&b| b).count(), body)
}

#[test]
fn the_default_range_spreads_colour_over_the_body() {
    let t = TestDir::new("render-range");
    let gold = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden");
    let (h, s) = (gold.join("hierarchy.h5"), gold.join("static.h5"));
    let render = |range: &str, out: &str| {
        let mut args = vec![
            h.to_str().unwrap(),
            s.to_str().unwrap(),
            "--level",
            "2",
            "--mode",
            "surface",
            "--size",
            "256x256",
            "--no-legend",
            "--no-markers",
            "-o",
            out,
            "-q",
        ];
        if !range.is_empty() {
            args.extend(["--range", range]);
        }
        run_in("vx-render", &args, Some(&t.path)).ok();
        colour_bins(&t.join(&format!("{out}/frame_00001.png")))
    };
    let (robust, body) = render("", "robust");
    let (frame, _) = render("frame", "frame");
    assert!(body > 1000, "the body covers {body} pixels");
    // A hot spot no longer squeezes the body into a few colours: at least
    // 5 bins, and no fewer than the per-frame maximum gives. (Since the
    // load is a traction over the loaded faces there is no point-load hot
    // spot, and both reach all 10 bins; with even node loads the frame
    // range gave fewer.)
    assert!(
        robust >= 5 && robust >= frame,
        "robust {robust} bins, frame {frame}"
    );
}

/// Pixels that differ visibly from the top-left (background) pixel: by at
/// least 60 in the sum of the channel differences (of 765).
fn covered_mask(png: &std::path::Path) -> Vec<bool> {
    let img = image::open(png).unwrap().to_rgb8();
    let bg = *img.get_pixel(0, 0);
    img.pixels()
        .map(|p| {
            (0..3)
                .map(|c| (p[c] as i32 - bg[c] as i32).abs())
                .sum::<i32>()
                >= 60
        })
        .collect()
}

#[test]
fn the_chair_volume_render_shows_the_chair() {
    let t = TestDir::new("render-chair-volume");
    let gold = std::path::PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden");
    let (h, tr) = (
        gold.join("chair_hierarchy.h5"),
        gold.join("chair_trajectory.h5"),
    );
    let render = |extra: &[&str], out: &str| {
        let mut args = vec![
            h.to_str().unwrap(),
            tr.to_str().unwrap(),
            "--frames",
            "10",
            "--size",
            "256x256",
            "--no-legend",
            "--no-markers",
            "--no-time",
            "-o",
            out,
            "-q",
        ];
        args.extend(extra);
        run_in("vx-render", &args, Some(&t.path)).ok();
        covered_mask(&t.join(&format!("{out}/frame_00001.png")))
    };
    let silhouette = render(&["--mode", "surface"], "surface");
    let inside = silhouette.iter().filter(|&&s| s).count();
    assert!(inside > 500, "silhouette of {inside} pixels");
    let coverage = |mask: &[bool]| {
        mask.iter()
            .zip(&silhouette)
            .filter(|(m, s)| **m && **s)
            .count() as f64
            / inside as f64
    };
    // The chair pipeline's transfer function (pipelines/chair.mk).
    let chair = render(
        &["--mode", "volume", "--opacity", "0.9", "--bias", "128"],
        "chair",
    );
    let default = render(&["--mode", "volume"], "default");
    eprintln!(
        "coverage: chair {:.3}, default {:.3}",
        coverage(&chair),
        coverage(&default)
    );
    assert!(coverage(&chair) >= 0.8, "{:.3}", coverage(&chair));
}
