//! Options of vx-simulate shared by the FEM methods and the mass-spring
//! lattice. Model-specific options live in their own modules.

use std::path::PathBuf;

use voxsim::dynamics::scenario::StepSpec;

/// `--dt`: seconds or `accuracy`.
fn step_spec(s: &str) -> Result<StepSpec, String> {
    if s == "accuracy" {
        return Ok(StepSpec::Accuracy);
    }
    voxsim_cli::positive(s)
        .map(StepSpec::Seconds)
        .map_err(|e| format!("{e} (seconds) or accuracy"))
}

/// Run options common to every model (flags override scenario values).
#[derive(clap::Args, Debug, Clone)]
pub struct SimShared {
    /// Input system: a voxsim/system (FEM) or voxsim/springs (mass-spring) file.
    pub input: PathBuf,
    /// Output voxsim/trajectory file.
    #[arg(short, long)]
    pub output: PathBuf,
    /// TOML scenario file (see docs/formats.md); flags override its values.
    #[arg(long, value_name = "TOML")]
    pub scenario: Option<PathBuf>,
    /// Time-integration scheme (FEM: newmark, seed, central; springs: euler,
    /// midpoint, implicit).
    #[arg(long)]
    pub scheme: Option<String>,
    /// Time step, s, or `accuracy` (FEM with --modes: resolve the modes
    /// that carry 90 % of the loads' static displacement with omega dt <=
    /// 0.2, fitted to the frame interval; docs/dynamics.md) [default: FEM
    /// 1e-3 (or the scenario's); springs: the scheme's recommended stable
    /// step, shortened to divide the 4 ms frame interval].
    #[arg(long, value_name = "SECONDS|accuracy", value_parser = step_spec)]
    pub dt: Option<StepSpec>,
    /// Simulated duration, s [default: FEM 0.21 (or the scenario's);
    /// springs: (frames - 1) x 4 ms].
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    pub duration: Option<f64>,
    /// Write every n-th step as a frame [default: FEM 10 (or the
    /// scenario's); springs: the steps of one 4 ms frame interval].
    #[arg(long, value_name = "N", conflicts_with = "frame_interval")]
    pub frame_every: Option<usize>,
    /// FEM: time between frames, s, whatever the step (a whole number of
    /// steps of a given --dt; --dt accuracy fits its step to it).
    #[arg(long, value_name = "SECONDS", value_parser = voxsim_cli::positive)]
    pub frame_interval: Option<f64>,
    /// Stored precision of frames.
    #[arg(long, value_enum, default_value_t = voxsim_cli::PrecisionArg::F32)]
    pub precision: voxsim_cli::PrecisionArg,
    /// Also store per-node velocities.
    #[arg(long)]
    pub with_velocity: bool,
    /// Compress the per-node and per-element frames (shuffle + deflate at
    /// this level, 1-9); off by default: float frames barely compress and
    /// deflate costs more time than the simulation of a small lattice.
    #[arg(long, value_name = "LEVEL")]
    pub deflate: Option<u8>,
}

impl SimShared {
    /// `--dt` in seconds, for models without modes (the mass-spring lattice).
    pub fn dt_seconds(&self) -> anyhow::Result<Option<f64>> {
        match self.dt {
            None => Ok(None),
            Some(StepSpec::Seconds(dt)) => Ok(Some(dt)),
            Some(StepSpec::Accuracy) => voxsim_cli::usage_bail!(
                "--dt accuracy applies to FEM systems with --modes; a mass-spring lattice takes --dt in seconds"
            ),
        }
    }

    /// How the trajectory is written.
    pub fn write_options(&self) -> anyhow::Result<voxsim::io::trajectory::WriteOptions> {
        if let Some(level) = self.deflate {
            if !(1..=9).contains(&level) {
                voxsim_cli::usage_bail!("--deflate {level}: expected a level from 1 to 9");
            }
        }
        Ok(voxsim::io::trajectory::WriteOptions {
            deflate: self.deflate,
        })
    }
}
