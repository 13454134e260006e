use super::*;
use crate::model::SpringKind;
use crate::springs::lattice::{block_level, build, chair_level, LatticeSettings, Stiffness};

fn two_masses(m1: f64, m2: f64, k: f64, stretch: f64) -> (SpringSystem, State) {
    let sys = SpringSystem {
        level: 1,
        voxel_size: [1.0; 3],
        nodes: vec![[0.0; 3], [1.0, 0.0, 0.0]],
        node_grid: vec![[0, 0, 0], [1, 0, 0]],
        elements: vec![],
        masses: vec![m1, m2],
        pairs: vec![[0, 1]],
        kind: vec![SpringKind::Structural],
        rest_length: vec![1.0],
        stiffness: vec![k],
        damping: 0.0,
        fixed_nodes: vec![],
        loaded_nodes: vec![],
    };
    let st = State {
        x: vec![[0.0; 3], [1.0 + stretch, 0.0, 0.0]],
        v: vec![[0.0; 3]; 2],
    };
    (sys, st)
}

fn collect(sys: &SpringSystem, s: &SimSettings, st: State) -> (Vec<Frame>, RunSummary) {
    let mut frames = Vec::new();
    let sum = run(sys, s, st, |f| {
        frames.push(f);
        Ok(())
    })
    .unwrap();
    (frames, sum)
}

fn no_gravity(scheme: Scheme, dt: f64, frames: usize) -> SimSettings {
    SimSettings {
        scheme,
        dt,
        frames,
        gravity: [0.0; 3],
        ..Default::default()
    }
}

/// Extension of the spring over time from the frames.
fn extension(frames: &[Frame]) -> Vec<(f64, f64)> {
    frames
        .iter()
        .map(|f| {
            (
                f.time,
                1.0 + f.displacement[1][0] - f.displacement[0][0] - 1.0,
            )
        })
        .collect()
}

#[test]
fn single_spring_frequency_is_sqrt_k_over_mu() {
    let (m1, m2, k): (f64, f64, f64) = (2.0, 3.0, 600.0);
    let omega = (k / (m1 * m2 / (m1 + m2))).sqrt();
    let (sys, st) = two_masses(m1, m2, k, 0.01);
    let dt = 0.002 / omega;
    let periods = 20.0;
    let steps = (periods * 2.0 * std::f64::consts::PI / omega / dt) as usize;
    let (frames, _) = collect(&sys, &no_gravity(Scheme::Euler, dt, steps + 1), st);
    // Upward zero crossings of the extension, linearly interpolated.
    let e = extension(&frames);
    let mut ups = Vec::new();
    for w in e.windows(2) {
        if w[0].1 < 0.0 && w[1].1 >= 0.0 {
            ups.push(w[0].0 + (w[1].0 - w[0].0) * (-w[0].1) / (w[1].1 - w[0].1));
        }
    }
    assert!(ups.len() >= 15);
    let period = (ups[ups.len() - 1] - ups[0]) / (ups.len() - 1) as f64;
    let measured = 2.0 * std::f64::consts::PI / period;
    assert!(
        (measured / omega - 1.0).abs() < 1e-3,
        "omega {measured} vs {omega}"
    );
}

#[test]
fn lattice_at_rest_without_gravity_stays_exactly_at_rest() {
    let lvl = chair_level(4, 3, 3, 0.02);
    let ls = LatticeSettings {
        density: 500.0,
        stiffness: Stiffness::Youngs(1e5),
        damping: 0.5,
    };
    let sys = build(&lvl, &ls).unwrap();
    for scheme in [Scheme::Euler, Scheme::Midpoint(4), Scheme::Implicit] {
        let dt = 0.5 * stability_limit(&sys, Scheme::Euler);
        let st = place(&sys, &Placement::default()).unwrap();
        let (frames, _) = collect(
            &sys,
            &SimSettings {
                frame_every: 10,
                ..no_gravity(scheme, dt, 20)
            },
            st,
        );
        for f in &frames {
            assert!(f.displacement.iter().all(|d| *d == [0.0; 3]), "{scheme:?}");
            assert_eq!(f.energy.strain, 0.0);
            assert!(f.stress.iter().all(|s| *s == 0.0));
        }
    }
}

fn chair(e: f64, damping: f64) -> SpringSystem {
    let ls = LatticeSettings {
        density: 600.0,
        stiffness: Stiffness::Youngs(e),
        damping,
    };
    build(&chair_level(5, 4, 5, 0.02), &ls).unwrap()
}

#[test]
fn free_flight_com_follows_the_parabola_and_energy_stays_bounded() {
    let sys = chair(2e5, 0.0);
    let dt = 0.5 * stability_limit(&sys, Scheme::Euler);
    let pl = Placement {
        tilt: Some(([1.0, 1.0, 0.0], 0.4)),
        height: Some(1.0),
        velocity: [0.3, 0.0, 2.0],
        spin: [0.0, 3.0, 1.0],
    };
    let st = place(&sys, &pl).unwrap();
    let c0 = centre_of_mass(&sys.masses, &st.x);
    let g = [0.0, 0.0, -9.81];
    let s = SimSettings {
        dt,
        frame_every: 20,
        frames: 50,
        gravity: g,
        ..Default::default()
    };
    let (frames, _) = collect(&sys, &s, st);
    let e0 = frames[0].energy;
    let total0 = e0.kinetic + e0.strain + e0.gravitational;
    let mut worst: f64 = 0.0;
    for f in &frames {
        let x: Vec<V3> = f
            .displacement
            .iter()
            .zip(&sys.nodes)
            .map(|(d, r)| [0, 1, 2].map(|a| d[a] + r[a]))
            .collect();
        let c = centre_of_mass(&sys.masses, &x);
        // Symplectic Euler: v_n = v0 + n dt g, x_n = x0 + n dt v0 + n (n+1)/2 dt^2 g.
        let nn = (f.time / dt).round();
        for a in 0..3 {
            let want = c0[a] + nn * dt * pl.velocity[a] + 0.5 * nn * (nn + 1.0) * dt * dt * g[a];
            assert!((c[a] - want).abs() < 1e-11, "axis {a}: {} vs {want}", c[a]);
        }
        let e = f.energy;
        worst = worst.max(((e.kinetic + e.strain + e.gravitational) - total0).abs());
    }
    // Bounded energy error: below 1% of the kinetic energy at start.
    assert!(
        worst < 1e-2 * e0.kinetic,
        "energy drift {worst} vs {}",
        e0.kinetic
    );
}

#[test]
fn modified_midpoint_is_second_order_in_the_substep() {
    let (m1, m2, k): (f64, f64, f64) = (1.0, 1.0, 50.0);
    let omega = (k / 0.5f64).sqrt();
    let a0 = 0.05;
    let t_end = 1.0;
    let mut errs = Vec::new();
    for n_sub in [4usize, 8, 16, 32] {
        let (sys, st) = two_masses(m1, m2, k, a0);
        let steps = 10;
        let s = SimSettings {
            frame_every: steps,
            ..no_gravity(Scheme::Midpoint(n_sub), t_end / steps as f64, 2)
        };
        let (frames, _) = collect(&sys, &s, st);
        let f = frames.last().unwrap();
        let ext = f.displacement[1][0] - f.displacement[0][0];
        errs.push((ext - a0 * (omega * f.time).cos()).abs());
    }
    for w in errs.windows(2) {
        let ratio = w[0] / w[1];
        assert!(
            (3.8..4.4).contains(&ratio),
            "error ratio {ratio} ({errs:?})"
        );
    }
}

#[test]
fn with_damping_energy_decreases_monotonically() {
    let sys = chair(2e5, 2.0);
    let pl = Placement {
        tilt: Some(([0.0, 1.0, 0.0], 0.3)),
        spin: [2.0, 0.0, 0.0],
        velocity: [0.5, 0.0, 1.0],
        ..Default::default()
    };
    for scheme in [Scheme::Euler, Scheme::Midpoint(2), Scheme::Implicit] {
        let dt = recommended_dt(&sys, scheme).min(recommended_dt(&sys, Scheme::Euler));
        let mut st = place(&sys, &pl).unwrap();
        // Add a small deformation so the springs carry energy too.
        for (i, x) in st.x.iter_mut().enumerate() {
            x[0] += 1e-5 * ((i * 7919) % 13) as f64 / 13.0;
        }
        let s = SimSettings {
            scheme,
            dt,
            frame_every: 10,
            frames: 60,
            ..Default::default()
        };
        let (frames, _) = collect(&sys, &s, st);
        let total = |f: &Frame| f.energy.kinetic + f.energy.strain + f.energy.gravitational;
        for w in frames.windows(2) {
            assert!(
                total(&w[1]) < total(&w[0]),
                "{scheme:?} at t = {}",
                w[1].time
            );
        }
        // The dissipated-energy bookkeeping accounts for the loss (explicit
        // schemes; the implicit one also damps numerically).
        if scheme != Scheme::Implicit {
            let last = frames.last().unwrap();
            let lost = total(&frames[0]) - total(last);
            assert!(
                (last.energy.damping_loss - lost).abs() < 0.05 * lost,
                "{scheme:?}: {} vs {lost}",
                last.energy.damping_loss
            );
        }
    }
}

#[test]
fn unstable_dt_is_refused_with_the_limit() {
    let sys = chair(2e5, 0.0);
    let limit = stability_limit(&sys, Scheme::Euler);
    let st = place(&sys, &Placement::default()).unwrap();
    let s = SimSettings {
        dt: 1.01 * limit,
        ..Default::default()
    };
    let err = run(&sys, &s, st.clone(), |_| Ok(()))
        .unwrap_err()
        .to_string();
    assert!(
        err.contains("stability limit") && err.contains(&format!("{limit:.4e}")),
        "{err}"
    );
    // The bound is real: just above the exact limit of one spring diverges.
    let (one, st1) = two_masses(1.0, 1.0, 100.0, 0.1);
    let lim = stability_limit(&one, Scheme::Euler);
    assert!((lim - 2.0 / (200.0f64).sqrt()).abs() < 1e-12);
    let s = SimSettings {
        dt: lim * 0.99,
        frames: 2000,
        gravity: [0.0; 3],
        ..Default::default()
    };
    let (frames, _) = collect(&one, &s, st1);
    assert!(frames.last().unwrap().displacement[1][0].abs() < 1.0);
    let _ = run(
        &sys,
        &SimSettings {
            scheme: Scheme::Midpoint(2),
            dt: 2.01 * limit,
            ..Default::default()
        },
        st,
        |_| Ok(()),
    )
    .unwrap_err();
}

#[test]
fn dropped_chair_bounces_comes_to_rest_and_never_sinks() {
    let sys = chair(2e5, 1.0);
    let pl = Placement {
        tilt: Some(([1.0, 0.3, 0.0], 0.35)),
        height: Some(0.15),
        ..Default::default()
    };
    for scheme in [Scheme::Euler, Scheme::Implicit] {
        let dt = match scheme {
            Scheme::Implicit => 1e-3,
            _ => 0.5 * stability_limit(&sys, Scheme::Euler),
        };
        let frame_every = (0.004 / dt).ceil() as usize;
        let s = SimSettings {
            scheme,
            dt,
            frame_every,
            frames: (4.0 / (dt * frame_every as f64)) as usize,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.6,
            }),
            ..Default::default()
        };
        let st = place(&sys, &pl).unwrap();
        let mut com_z = Vec::new();
        let mut min_z = f64::INFINITY;
        let mut last = Frame::default();
        let mut first = None;
        run(&sys, &s, st, |f| {
            if first.is_none() {
                first = Some(f.clone());
            }
            let x: Vec<V3> = f
                .displacement
                .iter()
                .zip(&sys.nodes)
                .map(|(d, r)| [0, 1, 2].map(|a| d[a] + r[a]))
                .collect();
            com_z.push(centre_of_mass(&sys.masses, &x)[2]);
            min_z = min_z.min(x.iter().map(|p| p[2]).fold(f64::INFINITY, f64::min));
            assert!(f.stress.iter().all(|s| s.is_finite() && *s >= 0.0));
            last = f;
            Ok(())
        })
        .unwrap();
        let first = first.unwrap();
        // Never below the ground (projection: exactly 0 at step ends).
        assert!(min_z >= 0.0, "{scheme:?}: node at z = {min_z}");
        // Bounces: after the first local minimum of the COM height, it rises.
        let first_min = (1..com_z.len() - 1)
            .find(|&i| com_z[i] < com_z[i - 1] && com_z[i] <= com_z[i + 1])
            .unwrap();
        let rise = com_z[first_min..].iter().cloned().fold(f64::MIN, f64::max) - com_z[first_min];
        assert!(
            rise > 1e-3,
            "{scheme:?}: COM rises only {rise} m after impact"
        );
        // Comes to rest on the ground: the kinetic energy left is below
        // 1e-3 of the potential energy released by the fall.
        let released = first.energy.gravitational - last.energy.gravitational;
        let left = last.energy.kinetic;
        assert!(
            left < 1e-3 * released,
            "{scheme:?}: kinetic energy {left} J at the end of {released} J"
        );
        eprintln!(
            "{scheme:?}: {} frames, rise {rise:.4} m, final KE {left:.3e} J of {released:.3e} J",
            com_z.len()
        );
        assert!(min_z < 1e-6);
    }
}

/// K + U + G + dissipated - W per frame, relative to the first.
fn ledger_drift(frames: &[Frame]) -> f64 {
    let total =
        |e: &Energy| e.kinetic + e.strain + e.gravitational + e.damping_loss - e.external_work;
    let e0 = total(&frames[0].energy);
    frames
        .iter()
        .map(|f| (total(&f.energy) - e0).abs() / e0.abs())
        .fold(0.0, f64::max)
}

#[test]
fn dropped_chairs_energy_ledger_closes_with_contact_and_friction() {
    // The falling chair of the pipeline (tilted, spinning, bouncing with
    // restitution 0.5 and friction 0.5, then resting): damping and
    // contact books account for all the energy it loses.
    let sys = chair(2e5, 2.0);
    let pl = Placement {
        tilt: Some(([1.0, 1.0, 0.0], 20f64.to_radians())),
        height: Some(0.3),
        spin: [0.0, 2.0, 0.0],
        ..Default::default()
    };
    for (scheme, bound) in [(Scheme::Euler, 0.01), (Scheme::Midpoint(4), 1e-3)] {
        let dt = recommended_dt(&sys, scheme);
        let frame_every = (0.004 / dt).ceil() as usize;
        let s = SimSettings {
            scheme,
            dt,
            frame_every,
            frames: (3.0 / (dt * frame_every as f64)) as usize,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            ..Default::default()
        };
        let (frames, _) = collect(&sys, &s, place(&sys, &pl).unwrap());
        let drift = ledger_drift(&frames);
        let (first, last) = (&frames[0].energy, &frames.last().unwrap().energy);
        eprintln!(
            "{scheme:?}: ledger drift {drift:.2e}, lost {:.3} J",
            last.damping_loss
        );
        assert!(drift < bound, "{scheme:?}: ledger off by {drift:.3e}");
        // The books are not trivially closed: most of the fall's energy
        // went into them.
        let released = first.gravitational - last.gravitational + first.kinetic;
        assert!(last.damping_loss > 0.9 * released, "{scheme:?}: {last:?}");
    }
}

#[test]
fn a_block_resting_on_the_ground_loses_nothing_more() {
    // Put down gently, it settles; at rest the contact does no work, so
    // the losses stop growing (the old projection booked 1/2 m a^2 dt^2
    // per contact node and step, forever).
    let sys = block([3, 3, 2], 5.0);
    let pl = Placement {
        height: Some(0.0),
        ..Default::default()
    };
    let dt = recommended_dt(&sys, Scheme::Euler);
    let s = SimSettings {
        scheme: Scheme::Euler,
        dt,
        frame_every: (0.01 / dt).ceil() as usize,
        frames: 400,
        ground: Some(Ground {
            restitution: 0.5,
            friction: 0.5,
        }),
        ..Default::default()
    };
    let (frames, _) = collect(&sys, &s, place(&sys, &pl).unwrap());
    let n = frames.len();
    let (mid, last) = (&frames[n / 2].energy, &frames[n - 1].energy);
    assert!(
        last.kinetic < 1e-9 * last.strain.max(1e-30) + 1e-12,
        "{last:?}"
    );
    let growth = last.damping_loss - mid.damping_loss;
    let scale = frames[0].energy.gravitational;
    assert!(
        growth.abs() < 1e-6 * scale,
        "losses grew {growth} J at rest: {mid:?} -> {last:?}"
    );
    assert!(ledger_drift(&frames) < 1e-3);
}

#[test]
fn stress_density_integrates_to_the_spring_energy() {
    let sys = block([3, 2, 2], 0.0);
    let mut st = place(&sys, &Placement::default()).unwrap();
    for (i, x) in st.x.iter_mut().enumerate() {
        x[i % 3] += 1e-4 * (i % 5) as f64;
    }
    let (frames, _) = collect(&sys, &no_gravity(Scheme::Euler, 1e-9, 1), st);
    let f = &frames[0];
    let total: f64 = f.stress.iter().sum::<f64>() * 1e-6;
    assert!((total - f.energy.strain).abs() < 1e-12 * f.energy.strain.max(1e-30));
    assert!(f.energy.strain > 0.0);
}

/// Run `f` on a rayon pool of `threads` threads.
fn on_threads<R: Send>(threads: usize, f: impl FnOnce() -> R + Send) -> R {
    rayon::ThreadPoolBuilder::new()
        .num_threads(threads)
        .build()
        .unwrap()
        .install(f)
}

/// A block of n voxels of 1 cm, 1000 kg/m^3, E = 100 kPa.
fn block(n: [i32; 3], damping: f64) -> SpringSystem {
    build(
        &block_level(n, 0.01),
        &LatticeSettings {
            density: 1e3,
            stiffness: Stiffness::Youngs(1e5),
            damping,
        },
    )
    .unwrap()
}

fn big_block() -> SpringSystem {
    block([20, 20, 12], 0.5)
}

#[test]
fn parallel_and_serial_force_paths_agree_bit_for_bit() {
    let sys = big_block();
    assert!(sys.pairs.len() >= PARALLEL_SPRINGS);
    let mut x = sys.nodes.clone();
    for (i, p) in x.iter_mut().enumerate() {
        p[i % 3] += 1e-4 * ((i * 31) % 7) as f64;
    }
    let mut model = Model::new(&sys, [0.0; 3]);
    model.parts.clear();
    let mut serial = vec![[0.0; 3]; x.len()];
    model.spring_forces_into(&x, &mut serial);
    assert!(serial.iter().any(|f| f[0] != 0.0));
    // It agrees with the springs summed independently, to rounding.
    let mut direct = vec![[0.0; 3]; x.len()];
    for (s, [a, b]) in sys.pairs.iter().enumerate() {
        let (a, b) = (*a as usize, *b as usize);
        let f = force(x[a], x[b], sys.stiffness[s], sys.rest_length[s]);
        for c in 0..3 {
            direct[a][c] += f[c];
            direct[b][c] -= f[c];
        }
    }
    let scale = direct.iter().flatten().fold(0.0f64, |m, f| m.max(f.abs()));
    for (d, s) in direct.iter().flatten().zip(serial.iter().flatten()) {
        assert!((d - s).abs() <= 1e-12 * scale, "{d} vs {s}");
    }
    // Node parts of any count, each spring in the parts of its ends.
    for p in [2, 3, 7] {
        model.parts = model.partition(p);
        assert_eq!(model.parts.len(), p);
        assert_eq!(model.parts[0].nodes.start, 0);
        assert_eq!(model.parts[p - 1].nodes.end, x.len());
        for w in model.parts.windows(2) {
            assert_eq!(w[0].nodes.end, w[1].nodes.start);
            assert!(!w[0].nodes.is_empty());
        }
        let mut parts = vec![[f64::NAN; 3]; x.len()];
        model.spring_forces_into(&x, &mut parts);
        assert_eq!(parts, serial, "{p} parts");
    }
    // The per-spring vectors gathered per node (the implicit scheme's
    // matrix product) sum in the same order too.
    let w: Vec<V3> = sys
        .pairs
        .iter()
        .enumerate()
        .map(|(s, [a, b])| {
            force(
                x[*a as usize],
                x[*b as usize],
                sys.stiffness[s],
                sys.rest_length[s],
            )
        })
        .collect();
    let mut gathered = vec![[0.0; 3]; x.len()];
    model.gather_into(&w, &mut gathered);
    assert_eq!(gathered, serial);
    // The spring energies the force loop hands out (both kernels) have
    // the bits of the frames' separate pass.
    struct Collect(Vec<f64>);
    impl EnergySink for Collect {
        const ON: bool = true;
        fn store(&mut self, spring: usize, energy: f64) {
            self.0[spring] = energy;
        }
    }
    let spec = FrameSpec::new(&model, false, 1e-3).unwrap();
    let mut separate = vec![f64::NAN; sys.pairs.len()];
    spec.springs_part(&model, 0..x.len(), &x, |s, e| separate[s] = e);
    assert!(separate.iter().all(|e| e.is_finite()) && separate.iter().any(|e| *e > 0.0));
    let (mut sink, mut out) = (
        Collect(vec![f64::NAN; sys.pairs.len()]),
        vec![[0.0; 3]; x.len()],
    );
    for a in 0..x.len() {
        out[a] = model.add_own_springs_with(a, &x, out[a], &mut out, 0, &mut sink);
    }
    assert_eq!(out, serial);
    assert_eq!(sink.0, separate, "energies from the force loop");
}

#[test]
fn the_flat_node_update_gives_the_bits_of_the_per_node_formula() {
    // 40 nodes (long enough for the vector loops), every fifth pinned,
    // with values that round.
    let n = 40;
    let val = |i: usize, s: f64| ((i * 7919 + 13) % 1000) as f64 / 997.0 * s - 0.3 * s;
    let f: Vec<f64> = (0..3 * n).map(|i| val(i, 40.0)).collect();
    let x0: Vec<f64> = (0..3 * n).map(|i| val(i + 5, 1.0)).collect();
    let v0: Vec<f64> = (0..3 * n)
        .map(|i| {
            if (i / 3) % 5 == 0 {
                0.0
            } else {
                val(i + 11, 2.0)
            }
        })
        .collect();
    let inv_m: Vec<f64> = (0..n).map(|i| 1.0 / (0.3 + val(i, 1.0).abs())).collect();
    let g = [0.0, 0.0, -9.81];
    // A large step, so that one rounding of the acceleration shows in v.
    let (dt, b) = (0.75, 2.0);
    let (mut x_ref, mut v_ref) = (x0.clone(), v0.clone());
    for i in 0..n {
        let c = 3 * i..3 * i + 3;
        let a = if i % 5 == 0 {
            [0.0; 3]
        } else {
            let v: V3 = v_ref[c.clone()].try_into().unwrap();
            accel(f[c.clone()].try_into().unwrap(), v, inv_m[i], g, b)
        };
        for k in 0..3 {
            v_ref[3 * i + k] += dt * a[k];
            x_ref[3 * i + k] += dt * v_ref[3 * i + k];
        }
    }
    let inv_mass: Vec<f64> = inv_m.iter().flat_map(|m| [*m; 3]).collect();
    let gravity: Vec<f64> = (0..n).flat_map(|_| g).collect();
    let free: Vec<bool> = (0..3 * n).map(|i| (i / 3) % 5 != 0).collect();
    {
        let (mut x, mut v) = (vec![f64::NAN; 3 * n], v0.clone());
        let block = FlatBlock {
            x_in: &x0,
            x_out: &mut x,
            v: &mut v,
            f: &f,
            inv_mass: &inv_mass,
            gravity: &gravity,
            free: &free,
        };
        advance_flat(block, dt, b);
        assert_eq!(x, x_ref);
        assert_eq!(v, v_ref);
        assert_eq!(x[15..18], x0[15..18], "a pinned node moved");
    }
}

#[test]
fn pinned_nodes_never_move_on_any_path() {
    // A tilted block dropped onto the ground with one face's nodes
    // pinned in mid-air: the rest swings and hits the ground, the pinned
    // nodes keep their place and zero velocity, bit for bit.
    let mut sys = block([8, 6, 5], 0.5);
    let pinned: Vec<u32> = (0..sys.nodes.len() as u32)
        .filter(|&i| sys.node_grid[i as usize][0] == 0)
        .collect();
    sys.fixed_nodes = pinned.clone();
    let pl = Placement {
        tilt: Some(([0.0, 1.0, 0.0], 0.3)),
        height: Some(2e-4),
        ..Default::default()
    };
    for (scheme, threads) in [
        (Scheme::Euler, 1),
        (Scheme::Euler, 2),
        (Scheme::Midpoint(4), 1),
    ] {
        let limit = stability_limit(&sys, scheme);
        let s = SimSettings {
            scheme,
            dt: 0.5 * limit,
            frame_every: 10,
            frames: 30,
            with_velocity: true,
            ground: Some(Ground {
                restitution: 0.5,
                friction: 0.5,
            }),
            ..Default::default()
        };
        let (frames, summary) =
            on_threads(threads, || collect(&sys, &s, place(&sys, &pl).unwrap()));
        assert!(summary.max_depth == 0.0);
        let (start, last) = (
            &frames[0].displacement,
            &frames.last().unwrap().displacement,
        );
        let moved = (0..sys.nodes.len()).filter(|i| last[*i] != start[*i]);
        assert!(
            moved.count() > sys.nodes.len() / 2,
            "{scheme:?}: the block should move"
        );
        let touches = |f: &Frame| {
            (0..sys.nodes.len()).any(|i| sys.nodes[i][2] + f.displacement[i][2] < 1e-12)
        };
        assert!(
            frames.iter().any(touches),
            "{scheme:?}: the block should reach the ground"
        );
        for f in &frames {
            let v = f.velocity.as_ref().unwrap();
            for &i in &pinned {
                let i = i as usize;
                assert_eq!(
                    f.displacement[i], start[i],
                    "{scheme:?} node {i} at t = {}",
                    f.time
                );
                assert_eq!(v[i], [0.0; 3], "{scheme:?} node {i} at t = {}", f.time);
            }
        }
    }
}

#[test]
fn threaded_euler_matches_one_thread_bit_for_bit() {
    // Between the threaded-Euler and the parallel-force thresholds.
    let sys = block([8, 6, 5], 0.5);
    assert!((THREADED_EULER_SPRINGS..PARALLEL_SPRINGS).contains(&sys.pairs.len()));
    let pl = Placement {
        tilt: Some(([1.0, 1.0, 0.0], 0.3)),
        height: Some(2e-3),
        spin: [0.0, 4.0, 0.0],
        ..Default::default()
    };
    for ground in [
        Some(Ground {
            restitution: 0.5,
            friction: 0.5,
        }),
        None,
    ] {
        let s = SimSettings {
            dt: 0.8 * stability_limit(&sys, Scheme::Euler),
            frame_every: 7,
            frames: 12,
            with_velocity: true,
            ground,
            ..Default::default()
        };
        // 64 threads: more parts than blocks of SUM_BLOCK nodes, some
        // of them empty, one at the end of the last, partial block.
        let runs: Vec<(Vec<Frame>, RunSummary)> = [1, 2, 3, 64]
            .iter()
            .map(|&t| on_threads(t, || collect(&sys, &s, place(&sys, &pl).unwrap())))
            .collect();
        let last = runs[0].0.last().unwrap();
        assert!(last.energy.strain > 0.0 && last.energy.damping_loss > 0.0);
        if ground.is_none() {
            assert!(
                runs[0].1.max_depth > 0.0,
                "the block should fall through z = 0"
            );
        }
        assert_eq!(runs[0], runs[1], "2 threads, ground {ground:?}");
        assert_eq!(runs[0], runs[2], "3 threads, ground {ground:?}");
        assert_eq!(runs[0], runs[3], "64 threads, ground {ground:?}");
        // Finishing alone part-way (as on an oversubscribed machine)
        // changes nothing either: between frames, at a frame step and
        // in each of the two steps that finish its frame.
        for from in [29, 30, 35, 36, 37] {
            let solo = on_threads(2, || {
                FORCED_SOLO_STEP.with(|s| s.set(from));
                let r = collect(&sys, &s, place(&sys, &pl).unwrap());
                FORCED_SOLO_STEP.with(|s| s.set(usize::MAX));
                r
            });
            assert_eq!(runs[0], solo, "solo from step {from}, ground {ground:?}");
        }
        // A frame every step: each frame is handed on while the next
        // one is built.
        let s1 = SimSettings {
            frame_every: 1,
            frames: 20,
            ..s
        };
        let one = on_threads(1, || collect(&sys, &s1, place(&sys, &pl).unwrap()));
        let two = on_threads(2, || collect(&sys, &s1, place(&sys, &pl).unwrap()));
        assert_eq!(one, two, "a frame every step, ground {ground:?}");
        for from in [5, 17, 18] {
            let solo = on_threads(2, || {
                FORCED_SOLO_STEP.with(|s| s.set(from));
                let r = collect(&sys, &s1, place(&sys, &pl).unwrap());
                FORCED_SOLO_STEP.with(|s| s.set(usize::MAX));
                r
            });
            assert_eq!(one.0, solo.0, "a frame every step, solo from {from}");
        }
        // A frame does not depend on which others are taken: the last
        // two of a frame every step (finished after the loop, the one
        // before the last from the energies of the last force pass)
        // against the one frame of runs that end there (built whole).
        for last in [18, 19] {
            let s_end = SimSettings {
                frame_every: last,
                frames: 2,
                ..s
            };
            let end = on_threads(2, || collect(&sys, &s_end, place(&sys, &pl).unwrap()));
            assert_eq!(end.0[1], one.0[last], "frame {last}, ground {ground:?}");
        }
    }
}

#[test]
fn thread_count_does_not_change_a_run() {
    let sys = big_block();
    let s = SimSettings {
        dt: 0.5 * stability_limit(&sys, Scheme::Euler),
        frame_every: 5,
        frames: 3,
        with_velocity: true,
        ground: Some(Ground {
            restitution: 0.5,
            friction: 0.5,
        }),
        ..Default::default()
    };
    let pl = Placement {
        tilt: Some(([1.0, 0.0, 0.0], 0.2)),
        height: Some(1e-4),
        spin: [0.0, 3.0, 0.0],
        ..Default::default()
    };
    let runs: Vec<Vec<Frame>> = [1, 2, 3]
        .iter()
        .map(|&t| {
            on_threads(t, || {
                let parts = Model::new(&sys, s.gravity).parts.len();
                assert_eq!(parts, if t > 1 { t } else { 0 });
                collect(&sys, &s, place(&sys, &pl).unwrap()).0
            })
        })
        .collect();
    assert!(runs[0].last().unwrap().energy.strain > 0.0);
    assert_eq!(runs[0], runs[1]);
    assert_eq!(runs[0], runs[2]);
}

#[test]
fn nan_is_a_clear_error() {
    let (mut sys, st) = two_masses(1.0, 1.0, 100.0, 0.1);
    sys.stiffness[0] = f64::NAN; // stiffness bound is NaN, so dt passes the check
    let s = SimSettings {
        dt: 1e-3,
        frames: 3,
        ..Default::default()
    };
    let err = run(&sys, &s, st, |_| Ok(())).unwrap_err().to_string();
    assert!(err.contains("non-finite"), "{err}");
}
