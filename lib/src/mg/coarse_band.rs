//! The interior of a coarse level as the fine level's band ([`stencil`]).
//!
//! A coarse cell whose fine cells all exist with one material and no fixed
//! DOF gets the same Galerkin matrix, to the bit, as every other such cell:
//! each is summed from identical children in the same order. A coarse node
//! whose 8 cells share one such matrix (a *class*) has a constant 27-point
//! stencil, and its rows along the lattice's fastest axis form the band of
//! [`stencil::Band`]. The other nodes (the surface, partly covered cells,
//! supports) keep their assembled block rows.
//!
//! [`stencil`]: super::stencil

use std::collections::HashMap;
use std::hash::{Hash, Hasher};

use rayon::prelude::*;

use super::galerkin::{BlockCsr, CellMass, CellMatrices};
use super::grid::Grid;
use super::stencil::{self, Band, NodeRange, WideLanes};
use crate::fem::element::ElementMatrix;

/// Class of a cell whose matrices no class shares.
const NO_CLASS: u16 = u16::MAX;
/// Fewer cells than this do not make a class (a band is not worth it).
const MIN_CLASS_CELLS: usize = 64;
const MAX_CLASSES: usize = 64;

/// The band runs of one coarse level.
#[derive(Debug, Clone)]
pub struct CoarseBand {
    pub(super) ranges: Vec<NodeRange>,
    row_axis: usize,
    /// The (K, M) cell matrices of each class.
    classes: Vec<(ElementMatrix, CellMass)>,
}

fn same_bits(a: &(ElementMatrix, CellMass), b: &(&ElementMatrix, &CellMass)) -> bool {
    let k = a.0.iter().flatten().zip(b.0.iter().flatten());
    let m =
        a.1.iter()
            .flatten()
            .flatten()
            .zip(b.1.iter().flatten().flatten());
    k.chain(m).all(|(x, y)| x.to_bits() == y.to_bits())
}

/// Class of every cell: cells with bit-equal K and M share one, the
/// classes of at least MIN_CLASS_CELLS cells numbered by first cell.
fn classify(cells: &CellMatrices) -> (Vec<u16>, Vec<(ElementMatrix, CellMass)>) {
    let n = cells.k.len();
    let hashes: Vec<u64> = (0..n)
        .into_par_iter()
        .map(|c| {
            let mut h = std::collections::hash_map::DefaultHasher::new();
            cells.k[c]
                .iter()
                .flatten()
                .for_each(|v| v.to_bits().hash(&mut h));
            cells.m[c]
                .iter()
                .flatten()
                .flatten()
                .for_each(|v| v.to_bits().hash(&mut h));
            h.finish()
        })
        .collect();
    // Candidates by hash, in order of first cell; a hash collision only
    // leaves a cell classless.
    let mut first_of: HashMap<u64, usize> = HashMap::new();
    let mut count: Vec<usize> = Vec::new();
    let mut reps: Vec<usize> = Vec::new();
    let mut candidate = vec![usize::MAX; n];
    for c in 0..n {
        let id = *first_of.entry(hashes[c]).or_insert_with(|| {
            reps.push(c);
            count.push(0);
            reps.len() - 1
        });
        let rep = reps[id];
        let equal =
            rep == c || same_bits(&(cells.k[rep], cells.m[rep]), &(&cells.k[c], &cells.m[c]));
        if equal {
            candidate[c] = id;
            count[id] += 1;
        }
    }
    let mut number = vec![NO_CLASS; reps.len()];
    let mut classes = Vec::new();
    for (id, &rep) in reps.iter().enumerate() {
        if count[id] >= MIN_CLASS_CELLS && classes.len() < MAX_CLASSES {
            number[id] = classes.len() as u16;
            classes.push((cells.k[rep], cells.m[rep]));
        }
    }
    let class = candidate
        .iter()
        .map(|&id| {
            if id == usize::MAX {
                NO_CLASS
            } else {
                number[id]
            }
        })
        .collect();
    (class, classes)
}

impl CoarseBand {
    /// The runs of a coarse grid with these cell matrices.
    pub fn new(grid: &Grid, cells: &CellMatrices) -> Self {
        let n_nodes = grid.n_nodes();
        let (class, classes) = classify(cells);
        let (ptr, corners) = crate::fem::assemble::node_corners(n_nodes, &grid.cell_nodes);
        let interior = |n: usize| {
            stencil::interior_neighbours(&grid.cell_nodes, &class, &corners[ptr[n]..ptr[n + 1]])
                .filter(|&(_, c)| c != NO_CLASS)
        };
        let row_axis = stencil::row_axis(n_nodes, &interior);
        let ranges =
            stencil::node_ranges(n_nodes, stencil::range_count(n_nodes), row_axis, &interior);
        CoarseBand {
            ranges,
            row_axis,
            classes,
        }
    }

    /// Nodes the band applies.
    pub fn band_nodes(&self) -> usize {
        stencil::band_nodes(self.ranges.iter())
    }

    /// The bands of a K + b M, one per class.
    pub fn bands(&self, a: f64, b: f64) -> Vec<Band> {
        self.classes
            .iter()
            .map(|(k, m)| {
                let mut combined = [[0.0; 24]; 24];
                for (i, row) in combined.iter_mut().enumerate() {
                    for (j, v) in row.iter_mut().enumerate() {
                        *v = a * k[i][j];
                        if i % 3 == j % 3 {
                            *v += b * m[i % 3][i / 3][j / 3];
                        }
                    }
                }
                Band::new(&combined, self.row_axis)
            })
            .collect()
    }

    /// y = A x: the runs by `bands`, the other nodes by their block rows of
    /// `csr` with values `blocks` ([`BlockCsr::to_blocks`]).
    pub fn apply(&self, bands: &[Band], csr: &BlockCsr, blocks: &[f32], x: &[f64], y: &mut [f64]) {
        stencil::split_by_ranges(self.ranges.iter(), y)
            .into_par_iter()
            .zip(self.ranges.par_iter())
            .for_each(|(out, range)| {
                #[cfg(target_arch = "x86_64")]
                if let Some(simd) = pulp::x86::V3::try_new() {
                    let lanes = stencil::Avx2(simd);
                    return simd
                        .vectorize(|| apply_range(lanes, bands, csr, blocks, x, range, out));
                }
                apply_range(stencil::Plain, bands, csr, blocks, x, range, out)
            });
    }
}

#[inline(always)]
fn apply_range<L: WideLanes>(
    lanes: L,
    bands: &[Band],
    csr: &BlockCsr,
    blocks: &[f32],
    x: &[f64],
    range: &NodeRange,
    out: &mut [f64],
) {
    let lo = range.start;
    for &n in &range.rest {
        let s = 3 * (n as usize - lo);
        out[s..s + 3].copy_from_slice(&csr.block_row(lanes, n as usize, blocks, x));
    }
    for run in &range.runs {
        let s = 3 * (run.first as usize - lo);
        let len = 3 * run.len as usize;
        bands[run.material as usize].apply::<L, 24>(lanes, run, x, &mut out[s..s + len]);
    }
}
