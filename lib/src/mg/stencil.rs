//! The fine-level K on interior nodes as a vectorizable band.
//!
//! A node whose 8 cells all exist and share one material sees the same
//! 27-point stencil as every other such node: a 3x3 block per neighbour.
//! Nodes come in lattice order, so a row of such nodes along the lattice's
//! fastest axis has consecutive indices, and so does each of the 9 rows of
//! its neighbours (offsets -1..=1 on the other two axes). With DOFs stored
//! as `3 * node + component`, the row's forces are then
//!
//!   y[j] = sum over the 9 neighbour rows l, and d in -5..=5, of
//!          coef[l][d][j mod 3] * x[3 * line_l + j + d]
//!
//! (j counts the row's DOFs; line_l is the neighbour row's node beside the
//! row's first node). The coefficients repeat with period 3 in j, so 12
//! outputs (4 nodes, 3 vectors of 4) take each coefficient vector once and
//! read x by contiguous windows: no gather, no scatter. The vectors are
//! explicit ([`Lanes`]): LLVM does not form them from the loop-carried
//! sums. That is about half the arithmetic of applying the 8 element
//! matrices and none of the index traffic. Nodes on the surface or between
//! materials keep the element sum (`ElementOperator`).
//!
//! Each output sums its terms in one fixed order whatever the run, block
//! or thread it falls in, so results do not depend on the thread count.

use crate::fem::element::ElementMatrix;
use crate::geom::hex::CORNERS;

/// Outputs computed together: 4 nodes of 3 DOFs (a multiple of 3 and of
/// the vector width).
const BLOCK: usize = 12;
/// Band half-width in DOFs: 3 for the neighbour along the row plus 2
/// between components.
const HALF: usize = 5;
const DIAGONALS: usize = 2 * HALF + 1;
/// Outputs of one pass (two blocks).
const PAIR: usize = 2 * BLOCK;

/// Consecutive interior nodes along the row axis with one material.
#[derive(Debug, Clone)]
pub(super) struct Run {
    pub first: u32,
    pub len: u32,
    pub material: u16,
    /// Per neighbour row (offsets -1..=1 on the two other axes), the node
    /// beside `first` (offset 0 on the row axis).
    pub lines: [u32; 9],
}

/// The band coefficients of one material's stencil: per neighbour row,
/// its diagonals with a nonzero coefficient (75 of the 99).
#[derive(Debug, Clone)]
pub(super) struct Band {
    /// (neighbour row, diagonal k = d + HALF, coefficients by output).
    terms: Vec<(usize, usize, [f64; BLOCK])>,
}

/// Stencil entries below this fraction of the largest are the rounding
/// noise of the 8 cells' sum where the entry cancels exactly (the
/// reflection symmetry of the 8 cells), and are dropped.
const NOISE: f64 = 1e-13;

/// Slot of offset `o` (each -1..=1, x y z) in a 27-point neighbourhood.
fn slot(o: [i32; 3]) -> usize {
    ((o[0] + 1) + 3 * (o[1] + 1) + 9 * (o[2] + 1)) as usize
}

/// The two axes other than `axis`, ascending.
fn other_axes(axis: usize) -> [usize; 2] {
    match axis {
        0 => [1, 2],
        1 => [0, 2],
        _ => [0, 1],
    }
}

/// Offset (x y z) of row-axis offset `along` on neighbour row `l`.
fn offset(axis: usize, l: usize, along: i32) -> [i32; 3] {
    let [p, q] = other_axes(axis);
    let mut o = [0; 3];
    o[axis] = along;
    o[p] = (l % 3) as i32 - 1;
    o[q] = (l / 3) as i32 - 1;
    o
}

impl Band {
    /// The band of a node surrounded by 8 cells of element matrix `ke`,
    /// with rows along `axis`.
    pub fn new(ke: &ElementMatrix, axis: usize) -> Band {
        // 3x3 block per neighbour: the sum over the 8 cells, in corner
        // order, of K_e's block between the node's corner and the
        // neighbour's.
        let mut blocks = [[[0.0f64; 3]; 3]; 27];
        for (a, ca) in CORNERS.iter().enumerate() {
            for (b, cb) in CORNERS.iter().enumerate() {
                let o = [0, 1, 2].map(|i| cb[i] as i32 - ca[i] as i32);
                for r in 0..3 {
                    for c in 0..3 {
                        blocks[slot(o)][r][c] += ke[3 * a + r][3 * b + c];
                    }
                }
            }
        }
        let largest = blocks
            .iter()
            .flatten()
            .flatten()
            .fold(0.0f64, |m, v| m.max(v.abs()));
        let mut terms = Vec::new();
        for l in 0..9 {
            for k in 0..DIAGONALS {
                let d = k as i32 - HALF as i32;
                let mut coef = [0.0; BLOCK];
                for (j, c) in coef.iter_mut().enumerate() {
                    let r = (j % 3) as i32;
                    // x index 3 (line + i + along) + col against output 3 i + r.
                    let along = (d + r).div_euclid(3);
                    let col = (d + r).rem_euclid(3);
                    if (-1..=1).contains(&along) {
                        let v = blocks[slot(offset(axis, l, along))][r as usize][col as usize];
                        if v.abs() > NOISE * largest {
                            *c = v;
                        }
                    }
                }
                if coef.iter().any(|&c| c != 0.0) {
                    terms.push((l, k, coef));
                }
            }
        }
        Band { terms }
    }

    /// Band diagonals kept.
    #[cfg(test)]
    pub fn terms(&self) -> usize {
        self.terms.len()
    }

    /// Distinct nonzero stencil entries: each appears once per period of
    /// 3 outputs in its diagonal.
    #[cfg(test)]
    pub fn nonzeros(&self) -> usize {
        self.terms
            .iter()
            .map(|(_, _, c)| c[..3].iter().filter(|&&v| v != 0.0).count())
            .sum()
    }

    /// K x on the run's nodes into `out` (3 * len values). Every output
    /// sums its terms in the same order, whatever the run or thread.
    #[inline(always)]
    pub fn apply<L: Lanes>(&self, lanes: L, run: &Run, x: &[f64], out: &mut [f64]) {
        debug_assert_eq!(out.len(), 3 * run.len as usize);
        let bases = run.lines.map(|b| 3 * b as usize - HALF);
        // Two blocks at a time: six independent sums hide the latency, and
        // each coefficient vector serves both.
        for (pass, out) in out.chunks_mut(PAIR).enumerate() {
            let j0 = pass * PAIR;
            let mut acc = [lanes.zero(); PAIR / 4];
            for &(l, k, ref coef) in &self.terms {
                let w: &[f64; PAIR] = x[bases[l] + j0 + k..bases[l] + j0 + k + PAIR]
                    .try_into()
                    .expect("window length");
                for v in 0..BLOCK / 4 {
                    let c = lanes.load(coef, 4 * v);
                    acc[v] = lanes.mul_add(c, lanes.load(w, 4 * v), acc[v]);
                    let u = v + BLOCK / 4;
                    acc[u] = lanes.mul_add(c, lanes.load(w, 4 * u), acc[u]);
                }
            }
            for (o, v) in out.chunks_mut(4).zip(acc) {
                o.copy_from_slice(&lanes.to_array(v)[..o.len()]);
            }
        }
    }
}

/// Four f64 lanes: fused multiply-adds on AVX2 + FMA ([`Avx2`]), plain
/// ones otherwise ([`Plain`]). The kernels are written once over this; a
/// lane's bits depend on which of the two runs, nothing else.
pub(super) trait Lanes: Copy {
    type V: Copy;
    fn zero(self) -> Self::V;
    /// s[i..i + 4].
    fn load(self, s: &[f64], i: usize) -> Self::V;
    /// a * b + c.
    fn mul_add(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    fn to_array(self, v: Self::V) -> [f64; 4];
}

#[derive(Clone, Copy)]
pub(super) struct Plain;

impl Lanes for Plain {
    type V = [f64; 4];
    #[inline(always)]
    fn zero(self) -> [f64; 4] {
        [0.0; 4]
    }
    #[inline(always)]
    fn load(self, s: &[f64], i: usize) -> [f64; 4] {
        s[i..i + 4].try_into().expect("4 lanes")
    }
    #[inline(always)]
    fn mul_add(self, a: [f64; 4], b: [f64; 4], c: [f64; 4]) -> [f64; 4] {
        std::array::from_fn(|t| a[t] * b[t] + c[t])
    }
    #[inline(always)]
    fn to_array(self, v: [f64; 4]) -> [f64; 4] {
        v
    }
}

#[cfg(target_arch = "x86_64")]
#[derive(Clone, Copy)]
pub(super) struct Avx2(pub pulp::x86::V3);

#[cfg(target_arch = "x86_64")]
impl Lanes for Avx2 {
    type V = pulp::f64x4;
    #[inline(always)]
    fn zero(self) -> pulp::f64x4 {
        self.0.splat_f64x4(0.0)
    }
    #[inline(always)]
    fn load(self, s: &[f64], i: usize) -> pulp::f64x4 {
        pulp::cast(Plain.load(s, i))
    }
    #[inline(always)]
    fn mul_add(self, a: pulp::f64x4, b: pulp::f64x4, c: pulp::f64x4) -> pulp::f64x4 {
        self.0.mul_add_f64x4(a, b, c)
    }
    #[inline(always)]
    fn to_array(self, v: pulp::f64x4) -> [f64; 4] {
        pulp::cast(v)
    }
}

/// a . b over 24 values: four lane sums, then (s0 + s1) + (s2 + s3).
#[inline(always)]
pub(super) fn dot24<L: Lanes>(lanes: L, a: &[f64; 24], b: &[f64; 24]) -> f64 {
    let mut acc = lanes.zero();
    for i in (0..24).step_by(4) {
        acc = lanes.mul_add(lanes.load(a, i), lanes.load(b, i), acc);
    }
    let s = lanes.to_array(acc);
    (s[0] + s[1]) + (s[2] + s[3])
}

/// The 27 neighbours (by slot) of the node with `cells` (element, local
/// corner) when its 8 cells all exist with one material: (neighbours,
/// material).
pub(super) fn interior_neighbours(
    elements: &[[u32; 8]],
    element_material: &[u16],
    cells: &[(u32, u8)],
) -> Option<([u32; 27], u16)> {
    if cells.len() != 8 {
        return None;
    }
    let material = element_material[cells[0].0 as usize];
    let mut nbr = [u32::MAX; 27];
    let mut corners_seen = 0u8;
    for &(e, a) in cells {
        if element_material[e as usize] != material {
            return None;
        }
        corners_seen |= 1 << a;
        let ca = CORNERS[a as usize];
        for (b, cb) in CORNERS.iter().enumerate() {
            let o = [0, 1, 2].map(|i| cb[i] as i32 - ca[i] as i32);
            let s = slot(o);
            let node = elements[e as usize][b];
            if nbr[s] != u32::MAX && nbr[s] != node {
                return None;
            }
            nbr[s] = node;
        }
    }
    // One cell on each side in every direction.
    (corners_seen == 0xff && nbr.iter().all(|&v| v != u32::MAX)).then_some((nbr, material))
}

/// Along one neighbour row, are the three nodes consecutive?
fn rows_consecutive(nbr: &[u32; 27], axis: usize) -> bool {
    (0..9).all(|l| {
        let mid = nbr[slot(offset(axis, l, 0))];
        nbr[slot(offset(axis, l, -1))].wrapping_add(1) == mid
            && nbr[slot(offset(axis, l, 1))] == mid.wrapping_add(1)
    })
}

/// A contiguous node range of an apply: its runs and the nodes in none
/// (ascending), which the operator sums its own way.
#[derive(Debug, Clone)]
pub(super) struct NodeRange {
    pub start: usize,
    pub end: usize,
    pub runs: Vec<Run>,
    pub rest: Vec<u32>,
}

/// Fewest nodes in one range: smaller ranges repeat more edge work.
const MIN_RANGE_NODES: usize = 4096;

/// Ranges for the current thread pool: two per thread (for balance), each
/// of at least MIN_RANGE_NODES.
pub(super) fn range_count(n_nodes: usize) -> usize {
    (2 * rayon::current_num_threads())
        .min(n_nodes.div_ceil(MIN_RANGE_NODES))
        .max(1)
}

/// `count` contiguous ranges of about equal size with their runs. The
/// ranges change only how much edge work is repeated, never the result.
pub(super) fn node_ranges(
    n_nodes: usize,
    count: usize,
    axis: usize,
    neighbours: &dyn Fn(usize) -> Option<([u32; 27], u16)>,
) -> Vec<NodeRange> {
    let size = n_nodes.div_ceil(count.max(1)).max(1);
    (0..n_nodes.max(1))
        .step_by(size)
        .map(|start| {
            let end = (start + size).min(n_nodes);
            let (mut runs, mut rest) = (Vec::new(), Vec::new());
            runs_in_range(start, end, n_nodes, axis, neighbours, &mut runs, &mut rest);
            NodeRange {
                start,
                end,
                runs,
                rest,
            }
        })
        .collect()
}

/// y (3 values a node) cut into the ranges' slices, in order, so that
/// each task writes its own.
pub(super) fn split_by_ranges<'r, 'y>(
    ranges: impl Iterator<Item = &'r NodeRange>,
    y: &'y mut [f64],
) -> Vec<&'y mut [f64]> {
    let mut parts = Vec::new();
    let mut rest = y;
    for r in ranges {
        let (head, tail) = rest.split_at_mut(3 * (r.end - r.start));
        parts.push(head);
        rest = tail;
    }
    parts
}

/// Nodes in the ranges' runs.
pub(super) fn band_nodes<'a>(ranges: impl Iterator<Item = &'a NodeRange>) -> usize {
    ranges
        .flat_map(|r| &r.runs)
        .map(|run| run.len as usize)
        .sum()
}

/// The runs of one node range: `neighbours(n)` gives node n's 27
/// neighbours and material when it is interior. Nodes not in a run are
/// listed in `rest`, ascending.
fn runs_in_range(
    start: usize,
    end: usize,
    n_nodes: usize,
    axis: usize,
    neighbours: &dyn Fn(usize) -> Option<([u32; 27], u16)>,
    runs: &mut Vec<Run>,
    rest: &mut Vec<u32>,
) {
    let mut n = start;
    while n < end {
        let Some((first_nbr, material)) =
            neighbours(n).filter(|(nb, _)| rows_consecutive(nb, axis))
        else {
            rest.push(n as u32);
            n += 1;
            continue;
        };
        let step = slot(offset(axis, 4, 1));
        let mut prev = first_nbr;
        let mut len = 1;
        while n + len < end && prev[step] as usize == n + len {
            match neighbours(n + len) {
                Some((nb, m))
                    if m == material
                        && rows_consecutive(&nb, axis)
                        && nb.iter().zip(&prev).all(|(&a, &b)| a == b + 1) =>
                {
                    prev = nb;
                    len += 1;
                }
                _ => break,
            }
        }
        let lines: [u32; 9] = std::array::from_fn(|l| first_nbr[slot(offset(axis, l, 0))]);
        // Pass p reads x from 3 line - HALF + p PAIR on, PAIR + 2 HALF
        // values (zero coefficients on those outside the stencil).
        let passes = (3 * len).div_ceil(PAIR);
        let fits = lines.iter().all(|&b| {
            3 * b as usize >= HALF
                && 3 * b as usize - HALF + passes * PAIR + 2 * HALF <= 3 * n_nodes
        });
        if fits {
            runs.push(Run {
                first: n as u32,
                len: len as u32,
                material,
                lines,
            });
        } else {
            rest.extend(n as u32..(n + len) as u32);
        }
        n += len;
    }
}

/// The axis along which interior nodes are most often followed by their
/// neighbour (x for meshes numbered x fastest).
pub(super) fn row_axis(
    n_nodes: usize,
    neighbours: &dyn Fn(usize) -> Option<([u32; 27], u16)>,
) -> usize {
    let mut count = [0usize; 3];
    for n in 0..n_nodes {
        if let Some((nb, _)) = neighbours(n) {
            for (axis, c) in count.iter_mut().enumerate() {
                let mut o = [0; 3];
                o[axis] = 1;
                if nb[slot(o)] as usize == n + 1 {
                    *c += 1;
                }
            }
        }
    }
    (0..3)
        .max_by_key(|&a| (count[a], usize::MAX - a))
        .unwrap_or(0)
}
