//! The node half of a symplectic Euler step (eqs. 8-9): velocity, then
//! position with the new velocity, pinning, the ground and the per-block
//! energy sums.

use super::*;

/// The per-step energy sums add blocks of this many nodes (each in node
/// order, then the blocks in order), and the threads' node ranges start at
/// block boundaries, so the sums add the same terms in the same order for
/// any thread count while each thread sums its own blocks.
pub(super) const SUM_BLOCK: usize = 32;

/// One step's per-block sums (see [`Model::update_nodes`]).
pub(super) struct BlockSums {
    pub(super) power: Vec<f64>,
    pub(super) removed: Vec<f64>,
    pub(super) lowest: Vec<f64>,
}

/// A run of blocks of [`BlockSums`] to fill.
pub(super) struct BlockSumsMut<'a> {
    pub(super) power: &'a mut [f64],
    pub(super) removed: &'a mut [f64],
    pub(super) lowest: &'a mut [f64],
}

impl BlockSums {
    pub(super) fn new(nodes: usize) -> Self {
        let blocks = nodes.div_ceil(SUM_BLOCK);
        BlockSums {
            power: vec![0.0; blocks],
            removed: vec![0.0; blocks],
            lowest: vec![0.0; blocks],
        }
    }
}

/// Adds one Euler step's block sums, in block order, to the damping work
/// and ground losses (or the deepest point without a ground).
#[allow(clippy::too_many_arguments)]
pub(super) fn add_step_sums(
    power: &[f64],
    removed: &[f64],
    lowest: &[f64],
    damping: f64,
    dt: f64,
    ground: bool,
    dissipated: &mut f64,
    summary: &mut RunSummary,
) {
    *dissipated += 0.5 * damping * power.iter().fold(0.0, |s, p| s + p) * dt;
    if ground {
        *dissipated += removed.iter().fold(0.0, |s, r| s + r);
    } else {
        let zmin = lowest.iter().fold(0.0, |m: f64, z| m.min(*z));
        summary.max_depth = summary.max_depth.max(-zmin);
    }
}

impl Model<'_> {
    /// The node half of a symplectic Euler step (eqs. 8-9) on the nodes
    /// from `start` (a block boundary; `x_in`, `x_out`, `vs`, `f` are their
    /// slices): velocity, then position with the new velocity (from `x_in`
    /// into `x_out`), pinning, the ground. Writes per block of
    /// [`SUM_BLOCK`] nodes the sum of m v.v, the energy the ground removed
    /// and the lowest z. Every thread count steps through here, so all give
    /// the same bits.
    #[allow(clippy::too_many_arguments)]
    pub(super) fn update_nodes(
        &self,
        start: usize,
        x_in: &[V3],
        x_out: &mut [V3],
        vs: &mut [V3],
        f: &[V3],
        dt: f64,
        ground: Option<&Ground>,
        slow: f64,
        sums: BlockSumsMut,
    ) {
        debug_assert_eq!(start % SUM_BLOCK, 0);
        debug_assert_eq!(x_in.len(), x_out.len());
        let (masses, b) = (&self.sys.masses, self.sys.damping);
        let blocks = x_out.chunks_mut(SUM_BLOCK).zip(vs.chunks_mut(SUM_BLOCK));
        for (j, (xb, vb)) in blocks.enumerate() {
            let i0 = start + j * SUM_BLOCK;
            // The velocities before the step, for the work of the step's
            // damping and contact forces.
            let mut v_old = [[0.0; 3]; SUM_BLOCK];
            v_old[..vb.len()].copy_from_slice(vb);
            let e = 3 * (i0 - start)..3 * (i0 - start + xb.len());
            let c = 3 * i0..3 * (i0 + xb.len());
            let flat = FlatBlock {
                x_in: &x_in.as_flattened()[e.clone()],
                x_out: xb.as_flattened_mut(),
                v: vb.as_flattened_mut(),
                f: &f.as_flattened()[e],
                gravity: &self.gravity_block[..c.len()],
                inv_mass: &self.inv_mass3[c.clone()],
                free: &self.free3[c],
            };
            advance_flat(flat, dt, b);
            let (mut power, mut removed, mut lowest) = (0.0, 0.0, 0.0f64);
            let m = &masses[i0..i0 + xb.len()];
            // Pinned nodes need no zeroing: their velocity is zero from the
            // start, the update adds no acceleration and the ground none
            // (tested).
            match ground {
                // Only blocks with a node below the plane (or NaN) need the
                // per-node contact.
                Some(g) if xb.iter().any(|x| x[2] < 0.0 || x[2].is_nan()) => {
                    for (((x, v), vo), &m) in xb.iter_mut().zip(vb.iter_mut()).zip(&v_old).zip(m) {
                        if let Some(r) = ground_node(x, v, *vo, m, dt, g, slow) {
                            removed += r;
                        }
                    }
                }
                Some(_) => {}
                None => lowest = xb.iter().fold(lowest, |low, x| low.min(x[2])),
            }
            // The damping force -b m v_old against the step's mean
            // velocity: m v_old . (v_old + v) (times b dt / 2 when summed).
            for ((v, vo), m) in vb.iter().zip(&v_old).zip(m) {
                power += m * dot3(*vo, add3(*vo, *v));
            }
            (sums.power[j], sums.removed[j], sums.lowest[j]) = (power, removed, lowest);
        }
    }
}

/// Acceleration of a free node from its spring force f: f / m + g - b v.
#[inline(always)]
pub(super) fn accel(f: V3, v: V3, inv_m: f64, g: V3, b: f64) -> V3 {
    [
        f[0] * inv_m + g[0] - b * v[0],
        f[1] * inv_m + g[1] - b * v[1],
        f[2] * inv_m + g[2] - b * v[2],
    ]
}

/// One block of nodes for the symplectic Euler update, flat over the
/// coordinates (x, y, z of its first node, then of the next, ...), with the
/// per-coordinate 1 / m, gravity and free flag.
pub(super) struct FlatBlock<'a> {
    pub(super) x_in: &'a [f64],
    pub(super) x_out: &'a mut [f64],
    pub(super) v: &'a mut [f64],
    pub(super) f: &'a [f64],
    pub(super) inv_mass: &'a [f64],
    pub(super) gravity: &'a [f64],
    pub(super) free: &'a [bool],
}

/// Velocity, then position with the new velocity, per coordinate:
/// v += dt (f / m + g - b v) (no acceleration where pinned), x += dt v.
#[inline(always)]
pub(super) fn advance_flat(block: FlatBlock, dt: f64, b: f64) {
    let FlatBlock {
        x_in,
        x_out,
        v,
        f,
        inv_mass,
        gravity,
        free,
    } = block;
    let x = x_out.iter_mut().zip(x_in);
    let coords = x.zip(v.iter_mut()).zip(f).zip(inv_mass);
    for (((((x_out, x_in), v), f), inv_m), (g, free)) in coords.zip(gravity.iter().zip(free)) {
        // The operations of `accel`, per coordinate.
        let a = if *free { f * inv_m + g - b * *v } else { 0.0 };
        *v += dt * a;
        *x_out = x_in + dt * *v;
    }
}
