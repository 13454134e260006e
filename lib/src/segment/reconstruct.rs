//! Opening by reconstruction: cut the thin bridges an opening cuts, keep
//! the thin parts of the object itself.
//!
//! A plain opening removes every part thinner than its cube, and with them
//! the thin sheets and tubes of the object (gyral white matter, fins of a
//! muscle). Here the opening only decides what the object's core is; the
//! voxels it removed are then given back where they belong to that core:
//!
//! - A removed voxel is a *mixture* when, along one of the 13 lattice
//!   directions, its run of mask voxels is no wider than the opening's
//!   cube and ends in a darker class on one side and a brighter class on
//!   the other. That is a partial-volume shell on the interface of two
//!   other tissues (blurred dark-to-bright edges pass through the object's
//!   intensity), not a structure of the object's own; it stays removed.
//! - A removed voxel must also show the object's intensity beyond what
//!   noise explains: its own intensity at least two noise deviations
//!   inside the object's intensity window, or, where noise is averaged
//!   down along it, the mean over some 3x3 square through it in one of the
//!   three axis planes inside the window. A sheet (or a tube two voxels
//!   wide) of the object holds such a square; a voxel that noise alone
//!   lifted into the object's class, with its neighbours of another
//!   tissue, does not.
//! - The other removed voxels are shared out between the opened mask's
//!   components by a breadth-first growth from all of them at once, in
//!   26-connected steps through removed voxels. A voxel reached first
//!   from the object's core goes back to the object; a voxel reached first
//!   (or in the same step) from another component stays cut. A thin bridge
//!   between the core and another object is thus cut at its middle, and a
//!   thin fin with nothing at its far end comes back whole.
//! - An opened component under 1 % of the core's size is not another
//!   object: it is shared out like the removed voxels, so the thick edge
//!   of a thin sheet (a tube along a fin's rim) comes back with the sheet.

use ndarray::Array3;

use super::components;

/// The 13 directions of the 26-neighbourhood, one of each opposite pair.
fn half_directions() -> Vec<[isize; 3]> {
    let mut d = Vec::with_capacity(13);
    for dz in -1isize..=1 {
        for dy in -1isize..=1 {
            for dx in -1isize..=1 {
                let o = [dz, dy, dx];
                // The first nonzero component positive.
                if o.iter().find(|v| **v != 0).is_some_and(|v| *v > 0) {
                    d.push(o);
                }
            }
        }
    }
    d
}

/// Opened components below this fraction of the core's size are not
/// other objects but parts of the object (the thick end of a thin sheet,
/// a tube at a fin's edge) or noise specks; they are given to whichever
/// side reaches them first.
const MINOR_FRACTION: f64 = 0.01;

/// What a run of mask voxels ends in.
#[derive(Debug, Clone, Copy, PartialEq)]
enum End {
    Darker,
    Brighter,
    /// The volume border, or a class of the object (a run inside the
    /// object's own classes that the mask does not hold).
    Neither,
}

/// What the object is, beside its mask: the classification it came from.
#[derive(Debug, Clone, Copy)]
pub struct Classes<'a> {
    /// Class per voxel, ascending in intensity.
    pub labels: &'a Array3<u8>,
    /// The object's classes, `first..=last`.
    pub first: u8,
    pub last: u8,
    pub intensity: &'a Array3<f32>,
    /// Intensities that classify as the object, [lo, hi).
    pub window: (f64, f64),
    /// Noise standard deviation of the intensity.
    pub noise: f64,
}

/// Whether `at` has the object's intensity by the rule of the module docs
/// (squares clamped at the borders).
fn has_object_intensity(c: &Classes, at: [usize; 3]) -> bool {
    let own = c.intensity[at] as f64;
    let margin = 2.0 * c.noise;
    if own >= c.window.0 + margin && own < c.window.1 - margin {
        return true;
    }
    let (nz, ny, nx) = c.intensity.dim();
    let n = [nz, ny, nx];
    let clamp = |v: isize, a: usize| v.clamp(0, n[a] as isize - 1) as usize;
    (0..3).any(|normal| {
        let [p, q] = match normal {
            0 => [1, 2],
            1 => [0, 2],
            _ => [0, 1],
        };
        let mut sum = 0.0f64;
        for i in -1isize..=1 {
            for j in -1isize..=1 {
                let mut v = at.map(|v| v as isize);
                v[p] += i;
                v[q] += j;
                let idx = [clamp(v[0], 0), clamp(v[1], 1), clamp(v[2], 2)];
                sum += c.intensity[idx] as f64;
            }
        }
        let mean = sum / 9.0;
        mean >= c.window.0 && mean < c.window.1
    })
}

/// Voxel-by-voxel rule of the module docs; `mask` the closed selection.
fn is_mixture(
    mask: &Array3<u8>,
    c: &Classes,
    at: [usize; 3],
    width: usize,
    dirs: &[[isize; 3]],
) -> bool {
    let (labels, classes) = (c.labels, (c.first, c.last));
    let dims = mask.dim();
    let dims = [dims.0 as isize, dims.1 as isize, dims.2 as isize];
    let end_of = |d: [isize; 3], sign: isize| -> (usize, End) {
        let mut p = at.map(|v| v as isize);
        for steps in 0..=width {
            for a in 0..3 {
                p[a] += sign * d[a];
            }
            if (0..3).any(|a| p[a] < 0 || p[a] >= dims[a]) {
                return (steps, End::Neither);
            }
            let q = [p[0] as usize, p[1] as usize, p[2] as usize];
            if mask[q] == 0 {
                let l = labels[q];
                let end = if l < classes.0 {
                    End::Darker
                } else if l > classes.1 {
                    End::Brighter
                } else {
                    End::Neither
                };
                return (steps, end);
            }
        }
        (width + 1, End::Neither)
    };
    dirs.iter().any(|&d| {
        let (a, ea) = end_of(d, 1);
        let (b, eb) = end_of(d, -1);
        a + b < width
            && matches!(
                (ea, eb),
                (End::Darker, End::Brighter) | (End::Brighter, End::Darker)
            )
    })
}

/// Opening of `closed` by a (2r+1)^3 cube with reconstruction (module
/// docs): the component of the opened mask holding `seed` (the nearest
/// one through the closed mask where the opening removed the seed's voxel;
/// without a seed the largest), plus the removed voxels that are not
/// mixtures and are nearer to it than to any other opened component. None
/// when the opening leaves nothing (or nothing the seed reaches).
pub fn open_reconstruct(
    closed: &Array3<u8>,
    classes: &Classes,
    r: usize,
    seed: Option<[usize; 3]>,
) -> Option<Reconstruction> {
    let opened = super::morphology::open(closed, r);
    let (ids, sizes) = components::label26(&opened);
    let core = match seed {
        Some(p) => nearest_component(closed, &ids, p),
        None => sizes
            .iter()
            .enumerate()
            .max_by(|a, b| a.1.cmp(b.1).then(b.0.cmp(&a.0)))
            .map_or(0, |(i, _)| i as u32 + 1),
    };
    if core == 0 {
        return None;
    }
    let (nz, ny, nx) = closed.dim();
    let width = 2 * r + 1;
    let minor_limit = (MINOR_FRACTION * sizes[core as usize - 1] as f64).ceil() as usize;
    let dirs = half_directions();
    // Owner per voxel: 0 unreached removed voxel, 1 the core, 2 another
    // component, BLOCKED neither mask nor a candidate.
    const BLOCKED: u8 = u8::MAX;
    let mut owner = Array3::<u8>::from_elem((nz, ny, nx), BLOCKED);
    let mut frontier: Vec<[usize; 3]> = Vec::new();
    let (mut mixtures, mut faint) = (0usize, 0usize);
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let p = [z, y, x];
                let id = ids[p];
                let minor = id != 0 && id != core && sizes[id as usize - 1] < minor_limit;
                if id != 0 && !minor {
                    owner[p] = if id == core { 1 } else { 2 };
                    frontier.push(p);
                } else if minor {
                    // Solid, but too small to be another object: it joins
                    // whichever side reaches it first.
                    owner[p] = 0;
                } else if closed[p] != 0 {
                    if is_mixture(closed, classes, p, width, &dirs) {
                        mixtures += 1;
                    } else if !has_object_intensity(classes, p) {
                        faint += 1;
                    } else {
                        owner[p] = 0;
                    }
                }
            }
        }
    }
    // Level-synchronous growth: a voxel reached in one step by both sides
    // stays cut, whatever the scan order.
    let mut reached = Array3::<u8>::zeros((nz, ny, nx));
    let mut next: Vec<[usize; 3]> = Vec::new();
    while !frontier.is_empty() {
        next.clear();
        for &p in &frontier {
            let side = owner[p];
            for q in neighbours26(p, (nz, ny, nx)) {
                if owner[q] != 0 {
                    continue;
                }
                if reached[q] == 0 {
                    next.push(q);
                }
                reached[q] |= side;
            }
        }
        for &q in &next {
            owner[q] = if reached[q] & 2 != 0 { 2 } else { 1 };
        }
        std::mem::swap(&mut frontier, &mut next);
    }
    let mut mask = Array3::<u8>::zeros((nz, ny, nx));
    let (mut restored, mut other) = (0usize, 0usize);
    for ((m, o), (i, c)) in mask
        .iter_mut()
        .zip(owner.iter())
        .zip(ids.iter().zip(closed.iter()))
    {
        if *o == 1 {
            *m = 1;
            restored += usize::from(*i == 0);
        } else if *c != 0 && *i != 0 {
            other += 1;
        }
    }
    Some(Reconstruction {
        opened,
        mask,
        restored,
        mixtures,
        faint,
        other_components: other,
    })
}

/// The 26 neighbours of p inside a volume of `dims`, z slowest.
fn neighbours26(
    p: [usize; 3],
    (nz, ny, nx): (usize, usize, usize),
) -> impl Iterator<Item = [usize; 3]> {
    let lo = |c: usize| c.saturating_sub(1);
    let hi = |c: usize, n: usize| (c + 1).min(n - 1);
    (lo(p[0])..=hi(p[0], nz)).flat_map(move |z| {
        (lo(p[1])..=hi(p[1], ny)).flat_map(move |y| {
            (lo(p[2])..=hi(p[2], nx))
                .map(move |x| [z, y, x])
                .filter(move |q| *q != p)
        })
    })
}

/// The opened component of the seed voxel; where the opening removed the
/// seed itself (it sits in a part thinner than the opening's cube), the
/// one nearest to it through the closed mask (26-connected steps; among
/// those reached in the same step, the lowest flat index). 0 when none is
/// reachable.
fn nearest_component(closed: &Array3<u8>, ids: &Array3<u32>, seed: [usize; 3]) -> u32 {
    if ids[seed] != 0 || closed[seed] == 0 {
        return ids[seed];
    }
    let mut seen = Array3::<bool>::from_elem(closed.dim(), false);
    seen[seed] = true;
    let mut frontier = vec![seed];
    while !frontier.is_empty() {
        let mut next = Vec::new();
        let mut found: Option<([usize; 3], u32)> = None;
        for &p in &frontier {
            for q in neighbours26(p, closed.dim()) {
                if seen[q] || closed[q] == 0 {
                    continue;
                }
                seen[q] = true;
                if ids[q] != 0 {
                    if found.is_none_or(|(f, _)| q < f) {
                        found = Some((q, ids[q]));
                    }
                } else {
                    next.push(q);
                }
            }
        }
        if let Some((_, id)) = found {
            return id;
        }
        frontier = next;
    }
    0
}

/// The result of [`open_reconstruct`] and its counts.
#[derive(Debug, Clone)]
pub struct Reconstruction {
    /// The plain opening.
    pub opened: Array3<u8>,
    /// The object: the core and the voxels given back to it.
    pub mask: Array3<u8>,
    /// Removed voxels given back.
    pub restored: usize,
    /// Removed voxels found to be mixtures (left out).
    pub mixtures: usize,
    /// Removed voxels without the object's intensity in any 3x3 square
    /// (left out).
    pub faint: usize,
    /// Opened voxels of other components (left out).
    pub other_components: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use ndarray::s;

    /// Reconstruct with intensity = class and class 1 the object.
    fn run(mask: &Array3<u8>, labels: &Array3<u8>, seed: [usize; 3]) -> Option<Reconstruction> {
        let intensity = labels.mapv(|l| l as f32);
        let classes = Classes {
            labels,
            first: 1,
            last: 1,
            intensity: &intensity,
            window: (0.5, 1.5),
            noise: 0.3,
        };
        open_reconstruct(mask, &classes, 1, Some(seed))
    }

    #[test]
    fn a_thin_fin_comes_back_and_a_thin_bridge_is_cut_in_the_middle() {
        // Two 7^3 blocks joined by a bridge 9 voxels long, 2 wide and 1
        // thick; the first block also carries a fin as thin with nothing
        // beyond.
        let mut m = Array3::<u8>::zeros((9, 9, 30));
        m.slice_mut(s![1..8, 1..8, 1..8]).fill(1);
        m.slice_mut(s![1..8, 1..8, 17..24]).fill(1);
        m.slice_mut(s![4, 4..6, 8..17]).fill(1);
        m.slice_mut(s![4..6, 8, 1..6]).fill(1);
        let r = run(&m, &m, [4, 4, 4]).unwrap();
        // The fin is back whole.
        assert!(r.mask.slice(s![4..6, 8, 1..6]).iter().all(|v| *v == 1));
        // The second block is not part of the object, nor the far half of
        // the bridge; the near half is.
        assert!(r.mask.slice(s![1..8, 1..8, 17..24]).iter().all(|v| *v == 0));
        for y in 4..6 {
            let bridge: Vec<u8> = r.mask.slice(s![4, y, 8..17]).to_vec();
            assert_eq!(bridge, vec![1, 1, 1, 1, 0, 0, 0, 0, 0], "{bridge:?}");
        }
        // A plain opening would have lost the fin.
        assert!(r.opened.slice(s![4..6, 8, 1..6]).iter().all(|v| *v == 0));
        assert_eq!(r.mixtures, 0);
        assert_eq!(r.faint, 0);
        // A bridge one voxel wide has no 3x3 square more than a third full
        // but at its two ends, where the blocks fill the squares: the other
        // 7 are faint and stay cut, and the end at the core comes back.
        m.slice_mut(s![4, 5, 8..17]).fill(0);
        let r = run(&m, &m, [4, 4, 4]).unwrap();
        assert_eq!(r.faint, 7);
        let bridge: Vec<u8> = r.mask.slice(s![4, 4, 8..17]).to_vec();
        assert_eq!(bridge, vec![1, 0, 0, 0, 0, 0, 0, 0, 0], "{bridge:?}");
        assert_eq!(r.other_components, 343);
    }

    #[test]
    fn a_partial_volume_shell_between_darker_and_brighter_stays_removed() {
        // A 7^3 block of class 1; beside it a 1-voxel shell of class 1
        // between class 0 (darker, below) and class 2 (brighter, above).
        let mut labels = Array3::<u8>::zeros((12, 9, 9));
        labels.slice_mut(s![1..8, 1..8, 1..8]).fill(1);
        labels.slice_mut(s![9, .., ..]).fill(1);
        labels.slice_mut(s![10.., .., ..]).fill(2);
        // The shell touches the block through a 1-voxel neck at z = 8.
        labels[[8, 4, 4]] = 1;
        let mask = labels.mapv(|l| u8::from(l == 1));
        let r = run(&mask, &labels, [4, 4, 4]).unwrap();
        assert!(r.mask.slice(s![9, .., ..]).iter().all(|v| *v == 0));
        assert!(r.mixtures >= 81, "{}", r.mixtures);
        // The same shell between two darker classes is a thin sheet of the
        // object and comes back.
        let mut dark = labels.clone();
        dark.slice_mut(s![10.., .., ..]).fill(0);
        let r = run(&mask, &dark, [4, 4, 4]).unwrap();
        assert!(r.mask.slice(s![9, .., ..]).iter().all(|v| *v == 1));
        assert_eq!(r.mixtures, 0);
    }

    #[test]
    fn a_seed_the_opening_removed_takes_the_nearest_opened_part() {
        // Two 7^3 blocks, the seed at the far end of a thin fin on the
        // first: the opening removes the seed, the first block is the
        // object, the second (farther along the mask) is not.
        let mut m = Array3::<u8>::zeros((9, 9, 40));
        m.slice_mut(s![1..8, 1..8, 1..8]).fill(1);
        m.slice_mut(s![1..8, 1..8, 30..37]).fill(1);
        m.slice_mut(s![4, 4, 8..20]).fill(1);
        m.slice_mut(s![4, 4, 20..30]).fill(1);
        let r = run(&m, &m, [4, 4, 12]).unwrap();
        assert_eq!(r.opened[[4, 4, 12]], 0);
        assert!(r.mask.slice(s![1..8, 1..8, 1..8]).iter().all(|v| *v == 1));
        assert!(r.mask.slice(s![1..8, 1..8, 30..37]).iter().all(|v| *v == 0));
        // Nearer the second block, the seed picks it.
        let r = run(&m, &m, [4, 4, 26]).unwrap();
        assert!(r.mask.slice(s![1..8, 1..8, 30..37]).iter().all(|v| *v == 1));
        assert!(r.mask.slice(s![1..8, 1..8, 1..8]).iter().all(|v| *v == 0));
    }

    #[test]
    fn nothing_at_the_seed_is_none() {
        let mut m = Array3::<u8>::zeros((5, 5, 5));
        m.slice_mut(s![2, 2, ..]).fill(1);
        assert!(run(&m, &m, [2, 2, 2]).is_none());
    }
}
