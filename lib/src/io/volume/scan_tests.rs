//! The readers against fixtures written by independent libraries
//! (pydicom, nibabel, pynrrd: fixtures/scans/make_scans.py), whose own
//! read-back values are in fixtures/scans/expected.json.

use std::path::PathBuf;

use super::*;

fn scans() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fixtures/scans")
}

fn expected() -> serde_json::Value {
    serde_json::from_str(&std::fs::read_to_string(scans().join("expected.json")).unwrap()).unwrap()
}

/// The fixtures' base volume, by the formula the generator documents.
fn base_volume() -> Array3<f32> {
    Array3::from_shape_fn((12, 16, 20), |(k, j, i)| {
        let (x, y, z) = (
            (i as f64 - 9.5) / 7.0,
            (j as f64 - 7.5) / 5.5,
            (k as f64 - 5.5) / 4.0,
        );
        let base = if x * x + y * y + z * z <= 1.0 {
            1000
        } else {
            0
        };
        (base + 2 * ((i + 2 * j + 3 * k) % 5)) as f32
    })
}

fn read(name: &str) -> Result<Volume> {
    read_volume(&scans().join(name), &ReadOptions::default()).map(|v| v.0)
}

#[test]
fn every_format_gives_the_writers_values_spacing_and_affine() {
    let want = base_volume();
    let exp = expected();
    let mut checked = 0;
    for g in exp["good"].as_array().unwrap() {
        let name = g["path"].as_str().unwrap();
        if name.starts_with("seg") || name.starts_with("aseg") {
            continue;
        }
        let v = read(name).unwrap_or_else(|e| panic!("{name}: {e:#}"));
        assert_eq!(v.data, want, "{name}: voxel values");
        let sp = v.spacing.unwrap();
        for a in 0..3 {
            let s = g["spacing_mm"][a].as_f64().unwrap() * 1e-3;
            assert!((sp[a] - s).abs() < 1e-9, "{name}: spacing {sp:?}");
        }
        let a = v.affine.unwrap_or_else(|| panic!("{name}: no affine"));
        for r in 0..4 {
            for c in 0..4 {
                let scale = if r < 3 { 1e-3 } else { 1.0 };
                let e = g["affine_ras_mm"][r][c].as_f64().unwrap() * scale;
                assert!((a[r][c] - e).abs() < 1e-9, "{name}: affine {a:?}");
            }
        }
        checked += 1;
    }
    // Two DICOM series, a multi-frame file, four NIfTI forms, two NRRDs.
    assert_eq!(checked, 10);
}

#[test]
fn qform_is_used_when_no_sform_is_set() {
    let v = read("vol_qform.nii.gz").unwrap();
    let a = v.affine.unwrap();
    // Axis-aligned, the third axis flipped by qfac = -1.
    assert!((a[0][0] - 0.8e-3).abs() < 1e-9 && (a[1][1] - 0.9e-3).abs() < 1e-9);
    assert!((a[2][2] + 1.5e-3).abs() < 1e-9);
    assert!((a[0][3] - 5e-3).abs() < 1e-12 && (a[2][3] - 7e-3).abs() < 1e-12);
}

#[test]
fn slicer_segment_names_become_label_names() {
    let v = read("seg.seg.nrrd").unwrap();
    assert_eq!(
        v.label_names,
        vec![(1, "muscle".to_string()), (2, "bone".to_string())]
    );
    let ones = v.data.iter().filter(|&&x| x == 1.0).count();
    let twos = v.data.iter().filter(|&&x| x == 2.0).count();
    assert_eq!((ones, twos), (316, 316));
}

#[test]
fn formats_are_told_apart() {
    assert_eq!(Format::of(&scans().join("ct_series")), Format::Dicom);
    assert_eq!(
        Format::of(&scans().join("mr_multiframe.dcm")),
        Format::Dicom
    );
    assert_eq!(Format::of(&scans().join("vol_pair.hdr")), Format::Nifti);
    assert_eq!(Format::of(&scans().join("vol_pair.img")), Format::Nifti);
    assert_eq!(Format::of(&scans().join("vol.nhdr")), Format::Nrrd);
    assert_eq!(Format::of(&scans().join("s*.png")), Format::Slices);
    // Given the image of a pair, the header is found.
    assert_eq!(read("vol_pair.img").unwrap().data, base_volume());
}

#[test]
fn bad_scans_get_one_line_naming_the_file_and_the_problem() {
    let cases: [(&str, &[&str]); 6] = [
        ("bad_truncated", &["slice_1.dcm"]),
        ("bad_no_spacing", &["PixelSpacing", "in-plane voxel size"]),
        ("bad_mixed", &["holds 2 series", "series A", "series B"]),
        (
            "bad_gaps",
            &["slice_2.dcm and", "2.0000 mm apart", "others 1.0000 mm"],
        ),
        // A JPEG 2000 stream that is not one (the fixture's dummy fragment).
        (
            "j2k.dcm",
            &["cannot decode", "JPEG 2000", "1.2.840.10008.1.2.4.90"],
        ),
        (
            "bad_zero_pixdim.nii",
            &["pixdim[2] = 0", "positive voxel size"],
        ),
    ];
    for (name, parts) in cases {
        let e = format!("{:#}", read(name).unwrap_err());
        assert!(!e.contains('\n'), "{name}: {e}");
        assert!(e.contains(name), "{name}: {e}");
        for p in parts {
            assert!(e.contains(p), "{name}: {e:?} lacks {p:?}");
        }
    }
}

#[test]
fn a_syntax_without_a_decoder_is_named() {
    // j2k.dcm relabelled JPEG-LS Lossless (a UID of the same length), which
    // this build does not decode.
    let bytes = std::fs::read(scans().join("j2k.dcm")).unwrap();
    let (from, to) = (b"1.2.840.10008.1.2.4.90", b"1.2.840.10008.1.2.4.80");
    let at = bytes.windows(from.len()).position(|w| w == from).unwrap();
    let mut b = bytes.clone();
    b[at..at + to.len()].copy_from_slice(to);
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("jls.dcm");
    std::fs::write(&p, b).unwrap();
    let e = read_volume(&p, &ReadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("jls.dcm") && e.contains("JPEG-LS") && e.contains("1.2.840.10008.1.2.4.80"),
        "{e}"
    );
    assert!(e.contains("cannot be decoded by this build"), "{e}");
}

#[test]
fn files_without_pixel_data_beside_a_series_are_skipped() {
    // A scanner export holds a DICOMDIR or a report beside the images:
    // one of the series' files without its pixel data stands for those.
    let dir = tempfile::tempdir().unwrap();
    for e in std::fs::read_dir(scans().join("ct_series")).unwrap() {
        let p = e.unwrap().path();
        std::fs::copy(&p, dir.path().join(p.file_name().unwrap())).unwrap();
    }
    let mut report = dicom_object::open_file(scans().join("ct_series/img_00.dcm")).unwrap();
    assert!(report.remove_element(dicom_dictionary_std::tags::PIXEL_DATA));
    report.write_to_file(dir.path().join("report.dcm")).unwrap();
    let (v, files) = read_volume(dir.path(), &ReadOptions::default()).unwrap();
    assert_eq!(v.data, base_volume());
    assert_eq!(files.len(), 12, "the report is not an input of the volume");
    // Alone, it is no image.
    let e = read_volume(&dir.path().join("report.dcm"), &ReadOptions::default())
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("report.dcm") && e.contains("holds pixel data"),
        "{e}"
    );
}

#[test]
fn a_series_is_chosen_by_uid() {
    let dir = scans().join("bad_mixed");
    let e = read("bad_mixed").unwrap_err().to_string();
    // The message lists the UIDs; pick the first one named.
    let uid = e
        .split(": ")
        .last()
        .unwrap()
        .split(' ')
        .next()
        .unwrap()
        .to_string();
    let opts = ReadOptions {
        series: Some(uid.clone()),
    };
    let (v, _) = read_volume(&dir, &opts).unwrap();
    assert_eq!(v.data.dim().0, 2, "{uid}");
    let bad = ReadOptions {
        series: Some("9.9.9".into()),
    };
    let e = read_volume(&dir, &bad).unwrap_err().to_string();
    assert!(e.contains("no series 9.9.9") && e.contains(&uid), "{e}");
}
