//! Mass-spring benchmark: prints one JSON object.
//!
//! `cargo run -p voxsim --release --example springs_bench [-- --quick]`
//! (use `RAYON_NUM_THREADS=2` for the 2-core figure). Measures the median of
//! repeated runs of: 936 frames of a ~888-node synthetic chair (the paper:
//! 93 s on a 195 MHz R10000), and spring updates per second of the chair and
//! of a ~1-million-spring block lattice.

use std::time::Instant;

use voxsim::springs::lattice::{block_level, build, chair_level, LatticeSettings, Stiffness};
use voxsim::springs::simulate::{
    place, recommended_dt, run, stability_limit, Ground, Placement, Scheme, SimSettings,
};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

fn main() {
    let quick = std::env::args().any(|a| a == "--quick");
    let reps = if quick { 1 } else { 5 };
    let ls = LatticeSettings {
        density: 600.0,
        stiffness: Stiffness::Youngs(2e5),
        damping: 1.0,
    };
    // A voxsim/springs file given as argument replaces the synthetic chair.
    let chair = match std::env::args().skip(1).find(|a| a.ends_with(".h5")) {
        Some(p) => voxsim::io::springs::read(std::path::Path::new(&p)).expect("springs file"),
        None => build(&chair_level(12, 13, 13, 0.02), &ls).expect("chair lattice"),
    };
    let pl = Placement {
        tilt: Some(([1.0, 1.0, 0.0], 0.35)),
        height: Some(0.3),
        ..Default::default()
    };
    let mut chair_runs = Vec::new();
    let mut chair_rate = Vec::new();
    let mut steps = 0;
    let mut frame_every = 0;
    let mut dt = 0.0;
    for scheme in [Scheme::Euler, Scheme::Midpoint(2), Scheme::Implicit] {
        let mut times = Vec::new();
        let mut rates = Vec::new();
        for _ in 0..reps {
            let interval = 0.004;
            let target = recommended_dt(&chair, scheme);
            frame_every = (interval / target).ceil() as usize;
            dt = interval / frame_every as f64;
            let s = SimSettings {
                scheme,
                dt,
                frame_every,
                frames: 936,
                ground: Some(Ground {
                    restitution: 0.5,
                    friction: 0.5,
                }),
                ..Default::default()
            };
            let st = place(&chair, &pl).expect("placement");
            let t0 = Instant::now();
            let sum = run(&chair, &s, st, |_| Ok(())).expect("chair run");
            let secs = t0.elapsed().as_secs_f64();
            steps = sum.steps;
            times.push(secs);
            rates.push(sum.spring_updates as f64 / secs);
        }
        chair_runs.push(format!(
            "{{\"scheme\": \"{}\", \"dt\": {dt:.4e}, \"steps\": {steps}, \"frame_every\": {frame_every}, \"seconds\": {:.4}, \"spring_updates_per_s\": {:.4e}}}",
            scheme.name(),
            median(times),
            median(rates.clone())
        ));
        chair_rate.push(median(rates));
    }

    let n = if quick { 20 } else { 46 };
    let big = build(&block_level([n, n, n], 0.01), &ls).expect("block lattice");
    let mut rates = Vec::new();
    let mut step_ms = Vec::new();
    for _ in 0..reps.min(3) {
        let dt = 0.5 * stability_limit(&big, Scheme::Euler);
        let s = SimSettings {
            dt,
            frame_every: 20,
            frames: 2,
            ..Default::default()
        };
        let st = place(
            &big,
            &Placement {
                height: Some(1.0),
                spin: [0.0, 1.0, 0.0],
                ..Default::default()
            },
        )
        .expect("placement");
        let t0 = Instant::now();
        let sum = run(&big, &s, st, |_| Ok(())).expect("block run");
        let secs = t0.elapsed().as_secs_f64();
        rates.push(sum.spring_updates as f64 / secs);
        step_ms.push(1e3 * secs / sum.steps as f64);
    }
    println!(
        "{{\"bench\": \"springs\", \"threads\": {}, \"chair\": {{\"nodes\": {}, \"springs\": {}, \"frames\": 936, \"paper_seconds\": 93.0, \"runs\": [{}]}}, \"block\": {{\"n\": {n}, \"nodes\": {}, \"springs\": {}, \"euler_step_ms\": {:.3}, \"spring_updates_per_s\": {:.4e}}}}}",
        rayon::current_num_threads(),
        chair.nodes.len(),
        chair.pairs.len(),
        chair_runs.join(", "),
        big.nodes.len(),
        big.pairs.len(),
        median(step_ms),
        median(rates)
    );
}
