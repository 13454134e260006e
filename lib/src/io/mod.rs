//! The only module that knows file layouts.
//!
//! Every schema of docs/formats.md is read and written here and nowhere
//! else. Invariants:
//! - every file gets the root attributes `schema`, `schema_version`,
//!   `creator`, `command_line`, `created`, `inputs`, `history`;
//! - outputs are written to a temporary file in the destination directory and
//!   renamed into place on success ([`AtomicOutput`]), so a failure or Ctrl-C
//!   leaves nothing behind and an existing output untouched;
//! - readers validate schema, major version, shapes and dtypes and fail with
//!   one line naming the file, the dataset, what was expected and what was
//!   found; they never panic on bad files;
//! - HDF5 object timestamps are off, so equal content gives equal bytes.

mod bad_input;
pub mod hierarchy;
pub mod image_out;
pub mod inspect;
pub mod labels;
pub mod mesh;
pub mod modes;
pub mod springs;
pub mod summary;
pub mod system;
pub mod trajectory;
pub mod volume;
pub mod xdmf;

use std::fmt::Display;
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use anyhow::{anyhow, bail, Context as _, Result};
use hdf5::types::{TypeDescriptor, VarLenUnicode};
use hdf5::{Dataset, Group, H5Type, Location};
use ndarray::{ArrayD, ArrayView, Dimension, IxDyn};
use sha2::{Digest, Sha256};

/// A schema name with its version.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Schema {
    pub name: &'static str,
    pub major: u32,
    pub minor: u32,
}

impl Schema {
    /// Version 1.0 of the schema `name`.
    const fn v1_0(name: &'static str) -> Self {
        Schema {
            name,
            major: 1,
            minor: 0,
        }
    }
}

pub const LABELS: Schema = Schema::v1_0("voxsim/labels");
pub const HIERARCHY: Schema = Schema::v1_0("voxsim/hierarchy");
pub const SYSTEM: Schema = Schema::v1_0("voxsim/system");
pub const SPRINGS: Schema = Schema::v1_0("voxsim/springs");
pub const MODES: Schema = Schema::v1_0("voxsim/modes");
pub const TRAJECTORY: Schema = Schema::v1_0("voxsim/trajectory");

/// Every schema this version knows.
pub const ALL_SCHEMAS: [Schema; 6] = [LABELS, HIERARCHY, SYSTEM, SPRINGS, MODES, TRAJECTORY];

/// Root attributes that describe how a file was made, not what it holds.
pub const PROVENANCE_ATTRS: [&str; 7] = [
    "schema_version",
    "creator",
    "command_line",
    "created",
    "inputs",
    "history",
    "schema",
];

// ---------------------------------------------------------------------------
// Provenance

/// Who made a file, from what (MRtrix3-style command history).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Provenance {
    /// Tool name and version, e.g. "vx-pyramid 0.1.0".
    pub creator: String,
    pub command_line: String,
    /// ISO 8601 UTC.
    pub created: String,
    /// (path, SHA-256 hex) per input file.
    pub inputs: Vec<(String, String)>,
    /// Command lines of the whole chain, oldest first, ending with this one.
    pub history: Vec<String>,
}

impl Provenance {
    /// Provenance of an output made by `tool` from `inputs`: hashes each
    /// input and concatenates the inputs' histories, then this command.
    pub fn for_tool(tool: &str, command_line: &str, inputs: &[&Path]) -> Result<Self> {
        let mut history = Vec::new();
        let mut records = Vec::new();
        for input in inputs {
            records.push((input.display().to_string(), sha256_file(input)?));
            if let Some(superblock) = superblock_offset(input) {
                check_global_heaps(input, superblock)?;
                if let Ok(file) = hdf5::File::open(input) {
                    for line in read_str_list_attr(&file, "history").unwrap_or_default() {
                        if !history.contains(&line) {
                            history.push(line);
                        }
                    }
                }
            }
        }
        history.push(command_line.to_string());
        Ok(Provenance {
            creator: format!("{tool} {}", env!("CARGO_PKG_VERSION")),
            command_line: command_line.to_string(),
            created: now_iso8601(),
            inputs: records,
            history,
        })
    }

    /// Read the provenance attributes of an open file (missing ones empty).
    pub fn read(file: &hdf5::File) -> Provenance {
        let inputs = read_str_list_attr(file, "inputs")
            .unwrap_or_default()
            .into_iter()
            .map(|s| match s.rsplit_once(' ') {
                Some((p, h)) if h.starts_with("sha256:") => {
                    (p.to_string(), h.trim_start_matches("sha256:").to_string())
                }
                _ => (s, String::new()),
            })
            .collect();
        Provenance {
            creator: read_str_attr(file, "creator").unwrap_or_default(),
            command_line: read_str_attr(file, "command_line").unwrap_or_default(),
            created: read_str_attr(file, "created").unwrap_or_default(),
            inputs,
            history: read_str_list_attr(file, "history").unwrap_or_default(),
        }
    }

    fn write(&self, file: &hdf5::File) -> Result<()> {
        write_str_attr(file, "creator", &self.creator)?;
        write_str_attr(file, "command_line", &self.command_line)?;
        write_str_attr(file, "created", &self.created)?;
        let inputs: Vec<String> = self
            .inputs
            .iter()
            .map(|(p, h)| format!("{p} sha256:{h}"))
            .collect();
        write_str_list_attr(file, "inputs", &inputs)?;
        write_str_list_attr(file, "history", &self.history)?;
        Ok(())
    }
}

/// Node indices from a text file, separated by whitespace or commas (a
/// region's node set).
pub fn read_node_list(path: &Path) -> Result<Vec<u32>> {
    let body = std::fs::read_to_string(path)
        .with_context(|| format!("{}: cannot read the node list", path.display()))?;
    let nodes = body
        .split(|c: char| c.is_whitespace() || c == ',')
        .filter(|t| !t.is_empty())
        .map(|t| {
            t.parse::<u32>().map_err(|_| {
                anyhow::anyhow!(
                    "{}: expected node indices (integers >= 0), found {t:?}",
                    path.display()
                )
            })
        })
        .collect::<Result<Vec<u32>>>()?;
    if nodes.is_empty() {
        bail!("{}: the node list holds no node indices", path.display());
    }
    Ok(nodes)
}

/// SHA-256 of a file's bytes, hex.
pub fn sha256_file(path: &Path) -> Result<String> {
    use std::io::Read;
    let mut f = std::fs::File::open(path)
        .with_context(|| format!("{}: cannot open input", path.display()))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; 1 << 20];
    loop {
        let n = f
            .read(&mut buf)
            .with_context(|| format!("{}: read failed", path.display()))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
    }
    Ok(hasher
        .finalize()
        .iter()
        .map(|b| format!("{b:02x}"))
        .collect())
}

/// Current UTC time as ISO 8601; `SOURCE_DATE_EPOCH` (seconds) overrides it
/// for byte-reproducible outputs.
pub fn now_iso8601() -> String {
    let secs = std::env::var("SOURCE_DATE_EPOCH")
        .ok()
        .and_then(|s| s.trim().parse::<i64>().ok())
        .unwrap_or_else(|| {
            std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map(|d| d.as_secs() as i64)
                .unwrap_or(0)
        });
    let days = secs.div_euclid(86_400);
    let rem = secs.rem_euclid(86_400);
    // Civil-from-days (Howard Hinnant's algorithm).
    let z = days + 719_468;
    let era = z.div_euclid(146_097);
    let doe = z.rem_euclid(146_097);
    let yoe = (doe - doe / 1460 + doe / 36_524 - doe / 146_096) / 365;
    let doy = doe - (365 * yoe + yoe / 4 - yoe / 100);
    let mp = (5 * doy + 2) / 153;
    let d = doy - (153 * mp + 2) / 5 + 1;
    let m = if mp < 10 { mp + 3 } else { mp - 9 };
    let y = yoe + era * 400 + if m <= 2 { 1 } else { 0 };
    format!(
        "{y:04}-{m:02}-{d:02}T{:02}:{:02}:{:02}Z",
        rem / 3600,
        (rem % 3600) / 60,
        rem % 60
    )
}

/// Free bytes on the file system that holds `dir` (None when unknown).
pub fn free_disk_space(dir: &Path) -> Option<u64> {
    use std::os::unix::ffi::OsStrExt;
    let c = std::ffi::CString::new(dir.as_os_str().as_bytes()).ok()?;
    // SAFETY: statvfs writes only the struct it is given; `c` is a valid
    // NUL-terminated path.
    let mut st: libc::statvfs = unsafe { std::mem::zeroed() };
    let rc = unsafe { libc::statvfs(c.as_ptr(), &mut st) };
    (rc == 0).then(|| st.f_bavail as u64 * st.f_frsize as u64)
}

/// Refuse an output estimated at `bytes` (uncompressed) that the disk
/// holding `dest` cannot take, before any work is spent on it.
pub fn check_output_space(dest: &Path, bytes: Option<u64>, what: &str) -> Result<()> {
    let dir = match dest.parent() {
        Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
        _ => PathBuf::from("."),
    };
    let fmt = crate::memory::format_bytes;
    match (bytes, free_disk_space(&dir)) {
        (None, _) => bail!("{}: {what} would exceed 2^64 bytes", dest.display()),
        (Some(b), Some(free)) if b > free => bail!(
            "{}: {what} needs about {} but only {} is free on that disk",
            dest.display(),
            fmt(b),
            fmt(free)
        ),
        _ => Ok(()),
    }
}

// ---------------------------------------------------------------------------
// Atomic outputs

static PENDING: Mutex<Vec<PathBuf>> = Mutex::new(Vec::new());

/// Remove every temporary output not yet committed and end the process
/// with `code` (the SIGINT/SIGTERM/SIGHUP handler). The registry stays locked
/// until exit, so no new temporary can be registered after the sweep.
pub fn remove_pending_outputs_and_exit(code: i32) -> ! {
    let guard = PENDING.lock();
    if let Ok(list) = &guard {
        for p in list.iter() {
            let _ = std::fs::remove_file(p);
            let _ = std::fs::remove_dir_all(p);
        }
    }
    std::process::exit(code)
}

/// Remove `.NAME.tmp-PID` leftovers next to `dest` whose process is gone (a
/// run killed by SIGKILL or a power cut cannot clean up after itself).
fn remove_stale_temporaries(dir: &Path, name: &str) {
    let prefix = format!(".{name}.tmp-");
    let Ok(entries) = std::fs::read_dir(dir) else {
        return;
    };
    for e in entries.filter_map(|e| e.ok()) {
        let file = e.file_name().to_string_lossy().to_string();
        let Some(pid) = file
            .strip_prefix(&prefix)
            .and_then(|p| p.parse::<i32>().ok())
        else {
            continue;
        };
        // SAFETY: kill with signal 0 only checks whether the process exists.
        let gone = pid > 0
            && unsafe { libc::kill(pid, 0) } != 0
            && std::io::Error::last_os_error().raw_os_error() == Some(libc::ESRCH);
        if gone {
            log::info!(
                "removing stale temporary {} of process {pid}",
                e.path().display()
            );
            let _ = std::fs::remove_file(e.path());
            let _ = std::fs::remove_dir_all(e.path());
        }
    }
}

/// A file or directory written under a temporary name next to its
/// destination and renamed into place by [`AtomicOutput::commit`]. Dropped
/// without commit, it removes the temporary.
#[derive(Debug)]
pub struct AtomicOutput {
    tmp: PathBuf,
    dest: PathBuf,
    committed: bool,
}

impl AtomicOutput {
    pub fn new(dest: &Path) -> Result<Self> {
        let name = dest
            .file_name()
            .ok_or_else(|| anyhow!("{}: output path has no file name", dest.display()))?
            .to_string_lossy()
            .to_string();
        let dir = match dest.parent() {
            Some(p) if !p.as_os_str().is_empty() => p.to_path_buf(),
            _ => PathBuf::from("."),
        };
        if !dir.is_dir() {
            bail!(
                "{}: output directory {} does not exist",
                dest.display(),
                dir.display()
            );
        }
        remove_stale_temporaries(&dir, &name);
        let tmp = dir.join(format!(".{name}.tmp-{}", std::process::id()));
        let _ = std::fs::remove_file(&tmp);
        let _ = std::fs::remove_dir_all(&tmp);
        PENDING
            .lock()
            .map_err(|_| anyhow!("output registry poisoned"))?
            .push(tmp.clone());
        Ok(AtomicOutput {
            tmp,
            dest: dest.to_path_buf(),
            committed: false,
        })
    }

    /// Where to write now.
    pub fn path(&self) -> &Path {
        &self.tmp
    }

    pub fn dest(&self) -> &Path {
        &self.dest
    }

    /// Move the finished temporary into place (replacing an old output).
    pub fn commit(mut self) -> Result<()> {
        if self.dest.is_dir() && self.tmp.is_dir() {
            std::fs::remove_dir_all(&self.dest)
                .with_context(|| format!("{}: cannot replace old output", self.dest.display()))?;
        }
        std::fs::rename(&self.tmp, &self.dest)
            .with_context(|| format!("{}: cannot move output into place", self.dest.display()))?;
        self.committed = true;
        self.unregister();
        Ok(())
    }

    fn unregister(&self) {
        if let Ok(mut list) = PENDING.lock() {
            list.retain(|p| p != &self.tmp);
        }
    }
}

impl Drop for AtomicOutput {
    fn drop(&mut self) {
        if !self.committed {
            let _ = std::fs::remove_file(&self.tmp);
            let _ = std::fs::remove_dir_all(&self.tmp);
            self.unregister();
        }
    }
}

// ---------------------------------------------------------------------------
// Writing

/// An HDF5 output being written: the open file plus its atomic guard.
pub struct H5Writer {
    pub file: hdf5::File,
    guard: AtomicOutput,
}

impl H5Writer {
    /// Create the temporary output and write schema and provenance.
    pub fn create(dest: &Path, schema: Schema, prov: &Provenance) -> Result<Self> {
        let guard = AtomicOutput::new(dest)?;
        let file = hdf5::File::with_options()
            .with_fcpl(|p| p.obj_track_times(false))
            .create(guard.path())
            .map_err(|e| anyhow!("{}: cannot create HDF5 file: {e}", dest.display()))?;
        write_str_attr(&file, "schema", schema.name)?;
        write_array_attr(&file, "schema_version", &[schema.major, schema.minor])?;
        prov.write(&file)?;
        Ok(H5Writer { file, guard })
    }

    /// Close the file and rename it into place.
    pub fn finish(self) -> Result<()> {
        let H5Writer { file, guard } = self;
        file.flush()
            .map_err(|e| anyhow!("{}: flush failed: {e}", guard.dest().display()))?;
        file.close()
            .map_err(|e| anyhow!("{}: close failed: {e}", guard.dest().display()))?;
        guard.commit()
    }

    pub fn dest(&self) -> &Path {
        self.guard.dest()
    }
}

/// Create (or open) the group at a slash-separated path, making parents.
pub fn ensure_group(file: &hdf5::File, path: &str) -> Result<Group> {
    let mut group: Group = file.as_group()?;
    for part in path.split('/').filter(|p| !p.is_empty()) {
        group = match group.group(part) {
            Ok(g) => g,
            Err(_) => group.create_group(part)?,
        };
    }
    Ok(group)
}

/// Index and value of the first NaN or infinity among `values` (floats
/// only; other element types are always finite). The type test is on the
/// concrete `T`, so it compiles away.
fn first_non_finite<'v, T: 'static>(
    values: impl IntoIterator<Item = &'v T>,
) -> Option<(usize, f64)> {
    use std::any::Any;
    values.into_iter().enumerate().find_map(|(i, v)| {
        let v = v as &dyn Any;
        let x = if let Some(x) = v.downcast_ref::<f64>() {
            *x
        } else if let Some(x) = v.downcast_ref::<f32>() {
            *x as f64
        } else {
            return None;
        };
        (!x.is_finite()).then_some((i, x))
    })
}

/// Refuse to store a NaN or an infinity: an output must hold numbers.
fn check_finite_output<'v, T: 'static>(
    name: &str,
    values: impl IntoIterator<Item = &'v T>,
) -> Result<()> {
    match first_non_finite(values) {
        Some((i, x)) => {
            bail!("dataset {name}: element {i} is {x}; refusing to write a non-finite result")
        }
        None => Ok(()),
    }
}

/// Write an array dataset with an optional `units` attribute. Large arrays
/// are chunked, shuffled and deflated (standard HDF5 filters h5py reads).
pub fn write_array<'a, T, D>(
    group: &Group,
    name: &str,
    data: ArrayView<'a, T, D>,
    units: Option<&str>,
) -> Result<Dataset>
where
    T: H5Type + Clone + 'static,
    D: Dimension,
{
    check_finite_output(name, data.iter())?;
    let shape: Vec<usize> = data.shape().to_vec();
    let n: usize = shape.iter().product();
    let standard = data.as_standard_layout();
    let mut builder = group.new_dataset_builder().obj_track_times(false);
    if n * std::mem::size_of::<T>() > 1 << 16 && !shape.is_empty() {
        // Chunk along the first axis, about 1 MiB a chunk.
        let row: usize = shape[1..].iter().product::<usize>().max(1) * std::mem::size_of::<T>();
        let rows = ((1usize << 20) / row).clamp(1, shape[0].max(1));
        let mut chunk = shape.clone();
        chunk[0] = rows;
        // Shuffle + fast deflate: the byte-transposed arrays (K's repeated
        // element values, sorted indices) compress as well as at deflate 4
        // for a fraction of the time, which dominated writing a system.
        builder = builder.chunk(chunk).shuffle().deflate(1);
    }
    let ds = builder
        .with_data(&standard.view().into_dyn())
        .create(name)
        .map_err(|e| anyhow!("cannot write dataset {name}: {e}"))?;
    if let Some(u) = units {
        write_str_attr(&ds, "units", u)?;
    }
    Ok(ds)
}

/// Element types stored byte for byte by [`write_array_parallel`]: their
/// native-endian bytes are the dataset's (native) file type.
pub trait PlainElement: H5Type + Copy + Default + Send + Sync {
    const SIZE: usize;
    /// The native-endian bytes of `self` into `out` (`SIZE` bytes).
    fn put(self, out: &mut [u8]);
}

macro_rules! plain_element {
    ($($t:ty),*) => {$(
        impl PlainElement for $t {
            const SIZE: usize = std::mem::size_of::<$t>();
            fn put(self, out: &mut [u8]) {
                out.copy_from_slice(&self.to_ne_bytes());
            }
        }
    )*};
}
plain_element!(u8, u16, u32, u64, i8, i16, i32, i64, f32, f64);

/// Chunk shape of about `target` bytes for a C-order array: the chunk
/// spans whole trailing axes, so every chunk is one contiguous run of the
/// flat array. Returns (chunk shape, index of the split axis).
fn contiguous_chunk(shape: &[usize], elem: usize, target: usize) -> (Vec<usize>, usize) {
    let mut chunk = vec![1usize; shape.len()];
    for a in 0..shape.len() {
        let trailing: usize = shape[a + 1..].iter().product::<usize>().max(1) * elem;
        if shape[a] * trailing <= target || a + 1 == shape.len() || trailing <= target {
            chunk[a] = (target / trailing).clamp(1, shape[a].max(1));
            chunk[a + 1..].copy_from_slice(&shape[a + 1..]);
            return (chunk, a);
        }
    }
    (chunk, 0)
}

/// Like [`write_array`], for large arrays written by the scan-sized stages:
/// chunks of about 1 MiB (whole trailing axes), each byte-shuffled (for
/// elements wider than a byte) and deflated in parallel, then written in
/// order with HDF5's direct chunk write. The filters are HDF5's standard
/// shuffle and deflate, so any HDF5 reader decodes the data; the bytes do
/// not depend on the thread count.
pub fn write_array_parallel<'a, T, D>(
    group: &Group,
    name: &str,
    data: ArrayView<'a, T, D>,
    units: Option<&str>,
) -> Result<Dataset>
where
    T: PlainElement + 'static,
    D: Dimension,
{
    use rayon::prelude::*;
    use std::io::Write as _;
    check_finite_output(name, data.iter())?;

    let shape: Vec<usize> = data.shape().to_vec();
    let n: usize = shape.iter().product();
    if n * T::SIZE <= 1 << 16 || shape.is_empty() {
        return write_array(group, name, data, units);
    }
    let standard = data.as_standard_layout();
    let Some(flat) = standard.as_slice() else {
        return write_array(group, name, data, units);
    };
    let (chunk, axis) = contiguous_chunk(&shape, T::SIZE, 1 << 20);
    let mut b = group
        .new_dataset_builder()
        .obj_track_times(false)
        .empty::<T>()
        .shape(shape.clone())
        .chunk(chunk.clone());
    if T::SIZE > 1 {
        b = b.shuffle();
    }
    let ds = b
        .deflate(1)
        .create(name)
        .map_err(|e| anyhow!("cannot write dataset {name}: {e}"))?;
    // Chunk (o, j): outer index o over the axes before `axis`, block j of
    // `chunk[axis]` rows along it; rows are `row` values long.
    let row: usize = shape[axis + 1..].iter().product::<usize>().max(1);
    let len = shape[axis];
    let blocks = len.div_ceil(chunk[axis]);
    let outer: usize = shape[..axis].iter().product::<usize>().max(1);
    let per_chunk = chunk[axis] * row;
    let compress = |id: usize| -> Result<Vec<u8>> {
        let (o, j) = (id / blocks, id % blocks);
        let start = (o * len + j * chunk[axis]) * row;
        let rows = chunk[axis].min(len - j * chunk[axis]);
        let values = &flat[start..start + rows * row];
        // Shuffle: byte k of element i goes to k * per_chunk + i; the
        // padding of a partial chunk is zeros (the fill value).
        let mut bytes = vec![0u8; per_chunk * T::SIZE];
        let mut one = [0u8; 8];
        for (i, v) in values.iter().enumerate() {
            v.put(&mut one[..T::SIZE]);
            for (k, byte) in one[..T::SIZE].iter().enumerate() {
                bytes[k * per_chunk + i] = *byte;
            }
        }
        let mut z = flate2::write::ZlibEncoder::new(
            Vec::with_capacity(bytes.len() / 2),
            flate2::Compression::new(1),
        );
        z.write_all(&bytes)?;
        Ok(z.finish()?)
    };
    let total = outer * blocks;
    // Batches bound the memory held by compressed chunks.
    for batch in (0..total).collect::<Vec<_>>().chunks(16) {
        let packed: Vec<Result<Vec<u8>>> = batch.par_iter().map(|&id| compress(id)).collect();
        for (&id, z) in batch.iter().zip(packed) {
            let z = z.map_err(|e| anyhow!("cannot write dataset {name}: {e}"))?;
            let (mut o, j) = (id / blocks, id % blocks);
            let mut offset = vec![0 as hdf5_sys::h5::hsize_t; shape.len()];
            offset[axis] = (j * chunk[axis]) as hdf5_sys::h5::hsize_t;
            for a in (0..axis).rev() {
                offset[a] = (o % shape[a]) as hdf5_sys::h5::hsize_t;
                o /= shape[a];
            }
            // SAFETY: `ds` is an open dataset, `offset` has one entry per
            // dimension, and `z` (z.len() bytes) outlives the call.
            let rc = hdf5::sync::sync(|| unsafe {
                hdf5_sys::h5d::H5Dwrite_chunk(
                    ds.id(),
                    hdf5_sys::h5p::H5P_DEFAULT,
                    0,
                    offset.as_ptr(),
                    z.len(),
                    z.as_ptr().cast(),
                )
            });
            if rc < 0 {
                bail!("cannot write dataset {name}: HDF5 refused chunk {id}");
            }
        }
    }
    if let Some(u) = units {
        write_str_attr(&ds, "units", u)?;
    }
    Ok(ds)
}

/// Write a 1-D dataset from a slice.
pub fn write_vec<T: H5Type + Clone + 'static>(
    group: &Group,
    name: &str,
    data: &[T],
    units: Option<&str>,
) -> Result<Dataset> {
    write_array(group, name, ArrayView::from(data), units)
}

/// Write rows of fixed width (e.g. points as N x 3).
pub fn write_rows<T: H5Type + Copy + 'static, const W: usize>(
    group: &Group,
    name: &str,
    rows: &[[T; W]],
    units: Option<&str>,
) -> Result<Dataset> {
    let flat: Vec<T> = rows.iter().flat_map(|r| r.iter().copied()).collect();
    let view = ArrayView::from_shape((rows.len(), W), &flat)?;
    write_array(group, name, view, units)
}

pub fn write_str_attr(loc: &Location, name: &str, value: &str) -> Result<()> {
    let v: VarLenUnicode = value
        .parse()
        .map_err(|e| anyhow!("attribute {name}: cannot store string: {e}"))?;
    loc.new_attr::<VarLenUnicode>()
        .create(name)
        .and_then(|a| a.write_scalar(&v))
        .map_err(|e| anyhow!("cannot write attribute {name}: {e}"))
}

pub fn write_str_list_attr(loc: &Location, name: &str, values: &[String]) -> Result<()> {
    let v: Vec<VarLenUnicode> = values
        .iter()
        .map(|s| {
            s.parse()
                .map_err(|e| anyhow!("attribute {name}: cannot store string: {e}"))
        })
        .collect::<Result<_>>()?;
    loc.new_attr::<VarLenUnicode>()
        .shape(v.len())
        .create(name)
        .and_then(|a| a.write(&v))
        .map_err(|e| anyhow!("cannot write attribute {name}: {e}"))
}

/// A scalar attribute of any HDF5 type.
pub fn write_scalar_attr<T: H5Type>(loc: &Location, name: &str, value: T) -> Result<()> {
    loc.new_attr::<T>()
        .create(name)
        .and_then(|a| a.write_scalar(&value))
        .map_err(|e| anyhow!("cannot write attribute {name}: {e}"))
}

/// A one-dimensional attribute of any HDF5 type.
pub fn write_array_attr<T: H5Type>(loc: &Location, name: &str, values: &[T]) -> Result<()> {
    loc.new_attr::<T>()
        .shape(values.len())
        .create(name)
        .and_then(|a| a.write(values))
        .map_err(|e| anyhow!("cannot write attribute {name}: {e}"))
}

// The typed writers fix the stored HDF5 type where the layout names it (a
// bare integer literal given to the generic ones would be stored as i32).
pub fn write_f64_attr(loc: &Location, name: &str, value: f64) -> Result<()> {
    write_scalar_attr(loc, name, value)
}

pub fn write_f64s_attr(loc: &Location, name: &str, values: &[f64]) -> Result<()> {
    write_array_attr(loc, name, values)
}

/// A 4x4 f64 attribute (row-major).
pub fn write_matrix4_attr(
    loc: &Location,
    name: &str,
    m: &crate::geom::affine::Affine,
) -> Result<()> {
    let flat: Vec<f64> = m.iter().flatten().copied().collect();
    loc.new_attr::<f64>()
        .shape([4, 4])
        .create(name)
        .and_then(|at| at.write_raw(&flat))
        .map_err(|e| anyhow!("cannot write attribute {name}: {e}"))
}

/// A voxel-to-world affine as a 4x4 f64 attribute `affine` (row-major,
/// metres) with its `affine_units`.
pub fn write_affine_attr(loc: &Location, a: &crate::geom::affine::Affine) -> Result<()> {
    write_matrix4_attr(loc, "affine", a)?;
    write_str_attr(loc, "affine_units", "m")
}

pub fn write_u64s_attr(loc: &Location, name: &str, values: &[u64]) -> Result<()> {
    write_array_attr(loc, name, values)
}

pub fn write_u64_attr(loc: &Location, name: &str, value: u64) -> Result<()> {
    write_scalar_attr(loc, name, value)
}

// ---------------------------------------------------------------------------
// Reading

/// A string read from a file as UTF-8, refused when it is not: the hdf5
/// crate's `as_str` assumes valid UTF-8 without checking, and a `&str` over
/// invalid bytes is undefined behaviour (it crashed the error formatting).
fn checked_text(bytes: &[u8], name: &str) -> Result<String> {
    String::from_utf8(bytes.to_vec()).map_err(|e| {
        anyhow!(
            "attribute {name}: not valid UTF-8 (byte {} of the string)",
            e.utf8_error().valid_up_to()
        )
    })
}

pub(crate) fn read_str_attr(loc: &Location, name: &str) -> Result<String> {
    let a = loc.attr(name)?;
    if let Ok(s) = a.read_scalar::<VarLenUnicode>() {
        return checked_text(s.as_bytes(), name);
    }
    let s = a.read_scalar::<hdf5::types::VarLenAscii>()?;
    checked_text(s.as_bytes(), name)
}

pub(crate) fn read_str_list_attr(loc: &Location, name: &str) -> Result<Vec<String>> {
    let a = loc.attr(name)?;
    if a.ndim() == 0 {
        return Ok(vec![read_str_attr(loc, name)?]);
    }
    if let Ok(v) = a.read_raw::<VarLenUnicode>() {
        return v.iter().map(|s| checked_text(s.as_bytes(), name)).collect();
    }
    let v = a.read_raw::<hdf5::types::VarLenAscii>()?;
    v.iter().map(|s| checked_text(s.as_bytes(), name)).collect()
}

const HDF5_SIGNATURE: [u8; 8] = [0x89, b'H', b'D', b'F', b'\r', b'\n', 0x1a, b'\n'];

/// Offset of the HDF5 superblock (0 or a user block's size), if any.
fn superblock_offset(path: &Path) -> Option<u64> {
    use std::io::{Read, Seek, SeekFrom};
    let mut f = std::fs::File::open(path).ok()?;
    let len = f.metadata().map(|m| m.len()).unwrap_or(0);
    let mut off = 0u64;
    while off + 8 <= len {
        let mut buf = [0u8; 8];
        f.seek(SeekFrom::Start(off)).ok()?;
        f.read_exact(&mut buf).ok()?;
        if buf == HDF5_SIGNATURE {
            return Some(off);
        }
        off = if off == 0 { 512 } else { off * 2 };
    }
    None
}

/// True when the file starts with the HDF5 signature (at 0 or a user block).
pub fn is_hdf5(path: &Path) -> bool {
    superblock_offset(path).is_some()
}

/// Refuse a file whose global heap would send HDF5 into an endless loop.
///
/// Variable-length strings (every attribute string voxsim writes) live in
/// global heap collections ("GCOL"). HDF5 1.10 walks a collection's objects
/// by their stored sizes; an object with heap index 0 and size 0 (e.g. a
/// zeroed run of bytes) never advances the walk, and reading any string of
/// that collection spins forever (h5py too). An object that runs past its
/// collection's end is refused as well: the walk's pointer arithmetic would
/// wrap. This check walks every collection the same way first; it reads the
/// file once, as the provenance hash does.
fn check_global_heaps(path: &Path, superblock: u64) -> Result<()> {
    use std::io::Read;
    use std::os::unix::fs::FileExt;
    let unreadable = |e: std::io::Error| anyhow!("{}: cannot read: {e}", path.display());
    let mut file = std::fs::File::open(path).map_err(unreadable)?;
    let file_len = file.metadata().map_err(unreadable)?.len();
    let read_at = |file: &std::fs::File, at: u64, buf: &mut [u8]| file.read_exact_at(buf, at);
    // The walk assumes 8-byte lengths (superblock versions 0-1 store the size
    // at byte 14, versions 2-3 at byte 10); other layouts are left to HDF5.
    let mut sb = [0u8; 16];
    if read_at(&file, superblock, &mut sb).is_err() {
        return Ok(());
    }
    let length_size = match sb[8] {
        0 | 1 => sb[14],
        2 | 3 => sb[10],
        _ => 0,
    };
    if length_size != 8 {
        return Ok(());
    }
    // Where collections start: one streaming pass for the signature.
    let mut starts = vec![];
    {
        let mut block = vec![0u8; 1 << 22];
        let mut carry = 0usize;
        let mut base = 0u64;
        loop {
            let n = file.read(&mut block[carry..]).map_err(unreadable)?;
            if n == 0 {
                break;
            }
            let filled = carry + n;
            for i in memchr::memmem::find_iter(&block[..filled], b"GCOL") {
                starts.push(base + i as u64);
            }
            // Keep the last 3 bytes: a signature may straddle two reads.
            carry = filled.min(3);
            block.copy_within(filled - carry..filled, 0);
            base += (filled - carry) as u64;
        }
        starts.dedup();
    }
    let damaged = |at: u64, what: &str| {
        anyhow!(
            "{}: damaged HDF5 file: global heap collection at byte {at}: {what}",
            path.display()
        )
    };
    const HEADER: usize = 16;
    let u64_at = |b: &[u8], p: usize| u64::from_le_bytes(b[p..p + 8].try_into().unwrap());
    let mut heap = vec![];
    for start in starts {
        // Signature, version 1, 3 reserved bytes, collection size.
        let mut head = [0u8; HEADER];
        if read_at(&file, start, &mut head).is_err() || head[4] != 1 {
            continue;
        }
        let size = u64_at(&head, 8);
        // Collections are at least 4 KiB; a size past the end of the file is
        // damage HDF5 reports itself.
        if size < 4096 || size > file_len - start {
            continue;
        }
        heap.resize(size as usize, 0);
        if read_at(&file, start, &mut heap).is_err() {
            continue;
        }
        let end = heap.len();
        let mut p = HEADER;
        while p + HEADER <= end {
            let index = u16::from_le_bytes([heap[p], heap[p + 1]]);
            let object = u64_at(&heap, p + 8);
            // HDF5's step: a free-space object (index 0) by its stored size,
            // any other by header plus data rounded up to 8 bytes.
            let step = if index == 0 {
                object
            } else {
                (HEADER as u64).saturating_add(object.div_ceil(8).saturating_mul(8))
            };
            if step == 0 {
                return Err(damaged(start, "an empty free-space object"));
            }
            if step > (end - p) as u64 {
                return Err(damaged(
                    start,
                    &format!("object {index} of {object} bytes runs past its end"),
                ));
            }
            p += step as usize;
        }
    }
    Ok(())
}

/// Names of an object's attributes, after checking the attribute messages
/// of its object header: HDF5 1.10 crashes (SIGSEGV) while listing the
/// attributes of an object whose attribute message holds a damaged datatype
/// or dataspace, where reading an attribute by name fails cleanly. Version-1
/// object headers (what HDF5 writes by default, and every voxsim file) are
/// walked here, continuation blocks included; others are left to HDF5.
pub(crate) fn attribute_names(path: &Path, loc: &Location, obj: &str) -> Result<Vec<String>> {
    let mut info = std::mem::MaybeUninit::<hdf5_sys::h5o::H5O_info1_t>::uninit();
    // SAFETY: H5Oget_info2 fills the struct it is given for a valid id.
    let rc = hdf5::sync::sync(|| unsafe {
        hdf5_sys::h5o::H5Oget_info2(loc.id(), info.as_mut_ptr(), hdf5_sys::h5o::H5O_INFO_BASIC)
    });
    if rc < 0 {
        bail!("{}: {obj}: cannot read its object header", path.display());
    }
    // SAFETY: H5Oget_info2 succeeded, so the struct is initialized.
    let addr = unsafe { info.assume_init() }.addr;
    check_v1_attribute_messages(path, addr).map_err(|what| {
        anyhow!(
            "{}: damaged HDF5 file: object header of {obj}: {what}",
            path.display()
        )
    })?;
    loc.attr_names()
        .map_err(|e| anyhow!("{}: {obj}: cannot list attributes: {e}", path.display()))
}

fn check_v1_attribute_messages(path: &Path, addr: u64) -> std::result::Result<(), String> {
    use std::os::unix::fs::FileExt;
    let file = std::fs::File::open(path).map_err(|e| format!("cannot read: {e}"))?;
    let read = |at: u64, len: usize| -> std::result::Result<Vec<u8>, String> {
        let mut b = vec![0u8; len];
        file.read_exact_at(&mut b, at)
            .map_err(|_| format!("{len} bytes at {at} lie past the end of the file"))?;
        Ok(b)
    };
    let u16_at = |b: &[u8], p: usize| u16::from_le_bytes([b[p], b[p + 1]]) as usize;
    let prefix = read(addr, 16)?;
    if prefix[0] != 1 {
        return Ok(());
    }
    let size = u32::from_le_bytes(prefix[8..12].try_into().unwrap()) as usize;
    let mut blocks = vec![(addr + 16, size)];
    let mut done = 0;
    while let Some((start, len)) = blocks.pop() {
        done += 1;
        if done > 1000 || len > 1 << 30 {
            return Err("implausible chain of continuation blocks".into());
        }
        let b = read(start, len)?;
        let mut p = 0;
        while p + 8 <= len {
            let (kind, size) = (u16_at(&b, p), u16_at(&b, p + 2));
            let data = p + 8;
            if data + size > len {
                return Err(format!(
                    "message at byte {} runs past its block",
                    start as usize + p
                ));
            }
            let d = &b[data..data + size];
            match kind {
                0x10 if size >= 16 => {
                    let at = u64::from_le_bytes(d[0..8].try_into().unwrap());
                    let n = u64::from_le_bytes(d[8..16].try_into().unwrap());
                    blocks.push((at, n as usize));
                }
                0x0c => check_attribute_message(d).map_err(|what| {
                    format!(
                        "attribute message at byte {}: {what}",
                        start as usize + data
                    )
                })?,
                _ => {}
            }
            p = data + size;
        }
    }
    Ok(())
}

/// The layout checks HDF5 itself omits before it decodes an attribute.
fn check_attribute_message(d: &[u8]) -> std::result::Result<(), String> {
    if d.len() < 8 {
        return Err("shorter than its header".into());
    }
    let field = |p: usize| u16::from_le_bytes([d[p], d[p + 1]]) as usize;
    let (name, dtype, space) = (field(2), field(4), field(6));
    let pad = |n: usize, v: u8| if v == 1 { n.div_ceil(8) * 8 } else { n };
    let version = d[0];
    let start = match version {
        1 | 2 => 8,
        // Version 3 adds the name's character set: 0 ASCII, 1 UTF-8.
        3 if d[8] <= 1 => 9,
        3 => return Err(format!("character set {} of its name", d[8])),
        v => return Err(format!("unknown version {v}")),
    };
    let dt_at = start + pad(name, version);
    let ds_at = dt_at + pad(dtype, version);
    if name == 0 || dtype == 0 || space == 0 || ds_at + pad(space, version) > d.len() {
        return Err("its name, datatype and dataspace do not fit".into());
    }
    if d[start + name - 1] != 0 {
        return Err("its name is not NUL-terminated".into());
    }
    let (dt_version, dt_class) = (d[dt_at] >> 4, d[dt_at] & 0x0f);
    if !(1..=5).contains(&dt_version) || dt_class > 10 {
        return Err(format!("datatype version {dt_version} class {dt_class}"));
    }
    // A variable-length type (voxsim's strings) holds its base type after
    // its 8-byte header; HDF5 crashes on a damaged one too. A string's base
    // is 1-byte characters; a sequence's is not itself compound, enum,
    // variable-length or array (no voxsim file holds one); base versions
    // above 3 (HDF5 1.12's references and later) crash HDF5 1.10 here.
    if dt_class == 9 {
        if dtype < 20 {
            return Err("variable-length datatype without its base type".into());
        }
        let (b_version, b_class) = (d[dt_at + 8] >> 4, d[dt_at + 8] & 0x0f);
        let b_size = u32::from_le_bytes(d[dt_at + 12..dt_at + 16].try_into().unwrap());
        let string = d[dt_at + 1] & 0x0f == 1;
        let ok = (1..=3).contains(&b_version)
            && if string {
                b_class == 0 && b_size == 1
            } else {
                matches!(b_class, 0..=5 | 7)
            };
        if !ok {
            return Err(format!(
                "variable-length datatype with base version {b_version} class {b_class} size {b_size}"
            ));
        }
    }
    let (ds_version, rank) = (d[ds_at], d[ds_at + 1]);
    if !(1..=2).contains(&ds_version) || rank > 32 {
        return Err(format!("dataspace version {ds_version} rank {rank}"));
    }
    // HDF5 reads datatype size x elements bytes of value after the
    // dataspace without checking them against the message (a flipped high
    // byte of a string's size crashed it).
    let dims_at = ds_at + if ds_version == 1 { 8 } else { 4 };
    let rank = rank as usize;
    if dims_at + 8 * rank > ds_at + space {
        return Err("its dataspace is shorter than its rank".into());
    }
    let elements = (0..rank).try_fold(1u64, |n, i| {
        let at = dims_at + 8 * i;
        n.checked_mul(u64::from_le_bytes(d[at..at + 8].try_into().unwrap()))
    });
    let element_size = u32::from_le_bytes(d[dt_at + 4..dt_at + 8].try_into().unwrap()) as u64;
    let value_at = (ds_at + pad(space, version)) as u64;
    let fits = elements
        .and_then(|n| n.checked_mul(element_size))
        .is_some_and(|bytes| element_size > 0 && value_at + bytes <= d.len() as u64);
    if !fits {
        return Err(format!(
            "its value ({element_size}-byte elements) does not fit the message"
        ));
    }
    Ok(())
}

/// Open any voxsim file read-only, without checking which schema it is.
pub fn open_any(path: &Path) -> Result<H5Reader> {
    if !path.exists() {
        bail!("{}: no such file", path.display());
    }
    let Some(superblock) = superblock_offset(path) else {
        bail!(
            "{}: not an HDF5 file (expected a voxsim HDF5 file)",
            path.display()
        );
    };
    check_global_heaps(path, superblock)?;
    let file = hdf5::File::open(path).map_err(|e| {
        anyhow!(
            "{}: cannot open as HDF5 (truncated or damaged file?): {}",
            path.display(),
            e
        )
    })?;
    let schema = if file.attr("schema").is_ok() {
        Some(
            read_str_attr(&file, "schema")
                .map_err(|e| anyhow!("{}: root {e:#}", path.display()))?,
        )
    } else {
        None
    };
    let version = file
        .attr("schema_version")
        .ok()
        .and_then(|a| a.read_raw::<u32>().ok());
    Ok(H5Reader {
        file,
        path: path.to_path_buf(),
        schema,
        version,
    })
}

/// Open a file and check that it holds `expected` with a known major version.
pub fn open(path: &Path, expected: Schema) -> Result<H5Reader> {
    let r = open_any(path)?;
    match &r.schema {
        None => bail!(
            "{}: root attribute schema: expected \"{}\", found none (not a voxsim file)",
            path.display(),
            expected.name
        ),
        Some(s) if s != expected.name => bail!(
            "{}: root attribute schema: expected \"{}\", found \"{}\"",
            path.display(),
            expected.name,
            s
        ),
        _ => {}
    }
    match r.version.as_deref() {
        Some([major, minor]) => {
            if *major != expected.major {
                bail!(
                    "{}: schema {} version {}.{} is not supported: this voxsim reads major version {} (found major {})",
                    path.display(),
                    expected.name,
                    major,
                    minor,
                    expected.major,
                    major
                );
            }
        }
        other => bail!(
            "{}: root attribute schema_version: expected [major, minor], found {:?}",
            path.display(),
            other
        ),
    }
    Ok(r)
}

/// An open input with helpers that turn every problem into one line naming
/// file and dataset.
pub struct H5Reader {
    pub file: hdf5::File,
    pub path: PathBuf,
    pub schema: Option<String>,
    pub version: Option<Vec<u32>>,
}

/// Expected extent of one axis.
#[derive(Debug, Clone, Copy)]
pub enum Dim {
    /// Any length.
    Any,
    /// Exactly this length.
    Is(usize),
}

fn shape_text(dims: &[Dim]) -> String {
    let parts: Vec<String> = dims
        .iter()
        .map(|d| match d {
            Dim::Any => "*".to_string(),
            Dim::Is(n) => n.to_string(),
        })
        .collect();
    format!("({})", parts.join(", "))
}

fn dtype_class(td: &TypeDescriptor) -> &'static str {
    match td {
        TypeDescriptor::Integer(_) => "int",
        TypeDescriptor::Unsigned(_) => "uint",
        TypeDescriptor::Float(_) => "float",
        TypeDescriptor::Boolean => "bool",
        TypeDescriptor::VarLenUnicode
        | TypeDescriptor::VarLenAscii
        | TypeDescriptor::FixedAscii(_)
        | TypeDescriptor::FixedUnicode(_) => "string",
        _ => "other",
    }
}

fn dtype_name(td: &TypeDescriptor) -> String {
    match td {
        TypeDescriptor::Integer(s) => format!("i{}", *s as usize * 8),
        TypeDescriptor::Unsigned(s) => format!("u{}", *s as usize * 8),
        TypeDescriptor::Float(s) => format!("f{}", *s as usize * 8),
        other => format!("{other}"),
    }
}

impl H5Reader {
    pub fn err(&self, what: impl Display) -> anyhow::Error {
        anyhow!("{}: {}", self.path.display(), what)
    }

    pub fn has(&self, name: &str) -> bool {
        self.file.link_exists(name)
    }

    pub fn dataset(&self, name: &str) -> Result<Dataset> {
        if !self.file.link_exists(name) {
            return Err(self.err(format!("dataset {name}: missing")));
        }
        self.file
            .dataset(name)
            .map_err(|_| self.err(format!("dataset {name}: not a dataset")))
    }

    pub fn group(&self, name: &str) -> Result<Group> {
        if !self.file.link_exists(name) {
            return Err(self.err(format!("group {name}: missing")));
        }
        self.file
            .group(name)
            .map_err(|_| self.err(format!("group {name}: not a group")))
    }

    /// Read a dataset as `T`, checking its shape against `dims` and that its
    /// dtype is of the same class as `T` (float widths and integer widths
    /// convert; int and float do not mix).
    pub fn array<T: H5Type + 'static>(&self, name: &str, dims: &[Dim]) -> Result<ArrayD<T>> {
        let ds = self.dataset(name)?;
        let shape = ds.shape();
        let want = T::type_descriptor();
        let found = ds
            .dtype()
            .and_then(|t| t.to_descriptor())
            .map_err(|e| self.err(format!("dataset {name}: unreadable dtype: {e}")))?;
        let ok_shape = shape.len() == dims.len()
            && shape.iter().zip(dims).all(|(s, d)| match d {
                Dim::Any => true,
                Dim::Is(n) => s == n,
            });
        let ok_dtype = dtype_class(&want) == dtype_class(&found)
            || (dtype_class(&want) == "uint" && dtype_class(&found) == "int")
            || (dtype_class(&want) == "int" && dtype_class(&found) == "uint");
        if !ok_shape || !ok_dtype {
            return Err(self.err(format!(
                "dataset {name}: expected shape {} of {}, found shape {:?} of {}",
                shape_text(dims),
                dtype_name(&want),
                shape,
                dtype_name(&found)
            )));
        }
        self.check_fits(name, &shape, want.size())?;
        let a = ds
            .as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_dyn::<T>()
            .map_err(|e| self.err(format!("dataset {name}: cannot read: {e}")))?;
        self.check_finite(name, &a)?;
        Ok(a)
    }

    /// Refuse to read a dataset whose declared shape does not fit in memory
    /// (a damaged or hostile file may declare 10^12 elements).
    pub(crate) fn check_fits(&self, name: &str, shape: &[usize], element: usize) -> Result<()> {
        crate::memory::check_array_fits(shape, element, &format!("dataset {name}"))
            .map_err(|e| self.err(e))
    }

    /// Every float read must be finite: NaN or Inf in an input would flow
    /// through the numerics into NaN outputs.
    pub(crate) fn check_finite<T: 'static, D: Dimension>(
        &self,
        name: &str,
        a: &ndarray::Array<T, D>,
    ) -> Result<()> {
        match first_non_finite(a.iter()) {
            Some((i, v)) => Err(self.err(format!(
                "dataset {name}: element {i} is {v}; expected finite numbers"
            ))),
            None => Ok(()),
        }
    }

    /// Read a 1-D dataset into a Vec, optionally of exact length.
    /// Elements `start..end` of a 1-D dataset of at least `end` elements.
    pub fn vec_range<T: H5Type + 'static>(
        &self,
        name: &str,
        start: usize,
        end: usize,
    ) -> Result<Vec<T>> {
        let ds = self.dataset(name)?;
        let shape = ds.shape();
        if shape.len() != 1 || shape[0] < end || start > end {
            return Err(self.err(format!(
                "dataset {name}: expected a 1-D dataset of at least {end} elements, found shape {shape:?}"
            )));
        }
        self.check_fits(name, &[end - start], T::type_descriptor().size())?;
        let a: ndarray::Array1<T> = ds
            .as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_slice_1d(ndarray::s![start..end])
            .map_err(|e| self.err(format!("dataset {name}: cannot read: {e}")))?;
        self.check_finite(name, &a)?;
        Ok(a.into_raw_vec_and_offset().0)
    }

    pub fn vec<T: H5Type + Clone + 'static>(
        &self,
        name: &str,
        len: Option<usize>,
    ) -> Result<Vec<T>> {
        let dim = len.map(Dim::Is).unwrap_or(Dim::Any);
        Ok(self.array::<T>(name, &[dim])?.into_raw_vec_and_offset().0)
    }

    /// Read an N x W dataset into rows.
    pub fn rows<T: H5Type + Copy + Default + 'static, const W: usize>(
        &self,
        name: &str,
        len: Option<usize>,
    ) -> Result<Vec<[T; W]>> {
        let dim = len.map(Dim::Is).unwrap_or(Dim::Any);
        let a = self.array::<T>(name, &[dim, Dim::Is(W)])?;
        let flat = a.as_standard_layout();
        let flat = flat
            .as_slice()
            .ok_or_else(|| self.err(format!("dataset {name}: not contiguous")))?;
        Ok(flat
            .chunks_exact(W)
            .map(|c| {
                let mut r = [T::default(); W];
                r.copy_from_slice(c);
                r
            })
            .collect())
    }

    /// A numeric attribute as `T` (any numeric width converts), optionally of
    /// exact length; `what` names the expectation in the error.
    fn attr_numbers<T: H5Type + 'static>(
        &self,
        obj: &str,
        name: &str,
        len: Option<usize>,
        what: &str,
    ) -> Result<Vec<T>> {
        let loc = self.location(obj)?;
        let v = loc
            .attr(name)
            .and_then(|a| {
                a.as_reader()
                    .conversion(hdf5::Conversion::Hard)
                    .read_raw::<T>()
            })
            .map_err(|_| self.err(format!("attribute {name} of {obj}: expected {what}")))?;
        if let Some(n) = len {
            if v.len() != n {
                return Err(self.err(format!(
                    "attribute {name} of {obj}: expected {n} values, found {}",
                    v.len()
                )));
            }
        }
        let floats = (&v as &dyn std::any::Any).downcast_ref::<Vec<f64>>();
        if let Some(x) = floats.and_then(|f| f.iter().find(|x| !x.is_finite())) {
            return Err(self.err(format!(
                "attribute {name} of {obj}: expected finite {what}, found {x}"
            )));
        }
        Ok(v)
    }

    /// The `affine` attribute of `obj` ([`write_affine_attr`]), checked
    /// against the grid's `spacing`; a file without one (older files, other
    /// writers) gets the grid frame [`crate::geom::affine::grid`].
    pub fn affine_attr(
        &self,
        obj: &str,
        spacing: [f64; 3],
        origin: [f64; 3],
    ) -> Result<crate::geom::affine::Affine> {
        use crate::geom::affine;
        if !self.has_attr(obj, "affine") {
            return Ok(affine::grid(spacing, origin));
        }
        let v = self.attr_f64s(obj, "affine", Some(16))?;
        let a: affine::Affine = std::array::from_fn(|r| std::array::from_fn(|c| v[4 * r + c]));
        if a[3] != [0.0, 0.0, 0.0, 1.0] {
            return Err(self.err(format!(
                "attribute affine of {obj}: the last row must be 0 0 0 1, found {:?}",
                a[3]
            )));
        }
        let cols = affine::spacing(&a);
        let mismatch = (0..3).any(|c| (cols[c] - spacing[c]).abs() > 1e-6 * spacing[c]);
        if mismatch || affine::det3(&a) == 0.0 {
            return Err(self.err(format!(
                "attribute affine of {obj}: its column lengths {cols:?} m must equal \
                 the spacing {spacing:?} m"
            )));
        }
        Ok(a)
    }

    pub fn attr_f64(&self, obj: &str, name: &str) -> Result<f64> {
        Ok(self.attr_numbers::<f64>(obj, name, Some(1), "a number")?[0])
    }

    pub fn attr_f64s(&self, obj: &str, name: &str, len: Option<usize>) -> Result<Vec<f64>> {
        self.attr_numbers(obj, name, len, "numbers")
    }

    pub fn attr_u64(&self, obj: &str, name: &str) -> Result<u64> {
        Ok(self.attr_numbers::<u64>(obj, name, Some(1), "an integer")?[0])
    }

    pub fn attr_u64s(&self, obj: &str, name: &str, len: Option<usize>) -> Result<Vec<u64>> {
        self.attr_numbers(obj, name, len, "integers")
    }

    pub fn attr_str(&self, obj: &str, name: &str) -> Result<String> {
        let loc = self.location(obj)?;
        read_str_attr(&loc, name)
            .map_err(|_| self.err(format!("attribute {name} of {obj}: expected a string")))
    }

    pub fn attr_strs(&self, obj: &str, name: &str) -> Result<Vec<String>> {
        let loc = self.location(obj)?;
        read_str_list_attr(&loc, name)
            .map_err(|_| self.err(format!("attribute {name} of {obj}: expected strings")))
    }

    pub fn has_attr(&self, obj: &str, name: &str) -> bool {
        self.location(obj)
            .map(|l| l.attr(name).is_ok())
            .unwrap_or(false)
    }

    fn location(&self, obj: &str) -> Result<Location> {
        if obj == "/" || obj.is_empty() {
            return Ok((**self.file).clone());
        }
        if !self.file.link_exists(obj) {
            return Err(self.err(format!("{obj}: missing")));
        }
        if let Ok(g) = self.file.group(obj) {
            return Ok((*g).clone());
        }
        self.file
            .dataset(obj)
            .map(|d| (**d).clone())
            .map_err(|_| self.err(format!("{obj}: not a group or dataset")))
    }

    pub fn provenance(&self) -> Provenance {
        Provenance::read(&self.file)
    }
}

/// Flatten an ndarray of any shape (helper for readers).
pub fn to_shape<T: Clone, const N: usize>(
    a: ArrayD<T>,
    shape: [usize; N],
) -> Result<ndarray::Array<T, ndarray::Dim<[usize; N]>>>
where
    ndarray::Dim<[usize; N]>: Dimension,
{
    let d = a.into_shape_with_order(IxDyn(&shape))?;
    Ok(d.into_dimensionality()?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::{Array3, Array4};

    #[test]
    fn parallel_chunked_arrays_read_back_exactly() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("chunks.h5");
        // Shapes whose chunks split the first or the second axis and leave
        // a partial last chunk.
        let a = Array3::from_shape_fn((97, 61, 59), |(z, y, x)| {
            ((z * 7919 + y * 104_729 + x * 31) % 1000) as f32 * 0.37 - 5.0
        });
        let m = Array4::from_shape_fn((3, 41, 101, 97), |(c, z, y, x)| {
            (c as f32 + 1.0) / ((z + y + x) as f32 + 1.5)
        });
        let b = Array3::from_shape_fn((129, 70, 131), |(z, y, x)| ((z + y * x) % 3) as u8);
        let d = Array3::from_shape_fn((9, 41, 43), |(z, y, x)| (z * y) as f64 - x as f64 / 3.0);
        {
            let f = hdf5::File::create(&p).unwrap();
            let g = f.as_group().unwrap();
            write_array_parallel(&g, "a", a.view(), Some("m")).unwrap();
            write_array_parallel(&g, "m", m.view(), None).unwrap();
            write_array_parallel(&g, "b", b.view(), None).unwrap();
            write_array_parallel(&g, "d", d.view(), None).unwrap();
            // Small arrays take the ordinary path.
            write_array_parallel(&g, "s", Array3::<f32>::ones((2, 3, 4)).view(), None).unwrap();
        }
        let f = hdf5::File::open(&p).unwrap();
        assert_eq!(
            f.dataset("a").unwrap().read::<f32, ndarray::Ix3>().unwrap(),
            a
        );
        assert_eq!(
            f.dataset("m").unwrap().read::<f32, ndarray::Ix4>().unwrap(),
            m
        );
        assert_eq!(
            f.dataset("b").unwrap().read::<u8, ndarray::Ix3>().unwrap(),
            b
        );
        assert_eq!(
            f.dataset("d").unwrap().read::<f64, ndarray::Ix3>().unwrap(),
            d
        );
        assert_eq!(
            f.dataset("s").unwrap().read::<f32, ndarray::Ix3>().unwrap(),
            Array3::<f32>::ones((2, 3, 4))
        );
        let ds = f.dataset("m").unwrap();
        assert_eq!(ds.chunk(), Some(vec![1, 26, 101, 97]));
        assert_eq!(f.dataset("a").unwrap().chunk(), Some(vec![72, 61, 59]));
        let filters = ds.filters();
        assert_eq!(filters.len(), 2, "{filters:?}");
        assert_eq!(f.dataset("b").unwrap().filters().len(), 1);
        assert!(f.dataset("a").unwrap().attr("units").is_ok());
    }

    #[test]
    fn contiguous_chunks_cover_whole_trailing_axes() {
        assert_eq!(
            contiguous_chunk(&[71, 220, 140], 4, 1 << 20),
            (vec![8, 220, 140], 0)
        );
        assert_eq!(
            contiguous_chunk(&[4, 71, 220, 140], 4, 1 << 20),
            (vec![1, 8, 220, 140], 1)
        );
        assert_eq!(contiguous_chunk(&[3, 5], 1, 1 << 20), (vec![3, 5], 0));
        assert_eq!(
            contiguous_chunk(&[2, 1 << 20], 4, 1 << 20),
            (vec![1, 1 << 18], 1)
        );
    }
}
