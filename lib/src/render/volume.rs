//! Curvilinear volume ray casting through the deformed hexahedral cells
//! (the paper's Fig. 3 method, after Stony Brook's physical-space ray
//! casting of curvilinear grids):
//! 1. the deformed boundary faces are rasterized into per-pixel fragment
//!    lists (an A-buffer), giving every ray's entry points into the body and
//!    the cell entered;
//! 2. from each entry the ray is marched in physical space with a fixed
//!    step; at each sample the containing cell is found by inverse
//!    trilinear mapping (Newton), moving to the face-adjacent cell across
//!    whichever local coordinate left [0, 1] until the sample is inside a
//!    cell or has left the body (then the next entry fragment is taken);
//! 3. the node-interpolated field gives colour (the paper's green-red map)
//!    and, through the 8-bit index in [bias, 255], the density; the
//!    transfer function turns density into opacity per voxel length,
//!    corrected for the step; samples are composited front to back with
//!    early ray termination.

use anyhow::{bail, Result};
use rayon::prelude::*;

use super::camera::{add, dot, scale, sub};
use super::raster::{fill_triangle, to_f32, Canvas, ScreenVert};
use super::{FrameInput, Renderer, NONE};

/// Transfer function and sampling.
#[derive(Debug, Clone, PartialEq)]
pub struct VolumeOptions {
    /// Opacity accumulated across one voxel length of full density (index
    /// 255); lower densities scale it linearly (index / 255).
    pub opacity: f64,
    /// Sampling step in voxel lengths.
    pub step: f64,
    /// Stop a ray once its accumulated opacity reaches this.
    pub termination: f64,
}

impl Default for VolumeOptions {
    fn default() -> Self {
        VolumeOptions {
            opacity: 0.25,
            step: 0.5,
            termination: 0.98,
        }
    }
}

impl VolumeOptions {
    pub fn validate(&self) -> Result<()> {
        if !(self.opacity > 0.0 && self.opacity < 1.0) {
            bail!(
                "volume opacity per voxel length must be in (0, 1), found {}",
                self.opacity
            );
        }
        if !(self.step >= 0.05 && self.step <= 2.0) {
            bail!(
                "volume sampling step must be 0.05..=2 voxel lengths, found {}",
                self.step
            );
        }
        if !(self.termination > 0.0 && self.termination <= 1.0) {
            bail!(
                "volume termination opacity must be in (0, 1], found {}",
                self.termination
            );
        }
        Ok(())
    }
}

#[derive(Debug, Clone, Copy)]
struct Frag {
    depth: f32,
    elem: u32,
    front: bool,
}

use crate::geom::hex::{trilinear_weights as shape, CORNERS};

/// Local coordinates of p in the trilinear cell with corners x (Newton from
/// `guess`, stopping once the position residual is below `tol` metres);
/// None when the Jacobian is singular.
pub fn inverse_trilinear(
    x: &[[f64; 3]; 8],
    p: [f64; 3],
    guess: [f64; 3],
    tol: f64,
) -> Option<[f64; 3]> {
    let mut xi = guess;
    let tol2 = tol * tol;
    for _ in 0..8 {
        let n = shape(xi);
        let mut f = [-p[0], -p[1], -p[2]];
        for c in 0..8 {
            for r in 0..3 {
                f[r] += n[c] * x[c][r];
            }
        }
        if f[0] * f[0] + f[1] * f[1] + f[2] * f[2] <= tol2 {
            return Some(xi);
        }
        let mut j = [[0.0f64; 3]; 3]; // j[row = x comp][col = d/dxi_a]
        for (c, o) in CORNERS.iter().enumerate() {
            let g = |a: usize| if o[a] == 1 { xi[a] } else { 1.0 - xi[a] };
            let dg = |a: usize| if o[a] == 1 { 1.0 } else { -1.0 };
            let (g0, g1, g2) = (g(0), g(1), g(2));
            let d = [dg(0) * g1 * g2, g0 * dg(1) * g2, g0 * g1 * dg(2)];
            for r in 0..3 {
                for a in 0..3 {
                    j[r][a] += d[a] * x[c][r];
                }
            }
        }
        let det3 = |m: &[[f64; 3]; 3]| {
            m[0][0] * (m[1][1] * m[2][2] - m[1][2] * m[2][1])
                - m[0][1] * (m[1][0] * m[2][2] - m[1][2] * m[2][0])
                + m[0][2] * (m[1][0] * m[2][1] - m[1][1] * m[2][0])
        };
        let det = det3(&j);
        if det.abs() < 1e-300 {
            return None;
        }
        // Cramer's rule for J dxi = -f.
        for a in 0..3 {
            let mut m = j;
            for r in 0..3 {
                m[r][a] = -f[r];
            }
            xi[a] += det3(&m) / det;
        }
    }
    Some(xi)
}

pub fn draw(canvas: &mut Canvas, r: &Renderer, pos: &[[f64; 3]], frame: &FrameInput) {
    let topo = &r.topo;
    let level = r.level;
    let cam = &r.camera;
    let (w, h) = (canvas.width, canvas.height);
    let screen: Vec<ScreenVert> = pos
        .iter()
        .map(|p| ScreenVert::from(cam.project(*p)))
        .collect();

    // 1. A-buffer of boundary fragments: count, then fill (fixed order).
    let mut tris = Vec::with_capacity(2 * topo.faces.len());
    for (&(e, _), q) in topo.faces.iter().zip(&topo.face_nodes) {
        let n = super::surface::quad_normal(q.map(|n| pos[n as usize]));
        let centre = scale(
            q.iter().fold([0.0; 3], |a, &n| add(a, pos[n as usize])),
            0.25,
        );
        let front = dot(n, sub(centre, cam.eye)) < 0.0;
        for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
            tris.push((tri.map(|n| screen[n as usize]), e, front));
        }
    }
    let mut offsets = vec![0u32; w * h + 1];
    for (v, _, _) in &tris {
        fill_triangle(w, h, *v, |i, _, _| offsets[i + 1] += 1);
    }
    for i in 0..w * h {
        offsets[i + 1] += offsets[i];
    }
    let mut frags = vec![
        Frag {
            depth: 0.0,
            elem: 0,
            front: false
        };
        offsets[w * h] as usize
    ];
    let mut cursor = offsets.clone();
    for (v, e, front) in &tris {
        fill_triangle(w, h, *v, |i, d, _| {
            frags[cursor[i] as usize] = Frag {
                depth: d,
                elem: *e,
                front: *front,
            };
            cursor[i] += 1;
        });
    }

    // Node values (continuous inside cells) and per-element fallbacks.
    let node_values = frame.values.map(|v| topo.node_average(v));
    let hmin = level
        .voxel_size
        .iter()
        .cloned()
        .fold(f64::INFINITY, f64::min)
        .max(1e-12);
    let opts = &r.options.volume;
    let ds_world = opts.step * hmin;
    // Newton stops at a residual of 1e-6 voxel lengths.
    let tol = 1e-6 * hmin;
    // Per 8-bit index: colour, and the opacity of one step (density =
    // index / 255, opacity per voxel length = --opacity x density).
    let palette: Vec<[f32; 3]> = (0..=255u8)
        .map(|i| to_f32(r.options.colormap.color_of_index(i)))
        .collect();
    let step_alpha: Vec<f64> = (0..=255u32)
        .map(|i| {
            let a_vox = (opts.opacity * i as f64 / 255.0).min(0.999_999);
            1.0 - (1.0 - a_vox).powf(opts.step)
        })
        .collect();
    let cm = r.options.colormap;
    let base = to_f32(r.options.base_color);
    let (min, max) = (frame.min, frame.max - frame.min);
    let elements = &level.elements;

    let rows_color = canvas.color.par_chunks_mut(w);
    let rows_depth = canvas.depth.par_chunks_mut(w);
    rows_color
        .zip(rows_depth)
        .enumerate()
        .for_each(|(y, (crow, drow))| {
            let mut list: Vec<Frag> = Vec::new();
            for x in 0..w {
                let i = y * w + x;
                let (a, b) = (offsets[i] as usize, offsets[i + 1] as usize);
                if a == b {
                    continue;
                }
                list.clear();
                list.extend_from_slice(&frags[a..b]);
                list.sort_by(|p, q| p.depth.total_cmp(&q.depth).then(p.elem.cmp(&q.elem)));
                let dir = cam.ray_dir(x as f64 + 0.5, y as f64 + 0.5);
                let ds = ds_world / dot(dir, dir).sqrt();
                let s_limit = drow[x] as f64; // an opaque ground stops the ray
                let mut acc = [0.0f64; 3];
                let mut alpha = 0.0f64;
                let mut s_done = f64::NEG_INFINITY;
                let mut first_hit = f32::INFINITY;
                'entries: for fr in list.iter() {
                    if !fr.front || (fr.depth as f64) < s_done {
                        continue;
                    }
                    first_hit = first_hit.min(fr.depth);
                    let mut cell = fr.elem;
                    let mut xi = [0.5; 3];
                    let mut corners = elements[cell as usize].map(|n| pos[n as usize]);
                    let mut corners_of = cell;
                    // Local coordinates change almost linearly along a ray:
                    // predict the next sample's from the last step.
                    let mut last_step = [0.0f64; 3];
                    let mut s = fr.depth as f64 + 0.5 * ds;
                    loop {
                        if s >= s_limit {
                            break 'entries;
                        }
                        let p = add(cam.eye, scale(dir, s));
                        // Find the cell holding p, walking across faces.
                        let mut inside = false;
                        let start_cell = cell;
                        let xi_before = xi;
                        let mut guess = [0, 1, 2].map(|a| xi[a] + last_step[a]);
                        for _ in 0..8 {
                            if corners_of != cell {
                                corners = elements[cell as usize].map(|n| pos[n as usize]);
                                corners_of = cell;
                            }
                            match inverse_trilinear(&corners, p, guess, tol) {
                                Some(v) => xi = v,
                                None => break,
                            }
                            let (mut worst, mut axis, mut side) = (1e-7, 3, 0);
                            for a in 0..3 {
                                if -xi[a] > worst {
                                    (worst, axis, side) = (-xi[a], a, 0);
                                }
                                if xi[a] - 1.0 > worst {
                                    (worst, axis, side) = (xi[a] - 1.0, a, 1);
                                }
                            }
                            if axis == 3 {
                                inside = true;
                                break;
                            }
                            let nb = topo.neighbours[cell as usize][2 * axis + side];
                            if nb == NONE {
                                break;
                            }
                            cell = nb;
                            xi[axis] += if side == 1 { -1.0 } else { 1.0 };
                            xi = xi.map(|v| v.clamp(-0.5, 1.5));
                            guess = xi;
                        }
                        last_step = if cell == start_cell {
                            [0, 1, 2].map(|a| xi[a] - xi_before[a])
                        } else {
                            [0.0; 3]
                        };
                        if !inside {
                            s_done = s;
                            break;
                        }
                        let (color, a) = match &node_values {
                            Some(nv) => {
                                let nsh = shape(xi);
                                let el = &elements[cell as usize];
                                let v: f64 = (0..8).map(|c| nsh[c] * nv[el[c] as usize]).sum();
                                let idx = cm.index(v - min, max) as usize;
                                (palette[idx], step_alpha[idx])
                            }
                            None => (base, step_alpha[255]),
                        };
                        let t = (1.0 - alpha) * a;
                        for k in 0..3 {
                            acc[k] += t * color[k] as f64;
                        }
                        alpha += t;
                        if alpha >= opts.termination {
                            break 'entries;
                        }
                        s += ds;
                    }
                }
                if alpha > 0.0 {
                    let bg = crow[x];
                    crow[x] = [0, 1, 2].map(|k| (acc[k] + (1.0 - alpha) * bg[k] as f64) as f32);
                    drow[x] = drow[x].min(first_hit);
                }
            }
        });
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn inverse_trilinear_round_trips_in_a_sheared_cell() {
        let mut x = CORNERS.map(|c| c.map(|v| v as f64));
        for c in &mut x {
            c[0] += 0.3 * c[2] + 0.1 * c[1] * c[2];
            c[2] *= 1.5;
        }
        let xi = [0.2, 0.7, 0.9];
        let nsh = shape(xi);
        let p = (0..8).fold([0.0; 3], |a, c| add(a, scale(x[c], nsh[c])));
        let got = inverse_trilinear(&x, p, [0.5; 3], 1e-13).unwrap();
        for a in 0..3 {
            assert!((got[a] - xi[a]).abs() < 1e-9, "{got:?}");
        }
    }
}
