//! Time steps chosen for accuracy, and the error a scheme makes at a step.
//!
//! The loads, projected on the modes of a system, say which modes they
//! excite. With mass-normalized modes, the static displacement
//! `u = K^-1 F` has the modal amplitudes `phi_i^T F / omega_i^2`, so mode i
//! carries the share `(phi_i^T F)^2 / omega_i^4 / (u^T M u)` of its squared
//! mass norm, and `(phi_i^T F)^2 / omega_i^2 / (F^T u)` of its strain
//! energy. The accuracy rule resolves the lowest modes that together carry
//! a given share (90 %) of the displacement with `omega dt <= omega_dt`
//! (0.2). The displacement, not the energy: a traction on a surface puts
//! much of its energy into stiff local modes near that surface that move
//! little (measured on the phantom: 20 modes hold 83 % of the energy and
//! 99.7 % of the displacement), and a step small enough for them buys
//! nothing in the displacements a run is compared by.
//!
//! The error estimate runs the scheme itself on the modal equations
//! `q'' + (alpha + beta w^2) q' + w^2 q = phi^T f(t)` (the modes decouple
//! every scheme here exactly) against their exact solution for loads
//! linear between steps ([`ModeStepper`]), from rest: the largest error
//! over the frames relative to the largest response, in the mass norm.
//! It covers the modes it is given, not the time step's effect on the
//! truncated ones, nor initial displacements and velocities.

use anyhow::{bail, Result};
use sprs::TriMat;

use super::direct::{self, Output, Scheme};
use super::modal::{sigma, ModalBasis, ModeStepper};
use super::scenario::{AccuracyRule, Initial, Law, Load, Scenario};
use super::{dot, solve_fresh, DenseCholesky, Factorizer, FreeSystem, LoadSet, Stiffness};
use crate::fem::solver::Ordering;
use crate::model::{Frame, TimeStepReport};

/// The most steps an error target may ask for (each estimate runs the
/// scheme on the modal equations).
pub const MAX_TARGET_STEPS: usize = 10_000_000;

/// What [`plan`] decided, for the run's attributes and its printout.
#[derive(Debug, Clone)]
pub struct TimeStepPlan {
    pub report: TimeStepReport,
    pub scheme: Option<Scheme>,
    /// The accuracy rule's choice (direct runs).
    pub choice: Option<StepChoice>,
    pub rule: Option<AccuracyRule>,
    /// The chosen modes' share of the static strain energy.
    pub energy_covered: f64,
    /// Modes given, and the final steps and frame spacing.
    pub n_modes: usize,
    pub steps: usize,
    pub frame_every: usize,
    /// The step was halved to meet `time_error`.
    pub halved: bool,
}

/// Choose the scenario's step when it asks for accuracy, and estimate the
/// error of `direct_scheme` (None: a modal run, exact in time) over the
/// modes of `basis` (none: the step stays as given, nothing estimated).
pub fn plan(
    sys: &FreeSystem,
    basis: Option<&ModalBasis>,
    loads: &LoadSet,
    sc: &mut Scenario,
    direct_scheme: Option<Scheme>,
    factorizer: &dyn Factorizer,
) -> Result<TimeStepPlan> {
    let mut plan = TimeStepPlan {
        report: TimeStepReport {
            dt: sc.dt,
            rule: "given".into(),
            ..Default::default()
        },
        scheme: direct_scheme,
        choice: None,
        rule: sc.accuracy,
        energy_covered: f64::NAN,
        n_modes: basis.map_or(0, |b| b.k()),
        steps: sc.steps(),
        frame_every: sc.frame_every,
        halved: false,
    };
    let Some(basis) = basis else {
        return Ok(plan);
    };
    let Some(scheme) = direct_scheme else {
        // Modal superposition is exact in time for loads linear between
        // steps: its step only samples the loads, finely enough for the
        // fastest mode superposed.
        if let Some(rule) = sc.accuracy {
            let omega = basis.omega.iter().copied().fold(0.0, f64::max);
            if omega <= 0.0 {
                bail!("no mode with a positive frequency to choose dt = \"accuracy\" from; give dt in seconds");
            }
            sc.set_accuracy_dt(rule.omega_dt / omega)?;
            plan.report = TimeStepReport::accuracy(sc.dt, rule.omega_dt, basis.k(), f64::NAN);
        }
        plan.steps = sc.steps();
        plan.frame_every = sc.frame_every;
        return Ok(plan);
    };
    let mut ml = ModalLoads::new(sys, basis, loads);
    if let Some(rule) = sc.accuracy {
        ml.compute_shares(sys, basis, loads, sc, factorizer)?;
        let choice = ml.choose_dt(rule)?;
        sc.set_accuracy_dt(choice.dt_max)?;
        plan.energy_covered = ml.energy_fraction[..choice.modes].iter().sum();
        plan.choice = Some(choice);
        plan.report = TimeStepReport::accuracy(sc.dt, rule.omega_dt, choice.modes, choice.covered);
    }
    let error = match sc.accuracy.and_then(|r| r.time_error) {
        Some(target) => {
            let before = sc.dt;
            let error = ml.refine_dt(scheme, sc, target, MAX_TARGET_STEPS)?;
            plan.halved = sc.dt < before;
            error
        }
        None => ml.scheme_error(scheme, sc)?,
    };
    plan.report.dt = sc.dt;
    plan.report.error_estimate = Some(error);
    plan.steps = sc.steps();
    plan.frame_every = sc.frame_every;
    Ok(plan)
}

impl TimeStepPlan {
    /// The lines a tool prints (empty when nothing was chosen or estimated).
    pub fn summary(&self) -> String {
        let mut s = String::new();
        if let (Some(c), Some(rule)) = (self.choice, self.rule) {
            s += &format!(
                "time step for accuracy: omega dt <= {} up to mode {} ({:.1} Hz); modes 1-{} carry {:.1} % of the static displacement (mass norm) and {:.1} % of the static strain energy of the loads\n",
                rule.omega_dt,
                c.modes,
                c.omega / (2.0 * std::f64::consts::PI),
                c.modes,
                100.0 * c.covered,
                100.0 * self.energy_covered
            );
        }
        if self.halved {
            s += &format!(
                "time step halved for an estimated error of at most {} %\n",
                100.0 * self.rule.and_then(|r| r.time_error).unwrap_or(f64::NAN)
            );
        }
        if let (Some(e), Some(scheme)) = (self.report.error_estimate, self.scheme) {
            s += &format!(
                "estimated time-discretization error of {} at this step: {:.2} % of the peak response (over the {} modes given, max over frames, from rest)\n",
                scheme.name(),
                100.0 * e,
                self.n_modes
            );
        }
        if self.report.rule == "accuracy" || self.report.error_estimate.is_some() {
            s += &format!(
                "{} steps of {:.4e} s, a frame every {} steps ({:.4e} s)\n",
                self.steps,
                self.report.dt,
                self.frame_every,
                self.report.dt * self.frame_every as f64
            );
        }
        s
    }

    /// What the run should be warned about.
    pub fn warnings(&self) -> Vec<String> {
        let mut w = Vec::new();
        if let (Some(c), Some(rule)) = (self.choice, self.rule) {
            if c.covered < rule.share {
                w.push(format!(
                    "the {} modes given carry only {:.1} % of the loads' static displacement (the rule asks {:.0} %): the step resolves them all; compute more modes (vx-modes --modes) to resolve the rest",
                    self.n_modes,
                    100.0 * c.covered,
                    100.0 * rule.share
                ));
            }
        }
        if let (Some(e), Some(scheme)) = (self.report.error_estimate, self.scheme) {
            if e > 0.1 {
                w.push(format!(
                    "the time step, not the model, dominates this run's error ({:.0} %): shorten dt (a smaller dt, or dt = \"accuracy\" with a smaller omega_dt or a time_error){}",
                    100.0 * e,
                    if scheme == Scheme::Seed {
                        "; or use the newmark scheme (the seed scheme is first order and damps what it does not resolve)"
                    } else {
                        ""
                    }
                ));
            }
        }
        w
    }
}

/// The loads of a run in the coordinates of a set of modes.
#[derive(Debug, Clone)]
pub struct ModalLoads {
    /// Circular frequency per mode, rad/s (ascending as in the modes file).
    pub omega: Vec<f64>,
    /// `phi_i^T F_l` per load l, per mode i.
    pub shapes: Vec<Vec<f64>>,
    pub laws: Vec<Law>,
    /// Share of the loads' static strain energy per mode (the loads at
    /// their largest magnitudes in the run).
    pub energy_fraction: Vec<f64>,
    /// Share of the static displacement's squared mass norm per mode.
    pub displacement_fraction: Vec<f64>,
    /// Rayleigh damping of the system.
    pub alpha: f64,
    pub beta: f64,
}

/// The step the accuracy rule gives.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepChoice {
    /// Longest step that resolves the modes, s.
    pub dt_max: f64,
    /// The lowest `modes` modes are resolved ...
    pub modes: usize,
    /// ... up to this circular frequency, rad/s ...
    pub omega: f64,
    /// ... and carry this share of the loads' static displacement.
    pub covered: f64,
}

impl ModalLoads {
    /// Project the loads on `basis`; the shares stay empty until
    /// [`ModalLoads::compute_shares`] (the estimate does not need them).
    pub fn new(sys: &FreeSystem, basis: &ModalBasis, loads: &LoadSet) -> Self {
        ModalLoads {
            omega: basis.omega.clone(),
            shapes: loads.shapes.iter().map(|f| basis.project(f)).collect(),
            laws: loads.laws.clone(),
            energy_fraction: Vec::new(),
            displacement_fraction: Vec::new(),
            alpha: sys.alpha,
            beta: sys.beta,
        }
    }

    /// Each mode's share of the static response to the loads of `sc` at
    /// their largest magnitudes (and a static pre-deformation's force):
    /// one solve with K.
    pub fn compute_shares(
        &mut self,
        sys: &FreeSystem,
        basis: &ModalBasis,
        loads: &LoadSet,
        sc: &Scenario,
        factorizer: &dyn Factorizer,
    ) -> Result<()> {
        // The loads sampled at up to 100,000 instants of the run.
        let samples = sc.steps().clamp(1, 100_000);
        let mut f = vec![0.0; sys.n()];
        for (shape, law) in loads.shapes.iter().zip(&loads.laws) {
            let peak = (0..=samples)
                .map(|s| law.eval(sc.duration * s as f64 / samples as f64).abs())
                .fold(0.0, f64::max);
            f.iter_mut().zip(shape).for_each(|(a, b)| *a += peak * b);
        }
        if let Some(force) = sc.initial.static_force {
            let pluck = Scenario {
                loads: vec![Load::step_total(force)],
                initial: Initial::default(),
                gravity: [0.0; 3],
                ..Scenario::default()
            };
            let mut g = vec![0.0; sys.n()];
            LoadSet::new(sys, &pluck)?.force_into(0.0, &mut g);
            f.iter_mut().zip(&g).for_each(|(a, b)| *a += b);
        }
        let (compliance, mass_norm2) = if f.iter().any(|&x| x != 0.0) {
            let u = solve_fresh(factorizer.factor(sys, 1.0, 0.0)?.as_ref(), &f)?;
            let m2: f64 = u.iter().zip(&sys.m).map(|(u, m)| m * u * u).sum();
            (dot(&f, &u), m2)
        } else {
            (0.0, 0.0)
        };
        let p = basis.project(&f);
        // (phi_i^T F)^2 / omega_i^power of the total.
        let shares = |power: i32, total: f64| -> Vec<f64> {
            self.omega
                .iter()
                .zip(&p)
                .map(|(&w, &p)| {
                    if total > 0.0 && w > 0.0 {
                        p * p / w.powi(power) / total
                    } else {
                        0.0
                    }
                })
                .collect()
        };
        self.energy_fraction = shares(2, compliance);
        self.displacement_fraction = shares(4, mass_norm2);
        Ok(())
    }

    /// The accuracy rule: resolve the lowest modes carrying `rule.share`
    /// of the static displacement (all given modes when they carry less,
    /// or when nothing loads the body) with `omega dt <= rule.omega_dt`.
    pub fn choose_dt(&self, rule: AccuracyRule) -> Result<StepChoice> {
        let mut covered = 0.0;
        let mut modes = self.omega.len();
        for (i, e) in self.displacement_fraction.iter().enumerate() {
            covered += e;
            if covered >= rule.share {
                modes = i + 1;
                break;
            }
        }
        let omega = self.omega[..modes].iter().copied().fold(0.0, f64::max);
        if omega <= 0.0 {
            bail!("the modes have no positive frequency to resolve: a time step cannot be chosen for accuracy; give dt in seconds");
        }
        Ok(StepChoice {
            dt_max: rule.omega_dt / omega,
            modes,
            omega,
            covered: self.displacement_fraction[..modes].iter().sum(),
        })
    }

    /// Estimated time-discretization error of `scheme` at the scenario's
    /// dt over its frames (module docs): max ||q - q_exact|| / max ||q_exact||.
    pub fn scheme_error(&self, scheme: Scheme, sc: &Scenario) -> Result<f64> {
        let k = self.omega.len();
        let sys = self.modal_system();
        let loads = LoadSet {
            shapes: self.shapes.clone(),
            laws: self.laws.clone(),
        };
        let run = Scenario {
            initial: Initial::default(),
            gravity: [0.0; 3],
            loads: Vec::new(),
            ..sc.clone()
        };
        let mut frames: Vec<Frame> = Vec::new();
        let out = Output {
            with_velocity: false,
            stress: &super::no_stress,
        };
        direct::simulate(&sys, &loads, &run, scheme, &DenseCholesky, out, &mut frames)?;
        // The exact modal response, loads linear between the steps.
        let steppers = self
            .omega
            .iter()
            .map(|&w| ModeStepper::new(w, sigma(w, self.alpha, self.beta), run.dt))
            .collect::<Result<Vec<_>>>()?;
        let modal_force = |t: f64| -> Vec<f64> {
            let mut p = vec![0.0; k];
            for (shape, law) in self.shapes.iter().zip(&self.laws) {
                let g = law.eval(t);
                p.iter_mut().zip(shape).for_each(|(a, b)| *a += g * b);
            }
            p
        };
        let (mut q, mut v) = (vec![0.0; k], vec![0.0; k]);
        let mut p0 = modal_force(0.0);
        let (mut peak, mut worst) = (0.0_f64, 0.0_f64);
        let mut compare = |q: &[f64], frame: &Frame| {
            let scheme_q = frame.displacement.as_flattened();
            let err: f64 = (0..k).map(|i| (scheme_q[i] - q[i]).powi(2)).sum();
            peak = peak.max(dot(q, q).sqrt());
            worst = worst.max(err.sqrt());
        };
        let mut frame_iter = frames.iter();
        if let Some(f0) = frame_iter.next() {
            compare(&q, f0);
        }
        for step in 1..=run.steps() {
            let p1 = modal_force(step as f64 * run.dt);
            for i in 0..k {
                (q[i], v[i]) = steppers[i].step(q[i], v[i], p0[i], p1[i]);
            }
            p0 = p1;
            if step % run.frame_every == 0 {
                match frame_iter.next() {
                    Some(f) => compare(&q, f),
                    None => bail!(
                        "time-step error estimate: the scheme wrote fewer frames than its steps"
                    ),
                }
            }
        }
        Ok(if peak > 0.0 { worst / peak } else { 0.0 })
    }

    /// Halve the scenario's step (keeping it a divisor of the frame
    /// interval) until the estimated error of `scheme` is at most `target`;
    /// returns that estimate. Refuses beyond `max_steps` steps.
    pub fn refine_dt(
        &self,
        scheme: Scheme,
        sc: &mut Scenario,
        target: f64,
        max_steps: usize,
    ) -> Result<f64> {
        loop {
            let error = self.scheme_error(scheme, sc)?;
            if error <= target {
                return Ok(error);
            }
            if 2 * sc.steps() > max_steps {
                bail!(crate::advice::Failure::new(format!(
                    "time_error {target}: {} would need more than {max_steps} steps (at dt = {:.3e} s the estimated error is {:.1} %); allow a larger time_error, shorten the duration, or use ",
                    scheme.name(),
                    sc.dt,
                    100.0 * error
                ))
                .setting(crate::advice::Setting::Choice("method", "modal"))
                .text(" (exact in time)"));
            }
            sc.set_accuracy_dt(sc.dt / 2.0)?;
        }
    }

    /// `K = diag(omega^2)`, `M = I` with the system's damping: the modal
    /// equations as a free system (padded to whole nodes with fixed DOFs).
    fn modal_system(&self) -> FreeSystem {
        let k = self.omega.len();
        let n_nodes = k.div_ceil(3);
        let mut tri = TriMat::new((k, k));
        for (i, w) in self.omega.iter().enumerate() {
            tri.add_triplet(i, i, w * w);
        }
        let mut free_of_dof = vec![usize::MAX; 3 * n_nodes];
        free_of_dof[..k]
            .iter_mut()
            .enumerate()
            .for_each(|(i, f)| *f = i);
        FreeSystem {
            n_nodes,
            free: (0..k).collect(),
            free_of_dof,
            k: Stiffness::Csr(tri.to_csr()),
            m: vec![1.0; k],
            alpha: self.alpha,
            beta: self.beta,
            loaded_nodes: Vec::new(),
            load_weights: Vec::new(),
            ordering: Ordering::Amd,
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::dynamics::scenario::{Overrides, StepSpec};
    use crate::dynamics::testing::{all_modes, chain};

    fn setup(dt: f64, every: usize) -> (FreeSystem, ModalLoads, Scenario) {
        let sys = chain(8, 4.0e4, 0.5, 0.0, 0.0);
        let fs = FreeSystem::new(&sys, None, None).unwrap();
        let basis = ModalBasis::new(&all_modes(&fs), &fs).unwrap();
        let sc = Scenario::default()
            .with_overrides(&Overrides {
                dt: Some(StepSpec::Seconds(dt)),
                duration: Some(0.5),
                frame_every: Some(every),
                force: Some([10.0, 5.0, 0.0]),
                ..Default::default()
            })
            .unwrap();
        let loads = LoadSet::new(&fs, &sc).unwrap();
        let mut ml = ModalLoads::new(&fs, &basis, &loads);
        ml.compute_shares(&fs, &basis, &loads, &sc, &DenseCholesky)
            .unwrap();
        (fs, ml, sc)
    }

    #[test]
    fn all_modes_carry_all_the_static_response_and_the_rule_resolves_a_share() {
        let (_, ml, _) = setup(1e-3, 10);
        for shares in [&ml.energy_fraction, &ml.displacement_fraction] {
            let total: f64 = shares.iter().sum();
            assert!((total - 1.0).abs() < 1e-10, "{total}");
        }
        let c = ml.choose_dt(AccuracyRule::default()).unwrap();
        assert!(c.covered >= 0.9 && c.modes < ml.omega.len(), "{c:?}");
        let fewer: f64 = ml.displacement_fraction[..c.modes - 1].iter().sum();
        assert!(fewer < 0.9, "the smallest set: {fewer}");
        assert!((c.dt_max * c.omega - 0.2).abs() < 1e-15);
    }

    /// The estimate against the scheme run on the whole chain and the exact
    /// all-mode solution (both independent of the estimate's modal system),
    /// and second-order convergence for Newmark.
    #[test]
    fn the_estimate_is_the_schemes_own_error_and_newmark_converges_at_second_order() {
        let (fs, ml, sc) = setup(2e-3, 5);
        let est = ml.scheme_error(Scheme::Newmark, &sc).unwrap();
        let (_, ml_fine, sc_fine) = setup(2e-3 / 64.0, 5 * 64);
        // The scheme on the whole chain, not on its modes.
        let run_chain = |sc: &Scenario| {
            let loads = LoadSet::new(&fs, sc).unwrap();
            let mut frames: Vec<Frame> = Vec::new();
            let out = Output {
                with_velocity: false,
                stress: &super::super::no_stress,
            };
            direct::simulate(
                &fs,
                &loads,
                sc,
                Scheme::Newmark,
                &DenseCholesky,
                out,
                &mut frames,
            )
            .unwrap();
            frames
        };
        let reference = run_chain(&sc_fine);
        let coarse = run_chain(&sc);
        assert_eq!(coarse.len(), reference.len());
        // Mass-norm error of the full run against the 64x finer one.
        let mnorm = |a: &Frame, b: Option<&Frame>| -> f64 {
            let (x, y) = (
                a.displacement.as_flattened(),
                b.map(|b| b.displacement.as_flattened()),
            );
            fs.free
                .iter()
                .zip(&fs.m)
                .map(|(&d, m)| m * (x[d] - y.map_or(0.0, |y| y[d])).powi(2))
                .sum::<f64>()
                .sqrt()
        };
        let worst = coarse
            .iter()
            .zip(&reference)
            .map(|(a, b)| mnorm(a, Some(b)))
            .fold(0.0, f64::max);
        let peak = reference.iter().map(|b| mnorm(b, None)).fold(0.0, f64::max);
        let direct_error = worst / peak;
        assert!(est > 1e-3, "a visible error to compare: {est}");
        assert!(
            (est - direct_error).abs() < 0.02 * direct_error,
            "{est} against {direct_error}"
        );
        // Second order once omega dt is small for the modes that matter.
        let error_at = |dt: f64, every: usize| {
            let (_, m, s) = setup(dt, every);
            m.scheme_error(Scheme::Newmark, &s).unwrap()
        };
        let order = (error_at(2.5e-4, 40) / error_at(1.25e-4, 80)).log2();
        assert!((order - 2.0).abs() < 0.1, "order {order}");
        let fine = ml_fine.scheme_error(Scheme::Newmark, &sc_fine).unwrap();
        assert!(fine < est / 1000.0, "{fine}");
    }

    #[test]
    fn an_error_target_halves_the_step_until_the_estimate_meets_it() {
        let (_, ml, _) = setup(1e-3, 10);
        let mut sc = Scenario::from_toml(
            "duration = 0.5\nframe_interval = 0.01\ndt = \"accuracy\"\ntime_error = 0.01\n",
            "s",
        )
        .unwrap();
        sc.loads = vec![Load::step_total([10.0, 5.0, 0.0])];
        sc.set_accuracy_dt(1e-3).unwrap();
        let start = ml.scheme_error(Scheme::Newmark, &sc).unwrap();
        assert!(start > 0.01, "{start}");
        let error = ml
            .refine_dt(Scheme::Newmark, &mut sc, 0.01, 1_000_000)
            .unwrap();
        assert!(
            error <= 0.01 && sc.frame_every >= 20,
            "{error} {}",
            sc.frame_every
        );
        // One halving fewer would not have met it.
        let mut coarser = sc.clone();
        coarser.set_accuracy_dt(2.0 * sc.dt).unwrap();
        assert!(ml.scheme_error(Scheme::Newmark, &coarser).unwrap() > 0.01);
        let e = ml
            .refine_dt(Scheme::Seed, &mut sc, 1e-4, 20_000)
            .unwrap_err();
        assert!(format!("{e}").contains("more than 20000 steps"), "{e}");
    }

    #[test]
    fn the_seed_scheme_errs_more_than_newmark_at_the_same_step() {
        let (_, ml, sc) = setup(1e-3, 10);
        let newmark = ml.scheme_error(Scheme::Newmark, &sc).unwrap();
        let seed = ml.scheme_error(Scheme::Seed, &sc).unwrap();
        assert!(seed > 3.0 * newmark, "seed {seed}, newmark {newmark}");
    }
}
