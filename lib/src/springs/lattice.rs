//! The mass-spring lattice of the paper's section 4.1 built on one level of
//! the voxel hierarchy.
//!
//! Masses: each occupied voxel of volume V adds rho V / 8 to each of its
//! eight corner nodes (lumped mass).
//!
//! Springs, each node pair once, in this deterministic order:
//! 1. structural: node [i,j,k] to [i+1,j,k], [i,j+1,k], [i,j,k+1], for every
//!    edge of an occupied voxel; ordered by the lower node (node order), then
//!    x, y, z;
//! 2. shear: the four body diagonals of every occupied voxel,
//!    [i,j,k]-[i+1,j+1,k+1], [i+1,j,k]-[i,j+1,k+1], [i,j+1,k]-[i+1,j,k+1],
//!    [i,j,k+1]-[i+1,j+1,k]; ordered by voxel, then in that order;
//! 3. flexion: node [i,j,k] to [i+2,j,k], [i,j+2,k], [i,j,k+2] where both
//!    nodes exist in the object and the straight path between them does too
//!    (both structural edges through the middle node exist, so a flexion
//!    spring never bridges empty space, e.g. between two chair legs one voxel
//!    apart); ordered by the lower node, then x, y, z.
//!
//! Per n x n x n block: structural 3 n (n+1)^2, shear 4 n^3, flexion
//! 3 (n-1) (n+1)^2 (see [`block_counts`]).
//!
//! Stiffness per kind is given, or derived from Young's modulus E and the
//! voxel size h ([`derived_stiffness`]).

use anyhow::{bail, Result};

use crate::model::{Level, SpringKind, SpringSystem};

/// How the spring stiffnesses are chosen.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Stiffness {
    /// Stiffness per kind (structural, shear, flexion), N/m.
    PerKind([f64; 3]),
    /// Derived from Young's modulus (Pa) and the voxel size.
    Youngs(f64),
}

/// Settings of the lattice.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LatticeSettings {
    /// Density, kg/m^3.
    pub density: f64,
    pub stiffness: Stiffness,
    /// Mass-proportional velocity damping b (eq. 2 per unit mass), 1/s.
    pub damping: f64,
}

/// Spring stiffness per kind (structural, shear, flexion), N/m, from Young's
/// modulus `e` (Pa) and the voxel size, with h the edge of the cube of equal
/// volume, (hx hy hz)^(1/3):
///
/// k_structural = 8/15 E h, k_shear = 3/10 E h, k_flexion = 1/15 E h.
///
/// Why: the elastic constants of an infinite lattice of central springs are
/// C_ijkl = (1/V) sum_s k_s L_s^2 d_i d_j d_k d_l (V = h^3 per node, d the
/// spring direction). For this lattice C11 = (k_st + 4/3 k_sh + 4 k_fl)/h and
/// C12 = C44 = 4/3 k_sh / h. Central springs force the Cauchy relation
/// C12 = C44, so the closest isotropic solid has Poisson's ratio 1/4, where
/// mu = C44 = 2E/5 and C11 = 3 mu: hence k_sh = 3/10 E h and
/// k_st + 4 k_fl = 4/5 E h, split as k_fl = k_st / 8 (flexion springs only
/// resist bending). Interior-limit values: surface voxels come out softer.
pub fn derived_stiffness(e: f64, voxel_size: [f64; 3]) -> [f64; 3] {
    let h = (voxel_size[0] * voxel_size[1] * voxel_size[2]).cbrt();
    [8.0 / 15.0 * e * h, 3.0 / 10.0 * e * h, 1.0 / 15.0 * e * h]
}

/// Closed-form spring counts (structural, shear, flexion) of an n x n x n
/// block of voxels.
pub fn block_counts(n: usize) -> [usize; 3] {
    let m = n + 1;
    [
        3 * n * m * m,
        4 * n * n * n,
        3 * n.saturating_sub(1) * m * m,
    ]
}

/// Number of springs of each kind (structural, shear, flexion).
pub fn kind_counts(sys: &SpringSystem) -> [usize; 3] {
    let mut c = [0usize; 3];
    for k in &sys.kind {
        c[*k as usize] += 1;
    }
    c
}

/// VTK_HEXAHEDRON corner offsets (i, j, k).
pub use crate::model::VTK_HEX_CORNERS as CORNERS;

/// Dense lookup of nodes and voxels by lattice index over the bounding box.
struct GridIndex {
    lo: [i32; 3],
    dims: [usize; 3],
    /// Node index + 1 per lattice point (0 = absent).
    node: Vec<u32>,
    /// Voxel index + 1 per cell (0 = empty); cell (i,j,k) spans nodes i..i+1.
    cell: Vec<u32>,
}

impl GridIndex {
    fn flat(&self, p: [i32; 3]) -> Option<usize> {
        let mut idx = 0usize;
        for a in (0..3).rev() {
            let r = p[a] - self.lo[a];
            if r < 0 || r as usize >= self.dims[a] {
                return None;
            }
            idx = idx * self.dims[a] + r as usize;
        }
        Some(idx)
    }
    fn node_at(&self, p: [i32; 3]) -> Option<u32> {
        self.flat(p).and_then(|f| self.node[f].checked_sub(1))
    }
    fn cell_at(&self, p: [i32; 3]) -> Option<u32> {
        self.flat(p).and_then(|f| self.cell[f].checked_sub(1))
    }
}

fn add(p: [i32; 3], q: [i32; 3]) -> [i32; 3] {
    [p[0] + q[0], p[1] + q[1], p[2] + q[2]]
}

fn unit(axis: usize) -> [i32; 3] {
    let mut e = [0; 3];
    e[axis] = 1;
    e
}

/// Check the level's node/element tables and index its lattice.
fn index_level(level: &Level) -> Result<(GridIndex, Vec<[i32; 3]>)> {
    if level.elements.is_empty() {
        bail!(
            "level {}: no voxels: nothing to build a lattice from",
            level.scale
        );
    }
    index_lattice(&Lattice {
        scale: level.scale,
        n: level.nodes.len(),
        node_grid: &level.node_grid,
        elements: &level.elements,
    })
}

/// The parts of a level or spring system that define the lattice.
struct Lattice<'a> {
    scale: u32,
    n: usize,
    node_grid: &'a [[i32; 3]],
    elements: &'a [[u32; 8]],
}

fn index_lattice(level: &Lattice) -> Result<(GridIndex, Vec<[i32; 3]>)> {
    let n = level.n;
    if level.node_grid.is_empty() {
        bail!("level {}: no nodes", level.scale);
    }
    if level.node_grid.len() != n {
        bail!(
            "level {}: node_grid has {} rows but there are {} nodes",
            level.scale,
            level.node_grid.len(),
            n
        );
    }
    let mut lo = [i32::MAX; 3];
    let mut hi = [i32::MIN; 3];
    for g in level.node_grid {
        for a in 0..3 {
            lo[a] = lo[a].min(g[a]);
            hi[a] = hi[a].max(g[a]);
        }
    }
    let dims = [0, 1, 2].map(|a| (hi[a] as i64 - lo[a] as i64 + 1) as usize);
    let total = dims[0]
        .checked_mul(dims[1])
        .and_then(|x| x.checked_mul(dims[2]));
    let total = match total {
        Some(t) if t <= 1 << 31 => t,
        _ => bail!(
            "level {}: node lattice {:?} too large to index",
            level.scale,
            dims
        ),
    };
    let mut grid = GridIndex {
        lo,
        dims,
        node: vec![0; total],
        cell: vec![0; total],
    };
    for (i, g) in level.node_grid.iter().enumerate() {
        let f = grid.flat(*g).expect("inside bounding box");
        if grid.node[f] != 0 {
            bail!(
                "level {}: nodes {} and {} share lattice index {:?}",
                level.scale,
                grid.node[f] - 1,
                i,
                g
            );
        }
        grid.node[f] = i as u32 + 1;
    }
    let mut voxels = Vec::with_capacity(level.elements.len());
    for (e, el) in level.elements.iter().enumerate() {
        let first = el[0];
        let base = match level.node_grid.get(first as usize) {
            Some(g) => *g,
            None => bail!(
                "level {}: element {e} refers to node {first} of {n}",
                level.scale
            ),
        };
        for (c, off) in CORNERS.iter().enumerate() {
            let want = add(base, *off);
            if grid.node_at(want) != Some(el[c]) {
                bail!(
                    "level {}: element {e} corner {c} is node {} but lattice point {:?} is not that node (corners must be in VTK_HEXAHEDRON order)",
                    level.scale,
                    el[c],
                    want
                );
            }
        }
        let f = grid.flat(base).expect("checked via corners");
        if grid.cell[f] != 0 {
            bail!(
                "level {}: elements {} and {e} are the same voxel",
                level.scale,
                grid.cell[f] - 1
            );
        }
        grid.cell[f] = e as u32 + 1;
        voxels.push(base);
    }
    Ok((grid, voxels))
}

/// True when the unit edge from lattice point `p` along `axis` is an edge of
/// an occupied voxel.
fn edge_exists(grid: &GridIndex, p: [i32; 3], axis: usize) -> bool {
    let (b, c) = ((axis + 1) % 3, (axis + 2) % 3);
    for db in [-1, 0] {
        for dc in [-1, 0] {
            let mut q = p;
            q[b] += db;
            q[c] += dc;
            if grid.cell_at(q).is_some() {
                return true;
            }
        }
    }
    false
}

/// How each spring's strain energy is shared among the voxels it lies in,
/// as CSR rows per spring: (voxel, weight) with weights summing to 1 (or an
/// empty row for a spring that lies in no voxel). A unit axis edge is shared
/// equally by the (up to 4) voxels that have it; a voxel diagonal belongs to
/// its voxel; a flexion spring gives half to each of its two unit edges.
pub fn spring_voxel_weights(sys: &SpringSystem) -> Result<(Vec<u32>, Vec<(u32, f64)>)> {
    let mut offsets = vec![0u32];
    let mut entries: Vec<(u32, f64)> = Vec::new();
    if sys.elements.is_empty() {
        offsets.resize(sys.pairs.len() + 1, 0);
        return Ok((offsets, entries));
    }
    let (grid, _) = index_lattice(&Lattice {
        scale: sys.level,
        n: sys.nodes.len(),
        node_grid: &sys.node_grid,
        elements: &sys.elements,
    })?;
    let mut cells = Vec::with_capacity(4);
    for [a, b] in &sys.pairs {
        let (p, q) = (sys.node_grid[*a as usize], sys.node_grid[*b as usize]);
        let lo = [0, 1, 2].map(|i| p[i].min(q[i]));
        let d = [0, 1, 2].map(|i| (p[i] - q[i]).abs());
        let start = entries.len();
        let axis_len = d.iter().filter(|x| **x != 0).count();
        if axis_len == 1 {
            let axis = (0..3).find(|i| d[*i] != 0).unwrap_or(0);
            let len = d[axis];
            for step in 0..len {
                let mut e = lo;
                e[axis] += step;
                cells.clear();
                let (b2, c2) = ((axis + 1) % 3, (axis + 2) % 3);
                for db in [-1, 0] {
                    for dc in [-1, 0] {
                        let mut c = e;
                        c[b2] += db;
                        c[c2] += dc;
                        if let Some(v) = grid.cell_at(c) {
                            cells.push(v);
                        }
                    }
                }
                let w = 1.0 / (len as f64 * cells.len().max(1) as f64);
                entries.extend(cells.iter().map(|v| (*v, w)));
            }
        } else if d == [1, 1, 1] {
            if let Some(v) = grid.cell_at(lo) {
                entries.push((v, 1.0));
            }
        }
        // Renormalize (a flexion spring with one missing half gives all to the other).
        let total: f64 = entries[start..].iter().map(|e| e.1).sum();
        if total > 0.0 {
            for e in &mut entries[start..] {
                e.1 /= total;
            }
        }
        offsets.push(entries.len() as u32);
    }
    Ok((offsets, entries))
}

/// Build the lattice of `level`.
pub fn build(level: &Level, settings: &LatticeSettings) -> Result<SpringSystem> {
    if !(settings.density.is_finite() && settings.density > 0.0) {
        bail!(
            "density must be a positive number of kg/m^3, found {}",
            settings.density
        );
    }
    if !(settings.damping.is_finite() && settings.damping >= 0.0) {
        bail!("damping must be >= 0 (1/s), found {}", settings.damping);
    }
    let h = level.voxel_size;
    if !h.iter().all(|x| x.is_finite() && *x > 0.0) {
        bail!(
            "level {}: voxel_size must be positive, found {:?}",
            level.scale,
            h
        );
    }
    let k_kind = match settings.stiffness {
        Stiffness::PerKind(k) => k,
        Stiffness::Youngs(e) => {
            if !(e.is_finite() && e > 0.0) {
                bail!("Young's modulus must be a positive number of Pa, found {e}");
            }
            derived_stiffness(e, h)
        }
    };
    for (kind, k) in SpringKind::ALL.iter().zip(k_kind) {
        if !(k.is_finite() && k >= 0.0) {
            bail!("{} stiffness must be >= 0 N/m, found {k}", kind.name());
        }
    }
    let (grid, voxels) = index_level(level)?;
    let n = level.nodes.len();

    let mut masses = vec![0.0; n];
    let m8 = settings.density * h[0] * h[1] * h[2] / 8.0;
    for el in &level.elements {
        for &c in el {
            masses[c as usize] += m8;
        }
    }

    let mut pairs: Vec<[u32; 2]> = Vec::new();
    let mut kind = Vec::new();
    // Structural.
    for (a, g) in level.node_grid.iter().enumerate() {
        for axis in 0..3 {
            if edge_exists(&grid, *g, axis) {
                if let Some(b) = grid.node_at(add(*g, unit(axis))) {
                    pairs.push([a as u32, b]);
                    kind.push(SpringKind::Structural);
                }
            }
        }
    }
    // Shear: the four body diagonals per voxel.
    const DIAGONALS: [([i32; 3], [i32; 3]); 4] = [
        ([0, 0, 0], [1, 1, 1]),
        ([1, 0, 0], [0, 1, 1]),
        ([0, 1, 0], [1, 0, 1]),
        ([0, 0, 1], [1, 1, 0]),
    ];
    for v in &voxels {
        for (p, q) in DIAGONALS {
            let (Some(a), Some(b)) = (grid.node_at(add(*v, p)), grid.node_at(add(*v, q))) else {
                unreachable!("voxel corners were checked")
            };
            pairs.push([a, b]);
            kind.push(SpringKind::Shear);
        }
    }
    // Flexion.
    for (a, g) in level.node_grid.iter().enumerate() {
        for axis in 0..3 {
            let mid = add(*g, unit(axis));
            if edge_exists(&grid, *g, axis) && edge_exists(&grid, mid, axis) {
                if let Some(b) = grid.node_at(add(mid, unit(axis))) {
                    pairs.push([a as u32, b]);
                    kind.push(SpringKind::Flexion);
                }
            }
        }
    }

    let rest_length: Vec<f64> = pairs
        .iter()
        .map(|[a, b]| {
            let (p, q) = (level.nodes[*a as usize], level.nodes[*b as usize]);
            ((q[0] - p[0]).powi(2) + (q[1] - p[1]).powi(2) + (q[2] - p[2]).powi(2)).sqrt()
        })
        .collect();
    if let Some(s) = rest_length
        .iter()
        .position(|l| !(l.is_finite() && *l > 0.0))
    {
        bail!(
            "level {}: spring {s} has rest length {} (node positions coincide?)",
            level.scale,
            rest_length[s]
        );
    }
    let stiffness = kind.iter().map(|k| k_kind[*k as usize]).collect();
    Ok(SpringSystem {
        level: level.scale,
        voxel_size: h,
        nodes: level.nodes.clone(),
        node_grid: level.node_grid.clone(),
        elements: level.elements.clone(),
        masses,
        pairs,
        kind,
        rest_length,
        stiffness,
        damping: settings.damping,
        fixed_nodes: level.fixed_nodes.clone(),
        loaded_nodes: level.loaded_nodes.clone(),
    })
}

/// A level made of the given voxels (lattice indices, any order), with
/// nodes numbered in order of increasing (k, j, i) as the hierarchy does.
/// For tests and synthetic inputs.
pub fn level_from_voxels(voxels: &[[i32; 3]], voxel_size: [f64; 3], origin: [f64; 3]) -> Level {
    let mut vox: Vec<[i32; 3]> = voxels.to_vec();
    let zyx = |p: &[i32; 3]| (p[2], p[1], p[0]);
    vox.sort_by_key(zyx);
    vox.dedup();
    let mut pts: Vec<[i32; 3]> = vox
        .iter()
        .flat_map(|v| CORNERS.iter().map(move |c| add(*v, *c)))
        .collect();
    pts.sort_by_key(zyx);
    pts.dedup();
    let index = |p: [i32; 3]| {
        pts.binary_search_by_key(&zyx(&p), zyx)
            .expect("corner listed") as u32
    };
    let elements = vox
        .iter()
        .map(|v| CORNERS.map(|c| index(add(*v, c))))
        .collect();
    let nodes = pts
        .iter()
        .map(|p| [0, 1, 2].map(|a| origin[a] + p[a] as f64 * voxel_size[a]))
        .collect();
    let mut grid_dims = [0usize; 3];
    for v in &vox {
        for a in 0..3 {
            grid_dims[a] = grid_dims[a].max(v[a].max(0) as usize + 1);
        }
    }
    Level {
        scale: 1,
        voxel_size,
        grid_dims,
        intensity: vec![1.0; vox.len()],
        material: vec![1; vox.len()],
        voxels: vox,
        elements,
        nodes,
        node_grid: pts,
        ..Default::default()
    }
}

/// An nx x ny x nz block of voxels.
pub fn block_level(n: [i32; 3], h: f64) -> Level {
    let mut v = Vec::new();
    for k in 0..n[2] {
        for j in 0..n[1] {
            for i in 0..n[0] {
                v.push([i, j, k]);
            }
        }
    }
    level_from_voxels(&v, [h; 3], [0.0; 3])
}

/// A small chair-like shape: four legs, a seat and a back, in voxels of size
/// `h` (seat `w` x `w` voxels, legs `leg` tall, back `back` above the seat).
pub fn chair_level(w: i32, leg: i32, back: i32, h: f64) -> Level {
    let mut v = Vec::new();
    for k in 0..leg {
        for (i, j) in [(0, 0), (w - 1, 0), (0, w - 1), (w - 1, w - 1)] {
            v.push([i, j, k]);
        }
    }
    for j in 0..w {
        for i in 0..w {
            v.push([i, j, leg]);
        }
    }
    for k in leg + 1..=leg + back {
        for i in 0..w {
            v.push([i, w - 1, k]);
        }
    }
    level_from_voxels(&v, [h; 3], [0.0; 3])
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::collections::BTreeSet;

    fn settings() -> LatticeSettings {
        LatticeSettings {
            density: 1000.0,
            stiffness: Stiffness::PerKind([3.0, 2.0, 1.0]),
            damping: 0.0,
        }
    }

    #[test]
    fn block_counts_match_closed_forms() {
        for n in 1..=5 {
            let sys = build(&block_level([n, n, n], 0.01), &settings()).unwrap();
            assert_eq!(kind_counts(&sys), block_counts(n as usize), "n = {n}");
            assert_eq!(sys.nodes.len(), ((n + 1) as usize).pow(3));
        }
    }

    #[test]
    fn each_pair_once_and_lengths_by_kind() {
        let lvl = chair_level(4, 3, 3, 0.02);
        let sys = build(&lvl, &settings()).unwrap();
        let mut seen = BTreeSet::new();
        for (s, [a, b]) in sys.pairs.iter().enumerate() {
            assert_ne!(a, b);
            assert!(seen.insert((*a.min(b), *a.max(b))), "pair {s} twice");
            let want = match sys.kind[s] {
                SpringKind::Structural => 0.02,
                SpringKind::Shear => 0.02 * 3f64.sqrt(),
                SpringKind::Flexion => 0.04,
            };
            assert!((sys.rest_length[s] - want).abs() < 1e-12);
            assert_eq!(sys.stiffness[s], [3.0, 2.0, 1.0][sys.kind[s] as usize]);
        }
        // Legs are 2 voxels apart in x at w = 4: no flexion bridges empty cells.
        for (s, [a, b]) in sys.pairs.iter().enumerate() {
            if sys.kind[s] == SpringKind::Flexion {
                let (p, q) = (sys.node_grid[*a as usize], sys.node_grid[*b as usize]);
                let mid = [0, 1, 2].map(|i| (p[i] + q[i]) / 2);
                assert!(sys.node_grid.contains(&mid));
            }
        }
    }

    #[test]
    fn flexion_never_bridges_a_gap() {
        // Two voxels with one empty cell between: nodes 1 and 2 along x exist,
        // but neither the structural edge 1-2 nor flexion 0-2 / 1-3 may.
        let lvl = level_from_voxels(&[[0, 0, 0], [2, 0, 0]], [0.01; 3], [0.0; 3]);
        let sys = build(&lvl, &settings()).unwrap();
        assert_eq!(kind_counts(&sys), [24, 8, 0]);
    }

    #[test]
    fn masses_sum_to_total_and_are_lumped() {
        let lvl = chair_level(5, 4, 4, 0.01);
        let sys = build(&lvl, &settings()).unwrap();
        let total: f64 = sys.masses.iter().sum();
        let want = 1000.0 * 1e-6 * lvl.elements.len() as f64;
        assert!((total - want).abs() < 1e-12 * want);
        // A corner node of a single-voxel leg bottom gets 1/8 of a voxel mass.
        assert!((sys.masses[0] - 1000.0 * 1e-6 / 8.0).abs() < 1e-15);
    }

    #[test]
    fn derived_stiffness_gives_youngs_modulus_in_uniaxial_strain() {
        // C11 = (k_st + 4/3 k_sh + 4 k_fl)/h must be 3 mu = 6/5 E.
        let e = 2.0e6;
        let h = 0.01;
        let [ks, kd, kf] = derived_stiffness(e, [h; 3]);
        let c11 = (ks + 4.0 / 3.0 * kd + 4.0 * kf) / h;
        let c44 = 4.0 / 3.0 * kd / h;
        assert!((c11 - 1.2 * e).abs() < 1e-9 * e);
        assert!((c44 - 0.4 * e).abs() < 1e-9 * e);
    }

    #[test]
    fn bad_levels_are_errors() {
        let mut lvl = block_level([2, 2, 2], 0.01);
        lvl.elements[3].swap(0, 1);
        assert!(build(&lvl, &settings())
            .unwrap_err()
            .to_string()
            .contains("VTK_HEXAHEDRON"));
        let empty = Level::default();
        assert!(build(&empty, &settings()).is_err());
        let lvl = block_level([1, 1, 1], 0.01);
        let bad = LatticeSettings {
            density: -1.0,
            ..settings()
        };
        assert!(build(&lvl, &bad)
            .unwrap_err()
            .to_string()
            .contains("density"));
    }
}
