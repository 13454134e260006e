//! The ground plane z = 0 as a contact impulse inside the step (see the
//! module doc of `simulate`).

use super::*;

/// After a midpoint or implicit step from velocities `v_before`: zero the
/// pinned nodes' velocities, then apply the ground (adding the energy it
/// removes to `dissipated`) or track the deepest point without one. The
/// implicit step, like symplectic Euler, moves x by dt times the new v, so
/// the contact books its leapfrog work (see [`ground_node`]).
pub(super) fn pin_and_ground(
    model: &Model,
    state: &mut State,
    v_before: &[V3],
    settings: &SimSettings,
    slow: f64,
    dissipated: &mut f64,
    summary: &mut RunSummary,
) {
    for (i, p) in model.pinned.iter().enumerate() {
        if *p {
            state.v[i] = [0.0; 3];
        }
    }
    match &settings.ground {
        Some(g) if matches!(settings.scheme, Scheme::Midpoint(_)) => {
            // The midpoint step ends with x and v at the same instant, so
            // the contact's work is the whole energy change it makes:
            // kinetic, gravitational and the touched springs'.
            let touching: Vec<usize> = (0..state.x.len())
                .filter(|&i| state.x[i][2] < 0.0)
                .collect();
            if touching.is_empty() {
                return;
            }
            let mut springs: Vec<usize> = touching
                .iter()
                .flat_map(|&i| model.incident(i).iter().map(|e| (e / 2) as usize))
                .collect();
            springs.sort_unstable();
            springs.dedup();
            let energy = |state: &State| {
                let nodes = touching.iter().map(|&i| {
                    let (x, v, m) = (state.x[i], state.v[i], model.sys.masses[i]);
                    0.5 * m * dot3(v, v) - m * dot3(settings.gravity, x)
                });
                nodes.sum::<f64>()
                    + springs
                        .iter()
                        .map(|&s| model.spring_energy(s, &state.x))
                        .sum::<f64>()
            };
            let before = energy(state);
            for &i in &touching {
                let (x, v) = (&mut state.x[i], &mut state.v[i]);
                let m = model.sys.masses[i];
                ground_node(x, v, v_before[i], m, settings.dt, g, slow);
            }
            *dissipated += before - energy(state);
        }
        Some(g) => {
            for i in 0..state.x.len() {
                let (x, v) = (&mut state.x[i], &mut state.v[i]);
                let m = model.sys.masses[i];
                if let Some(r) = ground_node(x, v, v_before[i], m, settings.dt, g, slow) {
                    *dissipated += r;
                }
            }
        }
        None => {
            let zmin = state.x.iter().map(|p| p[2]).fold(0.0, f64::min);
            summary.max_depth = summary.max_depth.max(-zmin);
        }
    }
}

/// The ground on one node whose step (from velocity `v_old`) ended at `x`
/// with velocity `v`: if `x` is below z = 0, the contact impulse of the
/// module doc, applied to `v` and, times dt, to `x` (the position follows
/// the velocity, as in the step). Returns the energy the impulse removed:
/// minus its work J . (v_old + v') / 2, J = m (v' - v). This pairing makes
/// the books exact for the leapfrog energy 1/2 m v_old.v' + U(x): a node
/// resting on the plane (v_old = v' = 0) loses nothing, and an impact at
/// approach speed w loses 1/2 m (1 - e^2) w^2.
#[inline(always)]
pub(super) fn ground_node(
    x: &mut V3,
    v: &mut V3,
    v_old: V3,
    m: f64,
    dt: f64,
    ground: &Ground,
    slow: f64,
) -> Option<f64> {
    if x[2] >= 0.0 {
        return None;
    }
    let v_step = *v;
    let approach = (-v_old[2]).max(0.0);
    let e = if approach < slow {
        0.0
    } else {
        ground.restitution
    };
    // The normal velocity change that ends the step at height e w dt
    // (on the plane for a resting contact).
    let z = e * approach * dt;
    let dvn = (z - x[2]) / dt;
    x[2] = z;
    v[2] += dvn;
    let vt = (v[0] * v[0] + v[1] * v[1]).sqrt();
    if vt > 0.0 {
        let scale = (1.0 - ground.friction * dvn / vt).max(0.0);
        for c in 0..2 {
            let dv = (scale - 1.0) * v[c];
            v[c] += dv;
            x[c] += dt * dv;
        }
    }
    let impulse = sub(*v, v_step);
    Some(-0.5 * m * dot3(impulse, add3(v_old, *v)))
}
