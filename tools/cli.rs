//! What every tool shares (the `voxsim_cli` library of the tools package;
//! the `voxsim` library has no command-line code): common options, the `main` -> `try_main` wrapper
//! with exit codes, logging, the thread pool and progress bars.
//!
//! Exit codes: 0 success, 1 failure (bad input, numerical failure, I/O),
//! 2 usage error (clap's own exit code for bad arguments).

use std::io::IsTerminal;
use std::path::Path;
use std::time::Duration;

use clap::Parser;
use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

use voxsim::advice::{Failure, Setting};
use voxsim::io::Provenance;

/// A bad option value found after clap parsed the arguments (a NaN time
/// step, a negative size, two options that exclude each other). It exits
/// with status 2, as clap's own argument errors do, so every malformed value
/// is a usage error whichever way it was written.
#[derive(Debug)]
pub struct UsageError(pub String);

impl std::fmt::Display for UsageError {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for UsageError {}

/// A [`UsageError`] as an `anyhow::Error`.
pub fn usage(message: impl std::fmt::Display) -> anyhow::Error {
    anyhow::Error::new(UsageError(message.to_string()))
}

/// `anyhow!` for a usage error (exit status 2).
#[macro_export]
macro_rules! usage_err {
    ($($t:tt)*) => { $crate::usage(format!($($t)*)) };
}

/// `bail!` with a usage error (exit status 2).
#[macro_export]
macro_rules! usage_bail {
    ($($t:tt)*) => { return Err($crate::usage(format!($($t)*))) };
}

/// Options every tool takes (flattened into each tool's arguments).
#[derive(clap::Args, Debug, Clone, Default)]
pub struct CommonArgs {
    /// Print nothing but errors; no progress bars.
    #[arg(short, long, global = true)]
    pub quiet: bool,
    /// More log output (-v info, -vv debug, -vvv trace).
    #[arg(short, long, action = clap::ArgAction::Count, global = true)]
    pub verbose: u8,
    /// Worker threads (default: all cores). Results are bit-for-bit
    /// reproducible for a fixed thread count.
    #[arg(long, global = true, value_name = "N")]
    pub threads: Option<usize>,
}

/// Per-run context handed to a tool's `try_main`.
#[derive(Debug, Clone)]
pub struct Context {
    pub tool: &'static str,
    pub common: CommonArgs,
    pub command_line: String,
}

impl Context {
    /// Provenance for an output made from `inputs` (hashes them and collects
    /// their histories).
    pub fn provenance(&self, inputs: &[&Path]) -> anyhow::Result<Provenance> {
        Provenance::for_tool(self.tool, &self.command_line, inputs)
    }

    /// A progress bar over `len` steps on stderr; hidden when stderr is not a
    /// terminal or with `--quiet`.
    pub fn progress(&self, len: u64, message: &str) -> ProgressBar {
        let bar = ProgressBar::with_draw_target(Some(len), self.draw_target());
        bar.set_style(
            ProgressStyle::with_template("{msg:>12} [{bar:40}] {pos}/{len} ({eta})")
                .expect("static template")
                .progress_chars("=> "),
        );
        bar.set_message(message.to_string());
        bar
    }

    /// A spinner for a step of unknown length.
    pub fn spinner(&self, message: &str) -> ProgressBar {
        let bar = ProgressBar::with_draw_target(None, self.draw_target());
        bar.set_message(message.to_string());
        bar.enable_steady_tick(Duration::from_millis(120));
        bar
    }

    fn draw_target(&self) -> ProgressDrawTarget {
        if self.common.quiet || !std::io::stderr().is_terminal() {
            ProgressDrawTarget::hidden()
        } else {
            ProgressDrawTarget::stderr()
        }
    }
}

/// Tools whose arguments embed the common options.
pub trait HasCommon {
    fn common(&self) -> &CommonArgs;
}

/// Help and version as clap prints them; any other argument error as one
/// line (clap's message with its hints joined, without the usage block),
/// exit status 2.
fn exit_on_clap_error(tool: &str, e: clap::Error) -> ! {
    use clap::error::ErrorKind;
    if matches!(
        e.kind(),
        ErrorKind::DisplayHelp
            | ErrorKind::DisplayVersion
            | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
    ) {
        e.exit();
    }
    let text = e.render().to_string();
    let mut parts: Vec<&str> = Vec::new();
    let mut in_usage = false;
    for line in text.lines().map(str::trim) {
        if line.starts_with("Usage:") {
            in_usage = true;
        } else if line.is_empty() {
            in_usage = false;
        } else if !in_usage && !line.starts_with("For more information") {
            parts.push(line.strip_prefix("error: ").unwrap_or(line));
        }
    }
    eprintln!("{tool}: error: {} (see --help)", parts.join(" "));
    std::process::exit(2);
}

/// Run a tool: parse arguments (clap exits 2 on usage errors), set up logging
/// and threads, call `try_main`, and map an error to one line on stderr and
/// exit status 1.
pub fn run<A, F>(tool: &'static str, try_main: F) -> !
where
    A: Parser + HasCommon,
    F: FnOnce(A, &Context) -> anyhow::Result<()>,
{
    // A closed stdout (`vx-info f.h5 | head -1`) ends the tool quietly, as
    // it does any Unix filter, instead of a panic in println!.
    // SAFETY: restoring the default action of SIGPIPE has no preconditions.
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    // Ctrl-C, SIGTERM and SIGHUP remove the temporary outputs of the run;
    // 130 is the shell's status for a run ended by SIGINT.
    let _ = ctrlc::set_handler(|| voxsim::io::remove_pending_outputs_and_exit(130));
    // Negative numbers are values, not options: `--dt -1` must reach the
    // value check (and fail there as a usage error), not read as `-1`.
    let command = A::command()
        .allow_negative_numbers(true)
        .mut_subcommands(|c| c.allow_negative_numbers(true));
    let args = command
        .try_get_matches()
        .and_then(|m| A::from_arg_matches(&m))
        .unwrap_or_else(|e| exit_on_clap_error(tool, e));
    let common = args.common().clone();
    init_logging(tool, &common);
    if let Err(e) = init_threads(common.threads) {
        fail(tool, &e);
    }
    let ctx = Context {
        tool,
        common,
        command_line: command_line(),
    };
    match try_main(args, &ctx) {
        Ok(()) => std::process::exit(0),
        Err(e) => fail(tool, &e),
    }
}

/// The flag that sets a library setting a failure names.
pub fn flag_of(s: Setting) -> String {
    match s {
        Setting::MaxIter => "--max-iter",
        Setting::Tol => "--tol",
        Setting::Ncv => "--ncv",
        Setting::Sigma => "--sigma",
        Setting::DirectSolver => "--solver direct",
    }
    .to_string()
}

/// `{e:#}` with every library [`Failure`] in the chain naming its settings
/// by the tools' flags.
pub fn with_flags(e: &anyhow::Error) -> String {
    if !e.chain().any(|c| c.downcast_ref::<Failure>().is_some()) {
        return format!("{e:#}");
    }
    e.chain()
        .map(|c| match c.downcast_ref::<Failure>() {
            Some(f) => f.render(flag_of),
            None => c.to_string(),
        })
        .collect::<Vec<_>>()
        .join(": ")
}

/// One line on stderr; exit 2 for a usage error, 1 for any other.
fn fail(tool: &str, e: &anyhow::Error) -> ! {
    eprintln!("{tool}: error: {}", one_line(&with_flags(e)));
    let code = if e.downcast_ref::<UsageError>().is_some() {
        2
    } else {
        1
    };
    std::process::exit(code)
}

fn one_line(s: &str) -> String {
    s.split_whitespace().collect::<Vec<_>>().join(" ")
}

fn init_logging(tool: &str, common: &CommonArgs) {
    let level = if common.quiet {
        log::LevelFilter::Error
    } else {
        match common.verbose {
            0 => log::LevelFilter::Warn,
            1 => log::LevelFilter::Info,
            2 => log::LevelFilter::Debug,
            _ => log::LevelFilter::Trace,
        }
    };
    let tool = tool.to_string();
    // Only voxsim's own messages: a dependency's log lines (a codec's
    // "Invalid marker size") would turn one-line errors into several;
    // -vvv shows everything.
    let mut builder = env_logger::Builder::new();
    if level == log::LevelFilter::Trace {
        builder.filter_level(level);
    } else {
        builder
            .filter_level(log::LevelFilter::Off)
            .filter_module("voxsim", level)
            .filter_module("voxsim_cli", level)
            .filter_module(&tool.replace('-', "_"), level);
    }
    let _ = builder
        .format(move |buf, record| {
            use std::io::Write;
            writeln!(
                buf,
                "{tool}: {}: {}",
                record.level().as_str().to_lowercase(),
                record.args()
            )
        })
        .try_init();
}

fn init_threads(threads: Option<usize>) -> anyhow::Result<()> {
    let n = match threads {
        Some(0) => return Err(usage("--threads 0: expected at least 1 worker thread")),
        Some(n) => n,
        None => std::thread::available_parallelism()
            .map(|n| n.get())
            .unwrap_or(1),
    };
    rayon::ThreadPoolBuilder::new()
        .num_threads(n)
        .build_global()
        .map_err(|e| anyhow::anyhow!("cannot start {n} worker threads: {e}"))
}

/// The command line as typed, shell-quoted where needed.
pub fn command_line() -> String {
    // The program by its name, not where it happens to be installed: the
    // history should read the same on every machine.
    let mut args: Vec<String> = std::env::args().collect();
    if let Some(first) = args.first_mut() {
        if let Some(name) = std::path::Path::new(first.as_str()).file_name() {
            *first = name.to_string_lossy().to_string();
        }
    }
    args.into_iter()
        .map(|a| shell_quote(&a))
        .collect::<Vec<_>>()
        .join(" ")
}

fn shell_quote(arg: &str) -> String {
    let plain = !arg.is_empty()
        && arg
            .chars()
            .all(|c| c.is_ascii_alphanumeric() || "-_./=:,+@%".contains(c));
    if plain {
        arg.to_string()
    } else {
        format!("'{}'", arg.replace('\'', r"'\''"))
    }
}

/// Implement [`HasCommon`] for a tool's argument struct with a `common` field.
#[macro_export]
macro_rules! impl_has_common {
    ($t:ty) => {
        impl $crate::HasCommon for $t {
            fn common(&self) -> &$crate::CommonArgs {
                &self.common
            }
        }
    };
}

#[path = "cli/values.rs"]
mod values;
pub use values::*;

#[path = "cli/input.rs"]
pub mod input;

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn library_failures_name_the_tools_flags_inside_their_context() {
        use anyhow::Context as _;
        let failure = Failure::new("did not converge: raise ")
            .setting(Setting::MaxIter)
            .text(" or use ")
            .setting(Setting::DirectSolver);
        let e = Err::<(), _>(anyhow::Error::from(failure))
            .context("system.h5")
            .unwrap_err();
        assert_eq!(
            with_flags(&e),
            "system.h5: did not converge: raise --max-iter or use --solver direct"
        );
        // Other errors print as before.
        let plain = anyhow::anyhow!("bad").context("f.h5");
        assert_eq!(with_flags(&plain), "f.h5: bad");
    }
}
