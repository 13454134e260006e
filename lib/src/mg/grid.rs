//! The voxel lattice of one multigrid level and its coarsening by 2.
//!
//! Coarse-domain rule (shared with the hierarchy's consistent levels): a
//! coarse cell exists where *any* fine cell under it does, so the coarse
//! domain covers every fine voxel and trilinear interpolation from the
//! coarse nodes reaches every fine node from inside a coarse cell.
//! The multigrid levels also keep the object's topology: parts that meet
//! in no fine node get coarse cells and nodes of their own (see
//! [`Grid::coarsen`]), so one coarse position can hold several cells and
//! one lattice point several nodes. Everything downstream reads cells and
//! nodes by index, never by lattice position.
//!
//! Scans have anisotropic voxels (0.33 x 0.33 x 1 mm for the phantom), and
//! a point smoother cannot damp the error along the strongly coupled short
//! edges, so a level coarsens only the axes whose edge is within sqrt(2)
//! of the shortest (semi-coarsening) until the cells are near cubes.

use crate::advice::{Failure, Setting};
use anyhow::{bail, Result};
use rayon::prelude::*;

use super::stencil::Real;
use crate::model::VTK_HEX_CORNERS;

/// Cells and nodes of one level on an integer lattice (index 0 at the
/// lowest corner of the object; node (i,j,k) of a level with ratio r to the
/// finest sits at finest-lattice position r*(i,j,k)).
#[derive(Debug, Clone)]
pub struct Grid {
    /// Cell index (i, j, k) per cell.
    pub cells: Vec<[i32; 3]>,
    /// Corner nodes per cell, VTK_HEXAHEDRON order.
    pub cell_nodes: Vec<[u32; 8]>,
    /// Lattice index (i, j, k) per node.
    pub nodes: Vec<[i32; 3]>,
    /// Cell edge lengths (x, y, z), metres.
    pub h: [f64; 3],
}

/// Sort key of a lattice index: (k, j, i) lexicographic.
fn key(g: [i32; 3]) -> u64 {
    ((g[2] as u64) << 42) | ((g[1] as u64) << 21) | g[0] as u64
}

const MAX_INDEX: i32 = (1 << 21) - 1;

impl Grid {
    /// The lattice of a voxel mesh: nodes at `positions` on a lattice of
    /// spacing `h`, elements in VTK_HEXAHEDRON order. Fails when the mesh is
    /// not made of whole lattice cells.
    pub fn from_mesh(positions: &[[f64; 3]], h: [f64; 3], elements: &[[u32; 8]]) -> Result<Self> {
        if positions.is_empty() || elements.is_empty() {
            bail!("multigrid needs a mesh with nodes and elements");
        }
        let mut lo = [f64::INFINITY; 3];
        for p in positions {
            for c in 0..3 {
                lo[c] = lo[c].min(p[c]);
            }
        }
        let mut nodes = Vec::with_capacity(positions.len());
        for (n, p) in positions.iter().enumerate() {
            let mut g = [0i32; 3];
            for c in 0..3 {
                let t = (p[c] - lo[c]) / h[c];
                let r = t.round();
                if !(r.is_finite() && (t - r).abs() < 1e-6 && r <= MAX_INDEX as f64) {
                    bail!(Failure::new(format!(
                        "node {n} at {p:?} is not on the voxel lattice of spacing {h:?}: multigrid needs a voxel mesh (use "
                    ))
                    .setting(Setting::DirectSolver)
                    .text(")"));
                }
                g[c] = r as i32;
            }
            nodes.push(g);
        }
        let mut cells = Vec::with_capacity(elements.len());
        for (e, el) in elements.iter().enumerate() {
            if el.iter().any(|&n| n as usize >= nodes.len()) {
                bail!(
                    "element {e} refers to a node beyond the {} nodes",
                    nodes.len()
                );
            }
            let base = nodes[el[0] as usize];
            for (a, &n) in el.iter().enumerate() {
                let g = nodes[n as usize];
                let want = [
                    base[0] + VTK_HEX_CORNERS[a][0],
                    base[1] + VTK_HEX_CORNERS[a][1],
                    base[2] + VTK_HEX_CORNERS[a][2],
                ];
                if g != want {
                    bail!(Failure::new(format!(
                        "element {e} is not a lattice cell in VTK_HEXAHEDRON order (corner {a} at lattice {g:?}, expected {want:?}): multigrid needs a voxel mesh (use "
                    ))
                    .setting(Setting::DirectSolver)
                    .text(")"));
                }
            }
            cells.push(base);
        }
        Ok(Grid {
            cells,
            cell_nodes: elements.to_vec(),
            nodes,
            h,
        })
    }

    pub fn n_nodes(&self) -> usize {
        self.nodes.len()
    }

    pub fn n_cells(&self) -> usize {
        self.cells.len()
    }

    /// The axes the next level coarsens: those whose edge is within
    /// sqrt(2) of the shortest.
    pub fn coarsened_axes(&self) -> [bool; 3] {
        let hmin = self.h.iter().fold(f64::INFINITY, |m, &v| m.min(v));
        self.h
            .map(|v| v <= std::f64::consts::SQRT_2 * hmin * (1.0 + 1e-9))
    }

    /// The coarse grid (any-child rule, coarsening [`Grid::coarsened_axes`]),
    /// the coarse cell of each of this grid's cells, and the trilinear
    /// prolongation from coarse to fine nodes.
    ///
    /// Topology is kept (Nesme et al. 2009; Dick, Georgii & Westermann
    /// 2011): the fine cells under one coarse position that share no node
    /// become separate coarse cells, and two coarse cells share a corner
    /// node only when their fine cells share a node. Otherwise a coarse node
    /// would tie together parts that touch only through a gap (a thin
    /// column beside the body), the coarse levels could not move them
    /// apart, and the V-cycle would slow down as a finer scan resolves more
    /// of them.
    pub fn coarsen(&self) -> Result<(Grid, Vec<u32>, Prolongation)> {
        let axes = self.coarsened_axes();
        let r: [i32; 3] = axes.map(|a| if a { 2 } else { 1 });
        let half = move |g: [i32; 3]| {
            [
                g[0].div_euclid(r[0]),
                g[1].div_euclid(r[1]),
                g[2].div_euclid(r[2]),
            ]
        };
        let unkey = |k: u64| {
            [
                (k & 0x1f_ffff) as i32,
                ((k >> 21) & 0x1f_ffff) as i32,
                (k >> 42) as i32,
            ]
        };
        // Fine cells by coarse position, ascending cell within a position.
        let mut order: Vec<(u64, u32)> = self
            .cells
            .iter()
            .enumerate()
            .map(|(e, &c)| (key(half(c)), e as u32))
            .collect();
        order.par_sort_unstable();
        // One coarse cell per node-connected group of fine cells under a
        // position, in order of position, then of the group's first cell.
        let mut parent = vec![u32::MAX; self.n_cells()];
        let mut cells: Vec<[i32; 3]> = Vec::new();
        for group in order.chunk_by(|a, b| a.0 == b.0) {
            let members: Vec<usize> = group.iter().map(|&(_, e)| e as usize).collect();
            let mut comp: Vec<usize> = (0..members.len()).collect();
            for i in 0..members.len() {
                for j in 0..i {
                    let (a, b) = (&self.cell_nodes[members[i]], &self.cell_nodes[members[j]]);
                    if a.iter().any(|n| b.contains(n)) {
                        let (ri, rj) = (find(&mut comp, i), find(&mut comp, j));
                        comp[ri.max(rj)] = ri.min(rj);
                    }
                }
            }
            let mut ids = vec![u32::MAX; members.len()];
            for i in 0..members.len() {
                let root = find(&mut comp, i);
                if ids[root] == u32::MAX {
                    ids[root] = cells.len() as u32;
                    cells.push(unkey(group[0].0));
                }
                parent[members[i]] = ids[root];
            }
        }
        // Coarse cells that meet in a fine node: their common corners are
        // one node.
        let (ptr, corners) = crate::fem::assemble::node_corners(self.n_nodes(), &self.cell_nodes);
        let mut pairs: Vec<(u32, u32)> = (0..self.n_nodes())
            .into_par_iter()
            .flat_map_iter(|n| {
                let mut ps: Vec<u32> = corners[ptr[n]..ptr[n + 1]]
                    .iter()
                    .map(|&(e, _)| parent[e as usize])
                    .collect();
                ps.sort_unstable();
                ps.dedup();
                let mut out = Vec::new();
                for i in 0..ps.len() {
                    for j in 0..i {
                        out.push((ps[j], ps[i]));
                    }
                }
                out
            })
            .collect();
        pairs.par_sort_unstable();
        pairs.dedup();
        let corner_of = |c: u32, a: usize| {
            let p = cells[c as usize];
            let o = VTK_HEX_CORNERS[a];
            [p[0] + o[0], p[1] + o[1], p[2] + o[2]]
        };
        let mut slot: Vec<usize> = (0..8 * cells.len()).collect();
        for &(c, d) in &pairs {
            for a in 0..8 {
                for b in 0..8 {
                    if corner_of(c, a) == corner_of(d, b) {
                        let (x, y) = (
                            find(&mut slot, 8 * c as usize + a),
                            find(&mut slot, 8 * d as usize + b),
                        );
                        slot[x.max(y)] = x.min(y);
                    }
                }
            }
        }
        // Each slot's root is the smallest slot of its class.
        let roots: Vec<usize> = (0..slot.len()).map(|s| find(&mut slot, s)).collect();
        // Nodes in lattice order (k, j, i), then by their first slot.
        let mut classes: Vec<(u64, usize)> = (0..roots.len())
            .filter(|&s| roots[s] == s)
            .map(|s| (key(corner_of((s / 8) as u32, s % 8)), s))
            .collect();
        classes.par_sort_unstable();
        let mut node_of_root = vec![u32::MAX; slot.len()];
        for (id, &(_, s)) in classes.iter().enumerate() {
            node_of_root[s] = id as u32;
        }
        let nodes: Vec<[i32; 3]> = classes.iter().map(|&(k, _)| unkey(k)).collect();
        let cell_nodes: Vec<[u32; 8]> = (0..cells.len())
            .map(|c| std::array::from_fn(|a| node_of_root[roots[8 * c + a]]))
            .collect();
        // Trilinear weights per fine node, from the coarse cell of its first
        // cell (every coarse cell around a fine node has the same nodes at
        // the corners its weights use): per axis an even index sits on a
        // coarse node, an odd one halfway between two.
        let mut ptr_p = Vec::with_capacity(self.nodes.len() + 1);
        ptr_p.push(0usize);
        let mut idx = Vec::with_capacity(self.nodes.len() * 3);
        let mut w = Vec::with_capacity(self.nodes.len() * 3);
        for (n, &g) in self.nodes.iter().enumerate() {
            let axis = |v: i32, r: i32| -> [(i32, f64); 2] {
                if r == 1 {
                    [(v, 1.0), (0, 0.0)]
                } else if v.rem_euclid(2) == 0 {
                    [(v.div_euclid(2), 1.0), (0, 0.0)]
                } else {
                    [(v.div_euclid(2), 0.5), (v.div_euclid(2) + 1, 0.5)]
                }
            };
            let Some(&(e, _)) = corners[ptr[n]..ptr[n + 1]].first() else {
                // A node of no cell has no stiffness either: nothing to
                // correct.
                ptr_p.push(idx.len());
                continue;
            };
            let c = parent[e as usize];
            let (ax, ay, az) = (axis(g[0], r[0]), axis(g[1], r[1]), axis(g[2], r[2]));
            let mut entries: Vec<(u32, f64)> = Vec::with_capacity(8);
            for &(k, wz) in &az {
                for &(j, wy) in &ay {
                    for &(i, wx) in &ax {
                        let wt = wx * wy * wz;
                        if wt == 0.0 {
                            continue;
                        }
                        let Some(a) = (0..8).find(|&a| corner_of(c, a) == [i, j, k]) else {
                            bail!("fine node {n} at lattice {g:?} has no coarse cell around it (internal error in the coarsening)");
                        };
                        entries.push((cell_nodes[c as usize][a], wt));
                    }
                }
            }
            entries.sort_by_key(|e| e.0);
            for (m, wt) in entries {
                idx.push(m);
                w.push(wt);
            }
            ptr_p.push(idx.len());
        }
        let p = Prolongation::new(nodes.len(), ptr_p, idx, w);
        let h = [
            self.h[0] * r[0] as f64,
            self.h[1] * r[1] as f64,
            self.h[2] * r[2] as f64,
        ];
        Ok((
            Grid {
                cells,
                cell_nodes,
                nodes,
                h,
            },
            parent,
            p,
        ))
    }
}

/// Union-find root of `i` (with path halving).
fn find(up: &mut [usize], mut i: usize) -> usize {
    while up[i] != i {
        up[i] = up[up[i]];
        i = up[i];
    }
    i
}

/// Node-level trilinear prolongation (the same weights for each of the
/// three components), stored by fine node and, transposed, by coarse node
/// so both directions are gathers (parallel, and the same bits for any
/// thread count).
#[derive(Debug, Clone)]
pub struct Prolongation {
    pub n_coarse: usize,
    ptr: Vec<usize>,
    idx: Vec<u32>,
    w: Vec<f64>,
    t_ptr: Vec<usize>,
    t_idx: Vec<u32>,
    t_w: Vec<f64>,
}

impl Prolongation {
    fn new(n_coarse: usize, ptr: Vec<usize>, idx: Vec<u32>, w: Vec<f64>) -> Self {
        let n_fine = ptr.len() - 1;
        let mut t_ptr = vec![0usize; n_coarse + 1];
        for &m in &idx {
            t_ptr[m as usize + 1] += 1;
        }
        for i in 0..n_coarse {
            t_ptr[i + 1] += t_ptr[i];
        }
        let mut fill = t_ptr.clone();
        let mut t_idx = vec![0u32; idx.len()];
        let mut t_w = vec![0.0; idx.len()];
        for f in 0..n_fine {
            for p in ptr[f]..ptr[f + 1] {
                let m = idx[p] as usize;
                t_idx[fill[m]] = f as u32;
                t_w[fill[m]] = w[p];
                fill[m] += 1;
            }
        }
        Prolongation {
            n_coarse,
            ptr,
            idx,
            w,
            t_ptr,
            t_idx,
            t_w,
        }
    }

    pub fn n_fine(&self) -> usize {
        self.ptr.len() - 1
    }

    /// Coarse nodes and weights of fine node `f`.
    pub fn row(&self, f: usize) -> impl Iterator<Item = (usize, f64)> + '_ {
        (self.ptr[f]..self.ptr[f + 1]).map(|p| (self.idx[p] as usize, self.w[p]))
    }

    /// fine += P coarse (DOF vectors, 3 per node); `fine_free[d]` false
    /// keeps DOF d at zero.
    pub fn prolong_add<S: Real>(&self, coarse: &[f64], fine: &mut [S], fine_free: Option<&[bool]>) {
        fine.par_chunks_mut(3 * 512)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, v) in chunk.chunks_exact_mut(3).enumerate() {
                    let f = c * 512 + k;
                    let mut acc = [0.0; 3];
                    for (m, wt) in self.row(f) {
                        for d in 0..3 {
                            acc[d] += wt * coarse[3 * m + d];
                        }
                    }
                    for d in 0..3 {
                        if fine_free.is_none_or(|fr| fr[3 * f + d]) {
                            v[d] += S::from_f64(acc[d]);
                        }
                    }
                }
            });
    }

    /// coarse = P^T fine.
    pub fn restrict<S: Real>(&self, fine: &[S], coarse: &mut [f64]) {
        coarse
            .par_chunks_mut(3 * 512)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, v) in chunk.chunks_exact_mut(3).enumerate() {
                    let m = c * 512 + k;
                    let mut acc = [0.0; 3];
                    for p in self.t_ptr[m]..self.t_ptr[m + 1] {
                        let f = self.t_idx[p] as usize;
                        let wt = self.t_w[p];
                        for d in 0..3 {
                            acc[d] += wt * fine[3 * f + d].to_f64();
                        }
                    }
                    v.copy_from_slice(&acc);
                }
            });
    }
}

/// Trilinear weight of coarse corner `b` (VTK order) at the fine corner `a`
/// of the child cell at `offset` (0..r per axis) inside a coarse cell that
/// is `r[axis]` fine cells wide.
pub fn child_weights(offset: [i32; 3], r: [i32; 3]) -> [[f64; 8]; 8] {
    let mut w = [[0.0; 8]; 8];
    for (a, ca) in VTK_HEX_CORNERS.iter().enumerate() {
        for (b, cb) in VTK_HEX_CORNERS.iter().enumerate() {
            let mut wt = 1.0;
            for ax in 0..3 {
                let x = (offset[ax] + ca[ax]) as f64 / r[ax] as f64;
                wt *= if cb[ax] == 1 { x } else { 1.0 - x };
            }
            w[a][b] = wt;
        }
    }
    w
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::fem::assemble::box_level;

    #[test]
    fn coarse_cells_cover_every_fine_cell_and_interpolate_linear_fields_exactly() {
        // An L-shaped 5x3x3 block with one cell removed: odd sizes leave
        // partly filled coarse cells, which must still exist.
        let level = box_level([5, 3, 3], [1.0; 3]);
        let keep: Vec<usize> = (0..level.elements.len()).filter(|&e| e != 7).collect();
        let elements: Vec<[u32; 8]> = keep.iter().map(|&e| level.elements[e]).collect();
        let grid = Grid::from_mesh(&level.nodes, [1.0; 3], &elements).unwrap();
        let (coarse, parent, p) = grid.coarsen().unwrap();
        assert_eq!(coarse.n_cells(), 3 * 2 * 2);
        for (e, &c) in parent.iter().enumerate() {
            let cc = coarse.cells[c as usize];
            let fc = grid.cells[e];
            assert_eq!(cc, [fc[0] / 2, fc[1] / 2, fc[2] / 2]);
        }
        // A linear field sampled on the coarse nodes is reproduced exactly.
        let field = |g: [i32; 3], s: f64| {
            let x = [g[0] as f64 * s, g[1] as f64 * s, g[2] as f64 * s];
            [
                1.0 + 2.0 * x[0] - x[2],
                0.5 * x[1] + 3.0 * x[2],
                -x[0] + x[1] + x[2],
            ]
        };
        let coarse_vals: Vec<f64> = coarse.nodes.iter().flat_map(|&g| field(g, 2.0)).collect();
        let mut fine = vec![0.0; 3 * grid.n_nodes()];
        p.prolong_add(&coarse_vals, &mut fine, None);
        for (n, &g) in grid.nodes.iter().enumerate() {
            let want = field(g, 1.0);
            for d in 0..3 {
                assert!((fine[3 * n + d] - want[d]).abs() < 1e-12, "node {n}");
            }
        }
        // Restriction is the transpose: <P c, f> = <c, P^T f>.
        let f: Vec<f64> = (0..fine.len())
            .map(|i| ((i * 7919) % 13) as f64 - 6.0)
            .collect();
        let mut rc = vec![0.0; coarse_vals.len()];
        p.restrict(&f, &mut rc);
        let lhs: f64 = fine.iter().zip(&f).map(|(a, b)| a * b).sum();
        let rhs: f64 = coarse_vals.iter().zip(&rc).map(|(a, b)| a * b).sum();
        assert!((lhs - rhs).abs() < 1e-9 * lhs.abs());
    }

    /// The fork of the multigrid tests as a lattice.
    fn fork() -> Grid {
        let sys = crate::mg::tests::fork();
        Grid::from_mesh(&sys.nodes, sys.voxel_size, &sys.elements).unwrap()
    }

    #[test]
    fn coarse_nodes_do_not_bridge_a_slot() {
        let grid = fork();
        let (coarse, _, p) = grid.coarsen().unwrap();
        // The coarse nodes of each prong, above the base's coarse layer.
        let reach = |prong: std::ops::Range<i32>| -> std::collections::BTreeSet<usize> {
            (0..grid.n_nodes())
                .filter(|&n| prong.contains(&grid.nodes[n][0]) && grid.nodes[n][2] >= 4)
                .flat_map(|n| p.row(n).map(|(m, _)| m).collect::<Vec<_>>())
                .collect()
        };
        let (a, b) = (reach(0..2), reach(4..6));
        assert!(!a.is_empty() && !b.is_empty());
        assert!(
            a.is_disjoint(&b),
            "coarse nodes {:?} serve both prongs",
            a.intersection(&b).collect::<Vec<_>>()
        );
        // So the slot's plane x = 2 holds two coarse nodes per lattice point
        // there, and the coarse grid more nodes than lattice points.
        let mut points = coarse.nodes.clone();
        points.sort();
        points.dedup();
        assert!(coarse.n_nodes() > points.len());
        // One level down, a coarse position spans both prongs: they become
        // two cells there (the 8 fine cells under a position always share a
        // node, so this first happens on the second coarsening).
        let (coarser, _, _) = coarse.coarsen().unwrap();
        let mut positions = coarser.cells.clone();
        positions.sort();
        positions.dedup();
        assert!(coarser.n_cells() > positions.len());
        // Each prong still interpolates linear fields exactly.
        let field = |g: [i32; 3], s: f64| {
            [
                g[0] as f64 * s + 0.5 * g[2] as f64 * s,
                g[1] as f64 * s,
                -(g[2] as f64) * s,
            ]
        };
        let coarse_vals: Vec<f64> = coarse.nodes.iter().flat_map(|&g| field(g, 2.0)).collect();
        let mut fine = vec![0.0; 3 * grid.n_nodes()];
        p.prolong_add(&coarse_vals, &mut fine, None);
        for (n, &g) in grid.nodes.iter().enumerate() {
            for d in 0..3 {
                assert!(
                    (fine[3 * n + d] - field(g, 1.0)[d]).abs() < 1e-12,
                    "node {n}"
                );
            }
        }
    }

    #[test]
    fn anisotropic_voxels_coarsen_their_short_axes_first() {
        let level = box_level([8, 8, 3], [0.33e-3, 0.33e-3, 1e-3]);
        let g0 = Grid::from_mesh(&level.nodes, level.voxel_size, &level.elements).unwrap();
        assert_eq!(g0.coarsened_axes(), [true, true, false]);
        let (g1, _, p) = g0.coarsen().unwrap();
        assert_eq!(g1.n_cells(), 4 * 4 * 3);
        assert_eq!(g1.coarsened_axes(), [true, true, false]);
        let (g2, _, _) = g1.coarsen().unwrap();
        // 1.32 x 1.32 x 1 mm: now every axis.
        assert_eq!(g2.coarsened_axes(), [true, true, true]);
        // Semi-coarsened transfers still reproduce linear fields.
        let coarse: Vec<f64> = g1
            .nodes
            .iter()
            .flat_map(|g| {
                let x = [
                    g[0] as f64 * g1.h[0],
                    g[1] as f64 * g1.h[1],
                    g[2] as f64 * g1.h[2],
                ];
                [x[0] + 2.0 * x[2], x[1], 3.0 * x[2] - x[0]]
            })
            .collect();
        let mut fine = vec![0.0; 3 * g0.n_nodes()];
        p.prolong_add(&coarse, &mut fine, None);
        for (n, g) in g0.nodes.iter().enumerate() {
            let x = [
                g[0] as f64 * g0.h[0],
                g[1] as f64 * g0.h[1],
                g[2] as f64 * g0.h[2],
            ];
            let want = [x[0] + 2.0 * x[2], x[1], 3.0 * x[2] - x[0]];
            for d in 0..3 {
                assert!((fine[3 * n + d] - want[d]).abs() < 1e-15);
            }
        }
    }

    #[test]
    fn child_weights_are_a_partition_of_unity() {
        for r in [2, 4] {
            for o in [[0, 0, 0], [1, 0, 1], [r - 1, r - 1, r - 1]] {
                let w = child_weights(o, [r; 3]);
                for row in w {
                    assert!((row.iter().sum::<f64>() - 1.0).abs() < 1e-15);
                }
            }
        }
    }

    #[test]
    fn a_mesh_off_the_lattice_is_refused() {
        let mut level = box_level([2, 1, 1], [1.0; 3]);
        level.nodes[0][0] += 0.3;
        let err = Grid::from_mesh(&level.nodes, [1.0; 3], &level.elements).unwrap_err();
        assert!(
            err.to_string().contains("not on the voxel lattice"),
            "{err}"
        );
    }
}
