//! Fuzzy c-means clustering of voxel intensities (Bezdek), initialised
//! from the histogram thresholds, with an optional spatial membership
//! term (Chuang et al. 2006: memberships reweighted by their sum over the
//! 3x3x3 neighbourhood) that makes the classification robust to noise.

use ndarray::{Array3, Array4, Axis};
use rayon::prelude::*;

use super::histogram::Histogram;

/// Fuzzifier m = 2: memberships u_k = 1 / sum_j (d_k/d_j)^2.
fn memberships_into(v: f64, centres: &[f64], out: &mut [f64]) {
    let d2: Vec<f64> = centres.iter().map(|c| (v - c) * (v - c)).collect();
    if let Some(hit) = d2.iter().position(|d| *d < 1e-30) {
        out.iter_mut()
            .enumerate()
            .for_each(|(k, o)| *o = f64::from(k == hit));
        return;
    }
    let inv: f64 = d2.iter().map(|d| 1.0 / d).sum();
    for (o, d) in out.iter_mut().zip(&d2) {
        *o = (1.0 / d) / inv;
    }
}

/// Initial centres: the mean intensity of each threshold interval.
pub fn initial_centres(h: &Histogram, thresholds: &[f64]) -> Vec<f64> {
    let mut sums = vec![(0.0, 0.0); thresholds.len() + 1];
    for (b, c) in h.counts.iter().enumerate() {
        let x = h.centre(b);
        let k = thresholds.iter().filter(|t| x >= **t).count();
        sums[k].0 += c * x;
        sums[k].1 += c;
    }
    let mut out: Vec<f64> = Vec::new();
    for (k, (s, w)) in sums.iter().enumerate() {
        let lo = if k == 0 { h.lo } else { thresholds[k - 1] };
        let hi = if k == thresholds.len() {
            h.hi
        } else {
            thresholds[k]
        };
        out.push(if *w > 0.0 { s / w } else { 0.5 * (lo + hi) });
    }
    out
}

/// FCM on the histogram (each bin centre weighted by its count): exact for
/// intensity-only clustering and independent of the voxel count. Returns
/// ascending centres.
pub fn fcm_histogram(h: &Histogram, init: &[f64], max_iter: usize, tol: f64) -> Vec<f64> {
    let c = init.len();
    let mut centres = init.to_vec();
    let mut u = vec![0.0; c];
    for _ in 0..max_iter {
        let mut num = vec![0.0; c];
        let mut den = vec![0.0; c];
        for (b, w) in h.counts.iter().enumerate() {
            if *w == 0.0 {
                continue;
            }
            let x = h.centre(b);
            memberships_into(x, &centres, &mut u);
            for k in 0..c {
                let um = u[k] * u[k] * w;
                num[k] += um * x;
                den[k] += um;
            }
        }
        let mut change: f64 = 0.0;
        for k in 0..c {
            if den[k] > 0.0 {
                let n = num[k] / den[k];
                change = change.max((n - centres[k]).abs());
                centres[k] = n;
            }
        }
        if change < tol * (h.hi - h.lo) {
            break;
        }
    }
    centres.sort_by(|a, b| a.total_cmp(b));
    centres
}

/// Box sum over the 3x3x3 neighbourhood (clamped at the borders), in place
/// via three separable passes over the flat C-order buffer (the innermost
/// loop is contiguous for every axis).
fn box3_into(a: &mut Array3<f32>) {
    let (nz, ny, nx) = a.dim();
    let dims = [nz, ny, nx];
    let Some(buf) = a.as_slice_mut() else { return };
    let mut src = buf.to_vec();
    for axis in 0..3 {
        let n = dims[axis];
        if n < 2 {
            continue;
        }
        let inner: usize = dims[axis + 1..].iter().product();
        let outer: usize = dims[..axis].iter().product();
        src.copy_from_slice(buf);
        for o in 0..outer {
            for k in 0..n {
                let (l, r) = (k.saturating_sub(1), (k + 1).min(n - 1));
                let base = o * n * inner;
                let (dst, lo, mid, hi) = (
                    base + k * inner,
                    base + l * inner,
                    base + k * inner,
                    base + r * inner,
                );
                for t in 0..inner {
                    buf[dst + t] = src[lo + t] + src[mid + t] + src[hi + t];
                }
            }
        }
    }
}

/// Per-voxel memberships `[class][z][y][x]` for the given centres; with
/// `spatial` > 0 iterations, each class membership is multiplied by its
/// neighbourhood sum and renormalised, and the centres re-estimated.
pub fn classify(
    intensity: &Array3<f32>,
    centres: &[f64],
    spatial: usize,
) -> (Array4<f32>, Vec<f64>) {
    let (nz, ny, nx) = intensity.dim();
    let c = centres.len();
    let mut centres = centres.to_vec();
    let mut u = Array4::<f32>::zeros((c, nz, ny, nx));
    let flat: Vec<f32> = intensity.iter().copied().collect();
    let n = flat.len();
    let fill = |u: &mut Array4<f32>, centres: &[f64]| {
        // Fixed chunks keep the result independent of the thread count.
        let chunk = 1 << 14;
        let parts: Vec<Vec<f32>> = flat
            .par_chunks(chunk)
            .map(|xs| {
                let mut tmp = vec![0.0; c];
                let mut out = vec![0.0f32; xs.len() * c];
                for (i, x) in xs.iter().enumerate() {
                    memberships_into(*x as f64, centres, &mut tmp);
                    for k in 0..c {
                        out[k * xs.len() + i] = tmp[k] as f32;
                    }
                }
                out
            })
            .collect();
        if let Some(dst) = u.as_slice_mut() {
            for (p, part) in parts.iter().enumerate() {
                let len = part.len() / c;
                for k in 0..c {
                    let at = k * n + p * chunk;
                    dst[at..at + len].copy_from_slice(&part[k * len..(k + 1) * len]);
                }
            }
        }
    };
    fill(&mut u, &centres);
    for _ in 0..spatial {
        // h_k = neighbourhood sum of u_k; u_k <- u_k h_k / sum_j u_j h_j.
        let hs: Vec<Array3<f32>> = (0..c)
            .into_par_iter()
            .map(|k| {
                let mut h = u.index_axis(Axis(0), k).to_owned();
                box3_into(&mut h);
                h
            })
            .collect();
        let mut norm = Array3::<f32>::zeros((nz, ny, nx));
        for k in 0..c {
            let mut sub = u.index_axis_mut(Axis(0), k);
            sub.zip_mut_with(&hs[k], |a, b| *a *= *b);
            norm += &sub;
        }
        for k in 0..c {
            let mut sub = u.index_axis_mut(Axis(0), k);
            sub.zip_mut_with(&norm, |a, n| *a = if *n > 0.0 { *a / *n } else { 0.0 });
        }
        // Centres from the spatial memberships (m = 2), ordered sums.
        for k in 0..c {
            let sub = u.index_axis(Axis(0), k);
            let (mut num, mut den) = (0.0f64, 0.0f64);
            for (uk, x) in sub.iter().zip(intensity.iter()) {
                let w = (*uk as f64) * (*uk as f64);
                num += w * *x as f64;
                den += w;
            }
            if den > 0.0 {
                centres[k] = num / den;
            }
        }
    }
    (u, centres)
}

/// Hard labels: the class of maximum membership per voxel.
pub fn hard_labels(u: &Array4<f32>) -> Array3<u8> {
    let (c, nz, ny, nx) = u.dim();
    let n = nz * ny * nx;
    let mut best = vec![0u8; n];
    let mut top: Vec<f32> = u.index_axis(Axis(0), 0).iter().copied().collect();
    for k in 1..c {
        for ((b, t), v) in best
            .iter_mut()
            .zip(top.iter_mut())
            .zip(u.index_axis(Axis(0), k).iter())
        {
            if *v > *t {
                *t = *v;
                *b = k as u8;
            }
        }
    }
    Array3::from_shape_vec((nz, ny, nx), best).unwrap_or_else(|_| Array3::zeros((nz, ny, nx)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memberships_sum_to_one_and_favour_the_nearest() {
        let mut u = vec![0.0; 3];
        memberships_into(0.45, &[0.1, 0.5, 0.9], &mut u);
        assert!((u.iter().sum::<f64>() - 1.0).abs() < 1e-12);
        assert!(u[1] > u[0] && u[1] > u[2]);
        // Analytic value for m = 2: 1/d^2 normalised.
        let w = [
            1.0 / 0.35f64.powi(2),
            1.0 / 0.05f64.powi(2),
            1.0 / 0.45f64.powi(2),
        ];
        assert!((u[1] - w[1] / w.iter().sum::<f64>()).abs() < 1e-12);
    }

    #[test]
    fn histogram_fcm_recovers_two_symmetric_clusters() {
        let mut counts = vec![0.0; 100];
        for b in 0..100 {
            let x = b as f64 + 0.5;
            counts[b] =
                (-(x - 25.0f64).powi(2) / 20.0).exp() + (-(x - 75.0f64).powi(2) / 20.0).exp();
        }
        let h = Histogram {
            lo: 0.0,
            hi: 100.0,
            counts,
        };
        let c = fcm_histogram(&h, &[40.0, 60.0], 200, 1e-9);
        assert!(
            (c[0] - 25.0).abs() < 0.5 && (c[1] - 75.0).abs() < 0.5,
            "{c:?}"
        );
        assert!((c[0] + c[1] - 100.0).abs() < 1e-6, "symmetry {c:?}");
    }

    #[test]
    fn spatial_term_removes_isolated_noise() {
        let mut img = Array3::<f32>::from_elem((5, 5, 5), 0.0);
        img[[2, 2, 2]] = 0.6; // a lone voxel nearer the bright class
        let (u, _) = classify(&img, &[0.0, 1.0], 0);
        assert_eq!(hard_labels(&u)[[2, 2, 2]], 1);
        let (u, _) = classify(&img, &[0.0, 1.0], 1);
        assert_eq!(hard_labels(&u)[[2, 2, 2]], 0);
    }
}
