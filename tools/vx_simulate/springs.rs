//! vx-simulate on a voxsim/springs system: the falling, bouncing lattice of
//! the paper's section 4 (eqs. 1-13), written as a voxsim/trajectory.

use std::path::Path;
use std::time::Instant;

use anyhow::{Context as _, Result};
use voxsim::io::trajectory::TrajectoryWriter;
use voxsim::model::{Precision, StressField, TrajectoryHeader};
use voxsim::springs::scenario::{InvalidValue, SpringRun, SpringScenario};
use voxsim::springs::simulate;
use voxsim_cli::Context;

use crate::shared::SimShared;

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
pub enum Switch {
    On,
    Off,
}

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
    #[arg(long, value_name = "M", value_parser = voxsim_cli::non_negative)]
    pub height: Option<f64>,
    /// Springs: initial tilt about the centre of mass: AXIS,DEGREES with AXIS
    /// x, y, z or AX,AY,AZ (e.g. x,30 or 1,1,0,25).
    #[arg(long, value_name = "AXIS,DEGREES", allow_hyphen_values = true, value_parser = voxsim_cli::tilt)]
    pub tilt: Option<([f64; 3], f64)>,
    /// Springs: initial velocity of every node, m/s.
    #[arg(long, value_name = "VX,VY,VZ", allow_hyphen_values = true, value_parser = voxsim_cli::vec3)]
    pub velocity: Option<[f64; 3]>,
    /// Springs: initial angular velocity about the centre of mass, rad/s.
    #[arg(long, value_name = "WX,WY,WZ", allow_hyphen_values = true, value_parser = voxsim_cli::vec3)]
    pub spin: Option<[f64; 3]>,
    /// Springs: gravitational acceleration, m/s^2 (default 0,0,-9.81).
    #[arg(long, value_name = "GX,GY,GZ", allow_hyphen_values = true, value_parser = voxsim_cli::vec3)]
    pub gravity: Option<[f64; 3]>,
    /// Springs: velocity damping b per unit mass, 1/s (overrides the file).
    #[arg(long, value_name = "PER_S", value_parser = voxsim_cli::non_negative)]
    pub damping: Option<f64>,
    /// Springs: ground coefficient of restitution in [0, 1] (default 0.5).
    #[arg(long, value_parser = voxsim_cli::fraction)]
    pub restitution: Option<f64>,
    /// Springs: ground Coulomb friction coefficient (default 0.5).
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    pub friction: Option<f64>,
    /// Springs: the ground plane z = 0 (default on).
    #[arg(long, value_enum)]
    pub ground: Option<Switch>,
}

impl SpringArgs {
    /// The flags as scenario values (they override the file's).
    fn as_scenario(&self, shared: &SimShared) -> Result<SpringScenario> {
        if shared.frame_interval.is_some() {
            voxsim_cli::usage_bail!(
                "--frame-interval applies to FEM systems; a mass-spring lattice takes --frames (4 ms apart) or --frame-every"
            );
        }
        Ok(SpringScenario {
            scheme: shared.scheme.clone(),
            dt: shared.dt_seconds()?,
            duration: shared.duration,
            frame_every: shared.frame_every,
            frames: self.frames,
            substeps: self.substeps,
            height: self.height,
            tilt_axis: self.tilt.map(|t| t.0),
            tilt_degrees: self.tilt.map(|t| t.1),
            velocity: self.velocity,
            spin: self.spin,
            gravity: self.gravity,
            damping: self.damping,
            restitution: self.restitution,
            friction: self.friction,
            ground: self.ground.map(|g| matches!(g, Switch::On)),
        })
    }
}

/// A rule broken by a flag is a usage error naming the flag; by the
/// scenario file, an error naming the file and the key.
fn explain(e: anyhow::Error, flags: &SpringScenario, file: Option<&Path>) -> anyhow::Error {
    let Some(bad) = e.downcast_ref::<InvalidValue>() else {
        return e;
    };
    if flags.is_set(bad.key) {
        let flag = match bad.key {
            "tilt_axis" | "tilt_degrees" => "--tilt".to_string(),
            key => format!("--{}", key.replace('_', "-")),
        };
        return voxsim_cli::usage_err!("{flag} {}", bad.message);
    }
    match file {
        Some(p) => anyhow::anyhow!("{}: {bad}", p.display()),
        None => e,
    }
}

/// Simulate the lattice in `shared.input` and write the trajectory.
pub fn run(shared: &SimShared, args: &SpringArgs, ctx: &Context) -> Result<()> {
    let file = shared.scenario.as_deref();
    let flags = args.as_scenario(shared)?;
    let request = match file {
        Some(p) => SpringScenario::read(p)?.overlay(&flags),
        None => flags.clone(),
    };
    let mut inputs: Vec<&Path> = vec![&shared.input];
    inputs.extend(file);
    let prov = ctx.provenance(&inputs)?;
    let mut sys = voxsim::io::springs::read(&shared.input)?;
    request
        .apply_damping(&mut sys)
        .map_err(|e| explain(e, &flags, file))?;
    let SpringRun {
        scheme,
        settings,
        placement,
        dt_limit: limit,
    } = request
        .resolve(&sys, shared.with_velocity)
        .map_err(|e| explain(e, &flags, file))?;
    let (dt, frames) = (settings.dt, settings.frames);
    let precision: Precision = shared.precision.into();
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
