//! What a mass-spring run asks for, and the rules that turn it into
//! [`SimSettings`] and a [`Placement`]: the keys of a springs `--scenario`
//! file (docs/formats.md), which a tool fills from flags too, and the
//! time-step and frame policy.
//!
//! - Frames: `frames` (default 936, as the paper's chair) at a fixed
//!   interval, 4 ms by default or `duration / (frames - 1)`.
//! - Time step: `dt` divides the frame interval. Without `dt` or
//!   `frame_every`, the scheme's recommended step (a share of the stability
//!   limit, see [`simulate::recommended_dt_for`]) shortened to divide the
//!   interval. With both, `duration` sets the frame count.
//!
//! A value that breaks a rule is an [`InvalidValue`] naming its key, so a
//! tool can say whether a flag or a file line was wrong.

use std::path::Path;

use anyhow::{anyhow, Context as _, Result};
use serde::{Deserialize, Serialize};

use crate::model::SpringSystem;
use crate::springs::simulate::{self, Ground, Placement, Scheme, SimSettings};

/// Frames written by default, as the paper's chair.
pub const DEFAULT_FRAMES: usize = 936;
/// 4 ms per frame: 936 frames = 3.74 s, enough to fall, bounce and settle.
pub const DEFAULT_FRAME_INTERVAL: f64 = 0.004;

/// The keys of a springs scenario; every one optional.
#[derive(Deserialize, Serialize, Default, Debug, Clone, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct SpringScenario {
    /// euler (default), midpoint or implicit.
    pub scheme: Option<String>,
    /// s.
    pub dt: Option<f64>,
    /// s.
    pub duration: Option<f64>,
    pub frame_every: Option<usize>,
    pub frames: Option<usize>,
    /// Substeps of the midpoint scheme (default 4).
    pub substeps: Option<usize>,
    /// Lowest node above the ground at the start, m (default 0.5).
    pub height: Option<f64>,
    pub tilt_axis: Option<[f64; 3]>,
    pub tilt_degrees: Option<f64>,
    /// m/s.
    pub velocity: Option<[f64; 3]>,
    /// rad/s about the centre of mass.
    pub spin: Option<[f64; 3]>,
    /// m/s^2 (default 0,0,-9.81).
    pub gravity: Option<[f64; 3]>,
    /// Velocity damping per unit mass, 1/s (overrides the system's).
    pub damping: Option<f64>,
    /// Ground restitution in [0, 1] (default 0.5).
    pub restitution: Option<f64>,
    /// Ground Coulomb friction (default 0.5).
    pub friction: Option<f64>,
    /// The ground plane z = 0 (default on).
    pub ground: Option<bool>,
}

/// A value of a [`SpringScenario`] that breaks a rule.
#[derive(Debug, Clone, PartialEq)]
pub struct InvalidValue {
    /// The scenario key (`tilt_axis` for the tilt).
    pub key: &'static str,
    /// What was found and what was expected.
    pub message: String,
}

impl std::fmt::Display for InvalidValue {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{}: {}", self.key, self.message)
    }
}

impl std::error::Error for InvalidValue {}

fn invalid(key: &'static str, message: impl Into<String>) -> anyhow::Error {
    InvalidValue {
        key,
        message: message.into(),
    }
    .into()
}

/// A run ready for [`simulate::run`].
#[derive(Debug, Clone)]
pub struct SpringRun {
    pub scheme: Scheme,
    pub settings: SimSettings,
    pub placement: Placement,
    /// The explicit stability limit of dt, s.
    pub dt_limit: f64,
}

impl SpringScenario {
    /// Reads a TOML scenario; errors name the file and the accepted keys.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path)
            .with_context(|| format!("{}: cannot read scenario", path.display()))?;
        toml::from_str::<SpringScenario>(&text).map_err(|e| {
            anyhow!("{}: scenario for a springs system: {} (keys: scheme, dt, duration, frame_every, frames, substeps, height, tilt_axis, tilt_degrees, velocity, spin, gravity, damping, restitution, friction, ground)", path.display(), e.message())
        })
    }

    /// `self` with every value that `over` sets replaced by it.
    pub fn overlay(self, over: &SpringScenario) -> SpringScenario {
        let o = over.clone();
        let tilt_set = o.tilt_axis.is_some() || o.tilt_degrees.is_some();
        SpringScenario {
            scheme: o.scheme.or(self.scheme),
            dt: o.dt.or(self.dt),
            duration: o.duration.or(self.duration),
            frame_every: o.frame_every.or(self.frame_every),
            frames: o.frames.or(self.frames),
            substeps: o.substeps.or(self.substeps),
            height: o.height.or(self.height),
            // The tilt is one value: an axis with its angle.
            tilt_axis: if tilt_set {
                o.tilt_axis
            } else {
                self.tilt_axis
            },
            tilt_degrees: if tilt_set {
                o.tilt_degrees
            } else {
                self.tilt_degrees
            },
            velocity: o.velocity.or(self.velocity),
            spin: o.spin.or(self.spin),
            gravity: o.gravity.or(self.gravity),
            damping: o.damping.or(self.damping),
            restitution: o.restitution.or(self.restitution),
            friction: o.friction.or(self.friction),
            ground: o.ground.or(self.ground),
        }
    }

    /// Whether `key` (as in [`InvalidValue::key`]) is set here. The keys
    /// come from the struct's own serialization (unset keys are left out),
    /// so a new key needs no list here.
    pub fn is_set(&self, key: &str) -> bool {
        let table = toml::Table::try_from(self).expect("a scenario serializes to a TOML table");
        match key {
            // The tilt is one value: an axis with its angle.
            "tilt_axis" | "tilt_degrees" => {
                table.contains_key("tilt_axis") || table.contains_key("tilt_degrees")
            }
            _ => table.contains_key(key),
        }
    }

    /// The damping rate this run uses (the system's unless overridden).
    pub fn apply_damping(&self, sys: &mut SpringSystem) -> Result<()> {
        if let Some(b) = self.damping {
            if !(b.is_finite() && b >= 0.0) {
                return Err(invalid(
                    "damping",
                    format!("{b}: expected a damping rate >= 0 (1/s)"),
                ));
            }
            sys.damping = b;
        }
        Ok(())
    }

    fn scheme(&self) -> Result<Scheme> {
        let name = self.scheme.as_deref().unwrap_or("euler");
        let scheme = match name {
            "euler" => Scheme::Euler,
            "midpoint" => {
                let n = self.substeps.unwrap_or(4);
                if n == 0 {
                    return Err(invalid("substeps", "0: expected at least 1"));
                }
                Scheme::Midpoint(n)
            }
            "implicit" => Scheme::Implicit,
            other => {
                return Err(invalid(
                    "scheme",
                    format!("{other}: a springs system takes euler, midpoint or implicit"),
                ))
            }
        };
        if self.substeps.is_some() && !matches!(scheme, Scheme::Midpoint(_)) {
            return Err(invalid(
                "substeps",
                format!("applies to the midpoint scheme only (the scheme is {name})"),
            ));
        }
        Ok(scheme)
    }

    /// Time step, steps per frame and frame count (module doc), for a
    /// scheme with stability limit `limit`.
    fn timing(&self, scheme: Scheme, limit: f64) -> Result<(f64, usize, usize)> {
        let frames = self.frames.unwrap_or(DEFAULT_FRAMES);
        if frames < 2 {
            return Err(invalid("frames", format!("{frames}: expected at least 2")));
        }
        if let Some(d) = self.duration {
            if !(d.is_finite() && d > 0.0) {
                return Err(invalid(
                    "duration",
                    format!("{d}: expected a positive number of seconds"),
                ));
            }
        }
        if let Some(dt) = self.dt {
            if !(dt.is_finite() && dt > 0.0) {
                return Err(invalid(
                    "dt",
                    format!("{dt}: expected a positive number of seconds"),
                ));
            }
        }
        if self.frame_every == Some(0) {
            return Err(invalid("frame_every", "0: expected at least 1"));
        }
        Ok(match (self.dt, self.frame_every) {
            (Some(dt), Some(every)) => {
                let frames = match self.duration {
                    Some(d) => (d / (dt * every as f64)).round() as usize + 1,
                    None => frames,
                };
                (dt, every, frames.max(2))
            }
            (dt_given, every_given) => {
                let interval = self
                    .duration
                    .map(|d| d / (frames - 1) as f64)
                    .unwrap_or(DEFAULT_FRAME_INTERVAL);
                let every = match (dt_given, every_given) {
                    (Some(dt), _) => ((interval / dt).round() as usize).max(1),
                    (None, Some(e)) => e,
                    (None, None) => {
                        let target = simulate::recommended_dt_for(limit, scheme);
                        (interval / target).ceil().max(1.0) as usize
                    }
                };
                (dt_given.unwrap_or(interval / every as f64), every, frames)
            }
        })
    }

    fn placement(&self) -> Result<Placement> {
        let tilt = match (self.tilt_axis, self.tilt_degrees) {
            (Some(axis), Some(deg)) => {
                let len = axis.iter().map(|a| a * a).sum::<f64>().sqrt();
                if !(len.is_finite() && len > 0.0 && deg.is_finite()) {
                    return Err(invalid(
                        "tilt_axis",
                        format!(
                            "{axis:?}, {deg} degrees: expected a non-zero axis and a finite angle"
                        ),
                    ));
                }
                Some((axis, deg.to_radians()))
            }
            (None, None) => None,
            _ => {
                return Err(invalid(
                    "tilt_axis",
                    "tilt_axis and tilt_degrees go together",
                ))
            }
        };
        Ok(Placement {
            tilt,
            height: Some(self.height.unwrap_or(0.5)),
            velocity: self.velocity.unwrap_or([0.0; 3]),
            spin: self.spin.unwrap_or([0.0; 3]),
        })
    }

    /// The run for `sys` (whose damping [`SpringScenario::apply_damping`]
    /// has set), storing velocities when `with_velocity`.
    pub fn resolve(&self, sys: &SpringSystem, with_velocity: bool) -> Result<SpringRun> {
        let scheme = self.scheme()?;
        // One Lanczos run serves the default dt and the run's own check.
        let omega_max_squared = simulate::omega_max_squared(sys);
        let dt_limit = simulate::stability_limit_from(omega_max_squared, sys.damping, scheme);
        let (dt, frame_every, frames) = self.timing(scheme, dt_limit)?;
        let ground = if self.ground.unwrap_or(true) {
            let restitution = self.restitution.unwrap_or(0.5);
            let friction = self.friction.unwrap_or(0.5);
            if !(0.0..=1.0).contains(&restitution) {
                return Err(invalid(
                    "restitution",
                    format!("{restitution}: expected a number from 0 to 1"),
                ));
            }
            if !(friction.is_finite() && friction >= 0.0) {
                return Err(invalid(
                    "friction",
                    format!("{friction}: expected a number >= 0"),
                ));
            }
            Some(Ground {
                restitution,
                friction,
            })
        } else {
            None
        };
        let settings = SimSettings {
            scheme,
            dt,
            frame_every,
            frames,
            gravity: self.gravity.unwrap_or([0.0, 0.0, -9.81]),
            ground,
            with_velocity,
            omega_max_squared: Some(omega_max_squared),
            ..Default::default()
        };
        Ok(SpringRun {
            scheme,
            settings,
            placement: self.placement()?,
            dt_limit,
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::springs::lattice::{block_level, build, LatticeSettings, Stiffness};

    fn cube() -> SpringSystem {
        let settings = LatticeSettings {
            density: 1e3,
            stiffness: Stiffness::Youngs(1e5),
            damping: 0.0,
        };
        build(&block_level([3, 3, 3], 0.01), &settings).unwrap()
    }

    fn key_of(e: anyhow::Error) -> &'static str {
        e.downcast_ref::<InvalidValue>()
            .expect("an InvalidValue")
            .key
    }

    #[test]
    fn the_default_step_divides_the_frame_interval_below_the_limit() {
        let sys = cube();
        let run = SpringScenario::default().resolve(&sys, false).unwrap();
        let s = &run.settings;
        assert_eq!(s.frames, DEFAULT_FRAMES);
        let interval = s.dt * s.frame_every as f64;
        assert!((interval - DEFAULT_FRAME_INTERVAL).abs() < 1e-15);
        assert!(s.dt <= simulate::recommended_dt_for(run.dt_limit, Scheme::Euler));
        // One step fewer a frame would exceed the recommended step.
        let longer = DEFAULT_FRAME_INTERVAL / (s.frame_every - 1).max(1) as f64;
        assert!(
            s.frame_every == 1
                || longer > simulate::recommended_dt_for(run.dt_limit, Scheme::Euler)
        );
    }

    #[test]
    fn dt_and_frame_every_with_a_duration_set_the_frame_count() {
        let sys = cube();
        let sc = SpringScenario {
            dt: Some(1e-5),
            frame_every: Some(10),
            duration: Some(0.01),
            ..Default::default()
        };
        let s = sc.resolve(&sys, false).unwrap().settings;
        assert_eq!((s.dt, s.frame_every, s.frames), (1e-5, 10, 101));
    }

    #[test]
    fn flags_override_a_file_and_the_tilt_moves_as_one() {
        let file = SpringScenario {
            tilt_axis: Some([1.0, 0.0, 0.0]),
            tilt_degrees: Some(10.0),
            height: Some(0.2),
            ..Default::default()
        };
        let flags = SpringScenario {
            tilt_axis: Some([0.0, 1.0, 0.0]),
            tilt_degrees: Some(30.0),
            ..Default::default()
        };
        let both = file.overlay(&flags);
        assert_eq!(both.tilt_axis, Some([0.0, 1.0, 0.0]));
        assert_eq!(both.tilt_degrees, Some(30.0));
        assert_eq!(both.height, Some(0.2));
        assert!(flags.is_set("tilt_axis") && !flags.is_set("height"));
    }

    #[test]
    fn each_broken_rule_names_its_key() {
        let sys = cube();
        let bad = |sc: SpringScenario| key_of(sc.resolve(&sys, false).unwrap_err());
        let sc = |f: fn(&mut SpringScenario)| {
            let mut s = SpringScenario::default();
            f(&mut s);
            s
        };
        assert_eq!(bad(sc(|s| s.scheme = Some("newmark".into()))), "scheme");
        assert_eq!(bad(sc(|s| s.substeps = Some(3))), "substeps");
        assert_eq!(bad(sc(|s| s.frames = Some(1))), "frames");
        assert_eq!(bad(sc(|s| s.dt = Some(-1.0))), "dt");
        assert_eq!(bad(sc(|s| s.frame_every = Some(0))), "frame_every");
        assert_eq!(bad(sc(|s| s.restitution = Some(1.5))), "restitution");
        assert_eq!(bad(sc(|s| s.tilt_degrees = Some(3.0))), "tilt_axis");
        let mut sys2 = cube();
        let e = SpringScenario {
            damping: Some(-1.0),
            ..Default::default()
        }
        .apply_damping(&mut sys2)
        .unwrap_err();
        assert_eq!(key_of(e), "damping");
    }

    #[test]
    fn is_set_knows_every_key_of_a_scenario_file() {
        // One line per key, as a user would write it.
        let lines = [
            "scheme = \"midpoint\"",
            "dt = 1e-4",
            "duration = 1.0",
            "frame_every = 10",
            "frames = 20",
            "substeps = 3",
            "height = 0.2",
            "tilt_axis = [1.0, 0.0, 0.0]",
            "velocity = [0.0, 0.0, -1.0]",
            "spin = [0.0, 0.0, 1.0]",
            "gravity = [0.0, 0.0, -9.81]",
            "damping = 0.1",
            "restitution = 0.4",
            "friction = 0.3",
            "ground = false",
        ];
        for line in lines {
            let key = line.split(' ').next().unwrap();
            let one: SpringScenario = toml::from_str(line).unwrap();
            assert!(one.is_set(key), "{key}");
            let others: Vec<&str> = lines
                .iter()
                .map(|l| l.split(' ').next().unwrap())
                .filter(|k| *k != key && !(key == "tilt_axis" && *k == "tilt_degrees"))
                .filter(|k| one.is_set(k))
                .collect();
            assert!(others.is_empty(), "{key} also reports {others:?}");
        }
        assert!(!SpringScenario::default().is_set("dt"));
        assert!(!SpringScenario::default().is_set("no_such_key"));
    }
}
