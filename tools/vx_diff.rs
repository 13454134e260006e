//! vx-diff: compare two voxsim files within tolerances (golden-file tests).
//! Implements: dataset-by-dataset comparison in the manner of MRtrix3's
//! testing_diff_image, ignoring provenance attributes.
//!
//! Exit status: 0 equal within tolerance, 1 different, 2 error.
use std::path::PathBuf;

use clap::Parser;
use voxsim::io::inspect;

/// Compare two voxsim files of the same schema within tolerances.
#[derive(Parser, Debug)]
#[command(
    name = "vx-diff",
    version,
    about,
    long_about = "Compare two voxsim HDF5 files of the same schema dataset by dataset (and \
their non-provenance attributes). Values a, b are equal when |a - b| <= ABS + REL * |b|. \
Provenance (creator, command_line, created, inputs, history) is ignored.\n\nExit status: 0 \
when equal within tolerance, 1 when they differ (the first differing datasets are printed \
with max abs difference, max rel (the smallest --rel that would pass with the --abs given: \
max (|a - b| - abs) / |b|) and the flat index of the first failing value), 2 on error. \
A value is equal when |a - b| <= abs + rel |b|, b from the second file.",
    after_help = "Examples:\n  vx-diff out/static.h5 fixtures/golden/static.h5 --abs 1e-12 --rel 1e-6\n  vx-diff a.h5 b.h5 --nan-equal -q"
)]
struct Args {
    /// First file (e.g. the new output).
    a: PathBuf,
    /// Second file (e.g. the golden file).
    b: PathBuf,
    /// Absolute tolerance.
    #[arg(long = "abs", default_value_t = 0.0, value_parser = voxsim_cli::non_negative)]
    abs: f64,
    /// Relative tolerance (relative to the second file's value).
    #[arg(long = "rel", default_value_t = 0.0, value_parser = voxsim_cli::non_negative)]
    rel: f64,
    /// Count NaN against NaN as equal (NaN against a number always differs).
    #[arg(long)]
    nan_equal: bool,
    /// Print nothing; only the exit status tells.
    #[arg(short, long)]
    quiet: bool,
    /// How many differences to print at most.
    #[arg(long, default_value_t = 10)]
    max_report: usize,
}

fn main() {
    let args = Args::parse();
    match inspect::diff(
        &args.a,
        &args.b,
        inspect::Tolerance {
            abs: args.abs,
            rel: args.rel,
            nan_equal: args.nan_equal,
        },
    ) {
        Err(e) => {
            eprintln!(
                "vx-diff: error: {}",
                format!("{e:#}")
                    .split_whitespace()
                    .collect::<Vec<_>>()
                    .join(" ")
            );
            std::process::exit(2);
        }
        Ok(report) if report.differences.is_empty() => {
            if !args.quiet {
                println!(
                    "equal: {} datasets within abs {} rel {}",
                    report.compared, args.abs, args.rel
                );
            }
            std::process::exit(0);
        }
        Ok(report) => {
            if !args.quiet {
                println!(
                    "differ: {} of {} datasets/attributes",
                    report.differences.len(),
                    report.compared
                );
                for d in report.differences.iter().take(args.max_report) {
                    match (d.max_abs, d.max_rel) {
                        (Some(a), Some(r)) => println!(
                            "  {}: {} (max abs {a:.3e}, max rel {r:.3e})",
                            d.name, d.what
                        ),
                        _ => println!("  {}: {}", d.name, d.what),
                    }
                }
            }
            std::process::exit(1);
        }
    }
}
