//! Geometry of the voxel hexahedron shared by every module: the corner
//! table (VTK_HEXAHEDRON order), the trilinear shape functions, and the box
//! mesh the tests, examples and benchmarks build on.

use crate::model::Level;

/// The unit hexahedron.
pub mod hex {
    /// Local corner offsets (0 or 1 per axis) in VTK_HEXAHEDRON order
    /// ([`crate::model::VTK_HEX_CORNERS`] as indices).
    pub const CORNERS: [[usize; 3]; 8] = {
        let mut out = [[0usize; 3]; 8];
        let mut a = 0;
        while a < 8 {
            let mut c = 0;
            while c < 3 {
                out[a][c] = crate::model::VTK_HEX_CORNERS[a][c] as usize;
                c += 1;
            }
            a += 1;
        }
        out
    };

    /// Trilinear shape-function weights of the 8 corners at local
    /// coordinates `l` in [0,1]^3 (outside it they extrapolate linearly):
    /// per corner the product over x, y, z of `l` or `1 - l`, in that order.
    pub fn trilinear_weights(l: [f64; 3]) -> [f64; 8] {
        CORNERS.map(|c| {
            let f = |a: usize| if c[a] == 1 { l[a] } else { 1.0 - l[a] };
            f(0) * f(1) * f(2)
        })
    }
}

/// A box-shaped level of `nx x ny x nz` voxels of edge lengths `h`, nodes
/// numbered with x fastest; for tests, examples and benchmarks.
pub fn box_level(dims: [usize; 3], h: [f64; 3]) -> Level {
    let [nx, ny, nz] = dims;
    let node = |i: usize, j: usize, k: usize| (i + (nx + 1) * (j + (ny + 1) * k)) as u32;
    let mut nodes = Vec::new();
    let mut node_grid = Vec::new();
    for k in 0..=nz {
        for j in 0..=ny {
            for i in 0..=nx {
                nodes.push([i as f64 * h[0], j as f64 * h[1], k as f64 * h[2]]);
                node_grid.push([i as i32, j as i32, k as i32]);
            }
        }
    }
    let mut voxels = Vec::new();
    let mut elements = Vec::new();
    for k in 0..nz {
        for j in 0..ny {
            for i in 0..nx {
                voxels.push([i as i32, j as i32, k as i32]);
                let mut el = [0u32; 8];
                for (a, c) in hex::CORNERS.iter().enumerate() {
                    el[a] = node(i + c[0], j + c[1], k + c[2]);
                }
                elements.push(el);
            }
        }
    }
    let n_el = elements.len();
    Level {
        scale: 1,
        voxel_size: h,
        grid_dims: dims,
        voxels,
        elements,
        nodes,
        node_grid,
        intensity: vec![1.0; n_el],
        material: vec![1; n_el],
        fixed_nodes: Vec::new(),
        loaded_nodes: Vec::new(),
        load_weights: Vec::new(),
        fraction: Vec::new(),
        maps: Vec::new(),
    }
}

#[cfg(test)]
mod tests {
    use super::hex::*;

    #[test]
    fn trilinear_weights_are_a_partition_of_unity_and_interpolate_corners() {
        for l in [[0.3, 0.7, 0.1], [0.0, 1.0, 0.5], [1.2, -0.1, 0.4]] {
            let w = trilinear_weights(l);
            assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
            // Linear fields are reproduced: sum w_c c = l.
            for a in 0..3 {
                let x: f64 = w.iter().zip(CORNERS).map(|(w, c)| w * c[a] as f64).sum();
                assert!((x - l[a]).abs() < 1e-15);
            }
        }
        for (i, c) in CORNERS.iter().enumerate() {
            let w = trilinear_weights([c[0] as f64, c[1] as f64, c[2] as f64]);
            for (j, wj) in w.iter().enumerate() {
                assert_eq!(*wj, if i == j { 1.0 } else { 0.0 });
            }
        }
    }
}
