//! Rendering of (deformed) voxel meshes: wireframe, shaded surface and
//! curvilinear volume ray casting, coloured by a per-element field with the
//! paper's green-to-red map (section 4, Figs. 2-4). Pure: images are made
//! in memory; `crate::io::image_out` writes them.
//!
//! Pipeline per frame: deformed node positions -> [`Camera`] -> one of the
//! mode renderers into a [`raster::Canvas`] -> markers, legend -> [`Image`].
//! Frames are rendered in parallel (rayon), each frame's pixels by a fixed
//! sequence of operations, so the output does not depend on the thread count.

pub mod camera;
pub mod colormap;
pub mod font;
pub mod raster;
pub mod sequence;
pub mod surface;
pub mod volume;
pub mod wireframe;

use crate::advice::{Failure, Setting};
use anyhow::{bail, Result};
use rayon::prelude::*;

use crate::geom::hex;
use crate::model::Level;
pub use camera::{BBox, Camera, CameraSpec};
pub use colormap::{ColorMap, Range};
use raster::{to_f32, Canvas, ScreenVert};

/// An 8-bit RGB image, rows top to bottom.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct Image {
    pub width: u32,
    pub height: u32,
    pub pixels: Vec<[u8; 3]>,
}

impl Image {
    pub fn get(&self, x: u32, y: u32) -> [u8; 3] {
        self.pixels[(y * self.width + x) as usize]
    }
}

/// Rendering mode.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Mode {
    Wireframe,
    Surface,
    Volume,
}

/// Everything that selects how frames look (not what they show).
#[derive(Debug, Clone, PartialEq)]
pub struct RenderOptions {
    pub mode: Mode,
    pub camera: CameraSpec,
    pub background: [u8; 3],
    pub colormap: ColorMap,
    /// Colour of an uncoloured body (no field).
    pub base_color: [u8; 3],
    /// Surface: interpolate node normals instead of flat faces.
    pub smooth_normals: bool,
    /// Wireframe: only the edges of boundary faces (else every hex edge).
    pub boundary_edges_only: bool,
    /// Wireframe: how strongly far lines fade to the background, in [0, 1].
    pub depth_cue: f64,
    /// Fixed nodes blue, loaded nodes yellow.
    pub markers: bool,
    /// A ground plane under the whole trajectory's bounding box.
    pub ground: bool,
    /// The body's shadow on the ground (from a light above).
    pub shadow: bool,
    /// Colour bar legend (when a field is shown).
    pub legend: bool,
    /// Time label in the corner.
    pub time_label: bool,
    /// The frames are static solutions: labelled so, not with a time.
    pub static_solution: bool,
    pub volume: volume::VolumeOptions,
}

impl Default for RenderOptions {
    fn default() -> Self {
        RenderOptions {
            mode: Mode::Surface,
            camera: CameraSpec::default(),
            background: [24, 26, 32],
            colormap: ColorMap::default(),
            base_color: [214, 180, 160],
            smooth_normals: false,
            boundary_edges_only: false,
            depth_cue: 0.6,
            markers: true,
            ground: false,
            shadow: false,
            legend: true,
            time_label: true,
            static_solution: false,
            volume: volume::VolumeOptions::default(),
        }
    }
}

/// The scalar shown on the body, one value per element.
#[derive(Debug, Clone, PartialEq)]
pub struct FieldInfo {
    /// Label for the legend, e.g. "von Mises stress".
    pub name: String,
    /// Units for the legend, e.g. "Pa".
    pub units: String,
}

/// What one frame shows.
#[derive(Debug, Clone, Copy, Default)]
pub struct FrameInput<'a> {
    /// Displacement per node (None: the rest shape).
    pub displacement: Option<&'a [[f64; 3]]>,
    /// Per-element field values (None: uncoloured).
    pub values: Option<&'a [f64]>,
    /// Maximum of the colour map for this frame (see [`Range`]).
    pub max: f64,
    /// Minimum of the colour map (0 for stress and displacement, the
    /// field's minimum for intensity).
    pub min: f64,
    /// Some value lies above `max` (the legend then reads "≥ max").
    pub clipped: bool,
    /// Frame time, s (for the label).
    pub time: Option<f64>,
}

/// Mesh facts the renderers need, computed once per level.
#[derive(Debug, Clone)]
pub struct Topology {
    /// Boundary faces: (element, face 0..6), face = 2*axis + (0: -, 1: +).
    pub faces: Vec<(u32, u8)>,
    /// Boundary face corners (node indices), counter-clockwise seen from
    /// outside.
    pub face_nodes: Vec<[u32; 4]>,
    /// Face-adjacent element per element and face (`NONE` when empty).
    pub neighbours: Vec<[u32; 6]>,
    /// Unique hex edges (sorted node pairs), in sorted order.
    pub edges: Vec<[u32; 2]>,
    /// Unique edges of boundary faces, sorted.
    pub boundary_edges: Vec<[u32; 2]>,
    /// Elements touching each node (CSR: offsets, indices).
    pub node_elem_offsets: Vec<u32>,
    pub node_elems: Vec<u32>,
}

pub const NONE: u32 = u32::MAX;

impl Topology {
    /// Check the level and derive faces, neighbours and edges.
    pub fn new(level: &Level) -> Result<Topology> {
        let n_nodes = level.nodes.len();
        let n_el = level.elements.len();
        if n_el == 0 {
            bail!("level {}: no elements to render", level.scale);
        }
        if level.voxels.len() != n_el {
            bail!(
                "level {}: {} voxels but {} elements (expected one voxel per element)",
                level.scale,
                level.voxels.len(),
                n_el
            );
        }
        for (e, el) in level.elements.iter().enumerate() {
            if let Some(&n) = el.iter().find(|&&n| n as usize >= n_nodes) {
                bail!(
                    "level {}: element {e} refers to node {n} but there are {n_nodes} nodes",
                    level.scale
                );
            }
        }
        for &n in level.fixed_nodes.iter().chain(level.loaded_nodes.iter()) {
            if n as usize >= n_nodes {
                bail!(
                    "level {}: node set refers to node {n} but there are {n_nodes} nodes",
                    level.scale
                );
            }
        }
        // Dense occupancy over the voxels' own bounding box.
        let mut lo = [i32::MAX; 3];
        let mut hi = [i32::MIN; 3];
        for v in &level.voxels {
            for a in 0..3 {
                lo[a] = lo[a].min(v[a]);
                hi[a] = hi[a].max(v[a]);
            }
        }
        let dims: Vec<usize> = (0..3).map(|a| (hi[a] - lo[a] + 1) as usize).collect();
        let cells = dims[0]
            .checked_mul(dims[1])
            .and_then(|v| v.checked_mul(dims[2]));
        let cells = match cells {
            Some(c) if c <= 1 << 31 => c,
            _ => bail!(
                "level {}: voxel index range too large ({dims:?})",
                level.scale
            ),
        };
        let idx = |v: [i32; 3]| -> Option<usize> {
            let mut r = 0usize;
            for a in (0..3).rev() {
                if v[a] < lo[a] || v[a] > hi[a] {
                    return None;
                }
                r = r * dims[a] + (v[a] - lo[a]) as usize;
            }
            Some(r)
        };
        let mut grid = vec![NONE; cells];
        for (e, v) in level.voxels.iter().enumerate() {
            if let Some(i) = idx(*v) {
                if grid[i] != NONE {
                    bail!("level {}: voxel {v:?} appears twice", level.scale);
                }
                grid[i] = e as u32;
            }
        }
        let mut neighbours = vec![[NONE; 6]; n_el];
        let mut faces = Vec::new();
        let mut face_nodes = Vec::new();
        for (e, v) in level.voxels.iter().enumerate() {
            for f in 0..6 {
                let mut w = *v;
                w[f / 2] += if f % 2 == 0 { -1 } else { 1 };
                let nb = idx(w).map(|i| grid[i]).unwrap_or(NONE);
                neighbours[e][f] = nb;
                if nb == NONE {
                    faces.push((e as u32, f as u8));
                    let el = &level.elements[e];
                    face_nodes.push(hex::FACES[f].map(|c| el[c]));
                }
            }
        }
        // A mirrored mesh (a scan's world frame with a reflection) winds
        // every face the other way: reverse the quads so their normals
        // still point outwards.
        let e0 = &level.elements[0];
        let p = |c: usize| level.nodes[e0[c] as usize];
        let d = |c: usize| camera::sub(p(c), p(0));
        if camera::dot(camera::cross(d(1), d(3)), d(4)) < 0.0 {
            for q in face_nodes.iter_mut() {
                q.swap(1, 3);
            }
        }
        let sorted_edges = |pairs: &mut Vec<[u32; 2]>| {
            pairs.sort_unstable();
            pairs.dedup();
        };
        let mut edges: Vec<[u32; 2]> = level
            .elements
            .iter()
            .flat_map(|el| {
                hex::EDGES
                    .iter()
                    .map(move |&[a, b]| [el[a].min(el[b]), el[a].max(el[b])])
            })
            .collect();
        sorted_edges(&mut edges);
        let mut boundary_edges: Vec<[u32; 2]> = face_nodes
            .iter()
            .flat_map(|q| (0..4).map(move |k| [q[k].min(q[(k + 1) % 4]), q[k].max(q[(k + 1) % 4])]))
            .collect();
        sorted_edges(&mut boundary_edges);
        let mut counts = vec![0u32; n_nodes + 1];
        for el in &level.elements {
            for &n in el {
                counts[n as usize + 1] += 1;
            }
        }
        for i in 0..n_nodes {
            counts[i + 1] += counts[i];
        }
        let mut fill = counts.clone();
        let mut node_elems = vec![0u32; counts[n_nodes] as usize];
        for (e, el) in level.elements.iter().enumerate() {
            for &n in el {
                node_elems[fill[n as usize] as usize] = e as u32;
                fill[n as usize] += 1;
            }
        }
        Ok(Topology {
            faces,
            face_nodes,
            neighbours,
            edges,
            boundary_edges,
            node_elem_offsets: counts,
            node_elems,
        })
    }

    /// Average of the adjacent elements' values at each node.
    pub fn node_average(&self, values: &[f64]) -> Vec<f64> {
        (0..self.node_elem_offsets.len() - 1)
            .map(|n| {
                let (a, b) = (
                    self.node_elem_offsets[n] as usize,
                    self.node_elem_offsets[n + 1] as usize,
                );
                if a == b {
                    return 0.0;
                }
                self.node_elems[a..b]
                    .iter()
                    .map(|&e| values[e as usize])
                    .sum::<f64>()
                    / (b - a) as f64
            })
            .collect()
    }
}

/// Deformed node positions.
pub fn deformed(level: &Level, displacement: Option<&[[f64; 3]]>) -> Vec<[f64; 3]> {
    match displacement {
        Some(u) => level
            .nodes
            .iter()
            .zip(u)
            .map(|(p, d)| camera::add(*p, *d))
            .collect(),
        None => level.nodes.clone(),
    }
}

/// `level` and a displacement map in world coordinates: nodes through
/// `world` (grid frame to world, [`crate::geom::affine::world_from_grid`]),
/// and the linear part that turns a frame's displacements.
pub fn world_level(level: &Level, world: &crate::geom::affine::Affine) -> (Level, [[f64; 3]; 3]) {
    let lin: [[f64; 3]; 3] = std::array::from_fn(|r| std::array::from_fn(|c| world[r][c]));
    let mut out = level.clone();
    for p in out.nodes.iter_mut() {
        *p = crate::geom::affine::apply(world, *p);
    }
    (out, lin)
}

/// Bounding box of the body over every frame (for the camera fit and the
/// ground plane).
pub fn trajectory_bbox<'a>(
    level: &Level,
    displacements: impl IntoIterator<Item = Option<&'a [[f64; 3]]>>,
) -> BBox {
    let mut b = camera::bbox_empty();
    let mut any = false;
    for d in displacements {
        any = true;
        for p in deformed(level, d) {
            camera::bbox_add(&mut b, p);
        }
    }
    if !any {
        for p in &level.nodes {
            camera::bbox_add(&mut b, *p);
        }
    }
    b
}

/// Check that a frame fits the level (lengths of displacement and field).
pub fn check_frame(level: &Level, frame: &FrameInput) -> Result<()> {
    if let Some(u) = frame.displacement {
        if u.len() != level.nodes.len() {
            bail!(Failure::new(format!(
                "frame has {} node displacements but level {} has {} nodes (render the trajectory's own level with ",
                u.len(),
                level.scale,
                level.nodes.len()
            ))
            .setting(Setting::Field("level"))
            .text(")"));
        }
    }
    if let Some(v) = frame.values {
        if v.len() != level.elements.len() {
            bail!(
                "frame has {} element values but level {} has {} elements",
                v.len(),
                level.scale,
                level.elements.len()
            );
        }
    }
    Ok(())
}

/// Everything fixed across the frames of one rendering job.
pub struct Renderer<'a> {
    pub level: &'a Level,
    pub topo: Topology,
    pub camera: Camera,
    pub options: RenderOptions,
    pub field: Option<FieldInfo>,
    /// Bounding box of the whole trajectory (ground plane height).
    pub bbox: BBox,
}

impl<'a> Renderer<'a> {
    pub fn new(
        level: &'a Level,
        options: RenderOptions,
        field: Option<FieldInfo>,
        bbox: BBox,
    ) -> Result<Self> {
        let topo = Topology::new(level)?;
        let margin = match (&field, options.legend) {
            (Some(f), true) => legend_width(options.camera.height as usize, f) as u32,
            _ => 0,
        };
        let camera = Camera::with_margin(&options.camera, &bbox, margin)?;
        options.volume.validate()?;
        if !(0.0..=1.0).contains(&options.depth_cue) {
            bail!(
                "wireframe depth cue must be in [0, 1], found {}",
                options.depth_cue
            );
        }
        Ok(Renderer {
            level,
            topo,
            camera,
            options,
            field,
            bbox,
        })
    }

    /// Render one frame.
    pub fn render(&self, frame: &FrameInput) -> Result<Image> {
        check_frame(self.level, frame)?;
        let pos = deformed(self.level, frame.displacement);
        let (w, h) = (self.camera.width as usize, self.camera.height as usize);
        let mut canvas = Canvas::new(w, h, self.options.background);
        if self.options.ground {
            surface::draw_ground(&mut canvas, self, &pos);
        }
        match self.options.mode {
            Mode::Surface => surface::draw(&mut canvas, self, &pos, frame),
            Mode::Wireframe => wireframe::draw(&mut canvas, self, &pos, frame),
            Mode::Volume => volume::draw(&mut canvas, self, &pos, frame),
        }
        if self.options.markers {
            self.draw_markers(&mut canvas, &pos);
        }
        if self.options.legend && frame.values.is_some() {
            self.draw_legend(&mut canvas, frame);
        }
        if self.options.time_label {
            if let Some(t) = frame.time {
                let s = text_scale(h);
                let c = text_color(self.options.background);
                let label = if self.options.static_solution {
                    "static solution".to_string()
                } else {
                    format!("t = {}", format_si(t, "s"))
                };
                canvas.text(&label, 6 * s as i64, 6 * s as i64, s, false, c);
            }
        }
        Ok(canvas.to_image())
    }

    /// Render frames in parallel, in order.
    pub fn render_all(&self, frames: &[FrameInput]) -> Result<Vec<Image>> {
        frames.par_iter().map(|f| self.render(f)).collect()
    }

    /// Marker radius in pixels.
    fn marker_radius(&self) -> f64 {
        (self.camera.height as f64 / 160.0).max(1.5)
    }

    fn draw_markers(&self, canvas: &mut Canvas, pos: &[[f64; 3]]) {
        let tol = if self.options.mode == Mode::Wireframe {
            f32::INFINITY
        } else {
            // A node on the visible surface is within a voxel of the depth.
            (0.75 * self.level.voxel_size.iter().cloned().fold(0.0, f64::max)) as f32
        };
        let r = self.marker_radius();
        for (set, color) in [
            (&self.level.fixed_nodes, [40u8, 90, 255]),
            (&self.level.loaded_nodes, [255, 220, 0]),
        ] {
            for &n in set.iter() {
                let p = ScreenVert::from(self.camera.project(pos[n as usize]));
                canvas.disc(p, r, tol, to_f32(color));
            }
        }
    }

    fn draw_legend(&self, canvas: &mut Canvas, frame: &FrameInput) {
        let (w, h) = (canvas.width as i64, canvas.height as i64);
        let s = text_scale(h as usize) as i64;
        let units = self.field.as_ref().map(|f| f.units.as_str()).unwrap_or("");
        let (min, max) = (frame.min, frame.max);
        // Values above the top of the map are drawn in its top colour: say so.
        let top = if frame.clipped {
            format!(">= {}", format_si(max, units))
        } else {
            format_si(max, units)
        };
        let labels = [
            top,
            format_si(0.5 * (min + max), units),
            format_si(min, units),
        ];
        let label_w = labels
            .iter()
            .map(|l| font::text_size(l, s as usize).0 as i64)
            .max()
            .unwrap_or(0);
        let bar_w = 5 * s;
        let bar_h = (h / 2).max(16);
        let x0 = w - label_w - bar_w - 10 * s;
        let y0 = (h - bar_h) / 2;
        let tc = text_color(self.options.background);
        let cm = self.options.colormap;
        for y in 0..bar_h {
            let ratio = 1.0 - y as f64 / (bar_h - 1).max(1) as f64;
            let c = to_f32(cm.color(ratio, 1.0));
            canvas.rect(x0, y0 + y, bar_w, 1, c);
        }
        let gh = font::GLYPH_H as i64 * s;
        for (k, l) in labels.iter().enumerate() {
            let y = y0 + k as i64 * (bar_h - 1) / 2 - gh / 2;
            canvas.text(l, x0 + bar_w + 3 * s, y, s as usize, false, tc);
            // Ticks left of the bar, a gap of 2 s from it.
            canvas.rect(
                x0 - 4 * s,
                y0 + k as i64 * (bar_h - 1) / 2,
                2 * s,
                s.max(1),
                tc,
            );
        }
        if let Some(f) = &self.field {
            // Centred over the bar, inside the margin and off the edge.
            let (tw, _) = font::text_size(&f.name, s as usize);
            let margin_left = w - legend_width(h as usize, f) as i64;
            let tx = (x0 + bar_w / 2 - tw as i64 / 2)
                .min(w - tw as i64 - 2 * s)
                .max(margin_left);
            // Above the top label (centred on the bar's top), not on it.
            canvas.text(&f.name, tx, y0 - gh / 2 - gh - 3 * s, s as usize, false, tc);
        }
    }
}

/// Width of the colour bar's margin: the bar, its ticks and the widest
/// label any value can give (a sign, four digits, a prefix and the units,
/// after ">= "), or the field's name above it, whichever is wider.
fn legend_width(height: usize, field: &FieldInfo) -> usize {
    let s = text_scale(height);
    let widest = format!(">= -888.8 m{}", field.units);
    let labels = font::text_size(&widest, s).0 + 5 * s + 13 * s;
    let title = font::text_size(&field.name, s).0 + 4 * s;
    labels.max(title)
}

/// Threads of the global pool (frames are rendered this many at a time).
pub fn worker_threads() -> usize {
    rayon::current_num_threads()
}

/// Integer text scale for an image height.
pub fn text_scale(height: usize) -> usize {
    (height / 256).max(1)
}

/// Black or white, whichever contrasts with the background.
pub fn text_color(bg: [u8; 3]) -> [f32; 3] {
    let l = 0.299 * bg[0] as f32 + 0.587 * bg[1] as f32 + 0.114 * bg[2] as f32;
    if l > 128.0 {
        [0.0; 3]
    } else {
        [1.0; 3]
    }
}

/// A number with 3 significant digits and an SI prefix, e.g. "12.3 kPa".
pub fn format_si(v: f64, units: &str) -> String {
    if !v.is_finite() {
        return format!("{v} {units}").trim().to_string();
    }
    let prefixes = [
        (1e9, "G"),
        (1e6, "M"),
        (1e3, "k"),
        (1.0, ""),
        (1e-3, "m"),
        (1e-6, "u"),
        (1e-9, "n"),
    ];
    let a = v.abs();
    let (f, p) = if a == 0.0 {
        (1.0, "")
    } else {
        prefixes
            .iter()
            .copied()
            .find(|(f, _)| a >= *f * 0.9995)
            .unwrap_or((1e-9, "n"))
    };
    let x = v / f;
    let digits = if x.abs() >= 99.95 {
        0
    } else if x.abs() >= 9.995 {
        1
    } else {
        2
    };
    let s = format!("{x:.digits$}");
    let s = if s.contains('.') {
        s.trim_end_matches('0').trim_end_matches('.').to_string()
    } else {
        s
    };
    if units.is_empty() && p.is_empty() {
        s
    } else {
        format!("{s} {p}{units}")
    }
}

/// Parse a frame selection over `n` frames (0-based indices): "all", or a
/// comma list of `i`, `a-b` (inclusive) and `a-b:step`, e.g. "0,5-9,10-40:5".
/// Indices come out ascending without duplicates.
pub fn parse_frames(sel: &str, n: usize) -> Result<Vec<usize>> {
    if n == 0 {
        bail!("the trajectory has no frames");
    }
    if sel.trim() == "all" {
        return Ok((0..n).collect());
    }
    let bad = |p: &str| {
        anyhow::anyhow!("cannot read {p:?}; expected e.g. \"all\", \"3\", \"0-9\", \"0-40:5\"")
    };
    let mut out = Vec::new();
    for part in sel.split(',').map(str::trim).filter(|p| !p.is_empty()) {
        let (range, step) = match part.split_once(':') {
            Some((r, st)) => (r, st.parse::<usize>().map_err(|_| bad(part))?),
            None => (part, 1),
        };
        if step == 0 {
            bail!("step in {part:?} must be at least 1");
        }
        let (a, b) = match range.split_once('-') {
            Some((a, b)) => (
                a.trim().parse::<usize>().map_err(|_| bad(part))?,
                b.trim().parse::<usize>().map_err(|_| bad(part))?,
            ),
            None => {
                let a = range.trim().parse::<usize>().map_err(|_| bad(part))?;
                (a, a)
            }
        };
        if a > b {
            bail!("range {part:?} runs backwards");
        }
        if b >= n {
            bail!(
                "frame index {b} out of range: the trajectory has {n} frames (0..={})",
                n - 1
            );
        }
        out.extend((a..=b).step_by(step));
    }
    if out.is_empty() {
        bail!("{sel:?} selects no frames");
    }
    out.sort_unstable();
    out.dedup();
    Ok(out)
}

/// Parse "WxH".
pub fn parse_size(s: &str) -> Result<(u32, u32)> {
    let err = || anyhow::anyhow!("expected WxH in pixels, e.g. 512x512, found {s:?}");
    let (w, h) = s.split_once(['x', 'X']).ok_or_else(err)?;
    let (w, h) = (
        w.trim().parse::<u32>().map_err(|_| err())?,
        h.trim().parse::<u32>().map_err(|_| err())?,
    );
    if w == 0 || h == 0 || w > 16384 || h > 16384 {
        bail!("each side must be 1..=16384 pixels, found {s:?}");
    }
    Ok((w, h))
}

/// Parse a colour: "#rrggbb", "rrggbb" or "r,g,b" (0-255).
pub fn parse_color(s: &str) -> Result<[u8; 3]> {
    let err = || anyhow::anyhow!("colour: expected #rrggbb or r,g,b with 0..255, found {s:?}");
    let t = s.trim().trim_start_matches('#');
    if t.contains(',') {
        let v: Vec<u8> = t
            .split(',')
            .map(|c| c.trim().parse::<u8>().map_err(|_| err()))
            .collect::<Result<_>>()?;
        return <[u8; 3]>::try_from(v).map_err(|_| err());
    }
    if t.len() != 6 || !t.chars().all(|c| c.is_ascii_hexdigit()) {
        return Err(err());
    }
    let byte = |i: usize| u8::from_str_radix(&t[i..i + 2], 16).map_err(|_| err());
    Ok([byte(0)?, byte(2)?, byte(4)?])
}

/// Mean displacement magnitude of each element's corners, m.
pub fn element_displacement(level: &Level, displacement: &[[f64; 3]]) -> Vec<f64> {
    level
        .elements
        .iter()
        .map(|el| {
            el.iter()
                .map(|&n| camera::norm(displacement[n as usize]))
                .sum::<f64>()
                / 8.0
        })
        .collect()
}

/// Small meshes for tests, examples and benchmarks.
pub mod testmesh {
    use crate::geom::hex::CORNERS;
    use crate::model::Level;

    /// A solid block of nx x ny x nz cubes of edge h at the origin; fixed
    /// nodes are the bottom (z = 0) layer, loaded nodes the top layer.
    pub fn block(nx: usize, ny: usize, nz: usize, h: f64) -> Level {
        let mut voxels = Vec::new();
        for k in 0..nz {
            for j in 0..ny {
                for i in 0..nx {
                    voxels.push([i as i32, j as i32, k as i32]);
                }
            }
        }
        from_voxels(&voxels, [nx, ny, nz], h)
    }

    /// A solid ellipsoid filling an n x n x (2n) grid (about 1.05 n^3 voxels).
    pub fn ellipsoid(n: usize, h: f64) -> Level {
        let dims = [n, n, 2 * n];
        let mut voxels = Vec::new();
        for k in 0..dims[2] {
            for j in 0..dims[1] {
                for i in 0..dims[0] {
                    let q = |x: usize, d: usize| (x as f64 + 0.5) / d as f64 * 2.0 - 1.0;
                    if q(i, dims[0]).powi(2) + q(j, dims[1]).powi(2) + q(k, dims[2]).powi(2) <= 1.0
                    {
                        voxels.push([i as i32, j as i32, k as i32]);
                    }
                }
            }
        }
        from_voxels(&voxels, dims, h)
    }

    /// A level from voxel indices (sorted by k, j, i) with shared nodes.
    pub fn from_voxels(voxels: &[[i32; 3]], dims: [usize; 3], h: f64) -> Level {
        let (nx, ny) = (dims[0] + 1, dims[1] + 1);
        let mut id = vec![u32::MAX; nx * ny * (dims[2] + 1)];
        let key = |i: i32, j: i32, k: i32| (k as usize * ny + j as usize) * nx + i as usize;
        for v in voxels {
            for c in 0..8 {
                let [di, dj, dk] = CORNERS[c].map(|v| v as i32);
                id[key(v[0] + di, v[1] + dj, v[2] + dk)] = 0;
            }
        }
        let mut nodes = Vec::new();
        let mut node_grid = Vec::new();
        for k in 0..=dims[2] {
            for j in 0..ny {
                for i in 0..nx {
                    let q = key(i as i32, j as i32, k as i32);
                    if id[q] == 0 {
                        id[q] = nodes.len() as u32;
                        nodes.push([i as f64 * h, j as f64 * h, k as f64 * h]);
                        node_grid.push([i as i32, j as i32, k as i32]);
                    }
                }
            }
        }
        let elements = voxels
            .iter()
            .map(|v| {
                let mut el = [0u32; 8];
                for (c, e) in el.iter_mut().enumerate() {
                    let [di, dj, dk] = CORNERS[c].map(|v| v as i32);
                    *e = id[key(v[0] + di, v[1] + dj, v[2] + dk)];
                }
                el
            })
            .collect();
        let ztop = node_grid.iter().map(|g| g[2]).max().unwrap_or(0);
        let fixed_nodes = (0..nodes.len() as u32)
            .filter(|&n| node_grid[n as usize][2] == 0)
            .collect();
        let loaded_nodes = (0..nodes.len() as u32)
            .filter(|&n| node_grid[n as usize][2] == ztop)
            .collect();
        Level {
            scale: 1,
            voxel_size: [h; 3],
            grid_dims: dims,
            voxels: voxels.to_vec(),
            elements,
            intensity: vec![1.0; voxels.len()],
            material: vec![1; voxels.len()],
            nodes,
            node_grid,
            fixed_nodes,
            loaded_nodes,
            load_weights: Vec::new(),
            fraction: Vec::new(),
            maps: Vec::new(),
        }
    }
}

#[cfg(test)]
mod tests;
