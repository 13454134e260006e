//! Correction of a smooth multiplicative bias field before classification.
//!
//! MR images carry a slowly varying gain (coil sensitivity): the same
//! tissue is brighter on one side of the volume than on the other, which
//! widens every class's intensity peak until neighbouring peaks merge.
//! Following the usual model x = b(p) * t + noise, log b is fitted as a
//! polynomial of degree 3 in the voxel position (20 terms) to the log
//! ratios log x - log c_k of confidently classified voxels (membership of
//! their class at least 0.7, outside the darkest class, whose intensity is
//! mostly noise), the image is divided by b, the class centres are fitted
//! again (FCM on the new histogram), and this is repeated a few times
//! (Wells et al. 1996 and Pham & Prince 1999 alternate the same way). The
//! field is scaled to geometric mean 1 over the fitted voxels, so the
//! intensities keep their scale.
//!
//! Whether the image shows a drift is measured, not assumed: the
//! correction is kept when it lowers the FCM objective (within-class
//! spread, relative to the centres' spread) by at least 10 %. An image
//! without a gain field gains almost nothing from it and is left as it is.

use anyhow::Result;
use nalgebra::{DMatrix, DVector};
use ndarray::Array3;
use rayon::prelude::*;

use super::fcm;
use super::histogram::Histogram;

/// Polynomial degree of log b.
const DEGREE: usize = 3;
/// Fit-and-reclassify rounds.
const ROUNDS: usize = 4;
/// Smallest membership of a voxel used in the fit.
const CONFIDENT: f64 = 0.7;
/// Relative drop of the FCM objective that shows a drift.
const MIN_GAIN: f64 = 0.10;

/// Exponents (a, b, c) of the monomials u^a v^b w^c with a + b + c <= DEGREE.
fn exponents() -> Vec<[usize; 3]> {
    let mut e = Vec::new();
    for total in 0..=DEGREE {
        for a in (0..=total).rev() {
            for b in (0..=total - a).rev() {
                e.push([a, b, total - a - b]);
            }
        }
    }
    e
}

/// The basis at voxel (z, y, x) of a (nz, ny, nx) volume, coordinates
/// scaled to [-1, 1].
fn basis_into(z: usize, y: usize, x: usize, dims: [usize; 3], ex: &[[usize; 3]], out: &mut [f64]) {
    let scaled = |i: usize, n: usize| {
        if n > 1 {
            2.0 * i as f64 / (n - 1) as f64 - 1.0
        } else {
            0.0
        }
    };
    let (u, v, w) = (scaled(x, dims[2]), scaled(y, dims[1]), scaled(z, dims[0]));
    let powers = |t: f64| {
        let mut p = [1.0; DEGREE + 1];
        for k in 1..=DEGREE {
            p[k] = p[k - 1] * t;
        }
        p
    };
    let (pu, pv, pw) = (powers(u), powers(v), powers(w));
    for (o, [a, b, c]) in out.iter_mut().zip(ex) {
        *o = pu[*a] * pv[*b] * pw[*c];
    }
}

/// FCM objective of `x` for `centres` over the histogram, relative to the
/// centres' own spread: sum of u^2 (x - c)^2 over the weighted variance of
/// the centres (scale-free, so a corrected image compares with its input).
fn objective(h: &Histogram, centres: &[f64]) -> f64 {
    let c = centres.len();
    let (mut d2, mut u) = (vec![0.0; c], vec![0.0; c]);
    let (mut j, mut n) = (0.0, 0.0);
    for (b, w) in h.counts.iter().enumerate() {
        if *w == 0.0 {
            continue;
        }
        let v = h.centre(b);
        fcm::memberships_with(v, centres, &mut d2, &mut u);
        for k in 0..c {
            j += w * u[k] * u[k] * (v - centres[k]).powi(2);
        }
        n += w;
    }
    let mean = centres.iter().sum::<f64>() / c.max(1) as f64;
    let spread = centres.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / c.max(1) as f64;
    j / n.max(1.0) / spread.max(f64::MIN_POSITIVE)
}

/// The outcome of [`correct`].
#[derive(Debug, Clone)]
pub struct BiasCorrection {
    /// The corrected image (the input when the correction was not kept).
    pub image: Array3<f32>,
    /// Class centres of the returned image.
    pub centres: Vec<f64>,
    /// Peak-to-peak amplitude of the fitted field over the tissue, the
    /// voxels above the darkest class (max b / min b - 1).
    pub amplitude: f64,
    /// FCM objective before and after (module docs).
    pub objective: (f64, f64),
    pub applied: bool,
    /// The removed field b (geometric mean 1 over the volume), when applied:
    /// the returned image is the input divided by it.
    pub field: Option<Array3<f32>>,
}

/// Fit and remove a bias field (module docs), starting from the class
/// `centres` of `intensity`; `force` keeps the correction whatever the gain.
pub fn correct(
    intensity: &Array3<f32>,
    centres: &[f64],
    bins: usize,
    force: bool,
) -> Result<BiasCorrection> {
    let (nz, ny, nx) = intensity.dim();
    let dims = [nz, ny, nx];
    let ex = exponents();
    let m = ex.len();
    let orig = fcm::flat(intensity).into_owned();
    let before = objective(&Histogram::of(&orig, bins), centres);
    let mut after = before;
    let mut image = orig.clone();
    let mut cs = centres.to_vec();
    let (mut lo, mut hi) = (1.0f64, 1.0f64);
    let mut field = Vec::new();
    let plane = ny * nx;
    // Every other voxel along each axis, and sparser on large volumes
    // (about 250,000 samples): a smooth field of 20 terms needs no more.
    let stride = ((orig.len() as f64 / 250_000.0).cbrt().round() as usize).max(2);
    for round in 0..ROUNDS {
        let c = cs.len();
        // Normal equations, one plane per work item, summed in plane order.
        let parts: Vec<(Vec<f64>, Vec<f64>, usize)> = (0..nz)
            .into_par_iter()
            .filter(|z| z % stride == 0 || nz < 2 * stride)
            .map(|z| {
                let (mut ata, mut atb) = (vec![0.0; m * m], vec![0.0; m]);
                let (mut d2, mut u, mut phi) = (vec![0.0; c], vec![0.0; c], vec![0.0; m]);
                let mut used = 0usize;
                for y in (0..ny).step_by(stride) {
                    for x in (0..nx).step_by(stride) {
                        let i = z * plane + y * nx + x;
                        let v = image[i] as f64;
                        fcm::memberships_with(v, &cs, &mut d2, &mut u);
                        let (k, best) = u.iter().enumerate().fold((0, -1.0), |a, (k, w)| {
                            if *w > a.1 {
                                (k, *w)
                            } else {
                                a
                            }
                        });
                        if k == 0 || best < CONFIDENT || orig[i] <= 0.0 || cs[k] <= 0.0 {
                            continue;
                        }
                        let r = (orig[i] as f64).ln() - cs[k].ln();
                        basis_into(z, y, x, dims, &ex, &mut phi);
                        for a in 0..m {
                            atb[a] += phi[a] * r;
                            for b in 0..=a {
                                ata[a * m + b] += phi[a] * phi[b];
                            }
                        }
                        used += 1;
                    }
                }
                (ata, atb, used)
            })
            .collect();
        let mut ata = DMatrix::<f64>::zeros(m, m);
        let mut atb = DVector::<f64>::zeros(m);
        let mut used = 0usize;
        for (a_part, b_part, n) in &parts {
            for a in 0..m {
                atb[a] += b_part[a];
                for b in 0..=a {
                    ata[(a, b)] += a_part[a * m + b];
                }
            }
            used += n;
        }
        if used < 10 * m {
            break;
        }
        for a in 0..m {
            for b in 0..a {
                ata[(b, a)] = ata[(a, b)];
            }
        }
        let Some(chol) = ata.cholesky() else {
            break;
        };
        let coef = chol.solve(&atb);
        // log b at every voxel (parallel over planes), the polynomial
        // evaluated separably: its (x, y) coefficients for the plane, its x
        // coefficients for the row, then 4 terms a voxel.
        let mut logb = vec![0.0f64; orig.len()];
        let scaled = |i: usize, n: usize| {
            if n > 1 {
                2.0 * i as f64 / (n - 1) as f64 - 1.0
            } else {
                0.0
            }
        };
        logb.par_chunks_mut(plane.max(1))
            .enumerate()
            .for_each(|(z, out)| {
                let w = scaled(z, nz);
                let mut q = [[0.0f64; DEGREE + 1]; DEGREE + 1];
                for (k, [a, b, cz]) in ex.iter().enumerate() {
                    q[*a][*b] += coef[k] * w.powi(*cz as i32);
                }
                for y in 0..ny {
                    let v = scaled(y, ny);
                    let mut r = [0.0f64; DEGREE + 1];
                    for (ra, qa) in r.iter_mut().zip(&q) {
                        *ra = qa.iter().rev().fold(0.0, |acc, qb| acc * v + qb);
                    }
                    for x in 0..nx {
                        let u = scaled(x, nx);
                        out[y * nx + x] = r.iter().rev().fold(0.0, |acc, ra| acc * u + ra);
                    }
                }
            });
        // Plane sums added in plane order: the same for any thread count.
        let mean = logb
            .chunks(plane.max(1))
            .map(|p| p.iter().sum::<f64>())
            .sum::<f64>()
            / logb.len() as f64;
        // The amplitude over the tissue (above the darkest class), not
        // where the polynomial extrapolates into the background.
        let tissue = if cs.len() > 1 {
            0.5 * (cs[0] + cs[1])
        } else {
            f64::NEG_INFINITY
        };
        // Per plane, then combined: min and max do not depend on the order.
        let (plo, phi_) = logb
            .par_chunks_mut(plane.max(1))
            .zip(orig.par_chunks(plane.max(1)))
            .map(|(ls, os)| {
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for (l, o) in ls.iter_mut().zip(os) {
                    *l = (*l - mean).exp();
                    if *o as f64 > tissue {
                        lo = lo.min(*l);
                        hi = hi.max(*l);
                    }
                }
                (lo, hi)
            })
            .reduce(
                || (f64::INFINITY, f64::NEG_INFINITY),
                |a, b| (a.0.min(b.0), a.1.max(b.1)),
            );
        lo = plo;
        hi = phi_;
        image
            .par_iter_mut()
            .zip(orig.par_iter().zip(logb.par_iter()))
            .for_each(|(im, (o, b))| *im = (*o as f64 / b) as f32);
        field = logb;
        let h = Histogram::of(&image, bins);
        cs = fcm::fcm_histogram(&h, &cs, 300, 1e-7);
        after = objective(&h, &cs);
        // Most of the gain comes in the first round; without half the
        // required gain by then there is no drift to remove.
        if round == 0 && !force && after > (1.0 - 0.5 * MIN_GAIN) * before {
            break;
        }
    }
    let applied = force || after < (1.0 - MIN_GAIN) * before;
    let amplitude = if hi.is_finite() && lo > 0.0 {
        hi / lo - 1.0
    } else {
        0.0
    };
    let (image, centres, field) = if applied && !field.is_empty() {
        let field: Vec<f32> = field.iter().map(|&b| b as f32).collect();
        (
            Array3::from_shape_vec(dims, image)?,
            cs,
            Some(Array3::from_shape_vec(dims, field)?),
        )
    } else {
        (intensity.clone(), centres.to_vec(), None)
    };
    Ok(BiasCorrection {
        image,
        centres,
        amplitude,
        objective: (before, after),
        applied: field.is_some(),
        field,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Two tissues (a ball in a shell) on a dark background under a
    /// linear gain of +-`gain` along x; the gain itself beside.
    fn two_tissues(gain: f64, seed: u64) -> (Array3<f32>, Array3<f32>, Array3<f32>) {
        let n = 32;
        let mut rng = crate::phantom::Rng::new(seed);
        let mut clean = Array3::<f32>::zeros((n, n, n));
        for ((z, y, x), v) in clean.indexed_iter_mut() {
            let r2 = [z, y, x]
                .iter()
                .map(|&i| (i as f64 - 15.5).powi(2))
                .sum::<f64>();
            *v = if r2 < 64.0 {
                0.8
            } else if r2 < 196.0 {
                0.4
            } else {
                0.05
            };
        }
        let b = Array3::from_shape_fn((n, n, n), |(_, _, x)| {
            (1.0 + gain * (x as f64 / (n - 1) as f64 * 2.0 - 1.0)) as f32
        });
        let img = ndarray::Zip::from(&clean)
            .and(&b)
            .map_collect(|c, b| (*c as f64 * *b as f64 + 0.01 * rng.normal_pair().0) as f32);
        (img, clean, b)
    }

    /// Relative standard deviation of image / clean over the tissue.
    fn relative_sd(image: &Array3<f32>, clean: &Array3<f32>) -> f64 {
        let ratio: Vec<f64> = image
            .iter()
            .zip(clean.iter())
            .filter(|(_, c)| **c > 0.1)
            .map(|(a, b)| *a as f64 / *b as f64)
            .collect();
        let mean = ratio.iter().sum::<f64>() / ratio.len() as f64;
        (ratio.iter().map(|q| (q / mean - 1.0).powi(2)).sum::<f64>() / ratio.len() as f64).sqrt()
    }

    #[test]
    fn a_linear_gain_is_found_and_removed() {
        let (img, clean, gain) = two_tissues(0.2, 1);
        let r = correct(&img, &[0.05, 0.4, 0.8], 256, false).unwrap();
        assert!(r.applied, "{:?}", r.objective);
        // The amplitude over the tissue: the true gain's there.
        let (lo, hi) = gain
            .iter()
            .zip(clean.iter())
            .filter(|(_, c)| **c > 0.1)
            .fold((f64::INFINITY, 0.0f64), |(l, h), (g, _)| {
                (l.min(*g as f64), h.max(*g as f64))
            });
        assert!(
            (r.amplitude - (hi / lo - 1.0)).abs() < 0.05,
            "{} {}",
            r.amplitude,
            hi / lo - 1.0
        );
        // In the tissue the corrected image is the clean one up to noise
        // and one scale; the uncorrected image's spread is the gain's.
        let sd = relative_sd(&r.image, &clean);
        assert!(sd < 0.03, "{sd}");
        let sd0 = relative_sd(&img, &clean);
        assert!(sd0 > 3.0 * sd, "{sd0} {sd}");
        // The returned field is what was divided out, and it is the true
        // gain up to one scale.
        let field = r.field.as_ref().expect("a field when applied");
        for ((b, c), i) in field.iter().zip(r.image.iter()).zip(img.iter()) {
            assert!(
                (b * c - i).abs() <= 1e-5 * i.abs().max(1e-3),
                "{b} * {c} vs {i}"
            );
        }
        // Over the tissue: field / gain has a small spread.
        let ratio: Vec<f64> = field
            .iter()
            .zip(gain.iter())
            .zip(clean.iter())
            .filter(|(_, c)| **c > 0.1)
            .map(|((b, g), _)| *b as f64 / *g as f64)
            .collect();
        let mean = ratio.iter().sum::<f64>() / ratio.len() as f64;
        let sd_field = (ratio.iter().map(|q| (q / mean - 1.0).powi(2)).sum::<f64>()
            / ratio.len() as f64)
            .sqrt();
        assert!(sd_field < 0.02, "{sd_field}");
    }

    #[test]
    fn an_image_without_a_gain_is_left_alone() {
        let (img, _, _) = two_tissues(0.0, 2);
        let r = correct(&img, &[0.05, 0.4, 0.8], 256, false).unwrap();
        assert!(!r.applied, "{:?}", r.objective);
        assert!(r.field.is_none());
        assert_eq!(r.image, img);
        assert!(r.amplitude < 0.02, "{}", r.amplitude);
    }
}
