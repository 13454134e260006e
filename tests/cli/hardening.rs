//! The mutation suite: every schema's golden files, corrupted at a fixed,
//! seeded set of places, run through every tool that reads that schema under
//! a wall-clock and an address-space limit. Each run must exit 0 or 1 (never
//! a signal, a panic's 101 or the time limit), print at most 3 stderr lines,
//! leave nothing behind but its declared outputs (none on failure), and write
//! only finite numbers where it succeeds.
//!
//! `make test` runs `VARIANTS_PER_SCHEMA` variants a schema; `make fuzz` sets
//! VOXSIM_FUZZ_VARIANTS (thousands) and VOXSIM_FUZZ_REPORT, and the table it
//! writes is docs/reliability.md.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Stdio;
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::Mutex;
use std::time::{Duration, Instant};

use crate::util::*;

const VARIANTS_PER_SCHEMA: usize = 200;
/// A run longer than this is a hang (the tools take well under a second on
/// the golden files).
const TIME_LIMIT: Duration = Duration::from_secs(30);
/// Address-space limit of each run: a huge declared shape must be refused,
/// not attempted.
const MEMORY_LIMIT: u64 = 4 << 30;
const SEED: u64 = 0x5eed_f00d;

/// One tool invocation. `IN` is the corrupted file; other file names are
/// pristine golden files; `ref.h5` is the pristine copy of the input.
struct Case {
    tool: &'static str,
    args: &'static [&'static str],
    /// Files the run writes on success (besides sidecars `*.xmf`).
    outputs: &'static [&'static str],
}

const fn case(
    tool: &'static str,
    args: &'static [&'static str],
    outputs: &'static [&'static str],
) -> Case {
    Case {
        tool,
        args,
        outputs,
    }
}

struct Target {
    schema: &'static str,
    golden: &'static str,
    cases: &'static [Case],
}

const INFO: Case = case("vx-info", &["IN"], &[]);
const DIFF: Case = case("vx-diff", &["IN", "ref.h5"], &[]);

const MODAL: &[&str] = &[
    "--method",
    "modal",
    "--force",
    "0,0,10",
    "--duration",
    "0.004",
    "--dt",
    "1e-3",
    "-o",
    "out.h5",
];

static TARGETS: &[Target] = &[
    Target {
        schema: "voxsim/labels",
        golden: "labels.h5",
        cases: &[
            case(
                "vx-pyramid",
                &["IN", "-o", "out.h5", "--levels", "1,2", "--no-xdmf"],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/labels",
        golden: "chair_labels.h5",
        cases: &[
            case(
                "vx-pyramid",
                &[
                    "IN", "-o", "out.h5", "--levels", "1", "--fixed", "none", "--loaded", "none",
                ],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/hierarchy",
        golden: "hierarchy.h5",
        cases: &[
            case(
                "vx-assemble",
                &["IN", "--level", "4", "-o", "out.h5"],
                &["out.h5"],
            ),
            case(
                "vx-refine",
                &[
                    "direct.h5",
                    "--hierarchy",
                    "IN",
                    "--to",
                    "1",
                    "-o",
                    "out.h5",
                ],
                &["out.h5"],
            ),
            case(
                "vx-render",
                &["IN", "-o", "out.png", "--size", "48x48", "--level", "4"],
                &["out.png"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/hierarchy",
        golden: "chair_hierarchy.h5",
        cases: &[
            case(
                "vx-assemble",
                &["IN", "--level", "1", "--model", "springs", "-o", "out.h5"],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/system",
        golden: "system.h5",
        cases: &[
            case(
                "vx-modes",
                &["IN", "--modes", "2", "-o", "out.h5"],
                &["out.h5"],
            ),
            case(
                "vx-simulate",
                &[
                    "IN", "--method", "static", "--force", "0,0,10", "-o", "out.h5",
                ],
                &["out.h5"],
            ),
            case(
                "vx-simulate",
                &[
                    "IN",
                    "--method",
                    "direct",
                    "--force",
                    "0,0,10",
                    "--duration",
                    "0.003",
                    "--dt",
                    "1e-3",
                    "-o",
                    "out.h5",
                ],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/springs",
        golden: "chair_springs.h5",
        cases: &[
            case(
                "vx-simulate",
                &["IN", "--frames", "2", "-o", "out.h5"],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/modes",
        golden: "modes.h5",
        cases: &[
            case(
                "vx-simulate",
                &["system.h5", "--modes", "IN", "MODAL"],
                &["out.h5"],
            ),
            case(
                "vx-plot",
                &["-o", "out.png", "spectrum", "IN"],
                &["out.png"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/trajectory",
        golden: "direct.h5",
        cases: &[
            case(
                "vx-refine",
                &[
                    "IN",
                    "--hierarchy",
                    "hierarchy.h5",
                    "--to",
                    "1",
                    "-o",
                    "out.h5",
                ],
                &["out.h5"],
            ),
            case(
                "vx-render",
                &[
                    "hierarchy.h5",
                    "IN",
                    "-o",
                    "out.png",
                    "--size",
                    "48x48",
                    "--level",
                    "2",
                ],
                &["out.png"],
            ),
            case("vx-compare", &["ref.h5", "IN"], &[]),
            case(
                "vx-plot",
                &["-o", "out.png", "energies", "IN"],
                &["out.png"],
            ),
            case(
                "vx-plot",
                &["-o", "out.png", "displacement", "IN", "--nodes", "100,200"],
                &["out.png"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/trajectory",
        golden: "modal.h5",
        cases: &[
            case("vx-compare", &["direct.h5", "IN"], &[]),
            case(
                "vx-refine",
                &[
                    "IN",
                    "--hierarchy",
                    "hierarchy.h5",
                    "--to",
                    "1",
                    "-o",
                    "out.h5",
                ],
                &["out.h5"],
            ),
            INFO,
            DIFF,
        ],
    },
    Target {
        schema: "voxsim/trajectory",
        golden: "chair_trajectory.h5",
        cases: &[
            case(
                "vx-render",
                &[
                    "chair_hierarchy.h5",
                    "IN",
                    "-o",
                    "out.png",
                    "--size",
                    "48x48",
                ],
                &["out.png"],
            ),
            case(
                "vx-plot",
                &["-o", "out.png", "energies", "IN"],
                &["out.png"],
            ),
            INFO,
            DIFF,
        ],
    },
];

/// Every golden file a case may name besides its input.
const AUXILIARY: &[&str] = &[
    "direct.h5",
    "hierarchy.h5",
    "chair_hierarchy.h5",
    "system.h5",
    "modes.h5",
];

// ---------------------------------------------------------------------------
// Variants

struct Rng(u64);

impl Rng {
    fn next(&mut self) -> u64 {
        // splitmix64
        self.0 = self.0.wrapping_add(0x9e37_79b9_7f4a_7c15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xbf58_476d_1ce4_e5b9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94d0_49bb_1331_11eb);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

#[derive(Clone, Copy, Debug, PartialEq, Eq, PartialOrd, Ord)]
enum Kind {
    ByteFlip,
    ZeroRun,
    Truncate,
    BadUtf8,
    NonFinite,
    BadIndex,
    HugeShape,
}

const KINDS: [Kind; 7] = [
    Kind::ByteFlip,
    Kind::ZeroRun,
    Kind::Truncate,
    Kind::BadUtf8,
    Kind::NonFinite,
    Kind::BadIndex,
    Kind::HugeShape,
];

/// Datasets and numeric attributes of a file, by class.
struct Contents {
    floats: Vec<String>,
    ints: Vec<String>,
    all: Vec<String>,
    /// (object, attribute) of float attributes.
    float_attrs: Vec<(String, String)>,
}

fn contents(path: &Path) -> Contents {
    use hdf5::types::TypeDescriptor as T;
    let f = hdf5::File::open(path).unwrap();
    let mut c = Contents {
        floats: vec![],
        ints: vec![],
        all: vec![],
        float_attrs: vec![],
    };
    let mut stack = vec!["/".to_string()];
    let attrs_of = |loc: &hdf5::Location, obj: &str, out: &mut Vec<(String, String)>| {
        for a in loc.attr_names().unwrap_or_default() {
            if let Ok(at) = loc.attr(&a) {
                if let Ok(T::Float(_)) = at.dtype().and_then(|t| t.to_descriptor()) {
                    out.push((obj.to_string(), a));
                }
            }
        }
    };
    attrs_of(&f, "/", &mut c.float_attrs);
    while let Some(g) = stack.pop() {
        let group = f.group(&g).unwrap();
        for name in group.member_names().unwrap() {
            let p = if g == "/" {
                format!("/{name}")
            } else {
                format!("{g}/{name}")
            };
            if let Ok(ds) = f.dataset(&p) {
                attrs_of(&ds, &p, &mut c.float_attrs);
                match ds.dtype().and_then(|t| t.to_descriptor()) {
                    Ok(T::Float(_)) => c.floats.push(p.clone()),
                    Ok(T::Integer(_)) | Ok(T::Unsigned(_)) => c.ints.push(p.clone()),
                    _ => {}
                }
                c.all.push(p);
            } else if let Ok(sub) = f.group(&p) {
                attrs_of(&sub, &p, &mut c.float_attrs);
                stack.push(p);
            }
        }
    }
    c.floats.sort();
    c.ints.sort();
    c.all.sort();
    c.float_attrs.sort();
    c
}

/// Positions of the file's known strings (schema name, tool names, units).
fn string_sites(bytes: &[u8]) -> Vec<(usize, usize)> {
    let needles: &[&[u8]] = &[
        b"voxsim/", b"vx-", b"sha256:", b"Pa", b"kg", b"rad", b"m/s", b"J", b"Hz",
    ];
    let mut sites = vec![];
    for n in needles {
        let mut i = 0;
        while let Some(p) = bytes[i..].windows(n.len()).position(|w| w == *n) {
            sites.push((i + p, n.len()));
            i += p + 1;
            if sites.len() > 4000 {
                break;
            }
        }
    }
    sites
}

/// Write variant `index` of `golden` to `dest`; returns its description.
fn make_variant(golden: &Path, kind: Kind, rng: &mut Rng, dest: &Path) -> String {
    let bytes = std::fs::read(golden).unwrap();
    let len = bytes.len();
    let mut b = bytes.clone();
    let byte_level = |b: &[u8]| std::fs::write(dest, b).unwrap();
    match kind {
        Kind::ByteFlip => {
            let at = rng.below(len);
            b[at] ^= (1 + rng.below(255)) as u8;
            byte_level(&b);
            format!("byte {at} flipped")
        }
        Kind::ZeroRun => {
            // Half the runs start right after a string (the global heap
            // objects that hold attribute values).
            let sites = string_sites(&bytes);
            let at = if !sites.is_empty() && rng.below(2) == 0 {
                let (s, n) = sites[rng.below(sites.len())];
                s + n
            } else {
                rng.below(len)
            };
            let end = (at + 64).min(len);
            b[at..end].fill(0);
            byte_level(&b);
            format!("bytes {at}..{end} zeroed")
        }
        Kind::Truncate => {
            let at = rng.below(len);
            byte_level(&b[..at]);
            format!("truncated to {at} bytes")
        }
        Kind::BadUtf8 => {
            let sites = string_sites(&bytes);
            let (s, n) = sites[rng.below(sites.len())];
            let at = s + rng.below(n);
            b[at] = [0xff, 0xc3, 0x80, 0xed][rng.below(4)];
            byte_level(&b);
            format!("invalid UTF-8 at byte {at}")
        }
        Kind::NonFinite | Kind::BadIndex | Kind::HugeShape => {
            std::fs::copy(golden, dest).unwrap();
            structural_variant(dest, kind, rng)
        }
    }
}

fn structural_variant(path: &Path, kind: Kind, rng: &mut Rng) -> String {
    let c = contents(path);
    let f = hdf5::File::open_rw(path).unwrap();
    let conv = hdf5::Conversion::Hard;
    match kind {
        Kind::NonFinite => {
            let value = [f64::NAN, f64::INFINITY, f64::NEG_INFINITY][rng.below(3)];
            let n_sites = c.floats.len() + c.float_attrs.len();
            let pick = rng.below(n_sites);
            if pick < c.floats.len() {
                let name = &c.floats[pick];
                let ds = f.dataset(name).unwrap();
                let mut v: Vec<f64> = ds.as_reader().conversion(conv).read_raw().unwrap();
                if v.is_empty() {
                    return format!("{name} empty, unchanged");
                }
                let at = rng.below(v.len());
                v[at] = value;
                let a = ndarray::ArrayD::from_shape_vec(ds.shape(), v).unwrap();
                ds.as_writer().conversion(conv).write(&a).unwrap();
                format!("{name}[{at}] = {value}")
            } else {
                let (obj, name) = &c.float_attrs[pick - c.floats.len()];
                let loc: hdf5::Location = if obj == "/" {
                    (**f).clone()
                } else if let Ok(d) = f.dataset(obj) {
                    (**d).clone()
                } else {
                    (*f.group(obj).unwrap()).clone()
                };
                let a = loc.attr(name).unwrap();
                let mut v: Vec<f64> = a.as_reader().conversion(conv).read_raw().unwrap();
                if v.is_empty() {
                    return format!("attribute {name} of {obj} empty, unchanged");
                }
                let at = rng.below(v.len());
                v[at] = [value, -1.0, 0.0][rng.below(3)];
                let shape = a.shape();
                let arr = ndarray::ArrayD::from_shape_vec(shape, v.clone()).unwrap();
                a.as_writer().conversion(conv).write(&arr).unwrap();
                format!("attribute {name} of {obj} [{at}] = {}", v[at])
            }
        }
        Kind::BadIndex => {
            if c.ints.is_empty() {
                return "no integer dataset, unchanged".into();
            }
            let name = &c.ints[rng.below(c.ints.len())];
            let ds = f.dataset(name).unwrap();
            let mut v: Vec<i64> = ds.as_reader().conversion(conv).read_raw().unwrap();
            if v.is_empty() {
                return format!("{name} empty, unchanged");
            }
            let at = rng.below(v.len());
            let n = v.len() as i64;
            v[at] = [-1, n, 10 * n + 7, i32::MAX as i64, 255][rng.below(5)];
            let a = ndarray::ArrayD::from_shape_vec(ds.shape(), v.clone()).unwrap();
            ds.as_writer().conversion(conv).write(&a).unwrap();
            format!("{name}[{at}] = {}", v[at])
        }
        Kind::HugeShape => {
            let name = c.all[rng.below(c.all.len())].clone();
            let ds = f.dataset(&name).unwrap();
            let mut shape = ds.shape();
            let dtype = ds.dtype().unwrap();
            drop(ds);
            if shape.is_empty() {
                return format!("{name} scalar, unchanged");
            }
            // Either the leading axis alone or every axis declared huge
            // (about 1e12 elements either way).
            let all_axes = rng.below(2) == 0;
            let rest: usize = shape[1..].iter().product::<usize>().max(1);
            let rank = shape.len() as u32;
            for (i, s) in shape.iter_mut().enumerate() {
                if all_axes {
                    *s = 10usize.pow(12 / rank).max(2);
                } else if i == 0 {
                    *s = (1_000_000_000_000 / rest).max(2);
                }
            }
            f.unlink(&name).unwrap();
            let chunk: Vec<usize> = shape.iter().map(|&s| s.clamp(1, 16)).collect();
            hdf5::DatasetBuilder::new(&f.group("/").unwrap())
                .empty_as(&dtype)
                .shape(shape.clone())
                .chunk(chunk)
                .create(name.as_str())
                .unwrap();
            format!("{name} declared {shape:?}")
        }
        _ => unreachable!(),
    }
}

// ---------------------------------------------------------------------------
// Runs

#[derive(Default, Clone)]
struct Stats {
    cases: usize,
    succeeded: usize,
    clean_errors: usize,
    crashes: usize,
    hangs: usize,
    leftovers: usize,
    nan_outputs: usize,
    long_errors: usize,
    /// vx-diff called a file with a NaN or Inf equal to the pristine one.
    missed_differences: usize,
}

struct Outcome {
    crash: bool,
    hang: bool,
    leftover: bool,
    nan_output: bool,
    long_error: bool,
    code: Option<i32>,
    detail: String,
}

/// Run `tool` in `dir` with a time and an address-space limit; stdout and
/// stderr go to files outside `dir`.
fn limited_run(
    tool: &str,
    args: &[String],
    dir: &Path,
    logs: &Path,
) -> (Option<i32>, bool, String) {
    let out = std::fs::File::create(logs.join("stdout")).unwrap();
    let err = std::fs::File::create(logs.join("stderr")).unwrap();
    let mut c = crate::util::command(bin(tool));
    c.args(args)
        .current_dir(dir)
        .env("SOURCE_DATE_EPOCH", "1700000000")
        .env_remove("RUST_BACKTRACE")
        .stdin(Stdio::null())
        .stdout(out)
        .stderr(err);
    // (util::command already closes inherited descriptors.)
    // SAFETY: setrlimit is async-signal-safe.
    unsafe {
        use std::os::unix::process::CommandExt;
        c.pre_exec(|| {
            let lim = libc::rlimit {
                rlim_cur: MEMORY_LIMIT,
                rlim_max: MEMORY_LIMIT,
            };
            libc::setrlimit(libc::RLIMIT_AS, &lim);
            Ok(())
        });
    }
    let mut child = c.spawn().unwrap();
    let start = Instant::now();
    let status = loop {
        if let Some(s) = child.try_wait().unwrap() {
            break Some(s);
        }
        if start.elapsed() > TIME_LIMIT {
            let _ = child.kill();
            let _ = child.wait();
            break None;
        }
        std::thread::sleep(Duration::from_millis(2));
    };
    let stderr = std::fs::read_to_string(logs.join("stderr")).unwrap_or_default();
    match status {
        None => (None, true, stderr),
        Some(s) => {
            use std::os::unix::process::ExitStatusExt;
            let code = s.code().or_else(|| s.signal().map(|g| 128 + g));
            (code, false, stderr)
        }
    }
}

/// Every float dataset and float attribute of an HDF5 output is finite.
fn non_finite_in(path: &Path) -> Option<String> {
    let c = contents(path);
    let f = hdf5::File::open(path).ok()?;
    for name in &c.floats {
        let v: Vec<f64> = f
            .dataset(name)
            .ok()?
            .as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_raw()
            .ok()?;
        if let Some(i) = v.iter().position(|x| !x.is_finite()) {
            return Some(format!("{name}[{i}] = {}", v[i]));
        }
    }
    for (obj, name) in &c.float_attrs {
        let loc: hdf5::Location = if obj == "/" {
            (**f).clone()
        } else if let Ok(d) = f.dataset(obj) {
            (**d).clone()
        } else {
            (*f.group(obj).ok()?).clone()
        };
        let v: Vec<f64> = loc
            .attr(name)
            .ok()?
            .as_reader()
            .conversion(hdf5::Conversion::Hard)
            .read_raw()
            .ok()?;
        if v.iter().any(|x| !x.is_finite()) {
            return Some(format!("attribute {name} of {obj}"));
        }
    }
    None
}

fn run_case(case: &Case, variant: &Path, golden: &Path, dir: &Path, logs: &Path) -> Outcome {
    std::fs::create_dir_all(dir).unwrap();
    std::fs::create_dir_all(logs).unwrap();
    let link = |from: &Path, name: &str| std::os::unix::fs::symlink(from, dir.join(name)).unwrap();
    link(variant, "in.h5");
    link(golden, "ref.h5");
    let mut inputs = vec!["in.h5".to_string(), "ref.h5".to_string()];
    for a in AUXILIARY {
        if case.args.contains(a) {
            link(&golden_dir().join(a), a);
            inputs.push(a.to_string());
        }
    }
    let mut args: Vec<String> = vec![];
    for a in case.args {
        match *a {
            "IN" => args.push("in.h5".into()),
            "MODAL" => args.extend(MODAL.iter().map(|s| s.to_string())),
            other => args.push(other.to_string()),
        }
    }
    if case.tool != "vx-diff" {
        args.push("--threads=1".into());
    }
    let (code, hang, stderr) = limited_run(case.tool, &args, dir, logs);
    // vx-diff exits as diff(1) does: 0 equal, 1 different, 2 trouble.
    let error_code = if case.tool == "vx-diff" { 2 } else { 1 };
    let clean_exit = code == Some(0) || code == Some(1) || code == Some(error_code);
    let mut o = Outcome {
        crash: !hang && !clean_exit,
        hang,
        leftover: false,
        nan_output: false,
        long_error: stderr.lines().filter(|l| !l.trim().is_empty()).count() > 3,
        code,
        detail: String::new(),
    };
    let mut extra = vec![];
    for e in std::fs::read_dir(dir).unwrap().filter_map(|e| e.ok()) {
        let name = e.file_name().to_string_lossy().to_string();
        let declared =
            code == Some(0) && (case.outputs.contains(&name.as_str()) || name.ends_with(".xmf"));
        if !inputs.contains(&name) && !declared {
            extra.push(name);
        }
    }
    if !extra.is_empty() {
        o.leftover = true;
        o.detail = format!("left {extra:?}");
    }
    if code == Some(0) {
        for out in case.outputs.iter().filter(|n| n.ends_with(".h5")) {
            let p = dir.join(out);
            if !p.exists() {
                o.leftover = true;
                o.detail = format!("exit 0 without {out}");
            } else if let Some(bad) = non_finite_in(&p) {
                o.nan_output = true;
                o.detail = format!("wrote {bad}");
            }
        }
    }
    if o.detail.is_empty() {
        o.detail = stderr.lines().take(4).collect::<Vec<_>>().join(" | ");
    }
    o
}

fn golden_dir() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("fixtures/golden")
}

fn variants_per_schema() -> usize {
    std::env::var("VOXSIM_FUZZ_VARIANTS")
        .ok()
        .and_then(|s| s.parse().ok())
        .unwrap_or(VARIANTS_PER_SCHEMA)
}

#[test]
fn mutation_suite() {
    let d = TestDir::new("mutation");
    let per_schema = variants_per_schema();
    // Variants first (in this process), then the runs (two at a time).
    let mut jobs: Vec<(usize, usize, PathBuf, String, Kind)> = vec![];
    for (t, target) in TARGETS.iter().enumerate() {
        let sharing = TARGETS.iter().filter(|x| x.schema == target.schema).count();
        let n = per_schema.div_ceil(sharing);
        let golden = golden_dir().join(target.golden);
        for i in 0..n {
            let kind = KINDS[i % KINDS.len()];
            let mut rng = Rng(SEED ^ ((t as u64) << 32) ^ i as u64);
            let path = d.join(&format!("v-{t}-{i}.h5"));
            let what = make_variant(&golden, kind, &mut rng, &path);
            for c in 0..target.cases.len() {
                jobs.push((t, c, path.clone(), what.clone(), kind));
            }
        }
    }
    let next = AtomicUsize::new(0);
    let results: Mutex<Vec<(usize, usize, Kind, String, Outcome)>> = Mutex::new(vec![]);
    std::thread::scope(|s| {
        for _ in 0..2 {
            s.spawn(|| loop {
                let j = next.fetch_add(1, Ordering::Relaxed);
                let Some((t, c, variant, what, kind)) = jobs.get(j) else {
                    break;
                };
                let target = &TARGETS[*t];
                let dir = d.join(&format!("r-{j}"));
                let logs = d.join(&format!("log-{j}"));
                let o = run_case(
                    &target.cases[*c],
                    variant,
                    &golden_dir().join(target.golden),
                    &dir,
                    &logs,
                );
                let bad = o.crash || o.hang || o.leftover || o.nan_output || o.long_error;
                if !bad {
                    let _ = std::fs::remove_dir_all(&dir);
                    let _ = std::fs::remove_dir_all(&logs);
                }
                results
                    .lock()
                    .unwrap()
                    .push((*t, *c, *kind, what.clone(), o));
            });
        }
    });
    let mut results = results.into_inner().unwrap();
    results.sort_by_key(|r| (r.0, r.1));
    let mut table: BTreeMap<(String, String), Stats> = BTreeMap::new();
    let mut failures = vec![];
    for (t, c, kind, what, o) in &results {
        let target = &TARGETS[*t];
        let case = &target.cases[*c];
        let st = table
            .entry((case.tool.to_string(), target.schema.to_string()))
            .or_default();
        st.cases += 1;
        st.succeeded += usize::from(o.code == Some(0));
        let error_code = if case.tool == "vx-diff" { 2 } else { 1 };
        st.succeeded += usize::from(case.tool == "vx-diff" && o.code == Some(1));
        st.clean_errors += usize::from(o.code == Some(error_code) && !o.long_error);
        st.crashes += usize::from(o.crash);
        st.hangs += usize::from(o.hang);
        st.leftovers += usize::from(o.leftover);
        st.nan_outputs += usize::from(o.nan_output);
        st.long_errors += usize::from(o.long_error);
        let injected_non_finite = *kind == Kind::NonFinite
            && (what.ends_with("= NaN") || what.ends_with("= inf") || what.ends_with("= -inf"));
        let missed = case.tool == "vx-diff" && injected_non_finite && o.code == Some(0);
        st.missed_differences += usize::from(missed);
        if o.crash || o.hang || o.leftover || o.nan_output || o.long_error || missed {
            failures.push(format!(
                "{} {} on {} ({kind:?}: {what}): exit {:?}{}: {}",
                case.tool,
                case.args.join(" "),
                target.golden,
                o.code,
                if o.hang { " (time limit)" } else { "" },
                o.detail
            ));
        }
    }
    let report = report_table(&table, per_schema, results.len());
    if let Ok(p) = std::env::var("VOXSIM_FUZZ_REPORT") {
        write_report(Path::new(&p), &report);
    }
    eprintln!("{report}");
    assert!(
        failures.is_empty(),
        "{} of {} runs broke the rules:\n{}",
        failures.len(),
        results.len(),
        failures
            .iter()
            .take(40)
            .cloned()
            .collect::<Vec<_>>()
            .join("\n")
    );
}

fn report_table(
    table: &BTreeMap<(String, String), Stats>,
    per_schema: usize,
    runs: usize,
) -> String {
    let mut s = format!(
        "{runs} runs, {per_schema} variants a schema, seed {SEED:#x}, limits {} s and {} GiB.\n\n",
        TIME_LIMIT.as_secs(),
        MEMORY_LIMIT >> 30
    );
    s += "| tool | schema | cases | ran | clean errors | crashes | hangs | leftovers | NaN outputs | errors over 3 lines | diff missed |\n";
    s += "|---|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n";
    let mut total = Stats::default();
    for ((tool, schema), st) in table {
        s += &format!(
            "| {tool} | {schema} | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
            st.cases,
            st.succeeded,
            st.clean_errors,
            st.crashes,
            st.hangs,
            st.leftovers,
            st.nan_outputs,
            st.long_errors,
            st.missed_differences
        );
        total.cases += st.cases;
        total.succeeded += st.succeeded;
        total.clean_errors += st.clean_errors;
        total.crashes += st.crashes;
        total.hangs += st.hangs;
        total.leftovers += st.leftovers;
        total.nan_outputs += st.nan_outputs;
        total.long_errors += st.long_errors;
        total.missed_differences += st.missed_differences;
    }
    s += &format!(
        "| **all** | | {} | {} | {} | {} | {} | {} | {} | {} | {} |\n",
        total.cases,
        total.succeeded,
        total.clean_errors,
        total.crashes,
        total.hangs,
        total.leftovers,
        total.nan_outputs,
        total.long_errors,
        total.missed_differences
    );
    s
}

/// Replace the generated section of the reliability document (between its
/// markers), keeping the hand-written text around it.
fn write_report(path: &Path, table: &str) {
    const BEGIN: &str = "<!-- mutation table: generated by make fuzz -->";
    const END: &str = "<!-- end of mutation table -->";
    let old = std::fs::read_to_string(path).unwrap_or_default();
    let new_section = format!("{BEGIN}\n{table}{END}");
    let text = match (old.find(BEGIN), old.find(END)) {
        (Some(a), Some(b)) if a < b => {
            format!("{}{new_section}{}", &old[..a], &old[b + END.len()..])
        }
        _ => format!("{old}\n{new_section}\n"),
    };
    std::fs::write(path, text).unwrap();
}

// ---------------------------------------------------------------------------
// Signals

/// A chair run this long (8 s, 0.3 GiB of frames) is still writing when it
/// is interrupted, and passes vx-simulate's free-disk check on a small disk.
const LONG_RUN_FRAMES: &str = "100000";

/// Start `tool` in `dir`, wait until its temporary output appears, send
/// `signal`, and return its exit status and what it left in `dir`.
fn interrupt(tool: &str, args: &[&str], dir: &Path, signal: i32) -> (Option<i32>, Vec<String>) {
    let mut c = crate::util::command(bin(tool));
    c.args(args)
        .current_dir(dir)
        .stdout(Stdio::null())
        .stderr(Stdio::null());
    let mut child = c.spawn().unwrap();
    let start = Instant::now();
    while leftovers(dir).is_empty() {
        assert!(
            start.elapsed() < Duration::from_secs(60),
            "{tool} wrote no temporary output within 60 s"
        );
        if let Some(s) = child.try_wait().unwrap() {
            panic!("{tool} finished ({s}) before it could be interrupted");
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    // Let it write for a moment, then interrupt.
    std::thread::sleep(Duration::from_millis(50));
    // SAFETY: kill only sends a signal to our own child.
    unsafe {
        libc::kill(child.id() as i32, signal);
    }
    let status = child.wait().unwrap();
    (status.code(), leftovers(dir))
}

#[test]
fn signals_remove_temporary_outputs() {
    let d = TestDir::new("signals");
    for name in [
        "chair_springs.h5",
        "chair_hierarchy.h5",
        "chair_trajectory.h5",
    ] {
        std::fs::copy(golden_dir().join(name), d.join(name)).unwrap();
    }
    let simulate: &[&str] = &[
        "chair_springs.h5",
        "--frames",
        LONG_RUN_FRAMES,
        "-o",
        "drop.h5",
        "--threads=1",
    ];
    let render: &[&str] = &[
        "chair_hierarchy.h5",
        "chair_trajectory.h5",
        "--mode",
        "volume",
        "--size",
        "600x600",
        "-o",
        "frames",
        "--animation",
        "drop.gif",
        "--threads=1",
    ];
    for (tool, args) in [("vx-simulate", simulate), ("vx-render", render)] {
        for (signal, name) in [
            (libc::SIGINT, "SIGINT"),
            (libc::SIGTERM, "SIGTERM"),
            (libc::SIGHUP, "SIGHUP"),
        ] {
            let (code, left) = interrupt(tool, args, &d.path, signal);
            assert_eq!(code, Some(130), "{tool} on {name}: exit {code:?}");
            assert!(left.is_empty(), "{tool} on {name} left {left:?}");
            for out in ["drop.h5", "frames", "drop.gif"] {
                assert!(!d.join(out).exists(), "{tool} on {name} wrote {out}");
            }
        }
    }
}

#[test]
fn a_stale_temporary_of_a_killed_run_is_removed_by_the_next() {
    let d = TestDir::new("sigkill");
    std::fs::copy(
        golden_dir().join("chair_springs.h5"),
        d.join("chair_springs.h5"),
    )
    .unwrap();
    let (_, left) = interrupt(
        "vx-simulate",
        &[
            "chair_springs.h5",
            "--frames",
            LONG_RUN_FRAMES,
            "-o",
            "drop.h5",
            "--threads=1",
        ],
        &d.path,
        libc::SIGKILL,
    );
    assert_eq!(left.len(), 1, "a killed run cannot clean up: {left:?}");
    // A live process's temporary is never touched: plant one of this test
    // process next to the killed run's.
    let alive = format!(".drop.h5.tmp-{}", std::process::id());
    std::fs::write(d.join(&alive), b"in use").unwrap();
    run_in(
        "vx-simulate",
        &[
            "chair_springs.h5",
            "--frames",
            "3",
            "-o",
            "drop.h5",
            "--threads=1",
        ],
        Some(&d.path),
    )
    .ok();
    assert_eq!(leftovers(&d.path), vec![alive], "the stale temporary stays");
    assert!(d.join("drop.h5").is_file());
}

#[test]
fn malformed_option_values_are_usage_errors_in_every_tool() {
    let d = TestDir::new("usage");
    for name in [
        "system.h5",
        "hierarchy.h5",
        "labels.h5",
        "chair_springs.h5",
        "direct.h5",
        "modes.h5",
    ] {
        std::fs::copy(golden_dir().join(name), d.join(name)).unwrap();
    }
    let cases: &[(&str, &[&str])] = &[
        (
            "vx-simulate",
            &["system.h5", "--method", "direct", "--dt=nan", "-o", "o.h5"],
        ),
        (
            "vx-simulate",
            &[
                "system.h5",
                "--method",
                "direct",
                "--dt",
                "-1",
                "-o",
                "o.h5",
            ],
        ),
        (
            "vx-simulate",
            &["system.h5", "--force", "nan", "-o", "o.h5"],
        ),
        (
            "vx-simulate",
            &["system.h5", "--method", "bogus", "-o", "o.h5"],
        ),
        ("vx-simulate", &["system.h5", "--alpha=-2", "-o", "o.h5"]),
        (
            "vx-simulate",
            &["chair_springs.h5", "--frames", "1", "-o", "o.h5"],
        ),
        (
            "vx-simulate",
            &["chair_springs.h5", "--restitution", "1.5", "-o", "o.h5"],
        ),
        ("vx-render", &["hierarchy.h5", "--mode", "bogus", "-o", "o"]),
        ("vx-render", &["hierarchy.h5", "--opacity=inf", "-o", "o"]),
        ("vx-render", &["hierarchy.h5", "--size", "64", "-o", "o"]),
        (
            "vx-pyramid",
            &["labels.h5", "--levels", "1,1", "-o", "o.h5"],
        ),
        ("vx-pyramid", &["labels.h5", "--fill", "2", "-o", "o.h5"]),
        (
            "vx-pyramid",
            &["labels.h5", "--fixed", "sideways", "-o", "o.h5"],
        ),
        (
            "vx-assemble",
            &[
                "hierarchy.h5",
                "--level",
                "4",
                "--youngs",
                "-1e6",
                "-o",
                "o.h5",
            ],
        ),
        (
            "vx-assemble",
            &[
                "hierarchy.h5",
                "--level",
                "4",
                "--poisson",
                "nan",
                "-o",
                "o.h5",
            ],
        ),
        ("vx-modes", &["system.h5", "--modes", "0", "-o", "o.h5"]),
        ("vx-modes", &["system.h5", "--sigma=inf", "-o", "o.h5"]),
        (
            "vx-refine",
            &[
                "direct.h5",
                "--hierarchy",
                "hierarchy.h5",
                "--to",
                "x",
                "-o",
                "o.h5",
            ],
        ),
        (
            "vx-segment",
            &["labels.h5", "--spatial", "1000000", "-o", "o.h5"],
        ),
        ("vx-phantom", &["muscle", "--scale", "-2", "-o", "o"]),
        (
            "vx-plot",
            &[
                "-o",
                "o.png",
                "displacement",
                "direct.h5",
                "--component",
                "w",
            ],
        ),
        ("vx-info", &["labels.h5", "--threads", "0"]),
        ("vx-diff", &["labels.h5", "labels.h5", "--rel", "nan"]),
    ];
    for (tool, args) in cases {
        let r = run_in(tool, args, Some(&d.path));
        assert_eq!(
            r.code(),
            2,
            "{tool} {}: expected a usage error (exit 2)\n{}",
            args.join(" "),
            r.stderr()
        );
        assert!(!r.stderr().contains("panicked"), "{}", r.stderr());
        assert!(leftovers(&d.path).is_empty());
    }
}

// ---------------------------------------------------------------------------
// The reported cases, one each

/// A copy of a golden file with `edit` applied to its bytes.
fn edited(d: &TestDir, golden: &str, name: &str, edit: impl FnOnce(&mut Vec<u8>)) -> String {
    let mut b = std::fs::read(golden_dir().join(golden)).unwrap();
    edit(&mut b);
    std::fs::write(d.join(name), b).unwrap();
    name.to_string()
}

fn schema_at(b: &[u8], schema: &[u8]) -> usize {
    b.windows(schema.len()).position(|w| w == schema).unwrap()
}

/// Run in `d` under the suite's limits; returns (exit code, stderr).
fn limited(d: &TestDir, tool: &str, args: &[&str]) -> (Option<i32>, String) {
    let logs = d.join(&format!("logs-{tool}-{}", args.len()));
    std::fs::create_dir_all(&logs).unwrap();
    let args: Vec<String> = args.iter().map(|s| s.to_string()).collect();
    let (code, hang, err) = limited_run(tool, &args, &d.path, &logs);
    assert!(!hang, "{tool} {args:?} hit the time limit");
    (code, err)
}

#[test]
fn reported_corruptions_give_one_line_errors() {
    let d = TestDir::new("reported");
    for name in ["modes.h5", "system.h5", "labels.h5"] {
        std::fs::copy(golden_dir().join(name), d.join(name)).unwrap();
    }
    let bad_utf8 = edited(&d, "modes.h5", "utf8.h5", |b| {
        let at = schema_at(b, b"voxsim/modes");
        b[at + 11] = 0xff;
    });
    let zeroed = edited(&d, "modes.h5", "zeroed.h5", |b| {
        let at = schema_at(b, b"voxsim/modes") + 12;
        b[at..at + 64].fill(0);
    });
    for (file, needle) in [(&bad_utf8, "UTF-8"), (&zeroed, "global heap")] {
        let runs: [(&str, Vec<&str>, i32); 4] = [
            ("vx-info", vec![file], 1),
            ("vx-diff", vec![file, "modes.h5"], 2),
            ("vx-plot", vec!["-o", "s.png", "spectrum", file], 1),
            (
                "vx-simulate",
                vec![
                    "system.h5",
                    "--method",
                    "modal",
                    "--modes",
                    file,
                    "--force",
                    "0,0,1",
                    "-o",
                    "o.h5",
                ],
                1,
            ),
        ];
        for (tool, args, code) in runs {
            let (c, err) = limited(&d, tool, &args);
            assert_eq!(c, Some(code), "{tool} {args:?}: {err}");
            assert_eq!(err.lines().count(), 1, "{tool} {args:?}: {err}");
            assert!(err.contains(needle) && err.contains(file.as_str()), "{err}");
        }
    }
    // A volume declared 10000^3 and never written.
    let huge = "huge.h5";
    std::fs::copy(golden_dir().join("labels.h5"), d.join(huge)).unwrap();
    {
        let f = hdf5::File::open_rw(d.join(huge)).unwrap();
        for name in ["mask", "labels", "intensity"] {
            f.unlink(name).unwrap();
            f.new_dataset::<u8>()
                .shape([10_000, 10_000, 10_000])
                .chunk([16, 16, 16])
                .create(name)
                .unwrap();
        }
    };
    for (tool, args) in [
        ("vx-pyramid", vec![huge, "-o", "h.h5", "--levels", "1"]),
        ("vx-info", vec![huge]),
    ] {
        let (c, err) = limited(&d, tool, &args);
        assert_eq!(c, Some(1), "{tool}: {err}");
        assert!(
            err.contains("[10000, 10000, 10000]") && err.contains("memory"),
            "{err}"
        );
    }
    assert!(leftovers(&d.path).is_empty());
}

#[test]
fn diff_finds_nan_and_inf_in_either_file() {
    let d = TestDir::new("diff-nan");
    std::fs::copy(golden_dir().join("modes.h5"), d.join("a.h5")).unwrap();
    for (name, value) in [("nan.h5", f64::NAN), ("inf.h5", f64::INFINITY)] {
        std::fs::copy(golden_dir().join("modes.h5"), d.join(name)).unwrap();
        {
            let f = hdf5::File::open_rw(d.join(name)).unwrap();
            let ds = f.dataset("eigenvalues").unwrap();
            let v = vec![value; ds.size()];
            ds.write(&v).unwrap();
        };
        for (x, y) in [("a.h5", name), (name, "a.h5")] {
            let r = run_in("vx-diff", &[x, y, "--rel", "0.01"], Some(&d.path));
            assert_eq!(r.code(), 1, "{x} vs {y}: {}", r.stdout());
            assert!(r.stdout().contains("/eigenvalues"), "{}", r.stdout());
        }
    }
    // NaN against NaN: different unless asked otherwise; Inf equals Inf.
    std::fs::copy(d.join("nan.h5"), d.join("nan2.h5")).unwrap();
    assert_eq!(
        run_in("vx-diff", &["nan.h5", "nan2.h5"], Some(&d.path)).code(),
        1
    );
    run_in(
        "vx-diff",
        &["nan.h5", "nan2.h5", "--nan-equal"],
        Some(&d.path),
    )
    .ok();
    run_in("vx-diff", &["inf.h5", "inf.h5"], Some(&d.path)).ok();
}

#[test]
fn free_body_rigid_modes_have_small_residuals() {
    let d = TestDir::new("free-body");
    std::fs::copy(golden_dir().join("labels.h5"), d.join("labels.h5")).unwrap();
    let go = |tool: &str, args: &[&str]| run_in(tool, args, Some(&d.path)).ok();
    go(
        "vx-pyramid",
        &[
            "labels.h5",
            "-o",
            "h.h5",
            "--levels",
            "4",
            "--fixed",
            "none",
            "--no-xdmf",
        ],
    );
    go("vx-assemble", &["h.h5", "--level", "4", "-o", "s.h5"]);
    let r = go("vx-modes", &["s.h5", "--modes", "8", "-o", "m.h5"]);
    assert!(!r.stderr().contains("residual"), "{}", r.stderr());
    let (values, residuals) = {
        let f = hdf5::File::open(d.join("m.h5")).unwrap();
        let v: Vec<f64> = f.dataset("eigenvalues").unwrap().read_raw().unwrap();
        let r: Vec<f64> = f.dataset("residuals").unwrap().read_raw().unwrap();
        (v, r)
    };
    // Six rigid-body modes (|lambda| at round-off against the first
    // deformation mode), then deformation modes; all converged.
    assert!(
        values[..6].iter().all(|v| v.abs() < 1e-6 * values[6]),
        "{values:?}"
    );
    assert!(residuals.iter().all(|&r| r < 1e-8), "{residuals:?}");
}

#[test]
fn no_xdmf_removes_the_sidecar_of_an_earlier_run() {
    let d = TestDir::new("no-xdmf");
    std::fs::copy(golden_dir().join("labels.h5"), d.join("labels.h5")).unwrap();
    let pyramid = |extra: &[&str]| {
        let mut args = vec!["labels.h5", "-o", "h.h5", "--levels", "4", "-q"];
        args.extend(extra);
        run_in("vx-pyramid", &args, Some(&d.path)).ok();
    };
    pyramid(&[]);
    assert!(d.join("h.xmf").is_file());
    pyramid(&["--no-xdmf"]);
    assert!(d.join("h.h5").is_file() && !d.join("h.xmf").exists());
}

#[test]
fn a_closed_stdout_ends_a_tool_quietly() {
    let mut fds = [0i32; 2];
    // SAFETY: pipe fills the two descriptors it is given.
    assert_eq!(unsafe { libc::pipe(fds.as_mut_ptr()) }, 0);
    // SAFETY: both descriptors are ours; the read end is closed before the
    // tool starts, so its first write to stdout meets a broken pipe.
    let write_end = unsafe {
        libc::close(fds[0]);
        <std::fs::File as std::os::fd::FromRawFd>::from_raw_fd(fds[1])
    };
    let out = crate::util::command(bin("vx-info"))
        .arg(golden_dir().join("modes.h5"))
        .stdout(Stdio::from(write_end))
        .stderr(Stdio::piped())
        .output()
        .unwrap();
    use std::os::unix::process::ExitStatusExt;
    let err = String::from_utf8_lossy(&out.stderr);
    assert!(err.is_empty(), "vx-info printed on a broken pipe: {err}");
    assert_eq!(out.status.signal(), Some(libc::SIGPIPE), "{:?}", out.status);
}
