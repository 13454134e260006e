//! vx-render: render a level (rest shape or a trajectory) as wireframe,
//! shaded surface or curvilinear volume ray casting, coloured by stress.
//! Implements: the paper's section 4 rendering (Figs. 2-4): lattice
//! wireframe, shaded polygons, ray casting through the deformed curvilinear
//! grid, and its per-frame green-to-red stress map with a bias.
use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::Parser;
use voxsim::io::image_out::{FrameDir, GifWriter};
use voxsim::model::Level;
use voxsim::render::sequence::{Field, Pass, Sequence};
use voxsim::render::{self, CameraSpec, ColorMap, Mode, Range, RenderOptions};
use voxsim_cli::{self as app, CommonArgs, Context};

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
    app::run("vx-render", try_main)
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

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    // Validate options before reading anything.
    // (each one a usage error: exit 2).
    let mode = match args.mode {
        ModeArg::Wireframe => Mode::Wireframe,
        ModeArg::Surface => Mode::Surface,
        ModeArg::Volume => Mode::Volume,
    };
    let (width, height) = args.size;
    let colormap = ColorMap::new(args.bias).map_err(|e| app::usage(format!("--bias: {e:#}")))?;
    if !(args.fps > 0.0 && args.fps <= 100.0) {
        voxsim_cli::usage_bail!("--fps: expected 0 < fps <= 100, found {}", args.fps);
    }
    let field = match args.field {
        None if args.trajectory.is_some() => Field::Stress,
        None | Some(FieldArg::None) => Field::None,
        Some(FieldArg::Stress) => Field::Stress,
        Some(FieldArg::Displacement) => Field::Displacement,
        Some(FieldArg::Intensity) => Field::Intensity,
    };
    if args.trajectory.is_none() && matches!(field, Field::Stress | Field::Displacement) {
        voxsim_cli::usage_bail!(
            "--field {}: needs a TRAJECTORY argument (or use --field intensity/none)",
            if field == Field::Stress {
                "stress"
            } else {
                "displacement"
            }
        );
    }

    let hierarchy = voxsim::io::hierarchy::read(&args.hierarchy)?;
    let reader = match &args.trajectory {
        Some(t) => Some(voxsim::io::trajectory::TrajectoryReader::open(t)?),
        None => None,
    };
    let header = reader.as_ref().map(|r| r.header.clone());
    let scale = args
        .level
        .or(header.as_ref().map(|h| h.level))
        .or(hierarchy.levels.first().map(|l| l.scale));
    let Some(scale) = scale else {
        bail!("{}: the hierarchy has no levels", args.hierarchy.display())
    };
    let level: &Level = hierarchy
        .require_level(scale)
        .map_err(|e| anyhow::anyhow!("{}: {e}; choose --level", args.hierarchy.display()))?;
    if let (Some(h), Some(t)) = (&header, &args.trajectory) {
        if h.level != scale
            || h.n_nodes != level.nodes.len()
            || h.n_elements != level.elements.len()
        {
            bail!(
                "{}: trajectory is at level {} with {} nodes and {} elements, but --level {scale} of {} has {} nodes and {} elements; render it with --level {}",
                t.display(), h.level, h.n_nodes, h.n_elements, args.hierarchy.display(), level.nodes.len(), level.elements.len(), h.level
            );
        }
    }
    let n_frames = reader.as_ref().map(|r| r.n_frames()).unwrap_or(1);
    let selection = if args.trajectory.is_some() {
        render::parse_frames(&args.frames, n_frames)
            .with_context(|| format!("--frames {}", args.frames))?
    } else {
        if args.frames != "all" && args.frames != "0" {
            voxsim_cli::usage_bail!(
                "--frames: without a TRAJECTORY there is only the rest shape (frame 0)"
            );
        }
        vec![0]
    };
    // `None` = the rest shape.
    let load = |i: usize| -> anyhow::Result<Option<voxsim::model::Frame>> {
        match &reader {
            Some(r) => Ok(Some(r.frame(i)?)),
            None => Ok(None),
        }
    };

    let options = RenderOptions {
        mode,
        camera: CameraSpec {
            azimuth_deg: args.azimuth,
            elevation_deg: args.elevation,
            distance: args.distance,
            fov_deg: args.fov,
            target: args.target,
            width,
            height,
        },
        background: args.background,
        colormap,
        base_color: args.color,
        smooth_normals: args.smooth,
        boundary_edges_only: args.boundary_edges,
        depth_cue: args.depth_cue,
        markers: !args.no_markers,
        ground: args.ground || args.shadow,
        shadow: args.shadow,
        legend: !args.no_legend,
        time_label: !args.no_time && args.trajectory.is_some(),
        static_solution: header.as_ref().is_some_and(|h| h.method == "static"),
        volume: render::volume::VolumeOptions {
            opacity: args.opacity,
            step: args.step,
            ..Default::default()
        },
    };
    let sequence = Sequence {
        level,
        field,
        stress_field: header.as_ref().map(|h| h.stress_field),
        range: args.range,
        options,
        frames: &selection,
    };

    let out = FrameDir::create(&args.output)?;
    let delay_ms = (1000.0 / args.fps).round() as u32;
    let mut gif_inside = None;
    if args.gif {
        gif_inside = Some(GifWriter::create(
            &out.temp_path().join("animation.gif"),
            delay_ms,
        )?);
    }
    let mut gif_outside = match &args.animation {
        Some(p) => Some(GifWriter::create(p, delay_ms)?),
        None => None,
    };
    let (scanning, rendering) = (
        ctx.progress(selection.len() as u64, "scanning"),
        std::cell::OnceCell::new(),
    );
    let mut number = 0;
    sequence.render(
        load,
        |img| {
            number += 1;
            out.write_frame(number, img)?;
            for g in [gif_inside.as_mut(), gif_outside.as_mut()]
                .into_iter()
                .flatten()
            {
                g.add(img)?;
            }
            Ok(())
        },
        |pass, done, total| match pass {
            Pass::Scan => {
                scanning.set_position(done as u64);
                if done == total {
                    scanning.finish_and_clear();
                }
            }
            Pass::Render => {
                let bar = rendering.get_or_init(|| ctx.progress(total as u64, "rendering"));
                bar.set_position(done as u64);
            }
        },
    )?;
    if let Some(bar) = rendering.get() {
        bar.finish_and_clear();
    }
    if let Some(g) = gif_inside {
        g.finish()?;
    }
    if let Some(g) = gif_outside {
        g.finish()?;
    }
    out.commit()?;
    log::info!("wrote {number} frames to {}", args.output.display());
    Ok(())
}
