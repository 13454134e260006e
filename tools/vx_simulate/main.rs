//! vx-simulate: dynamic (and static) response of a voxel model. Implements
//! the paper's section 5: direct integration (eqs. 15-18, plus Newmark and
//! central difference), modal superposition (eqs. 20-25) with local
//! deformation, Stern's muscle force (eq. 26); and section 4 for
//! mass-spring lattices (springs module).
use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::Parser;
use voxsim::dynamics::direct::{self, Output, Scheme};
use voxsim::dynamics::modal::{self, ModalBasis, ModalSettings};
use voxsim::dynamics::scenario::{Overrides, Scenario};
use voxsim::dynamics::solvers::{self, IterativeSettings, SolverKind};
use voxsim::dynamics::{FrameSink, LoadSet};
use voxsim::io::trajectory::TrajectoryWriter;
use voxsim::model::{
    Energy, FemSystem, Frame, Precision, StressField, Trajectory, TrajectoryHeader,
};
use voxsim_cli::{self as app, CommonArgs, Context};

mod shared;
mod springs;

use shared::SimShared;

/// Simulate a voxsim/system (FEM) or voxsim/springs (mass-spring) model.
#[derive(Parser, Debug)]
#[command(
    name = "vx-simulate",
    after_help = "Examples:\n  vx-simulate system_4.h5 --method static --force 0,0,1000 -o static_1000N.h5\n  vx-simulate system_4.h5 --method direct --force 0,0,1000 --duration 0.21 -o direct_4.h5\n  vx-simulate system_4.h5 --method modal --modes modes_4.h5 --scenario muscle.toml -o m.h5\n  vx-simulate springs.h5 --height 0.3 --tilt 1,1,0,20 -o drop.h5",
    version,
    about,
    long_about = "Simulate the response of an assembled model and write a voxsim/trajectory \
(with an XDMF sidecar for ParaView).\n\n\
FEM systems (voxsim/system): --method static solves K u = f (one frame); --method direct \
integrates M x'' + C x' + K x = f(t) with one factorization (--scheme newmark: average \
acceleration, the default; seed: the paper's eqs. 15-18; central: explicit, refuses a dt above \
its stability limit); --method modal superposes the modes of --modes (closed form for step \
loads from rest, exact piecewise-linear recurrence otherwise; --static-correction adds the \
truncated modes' static part; region modes animate only their region on top of --base).\n\n\
Loads: --force FX,FY,FZ is a step of that total force (N) on the loaded nodes from t = 0; a \
--scenario TOML file gives ramps, sinusoids, tables, Stern's muscle force, gravity, damping and \
initial conditions (docs/formats.md). Flags override the file.\n\n\
Linear solves (static, Newmark, seed, the modal static correction): --solver direct factors with a \
sparse Cholesky (refused when the factor would not fit in memory); --solver mg runs conjugate \
gradients preconditioned by a geometric multigrid V-cycle over the voxel lattice, matrix-free, to \
--tol (relative residual); auto picks mg above 100,000 free DOFs (docs/dynamics.md)."
)]
struct Args {
    #[command(flatten)]
    shared: SimShared,
    /// Solution method for FEM systems.
    #[arg(long, value_enum, default_value_t = Method::Direct)]
    method: Method,
    /// Step load: total force (N) on the loaded nodes from t = 0; replaces
    /// the scenario's loads.
    #[arg(long, value_name = "FX,FY,FZ", allow_hyphen_values = true, value_parser = voxsim_cli::vec3)]
    force: Option<[f64; 3]>,
    /// voxsim/modes file for --method modal.
    #[arg(long, value_name = "MODES")]
    modes: Option<PathBuf>,
    /// Add the mode-acceleration static correction for truncated modes.
    #[arg(long)]
    static_correction: bool,
    /// Local deformation: the modes must live on a region of the mesh; only
    /// the region moves by modal superposition, the rest follows --base.
    #[arg(long)]
    region: bool,
    /// Global trajectory (same level, or coarser with --hierarchy) under
    /// the local modal deformation.
    #[arg(long, value_name = "TRAJECTORY")]
    base: Option<PathBuf>,
    /// Hierarchy file, to map a coarser --base onto this system's level.
    #[arg(long, value_name = "HIERARCHY")]
    hierarchy: Option<PathBuf>,
    /// Rayleigh damping alpha (1/s), overriding the system and scenario.
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    alpha: Option<f64>,
    /// Rayleigh damping beta (s), overriding the system and scenario.
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    beta: Option<f64>,
    /// Linear solver of the implicit FEM solves: sparse Cholesky (direct),
    /// multigrid-preconditioned CG on the voxel hierarchy (mg, matrix-free),
    /// or mg above 100,000 free DOFs and direct below (auto); for direct
    /// integration auto keeps the sparse Cholesky above 100,000 too when its
    /// factor fits in half the available memory (one factor serves every
    /// step, faster there than a PCG solve per step).
    #[arg(long, value_enum, default_value_t = SolverArg::Auto)]
    solver: SolverArg,
    /// mg: relative residual ||b - A x|| / ||b|| each solve must reach.
    #[arg(long, default_value_t = 1e-8, value_parser = voxsim_cli::positive)]
    tol: f64,
    /// mg: most PCG iterations per solve.
    #[arg(long, default_value_t = 500)]
    max_iter: usize,
    /// mg, direct integration: earlier solutions kept to start each step's
    /// solve from their best combination (Fischer 1998); 0 turns it off.
    /// Default 48, fewer where they would take more than 512 MiB.
    #[arg(long)]
    projection: Option<usize>,
    #[command(
        flatten,
        next_help_heading = "Mass-spring options (voxsim/springs input)"
    )]
    springs: springs::SpringArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum Method {
    Static,
    Direct,
    Modal,
}

impl Method {
    fn name(self) -> &'static str {
        match self {
            Method::Static => "static",
            Method::Direct => "direct",
            Method::Modal => "modal",
        }
    }
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum SolverArg {
    Direct,
    Mg,
    Auto,
}

impl SolverArg {
    fn kind(self) -> SolverKind {
        match self {
            SolverArg::Direct => SolverKind::Direct,
            SolverArg::Mg => SolverKind::Mg,
            SolverArg::Auto => SolverKind::Auto,
        }
    }
}

fn main() {
    app::run("vx-simulate", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let input = &args.shared.input;
    let schema = voxsim::io::open_any(input)?.schema.unwrap_or_default();
    match schema.as_str() {
        "voxsim/system" => simulate_fem(&args, ctx),
        "voxsim/springs" => springs::run(&args.shared, &args.springs, ctx),
        "" => bail!(
            "{}: root attribute schema: missing (not a voxsim file)",
            input.display()
        ),
        other => bail!(
            "{}: schema {other} cannot be simulated: expected voxsim/system or voxsim/springs",
            input.display()
        ),
    }
}

/// Streams frames into the trajectory writer.
struct WriterSink(TrajectoryWriter);

impl FrameSink for WriterSink {
    fn push(&mut self, frame: Frame) -> anyhow::Result<()> {
        self.0.push(&frame)
    }
}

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
        force: args.force,
    })?;
    for (name, v) in [("--alpha", args.alpha), ("--beta", args.beta)] {
        if let Some(v) = v {
            if !(v.is_finite() && v >= 0.0) {
                voxsim_cli::usage_bail!("{name} {v}: expected a non-negative number");
            }
        }
    }
    if args.alpha.is_some() {
        sc.alpha = args.alpha;
    }
    if args.beta.is_some() {
        sc.beta = args.beta;
    }
    Ok(sc)
}

fn simulate_fem(args: &Args, ctx: &Context) -> anyhow::Result<()> {
    let s = &args.shared;
    let method = args.method.name();
    if method != "modal" {
        for (flag, given) in [
            ("--modes", args.modes.is_some()),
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
    let scheme = match (&s.scheme, method) {
        (None, _) => Scheme::Newmark,
        (Some(name), "direct") => Scheme::parse(name)?,
        (Some(_), m) => {
            voxsim_cli::usage_bail!("--scheme applies to --method direct only (found --method {m})")
        }
    };
    if method == "modal" && args.modes.is_none() {
        voxsim_cli::usage_bail!("--method modal needs --modes MODES.h5 (from vx-modes)");
    }
    let sc = load_scenario(args)?;
    // K is read only for the direct solver; multigrid checks some of its
    // rows against the matrix-free K.
    let (mut sys, k_rows) = voxsim::io::system::read_without_stiffness(&s.input, 256)?;
    // The explicit scheme solves nothing; its stability bound reads the
    // assembled K.
    let asked = if scheme == Scheme::Central && method == "direct" {
        SolverKind::Direct
    } else {
        args.solver.kind()
    };
    let n_free = sys.ndof() - sys.fixed_dofs.len();
    let kind = if method == "direct" && asked.resolve(n_free) == SolverKind::Mg {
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
        scheme: match method {
            "direct" => scheme.name().to_string(),
            "modal" => "modal-exact".to_string(),
            _ => String::new(),
        },
        n_nodes: sys.nodes.len(),
        n_elements: sys.elements.len(),
        stress_field: StressField::VonMises,
        precision,
        with_velocity: s.with_velocity,
    };
    let frames = if method == "static" {
        1
    } else {
        sc.steps() / sc.frame_every.max(1) + 1
    };
    voxsim::io::trajectory::check_space(&s.output, &header, frames)?;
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
    let mut sink = WriterSink(writer);
    let stress_fn =
        |u: &[[f64; 3]]| voxsim::fem::element::von_mises_per_element(&sys, u.as_flattened());
    let out = Output {
        with_velocity: s.with_velocity,
        stress: &stress_fn,
    };
    let bar = ctx.spinner(&format!("{method} solve"));
    let stats = match method {
        "static" => {
            let t0 = std::time::Instant::now();
            let u = voxsim::dynamics::static_solve(&free, &loads, 0.0, factorizer)
                .with_context(|| s.input.display().to_string())?;
            let mut scratch = vec![0.0; free.n()];
            let strain = free.strain(&u, &mut scratch);
            let displacement = free.expand(&u);
            let stress = stress_fn(&displacement);
            let velocity = s.with_velocity.then(|| vec![[0.0; 3]; sys.nodes.len()]);
            // A quasi-static load does work equal to the strain energy.
            let energy = Energy {
                strain,
                external_work: strain,
                ..Default::default()
            };
            sink.push(Frame {
                time: 0.0,
                displacement,
                velocity,
                stress,
                energy,
            })?;
            log::info!("static solve: {:.3} s", t0.elapsed().as_secs_f64());
            None
        }
        "direct" => Some(
            direct::simulate(&free, &loads, &sc, scheme, factorizer, out, &mut sink)
                .with_context(|| s.input.display().to_string())?,
        ),
        _ => {
            let modes_path = args.modes.as_ref().ok_or_else(|| {
                voxsim_cli::usage_err!("--method modal needs --modes MODES.h5 (from vx-modes)")
            })?;
            let modes = voxsim::io::modes::read(modes_path)?;
            if args.region && modes.region_nodes.is_none() {
                voxsim_cli::usage_bail!(
                    "--region: {} holds modes of the whole mesh; compute region modes with vx-modes --region",
                    modes_path.display()
                );
            }
            if modes.level != sys.level {
                bail!(
                    "{}: modes of level {}, but {} is level {}",
                    modes_path.display(),
                    modes.level,
                    s.input.display(),
                    sys.level
                );
            }
            let basis =
                ModalBasis::new(&modes, &free).with_context(|| modes_path.display().to_string())?;
            let base_traj = match &args.base {
                Some(p) => Some(load_base(p, &sys, args.hierarchy.as_ref())?),
                None => None,
            };
            let base_fn = base_traj
                .as_ref()
                .map(|t| move |time: f64| modal::interpolate_frames(t, time));
            let settings = ModalSettings {
                static_correction: args.static_correction,
                force_recurrence: false,
            };
            Some(
                modal::simulate(
                    &free,
                    &basis,
                    &loads,
                    &sc,
                    settings,
                    factorizer,
                    base_fn
                        .as_ref()
                        .map(|f| f as &(dyn Fn(f64) -> Vec<[f64; 3]> + Sync)),
                    out,
                    &mut sink,
                )
                .with_context(|| s.input.display().to_string())?,
            )
        }
    };
    bar.finish_and_clear();
    let report = solver.report();
    if report.method == "mg" {
        log::info!(
            "mg: {} solves, {} PCG iterations (at most {} in one), largest relative residual {:.2e}; setup {:.3} s, solves {:.3} s",
            report.solves,
            report.iterations,
            report.max_iterations,
            report.residual,
            report.setup_seconds,
            report.seconds
        );
    }
    sink.0.set_solver(&report)?;
    if let Some(st) = stats {
        log::info!(
            "{} steps, {} frames: setup {:.3} s, steps {:.3} s ({:.3e} s/step), frames {:.3} s ({:.3e} s/frame){}",
            st.steps,
            st.frames,
            st.setup_seconds,
            st.step_seconds,
            st.step_seconds / st.steps.max(1) as f64,
            st.frame_seconds,
            st.frame_seconds / st.frames.max(1) as f64,
            st.stable_dt.map(|d| format!(", stable dt {d:.3e} s")).unwrap_or_default()
        );
    }
    sink.0.finish()
}

/// The --base trajectory at this system's level (refined through the
/// hierarchy when it is coarser).
fn load_base(
    path: &std::path::Path,
    sys: &FemSystem,
    hierarchy: Option<&PathBuf>,
) -> anyhow::Result<Trajectory> {
    let mut t = voxsim::io::trajectory::read(path)?;
    if t.header.level == sys.level {
        if t.header.n_nodes != sys.nodes.len() {
            bail!(
                "{}: {} nodes, the system has {}",
                path.display(),
                t.header.n_nodes,
                sys.nodes.len()
            );
        }
        return Ok(t);
    }
    let h = hierarchy.ok_or_else(|| {
        voxsim_cli::usage_err!(
            "--base {} is level {} but the system is level {}: give --hierarchy to map it",
            path.display(),
            t.header.level,
            sys.level
        )
    })?;
    let hier = voxsim::io::hierarchy::read(h)?;
    let r = voxsim::refine::Refiner::new(&hier, t.header.level, sys.level)
        .with_context(|| h.display().to_string())?;
    if r.n_fine_nodes != sys.nodes.len() {
        bail!(
            "{}: level {} has {} nodes, the system {}",
            h.display(),
            sys.level,
            r.n_fine_nodes,
            sys.nodes.len()
        );
    }
    for f in &mut t.frames {
        f.displacement = r
            .map(&f.displacement)
            .with_context(|| path.display().to_string())?;
    }
    t.header.n_nodes = sys.nodes.len();
    t.header.level = sys.level;
    Ok(t)
}
