//! Compare two trajectories at the same level (e.g. refined-from-coarse
//! against simulated-at-fine): per-frame relative L2 and maximum
//! displacement error, each one's dominant frequency and peak time, and a
//! convergence table over several candidates against one reference.

use anyhow::{bail, Result};

use crate::dynamics::modal::interpolate_frames;
use crate::model::{Level, Trajectory};

/// Error of one frame of the candidate against the reference.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameError {
    pub time: f64,
    /// ||a - b|| over all nodes, relative to the reference's largest frame
    /// norm max_t ||b(t)|| (a frame where the reference is at rest, such as
    /// the first, is then measured on the same scale as the others).
    pub rel_l2: f64,
    /// max over nodes of |a - b| (Euclidean per node), m.
    pub max_error: f64,
}

/// Summary of a comparison.
#[derive(Debug, Clone, PartialEq)]
pub struct Comparison {
    pub frames: Vec<FrameError>,
    /// Node and component of the reference's largest displacement, used as
    /// the signal for frequency and peak time.
    pub probe: (usize, usize),
    /// Dominant frequency of the probe signal, Hz (candidate, reference).
    pub frequency: (f64, f64),
    /// Time of the probe's largest |displacement|, s (candidate, reference).
    pub peak_time: (f64, f64),
}

impl Comparison {
    pub fn max_rel_l2(&self) -> f64 {
        self.frames.iter().map(|f| f.rel_l2).fold(0.0, f64::max)
    }
    pub fn max_error(&self) -> f64 {
        self.frames.iter().map(|f| f.max_error).fold(0.0, f64::max)
    }
}

/// Compare `a` (candidate) against `b` (reference). The reference is
/// interpolated linearly in time at the candidate's frame times where they
/// differ.
pub fn compare(a: &Trajectory, b: &Trajectory) -> Result<Comparison> {
    if a.header.n_nodes != b.header.n_nodes {
        bail!(
            "the trajectories have {} and {} nodes: compare trajectories of the same level (use vx-refine first)",
            a.header.n_nodes,
            b.header.n_nodes
        );
    }
    if a.frames.is_empty() || b.frames.is_empty() {
        bail!("a trajectory has no frames");
    }
    let mut frames = Vec::with_capacity(a.frames.len());
    let mut b_at = Vec::with_capacity(a.frames.len());
    let mut peak = 0.0f64;
    for (i, fa) in a.frames.iter().enumerate() {
        let ub = match b.frames.get(i) {
            Some(fb) if (fb.time - fa.time).abs() <= 1e-9 * fa.time.abs().max(1e-9) => {
                fb.displacement.clone()
            }
            _ => interpolate_frames(b, fa.time),
        };
        let (mut diff2, mut ref2, mut maxe) = (0.0, 0.0, 0.0f64);
        for (x, y) in fa.displacement.iter().zip(&ub) {
            let d = [x[0] - y[0], x[1] - y[1], x[2] - y[2]];
            let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
            diff2 += d2;
            ref2 += y[0] * y[0] + y[1] * y[1] + y[2] * y[2];
            maxe = maxe.max(d2.sqrt());
        }
        // rel_l2 holds ||a - b|| until the reference's peak is known.
        frames.push(FrameError {
            time: fa.time,
            rel_l2: diff2.sqrt(),
            max_error: maxe,
        });
        peak = peak.max(ref2.sqrt());
        b_at.push(ub);
    }
    for f in &mut frames {
        f.rel_l2 = if f.rel_l2 == 0.0 {
            0.0
        } else if peak == 0.0 {
            f64::INFINITY
        } else {
            f.rel_l2 / peak
        };
    }
    // Probe: the reference's largest displacement component.
    let mut probe = (0, 0);
    let mut best = -1.0;
    for f in &b.frames {
        for (n, u) in f.displacement.iter().enumerate() {
            for c in 0..3 {
                if u[c].abs() > best {
                    best = u[c].abs();
                    probe = (n, c);
                }
            }
        }
    }
    let times: Vec<f64> = a.frames.iter().map(|f| f.time).collect();
    let sa: Vec<f64> = a
        .frames
        .iter()
        .map(|f| f.displacement[probe.0][probe.1])
        .collect();
    let sb: Vec<f64> = b_at.iter().map(|u| u[probe.0][probe.1]).collect();
    Ok(Comparison {
        frames,
        probe,
        frequency: (
            dominant_frequency(&times, &sa),
            dominant_frequency(&times, &sb),
        ),
        peak_time: (peak_time(&times, &sa), peak_time(&times, &sb)),
    })
}

/// Time of the largest |s|.
pub fn peak_time(t: &[f64], s: &[f64]) -> f64 {
    let mut best = (0.0, -1.0);
    for (ti, si) in t.iter().zip(s) {
        if si.abs() > best.1 {
            best = (*ti, si.abs());
        }
    }
    best.0
}

/// Frequency (Hz) of the largest peak of the signal's spectrum (mean
/// removed), scanned on a grid 8x finer than 1/T up to the Nyquist
/// frequency of the mean sample spacing; 0 for fewer than 4 samples or a
/// constant signal.
pub fn dominant_frequency(t: &[f64], s: &[f64]) -> f64 {
    let n = t.len().min(s.len());
    if n < 4 {
        return 0.0;
    }
    let span = t[n - 1] - t[0];
    if span <= 0.0 {
        return 0.0;
    }
    let mean = s[..n].iter().sum::<f64>() / n as f64;
    if s[..n].iter().all(|x| (x - mean).abs() == 0.0) {
        return 0.0;
    }
    let nyquist = 0.5 * (n - 1) as f64 / span;
    let df = 1.0 / (8.0 * span);
    let mut best = (0.0, 0.0);
    let mut f = df;
    while f <= nyquist {
        let w = 2.0 * std::f64::consts::PI * f;
        let (mut re, mut im) = (0.0, 0.0);
        for i in 0..n {
            let x = s[i] - mean;
            re += x * (w * t[i]).cos();
            im += x * (w * t[i]).sin();
        }
        let p = re * re + im * im;
        if p > best.1 {
            best = (f, p);
        }
        f += df;
    }
    best.0
}

/// One row of a convergence table.
#[derive(Debug, Clone, PartialEq)]
pub struct TableRow {
    pub label: String,
    pub level: u32,
    pub comparison: Comparison,
    /// The candidate's own last frame, on its own level: strain energy (J)
    /// and, where its level has load weights, the loaded surface's mean
    /// displacement (m).
    pub strain: f64,
    pub loaded_mean: Option<f64>,
}

/// Text table: one row per candidate against the reference.
pub fn format_table(rows: &[TableRow]) -> String {
    let mut s = String::from(
        "candidate\tlevel\tmax_rel_l2\tfinal_rel_l2\tmax_error_m\tfreq_hz\tref_freq_hz\tpeak_s\tref_peak_s\tstrain_j\tloaded_mean_m\n",
    );
    for r in rows {
        let c = &r.comparison;
        let last = c.frames.last().map(|f| f.rel_l2).unwrap_or(0.0);
        let loaded = r
            .loaded_mean
            .map(|m| format!("{m:.4e}"))
            .unwrap_or_else(|| "-".into());
        s.push_str(&format!(
            "{}\t{}\t{:.4e}\t{:.4e}\t{:.4e}\t{:.4}\t{:.4}\t{:.4}\t{:.4}\t{:.4e}\t{loaded}\n",
            r.label,
            r.level,
            c.max_rel_l2(),
            last,
            c.max_error(),
            c.frequency.0,
            c.frequency.1,
            c.peak_time.0,
            c.peak_time.1,
            r.strain,
        ));
    }
    s
}

/// The loaded surface's mean displacement, |sum w_i u_i| / sum w_i, on a
/// level with load weights (None without them).
pub fn loaded_mean(level: &Level, u: &[[f64; 3]]) -> Option<f64> {
    let (area, _) = crate::pyramid::load_resultant(level)?;
    let mean = [0, 1, 2].map(|a| {
        level
            .loaded_nodes
            .iter()
            .zip(&level.load_weights)
            .map(|(&n, w)| w * u.get(n as usize).map_or(0.0, |d| d[a]))
            .sum::<f64>()
            / area
    });
    Some((mean[0] * mean[0] + mean[1] * mean[1] + mean[2] * mean[2]).sqrt())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::{Frame, Precision, StressField, TrajectoryHeader};

    fn sine_trajectory(freq: f64, amp: f64) -> Trajectory {
        let frames = (0..200)
            .map(|i| {
                let t = i as f64 * 0.005;
                let x =
                    amp * (1.0 - (-2.0 * t).exp() * (2.0 * std::f64::consts::PI * freq * t).cos());
                Frame {
                    time: t,
                    displacement: vec![[0.0; 3], [x, 0.5 * x, 0.0]],
                    ..Default::default()
                }
            })
            .collect();
        Trajectory {
            header: TrajectoryHeader {
                level: 1,
                method: "direct".into(),
                scheme: "newmark".into(),
                n_nodes: 2,
                n_elements: 0,
                stress_field: StressField::VonMises,
                precision: Precision::F64,
                with_velocity: false,
            },
            frames,
        }
    }

    #[test]
    fn a_trajectory_against_itself_is_zero_error() {
        let a = sine_trajectory(7.0, 1e-3);
        let c = compare(&a, &a).unwrap();
        assert_eq!(c.max_rel_l2(), 0.0);
        assert_eq!(c.max_error(), 0.0);
        assert_eq!(c.frequency.0, c.frequency.1);
        assert!((c.frequency.0 - 7.0).abs() < 0.2, "{:?}", c.frequency);
        // A damped 1 - cos peaks near half a period.
        assert!(
            (c.peak_time.0 - 1.0 / 14.0).abs() < 0.006,
            "{:?}",
            c.peak_time
        );
    }

    #[test]
    fn errors_and_frequencies_are_measured() {
        let a = sine_trajectory(7.0, 1.1e-3);
        let b = sine_trajectory(7.0, 1e-3);
        let c = compare(&a, &b).unwrap();
        // Against the reference's peak norm: 0.1 |b(t)| / max |b|.
        let norm = |f: &Frame| f.displacement[1][0].hypot(f.displacement[1][1]);
        let peak = b.frames.iter().map(norm).fold(0.0, f64::max);
        let mid = c.frames[10];
        let want = 0.1 * norm(&b.frames[10]) / peak;
        assert!((mid.rel_l2 - want).abs() < 1e-12, "{mid:?} vs {want}");
        // The reference at rest in its first frame: the candidate's offset
        // there is measured on the same scale, not as infinity.
        let mut moved = b.clone();
        moved.frames[0].displacement[1][0] = 1e-4;
        let first = compare(&moved, &b).unwrap().frames[0].rel_l2;
        assert!((first - 1e-4 / peak).abs() < 1e-12, "{first}");
        let d = compare(&sine_trajectory(11.0, 1e-3), &b).unwrap();
        assert!((d.frequency.0 - 11.0).abs() < 0.2 && (d.frequency.1 - 7.0).abs() < 0.2);
        let mut wrong = b.clone();
        wrong.header.n_nodes = 3;
        assert!(compare(&a, &wrong).is_err());
        assert!(
            format_table(&[TableRow {
                label: "x".into(),
                level: 2,
                comparison: c,
                strain: 0.0,
                loaded_mean: None,
            }])
            .lines()
            .count()
                == 2
        );
    }
}
