//! vx-phantom: built-in stand-in data. Implements: an MRI-like muscle
//! stack standing in for the paper's anconeus data set (section 5), and the
//! chair mesh of section 4.
use std::path::PathBuf;

use anyhow::Context as _;
use clap::{Parser, Subcommand};
use voxsim::phantom;
use voxsim_cli::{self as app, CommonArgs, Context};

/// Generate the built-in phantom data (muscle slice stack or chair mesh).
#[derive(Parser, Debug)]
#[command(
    name = "vx-phantom",
    after_help = "Examples:\n  vx-phantom muscle -o slices --truth truth.h5\n  vx-phantom chair -o chair.obj",
    version,
    about,
    long_about = "Generate deterministic built-in data.\n\n\
muscle: an MRI-like stack standing in for the paper's anconeus data set (Visible Human, 71 slices of \
140x220): air, skin, subcutaneous fat, the surrounding muscle tissue (touching the target, at a close but \
different intensity), the target muscle (an elongated, tapering, slightly curved rounded-triangle prism \
from the humeral epicondyle to the ulna) and two bones (dark cortex, bright marrow), with supersampled \
partial volume, Gaussian blur, a smooth multiplicative bias field and Rician noise. Spacing 0.33 x 0.33 mm \
in-plane, 1 mm slices (field of view 46.2 x 72.6 x 71 mm; --scale S makes the voxels S times larger). \
Writes the slices as 16-bit PNGs slice_000.png ... into the output directory (intensity x 40000) and, \
with --truth, the ground truth as a voxsim/labels file (/labels = tissue, /mask = target muscle).\n\n\
chair: a chair (seat, four legs, backrest) as a closed triangle mesh in OBJ, metres, z up; at vx-voxelize's \
default --resolution 21 one voxel is one 4.5 cm design unit and the lattice has 924 nodes (the paper's \
chair: 888)."
)]
struct Args {
    #[command(subcommand)]
    what: What,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(Subcommand, Debug)]
enum What {
    /// MRI-like muscle slice stack (+ ground truth).
    Muscle {
        /// Output directory for the PNG slices (created; replaced if present).
        #[arg(short, long)]
        output: PathBuf,
        /// Also write the ground truth as a voxsim/labels file.
        #[arg(long)]
        truth: Option<PathBuf>,
        /// Rician noise sigma, in full-scale units (tissue intensities 0.02..0.88).
        #[arg(long, default_value_t = 0.03, value_parser = voxsim_cli::non_negative)]
        noise: f64,
        /// Peak-to-peak amplitude of the multiplicative bias field.
        #[arg(long, default_value_t = 0.15, value_parser = voxsim_cli::finite)]
        bias: f64,
        /// Random seed (noise and bias field).
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Voxel count reduction per axis (2 = 70x110x36; 0.5 = 280x440x142,
        /// the large test case); the object keeps its physical size.
        #[arg(long, default_value_t = 1.0, value_parser = voxsim_cli::positive)]
        scale: f64,
        /// Give the target thin parts: six sheets 0.8 mm thick reaching 6 mm
        /// out of it, three ending in tubes 1.2 mm across (thinner than
        /// vx-segment's opening, as in real scans).
        #[arg(long)]
        thin: bool,
    },
    /// Chair triangle mesh (OBJ).
    Chair {
        /// Output OBJ file.
        #[arg(short, long)]
        output: PathBuf,
    },
}

fn main() {
    app::run("vx-phantom", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let prov = ctx.provenance(&[])?;
    match args.what {
        What::Muscle {
            output,
            truth,
            noise,
            bias,
            seed,
            scale,
            thin,
        } => {
            if !(noise.is_finite() && noise >= 0.0) {
                voxsim_cli::usage_bail!("--noise: expected a non-negative number, found {noise}");
            }
            if !(bias.is_finite() && (0.0..1.0).contains(&bias)) {
                voxsim_cli::usage_bail!("--bias: expected 0 <= bias < 1, found {bias}");
            }
            if !(scale.is_finite() && (0.25..=16.0).contains(&scale)) {
                voxsim_cli::usage_bail!("--scale: expected 0.25..16, found {scale}");
            }
            let settings = phantom::MuscleSettings {
                noise,
                bias,
                seed,
                thin,
                ..phantom::MuscleSettings::scaled(scale)
            };
            let spin = ctx.spinner("phantom");
            let p = phantom::muscle(&settings);
            spin.finish_and_clear();
            let dir = voxsim::io::AtomicOutput::new(&output)?;
            std::fs::create_dir(dir.path())
                .with_context(|| format!("{}: cannot create directory", output.display()))?;
            let (nz, ny, nx) = p.truth.intensity.dim();
            for z in 0..nz {
                let s: Vec<f32> = p
                    .truth
                    .intensity
                    .index_axis(ndarray::Axis(0), z)
                    .iter()
                    .map(|v| v * phantom::PNG_SCALE)
                    .collect();
                voxsim::io::volume::write_png16(
                    &dir.path().join(format!("slice_{z:03}.png")),
                    nx,
                    ny,
                    &s,
                )
                .with_context(|| format!("{}: writing slice {z}", output.display()))?;
            }
            if let Some(t) = &truth {
                let mut labels = p.truth.clone();
                labels.intensity.mapv_inplace(|v| v * phantom::PNG_SCALE);
                voxsim::io::labels::write(t, &labels, &prov)?;
            }
            dir.commit()?;
            let sp = settings.spacing();
            let target = p.truth.mask.iter().filter(|v| **v != 0).count();
            if !ctx.common.quiet {
                println!("dims {nx},{ny},{nz}");
                println!("spacing {},{},{}", sp[0], sp[1], sp[2]);
                println!(
                    "seed {},{},{}",
                    p.seed_voxel[0], p.seed_voxel[1], p.seed_voxel[2]
                );
                println!("target_voxels {target}");
            }
        }
        What::Chair { output } => {
            let mesh = phantom::chair();
            voxsim::io::mesh::write_obj(
                &output,
                &mesh,
                &format!("voxsim chair\n{}", prov.command_line),
            )?;
        }
    }
    Ok(())
}
