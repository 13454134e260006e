//! Mass-spring benchmark: prints one JSON record per line
//! (`{"name", "value", "unit", "sizes"}`), medians of repeated runs.
//!
//! `cargo run -p voxsim --release --example springs_bench -- [--quick]
//! [CHAIR.h5] [--no-chair] [--sizes 8,12,...] [--threads 1,2]`
//!
//! - the chair: 936 frames (4 ms apart) of a voxsim/springs file (as made by
//!   pipelines/chair.mk; without one, a synthetic chair-like lattice) with
//!   the pipeline's drop (height 0.3 m, tilted 20 degrees about (1,1,0),
//!   spin 2 rad/s about y, ground restitution and friction 0.5), for each
//!   scheme: seconds of simulation (frames made in memory, not written) and
//!   spring updates per second. The paper: 93 s with display on a 195 MHz
//!   R10000 for its 888-node chair.
//! - block lattices of n x n x n voxels (n up to 47: 1,058,108 springs):
//!   time per symplectic Euler step and spring updates per second at each
//!   thread count, to show how the cost grows with the number of springs.

use std::time::Instant;

use voxsim::model::SpringSystem;
use voxsim::springs::lattice::{
    block_counts, block_level, build, chair_level, LatticeSettings, Stiffness,
};
use voxsim::springs::simulate::{
    place, recommended_dt, run, stability_limit, Ground, Placement, Scheme, SimSettings,
};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    let n = v.len();
    if n % 2 == 1 {
        v[n / 2]
    } else {
        0.5 * (v[n / 2 - 1] + v[n / 2])
    }
}

/// One JSON record: the median `value` of `runs` runs.
fn record(name: &str, value: f64, unit: &str, runs: usize, sizes: &[(&str, f64)]) {
    let sizes: Vec<String> = sizes.iter().map(|(k, v)| format!("\"{k}\": {v}")).collect();
    println!(
        "{{\"name\": \"{name}\", \"value\": {value:.6e}, \"unit\": \"{unit}\", \"runs\": {runs}, \"sizes\": {{{}}}}}",
        sizes.join(", ")
    );
}

fn list(args: &[String], flag: &str, default: &[usize]) -> Vec<usize> {
    match args.iter().position(|a| a == flag) {
        Some(i) => args
            .get(i + 1)
            .map(|s| {
                s.split(',')
                    .map(|p| {
                        p.trim()
                            .parse()
                            .expect("a comma-separated list of integers")
                    })
                    .collect()
            })
            .expect("a list after the flag"),
        None => default.to_vec(),
    }
}

fn chair(sys: &SpringSystem, reps: usize) {
    let tilt = 20f64.to_radians();
    let pl = Placement {
        tilt: Some(([1.0, 1.0, 0.0], tilt)),
        height: Some(0.3),
        spin: [0.0, 2.0, 0.0],
        ..Default::default()
    };
    let sizes = [
        ("nodes", sys.nodes.len() as f64),
        ("springs", sys.pairs.len() as f64),
        ("frames", 936.0),
    ];
    for scheme in [Scheme::Euler, Scheme::Midpoint(2), Scheme::Implicit] {
        let interval = 0.004;
        let frame_every = (interval / recommended_dt(sys, scheme)).ceil().max(1.0) as usize;
        let s = SimSettings {
            scheme,
            dt: interval / frame_every as f64,
            frame_every,
            frames: 936,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            ..Default::default()
        };
        let mut times = Vec::new();
        let mut rates = Vec::new();
        let mut steps = 0;
        for _ in 0..reps {
            let st = place(sys, &pl).expect("placement");
            let t0 = Instant::now();
            let sum = run(sys, &s, st, |_| Ok(())).expect("chair run");
            let secs = t0.elapsed().as_secs_f64();
            steps = sum.steps;
            times.push(secs);
            rates.push(sum.spring_updates as f64 / secs);
        }
        let name = scheme.name();
        let mut sz = sizes.to_vec();
        sz.push(("steps", steps as f64));
        sz.push(("steps_per_frame", frame_every as f64));
        record(
            &format!("chair.{name}.seconds"),
            median(times),
            "s",
            reps,
            &sz,
        );
        record(
            &format!("chair.{name}.spring_updates_per_s"),
            median(rates),
            "1/s",
            reps,
            &sz,
        );
    }
}

/// Seconds per Euler step of `sys`: the time between the first frame and
/// the last (so building the stepping tables and the first frame are left
/// out; one frame's energies, about one step's work, stay in).
fn block_step_seconds(sys: &SpringSystem, steps: usize) -> f64 {
    let s = SimSettings {
        dt: 0.5 * stability_limit(sys, Scheme::Euler),
        frame_every: steps,
        frames: 2,
        ..Default::default()
    };
    let st = place(
        sys,
        &Placement {
            height: Some(1.0),
            spin: [0.0, 1.0, 0.0],
            ..Default::default()
        },
    )
    .expect("placement");
    let mut first = None;
    let mut last = None;
    run(sys, &s, st, |_| {
        match first {
            None => first = Some(Instant::now()),
            Some(_) => last = Some(Instant::now()),
        }
        Ok(())
    })
    .expect("block run");
    let (first, last) = (first.expect("first frame"), last.expect("last frame"));
    last.duration_since(first).as_secs_f64() / steps as f64
}

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let quick = args.iter().any(|a| a == "--quick");
    let reps = if quick { 3 } else { 5 };
    let ls = LatticeSettings {
        density: 600.0,
        stiffness: Stiffness::Youngs(1e6),
        damping: 2.0,
    };
    // A voxsim/springs file given as argument replaces the synthetic chair.
    let sys = match args.iter().find(|a| a.ends_with(".h5")) {
        Some(p) => voxsim::io::springs::read(std::path::Path::new(p)).expect("springs file"),
        None => build(&chair_level(12, 13, 13, 0.02), &ls).expect("chair lattice"),
    };
    if !args.iter().any(|a| a == "--no-chair") {
        chair(&sys, reps);
    }

    let sizes = list(&args, "--sizes", &[8, 12, 18, 26, 36, 47]);
    let threads = list(&args, "--threads", &[1, 2]);
    for &n in &sizes {
        let big = build(&block_level([n as i32; 3], 0.01), &ls).expect("block lattice");
        let springs = big.pairs.len();
        assert_eq!(springs, block_counts(n).iter().sum::<usize>());
        // About 3e7 spring updates a run.
        let steps = (3e7 / springs as f64).clamp(20.0, 2000.0) as usize;
        for &t in &threads {
            let pool = rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .expect("thread pool");
            let lattice_reps = reps.min(3);
            let per_step: Vec<f64> = (0..lattice_reps)
                .map(|_| pool.install(|| block_step_seconds(&big, steps)))
                .collect();
            let step = median(per_step);
            let sz = [
                ("n", n as f64),
                ("nodes", big.nodes.len() as f64),
                ("springs", springs as f64),
                ("threads", t as f64),
                ("steps", steps as f64),
            ];
            record(
                &format!("lattice.n{n}.threads{t}.step_ms"),
                1e3 * step,
                "ms",
                lattice_reps,
                &sz,
            );
            record(
                &format!("lattice.n{n}.threads{t}.spring_updates_per_s"),
                springs as f64 / step,
                "1/s",
                lattice_reps,
                &sz,
            );
        }
    }
}
