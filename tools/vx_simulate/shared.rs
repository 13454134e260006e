//! Options of vx-simulate shared by the FEM methods and the mass-spring
//! lattice. Model-specific options live in their own modules.

use std::path::PathBuf;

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
    /// Time step, s [default: FEM 1e-3 (or the scenario's); springs: the
    /// scheme's recommended stable step, shortened to divide the 4 ms frame
    /// interval].
    #[arg(long, value_parser = voxsim_cli::positive)]
    pub dt: Option<f64>,
    /// Simulated duration, s [default: FEM 0.21 (or the scenario's);
    /// springs: (frames - 1) x 4 ms].
    #[arg(long, value_parser = voxsim_cli::non_negative)]
    pub duration: Option<f64>,
    /// Write every n-th step as a frame [default: FEM 10 (or the
    /// scenario's); springs: the steps of one 4 ms frame interval].
    #[arg(long, value_name = "N")]
    pub frame_every: Option<usize>,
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
