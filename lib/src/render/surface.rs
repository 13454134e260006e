//! Shaded surface: the boundary faces of the occupied voxels (a face shared
//! by two voxels is interior and never drawn), deformed, as z-buffered
//! polygons with Lambert diffuse plus Blinn-Phong specular lighting, flat or
//! with smooth (area-weighted node) normals. Also the optional ground plane
//! with the body's planar-projected shadow.

use super::camera::{add, cross, dot, normalize, scale, sub};
use super::raster::{fill_triangle, mix, to_f32, Canvas, ScreenVert, TAG_GROUND, TAG_OBJECT};
use super::{FrameInput, Renderer};

/// Towards the light, in camera terms: above, left, in front of the body.
pub fn light_dir(r: &Renderer) -> [f64; 3] {
    let c = &r.camera;
    normalize(add(
        add(scale(c.forward, -0.8), scale(c.up, 0.55)),
        scale(c.right, -0.35),
    ))
}

/// Towards the shadow-casting light, world frame (nearly overhead).
pub const SHADOW_LIGHT: [f64; 3] = [0.3, 0.2, 1.0];

/// Lambert + Blinn-Phong of a two-sided surface.
pub fn shade(n: [f64; 3], base: [f32; 3], light: [f64; 3], view: [f64; 3]) -> [f32; 3] {
    let n = if dot(n, view) < 0.0 {
        scale(n, -1.0)
    } else {
        n
    };
    let diffuse = dot(n, light).max(0.0);
    let h = normalize(add(light, view));
    let spec = dot(n, h).max(0.0).powi(40);
    let k = (0.22 + 0.78 * diffuse) as f32;
    let s = (0.25 * spec) as f32;
    [base[0] * k + s, base[1] * k + s, base[2] * k + s]
}

/// Outward face normal of a quad (cross of its diagonals; length = twice
/// the area for a planar quad).
pub fn quad_normal(p: [[f64; 3]; 4]) -> [f64; 3] {
    cross(sub(p[2], p[0]), sub(p[3], p[1]))
}

/// Colour per element: the field through the colour map, or the base colour.
pub fn element_colors(r: &Renderer, frame: &FrameInput) -> Vec<[f32; 3]> {
    match frame.values {
        Some(v) => v
            .iter()
            .map(|&x| {
                to_f32(
                    r.options
                        .colormap
                        .color(x - frame.min, frame.max - frame.min),
                )
            })
            .collect(),
        None => vec![to_f32(r.options.base_color); r.level.elements.len()],
    }
}

pub fn draw(canvas: &mut Canvas, r: &Renderer, pos: &[[f64; 3]], frame: &FrameInput) {
    let topo = &r.topo;
    let colors = element_colors(r, frame);
    let light = light_dir(r);
    let view = scale(r.camera.forward, -1.0);
    let face_normals: Vec<[f64; 3]> = topo
        .face_nodes
        .iter()
        .map(|q| quad_normal(q.map(|n| pos[n as usize])))
        .collect();
    let node_normals = if r.options.smooth_normals {
        let mut nn = vec![[0.0; 3]; pos.len()];
        for (q, fnrm) in topo.face_nodes.iter().zip(&face_normals) {
            for &n in q {
                nn[n as usize] = add(nn[n as usize], *fnrm);
            }
        }
        Some(nn.into_iter().map(normalize).collect::<Vec<_>>())
    } else {
        None
    };
    let screen: Vec<ScreenVert> = pos
        .iter()
        .map(|p| ScreenVert::from(r.camera.project(*p)))
        .collect();
    let (w, h) = (canvas.width, canvas.height);
    for (fi, (&(e, _), q)) in topo.faces.iter().zip(&topo.face_nodes).enumerate() {
        let base = colors[e as usize];
        let flat = normalize(face_normals[fi]);
        for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
            let v = tri.map(|n| screen[n as usize]);
            fill_triangle(w, h, v, |i, d, b| {
                if d >= canvas.depth[i] {
                    return;
                }
                let n = match &node_normals {
                    Some(nn) => {
                        let [a, bb, c] = tri.map(|n| nn[n as usize]);
                        normalize(add(
                            add(scale(a, b[0] as f64), scale(bb, b[1] as f64)),
                            scale(c, b[2] as f64),
                        ))
                    }
                    None => flat,
                };
                canvas.depth[i] = d;
                canvas.color[i] = shade(n, base, light, view);
                canvas.tag[i] = TAG_OBJECT;
            });
        }
    }
}

/// Ground plane just under the trajectory's bounding box, checkered, with
/// the body's shadow (projected along [`SHADOW_LIGHT`]) when asked.
pub fn draw_ground(canvas: &mut Canvas, r: &Renderer, pos: &[[f64; 3]]) {
    let (lo, hi) = r.bbox;
    let size = (hi[0] - lo[0])
        .max(hi[1] - lo[1])
        .max(hi[2] - lo[2])
        .max(1e-9);
    let z0 = lo[2] - 1e-3 * size;
    let m = 0.6 * size;
    let c = [
        [lo[0] - m, lo[1] - m, z0],
        [hi[0] + m, lo[1] - m, z0],
        [hi[0] + m, hi[1] + m, z0],
        [lo[0] - m, hi[1] + m, z0],
    ];
    let tile = size / 4.0;
    let (w, h) = (canvas.width, canvas.height);
    let bg = to_f32(r.options.background);
    let light = light_dir(r);
    let view = scale(r.camera.forward, -1.0);
    let cam = &r.camera;
    for tri in [[c[0], c[1], c[2]], [c[0], c[2], c[3]]] {
        let v = tri.map(|p| ScreenVert::from(cam.project(p)));
        fill_triangle(w, h, v, |i, d, b| {
            if d >= canvas.depth[i] {
                return;
            }
            let p = add(
                add(scale(tri[0], b[0] as f64), scale(tri[1], b[1] as f64)),
                scale(tri[2], b[2] as f64),
            );
            let checker = (((p[0] - lo[0]) / tile).floor() as i64
                + ((p[1] - lo[1]) / tile).floor() as i64)
                & 1;
            let g = if checker == 0 { 0.62 } else { 0.54 };
            let lit = shade([0.0, 0.0, 1.0], [g, g, g * 1.02], light, view);
            // Fade the far ground into the background.
            let fade = ((d as f64 - cam.distance) / (3.0 * size)).clamp(0.0, 0.7) as f32;
            canvas.depth[i] = d;
            canvas.color[i] = mix(lit, bg, fade);
            canvas.tag[i] = TAG_GROUND;
        });
    }
    if !r.options.shadow {
        return;
    }
    let l = normalize(SHADOW_LIGHT);
    let project = |p: [f64; 3]| sub(p, scale(l, (p[2] - z0) / l[2]));
    let mut mask = vec![false; w * h];
    for q in &r.topo.face_nodes {
        let g = q.map(|n| ScreenVert::from(cam.project(project(pos[n as usize]))));
        for tri in [[g[0], g[1], g[2]], [g[0], g[2], g[3]]] {
            fill_triangle(w, h, tri, |i, _, _| mask[i] = true);
        }
    }
    for (i, m) in mask.iter().enumerate() {
        if *m && canvas.tag[i] == TAG_GROUND {
            canvas.color[i] = canvas.color[i].map(|v| v * 0.5);
        }
    }
}
