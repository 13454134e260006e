//! DICOM reader (through the dicom-rs crates): a directory holding one
//! series of single-frame CT/MR files, or one multi-frame file (classic or
//! enhanced, whose geometry sits in functional groups).
//!
//! - Slices are sorted by ImagePositionPatient projected on the slice
//!   normal (row x column direction), never by file name or InstanceNumber.
//! - In-plane spacing is PixelSpacing; the slice spacing is the position
//!   step, which must be the same between every pair of neighbours.
//! - Values are the modality values: RescaleSlope and RescaleIntercept are
//!   applied (Hounsfield units for CT).
//! - The affine is built from ImageOrientationPatient and the positions
//!   (DICOM's LPS millimetres, turned into RAS metres).

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use dicom_dictionary_std::tags;
use dicom_object::{DefaultDicomObject, InMemDicomObject, Tag};
use dicom_pixeldata::PixelDecoder;
use dicom_transfer_syntax_registry::{TransferSyntaxIndex, TransferSyntaxRegistry};
use ndarray::Array3;
use rayon::prelude::*;

use super::Volume;

/// Whether `path` is a file in the DICOM file format ("DICM" after the
/// 128-byte preamble).
pub fn is_dicom_file(path: &Path) -> bool {
    use std::io::Read as _;
    let mut head = [0u8; 132];
    std::fs::File::open(path)
        .and_then(|mut f| f.read_exact(&mut head))
        .map(|_| &head[128..132] == b"DICM")
        .unwrap_or(false)
}

/// Whether a directory holds DICOM files (judged by its first regular
/// file in name order).
pub fn is_dicom_dir(dir: &Path) -> bool {
    files_in(dir).map(|f| !f.is_empty()).unwrap_or(false)
}

fn files_in(dir: &Path) -> Result<Vec<PathBuf>> {
    let mut files: Vec<PathBuf> = std::fs::read_dir(dir)
        .map_err(|e| anyhow!("{}: cannot list directory: {e}", dir.display()))?
        .filter_map(|e| e.ok().map(|e| e.path()))
        .filter(|p| p.is_file() && is_dicom_file(p))
        .collect();
    files.sort();
    Ok(files)
}

/// Where one frame sits, in LPS millimetres.
#[derive(Clone, Copy)]
struct FrameGeometry {
    position: [f64; 3],
    orientation: [f64; 6],
    pixel_spacing: [f64; 2],
}

struct Instance {
    file: PathBuf,
    series: String,
    description: String,
    rows: usize,
    columns: usize,
    frames: Vec<FrameGeometry>,
    /// Spacing between slices as stated, for a lone slice.
    stated_gap: Option<f64>,
    object: DefaultDicomObject,
}

fn floats(obj: &InMemDicomObject, tag: Tag) -> Option<Vec<f64>> {
    obj.get(tag).and_then(|e| e.to_multi_float64().ok())
}

fn text(obj: &InMemDicomObject, tag: Tag) -> Option<String> {
    obj.get(tag)
        .and_then(|e| e.to_str().ok())
        .map(|s| s.trim_end_matches(['\0', ' ']).to_string())
}

/// The first item of sequence `seq` in `obj`.
fn item(obj: &InMemDicomObject, seq: Tag) -> Option<&InMemDicomObject> {
    obj.get(seq).and_then(|e| e.items()).and_then(|i| i.first())
}

/// An attribute looked up where enhanced files keep it (the frame's own
/// functional group, then the shared one, inside sequence `seq`) and
/// then at the top level, where classic files keep it.
fn grouped(
    obj: &InMemDicomObject,
    frame: Option<&InMemDicomObject>,
    seq: Tag,
    tag: Tag,
) -> Option<Vec<f64>> {
    let shared = item(obj, tags::SHARED_FUNCTIONAL_GROUPS_SEQUENCE);
    [frame, shared]
        .into_iter()
        .flatten()
        .find_map(|g| item(g, seq).and_then(|s| floats(s, tag)))
        .or_else(|| floats(obj, tag))
}

/// A directory holding several series, none of them chosen: the tools
/// add how to choose.
#[derive(Debug)]
pub struct SeveralSeries(pub String);

impl std::fmt::Display for SeveralSeries {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for SeveralSeries {}

/// One DICOM file's geometry and data; `None` for a file without pixel
/// data (a DICOMDIR, a structured report, a presentation state: scanner
/// exports put them beside the images).
fn open(file: &Path) -> Result<Option<Instance>> {
    let err = |m: String| anyhow!("{}: {m}", file.display());
    let object = dicom_object::open_file(file)
        .map_err(|e| err(format!("not a readable DICOM file ({e})")))?;
    if object.get(tags::PIXEL_DATA).is_none() {
        return Ok(None);
    }
    let uid = object.meta().transfer_syntax().to_string();
    match TransferSyntaxRegistry.get(&uid) {
        Some(ts) if ts.can_decode_all() => {}
        Some(ts) => {
            return Err(err(format!(
                "pixel data in transfer syntax {} ({uid}) cannot be decoded by this build; \
                 decompress the series first (e.g. gdcmconv --raw or dcmdjpeg)",
                ts.name()
            )))
        }
        None => return Err(err(format!("unknown transfer syntax {uid}"))),
    }
    let obj: &InMemDicomObject = &object;
    let int = |tag: Tag, what: &str| -> Result<usize> {
        obj.get(tag)
            .and_then(|e| e.to_int::<i64>().ok())
            .filter(|v| *v > 0)
            .map(|v| v as usize)
            .ok_or_else(|| err(format!("no valid {what}")))
    };
    let rows = int(tags::ROWS, "Rows (0028,0010)")?;
    let columns = int(tags::COLUMNS, "Columns (0028,0011)")?;
    if let Some(s) = obj
        .get(tags::SAMPLES_PER_PIXEL)
        .and_then(|e| e.to_int::<i64>().ok())
    {
        if s != 1 {
            return Err(err(format!(
                "{s} samples per pixel: only grayscale (1 sample) images are volumes"
            )));
        }
    }
    if let Some(p) = text(obj, tags::PHOTOMETRIC_INTERPRETATION) {
        if !p.starts_with("MONOCHROME") {
            return Err(err(format!(
                "photometric interpretation {p}: only grayscale (MONOCHROME1/2) images are volumes"
            )));
        }
    }
    let n_frames = obj
        .get(tags::NUMBER_OF_FRAMES)
        .and_then(|e| e.to_int::<i64>().ok())
        .unwrap_or(1)
        .max(1) as usize;
    let per_frame: Vec<&InMemDicomObject> = obj
        .get(tags::PER_FRAME_FUNCTIONAL_GROUPS_SEQUENCE)
        .and_then(|e| e.items())
        .map(|items| items.iter().collect())
        .unwrap_or_default();
    if !per_frame.is_empty() && per_frame.len() != n_frames {
        return Err(err(format!(
            "{} per-frame functional groups for {n_frames} frames",
            per_frame.len()
        )));
    }
    let mut frames = Vec::with_capacity(n_frames);
    for f in 0..n_frames {
        let g = per_frame.get(f).copied();
        let which = if n_frames > 1 {
            format!(" of frame {}", f + 1)
        } else {
            String::new()
        };
        let pixel_spacing = grouped(obj, g, tags::PIXEL_MEASURES_SEQUENCE, tags::PIXEL_SPACING)
            .filter(|v| v.len() == 2 && v.iter().all(|x| x.is_finite() && *x > 0.0))
            .ok_or_else(|| {
                err(format!(
                    "no valid PixelSpacing (0028,0030){which}: expected the in-plane voxel size"
                ))
            })?;
        let orientation = grouped(
            obj,
            g,
            tags::PLANE_ORIENTATION_SEQUENCE,
            tags::IMAGE_ORIENTATION_PATIENT,
        )
        .filter(|v| v.len() == 6)
        .ok_or_else(|| {
            err(format!(
                "no valid ImageOrientationPatient (0020,0037){which}"
            ))
        })?;
        let position = grouped(
            obj,
            g,
            tags::PLANE_POSITION_SEQUENCE,
            tags::IMAGE_POSITION_PATIENT,
        )
        .filter(|v| v.len() == 3)
        .ok_or_else(|| err(format!("no valid ImagePositionPatient (0020,0032){which}")))?;
        frames.push(FrameGeometry {
            position: [position[0], position[1], position[2]],
            orientation: std::array::from_fn(|i| orientation[i]),
            pixel_spacing: [pixel_spacing[0], pixel_spacing[1]],
        });
    }
    let stated_gap = [tags::SPACING_BETWEEN_SLICES, tags::SLICE_THICKNESS]
        .into_iter()
        .find_map(|t| {
            grouped(
                obj,
                per_frame.first().copied(),
                tags::PIXEL_MEASURES_SEQUENCE,
                t,
            )
            .and_then(|v| v.first().copied())
            .filter(|x| x.is_finite() && *x > 0.0)
        });
    Ok(Some(Instance {
        file: file.to_path_buf(),
        series: text(obj, tags::SERIES_INSTANCE_UID).unwrap_or_default(),
        description: text(obj, tags::SERIES_DESCRIPTION).unwrap_or_default(),
        rows,
        columns,
        frames,
        stated_gap,
        object,
    }))
}

fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}

fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}

/// Read a DICOM series (a directory) or one DICOM file; `series` picks a
/// SeriesInstanceUID when the directory holds several. Also returns the
/// files of the series read.
pub fn read(path: &Path, series: Option<&str>) -> Result<(Volume, Vec<PathBuf>)> {
    let files = if path.is_dir() {
        let f = files_in(path)?;
        if f.is_empty() {
            bail!(
                "{}: no DICOM files (none has the DICM marker)",
                path.display()
            );
        }
        f
    } else {
        vec![path.to_path_buf()]
    };
    let opened: Vec<Option<Instance>> = files.par_iter().map(|f| open(f)).collect::<Result<_>>()?;
    let skipped = opened.iter().filter(|o| o.is_none()).count();
    let mut instances: Vec<Instance> = opened.into_iter().flatten().collect();
    if instances.is_empty() {
        bail!(
            "{}: no DICOM image: none of its {} DICOM file(s) holds pixel data (0x7FE0,0x0010)",
            path.display(),
            files.len()
        );
    }
    if skipped > 0 {
        log::info!(
            "{}: skipped {skipped} DICOM file(s) without pixel data (DICOMDIR, reports, presentation states)",
            path.display()
        );
    }

    // One series: the only one, or the chosen one.
    let mut by_series: BTreeMap<String, (String, usize)> = BTreeMap::new();
    for i in &instances {
        let e = by_series
            .entry(i.series.clone())
            .or_insert((i.description.clone(), 0));
        e.1 += 1;
    }
    let list = || {
        by_series
            .iter()
            .map(|(uid, (d, n))| format!("{uid} (\"{d}\", {n} files)"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    match series {
        Some(uid) => {
            if !by_series.contains_key(uid) {
                bail!(
                    "{}: no series {uid}; the series are {}",
                    path.display(),
                    list()
                );
            }
            instances.retain(|i| i.series == uid);
        }
        None if by_series.len() > 1 => {
            return Err(SeveralSeries(format!(
                "{}: holds {} series; choose one by its SeriesInstanceUID: {}",
                path.display(),
                by_series.len(),
                list()
            ))
            .into())
        }
        None => {}
    }

    // Every frame of the series, with the same grid and orientation.
    let first = &instances[0];
    let (rows, columns) = (first.rows, first.columns);
    let g0 = first.frames[0];
    let name = |i: &Instance, f: usize| {
        if i.frames.len() > 1 {
            format!("frame {} of {}", f + 1, i.file.display())
        } else {
            i.file.display().to_string()
        }
    };
    let mut slices: Vec<(f64, usize, usize)> = Vec::new();
    let r = [g0.orientation[0], g0.orientation[1], g0.orientation[2]];
    let c = [g0.orientation[3], g0.orientation[4], g0.orientation[5]];
    let normal = cross(r, c);
    let len = dot(normal, normal).sqrt();
    if (len - 1.0).abs() > 1e-3 || dot(r, c).abs() > 1e-3 {
        bail!(
            "{}: ImageOrientationPatient {:?} is not two orthogonal unit vectors",
            first.file.display(),
            g0.orientation
        );
    }
    // Text fields round the cosines; a unit normal keeps a lone slice's
    // thickness exact.
    let normal = normal.map(|x| x / len);
    for (ii, inst) in instances.iter().enumerate() {
        if (inst.rows, inst.columns) != (rows, columns) {
            bail!(
                "{}: {}x{} pixels but {} has {}x{}; one series must have one image size",
                inst.file.display(),
                inst.columns,
                inst.rows,
                first.file.display(),
                columns,
                rows
            );
        }
        for (fi, g) in inst.frames.iter().enumerate() {
            let same_orientation =
                (0..6).all(|k| (g.orientation[k] - g0.orientation[k]).abs() < 1e-4);
            let same_spacing = (0..2).all(|k| {
                (g.pixel_spacing[k] - g0.pixel_spacing[k]).abs() < 1e-4 * g0.pixel_spacing[k]
            });
            if !same_orientation || !same_spacing {
                bail!(
                    "{}: orientation or pixel spacing differs from {} ({:?} {:?} against {:?} {:?})",
                    name(inst, fi),
                    name(first, 0),
                    g.orientation,
                    g.pixel_spacing,
                    g0.orientation,
                    g0.pixel_spacing
                );
            }
            slices.push((dot(g.position, normal), ii, fi));
        }
    }
    slices.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.cmp(&b.1)).then(a.2.cmp(&b.2)));
    let slice_name = |s: &(f64, usize, usize)| name(&instances[s.1], s.2);
    let position = |s: &(f64, usize, usize)| instances[s.1].frames[s.2].position;

    // Equal gaps: each one against the median, so the odd pair is named.
    let nz = slices.len();
    let step: [f64; 3] = if nz > 1 {
        let mut gaps: Vec<f64> = slices.windows(2).map(|w| w[1].0 - w[0].0).collect();
        gaps.sort_by(f64::total_cmp);
        let gap = gaps[gaps.len() / 2];
        for w in slices.windows(2) {
            let d = w[1].0 - w[0].0;
            if d.abs() < 1e-6 {
                bail!(
                    "{} and {} lie at the same position ({:.4} mm along the normal); \
                     a series holds each slice once",
                    slice_name(&w[0]),
                    slice_name(&w[1]),
                    w[0].0
                );
            }
            if (d - gap).abs() > (0.01 * gap).max(1e-3) {
                bail!(
                    "{} and {} are {d:.4} mm apart, the others {gap:.4} mm; \
                     expected equal slice gaps (is a slice missing?)",
                    slice_name(&w[0]),
                    slice_name(&w[1])
                );
            }
        }
        let (p0, p1) = (position(&slices[0]), position(&slices[nz - 1]));
        std::array::from_fn(|k| (p1[k] - p0[k]) / (nz - 1) as f64)
    } else {
        let gap = first.stated_gap.ok_or_else(|| {
            anyhow!(
                "{}: a single slice without SpacingBetweenSlices or SliceThickness: \
                 its thickness is unknown",
                first.file.display()
            )
        })?;
        normal.map(|n| n * gap)
    };

    // Voxel values: modality values (rescale applied), each frame rows x
    // columns, row-major.
    let per_frame = rows * columns;
    let decoded: Vec<Vec<f32>> = instances
        .par_iter()
        .map(|inst| {
            let d = inst.object.decode_pixel_data().map_err(|e| {
                let uid = inst.object.meta().transfer_syntax();
                let name = TransferSyntaxRegistry
                    .get(uid)
                    .map(|t| t.name())
                    .unwrap_or(uid);
                anyhow!(
                    "{}: cannot decode its {name} ({uid}) pixel data ({e})",
                    inst.file.display()
                )
            })?;
            let v: Vec<f32> = d
                .to_vec()
                .map_err(|e| anyhow!("{}: cannot convert pixel data ({e})", inst.file.display()))?;
            if v.len() < per_frame * inst.frames.len() {
                bail!(
                    "{}: pixel data holds {} values, expected {} frames of {columns}x{rows}",
                    inst.file.display(),
                    v.len(),
                    inst.frames.len()
                );
            }
            Ok(v)
        })
        .collect::<Result<_>>()?;
    let mut data = Vec::with_capacity(per_frame * nz);
    for s in &slices {
        let off = s.2 * per_frame;
        data.extend_from_slice(&decoded[s.1][off..off + per_frame]);
    }
    let data = Array3::from_shape_vec((nz, rows, columns), data)?;

    // Affine: column spacing along the row direction (index x), row
    // spacing along the column direction (index y), the step along z;
    // LPS millimetres to RAS metres.
    let (dx, dy) = (g0.pixel_spacing[1], g0.pixel_spacing[0]);
    let p0 = position(&slices[0]);
    let lps_to_ras = [-1e-3, -1e-3, 1e-3];
    let mut affine = [[0.0; 4]; 4];
    for k in 0..3 {
        affine[k][0] = lps_to_ras[k] * r[k] * dx;
        affine[k][1] = lps_to_ras[k] * c[k] * dy;
        affine[k][2] = lps_to_ras[k] * step[k];
        affine[k][3] = lps_to_ras[k] * p0[k];
    }
    affine[3][3] = 1.0;
    // Negated zeros print as -0; store plain zeros.
    affine = affine.map(|row| row.map(|x| x + 0.0));
    let dz = dot(step, step).sqrt();
    let volume = Volume {
        data,
        spacing: Some([dx * 1e-3, dy * 1e-3, dz * 1e-3]),
        affine: Some(affine),
        label_names: Vec::new(),
    };
    Ok((volume, instances.into_iter().map(|i| i.file).collect()))
}
