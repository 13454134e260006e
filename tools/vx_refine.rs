//! vx-refine: map a trajectory from a coarse level to a finer one.
//! Implements the paper's hierarchical scheme (sections 3 and 6): simulate
//! coarse, show fine — trilinear interpolation through the hierarchy's
//! inter-level maps, stresses recomputed on the fine level.
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use voxsim::io::trajectory::{TrajectoryReader, TrajectoryWriter};
use voxsim::model::{Precision, StressField, TrajectoryHeader};
use voxsim::refine::Refiner;
use voxsim_cli::{self as app, CommonArgs, Context};

/// Map a trajectory from a coarse level of the hierarchy to a finer level.
#[derive(Parser, Debug)]
#[command(
    name = "vx-refine",
    after_help = "Examples:\n  vx-refine direct_4.h5 --hierarchy hierarchy.h5 --to 2 -o refined_2.h5",
    version,
    about,
    long_about = "Map a voxsim/trajectory simulated at a coarse level onto a finer level of the \
same voxsim/hierarchy: every fine node takes the trilinear interpolation of the coarse element \
containing it (the nearest element, with clamped local coordinates, outside the coarse \
occupancy). Linear fields are reproduced exactly; --to the trajectory's own level copies it. \
With -v it logs the area and centroid of the loaded surface on both levels (equal when \
vx-pyramid resolved the load as faces), and it warns when the levels carry different loads. \
Per-element von Mises stresses are recomputed on the fine level (material from --system, the \
fine level's voxsim/system, else the default muscle material). Output: a trajectory at the fine \
level with its XDMF sidecar, ready for the renderer."
)]
struct Args {
    /// Input voxsim/trajectory (at a coarse level).
    input: PathBuf,
    /// The voxsim/hierarchy the trajectory's level belongs to.
    #[arg(long, value_name = "HIERARCHY")]
    hierarchy: PathBuf,
    /// Target level (voxel scale, e.g. 1 for the scan resolution).
    #[arg(long, value_name = "LEVEL")]
    to: u32,
    /// voxsim/system of the target level (materials for the stresses).
    #[arg(long, value_name = "SYSTEM")]
    system: Option<PathBuf>,
    /// Output voxsim/trajectory file.
    #[arg(short, long)]
    output: PathBuf,
    /// Stored precision (default: the input's).
    #[arg(long, value_enum)]
    precision: Option<voxsim_cli::PrecisionArg>,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-refine", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let reader = TrajectoryReader::open(&args.input)?;
    let hier = voxsim::io::hierarchy::read(&args.hierarchy)?;
    let refiner = Refiner::new(&hier, reader.header.level, args.to).with_context(|| {
        format!(
            "--to {} ({} with {})",
            args.to,
            args.input.display(),
            args.hierarchy.display()
        )
    })?;
    if refiner.n_coarse_nodes != reader.header.n_nodes {
        anyhow::bail!(
            "{}: {} nodes, but level {} of {} has {}: wrong hierarchy?",
            args.input.display(),
            reader.header.n_nodes,
            reader.header.level,
            args.hierarchy.display(),
            refiner.n_coarse_nodes
        );
    }
    let level = hier
        .level(args.to)
        .ok_or_else(|| voxsim_cli::usage_err!("--to {}: no such level", args.to))?;
    report_loads(&hier, reader.header.level, args.to);
    let stress = level_stress_fn(level, args.system.as_deref())?;
    let mut inputs: Vec<&std::path::Path> = vec![&args.input, &args.hierarchy];
    if let Some(s) = &args.system {
        inputs.push(s);
    }
    let prov = ctx.provenance(&inputs)?;
    let precision = args
        .precision
        .map(Precision::from)
        .unwrap_or(reader.header.precision);
    let header = TrajectoryHeader {
        level: args.to,
        method: "refined".to_string(),
        scheme: reader.header.scheme.clone(),
        n_nodes: level.nodes.len(),
        n_elements: level.elements.len(),
        stress_field: StressField::VonMises,
        precision,
        with_velocity: reader.header.with_velocity,
    };
    let mut writer = TrajectoryWriter::create(&args.output, &header, &prov)?;
    writer.set_geometry(&level.nodes, &level.elements)?;
    // The frames keep their times, so the coarse run's step is theirs.
    if let Some(step) = voxsim::io::trajectory::read_time_step(&args.input)? {
        writer.set_time_step(&step)?;
    }
    let bar = ctx.progress(reader.n_frames() as u64, "refine");
    for i in 0..reader.n_frames() {
        let mut frame = reader.frame(i)?;
        frame.displacement = refiner
            .map(&frame.displacement)
            .with_context(|| args.input.display().to_string())?;
        if let Some(v) = &frame.velocity {
            frame.velocity = Some(refiner.map(v)?);
        }
        frame.stress = stress(&frame.displacement);
        writer.push(&frame)?;
        bar.inc(1);
    }
    bar.finish_and_clear();
    writer.finish()
}

/// Logs the resultant of a uniform traction on the loaded surface of both
/// levels (equal when vx-pyramid resolved the load as faces), and warns
/// when the two levels carry different loads.
fn report_loads(hier: &voxsim::model::Hierarchy, from: u32, to: u32) {
    let resultant = |s: u32| hier.level(s).and_then(voxsim::pyramid::load_resultant);
    match (resultant(from), resultant(to)) {
        (Some((a0, c0)), Some((a1, c1))) => {
            let shift = (0..3).map(|i| (c0[i] - c1[i]).powi(2)).sum::<f64>().sqrt();
            let rel = (a0 - a1).abs() / a1;
            log::info!(
                "loaded surface: level {from} {a0:.6e} m^2 at ({:.6}, {:.6}, {:.6}) m, level {to} {a1:.6e} m^2 at ({:.6}, {:.6}, {:.6}) m (area differs by {rel:.1e}, centroid by {shift:.1e} m)",
                c0[0], c0[1], c0[2], c1[0], c1[1], c1[2]
            );
            if rel > 1e-9 || shift > 1e-9 * a1.sqrt() {
                log::warn!("levels {from} and {to} carry different loads (area differs by {rel:.1e}, centroid by {shift:.1e} m): the refined field answers a different problem");
            }
        }
        _ => log::info!(
            "levels {from} and {to} have node-set loads (vx-pyramid --region nodes): their resultants may differ"
        ),
    }
}

/// Per-element von Mises stress on the target level, with the materials of
/// that level's system file (zero stress, with a warning, without one).
type StressFn = Box<dyn Fn(&[[f64; 3]]) -> Vec<f64> + Sync>;

fn level_stress_fn(
    level: &voxsim::model::Level,
    system: Option<&std::path::Path>,
) -> anyhow::Result<StressFn> {
    let n_elements = level.elements.len();
    let Some(path) = system else {
        log::warn!("no --system given: stresses of the refined trajectory are set to zero");
        return Ok(Box::new(move |_u: &[[f64; 3]]| vec![0.0; n_elements]));
    };
    let sys = voxsim::io::system::read(path)?;
    if sys.nodes.len() != level.nodes.len() || sys.elements.len() != n_elements {
        anyhow::bail!(
            "{}: {} nodes / {} elements, but level {} of the hierarchy has {} / {}: give the system of level {}",
            path.display(),
            sys.nodes.len(),
            sys.elements.len(),
            level.scale,
            level.nodes.len(),
            n_elements,
            level.scale
        );
    }
    Ok(Box::new(move |u: &[[f64; 3]]| {
        voxsim::fem::element::von_mises_per_element(&sys, u.as_flattened())
    }))
}
