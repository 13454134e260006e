//! Map displacement fields from a coarse level of the hierarchy to a finer
//! one (the paper's "simulated coarse, shown fine").
//!
//! Each fine node takes the trilinear interpolation of the coarse element
//! that contains it, through the hierarchy's [`LevelMap`] (nodes outside the
//! coarse occupancy, which only thresholded levels have, extrapolate the
//! nearest element's trilinear field, as the map stores them). Linear
//! fields are reproduced exactly at every fine node; mapping a level onto
//! itself is the identity.

use anyhow::{anyhow, bail, Result};
use rayon::prelude::*;

use crate::model::{Hierarchy, LevelMap};

/// A prepared coarse -> fine map.
#[derive(Debug, Clone)]
pub struct Refiner {
    pub from: u32,
    pub to: u32,
    pub n_coarse_nodes: usize,
    pub n_fine_nodes: usize,
    /// Per fine node: 8 coarse nodes and their weights (identity: one node).
    stencil: Vec<([u32; 8], [f64; 8])>,
    identity: bool,
}

pub use crate::geom::hex::trilinear_weights;

impl Refiner {
    /// Map level `from` (coarse) to level `to` (finer or equal).
    pub fn new(h: &Hierarchy, from: u32, to: u32) -> Result<Self> {
        let scales: Vec<String> = h.levels.iter().map(|l| l.scale.to_string()).collect();
        let coarse = h.level(from).ok_or_else(|| {
            anyhow!(
                "level {from} (the trajectory's): not in the hierarchy (levels {})",
                scales.join(", ")
            )
        })?;
        let fine = h.level(to).ok_or_else(|| {
            anyhow!(
                "target level {to}: not a level of the hierarchy (levels {})",
                scales.join(", ")
            )
        })?;
        if to == from {
            return Ok(Refiner {
                from,
                to,
                n_coarse_nodes: coarse.nodes.len(),
                n_fine_nodes: fine.nodes.len(),
                stencil: Vec::new(),
                identity: true,
            });
        }
        if to > from {
            bail!("target level {to}: must be a finer level (smaller voxel scale) than the trajectory's level {from}");
        }
        let map: &LevelMap = fine
            .maps
            .iter()
            .find(|m| m.coarse_scale == from)
            .ok_or_else(|| anyhow!("hierarchy: level {to} has no map into level {from}"))?;
        if map.element.len() != fine.nodes.len() || map.local.len() != fine.nodes.len() {
            bail!(
                "hierarchy: map of level {to} into {from} has {} entries for {} nodes",
                map.element.len(),
                fine.nodes.len()
            );
        }
        let mut stencil = Vec::with_capacity(fine.nodes.len());
        for (i, (&e, &l)) in map.element.iter().zip(&map.local).enumerate() {
            let nodes = *coarse.elements.get(e as usize).ok_or_else(|| {
                anyhow!(
                    "hierarchy: map of level {to} node {i} names coarse element {e} of {}",
                    coarse.elements.len()
                )
            })?;
            stencil.push((nodes, trilinear_weights(l)));
        }
        Ok(Refiner {
            from,
            to,
            n_coarse_nodes: coarse.nodes.len(),
            n_fine_nodes: fine.nodes.len(),
            stencil,
            identity: false,
        })
    }

    /// Interpolate a per-node field (displacement or velocity).
    pub fn map(&self, coarse: &[[f64; 3]]) -> Result<Vec<[f64; 3]>> {
        if coarse.len() != self.n_coarse_nodes {
            bail!(
                "trajectory has {} nodes, level {} of the hierarchy has {}: wrong hierarchy?",
                coarse.len(),
                self.from,
                self.n_coarse_nodes
            );
        }
        if self.identity {
            return Ok(coarse.to_vec());
        }
        Ok(self
            .stencil
            .par_iter()
            .map(|(nodes, w)| {
                let mut out = [0.0; 3];
                for (n, wi) in nodes.iter().zip(w) {
                    let c = coarse[*n as usize];
                    out[0] += wi * c[0];
                    out[1] += wi * c[1];
                    out[2] += wi * c[2];
                }
                out
            })
            .collect())
    }
}

#[cfg(test)]
pub(crate) mod tests {
    use super::*;
    use crate::model::Level;

    /// A box of `n^3` voxels of edge `h` at scale `scale`.
    pub fn block_level(n: usize, h: f64, scale: u32) -> Level {
        Level {
            scale,
            ..crate::geom::box_level([n; 3], [h; 3])
        }
    }

    /// Two levels of the same cube: `n` coarse voxels per edge and `2n` fine,
    /// with the fine level's map into the coarse.
    pub fn two_level_hierarchy(n: usize) -> Hierarchy {
        let coarse = block_level(n, 2.0, 2);
        let mut fine = block_level(2 * n, 1.0, 1);
        let mut element = Vec::new();
        let mut local = Vec::new();
        for p in &fine.nodes {
            let cell = |x: f64| ((x / 2.0).floor() as usize).min(n - 1);
            let (i, j, k) = (cell(p[0]), cell(p[1]), cell(p[2]));
            element.push((i + n * (j + n * k)) as u32);
            local.push([
                p[0] / 2.0 - i as f64,
                p[1] / 2.0 - j as f64,
                p[2] / 2.0 - k as f64,
            ]);
        }
        let inside = vec![true; element.len()];
        fine.maps = vec![LevelMap {
            coarse_scale: 2,
            element,
            local,
            inside,
        }];
        Hierarchy {
            spacing: [1.0; 3],
            origin: [0.0; 3],
            affine: crate::geom::affine::grid([1.0; 3], [0.0; 3]),
            dims: [2 * n; 3],
            levels: vec![fine, coarse],
        }
    }

    #[test]
    fn linear_fields_are_exact_at_every_fine_node() {
        let h = two_level_hierarchy(3);
        let r = Refiner::new(&h, 2, 1).unwrap();
        let field = |p: &[f64; 3]| {
            [
                0.1 + 0.01 * p[0] - 0.02 * p[1] + 0.003 * p[2],
                -0.2 + 0.04 * p[2],
                0.005 * p[0] + 0.006 * p[1] - 0.007 * p[2],
            ]
        };
        let coarse: Vec<[f64; 3]> = h.level(2).unwrap().nodes.iter().map(field).collect();
        let fine = r.map(&coarse).unwrap();
        for (p, u) in h.level(1).unwrap().nodes.iter().zip(&fine) {
            let e = field(p);
            for c in 0..3 {
                assert!((u[c] - e[c]).abs() < 1e-14, "{p:?}: {u:?} vs {e:?}");
            }
        }
    }

    #[test]
    fn same_level_is_the_identity_and_bad_inputs_are_refused() {
        let h = two_level_hierarchy(2);
        let r = Refiner::new(&h, 2, 2).unwrap();
        let coarse: Vec<[f64; 3]> = (0..27)
            .map(|i| [i as f64, -(i as f64), 0.5 * i as f64])
            .collect();
        assert_eq!(r.map(&coarse).unwrap(), coarse);
        assert!(Refiner::new(&h, 1, 2).is_err());
        assert!(Refiner::new(&h, 2, 8).is_err());
        let r = Refiner::new(&h, 2, 1).unwrap();
        assert!(r.map(&coarse[..5]).is_err());
        // Trilinear weights sum to one.
        let w = trilinear_weights([0.3, 0.9, 0.1]);
        assert!((w.iter().sum::<f64>() - 1.0).abs() < 1e-15);
    }
}
