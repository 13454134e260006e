//! Geometric nested dissection of a voxel mesh: a fill-reducing ordering for
//! the Cholesky factor of K that beats minimum degree on 3-D meshes.
//!
//! Nodes lie on a lattice and couple only to lattice neighbours (|di|, |dj|,
//! |dk| <= 1), so a plane of nodes at one lattice coordinate separates the
//! nodes on either side. Recursively split the node set along the longest
//! extent of its bounding box at the median plane, and order: left part,
//! right part, separator plane last (George 1973, "Nested dissection of a
//! regular finite element mesh", SIAM J. Numer. Anal. 10:345).

/// Lattice coordinates of nodes from positions and voxel size.
pub fn lattice_coordinates(nodes: &[[f64; 3]], h: [f64; 3]) -> Vec<[i64; 3]> {
    let mut lo = [f64::INFINITY; 3];
    for p in nodes {
        for c in 0..3 {
            lo[c] = lo[c].min(p[c]);
        }
    }
    nodes
        .iter()
        .map(|p| [0, 1, 2].map(|c| ((p[c] - lo[c]) / h[c]).round() as i64))
        .collect()
}

/// Nested-dissection order of the vertices with lattice coordinates `grid`
/// (a permutation: position -> vertex).
pub fn nested_dissection(grid: &[[i64; 3]]) -> Vec<usize> {
    let mut order = Vec::with_capacity(grid.len());
    let mut verts: Vec<usize> = (0..grid.len()).collect();
    dissect(grid, &mut verts, &mut order);
    order
}

const LEAF: usize = 48;

fn dissect(grid: &[[i64; 3]], verts: &mut [usize], order: &mut Vec<usize>) {
    if verts.len() <= LEAF {
        order.extend_from_slice(verts);
        return;
    }
    let mut lo = [i64::MAX; 3];
    let mut hi = [i64::MIN; 3];
    for &v in verts.iter() {
        for c in 0..3 {
            lo[c] = lo[c].min(grid[v][c]);
            hi[c] = hi[c].max(grid[v][c]);
        }
    }
    let axis = (0..3)
        .max_by_key(|&c| (hi[c] - lo[c], 2 - c as i64))
        .unwrap_or(0);
    if hi[axis] - lo[axis] < 2 {
        // Too thin to split by a plane with nodes on both sides.
        order.extend_from_slice(verts);
        return;
    }
    // Median plane by node count, kept strictly inside the extent.
    verts.sort_unstable_by_key(|&v| (grid[v][axis], v));
    let mid = grid[verts[verts.len() / 2]][axis].clamp(lo[axis] + 1, hi[axis] - 1);
    let left_end = verts.partition_point(|&v| grid[v][axis] < mid);
    let sep_end = verts.partition_point(|&v| grid[v][axis] <= mid);
    let (left, rest) = verts.split_at_mut(left_end);
    let (sep, right) = rest.split_at_mut(sep_end - left_end);
    dissect(grid, left, order);
    dissect(grid, right, order);
    sep.sort_unstable();
    order.extend_from_slice(sep);
}

/// Row permutation (perm, perm_inv) of a free system whose rows are the
/// free DOFs `free_dofs` (full DOF = 3*node + component), ordered by
/// nested dissection of the nodes.
pub fn free_dof_ordering(
    nodes: &[[f64; 3]],
    h: [f64; 3],
    free_dofs: &[usize],
) -> (Vec<usize>, Vec<usize>) {
    let grid = lattice_coordinates(nodes, h);
    let node_order = nested_dissection(&grid);
    let mut first_free = vec![usize::MAX; nodes.len()];
    // free_dofs are ascending: the DOFs of one node are consecutive rows.
    for (i, &d) in free_dofs.iter().enumerate().rev() {
        first_free[d / 3] = i;
    }
    let mut perm = Vec::with_capacity(free_dofs.len());
    for &n in &node_order {
        let mut i = first_free[n];
        while i != usize::MAX && i < free_dofs.len() && free_dofs[i] / 3 == n {
            perm.push(i);
            i += 1;
        }
    }
    let mut perm_inv = vec![0usize; perm.len()];
    for (new, &old) in perm.iter().enumerate() {
        perm_inv[old] = new;
    }
    (perm, perm_inv)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ordering_is_a_permutation_and_separators_come_last() {
        let mut grid = Vec::new();
        for k in 0..7 {
            for j in 0..5 {
                for i in 0..9 {
                    grid.push([i, j, k]);
                }
            }
        }
        let order = nested_dissection(&grid);
        let mut seen = vec![false; grid.len()];
        for &v in &order {
            assert!(!seen[v]);
            seen[v] = true;
        }
        assert!(seen.iter().all(|&s| s));
        // The last nodes form the top-level separator: one x plane.
        let last = grid[*order.last().unwrap()][0];
        assert!(order[order.len() - 35..]
            .iter()
            .all(|&v| grid[v][0] == last));
    }

    #[test]
    fn free_dof_ordering_covers_every_free_row() {
        let nodes: Vec<[f64; 3]> = (0..40)
            .map(|i| [(i % 4) as f64, ((i / 4) % 5) as f64, (i / 20) as f64])
            .collect();
        let free: Vec<usize> = (0..120).filter(|d| d % 7 != 0).collect();
        let (perm, inv) = free_dof_ordering(&nodes, [1.0; 3], &free);
        assert_eq!(perm.len(), free.len());
        for (i, &p) in perm.iter().enumerate() {
            assert_eq!(inv[p], i);
        }
    }
}
