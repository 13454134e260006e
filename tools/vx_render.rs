//! vx-render: render a level (rest shape or a trajectory) as wireframe,
//! shaded surface or curvilinear volume ray casting, coloured by stress.
//! Implements: the paper's section 4 rendering (Figs. 2-4): lattice
//! wireframe, shaded polygons, ray casting through the deformed curvilinear
//! grid, and its per-frame green-to-red stress map with a bias.
use std::path::PathBuf;

use anyhow::{bail, Context as _};
use clap::Parser;
use voxsim::app::{self, CommonArgs, Context};
use voxsim::io::image_out::{FrameDir, GifWriter};
use voxsim::model::{Level, StressField};
use voxsim::render::{
    self, CameraSpec, ColorMap, FieldInfo, FrameInput, Mode, Range, RenderOptions, Renderer,
};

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
    /// wireframe, surface or volume.
    #[arg(long, default_value = "surface")]
    mode: String,
    /// Image size WxH, pixels.
    #[arg(long, default_value = "512x512")]
    size: String,
    /// Frames to render (0-based): "all", "3", "0-9", "0-40:5", comma lists.
    #[arg(long, default_value = "all")]
    frames: String,
    /// Colour by: stress (the trajectory's stress field), displacement
    /// (element mean |u|), intensity (the level's), or none.
    #[arg(long)]
    field: Option<String>,
    /// Colour-map index of zero (0..=254): values map to [bias, 255].
    #[arg(long, default_value_t = 64)]
    bias: u32,
    /// Colour-map range: robust (top at the 98th percentile of the field
    /// over the rendered frames; higher values show the top colour and the
    /// bar reads ">="), frame (each frame's maximum, as the paper), global
    /// (the maximum over the rendered frames), MAX or MIN,MAX in field units.
    /// Stress and displacement start at 0, intensity at its minimum.
    #[arg(long, default_value = "robust")]
    range: String,
    /// Camera azimuth, degrees (in the x-y plane from +x towards +y).
    #[arg(long, default_value_t = -60.0, allow_negative_numbers = true, value_parser = voxsim::app::finite)]
    azimuth: f64,
    /// Camera elevation above the x-y plane, degrees.
    #[arg(long, default_value_t = 20.0, allow_negative_numbers = true, value_parser = voxsim::app::finite)]
    elevation: f64,
    /// Eye distance from the target, metres (default: fit the whole trajectory).
    #[arg(long, value_parser = voxsim::app::positive)]
    distance: Option<f64>,
    /// Vertical field of view, degrees.
    #[arg(long, default_value_t = 30.0, value_parser = voxsim::app::positive)]
    fov: f64,
    /// Look-at point x,y,z in metres (default: centre of the trajectory's box).
    #[arg(long, value_name = "X,Y,Z", allow_negative_numbers = true)]
    target: Option<String>,
    /// Background colour (#rrggbb or r,g,b).
    #[arg(long, default_value = "#181a20")]
    background: String,
    /// Surface colour when no field is shown (#rrggbb or r,g,b).
    #[arg(long, default_value = "#d6b4a0")]
    color: String,
    /// Surface: smooth (node) normals.
    #[arg(long)]
    smooth: bool,
    /// Wireframe: only edges of boundary faces.
    #[arg(long)]
    boundary_edges: bool,
    /// Wireframe: fade of far lines towards the background, 0..1.
    #[arg(long, default_value_t = 0.6, value_parser = voxsim::app::fraction)]
    depth_cue: f64,
    /// Volume: opacity per voxel length at full density, (0, 1).
    #[arg(long, default_value_t = 0.25, value_parser = voxsim::app::fraction)]
    opacity: f64,
    /// Volume: sampling step in voxel lengths.
    #[arg(long, default_value_t = 0.5, value_parser = voxsim::app::positive)]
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
    #[arg(long, default_value_t = 10.0, value_parser = voxsim::app::positive)]
    fps: f64,
    #[command(flatten)]
    common: CommonArgs,
}
voxsim::impl_has_common!(Args);

fn main() {
    app::run("vx-render", try_main)
}

#[derive(Clone, Copy, PartialEq)]
enum Field {
    Stress,
    Displacement,
    Intensity,
    None,
}

fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
    // Validate options before reading anything.
    // (each one a usage error: exit 2).
    let mode: Mode = args.mode.parse().map_err(app::usage)?;
    let (width, height) = render::parse_size(&args.size).map_err(app::usage)?;
    let colormap = ColorMap::new(args.bias).map_err(|e| app::usage(format!("--bias: {e:#}")))?;
    let range: Range = args.range.parse().map_err(app::usage)?;
    let background = render::parse_color(&args.background)
        .map_err(|e| app::usage(format!("--background: {e:#}")))?;
    let base_color =
        render::parse_color(&args.color).map_err(|e| app::usage(format!("--color: {e:#}")))?;
    let target = match &args.target {
        Some(t) => {
            let v: Vec<f64> = t
                .split(',')
                .map(|c| c.trim().parse::<f64>())
                .collect::<Result<_, _>>()
                .map_err(|_| {
                    voxsim::usage_err!("--target: expected X,Y,Z in metres, found {t:?}")
                })?;
            Some(
                <[f64; 3]>::try_from(v)
                    .map_err(|_| voxsim::usage_err!("--target: expected 3 values, found {t:?}"))?,
            )
        }
        None => None,
    };
    if !(args.fps > 0.0 && args.fps <= 100.0) {
        voxsim::usage_bail!("--fps: expected 0 < fps <= 100, found {}", args.fps);
    }
    let field = match args.field.as_deref() {
        None if args.trajectory.is_some() => Field::Stress,
        None => Field::None,
        Some("stress") => Field::Stress,
        Some("displacement") => Field::Displacement,
        Some("intensity") => Field::Intensity,
        Some("none") => Field::None,
        Some(f) => voxsim::usage_bail!(
            "--field: expected stress, displacement, intensity or none, found {f:?}"
        ),
    };
    if args.trajectory.is_none() && matches!(field, Field::Stress | Field::Displacement) {
        voxsim::usage_bail!(
            "--field {}: needs a TRAJECTORY argument (or use --field intensity/none)",
            args.field.as_deref().unwrap_or("")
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
    let level: &Level = hierarchy.level(scale).ok_or_else(|| {
        let have: Vec<String> = hierarchy
            .levels
            .iter()
            .map(|l| l.scale.to_string())
            .collect();
        anyhow::anyhow!(
            "{}: no level {scale} (levels: {}); choose --level",
            args.hierarchy.display(),
            have.join(", ")
        )
    })?;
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
        render::parse_frames(&args.frames, n_frames)?
    } else {
        if args.frames != "all" && args.frames != "0" {
            voxsim::usage_bail!(
                "--frames: without a TRAJECTORY there is only the rest shape (frame 0)"
            );
        }
        vec![0]
    };
    let info = match (field, &header) {
        (Field::Stress, Some(h)) => Some(FieldInfo {
            name: match h.stress_field {
                StressField::VonMises => "von Mises stress",
                StressField::Density => "stress density",
            }
            .into(),
            units: h.stress_field.units().into(),
        }),
        (Field::Displacement, _) => Some(FieldInfo {
            name: "displacement".into(),
            units: "m".into(),
        }),
        (Field::Intensity, _) => Some(FieldInfo {
            name: "intensity".into(),
            units: String::new(),
        }),
        _ => None,
    };

    // Loads the selected frames in chunks; `None` = rest shape.
    let load = |i: usize| -> anyhow::Result<Option<voxsim::model::Frame>> {
        match &reader {
            Some(r) => Ok(Some(r.frame(i)?)),
            None => Ok(None),
        }
    };
    let values_of = |f: &Option<voxsim::model::Frame>| -> anyhow::Result<Option<Vec<f64>>> {
        Ok(match (field, f) {
            (Field::Stress, Some(f)) => Some(f.stress.clone()),
            (Field::Displacement, Some(f)) => {
                render::check_frame(
                    level,
                    &FrameInput {
                        displacement: Some(&f.displacement),
                        values: None,
                        max: 0.0,
                        time: None,
                        ..Default::default()
                    },
                )?;
                Some(render::element_displacement(level, &f.displacement))
            }
            (Field::Intensity, _) => Some(level.intensity.iter().map(|&v| v as f64).collect()),
            _ => None,
        })
    };

    // Pass 1 (only what is needed): the whole trajectory's box for the camera
    // and ground, and the global maximum.
    let bar = ctx.progress(selection.len() as u64, "scanning");
    let mut bbox = render::camera::bbox_empty();
    let mut global_max = 0.0f64;
    let mut global_min = f64::INFINITY;
    // The values of every rendered frame, for the robust range's percentile.
    let mut pooled: Vec<f64> = Vec::new();
    for &i in &selection {
        let f = load(i)?;
        if let Some(fr) = &f {
            render::check_frame(
                level,
                &FrameInput {
                    displacement: Some(&fr.displacement),
                    values: None,
                    max: 0.0,
                    time: None,
                    ..Default::default()
                },
            )
            .with_context(|| format!("frame {i}"))?;
        }
        let b = render::trajectory_bbox(level, [f.as_ref().map(|fr| &fr.displacement[..])]);
        render::camera::bbox_add(&mut bbox, b.0);
        render::camera::bbox_add(&mut bbox, b.1);
        if let Some(v) = values_of(&f)? {
            global_max = global_max.max(render::colormap::max_finite(&v));
            global_min = global_min.min(render::colormap::min_finite(&v));
            if range == Range::Robust {
                pooled.extend(v.iter().copied().filter(|x| x.is_finite()));
            }
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    // Stress and displacement maps start at 0; an intensity map at the
    // field's minimum (scan values do not start at 0).
    let starts_at_min = matches!(field, Field::Intensity);
    let low = |frame_min: f64| if starts_at_min { frame_min } else { 0.0 };
    let robust_max =
        render::colormap::percentile(pooled.into_iter(), render::colormap::ROBUST_PERCENTILE)
            .unwrap_or(0.0);
    let global_min = if global_min.is_finite() {
        global_min
    } else {
        0.0
    };
    // (min, max) of the map for a frame's values.
    let ends = |v: &[f64]| -> (f64, f64) {
        match range {
            Range::Frame => (
                low(render::colormap::min_finite(v)),
                render::colormap::max_finite(v),
            ),
            Range::Global => (low(global_min), global_max),
            Range::Robust => (low(global_min), robust_max.max(low(global_min))),
            Range::Fixed { min, max } => (min, max),
        }
    };

    let options = RenderOptions {
        mode,
        camera: CameraSpec {
            azimuth_deg: args.azimuth,
            elevation_deg: args.elevation,
            distance: args.distance,
            fov_deg: args.fov,
            target,
            width,
            height,
        },
        background,
        colormap,
        base_color,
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
    let renderer = Renderer::new(level, options, info, bbox)?;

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
    let bar = ctx.progress(selection.len() as u64, "rendering");
    let chunk = 2 * render::worker_threads().max(1);
    let mut number = 1;
    for ids in selection.chunks(chunk) {
        let frames: Vec<Option<voxsim::model::Frame>> = ids
            .iter()
            .map(|&i| load(i))
            .collect::<anyhow::Result<_>>()?;
        let values: Vec<Option<Vec<f64>>> = frames
            .iter()
            .map(&values_of)
            .collect::<anyhow::Result<_>>()?;
        let inputs: Vec<FrameInput> = frames
            .iter()
            .zip(&values)
            .map(|(f, v)| {
                let (min, max) = v.as_deref().map(ends).unwrap_or((0.0, 0.0));
                let clipped = v
                    .as_deref()
                    .is_some_and(|v| v.iter().any(|&x| x > max * (1.0 + 1e-12)));
                FrameInput {
                    displacement: f.as_ref().map(|f| &f.displacement[..]),
                    values: v.as_deref(),
                    max,
                    min,
                    clipped,
                    time: f.as_ref().map(|f| f.time),
                }
            })
            .collect();
        let images = renderer
            .render_all(&inputs)
            .with_context(|| format!("frames {ids:?}"))?;
        for img in &images {
            out.write_frame(number, img)?;
            if let Some(g) = gif_inside.as_mut() {
                g.add(img)?;
            }
            if let Some(g) = gif_outside.as_mut() {
                g.add(img)?;
            }
            number += 1;
            bar.inc(1);
        }
    }
    bar.finish_and_clear();
    if let Some(g) = gif_inside {
        g.finish()?;
    }
    if let Some(g) = gif_outside {
        g.finish()?;
    }
    out.commit()?;
    log::info!("wrote {} frames to {}", number - 1, args.output.display());
    Ok(())
}
