//! Schema-agnostic inspection and comparison of voxsim files (vx-info,
//! vx-diff): walk every group, read every numeric dataset as f64.

use std::path::Path;

use anyhow::{anyhow, Result};
use hdf5::types::TypeDescriptor;
use hdf5::{Group, Location};
use serde::Serialize;

use super::{open_any, Provenance, PROVENANCE_ATTRS};

/// Statistics of one dataset.
#[derive(Debug, Clone, Serialize)]
pub struct DatasetInfo {
    pub name: String,
    pub shape: Vec<usize>,
    pub dtype: String,
    pub units: Option<String>,
    pub min: Option<f64>,
    pub max: Option<f64>,
    pub mean: Option<f64>,
}

/// Everything vx-info prints.
#[derive(Debug, Clone, Serialize)]
pub struct FileReport {
    pub file: String,
    pub schema: Option<String>,
    pub schema_version: Option<Vec<u32>>,
    pub creator: String,
    pub command_line: String,
    pub created: String,
    pub inputs: Vec<(String, String)>,
    pub history: Vec<String>,
    /// Non-provenance attributes of every object, "object:attr" -> value text.
    pub attributes: Vec<(String, String)>,
    pub datasets: Vec<DatasetInfo>,
}

fn dtype_text(td: &TypeDescriptor) -> String {
    match td {
        TypeDescriptor::Integer(s) => format!("i{}", *s as usize * 8),
        TypeDescriptor::Unsigned(s) => format!("u{}", *s as usize * 8),
        TypeDescriptor::Float(s) => format!("f{}", *s as usize * 8),
        other => format!("{other}"),
    }
}

fn is_numeric(td: &TypeDescriptor) -> bool {
    matches!(
        td,
        TypeDescriptor::Integer(_)
            | TypeDescriptor::Unsigned(_)
            | TypeDescriptor::Float(_)
            | TypeDescriptor::Boolean
    )
}

/// Names of all datasets below `group`, depth first, sorted by name.
fn walk(
    group: &Group,
    prefix: &str,
    out: &mut Vec<String>,
    groups: &mut Vec<String>,
) -> Result<()> {
    let mut names = group.member_names()?;
    names.sort();
    for name in names {
        let path = format!("{prefix}/{name}");
        if let Ok(g) = group.group(&name) {
            groups.push(path.clone());
            walk(&g, &path, out, groups)?;
        } else if group.dataset(&name).is_ok() {
            out.push(path);
        }
    }
    Ok(())
}

/// A stored string for display; invalid UTF-8 shows as U+FFFD (the hdf5
/// crate's `as_str` would assume it valid).
fn lossy(bytes: &[u8]) -> String {
    String::from_utf8_lossy(bytes).into_owned()
}

/// Text of an attribute value (numbers and strings; arrays as lists).
fn attr_text(loc: &Location, name: &str) -> String {
    let Ok(a) = loc.attr(name) else {
        return "?".into();
    };
    let td = a.dtype().and_then(|t| t.to_descriptor());
    match td {
        Ok(TypeDescriptor::VarLenUnicode)
        | Ok(TypeDescriptor::VarLenAscii)
        | Ok(TypeDescriptor::FixedAscii(_))
        | Ok(TypeDescriptor::FixedUnicode(_)) => {
            let one = |s: String| format!("{s:?}");
            if a.ndim() == 0 {
                a.read_scalar::<hdf5::types::VarLenUnicode>()
                    .map(|s| one(lossy(s.as_bytes())))
                    .or_else(|_| {
                        a.read_scalar::<hdf5::types::VarLenAscii>()
                            .map(|s| one(lossy(s.as_bytes())))
                    })
                    .unwrap_or_else(|_| "?".into())
            } else {
                a.read_raw::<hdf5::types::VarLenUnicode>()
                    .map(|v| {
                        format!(
                            "{:?}",
                            v.iter().map(|s| lossy(s.as_bytes())).collect::<Vec<_>>()
                        )
                    })
                    .unwrap_or_else(|_| "?".into())
            }
        }
        Ok(td) if is_numeric(&td) => {
            let r = a.as_reader().conversion(hdf5::Conversion::Hard);
            let integer = matches!(td, TypeDescriptor::Integer(_) | TypeDescriptor::Unsigned(_));
            // Integers print as integers (a u64 [140, 220, 71], not floats).
            let text = |x: f64| {
                if integer {
                    format!("{}", x as i128)
                } else {
                    format!("{x}")
                }
            };
            match r.read_raw::<f64>() {
                Ok(v) if a.ndim() == 0 && v.len() == 1 => text(v[0]),
                Ok(v) => format!(
                    "[{}]",
                    v.iter().map(|&x| text(x)).collect::<Vec<_>>().join(", ")
                ),
                Err(_) => "?".into(),
            }
        }
        _ => "?".into(),
    }
}

/// Numeric attribute values (for tolerant comparison), else None.
fn attr_numbers(loc: &Location, name: &str) -> Option<Vec<f64>> {
    let a = loc.attr(name).ok()?;
    let td = a.dtype().ok()?.to_descriptor().ok()?;
    if !is_numeric(&td) {
        return None;
    }
    a.as_reader()
        .conversion(hdf5::Conversion::Hard)
        .read_raw::<f64>()
        .ok()
}

fn object_location(file: &hdf5::File, obj: &str) -> Option<Location> {
    if obj == "/" {
        return Some((***file).clone());
    }
    if let Ok(g) = file.group(obj) {
        return Some((*g).clone());
    }
    file.dataset(obj).ok().map(|d| (**d).clone())
}

/// Read a numeric dataset as a flat f64 vector.
fn read_numbers(file: &hdf5::File, name: &str) -> Result<Option<Vec<f64>>> {
    let ds = file.dataset(name)?;
    let td = ds.dtype()?.to_descriptor()?;
    if !is_numeric(&td) {
        return Ok(None);
    }
    crate::memory::check_array_fits(&ds.shape(), 8, "the dataset")?;
    Ok(Some(
        ds.as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_raw::<f64>()?,
    ))
}

/// Describe a file: provenance, attributes, every dataset with statistics.
pub fn describe(path: &Path) -> Result<FileReport> {
    let r = open_any(path)?;
    let prov = Provenance::read(&r.file);
    let mut names = Vec::new();
    let mut groups = Vec::new();
    walk(&r.file.as_group()?, "", &mut names, &mut groups)
        .map_err(|e| r.err(format!("cannot list contents: {e}")))?;
    let mut attributes = Vec::new();
    for obj in std::iter::once("/".to_string())
        .chain(groups.iter().cloned())
        .chain(names.iter().cloned())
    {
        let Some(loc) = object_location(&r.file, &obj) else {
            continue;
        };
        let mut an = super::attribute_names(path, &loc, &obj)?;
        an.sort();
        for a in an {
            if (obj == "/" && PROVENANCE_ATTRS.contains(&a.as_str())) || a == "units" {
                continue;
            }
            attributes.push((format!("{obj}:{a}"), attr_text(&loc, &a)));
        }
    }
    let mut datasets = Vec::new();
    for name in &names {
        let ds = r
            .file
            .dataset(name)
            .map_err(|e| r.err(format!("dataset {name}: {e}")))?;
        let td = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| r.err(format!("dataset {name}: {e}")))?;
        let units = ds.attr("units").ok().and_then(|a| {
            a.read_scalar::<hdf5::types::VarLenUnicode>()
                .ok()
                .map(|s| lossy(s.as_bytes()))
        });
        let (mut min, mut max, mut mean) = (None, None, None);
        if let Some(v) = read_numbers(&r.file, name)
            .map_err(|e| r.err(format!("dataset {name}: cannot read: {e}")))?
        {
            if !v.is_empty() {
                min = Some(v.iter().copied().fold(f64::INFINITY, f64::min));
                max = Some(v.iter().copied().fold(f64::NEG_INFINITY, f64::max));
                mean = Some(v.iter().sum::<f64>() / v.len() as f64);
            }
        }
        datasets.push(DatasetInfo {
            name: name.clone(),
            shape: ds.shape(),
            dtype: dtype_text(&td),
            units,
            min,
            max,
            mean,
        });
    }
    Ok(FileReport {
        file: path.display().to_string(),
        schema: r.schema.clone(),
        schema_version: r.version.clone(),
        creator: prov.creator,
        command_line: prov.command_line,
        created: prov.created,
        inputs: prov.inputs,
        history: prov.history,
        attributes,
        datasets,
    })
}

impl FileReport {
    /// Human-readable text.
    pub fn to_text(&self) -> String {
        let mut s = String::new();
        s.push_str(&format!("file:     {}\n", self.file));
        let version = self
            .schema_version
            .as_ref()
            .map(|v| format!("{}.{}", v.first().unwrap_or(&0), v.get(1).unwrap_or(&0)));
        s.push_str(&format!(
            "schema:   {} {}\n",
            self.schema.as_deref().unwrap_or("(none)"),
            version.unwrap_or_default()
        ));
        s.push_str(&format!(
            "creator:  {}\ncreated:  {}\n",
            self.creator, self.created
        ));
        if !self.inputs.is_empty() {
            s.push_str("inputs:\n");
            // A stack of slices is one input of many files: show its ends.
            const SHOWN: usize = 3;
            let n = self.inputs.len();
            for (i, (p, h)) in self.inputs.iter().enumerate() {
                if n > 2 * SHOWN && i == SHOWN {
                    s.push_str(&format!(
                        "  ... {} more (vx-info --json lists all)\n",
                        n - 2 * SHOWN
                    ));
                }
                if n <= 2 * SHOWN || i < SHOWN || i >= n - SHOWN {
                    s.push_str(&format!("  {p}  sha256:{h}\n"));
                }
            }
        }
        if !self.history.is_empty() {
            s.push_str("history:\n");
            for (i, h) in self.history.iter().enumerate() {
                s.push_str(&format!("  {:>2}. {h}\n", i + 1));
            }
        }
        if !self.attributes.is_empty() {
            s.push_str("attributes:\n");
            for (k, v) in &self.attributes {
                s.push_str(&format!("  {k} = {v}\n"));
            }
        }
        s.push_str("datasets:\n");
        let w = self
            .datasets
            .iter()
            .map(|d| d.name.len())
            .max()
            .unwrap_or(0);
        for d in &self.datasets {
            let shape = format!("{:?}", d.shape);
            let units = d
                .units
                .as_deref()
                .map(|u| format!("[{u}]"))
                .unwrap_or_default();
            let stats = match (d.min, d.max, d.mean) {
                (Some(a), Some(b), Some(m)) => format!("min {a:.6e}  max {b:.6e}  mean {m:.6e}"),
                _ => String::new(),
            };
            s.push_str(&format!(
                "  {:<w$}  {:<16} {:<4} {:<8} {}\n",
                d.name, shape, d.dtype, units, stats
            ));
        }
        s
    }
}

/// One dataset or attribute that differs.
#[derive(Debug, Clone, Serialize)]
pub struct Difference {
    pub name: String,
    pub what: String,
    pub max_abs: Option<f64>,
    pub max_rel: Option<f64>,
    pub index: Option<usize>,
}

/// Result of comparing two files.
#[derive(Debug, Clone, Serialize)]
pub struct DiffReport {
    pub compared: usize,
    pub differences: Vec<Difference>,
}

/// Compare two files of the same schema dataset by dataset (and the
/// non-provenance attributes): values are equal when
/// `|a - b| <= abs + rel * |b|`.
pub fn diff(a: &Path, b: &Path, tol: Tolerance) -> Result<DiffReport> {
    let ra = open_any(a)?;
    let rb = open_any(b)?;
    if ra.schema != rb.schema {
        return Ok(DiffReport {
            compared: 0,
            differences: vec![Difference {
                name: "/:schema".into(),
                what: format!("schema {:?} vs {:?}", ra.schema, rb.schema),
                max_abs: None,
                max_rel: None,
                index: None,
            }],
        });
    }
    let (mut na, mut ga) = (Vec::new(), Vec::new());
    let (mut nb, mut gb) = (Vec::new(), Vec::new());
    walk(&ra.file.as_group()?, "", &mut na, &mut ga)?;
    walk(&rb.file.as_group()?, "", &mut nb, &mut gb)?;
    let mut diffs = Vec::new();
    let mut compared = 0;
    let missing = |name: &str, side: &str| Difference {
        name: name.to_string(),
        what: format!("only in {side}"),
        max_abs: None,
        max_rel: None,
        index: None,
    };
    for n in na.iter().filter(|n| !nb.contains(n)) {
        diffs.push(missing(n, "first file"));
    }
    for n in nb.iter().filter(|n| !na.contains(n)) {
        diffs.push(missing(n, "second file"));
    }
    for name in na.iter().filter(|n| nb.contains(n)) {
        compared += 1;
        let da = ra.file.dataset(name)?;
        let db = rb.file.dataset(name)?;
        if da.shape() != db.shape() {
            diffs.push(Difference {
                name: name.clone(),
                what: format!("shape {:?} vs {:?}", da.shape(), db.shape()),
                max_abs: None,
                max_rel: None,
                index: None,
            });
            continue;
        }
        let va =
            read_numbers(&ra.file, name).map_err(|e| ra.err(format!("dataset {name}: {e}")))?;
        let vb =
            read_numbers(&rb.file, name).map_err(|e| rb.err(format!("dataset {name}: {e}")))?;
        if let (Some(va), Some(vb)) = (va, vb) {
            if let Some(d) = compare_values(name, &va, &vb, tol) {
                diffs.push(d);
            }
        }
    }
    // Attributes (not provenance) of every common object.
    let objects: Vec<String> = std::iter::once("/".to_string())
        .chain(ga.iter().filter(|g| gb.contains(g)).cloned())
        .chain(na.iter().filter(|n| nb.contains(n)).cloned())
        .collect();
    for obj in objects {
        let (Some(la), Some(lb)) = (
            object_location(&ra.file, &obj),
            object_location(&rb.file, &obj),
        ) else {
            continue;
        };
        let mut names = super::attribute_names(a, &la, &obj)?;
        for n in super::attribute_names(b, &lb, &obj)? {
            if !names.contains(&n) {
                names.push(n);
            }
        }
        names.sort();
        for an in names {
            if obj == "/"
                && PROVENANCE_ATTRS.contains(&an.as_str())
                && an != "schema"
                && an != "schema_version"
            {
                continue;
            }
            let key = format!("{obj}:{an}");
            match (attr_numbers(&la, &an), attr_numbers(&lb, &an)) {
                (Some(x), Some(y)) if x.len() == y.len() => {
                    if let Some(d) = compare_values(&key, &x, &y, tol) {
                        diffs.push(d);
                    }
                }
                _ => {
                    let (x, y) = (attr_text(&la, &an), attr_text(&lb, &an));
                    if x != y {
                        diffs.push(Difference {
                            name: key,
                            what: format!("{x} vs {y}"),
                            max_abs: None,
                            max_rel: None,
                            index: None,
                        });
                    }
                }
            }
        }
    }
    Ok(DiffReport {
        compared,
        differences: diffs,
    })
}

/// How close two values must be to count as equal: |a - b| <= abs + rel |b|
/// (b: the second file). A difference reports `max_rel`, the smallest `rel`
/// that would pass every value with this `abs`.
/// A NaN or an infinity equals only the same value in the other file, and
/// NaN equals NaN only with `nan_equal`.
#[derive(Debug, Clone, Copy, Default)]
pub struct Tolerance {
    pub abs: f64,
    pub rel: f64,
    pub nan_equal: bool,
}

fn compare_values(name: &str, a: &[f64], b: &[f64], tol: Tolerance) -> Option<Difference> {
    let mut max_abs = 0.0f64;
    let mut max_rel = 0.0f64;
    let mut first = None;
    for (i, (&x, &y)) in a.iter().zip(b).enumerate() {
        let same = x == y || (tol.nan_equal && x.is_nan() && y.is_nan());
        let (d, differs) = if same {
            (0.0, false)
        } else if !x.is_finite() || !y.is_finite() {
            (f64::INFINITY, true)
        } else {
            let d = (x - y).abs();
            (d, d > tol.abs + tol.rel * y.abs())
        };
        // The figure the test uses: the smallest --rel that passes this
        // value with this --abs, (d - abs) / |b| (infinite where b = 0).
        let r = if d <= tol.abs {
            0.0
        } else {
            (d - tol.abs) / y.abs()
        };
        max_abs = max_abs.max(d);
        max_rel = max_rel.max(r);
        if first.is_none() && differs {
            first = Some(i);
        }
    }
    first.map(|i| Difference {
        name: name.to_string(),
        what: format!(
            "values differ (first at flat index {i}: {} vs {})",
            a[i], b[i]
        ),
        max_abs: Some(max_abs),
        max_rel: Some(max_rel),
        index: Some(i),
    })
}

/// Error for vx-diff and vx-info when a path is unreadable.
pub fn unreadable(path: &Path, e: impl std::fmt::Display) -> anyhow::Error {
    anyhow!("{}: {e}", path.display())
}
