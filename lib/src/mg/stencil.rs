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

/// Outputs computed together in double precision: 4 nodes of 3 DOFs (a
/// multiple of 3 and of the vector width). A block is 3 vectors whatever
/// the precision, so single precision's 8 lanes take 8 nodes.
const BLOCK: usize = 12;
/// Band half-width in DOFs: 3 for the neighbour along the row plus 2
/// between components.
const HALF: usize = 5;
const DIAGONALS: usize = 2 * HALF + 1;
/// Outputs of one double-precision pass (two blocks). Runs are cut so that
/// these passes stay inside x; single precision's longer passes pad the
/// last window instead.
const PAIR: usize = 2 * BLOCK;
/// Vectors per block, and accumulators per pass.
const BLOCK_VECTORS: usize = 3;
const PASS_VECTORS: usize = 2 * BLOCK_VECTORS;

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
/// its diagonals with a nonzero coefficient (75 of the 99), for blocks of
/// `B` outputs in scalars `S`.
#[derive(Debug, Clone)]
pub(super) struct BandOf<S, const B: usize> {
    /// (neighbour row, diagonal k = d + HALF, coefficients by output).
    terms: Vec<(usize, usize, [S; B])>,
}

/// The double-precision band (the operator's own).
pub(super) type Band = BandOf<f64, BLOCK>;
/// The single-precision band of the eigensolver's smoother.
pub(super) type Band32 = BandOf<f32, 24>;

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

impl<S: Real, const B: usize> BandOf<S, B> {
    /// The band of a node surrounded by 8 cells of element matrix `ke`,
    /// with rows along `axis` (summed in double precision, then rounded).
    pub fn new(ke: &ElementMatrix, axis: usize) -> Self {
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
                let mut coef = [S::ZERO; B];
                for (j, c) in coef.iter_mut().enumerate() {
                    let r = (j % 3) as i32;
                    // x index 3 (line + i + along) + col against output 3 i + r.
                    let along = (d + r).div_euclid(3);
                    let col = (d + r).rem_euclid(3);
                    if (-1..=1).contains(&along) {
                        let v = blocks[slot(offset(axis, l, along))][r as usize][col as usize];
                        if v.abs() > NOISE * largest {
                            *c = S::from_f64(v);
                        }
                    }
                }
                if coef.iter().any(|&c| c != S::ZERO) {
                    terms.push((l, k, coef));
                }
            }
        }
        BandOf { terms }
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
            .map(|(_, _, c)| c[..3].iter().filter(|&&v| v != S::ZERO).count())
            .sum()
    }

    /// K x on the run's nodes into `out` (3 * len values), `P` = 2 B
    /// outputs per pass. Every output sums its terms in the same order,
    /// whatever the run or thread.
    #[inline(always)]
    pub fn apply<L: Lanes<S = S>, const P: usize>(
        &self,
        lanes: L,
        run: &Run,
        x: &[S],
        out: &mut [S],
    ) {
        debug_assert_eq!(out.len(), 3 * run.len as usize);
        debug_assert!(B == BLOCK_VECTORS * L::W && P == 2 * B);
        let bases = run.lines.map(|b| 3 * b as usize - HALF);
        let (first_base, last_base) = (
            bases.iter().copied().min().unwrap_or(0),
            bases.iter().copied().max().unwrap_or(0),
        );
        for (pass, out) in out.chunks_mut(P).enumerate() {
            let j0 = pass * P;
            let acc = if last_base + j0 + DIAGONALS - 1 + P <= x.len() {
                self.pass::<L, P>(lanes, x, bases.map(|b| b + j0))
            } else {
                // A pass longer than the runs were cut for (single
                // precision's) reads past the end of x: it reads a
                // zero-padded copy instead (those outputs are dropped).
                let from = first_base + j0;
                let mut padded = x[from..].to_vec();
                padded.resize(last_base + j0 + DIAGONALS - 1 + P - from, S::ZERO);
                self.pass::<L, P>(lanes, &padded, bases.map(|b| b + j0 - from))
            };
            for (o, v) in out.chunks_mut(L::W).zip(acc) {
                lanes.store(v, o);
            }
        }
    }

    /// The sums of one pass, its window on neighbour row l starting at
    /// x[starts[l]]. Two blocks at a time: six independent sums hide the
    /// latency, and each coefficient vector serves both.
    #[inline(always)]
    fn pass<L: Lanes<S = S>, const P: usize>(
        &self,
        lanes: L,
        x: &[S],
        starts: [usize; 9],
    ) -> [L::V; PASS_VECTORS] {
        let mut acc = [lanes.zero(); PASS_VECTORS];
        for &(l, k, ref coef) in &self.terms {
            let w: &[S; P] = x[starts[l] + k..starts[l] + k + P]
                .try_into()
                .expect("window length");
            for v in 0..BLOCK_VECTORS {
                let c = lanes.load(coef, L::W * v);
                acc[v] = lanes.mul_add(c, lanes.load(w, L::W * v), acc[v]);
                let u = v + BLOCK_VECTORS;
                acc[u] = lanes.mul_add(c, lanes.load(w, L::W * u), acc[u]);
            }
        }
        acc
    }
}

/// The scalars of the kernels: f64, and f32 for the eigensolver's
/// smoother (half the memory traffic and twice the lanes).
pub trait Real:
    Copy
    + Send
    + Sync
    + PartialEq
    + std::fmt::Debug
    + std::ops::Add<Output = Self>
    + std::ops::Sub<Output = Self>
    + std::ops::Mul<Output = Self>
    + std::ops::Div<Output = Self>
    + std::ops::AddAssign
    + std::ops::SubAssign
    + 'static
{
    const ZERO: Self;
    fn from_f64(v: f64) -> Self;
    fn to_f64(self) -> f64;
}

impl Real for f64 {
    const ZERO: f64 = 0.0;
    #[inline(always)]
    fn from_f64(v: f64) -> f64 {
        v
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self
    }
}

impl Real for f32 {
    const ZERO: f32 = 0.0;
    #[inline(always)]
    fn from_f64(v: f64) -> f32 {
        v as f32
    }
    #[inline(always)]
    fn to_f64(self) -> f64 {
        self as f64
    }
}

/// W lanes of scalar S: fused multiply-adds on AVX2 + FMA ([`Avx2`],
/// [`Avx2F32`]), plain ones otherwise ([`Plain`], [`Plain32`]). The kernels
/// are written once over this; a lane's bits depend on which kind runs,
/// nothing else.
pub(super) trait Lanes: Copy {
    type S: Real;
    type V: Copy;
    const W: usize;
    fn zero(self) -> Self::V;
    /// s[i..i + W].
    fn load(self, s: &[Self::S], i: usize) -> Self::V;
    /// a * b + c.
    fn mul_add(self, a: Self::V, b: Self::V, c: Self::V) -> Self::V;
    /// The first out.len() (at most W) lanes into out.
    fn store(self, v: Self::V, out: &mut [Self::S]);
    /// The lanes' sum by pairs: (s0 + s1) + (s2 + s3), and so on.
    fn sum(self, v: Self::V) -> Self::S;
}

/// f64 lanes that also load 4 f32 values, widened: the coarse levels'
/// block rows, stored in single precision.
pub(super) trait WideLanes: Lanes<S = f64> {
    /// s[i..i + 4] as f64.
    fn load_f32(self, s: &[f32], i: usize) -> Self::V;
}

impl WideLanes for Plain {
    #[inline(always)]
    fn load_f32(self, s: &[f32], i: usize) -> [f64; 4] {
        std::array::from_fn(|t| s[i + t] as f64)
    }
}

#[cfg(target_arch = "x86_64")]
impl WideLanes for Avx2 {
    #[inline(always)]
    fn load_f32(self, s: &[f32], i: usize) -> pulp::f64x4 {
        let v: [f32; 4] = s[i..i + 4].try_into().expect("4 lanes");
        self.0.convert_f32x4_to_f64x4(pulp::cast(v))
    }
}

/// Sum by pairs of N (a power of two) values: (s0 + s1) + (s2 + s3), ...
#[inline(always)]
fn pairwise<S: Real, const N: usize>(mut s: [S; N]) -> S {
    let mut m = N;
    while m > 1 {
        for i in 0..m / 2 {
            s[i] = s[2 * i] + s[2 * i + 1];
        }
        m /= 2;
    }
    s[0]
}

/// Plain lanes of `N` scalars.
macro_rules! plain_lanes {
    ($name:ident, $s:ty, $n:literal) => {
        #[derive(Clone, Copy)]
        pub(super) struct $name;

        impl Lanes for $name {
            type S = $s;
            type V = [$s; $n];
            const W: usize = $n;
            #[inline(always)]
            fn zero(self) -> [$s; $n] {
                [0.0; $n]
            }
            #[inline(always)]
            fn load(self, s: &[$s], i: usize) -> [$s; $n] {
                s[i..i + $n].try_into().expect("lanes")
            }
            #[inline(always)]
            fn mul_add(self, a: [$s; $n], b: [$s; $n], c: [$s; $n]) -> [$s; $n] {
                std::array::from_fn(|t| a[t] * b[t] + c[t])
            }
            #[inline(always)]
            fn store(self, v: [$s; $n], out: &mut [$s]) {
                let k = out.len();
                out.copy_from_slice(&v[..k]);
            }
            #[inline(always)]
            fn sum(self, v: [$s; $n]) -> $s {
                pairwise(v)
            }
        }
    };
}

plain_lanes!(Plain, f64, 4);
plain_lanes!(Plain32, f32, 8);

/// AVX2 + FMA lanes over pulp's vector type `$v`.
macro_rules! avx2_lanes {
    ($name:ident, $plain:ident, $s:ty, $n:literal, $v:ty, $splat:ident, $fma:ident) => {
        #[cfg(target_arch = "x86_64")]
        #[derive(Clone, Copy)]
        pub(super) struct $name(pub pulp::x86::V3);

        #[cfg(target_arch = "x86_64")]
        impl Lanes for $name {
            type S = $s;
            type V = $v;
            const W: usize = $n;
            #[inline(always)]
            fn zero(self) -> $v {
                self.0.$splat(0.0)
            }
            #[inline(always)]
            fn load(self, s: &[$s], i: usize) -> $v {
                pulp::cast($plain.load(s, i))
            }
            #[inline(always)]
            fn mul_add(self, a: $v, b: $v, c: $v) -> $v {
                self.0.$fma(a, b, c)
            }
            #[inline(always)]
            fn store(self, v: $v, out: &mut [$s]) {
                $plain.store(pulp::cast(v), out)
            }
            #[inline(always)]
            fn sum(self, v: $v) -> $s {
                $plain.sum(pulp::cast(v))
            }
        }
    };
}

avx2_lanes!(Avx2, Plain, f64, 4, pulp::f64x4, splat_f64x4, mul_add_f64x4);
avx2_lanes!(
    Avx2F32,
    Plain32,
    f32,
    8,
    pulp::f32x8,
    splat_f32x8,
    mul_add_f32x8
);

/// a . b over 24 values: lane sums, then the lanes by pairs.
#[inline(always)]
pub(super) fn dot24<L: Lanes>(lanes: L, a: &[L::S; 24], b: &[L::S; 24]) -> L::S {
    let mut acc = lanes.zero();
    for i in (0..24).step_by(L::W) {
        acc = lanes.mul_add(lanes.load(a, i), lanes.load(b, i), acc);
    }
    lanes.sum(acc)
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
pub(super) fn split_by_ranges<'r, 'y, S>(
    ranges: impl Iterator<Item = &'r NodeRange>,
    y: &'y mut [S],
) -> Vec<&'y mut [S]> {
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
