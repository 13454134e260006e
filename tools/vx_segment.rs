//! vx-segment: scanned slices to a labelled voxel object. Implements: the
//! paper's segmentation (section 5.1): wavelet-filtered histogram
//! thresholds + fuzzy c-means (Bezdek 1981; spatial term after Chuang et
//! al. 2006), object selection, morphology, 26-connected component, hole
//! filling; multi-Otsu (Liao et al. 2001) and manual thresholds as baselines.
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail};
use clap::{Parser, ValueEnum};
use voxsim::segment::{self, BiasMode, Method, Opening, Selection, SpatialWeights};
use voxsim_cli::input::{self, VolumeArgs};
use voxsim_cli::{self as app, CommonArgs, Context};

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
enum MethodArg {
    Fcm,
    Otsu,
    Threshold,
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
enum BiasArg {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
enum WeightsArg {
    Edge,
    Box,
}

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
enum OpeningArg {
    Reconstruct,
    Plain,
}

/// Segment a scanned volume into classes and one target object.
#[derive(Parser, Debug)]
#[command(
    name = "vx-segment",
    after_help = "Examples:\n  vx-segment slices -o labels.h5 --spacing 0.00033,0.00033,0.001 --seed 64,121,35\n  vx-segment scan.raw --raw --dims 256,256,128 --dtype u16 --spacing 1e-3,1e-3,1e-3 -o labels.h5",
    version,
    about,
    long_about = "Segment a scanned volume into a voxsim/labels file.\n\n\
Input: a DICOM series (a directory of single-frame files, sorted by ImagePositionPatient along the \
slice normal; --series UID where it holds several) or one multi-frame DICOM file; NIfTI-1 or -2 \
(.nii, .nii.gz, .hdr/.img; orientation from the sform, else the qform); NRRD (.nrrd, .nhdr); a \
directory of 8/16-bit PNG or TIFF slices, a glob pattern (e.g. 'slices/s*.png', quoted) or the slice \
files themselves (natural order); or a raw volume with --raw --dims --dtype --endian. Voxel values are \
the file's physical values (rescale slope and intercept applied). Spacing and the voxel-to-world \
orientation come from the file; --spacing (metres) is needed where it records none, and overrides it \
with a warning. The orientation is stored as the affine attribute (RAS metres; the grid frame where the \
file has none).\n\n\
Method fcm (default, the paper's section 5.1): the intensity histogram is filtered by the a trous wavelet \
transform at several scales; thresholds are the valleys that persist from the coarse scale down to the fine \
one, and give the class count unless --classes is set (when the histogram of the 3x3x3 local means holds \
more persistent valleys, as when noise has blurred a small class into a shoulder of a larger one, its \
valleys are used: averaging divides the noise by about 5 and keeps the class means). Real scans often \
show no valley between tissues (a CSF ramp into the grey-matter peak), so the automatic count is at least \
Otsu's: starting from 2, a class more is counted while it at least halves the within-class variance that \
the multi-Otsu partition leaves and every class holds 1 % of the voxels (at most 8); when that count is \
larger, its multi-Otsu thresholds are used. The histogram spans the intensities up to the 99.9th percentile \
when the few brighter voxels above it would otherwise take more than a third of its range. Fuzzy c-means \
(m = 2) initialised from those thresholds gives each voxel a membership per class (first, with \
--bias-field auto, a smooth multiplicative gain, log-polynomial of degree 3 in position, is fitted to the \
confidently classified voxels and divided out where that lowers the FCM objective by 10 % or more; the \
stored /intensity stays the input), refined by a spatial \
neighbourhood term (--spatial iterations; --spatial-weights edge weights each of the 26 neighbours by its \
intensity similarity, on a scale of the image noise, so that a sheet one voxel thick keeps its class while an \
isolated noisy voxel still takes its neighbours'); labels are the class of maximum membership. Method otsu: \
multi-level Otsu thresholds with the same class count (baseline). Method threshold: the window [--low, --high] (class 1).\n\n\
The object: the class of --seed x,y,z (voxel indices), or --class K, or the classes whose centre lies in --range LO,HI; \
closed and opened with a (2r+1)^3 cube, restricted to the 26-connected component holding the seed (else the largest), and \
its interior holes filled. --opening reconstruct (default) then gives back what the opening removed where it belongs to \
that component: not partial-volume shells (runs no wider than the cube between a darker and a brighter class), not voxels \
whose intensity, alone or averaged over a 3x3 square through them, is not the object's, and not the far half of a bridge \
to another component of at least 1 % of the object's size. Where the opening removed the seed's own voxel (a part thinner \
than the cube), the object is the opened part nearest to the seed through the closed mask.\n\n\
--reference MASK (voxsim/labels .h5, NIfTI or slices on the same grid; nonzero = object) prints the Dice of \
the result, and with -v the voxels each step removed and added and how many of those were wrong.\n\n\
Output (voxsim/labels): /intensity, /labels, /mask, /membership (fcm; omit with --no-membership), \
/bias_field (the field divided out, when one was), attributes spacing, origin, affine, thresholds, method."
)]
struct Args {
    /// A DICOM series directory or file, NIfTI (.nii, .nii.gz, .hdr/.img),
    /// NRRD (.nrrd, .nhdr), a slice directory, glob or slice files; or a
    /// raw file with --raw.
    #[arg(required = true)]
    inputs: Vec<PathBuf>,
    /// Output voxsim/labels file.
    #[arg(short, long)]
    output: PathBuf,
    #[command(flatten)]
    volume: VolumeArgs,
    /// Classification method.
    #[arg(long, value_enum, default_value_t = MethodArg::Fcm)]
    method: MethodArg,
    /// Lower bound of the manual window (--method threshold).
    #[arg(long, value_parser = voxsim_cli::finite)]
    low: Option<f64>,
    /// Upper bound of the manual window (--method threshold).
    #[arg(long, value_parser = voxsim_cli::finite)]
    high: Option<f64>,
    /// Number of classes (default: from the histogram valleys).
    #[arg(long)]
    classes: Option<usize>,
    /// Seed voxel x,y,z (indices along x, y, z of the input).
    #[arg(long, value_name = "X,Y,Z", conflicts_with_all = ["class", "range"], value_parser = voxsim_cli::index3)]
    seed: Option<[usize; 3]>,
    /// Target class index (0 = darkest).
    #[arg(long, conflicts_with = "range")]
    class: Option<usize>,
    /// Target intensity range LO,HI: classes whose centre lies in it.
    #[arg(long, value_name = "LO,HI", value_parser = voxsim_cli::interval)]
    range: Option<(f64, f64)>,
    /// Opening radius in voxels (0 = none).
    #[arg(long = "open", default_value_t = 1)]
    open_radius: usize,
    /// What the opening does with the parts it removes: reconstruct gives
    /// back those that belong to the object's core (thin sheets and tubes
    /// of the object; not partial-volume shells between a darker and a
    /// brighter class, nor the far half of a bridge to another object);
    /// plain keeps them removed.
    #[arg(long, value_enum, default_value_t = OpeningArg::Reconstruct)]
    opening: OpeningArg,
    /// A reference mask (voxsim/labels .h5, NIfTI, or slices; nonzero =
    /// object) on the same grid: print the Dice, and with -v what each
    /// step wrongly removed and added.
    #[arg(long, value_name = "MASK")]
    reference: Option<PathBuf>,
    /// Closing radius in voxels (0 = none).
    #[arg(long = "close", default_value_t = 1)]
    close_radius: usize,
    /// Do not fill interior holes.
    #[arg(long)]
    no_fill: bool,
    /// Spatial FCM iterations (0 = intensity only; at most 100, each one a
    /// pass over the volume).
    #[arg(long, default_value_t = 2, value_parser = clap::value_parser!(u16).range(0..=100))]
    spatial: u16,
    /// How the spatial term weights the 26 neighbours: edge by intensity
    /// similarity (thin sheets keep their class), box equally with the
    /// voxel itself (Chuang et al. 2006).
    #[arg(long, value_enum, default_value_t = WeightsArg::Edge)]
    spatial_weights: WeightsArg,
    /// Remove a smooth multiplicative bias field before FCM: auto where
    /// it lowers the FCM objective by 10 % or more (the image shows a
    /// drift), on always, off never.
    #[arg(long, value_enum, default_value_t = BiasArg::Auto)]
    bias_field: BiasArg,
    /// Histogram bins.
    #[arg(long, default_value_t = 256, value_parser = clap::value_parser!(u32).range(16..=65536))]
    bins: u32,
    /// Do not store /membership.
    #[arg(long)]
    no_membership: bool,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-segment", try_main)
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    // Validate options before any work.
    let method = match args.method {
        MethodArg::Fcm => Method::Fcm,
        MethodArg::Otsu => Method::Otsu,
        MethodArg::Threshold => match (args.low, args.high) {
            (Some(low), Some(high)) => Method::Threshold { low, high },
            _ => voxsim_cli::usage_bail!("--method threshold needs --low A and --high B"),
        },
    };
    let selection = if let Some(seed) = args.seed {
        Selection::Seed(seed)
    } else if let Some(k) = args.class {
        Selection::Class(k)
    } else if let Some((lo, hi)) = args.range {
        Selection::Range(lo, hi)
    } else if matches!(method, Method::Threshold { .. }) {
        Selection::Class(1)
    } else {
        bail!("choose the target object with --seed X,Y,Z, --class K or --range LO,HI");
    };

    // Read.
    let input = input::read(&args.inputs, &args.volume)?;
    let refs: Vec<&Path> = input.files.iter().map(|p| p.as_path()).collect();
    let prov = ctx.provenance(&refs)?;

    let settings = segment::Settings {
        method: method.clone(),
        classes: args.classes,
        selection,
        bins: args.bins as usize,
        spatial: args.spatial as usize,
        bias: match args.bias_field {
            BiasArg::Auto => BiasMode::Auto,
            BiasArg::On => BiasMode::On,
            BiasArg::Off => BiasMode::Off,
        },
        neighbourhood: match args.spatial_weights {
            WeightsArg::Edge => SpatialWeights::Edge,
            WeightsArg::Box => SpatialWeights::Box,
        },
        open_radius: args.open_radius,
        opening: match args.opening {
            OpeningArg::Reconstruct => Opening::Reconstruct,
            OpeningArg::Plain => Opening::Plain,
        },
        close_radius: args.close_radius,
        fill_holes: !args.no_fill,
        membership: !args.no_membership,
        ..Default::default()
    };
    let reference = (args.reference.as_ref())
        .map(|p| input::read_reference(p, input.volume.data.dim(), &args.inputs[0]))
        .transpose()?;
    let spin = ctx.spinner("segment");
    let seg = segment::segment_with_reference(&input.volume.data, &settings, reference.as_ref())
        .map_err(|e| anyhow!("{}: {e}", args.inputs[0].display()))?;
    spin.finish_and_clear();
    seg.bias.iter().for_each(|b| log::info!("{b}"));
    seg.trace.iter().for_each(|step| log::info!("{step}"));
    let voxels = seg.mask.iter().filter(|v| **v != 0).count();
    let dice = reference.as_ref().map(|r| segment::dice(&seg.mask, r));
    log::info!(
        "thresholds {:?}, centres {:?}, object {voxels} voxels",
        seg.thresholds,
        seg.centres
    );
    let (classes, thresholds) = (seg.centres.len(), seg.thresholds.clone());
    let labels = seg.into_labels(input.volume.data, input.spacing, input.affine, &method);
    voxsim::io::labels::write(&args.output, &labels, &prov)?;
    if !ctx.common.quiet {
        println!("classes {classes}");
        let listed: Vec<String> = thresholds.iter().map(|t| format!("{t:.4}")).collect();
        println!("thresholds {}", listed.join(","));
        println!("object_voxels {voxels}");
        if let Some(d) = dice {
            println!("dice {d:.4}");
        }
    }
    Ok(())
}
