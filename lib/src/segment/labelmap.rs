//! An existing segmentation (a label map from 3D Slicer, ITK-SNAP or
//! FreeSurfer) as a voxel object: the chosen labels form the object,
//! restricted to one 26-connected component and its interior holes filled,
//! as vx-segment's object is; each voxel keeps its label, so several labels
//! become several materials.

use anyhow::{bail, Result};
use ndarray::Array3;

use super::{components, morphology};

/// What to take from a label map.
#[derive(Debug, Clone, Default)]
pub struct Settings {
    /// The label values of the object; empty takes every nonzero label.
    pub labels: Vec<u32>,
    /// Keep the component holding this voxel (z, y, x); else the largest.
    pub seed: Option<[usize; 3]>,
    /// Keep every component, not only one.
    pub all_components: bool,
    /// Fill interior holes (they take the label most of their neighbours
    /// hold).
    pub fill_holes: bool,
}

/// The object taken from a label map.
#[derive(Debug, Clone)]
pub struct Object {
    /// Label per voxel inside the object, 0 outside.
    pub labels: Array3<u8>,
    /// 1 inside the object.
    pub mask: Array3<u8>,
    /// The label values used, ascending.
    pub chosen: Vec<u8>,
    /// Voxels of the chosen labels dropped with the other components.
    pub dropped: usize,
    /// Hole voxels filled.
    pub filled: usize,
}

/// The labels a map holds, ascending, with their voxel counts; an error
/// names the first voxel (x, y, z) that holds no label value.
pub fn census(values: &Array3<f32>) -> Result<Vec<(u32, usize)>> {
    let mut counts = std::collections::BTreeMap::new();
    for ((z, y, x), &v) in values.indexed_iter() {
        if !(v >= 0.0 && v.fract() == 0.0 && v < 4_294_967_296.0) {
            bail!("voxel ({x}, {y}, {z}) holds {v}: a label map holds whole numbers >= 0");
        }
        *counts.entry(v as u32).or_insert(0usize) += 1;
    }
    Ok(counts.into_iter().collect())
}

/// Take the object of `settings` from the label map `values`.
pub fn object(values: &Array3<f32>, settings: &Settings) -> Result<Object> {
    let present = census(values)?;
    let chosen: Vec<u32> = if settings.labels.is_empty() {
        present.iter().map(|p| p.0).filter(|&l| l != 0).collect()
    } else {
        let mut c = settings.labels.clone();
        c.sort_unstable();
        c.dedup();
        for l in &c {
            if !present.iter().any(|p| p.0 == *l) {
                let have: Vec<String> = present.iter().map(|p| p.0.to_string()).collect();
                bail!("label {l} is absent (the map holds {})", have.join(", "));
            }
        }
        c
    };
    if chosen.is_empty() {
        bail!("the map holds no nonzero label");
    }
    if let Some(l) = chosen.iter().find(|&&l| l == 0 || l > 255) {
        bail!("label {l}: object labels must be 1..255 (they become material classes)");
    }
    let is_chosen = |v: f32| chosen.binary_search(&(v as u32)).is_ok();
    let mask0 = values.mapv(|v| u8::from(v != 0.0 && is_chosen(v)));
    let all = mask0.iter().filter(|&&m| m != 0).count();
    let mut mask = if settings.all_components {
        mask0
    } else {
        let seed = settings.seed;
        if let Some(p) = seed {
            if mask0.get(p).copied().unwrap_or(0) == 0 {
                bail!(
                    "seed voxel ({}, {}, {}) is not in the chosen labels",
                    p[2],
                    p[1],
                    p[0]
                );
            }
        }
        components::keep_component(&mask0, seed).unwrap_or(mask0)
    };
    let kept = mask.iter().filter(|&&m| m != 0).count();
    let mut labels =
        Array3::from_shape_fn(
            values.dim(),
            |p| {
                if mask[p] != 0 {
                    values[p] as u8
                } else {
                    0
                }
            },
        );
    let mut filled = 0;
    if settings.fill_holes {
        let full = morphology::fill_holes(&mask);
        filled = full
            .iter()
            .zip(mask.iter())
            .filter(|(f, m)| **f > **m)
            .count();
        if filled > 0 {
            give_holes_labels(&mut labels, &full);
        }
        mask = full;
    }
    Ok(Object {
        labels,
        mask,
        chosen: chosen.iter().map(|&l| l as u8).collect(),
        dropped: all - kept,
        filled,
    })
}

/// Hole voxels (in `full` but unlabelled) take, layer by layer from the
/// hole's rim inwards, the label most of their labelled 6-neighbours hold
/// (ties to the smaller label): deterministic, and a ventricle inside the
/// white matter becomes white matter.
fn give_holes_labels(labels: &mut Array3<u8>, full: &Array3<u8>) {
    let (nz, ny, nx) = labels.dim();
    loop {
        let mut next: Vec<((usize, usize, usize), u8)> = Vec::new();
        for ((z, y, x), &f) in full.indexed_iter() {
            if f == 0 || labels[(z, y, x)] != 0 {
                continue;
            }
            let mut votes = [0u8; 256];
            let mut any = false;
            let mut vote = |p: (usize, usize, usize)| {
                let l = labels[p];
                if l != 0 {
                    votes[l as usize] += 1;
                    any = true;
                }
            };
            if z > 0 {
                vote((z - 1, y, x));
            }
            if z + 1 < nz {
                vote((z + 1, y, x));
            }
            if y > 0 {
                vote((z, y - 1, x));
            }
            if y + 1 < ny {
                vote((z, y + 1, x));
            }
            if x > 0 {
                vote((z, y, x - 1));
            }
            if x + 1 < nx {
                vote((z, y, x + 1));
            }
            if any {
                let mut best = 0usize;
                for l in 1..256 {
                    if votes[l] > votes[best] {
                        best = l;
                    }
                }
                next.push(((z, y, x), best as u8));
            }
        }
        if next.is_empty() {
            return;
        }
        for (p, l) in next {
            labels[p] = l;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two labelled halves of a box with a hole of label 9 inside, and a
    /// separate speck of label 1.
    fn map() -> Array3<f32> {
        let mut m = Array3::<f32>::zeros((8, 8, 12));
        for z in 1..7 {
            for y in 1..7 {
                for x in 1..10 {
                    m[(z, y, x)] = if x < 5 { 1.0 } else { 2.0 };
                }
            }
        }
        m[(3, 3, 3)] = 9.0;
        m[(4, 3, 3)] = 9.0;
        m[(0, 0, 11)] = 1.0;
        m
    }

    #[test]
    fn chosen_labels_one_component_holes_filled_with_their_surroundings() {
        let s = Settings {
            labels: vec![2, 1],
            fill_holes: true,
            ..Default::default()
        };
        let o = object(&map(), &s).unwrap();
        assert_eq!(o.chosen, vec![1, 2]);
        assert_eq!(o.dropped, 1, "the speck");
        assert_eq!(o.filled, 2, "the label-9 hole");
        assert_eq!(o.labels[(3, 3, 3)], 1, "the hole lies in label 1's half");
        assert_eq!(o.mask.iter().filter(|&&m| m != 0).count(), 6 * 6 * 9);
        let twos = o.labels.iter().filter(|&&l| l == 2).count();
        assert_eq!(twos, 6 * 6 * 5);
    }

    #[test]
    fn absent_or_fractional_labels_are_named() {
        let s = Settings {
            labels: vec![17],
            ..Default::default()
        };
        let e = object(&map(), &s).unwrap_err().to_string();
        assert!(
            e.contains("label 17 is absent") && e.contains("0, 1, 2, 9"),
            "{e}"
        );
        let mut m = map();
        m[(1, 2, 3)] = 0.5;
        let e = object(&m, &Settings::default()).unwrap_err().to_string();
        assert!(e.contains("voxel (3, 2, 1) holds 0.5"), "{e}");
    }

    #[test]
    fn all_components_keeps_the_speck() {
        let s = Settings {
            labels: vec![1],
            all_components: true,
            ..Default::default()
        };
        let o = object(&map(), &s).unwrap();
        assert_eq!(o.dropped, 0);
        assert_eq!(o.labels[(0, 0, 11)], 1);
    }
}
