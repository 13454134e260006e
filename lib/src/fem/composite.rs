//! Composite (homogenized) coarse elements: the stiffness of a coarse voxel
//! condensed from the scan voxels it covers (Nesme et al. 2009, "Preserving
//! topology and elasticity for embedded deformable models"; SOFA's
//! HexahedronCompositeFEMForceFieldAndMass).
//!
//! A coarse element of scale s covers up to s^3 scan voxels. Its trilinear
//! field, restricted to one scan voxel at offset p (0..s per axis), is the
//! scan voxel's trilinear field with corner values W u, W the 8x8 weights of
//! the coarse corners at the scan voxel's corners. The composite element
//! matrix sum_p W_p^T K_p W_p is then the Galerkin projection of the scan
//! level's K onto the coarse trilinear space, element by element, and the
//! coarse solution is the energy-best coarse approximation of the scan
//! level's. Masses: the scan voxels' lumped masses moved to the coarse
//! corners by the same weights (row-sum lumping: the total is kept).

use anyhow::{bail, Result};
use rayon::prelude::*;

use super::assemble::MaterialTable;
use super::element::{ElementMatrix, CORNERS};
use crate::mg::galerkin::add_wtxw;
use crate::model::Level;
use crate::pyramid::trilinear_weights;

/// Per element of `coarse`: its composite stiffness and the mass (kg) at
/// each of its 8 corners, from the scan voxels of `scan` (the hierarchy's
/// scale-1 level) it covers, whose class labels pick materials in `table`.
pub fn composite_elements(
    coarse: &Level,
    scan: &Level,
    table: &MaterialTable,
) -> Result<(Vec<ElementMatrix>, Vec<[f64; 8]>)> {
    if scan.scale != 1 {
        bail!(
            "composite elements need the scan level (scale 1), found level {}",
            scan.scale
        );
    }
    let s = coarse.scale as i32;
    let dims = coarse.grid_dims;
    let cell =
        |v: [i32; 3]| (v[0] as usize) + dims[0] * ((v[1] as usize) + dims[1] * v[2] as usize);
    let mut elem_at = vec![u32::MAX; dims[0] * dims[1] * dims[2]];
    for (e, v) in coarse.voxels.iter().enumerate() {
        elem_at[cell(*v)] = e as u32;
    }
    // Scan voxels per coarse element, in scan order.
    let mut ptr = vec![0usize; coarse.voxels.len() + 1];
    let mut parent = Vec::with_capacity(scan.voxels.len());
    for (f, v) in scan.voxels.iter().enumerate() {
        let c = v.map(|x| x.div_euclid(s));
        let inside = (0..3).all(|a| c[a] >= 0 && (c[a] as usize) < dims[a]);
        let e = if inside { elem_at[cell(c)] } else { u32::MAX };
        if e == u32::MAX {
            bail!(
                "scan voxel {f} at {v:?} lies in no voxel of level {s}: composite elements need levels that cover the object (vx-pyramid without --fill)"
            );
        }
        parent.push(e);
        ptr[e as usize + 1] += 1;
    }
    for i in 0..coarse.voxels.len() {
        ptr[i + 1] += ptr[i];
    }
    let mut fill = ptr.clone();
    let mut children = vec![0u32; scan.voxels.len()];
    for (f, &e) in parent.iter().enumerate() {
        children[fill[e as usize]] = f as u32;
        fill[e as usize] += 1;
    }
    // The material of each scan voxel, and one matrix per material.
    let mut material = Vec::with_capacity(scan.voxels.len());
    for (f, &label) in scan.material.iter().enumerate() {
        let Some(i) = table.lookup(label) else {
            bail!("scan voxel {f} has class label {label} but the material table has no entry for it (add a material with label = {label}, or a default)");
        };
        material.push(i);
    }
    let matrices: Vec<Box<ElementMatrix>> = table
        .materials
        .iter()
        .map(|m| {
            table
                .element
                .stiffness(scan.voxel_size, m.youngs_modulus, m.poisson_ratio)
        })
        .collect();
    let scan_volume: f64 = scan.voxel_size.iter().product();
    // W per offset p: w[a][b] = weight of coarse corner b at scan corner a.
    let su = s as usize;
    let weights: Vec<[[f64; 8]; 8]> = (0..su * su * su)
        .map(|i| {
            let p = [i % su, (i / su) % su, i / (su * su)];
            std::array::from_fn(|a| {
                let c = CORNERS[a];
                trilinear_weights([0, 1, 2].map(|x| (p[x] + c[x]) as f64 / s as f64))
            })
        })
        .collect();
    let out: Vec<(ElementMatrix, [f64; 8])> = (0..coarse.voxels.len())
        .into_par_iter()
        .map(|e| {
            let mut k = [[0.0; 24]; 24];
            let mut m = [0.0; 8];
            let base = coarse.voxels[e].map(|x| x * s);
            for &f in &children[ptr[e]..ptr[e + 1]] {
                let v = scan.voxels[f as usize];
                let p = [0, 1, 2].map(|a| (v[a] - base[a]) as usize);
                let w = &weights[p[0] + su * (p[1] + su * p[2])];
                let mat = material[f as usize];
                add_wtxw(w, &matrices[mat], &mut k);
                let corner_mass = table.materials[mat].density * scan_volume / 8.0;
                for wa in w {
                    for b in 0..8 {
                        m[b] += corner_mass * wa[b];
                    }
                }
            }
            (k, m)
        })
        .collect();
    Ok(out.into_iter().unzip())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::box_level;
    use crate::fem::element::brick_stiffness;
    use crate::model::Material;

    const H: [f64; 3] = [1e-3, 2e-3, 1.5e-3];

    fn table() -> MaterialTable {
        MaterialTable::homogeneous(Material {
            name: "m".into(),
            label: 1,
            youngs_modulus: 1e5,
            poisson_ratio: 0.45,
            density: 1000.0,
        })
    }

    /// One coarse voxel of scale s over the scan voxels `keep` selects.
    fn one_cell(s: usize, keep: impl Fn([i32; 3]) -> bool) -> (Level, Level) {
        let mut scan = box_level([s; 3], H);
        let kept: Vec<usize> = (0..scan.voxels.len())
            .filter(|&e| keep(scan.voxels[e]))
            .collect();
        scan.voxels = kept.iter().map(|&e| scan.voxels[e]).collect();
        scan.elements = kept.iter().map(|&e| scan.elements[e]).collect();
        scan.material = vec![1; kept.len()];
        let mut coarse = box_level([1; 3], H.map(|h| h * s as f64));
        coarse.scale = s as u32;
        (coarse, scan)
    }

    fn max_abs(k: &ElementMatrix) -> f64 {
        k.iter().flatten().fold(0.0, |m, v| m.max(v.abs()))
    }

    #[test]
    fn a_full_coarse_voxel_condenses_to_the_coarse_brick() {
        // The coarse trilinear field is trilinear on every scan voxel and
        // 2x2x2 Gauss integrates its energy exactly on both, so the sum of
        // the scan bricks' projections is the coarse brick.
        for s in [1, 2, 4] {
            let (coarse, scan) = one_cell(s, |_| true);
            let (k, m) = composite_elements(&coarse, &scan, &table()).unwrap();
            let want = brick_stiffness(coarse.voxel_size, 1e5, 0.45);
            let scale = max_abs(&want);
            for i in 0..24 {
                for j in 0..24 {
                    assert!(
                        (k[0][i][j] - want[i][j]).abs() <= 1e-12 * scale,
                        "s = {s}, ({i}, {j})"
                    );
                }
            }
            let mass: f64 = m[0].iter().sum();
            let want_mass = 1000.0 * coarse.voxel_size.iter().product::<f64>();
            assert!((mass - want_mass).abs() <= 1e-12 * want_mass);
            assert!(m[0]
                .iter()
                .all(|&c| (c - want_mass / 8.0).abs() <= 1e-12 * want_mass));
        }
    }

    #[test]
    fn a_partly_filled_voxel_is_symmetric_keeps_rigid_modes_and_mass() {
        // A corner wedge of 4^3 scan voxels.
        let (coarse, scan) = one_cell(4, |v| v[0] + v[1] + v[2] < 5);
        let n_scan = scan.voxels.len() as f64;
        let (k, m) = composite_elements(&coarse, &scan, &table()).unwrap();
        let k = &k[0];
        let scale = max_abs(k);
        for i in 0..24 {
            for j in 0..24 {
                assert!((k[i][j] - k[j][i]).abs() <= 1e-12 * scale);
            }
        }
        // Translations and rotations (of the coarse corners) cost nothing.
        let corners: Vec<[f64; 3]> = CORNERS
            .iter()
            .map(|c| [0, 1, 2].map(|a| c[a] as f64 * coarse.voxel_size[a]))
            .collect();
        for mode in 0..6 {
            let u: Vec<f64> = corners
                .iter()
                .flat_map(|p| match mode {
                    0..=2 => [0, 1, 2].map(|a| (a == mode) as u8 as f64),
                    3 => [0.0, -p[2], p[1]],
                    4 => [p[2], 0.0, -p[0]],
                    _ => [-p[1], p[0], 0.0],
                })
                .collect();
            let unorm = u.iter().map(|v| v * v).sum::<f64>().sqrt();
            for row in k.iter() {
                let r: f64 = row.iter().zip(&u).map(|(a, b)| a * b).sum();
                assert!(r.abs() <= 1e-10 * scale * unorm, "mode {mode}: {r}");
            }
        }
        let mass: f64 = m[0].iter().sum();
        let want = 1000.0 * H.iter().product::<f64>() * n_scan;
        assert!((mass - want).abs() <= 1e-12 * want);
        // Softer than the full voxel.
        let full = brick_stiffness(coarse.voxel_size, 1e5, 0.45);
        assert!(k[0][0] < full[0][0] && k[0][0] > 0.0);
    }

    #[test]
    fn a_scan_voxel_outside_every_coarse_voxel_is_refused() {
        let (mut coarse, scan) = one_cell(2, |_| true);
        coarse.voxels[0] = [5, 5, 5];
        coarse.grid_dims = [6, 6, 6];
        let err = composite_elements(&coarse, &scan, &table())
            .unwrap_err()
            .to_string();
        assert!(err.contains("lies in no voxel of level 2"), "{err}");
    }
}
