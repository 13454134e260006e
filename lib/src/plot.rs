//! PNG-ready line plots drawn with the crate's own rasterizer and bitmap
//! font (no font files, works on a fresh machine): energies vs time, node
//! displacement vs time, a modes spectrum, a convergence table. Pure: makes
//! an [`Image`]; `io::image_out` writes it.

use anyhow::{bail, Result};

use crate::model::{Modes, Trajectory};
use crate::render::font;
use crate::render::raster::{to_f32, Canvas, ScreenVert};
use crate::render::Image;

/// How a series is drawn.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Style {
    Line,
    /// Vertical lines from the x axis (spectra).
    Stems,
    /// Line with a dot at each point.
    LinePoints,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Series {
    pub name: String,
    pub points: Vec<[f64; 2]>,
    pub color: [u8; 3],
    pub style: Style,
}

#[derive(Debug, Clone, PartialEq)]
pub struct Plot {
    pub title: String,
    /// Axis labels with units, e.g. "time [s]".
    pub x_label: String,
    pub y_label: String,
    pub series: Vec<Series>,
    pub log_x: bool,
    pub log_y: bool,
    pub width: u32,
    pub height: u32,
}

/// Distinct series colours.
pub const PALETTE: [[u8; 3]; 7] = [
    [31, 119, 180],
    [214, 39, 40],
    [44, 160, 44],
    [255, 127, 14],
    [148, 103, 189],
    [140, 86, 75],
    [227, 119, 194],
];

/// "Nice" tick positions covering [lo, hi] (steps 1, 2, 5 x 10^k).
pub fn nice_ticks(lo: f64, hi: f64, target: usize) -> Vec<f64> {
    let span = (hi - lo).abs().max(1e-300);
    let raw = span / target.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last)
        .map(|k| k as f64 * step)
        .map(|v| if v.abs() < step * 1e-9 { 0.0 } else { v })
        .collect()
}

/// A tick label: 4 significant digits, exponent form for big/small numbers.
pub fn tick_label(v: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if (1e-3..1e5).contains(&a) {
        let s = format!("{v:.4}");
        let s = s.trim_end_matches('0').trim_end_matches('.');
        // Keep at most 4 significant digits.
        let digits = (4 - a.log10().floor() as i32 - 1).clamp(0, 6) as usize;
        let t = format!("{v:.digits$}");
        let t = if t.contains('.') {
            t.trim_end_matches('0').trim_end_matches('.').to_string()
        } else {
            t
        };
        if t.len() < s.len() {
            t
        } else {
            s.to_string()
        }
    } else {
        let e = a.log10().floor() as i32;
        let m = v / 10f64.powi(e);
        let ms = format!("{m:.2}");
        let ms = ms.trim_end_matches('0').trim_end_matches('.');
        format!("{ms}e{e}")
    }
}

struct Axis {
    lo: f64,
    hi: f64,
    log: bool,
}

impl Axis {
    fn fit(values: impl Iterator<Item = f64>, log: bool) -> Result<Axis> {
        let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
        for v in values {
            if !v.is_finite() || (log && v <= 0.0) {
                continue;
            }
            let v = if log { v.log10() } else { v };
            lo = lo.min(v);
            hi = hi.max(v);
        }
        if !lo.is_finite() {
            bail!(
                "nothing to plot: no finite{} values",
                if log { " positive" } else { "" }
            );
        }
        if hi - lo < 1e-12 * lo.abs().max(1e-300) || hi == lo {
            let pad = if log {
                0.5
            } else {
                (lo.abs() * 0.1).max(1e-12)
            };
            lo -= pad;
            hi += pad;
        } else if !log {
            let pad = 0.04 * (hi - lo);
            lo -= pad;
            hi += pad;
        }
        if log {
            lo = lo.floor();
            hi = hi.ceil();
        }
        Ok(Axis { lo, hi, log })
    }

    /// Fraction along the axis of a data value (None if not plottable).
    fn frac(&self, v: f64) -> Option<f64> {
        let v = if self.log {
            if v <= 0.0 {
                return None;
            }
            v.log10()
        } else {
            v
        };
        v.is_finite().then(|| (v - self.lo) / (self.hi - self.lo))
    }

    fn ticks(&self, target: usize) -> Vec<(f64, String)> {
        if self.log {
            // Whole decades; over fewer than three, also 2 and 5 times them,
            // so a short log axis has more than two labels.
            let decades = (self.hi - self.lo).round() as i64;
            let mantissas: &[f64] = if decades < 3 {
                &[1.0, 2.0, 5.0]
            } else {
                &[1.0]
            };
            (self.lo as i64..=self.hi as i64)
                .flat_map(|e| mantissas.iter().map(move |&m| (m, e)))
                .map(|(m, e)| (m * 10f64.powi(e as i32), m, e))
                .filter(|&(v, _, _)| v.log10() <= self.hi + 1e-12)
                .map(|(v, m, e)| {
                    let label = if m == 1.0 {
                        format!("1e{e}")
                    } else {
                        format!("{m}e{e}")
                    };
                    (v, label)
                })
                .collect()
        } else {
            nice_ticks(self.lo, self.hi, target)
                .into_iter()
                .map(|v| (v, tick_label(v)))
                .collect()
        }
    }
}

/// Where a plot's frame sits for a y axis: its tick labels set the left
/// margin.
struct Layout {
    yticks: Vec<(f64, String)>,
    ylab_w: i64,
    left: i64,
    right: i64,
    top: i64,
    bottom: i64,
}

impl Layout {
    fn new(ya: &Axis, w: usize, h: usize, s: usize) -> Result<Layout> {
        let si = s as i64;
        let yticks = ya.ticks(6);
        let ylab_w = yticks
            .iter()
            .map(|(_, l)| font::text_size(l, s).0)
            .max()
            .unwrap_or(0) as i64;
        let gh = (font::GLYPH_H * s) as i64;
        let left = ylab_w + gh + 14 * si;
        let right = w as i64 - 12 * si;
        let top = gh + 14 * si;
        let bottom = h as i64 - 2 * gh - 16 * si;
        if right - left < 40 || bottom - top < 40 {
            bail!(
                "{}x{} pixels is too small for this plot's labels: make the image larger",
                w,
                h
            );
        }
        Ok(Layout {
            yticks,
            ylab_w,
            left,
            right,
            top,
            bottom,
        })
    }

    fn to_px(&self, xa: &Axis, ya: &Axis, p: [f64; 2]) -> Option<(f64, f64)> {
        let fx = xa.frac(p[0])?;
        let fy = ya.frac(p[1])?;
        Some((
            self.left as f64 + fx * (self.right - self.left) as f64,
            self.bottom as f64 - fy * (self.bottom - self.top) as f64,
        ))
    }

    /// The legend's top-left text position in each corner, top right first.
    fn legend_corners(&self, lw: i64, lh: i64, si: i64) -> [(i64, i64); 4] {
        [
            (self.right - lw - 6 * si, self.top + 6 * si),
            (self.left + 10 * si, self.top + 6 * si),
            (self.right - lw - 6 * si, self.bottom - lh - 2 * si),
            (self.left + 10 * si, self.bottom - lh - 2 * si),
        ]
    }
}

/// How many data points a legend box at `(lx, ly)` would hide.
#[allow(clippy::too_many_arguments)]
fn legend_covers(
    plot: &Plot,
    l: &Layout,
    xa: &Axis,
    ya: &Axis,
    (lx, ly): (i64, i64),
    lw: i64,
    lh: i64,
    si: i64,
) -> usize {
    let (x0, y0, x1, y1) = (lx - 4 * si, ly - 3 * si, lx + lw + 2 * si, ly - 3 * si + lh);
    plot.series
        .iter()
        .flat_map(|sr| sr.points.iter())
        .filter_map(|p| l.to_px(xa, ya, *p))
        .filter(|&(x, y)| x >= x0 as f64 && x <= x1 as f64 && y >= y0 as f64 && y <= y1 as f64)
        .count()
}

/// Draw a plot.
pub fn render(plot: &Plot) -> Result<Image> {
    if plot.width < 160 || plot.height < 120 || plot.width > 8192 || plot.height > 8192 {
        bail!(
            "plots need 160x120 to 8192x8192 pixels, found {}x{}",
            plot.width,
            plot.height
        );
    }
    if plot.series.iter().all(|s| s.points.is_empty()) {
        bail!("nothing to plot: every series is empty");
    }
    let pts = || plot.series.iter().flat_map(|s| s.points.iter());
    let xa = Axis::fit(pts().map(|p| p[0]), plot.log_x)?;
    let mut ya_values: Vec<f64> = pts().map(|p| p[1]).collect();
    if plot.series.iter().any(|s| s.style == Style::Stems) && !plot.log_y {
        ya_values.push(0.0);
    }
    let mut ya = Axis::fit(ya_values.into_iter(), plot.log_y)?;
    let (w, h) = (plot.width as usize, plot.height as usize);
    let s = ((h.min(w)) / 300).max(1);
    let si = s as i64;
    let mut c = Canvas::new(w, h, [255, 255, 255]);
    let black = [0.0f32; 3];
    let grid = [0.88f32; 3];
    let gh = (font::GLYPH_H * s) as i64;
    let mut layout = Layout::new(&ya, w, h, s)?;
    // The legend (more than one series) goes to the corner whose box
    // covers the fewest data points (top right on a tie). Where every
    // corner covers some, a linear y axis gets headroom for it above the
    // data.
    let legend = (plot.series.len() > 1).then(|| {
        let lw = plot
            .series
            .iter()
            .map(|sr| font::text_size(&sr.name, s).0)
            .max()
            .unwrap_or(0) as i64
            + 20 * si;
        (lw, plot.series.len() as i64 * (gh + 4 * si) + 4 * si)
    });
    if let Some((lw, lh)) = legend {
        let fewest = |l: &Layout, ya: &Axis| {
            let corners = l.legend_corners(lw, lh, si);
            corners
                .iter()
                .map(|&c| legend_covers(plot, l, &xa, ya, c, lw, lh, si))
                .min()
        };
        let reserve = (lh + 9 * si) as f64 / (layout.bottom - layout.top) as f64;
        if !ya.log && fewest(&layout, &ya) > Some(0) && reserve < 0.5 {
            ya.hi = ya.lo + (ya.hi - ya.lo) / (1.0 - reserve);
            layout = Layout::new(&ya, w, h, s)?;
        }
    }
    let Layout {
        yticks,
        ylab_w,
        left,
        right,
        top,
        bottom,
    } = &layout;
    let (ylab_w, left, right, top, bottom) = (*ylab_w, *left, *right, *top, *bottom);
    let to_px = |p: [f64; 2]| layout.to_px(&xa, &ya, p);
    let sv = |x: f64, y: f64| ScreenVert { x, y, z: 1.0 };
    let xticks = xa.ticks(7);
    // Right end of the last x label drawn: labels that would overlap it, or
    // reach left into the y labels' column, are skipped.
    let mut last_end = left - 6 * si - ylab_w / 2;
    for (v, label) in &xticks {
        if let Some(fx) = xa.frac(*v) {
            let x = left as f64 + fx * (right - left) as f64;
            c.rect(x as i64, top, 1, bottom - top, grid);
            c.rect(x as i64, bottom, 1, 4 * si, black);
            let (tw, _) = font::text_size(label, s);
            let x0 = x as i64 - tw as i64 / 2;
            if x0 > last_end + 4 * si && x0 + tw as i64 <= w as i64 {
                c.text(label, x0, bottom + 6 * si, s, false, black);
                last_end = x0 + tw as i64;
            }
        }
    }
    for (v, label) in yticks {
        if let Some(fy) = ya.frac(*v) {
            let y = bottom as f64 - fy * (bottom - top) as f64;
            c.rect(left, y as i64, right - left, 1, grid);
            c.rect(left - 4 * si, y as i64, 4 * si, 1, black);
            let (tw, _) = font::text_size(label, s);
            c.text(
                label,
                left - 6 * si - tw as i64,
                y as i64 - gh / 2,
                s,
                false,
                black,
            );
        }
    }
    // Zero line on linear y axes.
    if !ya.log && ya.lo < 0.0 && ya.hi > 0.0 {
        if let Some((_, y)) = to_px([xa_first(&xa), 0.0]) {
            c.rect(left, y as i64, right - left, 1, [0.6; 3]);
        }
    }
    for sr in &plot.series {
        let col = to_f32(sr.color);
        let mut prev: Option<(f64, f64)> = None;
        for p in &sr.points {
            let q = to_px(*p);
            match (sr.style, q) {
                (Style::Stems, Some((x, y))) => {
                    let y0 = if ya.log {
                        bottom as f64
                    } else {
                        to_px([p[0], 0.0]).map(|v| v.1).unwrap_or(bottom as f64)
                    };
                    for dx in 0..s {
                        c.line(sv(x + dx as f64, y0), sv(x + dx as f64, y), 1.0, |_| col);
                    }
                    c.disc(sv(x, y), 2.0 * s as f64, 1.0, col);
                }
                (_, Some((x, y))) => {
                    if let Some((px, py)) = prev {
                        for d in 0..s {
                            let o = d as f64 - 0.5 * (s - 1) as f64;
                            c.line(sv(px, py + o), sv(x, y + o), 1.0, |_| col);
                        }
                    }
                    if sr.style == Style::LinePoints {
                        c.disc(sv(x, y), 2.0 * s as f64, 1.0, col);
                    }
                    prev = Some((x, y));
                }
                (_, None) => prev = None,
            }
        }
    }
    // Frame, labels, title.
    c.rect(left, top, right - left, 1, black);
    c.rect(left, bottom, right - left + 1, 1, black);
    c.rect(left, top, 1, bottom - top, black);
    c.rect(right, top, 1, bottom - top, black);
    let (tw, _) = font::text_size(&plot.x_label, s);
    c.text(
        &plot.x_label,
        (left + right) / 2 - tw as i64 / 2,
        bottom + gh + 12 * si,
        s,
        false,
        black,
    );
    let (tw, _) = font::text_size(&plot.y_label, s);
    c.text(
        &plot.y_label,
        4 * si,
        (top + bottom) / 2 - tw as i64 / 2,
        s,
        true,
        black,
    );
    let (tw, _) = font::text_size(&plot.title, s);
    c.text(
        &plot.title,
        (left + right) / 2 - tw as i64 / 2,
        6 * si,
        s,
        false,
        black,
    );
    if let Some((lw, lh)) = legend {
        let (lx, mut ly) = layout
            .legend_corners(lw, lh, si)
            .into_iter()
            .min_by_key(|&c| legend_covers(plot, &layout, &xa, &ya, c, lw, lh, si))
            .expect("four corners");
        c.rect(lx - 4 * si, ly - 3 * si, lw + 6 * si, lh, [1.0; 3]);
        for sr in &plot.series {
            c.rect(lx, ly + gh / 2 - si, 12 * si, 2 * si, to_f32(sr.color));
            c.text(&sr.name, lx + 16 * si, ly, s, false, black);
            ly += gh + 4 * si;
        }
    }
    Ok(c.to_image())
}

fn xa_first(xa: &Axis) -> f64 {
    if xa.log {
        10f64.powf(xa.lo)
    } else {
        xa.lo
    }
}

/// Energies of a trajectory vs time (kinetic, strain, gravitational,
/// external work, damping loss, and the balance).
pub fn energies(traj: &Trajectory, width: u32, height: u32) -> Result<Plot> {
    if traj.frames.is_empty() {
        bail!("trajectory has no frames to plot");
    }
    let f = &traj.frames;
    let mk = |name: &str, k: usize, get: &dyn Fn(&crate::model::Energy) -> f64| Series {
        name: name.into(),
        points: f.iter().map(|fr| [fr.time, get(&fr.energy)]).collect(),
        color: PALETTE[k],
        style: Style::Line,
    };
    let mut series = vec![
        mk("kinetic", 0, &|e| e.kinetic),
        mk("strain", 1, &|e| e.strain),
        mk("external work", 2, &|e| e.external_work),
        mk("damping loss", 3, &|e| e.damping_loss),
    ];
    let gravity = f.iter().any(|fr| fr.energy.gravitational != 0.0);
    if gravity {
        series.push(mk("gravitational", 4, &|e| e.gravitational));
    }
    let numerical = f.iter().any(|fr| fr.energy.numerical_loss != 0.0);
    if numerical {
        series.push(mk("numerical loss", 6, &|e| e.numerical_loss));
    }
    // The balance's name says what it sums (G only where gravity acts, N
    // only for a numerically dissipative scheme).
    let total = format!(
        "K+U{}+D{}-W",
        if gravity { "+G" } else { "" },
        if numerical { "+N" } else { "" }
    );
    series.push(mk(&total, 5, &|e| {
        e.kinetic + e.strain + e.gravitational + e.damping_loss + e.numerical_loss - e.external_work
    }));
    Ok(Plot {
        title: format!(
            "energies, level {} ({})",
            traj.header.level, traj.header.method
        ),
        x_label: "time [s]".into(),
        y_label: "energy [J]".into(),
        series,
        log_x: false,
        log_y: false,
        width,
        height,
    })
}

/// Displacement component (0..3 = x, y, z; 3 = magnitude) vs time, of each
/// node (up to 6) or, for a larger set, the set's mean.
pub fn displacement(
    traj: &Trajectory,
    nodes: &[u32],
    component: usize,
    width: u32,
    height: u32,
) -> Result<Plot> {
    if nodes.is_empty() {
        bail!("no nodes selected to plot");
    }
    if component > 3 {
        bail!("displacement component {component}: expected 0, 1, 2 (x, y, z) or 3 (magnitude)");
    }
    let n = traj.header.n_nodes;
    if let Some(bad) = nodes.iter().find(|&&k| k as usize >= n) {
        bail!(
            "node {bad} out of range: the trajectory has {n} nodes (0..{})",
            n.saturating_sub(1)
        );
    }
    if traj.frames.is_empty() {
        bail!("trajectory has no frames to plot");
    }
    let value = |u: [f64; 3]| {
        if component == 3 {
            (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt()
        } else {
            u[component]
        }
    };
    let get = |fr: &crate::model::Frame, k: u32| {
        fr.displacement
            .get(k as usize)
            .copied()
            .unwrap_or([f64::NAN; 3])
    };
    let comp = ["x", "y", "z", "magnitude"][component];
    let series = if nodes.len() <= 6 {
        nodes
            .iter()
            .enumerate()
            .map(|(i, &k)| Series {
                name: format!("node {k}"),
                points: traj
                    .frames
                    .iter()
                    .map(|fr| [fr.time, value(get(fr, k))])
                    .collect(),
                color: PALETTE[i % PALETTE.len()],
                style: Style::Line,
            })
            .collect()
    } else {
        vec![Series {
            name: format!("mean of {} nodes", nodes.len()),
            points: traj
                .frames
                .iter()
                .map(|fr| {
                    [
                        fr.time,
                        nodes.iter().map(|&k| value(get(fr, k))).sum::<f64>() / nodes.len() as f64,
                    ]
                })
                .collect(),
            color: PALETTE[0],
            style: Style::Line,
        }]
    };
    Ok(Plot {
        title: format!("displacement {comp}, level {}", traj.header.level),
        x_label: "time [s]".into(),
        y_label: format!("displacement {comp} [m]"),
        series,
        log_x: false,
        log_y: false,
        width,
        height,
    })
}

/// Natural frequencies as a stem plot over mode number.
pub fn spectrum_from_hz(freqs_hz: &[f64], title: &str, width: u32, height: u32) -> Result<Plot> {
    if freqs_hz.is_empty() {
        bail!("no frequencies to plot");
    }
    Ok(Plot {
        title: title.into(),
        x_label: "mode number".into(),
        y_label: "frequency [Hz]".into(),
        series: vec![Series {
            name: "modes".into(),
            points: freqs_hz
                .iter()
                .enumerate()
                .map(|(i, f)| [(i + 1) as f64, *f])
                .collect(),
            color: PALETTE[0],
            style: Style::Stems,
        }],
        log_x: false,
        log_y: false,
        width,
        height,
    })
}

pub fn spectrum(modes: &Modes, width: u32, height: u32) -> Result<Plot> {
    spectrum_from_hz(
        &modes.frequencies_hz(),
        &format!("spectrum, level {}", modes.level),
        width,
        height,
    )
}

/// A whitespace- or comma-separated numeric table with a header row.
#[derive(Debug, Clone, PartialEq)]
pub struct Table {
    pub columns: Vec<String>,
    pub rows: Vec<Vec<f64>>,
}

/// Parse a table (lines starting with '#' are comments). `source` names
/// the input in errors.
pub fn parse_table(text: &str, source: &str) -> Result<Table> {
    parse_table_columns(text, source, &[])
}

/// [`parse_table`] keeping only the named columns, in the order given (the
/// first is x); the other cells may be text. Empty `keep`: every column.
pub fn parse_table_columns(text: &str, source: &str, keep: &[String]) -> Result<Table> {
    let mut lines = text
        .lines()
        .enumerate()
        .filter(|(_, l)| !l.trim().is_empty() && !l.trim_start().starts_with('#'));
    let split = |l: &str| -> Vec<String> {
        l.split([',', '\t', ' '])
            .filter(|s| !s.is_empty())
            .map(|s| s.trim().to_string())
            .collect()
    };
    let Some((_, head)) = lines.next() else {
        bail!("{source}: empty table (expected a header row and numeric rows)")
    };
    let all = split(head);
    let picked: Vec<usize> = if keep.is_empty() {
        (0..all.len()).collect()
    } else {
        keep.iter()
            .map(|k| {
                all.iter().position(|c| c == k).ok_or_else(|| {
                    anyhow::anyhow!(
                        "{source}: no column {k:?} (the header has {})",
                        all.join(", ")
                    )
                })
            })
            .collect::<Result<_>>()?
    };
    let columns: Vec<String> = picked.iter().map(|&c| all[c].clone()).collect();
    if columns.len() < 2 {
        bail!(
            "{source}: header has {} column(s); expected at least 2 (x and one y)",
            columns.len()
        );
    }
    let mut rows = Vec::new();
    for (i, l) in lines {
        let cells = split(l);
        if cells.len() != all.len() {
            bail!(
                "{source}: line {}: {} values, expected {} (one per header column)",
                i + 1,
                cells.len(),
                all.len()
            );
        }
        let row = picked
            .iter()
            .map(|&k| &cells[k])
            .map(|c| {
                c.parse::<f64>()
                    .map_err(|_| anyhow::anyhow!("{source}: line {}: {c:?} is not a number", i + 1))
            })
            .collect::<Result<Vec<f64>>>()?;
        rows.push(row);
    }
    if rows.is_empty() {
        bail!("{source}: table has a header but no rows");
    }
    Ok(Table { columns, rows })
}

/// Convergence plot: the first column (e.g. voxel size) against each other
/// column (errors), log-log.
pub fn convergence(table: &Table, width: u32, height: u32) -> Result<Plot> {
    let series = (1..table.columns.len())
        .map(|c| Series {
            name: table.columns[c].clone(),
            points: table.rows.iter().map(|r| [r[0], r[c]]).collect(),
            color: PALETTE[(c - 1) % PALETTE.len()],
            style: Style::LinePoints,
        })
        .collect();
    Ok(Plot {
        title: "convergence".into(),
        x_label: table.columns[0].clone(),
        y_label: "error".into(),
        series,
        log_x: true,
        log_y: true,
        width,
        height,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice_and_cover() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        let t = nice_ticks(-0.03, 0.07, 5);
        let want = [-0.02, 0.0, 0.02, 0.04, 0.06];
        assert_eq!(t.len(), want.len());
        assert!(
            t.iter().zip(want).all(|(a, b)| (a - b).abs() < 1e-12),
            "{t:?}"
        );
        assert_eq!(tick_label(0.25), "0.25");
        assert_eq!(tick_label(120000.0), "1.2e5");
        assert_eq!(tick_label(2e-5), "2e-5");
    }

    fn sample_plot(style: Style, log: bool) -> Plot {
        Plot {
            title: "test".into(),
            x_label: "time [s]".into(),
            y_label: "y [m]".into(),
            series: vec![
                Series {
                    name: "a".into(),
                    points: (1..50)
                        .map(|i| [i as f64 * 0.01, (i as f64).sqrt()])
                        .collect(),
                    color: PALETTE[0],
                    style,
                },
                Series {
                    name: "b".into(),
                    points: (1..50)
                        .map(|i| [i as f64 * 0.01, 1.0 + (i as f64 * 0.2).sin().abs()])
                        .collect(),
                    color: PALETTE[1],
                    style,
                },
            ],
            log_x: log,
            log_y: log,
            width: 320,
            height: 240,
        }
    }

    #[test]
    fn plot_draws_series_colours_and_is_deterministic() {
        for (style, log) in [
            (Style::Line, false),
            (Style::Stems, false),
            (Style::LinePoints, true),
        ] {
            let p = sample_plot(style, log);
            let img = render(&p).unwrap();
            assert_eq!(img, render(&p).unwrap());
            let near =
                |c: [u8; 3], t: [u8; 3]| (0..3).all(|k| (c[k] as i32 - t[k] as i32).abs() < 40);
            assert!(img.pixels.iter().filter(|c| near(**c, PALETTE[0])).count() > 30);
            assert!(img.pixels.iter().filter(|c| near(**c, PALETTE[1])).count() > 30);
            assert!(img.pixels.contains(&[0, 0, 0]), "axes and text");
        }
    }

    #[test]
    fn the_legend_takes_the_emptiest_corner() {
        // Both series lie in the right half, at the top and at the bottom:
        // the legend goes to the top left, the first empty corner.
        let mut p = sample_plot(Style::Line, false);
        p.series[0].points = (0..20).map(|i| [0.6 + 0.02 * i as f64, 10.0]).collect();
        p.series[1].points = (0..20).map(|i| [0.6 + 0.02 * i as f64, 0.0]).collect();
        p.series[1].points.push([0.0, 5.0]);
        let img = render(&p).unwrap();
        let (w, h) = (img.width as usize, img.height as usize);
        // Series a's colour in the left half can only be its legend swatch.
        let rows: Vec<usize> = (0..h)
            .filter(|&y| (0..w / 2).any(|x| img.pixels[y * w + x] == PALETTE[0]))
            .collect();
        assert!(!rows.is_empty(), "no legend swatch in the left half");
        assert!(rows.iter().all(|&y| y < h / 3), "{rows:?}");
    }

    #[test]
    fn a_legend_with_no_empty_corner_sits_above_the_data() {
        // Flat curves along the top and the bottom fill every corner: the
        // y axis gets headroom and the top curve stays whole under the
        // legend (the chair's energy total ran under it).
        let mut p = sample_plot(Style::Line, false);
        p.series[0].points = (0..=50).map(|i| [0.02 * i as f64, 10.0]).collect();
        p.series[1].points = (0..=50).map(|i| [0.02 * i as f64, 0.0]).collect();
        let img = render(&p).unwrap();
        let (w, h) = (img.width as usize, img.height as usize);
        let near = |c: [u8; 3], t: [u8; 3]| (0..3).all(|k| (c[k] as i32 - t[k] as i32).abs() < 90);
        // Both curves span the same x range below the legend's rows.
        let legend_rows = h / 3;
        let columns = |colour: [u8; 3]| -> Vec<usize> {
            (0..w)
                .filter(|&x| (legend_rows / 4..h).any(|y| near(img.pixels[y * w + x], colour)))
                .collect()
        };
        let (a, b) = (columns(PALETTE[0]), columns(PALETTE[1]));
        assert!(b.len() > w / 2, "{b:?}");
        assert_eq!(a, b);
    }

    #[test]
    fn short_log_axes_get_two_and_five_ticks() {
        let a = Axis {
            lo: -3.0,
            hi: -1.0,
            log: true,
        };
        let labels: Vec<String> = a.ticks(6).into_iter().map(|t| t.1).collect();
        assert_eq!(
            labels,
            ["1e-3", "2e-3", "5e-3", "1e-2", "2e-2", "5e-2", "1e-1"]
        );
        let wide = Axis {
            lo: -6.0,
            hi: 0.0,
            log: true,
        };
        assert_eq!(wide.ticks(6).len(), 7);
    }

    #[test]
    fn bad_plots_are_errors() {
        let mut p = sample_plot(Style::Line, false);
        p.width = 10;
        assert!(render(&p).is_err());
        let mut p = sample_plot(Style::Line, true);
        for s in &mut p.series {
            for q in &mut s.points {
                q[1] = -1.0;
            }
        }
        assert!(render(&p).unwrap_err().to_string().contains("positive"));
        assert!(spectrum_from_hz(&[], "x", 300, 200).is_err());
    }

    #[test]
    fn table_parsing() {
        let t = parse_table("# c\nh, e1, e2\n1 0.1 0.2\n0.5,0.025,0.1\n", "t.csv").unwrap();
        assert_eq!(t.columns, vec!["h", "e1", "e2"]);
        assert_eq!(t.rows[1], vec![0.5, 0.025, 0.1]);
        assert!(parse_table("h e\n1 x\n", "t")
            .unwrap_err()
            .to_string()
            .contains("line 2"));
        assert!(parse_table("h e\n1 2 3\n", "t").is_err());
        assert!(parse_table("", "t").is_err());
        // Chosen columns of a table with text cells (vx-compare --table).
        let text = "candidate level max_rel_l2\nconv_s8 8 0.26\nconv_s4 4 0.12\n";
        assert!(parse_table(text, "t").is_err());
        let keep = ["level".to_string(), "max_rel_l2".to_string()];
        let t = parse_table_columns(text, "t", &keep).unwrap();
        assert_eq!(t.columns, keep);
        assert_eq!(t.rows, vec![vec![8.0, 0.26], vec![4.0, 0.12]]);
        let err = parse_table_columns(text, "t", &["size".to_string(), "level".to_string()]);
        assert!(err.unwrap_err().to_string().contains("no column \"size\""));
        let img = render(&convergence(&t, 300, 200).unwrap()).unwrap();
        assert_eq!(img.width, 300);
    }
}
