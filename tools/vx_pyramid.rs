//! vx-pyramid: labelled voxels to a multiresolution hexahedral hierarchy.
//! Implements: the mip-mapped hierarchical voxel mesh of the paper's
//! section 3 and Table 1 (voxel sizes 1, 2, 4, 8, 16), with node sets and
//! inter-level maps for vx-refine.
use std::path::PathBuf;

use anyhow::Context as _;
use clap::Parser;
use voxsim::pyramid::{self, PyramidSettings, Selector};
use voxsim_cli::{self as app, CommonArgs, Context};

/// Build the multiresolution voxel hierarchy (voxsim/hierarchy) of a labels file.
#[derive(Parser, Debug)]
#[command(
    name = "vx-pyramid",
    after_help = "Examples:\n  vx-pyramid labels.h5 -o hierarchy.h5\n  vx-pyramid labels.h5 -o h.h5 --levels 1,2,4 --fixed bottom:long:4mm --loaded top:long:4mm\n  vx-pyramid labels.h5 -o h.h5 --fill 0.5 --region nodes",
    version,
    about,
    long_about = "Build the multiresolution voxel hierarchy of a labelled object.\n\n\
Input: a voxsim/labels file (vx-segment, vx-voxelize, vx-phantom). Output: a voxsim/hierarchy \
file with one group /levels/<s> per level (s = voxel size in scan voxels) holding the voxels, \
hexahedral elements (VTK_HEXAHEDRON corner order), shared nodes, mean intensity, majority label, \
the fixed and loaded node sets and maps of every node into each coarser level; plus an XDMF \
sidecar (same name, .xmf) that opens every level in ParaView or VisIt.\n\n\
Method: by default a coarse voxel exists wherever any scan voxel under it is part of the \
object, so every level covers the whole object; each voxel stores the fraction of it the object \
fills (dataset fraction), by which vx-assemble scales density and Young's modulus, so every level \
has the scan's mass. --fill F keeps instead only voxels at least F full (the paper's mip-map with a \
threshold, section 3; levels then differ in volume and mass). Only the largest face-connected \
piece of the scan is kept (edge- or corner-connected pieces make the stiffness matrix singular); \
--keep-all keeps all.\n\n\
Supports and loads (--region faces, the default): --fixed and --loaded select boundary faces of \
the scan object, by their centres, once; every level inherits them. A load is a uniform traction \
over its faces: each node carries the integral of its shape function over them (dataset \
load_weights, m^2), so every level has the same resultant and moment. A node is fixed when the \
support area its shape function integrates is at least a quarter of one face of the level's \
voxels (on the scan level: every corner of a support face); where that leaves fewer than three \
non-collinear nodes the next largest are added, and a level where no three exist is an error. \
--region nodes applies the selectors to each level's nodes instead (the load then spread evenly).\n\n\
Selectors (lengths in metres or with a mm suffix): none; half-spaces such as z<0.004 or \
x>=12mm; box:X0,Y0,Z0,X1,Y1,Z1; bottom:AXIS:D and top:AXIS:D, the faces (or nodes) within D of \
the lowest/highest one along AXIS (x, y, z, or long = the principal axis of the object); A&B for \
both. A selector that selects nothing is an error.\n\n\
Reference: the paper's Table 1 (vx-info prints it for the output)."
)]
struct Args {
    /// Input voxsim/labels file.
    input: PathBuf,
    /// Output voxsim/hierarchy file (the .xmf sidecar goes next to it).
    #[arg(short, long)]
    output: PathBuf,
    /// Voxel sizes of the levels, in scan voxels.
    #[arg(
        long,
        value_delimiter = ',',
        default_value = "1,2,4,8,16",
        value_name = "S,S,..."
    )]
    levels: Vec<u32>,
    /// Keep only coarse voxels at least this fraction full, in (0, 1]
    /// (default: every voxel covering the object; needs --region nodes).
    #[arg(long, value_parser = voxsim_cli::fraction)]
    fill: Option<f64>,
    /// How --fixed and --loaded select: boundary faces of the scan
    /// inherited by every level, or each level's nodes.
    #[arg(long, value_enum, default_value_t = RegionArg::Faces)]
    region: RegionArg,
    /// Keep every piece instead of the largest face-connected one.
    #[arg(long)]
    keep_all: bool,
    /// Selector of the fixed (clamped) nodes.
    #[arg(long, default_value = pyramid::DEFAULT_FIXED, value_name = "SELECTOR")]
    fixed: String,
    /// Selector of the loaded nodes.
    #[arg(long, default_value = pyramid::DEFAULT_LOADED, value_name = "SELECTOR")]
    loaded: String,
    /// Do not write the XDMF sidecar.
    #[arg(long)]
    no_xdmf: bool,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum RegionArg {
    Faces,
    Nodes,
}

fn main() {
    app::run("vx-pyramid", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let fixed: Selector = args
        .fixed
        .parse()
        .map_err(|e| app::usage(format!("--fixed {}: {e:#}", args.fixed)))?;
    let loaded: Selector = args
        .loaded
        .parse()
        .map_err(|e| app::usage(format!("--loaded {}: {e:#}", args.loaded)))?;
    let mut sorted = args.levels.clone();
    sorted.sort_unstable();
    if let Some(w) = sorted.windows(2).find(|w| w[0] == w[1]) {
        voxsim_cli::usage_bail!("--levels: level {} is given twice", w[0]);
    }
    let settings = PyramidSettings {
        scales: args.levels.clone(),
        coarsen: match args.fill {
            Some(f) => pyramid::Coarsen::Fill(f),
            None => pyramid::Coarsen::Cover,
        },
        region: match args.region {
            RegionArg::Faces => pyramid::Region::Faces,
            RegionArg::Nodes => pyramid::Region::Nodes,
        },
        keep_all: args.keep_all,
        fixed,
        loaded,
    };
    if !args.no_xdmf && args.output.extension().is_some_and(|e| e == "xmf") {
        anyhow::bail!(
            "-o {}: the output is the HDF5 file and its .xmf sidecar is written next to it; name the output *.h5",
            args.output.display()
        );
    }
    let prov = ctx.provenance(&[&args.input])?;
    let t0 = std::time::Instant::now();
    let labels = voxsim::io::labels::read(&args.input)?;
    let t_read = t0.elapsed();

    let spinner = ctx.spinner("pyramid");
    let (hierarchy, report) =
        pyramid::build(&labels, &settings).with_context(|| format!("{}", args.input.display()))?;
    spinner.finish_and_clear();
    let t_build = t0.elapsed() - t_read;
    if report.scan_dropped > 0 {
        log::warn!(
            "dropped {} scan voxels in {} pieces not face-connected to the largest piece (--keep-all keeps them)",
            report.scan_dropped,
            report.scan_components - 1
        );
    }
    for &(s, dropped, pieces) in &report.level_dropped {
        if dropped > 0 {
            log::warn!(
                "level {s}: dropped {dropped} voxels in {} pieces not face-connected to the largest piece",
                pieces - 1
            );
        }
    }
    voxsim::io::hierarchy::write(&args.output, &hierarchy, &prov)?;
    if args.no_xdmf {
        // A sidecar of an earlier run would describe another file.
        voxsim::io::xdmf::remove_hierarchy_sidecar(&args.output)?;
    } else {
        voxsim::io::xdmf::write_hierarchy(&args.output, &hierarchy)?;
    }
    log::info!(
        "read {:.3} s, build {:.3} s, write {:.3} s",
        t_read.as_secs_f64(),
        t_build.as_secs_f64(),
        (t0.elapsed() - t_read - t_build).as_secs_f64()
    );
    // The result (the paper's Table 1) goes to stdout, as other tools'
    // results do; logs and progress stay on stderr.
    if !ctx.common.quiet {
        print!("{}", pyramid::summary_table(&hierarchy));
    }
    Ok(())
}
