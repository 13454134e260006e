//! Binary morphology on `[z][y][x]` masks with a (2r+1)^3 cube: separable
//! erosion/dilation; opening and closing; hole filling.

use ndarray::Array3;
use rayon::prelude::*;

/// Combine `row` into `out`: OR for dilation, AND for erosion.
fn combine(out: &mut [u8], row: &[u8], dilate: bool) {
    if dilate {
        out.iter_mut().zip(row).for_each(|(o, v)| *o |= *v);
    } else {
        out.iter_mut().zip(row).for_each(|(o, v)| *o &= *v);
    }
}

/// Separable erosion/dilation with radius r along each axis (z, y, x) of
/// the C-order buffer, in place; outside the volume counts as background
/// for both. Along z the output planes are independent; along y and x the
/// z slices are (parallel over both).
fn pass(buf: &mut [u8], dims: [usize; 3], r: usize, dilate: bool) {
    let [nz, ny, nx] = dims;
    let plane = ny * nx;
    if plane == 0 || nz == 0 || r == 0 {
        return;
    }
    // Along z: rows are whole planes.
    let src = buf.to_vec();
    buf.par_chunks_mut(plane).enumerate().for_each(|(k, out)| {
        if !dilate && (k < r || k + r >= nz) {
            out.fill(0);
            return;
        }
        let (lo, hi) = (k.saturating_sub(r), (k + r).min(nz - 1));
        out.copy_from_slice(&src[lo * plane..][..plane]);
        for m in lo + 1..=hi {
            combine(out, &src[m * plane..][..plane], dilate);
        }
    });
    buf.par_chunks_mut(plane)
        .for_each_init(Vec::new, |s: &mut Vec<u8>, slice| {
            // Along y: rows of nx values within the slice.
            s.clear();
            s.extend_from_slice(slice);
            for k in 0..ny {
                let out = &mut slice[k * nx..][..nx];
                if !dilate && (k < r || k + r >= ny) {
                    out.fill(0);
                    continue;
                }
                let (lo, hi) = (k.saturating_sub(r), (k + r).min(ny - 1));
                out.copy_from_slice(&s[lo * nx..][..nx]);
                for m in lo + 1..=hi {
                    combine(out, &s[m * nx..][..nx], dilate);
                }
            }
            // Along x: each row with itself shifted by 1..=r either way.
            s.clear();
            s.extend_from_slice(slice);
            for (out, row) in slice.chunks_mut(nx).zip(s.chunks(nx)) {
                for d in 1..=r.min(nx - 1) {
                    combine(&mut out[d..], &row[..nx - d], dilate);
                    combine(&mut out[..nx - d], &row[d..], dilate);
                }
                if !dilate {
                    out[..r.min(nx)].fill(0);
                    out[nx.saturating_sub(r)..].fill(0);
                }
            }
        });
}

/// Apply `pass` to an owned array (standard layout).
fn passes(mut a: Array3<u8>, r: usize, order: &[bool]) -> Array3<u8> {
    if r == 0 {
        return a;
    }
    if !a.is_standard_layout() {
        a = a.as_standard_layout().to_owned();
    }
    let (nz, ny, nx) = a.dim();
    if let Some(buf) = a.as_slice_mut() {
        for &dilate in order {
            pass(buf, [nz, ny, nx], r, dilate);
        }
    }
    a
}

pub fn erode(a: &Array3<u8>, r: usize) -> Array3<u8> {
    passes(a.clone(), r, &[false])
}

pub fn dilate(a: &Array3<u8>, r: usize) -> Array3<u8> {
    passes(a.clone(), r, &[true])
}

/// Opening (erode then dilate): removes parts thinner than 2r+1 voxels.
pub fn open(a: &Array3<u8>, r: usize) -> Array3<u8> {
    passes(a.clone(), r, &[false, true])
}

/// Closing (dilate then erode): fills gaps narrower than 2r+1 voxels. The
/// volume is padded by r so the object's border is not eroded away.
pub fn close(a: &Array3<u8>, r: usize) -> Array3<u8> {
    if r == 0 {
        return a.clone();
    }
    let (nz, ny, nx) = a.dim();
    let mut p = Array3::<u8>::zeros((nz + 2 * r, ny + 2 * r, nx + 2 * r));
    p.slice_mut(ndarray::s![r..r + nz, r..r + ny, r..r + nx])
        .assign(a);
    let c = passes(p, r, &[true, false]);
    c.slice(ndarray::s![r..r + nz, r..r + ny, r..r + nx])
        .to_owned()
}

/// Fill interior holes: background not 6-connected to the volume border
/// becomes foreground (6-connected background is the dual of a
/// 26-connected object).
pub fn fill_holes(a: &Array3<u8>) -> Array3<u8> {
    // Only the object's bounding box (plus one voxel) can hold holes.
    let (dz, dy, dx) = a.dim();
    let mut lo = [usize::MAX; 3];
    let mut hi = [0usize; 3];
    for (z, plane) in a.outer_iter().enumerate() {
        for (y, row) in plane.outer_iter().enumerate() {
            let first = row.iter().position(|v| *v != 0);
            let Some(first) = first else { continue };
            let last = row.len() - 1 - row.iter().rev().position(|v| *v != 0).unwrap_or(0);
            for (k, (l, h)) in [(z, z), (y, y), (first, last)].into_iter().enumerate() {
                lo[k] = lo[k].min(l);
                hi[k] = hi[k].max(h);
            }
        }
    }
    if lo[0] == usize::MAX {
        return a.clone();
    }
    let lo = lo.map(|l| l.saturating_sub(1));
    let hi = [
        (hi[0] + 1).min(dz - 1),
        (hi[1] + 1).min(dy - 1),
        (hi[2] + 1).min(dx - 1),
    ];
    let sub = a.slice(ndarray::s![lo[0]..=hi[0], lo[1]..=hi[1], lo[2]..=hi[2]]);
    let filled = fill_holes_box(&sub.to_owned());
    let mut out = a.clone();
    out.slice_mut(ndarray::s![lo[0]..=hi[0], lo[1]..=hi[1], lo[2]..=hi[2]])
        .assign(&filled);
    out
}

/// Voxel state in the padded flood-fill buffer of `fill_holes_box`.
const OPEN: u8 = 0;
const WALL: u8 = 1;
const REACHED: u8 = 2;

fn fill_holes_box(a: &Array3<u8>) -> Array3<u8> {
    let (nz, ny, nx) = a.dim();
    // A one-voxel WALL frame around the box: every neighbour of a box
    // voxel is then in the buffer, and the frame is never entered.
    let (px, py) = (nx + 2, ny + 2);
    let (sy, sz) = (px, px * py);
    let mut state = vec![WALL; px * py * (nz + 2)];
    let mut stack: Vec<usize> = Vec::new();
    for ((z, y, x), v) in a.indexed_iter() {
        let i = (z + 1) * sz + (y + 1) * sy + x + 1;
        if *v != 0 {
            continue;
        }
        let border = z == 0 || y == 0 || x == 0 || z + 1 == nz || y + 1 == ny || x + 1 == nx;
        if border {
            state[i] = REACHED;
            stack.push(i);
        } else {
            state[i] = OPEN;
        }
    }
    while let Some(i) = stack.pop() {
        for j in [i - 1, i + 1, i - sy, i + sy, i - sz, i + sz] {
            if state[j] == OPEN {
                state[j] = REACHED;
                stack.push(j);
            }
        }
    }
    Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| {
        u8::from(state[(z + 1) * sz + (y + 1) * sy + x + 1] != REACHED)
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Erosion/dilation by definition: min/max over the cube, outside = 0.
    fn brute(a: &Array3<u8>, r: usize, dilate: bool) -> Array3<u8> {
        let (nz, ny, nx) = a.dim();
        let r = r as isize;
        Array3::from_shape_fn((nz, ny, nx), |(z, y, x)| {
            let mut any = false;
            let mut all = true;
            for dz in -r..=r {
                for dy in -r..=r {
                    for dx in -r..=r {
                        let (zz, yy, xx) = (z as isize + dz, y as isize + dy, x as isize + dx);
                        let inside = zz >= 0
                            && yy >= 0
                            && xx >= 0
                            && zz < nz as isize
                            && yy < ny as isize
                            && xx < nx as isize;
                        let v = inside && a[[zz as usize, yy as usize, xx as usize]] != 0;
                        any |= v;
                        all &= v;
                    }
                }
            }
            u8::from(if dilate { any } else { all })
        })
    }

    #[test]
    fn separable_passes_match_the_definition() {
        let mut rng = crate::phantom::Rng::new(7);
        let a = Array3::from_shape_fn((9, 11, 13), |_| u8::from(rng.uniform() < 0.7));
        for r in [1, 2, 7] {
            assert_eq!(erode(&a, r), brute(&a, r, false), "erode r={r}");
            assert_eq!(dilate(&a, r), brute(&a, r, true), "dilate r={r}");
        }
    }

    #[test]
    fn opening_removes_thin_plate_and_keeps_block() {
        let mut a = Array3::<u8>::zeros((12, 12, 12));
        a.slice_mut(ndarray::s![2..9, 2..9, 2..9]).fill(1);
        a.slice_mut(ndarray::s![5, 0..12, 9..12]).fill(1); // a 1-voxel plate
        let o = open(&a, 1);
        assert_eq!(o.iter().map(|v| *v as usize).sum::<usize>(), 343);
        assert_eq!(o[[5, 5, 10]], 0);
    }

    #[test]
    fn closing_fills_a_slot_and_keeps_border_objects() {
        let mut a = Array3::<u8>::zeros((6, 8, 8));
        a.fill(1);
        a.slice_mut(ndarray::s![.., 4, 2..6]).fill(0); // a 1-voxel slot
        let c = close(&a, 1);
        assert!(c.iter().all(|v| *v == 1));
    }

    #[test]
    fn fills_a_cavity_but_not_a_tunnel() {
        let mut a = Array3::<u8>::zeros((7, 7, 7));
        a.slice_mut(ndarray::s![1..6, 1..6, 1..6]).fill(1);
        a[[3, 3, 3]] = 0;
        assert_eq!(fill_holes(&a)[[3, 3, 3]], 1);
        a.slice_mut(ndarray::s![3, 3, ..]).fill(0);
        assert_eq!(fill_holes(&a)[[3, 3, 3]], 0);
    }
}
