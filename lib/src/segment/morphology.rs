//! Binary morphology on `[z][y][x]` masks with a (2r+1)^3 cube: separable
//! erosion/dilation; opening and closing; hole filling.

use std::collections::VecDeque;

use ndarray::Array3;

/// Separable erosion/dilation with radius r along each axis of the flat
/// C-order buffer; outside the volume counts as background for both.
fn pass(a: &mut Array3<u8>, r: usize, dilate: bool) {
    let (nz, ny, nx) = a.dim();
    let dims = [nz, ny, nx];
    let Some(buf) = a.as_slice_mut() else { return };
    let mut src = buf.to_vec();
    for axis in 0..3 {
        let n = dims[axis];
        let inner: usize = dims[axis + 1..].iter().product();
        let outer: usize = dims[..axis].iter().product();
        src.copy_from_slice(buf);
        for o in 0..outer {
            let base = o * n * inner;
            for k in 0..n {
                let dst = base + k * inner;
                if !dilate && (k < r || k + r >= n) {
                    buf[dst..dst + inner].fill(0);
                    continue;
                }
                let (lo, hi) = (k.saturating_sub(r), (k + r).min(n - 1));
                let out = &mut buf[dst..dst + inner];
                out.copy_from_slice(&src[base + lo * inner..base + lo * inner + inner]);
                for m in lo + 1..=hi {
                    let row = &src[base + m * inner..base + m * inner + inner];
                    if dilate {
                        out.iter_mut().zip(row).for_each(|(o, v)| *o |= *v);
                    } else {
                        out.iter_mut().zip(row).for_each(|(o, v)| *o &= *v);
                    }
                }
            }
        }
    }
}

pub fn erode(a: &Array3<u8>, r: usize) -> Array3<u8> {
    let mut b = a.clone();
    if r > 0 {
        pass(&mut b, r, false);
    }
    b
}

pub fn dilate(a: &Array3<u8>, r: usize) -> Array3<u8> {
    let mut b = a.clone();
    if r > 0 {
        pass(&mut b, r, true);
    }
    b
}

/// Opening (erode then dilate): removes parts thinner than 2r+1 voxels.
pub fn open(a: &Array3<u8>, r: usize) -> Array3<u8> {
    dilate(&erode(a, r), r)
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
    let c = erode(&dilate(&p, r), r);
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
    for ((z, y, x), v) in a.indexed_iter() {
        if *v != 0 {
            for (k, c) in [z, y, x].into_iter().enumerate() {
                lo[k] = lo[k].min(c);
                hi[k] = hi[k].max(c);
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
    let sub = a
        .slice(ndarray::s![lo[0]..=hi[0], lo[1]..=hi[1], lo[2]..=hi[2]])
        .to_owned();
    let filled = fill_holes_box(&sub);
    let mut out = a.clone();
    out.slice_mut(ndarray::s![lo[0]..=hi[0], lo[1]..=hi[1], lo[2]..=hi[2]])
        .assign(&filled);
    out
}

fn fill_holes_box(a: &Array3<u8>) -> Array3<u8> {
    let (nz, ny, nx) = a.dim();
    let mut outside = Array3::<u8>::zeros((nz, ny, nx));
    let mut queue = VecDeque::new();
    for ((z, y, x), v) in a.indexed_iter() {
        let border = z == 0 || y == 0 || x == 0 || z + 1 == nz || y + 1 == ny || x + 1 == nx;
        if border && *v == 0 {
            outside[[z, y, x]] = 1;
            queue.push_back([z, y, x]);
        }
    }
    while let Some([z, y, x]) = queue.pop_front() {
        let nbrs = [
            (z.wrapping_sub(1), y, x),
            (z + 1, y, x),
            (z, y.wrapping_sub(1), x),
            (z, y + 1, x),
            (z, y, x.wrapping_sub(1)),
            (z, y, x + 1),
        ];
        for (zz, yy, xx) in nbrs {
            if zz < nz && yy < ny && xx < nx && a[[zz, yy, xx]] == 0 && outside[[zz, yy, xx]] == 0 {
                outside[[zz, yy, xx]] = 1;
                queue.push_back([zz, yy, xx]);
            }
        }
    }
    outside.mapv(|o| 1 - o)
}

#[cfg(test)]
mod tests {
    use super::*;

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
