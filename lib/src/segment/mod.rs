//! Segmentation of a scanned volume into classes and one target object
//! (paper section 5.1): a multi-scale (a trous wavelet) filtering of the
//! intensity histogram finds the thresholds automatically as the valleys
//! that persist across scales (for the automatic class count, also those of
//! the histogram of 3x3x3 local means, whose lower noise resolves a class
//! that is only a shoulder in the intensity histogram); fuzzy c-means
//! clustering, initialised from those thresholds, gives every voxel a
//! membership per class (with a spatial neighbourhood term against noise);
//! hard labels are the class of maximum membership. The object is picked by
//! seed voxel, class or intensity range, cleaned by opening/closing,
//! restricted to one 26-connected component and its holes filled.
//! Baselines: multi-Otsu thresholds, or a manual intensity window.

pub mod components;
pub mod fcm;
pub mod histogram;
pub mod morphology;
pub mod otsu;

use anyhow::{bail, Result};
use ndarray::{Array3, Array4};

use histogram::{Histogram, ValleySettings};

/// How voxels are classified.
#[derive(Debug, Clone, PartialEq)]
pub enum Method {
    /// Wavelet histogram thresholds + fuzzy c-means (the paper's method).
    Fcm,
    /// Multi-level Otsu thresholds (baseline).
    Otsu,
    /// Manual window [low, high]: classes 0 below, 1 inside, 2 above.
    Threshold { low: f64, high: f64 },
}

/// Which voxels form the target object before cleaning.
#[derive(Debug, Clone, PartialEq)]
pub enum Selection {
    /// The class of this voxel (x, y, z indices); its component is kept.
    Seed([usize; 3]),
    /// A class index; the largest component is kept.
    Class(usize),
    /// Every class whose centre lies in [lo, hi]; the largest component.
    Range(f64, f64),
}

#[derive(Debug, Clone, PartialEq)]
pub struct Settings {
    pub method: Method,
    /// Number of classes; None = from the histogram valleys.
    pub classes: Option<usize>,
    pub selection: Selection,
    pub bins: usize,
    pub valleys: ValleySettings,
    /// Spatial FCM iterations (0 = plain intensity FCM).
    pub spatial: usize,
    /// Opening and closing radii in voxels (cube 2r+1).
    pub open_radius: usize,
    pub close_radius: usize,
    pub fill_holes: bool,
    /// Keep per-class memberships in the output.
    pub membership: bool,
}

impl Default for Settings {
    fn default() -> Self {
        Settings {
            method: Method::Fcm,
            classes: None,
            selection: Selection::Class(1),
            bins: 256,
            valleys: ValleySettings::default(),
            spatial: 2,
            open_radius: 1,
            close_radius: 1,
            fill_holes: true,
            membership: true,
        }
    }
}

/// Result of a segmentation.
#[derive(Debug, Clone, PartialEq)]
pub struct Segmentation {
    pub labels: Array3<u8>,
    pub mask: Array3<u8>,
    pub membership: Option<Array4<f32>>,
    /// Ascending thresholds between classes (histogram valleys for FCM).
    pub thresholds: Vec<f64>,
    /// Class centres (mean intensities), ascending.
    pub centres: Vec<f64>,
}

/// Thresholds from the persistent histogram valleys, forced to `classes`
/// classes when given (then the deepest valleys are kept, or multi-Otsu
/// fills in when too few are found).
pub fn auto_thresholds(h: &Histogram, classes: Option<usize>, vs: &ValleySettings) -> Vec<f64> {
    let bins = histogram::persistent_valleys(h, vs);
    let mut t: Vec<f64> = bins.iter().map(|&b| h.upper_edge(b)).collect();
    if let Some(c) = classes {
        let want = c.saturating_sub(1);
        if t.len() > want {
            // Keep the valleys with the lowest smoothed count.
            let root: Vec<f64> = h.counts.iter().map(|c| c.sqrt()).collect();
            let smooth = histogram::a_trous(&root, vs.coarse.max(1));
            let last = &smooth[smooth.len() - 1];
            let mut idx: Vec<usize> = (0..bins.len()).collect();
            idx.sort_by(|&a, &b| last[bins[a]].total_cmp(&last[bins[b]]).then(a.cmp(&b)));
            idx.truncate(want);
            idx.sort_unstable();
            t = idx.iter().map(|&i| h.upper_edge(bins[i])).collect();
        } else if t.len() < want {
            t = otsu::multi_otsu(h, c);
        }
    }
    t
}

/// The 3x3x3 local means of `intensity` (border voxels weighted as the
/// neighbourhood sum of the FCM spatial term: the clamped neighbours).
pub fn local_means(intensity: &Array3<f32>) -> Array3<f32> {
    let (nz, ny, nx) = intensity.dim();
    let x = fcm::flat(intensity);
    let mut out = vec![0.0f32; x.len()];
    fcm::box3(&x, &mut out, [nz, ny, nx]);
    out.iter_mut().for_each(|v| *v /= 27.0);
    Array3::from_shape_vec((nz, ny, nx), out).unwrap_or_else(|_| intensity.clone())
}

/// Thresholds when the class count is automatic: the persistent valleys of
/// the intensity histogram `h`, unless more valleys persist in the
/// histogram of the 3x3x3 local means (averaging 27 voxels divides
/// independent noise by about 5 and keeps the class means, so a class that
/// noise has blurred into a shoulder of a larger peak gets its valley
/// back); then those valleys. Ties keep the intensity histogram's.
pub fn auto_count_thresholds(
    intensity: &Array3<f32>,
    h: &Histogram,
    vs: &ValleySettings,
) -> Vec<f64> {
    let t = auto_thresholds(h, None, vs);
    let means = local_means(intensity);
    let hm = Histogram::of(&fcm::flat(&means), h.counts.len());
    let tm = auto_thresholds(&hm, None, vs);
    if tm.len() > t.len() {
        tm
    } else {
        t
    }
}

fn labels_from_thresholds(intensity: &Array3<f32>, t: &[f64]) -> Array3<u8> {
    intensity.mapv(|v| t.iter().filter(|th| v as f64 >= **th).count() as u8)
}

/// Classify `intensity` and extract the target object.
pub fn segment(intensity: &Array3<f32>, s: &Settings) -> Result<Segmentation> {
    let (nz, ny, nx) = intensity.dim();
    if nz * ny * nx == 0 {
        bail!("the volume is empty");
    }
    if let Some(v) = intensity.iter().find(|v| !v.is_finite()) {
        bail!("the volume holds a non-finite intensity ({v})");
    }
    if let Some(c) = s.classes {
        if !(2..=32).contains(&c) {
            bail!("--classes: expected 2..32, found {c}");
        }
    }
    if let Selection::Seed([x, y, z]) = s.selection {
        if x >= nx || y >= ny || z >= nz {
            bail!("--seed {x},{y},{z}: outside the volume of {nx}x{ny}x{nz} voxels");
        }
    }
    let h = Histogram::of(&fcm::flat(intensity), s.bins);
    let (labels, membership, thresholds, centres) = match &s.method {
        Method::Fcm => {
            let t = match s.classes {
                Some(_) => auto_thresholds(&h, s.classes, &s.valleys),
                None => auto_count_thresholds(intensity, &h, &s.valleys),
            };
            if t.is_empty() {
                bail!("no histogram valley found: the volume has a single intensity class (give --classes N or use --method threshold)");
            }
            let init = fcm::initial_centres(&h, &t);
            let centres = fcm::fcm_histogram(&h, &init, 300, 1e-7);
            let (u, centres) = fcm::classify(intensity, &centres, s.spatial);
            let labels = fcm::hard_labels(&u);
            (labels, s.membership.then_some(u), t, centres)
        }
        Method::Otsu => {
            let c = match s.classes {
                Some(c) => c,
                None => auto_count_thresholds(intensity, &h, &s.valleys).len() + 1,
            }
            .max(2);
            let t = otsu::multi_otsu(&h, c);
            let labels = labels_from_thresholds(intensity, &t);
            let centres = fcm::initial_centres(&h, &t);
            (labels, None, t, centres)
        }
        Method::Threshold { low, high } => {
            if !(low.is_finite() && high.is_finite() && low < high) {
                bail!("--low/--high: expected finite low < high, found {low} and {high}");
            }
            let t = vec![*low, *high];
            let labels = intensity.mapv(|v| {
                let v = v as f64;
                if v < *low {
                    0
                } else if v <= *high {
                    1
                } else {
                    2
                }
            });
            (
                labels,
                None,
                t,
                vec![0.5 * (h.lo + low), 0.5 * (low + high), 0.5 * (high + h.hi)],
            )
        }
    };
    let classes = centres.len();
    let (raw, seed) = match &s.selection {
        Selection::Seed([x, y, z]) => {
            if *x >= nx || *y >= ny || *z >= nz {
                bail!("--seed {x},{y},{z}: outside the volume of {nx}x{ny}x{nz} voxels");
            }
            let class = labels[[*z, *y, *x]];
            if matches!(s.method, Method::Threshold { .. }) && class != 1 {
                bail!(
                    "--seed {x},{y},{z}: the voxel (intensity {}) is outside the object window [--low, --high]",
                    intensity[[*z, *y, *x]]
                );
            }
            (labels.mapv(|l| u8::from(l == class)), Some([*z, *y, *x]))
        }
        Selection::Class(k) => {
            if *k >= classes {
                bail!(
                    "--class {k}: only {classes} classes (0..{}) were found",
                    classes - 1
                );
            }
            (labels.mapv(|l| u8::from(l as usize == *k)), None)
        }
        Selection::Range(lo, hi) => {
            let chosen: Vec<bool> = centres.iter().map(|c| c >= lo && c <= hi).collect();
            if !chosen.iter().any(|c| *c) {
                bail!(
                    "--range {lo},{hi}: no class centre lies in the range (centres {centres:.4?})"
                );
            }
            (labels.mapv(|l| u8::from(chosen[l as usize])), None)
        }
    };
    if raw.iter().all(|v| *v == 0) {
        bail!("the selected object is empty");
    }
    // Close first (noise pits inside the object would make the opening's
    // erosion eat it), then open (cut thin bridges and partial-volume shells).
    let mut mask = morphology::close(&raw, s.close_radius);
    mask = morphology::open(&mask, s.open_radius);
    let kept = match seed {
        Some(p) => {
            if mask[p] == 0 {
                bail!(
                    "--seed {},{},{}: the voxel is not part of the object after morphological cleaning (pick a voxel deeper inside, or lower --open)",
                    p[2],
                    p[1],
                    p[0]
                );
            }
            components::keep_component(&mask, Some(p))
        }
        None => components::keep_component(&mask, None),
    };
    let Some(mut mask) = kept else {
        bail!("the selected object is empty after morphological cleaning (lower --open)");
    };
    if s.fill_holes {
        mask = morphology::fill_holes(&mask);
    }
    Ok(Segmentation {
        labels,
        mask,
        membership,
        thresholds,
        centres,
    })
}

/// Dice coefficient 2|A∩B| / (|A|+|B|) of two masks of equal shape.
pub fn dice(a: &Array3<u8>, b: &Array3<u8>) -> f64 {
    let (mut inter, mut sa, mut sb) = (0usize, 0usize, 0usize);
    for (x, y) in a.iter().zip(b.iter()) {
        let (x, y) = (*x != 0, *y != 0);
        inter += usize::from(x && y);
        sa += usize::from(x);
        sb += usize::from(y);
    }
    if sa + sb == 0 {
        1.0
    } else {
        2.0 * inter as f64 / (sa + sb) as f64
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::phantom;

    fn run(p: &phantom::MusclePhantom, method: Method) -> Segmentation {
        let [x, y, z] = p.seed_voxel;
        let s = Settings {
            method,
            selection: Selection::Seed([x, y, z]),
            ..Default::default()
        };
        segment(&p.truth.intensity, &s).unwrap()
    }

    #[test]
    fn fcm_beats_otsu_on_a_reduced_phantom() {
        let p = phantom::muscle(&phantom::MuscleSettings::scaled(2.0));
        let f = run(&p, Method::Fcm);
        let o = run(&p, Method::Otsu);
        let (df, d_o) = (dice(&f.mask, &p.truth.mask), dice(&o.mask, &p.truth.mask));
        eprintln!(
            "thresholds fcm {:?} otsu {:?}; dice fcm {df:.4} otsu {d_o:.4}",
            f.thresholds, o.thresholds
        );
        assert!(df >= 0.95, "fcm dice {df}");
        assert!(df > d_o, "fcm {df} otsu {d_o}");
    }

    #[test]
    fn automatic_class_count_holds_at_high_noise() {
        // At noise 0.08 the target muscle's peak is only a shoulder of the
        // neighbouring muscle's: the intensity histogram alone supports 3
        // classes (target merged with its neighbour); the local means
        // restore the fourth.
        let settings = phantom::MuscleSettings {
            noise: 0.08,
            ..phantom::MuscleSettings::scaled(2.0)
        };
        let p = phantom::muscle(&settings);
        let flat: Vec<f32> = p.truth.intensity.iter().copied().collect();
        let h = Histogram::of(&flat, 256);
        let vs = ValleySettings::default();
        assert_eq!(auto_thresholds(&h, None, &vs).len(), 2);
        let t = auto_count_thresholds(&p.truth.intensity, &h, &vs);
        assert_eq!(t.len(), 3, "{t:?}");
        let f = run(&p, Method::Fcm);
        let o = run(&p, Method::Otsu);
        assert_eq!(f.centres.len(), 4, "{:?}", f.centres);
        let (df, d_o) = (dice(&f.mask, &p.truth.mask), dice(&o.mask, &p.truth.mask));
        eprintln!(
            "thresholds {:?}; dice fcm {df:.4} otsu {d_o:.4}",
            f.thresholds
        );
        assert!(df >= 0.9, "fcm dice {df}");
        assert!(df > d_o, "fcm {df} otsu {d_o}");
        // At low noise the intensity histogram's valleys are kept.
        let q = phantom::muscle(&phantom::MuscleSettings::scaled(2.0));
        let flat: Vec<f32> = q.truth.intensity.iter().copied().collect();
        let hq = Histogram::of(&flat, 256);
        assert_eq!(
            auto_count_thresholds(&q.truth.intensity, &hq, &vs),
            auto_thresholds(&hq, None, &vs)
        );
    }

    #[test]
    fn bad_selections_are_errors() {
        let p = phantom::muscle(&phantom::MuscleSettings::scaled(4.0));
        let s = Settings {
            selection: Selection::Seed([999, 0, 0]),
            ..Default::default()
        };
        assert!(segment(&p.truth.intensity, &s)
            .unwrap_err()
            .to_string()
            .contains("outside the volume"));
        let s = Settings {
            selection: Selection::Class(40),
            ..Default::default()
        };
        assert!(segment(&p.truth.intensity, &s)
            .unwrap_err()
            .to_string()
            .contains("--class"));
        let flat = Array3::<f32>::from_elem((4, 4, 4), 1.0);
        assert!(segment(&flat, &Settings::default()).is_err());
    }

    #[test]
    fn dice_of_known_overlap() {
        let mut a = Array3::<u8>::zeros((1, 1, 4));
        let mut b = a.clone();
        a.slice_mut(ndarray::s![.., .., 0..2]).fill(1);
        b.slice_mut(ndarray::s![.., .., 1..4]).fill(1);
        assert!((dice(&a, &b) - 2.0 / 5.0).abs() < 1e-12);
    }
}

/// Benchmark entry points (for `make bench`; not run by the tests).
pub mod bench {
    use super::*;
    use crate::phantom;
    use std::time::Instant;

    /// One row of the accuracy/speed benchmark on the muscle phantom.
    #[derive(Debug, Clone, PartialEq)]
    pub struct Row {
        pub noise: f64,
        pub dice_fcm: f64,
        pub dice_otsu: f64,
        /// Class counts used (automatic unless given).
        pub classes_fcm: usize,
        pub classes_otsu: usize,
        /// Wall time of the FCM segmentation (seconds), phantom excluded.
        pub seconds_fcm: f64,
        pub seconds_otsu: f64,
    }

    /// Segment the phantom (reduced by `scale` per axis) at `noise` with
    /// both methods from its seed voxel with `classes` classes (None: from
    /// the histogram); Dice against the ground truth.
    pub fn phantom_row(noise: f64, scale: f64, classes: Option<usize>) -> Result<Row> {
        let settings = phantom::MuscleSettings {
            noise,
            ..phantom::MuscleSettings::scaled(scale)
        };
        let p = phantom::muscle(&settings);
        let mut out = [(0.0, 0.0, 0); 2];
        for (i, method) in [Method::Fcm, Method::Otsu].into_iter().enumerate() {
            let s = Settings {
                method,
                classes,
                selection: Selection::Seed(p.seed_voxel),
                ..Default::default()
            };
            let t = Instant::now();
            let seg = segment(&p.truth.intensity, &s)?;
            out[i] = (
                dice(&seg.mask, &p.truth.mask),
                t.elapsed().as_secs_f64(),
                seg.centres.len(),
            );
        }
        Ok(Row {
            noise,
            dice_fcm: out[0].0,
            dice_otsu: out[1].0,
            classes_fcm: out[0].2,
            classes_otsu: out[1].2,
            seconds_fcm: out[0].1,
            seconds_otsu: out[1].1,
        })
    }
}
