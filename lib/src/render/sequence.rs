//! A selection of frames rendered as one sequence (the paper's animations):
//! one pass over the frames for the camera box and the colour range, then
//! the frames rendered in parallel batches and handed on in order.
//!
//! Pure like the rest of `render`: frames come from a loader and images go
//! to a sink, so the caller decides where they are read and written.

use anyhow::{Context as _, Result};

use super::{
    camera, colormap, element_displacement, trajectory_bbox, worker_threads, FieldInfo, FrameInput,
    Image, Range, RenderOptions, Renderer,
};
use crate::model::{Frame, Level, StressField};

/// What colours the body.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Field {
    /// The trajectory's stress field.
    Stress,
    /// Element mean |u|.
    Displacement,
    /// The level's intensity.
    Intensity,
    None,
}

/// A sequence to render.
#[derive(Debug, Clone)]
pub struct Sequence<'a> {
    pub level: &'a Level,
    pub field: Field,
    /// The trajectory's stress field (its legend name and units).
    pub stress_field: Option<StressField>,
    pub range: Range,
    pub options: RenderOptions,
    /// Frame indices handed to the loader, in output order.
    pub frames: &'a [usize],
}

/// The two passes, for progress reports.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Pass {
    Scan,
    Render,
}

fn field_info(field: Field, stress: Option<StressField>) -> Option<FieldInfo> {
    let (name, units) = match (field, stress) {
        (Field::Stress, Some(s @ StressField::VonMises)) => ("von Mises stress", s.units()),
        (Field::Stress, Some(s @ StressField::Density)) => ("stress density", s.units()),
        (Field::Displacement, _) => ("displacement", "m"),
        (Field::Intensity, _) => ("intensity", ""),
        _ => return None,
    };
    Some(FieldInfo {
        name: name.into(),
        units: units.into(),
    })
}

impl Sequence<'_> {
    /// The per-element values a frame shows (`None` frame: the rest shape).
    fn values(&self, frame: &Option<Frame>) -> Result<Option<Vec<f64>>> {
        Ok(match (self.field, frame) {
            (Field::Stress, Some(f)) => Some(f.stress.clone()),
            (Field::Displacement, Some(f)) => {
                Some(element_displacement(self.level, &f.displacement))
            }
            (Field::Intensity, _) => Some(self.level.intensity.iter().map(|&v| v as f64).collect()),
            _ => None,
        })
    }

    /// Renders every frame of the sequence: `load(i)` gives frame i (`None`:
    /// the rest shape), `on_image` takes the images in order, `progress`
    /// hears (pass, frames done, frames in all). Returns the images made.
    pub fn render(
        &self,
        load: impl Fn(usize) -> Result<Option<Frame>>,
        mut on_image: impl FnMut(&Image) -> Result<()>,
        mut progress: impl FnMut(Pass, usize, usize),
    ) -> Result<usize> {
        let total = self.frames.len();
        // Pass 1: the whole sequence's box (camera, ground) and its range.
        let mut bbox = camera::bbox_empty();
        let (mut global_max, mut global_min) = (0.0f64, f64::INFINITY);
        // Every rendered value, for the robust range's percentile.
        let mut pooled: Vec<f64> = Vec::new();
        for (done, &i) in self.frames.iter().enumerate() {
            let f = load(i)?;
            if let Some(fr) = &f {
                let input = FrameInput {
                    displacement: Some(&fr.displacement),
                    ..Default::default()
                };
                super::check_frame(self.level, &input).with_context(|| format!("frame {i}"))?;
            }
            let b = trajectory_bbox(self.level, [f.as_ref().map(|fr| &fr.displacement[..])]);
            camera::bbox_add(&mut bbox, b.0);
            camera::bbox_add(&mut bbox, b.1);
            if let Some(v) = self.values(&f)? {
                global_max = global_max.max(colormap::max_finite(&v));
                global_min = global_min.min(colormap::min_finite(&v));
                if self.range == Range::Robust {
                    pooled.extend(v.iter().copied().filter(|x| x.is_finite()));
                }
            }
            progress(Pass::Scan, done + 1, total);
        }
        // Stress and displacement maps start at 0; an intensity map at the
        // field's minimum (scan values do not start at 0).
        let starts_at_min = self.field == Field::Intensity;
        let low = |frame_min: f64| if starts_at_min { frame_min } else { 0.0 };
        let robust_max =
            colormap::percentile(pooled.into_iter(), colormap::ROBUST_PERCENTILE).unwrap_or(0.0);
        let global_min = if global_min.is_finite() {
            global_min
        } else {
            0.0
        };
        // (min, max) of the map for a frame's values.
        let ends = |v: &[f64]| -> (f64, f64) {
            match self.range {
                Range::Frame => (low(colormap::min_finite(v)), colormap::max_finite(v)),
                Range::Global => (low(global_min), global_max),
                Range::Robust => (low(global_min), robust_max.max(low(global_min))),
                Range::Fixed { min, max } => (min, max),
            }
        };
        let info = field_info(self.field, self.stress_field);
        let renderer = Renderer::new(self.level, self.options.clone(), info, bbox)?;

        // Pass 2: a few frames a thread at a time, handed on in order.
        let batch = 2 * worker_threads().max(1);
        let mut made = 0;
        for ids in self.frames.chunks(batch) {
            let frames: Vec<Option<Frame>> = ids.iter().map(|&i| load(i)).collect::<Result<_>>()?;
            let values: Vec<Option<Vec<f64>>> = frames
                .iter()
                .map(|f| self.values(f))
                .collect::<Result<_>>()?;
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
                on_image(img)?;
                made += 1;
                progress(Pass::Render, made, total);
            }
        }
        Ok(made)
    }
}
