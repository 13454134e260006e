//! Intensity histogram and its multi-scale (a trous wavelet) filtering:
//! thresholds are the valleys of the smoothed histogram that persist from
//! a coarse scale down to a fine one.

/// A histogram of `bins` equal bins over [lo, hi].
#[derive(Debug, Clone, PartialEq)]
pub struct Histogram {
    pub lo: f64,
    pub hi: f64,
    pub counts: Vec<f64>,
}

impl Histogram {
    /// Histogram of the finite values of `data` over [min, hi]: hi is the
    /// maximum, or the 99.9th percentile when the sparse tail above it is
    /// longer than half the range below it (a few very bright voxels, as
    /// vessels or artefacts in a real scan, would otherwise squeeze every
    /// tissue into a handful of bins); values above hi count in the last bin.
    pub fn of(data: &[f32], bins: usize) -> Histogram {
        let bins = bins.max(2);
        let mut finite: Vec<f32> = data.iter().copied().filter(|v| v.is_finite()).collect();
        if finite.is_empty() {
            return Histogram {
                lo: 0.0,
                hi: 1.0,
                counts: vec![0.0; bins],
            };
        }
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for &v in &finite {
            lo = lo.min(v as f64);
            hi = hi.max(v as f64);
        }
        let at = ((finite.len() - 1) as f64 * 0.999) as usize;
        let (_, p, _) = finite.select_nth_unstable_by(at, |a, b| a.total_cmp(b));
        let p = *p as f64;
        if hi - p > 0.5 * (p - lo) && p > lo {
            hi = p;
        }
        drop(finite);
        Histogram::over(data, bins, lo, hi)
    }

    /// Histogram of the finite values of `data` over [lo, hi] (values
    /// outside count in the end bins).
    pub fn over(data: &[f32], bins: usize, lo: f64, hi: f64) -> Histogram {
        let bins = bins.max(2);
        let hi = if hi > lo { hi } else { lo + 1.0 };
        let mut counts = vec![0.0; bins];
        let scale = bins as f64 / (hi - lo);
        for &v in data.iter().filter(|v| v.is_finite()) {
            let b = (((v as f64 - lo).max(0.0) * scale) as usize).min(bins - 1);
            counts[b] += 1.0;
        }
        Histogram { lo, hi, counts }
    }

    pub fn bin_width(&self) -> f64 {
        (self.hi - self.lo) / self.counts.len() as f64
    }

    /// Intensity at the centre of bin `b`.
    pub fn centre(&self, b: usize) -> f64 {
        self.lo + (b as f64 + 0.5) * self.bin_width()
    }

    /// Intensity at the upper edge of bin `b` (a threshold position).
    pub fn upper_edge(&self, b: usize) -> f64 {
        self.lo + (b as f64 + 1.0) * self.bin_width()
    }
}

/// Smoothed approximations c_1..c_J of `signal` by the a trous algorithm
/// with the B3-spline kernel (1,4,6,4,1)/16, holes 2^(j-1), mirrored ends.
pub fn a_trous(signal: &[f64], scales: usize) -> Vec<Vec<f64>> {
    const K: [f64; 5] = [1.0 / 16.0, 4.0 / 16.0, 6.0 / 16.0, 4.0 / 16.0, 1.0 / 16.0];
    let n = signal.len() as isize;
    let mirror = |i: isize| -> usize {
        let mut i = i;
        // Reflect until in range (handles steps larger than n).
        for _ in 0..8 {
            if i < 0 {
                i = -i;
            } else if i >= n {
                i = 2 * (n - 1) - i;
            } else {
                break;
            }
        }
        i.clamp(0, n - 1) as usize
    };
    let mut out = Vec::with_capacity(scales);
    let mut cur = signal.to_vec();
    for j in 0..scales {
        let step = 1isize << j;
        let next: Vec<f64> = (0..n)
            .map(|i| {
                K.iter()
                    .enumerate()
                    .map(|(t, k)| k * cur[mirror(i + (t as isize - 2) * step)])
                    .sum()
            })
            .collect();
        out.push(next.clone());
        cur = next;
    }
    out
}

/// Strict local minima of `c` (plateaus give their middle), with depth
/// relative to the lower of the highest values left and right.
fn minima(c: &[f64]) -> Vec<(usize, f64)> {
    let n = c.len();
    let mut out = Vec::new();
    let mut i = 1;
    while i + 1 < n {
        if c[i] < c[i - 1] {
            let mut j = i;
            while j + 1 < n && c[j + 1] == c[i] {
                j += 1;
            }
            if j + 1 < n && c[j + 1] > c[i] {
                let m = (i + j) / 2;
                let left = c[..m].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                let right = c[m + 1..].iter().cloned().fold(f64::NEG_INFINITY, f64::max);
                out.push((m, left.min(right) - c[m]));
            }
            i = j + 1;
        } else {
            i += 1;
        }
    }
    out
}

/// Settings of the valley search.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ValleySettings {
    /// Coarsest scale where valleys are detected.
    pub coarse: usize,
    /// Finest scale a valley must be traced to (its position is read there).
    pub fine: usize,
    /// Minimum depth at the coarse scale, as a fraction of the peak there.
    pub min_depth: f64,
}

impl Default for ValleySettings {
    fn default() -> Self {
        ValleySettings {
            coarse: 4,
            fine: 1,
            min_depth: 0.02,
        }
    }
}

/// Bins of the histogram valleys that persist across scales, ascending.
///
/// The histogram is square-rooted first (variance stabilising, so a small
/// tissue's peak next to a huge background peak still makes a valley).
/// Valleys are the significant minima at the coarse scale that persist at
/// the next finer scale (a minimum within 2^(j+1) bins); each is traced to
/// the nearest minimum at finer scales while one lies within reach, and
/// its position is read at the finest scale reached.
pub fn persistent_valleys(h: &Histogram, s: &ValleySettings) -> Vec<usize> {
    let root: Vec<f64> = h.counts.iter().map(|c| c.sqrt()).collect();
    let coarse = s.coarse.max(1);
    let fine = s.fine.clamp(1, coarse);
    let cs = a_trous(&root, coarse);
    let top = &cs[coarse - 1];
    let peak = top.iter().cloned().fold(0.0, f64::max);
    let mut valleys: Vec<usize> = Vec::new();
    for (pos, depth) in minima(top) {
        if depth < s.min_depth * peak {
            continue;
        }
        // It must persist at the next finer scale; below that its
        // position is refined while a minimum stays within reach.
        let mut p = pos;
        let mut alive = true;
        for j in (fine..coarse).rev() {
            let window = 2usize << j;
            let near = minima(&cs[j - 1])
                .into_iter()
                .map(|(m, _)| m)
                .filter(|m| m.abs_diff(p) <= window)
                .min_by_key(|m| (m.abs_diff(p), *m));
            match near {
                Some(m) => p = m,
                None => {
                    alive = j + 1 < coarse;
                    break;
                }
            }
        }
        if alive && !valleys.contains(&p) {
            valleys.push(p);
        }
    }
    valleys.sort_unstable();
    valleys
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_trous_preserves_mass_and_smooths() {
        let mut s = vec![0.0; 64];
        s[32] = 16.0;
        let c = a_trous(&s, 3);
        for cj in &c {
            assert!((cj.iter().sum::<f64>() - 16.0).abs() < 1e-9);
        }
        assert!(c[2][32] < c[0][32]);
    }

    #[test]
    fn a_sparse_bright_tail_does_not_squeeze_the_range() {
        // 10,000 voxels in [0, 1] and 5 outliers at 100.
        let mut data: Vec<f32> = (0..10_000).map(|i| i as f32 / 9_999.0).collect();
        data.extend([100.0; 5]);
        let h = Histogram::of(&data, 100);
        assert!(h.hi < 1.01 && h.hi > 0.99, "{}", h.hi);
        assert_eq!(h.counts.iter().sum::<f64>(), 10_005.0);
        assert!(h.counts[99] >= 5.0);
        // Without a tail the range is [min, max].
        let h = Histogram::of(&data[..10_000], 100);
        assert_eq!((h.lo, h.hi), (0.0, 1.0));
    }

    #[test]
    fn finds_the_valleys_of_three_gaussians() {
        // Peaks at 0.2, 0.5, 0.8 with very different heights.
        let mut data = Vec::new();
        let mut rng = crate::phantom::Rng::new(3);
        for (mu, n) in [(0.2, 200_000), (0.5, 8_000), (0.8, 40_000)] {
            for _ in 0..n / 2 {
                let (a, b) = rng.normal_pair();
                data.push((mu + 0.04 * a) as f32);
                data.push((mu + 0.04 * b) as f32);
            }
        }
        let h = Histogram::of(&data, 256);
        let v = persistent_valleys(&h, &ValleySettings::default());
        let t: Vec<f64> = v.iter().map(|&b| h.upper_edge(b)).collect();
        assert_eq!(t.len(), 2, "{t:?}");
        assert!(
            (t[0] - 0.36).abs() < 0.06 && (t[1] - 0.66).abs() < 0.06,
            "{t:?}"
        );
    }
}
