//! Fill and flops of orderings of a system file's free stiffness (symbolic
//! analysis only): `ordering_study system.h5 [leaf min_side weight]...`.
use voxsim::fem::ordering::{free_dof_ordering_with, NdParams};
use voxsim::fem::solver::{reduce, Ordering, SparseCholesky};

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let sys = voxsim::io::system::read(std::path::Path::new(&args[0]))?;
    let free = reduce(&sys)?;
    let mut variants = vec![NdParams::default()];
    for chunk in args[1..].chunks(3) {
        variants.push(NdParams {
            leaf: chunk[0].parse()?,
            min_side: chunk[1].parse()?,
            imbalance_weight: chunk[2].parse()?,
        });
    }
    for p in variants {
        let t = std::time::Instant::now();
        let (perm, perm_inv) =
            free_dof_ordering_with(&sys.nodes, sys.voxel_size, &free.free_dofs, &p);
        let ord_s = t.elapsed().as_secs_f64();
        let c = SparseCholesky::analyse(&free.stiffness, &Ordering::Custom { perm, perm_inv })?;
        let (f, _) = c.flops();
        println!(
            "{p:?}: ordering {ord_s:.3} s, nnz(L) {:.1} M, factor {:.1} GFLOP",
            c.nnz_l() as f64 * 1e-6,
            f * 1e-9
        );
    }
    Ok(())
}
