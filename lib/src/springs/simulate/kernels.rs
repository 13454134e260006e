//! The spring-force kernels: the stepping view of a system ([`Model`]),
//! its force order, the partition into node ranges, and the per-node sums
//! every scheme calls.

use super::*;

/// Springs below this count are handled on one thread (rayon's overhead
/// would dominate); every path gives identical bits.
pub(super) const PARALLEL_SPRINGS: usize = 40_000;
pub(super) const CHUNK: usize = 4096;

/// One part of the spring-force partition: a contiguous range of nodes,
/// with the springs that reach into it from below (lower end before the
/// range), in the force order. The part's own springs are those whose lower
/// end is in the range (see [`Model::upper`]); springs across two parts are
/// evaluated by both.
pub(super) struct Part {
    pub(super) nodes: std::ops::Range<usize>,
    pub(super) incoming: Vec<Incoming>,
}

/// A spring whose lower end lies before a part and whose upper end lies in
/// it.
#[derive(Clone, Copy)]
pub(super) struct Incoming {
    pub(super) lower: u32,
    /// The upper end's index within the part.
    pub(super) upper_local: u32,
    pub(super) stiffness: f64,
    pub(super) rest: f64,
}

/// Where the force loop puts each spring's potential energy, by the
/// spring's index in the force order (nowhere, or a frame's buffer).
pub(super) trait EnergySink {
    const ON: bool;
    fn store(&mut self, spring: usize, energy: f64);
}

pub(super) struct NoEnergy;

impl EnergySink for NoEnergy {
    const ON: bool = false;
    #[inline(always)]
    fn store(&mut self, _: usize, _: f64) {}
}

/// A spring as seen from its lower end.
#[derive(Clone, Copy)]
pub(super) struct UpperEnd {
    pub(super) node: u32,
    pub(super) stiffness: f64,
    pub(super) rest: f64,
}

/// Precomputed, read-only view of a system for stepping.
///
/// The force order: every spring is oriented from its lower to its upper
/// node index and the springs are grouped by lower end, in node order. Each
/// node's spring force is summed in that order (first the springs coming up
/// into it, then its own), on every path and for any thread count, so the
/// bits never depend on how the work is split. The order also lets the
/// force loop keep a node's own sum in registers.
pub(super) struct Model<'a> {
    pub(super) sys: &'a SpringSystem,
    pub(super) pinned: Vec<bool>,
    /// 1 / m per node (the same bits as dividing each time).
    pub(super) inv_mass: Vec<f64>,
    /// Springs with lower end a: `upper[first[a]..first[a + 1]]`.
    pub(super) first: Vec<u32>,
    pub(super) upper: Vec<UpperEnd>,
    /// The system's index of each spring in the force order.
    pub(super) system_index: Vec<u32>,
    /// Node -> incident springs as CSR, in the force order; entry = 2 *
    /// spring + (0 at a, 1 at b) in the system's own numbering and
    /// orientation.
    pub(super) inc_offsets: Vec<u32>,
    pub(super) inc: Vec<u32>,
    pub(super) parallel: bool,
    /// Spring forces by parts in parallel, one part per worker thread (none:
    /// one serial pass).
    pub(super) parts: Vec<Part>,
    pub(super) gravity: V3,
    /// Per coordinate (3 per node, for [`Model::update_nodes`]): 1 / m and
    /// whether the node is free (not pinned); the gravity per coordinate of
    /// one block of nodes (the same for every block).
    pub(super) inv_mass3: Vec<f64>,
    pub(super) free3: Vec<bool>,
    pub(super) gravity_block: Vec<f64>,
}

impl<'a> Model<'a> {
    pub(super) fn new(sys: &'a SpringSystem, gravity: V3) -> Self {
        let n = sys.nodes.len();
        // The force loop reads positions unchecked (the readers validate
        // files; a system built in code must hold to it too).
        assert!(
            sys.pairs.iter().flatten().all(|&i| (i as usize) < n),
            "a spring end is not a node"
        );
        // Springs grouped by lower end (a counting sort), by upper end
        // within a group.
        let mut first = vec![0u32; n + 1];
        for [a, b] in &sys.pairs {
            first[*a.min(b) as usize + 1] += 1;
        }
        for i in 0..n {
            first[i + 1] += first[i];
        }
        let mut fill = first.clone();
        let mut order = vec![0u32; sys.pairs.len()];
        for (s, [a, b]) in sys.pairs.iter().enumerate() {
            let slot = &mut fill[*a.min(b) as usize];
            order[*slot as usize] = s as u32;
            *slot += 1;
        }
        let upper_of = |s: u32| {
            let [a, b] = sys.pairs[s as usize];
            a.max(b)
        };
        for a in 0..n {
            order[first[a] as usize..first[a + 1] as usize].sort_by_key(|s| upper_of(*s));
        }
        let upper = order
            .iter()
            .map(|&s| UpperEnd {
                node: upper_of(s),
                stiffness: sys.stiffness[s as usize],
                rest: sys.rest_length[s as usize],
            })
            .collect();

        let mut count = vec![0u32; n + 1];
        for [a, b] in &sys.pairs {
            count[*a as usize + 1] += 1;
            count[*b as usize + 1] += 1;
        }
        for i in 0..n {
            count[i + 1] += count[i];
        }
        let mut fill = count.clone();
        let mut inc = vec![0u32; 2 * sys.pairs.len()];
        for &s in &order {
            let [a, b] = sys.pairs[s as usize];
            for (side, node) in [(0u32, a), (1, b)] {
                let slot = &mut fill[node as usize];
                inc[*slot as usize] = 2 * s + side;
                *slot += 1;
            }
        }
        let mut pinned = vec![false; n];
        for f in &sys.fixed_nodes {
            if let Some(p) = pinned.get_mut(*f as usize) {
                *p = true;
            }
        }
        let parallel = sys.pairs.len() >= PARALLEL_SPRINGS;
        let inv_mass: Vec<f64> = sys.masses.iter().map(|m| 1.0 / m).collect();
        let mut model = Model {
            sys,
            inv_mass3: inv_mass.iter().flat_map(|m| [*m; 3]).collect(),
            gravity_block: (0..SUM_BLOCK).flat_map(|_| gravity).collect(),
            free3: pinned.iter().flat_map(|p| [!*p; 3]).collect(),
            system_index: order,
            pinned,
            inv_mass,
            first,
            upper,
            inc_offsets: count,
            inc,
            parallel,
            parts: Vec::new(),
            gravity,
        };
        let threads = rayon::current_num_threads();
        if parallel && threads > 1 {
            model.parts = model.partition(threads);
        }
        model
    }

    /// Split the nodes into `p` contiguous ranges with about equal numbers
    /// of spring ends, each with the springs that reach into it from below.
    pub(super) fn partition(&self, p: usize) -> Vec<Part> {
        let n = self.sys.nodes.len();
        let ends = self.inc.len();
        let mut parts: Vec<Part> = Vec::with_capacity(p);
        let mut start = 0;
        for t in 1..=p {
            let end = if t == p {
                n
            } else {
                let target = ends * t / p;
                let cut = self.inc_offsets.partition_point(|&o| (o as usize) < target);
                // Whole blocks of the per-step sums (see SUM_BLOCK).
                let cut = (cut + SUM_BLOCK / 2) / SUM_BLOCK * SUM_BLOCK;
                cut.clamp(start, n)
            };
            parts.push(Part {
                nodes: start..end,
                incoming: Vec::new(),
            });
            start = end;
        }
        let ends: Vec<usize> = parts.iter().map(|q| q.nodes.end).collect();
        let owner = |node: usize| ends.partition_point(|&end| end <= node);
        let mut lists = vec![Vec::new(); p];
        for a in 0..n {
            let pa = owner(a);
            for s in self.own_springs(a) {
                let pb = owner(s.node as usize);
                if pb != pa {
                    lists[pb].push(Incoming {
                        lower: a as u32,
                        upper_local: s.node - parts[pb].nodes.start as u32,
                        stiffness: s.stiffness,
                        rest: s.rest,
                    });
                }
            }
        }
        for (part, list) in parts.iter_mut().zip(lists) {
            part.incoming = list;
        }
        parts
    }

    /// The springs whose lower end is node a, in the force order.
    #[inline(always)]
    pub(super) fn own_springs(&self, a: usize) -> &[UpperEnd] {
        &self.upper[self.first[a] as usize..self.first[a + 1] as usize]
    }

    /// Adds the forces of node a's own springs to `acc` (a's sum so far)
    /// and returns it; subtracts each at its upper end if that lies in
    /// `out`, which holds the nodes from `lo`.
    #[inline(always)]
    pub(super) fn add_own_springs(
        &self,
        a: usize,
        x: &[V3],
        acc: V3,
        out: &mut [V3],
        lo: usize,
    ) -> V3 {
        self.add_own_springs_with(a, x, acc, out, lo, &mut NoEnergy)
    }

    /// [`Model::add_own_springs`], also handing each spring's potential
    /// energy to `energy` (computed from the same length, with the
    /// operations of [`frame::FrameSpec::springs_part`], so the same bits).
    #[inline(always)]
    pub(super) fn add_own_springs_with<E: EnergySink>(
        &self,
        a: usize,
        x: &[V3],
        acc: V3,
        out: &mut [V3],
        lo: usize,
        energy: &mut E,
    ) -> V3 {
        self.add_own_springs_scalar(a, x, acc, out, lo, energy)
    }

    /// The springs of node a in plain Rust, each with the operations of
    /// [`force`], so every path that sums them gets the same bits.
    #[inline(always)]
    fn add_own_springs_scalar<E: EnergySink>(
        &self,
        a: usize,
        x: &[V3],
        mut acc: V3,
        out: &mut [V3],
        lo: usize,
        energy: &mut E,
    ) -> V3 {
        let xa = x[a];
        let first = self.first[a] as usize;
        for (j, s) in self.own_springs(a).iter().enumerate() {
            let b = s.node as usize;
            if E::ON {
                let d = sub(x[b], xa);
                let e = dot3(d, d).sqrt() - s.rest;
                energy.store(first + j, 0.5 * s.stiffness * e * e);
            }
            let f = force(xa, x[b], s.stiffness, s.rest);
            for c in 0..3 {
                acc[c] += f[c];
            }
            // b > a >= lo, so the subtraction cannot wrap.
            if let Some(ob) = out.get_mut(b - lo) {
                for c in 0..3 {
                    ob[c] -= f[c];
                }
            }
        }
        acc
    }

    /// The springs at node i: 2 * spring + (0 at its a end, 1 at b).
    pub(super) fn incident(&self, i: usize) -> &[u32] {
        &self.inc[self.inc_offsets[i] as usize..self.inc_offsets[i + 1] as usize]
    }

    /// Potential energy 1/2 k (l - L)^2 of spring s (system numbering).
    pub(super) fn spring_energy(&self, s: usize, x: &[V3]) -> f64 {
        let [a, b] = self.sys.pairs[s];
        let d = sub(x[b as usize], x[a as usize]);
        let e = dot3(d, d).sqrt() - self.sys.rest_length[s];
        0.5 * self.sys.stiffness[s] * e * e
    }

    /// Sum per-spring vectors `w` (acting +w on a, -w on b) into per-node
    /// `out`, in the force order.
    pub(super) fn gather_into(&self, w: &[V3], out: &mut [V3]) {
        out.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, o) in chunk.iter_mut().enumerate() {
                    let i = c * CHUNK + k;
                    let mut acc = [0.0; 3];
                    for e in self.incident(i) {
                        let wv = w[(*e >> 1) as usize];
                        if e & 1 == 0 {
                            for a in 0..3 {
                                acc[a] += wv[a];
                            }
                        } else {
                            for a in 0..3 {
                                acc[a] -= wv[a];
                            }
                        }
                    }
                    *o = acc;
                }
            });
    }

    /// Spring force on each node, summed in the force order (see [`Model`]),
    /// so the serial pass, the parallel parts and the gather give the same
    /// bits.
    pub(super) fn spring_forces_into(&self, x: &[V3], out: &mut [V3]) {
        if self.parts.is_empty() {
            out.fill([0.0; 3]);
            for a in 0..out.len() {
                out[a] = self.add_own_springs(a, x, out[a], out, 0);
            }
            return;
        }
        let mut pieces = Vec::with_capacity(self.parts.len());
        let mut rest = out;
        for part in &self.parts {
            let (head, tail) = rest.split_at_mut(part.nodes.len());
            pieces.push(head);
            rest = tail;
        }
        self.parts
            .par_iter()
            .zip(pieces)
            .for_each(|(part, out)| self.part_forces(part, x, out));
    }

    /// The spring forces on the nodes of one part (`out` is that part of the
    /// node array): first the springs coming up into it, then each node's
    /// own, so every node sums the same terms in the same order as the
    /// serial pass.
    pub(super) fn part_forces(&self, part: &Part, x: &[V3], out: &mut [V3]) {
        self.part_forces_with(part, x, out, &mut NoEnergy)
    }

    /// [`Model::part_forces`], also handing the potential energy of each of
    /// the part's own springs (lower end in it) to `energy`.
    pub(super) fn part_forces_with<E: EnergySink>(
        &self,
        part: &Part,
        x: &[V3],
        out: &mut [V3],
        energy: &mut E,
    ) {
        self.part_forces_inline(part, x, out, energy)
    }

    #[inline(always)]
    pub(super) fn part_forces_inline<E: EnergySink>(
        &self,
        part: &Part,
        x: &[V3],
        out: &mut [V3],
        energy: &mut E,
    ) {
        out.fill([0.0; 3]);
        let lo = part.nodes.start;
        for s in &part.incoming {
            let b = s.upper_local as usize;
            let f = force(x[s.lower as usize], x[lo + b], s.stiffness, s.rest);
            for c in 0..3 {
                out[b][c] -= f[c];
            }
        }
        for a in part.nodes.clone() {
            out[a - lo] = self.add_own_springs_with(a, x, out[a - lo], out, lo, energy);
        }
    }

    /// Accelerations of every node: springs / m + g - b v; zero at pinned
    /// nodes.
    pub(super) fn accel_into(&self, x: &[V3], v: &[V3], acc: &mut [V3]) {
        self.spring_forces_into(x, acc);
        let (g, b) = (self.gravity, self.sys.damping);
        let nodes = acc.iter_mut().zip(v).zip(&self.inv_mass).zip(&self.pinned);
        for (((a, v), inv_m), pinned) in nodes {
            *a = if *pinned {
                [0.0; 3]
            } else {
                accel(*a, *v, *inv_m, g, b)
            };
        }
    }
}

/// Force on a of the spring a-b with stiffness k and rest length l0 (eq. 3):
/// k (l - L) d / l.
#[inline(always)]
pub(super) fn force(xa: V3, xb: V3, k: f64, l0: f64) -> V3 {
    let d = sub(xb, xa);
    let l = dot3(d, d).sqrt();
    let c = k * (l - l0) / l;
    [c * d[0], c * d[1], c * d[2]]
}
