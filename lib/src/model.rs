//! In-memory data model shared by every stage.
//!
//! These types are what the stages hand each other; `crate::io` maps each of
//! them to exactly one HDF5 schema (see docs/formats.md). Nothing here knows
//! about files.
//!
//! Conventions (all SI):
//! - voxel-indexed arrays are `[z][y][x]` (C order), like the files;
//! - points and vectors are `[x, y, z]` in metres;
//! - `origin` is the position of the outer corner of voxel (0,0,0), so node
//!   (i,j,k) of a level with voxel size h sits at `origin + (i,j,k) * h`;
//! - DOF numbering is `3 * node + component`.

use ndarray::{Array2, Array3, Array4};

/// A labelled scan or voxelized model (schema `voxsim/labels`).
#[derive(Debug, Clone, PartialEq)]
pub struct Labels {
    /// Input intensities, `[z][y][x]`.
    pub intensity: Array3<f32>,
    /// Class per voxel (0 = background class), `[z][y][x]`.
    pub labels: Array3<u8>,
    /// 1 where the target object is, else 0, `[z][y][x]`.
    pub mask: Array3<u8>,
    /// Fuzzy membership per class, `[class][z][y][x]`, when computed.
    pub membership: Option<Array4<f32>>,
    /// The multiplicative bias field removed before classification, when
    /// one was (what was classified is intensity / bias_field), `[z][y][x]`.
    pub bias_field: Option<Array3<f32>>,
    /// Scan voxel size (x, y, z), metres.
    pub spacing: [f64; 3],
    /// Outer corner of voxel (0,0,0), metres.
    pub origin: [f64; 3],
    /// Voxel-centre index to world RAS+ metres ([`crate::geom::affine`]):
    /// the scan's orientation, or the grid frame when it had none.
    pub affine: crate::geom::affine::Affine,
    /// Names of label values (from a label map's segment names or lookup
    /// table), ascending; empty when the classes are unnamed.
    pub label_names: Vec<(u8, String)>,
    /// Intensity thresholds that separated the classes (ascending).
    pub thresholds: Vec<f64>,
    /// How the labels were made: "fcm", "otsu", "threshold", "voxelize", "phantom".
    pub method: String,
}

impl Labels {
    /// Grid size as (nx, ny, nz).
    pub fn dims_xyz(&self) -> [usize; 3] {
        let (nz, ny, nx) = self.mask.dim();
        [nx, ny, nz]
    }
}

/// The multiresolution voxel hierarchy (schema `voxsim/hierarchy`).
#[derive(Debug, Clone, PartialEq)]
pub struct Hierarchy {
    /// Scan voxel size (x, y, z), metres.
    pub spacing: [f64; 3],
    /// Outer corner of scan voxel (0,0,0), metres.
    pub origin: [f64; 3],
    /// Scan voxel-centre index to world RAS+ metres (the labels' affine);
    /// a level of scale s uses [`crate::geom::affine::coarsened`].
    pub affine: crate::geom::affine::Affine,
    /// Scan grid size (nx, ny, nz).
    pub dims: [usize; 3],
    /// Levels in ascending voxel size (finest first).
    pub levels: Vec<Level>,
}

impl Hierarchy {
    /// The level whose voxel size is `scale` scan voxels.
    pub fn level(&self, scale: u32) -> Option<&Level> {
        self.levels.iter().find(|l| l.scale == scale)
    }

    /// The level of voxel size `scale`, or an error listing the levels
    /// there are.
    pub fn require_level(&self, scale: u32) -> anyhow::Result<&Level> {
        self.level(scale).ok_or_else(|| {
            let have: Vec<String> = self.levels.iter().map(|l| l.scale.to_string()).collect();
            anyhow::anyhow!(
                "no level {scale} (the hierarchy has levels {})",
                have.join(", ")
            )
        })
    }
}

/// Corner offsets (di, dj, dk) of a voxel in VTK_HEXAHEDRON order: the node
/// order of every element (`Level::elements`, `FemSystem::elements`), the
/// shape functions and the mass-spring lattice all follow it.
pub const VTK_HEX_CORNERS: [[i32; 3]; 8] = [
    [0, 0, 0],
    [1, 0, 0],
    [1, 1, 0],
    [0, 1, 0],
    [0, 0, 1],
    [1, 0, 1],
    [1, 1, 1],
    [0, 1, 1],
];

/// One level of the hierarchy: a hexahedral mesh of equal cubes.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Level {
    /// Voxel size in scan voxels (1, 2, 4, ...).
    pub scale: u32,
    /// Voxel edge lengths (x, y, z), metres.
    pub voxel_size: [f64; 3],
    /// Number of voxels of this level's grid along x, y, z.
    pub grid_dims: [usize; 3],
    /// Occupied voxels as grid indices (i, j, k), in order of increasing
    /// (k, j, i) — z slowest.
    pub voxels: Vec<[i32; 3]>,
    /// Corner node indices per voxel, VTK_HEXAHEDRON order:
    /// (0,0,0) (1,0,0) (1,1,0) (0,1,0) (0,0,1) (1,0,1) (1,1,1) (0,1,1).
    pub elements: Vec<[u32; 8]>,
    /// Node positions (x, y, z), metres.
    pub nodes: Vec<[f64; 3]>,
    /// Lattice index (i, j, k) of each node; nodes are numbered in order of
    /// increasing (k, j, i).
    pub node_grid: Vec<[i32; 3]>,
    /// Mip-mapped mean intensity per voxel.
    pub intensity: Vec<f32>,
    /// Majority class label per voxel (material lookup).
    pub material: Vec<u8>,
    /// Node indices held fixed (boundary condition).
    pub fixed_nodes: Vec<u32>,
    /// Node indices that carry the applied load.
    pub loaded_nodes: Vec<u32>,
    /// Per loaded node, its share of the loaded surface, m^2: the integral
    /// of its shape function over the loaded scan faces (a traction t
    /// gives it the force t w). Empty: the load is spread evenly.
    pub load_weights: Vec<f64>,
    /// Per voxel, the fraction of its volume the scan object occupies
    /// (empty: every voxel full).
    pub fraction: Vec<f64>,
    /// Maps of this level's nodes into each coarser level.
    pub maps: Vec<LevelMap>,
}

/// Where each node of a fine level lies in a coarser level.
#[derive(Debug, Clone, PartialEq)]
pub struct LevelMap {
    /// Scale of the coarser level.
    pub coarse_scale: u32,
    /// Containing (or nearest) coarse element per fine node.
    pub element: Vec<u32>,
    /// Trilinear local coordinates in [0,1]^3 per fine node.
    pub local: Vec<[f64; 3]>,
    /// True where the fine node lies inside the coarse occupancy (exact map).
    pub inside: Vec<bool>,
}

/// An isotropic linear-elastic material (also an entry of the material
/// TOML, see [`crate::fem::material`]).
#[derive(Debug, Clone, PartialEq, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct Material {
    pub name: String,
    /// Class label this material applies to.
    pub label: u8,
    /// Young's modulus, Pa.
    pub youngs_modulus: f64,
    /// Poisson's ratio, dimensionless.
    pub poisson_ratio: f64,
    /// Density, kg/m^3.
    pub density: f64,
}

/// Assembled finite-element system of one level (schema `voxsim/system`).
#[derive(Debug, Clone)]
pub struct FemSystem {
    pub level: u32,
    pub voxel_size: [f64; 3],
    pub nodes: Vec<[f64; 3]>,
    pub elements: Vec<[u32; 8]>,
    /// Index into `materials` per element.
    pub element_material: Vec<u16>,
    pub materials: Vec<Material>,
    /// Stiffness, CSR, ndof x ndof, N/m.
    pub stiffness: sprs::CsMat<f64>,
    /// Lumped mass per DOF, kg.
    pub mass: Vec<f64>,
    /// Rayleigh damping C = alpha M + beta K: alpha in 1/s.
    pub alpha: f64,
    /// Rayleigh damping beta in s.
    pub beta: f64,
    /// The brick K was assembled from (the matrix-free multigrid rebuilds
    /// the same element matrices from it).
    pub element: crate::fem::element::ElementKind,
    pub fixed_nodes: Vec<u32>,
    /// Sorted DOF indices held at zero displacement.
    pub fixed_dofs: Vec<u32>,
    pub loaded_nodes: Vec<u32>,
    /// Per loaded node, its share of the loaded surface, m^2 (see
    /// [`Level::load_weights`]; empty: the load is spread evenly).
    pub load_weights: Vec<f64>,
    /// Grid-frame node positions to world RAS+ metres (the hierarchy's
    /// orientation, [`crate::geom::affine::world_from_grid`]; the identity
    /// for a scan without one). Region boxes are in world coordinates.
    pub world_from_grid: crate::geom::affine::Affine,
}

/// The fraction of a total force each of `n` loaded nodes carries: by its
/// surface share where `weights` are given (a uniform traction), evenly
/// otherwise.
pub fn load_shares(n: usize, weights: &[f64]) -> Vec<f64> {
    if weights.len() == n && n > 0 {
        let total: f64 = weights.iter().sum();
        weights.iter().map(|w| w / total).collect()
    } else {
        vec![1.0 / n.max(1) as f64; n]
    }
}

impl FemSystem {
    pub fn ndof(&self) -> usize {
        3 * self.nodes.len()
    }
}

/// How the linear solves of a run went (trajectory attributes; the
/// timings are printed, never written, so outputs stay reproducible).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct SolverReport {
    /// "direct" or "mg".
    pub method: String,
    /// Relative residual asked for (mg).
    pub tol: f64,
    /// Earlier corrections each solve could start from (mg).
    pub projection: usize,
    /// Linear solves done.
    pub solves: usize,
    /// PCG iterations over all solves, and the most in one solve (mg).
    pub iterations: usize,
    pub max_iterations: usize,
    /// Largest final relative residual ||b - A x|| / ||b|| of a solve (mg).
    pub residual: f64,
    /// Seconds in the solves and in the per-shift setup.
    pub seconds: f64,
    pub setup_seconds: f64,
    /// Of `seconds`, the solution space's share: each solve's start from
    /// the earlier solutions and the joining of its correction (mg).
    pub projection_seconds: f64,
}

impl SolverReport {
    /// One log line of the multigrid solves (None for direct).
    pub fn mg_summary(&self) -> Option<String> {
        (self.method == "mg").then(|| {
            format!(
                "mg: {} solves, {} PCG iterations (at most {} in one), largest relative residual {:.2e}; setup {:.3} s, solves {:.3} s (of which the solution space {:.3} s)",
                self.solves,
                self.iterations,
                self.max_iterations,
                self.residual,
                self.setup_seconds,
                self.seconds,
                self.projection_seconds
            )
        })
    }
}

/// Spring kinds of the paper's section 4.1.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
#[repr(u8)]
pub enum SpringKind {
    Structural = 0,
    Shear = 1,
    Flexion = 2,
}

impl SpringKind {
    pub const ALL: [SpringKind; 3] = [
        SpringKind::Structural,
        SpringKind::Shear,
        SpringKind::Flexion,
    ];
    pub fn from_code(code: u8) -> Option<Self> {
        Self::ALL.get(code as usize).copied()
    }
    pub fn name(self) -> &'static str {
        match self {
            SpringKind::Structural => "structural",
            SpringKind::Shear => "shear",
            SpringKind::Flexion => "flexion",
        }
    }
}

/// A mass-spring lattice of one level (schema `voxsim/springs`).
#[derive(Debug, Clone, PartialEq)]
pub struct SpringSystem {
    pub level: u32,
    pub voxel_size: [f64; 3],
    pub nodes: Vec<[f64; 3]>,
    pub node_grid: Vec<[i32; 3]>,
    /// The level's voxels (for per-voxel stress density and rendering).
    pub elements: Vec<[u32; 8]>,
    /// Lumped mass per node, kg.
    pub masses: Vec<f64>,
    pub pairs: Vec<[u32; 2]>,
    pub kind: Vec<SpringKind>,
    /// Rest length per spring, m.
    pub rest_length: Vec<f64>,
    /// Stiffness per spring, N/m.
    pub stiffness: Vec<f64>,
    /// Velocity damping coefficient b of eq. 2, N s/m (per unit mass: see docs).
    pub damping: f64,
    pub fixed_nodes: Vec<u32>,
    pub loaded_nodes: Vec<u32>,
}

/// How a run's time step was chosen (trajectory attributes).
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TimeStepReport {
    /// s.
    pub dt: f64,
    /// "given" (seconds from the flag, the scenario or the default) or
    /// "accuracy" (from the modes).
    pub rule: String,
    /// The accuracy rule's omega dt bound, the modes it resolved and their
    /// share of the loads' static displacement (NaN for modal runs, which
    /// resolve every mode).
    pub omega_dt: Option<f64>,
    pub modes: usize,
    pub covered: f64,
    /// Estimated time-discretization error of the scheme (relative, max
    /// over frames, mass norm over the given modes).
    pub error_estimate: Option<f64>,
}

impl TimeStepReport {
    /// A step chosen by the accuracy rule (no estimate yet).
    pub fn accuracy(dt: f64, omega_dt: f64, modes: usize, covered: f64) -> Self {
        TimeStepReport {
            dt,
            rule: "accuracy".into(),
            omega_dt: Some(omega_dt),
            modes,
            covered,
            error_estimate: None,
        }
    }
}

/// Vibration modes (schema `voxsim/modes`).
#[derive(Debug, Clone, PartialEq)]
pub struct Modes {
    pub level: u32,
    /// Eigenvalues lambda = omega^2, rad^2/s^2, ascending.
    pub eigenvalues: Vec<f64>,
    /// Mode shapes, k x ndof, M-normalized, zero at fixed DOFs.
    pub vectors: Array2<f64>,
    /// ||K phi - lambda M phi|| / ||K phi|| per mode.
    pub residuals: Vec<f64>,
    /// Shift used by the shift-invert solve, rad^2/s^2.
    pub sigma: f64,
    /// Nodes of the region the modes live on (all nodes when `None`).
    pub region_nodes: Option<Vec<u32>>,
    /// Implicitly restarted Arnoldi iterations taken.
    pub iterations: u32,
    /// Operator applications (OP x) taken; LOBPCG: V-cycles applied.
    pub operations: u32,
    /// How they were computed: "arpack-shift-invert" (sparse Cholesky) or
    /// "lobpcg-mg" (multigrid-preconditioned LOBPCG).
    pub method: String,
}

impl Modes {
    pub fn omega(&self) -> Vec<f64> {
        self.eigenvalues.iter().map(|l| l.max(0.0).sqrt()).collect()
    }
    pub fn frequencies_hz(&self) -> Vec<f64> {
        self.omega()
            .iter()
            .map(|w| w / (2.0 * std::f64::consts::PI))
            .collect()
    }
}

/// Energies of one frame, joules.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct Energy {
    pub kinetic: f64,
    /// Strain (FEM) or spring potential energy.
    pub strain: f64,
    /// Gravitational potential energy (springs; 0 for FEM without gravity).
    pub gravitational: f64,
    /// Work done by the applied loads since t = 0.
    pub external_work: f64,
    /// Energy dissipated by damping (and contact) since t = 0.
    pub damping_loss: f64,
    /// Energy removed by the time integrator's own numerical dissipation
    /// since t = 0 (the seed scheme; 0 for the others).
    pub numerical_loss: f64,
}

/// Which per-element field a trajectory carries for colouring.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StressField {
    /// von Mises stress at the element centre, Pa (FEM).
    VonMises,
    /// Spring strain energy of the voxel's springs per unit volume, J/m^3.
    Density,
}

impl StressField {
    pub fn dataset(self) -> &'static str {
        match self {
            StressField::VonMises => "stress_von_mises",
            StressField::Density => "stress_density",
        }
    }
    pub fn units(self) -> &'static str {
        match self {
            StressField::VonMises => "Pa",
            StressField::Density => "J/m^3",
        }
    }
}

/// Stored precision of trajectory frames.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Precision {
    #[default]
    F32,
    F64,
}

/// Fixed facts about a trajectory (schema `voxsim/trajectory`).
#[derive(Debug, Clone, PartialEq)]
pub struct TrajectoryHeader {
    pub level: u32,
    /// "static", "direct", "modal", "springs", "refined".
    pub method: String,
    /// Time-integration scheme ("newmark", "seed", "central", "euler", ...), or "".
    pub scheme: String,
    pub n_nodes: usize,
    pub n_elements: usize,
    pub stress_field: StressField,
    pub precision: Precision,
    pub with_velocity: bool,
}

/// One output frame.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Frame {
    /// Time, s.
    pub time: f64,
    /// Displacement from the rest shape per node, m.
    pub displacement: Vec<[f64; 3]>,
    /// Velocity per node, m/s (when the header asks for it).
    pub velocity: Option<Vec<[f64; 3]>>,
    /// Per-element stress field (see `TrajectoryHeader::stress_field`).
    pub stress: Vec<f64>,
    pub energy: Energy,
}

/// A whole trajectory in memory.
#[derive(Debug, Clone, PartialEq)]
pub struct Trajectory {
    pub header: TrajectoryHeader,
    pub frames: Vec<Frame>,
}
