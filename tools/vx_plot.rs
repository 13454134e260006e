//! vx-plot: PNG plots of a trajectory's energies, node displacements over
//! time, a modes file's spectrum, or a convergence table.
//! Implements: the result plots of the paper's sections 5-6 (responses over
//! time, natural frequencies), drawn with voxsim's own rasterizer and font.
use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::{Parser, Subcommand};
use voxsim::plot;
use voxsim_cli::{self as app, CommonArgs, Context};

/// Plot energies, displacements, spectra or convergence tables to PNG.
#[derive(Parser, Debug)]
#[command(
    name = "vx-plot",
    after_help = "Examples:\n  vx-plot -o energies.png energies trajectory.h5\n  vx-plot -o spectrum.png spectrum modes_4.h5\n  vx-plot -o tip.png displacement direct_4.h5 --set loaded --hierarchy hierarchy.h5",
    version,
    about,
    long_about = "Draw a PNG plot with axes, labels and units. Subcommands: energies TRAJECTORY \
(kinetic, strain, external work, damping loss and their balance vs time); displacement TRAJECTORY \
--nodes 1,2,3 or --set fixed|loaded --hierarchy H (a component or the magnitude vs time; the mean \
for more than 6 nodes); spectrum MODES (natural frequencies per mode, from a voxsim/modes file \
or a text file of frequencies in Hz); convergence TABLE (first column against the others, log-log; --columns picks them by header name, \
e.g. --columns level,max_rel_l2 on vx-compare --table output)."
)]
struct Args {
    #[command(subcommand)]
    what: What,
    /// Output PNG file.
    #[arg(short, long, global = true)]
    output: Option<PathBuf>,
    /// Image size WxH, pixels (160x120 to 8192x8192).
    #[arg(long, default_value = "800x500", global = true, value_parser = plot_size)]
    size: (u32, u32),
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(Subcommand, Debug)]
enum What {
    /// Energies of a trajectory vs time.
    Energies {
        /// Input voxsim/trajectory file.
        trajectory: PathBuf,
    },
    /// Displacement of nodes vs time.
    Displacement {
        /// Input voxsim/trajectory file.
        trajectory: PathBuf,
        /// Node indices, comma separated.
        #[arg(long, value_delimiter = ',')]
        nodes: Vec<u32>,
        /// A node set of the trajectory's level instead: fixed or loaded (needs --hierarchy).
        #[arg(long)]
        set: Option<String>,
        /// voxsim/hierarchy file (for --set).
        #[arg(long)]
        hierarchy: Option<PathBuf>,
        /// x, y, z or mag.
        #[arg(long, default_value = "mag")]
        component: String,
    },
    /// Natural frequencies of a modes file (or a text list of Hz values).
    Spectrum {
        /// voxsim/modes file, or a text file with one frequency (Hz) per line.
        modes: PathBuf,
    },
    /// A convergence table (text: header row, then numbers), log-log.
    Convergence {
        /// Table file (whitespace or comma separated).
        table: PathBuf,
        /// Plot only these header columns, the first as x (the others may
        /// then hold text, as vx-compare --table writes).
        #[arg(long, value_delimiter = ',', value_name = "X,Y,...")]
        columns: Vec<String>,
    },
}

fn main() {
    app::run("vx-plot", try_main)
}

fn try_main(args: Args, _ctx: &Context) -> anyhow::Result<()> {
    let Some(output) = args.output.clone() else {
        voxsim_cli::usage_bail!("--output: give the PNG file to write (-o plot.png)")
    };
    let (w, h) = args.size;
    let p = match &args.what {
        What::Energies { trajectory } => {
            plot::energies(&voxsim::io::trajectory::read(trajectory)?, w, h)?
        }
        What::Displacement {
            trajectory,
            nodes,
            set,
            hierarchy,
            component,
        } => {
            let comp = match component.as_str() {
                "x" => 0,
                "y" => 1,
                "z" => 2,
                "mag" | "magnitude" => 3,
                c => voxsim_cli::usage_bail!("--component: expected x, y, z or mag, found {c:?}"),
            };
            let traj = voxsim::io::trajectory::read(trajectory)?;
            let nodes = match (set.as_deref(), nodes.is_empty()) {
                (Some(s), true) => {
                    let Some(hp) = hierarchy else {
                        voxsim_cli::usage_bail!("--set {s}: needs --hierarchy HIERARCHY")
                    };
                    let hier = voxsim::io::hierarchy::read(hp)?;
                    let level = hier.level(traj.header.level).ok_or_else(|| {
                        anyhow::anyhow!(
                            "{}: no level {} (the trajectory's level)",
                            hp.display(),
                            traj.header.level
                        )
                    })?;
                    match s {
                        "fixed" => level.fixed_nodes.clone(),
                        "loaded" => level.loaded_nodes.clone(),
                        _ => {
                            voxsim_cli::usage_bail!("--set: expected fixed or loaded, found {s:?}")
                        }
                    }
                }
                (None, false) => nodes.clone(),
                (Some(_), false) => voxsim_cli::usage_bail!("--nodes and --set: give one of them"),
                (None, true) => voxsim_cli::usage_bail!(
                    "--nodes: give node indices (e.g. --nodes 40,41) or --set loaded --hierarchy H"
                ),
            };
            let n = traj.header.n_nodes;
            if let Some(bad) = nodes.iter().find(|&&k| k as usize >= n) {
                let given = match set.as_deref() {
                    Some(s) => format!(
                        "--set {s} (from {})",
                        hierarchy
                            .as_ref()
                            .map(|p| p.display().to_string())
                            .unwrap_or_default()
                    ),
                    None => "--nodes".into(),
                };
                bail!(
                    "{given}: node {bad} out of range: {} has {n} nodes (0..{})",
                    trajectory.display(),
                    n.saturating_sub(1)
                );
            }
            let mut p = plot::displacement(&traj, &nodes, comp, w, h)?;
            // Say which set the curve stands for, and that a large set is
            // its mean (the library names it "mean of N nodes").
            if let Some(s) = set.as_deref() {
                p.title = format!("{}, {} {s} nodes", p.title, nodes.len());
                if let [one] = p.series.as_mut_slice() {
                    if one.name.starts_with("mean of") {
                        one.name = format!("mean of the {} {s} nodes", nodes.len());
                    }
                }
            }
            p
        }
        What::Spectrum { modes } => {
            if voxsim::io::is_hdf5(modes) {
                plot::spectrum(&voxsim::io::modes::read(modes)?, w, h)?
            } else {
                let text = std::fs::read_to_string(modes)
                    .with_context(|| format!("{}: cannot read", modes.display()))?;
                let mut f = Vec::new();
                for (i, l) in text
                    .lines()
                    .enumerate()
                    .filter(|(_, l)| !l.trim().is_empty() && !l.trim().starts_with('#'))
                {
                    let v: f64 = l.trim().parse().map_err(|_| {
                        anyhow::anyhow!(
                            "{}: line {}: expected a frequency in Hz, found {:?}",
                            modes.display(),
                            i + 1,
                            l.trim()
                        )
                    })?;
                    f.push(v);
                }
                plot::spectrum_from_hz(&f, "spectrum", w, h)
                    .with_context(|| modes.display().to_string())?
            }
        }
        What::Convergence { table, columns } => {
            let text = std::fs::read_to_string(table)
                .with_context(|| format!("{}: cannot read", table.display()))?;
            plot::convergence(
                &plot::parse_table_columns(&text, &table.display().to_string(), columns)?,
                w,
                h,
            )?
        }
    };
    let img = plot::render(&p)?;
    voxsim::io::image_out::write_png(&output, &img)
}

/// WxH within the sizes a plot can be drawn at.
fn plot_size(s: &str) -> Result<(u32, u32), String> {
    let (w, h) = voxsim::render::parse_size(s).map_err(|e| e.to_string())?;
    if (160..=8192).contains(&w) && (120..=8192).contains(&h) {
        Ok((w, h))
    } else {
        Err(format!(
            "plots need 160x120 to 8192x8192 pixels, found {s:?}"
        ))
    }
}
