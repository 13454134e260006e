//! Fill and flops of orderings of a system file's free stiffness (symbolic
//! analysis only):
//!
//! `ordering_study system.h5 [VARIANT]...`
//!
//! where VARIANT is `nd` or `nd:LEAF,MIN_SIDE,WEIGHT` (the library's geometric
//! nested dissection, [`NdParams`]) or, built with `--features metis`,
//! `metis[:KEY=VALUE,...]`: METIS_NodeND on the node graph of the free
//! stiffness, each node's free rows kept together as the library expands its
//! node order (keys seed, nseps, niter, ufactor, compress, ccorder, weight;
//! integers, 0/1 for the flags; defaults METIS' own with seed 1). Without
//! variants: the default ND and, with METIS, default METIS twice (checking the
//! permutation repeats) and a set of option variants. One line per variant
//! (ordering and symbolic seconds, nnz(L), flops), then the fewest flops.
//!
//! Measured on the muscle phantom (issue 5): METIS loses at voxel size 1
//! (2694 GFLOP default, 2153..2432 over 13 seeds with nseps=4, vs 2253 for
//! the geometric ND) and does not win by 10% at size 2 (38.4..48.3 vs 41.6),
//! so the library does not use it.
//!
//! ```text
//! cargo run --profile dev -p voxsim --features metis --example ordering_study -- system_1.h5
//! ```
use std::time::Instant;

use anyhow::bail;
use voxsim::fem::free::FreeSystem;
use voxsim::fem::ordering::{free_dof_ordering_with, NdParams};
use voxsim::fem::solver::{Ordering, SparseCholesky};

#[cfg(feature = "metis")]
mod metis {
    //! A safe wrapper of METIS_NodeND for the node graph of a free system.
    use anyhow::{anyhow, bail, ensure, Context, Result};
    use sprs::CsMat;

    /// One vertex per node with a free DOF (increasing node order), an edge
    /// where the free stiffness couples two nodes; CSR without self loops,
    /// 32-bit as METIS takes it.
    pub struct NodeGraph {
        pub xadj: Vec<i32>,
        pub adjncy: Vec<i32>,
        /// Free rows of vertex v: `row_start[v]..row_start[v + 1]`.
        pub row_start: Vec<usize>,
    }

    impl NodeGraph {
        /// From the free stiffness (CSR) and the full DOF of each free row
        /// (ascending; full DOF = 3*node + component).
        pub fn new(k: &CsMat<f64>, free_dofs: &[usize]) -> Result<Self> {
            let n = free_dofs.len();
            ensure!(
                k.rows() == n && k.is_csr(),
                "free stiffness must be {n} x {n} CSR"
            );
            ensure!(k.nnz() <= i32::MAX as usize, "too large for 32-bit METIS");
            let mut row_start = Vec::new();
            let mut vertex_of = vec![0usize; n];
            for i in 0..n {
                if i == 0 || free_dofs[i] / 3 != free_dofs[i - 1] / 3 {
                    row_start.push(i);
                }
                vertex_of[i] = row_start.len() - 1;
            }
            let nv = row_start.len();
            row_start.push(n);
            let mut xadj = vec![0i32];
            let mut adjncy = Vec::new();
            let mut mark = vec![usize::MAX; nv];
            let mut adj = Vec::new();
            for v in 0..nv {
                adj.clear();
                for i in row_start[v]..row_start[v + 1] {
                    for (j, _) in k.outer_view(i).context("row")?.iter() {
                        let u = vertex_of[j];
                        if u != v && mark[u] != v {
                            mark[u] = v;
                            adj.push(u as i32);
                        }
                    }
                }
                adj.sort_unstable();
                adjncy.extend_from_slice(&adj);
                xadj.push(adjncy.len() as i32);
            }
            Ok(NodeGraph {
                xadj,
                adjncy,
                row_start,
            })
        }

        pub fn n_vertices(&self) -> usize {
            self.xadj.len() - 1
        }

        /// Row permutation (perm[new] = old, perm_inv) from a vertex order.
        pub fn expand(&self, order: &[usize]) -> (Vec<usize>, Vec<usize>) {
            let mut perm = Vec::with_capacity(*self.row_start.last().unwrap());
            for &v in order {
                perm.extend(self.row_start[v]..self.row_start[v + 1]);
            }
            let mut perm_inv = vec![0usize; perm.len()];
            for (new, &old) in perm.iter().enumerate() {
                perm_inv[old] = new;
            }
            (perm, perm_inv)
        }
    }

    /// METIS_NodeND options; `Default` is METIS' defaults with seed 1.
    #[derive(Debug, Clone, Copy)]
    pub struct MetisParams {
        pub seed: i32,
        /// Separators tried per level, the smallest kept (METIS: 1).
        pub nseps: i32,
        /// Refinement iterations per uncoarsening level (METIS: 10).
        pub niter: i32,
        /// Allowed bisection imbalance, thousandths (METIS: 200).
        pub ufactor: i32,
        /// Merge vertices with identical adjacency (METIS: on).
        pub compress: bool,
        /// Order connected components separately (METIS: off).
        pub ccorder: bool,
        /// Vertex weight = free rows of the node (1..3) instead of 1.
        pub weight_by_rows: bool,
    }

    impl Default for MetisParams {
        fn default() -> Self {
            MetisParams {
                seed: 1,
                nseps: 1,
                niter: 10,
                ufactor: 200,
                compress: true,
                ccorder: false,
                weight_by_rows: false,
            }
        }
    }

    pub fn parse(rest: &str) -> Result<MetisParams> {
        let mut p = MetisParams::default();
        for kv in rest.split(',').filter(|s| !s.is_empty()) {
            let (k, v) = kv.split_once('=').context("metis option KEY=VALUE")?;
            let v: i32 = v.parse()?;
            match k {
                "seed" => p.seed = v,
                "nseps" => p.nseps = v,
                "niter" => p.niter = v,
                "ufactor" => p.ufactor = v,
                "compress" => p.compress = v != 0,
                "ccorder" => p.ccorder = v != 0,
                "weight" => p.weight_by_rows = v != 0,
                _ => bail!("unknown metis option {k}"),
            }
        }
        Ok(p)
    }

    /// METIS_NodeND order of the vertices (position -> vertex). METIS is
    /// serial and seeded; its random generator is a process-wide static, so
    /// concurrent calls would need a lock (this program makes one at a time).
    pub fn node_order(g: &NodeGraph, p: &MetisParams) -> Result<Vec<usize>> {
        use metis_sys as m;
        let nv = g.n_vertices();
        let mut nvtxs = i32::try_from(nv)?;
        let mut options = [0 as m::idx_t; m::METIS_NOPTIONS as usize];
        // SAFETY: options has METIS_NOPTIONS entries.
        unsafe { m::METIS_SetDefaultOptions(options.as_mut_ptr()) };
        for (k, v) in [
            (m::moptions_et_METIS_OPTION_NUMBERING, 0),
            (m::moptions_et_METIS_OPTION_SEED, p.seed),
            (m::moptions_et_METIS_OPTION_NSEPS, p.nseps),
            (m::moptions_et_METIS_OPTION_NITER, p.niter),
            (m::moptions_et_METIS_OPTION_UFACTOR, p.ufactor),
            (m::moptions_et_METIS_OPTION_COMPRESS, p.compress as i32),
            (m::moptions_et_METIS_OPTION_CCORDER, p.ccorder as i32),
        ] {
            options[k as usize] = v;
        }
        // METIS may reorder the arrays while it works: give it copies.
        let mut xadj = g.xadj.clone();
        let mut adjncy = g.adjncy.clone();
        let mut vwgt: Vec<i32> = g
            .row_start
            .windows(2)
            .map(|w| (w[1] - w[0]) as i32)
            .collect();
        let vwgt_ptr = if p.weight_by_rows {
            vwgt.as_mut_ptr()
        } else {
            std::ptr::null_mut()
        };
        let mut perm = vec![0 as m::idx_t; nv];
        let mut iperm = vec![0 as m::idx_t; nv];
        // SAFETY: xadj has nv + 1 entries, adjncy xadj[nv], vwgt (if given),
        // perm and iperm nv; the graph is symmetric without self loops
        // (built from the symmetric pattern of K, diagonal dropped); METIS
        // keeps no pointer past the call.
        let status = unsafe {
            m::METIS_NodeND(
                &mut nvtxs,
                xadj.as_mut_ptr(),
                adjncy.as_mut_ptr(),
                vwgt_ptr,
                options.as_mut_ptr(),
                perm.as_mut_ptr(),
                iperm.as_mut_ptr(),
            )
        };
        if status != m::rstatus_et_METIS_OK {
            return Err(anyhow!("METIS_NodeND failed with status {status}"));
        }
        // METIS' perm[new] = old, as faer's; check it is a permutation.
        let order: Vec<usize> = perm.iter().map(|&v| v as usize).collect();
        let mut seen = vec![false; nv];
        for &v in &order {
            ensure!(v < nv && !seen[v], "METIS_NodeND returned no permutation");
            seen[v] = true;
        }
        Ok(order)
    }
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let Some(path) = args.first() else {
        bail!("usage: ordering_study system.h5 [nd[:LEAF,MIN_SIDE,WEIGHT] | metis[:KEY=VALUE,...]]...");
    };
    let sys = voxsim::io::system::read(std::path::Path::new(path))?;
    let free = FreeSystem::new(&sys, None, None)?;
    let stiffness = free.k_csr()?;
    let mut specs: Vec<String> = args[1..].to_vec();
    if specs.is_empty() {
        specs.push("nd".into());
        if cfg!(feature = "metis") {
            specs.extend(
                [
                    "metis",
                    "metis",
                    "metis:seed=2",
                    "metis:seed=3",
                    "metis:nseps=2",
                    "metis:nseps=4",
                    "metis:niter=30",
                    "metis:ufactor=50",
                    "metis:ufactor=400",
                    "metis:compress=0",
                    "metis:ccorder=1",
                    "metis:weight=1",
                ]
                .map(String::from),
            );
        }
    }
    println!(
        "{} free DOFs, nnz(K free) {:.2} M",
        free.n(),
        stiffness.nnz() as f64 * 1e-6
    );
    #[cfg(feature = "metis")]
    let graph = metis::NodeGraph::new(stiffness, &free.free)?;
    let mut best: Option<(f64, String)> = None;
    let mut previous: Option<(String, Vec<usize>)> = None;
    for spec in &specs {
        let t = Instant::now();
        let (perm, perm_inv) = if spec == "nd" || spec.starts_with("nd:") {
            let p = match spec.strip_prefix("nd:") {
                None => NdParams::default(),
                Some(rest) => {
                    let v: Vec<&str> = rest.split(',').collect();
                    if v.len() != 3 {
                        bail!("nd:LEAF,MIN_SIDE,WEIGHT expected, found {spec}");
                    }
                    NdParams {
                        leaf: v[0].parse()?,
                        min_side: v[1].parse()?,
                        imbalance_weight: v[2].parse()?,
                    }
                }
            };
            free_dof_ordering_with(&sys.nodes, sys.voxel_size, &free.free, &p)
        } else if let Some(_options) = spec.strip_prefix("metis") {
            #[cfg(feature = "metis")]
            {
                let p = metis::parse(_options.trim_start_matches(':'))?;
                graph.expand(&metis::node_order(&graph, &p)?)
            }
            #[cfg(not(feature = "metis"))]
            bail!("variant {spec}: build with --features metis");
        } else {
            bail!("variant must be nd, nd:... or metis..., found {spec}");
        };
        let ord_s = t.elapsed().as_secs_f64();
        if let Some((prev_spec, prev_perm)) = &previous {
            if prev_spec == spec {
                println!(
                    "  {spec} repeated: {} permutation",
                    if *prev_perm == perm {
                        "same"
                    } else {
                        "DIFFERENT"
                    }
                );
            }
        }
        previous = Some((spec.clone(), perm.clone()));
        let t = Instant::now();
        let c = SparseCholesky::analyse(stiffness, &Ordering::Custom { perm, perm_inv })?;
        let sym_s = t.elapsed().as_secs_f64();
        let (f, _) = c.flops();
        println!(
            "{spec:<26} ordering {ord_s:6.3} s, symbolic {sym_s:6.3} s, nnz(L) {:8.2} M, factor {:9.2} GFLOP",
            c.nnz_l() as f64 * 1e-6,
            f * 1e-9
        );
        if best.as_ref().is_none_or(|b| f < b.0) {
            best = Some((f, spec.clone()));
        }
    }
    if let Some((f, spec)) = best {
        println!("fewest flops: {spec} ({:.2} GFLOP)", f * 1e-9);
    }
    Ok(())
}
