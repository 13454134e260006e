//! Deterministic software rasterizer: a colour + depth canvas, z-buffered
//! triangles (pixel-centre sampling, top-left fill rule, perspective-correct
//! barycentrics), antialiased depth-tested lines (Wu's algorithm), discs
//! and bitmap text. Everything runs in a fixed order on one thread, so the
//! same input gives the same pixels.

use super::font;
use super::Image;

/// What a pixel shows (for passes that treat the ground specially).
pub const TAG_EMPTY: u8 = 0;
pub const TAG_GROUND: u8 = 1;
pub const TAG_OBJECT: u8 = 2;

/// A float RGB canvas with a depth buffer (view depth, smaller is nearer).
#[derive(Debug, Clone)]
pub struct Canvas {
    pub width: usize,
    pub height: usize,
    pub color: Vec<[f32; 3]>,
    pub depth: Vec<f32>,
    pub tag: Vec<u8>,
}

/// A projected vertex: screen x, y (pixels) and view depth z.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ScreenVert {
    pub x: f64,
    pub y: f64,
    pub z: f64,
}

impl ScreenVert {
    pub fn from(p: [f64; 3]) -> Self {
        ScreenVert {
            x: p[0],
            y: p[1],
            z: p[2],
        }
    }
}

pub fn to_f32(c: [u8; 3]) -> [f32; 3] {
    [
        c[0] as f32 / 255.0,
        c[1] as f32 / 255.0,
        c[2] as f32 / 255.0,
    ]
}

pub fn mix(a: [f32; 3], b: [f32; 3], t: f32) -> [f32; 3] {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

impl Canvas {
    pub fn new(width: usize, height: usize, background: [u8; 3]) -> Self {
        let n = width * height;
        Canvas {
            width,
            height,
            color: vec![to_f32(background); n],
            depth: vec![f32::INFINITY; n],
            tag: vec![TAG_EMPTY; n],
        }
    }

    /// Quantize to 8-bit RGB (round to nearest).
    pub fn to_image(&self) -> Image {
        let pixels = self
            .color
            .iter()
            .map(|c| {
                let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0 + 0.5) as u8;
                [q(c[0]), q(c[1]), q(c[2])]
            })
            .collect();
        Image {
            width: self.width as u32,
            height: self.height as u32,
            pixels,
        }
    }

    /// Blend `c` with coverage `a` into pixel (x, y) if inside.
    pub fn blend(&mut self, x: i64, y: i64, c: [f32; 3], a: f32) {
        if x < 0 || y < 0 || x >= self.width as i64 || y >= self.height as i64 {
            return;
        }
        let i = y as usize * self.width + x as usize;
        self.color[i] = mix(self.color[i], c, a.clamp(0.0, 1.0));
    }

    /// An antialiased line (Wu) from a to b, drawn where its depth is not
    /// behind the depth buffer by more than `tolerance`; it does not write
    /// depth. `shade(depth)` gives its colour (for depth cueing).
    pub fn line(
        &mut self,
        a: ScreenVert,
        b: ScreenVert,
        tolerance: f32,
        shade: impl Fn(f32) -> [f32; 3],
    ) {
        if !(a.x.is_finite() && a.y.is_finite() && b.x.is_finite() && b.y.is_finite()) {
            return;
        }
        // Skip lines far outside the canvas (also bounds the loop length).
        let lim = 4.0 * (self.width + self.height) as f64;
        if a.x.abs().max(a.y.abs()).max(b.x.abs()).max(b.y.abs()) > lim {
            return;
        }
        // Pixel centres are at +0.5: shift so integer coordinates are centres.
        let (mut x0, mut y0, mut z0) = (a.x - 0.5, a.y - 0.5, a.z);
        let (mut x1, mut y1, mut z1) = (b.x - 0.5, b.y - 0.5, b.z);
        let steep = (y1 - y0).abs() > (x1 - x0).abs();
        if steep {
            std::mem::swap(&mut x0, &mut y0);
            std::mem::swap(&mut x1, &mut y1);
        }
        if x0 > x1 {
            std::mem::swap(&mut x0, &mut x1);
            std::mem::swap(&mut y0, &mut y1);
            std::mem::swap(&mut z0, &mut z1);
        }
        let dx = x1 - x0;
        let grad = if dx < 1e-12 { 0.0 } else { (y1 - y0) / dx };
        let xs = x0.round() as i64;
        let xe = x1.round() as i64;
        for x in xs..=xe {
            let xf = x as f64;
            let t = if dx < 1e-12 {
                0.0
            } else {
                ((xf - x0) / dx).clamp(0.0, 1.0)
            };
            let y = y0 + grad * (xf - x0);
            let z = (z0 + (z1 - z0) * t) as f32;
            // End pixels get partial coverage along the line.
            let end_cov = if xs == xe {
                (x1 - x0).clamp(0.0, 1.0)
            } else if x == xs {
                1.0 - (x0 + 0.5 - xf).clamp(0.0, 1.0)
            } else if x == xe {
                1.0 - (xf + 0.5 - x1).clamp(0.0, 1.0)
            } else {
                1.0
            };
            let yi = y.floor();
            let fr = y - yi;
            let c = shade(z);
            for (py, cov) in [(yi as i64, 1.0 - fr), (yi as i64 + 1, fr)] {
                let (px, pyy) = if steep { (py, x) } else { (x, py) };
                if px < 0 || pyy < 0 || px >= self.width as i64 || pyy >= self.height as i64 {
                    continue;
                }
                let i = pyy as usize * self.width + px as usize;
                if z <= self.depth[i] + tolerance {
                    self.blend(px, pyy, c, (cov * end_cov) as f32);
                }
            }
        }
    }

    /// A filled disc (antialiased rim) at screen point p with radius r,
    /// drawn where p is not behind the depth buffer by more than `tolerance`.
    pub fn disc(&mut self, p: ScreenVert, r: f64, tolerance: f32, c: [f32; 3]) {
        if !(p.x.is_finite() && p.y.is_finite()) || p.z <= 0.0 {
            return;
        }
        let (x0, x1) = (
            (p.x - r - 1.0).floor() as i64,
            (p.x + r + 1.0).ceil() as i64,
        );
        let (y0, y1) = (
            (p.y - r - 1.0).floor() as i64,
            (p.y + r + 1.0).ceil() as i64,
        );
        let (cx, cy) = (p.x.floor() as i64, p.y.floor() as i64);
        if cx < 0 || cy < 0 || cx >= self.width as i64 || cy >= self.height as i64 {
            return;
        }
        if p.z as f32 > self.depth[cy as usize * self.width + cx as usize] + tolerance {
            return;
        }
        for y in y0.max(0)..=y1.min(self.height as i64 - 1) {
            for x in x0.max(0)..=x1.min(self.width as i64 - 1) {
                let d = ((x as f64 + 0.5 - p.x).powi(2) + (y as f64 + 0.5 - p.y).powi(2)).sqrt();
                let cov = (r + 0.5 - d).clamp(0.0, 1.0);
                if cov > 0.0 {
                    self.blend(x, y, c, cov as f32);
                }
            }
        }
    }

    /// Fill an axis-aligned rectangle.
    pub fn rect(&mut self, x0: i64, y0: i64, w: i64, h: i64, c: [f32; 3]) {
        for y in y0.max(0)..(y0 + h).min(self.height as i64) {
            for x in x0.max(0)..(x0 + w).min(self.width as i64) {
                self.color[y as usize * self.width + x as usize] = c;
            }
        }
    }

    /// Bitmap text with its top-left corner at (x, y).
    pub fn text(&mut self, text: &str, x: i64, y: i64, scale: usize, vertical: bool, c: [f32; 3]) {
        let (w, h) = (self.width as i64, self.height as i64);
        let mut ink = Vec::new();
        font::for_each_ink(text, x, y, scale, vertical, |px, py| {
            if px >= 0 && py >= 0 && px < w && py < h {
                ink.push((px, py));
            }
        });
        for (px, py) in ink {
            self.color[py as usize * self.width + px as usize] = c;
        }
    }
}

/// Rasterize a triangle: calls `frag(pixel_index, depth, bary)` for every
/// pixel centre inside it (top-left rule: shared edges are drawn once),
/// with the perspective-correct barycentric weights of the three vertices.
/// Triangles with a vertex behind the eye are skipped.
pub fn fill_triangle(
    width: usize,
    height: usize,
    v: [ScreenVert; 3],
    mut frag: impl FnMut(usize, f32, [f32; 3]),
) {
    if v.iter()
        .any(|p| p.z.is_nan() || p.z <= super::camera::NEAR || !p.x.is_finite() || !p.y.is_finite())
    {
        return;
    }
    let area = (v[1].x - v[0].x) * (v[2].y - v[0].y) - (v[1].y - v[0].y) * (v[2].x - v[0].x);
    if area.abs() < 1e-12 {
        return;
    }
    // Orient so that the interior has positive edge functions.
    let (a, b, c) = if area > 0.0 {
        (v[0], v[1], v[2])
    } else {
        (v[0], v[2], v[1])
    };
    let swapped = area < 0.0;
    let area = area.abs();
    let minx = a.x.min(b.x).min(c.x).floor().max(0.0) as i64;
    let maxx = (a.x.max(b.x).max(c.x).ceil() as i64).min(width as i64 - 1);
    let miny = a.y.min(b.y).min(c.y).floor().max(0.0) as i64;
    let maxy = (a.y.max(b.y).max(c.y).ceil() as i64).min(height as i64 - 1);
    if minx > maxx || miny > maxy {
        return;
    }
    // Edge (p, q) is "top-left" in a y-down frame with this orientation.
    let top_left = |p: ScreenVert, q: ScreenVert| {
        let (ex, ey) = (q.x - p.x, q.y - p.y);
        (ey == 0.0 && ex > 0.0) || ey < 0.0
    };
    let edges = [(b, c), (c, a), (a, b)];
    let tl: Vec<bool> = edges.iter().map(|&(p, q)| top_left(p, q)).collect();
    let inv_z = [1.0 / a.z, 1.0 / b.z, 1.0 / c.z];
    for y in miny..=maxy {
        let py = y as f64 + 0.5;
        for x in minx..=maxx {
            let px = x as f64 + 0.5;
            let mut w = [0.0f64; 3];
            let mut inside = true;
            for (k, &(p, q)) in edges.iter().enumerate() {
                let e = (q.x - p.x) * (py - p.y) - (q.y - p.y) * (px - p.x);
                if e < 0.0 || (e == 0.0 && !tl[k]) {
                    inside = false;
                    break;
                }
                w[k] = e / area;
            }
            if !inside {
                continue;
            }
            let s = w[0] * inv_z[0] + w[1] * inv_z[1] + w[2] * inv_z[2];
            let depth = 1.0 / s;
            let mut bary = [
                (w[0] * inv_z[0] * depth) as f32,
                (w[1] * inv_z[1] * depth) as f32,
                (w[2] * inv_z[2] * depth) as f32,
            ];
            if swapped {
                bary.swap(1, 2);
            }
            frag(y as usize * width + x as usize, depth as f32, bary);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn sv(x: f64, y: f64) -> ScreenVert {
        ScreenVert { x, y, z: 1.0 }
    }

    #[test]
    fn shared_edge_pixels_drawn_exactly_once() {
        let (w, h) = (40, 30);
        let mut count = vec![0u32; w * h];
        let q = [sv(3.2, 2.7), sv(35.9, 4.1), sv(30.3, 27.6), sv(1.1, 22.0)];
        for tri in [[q[0], q[1], q[2]], [q[0], q[2], q[3]]] {
            fill_triangle(w, h, tri, |i, _, _| count[i] += 1);
        }
        assert!(count.iter().all(|&c| c <= 1));
        // Area of the quad (shoelace) ~ number of covered pixel centres.
        let area = 0.5
            * (0..4)
                .map(|i| {
                    let (a, b) = (q[i], q[(i + 1) % 4]);
                    a.x * b.y - b.x * a.y
                })
                .sum::<f64>()
                .abs();
        let n = count.iter().sum::<u32>() as f64;
        assert!((n - area).abs() < 0.05 * area, "{n} vs {area}");
    }

    #[test]
    fn axis_aligned_square_exact_and_bary_sums_to_one() {
        let (w, h) = (16, 16);
        let mut n = 0;
        let sq = [
            ScreenVert {
                x: 2.0,
                y: 2.0,
                z: 1.0,
            },
            ScreenVert {
                x: 10.0,
                y: 2.0,
                z: 2.0,
            },
            ScreenVert {
                x: 10.0,
                y: 10.0,
                z: 3.0,
            },
        ];
        let sq2 = [
            sq[0],
            sq[2],
            ScreenVert {
                x: 2.0,
                y: 10.0,
                z: 2.0,
            },
        ];
        for t in [sq, sq2] {
            fill_triangle(w, h, t, |_, d, b| {
                n += 1;
                assert!(((b[0] + b[1] + b[2]) - 1.0).abs() < 1e-5);
                assert!((1.0..=3.0).contains(&d));
            });
        }
        assert_eq!(n, 64);
    }

    #[test]
    fn line_coverage_is_about_its_length() {
        let mut c = Canvas::new(64, 64, [0, 0, 0]);
        c.line(sv(5.5, 10.5), sv(55.5, 30.5), 0.0, |_| [1.0, 1.0, 1.0]);
        let ink: f32 = c.color.iter().map(|p| p[0]).sum();
        // Wu's line puts about one pixel of ink per major-axis step.
        assert!((ink - 51.0).abs() < 2.0, "{ink}");
    }
}
