//! Dynamics of the mass-spring lattice (the paper's sections 4.2-4.4).
//!
//! Forces per node i (eqs. 1-4): gravity m_i g, damping -b m_i v_i (the
//! system's `damping` b is per unit mass, 1/s, so the damping rate does not
//! depend on the level), and the springs, f = k (l - L) d/l along each spring
//! (eq. 3). Newton's law (eqs. 5-7) is integrated by
//!
//! - [`Scheme::Euler`]: the paper's eqs. 8-9, velocity first, then position
//!   with the new velocity (symplectic Euler);
//! - [`Scheme::Midpoint`]: the paper's modified midpoint method (eqs. 10-13,
//!   Gragg's method) on the state (x, v) with n substeps h = dt/n;
//! - [`Scheme::Implicit`]: linearly implicit (backward) Euler as in Baraff and
//!   Witkin, "Large steps in cloth simulation" (SIGGRAPH 1998): one linear
//!   solve per step, (M (1 + h b) - h^2 K) dv = h (f + h K v), with K the
//!   spring Jacobian (its compressive geometric part clamped so the matrix
//!   stays positive definite), by matrix-free Jacobi-preconditioned
//!   conjugate gradients. Stable at frame-sized steps; numerically damped.
//!
//! Explicit schemes refuse a dt above the lattice's frequency bound:
//! omega_max^2 <= lambda_max(M^-1 L_k), L_k the spring graph Laplacian, under
//! any deformation (see [`crate::springs::stability`]), and symplectic
//! Euler with damping b is stable for omega^2 dt^2 + 2 b dt < 4; the modified
//! midpoint's leapfrog substeps need h omega_max < 1 (and are only weakly
//! stable below it: see [`recommended_dt`]).
//!
//! Ground: the plane z = 0 as a contact impulse inside the step. A node
//! whose step would end below the plane gets the normal velocity change
//! that ends it on the plane, or, when it arrived faster than a resting
//! contact (2 g dt), at e times its approach speed times dt above it (e the
//! restitution coefficient); a Coulomb friction impulse changes its
//! tangential velocity by at most mu times the normal change. The position
//! follows the changed velocity, so no node ever ends a step below the
//! plane and a node resting on it does not move.
//!
//! Energies per frame: kinetic, spring potential sum 1/2 k (l - L)^2,
//! gravitational -sum m g.x, and dissipated = the work of the damping
//! forces and of the contact impulses, each force of step n against the
//! step's mean velocity (v_before + v_after) / 2 (the work that makes the
//! leapfrog energy balance exact; see `ground_node`). K + U + G +
//! dissipated then stays constant up to the scheme's bounded O(dt)
//! oscillation (the implicit scheme's numerical damping is not counted).

use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering as AtomicOrdering};

use anyhow::{bail, Result};
use rayon::prelude::*;

use crate::model::{Energy, Frame, SpringSystem};
use crate::springs::lattice::spring_voxel_weights;
use crate::springs::stability;

mod frame;
use frame::{FrameSpec, FrameView, NodeOut};

/// Time-integration scheme.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Scheme {
    /// Symplectic Euler, the paper's eqs. 8-9.
    Euler,
    /// The paper's modified midpoint method (eqs. 10-13) with n substeps.
    Midpoint(usize),
    /// Linearly implicit Euler, one conjugate-gradient solve per step.
    Implicit,
}

impl Scheme {
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Euler => "euler",
            Scheme::Midpoint(_) => "midpoint",
            Scheme::Implicit => "implicit",
        }
    }
}

/// Ground contact parameters.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ground {
    /// Coefficient of restitution of the normal velocity, in [0, 1].
    pub restitution: f64,
    /// Coulomb friction coefficient, >= 0.
    pub friction: f64,
}

/// Run settings.
#[derive(Debug, Clone, PartialEq)]
pub struct SimSettings {
    pub scheme: Scheme,
    /// Time step, s.
    pub dt: f64,
    /// Steps per output frame.
    pub frame_every: usize,
    /// Number of frames written, the first at t = 0.
    pub frames: usize,
    /// Gravitational acceleration, m/s^2.
    pub gravity: [f64; 3],
    /// The plane z = 0, or none.
    pub ground: Option<Ground>,
    /// Store velocities in the frames.
    pub with_velocity: bool,
    /// Relative residual of the implicit scheme's solve.
    pub cg_tolerance: f64,
    pub cg_max_iterations: usize,
    /// [`omega_max_squared`] of the system when the caller already has it
    /// (it takes a Lanczos run, 0.2 s on a million springs); none: the run
    /// computes it for its time-step check.
    pub omega_max_squared: Option<f64>,
}

impl Default for SimSettings {
    fn default() -> Self {
        SimSettings {
            scheme: Scheme::Euler,
            dt: 1e-4,
            frame_every: 1,
            frames: 2,
            gravity: [0.0, 0.0, -9.81],
            ground: None,
            with_velocity: false,
            cg_tolerance: 1e-6,
            cg_max_iterations: 1000,
            omega_max_squared: None,
        }
    }
}

/// Initial placement of the rest shape.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Placement {
    /// Rotation about the centre of mass: (axis, angle in radians).
    pub tilt: Option<([f64; 3], f64)>,
    /// Height of the lowest node above z = 0 after the tilt, m (none: keep).
    pub height: Option<f64>,
    /// Initial velocity of every node, m/s.
    pub velocity: [f64; 3],
    /// Initial angular velocity about the centre of mass, rad/s.
    pub spin: [f64; 3],
}

/// Positions and velocities of every node.
#[derive(Debug, Clone, PartialEq)]
pub struct State {
    pub x: Vec<[f64; 3]>,
    pub v: Vec<[f64; 3]>,
}

/// What a run did.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct RunSummary {
    pub steps: usize,
    /// Spring force evaluations (springs x force evaluations).
    pub spring_updates: u64,
    /// Deepest any node ended a step below z = 0, m (0 with the ground on).
    pub max_depth: f64,
    /// Conjugate-gradient iterations (implicit scheme), total.
    pub cg_iterations: u64,
    /// The explicit stability limit of dt, s (infinite for implicit).
    pub dt_limit: f64,
}

type V3 = [f64; 3];

#[inline]
fn sub(a: V3, b: V3) -> V3 {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
#[inline]
fn add3(a: V3, b: V3) -> V3 {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
#[inline]
fn dot3(a: V3, b: V3) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
fn cross(a: V3, b: V3) -> V3 {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

/// Centre of mass.
pub fn centre_of_mass(masses: &[f64], x: &[V3]) -> V3 {
    let mut c = [0.0; 3];
    let mut m = 0.0;
    for (mi, xi) in masses.iter().zip(x) {
        m += mi;
        for a in 0..3 {
            c[a] += mi * xi[a];
        }
    }
    c.map(|s| if m > 0.0 { s / m } else { 0.0 })
}

/// Place the rest shape: tilt about the centre of mass, lift so the lowest
/// node is `height` above the ground, set the initial velocity and spin.
pub fn place(sys: &SpringSystem, p: &Placement) -> Result<State> {
    let mut x = sys.nodes.clone();
    let c = centre_of_mass(&sys.masses, &x);
    if let Some((axis, angle)) = p.tilt {
        let n = dot3(axis, axis).sqrt();
        if !(n.is_finite() && n > 0.0 && angle.is_finite()) {
            bail!(
                "tilt axis must be a nonzero vector and the angle finite, found {axis:?}, {angle}"
            );
        }
        let k = axis.map(|a| a / n);
        let (s, co) = angle.sin_cos();
        for xi in &mut x {
            // Rodrigues' rotation of xi - c about k.
            let r = sub(*xi, c);
            let kxr = cross(k, r);
            let kr = dot3(k, r);
            for a in 0..3 {
                xi[a] = c[a] + r[a] * co + kxr[a] * s + k[a] * kr * (1.0 - co);
            }
        }
    }
    if let Some(h) = p.height {
        if !h.is_finite() {
            bail!("height must be finite, found {h}");
        }
        let zmin = x.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min);
        for xi in &mut x {
            xi[2] += h - zmin;
        }
    }
    let c = centre_of_mass(&sys.masses, &x);
    let v = x
        .iter()
        .map(|xi| {
            let w = cross(p.spin, sub(*xi, c));
            [0, 1, 2].map(|a| p.velocity[a] + w[a])
        })
        .collect();
    Ok(State { x, v })
}

/// Bound on the squared highest angular frequency of the lattice under any
/// deformation (see [`crate::springs::stability`]).
pub fn omega_max_squared(sys: &SpringSystem) -> f64 {
    stability::frequency_bound(sys).omega_max_squared
}

/// Largest stable time step of an explicit scheme, s (infinite for the
/// implicit scheme or a system without springs).
pub fn stability_limit(sys: &SpringSystem, scheme: Scheme) -> f64 {
    stability_limit_from(omega_max_squared(sys), sys.damping, scheme)
}

/// [`stability_limit`] from an already computed [`omega_max_squared`] `w2`
/// and the damping `b`.
pub fn stability_limit_from(w2: f64, b: f64, scheme: Scheme) -> f64 {
    match scheme {
        Scheme::Implicit => f64::INFINITY,
        _ if w2 <= 0.0 => {
            if b > 0.0 {
                2.0 / b
            } else {
                f64::INFINITY
            }
        }
        // Root of w2 dt^2 + 2 b dt = 4.
        Scheme::Euler => (-b + (b * b + 4.0 * w2).sqrt()) / w2,
        Scheme::Midpoint(n) => n as f64 / w2.sqrt(),
    }
}

/// A time step that is comfortably stable: 0.8 of the (already
/// conservative: it holds for any deformation) limit for symplectic Euler; h omega_max = 0.2 for the modified midpoint method, whose substeps
/// are only weakly stable for oscillations (its amplification on y' = i w y
/// exceeds 1 by about 1e-4 per step at h w = 0.2 and 8e-3 at h w = 0.5, for
/// any n), so the damping b dt must outweigh that; 2 ms for implicit Euler.
pub fn recommended_dt(sys: &SpringSystem, scheme: Scheme) -> f64 {
    recommended_dt_for(stability_limit(sys, scheme), scheme)
}

/// [`recommended_dt`] from an already computed [`stability_limit`] (the
/// limit takes a Lanczos run, worth doing once on a large lattice).
pub fn recommended_dt_for(limit: f64, scheme: Scheme) -> f64 {
    match scheme {
        Scheme::Euler => 0.8 * limit,
        Scheme::Midpoint(_) => 0.2 * limit,
        Scheme::Implicit => 2e-3,
    }
}

/// Springs below this count are handled on one thread (rayon's overhead
/// would dominate); every path gives identical bits.
const PARALLEL_SPRINGS: usize = 40_000;
const CHUNK: usize = 4096;

/// One part of the spring-force partition: a contiguous range of nodes,
/// with the springs that reach into it from below (lower end before the
/// range), in the force order. The part's own springs are those whose lower
/// end is in the range (see [`Model::upper`]); springs across two parts are
/// evaluated by both.
struct Part {
    nodes: std::ops::Range<usize>,
    incoming: Vec<Incoming>,
    /// The nodes outside the range whose positions the part's forces read
    /// (other threads wrote them in the step before), ascending.
    halo: Vec<u32>,
    /// The part's nodes in other parts' halos, ascending.
    exported: Vec<u32>,
    /// The springs of the nodes from the range's start to here all end in
    /// the range.
    inner_end: usize,
}

/// A spring whose lower end lies before a part and whose upper end lies in
/// it.
#[derive(Clone, Copy)]
struct Incoming {
    lower: u32,
    /// The upper end's index within the part.
    upper_local: u32,
    stiffness: f64,
    rest: f64,
}

/// Where the force loop puts each spring's potential energy, by the
/// spring's index in the force order (nowhere, or a frame's buffer).
trait EnergySink {
    const ON: bool;
    fn store(&mut self, spring: usize, energy: f64);
}

struct NoEnergy;

impl EnergySink for NoEnergy {
    const ON: bool = false;
    #[inline(always)]
    fn store(&mut self, _: usize, _: f64) {}
}

/// The spring energies of a frame, written by the thread that holds each
/// spring's lower end.
struct EnergyInto<'a>(&'a Shared<f64>);

impl EnergySink for EnergyInto<'_> {
    const ON: bool = true;
    #[inline(always)]
    fn store(&mut self, spring: usize, energy: f64) {
        // SAFETY: each spring has one lower end, so one writer (the step
        // protocol of `euler_threaded` keeps readers out meanwhile).
        unsafe { self.0.write(spring, energy) }
    }
}

/// A spring as seen from its lower end.
#[derive(Clone, Copy)]
struct UpperEnd {
    node: u32,
    stiffness: f64,
    rest: f64,
}

/// Precomputed, read-only view of a system for stepping.
///
/// The force order: every spring is oriented from its lower to its upper
/// node index and the springs are grouped by lower end, in node order. Each
/// node's spring force is summed in that order (first the springs coming up
/// into it, then its own), on every path and for any thread count, so the
/// bits never depend on how the work is split. The order also lets the
/// force loop keep a node's own sum in registers.
struct Model<'a> {
    sys: &'a SpringSystem,
    pinned: Vec<bool>,
    /// 1 / m per node (the same bits as dividing each time).
    inv_mass: Vec<f64>,
    /// Springs with lower end a: `upper[first[a]..first[a + 1]]`.
    first: Vec<u32>,
    upper: Vec<UpperEnd>,
    /// The system's index of each spring in the force order.
    system_index: Vec<u32>,
    /// Node -> incident springs as CSR, in the force order; entry = 2 *
    /// spring + (0 at a, 1 at b) in the system's own numbering and
    /// orientation.
    inc_offsets: Vec<u32>,
    inc: Vec<u32>,
    parallel: bool,
    /// Spring forces by parts in parallel, one part per worker thread (none:
    /// one serial pass).
    parts: Vec<Part>,
    gravity: V3,
    /// Per coordinate (3 per node, for [`Model::update_nodes`]): 1 / m and
    /// whether the node is free (not pinned); the gravity per coordinate of
    /// one block of nodes (the same for every block).
    inv_mass3: Vec<f64>,
    free3: Vec<bool>,
    gravity_block: Vec<f64>,
    advance: Advance,
}

impl<'a> Model<'a> {
    fn new(sys: &'a SpringSystem, gravity: V3) -> Self {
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
            advance: Advance::detect(),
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
    fn partition(&self, p: usize) -> Vec<Part> {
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
                halo: Vec::new(),
                exported: Vec::new(),
                inner_end: start,
            });
            start = end;
        }
        let ends: Vec<usize> = parts.iter().map(|q| q.nodes.end).collect();
        let owner = |node: usize| ends.partition_point(|&end| end <= node);
        let mut lists = vec![Vec::new(); p];
        let mut halos = vec![Vec::new(); p];
        for a in 0..n {
            let pa = owner(a);
            for s in self.own_springs(a) {
                let pb = owner(s.node as usize);
                if pb != pa {
                    halos[pa].push(s.node);
                    halos[pb].push(a as u32);
                    lists[pb].push(Incoming {
                        lower: a as u32,
                        upper_local: s.node - parts[pb].nodes.start as u32,
                        stiffness: s.stiffness,
                        rest: s.rest,
                    });
                }
            }
        }
        for ((part, list), mut halo) in parts.iter_mut().zip(lists).zip(halos) {
            halo.sort_unstable();
            halo.dedup();
            part.incoming = list;
            part.halo = halo;
        }
        let mut exported = vec![Vec::new(); p];
        for part in &parts {
            for &i in &part.halo {
                exported[owner(i as usize)].push(i);
            }
        }
        for (part, mut e) in parts.iter_mut().zip(exported) {
            e.sort_unstable();
            e.dedup();
            part.exported = e;
            let r = part.nodes.clone();
            let leaves = |a: &usize| {
                self.own_springs(*a)
                    .iter()
                    .any(|s| s.node as usize >= r.end)
            };
            part.inner_end = r.clone().find(leaves).unwrap_or(r.end);
        }
        parts
    }

    /// The springs whose lower end is node a, in the force order.
    #[inline(always)]
    fn own_springs(&self, a: usize) -> &[UpperEnd] {
        &self.upper[self.first[a] as usize..self.first[a + 1] as usize]
    }

    /// Adds the forces of node a's own springs to `acc` (a's sum so far)
    /// and returns it; subtracts each at its upper end if that lies in
    /// `out`, which holds the nodes from `lo`.
    #[inline(always)]
    fn add_own_springs(&self, a: usize, x: &[V3], acc: V3, out: &mut [V3], lo: usize) -> V3 {
        self.add_own_springs_with(a, x, acc, out, lo, &mut NoEnergy)
    }

    /// [`Model::add_own_springs`], also handing each spring's potential
    /// energy to `energy` (computed from the same length, with the
    /// operations of [`frame::FrameSpec::springs_part`], so the same bits).
    #[inline(always)]
    fn add_own_springs_with<E: EnergySink>(
        &self,
        a: usize,
        x: &[V3],
        acc: V3,
        out: &mut [V3],
        lo: usize,
        energy: &mut E,
    ) -> V3 {
        // SAFETY: without ALL_IN every access is checked.
        unsafe { self.add_own_springs_in::<E, false>(a, x, acc, out, lo, energy) }
    }

    /// [`Model::add_own_springs_with`], without bounds checks with `ALL_IN`.
    ///
    /// SAFETY: with `ALL_IN`, every upper end b of a's springs lies in
    /// `out` (b - lo < out.len()) and in `x`.
    #[inline(always)]
    unsafe fn add_own_springs_in<E: EnergySink, const ALL_IN: bool>(
        &self,
        a: usize,
        x: &[V3],
        acc: V3,
        out: &mut [V3],
        lo: usize,
        energy: &mut E,
    ) -> V3 {
        #[cfg(target_arch = "x86_64")]
        {
            self.add_own_springs_sse2::<E, ALL_IN>(a, x, acc, out, lo, energy)
        }
        #[cfg(not(target_arch = "x86_64"))]
        {
            self.add_own_springs_scalar(a, x, acc, out, lo, energy)
        }
    }

    /// [`Model::add_own_springs`] in plain Rust: the reference for the
    /// SSE2 version and the code on other architectures.
    #[inline(always)]
    #[cfg_attr(target_arch = "x86_64", allow(dead_code))]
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

    /// [`Model::add_own_springs`] in SSE2 (part of every x86-64 CPU), two
    /// springs at a time, one per lane: the same IEEE operations in the
    /// same order as [`force`], and the forces added to a's sum in spring
    /// order, hence the same bits as the scalar code, with half the square
    /// roots and divisions issued and fewer instructions per spring. An odd
    /// last spring goes alone, with x and y in one register. With `ALL_IN`
    /// it skips the bounds checks.
    ///
    /// SAFETY: with `ALL_IN`, the promise of [`Model::add_own_springs_in`]
    /// with it.
    #[cfg(target_arch = "x86_64")]
    #[inline(always)]
    unsafe fn add_own_springs_sse2<E: EnergySink, const ALL_IN: bool>(
        &self,
        a: usize,
        x: &[V3],
        acc: V3,
        out: &mut [V3],
        lo: usize,
        energy: &mut E,
    ) -> V3 {
        use std::arch::x86_64::*;
        // SAFETY: SSE2 is in the x86-64 baseline; every pointer comes from
        // an element ([f64; 3]: xy at 0, z at 2) that is bounds-checked or,
        // with ALL_IN, in bounds by the caller's promise, and the unaligned
        // loads and stores stay within it.
        unsafe {
            let pa = x[a].as_ptr();
            let (xa_xy, za) = (_mm_loadu_pd(pa), _mm_load_sd(pa.add(2)));
            let (xa, ya, za2) = (
                _mm_set1_pd(*pa),
                _mm_set1_pd(*pa.add(1)),
                _mm_set1_pd(*pa.add(2)),
            );
            let (mut acc_xy, mut acc_z) = (_mm_loadu_pd(acc.as_ptr()), _mm_load_sd(&acc[2]));
            let first = self.first[a] as usize;
            let springs = self.own_springs(a);
            // Subtracts f (x, y in one register, z in the low lane of the
            // other) at b's end when b lies in `out`.
            let mut scatter = |b: usize, f_xy: __m128d, f_z: __m128d| {
                // b > a >= lo, so the subtraction cannot wrap.
                let ob = if ALL_IN {
                    Some(out.get_unchecked_mut(b - lo))
                } else {
                    out.get_mut(b - lo)
                };
                if let Some(ob) = ob {
                    let pb = ob.as_mut_ptr();
                    _mm_storeu_pd(pb, _mm_sub_pd(_mm_loadu_pd(pb), f_xy));
                    _mm_store_sd(pb.add(2), _mm_sub_sd(_mm_load_sd(pb.add(2)), f_z));
                }
            };
            let mut pairs = springs.chunks_exact(2);
            for (p, pair) in pairs.by_ref().enumerate() {
                let (s1, s2) = (&pair[0], &pair[1]);
                let (b1, b2) = (s1.node as usize, s2.node as usize);
                let (p1, p2) = if ALL_IN {
                    (x.get_unchecked(b1).as_ptr(), x.get_unchecked(b2).as_ptr())
                } else {
                    (x[b1].as_ptr(), x[b2].as_ptr())
                };
                let (xy1, xy2) = (_mm_loadu_pd(p1), _mm_loadu_pd(p2));
                let dx = _mm_sub_pd(_mm_unpacklo_pd(xy1, xy2), xa);
                let dy = _mm_sub_pd(_mm_unpackhi_pd(xy1, xy2), ya);
                let dz = _mm_sub_pd(_mm_loadh_pd(_mm_load_sd(p1.add(2)), p2.add(2)), za2);
                // (dx dx + dy dy) + dz dz, as dot3.
                let ll = _mm_add_pd(
                    _mm_add_pd(_mm_mul_pd(dx, dx), _mm_mul_pd(dy, dy)),
                    _mm_mul_pd(dz, dz),
                );
                let l = _mm_sqrt_pd(ll);
                let stretch = _mm_sub_pd(l, _mm_set_pd(s2.rest, s1.rest));
                if E::ON {
                    let mut e = [0.0; 2];
                    _mm_storeu_pd(e.as_mut_ptr(), stretch);
                    energy.store(first + 2 * p, 0.5 * s1.stiffness * e[0] * e[0]);
                    energy.store(first + 2 * p + 1, 0.5 * s2.stiffness * e[1] * e[1]);
                }
                // k (l - L) / l, as force.
                let k = _mm_set_pd(s2.stiffness, s1.stiffness);
                let c = _mm_div_pd(_mm_mul_pd(k, stretch), l);
                let (fx, fy, fz) = (_mm_mul_pd(c, dx), _mm_mul_pd(c, dy), _mm_mul_pd(c, dz));
                let (f1_xy, f2_xy) = (_mm_unpacklo_pd(fx, fy), _mm_unpackhi_pd(fx, fy));
                let f2_z = _mm_unpackhi_pd(fz, fz);
                acc_xy = _mm_add_pd(_mm_add_pd(acc_xy, f1_xy), f2_xy);
                acc_z = _mm_add_sd(_mm_add_sd(acc_z, fz), f2_z);
                scatter(b1, f1_xy, fz);
                scatter(b2, f2_xy, f2_z);
            }
            if let [s] = pairs.remainder() {
                let b = s.node as usize;
                let pb = if ALL_IN { x.get_unchecked(b) } else { &x[b] }.as_ptr();
                let d_xy = _mm_sub_pd(_mm_loadu_pd(pb), xa_xy);
                let d_z = _mm_sub_sd(_mm_load_sd(pb.add(2)), za);
                let sq = _mm_mul_pd(d_xy, d_xy);
                let ll = _mm_add_sd(
                    _mm_add_sd(sq, _mm_unpackhi_pd(sq, sq)),
                    _mm_mul_sd(d_z, d_z),
                );
                let l = _mm_sqrt_sd(ll, ll);
                let stretch = _mm_sub_sd(l, _mm_set_sd(s.rest));
                if E::ON {
                    let e = _mm_cvtsd_f64(stretch);
                    energy.store(first + springs.len() - 1, 0.5 * s.stiffness * e * e);
                }
                let k_stretch = _mm_mul_sd(_mm_set_sd(s.stiffness), stretch);
                let c = _mm_div_sd(k_stretch, l);
                let f_xy = _mm_mul_pd(_mm_unpacklo_pd(c, c), d_xy);
                let f_z = _mm_mul_sd(c, d_z);
                acc_xy = _mm_add_pd(acc_xy, f_xy);
                acc_z = _mm_add_sd(acc_z, f_z);
                scatter(b, f_xy, f_z);
            }
            let mut sum = [0.0; 3];
            _mm_storeu_pd(sum.as_mut_ptr(), acc_xy);
            _mm_store_sd(&mut sum[2], acc_z);
            sum
        }
    }

    /// The springs at node i: 2 * spring + (0 at its a end, 1 at b).
    fn incident(&self, i: usize) -> &[u32] {
        &self.inc[self.inc_offsets[i] as usize..self.inc_offsets[i + 1] as usize]
    }

    /// Potential energy 1/2 k (l - L)^2 of spring s (system numbering).
    fn spring_energy(&self, s: usize, x: &[V3]) -> f64 {
        let [a, b] = self.sys.pairs[s];
        let d = sub(x[b as usize], x[a as usize]);
        let e = dot3(d, d).sqrt() - self.sys.rest_length[s];
        0.5 * self.sys.stiffness[s] * e * e
    }

    /// Sum per-spring vectors `w` (acting +w on a, -w on b) into per-node
    /// `out`, in the force order.
    fn gather_into(&self, w: &[V3], out: &mut [V3]) {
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
    fn spring_forces_into(&self, x: &[V3], out: &mut [V3]) {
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
    fn part_forces(&self, part: &Part, x: &[V3], out: &mut [V3]) {
        self.part_forces_with(part, x, out, &mut NoEnergy)
    }

    /// [`Model::part_forces`], also handing the potential energy of each of
    /// the part's own springs (lower end in it) to `energy`.
    fn part_forces_with<E: EnergySink>(
        &self,
        part: &Part,
        x: &[V3],
        out: &mut [V3],
        energy: &mut E,
    ) {
        #[cfg(target_arch = "x86_64")]
        if self.advance != Advance::Portable {
            // SAFETY: `Advance::detect` picks AVX2 or AVX-512 only where the
            // CPU has them, and with them AVX.
            return unsafe { self.part_forces_avx(part, x, out, energy) };
        }
        self.part_forces_inline(part, x, out, energy)
    }

    /// [`Model::part_forces_with`] with the SSE2 kernel's instructions in
    /// their AVX (three-operand) encoding: the same operations, so the same
    /// bits, with the register copies of the two-operand forms gone.
    #[cfg(target_arch = "x86_64")]
    #[target_feature(enable = "avx")]
    unsafe fn part_forces_avx<E: EnergySink>(
        &self,
        part: &Part,
        x: &[V3],
        out: &mut [V3],
        energy: &mut E,
    ) {
        self.part_forces_inline(part, x, out, energy)
    }

    #[inline(always)]
    fn part_forces_inline<E: EnergySink>(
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
        assert!(x.len() == self.sys.nodes.len() && out.len() == part.nodes.len());
        for a in part.nodes.start..part.inner_end {
            // SAFETY: the springs of nodes before `inner_end` end in the
            // part (see `partition`), and every node is in x.
            out[a - lo] =
                unsafe { self.add_own_springs_in::<E, true>(a, x, out[a - lo], out, lo, energy) };
        }
        for a in part.inner_end..part.nodes.end {
            out[a - lo] = self.add_own_springs_with(a, x, out[a - lo], out, lo, energy);
        }
    }

    /// Accelerations of every node: springs / m + g - b v; zero at pinned
    /// nodes.
    fn accel_into(&self, x: &[V3], v: &[V3], acc: &mut [V3]) {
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

    /// The node half of a symplectic Euler step (eqs. 8-9) on the nodes
    /// from `start` (a block boundary; `x_in`, `x_out`, `vs`, `f` are their
    /// slices): velocity, then position with the new velocity (from `x_in`
    /// into `x_out`), pinning, the ground. Writes per block of
    /// [`SUM_BLOCK`] nodes the sum of m v.v, the energy the ground removed
    /// and the lowest z. Every thread count steps through here, so all give
    /// the same bits.
    #[allow(clippy::too_many_arguments)]
    fn update_nodes(
        &self,
        start: usize,
        x_in: &[V3],
        x_out: &mut [V3],
        vs: &mut [V3],
        f: &[V3],
        dt: f64,
        ground: Option<&Ground>,
        slow: f64,
        sums: BlockSumsMut,
    ) {
        debug_assert_eq!(start % SUM_BLOCK, 0);
        debug_assert_eq!(x_in.len(), x_out.len());
        let (masses, b) = (&self.sys.masses, self.sys.damping);
        let blocks = x_out.chunks_mut(SUM_BLOCK).zip(vs.chunks_mut(SUM_BLOCK));
        for (j, (xb, vb)) in blocks.enumerate() {
            let i0 = start + j * SUM_BLOCK;
            // The velocities before the step, for the work of the step's
            // damping and contact forces.
            let mut v_old = [[0.0; 3]; SUM_BLOCK];
            v_old[..vb.len()].copy_from_slice(vb);
            let e = 3 * (i0 - start)..3 * (i0 - start + xb.len());
            let c = 3 * i0..3 * (i0 + xb.len());
            let flat = FlatBlock {
                x_in: &x_in.as_flattened()[e.clone()],
                x_out: xb.as_flattened_mut(),
                v: vb.as_flattened_mut(),
                f: &f.as_flattened()[e],
                gravity: &self.gravity_block[..c.len()],
                inv_mass: &self.inv_mass3[c.clone()],
                free: &self.free3[c],
            };
            self.advance.run(flat, dt, b);
            let (mut power, mut removed, mut lowest) = (0.0, 0.0, 0.0f64);
            let m = &masses[i0..i0 + xb.len()];
            // Pinned nodes need no zeroing: their velocity is zero from the
            // start, the update adds no acceleration and the ground none
            // (tested).
            match ground {
                // Only blocks with a node below the plane (or NaN) need the
                // per-node contact.
                Some(g) if xb.iter().any(|x| x[2] < 0.0 || x[2].is_nan()) => {
                    for (((x, v), vo), &m) in xb.iter_mut().zip(vb.iter_mut()).zip(&v_old).zip(m) {
                        if let Some(r) = ground_node(x, v, *vo, m, dt, g, slow) {
                            removed += r;
                        }
                    }
                }
                Some(_) => {}
                None => lowest = xb.iter().fold(lowest, |low, x| low.min(x[2])),
            }
            // The damping force -b m v_old against the step's mean
            // velocity: m v_old . (v_old + v) (times b dt / 2 when summed).
            for ((v, vo), m) in vb.iter().zip(&v_old).zip(m) {
                power += m * dot3(*vo, add3(*vo, *v));
            }
            (sums.power[j], sums.removed[j], sums.lowest[j]) = (power, removed, lowest);
        }
    }
}

/// Acceleration of a free node from its spring force f: f / m + g - b v.
#[inline(always)]
fn accel(f: V3, v: V3, inv_m: f64, g: V3, b: f64) -> V3 {
    [
        f[0] * inv_m + g[0] - b * v[0],
        f[1] * inv_m + g[1] - b * v[1],
        f[2] * inv_m + g[2] - b * v[2],
    ]
}

/// One block of nodes for the symplectic Euler update, flat over the
/// coordinates (x, y, z of its first node, then of the next, ...), with the
/// per-coordinate 1 / m, gravity and free flag.
struct FlatBlock<'a> {
    x_in: &'a [f64],
    x_out: &'a mut [f64],
    v: &'a mut [f64],
    f: &'a [f64],
    inv_mass: &'a [f64],
    gravity: &'a [f64],
    free: &'a [bool],
}

/// The widest vector instructions the CPU offers for [`FlatBlock`]. Every
/// path runs the same element-wise IEEE operations in the same order (Rust
/// never fuses a multiply and an add), so every path gives the same bits.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Advance {
    Portable,
    #[cfg(target_arch = "x86_64")]
    Avx2,
    #[cfg(target_arch = "x86_64")]
    Avx512,
}

impl Advance {
    fn detect() -> Self {
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx512f") {
                return Advance::Avx512;
            }
            if std::arch::is_x86_feature_detected!("avx2") {
                return Advance::Avx2;
            }
        }
        Advance::Portable
    }

    /// Velocity, then position with the new velocity, per coordinate:
    /// v += dt (f / m + g - b v) (no acceleration where pinned), x += dt v.
    fn run(self, block: FlatBlock, dt: f64, b: f64) {
        match self {
            Advance::Portable => advance_flat(block, dt, b),
            // SAFETY: `detect` picks these only where the CPU has them.
            #[cfg(target_arch = "x86_64")]
            Advance::Avx2 => unsafe { advance_flat_avx2(block, dt, b) },
            #[cfg(target_arch = "x86_64")]
            Advance::Avx512 => unsafe { advance_flat_avx512(block, dt, b) },
        }
    }
}

#[inline(always)]
fn advance_flat(block: FlatBlock, dt: f64, b: f64) {
    let FlatBlock {
        x_in,
        x_out,
        v,
        f,
        inv_mass,
        gravity,
        free,
    } = block;
    let x = x_out.iter_mut().zip(x_in);
    let coords = x.zip(v.iter_mut()).zip(f).zip(inv_mass);
    for (((((x_out, x_in), v), f), inv_m), (g, free)) in coords.zip(gravity.iter().zip(free)) {
        // The operations of `accel`, per coordinate.
        let a = if *free { f * inv_m + g - b * *v } else { 0.0 };
        *v += dt * a;
        *x_out = x_in + dt * *v;
    }
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx2")]
unsafe fn advance_flat_avx2(block: FlatBlock, dt: f64, b: f64) {
    advance_flat(block, dt, b)
}

#[cfg(target_arch = "x86_64")]
#[target_feature(enable = "avx512f")]
unsafe fn advance_flat_avx512(block: FlatBlock, dt: f64, b: f64) {
    advance_flat(block, dt, b)
}

/// Whether the CPU has PREFETCHW (CPUID 8000_0001h, ECX bit 8), to ask for
/// a cache line with the intent to write it.
fn cpu_has_prefetchw() -> bool {
    #[cfg(target_arch = "x86_64")]
    {
        use std::arch::x86_64::__cpuid;
        __cpuid(0x8000_0000).eax >= 0x8000_0001 && __cpuid(0x8000_0001).ecx & (1 << 8) != 0
    }
    #[cfg(not(target_arch = "x86_64"))]
    false
}

/// Asks for the cache lines of the positions `x[i]` of `nodes` (to read,
/// or with `for_write` to write), all at once. Each thread of [`euler_threaded`] reads the positions other threads
/// wrote in the step before next to their ranges, and writes positions they
/// read; fetched one by one as the loops reach them, those lines cost the
/// 2-thread chair about a tenth of its time.
///
/// SAFETY: `x` points to at least `max(nodes) + 1` positions (a prefetch
/// never faults, nor changes memory); with `for_write`, the CPU has
/// PREFETCHW ([`cpu_has_prefetchw`]).
#[inline(always)]
unsafe fn prefetch_nodes(x: *const V3, nodes: &[u32], for_write: bool) {
    #[cfg(target_arch = "x86_64")]
    for &i in nodes {
        let p = x.add(i as usize) as *const f64;
        // A position may straddle two lines: ask for its first and last
        // coordinates.
        if for_write {
            std::arch::asm!(
                "prefetchw [{0}]",
                "prefetchw [{0} + 16]",
                in(reg) p,
                options(nostack, readonly, preserves_flags)
            );
        } else {
            use std::arch::x86_64::{_mm_prefetch, _MM_HINT_T0};
            _mm_prefetch(p as *const i8, _MM_HINT_T0);
            _mm_prefetch(p.add(2) as *const i8, _MM_HINT_T0);
        }
    }
    #[cfg(not(target_arch = "x86_64"))]
    let _ = (x, nodes, for_write);
}

/// Force on a of the spring a-b with stiffness k and rest length l0 (eq. 3):
/// k (l - L) d / l.
#[inline(always)]
fn force(xa: V3, xb: V3, k: f64, l0: f64) -> V3 {
    let d = sub(xb, xa);
    let l = dot3(d, d).sqrt();
    let c = k * (l - l0) / l;
    [c * d[0], c * d[1], c * d[2]]
}

/// After a midpoint or implicit step from velocities `v_before`: zero the
/// pinned nodes' velocities, then apply the ground (adding the energy it
/// removes to `dissipated`) or track the deepest point without one. The
/// implicit step, like symplectic Euler, moves x by dt times the new v, so
/// the contact books its leapfrog work (see [`ground_node`]).
fn pin_and_ground(
    model: &Model,
    state: &mut State,
    v_before: &[V3],
    settings: &SimSettings,
    slow: f64,
    dissipated: &mut f64,
    summary: &mut RunSummary,
) {
    for (i, p) in model.pinned.iter().enumerate() {
        if *p {
            state.v[i] = [0.0; 3];
        }
    }
    match &settings.ground {
        Some(g) if matches!(settings.scheme, Scheme::Midpoint(_)) => {
            // The midpoint step ends with x and v at the same instant, so
            // the contact's work is the whole energy change it makes:
            // kinetic, gravitational and the touched springs'.
            let touching: Vec<usize> = (0..state.x.len())
                .filter(|&i| state.x[i][2] < 0.0)
                .collect();
            if touching.is_empty() {
                return;
            }
            let mut springs: Vec<usize> = touching
                .iter()
                .flat_map(|&i| model.incident(i).iter().map(|e| (e / 2) as usize))
                .collect();
            springs.sort_unstable();
            springs.dedup();
            let energy = |state: &State| {
                let nodes = touching.iter().map(|&i| {
                    let (x, v, m) = (state.x[i], state.v[i], model.sys.masses[i]);
                    0.5 * m * dot3(v, v) - m * dot3(settings.gravity, x)
                });
                nodes.sum::<f64>()
                    + springs
                        .iter()
                        .map(|&s| model.spring_energy(s, &state.x))
                        .sum::<f64>()
            };
            let before = energy(state);
            for &i in &touching {
                let (x, v) = (&mut state.x[i], &mut state.v[i]);
                let m = model.sys.masses[i];
                ground_node(x, v, v_before[i], m, settings.dt, g, slow);
            }
            *dissipated += before - energy(state);
        }
        Some(g) => {
            for i in 0..state.x.len() {
                let (x, v) = (&mut state.x[i], &mut state.v[i]);
                let m = model.sys.masses[i];
                if let Some(r) = ground_node(x, v, v_before[i], m, settings.dt, g, slow) {
                    *dissipated += r;
                }
            }
        }
        None => {
            let zmin = state.x.iter().map(|p| p[2]).fold(0.0, f64::min);
            summary.max_depth = summary.max_depth.max(-zmin);
        }
    }
}

/// The ground on one node whose step (from velocity `v_old`) ended at `x`
/// with velocity `v`: if `x` is below z = 0, the contact impulse of the
/// module doc, applied to `v` and, times dt, to `x` (the position follows
/// the velocity, as in the step). Returns the energy the impulse removed:
/// minus its work J . (v_old + v') / 2, J = m (v' - v). This pairing makes
/// the books exact for the leapfrog energy 1/2 m v_old.v' + U(x): a node
/// resting on the plane (v_old = v' = 0) loses nothing, and an impact at
/// approach speed w loses 1/2 m (1 - e^2) w^2.
#[inline(always)]
fn ground_node(
    x: &mut V3,
    v: &mut V3,
    v_old: V3,
    m: f64,
    dt: f64,
    ground: &Ground,
    slow: f64,
) -> Option<f64> {
    if x[2] >= 0.0 {
        return None;
    }
    let v_step = *v;
    let approach = (-v_old[2]).max(0.0);
    let e = if approach < slow {
        0.0
    } else {
        ground.restitution
    };
    // The normal velocity change that ends the step at height e w dt
    // (on the plane for a resting contact).
    let z = e * approach * dt;
    let dvn = (z - x[2]) / dt;
    x[2] = z;
    v[2] += dvn;
    let vt = (v[0] * v[0] + v[1] * v[1]).sqrt();
    if vt > 0.0 {
        let scale = (1.0 - ground.friction * dvn / vt).max(0.0);
        for c in 0..2 {
            let dv = (scale - 1.0) * v[c];
            v[c] += dv;
            x[c] += dt * dv;
        }
    }
    let impulse = sub(*v, v_step);
    Some(-0.5 * m * dot3(impulse, add3(v_old, *v)))
}

fn check_settings(sys: &SpringSystem, s: &SimSettings) -> Result<f64> {
    if !(s.dt.is_finite() && s.dt > 0.0) {
        bail!(
            "time step must be a positive number of seconds, found {}",
            s.dt
        );
    }
    if s.frame_every == 0 || s.frames == 0 {
        bail!("frame interval (steps) and frame count must be at least 1");
    }
    if let Scheme::Midpoint(n) = s.scheme {
        if n == 0 {
            bail!("--substeps must be at least 1");
        }
    }
    if let Some(g) = &s.ground {
        if !(0.0..=1.0).contains(&g.restitution) {
            bail!("restitution must be in [0, 1], found {}", g.restitution);
        }
        if !(g.friction.is_finite() && g.friction >= 0.0) {
            bail!("friction must be >= 0, found {}", g.friction);
        }
    }
    if !s.gravity.iter().all(|g| g.is_finite()) {
        bail!("gravity must be finite, found {:?}", s.gravity);
    }
    if sys.masses.len() != sys.nodes.len()
        || sys.masses.iter().any(|m| !(m.is_finite() && *m > 0.0))
    {
        bail!("every node needs a positive mass");
    }
    let w2 = s
        .omega_max_squared
        .unwrap_or_else(|| omega_max_squared(sys));
    let limit = stability_limit_from(w2, sys.damping, s.scheme);
    if s.dt > limit {
        let what = match s.scheme {
            Scheme::Midpoint(n) => format!(
                "the midpoint scheme with {n} substeps (substep h = dt/n below 1/omega_max)"
            ),
            _ => "the euler scheme (omega_max^2 dt^2 + 2 b dt < 4)".to_string(),
        };
        bail!(
            "time step dt = {:e} s is above the stability limit {:.4e} s of {} (omega_max = {:.4e} rad/s, the bound on the lattice's highest frequency); use --dt at most {:.4e}, more --substeps, or --scheme implicit",
            s.dt,
            limit,
            what,
            w2.sqrt(),
            limit
        );
    }
    Ok(limit)
}

/// Simulate `sys` from `state`, calling `on_frame` with every output frame
/// (the first at t = 0). Fails with a clear message on an unstable dt, a
/// non-converged solve or non-finite values.
pub fn run(
    sys: &SpringSystem,
    settings: &SimSettings,
    mut state: State,
    mut on_frame: impl FnMut(Frame) -> Result<()>,
) -> Result<RunSummary> {
    let dt_limit = check_settings(sys, settings)?;
    let n = sys.nodes.len();
    if state.x.len() != n || state.v.len() != n {
        bail!(
            "initial state has {} positions and {} velocities for {n} nodes",
            state.x.len(),
            state.v.len()
        );
    }
    let model = Model::new(sys, settings.gravity);
    for (i, p) in model.pinned.iter().enumerate() {
        if *p {
            state.v[i] = [0.0; 3];
        }
    }
    let spec = FrameSpec::new(&model, settings.with_velocity, settings.dt)?;
    let mut bufs = spec.buffers(sys);
    let dt = settings.dt;
    let slow = 2.0 * dot3(settings.gravity, settings.gravity).sqrt() * dt;
    let mut summary = RunSummary {
        dt_limit,
        ..Default::default()
    };
    let mut dissipated = 0.0;

    on_frame(spec.serial(&model, &mut bufs, 0, &state.x, &state.v, 0.0)?)?;
    if settings.scheme == Scheme::Euler {
        // One part per thread, or one part stepped on this thread (the same
        // phases, frames and sums, so the same bits).
        let threads = rayon::current_num_threads();
        let parts = if threads > 1 && sys.pairs.len() >= THREADED_EULER_SPRINGS {
            model.partition(threads)
        } else {
            model.partition(1)
        };
        let extra = (1..frame_slots(settings.frame_every)).map(|_| spec.buffers(sys));
        let mut sets: Vec<_> = std::iter::once(bufs).chain(extra).collect();
        let frames = Frames {
            spec: &spec,
            bufs: &mut sets,
            on_frame: &mut on_frame,
        };
        euler_threaded(
            &model,
            &parts,
            settings,
            &mut state,
            slow,
            &mut summary,
            frames,
        )?;
        return Ok(summary);
    }
    let mut scratch = Scratch::default();
    let b = sys.damping;
    let springs = sys.pairs.len() as u64;
    let mut v_before = state.v.clone();
    for frame in 1..settings.frames {
        for k in 0..settings.frame_every {
            let step = (frame - 1) * settings.frame_every + k + 1;
            v_before.copy_from_slice(&state.v);
            match settings.scheme {
                Scheme::Euler => unreachable!("symplectic Euler steps in euler_threaded"),
                Scheme::Midpoint(sub_n) => {
                    let before: f64 = kinetic_2(&sys.masses, &state.v);
                    midpoint_step(&model, &mut state, dt, sub_n, &mut scratch);
                    let after = kinetic_2(&sys.masses, &state.v);
                    dissipated += b * 0.5 * (before + after) * dt;
                    summary.spring_updates += springs * (sub_n as u64 + 1);
                }
                Scheme::Implicit => {
                    let its = implicit_step(&model, &mut state, dt, settings, &mut scratch, step)?;
                    summary.cg_iterations += its as u64;
                    dissipated += b * kinetic_2(&sys.masses, &state.v) * dt;
                    summary.spring_updates += springs * (its as u64 + 2);
                }
            }
            pin_and_ground(
                &model,
                &mut state,
                &v_before,
                settings,
                slow,
                &mut dissipated,
                &mut summary,
            );
            summary.steps = step;
        }
        let (x, v) = (&state.x, &state.v);
        on_frame(spec.serial(&model, &mut bufs, summary.steps, x, v, dissipated)?)?;
    }
    Ok(summary)
}

/// The per-step energy sums add blocks of this many nodes (each in node
/// order, then the blocks in order), and the threads' node ranges start at
/// block boundaries, so the sums add the same terms in the same order for
/// any thread count while each thread sums its own blocks.
const SUM_BLOCK: usize = 32;

/// One step's per-block sums (see [`Model::update_nodes`]).
struct BlockSums {
    power: Vec<f64>,
    removed: Vec<f64>,
    lowest: Vec<f64>,
}

/// A run of blocks of [`BlockSums`] to fill.
struct BlockSumsMut<'a> {
    power: &'a mut [f64],
    removed: &'a mut [f64],
    lowest: &'a mut [f64],
}

impl BlockSums {
    fn new(nodes: usize) -> Self {
        let blocks = nodes.div_ceil(SUM_BLOCK);
        BlockSums {
            power: vec![0.0; blocks],
            removed: vec![0.0; blocks],
            lowest: vec![0.0; blocks],
        }
    }
}

/// Adds one Euler step's block sums, in block order, to the damping work
/// and ground losses (or the deepest point without a ground).
#[allow(clippy::too_many_arguments)]
fn add_step_sums(
    power: &[f64],
    removed: &[f64],
    lowest: &[f64],
    damping: f64,
    dt: f64,
    ground: bool,
    dissipated: &mut f64,
    summary: &mut RunSummary,
) {
    *dissipated += 0.5 * damping * power.iter().fold(0.0, |s, p| s + p) * dt;
    if ground {
        *dissipated += removed.iter().fold(0.0, |s, r| s + r);
    } else {
        let zmin = lowest.iter().fold(0.0, |m: f64, z| m.min(*z));
        summary.max_depth = summary.max_depth.max(-zmin);
    }
}

/// From this many springs, with more than one worker, symplectic Euler runs
/// on persistent threads (see [`euler_threaded`]); below, one thread is
/// faster than any hand-off.
const THREADED_EULER_SPRINGS: usize = 2_000;
/// Steps between checks of how long the stepping thread waited, and the
/// waiting share which, in two windows running, makes it finish alone.
const SOLO_CHECK_STEPS: usize = 256;
const SOLO_WAIT_FRACTION: f64 = 0.5;

#[cfg(test)]
thread_local! {
    /// Tests: the step after which the threaded Euler run finishes alone.
    static FORCED_SOLO_STEP: std::cell::Cell<usize> = const { std::cell::Cell::new(usize::MAX) };
}

fn forced_solo_step() -> usize {
    #[cfg(test)]
    return FORCED_SOLO_STEP.with(|s| s.get());
    #[cfg(not(test))]
    usize::MAX
}

/// A barrier for a fixed set of threads that spins briefly, then yields.
/// `wait` returns false once the barrier is broken (the stepping thread
/// finished or failed), so no worker waits forever.
#[repr(align(128))]
struct SpinBarrier {
    arrived: AtomicUsize,
    generation: AtomicUsize,
    broken: AtomicBool,
    threads: usize,
}

impl SpinBarrier {
    fn new(threads: usize) -> Self {
        SpinBarrier {
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            broken: AtomicBool::new(false),
            threads,
        }
    }

    fn wait(&self) -> bool {
        let generation = self.generation.load(AtomicOrdering::Acquire);
        if self.arrived.fetch_add(1, AtomicOrdering::AcqRel) + 1 == self.threads {
            self.arrived.store(0, AtomicOrdering::Relaxed);
            self.generation
                .store(generation + 1, AtomicOrdering::Release);
        } else {
            let mut spins = 0u32;
            while self.generation.load(AtomicOrdering::Acquire) == generation {
                if self.broken.load(AtomicOrdering::Acquire) {
                    return false;
                }
                spins += 1;
                // About 0.1 ms of spinning covers the waits of an unloaded
                // machine; past it, yield so an oversubscribed one (parallel
                // test runs, other jobs) runs whoever holds the barrier.
                if spins < 2_000 {
                    std::hint::spin_loop();
                } else {
                    std::thread::yield_now();
                }
            }
        }
        !self.broken.load(AtomicOrdering::Acquire)
    }

    fn break_all(&self) {
        self.broken.store(true, AtomicOrdering::Release);
    }
}

/// Breaks the barrier when the stepping thread leaves, however it leaves.
struct BreakOnDrop<'a>(&'a SpinBarrier);

impl Drop for BreakOnDrop<'_> {
    fn drop(&mut self) {
        self.0.break_all();
    }
}

/// Counts a stepping thread out when it leaves, however it leaves.
struct CountDownOnDrop<'a>(&'a AtomicUsize);

impl Drop for CountDownOnDrop<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, AtomicOrdering::Release);
    }
}

/// A buffer shared by the stepping threads. Every access follows the phase
/// protocol of [`euler_threaded`]: within a step, each element is written
/// by at most one thread, and nothing written in a step is read by another
/// thread before the barrier that ends it (but for the frames and sums the
/// calling thread reads after it, which the others no longer write).
struct Shared<T> {
    ptr: *mut T,
    len: usize,
}

unsafe impl<T: Send> Sync for Shared<T> {}
unsafe impl<T: Send> Send for Shared<T> {}

impl<T> Shared<T> {
    fn new(v: &mut [T]) -> Self {
        Shared {
            ptr: v.as_mut_ptr(),
            len: v.len(),
        }
    }
    /// SAFETY: no thread writes any element during the borrow.
    unsafe fn all(&self) -> &[T] {
        std::slice::from_raw_parts(self.ptr, self.len)
    }
    /// SAFETY: no thread writes `range` during the borrow.
    unsafe fn range(&self, range: std::ops::Range<usize>) -> &[T] {
        assert!(range.start <= range.end && range.end <= self.len);
        std::slice::from_raw_parts(self.ptr.add(range.start), range.len())
    }
    /// SAFETY: no other thread reads or writes element `i` meanwhile.
    unsafe fn write(&self, i: usize, value: T) {
        assert!(i < self.len);
        self.ptr.add(i).write(value)
    }
    /// SAFETY: no other thread reads or writes `range` during the borrow.
    #[allow(clippy::mut_from_ref)]
    unsafe fn range_mut(&self, range: std::ops::Range<usize>) -> &mut [T] {
        assert!(range.start <= range.end && range.end <= self.len);
        std::slice::from_raw_parts_mut(self.ptr.add(range.start), range.len())
    }
}

/// How [`euler_threaded`] builds and hands on its frames: at least
/// [`frame_slots`] sets of buffers, so that frames are handed on while later
/// ones are built.
struct Frames<'a, 'f> {
    spec: &'a FrameSpec,
    bufs: &'a mut [frame::FrameBuffers],
    on_frame: &'a mut (dyn FnMut(Frame) -> Result<()> + 'f),
}

/// The frame buffer sets [`euler_threaded`] needs with a frame every
/// `every` steps: a frame's set is written from its step on and read until
/// the calling thread hands it on after the barrier two steps later, while
/// the others may already be in the step after that; so a set is reused no
/// sooner than four steps on.
fn frame_slots(every: usize) -> usize {
    4usize.div_ceil(every.max(1))
}

/// One set of [`frame::FrameBuffers`] shared by the stepping threads.
struct SharedFrame {
    displacement: Shared<V3>,
    velocity: Shared<V3>,
    spring_energy: Shared<f64>,
    stress: Shared<f64>,
    kinetic: Shared<f64>,
    gravitational: Shared<f64>,
    finite: Shared<bool>,
}

impl SharedFrame {
    fn new(b: &mut frame::FrameBuffers) -> Self {
        SharedFrame {
            displacement: Shared::new(&mut b.displacement),
            velocity: Shared::new(&mut b.velocity),
            spring_energy: Shared::new(&mut b.spring_energy),
            stress: Shared::new(&mut b.stress),
            kinetic: Shared::new(&mut b.kinetic),
            gravitational: Shared::new(&mut b.gravitational),
            finite: Shared::new(&mut b.finite),
        }
    }

    /// SAFETY: no thread writes these buffers during the borrow.
    unsafe fn view(&self) -> FrameView<'_> {
        FrameView {
            displacement: self.displacement.all(),
            velocity: self.velocity.all(),
            spring_energy: self.spring_energy.all(),
            stress: self.stress.all(),
            kinetic: self.kinetic.all(),
            gravitational: self.gravitational.all(),
            finite: self.finite.all(),
        }
    }

    /// SAFETY: no other thread touches the nodes `r` (whole blocks) in these
    /// buffers during the borrow.
    unsafe fn node_out(&self, r: std::ops::Range<usize>, with_velocity: bool) -> NodeOut<'_> {
        let bl = r.start / SUM_BLOCK..r.end.div_ceil(SUM_BLOCK);
        NodeOut {
            displacement: self.displacement.range_mut(r.clone()),
            velocity: if with_velocity {
                self.velocity.range_mut(r)
            } else {
                &mut []
            },
            kinetic: self.kinetic.range_mut(bl.clone()),
            gravitational: self.gravitational.range_mut(bl.clone()),
            finite: self.finite.range_mut(bl),
        }
    }
}

/// One step's [`BlockSums`] shared by the stepping threads.
struct SharedSums {
    power: Shared<f64>,
    removed: Shared<f64>,
    lowest: Shared<f64>,
}

impl SharedSums {
    fn new(s: &mut BlockSums) -> Self {
        SharedSums {
            power: Shared::new(&mut s.power),
            removed: Shared::new(&mut s.removed),
            lowest: Shared::new(&mut s.lowest),
        }
    }

    /// SAFETY: no other thread touches the blocks `bl` during the borrow.
    unsafe fn blocks_mut(&self, bl: std::ops::Range<usize>) -> BlockSumsMut<'_> {
        BlockSumsMut {
            power: self.power.range_mut(bl.clone()),
            removed: self.removed.range_mut(bl.clone()),
            lowest: self.lowest.range_mut(bl),
        }
    }

    /// SAFETY: no thread writes these sums during the borrow.
    unsafe fn all(&self) -> [&[f64]; 3] {
        [self.power.all(), self.removed.all(), self.lowest.all()]
    }
}

/// Symplectic Euler with the nodes split into `parts`, one persistent thread
/// per part (the calling thread takes part 0 and the output). In a step,
/// each thread (1) sums the forces on its nodes from every spring touching
/// them, in the force order (see [`Model`]), at the positions of the step
/// before, then (2) updates its nodes (velocity, position, pinning, ground),
/// writing the new positions into the other of two position buffers, and
/// sums m v.v and the ground's energy loss over each of its blocks of
/// [`SUM_BLOCK`] nodes into that step's (of two) block sums. One barrier
/// ends a step: a thread writes only its own nodes, and the positions it
/// reads, the step before's, are not written again until every thread has
/// passed the barrier. After it, the calling thread (3) adds the block sums
/// in block order and hands on frames while the others go on with the next
/// step. Frames are built by every thread in parts: in a frame step, each
/// thread's nodes; in the next step's force loop, the energies of each
/// thread's springs (from the same positions, the frame's); at the start
/// of the step after, each thread's voxels; the calling thread hands the
/// frame on after that step's barrier. Every node sees the same operations
/// in the same order for any thread count, and the sums run in the same
/// order, so the bits are the same for any thread count.
fn euler_threaded(
    model: &Model,
    parts: &[Part],
    settings: &SimSettings,
    state: &mut State,
    slow: f64,
    summary: &mut RunSummary,
    frames: Frames,
) -> Result<()> {
    let sys = model.sys;
    let n = sys.nodes.len();
    let dt = settings.dt;
    let every = settings.frame_every;
    let total_steps = (settings.frames - 1) * every;
    if total_steps == 0 {
        return Ok(());
    }
    let Frames {
        spec,
        bufs,
        on_frame,
    } = frames;
    assert!(bufs.len() >= frame_slots(every), "too few frame buffers");
    // Ranges hold whole blocks (the last may end at n); more threads than
    // blocks leave some ranges empty.
    for part in parts {
        let r = &part.nodes;
        assert!(
            r.is_empty() || (r.start % SUM_BLOCK == 0 && (r.end % SUM_BLOCK == 0 || r.end == n))
        );
    }
    let mut acc = vec![[0.0; 3]; n];
    let mut sums = [BlockSums::new(n), BlockSums::new(n)];
    // The positions after step s are in positions[s % 2].
    let mut x_odd = state.x.clone();
    let positions = [Shared::new(&mut state.x), Shared::new(&mut x_odd)];
    let v = Shared::new(&mut state.v);
    let acc_s = Shared::new(&mut acc);
    let [sums_even, sums_odd] = &mut sums;
    let step_sums = [SharedSums::new(sums_even), SharedSums::new(sums_odd)];
    let barrier = SpinBarrier::new(parts.len());
    let b = sys.damping;
    let slots: Vec<SharedFrame> = bufs.iter_mut().map(SharedFrame::new).collect();
    let n_slots = slots.len();
    let slot_of = move |step: usize| (step / every) % n_slots;
    let slot = |step: usize| &slots[slot_of(step)];
    // Whether step - lag is a frame step (after frame 0, made before).
    let frame_at = |step: usize, lag: usize| step > lag && (step - lag).is_multiple_of(every);
    let prefetch_for_write = cpu_has_prefetchw();

    // Step `step` of part p with its share of the frames being built.
    // SAFETY (the callers' duty): every thread has finished step - 1 and
    // none starts step + 1 before this returns.
    let step_part = |p: usize, step: usize| unsafe {
        let part = &parts[p];
        let r = part.nodes.clone();
        let (before, after) = (&positions[(step - 1) % 2], &positions[step % 2]);
        // The positions next to this part the others have just written,
        // and those of this part they read in the step before from the
        // buffer written now.
        prefetch_nodes(before.ptr, &part.halo, false);
        if prefetch_for_write {
            prefetch_nodes(after.ptr, &part.exported, true);
        }
        if frame_at(step, 2) {
            let (buf, voxels) = (slot(step - 2), spec.voxel_range(p, parts.len()));
            let stress = buf.stress.range_mut(voxels.clone());
            spec.stress_part(voxels.start, buf.spring_energy.all(), stress);
        }
        let f = acc_s.range_mut(r.clone());
        if frame_at(step, 1) {
            let mut energy = EnergyInto(&slot(step - 1).spring_energy);
            model.part_forces_with(part, before.all(), f, &mut energy);
        } else {
            model.part_forces(part, before.all(), f);
        }
        if r.is_empty() {
            return;
        }
        let bl = r.start / SUM_BLOCK..r.end.div_ceil(SUM_BLOCK);
        let (x_in, x_out, vs) = (
            before.range(r.clone()),
            after.range_mut(r.clone()),
            v.range_mut(r.clone()),
        );
        let ground = settings.ground.as_ref();
        let sums = step_sums[step % 2].blocks_mut(bl);
        model.update_nodes(r.start, x_in, x_out, vs, f, dt, ground, slow, sums);
        if frame_at(step, 0) {
            let out = slot(step).node_out(r.clone(), spec.with_velocity);
            spec.nodes_part(model, r.start, x_out, vs, out);
        }
    };

    // The step each thread last finished (read once it has left).
    let done: Vec<AtomicUsize> = parts.iter().map(|_| AtomicUsize::new(0)).collect();
    let running = AtomicUsize::new(parts.len() - 1);
    let mut frame_dissipated = vec![0.0; slots.len()];
    std::thread::scope(|scope| -> Result<()> {
        for p in 1..parts.len() {
            let (step_part, running, barrier, done) = (&step_part, &running, &barrier, &done);
            scope.spawn(move || {
                let _done = CountDownOnDrop(running);
                for step in 1..=total_steps {
                    // The barrier ends every step.
                    step_part(p, step);
                    done[p].store(step, AtomicOrdering::Release);
                    if !barrier.wait() {
                        break;
                    }
                }
            });
        }
        let _release = BreakOnDrop(&barrier);
        // Going solo: the others may be in their next step, so wait until
        // they have left before doing it here.
        let stop_others = || {
            barrier.break_all();
            while running.load(AtomicOrdering::Acquire) > 0 {
                std::thread::yield_now();
            }
        };
        let springs = sys.pairs.len() as u64;
        let mut dissipated = 0.0;
        let (mut solo, mut was_waiting) = (false, false);
        let (mut waited, mut window_start) = (std::time::Duration::ZERO, std::time::Instant::now());
        for step in 1..=total_steps {
            if solo {
                // Every part on this thread, but those whose thread did
                // this step before it left.
                for p in 0..parts.len() {
                    if p == 0 || done[p].load(AtomicOrdering::Acquire) < step {
                        // No other thread runs.
                        step_part(p, step);
                    }
                }
            } else {
                // The barrier ends every step.
                step_part(0, step);
                let t = std::time::Instant::now();
                let ok = barrier.wait();
                waited += t.elapsed();
                if !ok {
                    bail!("a stepping thread stopped early");
                }
            }
            // Phase 3. SAFETY: until the next barrier the other threads
            // write the other step's sums, and frames in other buffer sets
            // (see frame_slots).
            let [pw, rm, low] = unsafe { step_sums[step % 2].all() };
            let ground = settings.ground.is_some();
            add_step_sums(pw, rm, low, b, dt, ground, &mut dissipated, summary);
            summary.spring_updates += springs;
            summary.steps = step;
            if frame_at(step, 2) {
                let view = unsafe { slot(step - 2).view() };
                let d = frame_dissipated[slot_of(step - 2)];
                on_frame(spec.finish(step - 2, view, d)?)?;
            }
            if frame_at(step, 0) {
                frame_dissipated[slot_of(step)] = dissipated;
            }
            if solo {
                continue;
            }
            if step == forced_solo_step() {
                stop_others();
                solo = true;
            } else if step % SOLO_CHECK_STEPS == 0 {
                // Waiting more than half the time in two windows running
                // means the other threads are not running alongside (an
                // oversubscribed machine; alone, this thread waits 1-13 %
                // of a window, with single windows up to about 55 %):
                // finish on this thread alone, with the same bits, rather
                // than hand over every step.
                let window = window_start.elapsed();
                let busy_waiting = waited.as_secs_f64() > SOLO_WAIT_FRACTION * window.as_secs_f64();
                if busy_waiting && was_waiting {
                    stop_others();
                    solo = true;
                    log::info!(
                        "step {step}: the stepping threads waited {:.0} % of the last {SOLO_CHECK_STEPS} steps; continuing on one thread (same results)",
                        100.0 * waited.as_secs_f64() / window.as_secs_f64()
                    );
                }
                was_waiting = busy_waiting;
                (waited, window_start) = (std::time::Duration::ZERO, std::time::Instant::now());
            }
        }
        Ok(())
    })?;
    if total_steps % 2 == 1 {
        state.x.copy_from_slice(&x_odd);
    }
    // The frames of the last two steps, here: the others have left.
    for s in [total_steps - 1, total_steps] {
        if !frame_at(s, 0) {
            continue;
        }
        let (buf, d) = (&mut bufs[slot_of(s)], frame_dissipated[slot_of(s)]);
        let frame = if s < total_steps {
            // Its spring energies came from the last step's force loop.
            spec.finish_from_energies(s, buf, d)?
        } else {
            spec.serial(model, buf, s, &state.x, &state.v, d)?
        };
        on_frame(frame)?;
    }
    Ok(())
}

/// sum m v.v
fn kinetic_2(m: &[f64], v: &[V3]) -> f64 {
    m.iter().zip(v).map(|(m, v)| m * dot3(*v, *v)).sum()
}

#[derive(Default)]
struct Scratch {
    bufs: Vec<Vec<V3>>,
    jac: Vec<[f64; 6]>,
}

impl Scratch {
    fn take(&mut self, count: usize, n: usize) -> Vec<Vec<V3>> {
        while self.bufs.len() < count {
            self.bufs.push(Vec::new());
        }
        self.bufs
            .iter_mut()
            .take(count)
            .for_each(|b| b.resize(n, [0.0; 3]));
        self.bufs.drain(..count).collect()
    }
    fn give(&mut self, bufs: Vec<Vec<V3>>) {
        self.bufs.splice(0..0, bufs);
    }
}

/// One step of the modified midpoint method (eqs. 10-13) on (x, v):
/// z0 = y, z1 = z0 + h f(z0), z_{q+1} = z_{q-1} + 2 h f(z_q),
/// y(t + dt) = (z_n + z_{n-1} + h f(z_n)) / 2.
fn midpoint_step(model: &Model, st: &mut State, dt: f64, n_sub: usize, scratch: &mut Scratch) {
    let n = st.x.len();
    let h = dt / n_sub as f64;
    let mut b = scratch.take(5, n);
    let [xp, vp, xc, vc, acc] = &mut b[..] else {
        unreachable!()
    };
    // z_{q-1} = (xp, vp), z_q = (xc, vc).
    xp.copy_from_slice(&st.x);
    vp.copy_from_slice(&st.v);
    model.accel_into(xp, vp, acc);
    for i in 0..n {
        for c in 0..3 {
            xc[i][c] = xp[i][c] + h * vp[i][c];
            vc[i][c] = vp[i][c] + h * acc[i][c];
        }
    }
    for _q in 1..n_sub {
        model.accel_into(xc, vc, acc);
        for i in 0..n {
            for c in 0..3 {
                let xn = xp[i][c] + 2.0 * h * vc[i][c];
                let vn = vp[i][c] + 2.0 * h * acc[i][c];
                xp[i][c] = xc[i][c];
                vp[i][c] = vc[i][c];
                xc[i][c] = xn;
                vc[i][c] = vn;
            }
        }
    }
    model.accel_into(xc, vc, acc);
    for i in 0..n {
        for c in 0..3 {
            st.x[i][c] = 0.5 * (xc[i][c] + xp[i][c] + h * vc[i][c]);
            st.v[i][c] = 0.5 * (vc[i][c] + vp[i][c] + h * acc[i][c]);
        }
    }
    scratch.give(b);
}

/// Per-spring Jacobian block J (symmetric, 6 entries xx yy zz xy xz yz) of
/// the force on a with respect to the position of b, with the compressive
/// geometric term clamped at zero.
fn spring_jacobian(model: &Model, s: usize, x: &[V3]) -> [f64; 6] {
    let sys = model.sys;
    let [a, b] = sys.pairs[s];
    let d = sub(x[b as usize], x[a as usize]);
    let l = dot3(d, d).sqrt();
    let k = sys.stiffness[s];
    let u = d.map(|c| c / l);
    let g = (1.0 - sys.rest_length[s] / l).max(0.0);
    // k [u u^T + g (I - u u^T)] = k [(1 - g) u u^T + g I]
    let p = k * (1.0 - g);
    let q = k * g;
    [
        p * u[0] * u[0] + q,
        p * u[1] * u[1] + q,
        p * u[2] * u[2] + q,
        p * u[0] * u[1],
        p * u[0] * u[2],
        p * u[1] * u[2],
    ]
}

#[inline]
fn jmul(j: &[f64; 6], w: V3) -> V3 {
    [
        j[0] * w[0] + j[3] * w[1] + j[4] * w[2],
        j[3] * w[0] + j[1] * w[1] + j[5] * w[2],
        j[4] * w[0] + j[5] * w[1] + j[2] * w[2],
    ]
}

/// out = G(u): per node, sum over springs of +-J (u_a - u_b) (= -K u).
fn apply_g(model: &Model, jac: &[[f64; 6]], u: &[V3], wbuf: &mut Vec<V3>, out: &mut [V3]) {
    let sys = model.sys;
    wbuf.resize(sys.pairs.len(), [0.0; 3]);
    let one = |s: usize| {
        let [a, b] = sys.pairs[s];
        jmul(&jac[s], sub(u[a as usize], u[b as usize]))
    };
    if model.parallel {
        wbuf.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, w) in chunk.iter_mut().enumerate() {
                    *w = one(c * CHUNK + k);
                }
            });
    } else {
        for (s, w) in wbuf.iter_mut().enumerate() {
            *w = one(s);
        }
    }
    model.gather_into(wbuf, out);
}

/// Deterministic dot product over node vectors (fixed chunks, ordered sum).
fn dotv(a: &[V3], b: &[V3], parallel: bool) -> f64 {
    if parallel {
        let parts: Vec<f64> = a
            .par_chunks(CHUNK)
            .zip(b.par_chunks(CHUNK))
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| dot3(*p, *q)).sum::<f64>())
            .collect();
        parts.iter().sum()
    } else {
        a.chunks(CHUNK)
            .zip(b.chunks(CHUNK))
            .map(|(x, y)| x.iter().zip(y).map(|(p, q)| dot3(*p, *q)).sum::<f64>())
            .sum()
    }
}

/// One linearly implicit Euler step; returns the CG iterations taken.
fn implicit_step(
    model: &Model,
    st: &mut State,
    h: f64,
    settings: &SimSettings,
    scratch: &mut Scratch,
    step: usize,
) -> Result<usize> {
    let sys = model.sys;
    let n = st.x.len();
    let bdamp = sys.damping;
    let mut jac = std::mem::take(&mut scratch.jac);
    jac.resize(sys.pairs.len(), [0.0; 6]);
    if model.parallel {
        jac.par_chunks_mut(CHUNK)
            .enumerate()
            .for_each(|(c, chunk)| {
                for (k, j) in chunk.iter_mut().enumerate() {
                    *j = spring_jacobian(model, c * CHUNK + k, &st.x);
                }
            });
    } else {
        for (s, j) in jac.iter_mut().enumerate() {
            *j = spring_jacobian(model, s, &st.x);
        }
    }
    let mut b = scratch.take(7, n);
    let [rhs, dv, r, z, p, ap, wbuf] = &mut b[..] else {
        unreachable!()
    };
    // rhs = h (f + h K v) = h (f - h G(v)), f the total force.
    model.accel_into(&st.x, &st.v, r); // r = a = f / m
    apply_g(model, &jac, &st.v, wbuf, ap);
    let mut diag = vec![[0.0; 3]; n];
    for (s, [a, bb]) in sys.pairs.iter().enumerate() {
        let j = &jac[s];
        for node in [*a as usize, *bb as usize] {
            for c in 0..3 {
                diag[node][c] += h * h * j[c];
            }
        }
    }
    for i in 0..n {
        let m = sys.masses[i];
        for c in 0..3 {
            rhs[i][c] = if model.pinned[i] {
                0.0
            } else {
                h * (m * r[i][c] - h * ap[i][c])
            };
            diag[i][c] += m * (1.0 + h * bdamp);
        }
    }
    // PCG from zero.
    dv.fill([0.0; 3]);
    r.copy_from_slice(rhs);
    let par = model.parallel;
    let rhs_norm = dotv(rhs, rhs, par).sqrt();
    let mut its = 0;
    if rhs_norm > 0.0 {
        for i in 0..n {
            for c in 0..3 {
                z[i][c] = r[i][c] / diag[i][c];
            }
        }
        p.copy_from_slice(z);
        let mut rz = dotv(r, z, par);
        loop {
            if dotv(r, r, par).sqrt() <= settings.cg_tolerance * rhs_norm {
                break;
            }
            if its >= settings.cg_max_iterations {
                bail!(
                    "implicit step {step}: conjugate gradients did not converge in {} iterations (relative residual {:.3e} > {:.1e}); reduce --dt",
                    settings.cg_max_iterations,
                    dotv(r, r, par).sqrt() / rhs_norm,
                    settings.cg_tolerance
                );
            }
            its += 1;
            apply_g(model, &jac, p, wbuf, ap);
            for i in 0..n {
                let m = sys.masses[i] * (1.0 + h * bdamp);
                for c in 0..3 {
                    ap[i][c] = if model.pinned[i] {
                        0.0
                    } else {
                        m * p[i][c] + h * h * ap[i][c]
                    };
                }
            }
            let pap = dotv(p, ap, par);
            if !(pap.is_finite() && pap > 0.0) {
                bail!("implicit step {step}: system matrix not positive definite or non-finite (p.Ap = {pap:e}); reduce --dt");
            }
            let alpha = rz / pap;
            for i in 0..n {
                for c in 0..3 {
                    dv[i][c] += alpha * p[i][c];
                    r[i][c] -= alpha * ap[i][c];
                    z[i][c] = r[i][c] / diag[i][c];
                }
            }
            let rz_new = dotv(r, z, par);
            let beta = rz_new / rz;
            rz = rz_new;
            for i in 0..n {
                for c in 0..3 {
                    p[i][c] = z[i][c] + beta * p[i][c];
                }
            }
        }
    }
    for i in 0..n {
        for c in 0..3 {
            st.v[i][c] += dv[i][c];
            st.x[i][c] += h * st.v[i][c];
        }
    }
    scratch.give(b);
    scratch.jac = jac;
    Ok(its)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::model::SpringKind;
    use crate::springs::lattice::{block_level, build, chair_level, LatticeSettings, Stiffness};

    fn two_masses(m1: f64, m2: f64, k: f64, stretch: f64) -> (SpringSystem, State) {
        let sys = SpringSystem {
            level: 1,
            voxel_size: [1.0; 3],
            nodes: vec![[0.0; 3], [1.0, 0.0, 0.0]],
            node_grid: vec![[0, 0, 0], [1, 0, 0]],
            elements: vec![],
            masses: vec![m1, m2],
            pairs: vec![[0, 1]],
            kind: vec![SpringKind::Structural],
            rest_length: vec![1.0],
            stiffness: vec![k],
            damping: 0.0,
            fixed_nodes: vec![],
            loaded_nodes: vec![],
        };
        let st = State {
            x: vec![[0.0; 3], [1.0 + stretch, 0.0, 0.0]],
            v: vec![[0.0; 3]; 2],
        };
        (sys, st)
    }

    fn collect(sys: &SpringSystem, s: &SimSettings, st: State) -> (Vec<Frame>, RunSummary) {
        let mut frames = Vec::new();
        let sum = run(sys, s, st, |f| {
            frames.push(f);
            Ok(())
        })
        .unwrap();
        (frames, sum)
    }

    fn no_gravity(scheme: Scheme, dt: f64, frames: usize) -> SimSettings {
        SimSettings {
            scheme,
            dt,
            frames,
            gravity: [0.0; 3],
            ..Default::default()
        }
    }

    /// Extension of the spring over time from the frames.
    fn extension(frames: &[Frame]) -> Vec<(f64, f64)> {
        frames
            .iter()
            .map(|f| {
                (
                    f.time,
                    1.0 + f.displacement[1][0] - f.displacement[0][0] - 1.0,
                )
            })
            .collect()
    }

    #[test]
    fn single_spring_frequency_is_sqrt_k_over_mu() {
        let (m1, m2, k): (f64, f64, f64) = (2.0, 3.0, 600.0);
        let omega = (k / (m1 * m2 / (m1 + m2))).sqrt();
        let (sys, st) = two_masses(m1, m2, k, 0.01);
        let dt = 0.002 / omega;
        let periods = 20.0;
        let steps = (periods * 2.0 * std::f64::consts::PI / omega / dt) as usize;
        let (frames, _) = collect(&sys, &no_gravity(Scheme::Euler, dt, steps + 1), st);
        // Upward zero crossings of the extension, linearly interpolated.
        let e = extension(&frames);
        let mut ups = Vec::new();
        for w in e.windows(2) {
            if w[0].1 < 0.0 && w[1].1 >= 0.0 {
                ups.push(w[0].0 + (w[1].0 - w[0].0) * (-w[0].1) / (w[1].1 - w[0].1));
            }
        }
        assert!(ups.len() >= 15);
        let period = (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64;
        let measured = 2.0 * std::f64::consts::PI / period;
        assert!(
            (measured / omega - 1.0).abs() < 1e-3,
            "omega {measured} vs {omega}"
        );
    }

    #[test]
    fn lattice_at_rest_without_gravity_stays_exactly_at_rest() {
        let lvl = chair_level(4, 3, 3, 0.02);
        let ls = LatticeSettings {
            density: 500.0,
            stiffness: Stiffness::Youngs(1e5),
            damping: 0.5,
        };
        let sys = build(&lvl, &ls).unwrap();
        for scheme in [Scheme::Euler, Scheme::Midpoint(4), Scheme::Implicit] {
            let dt = 0.5 * stability_limit(&sys, Scheme::Euler);
            let st = place(&sys, &Placement::default()).unwrap();
            let (frames, _) = collect(
                &sys,
                &SimSettings {
                    frame_every: 10,
                    ..no_gravity(scheme, dt, 20)
                },
                st,
            );
            for f in &frames {
                assert!(f.displacement.iter().all(|d| *d == [0.0; 3]), "{scheme:?}");
                assert_eq!(f.energy.strain, 0.0);
                assert!(f.stress.iter().all(|s| *s == 0.0));
            }
        }
    }

    fn chair(e: f64, damping: f64) -> SpringSystem {
        let ls = LatticeSettings {
            density: 600.0,
            stiffness: Stiffness::Youngs(e),
            damping,
        };
        build(&chair_level(5, 4, 5, 0.02), &ls).unwrap()
    }

    #[test]
    fn free_flight_com_follows_the_parabola_and_energy_stays_bounded() {
        let sys = chair(2e5, 0.0);
        let dt = 0.5 * stability_limit(&sys, Scheme::Euler);
        let pl = Placement {
            tilt: Some(([1.0, 1.0, 0.0], 0.4)),
            height: Some(1.0),
            velocity: [0.3, 0.0, 2.0],
            spin: [0.0, 3.0, 1.0],
        };
        let st = place(&sys, &pl).unwrap();
        let c0 = centre_of_mass(&sys.masses, &st.x);
        let g = [0.0, 0.0, -9.81];
        let s = SimSettings {
            dt,
            frame_every: 20,
            frames: 50,
            gravity: g,
            ..Default::default()
        };
        let (frames, _) = collect(&sys, &s, st);
        let e0 = frames[0].energy;
        let total0 = e0.kinetic + e0.strain + e0.gravitational;
        let mut worst: f64 = 0.0;
        for f in &frames {
            let x: Vec<V3> = f
                .displacement
                .iter()
                .zip(&sys.nodes)
                .map(|(d, r)| [0, 1, 2].map(|a| d[a] + r[a]))
                .collect();
            let c = centre_of_mass(&sys.masses, &x);
            // Symplectic Euler: v_n = v0 + n dt g, x_n = x0 + n dt v0 + n (n+1)/2 dt^2 g.
            let nn = (f.time / dt).round();
            for a in 0..3 {
                let want =
                    c0[a] + nn * dt * pl.velocity[a] + 0.5 * nn * (nn + 1.0) * dt * dt * g[a];
                assert!((c[a] - want).abs() < 1e-11, "axis {a}: {} vs {want}", c[a]);
            }
            let e = f.energy;
            worst = worst.max(((e.kinetic + e.strain + e.gravitational) - total0).abs());
        }
        // Bounded energy error: below 1% of the kinetic energy at start.
        assert!(
            worst < 1e-2 * e0.kinetic,
            "energy drift {worst} vs {}",
            e0.kinetic
        );
    }

    #[test]
    fn modified_midpoint_is_second_order_in_the_substep() {
        let (m1, m2, k): (f64, f64, f64) = (1.0, 1.0, 50.0);
        let omega = (k / 0.5f64).sqrt();
        let a0 = 0.05;
        let t_end = 1.0;
        let mut errs = Vec::new();
        for n_sub in [4usize, 8, 16, 32] {
            let (sys, st) = two_masses(m1, m2, k, a0);
            let steps = 10;
            let s = SimSettings {
                frame_every: steps,
                ..no_gravity(Scheme::Midpoint(n_sub), t_end / steps as f64, 2)
            };
            let (frames, _) = collect(&sys, &s, st);
            let f = frames.last().unwrap();
            let ext = f.displacement[1][0] - f.displacement[0][0];
            errs.push((ext - a0 * (omega * f.time).cos()).abs());
        }
        for w in errs.windows(2) {
            let ratio = w[0] / w[1];
            assert!(
                (3.8..4.4).contains(&ratio),
                "error ratio {ratio} ({errs:?})"
            );
        }
    }

    #[test]
    fn with_damping_energy_decreases_monotonically() {
        let sys = chair(2e5, 2.0);
        let pl = Placement {
            tilt: Some(([0.0, 1.0, 0.0], 0.3)),
            spin: [2.0, 0.0, 0.0],
            velocity: [0.5, 0.0, 1.0],
            ..Default::default()
        };
        for scheme in [Scheme::Euler, Scheme::Midpoint(2), Scheme::Implicit] {
            let dt = recommended_dt(&sys, scheme).min(recommended_dt(&sys, Scheme::Euler));
            let mut st = place(&sys, &pl).unwrap();
            // Add a small deformation so the springs carry energy too.
            for (i, x) in st.x.iter_mut().enumerate() {
                x[0] += 1e-5 * ((i * 7919) % 13) as f64 / 13.0;
            }
            let s = SimSettings {
                scheme,
                dt,
                frame_every: 10,
                frames: 60,
                ..Default::default()
            };
            let (frames, _) = collect(&sys, &s, st);
            let total = |f: &Frame| f.energy.kinetic + f.energy.strain + f.energy.gravitational;
            for w in frames.windows(2) {
                assert!(
                    total(&w[1]) < total(&w[0]),
                    "{scheme:?} at t = {}",
                    w[1].time
                );
            }
            // The dissipated-energy bookkeeping accounts for the loss (explicit
            // schemes; the implicit one also damps numerically).
            if scheme != Scheme::Implicit {
                let last = frames.last().unwrap();
                let lost = total(&frames[0]) - total(last);
                assert!(
                    (last.energy.damping_loss - lost).abs() < 0.05 * lost,
                    "{scheme:?}: {} vs {lost}",
                    last.energy.damping_loss
                );
            }
        }
    }

    #[test]
    fn unstable_dt_is_refused_with_the_limit() {
        let sys = chair(2e5, 0.0);
        let limit = stability_limit(&sys, Scheme::Euler);
        let st = place(&sys, &Placement::default()).unwrap();
        let s = SimSettings {
            dt: 1.01 * limit,
            ..Default::default()
        };
        let err = run(&sys, &s, st.clone(), |_| Ok(()))
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("stability limit") && err.contains(&format!("{limit:.4e}")),
            "{err}"
        );
        // The bound is real: just above the exact limit of one spring diverges.
        let (one, st1) = two_masses(1.0, 1.0, 100.0, 0.1);
        let lim = stability_limit(&one, Scheme::Euler);
        assert!((lim - 2.0 / (200.0f64).sqrt()).abs() < 1e-12);
        let s = SimSettings {
            dt: lim * 0.99,
            frames: 2000,
            gravity: [0.0; 3],
            ..Default::default()
        };
        let (frames, _) = collect(&one, &s, st1);
        assert!(frames.last().unwrap().displacement[1][0].abs() < 1.0);
        let _ = run(
            &sys,
            &SimSettings {
                scheme: Scheme::Midpoint(2),
                dt: 2.01 * limit,
                ..Default::default()
            },
            st,
            |_| Ok(()),
        )
        .unwrap_err();
    }

    #[test]
    fn dropped_chair_bounces_comes_to_rest_and_never_sinks() {
        let sys = chair(2e5, 1.0);
        let pl = Placement {
            tilt: Some(([1.0, 0.3, 0.0], 0.35)),
            height: Some(0.15),
            ..Default::default()
        };
        for scheme in [Scheme::Euler, Scheme::Implicit] {
            let dt = match scheme {
                Scheme::Implicit => 1e-3,
                _ => 0.5 * stability_limit(&sys, Scheme::Euler),
            };
            let frame_every = (0.004 / dt).ceil() as usize;
            let s = SimSettings {
                scheme,
                dt,
                frame_every,
                frames: (4.0 / (dt * frame_every as f64)) as usize,
                ground: Some(Ground {
                    restitution: 0.5,
                    friction: 0.6,
                }),
                ..Default::default()
            };
            let st = place(&sys, &pl).unwrap();
            let mut com_z = Vec::new();
            let mut min_z = f64::INFINITY;
            let mut last = Frame::default();
            let mut first = None;
            run(&sys, &s, st, |f| {
                if first.is_none() {
                    first = Some(f.clone());
                }
                let x: Vec<V3> = f
                    .displacement
                    .iter()
                    .zip(&sys.nodes)
                    .map(|(d, r)| [0, 1, 2].map(|a| d[a] + r[a]))
                    .collect();
                com_z.push(centre_of_mass(&sys.masses, &x)[2]);
                min_z = min_z.min(x.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min));
                assert!(f.stress.iter().all(|s| s.is_finite() && *s >= 0.0));
                last = f;
                Ok(())
            })
            .unwrap();
            let first = first.unwrap();
            // Never below the ground (projection: exactly 0 at step ends).
            assert!(min_z >= 0.0, "{scheme:?}: node at z = {min_z}");
            // Bounces: after the first local minimum of the COM height, it rises.
            let first_min = (1..com_z.len() - 1)
                .find(|&i| com_z[i] < com_z[i - 1] && com_z[i] <= com_z[i + 1])
                .unwrap();
            let rise =
                com_z[first_min..].iter().cloned().fold(f64::MIN, f64::max) - com_z[first_min];
            assert!(
                rise > 1e-3,
                "{scheme:?}: COM rises only {rise} m after impact"
            );
            // Comes to rest on the ground: the kinetic energy left is below
            // 1e-3 of the potential energy released by the fall.
            let released = first.energy.gravitational - last.energy.gravitational;
            let left = last.energy.kinetic;
            assert!(
                left < 1e-3 * released,
                "{scheme:?}: kinetic energy {left} J at the end of {released} J"
            );
            eprintln!("{scheme:?}: {} frames, rise {rise:.4} m, final KE {left:.3e} J of {released:.3e} J", com_z.len());
            assert!(min_z < 1e-6);
        }
    }

    /// K + U + G + dissipated - W per frame, relative to the first.
    fn ledger_drift(frames: &[Frame]) -> f64 {
        let total =
            |e: &Energy| e.kinetic + e.strain + e.gravitational + e.damping_loss - e.external_work;
        let e0 = total(&frames[0].energy);
        frames
            .iter()
            .map(|f| (total(&f.energy) - e0).abs() / e0.abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn dropped_chairs_energy_ledger_closes_with_contact_and_friction() {
        // The falling chair of the pipeline (tilted, spinning, bouncing with
        // restitution 0.5 and friction 0.5, then resting): damping and
        // contact books account for all the energy it loses.
        let sys = chair(2e5, 2.0);
        let pl = Placement {
            tilt: Some(([1.0, 1.0, 0.0], 20f64.to_radians())),
            height: Some(0.3),
            spin: [0.0, 2.0, 0.0],
            ..Default::default()
        };
        for (scheme, bound) in [(Scheme::Euler, 0.01), (Scheme::Midpoint(4), 1e-3)] {
            let dt = recommended_dt(&sys, scheme);
            let frame_every = (0.004 / dt).ceil() as usize;
            let s = SimSettings {
                scheme,
                dt,
                frame_every,
                frames: (3.0 / (dt * frame_every as f64)) as usize,
                ground: Some(Ground {
                    restitution: 0.5,
                    friction: 0.5,
                }),
                ..Default::default()
            };
            let (frames, _) = collect(&sys, &s, place(&sys, &pl).unwrap());
            let drift = ledger_drift(&frames);
            let (first, last) = (&frames[0].energy, &frames.last().unwrap().energy);
            eprintln!(
                "{scheme:?}: ledger drift {drift:.2e}, lost {:.3} J",
                last.damping_loss
            );
            assert!(drift < bound, "{scheme:?}: ledger off by {drift:.3e}");
            // The books are not trivially closed: most of the fall's energy
            // went into them.
            let released = first.gravitational - last.gravitational + first.kinetic;
            assert!(last.damping_loss > 0.9 * released, "{scheme:?}: {last:?}");
        }
    }

    #[test]
    fn a_block_resting_on_the_ground_loses_nothing_more() {
        // Put down gently, it settles; at rest the contact does no work, so
        // the losses stop growing (the old projection booked 1/2 m a^2 dt^2
        // per contact node and step, forever).
        let sys = block([3, 3, 2], 5.0);
        let pl = Placement {
            height: Some(0.0),
            ..Default::default()
        };
        let dt = recommended_dt(&sys, Scheme::Euler);
        let s = SimSettings {
            scheme: Scheme::Euler,
            dt,
            frame_every: (0.01 / dt).ceil() as usize,
            frames: 400,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            ..Default::default()
        };
        let (frames, _) = collect(&sys, &s, place(&sys, &pl).unwrap());
        let n = frames.len();
        let (mid, last) = (&frames[n / 2].energy, &frames[n - 1].energy);
        assert!(
            last.kinetic < 1e-9 * last.strain.max(1e-30) + 1e-12,
            "{last:?}"
        );
        let growth = last.damping_loss - mid.damping_loss;
        let scale = frames[0].energy.gravitational;
        assert!(
            growth.abs() < 1e-6 * scale,
            "losses grew {growth} J at rest: {mid:?} -> {last:?}"
        );
        assert!(ledger_drift(&frames) < 1e-3);
    }

    #[test]
    fn stress_density_integrates_to_the_spring_energy() {
        let sys = block([3, 2, 2], 0.0);
        let mut st = place(&sys, &Placement::default()).unwrap();
        for (i, x) in st.x.iter_mut().enumerate() {
            x[i % 3] += 1e-4 * (i % 5) as f64;
        }
        let (frames, _) = collect(&sys, &no_gravity(Scheme::Euler, 1e-9, 1), st);
        let f = &frames[0];
        let total: f64 = f.stress.iter().sum::<f64>() * 1e-6;
        assert!((total - f.energy.strain).abs() < 1e-12 * f.energy.strain.max(1e-30));
        assert!(f.energy.strain > 0.0);
    }

    /// Run `f` on a rayon pool of `threads` threads.
    fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
        rayon::ThreadPoolBuilder::new()
            .num_threads(threads)
            .build()
            .unwrap()
            .install(f)
    }

    /// A block of n voxels of 1 cm, 1000 kg/m^3, E = 100 kPa.
    fn block(n: [i32; 3], damping: f64) -> SpringSystem {
        build(
            &block_level(n, 0.01),
            &LatticeSettings {
                density: 1e3,
                stiffness: Stiffness::Youngs(1e5),
                damping,
            },
        )
        .unwrap()
    }

    fn big_block() -> SpringSystem {
        block([20, 20, 12], 0.5)
    }

    #[test]
    fn each_part_prefetches_exactly_the_positions_it_shares() {
        let sys = block([8, 6, 5], 0.0);
        let model = Model::new(&sys, [0.0; 3]);
        let parts = model.partition(3);
        let owner = |i: usize| parts.iter().position(|q| q.nodes.contains(&i)).unwrap();
        let mut halos = vec![std::collections::BTreeSet::new(); 3];
        for [a, b] in &sys.pairs {
            let (a, b) = (*a as usize, *b as usize);
            if owner(a) != owner(b) {
                halos[owner(a)].insert(b as u32);
                halos[owner(b)].insert(a as u32);
            }
        }
        for (p, part) in parts.iter().enumerate() {
            assert!(!part.halo.is_empty(), "part {p} shares no springs");
            assert_eq!(part.halo, halos[p].iter().copied().collect::<Vec<_>>());
            let exported: std::collections::BTreeSet<u32> = halos
                .iter()
                .flatten()
                .copied()
                .filter(|&i| owner(i as usize) == p)
                .collect();
            assert_eq!(part.exported, exported.into_iter().collect::<Vec<_>>());
        }
    }

    #[test]
    fn a_parts_unchecked_nodes_are_those_before_its_first_spring_out() {
        let sys = block([8, 6, 5], 0.0);
        let model = Model::new(&sys, [0.0; 3]);
        for count in [1, 2, 3] {
            for part in model.partition(count) {
                let r = part.nodes.clone();
                let leaves = |a: usize| {
                    model
                        .own_springs(a)
                        .iter()
                        .any(|s| s.node as usize >= r.end)
                };
                assert!((r.start..part.inner_end).all(|a| !leaves(a)), "{r:?}");
                assert!(part.inner_end == r.end || leaves(part.inner_end), "{r:?}");
                assert_eq!(
                    part.inner_end == r.end,
                    count == 1 || r.end == sys.nodes.len()
                );
            }
        }
    }

    #[test]
    fn parallel_and_serial_force_paths_agree_bit_for_bit() {
        let sys = big_block();
        assert!(sys.pairs.len() >= PARALLEL_SPRINGS);
        let mut x = sys.nodes.clone();
        for (i, p) in x.iter_mut().enumerate() {
            p[i % 3] += 1e-4 * ((i * 31) % 7) as f64;
        }
        let mut model = Model::new(&sys, [0.0; 3]);
        model.parts.clear();
        let mut serial = vec![[0.0; 3]; x.len()];
        model.spring_forces_into(&x, &mut serial);
        assert!(serial.iter().any(|f| f[0] != 0.0));
        // The portable kernel gives the same bits as the SSE2 one.
        let mut portable = vec![[0.0; 3]; x.len()];
        for a in 0..x.len() {
            portable[a] =
                model.add_own_springs_scalar(a, &x, portable[a], &mut portable, 0, &mut NoEnergy);
        }
        assert_eq!(portable, serial);
        // And both agree with the springs summed independently, to rounding.
        let mut direct = vec![[0.0; 3]; x.len()];
        for (s, [a, b]) in sys.pairs.iter().enumerate() {
            let (a, b) = (*a as usize, *b as usize);
            let f = force(x[a], x[b], sys.stiffness[s], sys.rest_length[s]);
            for c in 0..3 {
                direct[a][c] += f[c];
                direct[b][c] -= f[c];
            }
        }
        let scale = direct.iter().flatten().fold(0.0f64, |m, f| m.max(f.abs()));
        for (d, s) in direct.iter().flatten().zip(serial.iter().flatten()) {
            assert!((d - s).abs() <= 1e-12 * scale, "{d} vs {s}");
        }
        // Node parts of any count, each spring in the parts of its ends.
        for p in [2, 3, 7] {
            model.parts = model.partition(p);
            assert_eq!(model.parts.len(), p);
            assert_eq!(model.parts[0].nodes.start, 0);
            assert_eq!(model.parts[p - 1].nodes.end, x.len());
            for w in model.parts.windows(2) {
                assert_eq!(w[0].nodes.end, w[1].nodes.start);
                assert!(!w[0].nodes.is_empty());
            }
            let mut parts = vec![[f64::NAN; 3]; x.len()];
            model.spring_forces_into(&x, &mut parts);
            assert_eq!(parts, serial, "{p} parts");
        }
        // The per-spring vectors gathered per node (the implicit scheme's
        // matrix product) sum in the same order too.
        let w: Vec<V3> = sys
            .pairs
            .iter()
            .enumerate()
            .map(|(s, [a, b])| {
                force(
                    x[*a as usize],
                    x[*b as usize],
                    sys.stiffness[s],
                    sys.rest_length[s],
                )
            })
            .collect();
        let mut gathered = vec![[0.0; 3]; x.len()];
        model.gather_into(&w, &mut gathered);
        assert_eq!(gathered, serial);
        // The spring energies the force loop hands out (both kernels) have
        // the bits of the frames' separate pass.
        struct Collect(Vec<f64>);
        impl EnergySink for Collect {
            const ON: bool = true;
            fn store(&mut self, spring: usize, energy: f64) {
                self.0[spring] = energy;
            }
        }
        let spec = FrameSpec::new(&model, false, 1e-3).unwrap();
        let mut separate = vec![f64::NAN; sys.pairs.len()];
        spec.springs_part(&model, 0..x.len(), &x, |s, e| separate[s] = e);
        assert!(separate.iter().all(|e| e.is_finite()) && separate.iter().any(|e| *e > 0.0));
        let (mut sink, mut out) = (
            Collect(vec![f64::NAN; sys.pairs.len()]),
            vec![[0.0; 3]; x.len()],
        );
        for a in 0..x.len() {
            out[a] = model.add_own_springs_with(a, &x, out[a], &mut out, 0, &mut sink);
        }
        assert_eq!(out, serial);
        assert_eq!(sink.0, separate, "energies from the force loop");
        let (mut sink, mut out) = (
            Collect(vec![f64::NAN; sys.pairs.len()]),
            vec![[0.0; 3]; x.len()],
        );
        for a in 0..x.len() {
            out[a] = model.add_own_springs_scalar(a, &x, out[a], &mut out, 0, &mut sink);
        }
        assert_eq!(sink.0, separate, "energies from the portable loop");
    }

    #[test]
    fn every_node_update_path_gives_the_bits_of_the_per_node_formula() {
        // 40 nodes (long enough for the vector loops), every fifth pinned,
        // with values that round.
        let n = 40;
        let val = |i: usize, s: f64| ((i * 7919 + 13) % 1000) as f64 / 997.0 * s - 0.3 * s;
        let f: Vec<f64> = (0..3 * n).map(|i| val(i, 40.0)).collect();
        let x0: Vec<f64> = (0..3 * n).map(|i| val(i + 5, 1.0)).collect();
        let v0: Vec<f64> = (0..3 * n)
            .map(|i| {
                if (i / 3) % 5 == 0 {
                    0.0
                } else {
                    val(i + 11, 2.0)
                }
            })
            .collect();
        let inv_m: Vec<f64> = (0..n).map(|i| 1.0 / (0.3 + val(i, 1.0).abs())).collect();
        let g = [0.0, 0.0, -9.81];
        // A large step, so that one rounding of the acceleration shows in v.
        let (dt, b) = (0.75, 2.0);
        let (mut x_ref, mut v_ref) = (x0.clone(), v0.clone());
        for i in 0..n {
            let c = 3 * i..3 * i + 3;
            let a = if i % 5 == 0 {
                [0.0; 3]
            } else {
                let v: V3 = v_ref[c.clone()].try_into().unwrap();
                accel(f[c.clone()].try_into().unwrap(), v, inv_m[i], g, b)
            };
            for k in 0..3 {
                v_ref[3 * i + k] += dt * a[k];
                x_ref[3 * i + k] += dt * v_ref[3 * i + k];
            }
        }
        let inv_mass: Vec<f64> = inv_m.iter().flat_map(|m| [*m; 3]).collect();
        let gravity: Vec<f64> = (0..n).flat_map(|_| g).collect();
        let free: Vec<bool> = (0..3 * n).map(|i| (i / 3) % 5 != 0).collect();
        let mut paths = vec![Advance::Portable];
        #[cfg(target_arch = "x86_64")]
        {
            if std::arch::is_x86_feature_detected!("avx2") {
                paths.push(Advance::Avx2);
            }
            if std::arch::is_x86_feature_detected!("avx512f") {
                paths.push(Advance::Avx512);
            }
        }
        for path in paths {
            let (mut x, mut v) = (vec![f64::NAN; 3 * n], v0.clone());
            let block = FlatBlock {
                x_in: &x0,
                x_out: &mut x,
                v: &mut v,
                f: &f,
                inv_mass: &inv_mass,
                gravity: &gravity,
                free: &free,
            };
            path.run(block, dt, b);
            assert_eq!(x, x_ref, "{path:?}");
            assert_eq!(v, v_ref, "{path:?}");
            assert_eq!(x[15..18], x0[15..18], "a pinned node moved on {path:?}");
        }
    }

    #[test]
    fn pinned_nodes_never_move_on_any_path() {
        // A tilted block dropped onto the ground with one face's nodes
        // pinned in mid-air: the rest swings and hits the ground, the pinned
        // nodes keep their place and zero velocity, bit for bit.
        let mut sys = block([8, 6, 5], 0.5);
        let pinned: Vec<u32> = (0..sys.nodes.len() as u32)
            .filter(|&i| sys.node_grid[i as usize][0] == 0)
            .collect();
        sys.fixed_nodes = pinned.clone();
        let pl = Placement {
            tilt: Some(([0.0, 1.0, 0.0], 0.3)),
            height: Some(2e-4),
            ..Default::default()
        };
        for (scheme, threads) in [
            (Scheme::Euler, 1),
            (Scheme::Euler, 2),
            (Scheme::Midpoint(4), 1),
        ] {
            let limit = stability_limit(&sys, scheme);
            let s = SimSettings {
                scheme,
                dt: 0.5 * limit,
                frame_every: 10,
                frames: 30,
                with_velocity: true,
                ground: Some(Ground {
                    restitution: 0.5,
                    friction: 0.5,
                }),
                ..Default::default()
            };
            let (frames, summary) =
                on_threads(threads, || collect(&sys, &s, place(&sys, &pl).unwrap()));
            assert!(summary.max_depth == 0.0);
            let (start, last) = (
                &frames[0].displacement,
                &frames.last().unwrap().displacement,
            );
            let moved = (0..sys.nodes.len()).filter(|i| last[*i] != start[*i]);
            assert!(
                moved.count() > sys.nodes.len() / 2,
                "{scheme:?}: the block should move"
            );
            let touches = |f: &Frame| {
                (0..sys.nodes.len()).any(|i| sys.nodes[i][2] + f.displacement[i][2] < 1e-12)
            };
            assert!(
                frames.iter().any(touches),
                "{scheme:?}: the block should reach the ground"
            );
            for f in &frames {
                let v = f.velocity.as_ref().unwrap();
                for &i in &pinned {
                    let i = i as usize;
                    assert_eq!(
                        f.displacement[i], start[i],
                        "{scheme:?} node {i} at t = {}",
                        f.time
                    );
                    assert_eq!(v[i], [0.0; 3], "{scheme:?} node {i} at t = {}", f.time);
                }
            }
        }
    }

    #[test]
    fn threaded_euler_matches_one_thread_bit_for_bit() {
        // Between the threaded-Euler and the parallel-force thresholds.
        let sys = block([8, 6, 5], 0.5);
        assert!((THREADED_EULER_SPRINGS..PARALLEL_SPRINGS).contains(&sys.pairs.len()));
        let pl = Placement {
            tilt: Some(([1.0, 1.0, 0.0], 0.3)),
            height: Some(2e-3),
            spin: [0.0, 4.0, 0.0],
            ..Default::default()
        };
        for ground in [
            Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            None,
        ] {
            let s = SimSettings {
                dt: 0.8 * stability_limit(&sys, Scheme::Euler),
                frame_every: 7,
                frames: 12,
                with_velocity: true,
                ground,
                ..Default::default()
            };
            // 64 threads: more parts than blocks of SUM_BLOCK nodes, some
            // of them empty, one at the end of the last, partial block.
            let runs: Vec<(Vec<Frame>, RunSummary)> = [1, 2, 3, 64]
                .iter()
                .map(|&t| on_threads(t, || collect(&sys, &s, place(&sys, &pl).unwrap())))
                .collect();
            let last = runs[0].0.last().unwrap();
            assert!(last.energy.strain > 0.0 && last.energy.damping_loss > 0.0);
            if ground.is_none() {
                assert!(
                    runs[0].1.max_depth > 0.0,
                    "the block should fall through z = 0"
                );
            }
            assert_eq!(runs[0], runs[1], "2 threads, ground {ground:?}");
            assert_eq!(runs[0], runs[2], "3 threads, ground {ground:?}");
            assert_eq!(runs[0], runs[3], "64 threads, ground {ground:?}");
            // Finishing alone part-way (as on an oversubscribed machine)
            // changes nothing either: between frames, at a frame step and
            // in each of the two steps that finish its frame.
            for from in [29, 30, 35, 36, 37] {
                let solo = on_threads(2, || {
                    FORCED_SOLO_STEP.with(|s| s.set(from));
                    let r = collect(&sys, &s, place(&sys, &pl).unwrap());
                    FORCED_SOLO_STEP.with(|s| s.set(usize::MAX));
                    r
                });
                assert_eq!(runs[0], solo, "solo from step {from}, ground {ground:?}");
            }
            // A frame every step: each frame is handed on while the next
            // one is built.
            let s1 = SimSettings {
                frame_every: 1,
                frames: 20,
                ..s
            };
            let one = on_threads(1, || collect(&sys, &s1, place(&sys, &pl).unwrap()));
            let two = on_threads(2, || collect(&sys, &s1, place(&sys, &pl).unwrap()));
            assert_eq!(one, two, "a frame every step, ground {ground:?}");
            for from in [5, 17, 18] {
                let solo = on_threads(2, || {
                    FORCED_SOLO_STEP.with(|s| s.set(from));
                    let r = collect(&sys, &s1, place(&sys, &pl).unwrap());
                    FORCED_SOLO_STEP.with(|s| s.set(usize::MAX));
                    r
                });
                assert_eq!(one.0, solo.0, "a frame every step, solo from {from}");
            }
            // A frame does not depend on which others are taken: the last
            // two of a frame every step (finished after the loop, the one
            // before the last from the energies of the last force pass)
            // against the one frame of runs that end there (built whole).
            for last in [18, 19] {
                let s_end = SimSettings {
                    frame_every: last,
                    frames: 2,
                    ..s
                };
                let end = on_threads(2, || collect(&sys, &s_end, place(&sys, &pl).unwrap()));
                assert_eq!(end.0[1], one.0[last], "frame {last}, ground {ground:?}");
            }
        }
    }

    #[test]
    fn thread_count_does_not_change_a_run() {
        let sys = big_block();
        let s = SimSettings {
            dt: 0.5 * stability_limit(&sys, Scheme::Euler),
            frame_every: 5,
            frames: 3,
            with_velocity: true,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            ..Default::default()
        };
        let pl = Placement {
            tilt: Some(([1.0, 0.0, 0.0], 0.2)),
            height: Some(1e-4),
            spin: [0.0, 3.0, 0.0],
            ..Default::default()
        };
        let runs: Vec<Vec<Frame>> = [1, 2, 3]
            .iter()
            .map(|&t| {
                on_threads(t, || {
                    let parts = Model::new(&sys, s.gravity).parts.len();
                    assert_eq!(parts, if t > 1 { t } else { 0 });
                    collect(&sys, &s, place(&sys, &pl).unwrap()).0
                })
            })
            .collect();
        assert!(runs[0].last().unwrap().energy.strain > 0.0);
        assert_eq!(runs[0], runs[1]);
        assert_eq!(runs[0], runs[2]);
    }

    #[test]
    fn nan_is_a_clear_error() {
        let (mut sys, st) = two_masses(1.0, 1.0, 100.0, 0.1);
        sys.stiffness[0] = f64::NAN; // stiffness bound is NaN, so dt passes the check
        let s = SimSettings {
            dt: 1e-3,
            frames: 3,
            ..Default::default()
        };
        let err = run(&sys, &s, st, |_| Ok(())).unwrap_err().to_string();
        assert!(err.contains("non-finite"), "{err}");
    }
}
