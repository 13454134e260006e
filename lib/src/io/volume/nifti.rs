//! NIfTI-1 and NIfTI-2 reader: single files (`.nii`, `.nii.gz`) and
//! header/image pairs (`.hdr` + `.img`, either gzipped).
//!
//! Kept by hand rather than through the `nifti` crate: that crate reads
//! NIfTI-1 only, and the two headers differ in field widths and offsets,
//! not in meaning, so one reader covers both.
//!
//! Orientation rule: the sform when sform_code > 0, else the qform when
//! qform_code > 0, else none (the volume keeps only its pixdim spacing).

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use ndarray::Array3;

use super::{read_maybe_gz, Volume};
use crate::geom::affine::Affine;

/// The header fields voxsim uses, in file units (lengths in `unit` metres).
struct Header {
    big_endian: bool,
    /// `true` for `n+1`/`n+2` single files, `false` for `ni1`/`ni2` pairs.
    single_file: bool,
    dims: [usize; 3],
    datatype: i16,
    vox_offset: usize,
    slope: f64,
    inter: f64,
    pixdim: [f64; 4],
    unit: f64,
    qform_code: i32,
    sform_code: i32,
    quatern: [f64; 3],
    qoffset: [f64; 3],
    srow: [[f64; 4]; 3],
}

/// Little helpers reading one field at a byte offset with the header's
/// byte order.
struct Fields<'a> {
    b: &'a [u8],
    big: bool,
}

impl Fields<'_> {
    fn bytes<const N: usize>(&self, o: usize) -> [u8; N] {
        let mut a = [0u8; N];
        a.copy_from_slice(&self.b[o..o + N]);
        if self.big {
            a.reverse();
        }
        a
    }
    fn i16(&self, o: usize) -> i16 {
        i16::from_le_bytes(self.bytes(o))
    }
    fn i32(&self, o: usize) -> i32 {
        i32::from_le_bytes(self.bytes(o))
    }
    fn i64(&self, o: usize) -> i64 {
        i64::from_le_bytes(self.bytes(o))
    }
    fn f32(&self, o: usize) -> f64 {
        f32::from_le_bytes(self.bytes(o)) as f64
    }
    fn f64(&self, o: usize) -> f64 {
        f64::from_le_bytes(self.bytes(o))
    }
}

fn parse_header(b: &[u8]) -> std::result::Result<Header, String> {
    if b.len() < 4 {
        return Err(format!("too short for a NIfTI header ({} bytes)", b.len()));
    }
    let le = i32::from_le_bytes([b[0], b[1], b[2], b[3]]);
    let be = i32::from_be_bytes([b[0], b[1], b[2], b[3]]);
    let (version, big) = match (le, be) {
        (348, _) => (1, false),
        (_, 348) => (1, true),
        (540, _) => (2, false),
        (_, 540) => (2, true),
        _ => return Err("not a NIfTI file (sizeof_hdr is neither 348 nor 540)".into()),
    };
    let need = if version == 1 { 348 } else { 540 };
    if b.len() < need {
        return Err(format!(
            "too short for a NIfTI-{version} header ({} bytes, expected {need})",
            b.len()
        ));
    }
    let f = Fields { b, big };
    let magic = if version == 1 { &b[344..347] } else { &b[4..7] };
    let single_file = match magic {
        b"n+1" | b"n+2" => true,
        b"ni1" | b"ni2" => false,
        _ => {
            return Err(format!(
                "NIfTI-{version} header without a valid magic string"
            ))
        }
    };
    // Field offsets of the two layouts (NIfTI-1 / NIfTI-2 standard headers).
    let dim = |a: usize| -> i64 {
        if version == 1 {
            f.i16(40 + 2 * a) as i64
        } else {
            f.i64(16 + 8 * a)
        }
    };
    let pixdim = |a: usize| {
        if version == 1 {
            f.f32(76 + 4 * a)
        } else {
            f.f64(104 + 8 * a)
        }
    };
    let ndim = dim(0);
    if !(1..=7).contains(&ndim) {
        return Err(format!("dim[0] = {ndim}, expected 1..7"));
    }
    let mut dims = [1usize; 3];
    for (a, d) in dims.iter_mut().enumerate().take((ndim as usize).min(3)) {
        let v = dim(a + 1);
        if v < 1 {
            return Err(format!("dim[{}] = {v}, expected >= 1", a + 1));
        }
        *d = v as usize;
    }
    for a in 4..=ndim as usize {
        if dim(a) > 1 {
            return Err(format!(
                "a {ndim}-D image (dim[{a}] = {}): only 3-D volumes are supported",
                dim(a)
            ));
        }
    }
    let (datatype, vox_offset, slope, inter, units) = if version == 1 {
        (f.i16(70), f.f32(108), f.f32(112), f.f32(116), b[123] as i32)
    } else {
        (
            f.i16(12),
            f.i64(168) as f64,
            f.f64(176),
            f.f64(184),
            f.i32(500),
        )
    };
    let unit = match units & 0x07 {
        1 => 1.0,
        3 => 1e-6,
        _ => 1e-3, // 2 = mm, and 0 (unknown) read as mm, as most tools do
    };
    let (qform_code, sform_code) = if version == 1 {
        (f.i16(252) as i32, f.i16(254) as i32)
    } else {
        (f.i32(344), f.i32(348))
    };
    let (quatern, qoffset, srow) = if version == 1 {
        (
            [f.f32(256), f.f32(260), f.f32(264)],
            [f.f32(268), f.f32(272), f.f32(276)],
            std::array::from_fn(|r| std::array::from_fn(|c| f.f32(280 + 16 * r + 4 * c))),
        )
    } else {
        (
            [f.f64(352), f.f64(360), f.f64(368)],
            [f.f64(376), f.f64(384), f.f64(392)],
            std::array::from_fn(|r| std::array::from_fn(|c| f.f64(400 + 32 * r + 8 * c))),
        )
    };
    let min_offset = if version == 1 { 352.0 } else { 544.0 };
    let vox_offset = if single_file {
        vox_offset.max(min_offset)
    } else {
        vox_offset.max(0.0)
    };
    Ok(Header {
        big_endian: big,
        single_file,
        dims,
        datatype,
        vox_offset: vox_offset as usize,
        slope,
        inter,
        pixdim: [pixdim(0), pixdim(1), pixdim(2), pixdim(3)],
        unit,
        qform_code,
        sform_code,
        quatern,
        qoffset,
        srow,
    })
}

/// The voxel-to-world affine in metres by the rule in the module docs;
/// `None` when neither form is set.
fn affine(h: &Header) -> Option<Affine> {
    let u = h.unit;
    let mut a = [[0.0; 4]; 4];
    a[3][3] = 1.0;
    if h.sform_code > 0 {
        for r in 0..3 {
            for c in 0..4 {
                a[r][c] = h.srow[r][c] * u;
            }
        }
        return Some(a);
    }
    if h.qform_code > 0 {
        let [b, c, d] = h.quatern;
        let a0 = (1.0 - (b * b + c * c + d * d)).max(0.0).sqrt();
        let rot = [
            [
                a0 * a0 + b * b - c * c - d * d,
                2.0 * (b * c - a0 * d),
                2.0 * (b * d + a0 * c),
            ],
            [
                2.0 * (b * c + a0 * d),
                a0 * a0 + c * c - b * b - d * d,
                2.0 * (c * d - a0 * b),
            ],
            [
                2.0 * (b * d - a0 * c),
                2.0 * (c * d + a0 * b),
                a0 * a0 + d * d - c * c - b * b,
            ],
        ];
        let qfac = if h.pixdim[0] < 0.0 { -1.0 } else { 1.0 };
        let scale = [h.pixdim[1], h.pixdim[2], qfac * h.pixdim[3]];
        for r in 0..3 {
            for col in 0..3 {
                a[r][col] = rot[r][col] * scale[col] * u;
            }
            a[r][3] = h.qoffset[r] * u;
        }
        return Some(a);
    }
    None
}

/// The image file of a `.hdr` header: `.img`, or `.img.gz`.
fn image_path(hdr: &Path) -> Option<PathBuf> {
    let name = hdr.file_name()?.to_string_lossy().to_string();
    let stem = name
        .strip_suffix(".gz")
        .unwrap_or(&name)
        .strip_suffix(".hdr")?
        .to_string();
    let dir = hdr.parent().unwrap_or(Path::new(""));
    [format!("{stem}.img"), format!("{stem}.img.gz")]
        .into_iter()
        .map(|n| dir.join(n))
        .find(|p| p.is_file())
}

/// Read a NIfTI-1 or NIfTI-2 volume. Given an `.img`, its `.hdr` is read.
pub fn read(path: &Path) -> Result<Volume> {
    let lower = path.to_string_lossy().to_ascii_lowercase();
    let hdr_path = if lower.ends_with(".img") || lower.ends_with(".img.gz") {
        let s = path.to_string_lossy();
        let stem = s.strip_suffix(".gz").unwrap_or(&s);
        PathBuf::from(format!("{}.hdr", &stem[..stem.len() - 4]))
    } else {
        path.to_path_buf()
    };
    let bytes = read_maybe_gz(&hdr_path, "NIfTI file")?;
    let err = |m: String| anyhow!("{}: {m}", hdr_path.display());
    let h = parse_header(&bytes).map_err(err)?;
    for a in 1..=3 {
        let p = h.pixdim[a];
        if !(p.is_finite() && p > 0.0) {
            return Err(err(format!(
                "pixdim[{a}] = {p}: expected a positive voxel size along axis {a}"
            )));
        }
    }
    let (data_bytes, data_file) = if h.single_file {
        (bytes, hdr_path.clone())
    } else {
        let img = image_path(&hdr_path).ok_or_else(|| {
            err("a header/image pair (magic ni1/ni2) without its .img file next to it".into())
        })?;
        (read_maybe_gz(&img, "NIfTI image file")?, img)
    };
    let size = match h.datatype {
        2 | 256 => 1,
        4 | 512 => 2,
        8 | 16 | 768 => 4,
        64 | 1024 | 1280 => 8,
        other => {
            return Err(err(format!(
                "NIfTI datatype {other} is not supported \
                 (u8, i8, i16, u16, i32, u32, i64, u64, f32, f64 are)"
            )))
        }
    };
    let n = h.dims.iter().product::<usize>();
    let off = h.vox_offset;
    if data_bytes.len() < off + n * size {
        bail!(
            "{}: truncated: {n} voxels of {size} bytes need {} bytes after offset {off}, found {}",
            data_file.display(),
            n * size,
            data_bytes.len().saturating_sub(off)
        );
    }
    let mut values: Vec<f32> = data_bytes[off..off + n * size]
        .chunks_exact(size)
        .map(|c| {
            let mut b8 = [0u8; 8];
            b8[..size].copy_from_slice(c);
            if h.big_endian {
                b8[..size].reverse();
            }
            let b2 = [b8[0], b8[1]];
            let b4 = [b8[0], b8[1], b8[2], b8[3]];
            match h.datatype {
                2 => c[0] as f32,
                256 => c[0] as i8 as f32,
                4 => i16::from_le_bytes(b2) as f32,
                512 => u16::from_le_bytes(b2) as f32,
                8 => i32::from_le_bytes(b4) as f32,
                768 => u32::from_le_bytes(b4) as f32,
                16 => f32::from_le_bytes(b4),
                1024 => i64::from_le_bytes(b8) as f32,
                1280 => u64::from_le_bytes(b8) as f32,
                _ => f64::from_le_bytes(b8) as f32,
            }
        })
        .collect();
    let (slope, inter) = (h.slope, h.inter);
    if slope != 0.0 && slope.is_finite() && inter.is_finite() && (slope != 1.0 || inter != 0.0) {
        values
            .iter_mut()
            .for_each(|v| *v = (*v as f64 * slope + inter) as f32);
    }
    let affine = affine(&h);
    // The voxel size is the affine's where there is one (it places the
    // voxels in the world; pixdim may disagree), else pixdim's.
    let spacing = match &affine {
        Some(a) => crate::geom::affine::spacing(a),
        None => [1, 2, 3].map(|a| h.pixdim[a] * h.unit),
    };
    if let Some(a) = &affine {
        if crate::geom::affine::det3(a) == 0.0 {
            let form = if h.sform_code > 0 { "sform" } else { "qform" };
            return Err(err(format!(
                "the {form} is degenerate (its 3x3 part is singular)"
            )));
        }
    }
    let [nx, ny, nz] = h.dims;
    let data = Array3::from_shape_vec((nz, ny, nx), values)?;
    Ok(Volume {
        data,
        spacing: Some(spacing),
        affine,
        label_names: Vec::new(),
    })
}

/// A minimal NIfTI-1 (`n+1`, f32, little endian, spacing in mm, no
/// orientation) writer, for tests and conversions.
pub fn bytes(data: &Array3<f32>, spacing_m: [f64; 3]) -> Vec<u8> {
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
