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
}
