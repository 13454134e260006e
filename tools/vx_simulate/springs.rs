//! vx-simulate on a voxsim/springs system: the falling, bouncing lattice of
//! the paper's section 4 (eqs. 1-13), written as a voxsim/trajectory.

use std::path::Path;
use std::time::Instant;

use anyhow::{anyhow, bail, Context as _, Result};
use serde::Deserialize;
use voxsim::app::Context;
use voxsim::io::trajectory::TrajectoryWriter;
use voxsim::model::{Precision, StressField, TrajectoryHeader};
use voxsim::springs::simulate::{self, Ground, Placement, Scheme, SimSettings};

use crate::shared::SimShared;

/// Mass-spring options (used when the input is a voxsim/springs file).
#[derive(clap::Args, Debug, Clone)]
pub struct SpringArgs {
    /// Springs: substeps n of --scheme midpoint (the paper's eqs. 10-13).
    #[arg(long, value_name = "N")]
    pub substeps: Option<usize>,
    /// Springs: number of frames written, the first at t = 0 (default 936,
    /// as the paper's chair).
    #[arg(long, value_name = "N")]
    pub frames: Option<usize>,
    /// Springs: initial height of the lowest node above the ground, m
    /// (default 0.5).
    #[arg(long, value_name = "M", value_parser = voxsim::app::non_negative)]
    pub height: Option<f64>,
    /// Springs: initial tilt about the centre of mass: AXIS,DEGREES with AXIS
    /// x, y, z or AX,AY,AZ (e.g. x,30 or 1,1,0,25).
    #[arg(long, value_name = "AXIS,DEGREES", allow_hyphen_values = true)]
    pub tilt: Option<String>,
    /// Springs: initial velocity of every node, m/s.
    #[arg(long, value_name = "VX,VY,VZ", allow_hyphen_values = true)]
    pub velocity: Option<String>,
    /// Springs: initial angular velocity about the centre of mass, rad/s.
    #[arg(long, value_name = "WX,WY,WZ", allow_hyphen_values = true)]
    pub spin: Option<String>,
    /// Springs: gravitational acceleration, m/s^2 (default 0,0,-9.81).
    #[arg(long, value_name = "GX,GY,GZ", allow_hyphen_values = true)]
    pub gravity: Option<String>,
    /// Springs: velocity damping b per unit mass, 1/s (overrides the file).
    #[arg(long, value_name = "PER_S", value_parser = voxsim::app::non_negative)]
    pub damping: Option<f64>,
    /// Springs: ground coefficient of restitution in [0, 1] (default 0.5).
    #[arg(long, value_parser = voxsim::app::fraction)]
    pub restitution: Option<f64>,
    /// Springs: ground Coulomb friction coefficient (default 0.5).
    #[arg(long, value_parser = voxsim::app::non_negative)]
    pub friction: Option<f64>,
    /// Springs: the ground plane z = 0 (default on).
    #[arg(long, value_parser = ["on", "off"])]
    pub ground: Option<String>,
}

/// Springs keys of a --scenario file (flags override them).
#[derive(Deserialize, Default)]
#[serde(deny_unknown_fields)]
struct Scenario {
    scheme: Option<String>,
    dt: Option<f64>,
    duration: Option<f64>,
    frame_every: Option<usize>,
    frames: Option<usize>,
    substeps: Option<usize>,
    height: Option<f64>,
    tilt_axis: Option<[f64; 3]>,
    tilt_degrees: Option<f64>,
    velocity: Option<[f64; 3]>,
    spin: Option<[f64; 3]>,
    gravity: Option<[f64; 3]>,
    damping: Option<f64>,
    restitution: Option<f64>,
    friction: Option<f64>,
    ground: Option<bool>,
}

const DEFAULT_FRAMES: usize = 936;
/// 4 ms per frame: 936 frames = 3.74 s, enough to fall, bounce and settle.
const DEFAULT_FRAME_INTERVAL: f64 = 0.004;

fn parse_vec3(flag: &str, s: &str) -> Result<[f64; 3]> {
    voxsim::app::vec3(s).map_err(|e| voxsim::usage_err!("{flag} {s}: {e}"))
}

fn parse_tilt(s: &str) -> Result<([f64; 3], f64)> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || {
        voxsim::usage_err!("--tilt {s}: expected AXIS,DEGREES with AXIS x, y, z or AX,AY,AZ (e.g. x,30 or 1,1,0,25)")
    };
    let (axis, deg) = match parts[..] {
        [a, d] => {
            let axis = match a {
                "x" | "X" => [1.0, 0.0, 0.0],
                "y" | "Y" => [0.0, 1.0, 0.0],
                "z" | "Z" => [0.0, 0.0, 1.0],
                _ => return Err(bad()),
            };
            (axis, d.parse::<f64>().map_err(|_| bad())?)
        }
        [x, y, z, d] => {
            let n = |t: &str| t.parse::<f64>().map_err(|_| bad());
            ([n(x)?, n(y)?, n(z)?], n(d)?)
        }
        _ => return Err(bad()),
    };
    let len = (axis[0] * axis[0] + axis[1] * axis[1] + axis[2] * axis[2]).sqrt();
    if !(len.is_finite() && len > 0.0 && deg.is_finite()) {
        return Err(bad());
    }
    Ok((axis, deg.to_radians()))
}

fn read_scenario(path: &Path) -> Result<Scenario> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read scenario", path.display()))?;
    toml::from_str::<Scenario>(&text).map_err(|e| {
        anyhow!("{}: scenario for a springs system: {} (keys: scheme, dt, duration, frame_every, frames, substeps, height, tilt_axis, tilt_degrees, velocity, spin, gravity, damping, restitution, friction, ground)", path.display(), e.message())
    })
}

/// Simulate the lattice in `shared.input` and write the trajectory.
pub fn run(shared: &SimShared, args: &SpringArgs, ctx: &Context) -> Result<()> {
    let sc = match &shared.scenario {
        Some(p) => read_scenario(p)?,
        None => Scenario::default(),
    };
    let mut inputs: Vec<&Path> = vec![&shared.input];
    if let Some(p) = &shared.scenario {
        inputs.push(p);
    }
    let prov = ctx.provenance(&inputs)?;
    let mut sys = voxsim::io::springs::read(&shared.input)?;
    if let Some(b) = args.damping.or(sc.damping) {
        if !(b.is_finite() && b >= 0.0) {
            voxsim::usage_bail!("--damping {b}: expected a damping rate >= 0 (1/s)");
        }
        sys.damping = b;
    }

    let scheme_name = shared
        .scheme
        .clone()
        .or(sc.scheme.clone())
        .unwrap_or_else(|| "euler".into());
    let substeps = args.substeps.or(sc.substeps);
    let scheme = match scheme_name.as_str() {
        "euler" => Scheme::Euler,
        "midpoint" => {
            let n = substeps.unwrap_or(4);
            if n == 0 {
                voxsim::usage_bail!("--substeps 0: expected at least 1");
            }
            Scheme::Midpoint(n)
        }
        "implicit" => Scheme::Implicit,
        other => voxsim::usage_bail!(
            "--scheme {other}: a springs system takes euler, midpoint or implicit"
        ),
    };
    if substeps.is_some() && !matches!(scheme, Scheme::Midpoint(_)) {
        voxsim::usage_bail!(
            "--substeps applies to --scheme midpoint only (found --scheme {scheme_name})"
        );
    }

    // Time: frames at a fixed interval; dt divides the interval.
    let frames = args.frames.or(sc.frames).unwrap_or(DEFAULT_FRAMES);
    if frames < 2 {
        voxsim::usage_bail!("--frames {frames}: expected at least 2");
    }
    // One Lanczos run serves the default dt and the run's own check.
    let omega_max_squared = simulate::omega_max_squared(&sys);
    let limit = simulate::stability_limit_from(omega_max_squared, sys.damping, scheme);
    let dt_given = shared.dt.or(sc.dt);
    let every_given = shared.frame_every.or(sc.frame_every);
    let duration = shared.duration.or(sc.duration);
    if let Some(d) = duration {
        if !(d.is_finite() && d > 0.0) {
            voxsim::usage_bail!("--duration {d}: expected a positive number of seconds");
        }
    }
    if let Some(dt) = dt_given {
        if !(dt.is_finite() && dt > 0.0) {
            voxsim::usage_bail!("--dt {dt}: expected a positive number of seconds");
        }
    }
    if every_given == Some(0) {
        voxsim::usage_bail!("--frame-every 0: expected at least 1");
    }
    let (dt, frame_every, frames) = match (dt_given, every_given) {
        (Some(dt), Some(every)) => {
            let frames = match duration {
                Some(d) => (d / (dt * every as f64)).round() as usize + 1,
                None => frames,
            };
            (dt, every, frames.max(2))
        }
        _ => {
            let interval = duration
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
            let dt = dt_given.unwrap_or(interval / every as f64);
            (dt, every, frames)
        }
    };

    let on = |v: Option<&String>, b: Option<bool>| v.map(|s| s == "on").or(b).unwrap_or(true);
    let ground = if on(args.ground.as_ref(), sc.ground) {
        Some(Ground {
            restitution: args.restitution.or(sc.restitution).unwrap_or(0.5),
            friction: args.friction.or(sc.friction).unwrap_or(0.5),
        })
    } else {
        None
    };
    let gravity = match &args.gravity {
        Some(s) => parse_vec3("--gravity", s)?,
        None => sc.gravity.unwrap_or([0.0, 0.0, -9.81]),
    };
    let tilt = match (&args.tilt, sc.tilt_axis, sc.tilt_degrees) {
        (Some(s), _, _) => Some(parse_tilt(s)?),
        (None, Some(axis), Some(deg)) => Some((axis, deg.to_radians())),
        (None, None, None) => None,
        _ => bail!("scenario: tilt_axis and tilt_degrees go together"),
    };
    let placement = Placement {
        tilt,
        height: Some(args.height.or(sc.height).unwrap_or(0.5)),
        velocity: match &args.velocity {
            Some(s) => parse_vec3("--velocity", s)?,
            None => sc.velocity.unwrap_or([0.0; 3]),
        },
        spin: match &args.spin {
            Some(s) => parse_vec3("--spin", s)?,
            None => sc.spin.unwrap_or([0.0; 3]),
        },
    };
    let settings = SimSettings {
        scheme,
        dt,
        frame_every,
        frames,
        gravity,
        ground,
        with_velocity: shared.with_velocity,
        omega_max_squared: Some(omega_max_squared),
        ..Default::default()
    };
    let precision = if shared.precision == "f64" {
        Precision::F64
    } else {
        Precision::F32
    };
    let header = TrajectoryHeader {
        level: sys.level,
        method: "springs".into(),
        scheme: scheme.name().into(),
        n_nodes: sys.nodes.len(),
        n_elements: sys.elements.len(),
        stress_field: StressField::Density,
        precision,
        with_velocity: shared.with_velocity,
    };
    voxsim::io::trajectory::check_space(&shared.output, &header, frames)?;
    let state = simulate::place(&sys, &placement)?;
    let mut writer =
        TrajectoryWriter::create_with(&shared.output, &header, &prov, shared.write_options()?)?;
    writer.set_geometry(&sys.nodes, &sys.elements)?;
    let bar = ctx.progress(frames as u64, "simulating");
    let start = Instant::now();
    let mut writing = 0.0;
    let summary = simulate::run(&sys, &settings, state, |frame| {
        bar.inc(1);
        let t = Instant::now();
        let r = writer.push(&frame);
        writing += t.elapsed().as_secs_f64();
        r
    })
    .with_context(|| shared.input.display().to_string())?;
    let secs = start.elapsed().as_secs_f64() - writing;
    bar.finish_and_clear();
    let t = Instant::now();
    writer.finish()?;
    writing += t.elapsed().as_secs_f64();
    log::info!(
        "{} frames, {} steps of {:.3e} s ({} scheme, limit {:.3e} s): simulation {:.3} s ({:.3e} spring updates/s), writing {:.3} s",
        frames,
        summary.steps,
        dt,
        scheme.name(),
        limit,
        secs,
        summary.spring_updates as f64 / secs.max(1e-12),
        writing
    );
    Ok(())
}
