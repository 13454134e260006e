//! vx-render: render a level (rest shape or a trajectory) as wireframe,
//! shaded surface or curvilinear volume ray casting, coloured by stress.
//! Implements: the paper's section 4 rendering (Figs. 2-4): lattice
//! wireframe, shaded polygons, ray casting through the deformed curvilinear
//! grid, and its per-frame green-to-red stress map with a bias.
use std::path::PathBuf;

use clap::Parser;
use voxsim::render::{self, Range};
use voxsim_cli::{self as app, CommonArgs};

mod run;

/// Render frames (PNG per frame, optional animated GIF) of a voxel mesh.
#[derive(Parser, Debug)]
#[command(
    name = "vx-render",
    after_help = "Examples:\n  vx-render hierarchy.h5 static_1000N.h5 --level 4 --mode surface --smooth -o frames_static\n  vx-render hierarchy.h5 direct_4.h5 --level 4 --mode volume --animation d.gif -o frames",
    version,
    about,
    long_about = "Render a hierarchy level, at rest or deformed by a trajectory of that level, to \
DIR/frame_00001.png, frame_00002.png, ... (one per selected frame, numbered consecutively). \
Modes: wireframe (hex edges, antialiased, depth-cued), surface (boundary faces, Lambert + \
specular, z-buffer), volume (ray casting through the deformed hexahedral cells, front-to-back \
with early termination). Colour: the paper's map, value/max -> [bias, 255], green to red. \
The output directory is written under a temporary name and renamed when complete. See \
docs/rendering.md."
)]
struct Args {
    /// Input voxsim/hierarchy file.
    hierarchy: PathBuf,
    /// Input voxsim/trajectory file (omit to render the rest shape).
    trajectory: Option<PathBuf>,
    /// Output directory for the frames (replaced if it exists).
    #[arg(short, long)]
    output: PathBuf,
    /// Level (voxel size in scan voxels); default: the trajectory's level, else the finest.
    #[arg(long)]
    level: Option<u32>,
    /// Rendering mode.
    #[arg(long, value_enum, default_value_t = ModeArg::Surface)]
    mode: ModeArg,
    /// Image size WxH, pixels.
    #[arg(long, default_value = "512x512", value_parser = size)]
    size: (u32, u32),
    /// Frames to render (0-based): "all", "3", "0-9", "0-40:5", comma lists.
    #[arg(long, default_value = "all")]
    frames: String,
    /// Colour by: stress (the trajectory's stress field), displacement
    /// (element mean |u|), intensity (the level's), or none [default: stress
    /// with a trajectory, else none].
    #[arg(long, value_enum)]
    field: Option<FieldArg>,
    /// Colour-map index of zero (0..=254): values map to [bias, 255].
    #[arg(long, default_value_t = 64)]
    bias: u32,
    /// Colour-map range: robust (top at the 98th percentile of the field
    /// over the rendered frames; higher values show the top colour and the
    /// bar reads ">="), frame (each frame's maximum, as the paper), global
    /// (the maximum over the rendered frames), MAX or MIN,MAX in field units.
    /// Stress and displacement start at 0, intensity at its minimum.
    #[arg(long, default_value = "robust", value_parser = range)]
    range: Range,
    /// Camera azimuth, degrees (in the x-y plane from +x towards +y).
    #[arg(long, default_value_t = -60.0, allow_negative_numbers = true, value_parser = voxsim_cli::finite)]
    azimuth: f64,
    /// Camera elevation above the x-y plane, degrees.
    #[arg(long, default_value_t = 20.0, allow_negative_numbers = true, value_parser = voxsim_cli::finite)]
    elevation: f64,
    /// Eye distance from the target, metres (default: fit the whole trajectory).
    #[arg(long, value_parser = voxsim_cli::positive)]
    distance: Option<f64>,
    /// Vertical field of view, degrees.
    #[arg(long, default_value_t = 30.0, value_parser = voxsim_cli::between(1.0, 170.0))]
    fov: f64,
    /// Render in the grid frame (array axes) instead of the scan's world
    /// frame (its affine: RAS+, so z is superior on an oriented scan).
    #[arg(long)]
    grid_frame: bool,
    /// Look-at point x,y,z in metres (default: centre of the trajectory's box).
    #[arg(long, value_name = "X,Y,Z", allow_negative_numbers = true, value_parser = voxsim_cli::vec3)]
    target: Option<[f64; 3]>,
    /// Background colour (#rrggbb or r,g,b).
    #[arg(long, default_value = "#181a20", value_parser = color)]
    background: [u8; 3],
    /// Surface colour when no field is shown (#rrggbb or r,g,b).
    #[arg(long, default_value = "#d6b4a0", value_parser = color)]
    color: [u8; 3],
    /// Surface: smooth (node) normals.
    #[arg(long)]
    smooth: bool,
    /// Wireframe: only edges of boundary faces.
    #[arg(long)]
    boundary_edges: bool,
    /// Wireframe: fade of far lines towards the background, 0..1.
    #[arg(long, default_value_t = 0.6, value_parser = voxsim_cli::fraction)]
    depth_cue: f64,
    /// Volume: opacity per voxel length at full density, (0, 1).
    #[arg(long, default_value_t = 0.25, value_parser = voxsim_cli::between(0.0, 1.0))]
    opacity: f64,
    /// Volume: sampling step in voxel lengths, 0.05..=2.
    #[arg(long, default_value_t = 0.5, value_parser = voxsim_cli::from_to(0.05, 2.0))]
    step: f64,
    /// No fixed (blue) / loaded (yellow) node markers.
    #[arg(long)]
    no_markers: bool,
    /// No colour bar.
    #[arg(long)]
    no_legend: bool,
    /// No time label.
    #[arg(long)]
    no_time: bool,
    /// Draw a ground plane under the body.
    #[arg(long)]
    ground: bool,
    /// Draw the body's shadow on the ground (implies --ground).
    #[arg(long)]
    shadow: bool,
    /// Also write DIR/animation.gif.
    #[arg(long)]
    gif: bool,
    /// Write the animated GIF to this path.
    #[arg(long, value_name = "GIF")]
    animation: Option<PathBuf>,
    /// Animation frames per second.
    #[arg(long, default_value_t = 10.0, value_parser = voxsim_cli::positive)]
    fps: f64,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim_cli::impl_has_common!(Args);

fn main() {
    app::run("vx-render", run::try_main)
}

#[derive(clap::ValueEnum, Clone, Copy, Debug)]
enum ModeArg {
    Wireframe,
    Surface,
    Volume,
}

#[derive(clap::ValueEnum, Clone, Copy, Debug, PartialEq)]
enum FieldArg {
    Stress,
    Displacement,
    Intensity,
    None,
}

fn size(s: &str) -> Result<(u32, u32), String> {
    render::parse_size(s).map_err(|e| e.to_string())
}

fn range(s: &str) -> Result<Range, String> {
    s.parse::<Range>().map_err(|e| e.to_string())
}

fn color(s: &str) -> Result<[u8; 3], String> {
    render::parse_color(s).map_err(|e| e.to_string())
}
