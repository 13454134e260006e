//! Wireframe: the hex (lattice) edges of the deformed mesh as antialiased
//! lines, depth-cued (far lines fade towards the background), as in the
//! paper's Fig. 2. Lines do not hide each other; an opaque ground does.

use super::raster::{mix, to_f32, Canvas, ScreenVert};
use super::{FrameInput, Renderer};

pub fn draw(canvas: &mut Canvas, r: &Renderer, pos: &[[f64; 3]], frame: &FrameInput) {
    let edges = if r.options.boundary_edges_only {
        &r.topo.boundary_edges
    } else {
        &r.topo.edges
    };
    let screen: Vec<ScreenVert> = pos
        .iter()
        .map(|p| ScreenVert::from(r.camera.project(*p)))
        .collect();
    let (zmin, zmax) = screen
        .iter()
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), s| {
            (a.min(s.z), b.max(s.z))
        });
    let span = (zmax - zmin).max(1e-12);
    let bg = to_f32(r.options.background);
    let cue = r.options.depth_cue as f32;
    let node_values = frame.values.map(|v| r.topo.node_average(v));
    let default = super::text_color(r.options.background).map(|c| 0.15 + 0.7 * c);
    for &[a, b] in edges {
        let (sa, sb) = (screen[a as usize], screen[b as usize]);
        if sa.z <= super::camera::NEAR || sb.z <= super::camera::NEAR {
            continue;
        }
        let color = match &node_values {
            Some(nv) => to_f32(r.options.colormap.color(
                0.5 * (nv[a as usize] + nv[b as usize]) - frame.min,
                frame.max - frame.min,
            )),
            None => default,
        };
        canvas.line(sa, sb, 0.0, |z| {
            let t = ((z as f64 - zmin) / span) as f32;
            mix(color, bg, cue * t.clamp(0.0, 1.0))
        });
    }
}
