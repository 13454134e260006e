//! The multiresolution voxel hierarchy (paper section 3: "each voxel is
//! subdivided into micro-voxels using mip-mapping, resulting in
//! multiresolution voxel meshes"; Table 1).
//!
//! From a labelled scan, each level s (voxel size = s scan voxels) is built
//! as follows:
//! 1. the scan mask is reduced to its largest face-connected component
//!    (unless `keep_all`): pieces joined only by an edge or a corner, or not
//!    at all, would make the stiffness matrix singular;
//! 2. a coarse voxel is occupied when at least `fill` of the s^3 scan voxels
//!    it covers are occupied (scan voxels outside the volume count as empty);
//!    it keeps the mean intensity and the majority class label of the object
//!    voxels it covers;
//! 3. the level is again reduced to its largest face-connected component;
//! 4. voxels are listed in increasing (k, j, i) (z slowest), nodes (the
//!    voxel corners, each shared corner once) in increasing (k, j, i) of
//!    their lattice index, elements in VTK_HEXAHEDRON corner order;
//! 5. fixed and loaded node sets come from [`Selector`]s in physical
//!    coordinates, applied identically at every level;
//! 6. every level gets a [`LevelMap`] into each coarser level: per fine node
//!    the containing coarse element and trilinear local coordinates.

use std::fmt;
use std::str::FromStr;

use crate::advice::{Failure, Setting};
use anyhow::{anyhow, bail, Result};
use rayon::prelude::*;

use crate::model::{Hierarchy, Labels, Level, LevelMap};

pub use crate::model::VTK_HEX_CORNERS;

/// Default levels: the paper's voxel sizes 1, 2, 4, 8, 16.
pub const DEFAULT_SCALES: [u32; 5] = [1, 2, 4, 8, 16];

/// Default fixed set: the lowest points of the object along its principal
/// axis (on the muscle phantom: 3, 4, 6, 13, 44 nodes at levels 16..1,
/// close to the paper's Table 1: 4, 4, 9, 11, 31).
pub const DEFAULT_FIXED: &str = "bottom:long:0.1mm";
/// Default loaded set: the highest points of the object along its principal
/// axis (muscle phantom: 2, 3, 6, 11, 25; Table 1: 4, 4, 4, 9, 22).
pub const DEFAULT_LOADED: &str = "top:long:0.1mm";

// ---------------------------------------------------------------------------
// Selectors

/// Comparison of a half-space selector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Cmp {
    Lt,
    Le,
    Gt,
    Ge,
}

/// Axis of an end selector.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum EndAxis {
    /// x, y or z.
    Grid(usize),
    /// The axis along which the scan object is longest.
    Long,
}

/// A node-set selector in world coordinates (metres): the labels' affine
/// applied to the grid frame, which is the grid frame itself for a scan
/// without an orientation.
///
/// Syntax (lengths in metres, or with a `mm` suffix):
/// - `none`: the empty set (allowed to be empty);
/// - `z<0.004`, `x>=12mm` (also `<=`, `>`): a half-space;
/// - `box:X0,Y0,Z0,X1,Y1,Z1`: an axis-aligned box, bounds inclusive;
/// - `bottom:AXIS:D` / `top:AXIS:D` with AXIS one of x, y, z, long: the
///   nodes within D of the level's lowest / highest node along AXIS (the
///   end of the object as that level represents it; `long` is the scan
///   object's principal axis, the same direction at every level);
/// - `A&B`: nodes selected by both A and B.
#[derive(Debug, Clone, PartialEq)]
pub enum Selector {
    None,
    HalfSpace {
        axis: usize,
        cmp: Cmp,
        value: f64,
    },
    Box {
        min: [f64; 3],
        max: [f64; 3],
    },
    End {
        axis: EndAxis,
        top: bool,
        depth: f64,
    },
    And(Vec<Selector>),
}

fn parse_length(s: &str) -> Result<f64> {
    let t = s.trim();
    let (num, scale) = match t.strip_suffix("mm") {
        Some(n) => (n, 1e-3),
        None => (t.strip_suffix('m').unwrap_or(t), 1.0),
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| anyhow!("expected a length such as 0.004 or 4mm, found {t:?}"))?;
    if !v.is_finite() {
        bail!("expected a finite length, found {t:?}");
    }
    Ok(v * scale)
}

fn parse_axis(s: &str) -> Option<usize> {
    match s.trim() {
        "x" | "X" => Some(0),
        "y" | "Y" => Some(1),
        "z" | "Z" => Some(2),
        _ => None,
    }
}

impl FromStr for Selector {
    type Err = anyhow::Error;

    fn from_str(s: &str) -> Result<Self> {
        let s = s.trim();
        if s.contains('&') {
            let parts = s
                .split('&')
                .map(Selector::from_str)
                .collect::<Result<Vec<_>>>()?;
            if parts.iter().any(|p| matches!(p, Selector::None)) {
                bail!("selector {s:?}: \"none\" cannot be combined with &");
            }
            return Ok(Selector::And(parts));
        }
        if s == "none" {
            return Ok(Selector::None);
        }
        if let Some(rest) = s.strip_prefix("box:") {
            let v = rest
                .split(',')
                .map(parse_length)
                .collect::<Result<Vec<_>>>()
                .map_err(|e| anyhow!("selector {s:?}: {e}"))?;
            if v.len() != 6 {
                bail!(
                    "selector {s:?}: a box needs 6 numbers X0,Y0,Z0,X1,Y1,Z1, found {}",
                    v.len()
                );
            }
            let min = [v[0].min(v[3]), v[1].min(v[4]), v[2].min(v[5])];
            let max = [v[0].max(v[3]), v[1].max(v[4]), v[2].max(v[5])];
            return Ok(Selector::Box { min, max });
        }
        for (prefix, top) in [("bottom:", false), ("top:", true)] {
            if let Some(rest) = s.strip_prefix(prefix) {
                let (axis, depth) = rest.split_once(':').ok_or_else(|| {
                    anyhow!("selector {s:?}: expected {prefix}AXIS:DEPTH, e.g. {prefix}z:1mm")
                })?;
                let axis = match axis.trim() {
                    "long" => EndAxis::Long,
                    a => EndAxis::Grid(parse_axis(a).ok_or_else(|| {
                        anyhow!("selector {s:?}: axis must be x, y, z or long, found {a:?}")
                    })?),
                };
                let depth = parse_length(depth).map_err(|e| anyhow!("selector {s:?}: {e}"))?;
                if depth < 0.0 {
                    bail!("selector {s:?}: depth must not be negative");
                }
                return Ok(Selector::End { axis, top, depth });
            }
        }
        for (op, cmp) in [
            ("<=", Cmp::Le),
            (">=", Cmp::Ge),
            ("<", Cmp::Lt),
            (">", Cmp::Gt),
        ] {
            if let Some((a, v)) = s.split_once(op) {
                let axis = parse_axis(a).ok_or_else(|| {
                    anyhow!(
                        "selector {s:?}: expected x, y or z before {op}, found {:?}",
                        a.trim()
                    )
                })?;
                let value = parse_length(v).map_err(|e| anyhow!("selector {s:?}: {e}"))?;
                return Ok(Selector::HalfSpace { axis, cmp, value });
            }
        }
        bail!(
            "selector {s:?}: expected none, a half-space like z<0.004, box:X0,Y0,Z0,X1,Y1,Z1, \
             bottom:AXIS:DEPTH or top:AXIS:DEPTH"
        )
    }
}

impl fmt::Display for Selector {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        const AX: [&str; 3] = ["x", "y", "z"];
        match self {
            Selector::None => write!(f, "none"),
            Selector::HalfSpace { axis, cmp, value } => {
                let op = match cmp {
                    Cmp::Lt => "<",
                    Cmp::Le => "<=",
                    Cmp::Gt => ">",
                    Cmp::Ge => ">=",
                };
                write!(f, "{}{op}{value}", AX[*axis])
            }
            Selector::Box { min, max } => {
                write!(
                    f,
                    "box:{},{},{},{},{},{}",
                    min[0], min[1], min[2], max[0], max[1], max[2]
                )
            }
            Selector::End { axis, top, depth } => {
                let a = match axis {
                    EndAxis::Grid(a) => AX[*a],
                    EndAxis::Long => "long",
                };
                write!(f, "{}:{a}:{depth}", if *top { "top" } else { "bottom" })
            }
            Selector::And(parts) => {
                let s: Vec<String> = parts.iter().map(|p| p.to_string()).collect();
                write!(f, "{}", s.join("&"))
            }
        }
    }
}

impl Selector {
    /// Indices (ascending) of the nodes selected among `nodes`; `long_axis`
    /// resolves [`EndAxis::Long`]; `tol` absorbs rounding on boundaries.
    pub fn select(&self, nodes: &[[f64; 3]], long_axis: [f64; 3], tol: f64) -> Vec<u32> {
        let mask = self.mask(nodes, long_axis, tol);
        mask.iter()
            .enumerate()
            .filter(|(_, &m)| m)
            .map(|(i, _)| i as u32)
            .collect()
    }

    fn mask(&self, nodes: &[[f64; 3]], long_axis: [f64; 3], tol: f64) -> Vec<bool> {
        match self {
            Selector::None => vec![false; nodes.len()],
            Selector::HalfSpace { axis, cmp, value } => nodes
                .iter()
                .map(|p| {
                    let c = p[*axis];
                    match cmp {
                        Cmp::Lt => c < value - tol,
                        Cmp::Le => c <= value + tol,
                        Cmp::Gt => c > value + tol,
                        Cmp::Ge => c >= value - tol,
                    }
                })
                .collect(),
            Selector::Box { min, max } => nodes
                .iter()
                .map(|p| (0..3).all(|a| p[a] >= min[a] - tol && p[a] <= max[a] + tol))
                .collect(),
            Selector::End { axis, top, depth } => {
                let u = match axis {
                    EndAxis::Grid(a) => {
                        let mut u = [0.0; 3];
                        u[*a] = 1.0;
                        u
                    }
                    EndAxis::Long => long_axis,
                };
                let t: Vec<f64> = nodes
                    .iter()
                    .map(|p| p[0] * u[0] + p[1] * u[1] + p[2] * u[2])
                    .collect();
                let lo = t.iter().copied().fold(f64::INFINITY, f64::min);
                let hi = t.iter().copied().fold(f64::NEG_INFINITY, f64::max);
                t.iter()
                    .map(|&c| {
                        if *top {
                            c >= hi - depth - tol
                        } else {
                            c <= lo + depth + tol
                        }
                    })
                    .collect()
            }
            Selector::And(parts) => {
                let mut acc = vec![true; nodes.len()];
                for part in parts {
                    for (a, m) in acc.iter_mut().zip(part.mask(nodes, long_axis, tol)) {
                        *a &= m;
                    }
                }
                acc
            }
        }
    }
}

// ---------------------------------------------------------------------------
// Settings and report

/// Which coarse voxels exist.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Coarsen {
    /// Every coarse voxel that covers an object voxel (the multigrid rule):
    /// each level covers the whole object, and its voxels carry their
    /// occupied volume fraction, by which vx-assemble scales density and
    /// modulus, so every level has the scan's mass.
    Cover,
    /// Voxels at least this fraction (in (0, 1]) full (the paper's
    /// mip-mapping with a threshold; volume and mass differ per level).
    Fill(f64),
}

/// How the fixed and loaded selectors become node sets.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Region {
    /// A selector picks boundary faces of the scan object (by their
    /// centres), once; every level inherits them: loads as a uniform
    /// traction (per node, the integral of its shape function over the
    /// loaded faces), supports by the rule of [`support_nodes`].
    Faces,
    /// A selector picks each level's nodes directly (the node-set form).
    Nodes,
}

/// What vx-pyramid builds.
#[derive(Debug, Clone)]
pub struct PyramidSettings {
    /// Voxel sizes in scan voxels.
    pub scales: Vec<u32>,
    /// Which coarse voxels exist.
    pub coarsen: Coarsen,
    /// How `fixed` and `loaded` select.
    pub region: Region,
    /// Keep every piece instead of the largest face-connected component.
    pub keep_all: bool,
    pub fixed: Selector,
    pub loaded: Selector,
}

impl Default for PyramidSettings {
    fn default() -> Self {
        PyramidSettings {
            scales: DEFAULT_SCALES.to_vec(),
            coarsen: Coarsen::Cover,
            region: Region::Faces,
            keep_all: false,
            fixed: DEFAULT_FIXED.parse().expect("default selector parses"),
            loaded: DEFAULT_LOADED.parse().expect("default selector parses"),
        }
    }
}

/// What was dropped while building.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct PyramidReport {
    /// Scan voxels outside the largest face-connected component.
    pub scan_dropped: usize,
    /// Face-connected pieces of the scan mask.
    pub scan_components: usize,
    /// Per level (same order as the hierarchy): (scale, voxels dropped after
    /// mip-mapping, pieces found).
    pub level_dropped: Vec<(u32, usize, usize)>,
    /// Unit principal axis of the scan object (largest variance of its voxel
    /// centres), signed so that its largest component is positive.
    pub long_axis: [f64; 3],
}

// ---------------------------------------------------------------------------
// Dense grids

/// Linear indexing of an (nx, ny, nz) grid, x fastest.
#[derive(Debug, Clone, Copy)]
struct Grid {
    dims: [usize; 3],
}

impl Grid {
    fn len(&self) -> usize {
        self.dims[0] * self.dims[1] * self.dims[2]
    }
    fn idx(&self, i: usize, j: usize, k: usize) -> usize {
        i + self.dims[0] * (j + self.dims[1] * k)
    }
    fn ijk(&self, n: usize) -> [usize; 3] {
        let i = n % self.dims[0];
        let r = n / self.dims[0];
        [i, r % self.dims[1], r / self.dims[1]]
    }
}

/// Keep only the largest face-connected component of `occ` (ties: the
/// piece holding the lowest linear index). Returns (dropped voxels, pieces).
fn keep_largest_component(grid: Grid, occ: &mut [bool]) -> (usize, usize) {
    const NONE: u32 = u32::MAX;
    let mut comp = vec![NONE; grid.len()];
    let mut sizes: Vec<usize> = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    for start in 0..grid.len() {
        if !occ[start] || comp[start] != NONE {
            continue;
        }
        let id = sizes.len() as u32;
        comp[start] = id;
        stack.push(start);
        let mut size = 0;
        while let Some(n) = stack.pop() {
            size += 1;
            let [i, j, k] = grid.ijk(n);
            let mut visit = |m: usize| {
                if occ[m] && comp[m] == NONE {
                    comp[m] = id;
                    stack.push(m);
                }
            };
            if i > 0 {
                visit(n - 1);
            }
            if i + 1 < grid.dims[0] {
                visit(n + 1);
            }
            if j > 0 {
                visit(n - grid.dims[0]);
            }
            if j + 1 < grid.dims[1] {
                visit(n + grid.dims[0]);
            }
            let plane = grid.dims[0] * grid.dims[1];
            if k > 0 {
                visit(n - plane);
            }
            if k + 1 < grid.dims[2] {
                visit(n + plane);
            }
        }
        sizes.push(size);
    }
    if sizes.len() <= 1 {
        return (0, sizes.len());
    }
    let mut best = 0;
    for (c, &s) in sizes.iter().enumerate() {
        if s > sizes[best] {
            best = c;
        }
    }
    let mut dropped = 0;
    for (o, &c) in occ.iter_mut().zip(&comp) {
        if *o && c != best as u32 {
            *o = false;
            dropped += 1;
        }
    }
    (dropped, sizes.len())
}

// ---------------------------------------------------------------------------
// Building

/// Build the hierarchy of `labels` (see the module docs).
pub fn build(labels: &Labels, settings: &PyramidSettings) -> Result<(Hierarchy, PyramidReport)> {
    let [nx, ny, nz] = labels.dims_xyz();
    let scan = Grid { dims: [nx, ny, nz] };
    if labels.intensity.dim() != labels.mask.dim() || labels.labels.dim() != labels.mask.dim() {
        bail!(
            "labels: intensity {:?}, labels {:?} and mask {:?} must have the same shape",
            labels.intensity.dim(),
            labels.labels.dim(),
            labels.mask.dim()
        );
    }
    if let Coarsen::Fill(fill) = settings.coarsen {
        if !(fill > 0.0 && fill <= 1.0) {
            bail!(Failure::of(
                "fill",
                format!(" must be in (0, 1], found {fill}")
            ));
        }
        if settings.region == Region::Faces {
            bail!(Failure::of(
                "fill",
                " keeps only well-filled coarse voxels, so the scan's faces need not lie in any: use "
            )
            .setting(Setting::Choice("region", "nodes"))
            .text(" with ")
            .setting(Setting::Field("fill"))
            .text(", or drop ")
            .setting(Setting::Field("fill")));
        }
    }
    // Scan occupancy, linear x-fastest, same as the [z][y][x] arrays.
    let mask = labels.mask.as_standard_layout();
    let mut occ: Vec<bool> = mask.iter().map(|&m| m != 0).collect();
    if !occ.iter().any(|&o| o) {
        bail!("labels: the mask is empty (no voxel of the object); check the segmentation");
    }
    let mut scales = settings.scales.clone();
    scales.sort_unstable();
    scales.dedup();
    if scales.is_empty() {
        bail!(Failure::of("levels", ": expected at least one level"));
    }
    let largest = nx.max(ny).max(nz);
    for &s in &scales {
        if s == 0 {
            bail!(Failure::of(
                "levels",
                ": voxel sizes must be at least 1, found 0"
            ));
        }
        if s as usize > largest {
            bail!(Failure::of(
                "levels",
                format!(": level {s} is coarser than the volume ({nx}x{ny}x{nz} voxels): use levels of at most {largest}")
            ));
        }
    }

    let mut report = PyramidReport::default();
    if !settings.keep_all {
        let (dropped, pieces) = keep_largest_component(scan, &mut occ);
        report.scan_dropped = dropped;
        report.scan_components = pieces;
    }
    let intensity: Vec<f32> = labels
        .intensity
        .as_standard_layout()
        .iter()
        .copied()
        .collect();
    let classes: Vec<u8> = labels.labels.as_standard_layout().iter().copied().collect();

    // Selectors work in world coordinates: the scan's orientation (the
    // grid frame itself when it had none), so "bottom:z" is the inferior
    // end of an oriented scan whatever its voxel order.
    let world = |p: &[f64; 3]| {
        crate::geom::affine::grid_to_world(&labels.affine, labels.spacing, labels.origin, *p)
    };
    let to_world = |ps: &[[f64; 3]]| -> Vec<[f64; 3]> { ps.iter().map(world).collect() };
    let long_axis = world_direction(
        &labels.affine,
        labels.spacing,
        principal_axis(scan, &occ, labels.spacing),
    );
    report.long_axis = long_axis;

    let tol = 1e-6 * labels.spacing.iter().copied().fold(f64::INFINITY, f64::min);
    let faces = match settings.region {
        Region::Faces => {
            let all = boundary_faces(scan, &occ, labels.spacing, labels.origin);
            let centres: Vec<[f64; 3]> = all.iter().map(|f| world(&f.centre)).collect();
            let pick = |name: &str, sel: &Selector| -> Result<Vec<Face>> {
                let chosen: Vec<Face> = sel
                    .select(&centres, long_axis, tol)
                    .into_iter()
                    .map(|i| all[i as usize])
                    .collect();
                if chosen.is_empty() && !matches!(sel, Selector::None) {
                    let (lo, hi) = bounds(&centres);
                    bail!(
                        "the {name} selector \"{sel}\" selects no boundary face of the scan object (face centres span x {:.6}..{:.6}, y {:.6}..{:.6}, z {:.6}..{:.6} m); widen the selector",
                        lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]
                    );
                }
                Ok(chosen)
            };
            Some((
                pick("fixed", &settings.fixed)?,
                pick("loaded", &settings.loaded)?,
            ))
        }
        Region::Nodes => None,
    };
    let mut levels = Vec::with_capacity(scales.len());
    for &s in &scales {
        let (level, dropped, pieces) =
            build_level(labels, scan, &occ, &intensity, &classes, s, settings)?;
        let mut level = level;
        match &faces {
            Some((fixed, loaded)) => {
                let w = face_weights(&level, loaded);
                (level.loaded_nodes, level.load_weights) = w.into_iter().unzip();
                level.fixed_nodes = support_nodes(&level, fixed)?;
            }
            None => {
                let nodes = to_world(&level.nodes);
                for (name, sel, out) in [
                    ("fixed", &settings.fixed, &mut level.fixed_nodes),
                    ("loaded", &settings.loaded, &mut level.loaded_nodes),
                ] {
                    *out = sel.select(&nodes, long_axis, tol);
                    if out.is_empty() && !matches!(sel, Selector::None) {
                        let (lo, hi) = bounds(&nodes);
                        bail!(
                            "level {s}: the {name} selector \"{sel}\" selects no node (level {s} spans x {:.6}..{:.6}, y {:.6}..{:.6}, z {:.6}..{:.6} m); widen the selector or drop level {s}",
                            lo[0], hi[0], lo[1], hi[1], lo[2], hi[2]
                        );
                    }
                }
            }
        }
        report.level_dropped.push((s, dropped, pieces));
        levels.push(level);
    }

    // Inter-level maps, each (fine, coarse) pair independent.
    let pairs: Vec<(usize, usize)> = (0..levels.len())
        .flat_map(|f| (f + 1..levels.len()).map(move |c| (f, c)))
        .collect();
    let maps: Vec<LevelMap> = pairs
        .par_iter()
        .map(|&(f, c)| map_level(&levels[f], &levels[c]))
        .collect();
    for ((f, _), map) in pairs.into_iter().zip(maps) {
        levels[f].maps.push(map);
    }

    Ok((
        Hierarchy {
            spacing: labels.spacing,
            origin: labels.origin,
            affine: labels.affine,
            dims: [nx, ny, nz],
            levels,
        },
        report,
    ))
}

/// Principal axis of the occupied voxel centres (physical coordinates):
/// the eigenvector of the largest eigenvalue of their covariance, signed so
/// that its largest component is positive. Sums run in voxel order, so the
/// result does not depend on the thread count.
fn principal_axis(scan: Grid, occ: &[bool], spacing: [f64; 3]) -> [f64; 3] {
    let mut n = 0.0f64;
    let mut sum = [0.0f64; 3];
    let mut sq = [[0.0f64; 3]; 3];
    for (m, _) in occ.iter().enumerate().filter(|(_, &o)| o) {
        let ijk = scan.ijk(m);
        let p = [0, 1, 2].map(|a| (ijk[a] as f64 + 0.5) * spacing[a]);
        n += 1.0;
        for a in 0..3 {
            sum[a] += p[a];
            for b in 0..3 {
                sq[a][b] += p[a] * p[b];
            }
        }
    }
    let mean = sum.map(|s| s / n);
    let cov = nalgebra::Matrix3::from_fn(|a, b| sq[a][b] / n - mean[a] * mean[b]);
    let eig = nalgebra::SymmetricEigen::new(cov);
    let mut best = 0;
    for k in 1..3 {
        if eig.eigenvalues[k] > eig.eigenvalues[best] {
            best = k;
        }
    }
    let v = eig.eigenvectors.column(best);
    let mut u = [v[0], v[1], v[2]];
    let norm = (u[0] * u[0] + u[1] * u[1] + u[2] * u[2]).sqrt();
    let mut big = 0;
    for a in 1..3 {
        if u[a].abs() > u[big].abs() {
            big = a;
        }
    }
    let sign = if u[big] < 0.0 { -1.0 } else { 1.0 };
    for c in u.iter_mut() {
        *c *= sign / norm;
    }
    u
}

/// A grid-frame direction `u` in world coordinates (the affine without
/// its voxel size), unit length, its largest component positive as
/// [`principal_axis`] signs it.
fn world_direction(a: &crate::geom::affine::Affine, spacing: [f64; 3], u: [f64; 3]) -> [f64; 3] {
    let w: [f64; 3] =
        std::array::from_fn(|r| (0..3).map(|c| a[r][c] / spacing[c] * u[c]).sum::<f64>());
    if w == u {
        return u; // the grid frame: keep the bits
    }
    let norm = w.iter().map(|x| x * x).sum::<f64>().sqrt();
    let mut big = 0;
    for k in 1..3 {
        if w[k].abs() > w[big].abs() {
            big = k;
        }
    }
    let sign = if w[big] < 0.0 { -1.0 } else { 1.0 };
    w.map(|x| x * sign / norm)
}

fn bounds(nodes: &[[f64; 3]]) -> ([f64; 3], [f64; 3]) {
    let mut lo = [f64::INFINITY; 3];
    let mut hi = [f64::NEG_INFINITY; 3];
    for p in nodes {
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    (lo, hi)
}

/// One level: mip-mapped occupancy, intensity and label, connectivity
/// filter, then the mesh. Returns the level (node sets and maps empty), the
/// voxels dropped and the pieces found.
fn build_level(
    labels: &Labels,
    scan: Grid,
    occ: &[bool],
    intensity: &[f32],
    classes: &[u8],
    s: u32,
    settings: &PyramidSettings,
) -> Result<(Level, usize, usize)> {
    let su = s as usize;
    let grid = Grid {
        dims: scan.dims.map(|n| n.div_ceil(su)),
    };

    // Occupied scan voxels per coarse voxel.
    let mut count = vec![0u32; grid.len()];
    for k in 0..scan.dims[2] {
        for j in 0..scan.dims[1] {
            let row = scan.idx(0, j, k);
            let crow = grid.idx(0, j / su, k / su);
            for i in 0..scan.dims[0] {
                if occ[row + i] {
                    count[crow + i / su] += 1;
                }
            }
        }
    }
    let need = match settings.coarsen {
        Coarsen::Cover => 0.0,
        Coarsen::Fill(fill) => fill * (su * su * su) as f64,
    };
    let mut cocc: Vec<bool> = count
        .iter()
        .map(|&c| c > 0 && c as f64 >= need - 1e-9)
        .collect();
    if !cocc.iter().any(|&o| o) {
        bail!(Failure::new(format!(
            "level {s}: no voxel of size {s} is at least {need:.0} of {} scan voxels full (",
            su * su * su
        ))
        .setting(Setting::Field("fill"))
        .text("); lower ")
        .setting(Setting::Field("fill"))
        .text(format!(" or drop level {s} from "))
        .setting(Setting::Field("levels")));
    }
    let (dropped, pieces) = if settings.keep_all {
        (0, 0)
    } else {
        keep_largest_component(grid, &mut cocc)
    };

    // Voxels in (k, j, i) order with their mean intensity and majority label
    // over the object voxels they cover.
    let mut voxels = Vec::new();
    let mut fraction = Vec::new();
    let mut mean = Vec::new();
    let mut material = Vec::new();
    let mut hist: Vec<(u8, u32)> = Vec::new();
    for n in 0..grid.len() {
        if !cocc[n] {
            continue;
        }
        let [ci, cj, ck] = grid.ijk(n);
        voxels.push([ci as i32, cj as i32, ck as i32]);
        fraction.push(count[n] as f64 / (su * su * su) as f64);
        let mut sum = 0.0f64;
        let mut cnt = 0u32;
        hist.clear();
        for k in ck * su..((ck + 1) * su).min(scan.dims[2]) {
            for j in cj * su..((cj + 1) * su).min(scan.dims[1]) {
                for i in ci * su..((ci + 1) * su).min(scan.dims[0]) {
                    let m = scan.idx(i, j, k);
                    if !occ[m] {
                        continue;
                    }
                    sum += intensity[m] as f64;
                    cnt += 1;
                    let c = classes[m];
                    match hist.iter_mut().find(|(l, _)| *l == c) {
                        Some(h) => h.1 += 1,
                        None => hist.push((c, 1)),
                    }
                }
            }
        }
        // A voxel kept only because of --keep-all always covers >= 1 object voxel.
        mean.push(if cnt > 0 {
            (sum / cnt as f64) as f32
        } else {
            0.0
        });
        let mut best = (0u8, 0u32);
        for &(l, c) in &hist {
            if c > best.1 || (c == best.1 && l < best.0) {
                best = (l, c);
            }
        }
        material.push(best.0);
    }

    // Nodes: every corner of an occupied voxel, numbered in lattice order.
    let lattice = Grid {
        dims: grid.dims.map(|n| n + 1),
    };
    const NONE: u32 = u32::MAX;
    let mut node_id = vec![NONE; lattice.len()];
    for v in &voxels {
        for c in VTK_HEX_CORNERS {
            let n = lattice.idx(
                (v[0] + c[0]) as usize,
                (v[1] + c[1]) as usize,
                (v[2] + c[2]) as usize,
            );
            node_id[n] = 0;
        }
    }
    let h = labels.spacing.map(|d| d * s as f64);
    let mut nodes = Vec::new();
    let mut node_grid = Vec::new();
    for (n, id) in node_id.iter_mut().enumerate() {
        if *id == NONE {
            continue;
        }
        *id = node_grid.len() as u32;
        let ijk = lattice.ijk(n);
        node_grid.push(ijk.map(|x| x as i32));
        nodes.push([
            labels.origin[0] + ijk[0] as f64 * h[0],
            labels.origin[1] + ijk[1] as f64 * h[1],
            labels.origin[2] + ijk[2] as f64 * h[2],
        ]);
    }
    if nodes.len() > u32::MAX as usize {
        bail!(
            "level {s}: {} nodes do not fit u32 node indices",
            nodes.len()
        );
    }
    let elements: Vec<[u32; 8]> = voxels
        .iter()
        .map(|v| {
            VTK_HEX_CORNERS.map(|c| {
                node_id[lattice.idx(
                    (v[0] + c[0]) as usize,
                    (v[1] + c[1]) as usize,
                    (v[2] + c[2]) as usize,
                )]
            })
        })
        .collect();

    Ok((
        Level {
            scale: s,
            voxel_size: h,
            grid_dims: grid.dims,
            voxels,
            elements,
            nodes,
            node_grid,
            intensity: mean,
            material,
            fixed_nodes: Vec::new(),
            loaded_nodes: Vec::new(),
            load_weights: Vec::new(),
            fraction: if settings.coarsen == Coarsen::Cover {
                fraction
            } else {
                Vec::new()
            },
            maps: Vec::new(),
        },
        dropped,
        pieces,
    ))
}

// ---------------------------------------------------------------------------
// Supports and loads as regions of the scan's surface

/// A boundary face of the scan object: a face of an object voxel whose
/// neighbour across it is empty (or outside the volume).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Face {
    /// The object voxel it bounds (scan lattice index).
    pub voxel: [usize; 3],
    pub centre: [f64; 3],
    /// The centre in scan lattice units (exact).
    pub lattice: [f64; 3],
    /// m^2.
    pub area: f64,
}

/// Every boundary face of `occ`, in voxel order, then -x, +x, -y, +y, -z, +z.
fn boundary_faces(scan: Grid, occ: &[bool], spacing: [f64; 3], origin: [f64; 3]) -> Vec<Face> {
    let mut faces = Vec::new();
    for (n, _) in occ.iter().enumerate().filter(|(_, &o)| o) {
        let ijk = scan.ijk(n);
        for a in 0..3 {
            for side in [0usize, 1] {
                let open = if side == 0 {
                    ijk[a] == 0 || {
                        let mut q = ijk;
                        q[a] -= 1;
                        !occ[scan.idx(q[0], q[1], q[2])]
                    }
                } else {
                    ijk[a] + 1 == scan.dims[a] || {
                        let mut q = ijk;
                        q[a] += 1;
                        !occ[scan.idx(q[0], q[1], q[2])]
                    }
                };
                if !open {
                    continue;
                }
                let lattice = [0, 1, 2].map(|b| {
                    let offset = if b == a { side as f64 } else { 0.5 };
                    ijk[b] as f64 + offset
                });
                let centre = [0, 1, 2].map(|b| origin[b] + lattice[b] * spacing[b]);
                let area = (0..3).filter(|&b| b != a).map(|b| spacing[b]).product();
                faces.push(Face {
                    voxel: ijk,
                    centre,
                    lattice,
                    area,
                });
            }
        }
    }
    faces
}

/// Per node of `level`, the integral of its trilinear shape function over
/// `faces` (m^2), by the face-centre rule, exact for the bilinear shape
/// functions on a face (a scan face lies in one coarse voxel: the one
/// holding its scan voxel, which exists under [`Coarsen::Cover`]).
fn node_face_integrals(level: &Level, faces: &[Face], per_face: impl Fn(&Face) -> f64) -> Vec<f64> {
    let grid = Grid {
        dims: level.grid_dims,
    };
    let mut elem_at = vec![u32::MAX; grid.len()];
    for (e, v) in level.voxels.iter().enumerate() {
        elem_at[grid.idx(v[0] as usize, v[1] as usize, v[2] as usize)] = e as u32;
    }
    let s = level.scale as usize;
    let mut w = vec![0.0; level.nodes.len()];
    for f in faces {
        let cv = f.voxel.map(|i| i / s);
        let e = elem_at[grid.idx(cv[0], cv[1], cv[2])];
        assert!(e != u32::MAX, "a scan face outside the cover of level {s}");
        // Local coordinates from the lattice (not from node positions), so
        // a face on a coarse voxel's side gives its far nodes exactly 0.
        let local = [0, 1, 2].map(|a| f.lattice[a] / s as f64 - cv[a] as f64);
        let nw = trilinear_weights(local);
        for (c, &node) in level.elements[e as usize].iter().enumerate() {
            w[node as usize] += nw[c] * per_face(f);
        }
    }
    w
}

/// The loaded nodes of `level` with their surface shares (m^2): the
/// nodes whose shape function is non-zero on a loaded face, in node order.
/// The shares sum to the loaded area, and their first moment is the
/// faces' (sum w_i x_i = sum A_f c_f, trilinear interpolation being exact
/// for linear functions), so a uniform traction has the same resultant and
/// moment on every level.
fn face_weights(level: &Level, faces: &[Face]) -> Vec<(u32, f64)> {
    if faces.is_empty() {
        return Vec::new();
    }
    let w = node_face_integrals(level, faces, |f| f.area);
    let scale = w.iter().copied().fold(0.0, f64::max);
    w.iter()
        .enumerate()
        .filter(|(_, &x)| x > 1e-12 * scale)
        .map(|(i, &x)| (i as u32, x))
        .collect()
}

/// The resultant of a uniform unit traction on `level`'s loaded surface:
/// the loaded area (m^2) and its centroid (m), from `load_weights` (None
/// without them: node sets carry no area). Equal on every level of a
/// hierarchy built with [`Region::Faces`].
pub fn load_resultant(level: &Level) -> Option<(f64, [f64; 3])> {
    if level.load_weights.is_empty() || level.load_weights.len() != level.loaded_nodes.len() {
        return None;
    }
    let area: f64 = level.load_weights.iter().sum();
    let centroid = [0, 1, 2].map(|a| {
        let first: f64 = level
            .loaded_nodes
            .iter()
            .zip(&level.load_weights)
            .map(|(&n, w)| w * level.nodes[n as usize][a])
            .sum();
        first / area
    });
    Some((area, centroid))
}

/// The fixed nodes of `level` for the support `faces`. Rule: a node is
/// fixed when the support its shape function integrates is at least a
/// quarter of one face of this level's voxels (each scan face measured
/// against a level voxel face of its own orientation), or of the largest
/// node's integral where that is less (a support smaller than a coarse
/// face). On the scan level that is every corner of a support face; on a
/// coarse level, every node of a fully supported coarse face, and for
/// small supports (thin prongs) the nodes nearest to each piece. Where that leaves fewer than three non-collinear nodes, the
/// nodes with the next largest integrals are added until it does not; a
/// level where even every node touching the support is collinear is an
/// error.
pub fn support_nodes(level: &Level, faces: &[Face]) -> Result<Vec<u32>> {
    if faces.is_empty() {
        return Ok(Vec::new());
    }
    // Each scan face counts as its share of the level's voxel face of the
    // same orientation, 1 / s^2, so anisotropic voxels need no areas.
    let s = level.scale as f64;
    let w = node_face_integrals(level, faces, |_| 1.0 / (s * s));
    let largest = w.iter().copied().fold(0.0, f64::max);
    let quarter = 0.25 * largest.min(1.0);
    let mut fixed: Vec<u32> = (0..w.len())
        .filter(|&i| w[i] >= quarter * (1.0 - 1e-9))
        .map(|i| i as u32)
        .collect();
    if !non_collinear(level, &fixed) {
        let mut rest: Vec<u32> = (0..w.len() as u32)
            .filter(|&i| w[i as usize] > 0.0 && w[i as usize] < quarter * (1.0 - 1e-9))
            .collect();
        rest.sort_by(|&a, &b| w[b as usize].total_cmp(&w[a as usize]).then(a.cmp(&b)));
        for n in rest {
            fixed.push(n);
            if non_collinear(level, &fixed) {
                break;
            }
        }
        fixed.sort_unstable();
        if !non_collinear(level, &fixed) {
            bail!(Failure::new(format!(
                "level {}: the support touches only {} collinear node(s), so the level would be free to rotate; widen ",
                level.scale,
                fixed.len(),
            ))
            .setting(Setting::Field("fixed"))
            .text(format!(" or drop level {} from ", level.scale))
            .setting(Setting::Field("levels")));
        }
    }
    Ok(fixed)
}

/// Whether `nodes` of `level` include three that are not on one line.
fn non_collinear(level: &Level, nodes: &[u32]) -> bool {
    let Some(&first) = nodes.first() else {
        return false;
    };
    let p0 = level.nodes[first as usize];
    let d = |n: u32| {
        let p = level.nodes[n as usize];
        [p[0] - p0[0], p[1] - p0[1], p[2] - p0[2]]
    };
    let norm2 = |v: [f64; 3]| v[0] * v[0] + v[1] * v[1] + v[2] * v[2];
    let Some(far) = nodes
        .iter()
        .copied()
        .max_by(|&a, &b| norm2(d(a)).total_cmp(&norm2(d(b))))
    else {
        return false;
    };
    let u = d(far);
    let len2 = norm2(u);
    if len2 == 0.0 {
        return false;
    }
    nodes.iter().any(|&n| {
        let v = d(n);
        let c = [
            u[1] * v[2] - u[2] * v[1],
            u[2] * v[0] - u[0] * v[2],
            u[0] * v[1] - u[1] * v[0],
        ];
        norm2(c) > 1e-12 * len2 * len2
    })
}

// ---------------------------------------------------------------------------
// Inter-level maps

pub use crate::geom::hex::trilinear_weights;

/// Position at local coordinates `l` of element `e` of `level`.
pub fn interpolate(level: &Level, e: u32, l: [f64; 3]) -> [f64; 3] {
    let w = trilinear_weights(l);
    let mut p = [0.0; 3];
    for (c, &n) in level.elements[e as usize].iter().enumerate() {
        for a in 0..3 {
            p[a] += w[c] * level.nodes[n as usize][a];
        }
    }
    p
}

/// Map every node of `fine` into `coarse` (a coarser level of the same
/// hierarchy): the containing coarse element (the lowest-numbered one when
/// the node lies on shared faces) and trilinear local coordinates; a node
/// outside the coarse occupancy (only under [`Coarsen::Fill`]) gets the
/// nearest coarse element (ties: the lowest-numbered) with its local
/// coordinates outside [0,1], and `inside = false`.
pub fn map_level(fine: &Level, coarse: &Level) -> LevelMap {
    let (sf, sc) = (fine.scale as i64, coarse.scale as i64);
    let gdims = coarse.grid_dims;
    let grid = Grid { dims: gdims };
    const NONE: u32 = u32::MAX;
    let mut elem_at = vec![NONE; grid.len()];
    for (e, v) in coarse.voxels.iter().enumerate() {
        elem_at[grid.idx(v[0] as usize, v[1] as usize, v[2] as usize)] = e as u32;
    }
    let lookup = |c: [i64; 3]| -> u32 {
        if (0..3).any(|a| c[a] < 0 || c[a] >= gdims[a] as i64) {
            NONE
        } else {
            elem_at[grid.idx(c[0] as usize, c[1] as usize, c[2] as usize)]
        }
    };
    // Physical length of one scan voxel along each axis.
    let unit: [f64; 3] = [0, 1, 2].map(|a| coarse.voxel_size[a] / sc as f64);
    let hmin = (0..3)
        .map(|a| coarse.voxel_size[a])
        .fold(f64::INFINITY, f64::min);
    let max_ring = gdims.iter().copied().max().unwrap_or(1) as i64;

    let n = fine.node_grid.len();
    let mut element = Vec::with_capacity(n);
    let mut local = Vec::with_capacity(n);
    let mut inside = Vec::with_capacity(n);
    for g in &fine.node_grid {
        // Node position in scan-voxel units (exact integers).
        let p = [g[0] as i64 * sf, g[1] as i64 * sf, g[2] as i64 * sf];
        let q = p.map(|x| x.div_euclid(sc));
        // Candidate cells per axis: the one holding p, and the lower
        // neighbour when p lies on a cell face.
        let mut best: Option<(u32, [i64; 3])> = None;
        for dk in 0..2 {
            for dj in 0..2 {
                for di in 0..2 {
                    let d = [di, dj, dk];
                    if (0..3).any(|a| d[a] == 1 && p[a] != q[a] * sc) {
                        continue;
                    }
                    let c = [q[0] - di, q[1] - dj, q[2] - dk];
                    let e = lookup(c);
                    if e != NONE && best.is_none_or(|(b, _)| e < b) {
                        best = Some((e, c));
                    }
                }
            }
        }
        if let Some((e, c)) = best {
            element.push(e);
            local.push([0, 1, 2].map(|a| (p[a] - c[a] * sc) as f64 / sc as f64));
            inside.push(true);
            continue;
        }
        // Nearest occupied cell: search Chebyshev rings around p's cell;
        // ring r+1 and beyond are at least r * hmin away.
        let c0 = [0, 1, 2].map(|a| q[a].clamp(0, gdims[a] as i64 - 1));
        let mut found: Option<(f64, u32, [i64; 3])> = None;
        let mut r = 0i64;
        loop {
            for ck in c0[2] - r..=c0[2] + r {
                for cj in c0[1] - r..=c0[1] + r {
                    for ci in c0[0] - r..=c0[0] + r {
                        let c = [ci, cj, ck];
                        if (0..3).map(|a| (c[a] - c0[a]).abs()).max() != Some(r) {
                            continue;
                        }
                        let e = lookup(c);
                        if e == NONE {
                            continue;
                        }
                        let mut d2 = 0.0;
                        for a in 0..3 {
                            let gap = (c[a] * sc - p[a]).max(p[a] - (c[a] + 1) * sc).max(0);
                            let d = gap as f64 * unit[a];
                            d2 += d * d;
                        }
                        let better = match found {
                            None => true,
                            Some((bd, be, _)) => d2 < bd || (d2 == bd && e < be),
                        };
                        if better {
                            found = Some((d2, e, c));
                        }
                    }
                }
            }
            if let Some((d2, _, _)) = found {
                let reach = r as f64 * hmin;
                if d2 <= reach * reach || r >= max_ring {
                    break;
                }
            } else if r >= max_ring {
                break;
            }
            r += 1;
        }
        // The coarse level is never empty, so the search always finds one.
        let (_, e, c) = found.unwrap_or((0.0, 0, [0; 3]));
        element.push(e);
        // Unclamped: the element's trilinear field extrapolated, exact for
        // a linear field (a clamped map was not).
        local.push([0, 1, 2].map(|a| (p[a] - c[a] * sc) as f64 / sc as f64));
        inside.push(false);
    }
    LevelMap {
        coarse_scale: coarse.scale,
        element,
        local,
        inside,
    }
}

// ---------------------------------------------------------------------------
// Summary

/// The paper's Table 1 for a hierarchy: voxel size, voxels, nodes, fixed
/// points, loaded points; coarsest level first, as in the paper.
pub fn summary_table(h: &Hierarchy) -> String {
    let mut out = String::new();
    out.push_str(&format!(
        "{:<14} {:>16} {:>10} {:>10} {:>13} {:>14}\n",
        "voxel size", "edge (mm)", "voxels", "nodes", "fixed points", "loaded points"
    ));
    for l in h.levels.iter().rev() {
        let size = format!("{0} x {0} x {0}", l.scale);
        let edge = format!(
            "{:.3}x{:.3}x{:.3}",
            l.voxel_size[0] * 1e3,
            l.voxel_size[1] * 1e3,
            l.voxel_size[2] * 1e3
        );
        out.push_str(&format!(
            "{:<14} {:>16} {:>10} {:>10} {:>13} {:>14}\n",
            size,
            edge,
            l.voxels.len(),
            l.nodes.len(),
            l.fixed_nodes.len(),
            l.loaded_nodes.len()
        ));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::Array3;
    use std::collections::BTreeSet;

    const H: f64 = 0.5e-3;

    fn labels_from(mask: Array3<u8>) -> Labels {
        let intensity = mask.mapv(|m| if m != 0 { 100.0 } else { 5.0 });
        let labels = mask.mapv(|m| if m != 0 { 2 } else { 0 });
        Labels {
            intensity,
            labels,
            mask,
            membership: None,
            bias_field: None,
            spacing: [H, 2.0 * H, 1.5 * H],
            origin: [0.01, -0.02, 0.003],
            affine: crate::geom::affine::grid([H, 2.0 * H, 1.5 * H], [0.01, -0.02, 0.003]),
            label_names: Vec::new(),
            thresholds: vec![],
            method: "test".into(),
        }
    }

    /// A box of voxels [x0, x0+a) x [y0, y0+b) x [z0, z0+c) in an (nx, ny, nz) grid.
    fn boxed(dims: [usize; 3], lo: [usize; 3], size: [usize; 3]) -> Array3<u8> {
        Array3::from_shape_fn((dims[2], dims[1], dims[0]), |(k, j, i)| {
            let p = [i, j, k];
            (0..3).all(|a| p[a] >= lo[a] && p[a] < lo[a] + size[a]) as u8
        })
    }

    fn ball(n: usize, r: f64) -> Array3<u8> {
        let c = n as f64 / 2.0;
        Array3::from_shape_fn((n, n, n), |(k, j, i)| {
            let d = [i, j, k].map(|x| x as f64 + 0.5 - c);
            ((d[0] * d[0] + d[1] * d[1] + d[2] * d[2]).sqrt() <= r) as u8
        })
    }

    fn settings(scales: &[u32]) -> PyramidSettings {
        PyramidSettings {
            scales: scales.to_vec(),
            coarsen: Coarsen::Fill(0.5),
            region: Region::Nodes,
            keep_all: false,
            fixed: "bottom:z:0".parse().unwrap(),
            loaded: "top:z:0".parse().unwrap(),
        }
    }

    /// The consistent rules (cover, faces) on `mask` at `scales`.
    fn consistent(
        mask: Array3<u8>,
        scales: &[u32],
        fixed: &str,
        loaded: &str,
    ) -> Result<Hierarchy> {
        let s = PyramidSettings {
            scales: scales.to_vec(),
            fixed: fixed.parse().unwrap(),
            loaded: loaded.parse().unwrap(),
            ..Default::default()
        };
        build(&labels_from(mask), &s).map(|(h, _)| h)
    }

    #[test]
    fn every_level_carries_the_same_load_resultant_moment_and_volume() {
        // A ball (curved surface, partly filled coarse voxels) with
        // anisotropic voxels; the load on its upper cap.
        let mask = ball(24, 9.7);
        let scan_volume = mask.iter().filter(|&&m| m != 0).count() as f64 * H * 2.0 * H * 1.5 * H;
        let h = consistent(mask, &[1, 2, 4, 8], "bottom:z:2mm", "top:z:3mm").unwrap();
        let moments = |l: &Level| {
            let area: f64 = l.load_weights.iter().sum();
            let first = [0, 1, 2].map(|a| {
                l.loaded_nodes
                    .iter()
                    .zip(&l.load_weights)
                    .map(|(&n, w)| w * l.nodes[n as usize][a])
                    .sum::<f64>()
            });
            (area, first)
        };
        let (area1, first1) = moments(&h.levels[0]);
        let (a, c) = load_resultant(&h.levels[0]).unwrap();
        assert_eq!(a, area1);
        assert!((0..3).all(|i| (c[i] * a - first1[i]).abs() <= 1e-15 * area1));
        assert!(area1 > 0.0);
        for l in &h.levels {
            assert_eq!(l.loaded_nodes.len(), l.load_weights.len());
            // Resultant of a uniform traction: the loaded area.
            let (area, first) = moments(l);
            assert!(
                (area - area1).abs() <= 1e-12 * area1,
                "level {}: {area} vs {area1}",
                l.scale
            );
            // Moment about any point: the first moment of the area.
            for a in 0..3 {
                let scale = area1 * 0.1;
                assert!(
                    (first[a] - first1[a]).abs() <= 1e-12 * scale,
                    "level {} axis {a}",
                    l.scale
                );
            }
            // Volume (so mass, at a fixed density) equal on every level.
            let v = l.voxel_size.iter().product::<f64>();
            let volume: f64 = l.fraction.iter().map(|f| f * v).sum();
            assert_eq!(l.fraction.len(), l.voxels.len());
            assert!(
                (volume - scan_volume).abs() <= 1e-12 * scan_volume,
                "level {}",
                l.scale
            );
            // A support on every level, not on one line.
            assert!(non_collinear(l, &l.fixed_nodes), "level {}", l.scale);
            // Every fine node lies in a coarse voxel.
            for m in &l.maps {
                assert!(
                    m.inside.iter().all(|&i| i),
                    "level {} in {}",
                    l.scale,
                    m.coarse_scale
                );
            }
        }
    }

    #[test]
    fn a_thin_branching_shape_is_supported_on_every_level() {
        // A block with two prongs 2 voxels thick rising from it, held at the
        // prongs' tips and pulled at the block's bottom. From level 4 a
        // thresholded level has no prongs (25 % of a voxel each), so today's
        // rule (--fill 0.5, node selectors) finds no support there; the
        // consistent levels keep the prongs and inherit the tips.
        let (nx, ny, nz) = (16, 16, 32);
        let mask = Array3::from_shape_fn((nz, ny, nx), |(k, j, i)| {
            let block = k < 8;
            let prong = (3..5).contains(&j) && ((2..4).contains(&i) || (12..14).contains(&i));
            (block || prong) as u8
        });
        let tips = format!("z>={}", 0.003 + 30.0 * 1.5 * H);
        let old = PyramidSettings {
            coarsen: Coarsen::Fill(0.5),
            region: Region::Nodes,
            ..settings(&[1, 2, 4, 8])
        };
        let old = PyramidSettings {
            fixed: tips.parse().unwrap(),
            loaded: "bottom:z:0".parse().unwrap(),
            ..old
        };
        let err = build(&labels_from(mask.clone()), &old)
            .unwrap_err()
            .to_string();
        assert!(
            err.contains("level 4") && err.contains("fixed selector"),
            "{err}"
        );

        let h = consistent(mask, &[1, 2, 4, 8], &tips, "bottom:z:0").unwrap();
        for l in &h.levels {
            assert!(
                non_collinear(l, &l.fixed_nodes),
                "level {}: {:?}",
                l.scale,
                l.fixed_nodes
            );
            // Both prongs are held: fixed nodes on each side of the middle.
            let xs: Vec<f64> = l
                .fixed_nodes
                .iter()
                .map(|&n| l.nodes[n as usize][0])
                .collect();
            let mid = 0.01 + 8.0 * H;
            assert!(
                xs.iter().any(|&x| x < mid) && xs.iter().any(|&x| x > mid),
                "level {}",
                l.scale
            );
            // The level stays one face-connected piece with a non-singular
            // supported stiffness: a static solve succeeds.
            let table = crate::fem::assemble::MaterialTable::homogeneous(crate::model::Material {
                name: "m".into(),
                label: 2,
                youngs_modulus: 1e5,
                poisson_ratio: 0.3,
                density: 1e3,
            });
            let sys = crate::fem::assemble::assemble(l, &table, 0.0, 0.0).unwrap();
            let load = crate::fem::statics::Load::Total([0.0, 0.0, -1.0]);
            let u = crate::fem::statics::solve(&sys, &load);
            assert!(u.is_ok(), "level {}: {:?}", l.scale, u.err());
        }
    }

    #[test]
    fn refining_a_linear_field_is_exact_at_every_fine_node() {
        // Thresholded levels leave fine nodes outside the coarse voxels;
        // the map extrapolates their element's field (clamping did not).
        let (h, _) = build(&labels_from(ball(24, 9.7)), &settings(&[1, 4])).unwrap();
        let field = |p: [f64; 3]| {
            [
                0.3 * p[0] - 0.2 * p[1] + 0.1 * p[2] + 1e-3,
                -0.1 * p[0] + 0.4 * p[2],
                0.25 * p[1] - 2e-3,
            ]
        };
        let coarse: Vec<[f64; 3]> = h.levels[1].nodes.iter().map(|&p| field(p)).collect();
        let fine = crate::refine::Refiner::new(&h, 4, 1)
            .unwrap()
            .map(&coarse)
            .unwrap();
        let map = &h.levels[0].maps[0];
        assert!(map.inside.iter().filter(|&&i| !i).count() > 10);
        for (n, (u, p)) in fine.iter().zip(&h.levels[0].nodes).enumerate() {
            let want = field(*p);
            for a in 0..3 {
                assert!(
                    (u[a] - want[a]).abs() <= 1e-12 * 1e-2,
                    "node {n} (inside {}): {u:?} vs {want:?}",
                    map.inside[n]
                );
            }
        }
    }

    #[test]
    fn box_counts_at_every_level() {
        // 16 x 8 x 24 voxels at offset (8, 0, 16): aligned to every level up to 8.
        let l = labels_from(boxed([30, 12, 44], [8, 0, 16], [16, 8, 24]));
        let (h, report) = build(&l, &settings(&[1, 2, 4, 8])).unwrap();
        assert_eq!(report.scan_dropped, 0);
        assert!(
            (report.long_axis[2] - 1.0).abs() < 1e-9,
            "{:?}",
            report.long_axis
        );
        for level in &h.levels {
            let s = level.scale as usize;
            let (a, b, c) = (16 / s, 8 / s, 24 / s);
            assert_eq!(level.voxels.len(), a * b * c, "level {s}");
            assert_eq!(level.nodes.len(), (a + 1) * (b + 1) * (c + 1), "level {s}");
            assert_eq!(
                level.grid_dims,
                [
                    30usize.div_ceil(s),
                    12usize.div_ceil(s),
                    44usize.div_ceil(s)
                ]
            );
            // Bottom and top faces of the box along z.
            assert_eq!(level.fixed_nodes.len(), (a + 1) * (b + 1));
            assert_eq!(level.loaded_nodes.len(), (a + 1) * (b + 1));
            assert!(level.intensity.iter().all(|&v| v == 100.0));
            assert!(level.material.iter().all(|&m| m == 2));
        }
        let t = summary_table(&h);
        assert!(
            t.contains("8 x 8 x 8") && t.contains(&format!("{}", 16 * 8 * 24)),
            "{t}"
        );
    }

    #[test]
    fn elements_have_positive_volume_and_exact_corners() {
        let l = labels_from(ball(20, 8.3));
        let (h, _) = build(&l, &settings(&[1, 2, 4])).unwrap();
        for level in &h.levels {
            for (e, el) in level.elements.iter().enumerate() {
                let p: Vec<[f64; 3]> = el.iter().map(|&n| level.nodes[n as usize]).collect();
                let d = |a: usize, b: usize| [0, 1, 2].map(|x| p[b][x] - p[a][x]);
                let (u, v, w) = (d(0, 1), d(0, 3), d(0, 4));
                let vol = u[0] * (v[1] * w[2] - v[2] * w[1]) - u[1] * (v[0] * w[2] - v[2] * w[0])
                    + u[2] * (v[0] * w[1] - v[1] * w[0]);
                let expect = level.voxel_size.iter().product::<f64>();
                assert!(
                    (vol - expect).abs() < 1e-12 * expect,
                    "level {} element {e}: volume {vol}",
                    level.scale
                );
                // Each corner is at the lattice position VTK order says.
                let vx = level.voxels[e];
                for (c, off) in VTK_HEX_CORNERS.iter().enumerate() {
                    let g = level.node_grid[el[c] as usize];
                    assert_eq!(g, [vx[0] + off[0], vx[1] + off[1], vx[2] + off[2]]);
                }
            }
        }
    }

    #[test]
    fn nodes_are_unique_used_and_ordered() {
        let l = labels_from(ball(20, 8.3));
        let (h, _) = build(&l, &settings(&[1, 2, 4])).unwrap();
        for level in &h.levels {
            let mut corners = BTreeSet::new();
            for v in &level.voxels {
                for c in VTK_HEX_CORNERS {
                    corners.insert([v[2] + c[2], v[1] + c[1], v[0] + c[0]]);
                }
            }
            assert_eq!(corners.len(), level.nodes.len());
            let order: Vec<[i32; 3]> = corners.into_iter().map(|g| [g[2], g[1], g[0]]).collect();
            assert_eq!(order, level.node_grid, "nodes sorted by (k, j, i)");
            let mut vox = level.voxels.clone();
            vox.sort_by_key(|v| (v[2], v[1], v[0]));
            assert_eq!(vox, level.voxels);
            for (n, g) in level.node_grid.iter().enumerate() {
                for a in 0..3 {
                    let want = l.origin[a] + g[a] as f64 * level.voxel_size[a];
                    assert_eq!(level.nodes[n][a], want);
                }
            }
        }
    }

    fn closed_box_dist2(coarse: &Level, e: usize, p: [f64; 3]) -> f64 {
        let mut d2 = 0.0;
        for a in 0..3 {
            let lo = coarse.nodes[coarse.elements[e][0] as usize][a];
            let hi = lo + coarse.voxel_size[a];
            let g = (lo - p[a]).max(p[a] - hi).max(0.0);
            d2 += g * g;
        }
        d2
    }

    #[test]
    fn maps_reproduce_fine_nodes_and_find_nearest_outside() {
        let l = labels_from(ball(24, 9.7));
        let (h, _) = build(&l, &settings(&[1, 2, 4, 8])).unwrap();
        let mut outside_seen = 0;
        for (f, fine) in h.levels.iter().enumerate() {
            assert_eq!(fine.maps.len(), h.levels.len() - f - 1);
            for map in &fine.maps {
                let coarse = h.level(map.coarse_scale).unwrap();
                let tol = 1e-9 * H;
                for (n, p) in fine.nodes.iter().enumerate() {
                    let e = map.element[n] as usize;
                    let l = map.local[n];
                    let in_unit = l.iter().all(|x| (0.0..=1.0).contains(x));
                    assert_eq!(in_unit, map.inside[n], "node {n}: {l:?}");
                    // Independent inside test: some coarse closed box holds p.
                    let best = (0..coarse.voxels.len())
                        .map(|c| closed_box_dist2(coarse, c, *p))
                        .fold(f64::INFINITY, f64::min);
                    let inside = best <= tol * tol;
                    assert_eq!(
                        map.inside[n], inside,
                        "fine {} node {n} in level {}",
                        fine.scale, coarse.scale
                    );
                    // Inside or out, the element's trilinear map gives
                    // the node back (outside: extrapolated, unclamped).
                    let q = interpolate(coarse, e as u32, l);
                    for a in 0..3 {
                        assert!((q[a] - p[a]).abs() <= tol, "node {n}: {q:?} vs {p:?}");
                    }
                    if !inside {
                        outside_seen += 1;
                        // The nearest element.
                        let d2 = closed_box_dist2(coarse, e, *p);
                        assert!((d2 - best).abs() <= 1e-9 * best.max(1e-30) + tol * tol);
                    }
                }
            }
        }
        assert!(
            outside_seen > 0,
            "the ball must have fine nodes outside coarse levels"
        );
    }

    #[test]
    fn selectors_pick_same_physical_region() {
        let l = labels_from(ball(24, 9.7));
        let zcut = l.origin[2] + 10.0 * l.spacing[2] * 1.0;
        let mut s = settings(&[1, 2, 4]);
        s.fixed = format!("z<{zcut}").parse().unwrap();
        s.loaded = Selector::Box {
            min: [0.0, -1.0, zcut],
            max: [1.0, 1.0, 1.0],
        };
        let (h, _) = build(&l, &s).unwrap();
        for level in &h.levels {
            let fixed: Vec<u32> = (0..level.nodes.len() as u32)
                .filter(|&n| level.nodes[n as usize][2] < zcut - 1e-12)
                .collect();
            assert_eq!(level.fixed_nodes, fixed);
            assert!(!fixed.is_empty());
            assert!(level
                .loaded_nodes
                .iter()
                .all(|&n| level.nodes[n as usize][2] >= zcut - 1e-12));
            assert!(!level.loaded_nodes.is_empty());
        }
        // End selectors on an aligned box pick the same plane at every level.
        let l = labels_from(boxed([16, 16, 16], [4, 4, 0], [8, 8, 16]));
        let mut s = settings(&[1, 2, 4]);
        s.fixed = "bottom:long:0.1mm".parse().unwrap();
        s.loaded = "top:x:0".parse().unwrap();
        let (h, report) = build(&l, &s).unwrap();
        assert!(
            (report.long_axis[2] - 1.0).abs() < 1e-9,
            "{:?}",
            report.long_axis
        );
        for level in &h.levels {
            assert!(level
                .fixed_nodes
                .iter()
                .all(|&n| level.nodes[n as usize][2] == l.origin[2]));
            let xmax = l.origin[0] + 12.0 * l.spacing[0];
            assert!(level
                .loaded_nodes
                .iter()
                .all(|&n| (level.nodes[n as usize][0] - xmax).abs() < 1e-12));
            let per_side = 8 / level.scale as usize + 1;
            assert_eq!(level.fixed_nodes.len(), per_side * per_side);
            assert_eq!(
                level.loaded_nodes.len(),
                per_side * (16 / level.scale as usize + 1)
            );
        }
    }

    #[test]
    fn disconnected_pieces_are_dropped_unless_keep_all() {
        // A 4x4x4 block, a voxel touching it only by an edge, and a separate 2x2x2 block.
        let mut mask = boxed([16, 8, 8], [0, 0, 0], [4, 4, 4]);
        mask[[4, 4, 1]] = 1; // (i=1, j=4, k=4): edge contact with (1,3,3)
        for k in 0..2 {
            for j in 0..2 {
                for i in 10..12 {
                    mask[[k, j, i]] = 1;
                }
            }
        }
        let l = labels_from(mask);
        let mut s = settings(&[1]);
        let (h, report) = build(&l, &s).unwrap();
        assert_eq!(report.scan_dropped, 9);
        assert_eq!(report.scan_components, 3);
        assert_eq!(h.levels[0].voxels.len(), 64);
        s.keep_all = true;
        let (h, report) = build(&l, &s).unwrap();
        assert_eq!(report.scan_dropped, 0);
        assert_eq!(h.levels[0].voxels.len(), 73);
        // The edge-touching voxel shares two nodes with the block.
        assert_eq!(h.levels[0].nodes.len(), 125 + 8 - 2 + 27);
    }

    #[test]
    fn coarse_level_components_are_filtered() {
        // Two blocks joined at level 1 by a thin bridge that vanishes at level 2.
        let mut mask = boxed([20, 4, 4], [0, 0, 0], [4, 4, 4]);
        for k in 0..4 {
            for j in 0..4 {
                for i in 10..16 {
                    mask[[k, j, i]] = 1;
                }
            }
        }
        for i in 4..10 {
            mask[[0, 0, i]] = 1;
        }
        let l = labels_from(mask);
        let (h, report) = build(&l, &settings(&[1, 2])).unwrap();
        assert_eq!(report.scan_dropped, 0);
        assert_eq!(h.levels[0].voxels.len(), 64 + 96 + 6);
        assert_eq!(report.level_dropped[1], (2, 8, 2));
        assert_eq!(h.levels[1].voxels.len(), 12);
    }

    #[test]
    fn fill_threshold_and_majority_label() {
        // A 2x2x2 coarse block with 4 of 8 voxels set: kept at fill 0.5, not at 0.6.
        let mut mask = Array3::<u8>::zeros((2, 2, 2));
        for (k, j, i) in [(0, 0, 0), (0, 0, 1), (0, 1, 0), (1, 0, 0)] {
            mask[[k, j, i]] = 1;
        }
        let mut l = labels_from(mask);
        l.labels[[0, 0, 0]] = 7;
        l.labels[[0, 0, 1]] = 5;
        l.labels[[0, 1, 0]] = 5;
        l.labels[[1, 0, 0]] = 7;
        l.intensity[[1, 0, 0]] = 200.0;
        let mut s = settings(&[1, 2]);
        s.fixed = Selector::None;
        s.loaded = Selector::None;
        let (h, _) = build(&l, &s).unwrap();
        let c = h.level(2).unwrap();
        assert_eq!(c.voxels.len(), 1);
        assert_eq!(c.intensity, vec![125.0]);
        assert_eq!(c.material, vec![5], "ties go to the lower label");
        assert!(c.fixed_nodes.is_empty());
        s.coarsen = Coarsen::Fill(0.6);
        let err = build(&l, &s).unwrap_err().to_string();
        assert!(
            err.contains("level 2") && err.contains("lower fill"),
            "{err}"
        );
    }

    fn err_of(r: Result<(Hierarchy, PyramidReport)>) -> String {
        match r {
            Ok(_) => panic!("expected an error"),
            Err(e) => format!("{e:#}"),
        }
    }

    #[test]
    fn bad_input_is_an_error() {
        let empty = labels_from(Array3::zeros((4, 4, 4)));
        let err = err_of(build(&empty, &settings(&[1])));
        assert!(err.contains("mask is empty"), "{err}");

        let l = labels_from(boxed([8, 8, 8], [0, 0, 0], [8, 8, 8]));
        let err = err_of(build(&l, &settings(&[1, 16])));
        assert!(
            err.contains("level 16") && err.contains("coarser than the volume"),
            "{err}"
        );

        let mut s = settings(&[1, 2]);
        s.loaded = "x<-1".parse().unwrap();
        let err = err_of(build(&l, &s));
        assert!(
            err.contains("level 1") && err.contains("loaded") && err.contains("x<-1"),
            "{err}"
        );

        // A slab holding a node plane of level 1 only: the error names level 2.
        let x0 = l.origin[0];
        s.loaded = format!("x>{}&x<{}", x0 + 0.5 * H, x0 + 1.5 * H)
            .parse()
            .unwrap();
        let err = err_of(build(&l, &s));
        assert!(err.starts_with("level 2"), "{err}");
        assert_eq!(err.lines().count(), 1);
    }

    #[test]
    fn selector_syntax() {
        for s in [
            "none",
            "z<0.004",
            "x>=0.001",
            "y<=-0.5",
            "x>2",
            "box:0,0,0,1,1,1",
            "bottom:long:0.001",
            "top:z:0",
            "z<0.004&x>0.001",
        ] {
            let sel: Selector = s.parse().unwrap();
            assert_eq!(sel.to_string(), s);
        }
        assert_eq!(
            "z<4mm".parse::<Selector>().unwrap(),
            Selector::HalfSpace {
                axis: 2,
                cmp: Cmp::Lt,
                value: 0.004
            }
        );
        for bad in [
            "",
            "w<1",
            "z<abc",
            "box:1,2,3",
            "bottom:q:1",
            "bottom:z",
            "top:z:-1",
            "none&z<1",
        ] {
            assert!(bad.parse::<Selector>().is_err(), "{bad}");
        }
    }

    #[test]
    fn deterministic_across_threads() {
        let l = labels_from(ball(24, 9.7));
        let (a, _) = build(&l, &settings(&[1, 2, 4, 8])).unwrap();
        let pool = rayon::ThreadPoolBuilder::new()
            .num_threads(1)
            .build()
            .unwrap();
        let (b, _) = pool
            .install(|| build(&l, &settings(&[1, 2, 4, 8])))
            .unwrap();
        assert_eq!(a, b);
    }
}
