//! Real-scan inputs: DICOM, NIfTI and NRRD fixtures written by pydicom,
//! nibabel and pynrrd (fixtures/scans), their orientation carried into the
//! selectors, and existing label maps through vx-labels.

use std::path::PathBuf;

use crate::util::*;

fn scan(name: &str) -> String {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
        .join("fixtures/scans")
        .join(name)
        .to_string_lossy()
        .to_string()
}

/// Segment the fixtures' ellipsoid (two classes, seed at its centre).
fn segment_ellipsoid(input: &str, out: &str) {
    run(
        "vx-segment",
        &[input, "-o", out, "--seed", "10,8,6", "--classes", "2", "-q"],
    )
    .ok();
}

/// Level 1 of `labels` with `fixed` supports and no load.
fn pyramid_level1(labels: &str, out: &str, fixed: &str) {
    run(
        "vx-pyramid",
        &[
            labels, "-o", out, "--levels", "1", "--fixed", fixed, "--loaded", "none", "-q",
        ],
    )
    .ok();
}

fn read_h5(path: &std::path::Path) -> hdf5::File {
    hdf5::File::open(path).unwrap()
}

fn mask_and_affine(path: &std::path::Path) -> (Vec<u8>, Vec<f64>) {
    let f = read_h5(path);
    let m: Vec<u8> = f.dataset("mask").unwrap().read_raw().unwrap();
    let a: Vec<f64> = f.attr("affine").unwrap().read_raw().unwrap();
    (m, a)
}

/// `ras.nhdr` (with its `vol.raw`) in `t`: the fixture NRRD with its space
/// relabelled from LPS to RAS, the same voxels.
fn write_ras_copy(t: &TestDir) {
    let header = std::fs::read_to_string(scan("vol.nhdr")).unwrap();
    assert!(header.contains("space: left-posterior-superior"));
    std::fs::write(
        t.join("ras.nhdr"),
        header.replace(
            "space: left-posterior-superior",
            "space: right-anterior-superior",
        ),
    )
    .unwrap();
    std::fs::copy(scan("vol.raw"), t.join("vol.raw")).unwrap();
}

#[test]
fn one_object_from_the_dicom_nifti_and_nrrd_copies() {
    let t = TestDir::new("scans-same");
    let mut results = Vec::new();
    for name in [
        "ct_series",
        "ct_rle",
        "mr_multiframe.dcm",
        "vol.nii.gz",
        "vol_n2.nii",
        "vol.nrrd",
    ] {
        let out = t.join(&format!("{name}.h5"));
        segment_ellipsoid(&scan(name), out.to_str().unwrap());
        results.push((name, mask_and_affine(&out)));
    }
    let (first, (m0, a0)) = &results[0];
    // The ellipsoid of the generator: 632 voxels.
    assert_eq!(m0.iter().filter(|&&v| v != 0).count(), 632);
    for (name, (m, a)) in &results[1..] {
        assert!(m == m0, "{name}: mask differs from {first}'s");
        for (x, y) in a.iter().zip(a0) {
            assert!((x - y).abs() < 1e-9, "{name}: affine {a:?} vs {a0:?}");
        }
    }
    // The oblique orientation arrived: x turns 30 degrees in the axial plane.
    assert!(
        (a0[0] + 0.8e-3 * 30f64.to_radians().cos()).abs() < 1e-9,
        "{a0:?}"
    );
}

/// Grid-z of the fixed nodes of level 1 for `labels`, under `selector`.
fn fixed_node_grid(t: &TestDir, labels: &str, selector: &str, axis: usize) -> (i32, i32) {
    let h = t.join(&format!("{labels}.hier.h5"));
    run(
        "vx-pyramid",
        &[
            &t.arg(labels),
            "-o",
            h.to_str().unwrap(),
            "--levels",
            "1",
            "--fixed",
            selector,
            "--loaded",
            "none",
            "-q",
        ],
    )
    .ok();
    let f = read_h5(&h);
    let grid: Vec<i32> = f.dataset("levels/1/node_grid").unwrap().read_raw().unwrap();
    let fixed: Vec<u32> = f
        .dataset("levels/1/fixed_nodes")
        .unwrap()
        .read_raw()
        .unwrap();
    let c: Vec<i32> = fixed.iter().map(|&n| grid[3 * n as usize + axis]).collect();
    (*c.iter().min().unwrap(), *c.iter().max().unwrap())
}

#[test]
fn an_lps_to_ras_flip_moves_the_bottom_selector_to_the_other_end() {
    let t = TestDir::new("scans-flip");
    // The same NRRD, its space relabelled RAS: x and y point the other way.
    write_ras_copy(&t);
    for (input, out) in [(scan("vol.nhdr"), "lps.h5"), (t.arg("ras.nhdr"), "ras.h5")] {
        segment_ellipsoid(&input, &t.arg(out));
    }
    // World x is mostly along grid x (the row direction turns 30 degrees).
    let (lo_lps, hi_lps) = fixed_node_grid(&t, "lps.h5", "bottom:x:0.5mm", 0);
    let (lo_ras, hi_ras) = fixed_node_grid(&t, "ras.h5", "bottom:x:0.5mm", 0);
    // LPS: world x = -(grid direction), so world-bottom is the grid's high end.
    assert!(lo_lps > 10, "LPS bottom:x at grid x {lo_lps}..{hi_lps}");
    assert!(hi_ras < 10, "RAS bottom:x at grid x {lo_ras}..{hi_ras}");
    // A qform flip of the third axis (qfac = -1) does the same along z.
    for (input, out) in [
        (scan("vol.nii.gz"), "n.h5"),
        (scan("vol_qform.nii.gz"), "q.h5"),
    ] {
        segment_ellipsoid(&input, &t.arg(out));
    }
    let (_, hi_n) = fixed_node_grid(&t, "n.h5", "bottom:z:1mm", 2);
    let (lo_q, _) = fixed_node_grid(&t, "q.h5", "bottom:z:1mm", 2);
    assert!(
        hi_n <= 3 && lo_q >= 9,
        "bottom:z at grid z ..{hi_n} (sform) and {lo_q}.. (flipped qform)"
    );
}

#[test]
fn a_freesurfer_label_map_becomes_a_two_material_system() {
    let t = TestDir::new("scans-aseg");
    let r = run(
        "vx-labels",
        &[
            &scan("aseg.nii.gz"),
            "--lut",
            &scan("aseg_lut.txt"),
            "--label",
            "Left-Cerebral-White-Matter,3",
            "--intensity",
            &scan("aseg_t1.nii.gz"),
            "-o",
            &t.arg("labels.h5"),
        ],
    )
    .ok();
    // WM 992 + cortex 1328 + the ventricle (16) filled; the hippocampus
    // (label 17) was not asked for.
    assert!(r.stdout().contains("labels 2,3"), "{}", r.stdout());
    assert!(r.stdout().contains("object_voxels 2336"), "{}", r.stdout());
    assert!(r.stdout().contains("filled_voxels 16"), "{}", r.stdout());
    let f = read_h5(&t.join("labels.h5"));
    let names: Vec<hdf5::types::VarLenUnicode> = f.attr("label_names").unwrap().read_raw().unwrap();
    let names: Vec<String> = names.iter().map(|s| s.to_string()).collect();
    assert_eq!(
        names,
        ["Left-Cerebral-White-Matter", "Left-Cerebral-Cortex"]
    );
    let labels: Vec<u8> = f.dataset("labels").unwrap().read_raw().unwrap();
    assert_eq!(
        labels.iter().filter(|&&l| l == 2).count(),
        992 + 16,
        "the ventricle became WM"
    );
    let intensity: Vec<f32> = f.dataset("intensity").unwrap().read_raw().unwrap();
    assert!(intensity.contains(&110.0), "the T1 is stored");
    drop(f);

    std::fs::write(
        t.join("brain.toml"),
        "[[material]]\nname = \"wm\"\nlabel = 2\nyoungs_modulus = 3e3\npoisson_ratio = 0.45\ndensity = 1040\n\
         [[material]]\nname = \"gm\"\nlabel = 3\nyoungs_modulus = 2e3\npoisson_ratio = 0.45\ndensity = 1040\n",
    )
    .unwrap();
    run(
        "vx-pyramid",
        &[
            &t.arg("labels.h5"),
            "-o",
            &t.arg("h.h5"),
            "--levels",
            "1,2",
            "-q",
        ],
    )
    .ok();
    run(
        "vx-assemble",
        &[
            &t.arg("h.h5"),
            "--level",
            "1",
            "--material",
            &t.arg("brain.toml"),
            "-o",
            &t.arg("s.h5"),
            "-q",
        ],
    )
    .ok();
    let f = read_h5(&t.join("s.h5"));
    let mat_labels: Vec<u8> = f.dataset("materials/label").unwrap().read_raw().unwrap();
    assert_eq!(mat_labels, [2, 3]);
    let em: Vec<u16> = f.dataset("element_material").unwrap().read_raw().unwrap();
    let gm = em.iter().filter(|&&m| m == 1).count();
    assert_eq!((em.len() - gm, gm), (992 + 16, 1328));
}

#[test]
fn slicer_segments_are_chosen_by_name() {
    let t = TestDir::new("scans-seg");
    let r = run(
        "vx-labels",
        &[
            &scan("seg.seg.nrrd"),
            "--label",
            "bone",
            "-o",
            &t.arg("b.h5"),
        ],
    )
    .ok();
    assert!(
        r.stdout().contains("labels 2") && r.stdout().contains("object_voxels 316"),
        "{}",
        r.stdout()
    );
    run(
        "vx-labels",
        &[
            &scan("seg.seg.nrrd"),
            "--label",
            "tendon",
            "-o",
            &t.arg("x.h5"),
        ],
    )
    .usage_error(&["--label tendon", "muscle", "bone"]);
    assert!(!t.join("x.h5").exists());
}

#[test]
fn bad_scans_and_label_maps_exit_1_with_one_line_and_no_output() {
    let t = TestDir::new("scans-bad");
    let out = t.arg("o.h5");
    for (input, needles) in [
        ("bad_truncated", &["slice_1.dcm"][..]),
        ("bad_no_spacing", &["PixelSpacing"][..]),
        (
            "bad_mixed",
            &["holds 2 series", "series A", "series B", "--series"][..],
        ),
        ("bad_gaps", &["slice_2.dcm", "equal slice gaps"][..]),
        ("j2k.dcm", &["JPEG 2000"][..]),
        ("bad_zero_pixdim.nii", &["pixdim[2] = 0"][..]),
    ] {
        run("vx-segment", &[&scan(input), "-o", &out, "--seed", "1,1,1"]).one_line_error(needles);
        assert!(!t.join("o.h5").exists(), "{input}: partial output");
    }
    run(
        "vx-labels",
        &[&scan("aseg.nii.gz"), "--label", "99", "-o", &out],
    )
    .one_line_error(&["aseg.nii.gz", "label 99 is absent", "0, 2, 3, 4, 17"]);
    run(
        "vx-labels",
        &[
            &scan("aseg.nii.gz"),
            "--intensity",
            &scan("aseg_t1_other.nii.gz"),
            "-o",
            &out,
        ],
    )
    .one_line_error(&[
        "aseg_t1_other.nii.gz",
        "24x20x15",
        "aseg.nii.gz",
        "24x20x16",
    ]);
    let frac = ndarray::Array3::from_shape_fn((3, 3, 3), |(z, _, _)| z as f32 * 0.5);
    std::fs::write(
        t.join("frac.nii"),
        voxsim::io::volume::nifti_bytes(&frac, [1e-3; 3]),
    )
    .unwrap();
    run("vx-labels", &[&t.arg("frac.nii"), "-o", &out]).one_line_error(&[
        "frac.nii",
        "holds 0.5",
        "whole numbers",
    ]);
    assert!(!t.join("o.h5").exists());
    assert!(leftovers(t.join(".").as_path()).is_empty());
}

#[test]
fn a_series_is_picked_by_uid_and_spacing_overrides_warn() {
    let t = TestDir::new("scans-series");
    let err = run(
        "vx-segment",
        &[&scan("bad_mixed"), "-o", &t.arg("o.h5"), "--seed", "1,1,1"],
    )
    .stderr();
    let uid = err
        .split("SeriesInstanceUID: ")
        .nth(1)
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .to_string();
    run(
        "vx-segment",
        &[
            &scan("bad_mixed"),
            "--series",
            &uid,
            "-o",
            &t.arg("o.h5"),
            "--method",
            "threshold",
            "--low=-1e6",
            "--high=1e6",
            "--open",
            "0",
            "--close",
            "0",
            "-q",
        ],
    )
    .ok();
    let r = run(
        "vx-segment",
        &[
            &scan("vol.nii"),
            "--spacing",
            "1e-3,1e-3,1e-3",
            "-o",
            &t.arg("s.h5"),
            "--seed",
            "10,8,6",
            "--classes",
            "2",
        ],
    )
    .ok();
    assert!(
        r.stderr().contains("overrides the file's voxel size"),
        "{}",
        r.stderr()
    );
    let f = read_h5(&t.join("s.h5"));
    let sp: Vec<f64> = f.attr("spacing").unwrap().read_raw().unwrap();
    assert_eq!(sp, [1e-3; 3]);
    // The orientation is kept at the new voxel size.
    let a: Vec<f64> = f.attr("affine").unwrap().read_raw().unwrap();
    let col0 = (a[0] * a[0] + a[4] * a[4] + a[8] * a[8]).sqrt();
    assert!((col0 - 1e-3).abs() < 1e-12 && a[4].abs() > 1e-4, "{a:?}");
}

/// Pixel count and mean colour of the object in a rendered frame.
fn object_pixels(png: &std::path::Path) -> (usize, [f64; 3]) {
    let img = image::open(png).unwrap().to_rgb8();
    let bg = *img.get_pixel(0, 0);
    let mut n = 0;
    let mut sum = [0.0; 3];
    for p in img.pixels() {
        let d: i32 = (0..3).map(|c| (p[c] as i32 - bg[c] as i32).abs()).sum();
        if d > 10 {
            n += 1;
            for c in 0..3 {
                sum[c] += p[c] as f64;
            }
        }
    }
    (n, sum.map(|s| s / n as f64))
}

#[test]
fn renders_follow_the_world_frame_and_survive_a_mirror() {
    let t = TestDir::new("scans-render");
    // vol_qform's world frame is its grid with z reversed (qfac = -1): a
    // mirror. The generator's ellipsoid is symmetric about its mid-slice,
    // so in world coordinates it must look as the sform copy does in its
    // (unmirrored) grid frame; inside-out faces would shade it dark.
    for (input, name) in [(scan("vol.nii.gz"), "n"), (scan("vol_qform.nii.gz"), "q")] {
        let (l, h) = (t.arg(&format!("{name}.h5")), t.arg(&format!("{name}h.h5")));
        segment_ellipsoid(&input, &l);
        pyramid_level1(&l, &h, "bottom:z:1mm");
        for (frame, extra) in [("world", None), ("grid", Some("--grid-frame"))] {
            let dir = t.arg(&format!("{name}_{frame}"));
            let mut a = vec![h.as_str(), "--mode", "surface", "-o", dir.as_str(), "-q"];
            a.extend(extra);
            run("vx-render", &a).ok();
        }
    }
    let px = |d: &str| object_pixels(&t.join(&format!("{d}/frame_00001.png")));
    let (n_grid, q_world, q_grid) = (px("n_grid"), px("q_world"), px("q_grid"));
    let close = |a: (usize, [f64; 3]), b: (usize, [f64; 3])| {
        (a.0 as f64 - b.0 as f64).abs() < 0.01 * b.0 as f64
            && (0..3).all(|c| (a.1[c] - b.1[c]).abs() < 2.0)
    };
    assert!(
        close(q_world, n_grid),
        "mirrored world {q_world:?} vs {n_grid:?}"
    );
    // The supports (world-inferior end) are drawn at the bottom of the
    // world view and, the grid being upside down, at the top of q's grid
    // view.
    let w = support_row(&t.join("q_world/frame_00001.png"));
    let g = support_row(&t.join("q_grid/frame_00001.png"));
    assert!(
        w > 0.6 && g < 0.4,
        "supports at {w:.2} (world) and {g:.2} (grid) of the height; {q_grid:?}"
    );
}

/// Mean row, as a fraction of the height, of the blue support markers.
fn support_row(png: &std::path::Path) -> f64 {
    let img = image::open(png).unwrap().to_rgb8();
    let (mut n, mut sum) = (0.0, 0.0);
    for (_, y, p) in img.enumerate_pixels() {
        let [r, g, b] = p.0.map(|v| v as i32);
        if b > r + 80 && b > g + 40 {
            n += 1.0;
            sum += y as f64;
        }
    }
    assert!(n > 0.0, "{}: no support markers", png.display());
    sum / n / img.height() as f64
}

#[test]
fn a_region_box_is_a_world_box() {
    let t = TestDir::new("scans-region");
    // The LPS NRRD and the same data relabelled RAS: world x runs the other
    // way along the grid in the two.
    write_ras_copy(&t);
    let mut regions = Vec::new();
    for (input, name) in [(scan("vol.nhdr"), "lps"), (t.arg("ras.nhdr"), "ras")] {
        let (l, h, s, m) = (
            t.arg(&format!("{name}.h5")),
            t.arg(&format!("{name}_h.h5")),
            t.arg(&format!("{name}_s.h5")),
            t.arg(&format!("{name}_m.h5")),
        );
        segment_ellipsoid(&input, &l);
        pyramid_level1(&l, &h, "bottom:z:1mm");
        run("vx-assemble", &[&h, "--level", "1", "-o", &s, "-q"]).ok();
        // The world x of the ellipsoid's centre, voxel (9.5, 7.5, 5.5).
        let a: Vec<f64> = read_h5(&t.join(&format!("{name}.h5")))
            .attr("affine")
            .unwrap()
            .read_raw()
            .unwrap();
        let cx = a[0] * 9.5 + a[1] * 7.5 + a[2] * 5.5 + a[3];
        let bx = format!("{cx},-1,-1,1,1,1");
        run(
            "vx-modes",
            &[&s, "--modes", "2", "--region", &bx, "-o", &m, "-q"],
        )
        .ok();
        let nodes: Vec<u32> = read_h5(&t.join(&format!("{name}_m.h5")))
            .dataset("region_nodes")
            .unwrap()
            .read_raw()
            .unwrap();
        let n: usize = read_h5(&t.join(&format!("{name}_s.h5")))
            .dataset("nodes")
            .unwrap()
            .shape()[0];
        regions.push((nodes, n));
    }
    let (a, n) = &regions[0];
    let (b, _) = &regions[1];
    let both = a.iter().filter(|x| b.binary_search(x).is_ok()).count();
    // Each box holds about half the body, and the two halves are opposite.
    assert!(
        a.len() > n / 4 && b.len() > n / 4,
        "{} and {} of {n} nodes",
        a.len(),
        b.len()
    );
    assert!(
        both < a.len() / 5,
        "{both} nodes in both halves ({} and {})",
        a.len(),
        b.len()
    );
}
