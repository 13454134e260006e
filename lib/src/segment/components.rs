//! 26-connected components of a binary mask.

use ndarray::Array3;

/// The mask in a buffer with a one-voxel background frame, so that all 26
/// neighbours of every voxel are in the buffer: (buffer with 1 for
/// foreground, the 26 neighbour offsets, the strides (z, y)).
fn padded(mask: &Array3<u8>) -> (Vec<u8>, [isize; 26], [usize; 2]) {
    let (nz, ny, nx) = mask.dim();
    let (sy, sz) = (nx + 2, (nx + 2) * (ny + 2));
    let mut buf = vec![0u8; sz * (nz + 2)];
    for (z, plane) in mask.outer_iter().enumerate() {
        for (y, row) in plane.outer_iter().enumerate() {
            let at = (z + 1) * sz + (y + 1) * sy + 1;
            for (b, v) in buf[at..at + nx].iter_mut().zip(row.iter()) {
                *b = u8::from(*v != 0);
            }
        }
    }
    (buf, neighbour_offsets(sz, sy), [sz, sy])
}

/// Flat offsets of the 26 neighbours of a voxel in a C-order buffer with
/// strides `sz` (planes) and `sy` (rows), in (dz, dy, dx) scan order.
pub(super) fn neighbour_offsets(sz: usize, sy: usize) -> [isize; 26] {
    let mut offsets = [0isize; 26];
    let mut k = 0;
    for dz in -1isize..=1 {
        for dy in -1isize..=1 {
            for dx in -1isize..=1 {
                if (dz, dy, dx) != (0, 0, 0) {
                    offsets[k] = dz * sz as isize + dy * sy as isize + dx;
                    k += 1;
                }
            }
        }
    }
    offsets
}

/// `f` of the padded-buffer values of the voxels of an (nz, ny, nx) volume.
fn unpad<T: Copy, U: Copy + Default>(
    buf: &[T],
    dims: (usize, usize, usize),
    [sz, sy]: [usize; 2],
    f: impl Fn(T) -> U,
) -> Array3<U> {
    let (nz, ny, nx) = dims;
    let mut out = Vec::with_capacity(nz * ny * nx);
    for z in 0..nz {
        for y in 0..ny {
            let at = (z + 1) * sz + (y + 1) * sy + 1;
            out.extend(buf[at..at + nx].iter().map(|v| f(*v)));
        }
    }
    Array3::from_shape_vec(dims, out).unwrap_or_else(|_| Array3::from_elem(dims, U::default()))
}

/// Component ids per voxel (0 = background, 1.. in scan order) and the size
/// of each component (index id - 1).
pub fn label26(mask: &Array3<u8>) -> (Array3<u32>, Vec<usize>) {
    let dims = mask.dim();
    let (fg, offsets, strides) = padded(mask);
    let mut ids = vec![0u32; fg.len()];
    let mut sizes = Vec::new();
    let mut stack: Vec<usize> = Vec::new();
    let (nz, ny, nx) = dims;
    let [sz, sy] = strides;
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                let i = (z + 1) * sz + (y + 1) * sy + x + 1;
                if fg[i] == 0 || ids[i] != 0 {
                    continue;
                }
                let id = sizes.len() as u32 + 1;
                ids[i] = id;
                stack.push(i);
                let mut size = 0;
                while let Some(c) = stack.pop() {
                    size += 1;
                    for o in offsets {
                        let j = c.wrapping_add_signed(o);
                        if fg[j] != 0 && ids[j] == 0 {
                            ids[j] = id;
                            stack.push(j);
                        }
                    }
                }
                sizes.push(size);
            }
        }
    }
    (unpad(&ids, dims, strides, |v| v), sizes)
}

/// The component holding voxel `seed` (z, y, x), or the largest (first in
/// scan order among equals) when `seed` is None. None when the mask is empty
/// or the seed is background.
pub fn keep_component(mask: &Array3<u8>, seed: Option<[usize; 3]>) -> Option<Array3<u8>> {
    if let Some(p) = seed {
        // One flood fill from the seed is enough.
        if *mask.get(p)? == 0 {
            return None;
        }
        return Some(flood26(mask, p));
    }
    let (ids, sizes) = label26(mask);
    let (i, _) = sizes
        .iter()
        .enumerate()
        .max_by_key(|(i, s)| (**s, usize::MAX - *i))?;
    let id = i as u32 + 1;
    Some(ids.mapv(|v| u8::from(v == id)))
}

/// The 26-connected component of `mask` holding `seed` (z, y, x).
fn flood26(mask: &Array3<u8>, seed: [usize; 3]) -> Array3<u8> {
    let dims = mask.dim();
    // 0 background, 1 foreground not reached, 2 reached.
    let (mut buf, offsets, strides) = padded(mask);
    let [sz, sy] = strides;
    let s = (seed[0] + 1) * sz + (seed[1] + 1) * sy + seed[2] + 1;
    buf[s] = 2;
    let mut stack = vec![s];
    while let Some(c) = stack.pop() {
        for o in offsets {
            let j = c.wrapping_add_signed(o);
            if buf[j] == 1 {
                buf[j] = 2;
                stack.push(j);
            }
        }
    }
    unpad(&buf, dims, strides, |v| u8::from(v == 2))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn diagonal_neighbours_connect_and_gaps_do_not() {
        let mut m = Array3::<u8>::zeros((4, 4, 4));
        m[[0, 0, 0]] = 1;
        m[[1, 1, 1]] = 1; // corner-touching: same component
        m[[3, 3, 3]] = 1; // separated by a gap
        let (_, sizes) = label26(&m);
        assert_eq!(sizes, vec![2, 1]);
        let k = keep_component(&m, Some([3, 3, 3])).unwrap();
        assert_eq!(k.iter().map(|v| *v as usize).sum::<usize>(), 1);
        assert_eq!(keep_component(&m, None).unwrap()[[1, 1, 1]], 1);
        assert!(keep_component(&m, Some([2, 0, 0])).is_none());
    }
}
