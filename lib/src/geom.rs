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

    /// Local VTK corners of each face, ordered counter-clockwise from outside.
    pub const FACES: [[usize; 4]; 6] = [
        [0, 4, 7, 3],
        [1, 2, 6, 5],
        [0, 1, 5, 4],
        [3, 7, 6, 2],
        [0, 3, 2, 1],
        [4, 5, 6, 7],
    ];

    /// The 12 edges of a VTK hexahedron (local corner pairs).
    pub const EDGES: [[usize; 2]; 12] = [
        [0, 1],
        [1, 2],
        [2, 3],
        [3, 0],
        [4, 5],
        [5, 6],
        [6, 7],
        [7, 4],
        [0, 4],
        [1, 5],
        [2, 6],
        [3, 7],
    ];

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

/// Voxel-to-world affines: 4x4 row-major matrices mapping the voxel centre
/// index (i, j, k, 1) = (x, y, z, 1) to world RAS+ coordinates in metres:
/// +x towards the patient's right, +y anterior, +z superior (NIfTI's and
/// nibabel's convention; DICOM and NRRD LPS coordinates have x and y
/// negated).
pub mod affine {
    pub type Affine = [[f64; 4]; 4];

    /// The identity: world and grid frame coincide.
    pub const IDENTITY: Affine = [
        [1.0, 0.0, 0.0, 0.0],
        [0.0, 1.0, 0.0, 0.0],
        [0.0, 0.0, 1.0, 0.0],
        [0.0, 0.0, 0.0, 1.0],
    ];

    /// The scan grid's own frame: axis-aligned, voxel (0,0,0)'s outer
    /// corner at `origin`; what a file without an orientation gets.
    pub fn grid(spacing: [f64; 3], origin: [f64; 3]) -> Affine {
        let mut a = [[0.0; 4]; 4];
        for r in 0..3 {
            a[r][r] = spacing[r];
            a[r][3] = origin[r] + 0.5 * spacing[r];
        }
        a[3][3] = 1.0;
        a
    }

    /// `a` applied to the (fractional) voxel index `p`.
    pub fn apply(a: &Affine, p: [f64; 3]) -> [f64; 3] {
        std::array::from_fn(|r| a[r][0] * p[0] + a[r][1] * p[1] + a[r][2] * p[2] + a[r][3])
    }

    /// Column lengths: the voxel size along each index axis.
    pub fn spacing(a: &Affine) -> [f64; 3] {
        std::array::from_fn(|c| (0..3).map(|r| a[r][c] * a[r][c]).sum::<f64>().sqrt())
    }

    /// Determinant of the 3x3 part; zero for a degenerate affine.
    pub fn det3(a: &Affine) -> f64 {
        a[0][0] * (a[1][1] * a[2][2] - a[1][2] * a[2][1])
            - a[0][1] * (a[1][0] * a[2][2] - a[1][2] * a[2][0])
            + a[0][2] * (a[1][0] * a[2][1] - a[1][1] * a[2][0])
    }

    /// A world point for a point `p` in the grid frame (metres from the
    /// grid origin's corner, as node positions are stored): the grid frame
    /// is first turned back into voxel-centre indices.
    pub fn grid_to_world(a: &Affine, spacing: [f64; 3], origin: [f64; 3], p: [f64; 3]) -> [f64; 3] {
        apply(
            a,
            std::array::from_fn(|c| (p[c] - origin[c]) / spacing[c] - 0.5),
        )
    }

    /// The map of grid-frame points (node positions) to world points as
    /// one affine: [`grid_to_world`] folded into a matrix. The identity for
    /// the grid frame's own affine.
    pub fn world_from_grid(a: &Affine, spacing: [f64; 3], origin: [f64; 3]) -> Affine {
        if *a == grid(spacing, origin) {
            return IDENTITY;
        }
        let mut w = [[0.0; 4]; 4];
        w[3][3] = 1.0;
        for r in 0..3 {
            for c in 0..3 {
                w[r][c] = a[r][c] / spacing[c];
            }
            w[r][3] = a[r][3]
                - (0..3)
                    .map(|c| a[r][c] * (origin[c] / spacing[c] + 0.5))
                    .sum::<f64>();
        }
        w
    }

    /// The affine of a level whose voxels are `scale` scan voxels wide:
    /// level voxel index `q` covers scan indices `scale*q .. scale*q+scale-1`,
    /// so its centre is scan index `scale*q + (scale-1)/2`.
    pub fn coarsened(a: &Affine, scale: usize) -> Affine {
        let s = scale as f64;
        let mut out = *a;
        for r in 0..3 {
            out[r][3] = a[r][3] + (0..3).map(|c| a[r][c] * 0.5 * (s - 1.0)).sum::<f64>();
            for c in 0..3 {
                out[r][c] = a[r][c] * s;
            }
        }
        out
    }

    #[cfg(test)]
    mod tests {
        use super::*;

        #[test]
        fn grid_frame_is_the_identity_on_node_positions() {
            let (sp, o) = ([1e-3, 2e-3, 3e-3], [0.1, -0.2, 0.3]);
            let a = grid(sp, o);
            let p = [0.1 + 5e-3, -0.2 + 7e-3, 0.3 + 9e-3];
            let w = grid_to_world(&a, sp, o, p);
            for c in 0..3 {
                assert!((w[c] - p[c]).abs() < 1e-15, "{w:?} {p:?}");
            }
            assert_eq!(spacing(&a), sp);
            assert!((det3(&a) - 6e-9).abs() < 1e-20);
        }

        #[test]
        fn coarsened_level_centres_sit_on_their_fine_voxels_centre() {
            let a = [
                [0.0, -2e-3, 0.0, 0.01],
                [1e-3, 0.0, 0.0, 0.02],
                [0.0, 0.0, 3e-3, -0.03],
                [0.0, 0.0, 0.0, 1.0],
            ];
            let c = coarsened(&a, 4);
            // Coarse voxel (1, 2, 0) covers fine 4..7, 8..11, 0..3.
            let want = apply(&a, [5.5, 9.5, 1.5]);
            let got = apply(&c, [1.0, 2.0, 0.0]);
            for r in 0..3 {
                assert!((want[r] - got[r]).abs() < 1e-15);
            }
        }
    }
}
