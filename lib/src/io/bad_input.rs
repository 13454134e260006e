//! Every schema reader against the same bad files: not HDF5, truncated,
//! wrong schema, newer major version, a dataset of wrong shape or dtype.
//! Each must fail with one line naming the file (and the dataset).

#![cfg(test)]

use std::path::{Path, PathBuf};

use super::*;

/// Build the bad variants of a good file `good` (of schema `schema`), whose
/// dataset `victim` (a float dataset) gets the wrong shape and dtype.
pub(crate) fn check_reader<T>(
    good: &Path,
    schema: Schema,
    victim: &str,
    read: impl Fn(&Path) -> anyhow::Result<T>,
) {
    let dir = good.parent().unwrap();
    assert!(read(good).is_ok(), "good file must read");
    let expect_err = |p: &Path, needles: &[&str]| {
        let msg = match read(p) {
            Ok(_) => panic!("{} should be refused", p.display()),
            Err(e) => format!("{e:#}"),
        };
        assert!(!msg.contains('\n'), "one line expected: {msg}");
        assert!(
            msg.contains(&p.display().to_string()),
            "file not named: {msg}"
        );
        for n in needles {
            assert!(msg.contains(n), "{n:?} not in: {msg}");
        }
    };

    let junk = dir.join("junk.h5");
    std::fs::write(&junk, b"this is not HDF5").unwrap();
    expect_err(&junk, &["not an HDF5 file"]);

    let truncated = dir.join("truncated.h5");
    let bytes = std::fs::read(good).unwrap();
    std::fs::write(&truncated, &bytes[..bytes.len() / 3]).unwrap();
    expect_err(&truncated, &[]);

    let other = if schema.name == LABELS.name {
        HIERARCHY
    } else {
        LABELS
    };
    let wrong = copy_with(good, "wrong-schema.h5", |f| {
        f.attr("schema")
            .unwrap()
            .write_scalar(&other.name.parse::<hdf5::types::VarLenUnicode>().unwrap())
            .unwrap();
    });
    expect_err(&wrong, &["schema", schema.name, other.name]);

    let newer = copy_with(good, "newer.h5", |f| {
        f.attr("schema_version")
            .unwrap()
            .write(&[schema.major + 1, 0])
            .unwrap();
    });
    expect_err(&newer, &["version", &format!("{}", schema.major + 1)]);

    let shape = copy_with(good, "bad-shape.h5", |f| {
        f.unlink(victim).unwrap();
        let (g, name) = parent_of(f, victim);
        g.new_dataset::<f64>().shape((2, 7)).create(name).unwrap();
    });
    expect_err(&shape, &[victim.trim_start_matches('/')]);

    let dtype = copy_with(good, "bad-dtype.h5", |f| {
        let ds = f.dataset(victim).unwrap();
        let shape = ds.shape();
        drop(ds);
        f.unlink(victim).unwrap();
        let (g, name) = parent_of(f, victim);
        g.new_dataset_builder()
            .empty::<hdf5::types::VarLenUnicode>()
            .shape(shape)
            .create(name)
            .unwrap();
    });
    expect_err(&dtype, &[victim.trim_start_matches('/')]);
}

fn copy_with(good: &Path, name: &str, edit: impl FnOnce(&hdf5::File)) -> PathBuf {
    let p = good.parent().unwrap().join(name);
    std::fs::copy(good, &p).unwrap();
    let f = hdf5::File::open_rw(&p).unwrap();
    edit(&f);
    f.close().unwrap();
    p
}

#[test]
fn trajectory_reader_refuses_bad_files() {
    use crate::model::*;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("t.h5");
    let header = TrajectoryHeader {
        level: 1,
        method: "static".into(),
        scheme: String::new(),
        n_nodes: 2,
        n_elements: 1,
        stress_field: StressField::VonMises,
        precision: Precision::F64,
        with_velocity: false,
    };
    let frame = Frame {
        time: 0.0,
        displacement: vec![[0.0; 3]; 2],
        velocity: None,
        stress: vec![1.0],
        energy: Energy::default(),
    };
    trajectory::write(
        &p,
        &Trajectory {
            header,
            frames: vec![frame],
        },
        None,
        &Provenance::default(),
    )
    .unwrap();
    check_reader(&p, TRAJECTORY, "displacement", trajectory::read);
}

/// The group holding dataset `path` of `f`, and the dataset's own name.
fn parent_of<'a>(f: &hdf5::File, path: &'a str) -> (hdf5::Group, &'a str) {
    let (parent, name) = path.rsplit_once('/').unwrap_or(("", path));
    let g = if parent.is_empty() {
        f.as_group().unwrap()
    } else {
        f.group(parent).unwrap()
    };
    (g, name)
}
