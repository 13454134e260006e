//! 26-connected components of a binary mask.

use std::collections::VecDeque;

use ndarray::Array3;

/// Component ids per voxel (0 = background, 1.. in scan order) and the size
/// of each component (index id - 1).
pub fn label26(mask: &Array3<u8>) -> (Array3<u32>, Vec<usize>) {
    let (nz, ny, nx) = mask.dim();
    let mut ids = Array3::<u32>::zeros((nz, ny, nx));
    let mut sizes = Vec::new();
    let mut queue = VecDeque::new();
    for z in 0..nz {
        for y in 0..ny {
            for x in 0..nx {
                if mask[[z, y, x]] == 0 || ids[[z, y, x]] != 0 {
                    continue;
                }
                let id = sizes.len() as u32 + 1;
                ids[[z, y, x]] = id;
                queue.push_back([z, y, x]);
                let mut size = 0;
                while let Some([cz, cy, cx]) = queue.pop_front() {
                    size += 1;
                    for dz in -1i64..=1 {
                        for dy in -1i64..=1 {
                            for dx in -1i64..=1 {
                                let (zz, yy, xx) = (cz as i64 + dz, cy as i64 + dy, cx as i64 + dx);
                                if zz < 0
                                    || yy < 0
                                    || xx < 0
                                    || zz >= nz as i64
                                    || yy >= ny as i64
                                    || xx >= nx as i64
                                {
                                    continue;
                                }
                                let p = [zz as usize, yy as usize, xx as usize];
                                if mask[p] != 0 && ids[p] == 0 {
                                    ids[p] = id;
                                    queue.push_back(p);
                                }
                            }
                        }
                    }
                }
                sizes.push(size);
            }
        }
    }
    (ids, sizes)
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
    let id = match seed {
        Some(p) => *ids.get(p)?,
        None => {
            let (i, _) = sizes
                .iter()
                .enumerate()
                .max_by_key(|(i, s)| (**s, usize::MAX - *i))?;
            i as u32 + 1
        }
    };
    if id == 0 {
        return None;
    }
    Some(ids.mapv(|v| u8::from(v == id)))
}

/// The 26-connected component of `mask` holding `seed` (z, y, x).
fn flood26(mask: &Array3<u8>, seed: [usize; 3]) -> Array3<u8> {
    let (nz, ny, nx) = mask.dim();
    let mut out = Array3::<u8>::zeros((nz, ny, nx));
    let mut stack = vec![seed];
    out[seed] = 1;
    while let Some([cz, cy, cx]) = stack.pop() {
        for z in cz.saturating_sub(1)..=(cz + 1).min(nz - 1) {
            for y in cy.saturating_sub(1)..=(cy + 1).min(ny - 1) {
                for x in cx.saturating_sub(1)..=(cx + 1).min(nx - 1) {
                    if mask[[z, y, x]] != 0 && out[[z, y, x]] == 0 {
                        out[[z, y, x]] = 1;
                        stack.push([z, y, x]);
                    }
                }
            }
        }
    }
    out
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
