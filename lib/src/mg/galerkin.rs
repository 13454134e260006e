//! Galerkin coarse operators A_c = P^T A P, assembled cell by cell.
//!
//! Trilinear prolongation restricted to one fine cell is an 8x8 weight
//! matrix W (times the 3x3 identity) from the corners of its coarse parent
//! cell, so P^T K P is the assembly over coarse cells of
//! sum_children W^T K_child W, with each fine element's fixed DOFs masked
//! out (fixed DOFs stay zero on every level). The coarse cell matrices are
//! exact pieces of the coarse operator, so the next level is built from
//! them the same way: one rule from the finest level down, and the stiffness
//! of every coarse element is the fine stiffness condensed onto it (the
//! composite elements of Nesme et al. 2009). M is treated alike, per
//! component (it does not couple components).

use rayon::prelude::*;

use super::grid::{child_weights, Grid};
use super::operator::ElementOperator;
use super::stencil::{self, WideLanes};
use crate::fem::element::ElementMatrix;

/// Per component, the 8x8 coupling of a cell's corner masses.
pub type CellMass = [[[f64; 8]; 8]; 3];

/// The stiffness and mass pieces of each cell of a coarse grid.
pub struct CellMatrices {
    pub k: Vec<ElementMatrix>,
    pub m: Vec<CellMass>,
}

/// Children of each coarse cell (ascending fine cell), CSR.
fn children(parent: &[u32], n_coarse: usize) -> (Vec<usize>, Vec<u32>) {
    let mut ptr = vec![0usize; n_coarse + 1];
    for &p in parent {
        ptr[p as usize + 1] += 1;
    }
    for i in 0..n_coarse {
        ptr[i + 1] += ptr[i];
    }
    let mut fill = ptr.clone();
    let mut list = vec![0u32; parent.len()];
    for (e, &p) in parent.iter().enumerate() {
        list[fill[p as usize]] = e as u32;
        fill[p as usize] += 1;
    }
    (ptr, list)
}

/// Octant index (0..8) of a child cell within its parent, for a level that
/// coarsens by `r` (1 or 2) per axis.
fn octant(fine: [i32; 3], coarse: [i32; 3], r: [i32; 3]) -> usize {
    let o = [
        (fine[0] - r[0] * coarse[0]) as usize,
        (fine[1] - r[1] * coarse[1]) as usize,
        (fine[2] - r[2] * coarse[2]) as usize,
    ];
    o[0] + 2 * o[1] + 4 * o[2]
}

/// Weights of each octant's child (unused octants of uncoarsened axes
/// stay zero and are never looked up).
fn octant_weights(r: [i32; 3]) -> [[[f64; 8]; 8]; 8] {
    let mut w = [[[0.0; 8]; 8]; 8];
    for (o, wo) in w.iter_mut().enumerate() {
        let off = [(o & 1) as i32, ((o >> 1) & 1) as i32, (o >> 2) as i32];
        if (0..3).all(|a| off[a] < r[a]) {
            *wo = child_weights(off, r);
        }
    }
    w
}

/// Per-axis ratio (1 or 2) from `fine` to `coarse`.
fn ratio(fine: &Grid, coarse: &Grid) -> [i32; 3] {
    std::array::from_fn(|a| (coarse.h[a] / fine.h[a]).round() as i32)
}

/// out += W^T X W for a 24x24 X (W = w (x) I3).
pub(crate) fn add_wtxw(w: &[[f64; 8]; 8], x: &ElementMatrix, out: &mut ElementMatrix) {
    // T = X W: T[i][3b+c] = sum_a X[i][3a+c] w[a][b].
    let mut t = [[0.0f64; 24]; 24];
    for i in 0..24 {
        for a in 0..8 {
            let wa = &w[a];
            for c in 0..3 {
                let xv = x[i][3 * a + c];
                if xv == 0.0 {
                    continue;
                }
                for b in 0..8 {
                    t[i][3 * b + c] += xv * wa[b];
                }
            }
        }
    }
    // out[3b+c][j] += sum_a w[a][b] T[3a+c][j].
    for a in 0..8 {
        for b in 0..8 {
            let wab = w[a][b];
            if wab == 0.0 {
                continue;
            }
            for c in 0..3 {
                let src = &t[3 * a + c];
                let dst = &mut out[3 * b + c];
                for j in 0..24 {
                    dst[j] += wab * src[j];
                }
            }
        }
    }
}

/// out[c] += W^T diag(m_c) W per component for a child's corner masses
/// `m[c][a]`, or a child's 8x8 pieces with `full`.
fn add_wtmw(w: &[[f64; 8]; 8], m: &CellMass, out: &mut CellMass) {
    for c in 0..3 {
        let mut t = [[0.0f64; 8]; 8];
        for i in 0..8 {
            for a in 0..8 {
                let v = m[c][i][a];
                if v != 0.0 {
                    for b in 0..8 {
                        t[i][b] += v * w[a][b];
                    }
                }
            }
        }
        for a in 0..8 {
            for b in 0..8 {
                let wab = w[a][b];
                if wab != 0.0 {
                    for j in 0..8 {
                        out[c][b][j] += wab * t[a][j];
                    }
                }
            }
        }
    }
}

/// Cell matrices of `coarse`: each cell sums W^T X W over its children,
/// whose own K and M pieces `child(e, k, m)` adds into the zeroed buffers.
fn coarse_cells(
    fine: &Grid,
    coarse: &Grid,
    parent: &[u32],
    child: impl Fn(usize, &mut ElementMatrix, &mut CellMass) + Sync,
) -> CellMatrices {
    let (ptr, list) = children(parent, coarse.n_cells());
    let r = ratio(fine, coarse);
    let w = octant_weights(r);
    let pieces: Vec<(ElementMatrix, CellMass)> = (0..coarse.n_cells())
        .into_par_iter()
        .map(|c| {
            let mut k = [[0.0; 24]; 24];
            let mut m = [[[0.0; 8]; 8]; 3];
            for &e in &list[ptr[c]..ptr[c + 1]] {
                let e = e as usize;
                let mut kc = [[0.0; 24]; 24];
                let mut mc = [[[0.0; 8]; 8]; 3];
                child(e, &mut kc, &mut mc);
                let wo = &w[octant(fine.cells[e], coarse.cells[c], r)];
                add_wtxw(wo, &kc, &mut k);
                add_wtmw(wo, &mc, &mut m);
            }
            (k, m)
        })
        .collect();
    let (k, m) = pieces.into_iter().unzip();
    CellMatrices { k, m }
}

/// Cell matrices of the first coarse grid, from the fine elements (their
/// fixed DOFs masked; each node's mass split evenly among its elements).
pub fn first_coarse_cells(
    op: &ElementOperator,
    fine: &Grid,
    coarse: &Grid,
    parent: &[u32],
) -> CellMatrices {
    let share: Vec<f64> = (0..op.n_nodes)
        .map(|n| 1.0 / op.node_elements(n).len().max(1) as f64)
        .collect();
    coarse_cells(fine, coarse, parent, |e, k, m| {
        let el = &op.elements[e];
        let ke = &op.matrices[op.element_material[e] as usize];
        let free: [bool; 24] = std::array::from_fn(|i| op.free[3 * el[i / 3] as usize + i % 3]);
        for i in 0..24 {
            for j in 0..24 {
                if free[i] && free[j] {
                    k[i][j] = ke[i][j];
                }
            }
        }
        for (a, &n) in el.iter().enumerate() {
            for comp in 0..3 {
                let d = 3 * n as usize + comp;
                if op.free[d] {
                    m[comp][a][a] = op.mass[d] * share[n as usize];
                }
            }
        }
    })
}

/// Cell matrices of the next coarser grid from those of `fine`.
pub fn next_coarse_cells(
    cells: &CellMatrices,
    fine: &Grid,
    coarse: &Grid,
    parent: &[u32],
) -> CellMatrices {
    coarse_cells(fine, coarse, parent, |e, k, m| {
        *k = cells.k[e];
        *m = cells.m[e];
    })
}

/// A symmetric CSR matrix with 3x3 node blocks (rows 3n..3n+3 share the
/// columns of node n's neighbours).
#[derive(Debug, Clone)]
pub struct BlockCsr {
    pub indptr: Vec<usize>,
    pub indices: Vec<u32>,
    pub k: Vec<f64>,
    pub m: Vec<f64>,
    /// The same pattern by node blocks: node i's neighbour blocks are
    /// block_ptr[i]..block_ptr[i+1], their nodes block_cols (ascending).
    pub block_ptr: Vec<usize>,
    pub block_cols: Vec<u32>,
}

impl BlockCsr {
    pub fn n(&self) -> usize {
        self.indptr.len() - 1
    }

    /// Values of a K + b M, with 1 on the diagonal of rows that no free
    /// fine DOF reaches (their rows are otherwise empty).
    pub fn combine(&self, a: f64, b: f64) -> Vec<f64> {
        let mut v: Vec<f64> = self
            .k
            .iter()
            .zip(&self.m)
            .map(|(k, m)| a * k + b * m)
            .collect();
        for r in 0..self.n() {
            let row = self.indptr[r]..self.indptr[r + 1];
            let pos = self.indices[row.clone()]
                .binary_search(&(r as u32))
                .map(|p| p + row.start);
            if let Ok(p) = pos {
                if self.k[p] == 0.0 && self.m[p] == 0.0 {
                    v[p] = 1.0;
                }
            }
        }
        v
    }

    /// y = A x for values `a` on this pattern (rows in parallel, each row
    /// summed in order).
    pub fn mul_into(&self, a: &[f64], x: &[f64], y: &mut [f64]) {
        y.par_chunks_mut(1024).enumerate().for_each(|(c, chunk)| {
            for (k, yi) in chunk.iter_mut().enumerate() {
                let r = c * 1024 + k;
                let mut s = 0.0;
                for p in self.indptr[r]..self.indptr[r + 1] {
                    s += a[p] * x[self.indices[p] as usize];
                }
                *yi = s;
            }
        });
    }

    /// Values `a` (on the scalar pattern) reordered block by block, each
    /// 3x3 block row-major: the layout of [`BlockCsr::block_mul_into`];
    /// one zero after the last block, so a block row read as 4 lanes stays
    /// inside.
    ///
    /// Stored in single precision: the V-cycle reads these rows (the
    /// coarse levels' surface nodes) from memory once per product, and
    /// they were its largest stream (17 % of a 20-mode run's CPU time at
    /// the phantom's finest level). Rounding each entry the same way keeps
    /// the matrix exactly symmetric, and a 6e-8 relative perturbation of a
    /// coarse operator leaves the V-cycle an SPD preconditioner with the
    /// same convergence; the fine operator and every residual stay double.
    pub fn to_blocks(&self, a: &[f64]) -> Vec<f32> {
        let mut out = vec![0.0f32; 9 * self.block_cols.len()];
        out.par_chunks_mut(9).enumerate().for_each(|(b, v)| {
            // Block b of node i: row 3i + r holds it at 3 (b - first).
            let i = self.block_ptr.partition_point(|&p| p <= b) - 1;
            let slot = b - self.block_ptr[i];
            for r in 0..3 {
                let start = self.indptr[3 * i + r] + 3 * slot;
                for c in 0..3 {
                    v[3 * r + c] = a[start + c] as f32;
                }
            }
        });
        out.push(0.0);
        out
    }

    /// y = A x with A's values by blocks ([`BlockCsr::to_blocks`]): each
    /// column index and x triple read once for three rows.
    pub fn block_mul_into(&self, blocks: &[f32], x: &[f64], y: &mut [f64]) {
        const NODES: usize = 512;
        y.par_chunks_mut(3 * NODES)
            .enumerate()
            .for_each(|(c, chunk)| {
                #[cfg(target_arch = "x86_64")]
                if let Some(simd) = pulp::x86::V3::try_new() {
                    let lanes = stencil::Avx2(simd);
                    return simd.vectorize(|| self.block_rows(lanes, c * NODES, blocks, x, chunk));
                }
                self.block_rows(stencil::Plain, c * NODES, blocks, x, chunk)
            });
    }

    /// The rows of nodes first.. into `out` (3 values a node).
    #[inline(always)]
    fn block_rows<L: WideLanes>(
        &self,
        lanes: L,
        first: usize,
        blocks: &[f32],
        x: &[f64],
        out: &mut [f64],
    ) {
        for (k, yn) in out.chunks_exact_mut(3).enumerate() {
            yn.copy_from_slice(&self.block_row(lanes, first + k, blocks, x));
        }
    }

    /// Node i's three rows of A x, values by blocks. Per block, each of
    /// its rows is one 4-lane multiply-add against (x_j, 0): the fourth
    /// lane reads the next value of `blocks` (finite, times zero), and the
    /// lanes are summed by pairs at the end, in a fixed order.
    #[inline(always)]
    pub(super) fn block_row<L: WideLanes>(
        &self,
        lanes: L,
        i: usize,
        blocks: &[f32],
        x: &[f64],
    ) -> [f64; 3] {
        let mut acc = [lanes.zero(); 3];
        for p in self.block_ptr[i]..self.block_ptr[i + 1] {
            let j = 3 * self.block_cols[p] as usize;
            let xs = lanes.load(&[x[j], x[j + 1], x[j + 2], 0.0], 0);
            for (r, a) in acc.iter_mut().enumerate() {
                *a = lanes.mul_add(lanes.load_f32(blocks, 9 * p + 3 * r), xs, *a);
            }
        }
        acc.map(|a| lanes.sum(a))
    }

    /// The diagonal 3x3 block of each node from values by blocks
    /// ([`BlockCsr::to_blocks`]).
    pub fn diagonal_blocks(&self, blocks: &[f32]) -> Vec<[f64; 9]> {
        (0..self.block_ptr.len() - 1)
            .map(|i| {
                let row = self.block_ptr[i]..self.block_ptr[i + 1];
                match self.block_cols[row.clone()].binary_search(&(i as u32)) {
                    Ok(p) => {
                        let p = row.start + p;
                        std::array::from_fn(|q| blocks[9 * p + q] as f64)
                    }
                    Err(_) => [0.0; 9],
                }
            })
            .collect()
    }

    /// Diagonal of values `a`.
    pub fn diagonal(&self, a: &[f64]) -> Vec<f64> {
        (0..self.n())
            .map(|r| {
                let row = self.indptr[r]..self.indptr[r + 1];
                match self.indices[row.clone()].binary_search(&(r as u32)) {
                    Ok(p) => a[row.start + p],
                    Err(_) => 0.0,
                }
            })
            .collect()
    }

    /// The matrix of values `a` as a sprs CSR (for the coarsest solve).
    pub fn to_csmat(&self, a: &[f64]) -> sprs::CsMat<f64> {
        sprs::CsMat::new(
            (self.n(), self.n()),
            self.indptr.clone(),
            self.indices.iter().map(|&j| j as usize).collect(),
            a.to_vec(),
        )
    }
}

/// Assemble the cell matrices of `grid` into its node-block CSR.
pub fn assemble(grid: &Grid, cells: &CellMatrices) -> BlockCsr {
    let n_nodes = grid.n_nodes();
    // Cells of each node (ascending) with the node's corner in them.
    let (ptr, node_cells) = crate::fem::assemble::node_corners(n_nodes, &grid.cell_nodes);
    // Neighbours of each node: the corners of its cells, sorted.
    let rows: Vec<(Vec<u32>, Vec<f64>, Vec<f64>)> = (0..n_nodes)
        .into_par_iter()
        .map(|n| {
            let mine = &node_cells[ptr[n]..ptr[n + 1]];
            let mut nbrs: Vec<u32> = mine
                .iter()
                .flat_map(|&(e, _)| grid.cell_nodes[e as usize])
                .collect();
            nbrs.sort_unstable();
            nbrs.dedup();
            let len = 3 * nbrs.len();
            let mut kv = vec![0.0; 3 * len];
            let mut mv = vec![0.0; 3 * len];
            for &(e, a) in mine {
                let el = &grid.cell_nodes[e as usize];
                let kc = &cells.k[e as usize];
                let mc = &cells.m[e as usize];
                let a = a as usize;
                for (b, nb) in el.iter().enumerate() {
                    let Ok(slot) = nbrs.binary_search(nb) else {
                        continue; // unreachable: nb was inserted above
                    };
                    for r in 0..3 {
                        let base = r * len + 3 * slot;
                        for c in 0..3 {
                            kv[base + c] += kc[3 * a + r][3 * b + c];
                        }
                        mv[base + r] += mc[r][a][b];
                    }
                }
            }
            (nbrs, kv, mv)
        })
        .collect();
    let mut indptr = Vec::with_capacity(3 * n_nodes + 1);
    indptr.push(0usize);
    let total: usize = rows.iter().map(|r| 9 * r.0.len()).sum();
    let mut indices = Vec::with_capacity(total);
    let mut k = Vec::with_capacity(total);
    let mut m = Vec::with_capacity(total);
    let mut block_ptr = Vec::with_capacity(n_nodes + 1);
    block_ptr.push(0usize);
    let mut block_cols = Vec::with_capacity(total / 9);
    for (nbrs, kv, mv) in rows {
        block_cols.extend_from_slice(&nbrs);
        block_ptr.push(block_cols.len());
        let len = 3 * nbrs.len();
        for r in 0..3 {
            for &nb in &nbrs {
                for c in 0..3 {
                    indices.push(3 * nb + c as u32);
                }
            }
            k.extend_from_slice(&kv[r * len..(r + 1) * len]);
            m.extend_from_slice(&mv[r * len..(r + 1) * len]);
            indptr.push(indices.len());
        }
    }
    BlockCsr {
        indptr,
        indices,
        k,
        m,
        block_ptr,
        block_cols,
    }
}
