//! Where the multigrid V-cycle is weak on a system file: its slowest
//! error, found by running the cycle as a stationary iteration.
//!
//! Usage: mg_slow_mode SYSTEM.h5 [--iterations N] [--thin F] [--solve]
//!
//! `--thin F` sets the patch smoother's fraction (`MgSettings::thin_fraction`,
//! 0 turns the patches off); `--solve` also runs one static solve (1000 N
//! along z over the loaded nodes) and prints its PCG iterations to stderr.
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
    // --thin F: the patch smoother's fraction (0 turns it off).
    let thin = args
        .iter()
        .position(|a| a == "--thin")
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok());
    let mut sys = voxsim::io::system::read(std::path::Path::new(path))?;
    sys.stiffness = sprs::CsMat::zero((0, 0));
    let mut settings = MgSettings::for_materials(&sys.materials);
    if let Some(thin) = thin {
        settings.thin_fraction = thin;
    }
    let hier = Arc::new(MgHierarchy::new(&sys, settings)?);
    let mut solver = MgSolver::new(hier, 1.0, 0.0, 1e-8, 1)?;
    if args.iter().any(|a| a == "--solve") {
        // 1000 N along z over the loaded nodes, as the bench's static run.
        let mut rhs = vec![0.0; 3 * sys.nodes.len()];
        let total: f64 = if sys.load_weights.is_empty() {
            sys.loaded_nodes.len() as f64
        } else {
            sys.load_weights.iter().sum()
        };
        for (i, &n) in sys.loaded_nodes.iter().enumerate() {
            let w = sys.load_weights.get(i).copied().unwrap_or(1.0);
            rhs[3 * n as usize + 2] = 1000.0 * w / total;
        }
        solver.max_iter = 500;
        let mut x = vec![0.0; rhs.len()];
        let st = solver.solve(&rhs, &mut x)?;
        eprintln!(
            "solve: {} iterations, {:.2} s, setup {:.2} s + {:.2} s",
            st.iterations,
            st.seconds,
            solver.hierarchy().setup_seconds,
            solver.setup_seconds
        );
    }
    let slow = solver.slowest_error(iterations);
    let half = slow.nodes_holding(0.5);
    let most = half[0];
    let p = sys.nodes[most];
    let h = sys.voxel_size;
    println!(
        "{{\"bench\": \"mg_slow_mode\", \"system\": {path:?}, \"nodes\": {}, \"iterations\": {iterations}, \"factor\": {:.4}, \"nodes_half_energy\": {}, \"nodes_90_energy\": {}, \"top_node_share\": {:.4}, \"top_node_position_m\": [{:.6}, {:.6}, {:.6}], \"top_node_grid\": [{}, {}, {}], \"patches\": {}, \"patch_nodes\": {}}}",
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
        solver.patch_counts().0,
        solver.patch_counts().1,
    );
    Ok(())
}
