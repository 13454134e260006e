//! What every tool shares (the `voxsim_cli` library of the tools package;
//! the `voxsim` library has no command-line code): common options, the `main` -> `try_main` wrapper
//! with exit codes, logging, the thread pool and progress bars.
//!
//! Exit codes: 0 success, 1 failure (bad input, numerical failure, I/O),
//! 2 usage error (clap's own exit code for bad arguments).

use std::io::IsTerminal;
use std::path::Path;
use std::time::Duration;

use indicatif::{ProgressBar, ProgressDrawTarget, ProgressStyle};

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

#[path = "cli/options.rs"]
mod options;
pub use options::*;

#[path = "cli/run.rs"]
mod run;
pub use run::{command_line, run};

#[path = "cli/flags.rs"]
mod flags;
pub use flags::{flag_of, with_flags};

#[path = "cli/input.rs"]
pub mod input;
