//! A perspective camera orbiting a target: azimuth in the x-y plane from +x
//! towards +y, elevation above the x-y plane, world up = +z. The distance is
//! given or fitted so the bounding sphere of a box (the whole trajectory's
//! bounding box) fills the view.

use anyhow::{bail, Result};

/// What the user asks for.
#[derive(Debug, Clone, PartialEq)]
pub struct CameraSpec {
    pub azimuth_deg: f64,
    pub elevation_deg: f64,
    /// Eye distance from the target, metres; `None` fits the box.
    pub distance: Option<f64>,
    /// Vertical field of view, degrees.
    pub fov_deg: f64,
    /// Look-at point; `None` uses the box centre.
    pub target: Option<[f64; 3]>,
    pub width: u32,
    pub height: u32,
}

impl Default for CameraSpec {
    fn default() -> Self {
        CameraSpec {
            azimuth_deg: -60.0,
            elevation_deg: 20.0,
            distance: None,
            fov_deg: 30.0,
            target: None,
            width: 512,
            height: 512,
        }
    }
}

/// A ready camera: eye and orthonormal basis, focal length in pixels.
#[derive(Debug, Clone, PartialEq)]
pub struct Camera {
    pub eye: [f64; 3],
    pub right: [f64; 3],
    pub up: [f64; 3],
    pub forward: [f64; 3],
    pub focal_px: f64,
    pub width: u32,
    pub height: u32,
    /// Screen column of the view axis: the middle of the image left of a
    /// reserved right margin (the colour bar's).
    pub centre_x: f64,
    /// Distance from the eye to the target.
    pub distance: f64,
}

/// Points closer than this (along the view axis) are not drawn, metres.
pub const NEAR: f64 = 1e-6;

pub(crate) fn sub(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] - b[0], a[1] - b[1], a[2] - b[2]]
}
pub(crate) fn add(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [a[0] + b[0], a[1] + b[1], a[2] + b[2]]
}
pub(crate) fn scale(a: [f64; 3], s: f64) -> [f64; 3] {
    [a[0] * s, a[1] * s, a[2] * s]
}
pub(crate) fn dot(a: [f64; 3], b: [f64; 3]) -> f64 {
    a[0] * b[0] + a[1] * b[1] + a[2] * b[2]
}
pub(crate) fn cross(a: [f64; 3], b: [f64; 3]) -> [f64; 3] {
    [
        a[1] * b[2] - a[2] * b[1],
        a[2] * b[0] - a[0] * b[2],
        a[0] * b[1] - a[1] * b[0],
    ]
}
pub(crate) fn norm(a: [f64; 3]) -> f64 {
    dot(a, a).sqrt()
}
pub(crate) fn normalize(a: [f64; 3]) -> [f64; 3] {
    let n = norm(a);
    if n > 0.0 {
        scale(a, 1.0 / n)
    } else {
        a
    }
}

/// Axis-aligned box (min, max).
pub type BBox = ([f64; 3], [f64; 3]);

/// Grow `bbox` to hold `p`.
pub fn bbox_add(bbox: &mut BBox, p: [f64; 3]) {
    for a in 0..3 {
        bbox.0[a] = bbox.0[a].min(p[a]);
        bbox.1[a] = bbox.1[a].max(p[a]);
    }
}

/// An empty box (grows with [`bbox_add`]).
pub fn bbox_empty() -> BBox {
    ([f64::INFINITY; 3], [f64::NEG_INFINITY; 3])
}

impl Camera {
    /// Place the camera for `spec`, fitting `bbox` when no distance is given.
    pub fn new(spec: &CameraSpec, bbox: &BBox) -> Result<Camera> {
        Camera::with_margin(spec, bbox, 0)
    }

    /// As [`Camera::new`], with the scene fitted into the image left of a
    /// right margin of `margin` pixels (at most half the width), which the
    /// scene then never enters when the box is fitted.
    pub fn with_margin(spec: &CameraSpec, bbox: &BBox, margin: u32) -> Result<Camera> {
        if spec.width == 0 || spec.height == 0 || spec.width > 16384 || spec.height > 16384 {
            bail!(
                "image size must be 1..=16384 pixels each way, found {}x{}",
                spec.width,
                spec.height
            );
        }
        if !(spec.fov_deg > 1.0 && spec.fov_deg < 170.0) {
            bail!(
                "camera field of view must be in (1, 170) degrees, found {}",
                spec.fov_deg
            );
        }
        if !spec.azimuth_deg.is_finite() || !spec.elevation_deg.is_finite() {
            bail!("camera azimuth and elevation must be finite degrees");
        }
        if !(bbox.0.iter().chain(bbox.1.iter()).all(|v| v.is_finite())) {
            bail!("camera: the scene's bounding box is empty or not finite (no nodes?)");
        }
        let centre = scale(add(bbox.0, bbox.1), 0.5);
        let target = spec.target.unwrap_or(centre);
        let radius = (0.5 * norm(sub(bbox.1, bbox.0))).max(1e-9);
        let half_v = 0.5 * spec.fov_deg.to_radians();
        let view_width = spec
            .width
            .saturating_sub(margin)
            .max(spec.width.div_ceil(2));
        let aspect = view_width as f64 / spec.height as f64;
        let half_h = (half_v.tan() * aspect).atan();
        let distance = match spec.distance {
            Some(d) if d.is_finite() && d > 0.0 => d,
            Some(d) => bail!("camera distance must be a positive number of metres, found {d}"),
            // The sphere around the target holding the box just fits the
            // narrower field of view, with a small margin.
            None => {
                let r = radius + norm(sub(target, centre));
                1.05 * r / half_v.min(half_h).sin()
            }
        };
        let (az, el) = (
            spec.azimuth_deg.to_radians(),
            spec.elevation_deg.to_radians(),
        );
        let dir_to_eye = [el.cos() * az.cos(), el.cos() * az.sin(), el.sin()];
        let eye = add(target, scale(dir_to_eye, distance));
        let forward = scale(dir_to_eye, -1.0);
        // Right stays horizontal even looking straight down.
        let right = [-az.sin(), az.cos(), 0.0];
        let up = normalize(cross(right, forward));
        let focal_px = 0.5 * spec.height as f64 / half_v.tan();
        Ok(Camera {
            eye,
            right,
            up,
            forward,
            focal_px,
            width: spec.width,
            height: spec.height,
            centre_x: 0.5 * view_width as f64,
            distance,
        })
    }

    /// Screen position (x right, y down, pixels; pixel centres at +0.5) and
    /// view depth (distance along the view axis) of a world point.
    pub fn project(&self, p: [f64; 3]) -> [f64; 3] {
        let d = sub(p, self.eye);
        let z = dot(d, self.forward);
        let zz = if z.abs() < NEAR { NEAR } else { z };
        let x = self.centre_x + self.focal_px * dot(d, self.right) / zz;
        let y = 0.5 * self.height as f64 - self.focal_px * dot(d, self.up) / zz;
        [x, y, z]
    }

    /// Direction of the ray through screen point (x, y), scaled so its
    /// component along the view axis is 1 (the ray parameter is view depth).
    pub fn ray_dir(&self, x: f64, y: f64) -> [f64; 3] {
        let a = (x - self.centre_x) / self.focal_px;
        let b = -(y - 0.5 * self.height as f64) / self.focal_px;
        add(self.forward, add(scale(self.right, a), scale(self.up, b)))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn unit_box() -> BBox {
        ([0.0; 3], [1.0; 3])
    }

    #[test]
    fn target_projects_to_centre_and_ray_round_trips() {
        let spec = CameraSpec {
            azimuth_deg: 30.0,
            elevation_deg: 40.0,
            ..Default::default()
        };
        let cam = Camera::new(&spec, &unit_box()).unwrap();
        let c = cam.project([0.5; 3]);
        assert!((c[0] - 256.0).abs() < 1e-9 && (c[1] - 256.0).abs() < 1e-9);
        assert!((c[2] - cam.distance).abs() < 1e-9);
        let p = [0.9, 0.1, 0.7];
        let s = cam.project(p);
        let q = add(cam.eye, scale(cam.ray_dir(s[0], s[1]), s[2]));
        assert!(norm(sub(p, q)) < 1e-9);
    }

    #[test]
    fn fitted_view_holds_every_corner() {
        for (az, el) in [(0.0, 0.0), (-60.0, 20.0), (90.0, 89.0), (45.0, -30.0)] {
            let spec = CameraSpec {
                azimuth_deg: az,
                elevation_deg: el,
                width: 300,
                height: 200,
                ..Default::default()
            };
            let cam = Camera::new(&spec, &([0.0, 0.0, 0.0], [1.0, 2.0, 3.0])).unwrap();
            for c in 0..8 {
                let p = [
                    (c & 1) as f64,
                    ((c >> 1) & 1) as f64 * 2.0,
                    ((c >> 2) & 1) as f64 * 3.0,
                ];
                let s = cam.project(p);
                assert!(
                    s[0] > 0.0 && s[0] < 300.0 && s[1] > 0.0 && s[1] < 200.0,
                    "{az} {el} {s:?}"
                );
            }
        }
    }

    #[test]
    fn rejects_bad_specs() {
        let b = unit_box();
        assert!(Camera::new(
            &CameraSpec {
                width: 0,
                ..Default::default()
            },
            &b
        )
        .is_err());
        assert!(Camera::new(
            &CameraSpec {
                fov_deg: 180.0,
                ..Default::default()
            },
            &b
        )
        .is_err());
        assert!(Camera::new(
            &CameraSpec {
                distance: Some(-1.0),
                ..Default::default()
            },
            &b
        )
        .is_err());
        assert!(Camera::new(&CameraSpec::default(), &bbox_empty()).is_err());
    }
}
