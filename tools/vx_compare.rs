//! vx-compare: compare trajectories at the same level. Implements the
//! paper's claim check (section 6): a fine deformation predicted from a
//! coarse one (vx-refine) against one simulated at the fine level.
use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::Parser;
use voxsim::compare::{compare, format_table, TableRow};
use voxsim_cli::{self as app, CommonArgs, Context};

/// Compare trajectories: per-frame relative L2 and max displacement error,
/// dominant frequency and peak time.
#[derive(Parser, Debug)]
#[command(
    name = "vx-compare",
    after_help = "Examples:\n  vx-compare out/muscle/direct_2.h5 out/muscle/refined_2.h5 --table\n  vx-compare ref.h5 a.h5 b.h5 --json errors.json\n  vx-compare static_s1.h5 static_s16.h5 static_s8.h5 --hierarchy hierarchy.h5 --table",
    version,
    about,
    long_about = "Compare one or more candidate voxsim/trajectory files against a reference at the \
same level (same node count; map coarse results with vx-refine first). Prints, per frame, the \
L2 error ||a(t)-b(t)|| relative to the reference's peak norm max_t ||b(t)|| (so a frame where \
the reference is at rest reads on the same scale, not as infinity) and the largest nodal \
displacement error, then the dominant \
frequency and peak time of the reference's largest-moving DOF in each trajectory. With --table, \
one summary row per candidate (a convergence table over levels), with each candidate's own \
final strain energy and, where its level has load weights (vx-pyramid --region faces), the loaded \
surface's mean displacement |sum w u| / sum w. With --hierarchy, candidates at coarser levels are \
mapped to the reference's level first, as vx-refine does. Reference frames are interpolated \
linearly in time where the frame times differ."
)]
struct Args {
    /// Reference voxsim/trajectory (e.g. simulated at the fine level).
    reference: PathBuf,
    /// Candidate trajectories (e.g. refined from coarser levels).
    #[arg(required = true)]
    candidates: Vec<PathBuf>,
    /// Print one summary row per candidate instead of per-frame errors.
    #[arg(long)]
    table: bool,
    /// The voxsim/hierarchy of the levels: candidates at coarser levels are
    /// refined to the reference's level; adds the loaded-surface mean.
    #[arg(long, value_name = "H")]
    hierarchy: Option<PathBuf>,
    /// Also write the results as JSON to this file.
    #[arg(long, value_name = "FILE")]
    json: Option<PathBuf>,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-compare", try_main)
}

fn try_main(args: Args, _ctx: &Context) -> anyhow::Result<()> {
    let reference = voxsim::io::trajectory::read(&args.reference)?;
    let hierarchy = match &args.hierarchy {
        Some(h) => Some(voxsim::io::hierarchy::read(h)?),
        None => None,
    };
    // A run whose step dominates its error compares time steps, not models.
    for path in std::iter::once(&args.reference).chain(&args.candidates) {
        let step = voxsim::io::trajectory::read_time_step(path)?;
        if let Some(e) = step.and_then(|s| s.error_estimate).filter(|&e| e > 0.05) {
            log::warn!(
                "{}: its scheme's estimated time-discretization error is {:.0} % (time_step_error_estimate): differences up to that size measure the time step, not the model",
                path.display(),
                100.0 * e
            );
        }
    }
    let mut rows = Vec::new();
    for path in &args.candidates {
        let mut cand = voxsim::io::trajectory::read(path)?;
        let level = cand.header.level;
        let last = cand.frames.last();
        let strain = last.map_or(0.0, |f| f.energy.strain);
        let own_level = hierarchy.as_ref().and_then(|h| h.level(level));
        let loaded_mean = match (own_level, last) {
            (Some(l), Some(f)) if l.nodes.len() == f.displacement.len() => {
                voxsim::compare::loaded_mean(l, &f.displacement)
            }
            _ => None,
        };
        if let (Some(h), true) = (&hierarchy, level != reference.header.level) {
            let to = reference.header.level;
            let refiner = voxsim::refine::Refiner::new(h, level, to).with_context(|| {
                format!(
                    "{}: level {level} to the reference's level {to}",
                    path.display()
                )
            })?;
            for f in &mut cand.frames {
                f.displacement = refiner.map(&f.displacement)?;
                f.velocity = None;
            }
            cand.header.n_nodes = refiner.n_fine_nodes;
        }
        let comparison = compare(&cand, &reference)
            .with_context(|| format!("{} against {}", path.display(), args.reference.display()))?;
        let label = path
            .file_stem()
            .map(|s| s.to_string_lossy().to_string())
            .unwrap_or_default();
        rows.push(TableRow {
            label,
            level,
            comparison,
            strain,
            loaded_mean,
        });
    }
    if rows.len() > 1 && !args.table {
        bail!("several candidates need --table (one summary row per candidate)");
    }
    let mut text = String::new();
    if args.table {
        text.push_str(&format_table(&rows));
    } else if let Some(r) = rows.first() {
        let c = &r.comparison;
        text.push_str("time_s\trel_l2\tmax_error_m\n");
        for f in &c.frames {
            text.push_str(&format!(
                "{:.6}\t{:.4e}\t{:.4e}\n",
                f.time, f.rel_l2, f.max_error
            ));
        }
        text.push_str(&format!(
            "max rel_l2 {:.4e}, max error {:.4e} m; probe node {} component {}: \
             frequency {:.4} Hz (reference {:.4} Hz), peak at {:.4} s (reference {:.4} s)\n",
            c.max_rel_l2(),
            c.max_error(),
            c.probe.0,
            ["x", "y", "z"][c.probe.1],
            c.frequency.0,
            c.frequency.1,
            c.peak_time.0,
            c.peak_time.1
        ));
    }
    print!("{text}");
    if let Some(json) = &args.json {
        let items: Vec<serde_json::Value> = rows
            .iter()
            .map(|r| {
                let c = &r.comparison;
                serde_json::json!({
                    "candidate": r.label,
                    "level": r.level,
                    "strain_j": r.strain,
                    "loaded_mean_m": r.loaded_mean,
                    "max_rel_l2": finite(c.max_rel_l2()),
                    "max_error_m": c.max_error(),
                    "frequency_hz": c.frequency.0,
                    "reference_frequency_hz": c.frequency.1,
                    "peak_time_s": c.peak_time.0,
                    "reference_peak_time_s": c.peak_time.1,
                    "frames": c.frames.iter().map(|f| serde_json::json!({
                        "time_s": f.time, "rel_l2": finite(f.rel_l2), "max_error_m": f.max_error
                    })).collect::<Vec<_>>(),
                })
            })
            .collect();
        let doc = serde_json::json!({ "reference": args.reference.display().to_string(), "candidates": items });
        let guard = voxsim::io::AtomicOutput::new(json)?;
        std::fs::write(guard.path(), serde_json::to_string_pretty(&doc)? + "\n")
            .with_context(|| format!("{}: cannot write", json.display()))?;
        guard.commit()?;
    }
    Ok(())
}

/// JSON has no infinity: a relative error against a zero reference is null.
fn finite(x: f64) -> serde_json::Value {
    if x.is_finite() {
        serde_json::json!(x)
    } else {
        serde_json::Value::Null
    }
}
