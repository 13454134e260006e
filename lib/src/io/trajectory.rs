//! Schema `voxsim/trajectory`: frames of a simulation at one level, written
//! frame by frame into chunked, extendible datasets (several frames a chunk,
//! each chunk written once).
//!
//! Layout (see docs/formats.md):
//! - root attributes `level`, `method`, `scheme`, `n_nodes`, `n_elements`,
//!   `stress_field`, `precision`;
//! - `/time` (T) s; `/displacement` (T x N x 3) m; `/velocity` (T x N x 3)
//!   m/s, optional; `/stress_von_mises` (T x E) Pa or `/stress_density`
//!   (T x E) J/m^3; `/energy/{kinetic,strain,gravitational,external_work,
//!   damping_loss,numerical_loss}` (T) J (`numerical_loss` optional on
//!   read: files before it lack it);
//! - optional rest geometry `/geometry/nodes` (N x 3) m and
//!   `/geometry/elements` (E x 8), which the XDMF sidecar refers to.

use std::path::{Path, PathBuf};

use crate::advice::{Failure, Setting};
use anyhow::{anyhow, bail, Result};
use hdf5::Dataset;
use ndarray::{s, Array1, Array2, Array3, ArrayView2, ArrayView3};

use super::{
    ensure_group, open, write_rows, write_str_attr, write_u64_attr, Dim, H5Reader, H5Writer,
    Provenance, TRAJECTORY,
};
use crate::model::{Energy, Frame, Precision, StressField, Trajectory, TrajectoryHeader};

const ENERGY_TERMS: [&str; 6] = [
    "kinetic",
    "strain",
    "gravitational",
    "external_work",
    "damping_loss",
    "numerical_loss",
];
/// Energy terms a reader may find missing (written since a later version).
const OPTIONAL_TERMS: [&str; 1] = ["numerical_loss"];

/// How a [`TrajectoryWriter`] stores the frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub struct WriteOptions {
    /// Shuffle + deflate at this level (1-9) for the per-node and
    /// per-element datasets; none by default (frames of floats barely
    /// compress, and deflate was most of the cost of writing them).
    pub deflate: Option<u8>,
}

/// Writes a trajectory frame by frame: frames are gathered in memory up to
/// one chunk per dataset (about [`CHUNK_BYTES`]) and each chunk is written
/// once, whole; nothing appears at the destination until
/// [`finish`](Self::finish).
pub struct TrajectoryWriter {
    out: H5Writer,
    header: TrajectoryHeader,
    time: Series,
    displacement: Series,
    velocity: Option<Series>,
    stress: Series,
    energy: Vec<Series>,
    frames: usize,
    times: Vec<f64>,
    geometry: bool,
}

/// Target size of one chunk of a per-node or per-element dataset, bytes:
/// well below HDF5's default 1 MiB chunk cache, so a reader going frame by
/// frame reads (and, when compressed, inflates) each chunk once, and the
/// unused tail of the last chunk stays small.
pub const CHUNK_BYTES: usize = 128 << 10;

/// Frames per chunk of a dataset with `values_per_frame` values of
/// `value_bytes` bytes each: about [`CHUNK_BYTES`] a chunk, between 1 and
/// 1024 frames (scalar series get 1024).
fn frames_per_chunk(values_per_frame: usize, value_bytes: usize) -> usize {
    (CHUNK_BYTES / (values_per_frame.max(1) * value_bytes)).clamp(1, 1024)
}

/// One extendible dataset (T x inner) and the frames not yet written to it.
/// The dataset is made at the first write: a run shorter than one chunk
/// gets a chunk of exactly its length (HDF5 stores chunks whole).
struct Series {
    ds: Option<Dataset>,
    name: String,
    units: String,
    inner: Vec<usize>,
    per_frame: usize,
    chunk_frames: usize,
    f32: bool,
    deflate: Option<u8>,
    buf: Vec<f64>,
    written: usize,
}

impl Series {
    fn new(name: &str, inner: &[usize], units: &str, f32: bool, deflate: Option<u8>) -> Self {
        let per_frame = inner.iter().product::<usize>().max(1);
        let chunk_frames = frames_per_chunk(per_frame, if f32 { 4 } else { 8 });
        Series {
            ds: None,
            name: name.to_string(),
            units: units.to_string(),
            inner: inner.to_vec(),
            per_frame,
            chunk_frames,
            f32,
            deflate: deflate.filter(|_| per_frame > 64),
            buf: Vec::with_capacity(chunk_frames * per_frame),
            written: 0,
        }
    }

    fn create(&self, file: &hdf5::File, chunk_frames: usize) -> Result<Dataset> {
        let mut extents = vec![hdf5::Extent::resizable(0)];
        extents.extend(self.inner.iter().map(|&d| hdf5::Extent::fixed(d)));
        let mut chunk = vec![chunk_frames.max(1)];
        chunk.extend(self.inner.iter().map(|&d| d.max(1)));
        let b = file
            .new_dataset_builder()
            .obj_track_times(false)
            .chunk(chunk);
        let b = match self.deflate {
            Some(level) => b.shuffle().deflate(level),
            None => b,
        };
        let ds = if self.f32 {
            b.empty::<f32>().shape(extents).create(self.name.as_str())
        } else {
            b.empty::<f64>().shape(extents).create(self.name.as_str())
        }
        .map_err(|e| anyhow!("cannot create dataset {}: {e}", self.name))?;
        write_str_attr(&ds, "units", &self.units)?;
        Ok(ds)
    }

    /// Append one frame's values; writes a chunk when one is complete.
    fn push(&mut self, file: &hdf5::File, values: impl IntoIterator<Item = f64>) -> Result<()> {
        self.buf.extend(values);
        if self.buf.len() >= self.chunk_frames * self.per_frame {
            self.flush(file)?;
        }
        Ok(())
    }

    /// Write the gathered frames (one whole chunk, or the last, partial one).
    fn flush(&mut self, file: &hdf5::File) -> Result<()> {
        let k = self.buf.len() / self.per_frame;
        if k == 0 {
            return Ok(());
        }
        if self.ds.is_none() {
            self.ds = Some(self.create(file, k.min(self.chunk_frames))?);
        }
        let ds = self.ds.as_ref().expect("dataset made above");
        let (t0, t1) = (self.written, self.written + k);
        let mut shape = vec![t1];
        shape.extend(&self.inner);
        ds.resize(shape)
            .and_then(|_| {
                if self.f32 {
                    let v: Vec<f32> = self.buf.iter().map(|&x| x as f32).collect();
                    write_frames(ds, &self.inner, t0, t1, &v)
                } else {
                    write_frames(ds, &self.inner, t0, t1, &self.buf)
                }
            })
            .map_err(|e| anyhow!("cannot write {} of frames {t0}..{t1}: {e}", self.name))?;
        self.written = t1;
        self.buf.clear();
        Ok(())
    }
}

/// Write frames t0..t1 (values in row-major order) of a (T x inner) dataset.
fn write_frames<T: hdf5::H5Type>(
    ds: &Dataset,
    inner: &[usize],
    t0: usize,
    t1: usize,
    v: &[T],
) -> hdf5::Result<()> {
    let k = t1 - t0;
    let shape_err = |e: ndarray::ShapeError| hdf5::Error::from(e.to_string().as_str());
    match inner {
        [] => ds.write_slice(v, s![t0..t1]),
        [e] => {
            let a = ArrayView2::from_shape((k, *e), v).map_err(shape_err)?;
            ds.write_slice(a, s![t0..t1, ..])
        }
        [n, c] => {
            let a = ArrayView3::from_shape((k, *n, *c), v).map_err(shape_err)?;
            ds.write_slice(a, s![t0..t1, .., ..])
        }
        _ => Err("trajectory datasets have at most two inner dimensions".into()),
    }
}

impl TrajectoryWriter {
    /// Create with the default [`WriteOptions`] (no compression).
    pub fn create(path: &Path, header: &TrajectoryHeader, prov: &Provenance) -> Result<Self> {
        Self::create_with(path, header, prov, WriteOptions::default())
    }

    pub fn create_with(
        path: &Path,
        header: &TrajectoryHeader,
        prov: &Provenance,
        opts: WriteOptions,
    ) -> Result<Self> {
        if let Some(level) = opts.deflate {
            if !(1..=9).contains(&level) {
                bail!("deflate level {level}: expected 1 to 9");
            }
        }
        let out = H5Writer::create(path, TRAJECTORY, prov)?;
        let f = &out.file;
        write_u64_attr(f, "level", header.level as u64)?;
        write_str_attr(f, "method", &header.method)?;
        write_str_attr(f, "scheme", &header.scheme)?;
        write_u64_attr(f, "n_nodes", header.n_nodes as u64)?;
        write_u64_attr(f, "n_elements", header.n_elements as u64)?;
        write_str_attr(f, "stress_field", header.stress_field.dataset())?;
        write_str_attr(
            f,
            "precision",
            match header.precision {
                Precision::F32 => "f32",
                Precision::F64 => "f64",
            },
        )?;
        let (n, e) = (header.n_nodes, header.n_elements);
        let make = |name: &str, inner: &[usize], units: &str| -> Result<Series> {
            let f32 = !inner.is_empty() && header.precision == Precision::F32;
            Ok(Series::new(name, inner, units, f32, opts.deflate))
        };
        let time = make("time", &[], "s")?;
        let displacement = make("displacement", &[n, 3], "m")?;
        let velocity = if header.with_velocity {
            Some(make("velocity", &[n, 3], "m/s")?)
        } else {
            None
        };
        let stress = make(
            header.stress_field.dataset(),
            &[e],
            header.stress_field.units(),
        )?;
        ensure_group(f, "energy")?;
        let energy = ENERGY_TERMS
            .iter()
            .map(|t| make(&format!("energy/{t}"), &[], "J"))
            .collect::<Result<Vec<_>>>()?;
        Ok(TrajectoryWriter {
            out,
            header: header.clone(),
            time,
            displacement,
            velocity,
            stress,
            energy,
            frames: 0,
            times: Vec::new(),
            geometry: false,
        })
    }

    /// Record how the run's linear systems were solved: root attributes
    /// `solver` and, for mg, `solver_tol`, `solver_solves`,
    /// `solver_iterations` (all solves), `solver_max_iterations` (one solve)
    /// `solver_residual` (largest final relative residual) and
    /// `solver_projection` (earlier corrections a solve starts from).
    pub fn set_solver(&mut self, report: &crate::model::SolverReport) -> Result<()> {
        let f = &self.out.file;
        write_str_attr(f, "solver", &report.method)?;
        if report.method == "mg" {
            super::write_f64_attr(f, "solver_tol", report.tol)?;
            write_u64_attr(f, "solver_solves", report.solves as u64)?;
            write_u64_attr(f, "solver_iterations", report.iterations as u64)?;
            write_u64_attr(f, "solver_max_iterations", report.max_iterations as u64)?;
            super::write_f64_attr(f, "solver_residual", report.residual)?;
            write_u64_attr(f, "solver_projection", report.projection as u64)?;
        }
        Ok(())
    }

    /// Record how the time step was chosen: `dt` (s), `time_step_rule`
    /// ("given" or "accuracy"), the accuracy rule's `omega_dt`, resolved
    /// modes and their share of the static displacement, and the estimated
    /// time-discretization error.
    pub fn set_time_step(&mut self, step: &crate::model::TimeStepReport) -> Result<()> {
        let f = &self.out.file;
        super::write_f64_attr(f, "dt", step.dt)?;
        write_str_attr(f, "time_step_rule", &step.rule)?;
        if let Some(w) = step.omega_dt {
            super::write_f64_attr(f, "time_step_omega_dt", w)?;
            write_u64_attr(f, "time_step_modes", step.modes as u64)?;
            if step.covered.is_finite() {
                super::write_f64_attr(f, "time_step_displacement_share", step.covered)?;
            }
        }
        if let Some(e) = step.error_estimate {
            super::write_f64_attr(f, "time_step_error_estimate", e)?;
        }
        Ok(())
    }

    /// Store the rest geometry (for the XDMF sidecar and self-contained files).
    pub fn set_geometry(&mut self, nodes: &[[f64; 3]], elements: &[[u32; 8]]) -> Result<()> {
        if nodes.len() != self.header.n_nodes || elements.len() != self.header.n_elements {
            bail!(
                "{}: geometry has {} nodes / {} elements, header says {} / {}",
                self.out.dest().display(),
                nodes.len(),
                elements.len(),
                self.header.n_nodes,
                self.header.n_elements
            );
        }
        let g = ensure_group(&self.out.file, "geometry")?;
        write_rows(&g, "nodes", nodes, Some("m"))?;
        write_rows(&g, "elements", elements, None)?;
        self.geometry = true;
        Ok(())
    }

    pub fn header(&self) -> &TrajectoryHeader {
        &self.header
    }

    /// Append one frame.
    pub fn push(&mut self, frame: &Frame) -> Result<()> {
        let (n, e) = (self.header.n_nodes, self.header.n_elements);
        let dest = self.out.dest().display().to_string();
        if frame.displacement.len() != n {
            bail!(
                "{dest}: frame {} has {} displacements, expected {n}",
                self.frames,
                frame.displacement.len()
            );
        }
        if frame.stress.len() != e {
            bail!(
                "{dest}: frame {} has {} stress values, expected {e}",
                self.frames,
                frame.stress.len()
            );
        }
        if let Some(last) = self.times.last() {
            if frame.time < *last {
                bail!(
                    "{dest}: frame times must not decrease ({} after {last})",
                    frame.time
                );
            }
        }
        let t = self.frames;
        let velocity = match &self.velocity {
            Some(_) => {
                let v = frame.velocity.as_ref().ok_or_else(|| {
                    anyhow!("{dest}: frame {t} has no velocity but the header asks for it")
                })?;
                if v.len() != n {
                    bail!("{dest}: frame {t} has {} velocities, expected {n}", v.len());
                }
                Some(v)
            }
            None => None,
        };
        check_frame_finite(&dest, t, frame, self.header.precision)?;
        let err = |e: anyhow::Error| anyhow!("{dest}: {e}");
        let file = &self.out.file;
        self.time.push(file, [frame.time]).map_err(err)?;
        self.displacement
            .push(file, frame.displacement.iter().flatten().copied())
            .map_err(err)?;
        if let (Some(vs), Some(v)) = (&mut self.velocity, velocity) {
            vs.push(file, v.iter().flatten().copied()).map_err(err)?;
        }
        self.stress
            .push(file, frame.stress.iter().copied())
            .map_err(err)?;
        let en = frame.energy;
        let values = [
            en.kinetic,
            en.strain,
            en.gravitational,
            en.external_work,
            en.damping_loss,
            en.numerical_loss,
        ];
        for (series, v) in self.energy.iter_mut().zip(values) {
            series.push(file, [v]).map_err(err)?;
        }
        self.times.push(frame.time);
        self.frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Write the frames still gathered, close the file, move it into place
    /// and write the XDMF sidecar (when the geometry was stored).
    pub fn finish(mut self) -> Result<()> {
        if self.frames == 0 {
            bail!("{}: no frames were written", self.out.dest().display());
        }
        let dest = self.out.dest().to_path_buf();
        let err = |e: anyhow::Error| anyhow!("{}: {e}", dest.display());
        for series in [&mut self.time, &mut self.displacement, &mut self.stress]
            .into_iter()
            .chain(self.velocity.as_mut())
            .chain(self.energy.iter_mut())
        {
            series.flush(&self.out.file).map_err(err)?;
        }
        let TrajectoryWriter {
            out,
            header,
            time,
            displacement,
            velocity,
            stress,
            energy,
            times,
            geometry,
            ..
        } = self;
        drop((time, displacement, velocity, stress, energy));
        out.finish()?;
        if geometry {
            write_xdmf(&dest, &header, &times)?;
        }
        Ok(())
    }
}

/// Refuse a trajectory of `frames` frames the output's disk cannot hold
/// (estimated uncompressed: displacement, velocity, stress, energies, time).
pub fn check_space(dest: &Path, header: &TrajectoryHeader, frames: usize) -> Result<()> {
    let per_value = match header.precision {
        Precision::F32 => 4u64,
        Precision::F64 => 8,
    };
    let vectors = 3 * header.n_nodes as u64 * if header.with_velocity { 2 } else { 1 };
    let per_frame = (vectors + header.n_elements as u64) * per_value + 8 * 6;
    super::check_output_space(
        dest,
        per_frame.checked_mul(frames as u64),
        &format!("a trajectory of {frames} frames"),
    )
}

/// A frame must hold numbers: NaN or Inf means the run diverged, and writing
/// it would pass the failure on to every later stage.
fn check_frame_finite(dest: &str, t: usize, frame: &Frame, precision: Precision) -> Result<()> {
    let at = frame.time;
    // Stored as f32, a finite f64 beyond f32's range becomes an infinity.
    let limit = match precision {
        Precision::F32 => f32::MAX as f64,
        Precision::F64 => f64::MAX,
    };
    let stored_finite = |v: &f64| v.abs() <= limit;
    if !at.is_finite() {
        bail!("{dest}: frame {t} has time {at}; refusing to write a non-finite result");
    }
    let diverged = |what: &str, i: usize, v: f64| {
        anyhow::Error::from(
            Failure::new(format!(
                "{dest}: frame {t} (t = {at:.6e} s) has {what} {v} at node {i}: the simulation diverged; use a smaller "
            ))
            .setting(Setting::Field("dt"))
            .text(" or check the input's stiffness, mass and loads"),
        )
    };
    for (i, u) in frame.displacement.iter().enumerate() {
        if let Some(v) = u.iter().find(|v| !stored_finite(v)) {
            return Err(diverged("displacement", i, *v));
        }
    }
    for (i, u) in frame.velocity.iter().flatten().enumerate() {
        if let Some(v) = u.iter().find(|v| !stored_finite(v)) {
            return Err(diverged("velocity", i, *v));
        }
    }
    if let Some((e, v)) = frame
        .stress
        .iter()
        .enumerate()
        .find(|(_, v)| !stored_finite(v))
    {
        bail!(Failure::new(format!(
            "{dest}: frame {t} (t = {at:.6e} s) has stress {v} in element {e}: the simulation diverged; use a smaller "
        ))
        .setting(Setting::Field("dt"))
        .text(" or check the input"));
    }
    let en = frame.energy;
    for (name, v) in [
        ("kinetic", en.kinetic),
        ("strain", en.strain),
        ("gravitational", en.gravitational),
        ("external_work", en.external_work),
        ("damping_loss", en.damping_loss),
        ("numerical_loss", en.numerical_loss),
    ] {
        if !v.is_finite() {
            bail!(Failure::new(format!(
                "{dest}: frame {t} (t = {at:.6e} s) has {name} energy {v}: the simulation diverged; use a smaller "
            ))
            .setting(Setting::Field("dt"))
            .text(" or check the input"));
        }
    }
    Ok(())
}

/// Path of the XDMF sidecar of an HDF5 file: `x.h5` -> `x.xmf`.
pub fn xdmf_path(h5: &Path) -> PathBuf {
    h5.with_extension("xmf")
}

/// Write a temporal-collection XDMF file referring to the HDF5 datasets, so
/// ParaView or VisIt play the animation (displacement as a vector attribute,
/// warp by it to see the motion).
fn write_xdmf(h5: &Path, header: &TrajectoryHeader, times: &[f64]) -> Result<()> {
    let file = h5
        .file_name()
        .map(|f| f.to_string_lossy().to_string())
        .unwrap_or_default();
    let (n, e) = (header.n_nodes, header.n_elements);
    let prec = if header.precision == Precision::F64 {
        8
    } else {
        4
    };
    let field = header.stress_field.dataset();
    let mut x = String::new();
    x.push_str("<?xml version=\"1.0\" ?>\n<Xdmf Version=\"3.0\">\n <Domain>\n");
    x.push_str(
        "  <Grid Name=\"trajectory\" GridType=\"Collection\" CollectionType=\"Temporal\">\n",
    );
    for (t, time) in times.iter().enumerate() {
        x.push_str(&format!(
            "   <Grid Name=\"frame_{t}\" GridType=\"Uniform\">\n"
        ));
        x.push_str(&format!("    <Time Value=\"{time:e}\"/>\n"));
        x.push_str(&format!(
            "    <Topology TopologyType=\"Hexahedron\" NumberOfElements=\"{e}\">\n     <DataItem Dimensions=\"{e} 8\" NumberType=\"UInt\" Precision=\"4\" Format=\"HDF\">{file}:/geometry/elements</DataItem>\n    </Topology>\n"
        ));
        x.push_str(&format!(
            "    <Geometry GeometryType=\"XYZ\">\n     <DataItem Dimensions=\"{n} 3\" NumberType=\"Float\" Precision=\"8\" Format=\"HDF\">{file}:/geometry/nodes</DataItem>\n    </Geometry>\n"
        ));
        x.push_str(&hyperslab_attr(
            "displacement",
            "Vector",
            "Node",
            t,
            &[n, 3],
            times.len(),
            prec,
            &file,
            "/displacement",
        ));
        x.push_str(&hyperslab_attr(
            field,
            "Scalar",
            "Cell",
            t,
            &[e],
            times.len(),
            prec,
            &file,
            &format!("/{field}"),
        ));
        x.push_str("   </Grid>\n");
    }
    x.push_str("  </Grid>\n </Domain>\n</Xdmf>\n");
    let out = super::AtomicOutput::new(&xdmf_path(h5))?;
    std::fs::write(out.path(), x)
        .map_err(|e| anyhow!("{}: cannot write: {e}", out.dest().display()))?;
    out.commit()
}

fn hyperslab_attr(
    name: &str,
    kind: &str,
    center: &str,
    t: usize,
    inner: &[usize],
    frames: usize,
    prec: usize,
    file: &str,
    dataset: &str,
) -> String {
    let rank = inner.len() + 1;
    let start: Vec<String> = std::iter::once(t.to_string())
        .chain(inner.iter().map(|_| "0".into()))
        .collect();
    let stride = vec!["1".to_string(); rank];
    let count: Vec<String> = std::iter::once("1".to_string())
        .chain(inner.iter().map(|d| d.to_string()))
        .collect();
    let full: Vec<String> = std::iter::once(frames.to_string())
        .chain(inner.iter().map(|d| d.to_string()))
        .collect();
    let dims: Vec<String> = inner.iter().map(|d| d.to_string()).collect();
    format!(
        "    <Attribute Name=\"{name}\" AttributeType=\"{kind}\" Center=\"{center}\">\n     <DataItem ItemType=\"HyperSlab\" Dimensions=\"{}\" Type=\"HyperSlab\">\n      <DataItem Dimensions=\"3 {rank}\" Format=\"XML\">{} {} {}</DataItem>\n      <DataItem Dimensions=\"{}\" NumberType=\"Float\" Precision=\"{prec}\" Format=\"HDF\">{file}:{dataset}</DataItem>\n     </DataItem>\n    </Attribute>\n",
        dims.join(" "),
        start.join(" "),
        stride.join(" "),
        count.join(" "),
        full.join(" "),
    )
}

// ---------------------------------------------------------------------------
// Reading

fn header_of(r: &H5Reader) -> Result<TrajectoryHeader> {
    let stress_field = match r.attr_str("/", "stress_field")?.as_str() {
        "stress_von_mises" => StressField::VonMises,
        "stress_density" => StressField::Density,
        other => {
            return Err(r.err(format!(
                "root attribute stress_field: expected \"stress_von_mises\" or \"stress_density\", found \"{other}\""
            )))
        }
    };
    let precision = match r
        .attr_str("/", "precision")
        .unwrap_or_else(|_| "f64".into())
        .as_str()
    {
        "f32" => Precision::F32,
        _ => Precision::F64,
    };
    Ok(TrajectoryHeader {
        level: r.attr_u64("/", "level")? as u32,
        method: r.attr_str("/", "method")?,
        scheme: r.attr_str("/", "scheme").unwrap_or_default(),
        n_nodes: r.attr_u64("/", "n_nodes")? as usize,
        n_elements: r.attr_u64("/", "n_elements")? as usize,
        stress_field,
        precision,
        with_velocity: r.has("velocity"),
    })
}

/// An open trajectory: header plus frame-by-frame access.
pub struct TrajectoryReader {
    r: H5Reader,
    pub header: TrajectoryHeader,
    pub times: Vec<f64>,
}

impl TrajectoryReader {
    pub fn open(path: &Path) -> Result<Self> {
        let r = open(path, TRAJECTORY)?;
        let header = header_of(&r)?;
        let times = r.vec::<f64>("time", None)?;
        let t = times.len();
        if t == 0 {
            return Err(r.err("dataset time: expected at least one frame, found none"));
        }
        if times.windows(2).any(|w| w[1] < w[0]) {
            return Err(r.err("dataset time: expected non-decreasing times"));
        }
        let (n, e) = (header.n_nodes, header.n_elements);
        check_shape(&r, "displacement", &[t, n, 3])?;
        if header.with_velocity {
            check_shape(&r, "velocity", &[t, n, 3])?;
        }
        check_shape(&r, header.stress_field.dataset(), &[t, e])?;
        for term in ENERGY_TERMS {
            let name = format!("energy/{term}");
            if OPTIONAL_TERMS.contains(&term) && !r.has(&name) {
                continue;
            }
            check_shape(&r, &name, &[t])?;
        }
        Ok(TrajectoryReader { r, header, times })
    }

    pub fn n_frames(&self) -> usize {
        self.times.len()
    }

    pub fn path(&self) -> &Path {
        &self.r.path
    }

    /// Read frame `i` (0-based).
    pub fn frame(&self, i: usize) -> Result<Frame> {
        let t = self.n_frames();
        if i >= t {
            return Err(self.r.err(format!(
                "frame {i} out of range: the file has {t} frames (0..{})",
                t - 1
            )));
        }
        let read_vecs = |name: &str| -> Result<Vec<[f64; 3]>> {
            let ds = self.r.dataset(name)?;
            let a: Array3<f64> = ds
                .as_reader()
                .conversion(hdf5::Conversion::Hard)
                .read_slice(s![i..i + 1, .., ..])
                .map_err(|e| {
                    self.r
                        .err(format!("dataset {name}: cannot read frame {i}: {e}"))
                })?;
            self.r.check_finite(name, &a)?;
            Ok(a.outer_iter()
                .next()
                .map(|f| f.outer_iter().map(|r| [r[0], r[1], r[2]]).collect())
                .unwrap_or_default())
        };
        let displacement = read_vecs("displacement")?;
        let velocity = if self.header.with_velocity {
            Some(read_vecs("velocity")?)
        } else {
            None
        };
        let sname = self.header.stress_field.dataset();
        let sds = self.r.dataset(sname)?;
        let stress: Array2<f64> = sds
            .as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_slice(s![i..i + 1, ..])
            .map_err(|e| {
                self.r
                    .err(format!("dataset {sname}: cannot read frame {i}: {e}"))
            })?;
        self.r.check_finite(sname, &stress)?;
        let mut en = [0.0; 6];
        for (k, term) in ENERGY_TERMS.iter().enumerate() {
            let name = format!("energy/{term}");
            if OPTIONAL_TERMS.contains(term) && !self.r.has(&name) {
                continue;
            }
            let ds = self.r.dataset(&name)?;
            let v: Array1<f64> = ds.read_slice_1d(s![i..i + 1]).map_err(|e| {
                self.r
                    .err(format!("dataset {name}: cannot read frame {i}: {e}"))
            })?;
            self.r.check_finite(&name, &v)?;
            en[k] = v[0];
        }
        Ok(Frame {
            time: self.times[i],
            displacement,
            velocity,
            stress: stress.into_raw_vec_and_offset().0,
            energy: Energy {
                kinetic: en[0],
                strain: en[1],
                gravitational: en[2],
                external_work: en[3],
                damping_loss: en[4],
                numerical_loss: en[5],
            },
        })
    }

    /// The stored rest geometry, when present.
    pub fn geometry(&self) -> Result<Option<(Vec<[f64; 3]>, Vec<[u32; 8]>)>> {
        if !self.r.has("geometry/nodes") {
            return Ok(None);
        }
        let nodes = self
            .r
            .rows::<f64, 3>("geometry/nodes", Some(self.header.n_nodes))?;
        let elements = self
            .r
            .rows::<u32, 8>("geometry/elements", Some(self.header.n_elements))?;
        if let Some(bad) = elements
            .iter()
            .flatten()
            .find(|&&i| i as usize >= nodes.len())
        {
            return Err(self.r.err(format!(
                "dataset geometry/elements: node index {bad} out of range (expected < {})",
                nodes.len()
            )));
        }
        Ok(Some((nodes, elements)))
    }
}

fn check_shape(r: &H5Reader, name: &str, shape: &[usize]) -> Result<()> {
    let ds = r.dataset(name)?;
    let found = ds.shape();
    if found != shape {
        return Err(r.err(format!(
            "dataset {name}: expected shape {shape:?}, found {found:?}"
        )));
    }
    let td = ds
        .dtype()
        .and_then(|t| t.to_descriptor())
        .map_err(|e| r.err(format!("dataset {name}: {e}")))?;
    if !matches!(td, hdf5::types::TypeDescriptor::Float(_)) {
        return Err(r.err(format!("dataset {name}: expected float values, found {td}")));
    }
    let _ = Dim::Any;
    Ok(())
}

/// Header only.
pub fn read_header(path: &Path) -> Result<TrajectoryHeader> {
    Ok(TrajectoryReader::open(path)?.header)
}

/// How the trajectory's time step was chosen ([`TrajectoryWriter::set_time_step`]);
/// None for files without a `dt` attribute (static runs, older files).
pub fn read_time_step(path: &Path) -> Result<Option<crate::model::TimeStepReport>> {
    let r = open(path, TRAJECTORY)?;
    if !r.has_attr("/", "dt") {
        return Ok(None);
    }
    let opt_f64 = |name: &str| -> Result<Option<f64>> {
        r.has_attr("/", name)
            .then(|| r.attr_f64("/", name))
            .transpose()
    };
    Ok(Some(crate::model::TimeStepReport {
        dt: r.attr_f64("/", "dt")?,
        rule: if r.has_attr("/", "time_step_rule") {
            r.attr_str("/", "time_step_rule")?
        } else {
            "given".into()
        },
        omega_dt: opt_f64("time_step_omega_dt")?,
        modes: if r.has_attr("/", "time_step_modes") {
            r.attr_u64("/", "time_step_modes")? as usize
        } else {
            0
        },
        covered: opt_f64("time_step_displacement_share")?.unwrap_or(f64::NAN),
        error_estimate: opt_f64("time_step_error_estimate")?,
    }))
}

/// Number of frames.
pub fn n_frames(path: &Path) -> Result<usize> {
    Ok(TrajectoryReader::open(path)?.n_frames())
}

/// Frame `i` (0-based).
pub fn read_frame(path: &Path, i: usize) -> Result<Frame> {
    TrajectoryReader::open(path)?.frame(i)
}

/// The whole trajectory in memory.
pub fn read(path: &Path) -> Result<Trajectory> {
    let r = TrajectoryReader::open(path)?;
    let frames = (0..r.n_frames())
        .map(|i| r.frame(i))
        .collect::<Result<Vec<_>>>()?;
    Ok(Trajectory {
        header: r.header.clone(),
        frames,
    })
}

/// Write a whole in-memory trajectory (optionally with rest geometry).
pub fn write(
    path: &Path,
    traj: &Trajectory,
    geometry: Option<(&[[f64; 3]], &[[u32; 8]])>,
    prov: &Provenance,
) -> Result<()> {
    let mut w = TrajectoryWriter::create(path, &traj.header, prov)?;
    if let Some((nodes, elements)) = geometry {
        w.set_geometry(nodes, elements)?;
    }
    for f in &traj.frames {
        w.push(f)?;
    }
    w.finish()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn header(precision: Precision, with_velocity: bool) -> TrajectoryHeader {
        TrajectoryHeader {
            level: 4,
            method: "direct".into(),
            scheme: "newmark".into(),
            n_nodes: 8,
            n_elements: 1,
            stress_field: StressField::VonMises,
            precision,
            with_velocity,
        }
    }

    fn frame(t: usize) -> Frame {
        Frame {
            time: t as f64 * 0.01,
            displacement: (0..8)
                .map(|i| [i as f64 * 1e-3, t as f64, -(i as f64)])
                .collect(),
            velocity: Some((0..8).map(|i| [0.5, i as f64, t as f64]).collect()),
            stress: vec![1.5e3 * t as f64],
            energy: Energy {
                kinetic: 1.0,
                strain: 2.0,
                gravitational: 0.0,
                external_work: 3.0,
                damping_loss: t as f64,
                numerical_loss: 0.0,
            },
        }
    }

    fn cube() -> (Vec<[f64; 3]>, Vec<[u32; 8]>) {
        let n = vec![
            [0., 0., 0.],
            [1., 0., 0.],
            [1., 1., 0.],
            [0., 1., 0.],
            [0., 0., 1.],
            [1., 0., 1.],
            [1., 1., 1.],
            [0., 1., 1.],
        ];
        (n, vec![[0, 1, 2, 3, 4, 5, 6, 7]])
    }

    #[test]
    fn round_trip_f64_with_velocity_and_geometry() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.h5");
        let traj = Trajectory {
            header: header(Precision::F64, true),
            frames: (0..5).map(frame).collect(),
        };
        let (n, e) = cube();
        write(&p, &traj, Some((&n, &e)), &Provenance::default()).unwrap();
        let back = read(&p).unwrap();
        assert_eq!(back, traj);
        let r = TrajectoryReader::open(&p).unwrap();
        assert_eq!(r.geometry().unwrap().unwrap(), (n, e));
        let xmf = std::fs::read_to_string(xdmf_path(&p)).unwrap();
        assert_eq!(xmf.matches("<Time ").count(), 5);
        assert!(xmf.contains("t.h5:/displacement"));
        assert!(r.frame(5).unwrap_err().to_string().contains("out of range"));
    }

    #[test]
    fn f32_storage_rounds_to_single_precision() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.h5");
        let mut h = header(Precision::F32, false);
        h.stress_field = StressField::Density;
        let mut f = frame(1);
        f.velocity = None;
        f.displacement[3] = [0.1, 0.2, 0.3];
        let traj = Trajectory {
            header: h,
            frames: vec![f.clone()],
        };
        write(&p, &traj, None, &Provenance::default()).unwrap();
        let back = read_frame(&p, 0).unwrap();
        assert_eq!(
            back.displacement[3],
            [0.1f32 as f64, 0.2f32 as f64, 0.3f32 as f64]
        );
        assert_ne!(back.displacement[3][0], 0.1);
        assert_eq!(read_header(&p).unwrap().stress_field, StressField::Density);
        assert!(!xdmf_path(&p).exists());
    }

    #[test]
    fn frames_across_several_chunks_round_trip_and_short_runs_fit_one_chunk() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.h5");
        // f64, 8 nodes: 128 KiB / (24 values x 8 bytes) = 682 frames a chunk,
        // so 2100 frames are three whole chunks and a partial one (the scalar
        // series: two of 1024 and a partial one).
        let per_chunk = frames_per_chunk(24, 8);
        assert_eq!(per_chunk, 682);
        let traj = Trajectory {
            header: header(Precision::F64, true),
            frames: (0..2100).map(frame).collect(),
        };
        for opts in [WriteOptions::default(), WriteOptions { deflate: Some(6) }] {
            let mut w =
                TrajectoryWriter::create_with(&p, &traj.header, &Provenance::default(), opts)
                    .unwrap();
            for f in &traj.frames {
                w.push(f).unwrap();
            }
            w.finish().unwrap();
            assert_eq!(read(&p).unwrap(), traj, "{opts:?}");
            let f = hdf5::File::open(&p).unwrap();
            assert_eq!(
                f.dataset("displacement").unwrap().chunk(),
                Some(vec![per_chunk, 8, 3])
            );
            assert_eq!(f.dataset("time").unwrap().chunk(), Some(vec![1024]));
        }
        // A run shorter than a chunk gets a chunk of its own length.
        let short = Trajectory {
            header: header(Precision::F32, false),
            frames: (0..5)
                .map(|t| Frame {
                    velocity: None,
                    ..frame(t)
                })
                .collect(),
        };
        write(&p, &short, None, &Provenance::default()).unwrap();
        let f = hdf5::File::open(&p).unwrap();
        assert_eq!(
            f.dataset("displacement").unwrap().chunk(),
            Some(vec![5, 8, 3])
        );
        assert_eq!(
            f.dataset("stress_von_mises").unwrap().chunk(),
            Some(vec![5, 1])
        );
        assert_eq!(read(&p).unwrap().frames.len(), 5);
        let err = TrajectoryWriter::create_with(
            &p,
            &short.header,
            &Provenance::default(),
            WriteOptions { deflate: Some(0) },
        )
        .err()
        .unwrap()
        .to_string();
        assert!(err.contains("deflate level 0"), "{err}");
    }

    #[test]
    fn wrong_frame_size_is_refused_and_nothing_is_left() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("t.h5");
        let mut w =
            TrajectoryWriter::create(&p, &header(Precision::F32, false), &Provenance::default())
                .unwrap();
        let mut f = frame(0);
        f.displacement.pop();
        assert!(w.push(&f).unwrap_err().to_string().contains("expected 8"));
        drop(w);
        assert_eq!(std::fs::read_dir(dir.path()).unwrap().count(), 0);
    }
}
