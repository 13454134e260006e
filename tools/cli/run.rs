//! The `main` -> `try_main` wrapper: argument parsing, logging, the thread
//! pool, and errors mapped to one line and an exit code.

use clap::Parser;

use super::flags::with_flags;
use super::{usage, CommonArgs, Context, HasCommon, UsageError};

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
