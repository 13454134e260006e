//! Schema `voxsim/labels` io: see docs/formats.md.
//!
//! Datasets: `/intensity` f32 `[z][y][x]`, `/labels` u8 `[z][y][x]`,
//! `/mask` u8 `[z][y][x]` (0/1), optional `/membership` f32
//! `[class][z][y][x]`. Root attributes: `spacing`, `origin` (metres, x,y,z),
//! `thresholds` (intensity units, ascending), `method`.

use std::path::Path;

use anyhow::{bail, Result};
use ndarray::{Array3, Array4};

use super::{
    open, to_shape, write_array_parallel, write_f64s_attr, write_str_attr, Dim, H5Writer,
    Provenance, LABELS,
};
use crate::model::Labels;

/// Check the invariants every `Labels` must satisfy before it is written or
/// after it is read; `what` names the source in the message.
pub fn validate(labels: &Labels, what: &str) -> Result<()> {
    let dim = labels.mask.dim();
    if dim.0 == 0 || dim.1 == 0 || dim.2 == 0 {
        bail!("{what}: dataset /mask: empty volume (shape {dim:?})");
    }
    if labels.intensity.dim() != dim {
        bail!(
            "{what}: dataset /intensity: shape {:?} does not match /mask shape {:?}",
            labels.intensity.dim(),
            dim
        );
    }
    if labels.labels.dim() != dim {
        bail!(
            "{what}: dataset /labels: shape {:?} does not match /mask shape {:?}",
            labels.labels.dim(),
            dim
        );
    }
    if let Some(m) = &labels.membership {
        let (c, z, y, x) = m.dim();
        if (z, y, x) != dim || c == 0 {
            bail!(
                "{what}: dataset /membership: expected shape (classes, {}, {}, {}), found {:?}",
                dim.0,
                dim.1,
                dim.2,
                m.dim()
            );
        }
        let max_label = labels.labels.iter().copied().max().unwrap_or(0) as usize;
        if max_label >= c {
            bail!("{what}: dataset /labels: class {max_label} found but /membership has only {c} classes");
        }
    }
    if let Some(b) = &labels.bias_field {
        if b.dim() != dim {
            bail!(
                "{what}: dataset /bias_field: shape {:?} does not match /mask shape {:?}",
                b.dim(),
                dim
            );
        }
        if let Some(v) = b.iter().find(|v| !(v.is_finite() && **v > 0.0)) {
            bail!("{what}: dataset /bias_field: values must be positive and finite, found {v}");
        }
    }
    if let Some(v) = labels.mask.iter().find(|&&v| v > 1) {
        bail!("{what}: dataset /mask: values must be 0 or 1, found {v}");
    }
    if labels.spacing.iter().any(|s| !s.is_finite() || *s <= 0.0) {
        bail!(
            "{what}: attribute spacing: expected 3 positive finite metres, found {:?}",
            labels.spacing
        );
    }
    if labels.origin.iter().any(|s| !s.is_finite()) {
        bail!(
            "{what}: attribute origin: expected 3 finite metres, found {:?}",
            labels.origin
        );
    }
    if labels.thresholds.iter().any(|t| !t.is_finite())
        || labels.thresholds.windows(2).any(|w| w[0] > w[1])
    {
        bail!(
            "{what}: attribute thresholds: expected ascending finite values, found {:?}",
            labels.thresholds
        );
    }
    Ok(())
}

/// Write a labels file atomically.
pub fn write(path: &Path, labels: &Labels, prov: &Provenance) -> Result<()> {
    validate(labels, &path.display().to_string())?;
    let w = H5Writer::create(path, LABELS, prov)?;
    let root = w.file.as_group()?;
    // Scan-sized arrays: chunks compressed in parallel.
    write_array_parallel(&root, "intensity", labels.intensity.view(), Some("1"))?;
    write_array_parallel(&root, "labels", labels.labels.view(), Some("1"))?;
    write_array_parallel(&root, "mask", labels.mask.view(), Some("1"))?;
    if let Some(m) = &labels.membership {
        write_array_parallel(&root, "membership", m.view(), Some("1"))?;
    }
    if let Some(b) = &labels.bias_field {
        write_array_parallel(&root, "bias_field", b.view(), Some("1"))?;
    }
    write_f64s_attr(&w.file, "spacing", &labels.spacing)?;
    write_f64s_attr(&w.file, "origin", &labels.origin)?;
    write_f64s_attr(&w.file, "thresholds", &labels.thresholds)?;
    write_str_attr(&w.file, "method", &labels.method)?;
    write_str_attr(&w.file, "spacing_units", "m")?;
    write_str_attr(&w.file, "origin_units", "m")?;
    super::write_affine_attr(&w.file, &labels.affine)?;
    if !labels.label_names.is_empty() {
        let values: Vec<u64> = labels.label_names.iter().map(|l| l.0 as u64).collect();
        let names: Vec<String> = labels.label_names.iter().map(|l| l.1.clone()).collect();
        super::write_u64s_attr(&w.file, "label_values", &values)?;
        super::write_str_list_attr(&w.file, "label_names", &names)?;
    }
    w.finish()
}

/// Read and validate a labels file.
pub fn read(path: &Path) -> Result<Labels> {
    let r = open(path, LABELS)?;
    // The three volumes must agree; name the one that does not (the other
    // two agreeing), not whichever happens to be read second.
    let shapes: Vec<Vec<usize>> = ["mask", "intensity", "labels"]
        .iter()
        .map(|n| r.dataset(n).map(|d| d.shape()))
        .collect::<Result<_>>()?;
    if shapes[0] != shapes[1] || shapes[0] != shapes[2] {
        let (odd, found, other) = if shapes[1] == shapes[2] {
            ("mask", &shapes[0], &shapes[1])
        } else if shapes[0] == shapes[2] {
            ("intensity", &shapes[1], &shapes[0])
        } else {
            ("labels", &shapes[2], &shapes[0])
        };
        return Err(r.err(format!(
            "dataset {odd}: expected shape {other:?} (that of the other volumes), found {found:?}"
        )));
    }
    let any3 = [Dim::Any, Dim::Any, Dim::Any];
    let mask = r.array::<u8>("mask", &any3)?;
    let shape = [mask.shape()[0], mask.shape()[1], mask.shape()[2]];
    let same = [Dim::Is(shape[0]), Dim::Is(shape[1]), Dim::Is(shape[2])];
    let mask: Array3<u8> = to_shape(mask, shape)?;
    let intensity: Array3<f32> = to_shape(r.array::<f32>("intensity", &same)?, shape)?;
    let labels: Array3<u8> = to_shape(r.array::<u8>("labels", &same)?, shape)?;
    let membership: Option<Array4<f32>> = if r.has("membership") {
        let m = r.array::<f32>("membership", &[Dim::Any, same[0], same[1], same[2]])?;
        let c = m.shape()[0];
        Some(to_shape(m, [c, shape[0], shape[1], shape[2]])?)
    } else {
        None
    };
    let bias_field: Option<Array3<f32>> = if r.has("bias_field") {
        Some(to_shape(r.array::<f32>("bias_field", &same)?, shape)?)
    } else {
        None
    };
    let vec3 = |name: &str| -> Result<[f64; 3]> {
        let v = r.attr_f64s("/", name, Some(3))?;
        Ok([v[0], v[1], v[2]])
    };
    let spacing = vec3("spacing")?;
    let origin = vec3("origin")?;
    let thresholds = if r.has_attr("/", "thresholds") {
        r.attr_f64s("/", "thresholds", None)?
    } else {
        Vec::new()
    };
    let method = if r.has_attr("/", "method") {
        r.attr_str("/", "method")?
    } else {
        String::new()
    };
    let label_names = if r.has_attr("/", "label_names") {
        let values = r.attr_u64s("/", "label_values", None)?;
        let names = r.attr_strs("/", "label_names")?;
        if values.len() != names.len() || values.iter().any(|&v| v > 255) {
            return Err(r.err(format!(
                "attributes label_values and label_names: expected one value 0..255 per name, \
                 found {} values and {} names",
                values.len(),
                names.len()
            )));
        }
        values.into_iter().map(|v| v as u8).zip(names).collect()
    } else {
        Vec::new()
    };
    let out = Labels {
        intensity,
        labels,
        mask,
        membership,
        bias_field,
        spacing,
        origin,
        affine: r.affine_attr("/", spacing, origin)?,
        label_names,
        thresholds,
        method,
    };
    validate(&out, &path.display().to_string())?;
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::io::write_array;

    fn sample(with_membership: bool) -> Labels {
        let (nz, ny, nx) = (3, 4, 5);
        let intensity =
            Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| (x + 10 * y + 100 * z) as f32);
        let labels = Array3::from_shape_fn((nz, ny, nx), |(_, _, x)| (x % 3) as u8);
        let mask = labels.mapv(|l| u8::from(l == 2));
        let membership = with_membership.then(|| {
            Array4::from_shape_fn((3, nz, ny, nx), |(c, z, y, x)| {
                if (x % 3) == c {
                    0.9
                } else {
                    0.05 + 0.01 * (z + y) as f32
                }
            })
        });
        let bias_field = with_membership
            .then(|| Array3::from_shape_fn((nz, ny, nx), |(z, _, x)| 0.9 + 0.05 * (x + z) as f32));
        Labels {
            intensity,
            labels,
            mask,
            membership,
            bias_field,
            spacing: [0.33e-3, 0.33e-3, 1e-3],
            origin: [0.0, -1e-3, 2e-3],
            affine: crate::geom::affine::grid([0.33e-3, 0.33e-3, 1e-3], [0.0, -1e-3, 2e-3]),
            label_names: Vec::new(),
            thresholds: vec![10.0, 20.5],
            method: "fcm".into(),
        }
    }

    #[test]
    fn round_trip_with_and_without_membership() {
        let dir = tempfile::tempdir().unwrap();
        for m in [true, false] {
            let p = dir.path().join(format!("l{m}.h5"));
            let l = sample(m);
            write(&p, &l, &Provenance::default()).unwrap();
            let back = read(&p).unwrap();
            assert_eq!(back, l);
        }
    }

    #[test]
    fn rejects_inconsistent_data() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.h5");
        let mut l = sample(true);
        l.labels = Array3::zeros((3, 4, 6));
        let e = write(&p, &l, &Provenance::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("/labels") && e.contains("does not match"), "{e}");
        assert!(!p.exists());

        let mut l = sample(false);
        l.mask[[0, 0, 0]] = 7;
        let e = write(&p, &l, &Provenance::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("/mask"), "{e}");

        let mut l = sample(false);
        l.spacing[1] = 0.0;
        assert!(write(&p, &l, &Provenance::default())
            .unwrap_err()
            .to_string()
            .contains("spacing"));

        let mut l = sample(true);
        l.bias_field.as_mut().unwrap()[[1, 2, 3]] = 0.0;
        let e = write(&p, &l, &Provenance::default())
            .unwrap_err()
            .to_string();
        assert!(e.contains("/bias_field") && e.contains("positive"), "{e}");
        assert!(!p.exists());

        let mut l = sample(true);
        l.labels[[0, 0, 0]] = 5;
        assert!(write(&p, &l, &Provenance::default())
            .unwrap_err()
            .to_string()
            .contains("classes"));
    }

    #[test]
    fn reader_checks_shapes_in_file() {
        // Write a file by hand whose /intensity disagrees with /mask.
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("hand.h5");
        let w = H5Writer::create(&p, LABELS, &Provenance::default()).unwrap();
        let root = w.file.as_group().unwrap();
        write_array(&root, "mask", Array3::<u8>::zeros((2, 2, 2)).view(), None).unwrap();
        write_array(&root, "labels", Array3::<u8>::zeros((2, 2, 2)).view(), None).unwrap();
        write_array(
            &root,
            "intensity",
            Array3::<f32>::zeros((2, 3, 2)).view(),
            None,
        )
        .unwrap();
        write_f64s_attr(&w.file, "spacing", &[1e-3; 3]).unwrap();
        write_f64s_attr(&w.file, "origin", &[0.0; 3]).unwrap();
        w.finish().unwrap();
        let e = read(&p).unwrap_err().to_string();
        assert!(
            e.contains("hand.h5") && e.contains("intensity") && e.contains("expected shape"),
            "{e}"
        );
    }
}
