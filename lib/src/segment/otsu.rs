//! Multi-level Otsu thresholds (maximum between-class variance), exact by
//! dynamic programming over histogram bins: O(classes * bins^2).

use super::histogram::Histogram;

/// Thresholds (upper-edge bins, ascending) splitting the histogram into
/// `classes` classes that maximise the between-class variance.
pub fn multi_otsu_bins(h: &Histogram, classes: usize) -> Vec<usize> {
    let n = h.counts.len();
    let classes = classes.clamp(1, n);
    // Prefix sums of weight and first moment.
    let mut w = vec![0.0; n + 1];
    let mut m = vec![0.0; n + 1];
    for i in 0..n {
        w[i + 1] = w[i] + h.counts[i];
        m[i + 1] = m[i] + h.counts[i] * h.centre(i);
    }
    // Score of bins [a, b): S^2 / W (the class's share of sum w*mu^2).
    let score = |a: usize, b: usize| -> f64 {
        let ww = w[b] - w[a];
        if ww <= 0.0 {
            0.0
        } else {
            let mm = m[b] - m[a];
            mm * mm / ww
        }
    };
    // best[k][b]: best score of the first b bins in k+1 classes.
    let mut best = vec![vec![f64::NEG_INFINITY; n + 1]; classes];
    let mut arg = vec![vec![0usize; n + 1]; classes];
    for b in 1..=n {
        best[0][b] = score(0, b);
    }
    for k in 1..classes {
        for b in (k + 1)..=n {
            for a in k..b {
                let v = best[k - 1][a] + score(a, b);
                if v > best[k][b] {
                    best[k][b] = v;
                    arg[k][b] = a;
                }
            }
        }
    }
    let mut cuts = Vec::with_capacity(classes - 1);
    let mut b = n;
    for k in (1..classes).rev() {
        let a = arg[k][b];
        cuts.push(a - 1);
        b = a;
    }
    cuts.reverse();
    cuts
}

/// Multi-Otsu thresholds as intensities.
pub fn multi_otsu(h: &Histogram, classes: usize) -> Vec<f64> {
    multi_otsu_bins(h, classes)
        .into_iter()
        .map(|b| h.upper_edge(b))
        .collect()
}

/// Most classes the automatic count considers.
pub const MAX_AUTO_CLASSES: usize = 8;

/// Share of the remaining within-class variance a further class must at
/// least remove to be counted.
const MIN_VARIANCE_GAIN: f64 = 0.5;

/// Smallest class of a counted partition, as a fraction of the voxels.
const MIN_CLASS_WEIGHT: f64 = 0.01;

/// Within-class sum of squares of the multi-Otsu partition into `classes`
/// classes, and the weight fraction of its smallest class.
pub fn within_class(h: &Histogram, classes: usize) -> (f64, f64) {
    let cuts = multi_otsu_bins(h, classes);
    let total: f64 = h.counts.iter().sum();
    let mut bounds = vec![0usize];
    bounds.extend(cuts.iter().map(|c| c + 1));
    bounds.push(h.counts.len());
    let (mut ss, mut smallest) = (0.0, f64::INFINITY);
    for w in bounds.windows(2) {
        let (mut n, mut m, mut q) = (0.0, 0.0, 0.0);
        for b in w[0]..w[1] {
            let (c, x) = (h.counts[b], h.centre(b));
            n += c;
            m += c * x;
            q += c * x * x;
        }
        if n > 0.0 {
            ss += q - m * m / n;
        }
        smallest = smallest.min(n / total.max(f64::MIN_POSITIVE));
    }
    (ss.max(0.0), smallest)
}

/// The class count by Otsu's own criterion: starting from 2, a class more
/// is counted while it at least halves the within-class variance that the
/// multi-Otsu partition leaves, and every class of the partition holds at
/// least 1 % of the voxels (at most [`MAX_AUTO_CLASSES`]). Histograms of
/// more than 256 bins are merged to 256 first (the DP is quadratic in bins).
pub fn variance_class_count(h: &Histogram) -> usize {
    let n = h.counts.len();
    let h = if n > 256 {
        let f = n.div_ceil(256);
        let counts: Vec<f64> = h.counts.chunks(f).map(|c| c.iter().sum()).collect();
        let hi = h.lo + h.bin_width() * (f * counts.len()) as f64;
        Histogram {
            lo: h.lo,
            hi,
            counts,
        }
    } else {
        h.clone()
    };
    let mut k = 2;
    let (mut previous, _) = within_class(&h, 2);
    while k < MAX_AUTO_CLASSES {
        let (next, smallest) = within_class(&h, k + 1);
        if next > (1.0 - MIN_VARIANCE_GAIN) * previous || smallest < MIN_CLASS_WEIGHT {
            break;
        }
        previous = next;
        k += 1;
    }
    k
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn two_classes_matches_exhaustive_search() {
        let counts: Vec<f64> = (0..40)
            .map(|i| {
                ((i as f64 - 10.0).powi(2) / -8.0).exp() * 50.0
                    + ((i as f64 - 30.0).powi(2) / -18.0).exp() * 20.0
                    + 0.5
            })
            .collect();
        let h = Histogram {
            lo: 0.0,
            hi: 40.0,
            counts,
        };
        let t = multi_otsu_bins(&h, 2)[0];
        // Exhaustive between-class variance.
        let tot: f64 = h.counts.iter().sum();
        let mean: f64 = h
            .counts
            .iter()
            .enumerate()
            .map(|(i, c)| c * h.centre(i))
            .sum::<f64>()
            / tot;
        let mut best = (f64::NEG_INFINITY, 0);
        for cut in 0..39 {
            let w0: f64 = h.counts[..=cut].iter().sum();
            let m0: f64 = h.counts[..=cut]
                .iter()
                .enumerate()
                .map(|(i, c)| c * h.centre(i))
                .sum::<f64>()
                / w0;
            let w1 = tot - w0;
            let m1 = (mean * tot - m0 * w0) / w1;
            let v = w0 * (m0 - mean).powi(2) + w1 * (m1 - mean).powi(2);
            if v > best.0 {
                best = (v, cut);
            }
        }
        assert_eq!(t, best.1);
        assert!(t > 12 && t < 28);
    }

    /// Histogram of Gaussian peaks (mean, sd, weight) over [0, 1].
    fn peaks(p: &[(f64, f64, f64)]) -> Histogram {
        let counts = (0..256)
            .map(|i| {
                let x = (i as f64 + 0.5) / 256.0;
                p.iter()
                    .map(|(m, s, w)| w * (-(x - m).powi(2) / (2.0 * s * s)).exp())
                    .sum::<f64>()
            })
            .collect();
        Histogram {
            lo: 0.0,
            hi: 1.0,
            counts,
        }
    }

    #[test]
    fn variance_count_finds_separated_peaks_and_ignores_tiny_ones() {
        let three = [(0.2, 0.03, 100.0), (0.5, 0.03, 30.0), (0.8, 0.03, 60.0)];
        assert_eq!(variance_class_count(&peaks(&three)), 3);
        // A fourth peak of 0.2 % of the voxels is not a class.
        let mut four = three.to_vec();
        four.push((0.95, 0.01, 0.4));
        assert_eq!(variance_class_count(&peaks(&four)), 3);
        // Two equal peaks: splitting one of them leaves 68 % of the
        // within-class variance (a Gaussian's halves keep 1 - 2/pi of it).
        let two = [(0.3, 0.04, 50.0), (0.7, 0.04, 50.0)];
        assert_eq!(variance_class_count(&peaks(&two)), 2);
        // The within-class sum falls with every class.
        let h = peaks(&three);
        let w: Vec<f64> = (1..6).map(|k| within_class(&h, k).0).collect();
        assert!(w.windows(2).all(|p| p[1] < p[0]), "{w:?}");
    }
}
