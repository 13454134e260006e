//! Direct time integration of `M x'' + C x' + K x = f(t)` on the free DOFs,
//! with one factorization reused for every step.
//!
//! - [`Scheme::Seed`]: the paper's scheme (its eqs. 15-18), i.e. central
//!   differences for inertia and damping with K taken at the new time:
//!   `K* x(t+dt) = f(t+dt) + M (2 x(t) - x(t-dt)) / dt^2 + C x(t-dt) / (2 dt)`
//!   with `K* = K + M/dt^2 + C/(2 dt)`. Unconditionally stable, first order,
//!   numerically damped. (The paper's eq. 17 as printed is not dimensionally
//!   consistent; this is the difference equation it derives from.)
//! - [`Scheme::Newmark`]: average acceleration (beta = 1/4, gamma = 1/2),
//!   second order, unconditionally stable, energy conserving without
//!   damping (Newmark 1959; Hughes, The Finite Element Method, 1987, 9.1).
//! - [`Scheme::Central`]: explicit central difference with the lumped M and
//!   no factorization; the mass-proportional damping is treated implicitly
//!   (it is diagonal), the stiffness-proportional part with the backward
//!   velocity. Stable for `dt <= (2/omega_max)(sqrt(1 + xi^2) - xi)`,
//!   `xi = beta omega_max / 2`, with `omega_max^2` the largest eigenvalue of
//!   `M^-1 K` estimated by power iteration (bounded above by Gershgorin).
//!
//! Energies per frame: kinetic `v^T M v / 2`, strain `u^T K u / 2`, external
//! work `sum (f_n + f_n+1)/2 . (u_n+1 - u_n)`, damping loss
//! `sum dt vbar^T C vbar` with the step's mean velocity — for Newmark these
//! balance exactly (kinetic + strain = work - loss to round-off). The seed
//! scheme books its own step identity: work `sum f_n+1 . delta`, damping
//! `sum dt (v_n + v_n+1)/2 . C v_n+1` and its numerical dissipation
//! `sum (dv^T M dv + delta^T K delta) / 2` (delta = u_n+1 - u_n, dv =
//! v_n+1 - v_n) as `numerical_loss`, so its balance closes too.

use crate::advice::{Failure, Setting};
use std::time::Instant;

use anyhow::{bail, Result};

use super::scenario::Scenario;
use super::{dot, Factorizer, FrameSink, FreeSystem, LoadSet, RunStats, StressFn};
use crate::model::{Energy, Frame};

/// Time-integration scheme of the direct method.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Scheme {
    #[default]
    Newmark,
    Seed,
    Central,
}

impl Scheme {
    pub fn parse(s: &str) -> Result<Self> {
        match s {
            "newmark" => Ok(Scheme::Newmark),
            "seed" => Ok(Scheme::Seed),
            "central" => Ok(Scheme::Central),
            other => {
                bail!(Failure::of(
                    "scheme",
                    format!(" {other}: expected one of newmark, seed, central for an FEM system")
                ))
            }
        }
    }
    pub fn name(self) -> &'static str {
        match self {
            Scheme::Newmark => "newmark",
            Scheme::Seed => "seed",
            Scheme::Central => "central",
        }
    }
}

/// Output options shared by the methods.
#[derive(Clone, Copy)]
pub struct Output<'a> {
    pub with_velocity: bool,
    pub stress: StressFn<'a>,
}

/// Emits frames every `frame_every` steps.
pub(crate) struct Emitter<'a, 'b> {
    pub sys: &'a FreeSystem,
    pub out: Output<'a>,
    pub sink: &'b mut dyn FrameSink,
    pub frames: usize,
    pub seconds: f64,
    pub scratch: Vec<f64>,
}

impl Emitter<'_, '_> {
    pub fn emit(&mut self, t: f64, u: &[f64], v: &[f64], work: f64, loss: f64) -> Result<()> {
        self.emit_with(t, u, v, work, loss, 0.0)
    }

    /// [`Emitter::emit`] with the integrator's own numerical loss.
    pub fn emit_with(
        &mut self,
        t: f64,
        u: &[f64],
        v: &[f64],
        work: f64,
        loss: f64,
        numerical: f64,
    ) -> Result<()> {
        let start = Instant::now();
        let energy = Energy {
            kinetic: self.sys.kinetic(v),
            strain: self.sys.strain(u, &mut self.scratch),
            gravitational: 0.0,
            external_work: work,
            damping_loss: loss,
            numerical_loss: numerical,
        };
        let displacement = self.sys.expand(u);
        let stress = (self.out.stress)(&displacement);
        let velocity = self.out.with_velocity.then(|| self.sys.expand(v));
        self.sink.push(Frame {
            time: t,
            displacement,
            velocity,
            stress,
            energy,
        })?;
        self.frames += 1;
        self.seconds += start.elapsed().as_secs_f64();
        Ok(())
    }
}

/// Integrate the scenario; frames go to `sink`.
pub fn simulate(
    sys: &FreeSystem,
    loads: &LoadSet,
    sc: &Scenario,
    scheme: Scheme,
    factorizer: &dyn Factorizer,
    out: Output<'_>,
    sink: &mut dyn FrameSink,
) -> Result<RunStats> {
    let (u0, v0) = super::initial_state(sys, sc, factorizer)?;
    let mut em = Emitter {
        sys,
        out,
        sink,
        frames: 0,
        seconds: 0.0,
        scratch: vec![0.0; sys.n()],
    };
    let mut stats = match scheme {
        Scheme::Newmark => newmark(sys, loads, sc, factorizer, u0, v0, &mut em)?,
        Scheme::Seed => seed(sys, loads, sc, factorizer, u0, v0, &mut em)?,
        Scheme::Central => central(sys, loads, sc, u0, v0, &mut em)?,
    };
    stats.steps = sc.steps();
    stats.frames = em.frames;
    stats.frame_seconds = em.seconds;
    stats.step_seconds -= em.seconds;
    Ok(stats)
}

/// M^-1 (f - C v - K u) on the free DOFs.
fn acceleration(
    sys: &FreeSystem,
    f: &[f64],
    u: &[f64],
    v: &[f64],
    scratch: &mut [f64],
) -> Vec<f64> {
    let mut r: Vec<f64> = f.to_vec();
    sys.k_mul_into(u, scratch);
    r.iter_mut()
        .zip(scratch.iter())
        .for_each(|(r, ku)| *r -= ku);
    if sys.beta != 0.0 {
        sys.k_mul_into(v, scratch);
        r.iter_mut()
            .zip(scratch.iter())
            .for_each(|(r, kv)| *r -= sys.beta * kv);
    }
    r.iter_mut()
        .zip(v)
        .zip(&sys.m)
        .for_each(|((r, v), m)| *r = (*r - sys.alpha * m * v) / m);
    r
}

/// Work of the step's mean load over the step's displacement.
fn step_work(f0: &[f64], f1: &[f64], u0: &[f64], u1: &[f64]) -> f64 {
    let mut w = 0.0;
    for i in 0..u0.len() {
        w += 0.5 * (f0[i] + f1[i]) * (u1[i] - u0[i]);
    }
    w
}

fn newmark(
    sys: &FreeSystem,
    loads: &LoadSet,
    sc: &Scenario,
    factorizer: &dyn Factorizer,
    mut u: Vec<f64>,
    mut v: Vec<f64>,
    em: &mut Emitter,
) -> Result<RunStats> {
    let setup = Instant::now();
    let n = sys.n();
    let dt = sc.dt;
    let (a0, a1) = (4.0 / (dt * dt), 2.0 / dt);
    // K_eff = K + a0 M + a1 C = (1 + a1 beta) K + (a0 + a1 alpha) M.
    let fac = factorizer.factor(sys, 1.0 + a1 * sys.beta, a0 + a1 * sys.alpha)?;
    let mut scratch = vec![0.0; n];
    let mut f = vec![0.0; n];
    loads.force_into(0.0, &mut f);
    let mut a = acceleration(sys, &f, &u, &v, &mut scratch);
    let mut stats = RunStats {
        setup_seconds: setup.elapsed().as_secs_f64(),
        ..Default::default()
    };
    let loop_start = Instant::now();
    let (mut work, mut loss) = (0.0, 0.0);
    em.emit(0.0, &u, &v, work, loss)?;
    let mut f_new = vec![0.0; n];
    let mut rhs = vec![0.0; n];
    let mut cterm = vec![0.0; n];
    let mut u_new = vec![0.0; n];
    for step in 1..=sc.steps() {
        let t = step as f64 * dt;
        loads.force_into(t, &mut f_new);
        // rhs = f + M (a0 u + (4/dt) v + a) + C (a1 u + v)
        for i in 0..n {
            cterm[i] = a1 * u[i] + v[i];
            rhs[i] = f_new[i]
                + sys.m[i] * (a0 * u[i] + (4.0 / dt) * v[i] + a[i])
                + sys.alpha * sys.m[i] * cterm[i];
        }
        if sys.beta != 0.0 {
            sys.k_mul_into(&cterm, &mut scratch);
            rhs.iter_mut()
                .zip(&scratch)
                .for_each(|(r, k)| *r += sys.beta * k);
        }
        // Start an iterative solve from the last displacement (measured:
        // fewer PCG iterations than the constant-velocity or -acceleration
        // predictors, which overshoot the stiff modes).
        u_new.copy_from_slice(&u);
        fac.solve(&rhs, &mut u_new)?;
        work += step_work(&f, &f_new, &u, &u_new);
        for i in 0..n {
            let a_new = a0 * (u_new[i] - u[i]) - (4.0 / dt) * v[i] - a[i];
            let v_new = v[i] + 0.5 * dt * (a[i] + a_new);
            cterm[i] = 0.5 * (v[i] + v_new); // mean velocity of the step
            v[i] = v_new;
            a[i] = a_new;
            u[i] = u_new[i];
        }
        if sys.alpha != 0.0 || sys.beta != 0.0 {
            loss += dt * sys.damping_power(&cterm, &mut scratch);
        }
        std::mem::swap(&mut f, &mut f_new);
        if step % sc.frame_every == 0 {
            em.emit(t, &u, &v, work, loss)?;
        }
    }
    stats.step_seconds = loop_start.elapsed().as_secs_f64();
    Ok(stats)
}

fn seed(
    sys: &FreeSystem,
    loads: &LoadSet,
    sc: &Scenario,
    factorizer: &dyn Factorizer,
    mut u: Vec<f64>,
    v0: Vec<f64>,
    em: &mut Emitter,
) -> Result<RunStats> {
    let setup = Instant::now();
    let n = sys.n();
    let dt = sc.dt;
    let (c_m, c_c) = (1.0 / (dt * dt), 1.0 / (2.0 * dt));
    // K* = K + M/dt^2 + C/(2 dt) = (1 + beta/(2dt)) K + (1/dt^2 + alpha/(2dt)) M.
    let fac = factorizer.factor(sys, 1.0 + c_c * sys.beta, c_m + c_c * sys.alpha)?;
    let mut scratch = vec![0.0; n];
    let mut f = vec![0.0; n];
    loads.force_into(0.0, &mut f);
    // x(-dt) from a second-order Taylor step backwards.
    let a = acceleration(sys, &f, &u, &v0, &mut scratch);
    let mut u_prev: Vec<f64> = (0..n)
        .map(|i| u[i] - dt * v0[i] + 0.5 * dt * dt * a[i])
        .collect();
    let mut stats = RunStats {
        setup_seconds: setup.elapsed().as_secs_f64(),
        ..Default::default()
    };
    let loop_start = Instant::now();
    let (mut work, mut loss) = (0.0, 0.0);
    em.emit(0.0, &u, &v0, work, loss)?;
    let mut f_new = vec![0.0; n];
    let mut rhs = vec![0.0; n];
    let mut v = vec![0.0; n];
    let mut x = vec![0.0; n];
    // The scheme's own velocity before the first step, (u - u(-dt)) / dt.
    // Its kinetic energy differs from v0's by O(dt^2): the start-up's part
    // of the numerical books (so frame 1 on balances to round-off).
    let mut v_prev: Vec<f64> = (0..n).map(|i| (u[i] - u_prev[i]) / dt).collect();
    let mut delta = vec![0.0; n];
    let mut numerical = sys.kinetic(&v0) - sys.kinetic(&v_prev);
    for step in 1..=sc.steps() {
        let t = step as f64 * dt;
        loads.force_into(t, &mut f_new);
        for i in 0..n {
            rhs[i] = f_new[i]
                + sys.m[i] * (2.0 * u[i] - u_prev[i]) * c_m
                + sys.alpha * sys.m[i] * u_prev[i] * c_c;
        }
        if sys.beta != 0.0 {
            sys.k_mul_into(&u_prev, &mut scratch);
            rhs.iter_mut()
                .zip(&scratch)
                .for_each(|(r, k)| *r += sys.beta * c_c * k);
        }
        // Start an iterative solve from the last displacement (measured:
        // fewer PCG iterations than the linear extrapolation 2 u - u_prev).
        x.copy_from_slice(&u);
        fac.solve(&rhs, &mut x)?;
        std::mem::swap(&mut rhs, &mut x);
        for i in 0..n {
            delta[i] = rhs[i] - u[i];
            v[i] = delta[i] / dt; // the paper's eq. 16
        }
        // The step's exact books: the scheme times (u_new - u) gives
        // dK + dU + dt (v_prev + v)/2 . C v + [dv^T M dv + delta^T K delta] / 2
        // = f_new . delta; the bracket is the scheme's numerical dissipation.
        work += dot(&f_new, &delta);
        if sys.alpha != 0.0 || sys.beta != 0.0 {
            let mean = |i: usize| 0.5 * (v[i] + v_prev[i]);
            let mut c = sys.alpha * (0..n).map(|i| sys.m[i] * mean(i) * v[i]).sum::<f64>();
            if sys.beta != 0.0 {
                sys.k_mul_into(&v, &mut scratch);
                c += sys.beta * (0..n).map(|i| mean(i) * scratch[i]).sum::<f64>();
            }
            loss += dt * c;
        }
        sys.k_mul_into(&delta, &mut scratch);
        let jump: f64 = (0..n).map(|i| sys.m[i] * (v[i] - v_prev[i]).powi(2)).sum();
        numerical += 0.5 * (jump + dot(&delta, &scratch));
        v_prev.copy_from_slice(&v);
        std::mem::swap(&mut u_prev, &mut u);
        std::mem::swap(&mut u, &mut rhs);
        std::mem::swap(&mut f, &mut f_new);
        if step % sc.frame_every == 0 {
            em.emit_with(t, &u, &v, work, loss, numerical)?;
        }
    }
    stats.step_seconds = loop_start.elapsed().as_secs_f64();
    Ok(stats)
}

/// Largest eigenvalue of M^-1 K (rad^2/s^2): the power-iteration Rayleigh
/// quotient of the symmetric M^-1/2 K M^-1/2, never above Gershgorin's bound.
pub fn max_eigenvalue(sys: &FreeSystem) -> Result<f64> {
    let n = sys.n();
    if n == 0 {
        return Ok(0.0);
    }
    let inv_sqrt_m: Vec<f64> = sys.m.iter().map(|m| 1.0 / m.sqrt()).collect();
    // Gershgorin upper bound.
    let mut gersh: f64 = 0.0;
    for (r, row) in sys.k_csr()?.outer_iterator().enumerate() {
        let s: f64 = row
            .iter()
            .map(|(c, v)| v.abs() * inv_sqrt_m[r] * inv_sqrt_m[c])
            .sum();
        gersh = gersh.max(s);
    }
    // Deterministic start vector rich in high frequencies.
    let mut x: Vec<f64> =
        (0..n).map(|i| if (i / 3 + i % 3) % 2 == 0 { 1.0 } else { -1.0 } * (1.0 + 0.1 * ((i * 7919) % 13) as f64)).collect();
    let mut y = vec![0.0; n];
    let mut tmp = vec![0.0; n];
    let mut lambda = 0.0;
    for _ in 0..1000 {
        let norm = dot(&x, &x).sqrt();
        if norm == 0.0 {
            break;
        }
        x.iter_mut().for_each(|v| *v /= norm);
        for i in 0..n {
            tmp[i] = x[i] * inv_sqrt_m[i];
        }
        sys.k_mul_into(&tmp, &mut y);
        for i in 0..n {
            y[i] *= inv_sqrt_m[i];
        }
        let new = dot(&x, &y);
        std::mem::swap(&mut x, &mut y);
        if (new - lambda).abs() <= 1e-9 * new.abs() {
            lambda = new;
            break;
        }
        lambda = new;
    }
    // A Rayleigh quotient is a lower bound: add a 2% margin, but never
    // exceed the rigorous upper bound.
    Ok((1.02 * lambda).min(gersh))
}

/// Central-difference stability limit, s.
pub fn central_stable_dt(sys: &FreeSystem) -> Result<(f64, f64)> {
    let w = max_eigenvalue(sys)?.max(0.0).sqrt();
    if w == 0.0 {
        return Ok((f64::INFINITY, 0.0));
    }
    let xi = sys.beta * w / 2.0;
    Ok(((2.0 / w) * ((1.0 + xi * xi).sqrt() - xi), w))
}

fn central(
    sys: &FreeSystem,
    loads: &LoadSet,
    sc: &Scenario,
    mut u: Vec<f64>,
    v0: Vec<f64>,
    em: &mut Emitter,
) -> Result<RunStats> {
    let setup = Instant::now();
    let (limit, w) = central_stable_dt(sys)?;
    let dt = sc.dt;
    if dt > limit {
        bail!(Failure::of(
            "dt",
            format!(
                " {dt:.4e} s exceeds the central-difference stability limit {limit:.4e} s \
                 (2/omega_max with omega_max = {w:.4e} rad/s{}): use ",
                if sys.beta > 0.0 {
                    ", reduced for beta damping"
                } else {
                    ""
                },
            )
        )
        .setting(Setting::Field("dt"))
        .text(format!(" {:.3e} or smaller, or ", 0.95 * limit))
        .setting(Setting::Choice("scheme", "newmark")));
    }
    let n = sys.n();
    let mut scratch = vec![0.0; n];
    let mut f = vec![0.0; n];
    loads.force_into(0.0, &mut f);
    let a = acceleration(sys, &f, &u, &v0, &mut scratch);
    let mut u_prev: Vec<f64> = (0..n)
        .map(|i| u[i] - dt * v0[i] + 0.5 * dt * dt * a[i])
        .collect();
    let mut stats = RunStats {
        setup_seconds: setup.elapsed().as_secs_f64(),
        stable_dt: Some(limit),
        ..Default::default()
    };
    let loop_start = Instant::now();
    let (mut work, mut loss) = (0.0, 0.0);
    em.emit(0.0, &u, &v0, work, loss)?;
    let mut u_new = vec![0.0; n];
    let mut v = vec![0.0; n];
    let mut f_new = vec![0.0; n];
    let mut kv = vec![0.0; n];
    let (c_m, c_c) = (1.0 / (dt * dt), 1.0 / (2.0 * dt));
    for step in 1..=sc.steps() {
        let t = step as f64 * dt;
        // (M/dt^2 + alpha M/(2dt)) u+ = f - K u - beta K (u - u-)/dt
        //                              + M (2u - u-)/dt^2 + alpha M u-/(2dt)
        sys.k_mul_into(&u, &mut scratch);
        if sys.beta != 0.0 {
            for i in 0..n {
                v[i] = (u[i] - u_prev[i]) / dt;
            }
            sys.k_mul_into(&v, &mut kv);
        }
        for i in 0..n {
            let m = sys.m[i];
            let r = f[i] - scratch[i] - sys.beta * kv[i]
                + m * (2.0 * u[i] - u_prev[i]) * c_m
                + sys.alpha * m * u_prev[i] * c_c;
            u_new[i] = r / (m * (c_m + sys.alpha * c_c));
        }
        loads.force_into(t, &mut f_new);
        work += step_work(&f, &f_new, &u, &u_new);
        for i in 0..n {
            v[i] = (u_new[i] - u[i]) / dt;
        }
        if sys.alpha != 0.0 || sys.beta != 0.0 {
            loss += dt * sys.damping_power(&v, &mut kv);
            kv.iter_mut().for_each(|x| *x = 0.0);
        }
        std::mem::swap(&mut u_prev, &mut u);
        std::mem::swap(&mut u, &mut u_new);
        std::mem::swap(&mut f, &mut f_new);
        if step % sc.frame_every == 0 {
            if !u.iter().all(|x| x.is_finite()) {
                bail!(Failure::new(format!(
                    "central difference diverged at t = {t:.4e} s (dt {dt:.3e} s): use a smaller "
                ))
                .setting(Setting::Field("dt")));
            }
            em.emit(t, &u, &v, work, loss)?;
        }
    }
    stats.step_seconds = loop_start.elapsed().as_secs_f64();
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::super::scenario::Initial;
    use super::super::testing::{chain, scenario};
    use super::super::{no_stress, static_solve, DenseCholesky};
    use super::*;

    fn run(sys: &FreeSystem, sc: &Scenario, scheme: Scheme) -> Result<Vec<Frame>> {
        let loads = LoadSet::new(sys, sc)?;
        let mut frames = Vec::new();
        let out = Output {
            with_velocity: true,
            stress: &no_stress,
        };
        simulate(sys, &loads, sc, scheme, &DenseCholesky, out, &mut frames)?;
        Ok(frames)
    }

    fn total(e: &Energy) -> f64 {
        e.kinetic + e.strain
    }

    #[test]
    fn undamped_newmark_conserves_energy_over_1000_steps() {
        let fs = FreeSystem::new(&chain(8, 1.0e4, 0.1, 0.0, 0.0), None, None).unwrap();
        // Free vibration from a plucked shape...
        let mut sc = scenario(1e-3, 1.0, 1, None);
        sc.initial = Initial {
            static_force: Some([50.0, 20.0, -10.0]),
            ..Default::default()
        };
        let frames = run(&fs, &sc, Scheme::Newmark).unwrap();
        assert_eq!(frames.len(), 1001);
        let e0 = total(&frames[0].energy);
        assert!(e0 > 0.0);
        let worst = frames
            .iter()
            .map(|f| (total(&f.energy) - e0).abs() / e0)
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "energy drift {worst}");
        assert!(
            frames[500].energy.kinetic > 1e-3 * e0,
            "it should actually move"
        );
        // ...and under a step load: kinetic + strain = work of the load.
        let sc = scenario(1e-3, 1.0, 1, Some([30.0, 0.0, 10.0]));
        let frames = run(&fs, &sc, Scheme::Newmark).unwrap();
        let wmax = frames
            .iter()
            .map(|f| f.energy.external_work)
            .fold(0.0, f64::max);
        let worst = frames
            .iter()
            .map(|f| (total(&f.energy) - f.energy.external_work).abs() / wmax)
            .fold(0.0, f64::max);
        assert!(worst < 1e-6, "energy balance error {worst}");
    }

    #[test]
    fn the_seed_schemes_books_close_with_its_numerical_dissipation() {
        // Damped (alpha and beta) under a step load, at a coarse step (the
        // chain's lowest omega dt about 0.3): the scheme loses much energy
        // to its own dissipation, and the books hold it.
        let fs = FreeSystem::new(&chain(6, 1.0e4, 0.1, 3.0, 1e-4), None, None).unwrap();
        let sc = scenario(2e-3, 0.5, 5, Some([30.0, 0.0, 10.0]));
        let frames = run(&fs, &sc, Scheme::Seed).unwrap();
        let wmax = frames
            .iter()
            .map(|f| f.energy.external_work)
            .fold(0.0, f64::max);
        let last = frames.last().unwrap().energy;
        assert!(last.numerical_loss > 0.01 * wmax, "{last:?}");
        assert!(last.damping_loss > 0.0);
        let worst = frames
            .iter()
            .map(|f| {
                let e = f.energy;
                (total(&e) + e.damping_loss + e.numerical_loss - e.external_work).abs() / wmax
            })
            .fold(0.0, f64::max);
        assert!(worst < 1e-12, "books off by {worst} of the work");
        // Without the numerical term they would not close.
        let open = (total(&last) + last.damping_loss - last.external_work).abs() / wmax;
        assert!(open > 10.0 * worst, "{open} vs {worst}");
    }

    #[test]
    fn damped_newmark_energy_balance_includes_damping_loss() {
        let fs = FreeSystem::new(&chain(6, 1.0e4, 0.1, 3.0, 1e-4), None, None).unwrap();
        let sc = scenario(1e-3, 0.5, 10, Some([30.0, 0.0, 10.0]));
        let frames = run(&fs, &sc, Scheme::Newmark).unwrap();
        let last = frames.last().unwrap().energy;
        assert!(last.damping_loss > 0.0);
        let err =
            (total(&last) + last.damping_loss - last.external_work).abs() / last.external_work;
        assert!(err < 1e-9, "{err}");
    }

    fn tip_history(frames: &[Frame]) -> Vec<f64> {
        frames
            .iter()
            .map(|f| f.displacement.last().unwrap()[0])
            .collect()
    }

    fn max_diff(a: &[f64], b: &[f64]) -> f64 {
        a.iter()
            .zip(b)
            .map(|(x, y)| (x - y).abs())
            .fold(0.0, f64::max)
    }

    #[test]
    fn seed_and_newmark_converge_to_the_same_response() {
        let fs = FreeSystem::new(&chain(4, 1.0e3, 0.1, 0.0, 0.0), None, None).unwrap();
        let duration = 0.4;
        let frame_dt = 0.02;
        let reference = {
            let dt = 1e-5;
            tip_history(
                &run(
                    &fs,
                    &scenario(
                        dt,
                        duration,
                        (frame_dt / dt).round() as usize,
                        Some([10.0, 0.0, 0.0]),
                    ),
                    Scheme::Newmark,
                )
                .unwrap(),
            )
        };
        let mut newmark_err = Vec::new();
        let mut seed_err = Vec::new();
        for dt in [2e-3, 1e-3, 5e-4, 2.5e-4] {
            let every = (frame_dt / dt).round() as usize;
            let sc = scenario(dt, duration, every, Some([10.0, 0.0, 0.0]));
            newmark_err.push(max_diff(
                &tip_history(&run(&fs, &sc, Scheme::Newmark).unwrap()),
                &reference,
            ));
            seed_err.push(max_diff(
                &tip_history(&run(&fs, &sc, Scheme::Seed).unwrap()),
                &reference,
            ));
        }
        let amplitude = reference.iter().map(|x| x.abs()).fold(0.0, f64::max);
        for w in newmark_err.windows(2) {
            let ratio = w[0] / w[1];
            assert!(
                (3.5..4.5).contains(&ratio),
                "Newmark ratio {ratio}: {newmark_err:?}"
            );
        }
        for w in seed_err.windows(2) {
            assert!(w[1] < w[0], "seed error must shrink: {seed_err:?}");
        }
        assert!(seed_err[3] < 0.2 * amplitude, "{seed_err:?} vs {amplitude}");
        assert!(newmark_err[3] < 1e-2 * amplitude);
    }

    #[test]
    fn damped_step_response_settles_to_the_static_solution() {
        let fs = FreeSystem::new(&chain(5, 1.0e3, 0.1, 20.0, 1e-4), None, None).unwrap();
        let sc = scenario(1e-3, 3.0, 100, Some([10.0, 5.0, -3.0]));
        let loads = LoadSet::new(&fs, &sc).unwrap();
        let u_static = fs.expand(&static_solve(&fs, &loads, 0.0, &DenseCholesky).unwrap());
        for scheme in [Scheme::Newmark, Scheme::Seed] {
            let frames = run(&fs, &sc, scheme).unwrap();
            let last = &frames.last().unwrap().displacement;
            let scale = u_static
                .iter()
                .flatten()
                .map(|x| x.abs())
                .fold(0.0, f64::max);
            let err = last
                .iter()
                .flatten()
                .zip(u_static.iter().flatten())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max);
            assert!(err < 1e-6 * scale, "{scheme:?}: {err} vs {scale}");
            // Mid-run it overshoots (it is a dynamic response).
            let peak = frames
                .iter()
                .map(|f| f.displacement[4][0])
                .fold(0.0, f64::max);
            assert!(peak > 1.2 * u_static[4][0], "{scheme:?}: no overshoot");
        }
    }

    #[test]
    fn central_refuses_unstable_dt_and_matches_newmark_when_stable() {
        let fs = FreeSystem::new(&chain(6, 1.0e4, 0.1, 0.0, 0.0), None, None).unwrap();
        let (limit, w) = central_stable_dt(&fs).unwrap();
        // The chain's exact largest eigenvalue (dense) for comparison.
        let n = fs.n();
        let mut d = nalgebra::DMatrix::<f64>::zeros(n, n);
        for (v, (i, j)) in fs.k_csr().unwrap().iter() {
            d[(i, j)] = v / (fs.m[i] * fs.m[j]).sqrt();
        }
        let wmax = d.symmetric_eigenvalues().max().sqrt();
        assert!(w >= wmax * (1.0 - 1e-6) && w < wmax * 1.02, "{w} vs {wmax}");
        let e = run(
            &fs,
            &scenario(1.5 * limit, 0.1, 1, Some([1.0, 0.0, 0.0])),
            Scheme::Central,
        )
        .unwrap_err();
        let msg = format!("{e:#}");
        assert!(
            msg.contains("stability limit") && msg.contains("use dt "),
            "{msg}"
        );
        let dt = 0.5 * limit;
        let steps = (0.05 / dt).round() as usize;
        let sc = scenario(dt, steps as f64 * dt, steps, Some([10.0, 0.0, 0.0]));
        let c = tip_history(&run(&fs, &sc, Scheme::Central).unwrap());
        let nm = tip_history(&run(&fs, &sc, Scheme::Newmark).unwrap());
        assert!(
            max_diff(&c, &nm) < 0.02 * nm.iter().map(|x| x.abs()).fold(0.0, f64::max),
            "{c:?} {nm:?}"
        );
    }
}
