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

use crate::advice::{Failure, Setting};
use anyhow::{bail, Result};
use rayon::prelude::*;

use crate::model::{Energy, Frame, SpringSystem};
use crate::springs::lattice::spring_voxel_weights;
use crate::springs::stability;

mod frame;
use frame::{FrameSpec, FrameView, NodeOut};
mod ground;
mod implicit;
mod kernels;
mod midpoint;
mod parallel;
#[cfg(test)]
mod tests;
mod update;
use ground::*;
use implicit::*;
use kernels::*;
use midpoint::*;
use parallel::*;
use update::*;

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
            bail!(Failure::of("substeps", " must be at least 1"));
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
        bail!(Failure::new(format!(
            "time step dt = {:e} s is above the stability limit {:.4e} s of {} (omega_max = {:.4e} rad/s, the bound on the lattice's highest frequency); use ",
            s.dt,
            limit,
            what,
            w2.sqrt(),
        ))
        .setting(Setting::Field("dt"))
        .text(format!(" at most {limit:.4e}, more "))
        .setting(Setting::Field("substeps"))
        .text(", or ")
        .setting(Setting::Choice("scheme", "implicit")));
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
