//! Symplectic Euler on persistent threads, one node range each, stepping
//! in lockstep behind a spin barrier, and the buffers those threads share.
//! Every shared-buffer `unsafe` block of the crate is here, each justified
//! by the step protocol of [`euler_threaded`]; no other code of the
//! springs module uses `unsafe`.

use super::*;

/// The spring energies of a frame, written by the thread that holds each
/// spring's lower end.
pub(super) struct EnergyInto<'a>(&'a Shared<f64>);

impl EnergySink for EnergyInto<'_> {
    const ON: bool = true;
    #[inline(always)]
    fn store(&mut self, spring: usize, energy: f64) {
        // SAFETY: each spring has one lower end, so one writer (the step
        // protocol of `euler_threaded` keeps readers out meanwhile).
        unsafe { self.0.write(spring, energy) }
    }
}

/// From this many springs, with more than one worker, symplectic Euler runs
/// on persistent threads (see [`euler_threaded`]); below, one thread is
/// faster than any hand-off.
pub(super) const THREADED_EULER_SPRINGS: usize = 2_000;
/// Steps between checks of how long the stepping thread waited, and the
/// waiting share which, in two windows running, makes it finish alone.
pub(super) const SOLO_CHECK_STEPS: usize = 256;
pub(super) const SOLO_WAIT_FRACTION: f64 = 0.5;

#[cfg(test)]
thread_local! {
    /// Tests: the step after which the threaded Euler run finishes alone.
    pub(super) static FORCED_SOLO_STEP: std::cell::Cell<usize> = const { std::cell::Cell::new(usize::MAX) };
}

pub(super) fn forced_solo_step() -> usize {
    #[cfg(test)]
    return FORCED_SOLO_STEP.with(|s| s.get());
    #[cfg(not(test))]
    usize::MAX
}

/// A barrier for a fixed set of threads that spins briefly, then yields.
/// `wait` returns false once the barrier is broken (the stepping thread
/// finished or failed), so no worker waits forever.
#[repr(align(128))]
pub(super) struct SpinBarrier {
    pub(super) arrived: AtomicUsize,
    pub(super) generation: AtomicUsize,
    pub(super) broken: AtomicBool,
    pub(super) threads: usize,
}

impl SpinBarrier {
    pub(super) fn new(threads: usize) -> Self {
        SpinBarrier {
            arrived: AtomicUsize::new(0),
            generation: AtomicUsize::new(0),
            broken: AtomicBool::new(false),
            threads,
        }
    }

    pub(super) fn wait(&self) -> bool {
        let generation = self.generation.load(AtomicOrdering::Acquire);
        if self.arrived.fetch_add(1, AtomicOrdering::AcqRel) + 1 == self.threads {
            self.arrived.store(0, AtomicOrdering::Relaxed);
            self.generation
                .store(generation + 1, AtomicOrdering::Release);
        } else {
            let mut spins = 0u32;
            while self.generation.load(AtomicOrdering::Acquire) == generation {
                if self.broken.load(AtomicOrdering::Acquire) {
                    return false;
                }
                spins += 1;
                // About 0.1 ms of spinning covers the waits of an unloaded
                // machine; past it, yield so an oversubscribed one (parallel
                // test runs, other jobs) runs whoever holds the barrier.
                if spins < 2_000 {
                    std::hint::spin_loop();
                } else {
                    std::thread::yield_now();
                }
            }
        }
        !self.broken.load(AtomicOrdering::Acquire)
    }

    pub(super) fn break_all(&self) {
        self.broken.store(true, AtomicOrdering::Release);
    }
}

/// Breaks the barrier when the stepping thread leaves, however it leaves.
pub(super) struct BreakOnDrop<'a>(&'a SpinBarrier);

impl Drop for BreakOnDrop<'_> {
    fn drop(&mut self) {
        self.0.break_all();
    }
}

/// Counts a stepping thread out when it leaves, however it leaves.
pub(super) struct CountDownOnDrop<'a>(&'a AtomicUsize);

impl Drop for CountDownOnDrop<'_> {
    fn drop(&mut self) {
        self.0.fetch_sub(1, AtomicOrdering::Release);
    }
}

/// A buffer shared by the stepping threads. Every access follows the phase
/// protocol of [`euler_threaded`]: within a step, each element is written
/// by at most one thread, and nothing written in a step is read by another
/// thread before the barrier that ends it (but for the frames and sums the
/// calling thread reads after it, which the others no longer write).
pub(super) struct Shared<T> {
    pub(super) ptr: *mut T,
    pub(super) len: usize,
}

// SAFETY: the pointer is only dereferenced through the unsafe accessors
// below, whose callers keep to the step protocol (one writer per element
// between barriers), and T itself may move between threads.
unsafe impl<T: Send> Sync for Shared<T> {}
unsafe impl<T: Send> Send for Shared<T> {}

impl<T> Shared<T> {
    pub(super) fn new(v: &mut [T]) -> Self {
        Shared {
            ptr: v.as_mut_ptr(),
            len: v.len(),
        }
    }
    /// SAFETY: no thread writes any element during the borrow.
    pub(super) unsafe fn all(&self) -> &[T] {
        std::slice::from_raw_parts(self.ptr, self.len)
    }
    /// SAFETY: no thread writes `range` during the borrow.
    pub(super) unsafe fn range(&self, range: std::ops::Range<usize>) -> &[T] {
        assert!(range.start <= range.end && range.end <= self.len);
        std::slice::from_raw_parts(self.ptr.add(range.start), range.len())
    }
    /// SAFETY: no other thread reads or writes element `i` meanwhile.
    pub(super) unsafe fn write(&self, i: usize, value: T) {
        assert!(i < self.len);
        self.ptr.add(i).write(value)
    }
    /// SAFETY: no other thread reads or writes `range` during the borrow.
    #[allow(clippy::mut_from_ref)]
    pub(super) unsafe fn range_mut(&self, range: std::ops::Range<usize>) -> &mut [T] {
        assert!(range.start <= range.end && range.end <= self.len);
        std::slice::from_raw_parts_mut(self.ptr.add(range.start), range.len())
    }
}

/// How [`euler_threaded`] builds and hands on its frames: at least
/// [`frame_slots`] sets of buffers, so that frames are handed on while later
/// ones are built.
pub(super) struct Frames<'a, 'f> {
    pub(super) spec: &'a FrameSpec,
    pub(super) bufs: &'a mut [frame::FrameBuffers],
    pub(super) on_frame: &'a mut (dyn FnMut(Frame) -> Result<()> + 'f),
}

/// The frame buffer sets [`euler_threaded`] needs with a frame every
/// `every` steps: a frame's set is written from its step on and read until
/// the calling thread hands it on after the barrier two steps later, while
/// the others may already be in the step after that; so a set is reused no
/// sooner than four steps on.
pub(super) fn frame_slots(every: usize) -> usize {
    4usize.div_ceil(every.max(1))
}

/// One set of [`frame::FrameBuffers`] shared by the stepping threads.
pub(super) struct SharedFrame {
    pub(super) displacement: Shared<V3>,
    pub(super) velocity: Shared<V3>,
    pub(super) spring_energy: Shared<f64>,
    pub(super) stress: Shared<f64>,
    pub(super) kinetic: Shared<f64>,
    pub(super) gravitational: Shared<f64>,
    pub(super) finite: Shared<bool>,
}

impl SharedFrame {
    pub(super) fn new(b: &mut frame::FrameBuffers) -> Self {
        SharedFrame {
            displacement: Shared::new(&mut b.displacement),
            velocity: Shared::new(&mut b.velocity),
            spring_energy: Shared::new(&mut b.spring_energy),
            stress: Shared::new(&mut b.stress),
            kinetic: Shared::new(&mut b.kinetic),
            gravitational: Shared::new(&mut b.gravitational),
            finite: Shared::new(&mut b.finite),
        }
    }

    /// SAFETY: no thread writes these buffers during the borrow.
    pub(super) unsafe fn view(&self) -> FrameView<'_> {
        FrameView {
            displacement: self.displacement.all(),
            velocity: self.velocity.all(),
            spring_energy: self.spring_energy.all(),
            stress: self.stress.all(),
            kinetic: self.kinetic.all(),
            gravitational: self.gravitational.all(),
            finite: self.finite.all(),
        }
    }

    /// SAFETY: no other thread touches the nodes `r` (whole blocks) in these
    /// buffers during the borrow.
    pub(super) unsafe fn node_out(
        &self,
        r: std::ops::Range<usize>,
        with_velocity: bool,
    ) -> NodeOut<'_> {
        let bl = r.start / SUM_BLOCK..r.end.div_ceil(SUM_BLOCK);
        NodeOut {
            displacement: self.displacement.range_mut(r.clone()),
            velocity: if with_velocity {
                self.velocity.range_mut(r)
            } else {
                &mut []
            },
            kinetic: self.kinetic.range_mut(bl.clone()),
            gravitational: self.gravitational.range_mut(bl.clone()),
            finite: self.finite.range_mut(bl),
        }
    }
}

/// One step's [`BlockSums`] shared by the stepping threads.
pub(super) struct SharedSums {
    pub(super) power: Shared<f64>,
    pub(super) removed: Shared<f64>,
    pub(super) lowest: Shared<f64>,
}

impl SharedSums {
    pub(super) fn new(s: &mut BlockSums) -> Self {
        SharedSums {
            power: Shared::new(&mut s.power),
            removed: Shared::new(&mut s.removed),
            lowest: Shared::new(&mut s.lowest),
        }
    }

    /// SAFETY: no other thread touches the blocks `bl` during the borrow.
    pub(super) unsafe fn blocks_mut(&self, bl: std::ops::Range<usize>) -> BlockSumsMut<'_> {
        BlockSumsMut {
            power: self.power.range_mut(bl.clone()),
            removed: self.removed.range_mut(bl.clone()),
            lowest: self.lowest.range_mut(bl),
        }
    }

    /// SAFETY: no thread writes these sums during the borrow.
    pub(super) unsafe fn all(&self) -> [&[f64]; 3] {
        [self.power.all(), self.removed.all(), self.lowest.all()]
    }
}

/// Symplectic Euler with the nodes split into `parts`, one persistent thread
/// per part (the calling thread takes part 0 and the output). In a step,
/// each thread (1) sums the forces on its nodes from every spring touching
/// them, in the force order (see [`Model`]), at the positions of the step
/// before, then (2) updates its nodes (velocity, position, pinning, ground),
/// writing the new positions into the other of two position buffers, and
/// sums m v.v and the ground's energy loss over each of its blocks of
/// [`SUM_BLOCK`] nodes into that step's (of two) block sums. One barrier
/// ends a step: a thread writes only its own nodes, and the positions it
/// reads, the step before's, are not written again until every thread has
/// passed the barrier. After it, the calling thread (3) adds the block sums
/// in block order and hands on frames while the others go on with the next
/// step. Frames are built by every thread in parts: in a frame step, each
/// thread's nodes; in the next step's force loop, the energies of each
/// thread's springs (from the same positions, the frame's); at the start
/// of the step after, each thread's voxels; the calling thread hands the
/// frame on after that step's barrier. Every node sees the same operations
/// in the same order for any thread count, and the sums run in the same
/// order, so the bits are the same for any thread count.
pub(super) fn euler_threaded(
    model: &Model,
    parts: &[Part],
    settings: &SimSettings,
    state: &mut State,
    slow: f64,
    summary: &mut RunSummary,
    frames: Frames,
) -> Result<()> {
    let sys = model.sys;
    let n = sys.nodes.len();
    let dt = settings.dt;
    let every = settings.frame_every;
    let total_steps = (settings.frames - 1) * every;
    if total_steps == 0 {
        return Ok(());
    }
    let Frames {
        spec,
        bufs,
        on_frame,
    } = frames;
    assert!(bufs.len() >= frame_slots(every), "too few frame buffers");
    // Ranges hold whole blocks (the last may end at n); more threads than
    // blocks leave some ranges empty.
    for part in parts {
        let r = &part.nodes;
        assert!(
            r.is_empty() || (r.start % SUM_BLOCK == 0 && (r.end % SUM_BLOCK == 0 || r.end == n))
        );
    }
    let mut acc = vec![[0.0; 3]; n];
    let mut sums = [BlockSums::new(n), BlockSums::new(n)];
    // The positions after step s are in positions[s % 2].
    let mut x_odd = state.x.clone();
    let positions = [Shared::new(&mut state.x), Shared::new(&mut x_odd)];
    let v = Shared::new(&mut state.v);
    let acc_s = Shared::new(&mut acc);
    let [sums_even, sums_odd] = &mut sums;
    let step_sums = [SharedSums::new(sums_even), SharedSums::new(sums_odd)];
    let barrier = SpinBarrier::new(parts.len());
    let b = sys.damping;
    let slots: Vec<SharedFrame> = bufs.iter_mut().map(SharedFrame::new).collect();
    let n_slots = slots.len();
    let slot_of = move |step: usize| (step / every) % n_slots;
    let slot = |step: usize| &slots[slot_of(step)];
    // Whether step - lag is a frame step (after frame 0, made before).
    let frame_at = |step: usize, lag: usize| step > lag && (step - lag).is_multiple_of(every);

    // Step `step` of part p with its share of the frames being built.
    // SAFETY (the callers' duty): every thread has finished step - 1 and
    // none starts step + 1 before this returns.
    let step_part = |p: usize, step: usize| unsafe {
        let part = &parts[p];
        let r = part.nodes.clone();
        let (before, after) = (&positions[(step - 1) % 2], &positions[step % 2]);
        // The positions next to this part the others have just written,
        // and those of this part they read in the step before from the
        // buffer written now.
        if frame_at(step, 2) {
            let (buf, voxels) = (slot(step - 2), spec.voxel_range(p, parts.len()));
            let stress = buf.stress.range_mut(voxels.clone());
            spec.stress_part(voxels.start, buf.spring_energy.all(), stress);
        }
        let f = acc_s.range_mut(r.clone());
        if frame_at(step, 1) {
            let mut energy = EnergyInto(&slot(step - 1).spring_energy);
            model.part_forces_with(part, before.all(), f, &mut energy);
        } else {
            model.part_forces(part, before.all(), f);
        }
        if r.is_empty() {
            return;
        }
        let bl = r.start / SUM_BLOCK..r.end.div_ceil(SUM_BLOCK);
        let (x_in, x_out, vs) = (
            before.range(r.clone()),
            after.range_mut(r.clone()),
            v.range_mut(r.clone()),
        );
        let ground = settings.ground.as_ref();
        let sums = step_sums[step % 2].blocks_mut(bl);
        model.update_nodes(r.start, x_in, x_out, vs, f, dt, ground, slow, sums);
        if frame_at(step, 0) {
            let out = slot(step).node_out(r.clone(), spec.with_velocity);
            spec.nodes_part(model, r.start, x_out, vs, out);
        }
    };

    // The step each thread last finished (read once it has left).
    let done: Vec<AtomicUsize> = parts.iter().map(|_| AtomicUsize::new(0)).collect();
    let running = AtomicUsize::new(parts.len() - 1);
    let mut frame_dissipated = vec![0.0; slots.len()];
    std::thread::scope(|scope| -> Result<()> {
        for p in 1..parts.len() {
            let (step_part, running, barrier, done) = (&step_part, &running, &barrier, &done);
            scope.spawn(move || {
                let _done = CountDownOnDrop(running);
                for step in 1..=total_steps {
                    // The barrier ends every step.
                    step_part(p, step);
                    done[p].store(step, AtomicOrdering::Release);
                    if !barrier.wait() {
                        break;
                    }
                }
            });
        }
        let _release = BreakOnDrop(&barrier);
        // Going solo: the others may be in their next step, so wait until
        // they have left before doing it here.
        let stop_others = || {
            barrier.break_all();
            while running.load(AtomicOrdering::Acquire) > 0 {
                std::thread::yield_now();
            }
        };
        let springs = sys.pairs.len() as u64;
        let mut dissipated = 0.0;
        let (mut solo, mut was_waiting) = (false, false);
        let (mut waited, mut window_start) = (std::time::Duration::ZERO, std::time::Instant::now());
        for step in 1..=total_steps {
            if solo {
                // Every part on this thread, but those whose thread did
                // this step before it left.
                for p in 0..parts.len() {
                    if p == 0 || done[p].load(AtomicOrdering::Acquire) < step {
                        // No other thread runs.
                        step_part(p, step);
                    }
                }
            } else {
                // The barrier ends every step.
                step_part(0, step);
                let t = std::time::Instant::now();
                let ok = barrier.wait();
                waited += t.elapsed();
                if !ok {
                    bail!("a stepping thread stopped early");
                }
            }
            // Phase 3. SAFETY: until the next barrier the other threads
            // write the other step's sums, and frames in other buffer sets
            // (see frame_slots).
            let [pw, rm, low] = unsafe { step_sums[step % 2].all() };
            let ground = settings.ground.is_some();
            add_step_sums(pw, rm, low, b, dt, ground, &mut dissipated, summary);
            summary.spring_updates += springs;
            summary.steps = step;
            if frame_at(step, 2) {
                // SAFETY: as above: until the next barrier the other
                // threads write frames in other buffer sets (frame_slots).
                let view = unsafe { slot(step - 2).view() };
                let d = frame_dissipated[slot_of(step - 2)];
                on_frame(spec.finish(step - 2, view, d)?)?;
            }
            if frame_at(step, 0) {
                frame_dissipated[slot_of(step)] = dissipated;
            }
            if solo {
                continue;
            }
            if step == forced_solo_step() {
                stop_others();
                solo = true;
            } else if step % SOLO_CHECK_STEPS == 0 {
                // Waiting more than half the time in two windows running
                // means the other threads are not running alongside (an
                // oversubscribed machine; alone, this thread waits 1-13 %
                // of a window, with single windows up to about 55 %):
                // finish on this thread alone, with the same bits, rather
                // than hand over every step.
                let window = window_start.elapsed();
                let busy_waiting = waited.as_secs_f64() > SOLO_WAIT_FRACTION * window.as_secs_f64();
                if busy_waiting && was_waiting {
                    stop_others();
                    solo = true;
                    log::info!(
                        "step {step}: the stepping threads waited {:.0} % of the last {SOLO_CHECK_STEPS} steps; continuing on one thread (same results)",
                        100.0 * waited.as_secs_f64() / window.as_secs_f64()
                    );
                }
                was_waiting = busy_waiting;
                (waited, window_start) = (std::time::Duration::ZERO, std::time::Instant::now());
            }
        }
        Ok(())
    })?;
    if total_steps % 2 == 1 {
        state.x.copy_from_slice(&x_odd);
    }
    // The frames of the last two steps, here: the others have left.
    for s in [total_steps - 1, total_steps] {
        if !frame_at(s, 0) {
            continue;
        }
        let (buf, d) = (&mut bufs[slot_of(s)], frame_dissipated[slot_of(s)]);
        let frame = if s < total_steps {
            // Its spring energies came from the last step's force loop.
            spec.finish_from_energies(s, buf, d)?
        } else {
            spec.serial(model, buf, s, &state.x, &state.v, d)?
        };
        on_frame(frame)?;
    }
    Ok(())
}
