//! Modal superposition (the paper's section 5.2, eqs. 20-25).
//!
//! With M-normalized modes `phi_i` (`phi_i^T M phi_j = delta_ij`) and
//! `u = sum_i phi_i q_i`, each mode obeys
//! `q_i'' + 2 xi_i w_i q_i' + w_i^2 q_i = p_i(t) = phi_i^T f(t)` with Rayleigh
//! damping `xi_i = alpha / (2 w_i) + beta w_i / 2`.
//!
//! - A step load from rest has the closed form of eqs. 20-25:
//!   `q = (p / w^2) [1 - e^(-xi w t) (cos wd t + xi / sqrt(1 - xi^2) sin wd t)]`
//!   (and its over-/critically-damped analogues), evaluated at the frame
//!   times only — no time stepping at all.
//! - General loads use the exact solution for a load that is linear between
//!   steps (Nigam & Jennings, Bull. Seism. Soc. Am. 59, 1969; Chopra,
//!   Dynamics of Structures, 5.2), so a smooth load's response barely
//!   depends on dt and the scheme is unconditionally stable.
//! - `static_correction` adds the mode-acceleration term for the truncated
//!   modes: `u += sum_l g_l(t) (K^-1 F_l - sum_i phi_i phi_i^T F_l / w_i^2)`
//!   (exact for the quasi-static part of the response).
//! - Region modes (computed on part of a fine mesh with its boundary fixed)
//!   animate only that region; every node also takes the `base`
//!   displacement (a global trajectory, or zero), as the paper combines local
//!   modal deformation with global direct integration.
//!
//! Energies are those of the modal part: kinetic `sum q'^2 / 2`, strain
//! `sum w^2 q^2 / 2`, the work `sum p_i dq_i` of the projected loads, and the
//! modal damping loss.

use std::time::Instant;

use crate::advice::Failure;
use anyhow::{bail, Result};
use rayon::prelude::*;

use super::direct::Output;
use super::scenario::Scenario;
use super::{Factorizer, FrameSink, FreeSystem, LoadSet, RunStats};
use crate::model::{Energy, Frame, Modes, Trajectory};

/// Modes restricted to the free DOFs of a system, ready for superposition.
#[derive(Debug, Clone)]
pub struct ModalBasis {
    /// Circular frequency per mode, rad/s.
    pub omega: Vec<f64>,
    /// Mode shapes on the free DOFs, mode-major (`k x n`, contiguous).
    pub phi: Vec<f64>,
    /// Number of free DOFs.
    pub n: usize,
}

impl ModalBasis {
    pub fn k(&self) -> usize {
        self.omega.len()
    }

    pub fn mode(&self, i: usize) -> &[f64] {
        &self.phi[i * self.n..(i + 1) * self.n]
    }

    /// Map `modes` onto `sys`: full-length vectors (3 x nodes of the system)
    /// or region vectors (3 x region nodes, with `region_nodes`). Vectors are
    /// re-normalized to `phi^T M phi = 1` with this system's mass.
    pub fn new(modes: &Modes, sys: &FreeSystem) -> Result<Self> {
        let (k, cols) = modes.vectors.dim();
        if k == 0 {
            bail!("modes: the file holds no modes");
        }
        if modes.eigenvalues.len() != k {
            bail!(
                "modes: {} eigenvalues for {k} vectors",
                modes.eigenvalues.len()
            );
        }
        let ndof = 3 * sys.n_nodes;
        // Full DOF of each column.
        let dof_of_col: Vec<usize> = if cols == ndof {
            (0..ndof).collect()
        } else if let Some(region) = modes.region_nodes.as_ref().filter(|r| 3 * r.len() == cols) {
            let mut v = Vec::with_capacity(cols);
            for &node in region {
                if node as usize >= sys.n_nodes {
                    bail!(
                        "modes: region node {node} does not exist in the system ({} nodes)",
                        sys.n_nodes
                    );
                }
                v.extend((0..3).map(|c| 3 * node as usize + c));
            }
            v
        } else {
            bail!(
                "modes: vectors have {cols} columns, expected {ndof} (3 x {} system nodes){}: were the modes computed on this system's level?",
                sys.n_nodes,
                modes.region_nodes.as_ref().map(|r| format!(" or {} (3 x {} region nodes)", 3 * r.len(), r.len())).unwrap_or_default()
            );
        };
        let n = sys.n();
        let mut phi = vec![0.0; k * n];
        let mut omega = Vec::with_capacity(k);
        for i in 0..k {
            let lambda = modes.eigenvalues[i];
            if !(lambda.is_finite() && lambda >= 0.0) {
                bail!("modes: eigenvalue {i} is {lambda} (expected >= 0)");
            }
            let row = &mut phi[i * n..(i + 1) * n];
            for (c, &d) in dof_of_col.iter().enumerate() {
                let f = sys.free_of_dof[d];
                if f != usize::MAX {
                    row[f] = modes.vectors[[i, c]];
                }
            }
            let mnorm: f64 = row.iter().zip(&sys.m).map(|(p, m)| m * p * p).sum();
            if mnorm.is_nan() || mnorm <= 0.0 {
                bail!("modes: mode {i} is zero on the free DOFs of this system");
            }
            if (mnorm - 1.0).abs() > 1e-6 {
                log::warn!(
                    "mode {i}: phi^T M phi = {mnorm:.6} with this system's mass; re-normalized"
                );
            }
            let s = 1.0 / mnorm.sqrt();
            row.iter_mut().for_each(|p| *p *= s);
            omega.push(lambda.sqrt());
        }
        Ok(ModalBasis { omega, phi, n })
    }

    /// `u = sum_i q_i phi_i` on the free DOFs, in parallel over DOF blocks
    /// (each entry's sum runs over the modes in order: deterministic).
    pub fn superpose_into(&self, q: &[f64], u: &mut [f64]) {
        const BLOCK: usize = 8192;
        let n = self.n;
        u.par_chunks_mut(BLOCK).enumerate().for_each(|(b, chunk)| {
            let start = b * BLOCK;
            chunk.iter_mut().for_each(|x| *x = 0.0);
            for (i, &qi) in q.iter().enumerate() {
                let row = &self.phi[i * n + start..i * n + start + chunk.len()];
                for (x, p) in chunk.iter_mut().zip(row) {
                    *x += qi * p;
                }
            }
        });
    }

    /// `phi_i^T M x` per mode.
    pub fn project_mass(&self, sys: &FreeSystem, x: &[f64]) -> Vec<f64> {
        (0..self.k())
            .map(|i| {
                self.mode(i)
                    .iter()
                    .zip(&sys.m)
                    .zip(x)
                    .map(|((p, m), x)| p * m * x)
                    .sum()
            })
            .collect()
    }

    /// `phi_i^T f` per mode.
    pub fn project(&self, f: &[f64]) -> Vec<f64> {
        (0..self.k()).map(|i| super::dot(self.mode(i), f)).collect()
    }
}

/// Free response of `q'' + 2 sigma q' + w^2 q = 0` over time `t`: the state
/// transition `[[a11, a12], [a21, a22]]` (all damping regimes).
#[derive(Debug, Clone, Copy)]
pub struct Transition {
    pub a11: f64,
    pub a12: f64,
    pub a21: f64,
    pub a22: f64,
}

impl Transition {
    pub fn new(w: f64, sigma: f64, t: f64) -> Self {
        let d = sigma * sigma - w * w;
        // e^(-sigma t) C(t) and e^(-sigma t) S(t), with S'' = d S, S(0) = 0,
        // S'(0) = 1 and C = S'.
        let (ec, es) = if d < 0.0 {
            let wd = (-d).sqrt();
            let e = (-sigma * t).exp();
            (e * (wd * t).cos(), e * (wd * t).sin() / wd)
        } else if d > 0.0 {
            let mu = d.sqrt();
            // Exponent-safe cosh/sinh products for heavy overdamping.
            let (ep, em) = (((mu - sigma) * t).exp(), (-(mu + sigma) * t).exp());
            (0.5 * (ep + em), 0.5 * (ep - em) / mu)
        } else {
            let e = (-sigma * t).exp();
            (e, e * t)
        };
        Transition {
            a11: ec + sigma * es,
            a12: es,
            a21: -w * w * es,
            a22: ec - sigma * es,
        }
    }
}

/// Damping ratio xi_i = alpha / (2 w) + beta w / 2 times w: sigma = xi w.
pub fn sigma(w: f64, alpha: f64, beta: f64) -> f64 {
    0.5 * (alpha + beta * w * w)
}

/// Closed-form step response from rest (the paper's eqs. 23-25): (q, q')
/// at time t for the load p applied at t = 0.
pub fn step_response(w: f64, sigma: f64, p: f64, t: f64) -> (f64, f64) {
    if w == 0.0 {
        if sigma != 0.0 {
            return (
                p * (t / (2.0 * sigma) - (1.0 - (-2.0 * sigma * t).exp()) / (4.0 * sigma * sigma)),
                p * (1.0 - (-2.0 * sigma * t).exp()) / (2.0 * sigma),
            );
        }
        return (0.5 * p * t * t, p * t);
    }
    let tr = Transition::new(w, sigma, t);
    (p / (w * w) * (1.0 - tr.a11), -p / (w * w) * tr.a21)
}

/// Exact one-step update of one mode for a load linear from `p0` to `p1`
/// over the step `h` (with the step's transition `tr`).
#[derive(Debug, Clone, Copy)]
pub struct ModeStepper {
    w: f64,
    sigma: f64,
    h: f64,
    tr: Transition,
}

impl ModeStepper {
    pub fn new(w: f64, sigma: f64, h: f64) -> Result<Self> {
        if w == 0.0 && sigma != 0.0 {
            bail!("a rigid-body mode (omega = 0) with mass-proportional damping is not supported: drop the zero modes or fix the body");
        }
        Ok(ModeStepper {
            w,
            sigma,
            h,
            tr: Transition::new(w, sigma, h),
        })
    }

    /// (q, q') after one step.
    pub fn step(&self, q: f64, v: f64, p0: f64, p1: f64) -> (f64, f64) {
        let h = self.h;
        let s = (p1 - p0) / h;
        if self.w == 0.0 {
            return (
                q + v * h + p0 * h * h / 2.0 + s * h * h * h / 6.0,
                v + p0 * h + s * h * h / 2.0,
            );
        }
        let w2 = self.w * self.w;
        // Particular solution for the linear load: (p + s t)/w^2 - 2 sigma s / w^4.
        let shift = 2.0 * self.sigma * s / (w2 * w2);
        let (x0, v0) = (q - (p0 / w2 - shift), v - s / w2);
        let tr = &self.tr;
        (
            tr.a11 * x0 + tr.a12 * v0 + p1 / w2 - shift,
            tr.a21 * x0 + tr.a22 * v0 + s / w2,
        )
    }
}

/// Options of the modal method.
#[derive(Debug, Clone, Copy, Default)]
pub struct ModalSettings {
    pub static_correction: bool,
    /// Use the step recurrence even where the closed form applies.
    pub force_recurrence: bool,
}

/// A displacement field over time added to every frame (per node).
pub type BaseFn<'a> = &'a (dyn Fn(f64) -> Vec<[f64; 3]> + Sync);

/// Linear interpolation in time between a trajectory's frames (held
/// constant outside its time span).
pub fn interpolate_frames(traj: &Trajectory, t: f64) -> Vec<[f64; 3]> {
    let f = &traj.frames;
    if f.is_empty() {
        return vec![[0.0; 3]; traj.header.n_nodes];
    }
    let i = f.partition_point(|fr| fr.time <= t);
    if i == 0 {
        return f[0].displacement.clone();
    }
    if i == f.len() {
        return f[i - 1].displacement.clone();
    }
    let (a, b) = (&f[i - 1], &f[i]);
    let s = if b.time > a.time {
        (t - a.time) / (b.time - a.time)
    } else {
        0.0
    };
    a.displacement
        .iter()
        .zip(&b.displacement)
        .map(|(x, y)| {
            [
                x[0] + s * (y[0] - x[0]),
                x[1] + s * (y[1] - x[1]),
                x[2] + s * (y[2] - x[2]),
            ]
        })
        .collect()
}

/// Run the scenario by modal superposition; frames go to `sink`.
#[allow(clippy::too_many_arguments)]
pub fn simulate(
    sys: &FreeSystem,
    basis: &ModalBasis,
    loads: &LoadSet,
    sc: &Scenario,
    settings: ModalSettings,
    factorizer: &dyn Factorizer,
    base: Option<BaseFn<'_>>,
    out: Output<'_>,
    sink: &mut dyn FrameSink,
) -> Result<RunStats> {
    let setup = Instant::now();
    let k = basis.k();
    let sig: Vec<f64> = basis
        .omega
        .iter()
        .map(|&w| sigma(w, sys.alpha, sys.beta))
        .collect();
    // Projected load patterns P[l][i] = phi_i^T F_l.
    let proj: Vec<Vec<f64>> = loads.shapes.iter().map(|s| basis.project(s)).collect();
    let modal_load = |g: &[f64]| -> Vec<f64> {
        let mut p = vec![0.0; k];
        for (gl, pl) in g.iter().zip(&proj) {
            p.iter_mut().zip(pl).for_each(|(p, x)| *p += gl * x);
        }
        p
    };
    // Mode-acceleration correction per load.
    let corrections: Vec<Vec<f64>> = if settings.static_correction && !loads.shapes.is_empty() {
        let fac = factorizer.factor(sys, 1.0, 0.0)?;
        let mut out = Vec::new();
        for (shape, pl) in loads.shapes.iter().zip(&proj) {
            let mut r = super::solve_fresh(fac.as_ref(), shape)?;
            let coeff: Vec<f64> = pl
                .iter()
                .zip(&basis.omega)
                .map(|(p, w)| if *w > 0.0 { p / (w * w) } else { 0.0 })
                .collect();
            let mut modal = vec![0.0; basis.n];
            basis.superpose_into(&coeff, &mut modal);
            r.iter_mut().zip(&modal).for_each(|(r, m)| *r -= m);
            out.push(r);
        }
        out
    } else {
        Vec::new()
    };
    let closed_form = sc.is_step_from_rest() && !settings.force_recurrence;
    let (mut q, mut qd) = if closed_form {
        (vec![0.0; k], vec![0.0; k])
    } else {
        let (u0, v0) = super::initial_state(sys, sc, factorizer)?;
        (basis.project_mass(sys, &u0), basis.project_mass(sys, &v0))
    };
    let steppers: Vec<ModeStepper> = basis
        .omega
        .iter()
        .zip(&sig)
        .map(|(&w, &s)| ModeStepper::new(w, s, sc.dt))
        .collect::<Result<_>>()?;
    let mut stats = RunStats {
        setup_seconds: setup.elapsed().as_secs_f64(),
        ..Default::default()
    };

    let mut u = vec![0.0; basis.n];
    let mut vel = vec![0.0; basis.n];
    let mut frames = 0usize;
    let mut frame_seconds = 0.0;
    let mut emit = |t: f64, q: &[f64], qd: &[f64], g: &[f64], work: f64, loss: f64| -> Result<()> {
        let start = Instant::now();
        basis.superpose_into(q, &mut u);
        for (gl, r) in g.iter().zip(&corrections) {
            if *gl != 0.0 {
                u.iter_mut().zip(r).for_each(|(u, r)| *u += gl * r);
            }
        }
        let mut displacement = sys.expand(&u);
        if let Some(base) = base {
            let b = base(t);
            if b.len() != displacement.len() {
                bail!(Failure::of(
                    "base",
                    format!(
                        ": trajectory has {} nodes, the system {}",
                        b.len(),
                        displacement.len()
                    )
                ));
            }
            for (d, b) in displacement.iter_mut().zip(&b) {
                d[0] += b[0];
                d[1] += b[1];
                d[2] += b[2];
            }
        }
        let velocity = if out.with_velocity {
            basis.superpose_into(qd, &mut vel);
            Some(sys.expand(&vel))
        } else {
            None
        };
        let kinetic = 0.5 * qd.iter().map(|v| v * v).sum::<f64>();
        let strain = 0.5
            * q.iter()
                .zip(&basis.omega)
                .map(|(q, w)| w * w * q * q)
                .sum::<f64>();
        let stress = (out.stress)(&displacement);
        let energy = Energy {
            kinetic,
            strain,
            gravitational: 0.0,
            external_work: work,
            damping_loss: loss,
            numerical_loss: 0.0,
        };
        sink.push(Frame {
            time: t,
            displacement,
            velocity,
            stress,
            energy,
        })?;
        frames += 1;
        frame_seconds += start.elapsed().as_secs_f64();
        Ok(())
    };

    let loop_start = Instant::now();
    let steps = sc.steps();
    if closed_form {
        let g = loads.magnitudes(0.0);
        let p = modal_load(&g);
        for step in (0..=steps).step_by(sc.frame_every) {
            let t = step as f64 * sc.dt;
            for i in 0..k {
                (q[i], qd[i]) = step_response(basis.omega[i], sig[i], p[i], t);
            }
            let work: f64 = p.iter().zip(&q).map(|(p, q)| p * q).sum();
            let ke = 0.5 * qd.iter().map(|v| v * v).sum::<f64>();
            let se = 0.5
                * q.iter()
                    .zip(&basis.omega)
                    .map(|(q, w)| w * w * q * q)
                    .sum::<f64>();
            emit(t, &q, &qd, &g, work, (work - ke - se).max(0.0))?;
        }
    } else {
        let mut g = loads.magnitudes(0.0);
        let mut p = modal_load(&g);
        let (mut work, mut loss) = (0.0, 0.0);
        emit(0.0, &q, &qd, &g, work, loss)?;
        for step in 1..=steps {
            let t = step as f64 * sc.dt;
            let g_new = loads.magnitudes(t);
            let p_new = modal_load(&g_new);
            for i in 0..k {
                let (qn, vn) = steppers[i].step(q[i], qd[i], p[i], p_new[i]);
                work += 0.5 * (p[i] + p_new[i]) * (qn - q[i]);
                let vbar = 0.5 * (qd[i] + vn);
                loss += sc.dt * 2.0 * sig[i] * vbar * vbar;
                q[i] = qn;
                qd[i] = vn;
            }
            g = g_new;
            p = p_new;
            if step % sc.frame_every == 0 {
                emit(t, &q, &qd, &g, work, loss)?;
            }
        }
    }
    stats.step_seconds = loop_start.elapsed().as_secs_f64() - frame_seconds;
    stats.frame_seconds = frame_seconds;
    stats.frames = frames;
    stats.steps = steps;
    Ok(stats)
}

#[cfg(test)]
mod tests {
    use super::super::direct::{self, Scheme};
    use super::super::scenario::{Law, Load};
    use super::super::testing::{all_modes, chain, scenario};
    use super::super::{no_stress, DenseCholesky};
    use super::*;

    fn out() -> Output<'static> {
        Output {
            with_velocity: true,
            stress: &no_stress,
        }
    }

    fn run_modal(
        fs: &FreeSystem,
        basis: &ModalBasis,
        sc: &Scenario,
        settings: ModalSettings,
    ) -> Vec<Frame> {
        let loads = LoadSet::new(fs, sc).unwrap();
        let mut frames = Vec::new();
        simulate(
            fs,
            basis,
            &loads,
            sc,
            settings,
            &DenseCholesky,
            None,
            out(),
            &mut frames,
        )
        .unwrap();
        frames
    }

    fn run_direct(fs: &FreeSystem, sc: &Scenario) -> Vec<Frame> {
        let loads = LoadSet::new(fs, sc).unwrap();
        let mut frames = Vec::new();
        direct::simulate(
            fs,
            &loads,
            sc,
            Scheme::Newmark,
            &DenseCholesky,
            out(),
            &mut frames,
        )
        .unwrap();
        frames
    }

    fn max_field_diff(a: &[Frame], b: &[Frame]) -> (f64, f64) {
        let mut err: f64 = 0.0;
        let mut scale: f64 = 0.0;
        for (fa, fb) in a.iter().zip(b) {
            assert!((fa.time - fb.time).abs() < 1e-12);
            for (x, y) in fa
                .displacement
                .iter()
                .flatten()
                .zip(fb.displacement.iter().flatten())
            {
                err = err.max((x - y).abs());
                scale = scale.max(y.abs());
            }
        }
        (err, scale)
    }

    #[test]
    fn recurrence_reproduces_the_closed_form_step_response() {
        for (w, xi) in [
            (10.0, 0.0),
            (10.0, 0.05),
            (10.0, 1.0),
            (10.0, 3.0),
            (1e4, 0.3),
        ] {
            let s = xi * w;
            let st = ModeStepper::new(w, s, 1e-3).unwrap();
            let (mut q, mut v) = (0.0, 0.0);
            for n in 1..=2000 {
                (q, v) = st.step(q, v, 2.5, 2.5);
                if n % 100 == 0 {
                    let (qe, ve) = step_response(w, s, 2.5, n as f64 * 1e-3);
                    let scale = 2.5 / (w * w);
                    assert!((q - qe).abs() < 1e-9 * scale, "w={w} xi={xi}: {q} vs {qe}");
                    assert!(
                        (v - ve).abs() < 1e-9 * scale * w,
                        "w={w} xi={xi}: {v} vs {ve}"
                    );
                }
            }
            // Closed form: the paper's eq. 23 written out for xi < 1.
            if xi < 1.0 {
                let t = 0.37;
                let wd = w * (1.0f64 - xi * xi).sqrt();
                let q = 2.5 / (w * w)
                    * (1.0
                        - (-xi * w * t).exp()
                            * ((wd * t).cos() + xi / (1.0f64 - xi * xi).sqrt() * (wd * t).sin()));
                assert!((step_response(w, s, 2.5, t).0 - q).abs() < 1e-14);
            }
        }
    }

    #[test]
    fn recurrence_is_exact_for_a_ramp() {
        // q'' + w^2 q = r t from rest: q = (r / w^2)(t - sin(w t)/w).
        let (w, r, h) = (7.0, 3.0, 0.05);
        let st = ModeStepper::new(w, 0.0, h).unwrap();
        let (mut q, mut v) = (0.0, 0.0);
        for n in 0..100 {
            let t = n as f64 * h;
            (q, v) = st.step(q, v, r * t, r * (t + h));
        }
        let t = 100.0 * h;
        let exact = r / (w * w) * (t - (w * t).sin() / w);
        assert!((q - exact).abs() < 1e-12, "{q} vs {exact}");
        let _ = v;
    }

    #[test]
    fn all_modes_match_direct_newmark_within_time_integration_error() {
        let fs = FreeSystem::new(&chain(5, 1.0e3, 0.1, 2.0, 1e-4), None, None).unwrap();
        let basis = ModalBasis::new(&all_modes(&fs), &fs).unwrap();
        assert_eq!(basis.k(), fs.n());
        let duration = 0.3;
        // Closed form (step from rest) vs Newmark at two time steps.
        let modal = run_modal(
            &fs,
            &basis,
            &scenario(1e-3, duration, 10, Some([10.0, 3.0, 0.0])),
            ModalSettings::default(),
        );
        let mut errs = Vec::new();
        for dt in [1e-3f64, 5e-4] {
            let every = (0.01 / dt).round() as usize;
            let d = run_direct(&fs, &scenario(dt, duration, every, Some([10.0, 3.0, 0.0])));
            let (err, scale) = max_field_diff(&d, &modal);
            assert!(err < 0.05 * scale, "dt={dt}: {err} vs {scale}");
            errs.push(err);
        }
        // The difference is Newmark's own second-order error.
        let ratio = errs[0] / errs[1];
        assert!((3.3..4.7).contains(&ratio), "{errs:?}");
        // Energies agree too (same physics in another basis).
        let d = run_direct(&fs, &scenario(5e-4, duration, 20, Some([10.0, 3.0, 0.0])));
        let (a, b) = (d.last().unwrap().energy, modal.last().unwrap().energy);
        assert!((a.strain - b.strain).abs() < 0.05 * b.strain);
        assert!((a.external_work - b.external_work).abs() < 0.05 * b.external_work);
    }

    #[test]
    fn recurrence_path_matches_closed_form_path_and_general_loads_follow_newmark() {
        let fs = FreeSystem::new(&chain(4, 1.0e3, 0.1, 1.0, 0.0), None, None).unwrap();
        let basis = ModalBasis::new(&all_modes(&fs), &fs).unwrap();
        let sc = scenario(1e-3, 0.2, 10, Some([5.0, 0.0, 1.0]));
        let a = run_modal(&fs, &basis, &sc, ModalSettings::default());
        let b = run_modal(
            &fs,
            &basis,
            &sc,
            ModalSettings {
                force_recurrence: true,
                ..Default::default()
            },
        );
        let (err, scale) = max_field_diff(&a, &b);
        assert!(err < 1e-10 * scale, "{err} {scale}");
        // A sinusoidal load: modal is exact for piecewise-linear loads, so it
        // is insensitive to dt, and agrees with a fine-step Newmark.
        let mut sc = scenario(2e-3, 0.2, 5, None);
        sc.loads = vec![Load {
            direction: [1.0, 0.0, 0.0],
            nodes: None,
            law: Law::Sinusoid {
                magnitude: 4.0,
                frequency: 8.0,
                phase: 0.0,
                offset: 0.0,
                start: 0.0,
            },
        }];
        let coarse = run_modal(&fs, &basis, &sc, ModalSettings::default());
        let mut fine_sc = sc.clone();
        fine_sc.dt = 2.5e-4;
        fine_sc.frame_every = 40;
        let fine = run_modal(&fs, &basis, &fine_sc, ModalSettings::default());
        let nm = run_direct(&fs, &fine_sc);
        let (e1, s1) = max_field_diff(&coarse, &fine);
        let (e2, _) = max_field_diff(&nm, &fine);
        assert!(e1 < 0.01 * s1, "{e1} vs {s1}");
        assert!(e2 < 0.01 * s1, "{e2} vs {s1}");
    }

    #[test]
    fn static_correction_recovers_the_static_solution_with_few_modes() {
        let fs = FreeSystem::new(&chain(6, 1.0e3, 0.1, 30.0, 0.0), None, None).unwrap();
        let mut modes = all_modes(&fs);
        // Keep only the 2 lowest modes.
        modes.eigenvalues.truncate(2);
        modes.vectors = modes.vectors.slice(ndarray::s![0..2, ..]).to_owned();
        let basis = ModalBasis::new(&modes, &fs).unwrap();
        let sc = scenario(1e-3, 4.0, 4000, Some([0.0, 0.0, 7.0]));
        let loads = LoadSet::new(&fs, &sc).unwrap();
        let u_static =
            fs.expand(&super::super::static_solve(&fs, &loads, 0.0, &DenseCholesky).unwrap());
        let plain = run_modal(&fs, &basis, &sc, ModalSettings::default());
        let corrected = run_modal(
            &fs,
            &basis,
            &sc,
            ModalSettings {
                static_correction: true,
                ..Default::default()
            },
        );
        let diff = |f: &Frame| {
            f.displacement
                .iter()
                .flatten()
                .zip(u_static.iter().flatten())
                .map(|(a, b)| (a - b).abs())
                .fold(0.0, f64::max)
        };
        let scale = u_static
            .iter()
            .flatten()
            .map(|x| x.abs())
            .fold(0.0, f64::max);
        assert!(
            diff(plain.last().unwrap()) > 1e-3 * scale,
            "truncation should show"
        );
        assert!(diff(corrected.last().unwrap()) < 1e-8 * scale);
    }

    #[test]
    fn region_modes_animate_only_the_region_on_top_of_the_base() {
        let sys = chain(6, 1.0e3, 0.1, 0.0, 0.0);
        let fs = FreeSystem::new(&sys, None, None).unwrap();
        // Region = nodes 3..5 with node 3 fixed: a 2-node sub-chain.
        let mut sub = chain(3, 1.0e3, 0.1, 0.0, 0.0);
        sub.loaded_nodes = vec![2];
        let sub_fs = FreeSystem::new(&sub, None, None).unwrap();
        let mut modes = all_modes(&sub_fs);
        modes.region_nodes = Some(vec![3, 4, 5]);
        let basis = ModalBasis::new(&modes, &fs).unwrap();
        let sc = scenario(1e-3, 0.1, 10, Some([1.0, 0.0, 0.0]));
        let loads = LoadSet::new(&fs, &sc).unwrap();
        let base_field: Vec<[f64; 3]> = (0..6).map(|i| [0.0, 0.0, 1e-3 * i as f64]).collect();
        let base = |_t: f64| base_field.clone();
        let mut frames = Vec::new();
        simulate(
            &fs,
            &basis,
            &loads,
            &sc,
            ModalSettings::default(),
            &DenseCholesky,
            Some(&base),
            out(),
            &mut frames,
        )
        .unwrap();
        let last = frames.last().unwrap();
        for i in 0..4 {
            assert_eq!(
                last.displacement[i], base_field[i],
                "node {i} outside the region moved"
            );
        }
        assert!(last.displacement[5][0] > 0.0);
        assert_eq!(last.displacement[5][2], base_field[5][2]);
    }
}
