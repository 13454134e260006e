//! vx-render's work: validate the options, read the level and the
//! trajectory, render the frames and write them (PNG files, GIFs).

use anyhow::{bail, Context as _};
use voxsim::io::image_out::{FrameDir, GifWriter};
use voxsim::model::Level;
use voxsim::render::sequence::{Field, Pass, Sequence};
use voxsim::render::{self, CameraSpec, ColorMap, Mode, RenderOptions};
use voxsim_cli::{self as app, Context};

use crate::{Args, FieldArg, ModeArg};

pub fn try_main(args: Args, ctx: &Context) -> anyhow::Result<()> {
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
    // The scan's world frame (unchanged for a scan without an orientation).
    let world = voxsim::geom::affine::world_from_grid(
        &hierarchy.affine,
        hierarchy.spacing,
        hierarchy.origin,
    );
    let identity = std::array::from_fn(|r| std::array::from_fn(|c| f64::from(u8::from(r == c))));
    let world_view =
        (!args.grid_frame && world != identity).then(|| render::world_level(level, &world));
    let (level, turn) = match &world_view {
        Some((l, lin)) => (l, Some(*lin)),
        None => (level, None),
    };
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
            Some(r) => {
                let mut f = r.frame(i)?;
                if let Some(m) = turn {
                    for u in f.displacement.iter_mut() {
                        *u = std::array::from_fn(|k| (0..3).map(|c| m[k][c] * u[c]).sum());
                    }
                }
                Ok(Some(f))
            }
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
