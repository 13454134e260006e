//! Output frames of a springs run, built in parts: node ranges (whole
//! blocks of [`SUM_BLOCK`] nodes), the springs whose lower end lies in each
//! range, and voxel ranges. The stepping threads each build their parts;
//! the serial path builds the same parts in order, and every sum runs in a
//! fixed order, so a frame has the same bits for any thread count.

use super::*;

/// What the frames need beyond the state, fixed for a run.
pub(super) struct FrameSpec {
    /// Per voxel, its springs as (index in the force order, weight / voxel
    /// volume), in the system's spring order: stress density = sum of
    /// weight x energy.
    voxel_offsets: Vec<usize>,
    voxel_springs: Vec<(u32, f64)>,
    /// Each spring's index in the force order, in the system's order (the
    /// order of the strain energy's sum).
    force_index: Vec<u32>,
    pub(super) with_velocity: bool,
    dt: f64,
}

/// One frame's values, written part by part.
pub(super) struct FrameBuffers {
    pub(super) displacement: Vec<V3>,
    pub(super) velocity: Vec<V3>,
    /// Per spring, in the force order (each thread's springs together).
    pub(super) spring_energy: Vec<f64>,
    pub(super) stress: Vec<f64>,
    /// Per block of nodes: kinetic and gravitational energy, and whether
    /// every position and velocity is finite.
    pub(super) kinetic: Vec<f64>,
    pub(super) gravitational: Vec<f64>,
    pub(super) finite: Vec<bool>,
}

impl FrameSpec {
    pub(super) fn new(model: &Model, with_velocity: bool, dt: f64) -> Result<Self> {
        let sys = model.sys;
        let mut force_index = vec![0u32; sys.pairs.len()];
        for (f, &s) in model.system_index.iter().enumerate() {
            force_index[s as usize] = f as u32;
        }
        let (w_off, w_ent) = spring_voxel_weights(sys)?;
        let volume = sys.voxel_size.iter().product::<f64>();
        let mut voxel_offsets = vec![0usize; sys.elements.len() + 1];
        for &(e, _) in &w_ent {
            voxel_offsets[e as usize + 1] += 1;
        }
        for e in 0..sys.elements.len() {
            voxel_offsets[e + 1] += voxel_offsets[e];
        }
        let mut fill = voxel_offsets.clone();
        let mut voxel_springs = vec![(0u32, 0.0); w_ent.len()];
        for s in 0..sys.pairs.len() {
            for &(e, w) in &w_ent[w_off[s] as usize..w_off[s + 1] as usize] {
                voxel_springs[fill[e as usize]] = (force_index[s], w / volume);
                fill[e as usize] += 1;
            }
        }
        Ok(FrameSpec {
            voxel_offsets,
            voxel_springs,
            force_index,
            with_velocity,
            dt,
        })
    }

    pub(super) fn buffers(&self, sys: &SpringSystem) -> FrameBuffers {
        let (n, blocks) = (sys.nodes.len(), sys.nodes.len().div_ceil(SUM_BLOCK));
        FrameBuffers {
            displacement: vec![[0.0; 3]; n],
            velocity: vec![[0.0; 3]; if self.with_velocity { n } else { 0 }],
            spring_energy: vec![0.0; sys.pairs.len()],
            stress: vec![0.0; sys.elements.len()],
            kinetic: vec![0.0; blocks],
            gravitational: vec![0.0; blocks],
            finite: vec![true; blocks],
        }
    }

    /// The voxels of part `p` of `parts` (even counts).
    pub(super) fn voxel_range(&self, p: usize, parts: usize) -> std::ops::Range<usize> {
        let e = self.voxel_offsets.len() - 1;
        p * e / parts..(p + 1) * e / parts
    }

    /// Displacement, velocity, per-block energies and finiteness of the
    /// nodes `start..start + x.len()` (`start` a block boundary; `x` and
    /// `v` are their positions and velocities).
    pub(super) fn nodes_part(&self, model: &Model, start: usize, x: &[V3], v: &[V3], out: NodeOut) {
        debug_assert_eq!(start % SUM_BLOCK, 0);
        debug_assert!(x.len() == v.len() && x.len() == out.displacement.len());
        let (m, g) = (&model.sys.masses[start..], model.gravity);
        let rest = &model.sys.nodes[start..];
        for ((d, x), rest) in out.displacement.iter_mut().zip(x).zip(rest) {
            *d = sub(*x, *rest);
        }
        if self.with_velocity {
            out.velocity.copy_from_slice(v);
        }
        let blocks = x.chunks(SUM_BLOCK).zip(v.chunks(SUM_BLOCK));
        for (j, (xb, vb)) in blocks.enumerate() {
            let mb = &m[j * SUM_BLOCK..];
            let (mut kinetic, mut grav, mut finite) = (0.0, 0.0, true);
            for ((x, v), m) in xb.iter().zip(vb).zip(mb) {
                finite &= x.iter().chain(v).all(|c| c.is_finite());
                kinetic += 0.5 * m * dot3(*v, *v);
                grav -= m * dot3(g, *x);
            }
            (out.kinetic[j], out.gravitational[j], out.finite[j]) = (kinetic, grav, finite);
        }
    }

    /// Potential energy 1/2 k (l - L)^2 of each spring whose lower end is
    /// one of `nodes`, handed to `store` with its index in the force order.
    pub(super) fn springs_part(
        &self,
        model: &Model,
        nodes: std::ops::Range<usize>,
        x: &[V3],
        mut store: impl FnMut(usize, f64),
    ) {
        for a in nodes {
            let first = model.first[a] as usize;
            for (j, s) in model.own_springs(a).iter().enumerate() {
                // Lower to upper end; the system's pairs may point either
                // way, which gives the same bits (only d.d enters).
                let d = sub(x[s.node as usize], x[a]);
                let e = dot3(d, d).sqrt() - s.rest;
                store(first + j, 0.5 * s.stiffness * e * e);
            }
        }
    }

    /// Stress density of the voxels `start..start + out.len()`: per voxel,
    /// its springs' weighted energies summed in spring order.
    pub(super) fn stress_part(&self, start: usize, energy: &[f64], out: &mut [f64]) {
        for (e, o) in (start..).zip(out.iter_mut()) {
            let terms = &self.voxel_springs[self.voxel_offsets[e]..self.voxel_offsets[e + 1]];
            *o = terms
                .iter()
                .fold(0.0, |acc, &(s, w)| acc + w * energy[s as usize]);
        }
    }

    /// The frame of `step` from complete buffers: the block energies summed
    /// in block order, the spring energies in the system's spring order.
    pub(super) fn finish(&self, step: usize, bufs: FrameView, dissipated: f64) -> Result<Frame> {
        if bufs.finite.iter().any(|f| !f) {
            bail!(Failure::new(format!(
                "simulation diverged (non-finite position or velocity) at step {step}, t = {:.6} s: reduce ",
                step as f64 * self.dt
            ))
            .setting(Setting::Field("dt"))
            .text(" or use ")
            .setting(Setting::Choice("scheme", "implicit")));
        }
        Ok(Frame {
            time: step as f64 * self.dt,
            displacement: bufs.displacement.to_vec(),
            velocity: self.with_velocity.then(|| bufs.velocity.to_vec()),
            stress: bufs.stress.to_vec(),
            energy: Energy {
                kinetic: bufs.kinetic.iter().sum(),
                strain: self
                    .force_index
                    .iter()
                    .map(|&f| bufs.spring_energy[f as usize])
                    .sum(),
                gravitational: bufs.gravitational.iter().sum(),
                external_work: 0.0,
                damping_loss: dissipated,
                numerical_loss: 0.0,
            },
        })
    }

    /// The frame of `step` from buffers complete but for the stress (the
    /// nodes and spring energies written), on this thread.
    pub(super) fn finish_from_energies(
        &self,
        step: usize,
        bufs: &mut FrameBuffers,
        dissipated: f64,
    ) -> Result<Frame> {
        self.stress_part(0, &bufs.spring_energy, &mut bufs.stress);
        self.finish(step, bufs.view(), dissipated)
    }

    /// A whole frame on this thread (the same parts, in order).
    pub(super) fn serial(
        &self,
        model: &Model,
        bufs: &mut FrameBuffers,
        step: usize,
        x: &[V3],
        v: &[V3],
        dissipated: f64,
    ) -> Result<Frame> {
        let out = NodeOut {
            displacement: &mut bufs.displacement,
            velocity: &mut bufs.velocity,
            kinetic: &mut bufs.kinetic,
            gravitational: &mut bufs.gravitational,
            finite: &mut bufs.finite,
        };
        self.nodes_part(model, 0, x, v, out);
        let energy = &mut bufs.spring_energy;
        self.springs_part(model, 0..x.len(), x, |s, e| energy[s] = e);
        self.finish_from_energies(step, bufs, dissipated)
    }
}

/// [`FrameBuffers`] to read, complete.
pub(super) struct FrameView<'a> {
    pub(super) displacement: &'a [V3],
    pub(super) velocity: &'a [V3],
    pub(super) spring_energy: &'a [f64],
    pub(super) stress: &'a [f64],
    pub(super) kinetic: &'a [f64],
    pub(super) gravitational: &'a [f64],
    pub(super) finite: &'a [bool],
}

impl FrameBuffers {
    fn view(&self) -> FrameView<'_> {
        FrameView {
            displacement: &self.displacement,
            velocity: &self.velocity,
            spring_energy: &self.spring_energy,
            stress: &self.stress,
            kinetic: &self.kinetic,
            gravitational: &self.gravitational,
            finite: &self.finite,
        }
    }
}

/// A node range's share of [`FrameBuffers`] (the velocity empty unless the
/// frames carry it; the block arrays from the range's first block).
pub(super) struct NodeOut<'a> {
    pub(super) displacement: &'a mut [V3],
    pub(super) velocity: &'a mut [V3],
    pub(super) kinetic: &'a mut [f64],
    pub(super) gravitational: &'a mut [f64],
    pub(super) finite: &'a mut [bool],
}
