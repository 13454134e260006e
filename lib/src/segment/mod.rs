//! Segmentation of a scanned volume into classes and one target object
//! (paper section 5.1): a multi-scale (a trous wavelet) filtering of the
//! intensity histogram finds the thresholds automatically as the valleys
//! that persist across scales (for the automatic class count, also those of
//! the histogram of 3x3x3 local means, whose lower noise resolves a class
//! that is only a shoulder in the intensity histogram, and at least Otsu's
//! own count, each class halving the within-class variance left); fuzzy c-means
//! clustering, initialised from those thresholds, gives every voxel a
//! membership per class (with a spatial neighbourhood term against noise);
//! hard labels are the class of maximum membership. The object is picked by
//! seed voxel, class or intensity range, cleaned by opening/closing,
//! restricted to one 26-connected component and its holes filled.
//! Baselines: multi-Otsu thresholds, or a manual intensity window.

pub mod bias;
pub mod components;
pub mod fcm;
pub mod histogram;
pub mod labelmap;
pub mod morphology;
pub mod otsu;
pub mod reconstruct;

use crate::advice::{Failure, Setting};
use anyhow::{bail, Result};
use ndarray::{Array3, Array4};

use fcm::Neighbourhood;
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

impl Method {
    /// The name stored as the labels file's `method` attribute.
    pub fn name(&self) -> &'static str {
        match self {
            Method::Fcm => "fcm",
            Method::Otsu => "otsu",
            Method::Threshold { .. } => "threshold",
        }
    }
}

/// Whether a bias field is removed before FCM ([`bias`]).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum BiasMode {
    /// Where it lowers the FCM objective by 10 % or more.
    Auto,
    /// Always.
    On,
    Off,
}

/// How the spatial FCM term weights a voxel's neighbours.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum SpatialWeights {
    /// By intensity similarity: thin structures keep their class
    /// ([`fcm::Neighbourhood::Edge`]).
    Edge,
    /// Equally, the voxel included (Chuang et al. 2006).
    Box,
}

/// How the opening treats the parts it removes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Opening {
    /// Give back the removed voxels that belong to the object's core
    /// (`reconstruct`): thin bridges to other objects stay cut, thin
    /// parts of the object come back.
    Reconstruct,
    /// Plain opening: every part thinner than the cube goes.
    Plain,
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
    pub neighbourhood: SpatialWeights,
    pub bias: BiasMode,
    /// Opening and closing radii in voxels (cube 2r+1).
    pub open_radius: usize,
    pub opening: Opening,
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
            neighbourhood: SpatialWeights::Edge,
            bias: BiasMode::Auto,
            open_radius: 1,
            opening: Opening::Reconstruct,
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
    /// What each step of the object extraction did.
    pub trace: Vec<Step>,
    /// The bias field fit (FCM with `--bias auto|on`): peak-to-peak
    /// amplitude, FCM objective before and after, whether it was removed.
    pub bias: Option<BiasReport>,
    /// The bias field removed before classification (the classified image
    /// is the input divided by it), when one was.
    pub bias_field: Option<Array3<f32>>,
}

/// What [`bias::correct`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct BiasReport {
    pub amplitude: f64,
    pub objective: (f64, f64),
    pub applied: bool,
}

impl std::fmt::Display for BiasReport {
    /// One line for the log: the amplitude, the objective and the outcome.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "bias field: peak-to-peak {:.1} %, FCM objective {:.4} -> {:.4}: {}",
            100.0 * self.amplitude,
            self.objective.0,
            self.objective.1,
            if self.applied {
                "removed"
            } else {
                "left (no drift)"
            }
        )
    }
}

impl std::fmt::Display for Step {
    /// One line for the log: the step's voxel counts, with the reference's
    /// verdict when there was one.
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        let Step {
            name,
            voxels,
            removed,
            added,
            ..
        } = self;
        match (self.removed_in_reference, self.added_outside_reference) {
            (Some(wr), Some(wa)) => write!(
                f,
                "{name:<24} {voxels:>9} voxels  removed {removed:>8} ({wr:>8} in the reference)  added {added:>8} ({wa:>8} outside it)"
            ),
            _ => write!(
                f,
                "{name:<24} {voxels:>9} voxels  removed {removed:>8}  added {added:>8}"
            ),
        }
    }
}

impl Segmentation {
    /// The voxsim/labels content of this result on `intensity` (the input,
    /// not the bias-corrected image).
    pub fn into_labels(
        self,
        intensity: Array3<f32>,
        spacing: [f64; 3],
        affine: crate::geom::affine::Affine,
        method: &Method,
    ) -> crate::model::Labels {
        crate::model::Labels {
            intensity,
            labels: self.labels,
            mask: self.mask,
            membership: self.membership,
            bias_field: self.bias_field,
            spacing,
            origin: [0.0; 3],
            affine,
            label_names: Vec::new(),
            thresholds: self.thresholds,
            method: method.name().into(),
        }
    }
}

/// The voxels one step of the object extraction removed and added, and,
/// given a reference mask, how many of those were right.
#[derive(Debug, Clone, PartialEq)]
pub struct Step {
    pub name: &'static str,
    /// Object voxels after the step.
    pub voxels: usize,
    pub removed: usize,
    pub added: usize,
    /// Removed voxels that the reference holds (wrongly removed).
    pub removed_in_reference: Option<usize>,
    /// Added voxels that the reference does not hold (wrongly added).
    pub added_outside_reference: Option<usize>,
}

impl Step {
    /// The change from `before` to `after` (None: from the empty mask,
    /// counting the reference voxels missed as removed).
    fn between(
        name: &'static str,
        before: Option<&Array3<u8>>,
        after: &Array3<u8>,
        reference: Option<&Array3<u8>>,
    ) -> Step {
        let mut step = Step {
            name,
            voxels: 0,
            removed: 0,
            added: 0,
            removed_in_reference: reference.map(|_| 0),
            added_outside_reference: reference.map(|_| 0),
        };
        let n = after.len();
        let before_it: Box<dyn Iterator<Item = bool>> = match before {
            Some(m) => Box::new(m.iter().map(|v| *v != 0)),
            None => Box::new(std::iter::repeat_n(false, n)),
        };
        let reference_it: Box<dyn Iterator<Item = Option<bool>>> = match reference {
            Some(r) => Box::new(r.iter().map(|v| Some(*v != 0))),
            None => Box::new(std::iter::repeat_n(None, n)),
        };
        for ((a, b), r) in after
            .iter()
            .map(|v| *v != 0)
            .zip(before_it)
            .zip(reference_it)
        {
            step.voxels += usize::from(a);
            let lost = match before {
                Some(_) => b && !a,
                None => !a && r == Some(true),
            };
            if lost {
                step.removed += 1;
                if let (Some(c), Some(true)) = (step.removed_in_reference.as_mut(), r) {
                    *c += 1;
                }
            }
            if a && !b {
                step.added += 1;
                if let (Some(c), Some(false)) = (step.added_outside_reference.as_mut(), r) {
                    *c += 1;
                }
            }
        }
        step
    }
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
/// histogram of the 3x3x3 local means, over the same range (averaging 27 voxels divides
/// independent noise by about 5 and keeps the class means, so a class that
/// noise has blurred into a shoulder of a larger peak gets its valley
/// back); then those valleys. Ties keep the intensity histogram's. A real
/// scan's tissues often make no valley at all (a CSF ramp into the grey
/// matter peak, grey and white matter as one skewed hump), so the count is
/// at least Otsu's ([`otsu::variance_class_count`]: each further class
/// halves the within-class variance left, and holds 1 % of the voxels);
/// when that count is larger, its multi-Otsu thresholds are used.
pub fn auto_count_thresholds(
    intensity: &Array3<f32>,
    h: &Histogram,
    vs: &ValleySettings,
) -> Vec<f64> {
    let t = auto_thresholds(h, None, vs);
    let means = local_means(intensity);
    // Over the intensity histogram's range, so that a bright tail the
    // means smear out does not squeeze it.
    let hm = Histogram::over(&fcm::flat(&means), h.counts.len(), h.lo, h.hi);
    let tm = auto_thresholds(&hm, None, vs);
    let valleys = if tm.len() > t.len() { tm } else { t };
    let by_variance = otsu::variance_class_count(h);
    if by_variance > valleys.len() + 1 {
        otsu::multi_otsu(h, by_variance)
    } else {
        valleys
    }
}

fn labels_from_thresholds(intensity: &Array3<f32>, t: &[f64]) -> Array3<u8> {
    intensity.mapv(|v| t.iter().filter(|th| v as f64 >= **th).count() as u8)
}

/// Classify `intensity` and extract the target object.
pub fn segment(intensity: &Array3<f32>, s: &Settings) -> Result<Segmentation> {
    segment_with_reference(intensity, s, None)
}

/// [`segment`], with the trace counting the voxels each step wrongly
/// removed or added against `reference` (same shape; nonzero = object).
pub fn segment_with_reference(
    intensity: &Array3<f32>,
    s: &Settings,
    reference: Option<&Array3<u8>>,
) -> Result<Segmentation> {
    let (nz, ny, nx) = intensity.dim();
    if nz * ny * nx == 0 {
        bail!("the volume is empty");
    }
    if let Some(r) = reference {
        if r.dim() != intensity.dim() {
            let (a, b) = (r.dim(), intensity.dim());
            bail!(
                "the reference mask has {}x{}x{} voxels, the volume {}x{}x{}",
                a.2,
                a.1,
                a.0,
                b.2,
                b.1,
                b.0
            );
        }
    }
    if let Some(v) = intensity.iter().find(|v| !v.is_finite()) {
        bail!("the volume holds a non-finite intensity ({v})");
    }
    if let Some(c) = s.classes {
        if !(2..=32).contains(&c) {
            bail!(Failure::of(
                "classes",
                format!(": expected 2..32, found {c}")
            ));
        }
    }
    if let Selection::Seed([x, y, z]) = s.selection {
        if x >= nx || y >= ny || z >= nz {
            bail!(Failure::of(
                "seed",
                format!(" {x},{y},{z}: outside the volume of {nx}x{ny}x{nz} voxels")
            ));
        }
    }
    let h = Histogram::of(&fcm::flat(intensity), s.bins);
    let mut report = None;
    let mut corrected: Option<Array3<f32>> = None;
    let mut bias_field: Option<Array3<f32>> = None;
    let (labels, membership, thresholds, centres, plain) = match &s.method {
        Method::Fcm => {
            let t = match s.classes {
                Some(_) => auto_thresholds(&h, s.classes, &s.valleys),
                None => auto_count_thresholds(intensity, &h, &s.valleys),
            };
            if t.is_empty() {
                bail!(Failure::new(
                    "no histogram valley found: the volume has a single intensity class (give "
                )
                .setting(Setting::Field("classes"))
                .text(" N or use ")
                .setting(Setting::Choice("method", "threshold"))
                .text(")"));
            }
            let init = fcm::initial_centres(&h, &t);
            let mut centres = fcm::fcm_histogram(&h, &init, 300, 1e-7);
            let mut t = t;
            if s.bias != BiasMode::Off {
                let b = bias::correct(intensity, &centres, s.bins, s.bias == BiasMode::On)?;
                report = Some(BiasReport {
                    amplitude: b.amplitude,
                    objective: b.objective,
                    applied: b.applied,
                });
                if b.applied {
                    // The thresholds of the corrected histogram, same count.
                    let hc = Histogram::of(&fcm::flat(&b.image), s.bins);
                    t = auto_thresholds(&hc, Some(t.len() + 1), &s.valleys);
                    centres = b.centres;
                    corrected = Some(b.image);
                    bias_field = b.field;
                }
            }
            let intensity = corrected.as_ref().unwrap_or(intensity);
            // The labels before the spatial term, for the trace's first step.
            let plain = (reference.is_some() && s.spatial > 0).then(|| {
                fcm::hard_labels(&fcm::classify(intensity, &centres, 0, Neighbourhood::Box).0)
            });
            let neighbourhood = match s.neighbourhood {
                SpatialWeights::Box => Neighbourhood::Box,
                SpatialWeights::Edge => Neighbourhood::Edge {
                    sigma: fcm::edge_sigma(intensity, &centres),
                },
            };
            let (u, centres) = fcm::classify(intensity, &centres, s.spatial, neighbourhood);
            let labels = fcm::hard_labels(&u);
            (labels, s.membership.then_some(u), t, centres, plain)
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
            (labels, None, t, centres, None)
        }
        Method::Threshold { low, high } => {
            if !(low.is_finite() && high.is_finite() && low < high) {
                bail!(Failure::of("low", "/")
                    .setting(Setting::Field("high"))
                    .text(format!(
                        ": expected finite low < high, found {low} and {high}"
                    )));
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
                None,
            )
        }
    };
    // The rest sees the corrected image, where there is one.
    let intensity = corrected.as_ref().unwrap_or(intensity);
    let classes = centres.len();
    let (chosen, seed) = match &s.selection {
        Selection::Seed([x, y, z]) => {
            let class = labels[[*z, *y, *x]];
            if matches!(s.method, Method::Threshold { .. }) && class != 1 {
                bail!(Failure::of(
                    "seed",
                    format!(
                        " {x},{y},{z}: the voxel (intensity {}) is outside the object window [",
                        intensity[[*z, *y, *x]]
                    )
                )
                .setting(Setting::Field("low"))
                .text(", ")
                .setting(Setting::Field("high"))
                .text("]"));
            }
            let chosen: Vec<bool> = (0..classes).map(|k| k == class as usize).collect();
            (chosen, Some([*z, *y, *x]))
        }
        Selection::Class(k) => {
            if *k >= classes {
                bail!(Failure::of(
                    "class",
                    format!(
                        " {k}: only {classes} classes (0..{}) were found",
                        classes - 1
                    )
                ));
            }
            ((0..classes).map(|j| j == *k).collect(), None)
        }
        Selection::Range(lo, hi) => {
            let chosen: Vec<bool> = centres.iter().map(|c| c >= lo && c <= hi).collect();
            if !chosen.iter().any(|c| *c) {
                bail!(Failure::of(
                    "range",
                    format!(
                        " {lo},{hi}: no class centre lies in the range (centres {centres:.4?})"
                    )
                ));
            }
            (chosen, None)
        }
    };
    let select = |l: &Array3<u8>| l.mapv(|l| u8::from(chosen.get(l as usize) == Some(&true)));
    let raw = select(&labels);
    if raw.iter().all(|v| *v == 0) {
        bail!("the selected object is empty");
    }
    let mut trace = Vec::new();
    match &plain {
        Some(p) => {
            let before = select(p);
            trace.push(Step::between(
                "classes (intensity only)",
                None,
                &before,
                reference,
            ));
            trace.push(Step::between(
                "spatial term",
                Some(&before),
                &raw,
                reference,
            ));
        }
        None => trace.push(Step::between("classes", None, &raw, reference)),
    }
    // Close first (noise pits inside the object would make the opening's
    // erosion eat it), then open (cut thin bridges and partial-volume shells).
    let closed = morphology::close(&raw, s.close_radius);
    trace.push(Step::between("closing", Some(&raw), &closed, reference));
    let not_at_seed = |p: [usize; 3]| {
        anyhow::Error::from(
            Failure::of(
                "seed",
                format!(
                    " {},{},{}: the voxel is not part of the object after morphological cleaning (pick a voxel deeper inside, or lower ",
                    p[2], p[1], p[0]
                ),
            )
            .setting(Setting::Field("open"))
            .text(")"),
        )
    };
    let empty = || {
        Failure::new("the selected object is empty after morphological cleaning (lower ")
            .setting(Setting::Field("open"))
            .text(")")
    };
    let mut mask = if s.opening == Opening::Reconstruct && s.open_radius > 0 {
        let first = chosen.iter().position(|c| *c).unwrap_or(0) as u8;
        let last = chosen.iter().rposition(|c| *c).unwrap_or(0) as u8;
        // Intensities that classify as the object: nearest centre for FCM,
        // the thresholds otherwise.
        let (f, l) = (first as usize, last as usize);
        let window = if s.method == Method::Fcm {
            (
                f.checked_sub(1)
                    .map_or(f64::NEG_INFINITY, |k| 0.5 * (centres[k] + centres[f])),
                centres
                    .get(l + 1)
                    .map_or(f64::INFINITY, |c| 0.5 * (centres[l] + c)),
            )
        } else {
            (
                f.checked_sub(1)
                    .and_then(|k| thresholds.get(k))
                    .map_or(f64::NEG_INFINITY, |t| *t),
                thresholds.get(l).map_or(f64::INFINITY, |t| *t),
            )
        };
        let noise = fcm::noise_sigma(intensity, centres.first().copied().unwrap_or(0.0));
        let classes = reconstruct::Classes {
            labels: &labels,
            first,
            last,
            intensity,
            window,
            noise,
        };
        let rec = reconstruct::open_reconstruct(&closed, &classes, s.open_radius, seed);
        let Some(rec) = rec else {
            match seed {
                Some(p) => return Err(not_at_seed(p)),
                None => bail!(empty()),
            }
        };
        log::debug!(
            "opening by reconstruction: {} removed voxels given back, {} partial-volume mixtures and {} without the object's intensity left out",
            rec.restored,
            rec.mixtures,
            rec.faint
        );
        trace.push(Step::between(
            "opening",
            Some(&closed),
            &rec.opened,
            reference,
        ));
        let core = ndarray::Zip::from(&rec.mask)
            .and(&rec.opened)
            .map_collect(|m, o| m & o);
        trace.push(Step::between(
            "component",
            Some(&rec.opened),
            &core,
            reference,
        ));
        trace.push(Step::between(
            "reconstruction",
            Some(&core),
            &rec.mask,
            reference,
        ));
        rec.mask
    } else {
        let opened = morphology::open(&closed, s.open_radius);
        trace.push(Step::between("opening", Some(&closed), &opened, reference));
        if let Some(p) = seed {
            if opened[p] == 0 {
                return Err(not_at_seed(p));
            }
        }
        let Some(kept) = components::keep_component(&opened, seed) else {
            bail!(empty());
        };
        trace.push(Step::between("component", Some(&opened), &kept, reference));
        kept
    };
    if s.fill_holes {
        let filled = morphology::fill_holes(&mask);
        trace.push(Step::between(
            "hole filling",
            Some(&mask),
            &filled,
            reference,
        ));
        mask = filled;
    }
    Ok(Segmentation {
        labels,
        mask,
        membership,
        thresholds,
        centres,
        trace,
        bias: report,
        bias_field,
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
    fn a_few_very_bright_voxels_do_not_hide_the_classes() {
        // Three tissues in a 40^3 volume and 0.05 % of voxels at 50 times
        // the brightest (vessels, artefacts): over [min, max] every tissue
        // would fall into the first few of 256 bins, with no valley left.
        let mut rng = phantom::Rng::new(7);
        let mut img = Array3::<f32>::zeros((40, 40, 40));
        for ((z, _, x), v) in img.indexed_iter_mut() {
            let mean = if z < 14 {
                0.1
            } else if x < 20 {
                0.5
            } else {
                0.9
            };
            *v = (mean + 0.03 * rng.normal_pair().0) as f32;
        }
        for i in 0..32 {
            img[[20 + i % 4, i, 5]] = 45.0;
        }
        let flat: Vec<f32> = img.iter().copied().collect();
        let vs = ValleySettings::default();
        let h = Histogram::of(&flat, 256);
        assert!(h.hi < 1.2, "{}", h.hi);
        let t = auto_thresholds(&h, None, &vs);
        assert_eq!(t.len(), 2, "{t:?}");
        assert!(
            (0.25..0.4).contains(&t[0]) && (0.6..0.8).contains(&t[1]),
            "{t:?}"
        );
        assert_eq!(otsu::variance_class_count(&h), 3);
        // Over [min, max] the three tissues share 6 of the 256 bins.
        let squeezed = Histogram::over(&flat, 256, h.lo, 45.0);
        assert!(auto_thresholds(&squeezed, None, &vs).len() < 2);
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
            .contains("class 40: only"));
        let flat = Array3::<f32>::from_elem((4, 4, 4), 1.0);
        assert!(segment(&flat, &Settings::default()).is_err());
    }

    /// Dice of the default segmentation (with `opening` and spatial
    /// `weights`) of the full-size phantom, and its trace.
    fn full_size(
        settings: &phantom::MuscleSettings,
        opening: Opening,
        weights: SpatialWeights,
    ) -> (f64, Vec<Step>) {
        let p = phantom::muscle(settings);
        let s = Settings {
            selection: Selection::Seed(p.seed_voxel),
            opening,
            neighbourhood: weights,
            ..Default::default()
        };
        let seg = segment_with_reference(&p.truth.intensity, &s, Some(&p.truth.mask)).unwrap();
        (dice(&seg.mask, &p.truth.mask), seg.trace)
    }

    #[test]
    fn thin_sheets_survive_the_opening_by_reconstruction() {
        let settings = phantom::MuscleSettings {
            thin: true,
            ..Default::default()
        };
        let (new, trace) = full_size(&settings, Opening::Reconstruct, SpatialWeights::Edge);
        let (old, _) = full_size(&settings, Opening::Plain, SpatialWeights::Box);
        eprintln!("thin phantom: dice {new:.4}, plain opening and box term {old:.4}");
        assert!(new >= 0.95, "{new}");
        // The plain opening loses the sheets.
        assert!(new - old > 0.02, "{new} {old}");
        // The trace says where: the opening removes thousands of object
        // voxels, and the reconstruction gives back most of them and adds
        // few wrong ones.
        let step = |name: &str| trace.iter().find(|s| s.name == name).unwrap().clone();
        let (opening, rec) = (step("opening"), step("reconstruction"));
        let lost = opening.removed_in_reference.unwrap();
        let wrong = rec.added_outside_reference.unwrap();
        assert!(lost > 5000, "{opening:?}");
        assert!(rec.added - wrong > lost * 3 / 4, "{rec:?} {opening:?}");
        assert!(wrong * 10 < rec.added, "{rec:?}");
    }

    #[test]
    fn full_size_phantom_dice_at_two_noise_levels() {
        for (noise, bound) in [(0.03, 0.98), (0.08, 0.95)] {
            let settings = phantom::MuscleSettings {
                noise,
                ..Default::default()
            };
            let (d, trace) = full_size(&settings, Opening::Reconstruct, SpatialWeights::Edge);
            assert!(d >= bound, "noise {noise}: dice {d} < {bound}; {trace:?}");
        }
    }

    #[test]
    fn the_trace_adds_up_to_the_result() {
        let p = phantom::muscle(&phantom::MuscleSettings::scaled(2.0));
        let s = Settings {
            selection: Selection::Seed(p.seed_voxel),
            ..Default::default()
        };
        let seg = segment_with_reference(&p.truth.intensity, &s, Some(&p.truth.mask)).unwrap();
        let names: Vec<&str> = seg.trace.iter().map(|s| s.name).collect();
        assert_eq!(
            names,
            [
                "classes (intensity only)",
                "spatial term",
                "closing",
                "opening",
                "component",
                "reconstruction",
                "hole filling"
            ]
        );
        // Each step's count is the previous one minus removed plus added.
        for w in seg.trace.windows(2) {
            assert_eq!(
                w[1].voxels,
                w[0].voxels - w[1].removed + w[1].added,
                "{w:?}"
            );
        }
        let last = seg.trace.last().unwrap();
        let voxels = seg.mask.iter().filter(|v| **v != 0).count();
        assert_eq!(last.voxels, voxels);
        // The first step's "removed" are the reference voxels outside the
        // class; with the later steps' they give the final misses.
        let missed = p
            .truth
            .mask
            .iter()
            .zip(seg.mask.iter())
            .filter(|(r, m)| **r != 0 && **m == 0)
            .count();
        let removed: usize = seg
            .trace
            .iter()
            .map(|s| s.removed_in_reference.unwrap())
            .sum();
        let readded: usize = seg
            .trace
            .iter()
            .skip(1)
            .map(|s| s.added - s.added_outside_reference.unwrap())
            .sum();
        assert_eq!(missed, removed - readded);
        // Without a reference the counts are still there, the reference
        // columns are not.
        let plain = segment(&p.truth.intensity, &s).unwrap();
        assert_eq!(plain.mask, seg.mask);
        assert!(plain.trace.iter().all(|s| s.removed_in_reference.is_none()));
        // A reference of another shape is refused.
        let small = Array3::<u8>::zeros((2, 2, 2));
        let e = segment_with_reference(&p.truth.intensity, &s, Some(&small)).unwrap_err();
        assert!(
            e.to_string()
                .contains("the reference mask has 2x2x2 voxels"),
            "{e}"
        );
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
