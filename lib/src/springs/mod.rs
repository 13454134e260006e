//! The volumetric mass-spring model of the paper's section 4: the lattice
//! (section 4.1) and its dynamics (sections 4.2-4.4), used for the falling,
//! bouncing voxelized chair.
//!
//! - [`lattice`] builds a [`crate::model::SpringSystem`] from a hierarchy
//!   level: lumped masses at the voxel nodes and structural, shear and
//!   flexion springs;
//! - [`simulate`] integrates the lattice in time (symplectic Euler, the
//!   paper's modified midpoint method, and a linearly implicit Euler scheme)
//!   with gravity, damping and a ground plane with restitution and friction;
//! - [`scenario`] turns a run's request (scenario keys and flags) into
//!   simulation settings: the time-step and frame policy;
//! - [`stability`] bounds the lattice's highest frequency under any
//!   deformation (Lanczos on the spring graph Laplacian), which sets the
//!   explicit schemes' time-step limit.

pub mod lattice;
pub mod scenario;
pub mod simulate;
pub mod stability;
