//! Multigrid benchmark: where a V-cycle's time goes, on a system file.
//!
//! Usage: mg_bench SYSTEM.h5 [--reps N] [--degree D] [--lower L] [--coarsest C] [--lanczos S] [--thin F]
//!
//! Prints one JSON object: hierarchy setup, per-level DOFs, the median
//! time of a fine-level apply, a smoother sweep, the transfers, the
//! coarsest solve and a whole V-cycle, and a static PCG solve (top-loaded
//! as the pipeline's 1000 N case) with its iterations.

use std::sync::Arc;
use std::time::Instant;

use voxsim::mg::{MgHierarchy, MgSettings, MgSolver};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines()
                .find(|l| l.starts_with("VmHWM:"))
                .and_then(|l| l.split_whitespace().nth(1)?.parse::<f64>().ok())
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

/// The value after `name` in `args`, or `default`.
fn option<T: std::str::FromStr>(args: &[String], name: &str, default: T) -> T {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1))
        .and_then(|v| v.parse().ok())
        .unwrap_or(default)
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let path = args
        .first()
        .ok_or_else(|| anyhow::anyhow!("usage: mg_bench SYSTEM.h5 [--reps N] [--degree D] [--lower L] [--coarsest C] [--lanczos S] [--thin F]"))?;
    let opt = |name: &str, default: usize| option(&args, name, default);
    let opt_f64 = |name: &str, default: f64| option(&args, name, default);
    let reps = opt("--reps", 7);
    let t = Instant::now();
    let mut sys = voxsim::io::system::read(std::path::Path::new(path))?;
    let read = t.elapsed().as_secs_f64();
    sys.stiffness = sprs::CsMat::zero((0, 0));
    let base = MgSettings::for_materials(&sys.materials);
    let settings = MgSettings {
        degree: opt("--degree", base.degree),
        coarsest_dofs: opt("--coarsest", base.coarsest_dofs),
        lower: opt_f64("--lower", base.lower),
        lanczos_steps: opt("--lanczos", base.lanczos_steps),
        thin_fraction: opt_f64("--thin", base.thin_fraction),
        ..base
    };
    let t = Instant::now();
    let hier = Arc::new(MgHierarchy::new(&sys, settings)?);
    let setup = t.elapsed().as_secs_f64();
    let t = Instant::now();
    let solver = MgSolver::new(hier.clone(), 1.0, 0.0, 1e-8, 1000)?;
    let shift_setup = t.elapsed().as_secs_f64();
    let n = hier.fine.ndof();
    let x: Vec<f64> = (0..n)
        .map(|d| {
            if hier.fine.free[d] {
                ((d * 7919) % 23) as f64 - 11.0
            } else {
                0.0
            }
        })
        .collect();
    let mut y = vec![0.0; n];
    let time = |f: &mut dyn FnMut()| -> f64 {
        median(
            (0..reps)
                .map(|_| {
                    let t = Instant::now();
                    f();
                    t.elapsed().as_secs_f64()
                })
                .collect(),
        )
    };
    let apply = time(&mut || solver.apply_fine(&x, &mut y));
    let level_apply: Vec<f64> = (0..hier.n_levels())
        .map(|l| {
            let nl = 3 * hier.grids[l].n_nodes();
            let xl: Vec<f64> = (0..nl).map(|d| ((d * 7919) % 23) as f64 - 11.0).collect();
            let xl: Vec<f64> = if l == 0 { x.clone() } else { xl };
            let mut yl = vec![0.0; nl];
            time(&mut || solver.apply_level(l, &xl, &mut yl))
        })
        .collect();
    let mut z = vec![0.0; n];
    let vcycle = time(&mut || solver.precondition(&x, &mut z));
    // The eigensolver's cycle: no patches, the fine smoother in f32.
    let x32: Vec<f32> = x.iter().map(|&v| v as f32).collect();
    let mut y32 = vec![0.0f32; n];
    let apply_f32 = time(&mut || hier.fine.apply_f32(1.0, 0.0, &x32, &mut y32));
    let eigen_cycle = MgSolver::single_precision(hier.clone(), 1.0, 0.0, 1e-8, 1)?;
    let vcycle_eigen = time(&mut || eigen_cycle.precondition(&x, &mut z));
    let (mut restrict, mut prolong) = (0.0, 0.0);
    if let Some(p) = hier.prolongations.first() {
        let mut xc = vec![0.0; 3 * p.n_coarse];
        restrict = time(&mut || p.restrict(&x, &mut xc));
        prolong = time(&mut || p.prolong_add(&xc, &mut y, Some(&hier.fine.free)));
    }
    // The pipeline's static case: 1000 N along z on the loaded nodes.
    let mut f = vec![0.0; n];
    let share = 1000.0 / sys.loaded_nodes.len().max(1) as f64;
    for &node in &sys.loaded_nodes {
        if hier.fine.free[3 * node as usize + 2] {
            f[3 * node as usize + 2] = share;
        }
    }
    if args.iter().any(|a| a == "--gravity") {
        for d in 0..n {
            f[d] = if d % 3 == 2 && hier.fine.free[d] {
                hier.fine.mass[d] * 9.81
            } else {
                0.0
            };
        }
    }
    let mut u = vec![0.0; n];
    let t = Instant::now();
    let stats = solver.solve(&f, &mut u)?;
    let solve = t.elapsed().as_secs_f64();
    // Fine-level bytes an apply streams at least once: x, y, elements,
    // node-element lists, mass and masks.
    let flops_apply = 2.0 * 72.0 * (8 * hier.fine.elements.len()) as f64;
    println!(
        "{{\"bench\": \"mg\", \"system\": {:?}, \"free_dofs\": {}, \"level_dofs\": {:?}, \"degree\": {}, \"lower\": {}, \"read_s\": {:.3}, \"setup_s\": {:.4}, \"shift_setup_s\": {:.4}, \"apply_s\": {:.5}, \"apply_gflops\": {:.2}, \"level_apply_s\": {:?}, \"band_nodes\": {:?}, \"level_nodes\": {:?}, \"lambda_max\": {:?}, \"vcycle_s\": {:.5}, \"apply_f32_s\": {:.5}, \"vcycle_eigen_s\": {:.5}, \"restrict_s\": {:.5}, \"prolong_s\": {:.5}, \"static_solve_s\": {:.3}, \"iterations\": {}, \"residual\": {:.3e}, \"peak_rss_mib\": {:.0}}}",
        path,
        hier.free_dofs().len(),
        hier.level_dofs(),
        settings.degree,
        settings.lower,
        read,
        setup,
        shift_setup,
        apply,
        flops_apply / apply / 1e9,
        level_apply
            .iter()
            .map(|t| (t * 1e6).round() / 1e6)
            .collect::<Vec<_>>(),
        hier.band_nodes(),
        hier.grids.iter().map(|g| g.n_nodes()).collect::<Vec<_>>(),
        (0..hier.n_levels().saturating_sub(1))
            .map(|l| solver.lambda_max(l))
            .collect::<Vec<_>>(),
        vcycle,
        apply_f32,
        vcycle_eigen,
        restrict,
        prolong,
        solve,
        stats.iterations,
        stats.relative_residual,
        peak_rss_mib()
    );
    Ok(())
}
