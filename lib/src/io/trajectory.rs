//! Schema `voxsim/trajectory`: frames of a simulation at one level, written
//! frame by frame into chunked, extendible datasets.
//!
//! Layout (see docs/formats.md):
//! - root attributes `level`, `method`, `scheme`, `n_nodes`, `n_elements`,
//!   `stress_field`, `precision`;
//! - `/time` (T) s; `/displacement` (T x N x 3) m; `/velocity` (T x N x 3)
//!   m/s, optional; `/stress_von_mises` (T x E) Pa or `/stress_density`
//!   (T x E) J/m^3; `/energy/{kinetic,strain,gravitational,external_work,
//!   damping_loss}` (T) J;
//! - optional rest geometry `/geometry/nodes` (N x 3) m and
//!   `/geometry/elements` (E x 8), which the XDMF sidecar refers to.

use std::path::{Path, PathBuf};

use anyhow::{anyhow, bail, Result};
use hdf5::Dataset;
use ndarray::{s, Array1, Array2, Array3};

use super::{
    ensure_group, open, write_rows, write_str_attr, write_u64_attr, Dim, H5Reader, H5Writer,
    Provenance, TRAJECTORY,
};
use crate::model::{Energy, Frame, Precision, StressField, Trajectory, TrajectoryHeader};

const ENERGY_TERMS: [&str; 5] = [
    "kinetic",
    "strain",
    "gravitational",
    "external_work",
    "damping_loss",
];

/// Writes a trajectory one frame at a time (one HDF5 write per dataset per
/// frame); nothing appears at the destination until [`finish`](Self::finish).
pub struct TrajectoryWriter {
    out: H5Writer,
    header: TrajectoryHeader,
    time: Dataset,
    displacement: Dataset,
    velocity: Option<Dataset>,
    stress: Dataset,
    energy: Vec<Dataset>,
    frames: usize,
    times: Vec<f64>,
    geometry: bool,
}

/// Frames per chunk: per-node and per-element arrays get one frame a chunk,
/// so appending a frame never rewrites (and re-compresses) earlier frames;
/// scalar series get 1024 values a chunk.
fn frames_per_chunk(values_per_frame: usize) -> usize {
    if values_per_frame > 1 {
        1
    } else {
        1024
    }
}

impl TrajectoryWriter {
    pub fn create(path: &Path, header: &TrajectoryHeader, prov: &Provenance) -> Result<Self> {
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
        let root = f.as_group()?;
        let make = |name: &str, inner: &[usize], units: &str| -> Result<Dataset> {
            let mut extents = vec![hdf5::Extent::resizable(0)];
            extents.extend(inner.iter().map(|&d| hdf5::Extent::fixed(d)));
            let per_frame: usize = inner.iter().product();
            let mut chunk = vec![frames_per_chunk(per_frame)];
            chunk.extend(inner.iter().map(|&d| d.max(1)));
            let b = root
                .new_dataset_builder()
                .obj_track_times(false)
                .chunk(chunk);
            let b = if per_frame > 64 { b.deflate(4) } else { b };
            let ds = if inner.is_empty() || header.precision == Precision::F64 {
                b.empty::<f64>().shape(extents).create(name)
            } else {
                b.empty::<f32>().shape(extents).create(name)
            }
            .map_err(|err| anyhow!("{}: cannot create dataset {name}: {err}", path.display()))?;
            write_str_attr(&ds, "units", units)?;
            Ok(ds)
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
        let err =
            |what: &str, e: hdf5::Error| anyhow!("{dest}: cannot write {what} of frame {t}: {e}");
        self.time.resize(t + 1).map_err(|e| err("time", e))?;
        self.time
            .write_slice(&[frame.time], s![t..t + 1])
            .map_err(|e| err("time", e))?;
        write_vectors(
            &self.displacement,
            t,
            &frame.displacement,
            self.header.precision,
        )
        .map_err(|e| err("displacement", e))?;
        if let Some(vds) = &self.velocity {
            let v = frame.velocity.as_ref().ok_or_else(|| {
                anyhow!("{dest}: frame {t} has no velocity but the header asks for it")
            })?;
            if v.len() != n {
                bail!("{dest}: frame {t} has {} velocities, expected {n}", v.len());
            }
            write_vectors(vds, t, v, self.header.precision).map_err(|e| err("velocity", e))?;
        }
        self.stress
            .resize((t + 1, e))
            .map_err(|e| err("stress", e))?;
        match self.header.precision {
            Precision::F64 => {
                let a = Array2::from_shape_vec((1, e), frame.stress.clone())?;
                self.stress.write_slice(&a, s![t..t + 1, ..])
            }
            Precision::F32 => {
                let a = Array2::from_shape_vec(
                    (1, e),
                    frame.stress.iter().map(|&v| v as f32).collect(),
                )?;
                self.stress.write_slice(&a, s![t..t + 1, ..])
            }
        }
        .map_err(|e| err("stress", e))?;
        let en = frame.energy;
        let values = [
            en.kinetic,
            en.strain,
            en.gravitational,
            en.external_work,
            en.damping_loss,
        ];
        for (ds, v) in self.energy.iter().zip(values) {
            ds.resize(t + 1).map_err(|e| err("energy", e))?;
            ds.write_slice(&[v], s![t..t + 1])
                .map_err(|e| err("energy", e))?;
        }
        self.times.push(frame.time);
        self.frames += 1;
        Ok(())
    }

    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Close the file, move it into place and write the XDMF sidecar (when
    /// the geometry was stored).
    pub fn finish(self) -> Result<()> {
        if self.frames == 0 {
            bail!("{}: no frames were written", self.out.dest().display());
        }
        let dest = self.out.dest().to_path_buf();
        let header = self.header.clone();
        let times = self.times.clone();
        let geometry = self.geometry;
        drop(self.time);
        drop(self.displacement);
        drop(self.velocity);
        drop(self.stress);
        drop(self.energy);
        self.out.finish()?;
        if geometry {
            write_xdmf(&dest, &header, &times)?;
        }
        Ok(())
    }
}

fn write_vectors(ds: &Dataset, t: usize, v: &[[f64; 3]], precision: Precision) -> hdf5::Result<()> {
    let n = v.len();
    ds.resize((t + 1, n, 3))?;
    match precision {
        Precision::F64 => {
            let a = Array3::from_shape_fn((1, n, 3), |(_, i, c)| v[i][c]);
            ds.write_slice(&a, s![t..t + 1, .., ..])
        }
        Precision::F32 => {
            let a = Array3::from_shape_fn((1, n, 3), |(_, i, c)| v[i][c] as f32);
            ds.write_slice(&a, s![t..t + 1, .., ..])
        }
    }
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
            check_shape(&r, &format!("energy/{term}"), &[t])?;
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
        let mut en = [0.0; 5];
        for (k, term) in ENERGY_TERMS.iter().enumerate() {
            let name = format!("energy/{term}");
            let ds = self.r.dataset(&name)?;
            let v: Array1<f64> = ds.read_slice_1d(s![i..i + 1]).map_err(|e| {
                self.r
                    .err(format!("dataset {name}: cannot read frame {i}: {e}"))
            })?;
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
