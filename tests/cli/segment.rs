//! vx-phantom, vx-segment, vx-voxelize: accuracy on the phantom, known
//! volumes, the chair lattice size, and bad input.

use crate::util::*;

fn read_u8(path: &std::path::Path, name: &str) -> ndarray::ArrayD<u8> {
    hdf5::File::open(path)
        .unwrap()
        .dataset(name)
        .unwrap()
        .read_dyn::<u8>()
        .unwrap()
}

fn dice(a: &ndarray::ArrayD<u8>, b: &ndarray::ArrayD<u8>) -> f64 {
    assert_eq!(a.shape(), b.shape());
    let (mut i, mut s) = (0usize, 0usize);
    for (x, y) in a.iter().zip(b.iter()) {
        i += usize::from(*x != 0 && *y != 0);
        s += usize::from(*x != 0) + usize::from(*y != 0);
    }
    2.0 * i as f64 / s as f64
}

/// A half-size phantom (70x110x36) with its truth file; returns (spacing, seed).
fn phantom(t: &TestDir) -> (String, String) {
    phantom_with(t, &[])
}

/// `phantom` with extra vx-phantom options.
fn phantom_with(t: &TestDir, extra: &[&str]) -> (String, String) {
    let (slices, truth) = (t.arg("slices"), t.arg("truth.h5"));
    let mut args = vec!["muscle", "--scale", "2", "-o", &slices, "--truth", &truth];
    args.extend_from_slice(extra);
    let r = run("vx-phantom", &args).ok();
    let out = r.stdout();
    (stdout_value(&out, "spacing"), stdout_value(&out, "seed"))
}

#[test]
fn fcm_segmentation_is_accurate_and_beats_otsu() {
    let t = TestDir::new("seg-accuracy");
    let (spacing, seed) = phantom(&t);
    let truth = read_u8(&t.join("truth.h5"), "mask");
    let mut d = Vec::new();
    for m in ["fcm", "otsu"] {
        let out = t.arg(&format!("{m}.h5"));
        run(
            "vx-segment",
            &[
                &t.arg("slices"),
                "-o",
                &out,
                "--spacing",
                &spacing,
                "--seed",
                &seed,
                "--method",
                m,
            ],
        )
        .ok();
        d.push(dice(&read_u8(&t.join(&format!("{m}.h5")), "mask"), &truth));
    }
    eprintln!("dice fcm {:.4} otsu {:.4}", d[0], d[1]);
    assert!(d[0] >= 0.95, "fcm dice {}", d[0]);
    assert!(d[0] > d[1], "fcm {} should beat otsu {}", d[0], d[1]);
    // The file is a complete labels file: membership present, spacing kept.
    let l = voxsim::io::labels::read(&t.join("fcm.h5")).unwrap();
    let m = l.membership.as_ref().unwrap();
    assert_eq!(m.shape()[1..], *l.mask.shape());
    let sum: f32 = (0..m.shape()[0]).map(|c| m[[c, 5, 20, 30]]).sum();
    assert!((sum - 1.0).abs() < 1e-4, "memberships sum to {sum}");
    assert!((l.spacing[2] - 2e-3).abs() < 1e-4, "{:?}", l.spacing);
    assert_eq!(l.method, "fcm");
    assert!(!l.thresholds.is_empty());
    // The phantom's bias field was fitted and divided out, and the file
    // keeps the fit: geometric mean 1, and over the tissue its log follows
    // the field the phantom multiplied in (correlation 0.80 measured).
    let fit = l
        .bias_field
        .as_ref()
        .expect("/bias_field in the labels file");
    let true_field = voxsim::io::labels::read(&t.join("truth.h5"))
        .unwrap()
        .bias_field
        .expect("/bias_field in the phantom's truth");
    let logs = |f: &ndarray::Array3<f32>| -> Vec<f64> {
        f.iter()
            .zip(l.labels.iter())
            .filter(|(_, c)| **c > 0)
            .map(|(b, _)| (*b as f64).ln())
            .collect()
    };
    let mean_log = fit.iter().map(|b| (*b as f64).ln()).sum::<f64>() / fit.len() as f64;
    assert!(mean_log.abs() < 1e-3, "geometric mean {}", mean_log.exp());
    let (a, b) = (logs(fit), logs(&true_field));
    let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
    let (ma, mb) = (mean(&a), mean(&b));
    let cov: f64 = a.iter().zip(&b).map(|(x, y)| (x - ma) * (y - mb)).sum();
    let var = |v: &[f64], m: f64| v.iter().map(|x| (x - m).powi(2)).sum::<f64>();
    let corr = cov / (var(&a, ma) * var(&b, mb)).sqrt();
    assert!(
        corr > 0.7,
        "correlation of the fitted and true log fields {corr}"
    );
}

#[test]
fn thin_phantom_sheets_are_kept_and_the_trace_names_each_step() {
    // The full-size thin phantom: its sheets are 2-3 voxels thick, below
    // the opening's cube; the opening by reconstruction keeps them.
    let t = TestDir::new("seg-thin");
    let (slices, truth) = (t.arg("slices"), t.arg("truth.h5"));
    let r = run(
        "vx-phantom",
        &["muscle", "--thin", "-o", &slices, "--truth", &truth],
    )
    .ok();
    let (spacing, seed) = (
        stdout_value(&r.stdout(), "spacing"),
        stdout_value(&r.stdout(), "seed"),
    );
    let mut dice_of = Vec::new();
    for opening in ["reconstruct", "plain"] {
        let out = t.arg(&format!("{opening}.h5"));
        let r = run(
            "vx-segment",
            &[
                &slices,
                "-o",
                &out,
                "--spacing",
                &spacing,
                "--seed",
                &seed,
                "--opening",
                opening,
                "--reference",
                &truth,
                "-v",
            ],
        )
        .ok();
        let d: f64 = stdout_value(&r.stdout(), "dice").parse().unwrap();
        // The printed Dice is that of the written mask.
        let written = dice(
            &read_u8(&t.join(&format!("{opening}.h5")), "mask"),
            &read_u8(&t.join("truth.h5"), "mask"),
        );
        assert!((d - written).abs() < 1e-4, "{d} {written}");
        let err = r.stderr();
        for step in [
            "spatial term",
            "closing",
            "opening",
            "component",
            "hole filling",
        ] {
            assert!(err.contains(step), "no {step} in {err}");
        }
        assert!(err.contains("in the reference"), "{err}");
        dice_of.push(d);
    }
    eprintln!(
        "thin phantom: reconstruct {:.4}, plain {:.4}",
        dice_of[0], dice_of[1]
    );
    assert!(dice_of[0] >= 0.95, "{dice_of:?}");
    assert!(dice_of[0] - dice_of[1] > 0.02, "{dice_of:?}");
    // A reference on another grid is one line naming both files.
    let (small, small_truth) = (t.arg("small"), t.arg("small.h5"));
    run(
        "vx-phantom",
        &[
            "muscle",
            "--scale",
            "4",
            "-o",
            &small,
            "--truth",
            &small_truth,
        ],
    )
    .ok();
    run(
        "vx-segment",
        &[
            &slices,
            "-o",
            &t.arg("bad.h5"),
            "--spacing",
            &spacing,
            "--seed",
            &seed,
            "--reference",
            &small_truth,
        ],
    )
    .fails_with(1)
    .one_line_error(&[
        "small.h5",
        "the reference mask has 35x55x18 voxels",
        "slices",
    ]);
    assert!(!t.join("bad.h5").exists());
}

#[test]
fn automatic_class_count_separates_the_target_at_high_noise() {
    // At noise 0.08 the target's histogram peak is only a shoulder: the
    // class count must still come out as 4 (target not merged with its
    // neighbour muscle), and the mask must stay accurate.
    let t = TestDir::new("seg-noisy");
    let (spacing, seed) = phantom_with(&t, &["--noise", "0.08"]);
    let truth = read_u8(&t.join("truth.h5"), "mask");
    let r = run(
        "vx-segment",
        &[
            &t.arg("slices"),
            "-o",
            &t.arg("fcm.h5"),
            "--spacing",
            &spacing,
            "--seed",
            &seed,
        ],
    )
    .ok();
    assert_eq!(stdout_value(&r.stdout(), "classes"), "4", "{}", r.stdout());
    let d = dice(&read_u8(&t.join("fcm.h5"), "mask"), &truth);
    eprintln!("dice fcm {d:.4} at noise 0.08");
    assert!(d >= 0.9, "fcm dice {d}");
    let l = voxsim::io::labels::read(&t.join("fcm.h5")).unwrap();
    assert_eq!(l.thresholds.len(), 3, "{:?}", l.thresholds);
    assert_eq!(l.membership.as_ref().map(|m| m.shape()[0]), Some(4));
}

#[test]
fn glob_nifti_and_raw_inputs_give_the_same_segmentation() {
    let t = TestDir::new("seg-inputs");
    let (spacing, seed) = phantom(&t);
    let pattern = t.arg("slices/slice_*.png");
    run(
        "vx-segment",
        &[
            &pattern,
            "-o",
            &t.arg("a.h5"),
            "--spacing",
            &spacing,
            "--seed",
            &seed,
            "--no-membership",
        ],
    )
    .ok();
    let a = voxsim::io::labels::read(&t.join("a.h5")).unwrap();
    assert!(a.membership.is_none());
    // The same volume as NIfTI (spacing from the header) and as big-endian raw u16.
    let sp: Vec<f64> = spacing.split(',').map(|s| s.parse().unwrap()).collect();
    std::fs::write(
        t.join("v.nii"),
        voxsim::io::volume::nifti_bytes(&a.intensity, [sp[0], sp[1], sp[2]]),
    )
    .unwrap();
    run(
        "vx-segment",
        &[
            &t.arg("v.nii"),
            "-o",
            &t.arg("b.h5"),
            "--seed",
            &seed,
            "--no-membership",
        ],
    )
    .ok();
    let raw: Vec<u8> = a
        .intensity
        .iter()
        .flat_map(|v| (*v as u16).to_be_bytes())
        .collect();
    std::fs::write(t.join("v.raw"), raw).unwrap();
    let [nx, ny, nz] = a.dims_xyz();
    let dims = format!("{nx},{ny},{nz}");
    run(
        "vx-segment",
        &[
            &t.arg("v.raw"),
            "--raw",
            "--dims",
            &dims,
            "--dtype",
            "u16",
            "--endian",
            "big",
            "-o",
            &t.arg("c.h5"),
            "--spacing",
            &spacing,
            "--seed",
            &seed,
            "--no-membership",
        ],
    )
    .ok();
    for f in ["b.h5", "c.h5"] {
        let b = voxsim::io::labels::read(&t.join(f)).unwrap();
        assert_eq!(b.mask, a.mask, "{f}");
        for k in 0..3 {
            assert!(
                (b.spacing[k] - a.spacing[k]).abs() < 1e-9 * a.spacing[k].max(1.0),
                "{f} {:?}",
                b.spacing
            );
        }
    }
    // Manual threshold path and class selection work too.
    run(
        "vx-segment",
        &[
            &t.arg("v.nii"),
            "-o",
            &t.arg("d.h5"),
            "--method",
            "threshold",
            "--low",
            "18000",
            "--high",
            "27000",
            "--seed",
            &seed,
        ],
    )
    .ok();
    let d = voxsim::io::labels::read(&t.join("d.h5")).unwrap();
    assert_eq!(d.method, "threshold");
    assert!(d.mask.iter().any(|v| *v == 1));
}

#[test]
fn chair_voxelizes_to_about_900_nodes() {
    let t = TestDir::new("chair");
    run("vx-phantom", &["chair", "-o", &t.arg("chair.obj")]).ok();
    let r = run(
        "vx-voxelize",
        &[&t.arg("chair.obj"), "-o", &t.arg("chair.h5")],
    )
    .ok();
    let nodes: usize = stdout_value(&r.stdout(), "nodes").parse().unwrap();
    assert!((800..=1000).contains(&nodes), "{nodes}");
    let l = voxsim::io::labels::read(&t.join("chair.h5")).unwrap();
    assert_eq!(l.mask, l.labels);
    let mv: f64 = stdout_value(&r.stdout(), "mesh_volume").parse().unwrap();
    let vv: f64 = stdout_value(&r.stdout(), "voxel_volume").parse().unwrap();
    assert!((vv - mv).abs() < 1e-3 * mv, "{vv} vs {mv}");
}

#[test]
fn ply_sphere_voxelizes_as_its_stl() {
    let t = TestDir::new("ply");
    let s = voxsim::voxelize::shapes::sphere(0.02, 48);
    std::fs::write(t.join("s.stl"), voxsim::io::mesh::stl_binary(&s)).unwrap();
    std::fs::write(t.join("s.ply"), voxsim::io::mesh::ply_bytes(&s, true)).unwrap();
    for f in ["s.stl", "s.ply"] {
        let args = [
            t.arg(f),
            "-o".into(),
            t.arg(&format!("{f}.h5")),
            "--resolution".into(),
            "32".into(),
        ];
        let args: Vec<&str> = args.iter().map(String::as_str).collect();
        run("vx-voxelize", &args).ok();
    }
    // Both store f32 vertices: the same masks, voxel for voxel.
    let a = voxsim::io::labels::read(&t.join("s.stl.h5")).unwrap();
    let b = voxsim::io::labels::read(&t.join("s.ply.h5")).unwrap();
    assert!(a.mask.iter().any(|&v| v == 1));
    assert_eq!(a.mask, b.mask);
}

#[test]
fn stl_sphere_volume_within_one_percent() {
    let t = TestDir::new("stl");
    let s = voxsim::voxelize::shapes::sphere(0.02, 96);
    std::fs::write(t.join("s.stl"), voxsim::io::mesh::stl_binary(&s)).unwrap();
    std::fs::write(t.join("a.stl"), voxsim::io::mesh::stl_ascii(&s)).unwrap();
    for f in ["s.stl", "a.stl"] {
        let r = run(
            "vx-voxelize",
            &[
                &t.arg(f),
                "-o",
                &t.arg(&format!("{f}.h5")),
                "--resolution",
                "64",
            ],
        )
        .ok();
        let mv: f64 = stdout_value(&r.stdout(), "mesh_volume").parse().unwrap();
        let vv: f64 = stdout_value(&r.stdout(), "voxel_volume").parse().unwrap();
        assert!((vv - mv).abs() < 0.01 * mv, "{f}: {vv} vs {mv}");
    }
}

#[test]
fn bad_inputs_give_one_line_errors_and_no_output() {
    let t = TestDir::new("seg-bad");
    let out = t.arg("o.h5");
    let sp = "0.001,0.001,0.001";
    // Mismatched slice sizes.
    std::fs::create_dir(t.join("sl")).unwrap();
    voxsim::io::volume::write_png16(&t.join("sl/s1.png"), 8, 8, &[100.0; 64]).unwrap();
    voxsim::io::volume::write_png16(&t.join("sl/s2.png"), 9, 8, &[100.0; 72]).unwrap();
    run(
        "vx-segment",
        &[&t.arg("sl"), "-o", &out, "--spacing", sp, "--class", "1"],
    )
    .one_line_error(&["s2.png", "9x8"]);
    // Unreadable slice.
    std::fs::create_dir(t.join("sl2")).unwrap();
    std::fs::write(t.join("sl2/s1.png"), b"not a png").unwrap();
    run(
        "vx-segment",
        &[&t.arg("sl2"), "-o", &out, "--spacing", sp, "--class", "1"],
    )
    .one_line_error(&["s1.png"]);
    // Raw: unknown dtype, dims not matching the size.
    std::fs::write(t.join("v.raw"), vec![0u8; 1000]).unwrap();
    let raw = t.arg("v.raw");
    run(
        "vx-segment",
        &[
            &raw,
            "--raw",
            "--dims",
            "10,10,10",
            "--dtype",
            "u12",
            "-o",
            &out,
            "--spacing",
            sp,
            "--class",
            "1",
        ],
    )
    .usage_error(&["dtype", "u12"]);
    run(
        "vx-segment",
        &[
            &raw,
            "--raw",
            "--dims",
            "10,10,10",
            "--dtype",
            "u16",
            "-o",
            &out,
            "--spacing",
            sp,
            "--class",
            "1",
        ],
    )
    .one_line_error(&["v.raw", "2000 bytes", "1000"]);
    // Empty object: a window no voxel falls in; seed outside the volume or the object.
    let mut bytes = vec![10u8; 1000];
    for b in bytes.iter_mut().skip(400).take(300) {
        *b = 200;
    }
    std::fs::write(t.join("w.raw"), bytes).unwrap();
    let w = t.arg("w.raw");
    let base = [
        w.as_str(),
        "--raw",
        "--dims",
        "10,10,10",
        "--dtype",
        "u8",
        "-o",
        &out,
        "--spacing",
        sp,
    ];
    let with = |extra: &[&str]| -> Vec<String> {
        base.iter().chain(extra).map(|s| s.to_string()).collect()
    };
    let args = with(&["--method", "threshold", "--low", "50", "--high", "60"]);
    run(
        "vx-segment",
        &args.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
    )
    .one_line_error(&["w.raw", "empty"]);
    let args = with(&["--seed", "10,0,0"]);
    run(
        "vx-segment",
        &args.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
    )
    .one_line_error(&["w.raw", "outside the volume"]);
    let args = with(&[
        "--method",
        "threshold",
        "--low",
        "100",
        "--high",
        "255",
        "--seed",
        "0,0,0",
    ]);
    run(
        "vx-segment",
        &args.iter().map(|s| s.as_str()).collect::<Vec<_>>(),
    )
    .one_line_error(&["w.raw", "outside the object"]);
    // Missing spacing.
    run(
        "vx-segment",
        &[
            &w, "--raw", "--dims", "10,10,10", "--dtype", "u8", "-o", &out, "--class", "1",
        ],
    )
    .one_line_error(&["--spacing"]);
    // Meshes: no triangles, NaN vertex, unknown format.
    std::fs::write(t.join("empty.obj"), "v 0 0 0\nv 1 0 0\n").unwrap();
    run("vx-voxelize", &[&t.arg("empty.obj"), "-o", &out])
        .one_line_error(&["empty.obj", "no triangles"]);
    std::fs::write(
        t.join("nan.obj"),
        "v 0 0 0\nv 1 0 nan\nv 0 1 0\nv 0 0 1\nf 1 2 3\nf 1 3 4\n",
    )
    .unwrap();
    run("vx-voxelize", &[&t.arg("nan.obj"), "-o", &out]).one_line_error(&["nan.obj", "not finite"]);
    std::fs::write(t.join("bad.stl"), b"\x00\x01garbage").unwrap();
    run("vx-voxelize", &[&t.arg("bad.stl"), "-o", &out]).one_line_error(&["bad.stl", "STL"]);
    std::fs::write(
        t.join("bad.ply"),
        "ply\nformat ascii 1.0\nelement vertex 1\nproperty float x\nend_header\nabc\n",
    )
    .unwrap();
    run("vx-voxelize", &[&t.arg("bad.ply"), "-o", &out]).one_line_error(&["bad.ply", "PLY"]);
    assert!(!t.join("o.h5").exists());
    assert!(leftovers(&t.path).is_empty(), "{:?}", leftovers(&t.path));
}
