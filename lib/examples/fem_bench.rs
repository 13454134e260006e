//! FEM benchmark: assembly, factorization and modes timings as JSON lines.
//!
//! Usage:
//!   cargo run --release -p voxsim --example fem_bench -- --box 50 50 50 [--modes 20] [--amd]
//!   cargo run --release -p voxsim --example fem_bench -- system_1.h5 system_2.h5 ...
//!
//! For a box, the bottom face is fixed and the top face loaded. For system
//! files (from vx-assemble), assembly is redone from the stored mesh with the
//! stored material so its time is measured too. One JSON object per case on
//! stdout; peak RSS (VmHWM) is process-wide, so run one case per process for
//! per-case memory. The factorization uses nested dissection of the mesh;
//! `--amd` also times compressed AMD for comparison.

use std::time::Instant;

use voxsim::eigen::modes::{compute_modes, ModeSettings};
use voxsim::fem::assemble::{assemble_timed, box_level, MaterialTable};
use voxsim::fem::free::FreeSystem;
use voxsim::fem::solver::SparseCholesky;
use voxsim::model::{Level, Material};

fn peak_rss_mib() -> f64 {
    std::fs::read_to_string("/proc/self/status")
        .ok()
        .and_then(|s| {
            s.lines().find(|l| l.starts_with("VmHWM:")).and_then(|l| {
                l.split_whitespace()
                    .nth(1)
                    .and_then(|v| v.parse::<f64>().ok())
            })
        })
        .map(|kb| kb / 1024.0)
        .unwrap_or(f64::NAN)
}

fn run_case(
    name: &str,
    level: &Level,
    table: &MaterialTable,
    k: usize,
    compare_amd: bool,
) -> anyhow::Result<()> {
    let t = Instant::now();
    let (sys, at) = assemble_timed(level, table, 0.0, 0.0)?;
    let assembly = t.elapsed().as_secs_f64();
    let free = FreeSystem::new(&sys, None, None)?;
    let stiffness = free.k_csr()?;
    let mut amd_json = "null".to_string();
    if compare_amd {
        let t = Instant::now();
        let c = SparseCholesky::factor(stiffness)?;
        let ft = c.timings();
        amd_json = format!(
            r#"{{"ordering_s":{:.3},"symbolic_s":{:.3},"numeric_s":{:.3},"total_s":{:.3},"nnz_l":{}}}"#,
            ft.ordering,
            ft.symbolic,
            ft.numeric,
            t.elapsed().as_secs_f64(),
            c.nnz_l()
        );
    }
    let t = Instant::now();
    let chol = free.factor(stiffness)?;
    let factor_total = t.elapsed().as_secs_f64();
    let ft = chol.timings();
    let mut rhs: Vec<f64> = (0..free.n()).map(|i| ((i % 13) as f64) - 6.0).collect();
    // Median of 5 single-vector solves.
    let median = |f: &mut dyn FnMut()| {
        let mut times: Vec<f64> = (0..5)
            .map(|_| {
                let t = Instant::now();
                f();
                t.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        times[2]
    };
    let b0 = rhs.clone();
    let solve = median(&mut || {
        rhs.copy_from_slice(&b0);
        chol.solve_in_place(&mut rhs)
    });

    let nnz_l = chol.nnz_l();
    let (factor_flops, solve_flops) = chol.flops();
    let supernodal = chol.is_supernodal();
    drop(chol);
    let modes_json = if k > 0 {
        let t = Instant::now();
        let (m, mt) = compute_modes(
            &sys,
            &ModeSettings {
                k,
                ..Default::default()
            },
        )?;
        let total = t.elapsed().as_secs_f64();
        format!(
            r#"{{"k":{k},"total_s":{total:.3},"factor_numeric_s":{:.3},"arpack_s":{:.3},"solves_s":{:.3},"iterations":{},"operations":{},"max_residual":{:.3e},"f1_hz":{:.6}}}"#,
            mt.factor.numeric,
            mt.arpack,
            mt.solves,
            m.iterations,
            m.operations,
            m.residuals.iter().fold(0.0f64, |a, b| a.max(*b)),
            m.frequencies_hz()[0]
        )
    } else {
        "null".to_string()
    };
    println!(
        r#"{{"case":"{name}","threads":{},"nodes":{},"elements":{},"ndof":{},"free_dof":{},"assembly_s":{assembly:.3},"pattern_s":{:.3},"values_s":{:.3},"nnz_k":{},"ordering_s":{:.3},"symbolic_s":{:.3},"numeric_s":{:.3},"factor_total_s":{factor_total:.3},"nnz_l":{},"factor_gflop":{:.2},"factor_gflops":{:.2},"supernodal":{},"solve_s":{solve:.4},"solve_gflops":{:.2},"amd":{amd_json},"modes":{modes_json},"peak_rss_mib":{:.0}}}"#,
        rayon::current_num_threads(),
        sys.nodes.len(),
        sys.elements.len(),
        sys.ndof(),
        free.n(),
        at.pattern,
        at.values,
        sys.stiffness.nnz(),
        ft.ordering,
        ft.symbolic,
        ft.numeric,
        nnz_l,
        factor_flops * 1e-9,
        factor_flops * 1e-9 / ft.numeric.max(1e-9),
        supernodal,
        solve_flops * 1e-9 / solve.max(1e-9),
        peak_rss_mib()
    );
    Ok(())
}

fn main() -> anyhow::Result<()> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let mut k = 20usize;
    let mut compare_amd = false;
    let mut cases: Vec<(String, Level, MaterialTable)> = Vec::new();
    let muscle = Material {
        name: "muscle".into(),
        label: 1,
        youngs_modulus: 25e3,
        poisson_ratio: 0.45,
        density: 1060.0,
    };
    let mut i = 0;
    while i < args.len() {
        match args[i].as_str() {
            "--modes" => {
                k = args
                    .get(i + 1)
                    .and_then(|v| v.parse().ok())
                    .ok_or_else(|| anyhow::anyhow!("--modes N"))?;
                i += 2;
            }
            "--amd" => {
                compare_amd = true;
                i += 1;
            }
            "--box" => {
                let d: Vec<usize> = (1..=3)
                    .map(|j| args.get(i + j).and_then(|v| v.parse().ok()))
                    .collect::<Option<_>>()
                    .ok_or_else(|| anyhow::anyhow!("--box NX NY NZ"))?;
                let mut level = box_level([d[0], d[1], d[2]], [1e-3; 3]);
                level.fixed_nodes = (0..level.nodes.len() as u32)
                    .filter(|&n| level.node_grid[n as usize][2] == 0)
                    .collect();
                level.loaded_nodes = (0..level.nodes.len() as u32)
                    .filter(|&n| level.node_grid[n as usize][2] == d[2] as i32)
                    .collect();
                cases.push((
                    format!("box {}x{}x{}", d[0], d[1], d[2]),
                    level,
                    MaterialTable::homogeneous(muscle.clone()),
                ));
                i += 4;
            }
            path => {
                let sys = voxsim::io::system::read(std::path::Path::new(path))?;
                let level = Level {
                    scale: sys.level,
                    voxel_size: sys.voxel_size,
                    elements: sys.elements.clone(),
                    nodes: sys.nodes.clone(),
                    material: sys
                        .element_material
                        .iter()
                        .map(|&m| sys.materials[m as usize].label)
                        .collect(),
                    fixed_nodes: sys.fixed_nodes.clone(),
                    loaded_nodes: sys.loaded_nodes.clone(),
                    ..Default::default()
                };
                let table = MaterialTable {
                    materials: sys.materials.clone(),
                    fallback: None,
                    element: sys.element,
                };
                cases.push((path.to_string(), level, table));
                i += 1;
            }
        }
    }
    if cases.is_empty() {
        cases.push((
            "box 50x50x50".into(),
            box_level([50, 50, 50], [1e-3; 3]),
            MaterialTable::homogeneous(muscle),
        ));
        if let Some((_, l, _)) = cases.last_mut() {
            l.fixed_nodes = (0..l.nodes.len() as u32)
                .filter(|&n| l.node_grid[n as usize][2] == 0)
                .collect();
        }
    }
    for (name, level, table) in &cases {
        run_case(name, level, table, k, compare_amd)?;
    }
    Ok(())
}
