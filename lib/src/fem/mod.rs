//! Linear-elastic finite elements on 8-node voxel bricks (the paper's
//! muscle model): element matrices, global assembly, sparse Cholesky and the
//! static solve.

pub mod assemble;
pub mod composite;
pub mod element;
pub mod free;
pub mod material;
pub mod ordering;
pub mod solver;
pub mod statics;

#[cfg(test)]
mod verification;
