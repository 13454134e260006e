//! Where the multigrid V-cycle is weak on a system file: its slowest
//! error, found by running the cycle as a stationary iteration.
//!
//! Usage: mg_slow_mode SYSTEM.h5 [--iterations N]
//!
//! Prints one JSON object: the cycle's convergence factor (the stationary
//! iteration's last A-norm reduction), how many fine nodes hold half and
//! 90 % of that error's energy, and the position and voxel-grid index of
//! the node holding most. A factor far above the bulk's (under 0.3 on a
//! block) carried by a handful of nodes is a local feature of the voxel
//! model (a slender spike, a voxel on an edge) that the smoother and the
//! coarse levels both miss; PCG then spends a few iterations per feature.

use std::sync::Arc;

use voxsim::mg::{MgHierarchy, MgSettings, MgSolver};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .ok_or_else(|| anyhow::anyhow!("usage: mg_slow_mode SYSTEM.h5 [--iterations N]"))?;
    let iterations = args
        .iter()
        .position(|a| a == "--iterations")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(30);
    let mut sys = voxsim::io::system::read(std::path::Path::new(path))?;
    sys.stiffness = sprs::CsMat::zero((0, 0));
    let hier = Arc::new(MgHierarchy::new(
        &sys,
        MgSettings::for_materials(&sys.materials),
    )?);
    let solver = MgSolver::new(hier, 1.0, 0.0, 1e-8, 1)?;
    let slow = solver.slowest_error(iterations);
    let half = slow.nodes_holding(0.5);
    let most = half[0];
    let p = sys.nodes[most];
    let h = sys.voxel_size;
    println!(
        "{{\"bench\": \"mg_slow_mode\", \"system\": {path:?}, \"nodes\": {}, \"iterations\": {iterations}, \"factor\": {:.4}, \"nodes_half_energy\": {}, \"nodes_90_energy\": {}, \"top_node_share\": {:.4}, \"top_node_position_m\": [{:.6}, {:.6}, {:.6}], \"top_node_grid\": [{}, {}, {}]}}",
        sys.nodes.len(),
        slow.factor,
        half.len(),
        slow.nodes_holding(0.9).len(),
        slow.node_energy[most],
        p[0],
        p[1],
        p[2],
        (p[0] / h[0]).round(),
        (p[1] / h[1]).round(),
        (p[2] / h[2]).round(),
    );
    Ok(())
}
