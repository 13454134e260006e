//! Scanned-volume readers: slice stacks (a directory or a glob of 8/16-bit
//! PNG or TIFF files, natural order), raw volumes (the form of the Visible
//! Human files), NIfTI-1 and -2 ([`nifti`]), NRRD ([`nrrd`]) and DICOM
//! ([`dicom`]). Output voxels are `[z][y][x]` f32 holding the file's
//! physical values (its rescale slope and intercept applied); spacing in
//! metres and the voxel-to-world affine (RAS metres) when the file has them.

pub mod dicom;
pub mod nifti;
pub mod nrrd;

use std::cmp::Ordering;
use std::io::Read as _;
use std::path::{Path, PathBuf};

use crate::advice::{Failure, Setting};
use anyhow::{anyhow, bail, Context as _, Result};
use ndarray::Array3;

use crate::geom::affine::Affine;
pub use nifti::{bytes as nifti_bytes, read as read_nifti};

/// A volume as read.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    pub data: Array3<f32>,
    /// Voxel size (x, y, z) in metres, when the file records one.
    pub spacing: Option<[f64; 3]>,
    /// Voxel-centre index to world RAS+ metres, when the file records an
    /// orientation ([`crate::geom::affine`]).
    pub affine: Option<Affine>,
    /// Names of label values, when the file carries them (a 3D Slicer
    /// `.seg.nrrd`'s segments), ascending by value.
    pub label_names: Vec<(i64, String)>,
}

impl Volume {
    fn plain(data: Array3<f32>) -> Volume {
        Volume {
            data,
            spacing: None,
            affine: None,
            label_names: Vec::new(),
        }
    }
}

/// The kinds of volume input, told apart by name and content.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Format {
    Nifti,
    Nrrd,
    /// A DICOM file, or a directory of them.
    Dicom,
    /// A directory or glob of PNG/TIFF slices.
    Slices,
}

impl Format {
    /// The format of one input path: NIfTI and NRRD by extension, DICOM by
    /// the DICM marker (of the file, or of a directory's files), else a
    /// slice stack.
    pub fn of(path: &Path) -> Format {
        let n = path.to_string_lossy().to_ascii_lowercase();
        let n = n.strip_suffix(".gz").unwrap_or(&n);
        if [".nii", ".hdr", ".img"].iter().any(|e| n.ends_with(e)) {
            Format::Nifti
        } else if n.ends_with(".nrrd") || n.ends_with(".nhdr") {
            Format::Nrrd
        } else if (path.is_file() && dicom::is_dicom_file(path))
            || n.ends_with(".dcm")
            || (path.is_dir() && dicom::is_dicom_dir(path))
        {
            Format::Dicom
        } else {
            Format::Slices
        }
    }
}

/// Choices a reader may need.
#[derive(Debug, Clone, Default)]
pub struct ReadOptions {
    /// The DICOM SeriesInstanceUID to read from a directory of several.
    pub series: Option<String>,
}

/// Read one volume input (a NIfTI, NRRD or DICOM file, a DICOM series
/// directory, or a slice directory/glob); also returns the files read, for
/// provenance.
pub fn read_volume(path: &Path, opts: &ReadOptions) -> Result<(Volume, Vec<PathBuf>)> {
    match Format::of(path) {
        Format::Nifti => Ok((nifti::read(path)?, vec![path.to_path_buf()])),
        Format::Nrrd => Ok((nrrd::read(path)?, vec![path.to_path_buf()])),
        Format::Dicom => dicom::read(path, opts.series.as_deref()),
        Format::Slices => {
            let files = slice_files(path)?;
            Ok((read_slices(&files)?, files))
        }
    }
}

/// A colour lookup table naming label values, in FreeSurfer's
/// FreeSurferColorLUT.txt layout (`value name R G B A` per line, `#`
/// comments), as ITK-SNAP and 3D Slicer also read it.
pub fn read_lut(path: &Path) -> Result<Vec<(i64, String)>> {
    let text = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read lookup table", path.display()))?;
    let mut out = Vec::new();
    for (n, line) in text.lines().enumerate() {
        let line = line.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut t = line.split_whitespace();
        let (Some(v), Some(name)) = (t.next(), t.next()) else {
            bail!(
                "{}: line {}: expected VALUE NAME R G B A",
                path.display(),
                n + 1
            );
        };
        let v: i64 = v.parse().map_err(|_| {
            anyhow!(
                "{}: line {}: label value {v:?} is not a whole number",
                path.display(),
                n + 1
            )
        })?;
        out.push((v, name.to_string()));
    }
    if out.is_empty() {
        bail!("{}: no label lines (VALUE NAME R G B A)", path.display());
    }
    out.sort();
    Ok(out)
}

/// A file's bytes, gunzipped when they start with the gzip magic.
pub(crate) fn read_maybe_gz(path: &Path, what: &str) -> Result<Vec<u8>> {
    let raw =
        std::fs::read(path).with_context(|| format!("{}: cannot read {what}", path.display()))?;
    if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::GzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| anyhow!("{}: corrupt gzip data: {e}", path.display()))?;
        Ok(out)
    } else {
        Ok(raw)
    }
}

/// Sample type of a raw volume.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Dtype {
    U8,
    U16,
    I16,
    F32,
}

impl std::str::FromStr for Dtype {
    type Err = anyhow::Error;
    fn from_str(s: &str) -> Result<Self> {
        match s {
            "u8" => Ok(Dtype::U8),
            "u16" => Ok(Dtype::U16),
            "i16" => Ok(Dtype::I16),
            "f32" => Ok(Dtype::F32),
            other => bail!("unknown dtype \"{other}\" (expected u8, u16, i16 or f32)"),
        }
    }
}

impl Dtype {
    pub fn size(self) -> usize {
        match self {
            Dtype::U8 => 1,
            Dtype::U16 | Dtype::I16 => 2,
            Dtype::F32 => 4,
        }
    }
}

/// Compare file names so that "s2" < "s10".
pub fn natural_cmp(a: &str, b: &str) -> Ordering {
    let (ab, bb) = (a.as_bytes(), b.as_bytes());
    let (mut i, mut j) = (0, 0);
    while i < ab.len() && j < bb.len() {
        if ab[i].is_ascii_digit() && bb[j].is_ascii_digit() {
            let si = i;
            while i < ab.len() && ab[i].is_ascii_digit() {
                i += 1;
            }
            let sj = j;
            while j < bb.len() && bb[j].is_ascii_digit() {
                j += 1;
            }
            let (na, nb) = (
                a[si..i].trim_start_matches('0'),
                b[sj..j].trim_start_matches('0'),
            );
            let o = na.len().cmp(&nb.len()).then_with(|| na.cmp(nb));
            if o != Ordering::Equal {
                return o;
            }
        } else {
            if ab[i] != bb[j] {
                return ab[i].cmp(&bb[j]);
            }
            i += 1;
            j += 1;
        }
    }
    (ab.len() - i).cmp(&(bb.len() - j)).then_with(|| a.cmp(b))
}

/// Shell-style match of a file name against a pattern with `*` and `?`.
fn wildcard(pat: &[u8], s: &[u8]) -> bool {
    match (pat.first(), s.first()) {
        (None, None) => true,
        (Some(b'*'), _) => wildcard(&pat[1..], s) || (!s.is_empty() && wildcard(pat, &s[1..])),
        (Some(b'?'), Some(_)) => wildcard(&pat[1..], &s[1..]),
        (Some(p), Some(c)) if p == c => wildcard(&pat[1..], &s[1..]),
        _ => false,
    }
}

fn is_slice_image(p: &Path) -> bool {
    let ext = p
        .extension()
        .map(|e| e.to_string_lossy().to_ascii_lowercase())
        .unwrap_or_default();
    matches!(ext.as_str(), "png" | "tif" | "tiff")
}

/// The slice files named by a directory or a glob pattern (wildcards in
/// the file name only), in natural order.
pub fn slice_files(input: &Path) -> Result<Vec<PathBuf>> {
    let name = input
        .file_name()
        .map(|n| n.to_string_lossy().to_string())
        .unwrap_or_default();
    let (dir, pattern) = if input.is_dir() {
        (input.to_path_buf(), None)
    } else if name.contains('*') || name.contains('?') {
        let dir = match input.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        (dir, Some(name))
    } else {
        bail!(
            "{}: not a directory, glob pattern, NIfTI, NRRD or DICOM file",
            input.display()
        );
    };
    let entries = std::fs::read_dir(&dir)
        .with_context(|| format!("{}: cannot list directory", dir.display()))?;
    let mut files: Vec<(String, PathBuf)> = Vec::new();
    for e in entries {
        let e = e.with_context(|| format!("{}: cannot list directory", dir.display()))?;
        let fname = e.file_name().to_string_lossy().to_string();
        let p = e.path();
        let keep = match &pattern {
            Some(pat) => wildcard(pat.as_bytes(), fname.as_bytes()) && p.is_file(),
            None => p.is_file() && is_slice_image(&p),
        };
        if keep {
            files.push((fname, p));
        }
    }
    if files.is_empty() {
        bail!("{}: no PNG or TIFF slice files found", input.display());
    }
    files.sort_by(|a, b| natural_cmp(&a.0, &b.0));
    Ok(files.into_iter().map(|f| f.1).collect())
}

/// One grayscale slice as (width, height, values row-major).
fn read_slice(path: &Path) -> Result<(usize, usize, Vec<f32>)> {
    let img = image::ImageReader::open(path)
        .with_context(|| format!("{}: cannot open slice", path.display()))?
        .with_guessed_format()
        .with_context(|| format!("{}: cannot read slice", path.display()))?
        .decode()
        .map_err(|e| anyhow!("{}: unreadable slice image: {e}", path.display()))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    let values: Vec<f32> = match img {
        image::DynamicImage::ImageLuma8(b) => b.into_raw().into_iter().map(f32::from).collect(),
        image::DynamicImage::ImageLuma16(b) => b.into_raw().into_iter().map(f32::from).collect(),
        image::DynamicImage::ImageLumaA8(_)
        | image::DynamicImage::ImageRgb8(_)
        | image::DynamicImage::ImageRgba8(_) => img
            .to_luma8()
            .into_raw()
            .into_iter()
            .map(f32::from)
            .collect(),
        other => other
            .to_luma16()
            .into_raw()
            .into_iter()
            .map(f32::from)
            .collect(),
    };
    Ok((w, h, values))
}

/// Read a stack of slices: all must have the same size.
pub fn read_slices(files: &[PathBuf]) -> Result<Volume> {
    let Some(first) = files.first() else {
        bail!("no slice files given")
    };
    let (w, h, v0) = read_slice(first)?;
    let mut data = Vec::with_capacity(w * h * files.len());
    data.extend_from_slice(&v0);
    for f in &files[1..] {
        let (wi, hi, v) = read_slice(f)?;
        if (wi, hi) != (w, h) {
            bail!(
                "{}: slice is {wi}x{hi} pixels but {} (the first slice) is {w}x{h}",
                f.display(),
                first.display()
            );
        }
        data.extend_from_slice(&v);
    }
    let data = Array3::from_shape_vec((files.len(), h, w), data)?;
    Ok(Volume::plain(data))
}

/// Read a raw volume of `dims` (x, y, z) samples, x fastest.
pub fn read_raw(path: &Path, dims: [usize; 3], dtype: Dtype, big_endian: bool) -> Result<Volume> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{}: cannot read raw volume", path.display()))?;
    let n = dims.iter().product::<usize>();
    if n == 0 {
        bail!(Failure::new(format!("{}: ", path.display()))
            .setting(Setting::Field("dims"))
            .text(format!(" {dims:?} holds no voxels")));
    }
    let want = n * dtype.size();
    if bytes.len() != want {
        bail!(Failure::new(format!("{}: ", path.display()))
            .setting(Setting::Field("dims"))
            .text(format!(
                " {}x{}x{} of {:?} needs {want} bytes but the file has {} (check ",
                dims[0],
                dims[1],
                dims[2],
                dtype,
                bytes.len()
            ))
            .setting(Setting::Field("dims"))
            .text(" and ")
            .setting(Setting::Field("dtype"))
            .text(")"));
    }
    let values = decode(&bytes, dtype, big_endian);
    let data = Array3::from_shape_vec((dims[2], dims[1], dims[0]), values)?;
    Ok(Volume::plain(data))
}

fn decode(bytes: &[u8], dtype: Dtype, big: bool) -> Vec<f32> {
    let s = dtype.size();
    bytes
        .chunks_exact(s)
        .map(|c| match (dtype, big) {
            (Dtype::U8, _) => c[0] as f32,
            (Dtype::U16, false) => u16::from_le_bytes([c[0], c[1]]) as f32,
            (Dtype::U16, true) => u16::from_be_bytes([c[0], c[1]]) as f32,
            (Dtype::I16, false) => i16::from_le_bytes([c[0], c[1]]) as f32,
            (Dtype::I16, true) => i16::from_be_bytes([c[0], c[1]]) as f32,
            (Dtype::F32, false) => f32::from_le_bytes([c[0], c[1], c[2], c[3]]),
            (Dtype::F32, true) => f32::from_be_bytes([c[0], c[1], c[2], c[3]]),
        })
        .collect()
}

/// A reference mask for comparison: the `/mask` of a voxsim/labels file
/// (`.h5`), or the nonzero voxels of any volume input.
pub fn read_mask(path: &Path) -> Result<Array3<u8>> {
    if path.to_string_lossy().to_ascii_lowercase().ends_with(".h5") {
        return Ok(super::labels::read(path)?.mask);
    }
    let (volume, _) = read_volume(path, &ReadOptions::default())?;
    Ok(volume.data.mapv(|v| u8::from(v != 0.0)))
}

/// Write one 16-bit grayscale PNG slice (values clamped to 0..65535).
pub fn write_png16(path: &Path, width: usize, height: usize, values: &[f32]) -> Result<()> {
    let buf: Vec<u16> = values
        .iter()
        .map(|v| v.round().clamp(0.0, 65535.0) as u16)
        .collect();
    let img = image::ImageBuffer::<image::Luma<u16>, Vec<u16>>::from_raw(
        width as u32,
        height as u32,
        buf,
    )
    .ok_or_else(|| anyhow!("{}: slice buffer size mismatch", path.display()))?;
    img.save_with_format(path, image::ImageFormat::Png)
        .map_err(|e| anyhow!("{}: cannot write PNG: {e}", path.display()))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec!["s10.png", "s2.png", "s1.png", "s02b.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, vec!["s1.png", "s2.png", "s02b.png", "s10.png"]);
        assert!(wildcard(b"slice_*.png", b"slice_007.png"));
        assert!(!wildcard(b"slice_*.png", b"slice_007.tif"));
    }

    #[test]
    fn slices_raw_and_nifti_agree() {
        let dir = tempfile::tempdir().unwrap();
        let data = Array3::from_shape_fn((3, 4, 5), |(z, y, x)| (x + 7 * y + 50 * z) as f32);
        let sd = dir.path().join("slices");
        std::fs::create_dir(&sd).unwrap();
        for z in 0..3 {
            let s: Vec<f32> = data
                .index_axis(ndarray::Axis(0), z)
                .iter()
                .copied()
                .collect();
            write_png16(&sd.join(format!("s{z}.png")), 5, 4, &s).unwrap();
        }
        let v = read_slices(&slice_files(&sd).unwrap()).unwrap();
        assert_eq!(v.data, data);
        let g = read_slices(&slice_files(&sd.join("s*.png")).unwrap()).unwrap();
        assert_eq!(g.data, data);

        let raw: Vec<u8> = data
            .iter()
            .flat_map(|v| (*v as u16).to_be_bytes())
            .collect();
        let rp = dir.path().join("v.raw");
        std::fs::write(&rp, &raw).unwrap();
        assert_eq!(
            read_raw(&rp, [5, 4, 3], Dtype::U16, true).unwrap().data,
            data
        );
        let e = read_raw(&rp, [5, 4, 4], Dtype::U16, true)
            .unwrap_err()
            .to_string();
        assert!(e.contains("needs 160 bytes") && e.contains("120"), "{e}");

        let np = dir.path().join("v.nii");
        std::fs::write(&np, nifti_bytes(&data, [0.5e-3, 0.5e-3, 2e-3])).unwrap();
        let n = read_nifti(&np).unwrap();
        assert_eq!(n.data, data);
        let sp = n.spacing.unwrap();
        assert!((sp[2] - 2e-3).abs() < 1e-12 && (sp[0] - 0.5e-3).abs() < 1e-12);
        let gz = dir.path().join("v.nii.gz");
        let mut enc = flate2::write::GzEncoder::new(Vec::new(), flate2::Compression::fast());
        std::io::Write::write_all(&mut enc, &nifti_bytes(&data, [1e-3; 3])).unwrap();
        std::fs::write(&gz, enc.finish().unwrap()).unwrap();
        assert_eq!(read_nifti(&gz).unwrap().data, data);
    }

    #[test]
    fn mismatched_slice_is_named() {
        let dir = tempfile::tempdir().unwrap();
        write_png16(&dir.path().join("a1.png"), 4, 4, &[1.0; 16]).unwrap();
        write_png16(&dir.path().join("a2.png"), 5, 4, &[1.0; 20]).unwrap();
        let e = read_slices(&slice_files(dir.path()).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("a2.png") && e.contains("5x4"), "{e}");
        std::fs::write(dir.path().join("a3.png"), b"not a png").unwrap();
        let e = read_slices(&slice_files(dir.path()).unwrap())
            .unwrap_err()
            .to_string();
        assert!(e.contains("a2.png") || e.contains("a3.png"), "{e}");
    }
}

#[cfg(test)]
mod scan_tests;
