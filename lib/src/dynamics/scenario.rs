//! Scenario files (TOML): what to simulate, independent of the model.
//!
//! Parsed with serde and `deny_unknown_fields`, so a misspelt key is an
//! error naming it. Every value has a default, so the common case needs no
//! file; tool flags override file values ([`Overrides`]). The layout is
//! documented in docs/formats.md ("Scenario files (TOML)").

use crate::advice::{Failure, Setting};
use anyhow::{anyhow, bail, Context as _, Result};
use serde::Deserialize;

use super::muscle::MuscleParams;

/// A parsed, validated scenario.
#[derive(Debug, Clone, PartialEq)]
pub struct Scenario {
    /// Simulated time, s.
    pub duration: f64,
    /// Time step, s (a placeholder until [`Scenario::set_accuracy_dt`]
    /// when `accuracy` is set).
    pub dt: f64,
    /// Write every n-th step as a frame (frame 0 is the initial state);
    /// derived from `frame_interval` when that is given.
    pub frame_every: usize,
    /// Time between frames, s: frames independent of the step.
    pub frame_interval: Option<f64>,
    /// Choose dt from the modes the loads excite (`dt = "accuracy"`).
    pub accuracy: Option<AccuracyRule>,
    /// Gravity acceleration (x, y, z), m/s^2, applied as the body force M g.
    pub gravity: [f64; 3],
    /// Rayleigh damping override (alpha 1/s, beta s); `None` keeps the
    /// system file's values.
    pub alpha: Option<f64>,
    pub beta: Option<f64>,
    pub initial: Initial,
    pub loads: Vec<Load>,
}

/// Initial state of the free nodes (rest by default).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Initial {
    /// Uniform initial displacement of every free node, m.
    pub displacement: [f64; 3],
    /// Uniform initial velocity of every free node, m/s.
    pub velocity: [f64; 3],
    /// Start from the static deformation under this total force (N) on the
    /// loaded nodes, then release it ("pluck"); added to `displacement`.
    pub static_force: Option<[f64; 3]>,
}

/// One load: a total force spread evenly over its nodes, with a time law.
#[derive(Debug, Clone, PartialEq)]
pub struct Load {
    /// Unit direction of the total force.
    pub direction: [f64; 3],
    /// Node indices (None: the system's loaded nodes).
    pub nodes: Option<Vec<u32>>,
    /// Magnitude law: total newtons at time t.
    pub law: Law,
}

/// Time law of a load's total magnitude, N.
#[derive(Debug, Clone, PartialEq)]
pub enum Law {
    /// `magnitude` for t >= start, else 0.
    Step { magnitude: f64, start: f64 },
    /// 0 before `start`, rises linearly to `magnitude` over `rise`, then holds.
    Ramp {
        magnitude: f64,
        start: f64,
        rise: f64,
    },
    /// `offset + magnitude sin(2 pi frequency (t - start) + phase)` for t >= start.
    Sinusoid {
        magnitude: f64,
        frequency: f64,
        phase: f64,
        offset: f64,
        start: f64,
    },
    /// Piecewise linear through (times, values), held constant outside.
    Table { times: Vec<f64>, values: Vec<f64> },
    /// Stern's muscle force at joint angle theta(t).
    Muscle { params: MuscleParams, theta: Angle },
}

/// Joint angle as a function of time, rad.
#[derive(Debug, Clone, PartialEq)]
pub enum Angle {
    /// theta0 + rate t.
    Linear { theta0: f64, rate: f64 },
    /// Piecewise linear through (times, values), held outside.
    Table { times: Vec<f64>, values: Vec<f64> },
}

impl Angle {
    /// (theta, theta') at time t.
    pub fn eval(&self, t: f64) -> (f64, f64) {
        match self {
            Angle::Linear { theta0, rate } => (theta0 + rate * t, *rate),
            Angle::Table { times, values } => table_eval(times, values, t),
        }
    }
}

/// Value and slope of a piecewise-linear table (held constant outside).
fn table_eval(times: &[f64], values: &[f64], t: f64) -> (f64, f64) {
    let n = times.len();
    if n == 0 {
        return (0.0, 0.0);
    }
    // The rate is one-sided everywhere: at a breakpoint, the first one
    // included, it is the slope of the segment that starts there.
    if t < times[0] {
        return (values[0], 0.0);
    }
    if t >= times[n - 1] {
        return (values[n - 1], 0.0);
    }
    // First index with times[i] > t (exists since t < times[n-1]).
    let i = times.partition_point(|&x| x <= t).clamp(1, n - 1);
    let (t0, t1, v0, v1) = (times[i - 1], times[i], values[i - 1], values[i]);
    let slope = (v1 - v0) / (t1 - t0);
    (v0 + slope * (t - t0), slope)
}

impl Law {
    /// Total magnitude at time t, N.
    pub fn eval(&self, t: f64) -> f64 {
        match self {
            Law::Step { magnitude, start } => {
                if t >= *start {
                    *magnitude
                } else {
                    0.0
                }
            }
            Law::Ramp {
                magnitude,
                start,
                rise,
            } => {
                if t <= *start {
                    0.0
                } else if t >= start + rise {
                    *magnitude
                } else {
                    magnitude * (t - start) / rise
                }
            }
            Law::Sinusoid {
                magnitude,
                frequency,
                phase,
                offset,
                start,
            } => {
                if t < *start {
                    0.0
                } else {
                    offset
                        + magnitude
                            * (2.0 * std::f64::consts::PI * frequency * (t - start) + phase).sin()
                }
            }
            Law::Table { times, values } => table_eval(times, values, t).0,
            Law::Muscle { params, theta } => {
                let (th, rate) = theta.eval(t);
                params.force_at_angle(th, rate)
            }
        }
    }

    /// True for a step applied at t = 0 (the closed-form modal case).
    pub fn is_step_from_zero(&self) -> bool {
        matches!(self, Law::Step { start, .. } if *start <= 0.0)
    }
}

/// How dt is chosen for accuracy (docs/dynamics.md, "Time step"): the
/// lowest modes that together carry `share` of the loads' static
/// displacement (squared mass norm) are resolved with `omega dt <= omega_dt`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct AccuracyRule {
    pub omega_dt: f64,
    pub share: f64,
    /// Then halve the step until the scheme's estimated
    /// time-discretization error is at most this (relative; direct
    /// integration only).
    pub time_error: Option<f64>,
}

impl Default for AccuracyRule {
    fn default() -> Self {
        AccuracyRule {
            omega_dt: 0.2,
            share: 0.9,
            time_error: None,
        }
    }
}

/// A time step as given: seconds, or chosen for accuracy from the modes.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum StepSpec {
    Seconds(f64),
    Accuracy,
}

/// Values given on the command line; each replaces the file's value.
#[derive(Debug, Clone, Default)]
pub struct Overrides {
    pub dt: Option<StepSpec>,
    pub duration: Option<f64>,
    pub frame_every: Option<usize>,
    pub frame_interval: Option<f64>,
    /// A step load (total N on the loaded nodes from t = 0) replacing the
    /// file's loads.
    pub force: Option<[f64; 3]>,
}

impl Default for Scenario {
    fn default() -> Self {
        // 22 frames (t = 0 .. 0.21 s), as the paper's dynamic muscle run.
        Scenario {
            duration: 0.21,
            dt: 1e-3,
            frame_every: 10,
            frame_interval: None,
            accuracy: None,
            gravity: [0.0; 3],
            alpha: None,
            beta: None,
            initial: Initial::default(),
            loads: Vec::new(),
        }
    }
}

impl Scenario {
    /// Parse TOML text; `origin` names the file in messages.
    pub fn from_toml(text: &str, origin: &str) -> Result<Self> {
        let raw: RawScenario =
            toml::from_str(text).map_err(|e| anyhow!("{origin}: {}", one_line(&e.to_string())))?;
        raw.into_scenario()
            .and_then(|mut s| s.fit_frames().map(|()| s))
            .with_context(|| origin.to_string())
    }

    /// Apply command-line values, then validate.
    pub fn with_overrides(mut self, o: &Overrides) -> Result<Self> {
        match o.dt {
            Some(StepSpec::Seconds(dt)) => {
                self.dt = dt;
                self.accuracy = None;
            }
            Some(StepSpec::Accuracy) => {
                self.accuracy.get_or_insert_with(AccuracyRule::default);
            }
            None => {}
        }
        if let Some(d) = o.duration {
            self.duration = d;
        }
        if let Some(n) = o.frame_every {
            self.frame_every = n;
            self.frame_interval = None;
        }
        if let Some(fi) = o.frame_interval {
            self.frame_interval = Some(fi);
        }
        if let Some(f) = o.force {
            self.loads = vec![Load::step_total(f)];
        }
        self.fit_frames()?;
        Ok(self)
    }

    /// Validate, and derive `frame_every` from `frame_interval` (which must
    /// then be a whole number of steps of a given dt).
    fn fit_frames(&mut self) -> Result<()> {
        self.validate()?;
        let Some(fi) = self.frame_interval else {
            return Ok(());
        };
        if self.accuracy.is_some() {
            // Placeholder until the step is chosen.
            return self.set_accuracy_dt(self.dt.min(fi));
        }
        let n = (fi / self.dt).round().max(1.0);
        if (n * self.dt - fi).abs() > 1e-9 * fi {
            bail!(Failure::new("").setting(Setting::Key("frame_interval")).text(format!(
                " {fi} s: expected a whole number of time steps of dt = {} s (or dt = \"accuracy\", which fits the step to the frames)",
                self.dt
            )));
        }
        self.frame_every = n as usize;
        Ok(())
    }

    /// Use the longest step not above `dt_max` that divides the frame
    /// interval (when one is given; else `dt_max` itself).
    pub fn set_accuracy_dt(&mut self, dt_max: f64) -> Result<()> {
        if !(dt_max.is_finite() && dt_max > 0.0) {
            bail!("time step for accuracy: expected a positive step, found {dt_max} s");
        }
        match self.frame_interval {
            Some(fi) => {
                let n = (fi / dt_max * (1.0 - 1e-12)).ceil().max(1.0);
                self.dt = fi / n;
                self.frame_every = n as usize;
            }
            None => self.dt = dt_max,
        }
        self.validate()
    }

    /// Check ranges; messages name the option / key.
    pub fn validate(&self) -> Result<()> {
        if !(self.dt.is_finite() && self.dt > 0.0) {
            bail!(Failure::new("").setting(Setting::Key("dt")).text(format!(
                ": expected a positive time step in seconds, found {}",
                self.dt
            )));
        }
        if !(self.duration.is_finite() && self.duration >= 0.0) {
            bail!(Failure::new("")
                .setting(Setting::Key("duration"))
                .text(format!(
                    ": expected a non-negative time in seconds, found {}",
                    self.duration
                )));
        }
        if self.frame_every == 0 {
            bail!(Failure::new("")
                .setting(Setting::Key("frame_every"))
                .text(": expected at least 1, found 0"));
        }
        if let Some(fi) = self.frame_interval {
            if !(fi.is_finite() && fi > 0.0) {
                bail!(Failure::new("")
                    .setting(Setting::Key("frame_interval"))
                    .text(format!(": expected a positive time in seconds, found {fi}")));
            }
        }
        if let Some(r) = self.accuracy {
            if !(r.omega_dt.is_finite() && r.omega_dt > 0.0 && r.omega_dt <= 2.0) {
                bail!(
                    "omega_dt: expected a number in (0, 2] (radians per step), found {}",
                    r.omega_dt
                );
            }
            if let Some(e) = r.time_error {
                if !(e.is_finite() && e > 0.0 && e < 1.0) {
                    bail!("time_error: expected a relative error in (0, 1), found {e}");
                }
            }
        }
        if self.steps() > 100_000_000 {
            bail!(Failure::new(format!(
                "duration / dt = {} steps is too many: raise ",
                self.steps()
            ))
            .setting(Setting::Key("dt"))
            .text(" or shorten ")
            .setting(Setting::Key("duration")));
        }
        for (name, v) in [("damping.alpha", self.alpha), ("damping.beta", self.beta)] {
            if let Some(v) = v {
                if !(v.is_finite() && v >= 0.0) {
                    bail!("{name}: expected a non-negative number, found {v}");
                }
            }
        }
        Ok(())
    }

    /// Number of time steps (duration rounded to whole steps).
    pub fn steps(&self) -> usize {
        let n = (self.duration / self.dt).round();
        if n.is_finite() && n >= 0.0 {
            n as usize
        } else {
            0
        }
    }

    /// True when the run starts from rest with only steps applied at t = 0.
    pub fn is_step_from_rest(&self) -> bool {
        self.initial == Initial::default() && self.loads.iter().all(|l| l.law.is_step_from_zero())
    }
}

impl Load {
    /// A step of total force `f` (N) on the loaded nodes from t = 0.
    pub fn step_total(f: [f64; 3]) -> Load {
        let m = norm(f);
        let direction = if m > 0.0 {
            [f[0] / m, f[1] / m, f[2] / m]
        } else {
            [0.0, 0.0, 1.0]
        };
        Load {
            direction,
            nodes: None,
            law: Law::Step {
                magnitude: m,
                start: 0.0,
            },
        }
    }
}

fn norm(v: [f64; 3]) -> f64 {
    (v[0] * v[0] + v[1] * v[1] + v[2] * v[2]).sqrt()
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

// ---------------------------------------------------------------------------
// File layout (serde)

#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
struct RawScenario {
    duration: Option<f64>,
    dt: Option<RawDt>,
    frame_every: Option<usize>,
    frame_interval: Option<f64>,
    omega_dt: Option<f64>,
    time_error: Option<f64>,
    gravity: Option<[f64; 3]>,
    damping: Option<RawDamping>,
    initial: Option<RawInitial>,
    #[serde(default)]
    load: Vec<RawLoad>,
}

/// `dt = 1e-4` or `dt = "accuracy"`.
#[derive(Deserialize, Debug)]
#[serde(untagged)]
enum RawDt {
    Seconds(f64),
    Word(String),
}

#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
struct RawDamping {
    alpha: Option<f64>,
    beta: Option<f64>,
}

#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
struct RawInitial {
    displacement: Option<[f64; 3]>,
    velocity: Option<[f64; 3]>,
    static_force: Option<[f64; 3]>,
}

#[derive(Deserialize, Debug, Clone, Copy, PartialEq, Eq)]
#[serde(rename_all = "lowercase")]
enum LoadKind {
    Step,
    Ramp,
    Sinusoid,
    Table,
    Muscle,
}

/// A `[[load]]` table. One flat layout for every kind (serde's tagged enums
/// and `deny_unknown_fields` do not mix well); which keys a kind accepts is
/// checked in [`RawLoad::into_load`] with messages naming the key.
#[derive(Deserialize, Debug, Default)]
#[serde(deny_unknown_fields)]
struct RawLoad {
    kind: Option<LoadKind>,
    /// Total force vector, N (direction and magnitude at once).
    force: Option<[f64; 3]>,
    direction: Option<[f64; 3]>,
    /// Line of action from one point to another (metres): the direction.
    line_of_action: Option<[[f64; 3]; 2]>,
    magnitude: Option<f64>,
    nodes: Option<Vec<u32>>,
    start: Option<f64>,
    rise: Option<f64>,
    frequency: Option<f64>,
    phase: Option<f64>,
    offset: Option<f64>,
    times: Option<Vec<f64>>,
    values: Option<Vec<f64>>,
    // Muscle (see dynamics::muscle for meanings and defaults).
    p0: Option<f64>,
    b: Option<f64>,
    c: Option<f64>,
    l0: Option<f64>,
    hill_a: Option<f64>,
    j: Option<f64>,
    y: Option<f64>,
    activation: Option<f64>,
    theta0: Option<f64>,
    theta_rate: Option<f64>,
    theta_times: Option<Vec<f64>>,
    theta_values: Option<Vec<f64>>,
}

impl RawScenario {
    fn into_scenario(self) -> Result<Scenario> {
        let d = Scenario::default();
        let damping = self.damping.unwrap_or_default();
        let init = self.initial.unwrap_or_default();
        let loads = self
            .load
            .into_iter()
            .enumerate()
            .map(|(i, l)| {
                l.into_load()
                    .with_context(|| format!("[[load]] number {}", i + 1))
            })
            .collect::<Result<Vec<_>>>()?;
        if self.frame_every.is_some() && self.frame_interval.is_some() {
            bail!("frame_every and frame_interval: give one (frames every n steps, or every so many seconds)");
        }
        let (dt, accuracy) = match self.dt {
            None => (d.dt, None),
            Some(RawDt::Seconds(dt)) => (dt, None),
            Some(RawDt::Word(w)) if w == "accuracy" => (
                d.dt,
                Some(AccuracyRule {
                    omega_dt: self.omega_dt.unwrap_or(AccuracyRule::default().omega_dt),
                    time_error: self.time_error,
                    ..AccuracyRule::default()
                }),
            ),
            Some(RawDt::Word(w)) => {
                bail!("dt: expected a time step in seconds or \"accuracy\", found {w:?}")
            }
        };
        for (key, given) in [
            ("omega_dt", self.omega_dt.is_some()),
            ("time_error", self.time_error.is_some()),
        ] {
            if given && accuracy.is_none() {
                bail!("{key}: applies to dt = \"accuracy\" only");
            }
        }
        let s = Scenario {
            duration: self.duration.unwrap_or(d.duration),
            dt,
            frame_every: self.frame_every.unwrap_or(d.frame_every),
            frame_interval: self.frame_interval,
            accuracy,
            gravity: self.gravity.unwrap_or(d.gravity),
            alpha: damping.alpha,
            beta: damping.beta,
            initial: Initial {
                displacement: init.displacement.unwrap_or([0.0; 3]),
                velocity: init.velocity.unwrap_or([0.0; 3]),
                static_force: init.static_force,
            },
            loads,
        };
        for (name, v) in [
            ("gravity", s.gravity),
            ("initial.displacement", s.initial.displacement),
            ("initial.velocity", s.initial.velocity),
        ] {
            if v.iter().any(|x| !x.is_finite()) {
                bail!("{name}: expected finite numbers, found {v:?}");
            }
        }
        Ok(s)
    }
}

fn check_table(tkey: &str, vkey: &str, times: &[f64], values: &[f64]) -> Result<()> {
    if times.is_empty() || times.len() != values.len() {
        bail!(
            "{tkey} and {vkey}: expected two non-empty lists of equal length, found {} and {}",
            times.len(),
            values.len()
        );
    }
    if times.windows(2).any(|w| w[1].is_nan() || w[1] <= w[0])
        || times.iter().chain(values).any(|x| !x.is_finite())
    {
        bail!("{tkey}: expected strictly increasing finite times (and finite {vkey})");
    }
    Ok(())
}

impl RawLoad {
    fn into_load(self) -> Result<Load> {
        let kind = self.kind.ok_or_else(|| {
            anyhow!("key kind: missing (expected one of step, ramp, sinusoid, table, muscle)")
        })?;
        // Keys that only some kinds accept.
        let given: [(&str, bool, &[LoadKind]); 20] = {
            use LoadKind::*;
            [
                ("start", self.start.is_some(), &[Step, Ramp, Sinusoid]),
                ("rise", self.rise.is_some(), &[Ramp]),
                ("frequency", self.frequency.is_some(), &[Sinusoid]),
                ("phase", self.phase.is_some(), &[Sinusoid]),
                ("offset", self.offset.is_some(), &[Sinusoid]),
                ("times", self.times.is_some(), &[Table]),
                ("values", self.values.is_some(), &[Table]),
                (
                    "magnitude",
                    self.magnitude.is_some(),
                    &[Step, Ramp, Sinusoid],
                ),
                (
                    "force",
                    self.force.is_some(),
                    &[Step, Ramp, Sinusoid, Table],
                ),
                ("p0", self.p0.is_some(), &[Muscle]),
                ("b", self.b.is_some(), &[Muscle]),
                ("c", self.c.is_some(), &[Muscle]),
                ("l0", self.l0.is_some(), &[Muscle]),
                ("hill_a", self.hill_a.is_some(), &[Muscle]),
                ("j", self.j.is_some(), &[Muscle]),
                ("y", self.y.is_some(), &[Muscle]),
                ("activation", self.activation.is_some(), &[Muscle]),
                ("theta0", self.theta0.is_some(), &[Muscle]),
                ("theta_rate", self.theta_rate.is_some(), &[Muscle]),
                (
                    "theta_times",
                    self.theta_times.is_some() || self.theta_values.is_some(),
                    &[Muscle],
                ),
            ]
        };
        for (key, present, kinds) in given {
            if present && !kinds.contains(&kind) {
                bail!("key {key}: not valid for kind = \"{}\"", kind_name(kind));
            }
        }
        // Direction (and, with `force`, the magnitude).
        let n_dir = [
            self.force.is_some(),
            self.direction.is_some(),
            self.line_of_action.is_some(),
        ]
        .iter()
        .filter(|&&b| b)
        .count();
        if n_dir != 1 {
            bail!("expected exactly one of force, direction, line_of_action; found {n_dir}");
        }
        let (direction, force_mag) = if let Some(f) = self.force {
            if self.magnitude.is_some() {
                bail!("key magnitude: not allowed together with force (force is the total vector)");
            }
            let m = norm(f);
            if m == 0.0 || !m.is_finite() {
                bail!("key force: expected a non-zero finite vector, found {f:?}");
            }
            ([f[0] / m, f[1] / m, f[2] / m], Some(m))
        } else {
            let v = match (self.direction, self.line_of_action) {
                (Some(d), _) => d,
                (None, Some([a, b])) => [b[0] - a[0], b[1] - a[1], b[2] - a[2]],
                _ => unreachable!("exactly one direction key is present"),
            };
            let m = norm(v);
            if m == 0.0 || !m.is_finite() {
                bail!("direction / line_of_action: expected a non-zero finite vector, found {v:?}");
            }
            ([v[0] / m, v[1] / m, v[2] / m], None)
        };
        let magnitude = || -> Result<f64> {
            match (force_mag, self.magnitude) {
                (Some(m), _) | (None, Some(m)) if m.is_finite() => Ok(m),
                (None, None) => {
                    bail!("key magnitude: missing (total newtons), or give force = [fx, fy, fz]")
                }
                (_, Some(m)) | (Some(m), None) => {
                    bail!("key magnitude: expected a finite number, found {m}")
                }
            }
        };
        let start = self.start.unwrap_or(0.0);
        if !start.is_finite() {
            bail!("key start: expected a finite time, found {start}");
        }
        let law = match kind {
            LoadKind::Step => Law::Step {
                magnitude: magnitude()?,
                start,
            },
            LoadKind::Ramp => {
                let rise = self
                    .rise
                    .ok_or_else(|| anyhow!("key rise: missing (ramp duration, s)"))?;
                if !(rise.is_finite() && rise > 0.0) {
                    bail!("key rise: expected a positive duration in seconds, found {rise}");
                }
                Law::Ramp {
                    magnitude: magnitude()?,
                    start,
                    rise,
                }
            }
            LoadKind::Sinusoid => {
                let frequency = self
                    .frequency
                    .ok_or_else(|| anyhow!("key frequency: missing (Hz)"))?;
                if !(frequency.is_finite() && frequency >= 0.0) {
                    bail!("key frequency: expected a non-negative number of Hz, found {frequency}");
                }
                Law::Sinusoid {
                    magnitude: magnitude()?,
                    frequency,
                    phase: self.phase.unwrap_or(0.0),
                    offset: self.offset.unwrap_or(0.0),
                    start,
                }
            }
            LoadKind::Table => {
                let times = self
                    .times
                    .ok_or_else(|| anyhow!("key times: missing (s)"))?;
                let mut values = self
                    .values
                    .ok_or_else(|| anyhow!("key values: missing (N)"))?;
                check_table("times", "values", &times, &values)?;
                // With `force`, values scale the force vector.
                if let Some(m) = force_mag {
                    values.iter_mut().for_each(|v| *v *= m);
                }
                Law::Table { times, values }
            }
            LoadKind::Muscle => {
                let d = MuscleParams::default();
                let p0 = self.p0.unwrap_or(d.p0);
                let params = MuscleParams {
                    p0,
                    b: self.b.unwrap_or(d.b),
                    c: self.c.unwrap_or(d.c),
                    l0: self.l0.unwrap_or(d.l0),
                    hill_a: self.hill_a.unwrap_or(0.25 * p0),
                    j: self.j.unwrap_or(d.j),
                    y: self.y.unwrap_or(d.y),
                    activation: self.activation.unwrap_or(d.activation),
                };
                params.validate()?;
                let theta = match (self.theta_times, self.theta_values) {
                    (Some(t), Some(v)) => {
                        if self.theta0.is_some() || self.theta_rate.is_some() {
                            bail!("keys theta0/theta_rate: not allowed together with theta_times/theta_values");
                        }
                        check_table("theta_times", "theta_values", &t, &v)?;
                        Angle::Table {
                            times: t,
                            values: v,
                        }
                    }
                    (None, None) => Angle::Linear {
                        theta0: self.theta0.unwrap_or(std::f64::consts::FRAC_PI_2),
                        rate: self.theta_rate.unwrap_or(0.0),
                    },
                    _ => bail!("keys theta_times and theta_values: give both or neither"),
                };
                Law::Muscle { params, theta }
            }
        };
        if let Some(nodes) = &self.nodes {
            if nodes.is_empty() {
                bail!("key nodes: empty list (omit it to use the system's loaded nodes)");
            }
        }
        Ok(Load {
            direction,
            nodes: self.nodes,
            law,
        })
    }
}

fn kind_name(k: LoadKind) -> &'static str {
    match k {
        LoadKind::Step => "step",
        LoadKind::Ramp => "ramp",
        LoadKind::Sinusoid => "sinusoid",
        LoadKind::Table => "table",
        LoadKind::Muscle => "muscle",
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn table_rates_are_one_sided_at_every_breakpoint() {
        let (t, v) = ([0.0, 0.05, 0.1], [1.5, 1.0, 1.0]);
        // At the first entry as at the later ones: the slope of the segment
        // that starts there.
        let (value, rate) = table_eval(&t, &v, 0.0);
        assert!(value == 1.5 && (rate + 10.0).abs() < 1e-12, "{rate}");
        assert_eq!(table_eval(&t, &v, 0.05), (1.0, 0.0));
        assert_eq!(table_eval(&t, &v, -1.0), (1.5, 0.0));
        assert_eq!(table_eval(&t, &v, 0.1), (1.0, 0.0));
        let (value, rate) = table_eval(&t, &v, 0.025);
        assert!((value - 1.25).abs() < 1e-15 && (rate + 10.0).abs() < 1e-12);
    }

    #[test]
    fn empty_file_gives_defaults() {
        let s = Scenario::from_toml("", "s.toml").unwrap();
        assert_eq!(s, Scenario::default());
        assert_eq!(s.steps(), 210);
        assert!(s.is_step_from_rest());
    }

    #[test]
    fn unknown_keys_are_named() {
        let e = Scenario::from_toml("durration = 1.0\n", "s.toml").unwrap_err();
        let msg = format!("{e:#}");
        assert!(msg.contains("durration") && msg.contains("s.toml"), "{msg}");
        let e = Scenario::from_toml(
            "[[load]]\nkind = \"step\"\nforce = [0,0,1]\nfrequncy = 3\n",
            "s.toml",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("frequncy"), "{e:#}");
        let e = Scenario::from_toml("[damping]\ngamma = 1\n", "s.toml").unwrap_err();
        assert!(format!("{e:#}").contains("gamma"), "{e:#}");
        let e = Scenario::from_toml(
            "[[load]]\nkind = \"step\"\nforce = [0,0,1]\nrise = 3\n",
            "s.toml",
        )
        .unwrap_err();
        assert!(format!("{e:#}").contains("rise"), "{e:#}");
    }

    #[test]
    fn loads_parse_and_evaluate() {
        let text = r#"
            duration = 1.0
            dt = 0.01
            frame_every = 5
            gravity = [0, 0, -9.81]
            [damping]
            alpha = 2.0
            [[load]]
            kind = "step"
            force = [0, 0, 1000]
            start = 0.1
            [[load]]
            kind = "ramp"
            direction = [1, 0, 0]
            magnitude = 10
            rise = 0.5
            [[load]]
            kind = "sinusoid"
            line_of_action = [[0, 0, 0], [0, 2, 0]]
            magnitude = 5
            frequency = 2
            [[load]]
            kind = "table"
            direction = [0, 0, 1]
            times = [0, 1, 2]
            values = [0, 10, 0]
            [[load]]
            kind = "muscle"
            direction = [0, 0, 1]
            theta0 = 1.5
        "#;
        let s = Scenario::from_toml(text, "s.toml").unwrap();
        assert_eq!(s.loads.len(), 5);
        assert_eq!(s.alpha, Some(2.0));
        assert_eq!(s.loads[0].direction, [0.0, 0.0, 1.0]);
        assert_eq!(s.loads[0].law.eval(0.05), 0.0);
        assert_eq!(s.loads[0].law.eval(0.1), 1000.0);
        assert!((s.loads[1].law.eval(0.25) - 5.0).abs() < 1e-12);
        assert_eq!(s.loads[2].direction, [0.0, 1.0, 0.0]);
        assert!((s.loads[2].law.eval(0.125) - 5.0).abs() < 1e-12);
        assert!((s.loads[3].law.eval(1.5) - 5.0).abs() < 1e-12);
        assert_eq!(s.loads[3].law.eval(5.0), 0.0);
        let m = MuscleParams::default();
        let expect = m.force(m.length(1.5), 0.0);
        assert!((s.loads[4].law.eval(0.3) - expect).abs() < 1e-12);
        assert!(!s.is_step_from_rest());
    }

    #[test]
    fn overrides_replace_file_values() {
        let s = Scenario::from_toml(
            "dt = 0.01\n[[load]]\nkind = \"ramp\"\nforce = [1,0,0]\nrise = 1\n",
            "s",
        )
        .unwrap();
        let o = Overrides {
            dt: Some(StepSpec::Seconds(0.002)),
            force: Some([0.0, 0.0, 500.0]),
            ..Default::default()
        };
        let s = s.with_overrides(&o).unwrap();
        assert_eq!(s.dt, 0.002);
        assert_eq!(s.loads, vec![Load::step_total([0.0, 0.0, 500.0])]);
        assert!(Scenario::default()
            .with_overrides(&Overrides {
                dt: Some(StepSpec::Seconds(-1.0)),
                ..Default::default()
            })
            .is_err());
    }

    #[test]
    fn frame_interval_fixes_frame_times_whatever_the_step() {
        let s = Scenario::from_toml("dt = 2.5e-4\nframe_interval = 0.01\n", "s").unwrap();
        assert_eq!((s.frame_every, s.steps()), (40, 840));
        let e = Scenario::from_toml("dt = 3e-3\nframe_interval = 0.01\n", "s").unwrap_err();
        assert!(format!("{e:#}").contains("whole number"), "{e:#}");
        let e = Scenario::from_toml("frame_every = 5\nframe_interval = 0.01\n", "s").unwrap_err();
        assert!(format!("{e:#}").contains("give one"), "{e:#}");
        // The accuracy step is the longest one below the bound that divides
        // the frame interval: 0.01 / 0.0003 = 33.3, so 34 steps per frame.
        let mut s = Scenario::from_toml(
            "dt = \"accuracy\"\nomega_dt = 0.1\nframe_interval = 0.01\n",
            "s",
        )
        .unwrap();
        assert_eq!(s.accuracy.unwrap().omega_dt, 0.1);
        s.set_accuracy_dt(3e-4).unwrap();
        assert_eq!(s.frame_every, 34);
        assert!((s.dt - 0.01 / 34.0).abs() < 1e-18 && s.dt <= 3e-4);
        assert_eq!(s.steps(), 21 * 34);
        // A flag's number replaces the file's rule.
        let s = s
            .with_overrides(&Overrides {
                dt: Some(StepSpec::Seconds(1e-3)),
                ..Default::default()
            })
            .unwrap();
        assert_eq!((s.accuracy, s.frame_every), (None, 10));
        for bad in [
            "dt = \"fast\"\n",
            "omega_dt = 0.2\n",
            "time_error = 0.05\n",
            "dt = \"accuracy\"\nomega_dt = 3\n",
            "dt = \"accuracy\"\ntime_error = 2\n",
        ] {
            assert!(Scenario::from_toml(bad, "s").is_err(), "{bad}");
        }
    }
}
