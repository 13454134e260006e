//! vx-voxelize: triangle mesh to voxels. Implements: the voxelized models
//! of the paper (section 4, the chair); inside test by ray parity voted
//! over the three axis directions (robust to small holes and flipped
//! triangles, cf. Nooruddin & Turk 2003).
use std::path::PathBuf;

use clap::Parser;
use voxsim::voxelize::{self, Grid};
use voxsim_cli::{self as app, CommonArgs, Context};

/// Voxelize an OBJ, STL or PLY triangle mesh into a voxsim/labels file.
#[derive(Parser, Debug)]
#[command(
    name = "vx-voxelize",
    after_help = "Examples:\n  vx-voxelize chair.obj -o labels.h5 --resolution 21",
    version,
    about,
    long_about = "Voxelize a triangle mesh (OBJ, STL ASCII/binary, or PLY ASCII/binary; coordinates in metres times --unit) into \
a voxsim/labels file: /mask = 1 where the voxel centre is inside, /labels = /mask, /intensity = 1 inside.\n\n\
The grid is cubic: --voxel-size H metres, or --resolution N voxels along the longest side of the bounding \
box (default 21, at which vx-phantom's chair is one voxel per design unit, 924 nodes), with one voxel of \
padding around the bounding box. Inside test: ray parity along x, y and z through every voxel centre, \
voted 2 of 3, so closed meshes come out exactly and small holes or inconsistent orientation only affect \
single rays."
)]
struct Args {
    /// Input mesh (.obj, .stl or .ply).
    input: PathBuf,
    /// Output voxsim/labels file.
    #[arg(short, long)]
    output: PathBuf,
    /// Voxels along the longest side of the bounding box.
    #[arg(long, conflicts_with = "voxel_size")]
    resolution: Option<usize>,
    /// Voxel edge length in metres.
    #[arg(long, value_parser = voxsim_cli::positive)]
    voxel_size: Option<f64>,
    /// Factor from file units to metres (e.g. 0.001 for millimetres).
    #[arg(long, default_value_t = 1.0, value_parser = voxsim_cli::positive)]
    unit: f64,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-voxelize", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    if !(args.unit.is_finite() && args.unit > 0.0) {
        voxsim_cli::usage_bail!("--unit: expected a positive factor, found {}", args.unit);
    }
    let grid = match (args.resolution, args.voxel_size) {
        (_, Some(h)) => Grid::VoxelSize(h),
        (Some(n), None) => Grid::Resolution(n),
        (None, None) => Grid::Resolution(voxsim::phantom::CHAIR_RESOLUTION),
    };
    let prov = ctx.provenance(&[&args.input])?;
    let mesh = voxsim::io::mesh::read(&args.input, args.unit)?;
    let labels =
        voxelize::voxelize(&mesh, grid).map_err(|e| e.context(args.input.display().to_string()))?;
    voxsim::io::labels::write(&args.output, &labels, &prov)?;
    if !ctx.common.quiet {
        let [nx, ny, nz] = labels.dims_xyz();
        let voxels = labels.mask.iter().filter(|v| **v != 0).count();
        println!("grid {nx},{ny},{nz}");
        println!("voxel_size {}", labels.spacing[0]);
        println!("voxels {voxels}");
        println!("nodes {}", voxelize::corner_count(&labels.mask));
        println!("mesh_volume {:.6e}", voxelize::mesh_volume(&mesh));
        println!(
            "voxel_volume {:.6e}",
            voxels as f64 * labels.spacing.iter().product::<f64>()
        );
    }
    Ok(())
}
