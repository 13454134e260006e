//! Test helpers: each test gets its own temp dir; every command's stdout and
//! stderr are printed when an assertion fails (cargo shows them on failure).

use std::path::{Path, PathBuf};
use std::process::{Command, Output};

/// A per-test temporary directory (removed on success, kept on panic so the
/// files can be inspected).
pub struct TestDir {
    dir: Option<tempfile::TempDir>,
    pub path: PathBuf,
}

impl TestDir {
    pub fn new(name: &str) -> Self {
        let dir = tempfile::Builder::new()
            .prefix(&format!("voxsim-{name}-"))
            .tempdir()
            .unwrap();
        let path = dir.path().to_path_buf();
        TestDir {
            dir: Some(dir),
            path,
        }
    }

    pub fn join(&self, p: &str) -> PathBuf {
        self.path.join(p)
    }

    /// Path as a string for command arguments.
    pub fn arg(&self, p: &str) -> String {
        self.join(p).display().to_string()
    }
}

impl Drop for TestDir {
    fn drop(&mut self) {
        if std::thread::panicking() {
            if let Some(d) = self.dir.take() {
                eprintln!("test files kept in {}", d.keep().display());
            }
        }
    }
}

/// Path of one of this package's binaries.
pub fn bin(name: &str) -> PathBuf {
    let var = format!("CARGO_BIN_EXE_{name}");
    match std::env::var_os(&var) {
        Some(p) => PathBuf::from(p),
        None => {
            // Fallback for binaries not known at compile time of the test.
            let mut p = std::env::current_exe().unwrap();
            p.pop();
            if p.ends_with("deps") {
                p.pop();
            }
            p.join(name)
        }
    }
}

/// The result of running a tool, with everything needed to explain a failure.
pub struct Run {
    pub cmd: String,
    pub out: Output,
}

impl Run {
    pub fn stdout(&self) -> String {
        String::from_utf8_lossy(&self.out.stdout).to_string()
    }
    pub fn stderr(&self) -> String {
        String::from_utf8_lossy(&self.out.stderr).to_string()
    }
    pub fn code(&self) -> i32 {
        self.out.status.code().unwrap_or(-1)
    }
    fn explain(&self) -> String {
        format!(
            "command: {}\nexit: {}\n--- stdout ---\n{}\n--- stderr ---\n{}",
            self.cmd,
            self.code(),
            self.stdout(),
            self.stderr()
        )
    }
    /// Assert exit status 0.
    pub fn ok(self) -> Self {
        assert_eq!(self.code(), 0, "expected success\n{}", self.explain());
        self
    }
    /// Assert exit status `code`.
    pub fn fails_with(self, code: i32) -> Self {
        assert_eq!(
            self.code(),
            code,
            "expected exit {code}\n{}",
            self.explain()
        );
        self
    }
    /// Assert a failure whose stderr is one line containing every needle.
    pub fn one_line_error(self, needles: &[&str]) -> Self {
        self.short_error(1, 1, needles)
    }

    /// Assert a usage error (exit 2): a malformed command line. The message
    /// is one line (clap adds a second pointing to --help) with every needle.
    pub fn usage_error(self, needles: &[&str]) -> Self {
        self.short_error(2, 2, needles)
    }

    fn short_error(self, code: i32, max_lines: usize, needles: &[&str]) -> Self {
        let self_ = self.fails_with(code);
        let err = self_.stderr();
        let lines = err.lines().filter(|l| !l.trim().is_empty()).count();
        assert!(
            (1..=max_lines).contains(&lines),
            "expected an error of at most {max_lines} line(s)\n{}",
            self_.explain()
        );
        for n in needles {
            assert!(
                err.contains(n),
                "error should mention {n:?}\n{}",
                self_.explain()
            );
        }
        assert!(
            !err.contains("panicked"),
            "tool panicked\n{}",
            self_.explain()
        );
        self_
    }
}

/// Run a tool with arguments (with a fixed SOURCE_DATE_EPOCH so outputs are
/// byte-reproducible).
pub fn run(tool: &str, args: &[&str]) -> Run {
    run_in(tool, args, None)
}

/// A command that inherits no descriptor but stdio: other test threads
/// open HDF5 files in this process, and HDF5 opens them without
/// O_CLOEXEC, so a child would inherit a descriptor and its file lock, and
/// the file could not be opened again while the child runs. Every test
/// spawns through here (the tools themselves spawn nothing).
pub fn command(program: impl AsRef<std::ffi::OsStr>) -> Command {
    let mut c = Command::new(program);
    // SAFETY: close_range and close are async-signal-safe.
    unsafe {
        use std::os::unix::process::CommandExt;
        c.pre_exec(|| {
            if libc::syscall(libc::SYS_close_range, 3u32, u32::MAX, 0u32) != 0 {
                for fd in 3..1024 {
                    libc::close(fd);
                }
            }
            Ok(())
        });
    }
    c
}

pub fn run_in(tool: &str, args: &[&str], cwd: Option<&Path>) -> Run {
    let mut c = command(bin(tool));
    c.args(args)
        .env("SOURCE_DATE_EPOCH", "1700000000")
        .env_remove("RUST_BACKTRACE");
    if let Some(d) = cwd {
        c.current_dir(d);
    }
    let out = c
        .output()
        .unwrap_or_else(|e| panic!("cannot run {tool}: {e}"));
    Run {
        cmd: format!("{tool} {}", args.join(" ")),
        out,
    }
}

/// Files in a directory whose name contains ".tmp" (leftover partial outputs).
pub fn leftovers(dir: &Path) -> Vec<String> {
    std::fs::read_dir(dir)
        .unwrap()
        .filter_map(|e| e.ok())
        .map(|e| e.file_name().to_string_lossy().to_string())
        .filter(|n| n.contains(".tmp"))
        .collect()
}

/// The value after `key ` on its line of a tool's output (vx-phantom's
/// `spacing` and `seed`).
pub fn stdout_value(out: &str, key: &str) -> String {
    out.lines()
        .find_map(|l| l.strip_prefix(&format!("{key} ")))
        .unwrap_or_else(|| panic!("no {key} in {out}"))
        .trim()
        .to_string()
}
