//! Scanned-volume readers: slice stacks (a directory or a glob of 8/16-bit
//! PNG or TIFF files, natural order), raw volumes (the form of the Visible
//! Human files) and NIfTI-1 (`.nii`, `.nii.gz`). Output voxels are
//! `[z][y][x]` f32 with the stored values unchanged (NIfTI: times
//! scl_slope plus scl_inter); spacing in metres when the file has it.

use std::cmp::Ordering;
use std::io::Read as _;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Context as _, Result};
use ndarray::Array3;

/// A volume as read.
#[derive(Debug, Clone, PartialEq)]
pub struct Volume {
    pub data: Array3<f32>,
    /// Voxel size (x, y, z) in metres, when the file records one.
    pub spacing: Option<[f64; 3]>,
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
            "{}: not a directory, glob pattern, .nii/.nii.gz file or --raw volume",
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
    Ok(Volume {
        data,
        spacing: None,
    })
}

/// Read a raw volume of `dims` (x, y, z) samples, x fastest.
pub fn read_raw(path: &Path, dims: [usize; 3], dtype: Dtype, big_endian: bool) -> Result<Volume> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{}: cannot read raw volume", path.display()))?;
    let n = dims.iter().product::<usize>();
    if n == 0 {
        bail!("{}: --dims {:?} holds no voxels", path.display(), dims);
    }
    let want = n * dtype.size();
    if bytes.len() != want {
        bail!(
            "{}: --dims {}x{}x{} of {:?} needs {want} bytes but the file has {} (check --dims and --dtype)",
            path.display(),
            dims[0],
            dims[1],
            dims[2],
            dtype,
            bytes.len()
        );
    }
    let values = decode(&bytes, dtype, big_endian);
    let data = Array3::from_shape_vec((dims[2], dims[1], dims[0]), values)?;
    Ok(Volume {
        data,
        spacing: None,
    })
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
/// (`.h5`), or the nonzero voxels of a NIfTI file or slice stack.
pub fn read_mask(path: &Path) -> Result<Array3<u8>> {
    let name = path.to_string_lossy().to_ascii_lowercase();
    let volume = if name.ends_with(".h5") {
        return Ok(super::labels::read(path)?.mask);
    } else if name.ends_with(".nii") || name.ends_with(".nii.gz") {
        read_nifti(path)?
    } else {
        read_slices(&slice_files(path)?)?
    };
    Ok(volume.data.mapv(|v| u8::from(v != 0.0)))
}

/// Read a single-file NIfTI-1 volume (`.nii`, or gzipped `.nii.gz`).
/// Spacing comes from pixdim with xyzt_units (no unit given: millimetres);
/// the orientation matrices are not applied (voxel order is kept).
pub fn read_nifti(path: &Path) -> Result<Volume> {
    let raw = std::fs::read(path)
        .with_context(|| format!("{}: cannot read NIfTI file", path.display()))?;
    let bytes = if raw.starts_with(&[0x1f, 0x8b]) {
        let mut out = Vec::new();
        flate2::read::GzDecoder::new(&raw[..])
            .read_to_end(&mut out)
            .map_err(|e| anyhow!("{}: corrupt gzip data: {e}", path.display()))?;
        out
    } else {
        raw
    };
    let err = |m: String| anyhow!("{}: {m}", path.display());
    if bytes.len() < 352 {
        return Err(err(format!(
            "too short for a NIfTI-1 header ({} bytes)",
            bytes.len()
        )));
    }
    let big = match (
        i32::from_le_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]),
        i32::from_be_bytes([bytes[0], bytes[1], bytes[2], bytes[3]]),
    ) {
        (348, _) => false,
        (_, 348) => true,
        _ => return Err(err("not a NIfTI-1 file (sizeof_hdr is not 348)".into())),
    };
    if &bytes[344..347] != b"n+1" {
        return Err(err(
            "only single-file NIfTI-1 (magic \"n+1\") is supported".into()
        ));
    }
    let i16_at = |o: usize| {
        if big {
            i16::from_be_bytes([bytes[o], bytes[o + 1]])
        } else {
            i16::from_le_bytes([bytes[o], bytes[o + 1]])
        }
    };
    let f32_at = |o: usize| {
        let b = [bytes[o], bytes[o + 1], bytes[o + 2], bytes[o + 3]];
        if big {
            f32::from_be_bytes(b)
        } else {
            f32::from_le_bytes(b)
        }
    };
    let ndim = i16_at(40);
    if !(1..=7).contains(&ndim) {
        return Err(err(format!("dim[0] = {ndim}, expected 1..7")));
    }
    let mut dims = [1usize; 3];
    for (a, d) in dims.iter_mut().enumerate().take((ndim as usize).min(3)) {
        let v = i16_at(42 + 2 * a);
        if v < 1 {
            return Err(err(format!("dim[{}] = {v}, expected >= 1", a + 1)));
        }
        *d = v as usize;
    }
    for a in 3..ndim as usize {
        if i16_at(42 + 2 * a) > 1 {
            return Err(err(format!(
                "a {ndim}-D image (dim[{}] = {}): only 3-D volumes are supported",
                a + 1,
                i16_at(42 + 2 * a)
            )));
        }
    }
    let datatype = i16_at(70);
    let vox_offset = f32_at(108);
    let (slope, inter) = (f32_at(112), f32_at(116));
    let unit = match bytes[123] & 0x07 {
        1 => 1.0,
        3 => 1e-6,
        _ => 1e-3,
    };
    let pix = [f32_at(80), f32_at(84), f32_at(88)];
    let n = dims.iter().product::<usize>();
    let off = vox_offset.max(352.0) as usize;
    let size = match datatype {
        2 | 256 => 1,
        4 | 512 => 2,
        8 | 16 | 768 => 4,
        64 => 8,
        other => {
            return Err(err(format!(
            "NIfTI datatype {other} is not supported (u8, i8, i16, u16, i32, u32, f32, f64 are)"
        )))
        }
    };
    if bytes.len() < off + n * size {
        return Err(err(format!(
            "truncated: {} voxels of {size} bytes need {} bytes after offset {off}, found {}",
            n,
            n * size,
            bytes.len().saturating_sub(off)
        )));
    }
    let d = &bytes[off..off + n * size];
    let mut values: Vec<f32> = d
        .chunks_exact(size)
        .map(|c| {
            let mut b8 = [0u8; 8];
            b8[..size].copy_from_slice(c);
            if big {
                b8[..size].reverse();
            }
            match datatype {
                2 => c[0] as f32,
                256 => c[0] as i8 as f32,
                4 => i16::from_le_bytes([b8[0], b8[1]]) as f32,
                512 => u16::from_le_bytes([b8[0], b8[1]]) as f32,
                8 => i32::from_le_bytes([b8[0], b8[1], b8[2], b8[3]]) as f32,
                768 => u32::from_le_bytes([b8[0], b8[1], b8[2], b8[3]]) as f32,
                16 => f32::from_le_bytes([b8[0], b8[1], b8[2], b8[3]]),
                _ => f64::from_le_bytes(b8) as f32,
            }
        })
        .collect();
    if slope != 0.0 && slope.is_finite() && inter.is_finite() && (slope != 1.0 || inter != 0.0) {
        values.iter_mut().for_each(|v| *v = *v * slope + inter);
    }
    let spacing = if pix.iter().all(|p| p.is_finite() && *p > 0.0) {
        Some([
            pix[0] as f64 * unit,
            pix[1] as f64 * unit,
            pix[2] as f64 * unit,
        ])
    } else {
        None
    };
    let data = Array3::from_shape_vec((dims[2], dims[1], dims[0]), values)?;
    Ok(Volume { data, spacing })
}

/// A minimal NIfTI-1 (`n+1`, f32, little endian, spacing in mm) writer,
/// for tests and conversions.
pub fn nifti_bytes(data: &Array3<f32>, spacing_m: [f64; 3]) -> Vec<u8> {
    let (nz, ny, nx) = data.dim();
    let mut h = vec![0u8; 352];
    h[0..4].copy_from_slice(&348i32.to_le_bytes());
    for (i, v) in [3i16, nx as i16, ny as i16, nz as i16, 1, 1, 1, 1]
        .iter()
        .enumerate()
    {
        h[40 + 2 * i..42 + 2 * i].copy_from_slice(&v.to_le_bytes());
    }
    h[70..72].copy_from_slice(&16i16.to_le_bytes());
    h[72..74].copy_from_slice(&32i16.to_le_bytes());
    for (i, v) in [
        1.0f32,
        (spacing_m[0] * 1e3) as f32,
        (spacing_m[1] * 1e3) as f32,
        (spacing_m[2] * 1e3) as f32,
    ]
    .iter()
    .enumerate()
    {
        h[76 + 4 * i..80 + 4 * i].copy_from_slice(&v.to_le_bytes());
    }
    h[108..112].copy_from_slice(&352f32.to_le_bytes());
    h[112..116].copy_from_slice(&1f32.to_le_bytes());
    h[123] = 2; // millimetres
    h[344..348].copy_from_slice(b"n+1\0");
    for v in data.iter() {
        h.extend_from_slice(&v.to_le_bytes());
    }
    h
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
