//! NRRD reader (3D Slicer's default): `.nrrd` with attached data and
//! `.nhdr` with a detached data file; raw, gzip or ascii encoding.
//!
//! `space directions` and `space origin` become the voxel-to-world affine
//! (LPS and LAS spaces turned into RAS); without them, `spacings` gives the
//! voxel size only. A 3D Slicer segmentation (`.seg.nrrd`) names its label
//! values in `SegmentN_Name` / `SegmentN_LabelValue` key/value pairs.

use std::collections::BTreeMap;
use std::io::Read as _;
use std::path::Path;

use anyhow::{anyhow, Context as _, Result};
use ndarray::Array3;

use super::Volume;
use crate::geom::affine::Affine;

#[derive(Clone, Copy)]
enum Kind {
    I8,
    U8,
    I16,
    U16,
    I32,
    U32,
    I64,
    U64,
    F32,
    F64,
}

impl Kind {
    fn parse(s: &str) -> Option<Kind> {
        Some(match s {
            "signed char" | "int8" | "int8_t" => Kind::I8,
            "uchar" | "unsigned char" | "uint8" | "uint8_t" => Kind::U8,
            "short" | "short int" | "signed short" | "signed short int" | "int16" | "int16_t" => {
                Kind::I16
            }
            "ushort" | "unsigned short" | "unsigned short int" | "uint16" | "uint16_t" => Kind::U16,
            "int" | "signed int" | "int32" | "int32_t" => Kind::I32,
            "uint" | "unsigned int" | "uint32" | "uint32_t" => Kind::U32,
            "longlong"
            | "long long"
            | "long long int"
            | "signed long long"
            | "signed long long int"
            | "int64"
            | "int64_t" => Kind::I64,
            "ulonglong"
            | "unsigned long long"
            | "unsigned long long int"
            | "uint64"
            | "uint64_t" => Kind::U64,
            "float" => Kind::F32,
            "double" => Kind::F64,
            _ => return None,
        })
    }
    fn size(self) -> usize {
        match self {
            Kind::I8 | Kind::U8 => 1,
            Kind::I16 | Kind::U16 => 2,
            Kind::I32 | Kind::U32 | Kind::F32 => 4,
            Kind::I64 | Kind::U64 | Kind::F64 => 8,
        }
    }
    /// One little-endian sample.
    fn value(self, b: &[u8]) -> f32 {
        let mut b8 = [0u8; 8];
        b8[..b.len()].copy_from_slice(b);
        let b2 = [b8[0], b8[1]];
        let b4 = [b8[0], b8[1], b8[2], b8[3]];
        match self {
            Kind::I8 => b[0] as i8 as f32,
            Kind::U8 => b[0] as f32,
            Kind::I16 => i16::from_le_bytes(b2) as f32,
            Kind::U16 => u16::from_le_bytes(b2) as f32,
            Kind::I32 => i32::from_le_bytes(b4) as f32,
            Kind::U32 => u32::from_le_bytes(b4) as f32,
            Kind::I64 => i64::from_le_bytes(b8) as f32,
            Kind::U64 => u64::from_le_bytes(b8) as f32,
            Kind::F32 => f32::from_le_bytes(b4),
            Kind::F64 => f64::from_le_bytes(b8) as f32,
        }
    }
}

/// Parse "(a,b,c)" into three numbers.
fn vector(s: &str) -> Option<[f64; 3]> {
    let inner = s.trim().strip_prefix('(')?.strip_suffix(')')?;
    let v: Vec<f64> = inner
        .split(',')
        .map(|t| t.trim().parse::<f64>())
        .collect::<std::result::Result<_, _>>()
        .ok()?;
    <[f64; 3]>::try_from(v).ok()
}

/// The vectors of a `space directions` line: "(..) (..) (..)".
fn vectors(s: &str) -> Option<Vec<[f64; 3]>> {
    let mut out = Vec::new();
    let mut rest = s.trim();
    while !rest.is_empty() {
        // A "none" (non-spatial) axis makes this no 3-D volume.
        if rest.starts_with("none") {
            return None;
        }
        let end = rest.find(')')?;
        out.push(vector(&rest[..=end])?);
        rest = rest[end + 1..].trim_start();
    }
    Some(out)
}

/// Read a NRRD volume.
pub fn read(path: &Path) -> Result<Volume> {
    let bytes = std::fs::read(path)
        .with_context(|| format!("{}: cannot read NRRD file", path.display()))?;
    let err = |m: String| anyhow!("{}: {m}", path.display());
    if !bytes.starts_with(b"NRRD000") {
        return Err(err("not a NRRD file (no NRRD000x magic line)".into()));
    }
    // The header ends at the first empty line (or at the end of a .nhdr).
    let mut fields: BTreeMap<String, String> = BTreeMap::new();
    let mut keys: BTreeMap<String, String> = BTreeMap::new();
    let mut pos = 0;
    let mut data_start = bytes.len();
    let mut first = true;
    while pos < bytes.len() {
        let end = bytes[pos..]
            .iter()
            .position(|&b| b == b'\n')
            .map(|e| pos + e)
            .unwrap_or(bytes.len());
        let line = String::from_utf8_lossy(&bytes[pos..end])
            .trim_end_matches('\r')
            .to_string();
        pos = (end + 1).min(bytes.len());
        if first {
            first = false;
            continue;
        }
        if line.is_empty() {
            data_start = pos;
            break;
        }
        if line.starts_with('#') {
            continue;
        }
        if let Some((k, v)) = line.split_once(":=") {
            keys.insert(k.to_string(), v.to_string());
        } else if let Some((k, v)) = line.split_once(": ") {
            fields.insert(k.trim().to_ascii_lowercase(), v.trim().to_string());
        } else {
            return Err(err(format!(
                "header line {line:?} is neither a field nor a key"
            )));
        }
    }
    let field = |names: &[&str]| names.iter().find_map(|n| fields.get(*n).cloned());
    let kind_name = field(&["type"]).ok_or_else(|| err("no \"type\" field".into()))?;
    let kind = Kind::parse(&kind_name)
        .ok_or_else(|| err(format!("sample type {kind_name:?} is not supported")))?;
    let dimension: usize = field(&["dimension"])
        .and_then(|d| d.parse().ok())
        .ok_or_else(|| err("no valid \"dimension\" field".into()))?;
    let sizes: Vec<usize> = field(&["sizes"])
        .ok_or_else(|| err("no \"sizes\" field".into()))?
        .split_whitespace()
        .map(|s| s.parse::<usize>())
        .collect::<std::result::Result<_, _>>()
        .map_err(|_| err("\"sizes\" must be whole numbers".into()))?;
    if sizes.len() != dimension {
        return Err(err(format!(
            "\"sizes\" has {} entries but dimension is {dimension}",
            sizes.len()
        )));
    }
    // A trailing axis of size 1 is kept as 3-D; anything else must be 3-D.
    let dims: [usize; 3] = match sizes.as_slice() {
        [x, y, z] => [*x, *y, *z],
        [x, y, z, 1] => [*x, *y, *z],
        [x, y] => [*x, *y, 1],
        _ => {
            return Err(err(format!(
                "a {dimension}-D volume (sizes {sizes:?}): only 3-D volumes are supported \
                 (a multi-layer segmentation must be exported as one label map)"
            )))
        }
    };
    if dims.contains(&0) {
        return Err(err(format!("\"sizes\" {sizes:?} holds no voxels")));
    }
    let encoding = field(&["encoding"]).unwrap_or_else(|| "raw".into());
    let big = match field(&["endian"]).as_deref() {
        Some("big") => true,
        None | Some("little") => false,
        Some(e) => return Err(err(format!("endian {e:?}: expected little or big"))),
    };
    let n = dims.iter().product::<usize>();

    // The data: attached after the blank line, or in a detached file.
    let (raw, data_path) = match field(&["data file", "datafile"]) {
        Some(f) => {
            if f.starts_with("LIST") || f.contains('%') {
                return Err(err(format!(
                    "data file {f:?}: multi-file data is not supported"
                )));
            }
            let p = path.parent().unwrap_or(Path::new("")).join(&f);
            let b = std::fs::read(&p).with_context(|| {
                format!(
                    "{}: cannot read its data file {}",
                    path.display(),
                    p.display()
                )
            })?;
            (b, p)
        }
        None => (bytes[data_start..].to_vec(), path.to_path_buf()),
    };
    let derr = |m: String| anyhow!("{}: {m}", data_path.display());
    let skip: usize = field(&["byte skip", "byteskip"])
        .map(|s| s.parse().unwrap_or(0))
        .unwrap_or(0);
    let mut values: Vec<f32> = match encoding.as_str() {
        "raw" | "gzip" | "gz" => {
            let decoded = if encoding == "raw" {
                raw
            } else {
                let mut out = Vec::new();
                flate2::read::GzDecoder::new(&raw[..])
                    .read_to_end(&mut out)
                    .map_err(|e| derr(format!("corrupt gzip data: {e}")))?;
                out
            };
            let size = kind.size();
            let body = decoded.get(skip..).unwrap_or(&[]);
            if body.len() < n * size {
                return Err(derr(format!(
                    "truncated: {n} samples of {size} bytes need {} bytes, found {}",
                    n * size,
                    body.len()
                )));
            }
            body[..n * size]
                .chunks_exact(size)
                .map(|c| {
                    let mut b = c.to_vec();
                    if big {
                        b.reverse();
                    }
                    kind.value(&b)
                })
                .collect()
        }
        "ascii" | "text" | "txt" => {
            let text = String::from_utf8_lossy(&raw);
            let v: Vec<f32> = text
                .split_whitespace()
                .map(|t| t.parse::<f32>())
                .collect::<std::result::Result<_, _>>()
                .map_err(|_| derr("ascii data holds a token that is not a number".into()))?;
            if v.len() < n {
                return Err(derr(format!("ascii data holds {} of {n} samples", v.len())));
            }
            v[..n].to_vec()
        }
        other => {
            return Err(err(format!(
                "encoding {other:?} is not supported (raw, gzip and ascii are)"
            )))
        }
    };
    values.truncate(n);

    let unit = match field(&["space units"]) {
        None => 1e-3,
        Some(u) => {
            let units: Vec<&str> = u.split_whitespace().map(|s| s.trim_matches('"')).collect();
            let one = |s: &str| match s {
                "mm" | "millimeter" | "millimeters" => Some(1e-3),
                "m" | "meter" | "meters" => Some(1.0),
                "um" | "µm" | "micron" | "microns" => Some(1e-6),
                _ => None,
            };
            let first = units.first().and_then(|s| one(s));
            match first {
                Some(f) if units.iter().all(|s| one(s) == Some(f)) => f,
                _ => return Err(err(format!("space units {u:?}: expected mm, m or um"))),
            }
        }
    };
    // Axes to negate to reach RAS.
    let flip: [f64; 3] = match field(&["space"]).as_deref() {
        None => [1.0; 3],
        Some("left-posterior-superior" | "LPS") => [-1.0, -1.0, 1.0],
        Some("left-anterior-superior" | "LAS") => [-1.0, 1.0, 1.0],
        Some("right-anterior-superior" | "RAS" | "scanner-xyz" | "3D-right-handed") => [1.0; 3],
        Some(s) => {
            return Err(err(format!(
                "space {s:?} is not supported (LPS, LAS, RAS, scanner-xyz, 3D-right-handed are)"
            )))
        }
    };
    let mut affine: Option<Affine> = None;
    let mut spacing: Option<[f64; 3]> = None;
    if let Some(d) = field(&["space directions"]) {
        let v = vectors(&d).filter(|v| v.len() == 3).ok_or_else(|| {
            err(format!(
                "space directions {d:?}: expected three (x,y,z) vectors"
            ))
        })?;
        let origin = match field(&["space origin"]) {
            Some(o) => {
                vector(&o).ok_or_else(|| err(format!("space origin {o:?}: expected (x,y,z)")))?
            }
            None => [0.0; 3],
        };
        let mut a = [[0.0; 4]; 4];
        for r in 0..3 {
            for c in 0..3 {
                a[r][c] = flip[r] * v[c][r] * unit;
            }
            a[r][3] = flip[r] * origin[r] * unit;
        }
        a[3][3] = 1.0;
        let a = a.map(|row| row.map(|x| x + 0.0)); // no negated zeros
        let s = crate::geom::affine::spacing(&a);
        if s.iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(err(format!(
                "space directions {d:?}: a zero or invalid axis"
            )));
        }
        spacing = Some(s);
        affine = Some(a);
    } else if let Some(sp) = field(&["spacings"]) {
        let s: Vec<f64> = sp
            .split_whitespace()
            .map(|t| t.parse::<f64>())
            .collect::<std::result::Result<_, _>>()
            .map_err(|_| err(format!("spacings {sp:?}: expected numbers")))?;
        if s.len() < 3 || s[..3].iter().any(|x| !(x.is_finite() && *x > 0.0)) {
            return Err(err(format!(
                "spacings {sp:?}: expected three positive sizes"
            )));
        }
        spacing = Some([s[0] * unit, s[1] * unit, s[2] * unit]);
    }

    // Slicer segment names: SegmentN_Name with SegmentN_LabelValue.
    let mut label_names = Vec::new();
    for (k, name) in &keys {
        if let Some(idx) = k
            .strip_prefix("Segment")
            .and_then(|r| r.strip_suffix("_Name"))
        {
            let value = keys
                .get(&format!("Segment{idx}_LabelValue"))
                .and_then(|v| v.trim().parse::<i64>().ok())
                .unwrap_or(idx.parse::<i64>().map(|i| i + 1).unwrap_or(0));
            label_names.push((value, name.trim().to_string()));
        }
    }
    label_names.sort();

    let [nx, ny, nz] = dims;
    let data = Array3::from_shape_vec((nz, ny, nx), values)?;
    Ok(Volume {
        data,
        spacing,
        affine,
        label_names,
    })
}
