//! Fuzzy c-means clustering of voxel intensities (Bezdek), initialised
//! from the histogram thresholds, with an optional spatial membership
//! term (Chuang et al. 2006: memberships reweighted by their sum over the
//! 3x3x3 neighbourhood) that makes the classification robust to noise.
//!
//! The plain neighbourhood sum blurs thin structures away: a voxel of a
//! sheet one or two voxels thick has most of its 26 neighbours in the
//! tissue around it, so the sum votes it into that tissue. The edge-aware
//! sum ([`Neighbourhood::Edge`]) weights each neighbour j of voxel i by
//! exp(-(x_i - x_j)^2 / (2 s^2)), normalised over the 26 and without the
//! voxel itself: the neighbours of the sheet's own intensity carry the
//! vote, while a voxel that noise lifted away from all its neighbours
//! (equally far from each) still gets their plain average. s is a multiple
//! of the image noise, estimated from the differences of adjacent voxels
//! ([`noise_sigma`]).

use std::borrow::Cow;

use ndarray::{Array3, Array4, ArrayBase, Data, Dimension};
use rayon::prelude::*;

use super::histogram::Histogram;

/// Voxels per parallel work item. Fixed, so every result (including the
/// order of floating-point sums) is the same for any thread count.
const CHUNK: usize = 1 << 14;

/// Largest table of per-intensity memberships (integer-valued volumes).
const MAX_TABLE: usize = 1 << 17;

/// Fuzzifier m = 2: memberships u_k = 1 / sum_j (d_k/d_j)^2. `d2` is
/// scratch space of at least `centres.len()` values.
pub(super) fn memberships_with(v: f64, centres: &[f64], d2: &mut [f64], out: &mut [f64]) {
    let d2 = &mut d2[..centres.len()];
    for (d, c) in d2.iter_mut().zip(centres) {
        *d = (v - c) * (v - c);
    }
    if let Some(hit) = d2.iter().position(|d| *d < 1e-30) {
        out.iter_mut()
            .enumerate()
            .for_each(|(k, o)| *o = f64::from(k == hit));
        return;
    }
    let inv: f64 = d2.iter().map(|d| 1.0 / d).sum();
    for (o, d) in out.iter_mut().zip(d2.iter()) {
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
    let mut d2 = vec![0.0; c];
    let mut num = vec![0.0; c];
    let mut den = vec![0.0; c];
    for _ in 0..max_iter {
        num.fill(0.0);
        den.fill(0.0);
        for (b, w) in h.counts.iter().enumerate() {
            if *w == 0.0 {
                continue;
            }
            let x = h.centre(b);
            memberships_with(x, &centres, &mut d2, &mut u);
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

/// The voxels of `a` in C order, borrowed when the array is contiguous.
pub(super) fn flat<'a, T: Copy, S: Data<Elem = T>, D: Dimension>(
    a: &'a ArrayBase<S, D>,
) -> Cow<'a, [T]> {
    match a.as_slice() {
        Some(s) => Cow::Borrowed(s),
        None => Cow::Owned(a.iter().copied().collect()),
    }
}

/// Work items over `planes` (consecutive planes of `n` values each): item
/// j holds chunk j (values j*CHUNK..) of every plane.
fn plane_chunks<T>(planes: &mut [T], n: usize) -> Vec<Vec<&mut [T]>> {
    if n == 0 {
        return Vec::new();
    }
    let mut iters: Vec<_> = planes.chunks_mut(n).map(|p| p.chunks_mut(CHUNK)).collect();
    (0..n.div_ceil(CHUNK))
        .map(|_| iters.iter_mut().filter_map(|it| it.next()).collect())
        .collect()
}

/// Like `plane_chunks`, read-only.
fn plane_chunks_ref<T>(planes: &[T], n: usize) -> Vec<Vec<&[T]>> {
    if n == 0 {
        return Vec::new();
    }
    let mut iters: Vec<_> = planes.chunks(n).map(|p| p.chunks(CHUNK)).collect();
    (0..n.div_ceil(CHUNK))
        .map(|_| iters.iter_mut().filter_map(|it| it.next()).collect())
        .collect()
}

/// (min, number of values) when every voxel holds an integer and the
/// range is small enough for a table of one membership vector per value.
fn integer_range(x: &[f32]) -> Option<(f64, usize)> {
    let (mut lo, mut hi) = (f32::INFINITY, f32::NEG_INFINITY);
    for &v in x {
        if v.fract() != 0.0 {
            return None;
        }
        lo = lo.min(v);
        hi = hi.max(v);
    }
    if !(lo.is_finite() && hi.is_finite()) {
        return None;
    }
    let span = (hi as f64 - lo as f64) as usize + 1;
    (span <= MAX_TABLE && span <= x.len()).then_some((lo as f64, span))
}

/// Plain (intensity-only) memberships of every voxel into the class planes
/// of `u` (`c` planes of `x.len()` values). Memberships depend on the
/// intensity alone, so integer-valued volumes (8/16-bit scans) use a table
/// of one membership vector per value, which gives the same numbers as
/// computing every voxel.
fn fill_memberships(x: &[f32], centres: &[f64], u: &mut [f32]) {
    let (c, n) = (centres.len(), x.len());
    let table = integer_range(x).map(|(lo, span)| {
        let mut t = vec![0.0f32; span * c];
        t.par_chunks_mut(CHUNK * c)
            .enumerate()
            .for_each(|(j, part)| {
                let (mut d2, mut m) = (vec![0.0; c], vec![0.0; c]);
                for (i, row) in part.chunks_mut(c).enumerate() {
                    let v = lo + (j * CHUNK + i) as f64;
                    memberships_with(v, centres, &mut d2, &mut m);
                    for (r, mk) in row.iter_mut().zip(&m) {
                        *r = *mk as f32;
                    }
                }
            });
        (lo, t)
    });
    plane_chunks(u, n)
        .into_par_iter()
        .enumerate()
        .for_each(|(j, mut planes)| {
            let xs = &x[j * CHUNK..(j * CHUNK + CHUNK).min(n)];
            match &table {
                Some((lo, t)) => {
                    for (i, v) in xs.iter().enumerate() {
                        let row = &t[(*v as f64 - lo) as usize * c..][..c];
                        for (p, r) in planes.iter_mut().zip(row) {
                            p[i] = *r;
                        }
                    }
                }
                None => {
                    let (mut d2, mut m) = (vec![0.0; c], vec![0.0; c]);
                    for (i, v) in xs.iter().enumerate() {
                        memberships_with(*v as f64, centres, &mut d2, &mut m);
                        for (p, mk) in planes.iter_mut().zip(&m) {
                            p[i] = *mk as f32;
                        }
                    }
                }
            }
        });
}

/// `dst` = box sum of `src` over the 3x3x3 neighbourhood (clamped at the
/// borders, so a border voxel's own value counts twice along that axis),
/// by separable passes along z, then y, then x (parallel over z slices).
pub(super) fn box3(src: &[f32], dst: &mut [f32], dims: [usize; 3]) {
    let [nz, ny, nx] = dims;
    let plane = ny * nx;
    if plane == 0 {
        return;
    }
    if nz < 2 {
        dst.copy_from_slice(src);
    } else {
        dst.par_chunks_mut(plane).enumerate().for_each(|(z, out)| {
            let (l, r) = (z.saturating_sub(1), (z + 1).min(nz - 1));
            let (a, b, c) = (
                &src[l * plane..][..plane],
                &src[z * plane..][..plane],
                &src[r * plane..][..plane],
            );
            for (((o, a), b), c) in out.iter_mut().zip(a).zip(b).zip(c) {
                *o = *a + *b + *c;
            }
        });
    }
    dst.par_chunks_mut(plane)
        .for_each_init(Vec::new, |s: &mut Vec<f32>, out| {
            if ny >= 2 {
                s.clear();
                s.extend_from_slice(out);
                for y in 0..ny {
                    let (l, r) = (y.saturating_sub(1), (y + 1).min(ny - 1));
                    let row = &mut out[y * nx..][..nx];
                    let (a, b, c) = (&s[l * nx..][..nx], &s[y * nx..][..nx], &s[r * nx..][..nx]);
                    for (((o, a), b), c) in row.iter_mut().zip(a).zip(b).zip(c) {
                        *o = *a + *b + *c;
                    }
                }
            }
            if nx >= 2 {
                s.clear();
                s.extend_from_slice(out);
                for (row, s) in out.chunks_mut(nx).zip(s.chunks(nx)) {
                    row[0] = s[0] + s[0] + s[1];
                    for x in 1..nx - 1 {
                        row[x] = s[x - 1] + s[x] + s[x + 1];
                    }
                    row[nx - 1] = s[nx - 2] + s[nx - 1] + s[nx - 1];
                }
            }
        });
}

/// How the spatial term sums a voxel's neighbourhood.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Neighbourhood {
    /// The 3x3x3 box, the voxel included (Chuang et al. 2006).
    Box,
    /// The 26 neighbours weighted by intensity similarity with this scale
    /// (module docs).
    Edge { sigma: f64 },
}

/// Robust noise standard deviation of `intensity`: the median absolute
/// difference of x-adjacent voxels, both above the darkest class centre
/// `floor` (so a flat zero background does not count), over 0.6745 sqrt 2.
pub fn noise_sigma(intensity: &Array3<f32>, floor: f64) -> f64 {
    let x = flat(intensity);
    let nx = intensity.dim().2;
    let mut d: Vec<f32> = Vec::new();
    if nx >= 2 {
        for row in x.chunks(nx) {
            for w in row.windows(2) {
                if w[0] as f64 > floor && w[1] as f64 > floor {
                    d.push((w[1] - w[0]).abs());
                }
            }
        }
    }
    if d.is_empty() {
        return 0.0;
    }
    let mid = d.len() / 2;
    let (_, m, _) = d.select_nth_unstable_by(mid, |a, b| a.total_cmp(b));
    *m as f64 / (0.6745 * std::f64::consts::SQRT_2)
}

/// The similarity scale of the edge-aware term for these centres: twice
/// the standard deviation of the difference of two voxels of one tissue,
/// at least a tenth of the smallest gap between class centres (a
/// noise-free image still averages within a tissue's gradual shading).
pub fn edge_sigma(intensity: &Array3<f32>, centres: &[f64]) -> f64 {
    let floor = centres.first().copied().unwrap_or(f64::NEG_INFINITY);
    let gap = centres
        .windows(2)
        .map(|w| w[1] - w[0])
        .fold(f64::INFINITY, f64::min);
    let gap = if gap.is_finite() { gap } else { 1.0 };
    (2.0 * std::f64::consts::SQRT_2 * noise_sigma(intensity, floor)).max(0.1 * gap)
}

/// Weights exp(-t / 2) for t = (d / s)^2 in [0, EDGE_RANGE), by table.
const EDGE_RANGE: f64 = 40.0;
const EDGE_TABLE: usize = 4096;

/// `h` = the edge-aware neighbourhood average of each class plane of `u`
/// (module docs); a voxel whose neighbours all have zero weight takes
/// their plain average.
fn edge_sums(x: &[f32], u: &[f32], h: &mut [f32], dims: [usize; 3], sigma: f64) {
    let [nz, ny, nx] = dims;
    let n = nz * ny * nx;
    if n == 0 {
        return;
    }
    let table: Vec<f32> = (0..EDGE_TABLE)
        .map(|i| (-0.5 * (i as f64 + 0.5) * EDGE_RANGE / EDGE_TABLE as f64).exp() as f32)
        .collect();
    let scale = (EDGE_TABLE as f64 / EDGE_RANGE) / (sigma * sigma).max(f64::MIN_POSITIVE);
    let c = u.len() / n;
    // Memberships voxel by voxel ([z][y][x][class]): a neighbour's classes
    // then share one cache line instead of lying in c planes apart.
    let mut interleaved = vec![0.0f32; n * c];
    interleaved
        .par_chunks_mut(CHUNK * c)
        .enumerate()
        .for_each(|(j, out)| {
            for (local, v) in out.chunks_mut(c).enumerate() {
                for (k, vk) in v.iter_mut().enumerate() {
                    *vk = u[k * n + j * CHUNK + local];
                }
            }
        });
    let ui = &interleaved;
    // Flat offsets of the 26 neighbours of an interior voxel.
    let offsets = super::components::neighbour_offsets(ny * nx, nx);
    plane_chunks(h, n)
        .into_par_iter()
        .enumerate()
        .for_each(|(j, mut out)| {
            let len = out.first().map_or(0, |p| p.len());
            let mut nb = [(0usize, 0.0f32); 26];
            let mut acc = vec![0.0f32; c];
            let first = j * CHUNK;
            let (mut z, mut y, mut xx) = (first / (ny * nx), (first / nx) % ny, first % nx);
            for local in 0..len {
                let i = first + local;
                if local > 0 {
                    xx += 1;
                    if xx == nx {
                        xx = 0;
                        y += 1;
                        if y == ny {
                            y = 0;
                            z += 1;
                        }
                    }
                }
                let mut count = 0;
                let xi = x[i] as f64;
                let weight = |q: usize| {
                    let d = x[q] as f64 - xi;
                    table.get((d * d * scale) as usize).copied().unwrap_or(0.0)
                };
                let interior = (1..nz.saturating_sub(1)).contains(&z)
                    && (1..ny.saturating_sub(1)).contains(&y)
                    && (1..nx.saturating_sub(1)).contains(&xx);
                if interior {
                    for o in offsets {
                        let q = (i as isize + o) as usize;
                        nb[count] = (q, weight(q));
                        count += 1;
                    }
                } else {
                    for dz in -1isize..=1 {
                        let zz = z as isize + dz;
                        if zz < 0 || zz >= nz as isize {
                            continue;
                        }
                        for dy in -1isize..=1 {
                            let yy = y as isize + dy;
                            if yy < 0 || yy >= ny as isize {
                                continue;
                            }
                            for dx in -1isize..=1 {
                                let xn = xx as isize + dx;
                                if xn < 0 || xn >= nx as isize || (dz, dy, dx) == (0, 0, 0) {
                                    continue;
                                }
                                let q = (zz as usize * ny + yy as usize) * nx + xn as usize;
                                nb[count] = (q, weight(q));
                                count += 1;
                            }
                        }
                    }
                }
                let nb = &mut nb[..count];
                let mut wsum: f32 = nb.iter().map(|(_, w)| *w).sum();
                if wsum <= 0.0 {
                    nb.iter_mut().for_each(|(_, w)| *w = 1.0);
                    wsum = nb.len() as f32;
                }
                if wsum > 0.0 {
                    let inv = 1.0 / wsum;
                    acc.iter_mut().for_each(|a| *a = 0.0);
                    for (q, w) in nb.iter() {
                        for (a, uq) in acc.iter_mut().zip(&ui[q * c..q * c + c]) {
                            *a += w * uq;
                        }
                    }
                    for (hk, a) in out.iter_mut().zip(&acc) {
                        hk[local] = a * inv;
                    }
                } else {
                    for (k, hk) in out.iter_mut().enumerate() {
                        hk[local] = ui[i * c + k];
                    }
                }
            }
        });
}

/// Per-voxel memberships `[class][z][y][x]` for the given centres; with
/// `spatial` > 0 iterations, each class membership is multiplied by its
/// neighbourhood sum (`neighbourhood`) and renormalised, and the centres
/// are re-estimated from the final memberships (a class whose memberships
/// all vanish keeps its centre).
pub fn classify(
    intensity: &Array3<f32>,
    centres: &[f64],
    spatial: usize,
    neighbourhood: Neighbourhood,
) -> (Array4<f32>, Vec<f64>) {
    let (nz, ny, nx) = intensity.dim();
    let c = centres.len();
    let mut centres = centres.to_vec();
    let x = flat(intensity);
    let n = x.len();
    let mut u = Array4::<f32>::zeros((c, nz, ny, nx));
    let Some(ub) = u.as_slice_mut().filter(|_| c > 0 && n > 0) else {
        return (u, centres);
    };
    fill_memberships(&x, &centres, ub);
    let mut h = if spatial > 0 {
        vec![0.0f32; c * n]
    } else {
        Vec::new()
    };
    for it in 0..spatial {
        // h_k = neighbourhood sum of u_k; u_k <- u_k h_k / sum_j u_j h_j.
        match neighbourhood {
            Neighbourhood::Box => {
                for (src, dst) in ub.chunks(n).zip(h.chunks_mut(n)) {
                    box3(src, dst, [nz, ny, nx]);
                }
            }
            Neighbourhood::Edge { sigma } => edge_sums(&x, ub, &mut h, [nz, ny, nx], sigma),
        }
        let last = it + 1 == spatial;
        let hs = plane_chunks_ref(&h, n);
        let sums: Vec<Vec<(f64, f64)>> = plane_chunks(ub, n)
            .into_par_iter()
            .zip(hs)
            .enumerate()
            .map(|(j, (mut us, hs))| {
                let len = us.first().map_or(0, |p| p.len());
                for i in 0..len {
                    let mut norm = 0.0f32;
                    for (uk, hk) in us.iter_mut().zip(&hs) {
                        uk[i] *= hk[i];
                        norm += uk[i];
                    }
                    for uk in us.iter_mut() {
                        uk[i] = if norm > 0.0 { uk[i] / norm } else { 0.0 };
                    }
                }
                if !last {
                    return Vec::new();
                }
                // Centres from the spatial memberships (m = 2).
                let xs = &x[j * CHUNK..][..len];
                us.iter()
                    .map(|uk| {
                        let (mut num, mut den) = (0.0f64, 0.0f64);
                        for (w, v) in uk.iter().zip(xs) {
                            let w = (*w as f64) * (*w as f64);
                            num += w * *v as f64;
                            den += w;
                        }
                        (num, den)
                    })
                    .collect()
            })
            .collect();
        if last {
            for k in 0..c {
                // Chunk sums added in chunk order.
                let (num, den) = sums
                    .iter()
                    .fold((0.0, 0.0), |(a, b), s| (a + s[k].0, b + s[k].1));
                if den > 0.0 {
                    centres[k] = num / den;
                }
            }
        }
    }
    (u, centres)
}

/// Hard labels: the class of maximum membership per voxel (the first such
/// class on ties).
pub fn hard_labels(u: &Array4<f32>) -> Array3<u8> {
    let (c, nz, ny, nx) = u.dim();
    let n = nz * ny * nx;
    let mut best = vec![0u8; n];
    if c > 0 && n > 0 {
        let uf = flat(u);
        best.par_chunks_mut(CHUNK)
            .zip(plane_chunks_ref(&uf, n))
            .for_each(|(b, planes)| {
                for (i, bi) in b.iter_mut().enumerate() {
                    let mut top = planes[0][i];
                    for (k, p) in planes.iter().enumerate().skip(1) {
                        if p[i] > top {
                            top = p[i];
                            *bi = k as u8;
                        }
                    }
                }
            });
    }
    Array3::from_shape_vec((nz, ny, nx), best).unwrap_or_else(|_| Array3::zeros((nz, ny, nx)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn memberships_sum_to_one_and_favour_the_nearest() {
        let (mut u, mut d2) = (vec![0.0; 3], vec![0.0; 3]);
        memberships_with(0.45, &[0.1, 0.5, 0.9], &mut d2, &mut u);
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

    /// Per-voxel memberships, computed directly.
    fn direct(img: &Array3<f32>, centres: &[f64]) -> Vec<f32> {
        let (c, n) = (centres.len(), img.len());
        let mut out = vec![0.0f32; c * n];
        let (mut d2, mut m) = (vec![0.0; c], vec![0.0; c]);
        for (i, v) in img.iter().enumerate() {
            memberships_with(*v as f64, centres, &mut d2, &mut m);
            for k in 0..c {
                out[k * n + i] = m[k] as f32;
            }
        }
        out
    }

    #[test]
    fn membership_table_matches_per_voxel_memberships() {
        // Integer-valued (table) and fractional (per-voxel) volumes, both
        // longer than one work chunk.
        let int = Array3::from_shape_fn((5, 70, 90), |(z, y, x)| {
            ((z * 131 + y * 17 + x * 7) % 300) as f32 + 1000.0
        });
        assert!(integer_range(int.as_slice().unwrap()).is_some());
        let frac = int.mapv(|v| v * 0.001 + 0.0005);
        assert!(integer_range(frac.as_slice().unwrap()).is_none());
        for (img, centres) in [
            (&int, vec![1010.0, 1100.0, 1250.5]),
            (&frac, vec![1.01, 1.1, 1.2505]),
        ] {
            let (u, _) = classify(img, &centres, 0, Neighbourhood::Box);
            assert_eq!(u.as_slice().unwrap(), &direct(img, &centres)[..]);
        }
    }

    #[test]
    fn box_sum_matches_brute_force() {
        let dims = [4usize, 5, 6];
        let a = Array3::from_shape_fn((4, 5, 6), |(z, y, x)| ((z * 30 + y * 6 + x) % 7) as f32);
        let mut out = vec![0.0f32; a.len()];
        box3(a.as_slice().unwrap(), &mut out, dims);
        let clamp = |i: isize, n: usize| i.clamp(0, n as isize - 1) as usize;
        for ((z, y, x), _) in a.indexed_iter() {
            let mut s = 0.0;
            for dz in -1isize..=1 {
                for dy in -1isize..=1 {
                    for dx in -1isize..=1 {
                        s += a[[
                            clamp(z as isize + dz, 4),
                            clamp(y as isize + dy, 5),
                            clamp(x as isize + dx, 6),
                        ]];
                    }
                }
            }
            assert_eq!(out[(z * 5 + y) * 6 + x], s, "at {z},{y},{x}");
        }
    }

    #[test]
    fn spatial_term_removes_isolated_noise() {
        let mut img = Array3::<f32>::from_elem((5, 5, 5), 0.0);
        img[[2, 2, 2]] = 0.6; // a lone voxel nearer the bright class
        let (u, _) = classify(&img, &[0.0, 1.0], 0, Neighbourhood::Box);
        assert_eq!(hard_labels(&u)[[2, 2, 2]], 1);
        let (u, _) = classify(&img, &[0.0, 1.0], 1, Neighbourhood::Box);
        assert_eq!(hard_labels(&u)[[2, 2, 2]], 0);
        // The edge-aware sum too: the lone voxel is equally unlike all its
        // neighbours, so they vote with equal weights.
        let edge = Neighbourhood::Edge { sigma: 0.1 };
        let (u, _) = classify(&img, &[0.0, 1.0], 1, edge);
        assert_eq!(hard_labels(&u)[[2, 2, 2]], 0);
    }

    #[test]
    fn edge_aware_term_keeps_a_one_voxel_sheet_that_the_box_erases() {
        // A bright sheet one voxel thick, slightly noisy, in a dark block:
        // each sheet voxel has 8 sheet neighbours of 26, so the box sum
        // loses most of the sheet (all but some border voxels).
        let mut img = Array3::<f32>::zeros((9, 9, 9));
        let mut rng = crate::phantom::Rng::new(3);
        for v in img.iter_mut() {
            *v = (0.05 * rng.normal_pair().0) as f32;
        }
        for y in 0..9 {
            for x in 0..9 {
                img[[4, y, x]] += 0.7;
            }
        }
        let centres = [0.0, 1.0];
        let sheet = |u: &Array4<f32>| {
            let l = hard_labels(u);
            (0..9)
                .flat_map(|y| (0..9).map(move |x| (y, x)))
                .filter(|&(y, x)| l[[4, y, x]] == 1)
                .count()
        };
        let (u, _) = classify(&img, &centres, 0, Neighbourhood::Box);
        assert_eq!(sheet(&u), 81);
        let (u, _) = classify(&img, &centres, 2, Neighbourhood::Box);
        assert!(sheet(&u) < 27, "box kept {}", sheet(&u));
        let sigma = edge_sigma(&img, &centres);
        assert!((0.1..0.3).contains(&sigma), "{sigma}");
        let (u, _) = classify(&img, &centres, 2, Neighbourhood::Edge { sigma });
        assert_eq!(sheet(&u), 81);
    }

    #[test]
    fn noise_sigma_of_gaussian_noise() {
        let mut img = Array3::<f32>::zeros((20, 20, 50));
        let mut rng = crate::phantom::Rng::new(5);
        for v in img.iter_mut() {
            *v = (1.0 + 0.1 * rng.normal_pair().0) as f32;
        }
        let s = noise_sigma(&img, 0.0);
        assert!((s - 0.1).abs() < 0.005, "{s}");
    }
}
