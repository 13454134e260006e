//! The volume input of vx-segment and vx-labels: its arguments, reading,
//! and the rule for the voxel size and orientation.

use std::path::{Path, PathBuf};

use anyhow::{bail, Result};
use clap::ValueEnum;
use voxsim::geom::affine::{self, Affine};
use voxsim::io::volume::{self, ReadOptions, Volume};

#[derive(Debug, Clone, Copy, ValueEnum, PartialEq)]
pub enum Endian {
    Little,
    Big,
}

/// How to read the input volume.
#[derive(clap::Args, Debug)]
pub struct VolumeArgs {
    /// Read the input as a raw volume (needs --dims and --dtype).
    #[arg(long)]
    pub raw: bool,
    /// Raw volume size X,Y,Z in voxels.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::dims3)]
    pub dims: Option<[usize; 3]>,
    /// Raw sample type: u8, u16, i16 or f32.
    #[arg(long, default_value = "u16")]
    pub dtype: String,
    /// Raw byte order.
    #[arg(long, value_enum, default_value_t = Endian::Little)]
    pub endian: Endian,
    /// Voxel size X,Y,Z in metres: needed where the input records none;
    /// overrides (with a warning) the size a file records.
    #[arg(long, value_name = "X,Y,Z", value_parser = crate::spacing)]
    pub spacing: Option<[f64; 3]>,
    /// The DICOM series to read (its SeriesInstanceUID) from a directory
    /// holding several.
    #[arg(long, value_name = "UID")]
    pub series: Option<String>,
}

/// A volume read, with the voxel size and voxel-to-world affine to use.
pub struct Input {
    pub volume: Volume,
    /// The files read, for provenance.
    pub files: Vec<PathBuf>,
    pub spacing: [f64; 3],
    pub affine: Affine,
}

/// Read the input: a raw volume (--raw), a NIfTI, NRRD or DICOM file, a
/// DICOM series or slice directory, a glob, or the slice files themselves.
pub fn read(inputs: &[PathBuf], args: &VolumeArgs) -> Result<Input> {
    let (volume, files) = if args.raw {
        if inputs.len() != 1 {
            crate::usage_bail!("--raw takes exactly one input file, found {}", inputs.len());
        }
        let dims = args
            .dims
            .ok_or_else(|| crate::usage_err!("--raw needs --dims X,Y,Z"))?;
        let dtype: volume::Dtype = args
            .dtype
            .parse()
            .map_err(|e| crate::usage_err!("--dtype: {e}"))?;
        let v = volume::read_raw(&inputs[0], dims, dtype, args.endian == Endian::Big)?;
        (v, inputs.to_vec())
    } else if inputs.len() == 1 {
        let opts = ReadOptions {
            series: args.series.clone(),
        };
        volume::read_volume(&inputs[0], &opts).map_err(|e| {
            if e.downcast_ref::<volume::dicom::SeveralSeries>().is_some() {
                anyhow::anyhow!("{e} (give --series UID)")
            } else {
                e
            }
        })?
    } else {
        let mut f = inputs.to_vec();
        f.sort_by(|a, b| volume::natural_cmp(&a.to_string_lossy(), &b.to_string_lossy()));
        (volume::read_slices(&f)?, f)
    };
    let name = inputs[0].display();
    let (spacing, affine) = match (volume.spacing, args.spacing) {
        (None, None) => {
            bail!("{name}: the input records no voxel size; give --spacing X,Y,Z in metres")
        }
        (None, Some(s)) => (s, affine::grid(s, [0.0; 3])),
        (Some(f), given) => {
            let s = given.unwrap_or(f);
            if (0..3).any(|a| (s[a] - f[a]).abs() > 1e-6 * f[a]) {
                log::warn!("{name}: --spacing {s:?} m overrides the file's voxel size {f:?} m");
            }
            // Keep the file's directions, at the voxel size used.
            let a = match volume.affine {
                Some(mut a) => {
                    let len = affine::spacing(&a);
                    for r in 0..3 {
                        for c in 0..3 {
                            a[r][c] *= s[c] / len[c];
                        }
                    }
                    a
                }
                None => affine::grid(s, [0.0; 3]),
            };
            (s, a)
        }
    };
    Ok(Input {
        volume,
        files,
        spacing,
        affine,
    })
}

/// A reference mask (`--reference`) that must lie on the grid of the
/// volume read from `volume_file`, `[z][y][x]` dimensions `dims`.
pub fn read_reference(
    path: &Path,
    dims: (usize, usize, usize),
    volume_file: &Path,
) -> Result<ndarray::Array3<u8>> {
    let r = volume::read_mask(path)?;
    if r.dim() != dims {
        let (a, b) = (r.dim(), dims);
        bail!(
            "{}: the reference mask has {}x{}x{} voxels, the volume {}x{}x{} ({})",
            path.display(),
            a.2,
            a.1,
            a.0,
            b.2,
            b.1,
            b.0,
            volume_file.display()
        );
    }
    Ok(r)
}
