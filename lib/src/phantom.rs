//! Built-in stand-in data: an MRI-like muscle stack and a chair mesh.
//!
//! The muscle phantom stands in for the paper's anconeus data set (Visible
//! Human, 71 slices of 140x220). Geometry is defined in millimetres on a
//! grid of 0.33 mm x 0.33 mm in-plane and 1 mm slices (Visible Human-like);
//! `scale` shrinks the voxel count (the physical object stays the same, the
//! voxels grow), so tests can use a small but equivalent phantom.
//!
//! Tissues (T1-like intensities, full scale 1): air background, skin,
//! subcutaneous fat, the surrounding muscle tissue (the touching neighbour
//! of the target, a different but close intensity), the target muscle (an
//! elongated, tapering, slightly curved and twisted rounded-triangle
//! prism running from the humeral epicondyle down to the ulna), and two
//! bones with a dark cortex and bright marrow. The image is formed by
//! supersampled partial volume, a Gaussian point-spread blur, a smooth
//! multiplicative bias field and Rician noise, all deterministic from the
//! seed.

use ndarray::Array3;

use crate::geom::hex;
use crate::model::Labels;

/// Tissue labels of the ground truth.
pub mod tissue {
    pub const AIR: u8 = 0;
    pub const CORTEX: u8 = 1;
    pub const NEIGHBOUR: u8 = 2;
    pub const TARGET: u8 = 3;
    pub const SKIN: u8 = 4;
    pub const MARROW: u8 = 5;
    pub const FAT: u8 = 6;
    pub const COUNT: usize = 7;
    pub const NAMES: [&str; COUNT] = [
        "air",
        "cortex",
        "neighbour muscle",
        "target muscle",
        "skin",
        "marrow",
        "fat",
    ];
    /// Mean intensity per tissue (full scale 1).
    pub const INTENSITY: [f32; COUNT] = [0.02, 0.08, 0.34, 0.55, 0.60, 0.84, 0.90];
}

/// Settings of the muscle phantom.
#[derive(Debug, Clone, PartialEq)]
pub struct MuscleSettings {
    /// Voxel counts (nx, ny, nz); the default is the paper's 140x220x71.
    pub dims: [usize; 3],
    /// Rician noise standard deviation, in full-scale units.
    pub noise: f64,
    /// Peak-to-peak amplitude of the multiplicative bias field (0.2 = +-10%).
    pub bias: f64,
    /// Point-spread blur sigma in millimetres (x/y, z).
    pub blur_mm: [f64; 2],
    pub seed: u64,
    /// Add thin sheets and tubes to the target ([`in_thin_part`]).
    pub thin: bool,
}

/// Full-resolution grid and its spacing (metres).
pub const FULL_DIMS: [usize; 3] = [140, 220, 71];
pub const FULL_SPACING: [f64; 3] = [0.33e-3, 0.33e-3, 1.0e-3];

impl Default for MuscleSettings {
    fn default() -> Self {
        MuscleSettings {
            dims: FULL_DIMS,
            noise: 0.03,
            bias: 0.2,
            blur_mm: [0.3, 0.6],
            seed: 1,
            thin: false,
        }
    }
}

impl MuscleSettings {
    /// The default phantom with the voxel count reduced by `1/scale` per axis.
    pub fn scaled(scale: f64) -> Self {
        let dims = FULL_DIMS.map(|n| ((n as f64 / scale).round() as usize).max(4));
        MuscleSettings {
            dims,
            ..Default::default()
        }
    }

    /// Voxel size (x, y, z) in metres: the full field of view over `dims`.
    pub fn spacing(&self) -> [f64; 3] {
        let mut s = [0.0; 3];
        for a in 0..3 {
            s[a] = FULL_SPACING[a] * FULL_DIMS[a] as f64 / self.dims[a] as f64;
        }
        s
    }
}

/// The muscle phantom: image (and ground truth) in memory.
#[derive(Debug, Clone)]
pub struct MusclePhantom {
    /// Ground truth: `intensity` = the noisy image, `labels` = tissue
    /// (see [`tissue`]), `mask` = the target muscle, method "phantom".
    pub truth: Labels,
    /// The seed voxel (x, y, z indices) inside the target muscle.
    pub seed_voxel: [usize; 3],
}

// ---------------------------------------------------------------------------
// Deterministic random numbers (SplitMix64: tiny, seedable, platform independent)

/// SplitMix64 generator.
#[derive(Debug, Clone)]
pub struct Rng(u64);

impl Rng {
    pub fn new(seed: u64) -> Self {
        Rng(seed ^ 0x5DEE_CE66_D1CE_4E5B)
    }
    pub fn next_u64(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    /// Uniform in [0, 1).
    pub fn uniform(&mut self) -> f64 {
        (self.next_u64() >> 11) as f64 * (1.0 / (1u64 << 53) as f64)
    }
    /// Two independent standard normals (Box-Muller).
    pub fn normal_pair(&mut self) -> (f64, f64) {
        let u1 = 1.0 - self.uniform();
        let u2 = self.uniform();
        let r = (-2.0 * u1.ln()).sqrt();
        let t = std::f64::consts::TAU * u2;
        (r * t.cos(), r * t.sin())
    }
}

// ---------------------------------------------------------------------------
// Geometry (millimetres)

/// Field of view in mm.
fn fov_mm() -> [f64; 3] {
    [0.0, 1.0, 2.0].map(|a: f64| FULL_SPACING[a as usize] * FULL_DIMS[a as usize] as f64 * 1e3)
}

/// Signed distance from p to a triangle (negative inside), 2-D.
fn triangle_sd(p: [f64; 2], v: &[[f64; 2]; 3]) -> f64 {
    let mut d = f64::INFINITY;
    let mut inside = true;
    // Orientation-independent: inside when all edge cross products agree.
    let mut sign = 0.0;
    for i in 0..3 {
        let a = v[i];
        let b = v[(i + 1) % 3];
        let e = [b[0] - a[0], b[1] - a[1]];
        let w = [p[0] - a[0], p[1] - a[1]];
        let t = ((w[0] * e[0] + w[1] * e[1]) / (e[0] * e[0] + e[1] * e[1])).clamp(0.0, 1.0);
        let q = [w[0] - e[0] * t, w[1] - e[1] * t];
        d = d.min((q[0] * q[0] + q[1] * q[1]).sqrt());
        let c = e[0] * w[1] - e[1] * w[0];
        if sign == 0.0 {
            sign = c.signum();
        } else if c * sign < 0.0 {
            inside = false;
        }
    }
    if inside {
        -d
    } else {
        d
    }
}

/// The target's ulnar and epicondylar ends (z, mm).
const TARGET_Z: [f64; 2] = [3.0, 68.0];

/// The target's cross-section at height z mm: centre (x, y), circumradius
/// and rotation (rad) of its rounded triangle; None beyond its ends.
fn target_section(z: f64) -> Option<([f64; 2], f64, f64)> {
    const R0: f64 = 14.0; // circumradius at the ulnar end, mm
    const R1: f64 = 7.2; // taper
    let [z0, z1] = TARGET_Z;
    if !(z0..=z1).contains(&z) {
        return None;
    }
    let t = (z - z0) / (z1 - z0);
    // Slightly curved centreline.
    let cx = 23.0 + 2.0 * t - 2.0 * (std::f64::consts::PI * t).sin();
    let cy = 52.0 - 4.0 * t;
    // Tapering circumradius and a slow twist.
    Some(([cx, cy], R0 - R1 * t, 0.25 + 0.5 * t))
}

/// Target muscle: a rounded triangle whose centre, size and orientation
/// vary smoothly along z (tendon-narrow at the epicondyle, broad at the
/// ulna). Returns true when (x,y,z) mm is inside.
fn in_target(x: f64, y: f64, z: f64) -> bool {
    let Some(([cx, cy], r, rot)) = target_section(z) else {
        return false;
    };
    let [z0, z1] = TARGET_Z;
    // Flattened triangle: thinner in y (towards the skin).
    let mut v = [[0.0; 2]; 3];
    for (k, vk) in v.iter_mut().enumerate() {
        let a = rot + std::f64::consts::TAU * k as f64 / 3.0;
        let (ux, uy) = (a.cos() * r, a.sin() * r * 0.85);
        *vk = [cx + ux, cy + uy];
    }
    // Round ends so the muscle tapers into its attachments.
    let end = ((z - z0).min(z1 - z) / 4.0).min(1.0);
    let round = 1.5;
    triangle_sd([x, y], &v) <= round * end - (1.0 - end) * 2.0
}

/// Thin parts of the target (the `thin` phantom): six sheets 0.8 mm thick
/// (2.4 voxels in-plane at full resolution) that leave the muscle between
/// and at its corners and reach 6 mm beyond its circumradius, twisting
/// with it, over the middle 45 mm of its length; every other one ends in
/// a tube 1.2 mm across along z. Like the aponeuroses and tendon sheets of
/// a real muscle, they are thinner than vx-segment's opening.
fn in_thin_part(x: f64, y: f64, z: f64) -> bool {
    const SHEET_MM: f64 = 0.8;
    const REACH_MM: f64 = 6.0;
    const TUBE_MM: f64 = 1.2;
    let Some(([cx, cy], r, rot)) = target_section(z) else {
        return false;
    };
    let mid = 0.5 * (TARGET_Z[0] + TARGET_Z[1]);
    if (z - mid).abs() > 22.5 {
        return false;
    }
    let (px, py) = (x - cx, y - cy);
    (0..6).any(|k| {
        let a = rot + std::f64::consts::TAU * (k as f64 + 0.25) / 6.0;
        let (ux, uy) = (a.cos(), a.sin());
        let along = px * ux + py * uy;
        let across = (-px * uy + py * ux).abs();
        let end = r + REACH_MM;
        let sheet = (0.0..=end).contains(&along) && across <= 0.5 * SHEET_MM;
        let tube = k % 2 == 0 && (along - end).hypot(across) <= 0.5 * TUBE_MM;
        sheet || tube
    })
}

/// Bone at (x,y,z) mm: Some(true) = cortex, Some(false) = marrow.
fn in_bone(x: f64, y: f64, z: f64) -> Option<bool> {
    // Ulna: a slightly oblique cylinder along z.
    let (ux, uy) = (13.0 + 0.03 * z, 40.0 - 0.02 * z);
    let du = ((x - ux).powi(2) + (y - uy).powi(2)).sqrt();
    if du <= 6.5 {
        return Some(du > 4.5);
    }
    // Humeral epicondyle: an ellipsoidal cap in the upper slices.
    let (hx, hy, hz) = (30.0, 44.0, 78.0);
    let s = ((x - hx) / 8.0).powi(2) + ((y - hy) / 9.0).powi(2) + ((z - hz) / 22.0).powi(2);
    if s <= 1.0 {
        return Some(s > 0.55);
    }
    None
}

/// Tissue at (x,y,z) mm; `thin` adds the target's thin parts.
fn tissue_at(x: f64, y: f64, z: f64, thin: bool) -> u8 {
    let [fx, fy, _] = fov_mm();
    let (cx, cy) = (fx * 0.5, fy * 0.5);
    let e = ((x - cx) / 21.5).powi(2) + ((y - cy) / 34.5).powi(2);
    if e > 1.0 {
        return tissue::AIR;
    }
    let e = e.sqrt();
    // Skin about 0.8 mm, fat about 4 mm (in radial fraction terms).
    if e > 0.97 {
        return tissue::SKIN;
    }
    if let Some(cortex) = in_bone(x, y, z) {
        return if cortex {
            tissue::CORTEX
        } else {
            tissue::MARROW
        };
    }
    if in_target(x, y, z) {
        return tissue::TARGET;
    }
    if e > 0.82 {
        return tissue::FAT;
    }
    // The thin parts replace only the surrounding muscle.
    if thin && in_thin_part(x, y, z) {
        return tissue::TARGET;
    }
    tissue::NEIGHBOUR
}

// ---------------------------------------------------------------------------
// Image formation

/// 1-D Gaussian kernel with sigma in voxels (identity for tiny sigma).
fn gaussian_kernel(sigma: f64) -> Vec<f32> {
    if sigma < 0.05 {
        return vec![1.0];
    }
    let r = (3.0 * sigma).ceil() as isize;
    let mut k: Vec<f32> = (-r..=r)
        .map(|i| (-(i * i) as f64 / (2.0 * sigma * sigma)).exp() as f32)
        .collect();
    let s: f32 = k.iter().sum();
    k.iter_mut().for_each(|v| *v /= s);
    k
}

/// Separable convolution along `axis` (0 = z, 1 = y, 2 = x) with clamped edges.
pub fn convolve_axis(a: &Array3<f32>, axis: usize, k: &[f32]) -> Array3<f32> {
    if k.len() == 1 {
        return a.clone();
    }
    let r = (k.len() / 2) as isize;
    let dim = a.dim();
    let n = [dim.0, dim.1, dim.2][axis] as isize;
    Array3::from_shape_fn(dim, |(z, y, x)| {
        let mut idx = [z as isize, y as isize, x as isize];
        let c = idx[axis];
        let mut s = 0.0;
        for (j, kv) in k.iter().enumerate() {
            idx[axis] = (c + j as isize - r).clamp(0, n - 1);
            s += kv * a[[idx[0] as usize, idx[1] as usize, idx[2] as usize]];
        }
        s
    })
}

/// Generate the muscle phantom.
pub fn muscle(settings: &MuscleSettings) -> MusclePhantom {
    let [nx, ny, nz] = settings.dims;
    let sp = settings.spacing();
    let h = sp.map(|s| s * 1e3); // mm
                                 // Supersample each voxel 3x3 in-plane and 3 through the slice.
    const SS: usize = 3;
    let offsets: Vec<f64> = (0..SS).map(|i| (i as f64 + 0.5) / SS as f64).collect();
    let mut labels = Array3::<u8>::zeros((nz, ny, nx));
    let mut clean = Array3::<f32>::zeros((nz, ny, nx));
    let mut target_frac = Array3::<f32>::zeros((nz, ny, nx));
    let total = (SS * SS * SS) as f32;
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                let mut counts = [0u16; tissue::COUNT];
                // Target samples of the muscle's body, without its thin
                // parts: the seed is picked from these.
                let mut body = 0u16;
                for oz in &offsets {
                    for oy in &offsets {
                        for ox in &offsets {
                            let p = [
                                (i as f64 + ox) * h[0],
                                (j as f64 + oy) * h[1],
                                (k as f64 + oz) * h[2],
                            ];
                            let t = tissue_at(p[0], p[1], p[2], settings.thin);
                            counts[t as usize] += 1;
                            if t == tissue::TARGET
                                && (!settings.thin || in_target(p[0], p[1], p[2]))
                            {
                                body += 1;
                            }
                        }
                    }
                }
                let mut v = 0.0;
                for (t, c) in counts.iter().enumerate() {
                    v += tissue::INTENSITY[t] * *c as f32;
                }
                clean[[k, j, i]] = v / total;
                target_frac[[k, j, i]] = body as f32 / total;
                // Ground truth: the majority tissue of the voxel.
                let (best, _) = counts
                    .iter()
                    .enumerate()
                    .max_by_key(|(t, c)| (**c, usize::MAX - *t))
                    .unwrap_or((0, &0));
                labels[[k, j, i]] = best as u8;
            }
        }
    }
    // Point-spread blur.
    let mut img = clean;
    img = convolve_axis(&img, 2, &gaussian_kernel(settings.blur_mm[0] / h[0]));
    img = convolve_axis(&img, 1, &gaussian_kernel(settings.blur_mm[0] / h[1]));
    img = convolve_axis(&img, 0, &gaussian_kernel(settings.blur_mm[1] / h[2]));
    // Smooth multiplicative bias field: a low-order product of cosines
    // whose phases come from the seed.
    let mut rng = Rng::new(settings.seed);
    let ph: Vec<f64> = (0..3)
        .map(|_| rng.uniform() * std::f64::consts::TAU)
        .collect();
    let [fx, fy, fz] = fov_mm();
    let amp = 0.5 * settings.bias;
    let mut field = Array3::<f32>::ones(img.dim());
    for (((k, j, i), v), f) in img.indexed_iter_mut().zip(field.iter_mut()) {
        let (x, y, z) = (
            (i as f64 + 0.5) * h[0] / fx,
            (j as f64 + 0.5) * h[1] / fy,
            (k as f64 + 0.5) * h[2] / fz,
        );
        let b = ((std::f64::consts::PI * x + ph[0]).cos() * 0.5
            + (std::f64::consts::PI * y + ph[1]).cos() * 0.35
            + (std::f64::consts::PI * z + ph[2]).cos() * 0.15)
            * amp;
        *f = (1.0 + b) as f32;
        *v *= *f;
    }
    // Rician noise: magnitude of a complex signal with Gaussian noise in
    // both channels.
    let sigma = settings.noise;
    if sigma > 0.0 {
        for v in img.iter_mut() {
            let (a, b) = rng.normal_pair();
            let re = *v as f64 + sigma * a;
            let im = sigma * b;
            *v = (re * re + im * im).sqrt() as f32;
        }
    }
    let mask = labels.mapv(|t| u8::from(t == tissue::TARGET));
    // Seed: the voxel with the largest target fraction nearest the middle slice.
    let mut seed_voxel = [0usize; 3];
    let mut best = (-1.0f32, usize::MAX);
    for ((k, j, i), f) in target_frac.indexed_iter() {
        let dz = k.abs_diff(nz / 2);
        if *f > best.0 || (*f == best.0 && dz < best.1) {
            best = (*f, dz);
            seed_voxel = [i, j, k];
        }
    }
    let truth = Labels {
        intensity: img,
        labels,
        mask,
        membership: None,
        // The truth keeps the field it multiplied in, for checking a fit.
        bias_field: (settings.bias > 0.0).then_some(field),
        spacing: sp,
        origin: [0.0; 3],
        affine: crate::geom::affine::grid(sp, [0.0; 3]),
        label_names: Vec::new(),
        thresholds: Vec::new(),
        method: "phantom".into(),
    };
    MusclePhantom { truth, seed_voxel }
}

/// Convert an image of full-scale-1 intensities to 16-bit PNG levels.
pub const PNG_SCALE: f32 = 40000.0;

// ---------------------------------------------------------------------------
// Chair

/// A triangle mesh: vertices in metres, triangles as vertex indices
/// (counter-clockwise seen from outside).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Mesh {
    pub vertices: Vec<[f64; 3]>,
    pub triangles: Vec<[u32; 3]>,
}

impl Mesh {
    /// Append a closed axis-aligned box [lo, hi] with outward-facing triangles.
    pub fn add_box(&mut self, lo: [f64; 3], hi: [f64; 3]) {
        let base = self.vertices.len() as u32;
        for c in hex::CORNERS {
            let p = [0, 1, 2].map(|a| if c[a] == 0 { lo[a] } else { hi[a] });
            self.vertices.push(p);
        }
        for q in hex::FACES.map(|q| q.map(|c| base + c as u32)) {
            self.triangles.push([q[0], q[1], q[2]]);
            self.triangles.push([q[0], q[2], q[3]]);
        }
    }
}

/// Chair design unit (metres): the default voxelization resolution makes
/// one voxel exactly one unit.
pub const CHAIR_UNIT: f64 = 0.045;
/// Default voxelization resolution: the chair is 21 units tall.
pub const CHAIR_RESOLUTION: usize = 21;

/// A chair in metres, z up: seat 9x9 units 2 thick at 9 units height, four
/// 2x2 legs, a 9x2 backrest rising 10 units above the seat (0.945 m tall
/// in all). Separate closed boxes that touch face to face, so the
/// enclosed region is their union.
pub fn chair() -> Mesh {
    let u = CHAIR_UNIT;
    let b = |lo: [f64; 3], hi: [f64; 3]| (lo.map(|v| v * u), hi.map(|v| v * u));
    let mut parts = Vec::new();
    for (x, y) in [(0.0, 0.0), (7.0, 0.0), (0.0, 7.0), (7.0, 7.0)] {
        parts.push(b([x, y, 0.0], [x + 2.0, y + 2.0, 9.0]));
    }
    parts.push(b([0.0, 0.0, 9.0], [9.0, 9.0, 11.0]));
    parts.push(b([0.0, 7.0, 11.0], [9.0, 9.0, 21.0]));
    let mut m = Mesh::default();
    for (lo, hi) in parts {
        m.add_box(lo, hi);
    }
    m
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn rng_is_deterministic_and_uniform() {
        let mut a = Rng::new(7);
        let mut b = Rng::new(7);
        let xs: Vec<f64> = (0..10_000).map(|_| a.uniform()).collect();
        let ys: Vec<f64> = (0..10_000).map(|_| b.uniform()).collect();
        assert_eq!(xs, ys);
        let mean = xs.iter().sum::<f64>() / xs.len() as f64;
        assert!((mean - 0.5).abs() < 0.01, "{mean}");
        let mut c = Rng::new(8);
        assert_ne!(c.uniform(), xs[0]);
    }

    #[test]
    fn triangle_signed_distance() {
        let v = [[0.0, 0.0], [4.0, 0.0], [0.0, 4.0]];
        assert!((triangle_sd([1.0, 1.0], &v) + 1.0).abs() < 1e-12);
        assert!((triangle_sd([-2.0, 1.0], &v) - 2.0).abs() < 1e-12);
    }

    #[test]
    fn small_phantom_is_deterministic_and_has_all_tissues() {
        let s = MuscleSettings::scaled(4.0);
        let a = muscle(&s);
        let b = muscle(&s);
        assert_eq!(a.truth.intensity, b.truth.intensity);
        let mut present = [false; tissue::COUNT];
        a.truth
            .labels
            .iter()
            .for_each(|&t| present[t as usize] = true);
        assert!(present.iter().all(|p| *p), "{present:?}");
        let [x, y, z] = a.seed_voxel;
        assert_eq!(a.truth.mask[[z, y, x]], 1);
    }

    /// The paper's Table 1 for the full phantom: the target's voxels per
    /// mip-map level (fill 0.5) shrink by about 8 a level, from about 120k
    /// scan voxels, and the target is exactly the target tissue.
    #[test]
    fn table1_counts_of_the_full_phantom() {
        let mut voxels = Vec::new();
        let p = muscle(&MuscleSettings::default());
        let m = &p.truth.mask;
        let (nz, ny, nx) = m.dim();
        for s in [1usize, 2, 4, 8, 16] {
            let (cz, cy, cx) = (nz.div_ceil(s), ny.div_ceil(s), nx.div_ceil(s));
            let mut occ = Array3::<u8>::zeros((cz, cy, cx));
            for ((k, j, i), o) in occ.indexed_iter_mut() {
                let mut c = 0;
                for z in k * s..((k + 1) * s).min(nz) {
                    for y in j * s..((j + 1) * s).min(ny) {
                        for x in i * s..((i + 1) * s).min(nx) {
                            c += m[[z, y, x]] as usize;
                        }
                    }
                }
                *o = u8::from(2 * c >= s * s * s);
            }
            let v = occ.iter().filter(|v| **v != 0).count();
            assert!(crate::voxelize::corner_count(&occ) > v, "level {s}");
            voxels.push(v);
        }
        let counts: Vec<usize> = (0..tissue::COUNT as u8)
            .map(|t| p.truth.labels.iter().filter(|l| **l == t).count())
            .collect();
        assert_eq!(voxels[0], counts[tissue::TARGET as usize]);
        assert!((100_000..140_000).contains(&voxels[0]), "{voxels:?}");
        for w in voxels.windows(2) {
            let ratio = w[0] as f64 / w[1] as f64;
            assert!((6.0..10.0).contains(&ratio), "{voxels:?}");
        }
    }
}
