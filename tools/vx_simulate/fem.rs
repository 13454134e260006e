//! FEM systems: static, direct integration and modal superposition.

use anyhow::Context as _;
use voxsim::dynamics::direct::{self, Output, Scheme};
use voxsim::dynamics::scenario::{Overrides, Scenario};
use voxsim::dynamics::solvers::{self, IterativeSettings, SolverKind};
use voxsim::dynamics::timestep;
use voxsim::dynamics::{FrameSink, LoadSet};
use voxsim::io::trajectory::TrajectoryWriter;
use voxsim::model::{Frame, Precision, StressField, TrajectoryHeader};
use voxsim_cli::Context;

use crate::{modal, Args, Method};

/// Streams frames into the trajectory writer.
struct WriterSink(TrajectoryWriter);

impl FrameSink for WriterSink {
    fn push(&mut self, frame: Frame) -> anyhow::Result<()> {
        self.0.push(&frame)
    }
}

/// The scenario file (or the default), with the flags laid over it.
fn load_scenario(args: &Args) -> anyhow::Result<Scenario> {
    let s = &args.shared;
    let base = match &s.scenario {
        Some(p) => {
            let text = std::fs::read_to_string(p)
                .with_context(|| format!("{}: cannot read scenario", p.display()))?;
            Scenario::from_toml(&text, &p.display().to_string())?
        }
        None => Scenario::default(),
    };
    let mut sc = base.with_overrides(&Overrides {
        dt: s.dt,
        duration: s.duration,
        frame_every: s.frame_every,
        frame_interval: s.frame_interval,
        force: args.force,
    })?;
    if args.alpha.is_some() {
        sc.alpha = args.alpha;
    }
    if args.beta.is_some() {
        sc.beta = args.beta;
    }
    Ok(sc)
}

/// Simulate the voxsim/system of `args` and write its trajectory.
pub fn simulate(args: &Args, ctx: &Context) -> anyhow::Result<()> {
    let s = &args.shared;
    let method = args.method.name();
    if args.method == Method::Static && args.modes.is_some() {
        voxsim_cli::usage_bail!(
            "--modes applies to --method modal and direct (found --method static)"
        );
    }
    if args.method != Method::Modal {
        for (flag, given) in [
            ("--static-correction", args.static_correction),
            ("--region", args.region),
            ("--base", args.base.is_some()),
        ] {
            if given {
                voxsim_cli::usage_bail!(
                    "{flag} applies to --method modal only (found --method {method})"
                );
            }
        }
    }
    let scheme = match (&s.scheme, args.method) {
        (None, _) => Scheme::Newmark,
        (Some(name), Method::Direct) => Scheme::parse(name)?,
        (Some(_), m) => {
            voxsim_cli::usage_bail!(
                "--scheme applies to --method direct only (found --method {})",
                m.name()
            )
        }
    };
    if args.method == Method::Modal && args.modes.is_none() {
        voxsim_cli::usage_bail!("--method modal needs --modes MODES.h5 (from vx-modes)");
    }
    let mut sc = load_scenario(args)?;
    if sc.accuracy.is_some() && args.method != Method::Static && args.modes.is_none() {
        voxsim_cli::usage_bail!(
            "dt = accuracy (--dt or the scenario) chooses the step from the modes the loads excite: give --modes MODES.h5 (vx-modes of this system), or dt in seconds"
        );
    }
    // K is read only for the direct solver; multigrid checks some of its
    // rows against the matrix-free K.
    let (mut sys, k_rows) = voxsim::io::system::read_without_stiffness(&s.input, 256)?;
    // The explicit scheme solves nothing; its stability bound reads the
    // assembled K.
    let asked = if scheme == Scheme::Central && args.method == Method::Direct {
        SolverKind::Direct
    } else {
        args.solver.kind()
    };
    let n_free = sys.ndof() - sys.fixed_dofs.len();
    let kind = if args.method == Method::Direct && asked.resolve(n_free) == SolverKind::Mg {
        // Every step solves with one matrix: auto weighs one factor for all.
        if asked == SolverKind::Auto {
            sys.stiffness = voxsim::io::system::read_stiffness(&s.input, sys.ndof())?;
        }
        asked
            .resolve_for_many_solves(&sys, voxsim::memory::available())
            .with_context(|| s.input.display().to_string())?
    } else {
        asked.resolve(n_free)
    };
    if kind == SolverKind::Mg {
        sys.stiffness = sprs::CsMat::zero((0, 0));
    } else if sys.stiffness.rows() != sys.ndof() {
        sys.stiffness = voxsim::io::system::read_stiffness(&s.input, sys.ndof())?;
    }
    let precision: Precision = s.precision.into();
    let header = TrajectoryHeader {
        level: sys.level,
        method: method.to_string(),
        scheme: match args.method {
            Method::Direct => scheme.name().to_string(),
            Method::Modal => "modal-exact".to_string(),
            Method::Static => String::new(),
        },
        n_nodes: sys.nodes.len(),
        n_elements: sys.elements.len(),
        stress_field: StressField::VonMises,
        precision,
        with_velocity: s.with_velocity,
    };
    let iterative = IterativeSettings {
        tol: args.tol,
        max_iter: args.max_iter,
        projection: args.projection,
    };
    let (free, solver) = solvers::prepare(&mut sys, kind, &k_rows, iterative, sc.alpha, sc.beta)
        .with_context(|| s.input.display().to_string())?;
    let loads = LoadSet::new(&free, &sc).with_context(|| {
        let source = s
            .scenario
            .as_ref()
            .map(|p| p.display().to_string())
            .unwrap_or_else(|| "--force".into());
        format!("{} (loads from {source})", s.input.display())
    })?;
    if sc.loads.is_empty() && sc.gravity == [0.0; 3] && sc.initial == Default::default() {
        log::warn!(
            "no loads, gravity or initial motion: the body stays at rest (give --force FX,FY,FZ)"
        );
    }
    let modes = match &args.modes {
        Some(p) => Some(modal::ModesInput::read(p, &sys, &free, &s.input)?),
        None => None,
    };
    let step = if args.method == Method::Static {
        None
    } else {
        let direct_scheme = (args.method == Method::Direct).then_some(scheme);
        let basis = modes.as_ref().map(|m| &m.basis);
        let plan = timestep::plan(
            &free,
            basis,
            &loads,
            &mut sc,
            direct_scheme,
            solver.factorizer(),
        )
        .with_context(|| match &modes {
            Some(m) => format!("{} (modes {})", s.input.display(), m.path.display()),
            None => s.input.display().to_string(),
        })?;
        print!("{}", plan.summary());
        for w in plan.warnings() {
            log::warn!("{w}");
        }
        Some(plan.report)
    };
    let frames = if args.method == Method::Static {
        1
    } else {
        sc.steps() / sc.frame_every.max(1) + 1
    };
    voxsim::io::trajectory::check_space(&s.output, &header, frames)?;
    let mut inputs: Vec<&std::path::Path> = vec![&s.input];
    for p in [&s.scenario, &args.modes, &args.base, &args.hierarchy]
        .into_iter()
        .flatten()
    {
        inputs.push(p);
    }
    let prov = ctx.provenance(&inputs)?;
    let factorizer = solver.factorizer();
    let mut writer = TrajectoryWriter::create_with(&s.output, &header, &prov, s.write_options()?)?;
    writer.set_geometry(&sys.nodes, &sys.elements)?;
    if let Some(step) = &step {
        writer.set_time_step(step)?;
    }
    let mut sink = WriterSink(writer);
    let stress_fn =
        |u: &[[f64; 3]]| voxsim::fem::element::von_mises_per_element(&sys, u.as_flattened());
    let out = Output {
        with_velocity: s.with_velocity,
        stress: &stress_fn,
    };
    let bar = ctx.spinner(&format!("{method} solve"));
    let stats = match args.method {
        Method::Static => {
            let t0 = std::time::Instant::now();
            let frame = voxsim::dynamics::static_frame(&free, &loads, factorizer, &out)
                .with_context(|| s.input.display().to_string())?;
            sink.push(frame)?;
            log::info!("static solve: {:.3} s", t0.elapsed().as_secs_f64());
            None
        }
        Method::Direct => Some(
            direct::simulate(&free, &loads, &sc, scheme, factorizer, out, &mut sink)
                .with_context(|| s.input.display().to_string())?,
        ),
        Method::Modal => {
            let modes = modes.as_ref().ok_or_else(|| {
                voxsim_cli::usage_err!("--method modal needs --modes MODES.h5 (from vx-modes)")
            })?;
            Some(modal::run(
                args, &sys, &free, modes, &loads, &sc, factorizer, out, &mut sink,
            )?)
        }
    };
    bar.finish_and_clear();
    let report = solver.report();
    if let Some(line) = report.mg_summary() {
        log::info!("{line}");
    }
    sink.0.set_solver(&report)?;
    if let Some(st) = stats {
        log::info!("{st}");
    }
    sink.0.finish()
}
