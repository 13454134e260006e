//! vx-labels: an existing segmentation (a label map from 3D Slicer,
//! ITK-SNAP or FreeSurfer) to a voxsim/labels object, one material class
//! per label. Implements: the object rule of vx-segment (26-connected
//! component, interior holes filled) on given labels instead of computed
//! ones; FreeSurferColorLUT.txt and Slicer .seg.nrrd segment names.
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail};
use clap::Parser;
use voxsim::io::volume::{self, ReadOptions};
use voxsim::segment::labelmap;
use voxsim_cli::input::{self, VolumeArgs};
use voxsim_cli::{self as app, CommonArgs, Context};

/// Turn an existing label map into a voxsim/labels file.
#[derive(Parser, Debug)]
#[command(
    name = "vx-labels",
    version,
    about,
    after_help = "Examples:\n  vx-labels aseg.nii.gz --lut FreeSurferColorLUT.txt --label Left-Cerebral-White-Matter,Left-Cerebral-Cortex --intensity T1.nii.gz -o labels.h5\n  vx-labels Segmentation.seg.nrrd --label muscle -o labels.h5\n  vx-labels dicom-seg-dir/ --label 1,2 --all-components -o labels.h5",
    long_about = "Turn an existing segmentation into a voxsim/labels file, for users who segmented \
in 3D Slicer, ITK-SNAP or FreeSurfer.\n\n\
Input: a label map in any volume format vx-segment reads (NIfTI, NRRD and .seg.nrrd, DICOM, slices, raw); \
every voxel must hold a whole number. Its spacing and orientation are kept (affine attribute).\n\n\
The object: the voxels of the --label values (default every nonzero label), restricted to the 26-connected \
component holding --seed (else the largest; --all-components keeps all), interior holes filled (a hole takes \
the label most of its neighbours hold, from the rim inwards; --no-fill keeps them). Each voxel keeps its label \
as its class, so a --material table of vx-assemble (by label value) gives each label its own material. \
Labels are chosen by value or by name: a .seg.nrrd names its segments, and --lut reads a \
FreeSurferColorLUT.txt-style table (VALUE NAME R G B A). Object labels must be 1..255.\n\n\
--intensity VOL stores that volume (on the same grid) as /intensity; without it /intensity holds the labels.\n\n\
Output (voxsim/labels): /intensity, /labels (the label values, 0 outside the object), /mask; attributes \
spacing, origin, affine, method \"labelmap\", label_values and label_names (the chosen labels' names, where known)."
)]
struct Args {
    /// The label map.
    input: PathBuf,
    /// Output voxsim/labels file.
    #[arg(short, long)]
    output: PathBuf,
    /// Object labels, by value or name (comma-separated or repeated).
    #[arg(long, value_delimiter = ',')]
    label: Vec<String>,
    /// A FreeSurferColorLUT.txt-style lookup table naming the label values.
    #[arg(long, value_name = "FILE")]
    lut: Option<PathBuf>,
    /// An intensity volume on the same grid, stored as /intensity.
    #[arg(long, value_name = "VOL")]
    intensity: Option<PathBuf>,
    /// Keep the component holding voxel x,y,z (default: the largest).
    #[arg(long, value_name = "X,Y,Z", value_parser = voxsim_cli::index3, conflicts_with = "all_components")]
    seed: Option<[usize; 3]>,
    /// Keep every component of the chosen labels.
    #[arg(long)]
    all_components: bool,
    /// Do not fill interior holes.
    #[arg(long)]
    no_fill: bool,
    #[command(flatten)]
    volume: VolumeArgs,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-labels", try_main)
}

/// A label given by value, or by a name the map or the table knows.
fn resolve(token: &str, names: &[(i64, String)]) -> anyhow::Result<u32> {
    let t = token.trim();
    if let Ok(v) = t.parse::<u32>() {
        return Ok(v);
    }
    if let Some((v, _)) = names.iter().find(|(_, n)| n.eq_ignore_ascii_case(t)) {
        return u32::try_from(*v).map_err(|_| anyhow!("--label {t}: its value {v} is negative"));
    }
    if names.is_empty() {
        voxsim_cli::usage_bail!(
            "--label {t}: not a number, and no names are known (give --lut, or a .seg.nrrd)"
        );
    }
    let known: Vec<&str> = names.iter().map(|(_, n)| n.as_str()).take(12).collect();
    voxsim_cli::usage_bail!(
        "--label {t}: no label of that name (known: {}{})",
        known.join(", "),
        if names.len() > 12 { ", ..." } else { "" }
    )
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    let inputs = [args.input.clone()];
    let map = input::read(&inputs, &args.volume)?;
    let mut names = map.volume.label_names.clone();
    if let Some(l) = &args.lut {
        names.extend(volume::read_lut(l)?);
    }
    let wanted: Vec<u32> = args
        .label
        .iter()
        .map(|t| resolve(t, &names))
        .collect::<anyhow::Result<_>>()?;
    let intensity = match &args.intensity {
        Some(p) => Some(same_grid(p, &args.input, &map)?),
        None => None,
    };
    let settings = labelmap::Settings {
        labels: wanted,
        seed: args.seed.map(|[x, y, z]| [z, y, x]),
        all_components: args.all_components,
        fill_holes: !args.no_fill,
    };
    let object = labelmap::object(&map.volume.data, &settings)
        .map_err(|e| e.context(args.input.display().to_string()))?;
    let label_names: Vec<(u8, String)> = object
        .chosen
        .iter()
        .filter_map(|&l| {
            names
                .iter()
                .find(|(v, _)| *v == l as i64)
                .map(|(_, n)| (l, n.clone()))
        })
        .collect();
    let mut files: Vec<&Path> = map.files.iter().map(|p| p.as_path()).collect();
    for p in [&args.lut, &args.intensity].into_iter().flatten() {
        files.push(p.as_path());
    }
    let prov = ctx.provenance(&files)?;
    let voxels = object.mask.iter().filter(|&&m| m != 0).count();
    log::info!(
        "labels {:?}: {voxels} voxels; {} dropped with other components, {} hole voxels filled",
        object.chosen,
        object.dropped,
        object.filled
    );
    let labels = voxsim::model::Labels {
        intensity: intensity.unwrap_or_else(|| map.volume.data.clone()),
        labels: object.labels,
        mask: object.mask,
        membership: None,
        bias_field: None,
        spacing: map.spacing,
        origin: [0.0; 3],
        affine: map.affine,
        label_names,
        thresholds: Vec::new(),
        method: "labelmap".into(),
    };
    voxsim::io::labels::write(&args.output, &labels, &prov)?;
    if !ctx.common.quiet {
        let l: Vec<String> = object.chosen.iter().map(|l| l.to_string()).collect();
        println!("labels {}", l.join(","));
        println!("object_voxels {voxels}");
        println!("dropped_voxels {}", object.dropped);
        println!("filled_voxels {}", object.filled);
    }
    Ok(())
}

/// The intensity volume, which must lie on the label map's grid.
fn same_grid(
    path: &Path,
    map_path: &Path,
    map: &input::Input,
) -> anyhow::Result<ndarray::Array3<f32>> {
    let (v, _) = volume::read_volume(path, &ReadOptions::default())?;
    let grid = |d: (usize, usize, usize)| format!("{}x{}x{}", d.2, d.1, d.0);
    if v.data.dim() != map.volume.data.dim() {
        bail!(
            "{}: the intensity volume is {} voxels, the label map {} {}; they must share one grid",
            path.display(),
            grid(v.data.dim()),
            map_path.display(),
            grid(map.volume.data.dim())
        );
    }
    if let (Some(a), Some(b)) = (v.affine, map.volume.affine) {
        let off = (0..3)
            .flat_map(|r| (0..4).map(move |c| (r, c)))
            .map(|(r, c)| (a[r][c] - b[r][c]).abs())
            .fold(0.0, f64::max);
        if off > 1e-6 {
            bail!(
                "{}: the intensity volume's orientation differs from the label map {}'s \
                 by {:.3} mm; they must share one grid",
                path.display(),
                map_path.display(),
                off * 1e3
            );
        }
    }
    Ok(v.data)
}
