//! Voxelization of a triangle mesh (paper section 4: the voxelized chair).
//!
//! Inside test: ray parity voted over the three axis directions. For each
//! axis, a ray through every voxel-centre column of the grid is intersected
//! with the triangles whose projection covers it; the crossings sorted
//! along the ray switch inside/outside. A voxel is inside when at least
//! two of the three rays agree. For a closed mesh every direction gives the
//! exact answer; a small hole or a flipped triangle spoils only the rays
//! that pass through it, which the other two directions outvote, and
//! parity does not depend on orientation. Rays are offset by a tiny
//! irrational fraction of a voxel so they miss mesh edges and vertices
//! that lie on grid planes (every shared edge is then crossed once).

use crate::advice::{Failure, Setting};
use anyhow::{bail, Result};
use ndarray::Array3;
use rayon::prelude::*;

use crate::model::Labels;
use crate::phantom::Mesh;

/// Grid size choice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Grid {
    /// Voxel edge length in metres.
    VoxelSize(f64),
    /// Voxels along the longest side of the bounding box.
    Resolution(usize),
}

/// Check a mesh for use: at least one triangle, finite vertices, indices in range.
pub fn validate(mesh: &Mesh) -> Result<()> {
    if mesh.triangles.is_empty() {
        bail!("the mesh has no triangles");
    }
    if let Some((i, v)) = mesh
        .vertices
        .iter()
        .enumerate()
        .find(|(_, v)| v.iter().any(|c| !c.is_finite()))
    {
        bail!("vertex {} is not finite: {v:?}", i + 1);
    }
    let n = mesh.vertices.len();
    if let Some((t, tri)) = mesh
        .triangles
        .iter()
        .enumerate()
        .find(|(_, t)| t.iter().any(|&i| i as usize >= n))
    {
        bail!(
            "triangle {} refers to vertex {:?} but the mesh has {n} vertices",
            t + 1,
            tri
        );
    }
    Ok(())
}

/// Enclosed volume by the divergence theorem (exact for a closed,
/// consistently oriented mesh; the sign tells the orientation).
pub fn mesh_volume(mesh: &Mesh) -> f64 {
    let mut v = 0.0;
    for t in &mesh.triangles {
        let [a, b, c] = t.map(|i| mesh.vertices[i as usize]);
        v += a[0] * (b[1] * c[2] - b[2] * c[1]) - a[1] * (b[0] * c[2] - b[2] * c[0])
            + a[2] * (b[0] * c[1] - b[1] * c[0]);
    }
    v / 6.0
}

/// Parity along one axis: `counts[z][y][x]` += 1 for voxels inside.
fn parity_axis(
    mesh: &Mesh,
    origin: [f64; 3],
    h: f64,
    dims: [usize; 3],
    axis: usize,
    counts: &mut Array3<u8>,
) {
    // Ray direction `axis`; (u, v) are the other two axes.
    let (ua, va) = ((axis + 1) % 3, (axis + 2) % 3);
    let (nu, nv, nw) = (dims[ua], dims[va], dims[axis]);
    // Irrational sub-voxel offsets keep rays off grid-aligned edges.
    let (eu, ev) = (
        h * 1.234_567e-5 * std::f64::consts::SQRT_2,
        h * 2.345_678e-5 * 3f64.sqrt(),
    );
    let ray_u = |i: usize| origin[ua] + (i as f64 + 0.5) * h + eu;
    let ray_v = |j: usize| origin[va] + (j as f64 + 0.5) * h + ev;
    // Bin triangles into column rows (by v) for parallel processing.
    let mut rows: Vec<Vec<u32>> = vec![Vec::new(); nv];
    for (t, tri) in mesh.triangles.iter().enumerate() {
        let p = tri.map(|i| mesh.vertices[i as usize]);
        let (vmin, vmax) = (
            p[0][va].min(p[1][va]).min(p[2][va]),
            p[0][va].max(p[1][va]).max(p[2][va]),
        );
        let j0 = (((vmin - origin[va]) / h - 0.5).floor().max(0.0)) as usize;
        let j1 =
            (((vmax - origin[va]) / h - 0.5).ceil().max(0.0) as usize).min(nv.saturating_sub(1));
        for row in rows.iter_mut().take(j1 + 1).skip(j0) {
            row.push(t as u32);
        }
    }
    let inside_rows: Vec<Vec<(usize, usize, usize)>> = rows
        .par_iter()
        .enumerate()
        .map(|(j, tris)| {
            let rv = ray_v(j);
            let mut hits: Vec<Vec<f64>> = vec![Vec::new(); nu];
            for &t in tris {
                let p = mesh.triangles[t as usize].map(|i| mesh.vertices[i as usize]);
                let q = p.map(|x| [x[ua], x[va], x[axis]]);
                let (umin, umax) = (
                    q[0][0].min(q[1][0]).min(q[2][0]),
                    q[0][0].max(q[1][0]).max(q[2][0]),
                );
                let i0 = (((umin - origin[ua]) / h - 0.5).floor().max(0.0)) as usize;
                let i1 = (((umax - origin[ua]) / h - 0.5).ceil().max(0.0) as usize)
                    .min(nu.saturating_sub(1));
                for (i, hit) in hits.iter_mut().enumerate().take(i1 + 1).skip(i0) {
                    let (ru, rvv) = (ray_u(i), rv);
                    // 2-D edge functions of the projected triangle.
                    let e = |a: [f64; 3], b: [f64; 3]| {
                        (b[0] - a[0]) * (rvv - a[1]) - (b[1] - a[1]) * (ru - a[0])
                    };
                    let (w0, w1, w2) = (e(q[1], q[2]), e(q[2], q[0]), e(q[0], q[1]));
                    let inside =
                        (w0 > 0.0 && w1 > 0.0 && w2 > 0.0) || (w0 < 0.0 && w1 < 0.0 && w2 < 0.0);
                    if inside {
                        let s = w0 + w1 + w2;
                        let depth = (w0 * q[0][2] + w1 * q[1][2] + w2 * q[2][2]) / s;
                        hit.push(depth);
                    }
                }
            }
            let mut out = Vec::new();
            for (i, hit) in hits.iter_mut().enumerate() {
                if hit.len() < 2 {
                    continue;
                }
                hit.sort_by(|a, b| a.total_cmp(b));
                // Pairs of crossings bound inside intervals.
                for pair in hit.chunks_exact(2) {
                    let k0 = ((pair[0] - origin[axis]) / h - 0.5).ceil().max(0.0) as usize;
                    let k1f = ((pair[1] - origin[axis]) / h - 0.5).floor();
                    if k1f < 0.0 {
                        continue;
                    }
                    let k1 = (k1f as usize).min(nw.saturating_sub(1));
                    if k0 <= k1 {
                        out.push((i, k0, k1));
                    }
                }
            }
            out
        })
        .collect();
    for (j, spans) in inside_rows.iter().enumerate() {
        for &(i, k0, k1) in spans {
            for k in k0..=k1 {
                let mut idx = [0usize; 3];
                idx[ua] = i;
                idx[va] = j;
                idx[axis] = k;
                counts[[idx[2], idx[1], idx[0]]] += 1;
            }
        }
    }
}

/// Grid origin, voxel size and dims (x,y,z) for the mesh's bounding box
/// padded by one voxel on every side.
pub fn grid_for(mesh: &Mesh, grid: Grid) -> Result<([f64; 3], f64, [usize; 3])> {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for t in &mesh.triangles {
        for &i in t {
            let v = mesh.vertices[i as usize];
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
    }
    let longest = (0..3).map(|a| hi[a] - lo[a]).fold(0.0, f64::max);
    if longest <= 0.0 || !longest.is_finite() {
        bail!("the mesh has zero extent");
    }
    let h = match grid {
        Grid::VoxelSize(h) => {
            if !(h.is_finite() && h > 0.0) {
                bail!(Failure::of(
                    "voxel_size",
                    format!(": expected a positive length in metres, found {h}")
                ));
            }
            h
        }
        Grid::Resolution(n) => {
            if n == 0 {
                bail!(Failure::of(
                    "resolution",
                    ": expected at least 1 voxel, found 0"
                ));
            }
            longest / n as f64
        }
    };
    let mut dims = [0usize; 3];
    let mut origin = [0.0; 3];
    for a in 0..3 {
        let n = ((hi[a] - lo[a]) / h - 1e-9).ceil().max(1.0) as usize;
        // The low face on a voxel boundary (one voxel of padding): a box
        // of length L then holds round(L/h) voxel centres, unbiased.
        origin[a] = lo[a] - h;
        dims[a] = n + 2;
    }
    let total = dims.iter().map(|&d| d as f64).product::<f64>();
    if total > 2e9 {
        bail!(Failure::new(format!(
            "the grid of {}x{}x{} voxels is too large (choose a coarser ",
            dims[0], dims[1], dims[2]
        ))
        .setting(Setting::Field("voxel_size"))
        .text(" or ")
        .setting(Setting::Field("resolution"))
        .text(")"));
    }
    Ok((origin, h, dims))
}

/// Voxelize a mesh into the labels schema: mask = inside, labels = mask,
/// intensity = 1 inside.
pub fn voxelize(mesh: &Mesh, grid: Grid) -> Result<Labels> {
    validate(mesh)?;
    let (origin, h, dims) = grid_for(mesh, grid)?;
    let mut counts = Array3::<u8>::zeros((dims[2], dims[1], dims[0]));
    for axis in 0..3 {
        parity_axis(mesh, origin, h, dims, axis, &mut counts);
    }
    let mask = counts.mapv(|c| u8::from(c >= 2));
    if mask.iter().all(|v| *v == 0) {
        bail!(
            Failure::new("no voxel centre lies inside the mesh (is it closed? try a finer ")
                .setting(Setting::Field("resolution"))
                .text(")")
        );
    }
    Ok(Labels {
        intensity: mask.mapv(f32::from),
        labels: mask.clone(),
        mask,
        membership: None,
        bias_field: None,
        spacing: [h; 3],
        origin,
        affine: crate::geom::affine::grid([h; 3], origin),
        label_names: Vec::new(),
        thresholds: Vec::new(),
        method: "voxelize".into(),
    })
}

/// Number of distinct voxel corners of a mask (the lattice's node count).
pub fn corner_count(mask: &Array3<u8>) -> usize {
    let (nz, ny, nx) = mask.dim();
    let mut corner = Array3::<u8>::zeros((nz + 1, ny + 1, nx + 1));
    for ((z, y, x), v) in mask.indexed_iter() {
        if *v != 0 {
            for c in 0..8 {
                corner[[z + (c >> 2), y + ((c >> 1) & 1), x + (c & 1)]] = 1;
            }
        }
    }
    corner.iter().filter(|v| **v != 0).count()
}

/// Meshes with known volume for tests and benchmarks.
pub mod shapes {
    use crate::phantom::Mesh;
    use std::f64::consts::{PI, TAU};

    /// A UV sphere of radius r with `n` segments around and n/2 rings.
    pub fn sphere(r: f64, n: usize) -> Mesh {
        let rings = (n / 2).max(2);
        let mut m = Mesh::default();
        m.vertices.push([0.0, 0.0, r]);
        for i in 1..rings {
            let th = PI * i as f64 / rings as f64;
            for j in 0..n {
                let ph = TAU * j as f64 / n as f64;
                m.vertices.push([
                    r * th.sin() * ph.cos(),
                    r * th.sin() * ph.sin(),
                    r * th.cos(),
                ]);
            }
        }
        m.vertices.push([0.0, 0.0, -r]);
        let bottom = m.vertices.len() as u32 - 1;
        let ring = |i: usize, j: usize| (1 + (i - 1) * n + j % n) as u32;
        for j in 0..n {
            m.triangles.push([0, ring(1, j), ring(1, j + 1)]);
            m.triangles
                .push([bottom, ring(rings - 1, j + 1), ring(rings - 1, j)]);
        }
        for i in 1..rings - 1 {
            for j in 0..n {
                let (a, b, c, d) = (
                    ring(i, j),
                    ring(i, j + 1),
                    ring(i + 1, j),
                    ring(i + 1, j + 1),
                );
                m.triangles.push([a, c, d]);
                m.triangles.push([a, d, b]);
            }
        }
        m
    }

    /// A torus around z: major radius `big`, tube radius `small`.
    pub fn torus(big: f64, small: f64, n: usize, k: usize) -> Mesh {
        let mut m = Mesh::default();
        for i in 0..n {
            let u = TAU * i as f64 / n as f64;
            for j in 0..k {
                let v = TAU * j as f64 / k as f64;
                let r = big + small * v.cos();
                m.vertices.push([r * u.cos(), r * u.sin(), small * v.sin()]);
            }
        }
        let id = |i: usize, j: usize| ((i % n) * k + j % k) as u32;
        for i in 0..n {
            for j in 0..k {
                let (a, b, c, d) = (id(i, j), id(i + 1, j), id(i, j + 1), id(i + 1, j + 1));
                m.triangles.push([a, b, d]);
                m.triangles.push([a, d, c]);
            }
        }
        m
    }
}

/// Benchmark entry point (lib/examples/voxelize_bench.rs): voxelize a UV sphere of about
/// `triangles` triangles at `resolution`; returns (seconds, triangles).
pub fn bench_sphere(triangles: usize, resolution: usize) -> Result<(f64, usize)> {
    let n = ((triangles as f64).sqrt().round() as usize).max(8);
    let mesh = shapes::sphere(0.1, n);
    let t = std::time::Instant::now();
    let l = voxelize(&mesh, Grid::Resolution(resolution))?;
    let secs = t.elapsed().as_secs_f64();
    if l.mask.is_empty() {
        bail!("empty voxelization");
    }
    Ok((secs, mesh.triangles.len()))
}

#[cfg(test)]
mod tests {
    use super::*;

    fn voxel_volume(l: &Labels) -> f64 {
        l.mask.iter().filter(|v| **v != 0).count() as f64 * l.spacing.iter().product::<f64>()
    }

    #[test]
    fn known_volumes_within_one_percent() {
        let mut boxm = Mesh::default();
        // Sides 64, 52.8 and 46.4 voxels at resolution 64.
        boxm.add_box([0.1, 0.2, 0.3], [0.5, 0.53, 0.59]);
        let cases = [
            ("sphere", shapes::sphere(0.05, 128)),
            ("torus", shapes::torus(0.03, 0.012, 128, 64)),
            ("box", boxm),
        ];
        for (name, mesh) in cases {
            let exact = mesh_volume(&mesh);
            assert!(exact > 0.0, "{name} orientation");
            let l = voxelize(&mesh, Grid::Resolution(64)).unwrap();
            let rel = (voxel_volume(&l) - exact).abs() / exact;
            eprintln!(
                "{name}: mesh {exact:.6e} voxels {:.6e} rel {rel:.5}",
                voxel_volume(&l)
            );
            assert!(rel < 0.01, "{name}: relative volume error {rel}");
        }
        // The sphere mesh is close to the analytic sphere.
        let s = shapes::sphere(0.05, 128);
        let analytic = 4.0 / 3.0 * std::f64::consts::PI * 0.05f64.powi(3);
        assert!((mesh_volume(&s) - analytic).abs() / analytic < 2e-3);
    }

    #[test]
    fn robust_to_flipped_triangles_and_a_small_hole() {
        let mesh = shapes::sphere(0.05, 64);
        let good = voxelize(&mesh, Grid::Resolution(48)).unwrap();
        let mut bad = mesh.clone();
        for t in bad.triangles.iter_mut().step_by(7) {
            t.swap(1, 2);
        }
        bad.triangles.remove(100);
        let l = voxelize(&bad, Grid::Resolution(48)).unwrap();
        let diff = l
            .mask
            .iter()
            .zip(good.mask.iter())
            .filter(|(a, b)| a != b)
            .count();
        let n = good.mask.iter().filter(|v| **v != 0).count();
        assert!((diff as f64) < 1e-3 * n as f64, "{diff} of {n}");
    }

    #[test]
    fn chair_lattice_has_about_900_nodes() {
        let l = voxelize(
            &crate::phantom::chair(),
            Grid::Resolution(crate::phantom::CHAIR_RESOLUTION),
        )
        .unwrap();
        let nodes = corner_count(&l.mask);
        let voxels = l.mask.iter().filter(|v| **v != 0).count();
        eprintln!("chair: {voxels} voxels, {nodes} nodes");
        assert!((800..=1000).contains(&nodes), "{nodes}");
    }

    #[test]
    fn rejects_bad_meshes() {
        assert!(validate(&Mesh::default())
            .unwrap_err()
            .to_string()
            .contains("no triangles"));
        let mut m = shapes::sphere(1.0, 8);
        m.vertices[3][1] = f64::NAN;
        assert!(validate(&m).unwrap_err().to_string().contains("not finite"));
    }
}
