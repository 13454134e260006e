//! Benchmark of the dynamics kernels (report, not assert):
//! per-frame modal superposition with k modes on n DOFs (default 20 modes,
//! 390k DOFs: the muscle at voxel size 1), and the per-step cost of the
//! modal recurrence. Prints one JSON object.
//!
//! cargo run --release -p voxsim --example bench_dynamics -- [NDOF] [MODES] [FRAMES]

use std::time::Instant;

use voxsim::dynamics::modal::{ModalBasis, ModeStepper};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .filter_map(|a| a.parse().ok())
        .collect();
    let n = args.first().copied().unwrap_or(390_000);
    let k = args.get(1).copied().unwrap_or(20);
    let frames = args.get(2).copied().unwrap_or(50);
    // Deterministic pseudo-random mode shapes (timing only).
    let mut state = 0x2545_f491_4f6c_dd1du64;
    let mut phi = vec![0.0; k * n];
    for p in phi.iter_mut() {
        state ^= state << 13;
        state ^= state >> 7;
        state ^= state << 17;
        *p = (state >> 11) as f64 / (1u64 << 53) as f64 - 0.5;
    }
    let omega: Vec<f64> = (0..k).map(|i| 100.0 * (i + 1) as f64).collect();
    let basis = ModalBasis {
        omega: omega.clone(),
        phi,
        n,
    };
    let mut u = vec![0.0; n];
    let mut times = Vec::new();
    for f in 0..frames {
        let q: Vec<f64> = (0..k).map(|i| ((f * k + i) as f64).sin()).collect();
        let t0 = Instant::now();
        basis.superpose_into(&q, &mut u);
        times.push(t0.elapsed().as_secs_f64());
    }
    let steppers: Vec<ModeStepper> = omega
        .iter()
        .map(|&w| ModeStepper::new(w, 0.05 * w, 1e-3).unwrap())
        .collect();
    let (mut q, mut v) = (vec![0.0; k], vec![0.0; k]);
    let steps = 100_000;
    let t0 = Instant::now();
    for s in 0..steps {
        let p = (s as f64 * 1e-3).sin();
        for i in 0..k {
            (q[i], v[i]) = steppers[i].step(q[i], v[i], p, p);
        }
    }
    let per_step = t0.elapsed().as_secs_f64() / steps as f64;
    paper_run();
    println!(
        "{{\"bench\": \"modal_superposition\", \"ndof\": {n}, \"modes\": {k}, \"threads\": {}, \
         \"frame_seconds_median\": {:.6e}, \"modal_step_seconds\": {:.3e}, \"checksum\": {:.6e}}}",
        rayon::current_num_threads(),
        median(times),
        per_step,
        u[n / 2] + q[0]
    );
}

/// The paper's dynamic muscle run size (450 nodes, 219 voxels, 22 frames;
/// 0.76 s on a 195 MHz R10000): a 6 x 6 x 6 voxel block (343 nodes, 216
/// voxels), bottom fixed, a step load on top, Newmark, 210 steps of 1 ms,
/// 22 frames with von Mises stresses; in memory (no file output).
fn paper_run() {
    use voxsim::dynamics::direct::{simulate, Output, Scheme};
    use voxsim::dynamics::scenario::{Overrides, Scenario};
    use voxsim::dynamics::solvers::DirectFactorizer;
    use voxsim::dynamics::{FreeSystem, LoadSet};
    use voxsim::fem::assemble::{assemble, box_level, MaterialTable};

    let t0 = Instant::now();
    let mut level = box_level([6, 6, 6], [2.64e-3; 3]);
    level.fixed_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 0)
        .collect();
    level.loaded_nodes = (0..level.nodes.len() as u32)
        .filter(|&n| level.node_grid[n as usize][2] == 6)
        .collect();
    let material = voxsim::model::Material {
        name: "muscle".into(),
        label: 1,
        youngs_modulus: 25e3,
        poisson_ratio: 0.45,
        density: 1060.0,
    };
    let sys = assemble(&level, &MaterialTable::homogeneous(material), 5.0, 0.0).unwrap();
    let fs = FreeSystem::new(&sys, None, None).unwrap();
    let fac = DirectFactorizer::new(&sys).unwrap();
    let sc = Scenario::default()
        .with_overrides(&Overrides {
            force: Some([0.0, 0.0, 1.0]),
            ..Default::default()
        })
        .unwrap();
    let loads = LoadSet::new(&fs, &sc).unwrap();
    let stress =
        |u: &[[f64; 3]]| voxsim::fem::element::von_mises_per_element(&sys, u.as_flattened());
    let mut frames = Vec::new();
    let stats = simulate(
        &fs,
        &loads,
        &sc,
        Scheme::Newmark,
        &fac,
        Output {
            with_velocity: false,
            stress: &stress,
        },
        &mut frames,
    )
    .unwrap();
    println!(
        "{{\"bench\": \"paper_direct_run\", \"nodes\": {}, \"voxels\": {}, \"frames\": {}, \"steps\": {}, \"total_seconds\": {:.4e}, \"setup_seconds\": {:.4e}, \"step_seconds_per_step\": {:.4e}, \"paper_seconds_r10000\": 0.76}}",
        sys.nodes.len(),
        sys.elements.len(),
        frames.len(),
        stats.steps,
        t0.elapsed().as_secs_f64(),
        stats.setup_seconds,
        stats.step_seconds / stats.steps.max(1) as f64
    );
}
