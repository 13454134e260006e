//! vx-info: show what a voxsim file holds and how it was made.
//! Implements: the data contract of docs/formats.md; provenance display in
//! the manner of MRtrix3's command_history.
use std::path::PathBuf;

use clap::Parser;
use voxsim::io::{inspect, summary};
use voxsim_cli::{self as app, CommonArgs, Context};

/// Show schema, provenance history and every dataset of voxsim files.
#[derive(Parser, Debug)]
#[command(
    name = "vx-info",
    version,
    about,
    long_about = "Show what voxsim HDF5 files hold: schema and version, the provenance \
history (every command that led to the file), the inputs with their SHA-256, every \
dataset with shape, dtype, units and min/max/mean, and a schema-specific summary \
(the paper's Table 1 for a hierarchy, frequencies for modes, frame count for a \
trajectory, spring counts for a lattice).\n\nInputs: any voxsim file(s). Output: text \
on stdout, or JSON with --json (the summary as numbers: per schema an object with \
counts, sizes in SI units, frequencies, residuals, materials).\n\nExamples:\n  vx-info \
out/muscle/hierarchy.h5\n  vx-info --json out/muscle/modes_4.h5 | python3 -c 'import json,sys; \
print(json.load(sys.stdin)[\"summary\"][\"frequencies_hz\"])'"
)]
struct Args {
    /// Files to describe.
    #[arg(required = true)]
    files: Vec<PathBuf>,
    /// Machine-readable JSON on stdout.
    #[arg(long)]
    json: bool,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-info", try_main)
}

fn try_main(args: Args, _ctx: &Context) -> anyhow::Result<()> {
    let mut reports = Vec::new();
    for f in &args.files {
        let report = inspect::describe(f)?;
        let extra = match &report.schema {
            Some(s) => summary::summary(f, s)?,
            None => None,
        };
        reports.push((report, extra));
    }
    if args.json {
        let list: Vec<serde_json::Value> = reports
            .iter()
            .map(|(r, s)| {
                let mut v = serde_json::to_value(r).unwrap_or_default();
                if let (Some(obj), Some(s)) = (v.as_object_mut(), s) {
                    obj.insert("summary".into(), s.data.clone());
                }
                v
            })
            .collect();
        let out = if list.len() == 1 {
            list[0].clone()
        } else {
            serde_json::Value::Array(list)
        };
        println!("{}", serde_json::to_string_pretty(&out)?);
    } else {
        for (i, (r, s)) in reports.iter().enumerate() {
            if i > 0 {
                println!();
            }
            print!("{}", r.to_text());
            if let Some(s) = s {
                println!("summary:");
                print!("{}", s.text);
            }
        }
    }
    Ok(())
}
