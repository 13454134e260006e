//! Renderer tests: analytic silhouettes, an analytic volume integral,
//! determinism across thread counts, deformation, legend colours, and
//! small golden images (fixtures/render/*.png; regenerate with
//! `make golden`, which sets VOXSIM_UPDATE_GOLDEN=1).

use super::*;
use crate::render::testmesh::block;

fn plain(mode: Mode, w: u32, h: u32) -> RenderOptions {
    RenderOptions {
        mode,
        camera: CameraSpec {
            width: w,
            height: h,
            ..Default::default()
        },
        background: [0, 0, 0],
        markers: false,
        legend: false,
        time_label: false,
        ..Default::default()
    }
}

fn rest() -> FrameInput<'static> {
    FrameInput {
        displacement: None,
        values: None,
        max: 0.0,
        time: None,
        ..Default::default()
    }
}

fn covered(img: &Image) -> usize {
    img.pixels.iter().filter(|p| **p != [0, 0, 0]).count()
}

fn bbox_of(level: &Level) -> BBox {
    trajectory_bbox(level, [None])
}

/// Area of the convex hull of 2-D points (monotone chain + shoelace).
fn hull_area(mut pts: Vec<[f64; 2]>) -> (f64, f64) {
    pts.sort_by(|a, b| a[0].total_cmp(&b[0]).then(a[1].total_cmp(&b[1])));
    let cross = |o: [f64; 2], a: [f64; 2], b: [f64; 2]| {
        (a[0] - o[0]) * (b[1] - o[1]) - (a[1] - o[1]) * (b[0] - o[0])
    };
    let mut hull: Vec<[f64; 2]> = Vec::new();
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &[f64; 2]>> = if pass == 0 {
            Box::new(pts.iter())
        } else {
            Box::new(pts.iter().rev())
        };
        for &p in iter {
            while hull.len() >= start + 2
                && cross(hull[hull.len() - 2], hull[hull.len() - 1], p) <= 0.0
            {
                hull.pop();
            }
            hull.push(p);
        }
        hull.pop();
    }
    let n = hull.len();
    let area = 0.5
        * (0..n)
            .map(|i| {
                let (a, b) = (hull[i], hull[(i + 1) % n]);
                a[0] * b[1] - b[0] * a[1]
            })
            .sum::<f64>()
            .abs();
    let perim = (0..n)
        .map(|i| {
            let (a, b) = (hull[i], hull[(i + 1) % n]);
            ((a[0] - b[0]).powi(2) + (a[1] - b[1]).powi(2)).sqrt()
        })
        .sum();
    (area, perim)
}

#[test]
fn unit_cube_face_on_covers_the_near_face_square() {
    let level = block(1, 1, 1, 1.0);
    let mut opts = plain(Mode::Surface, 200, 200);
    opts.camera.azimuth_deg = 0.0;
    opts.camera.elevation_deg = 0.0;
    opts.camera.distance = Some(4.0);
    let r = Renderer::new(&level, opts, None, bbox_of(&level)).unwrap();
    let img = r.render(&rest()).unwrap();
    // Near face x = 1 at depth 3.5: side f * 1 / 3.5 pixels.
    let side = r.camera.focal_px / 3.5;
    let expected = side * side;
    let got = covered(&img) as f64;
    assert!(
        (got - expected).abs() <= 2.0 * side + 4.0,
        "covered {got}, expected {expected}"
    );
}

#[test]
fn unit_cube_oblique_covers_the_projected_hull() {
    let level = block(1, 1, 1, 1.0);
    for (az, el) in [(30.0, 25.0), (-60.0, 20.0), (135.0, -40.0)] {
        for mode in [Mode::Surface, Mode::Volume] {
            let mut opts = plain(mode, 160, 120);
            opts.camera.azimuth_deg = az;
            opts.camera.elevation_deg = el;
            // Volume: rays shorter than half a step near the silhouette get
            // no sample, so sample finely and allow a wider rim.
            let mut rim = 0.5;
            if mode == Mode::Volume {
                opts.volume.opacity = 0.95;
                opts.volume.step = 0.05;
                rim = 1.5;
            }
            let r = Renderer::new(&level, opts, None, bbox_of(&level)).unwrap();
            let img = r.render(&rest()).unwrap();
            let pts = level
                .nodes
                .iter()
                .map(|p| {
                    let s = r.camera.project(*p);
                    [s[0], s[1]]
                })
                .collect();
            let (area, perim) = hull_area(pts);
            let got = covered(&img) as f64;
            assert!(
                (got - area).abs() <= rim * perim + 4.0,
                "{mode:?} az {az} el {el}: covered {got}, hull {area}"
            );
        }
    }
}

#[test]
fn volume_ray_through_a_uniform_block_matches_the_analytic_opacity() {
    // Looking along -x through 4 voxels: alpha = 1 - (1 - a)^4.
    let level = block(4, 3, 3, 1.0);
    let mut opts = plain(Mode::Volume, 101, 101);
    opts.camera.azimuth_deg = 0.0;
    opts.camera.elevation_deg = 0.0;
    opts.camera.distance = Some(20.0);
    opts.base_color = [200, 100, 50];
    let r = Renderer::new(&level, opts.clone(), None, bbox_of(&level)).unwrap();
    let img = r.render(&rest()).unwrap();
    let alpha = 1.0 - (1.0 - opts.volume.opacity).powf(4.0);
    let px = img.get(50, 50);
    for k in 0..3 {
        let want = alpha * opts.base_color[k] as f64;
        assert!(
            (px[k] as f64 - want).abs() <= 1.5,
            "channel {k}: {} vs {want}",
            px[k]
        );
    }
}

#[test]
fn output_does_not_depend_on_thread_count() {
    let level = block(3, 3, 5, 0.01);
    let n = level.nodes.len();
    let disp: Vec<[f64; 3]> = level
        .nodes
        .iter()
        .map(|p| [0.0, 2.0 * p[2] * p[2], 0.0])
        .collect();
    let vals: Vec<f64> = (0..level.elements.len()).map(|e| (e % 7) as f64).collect();
    assert_eq!(disp.len(), n);
    for mode in [Mode::Wireframe, Mode::Surface, Mode::Volume] {
        let mut opts = plain(mode, 96, 80);
        opts.markers = true;
        opts.legend = true;
        opts.ground = true;
        opts.shadow = true;
        opts.smooth_normals = true;
        let bbox = trajectory_bbox(&level, [None, Some(&disp[..])]);
        let r = Renderer::new(
            &level,
            opts,
            Some(FieldInfo {
                name: "s".into(),
                units: "Pa".into(),
            }),
            bbox,
        )
        .unwrap();
        let frames = [
            rest(),
            FrameInput {
                displacement: Some(&disp),
                values: Some(&vals),
                max: 6.0,
                time: Some(0.5),
                ..Default::default()
            },
        ];
        let run = |t: usize| {
            rayon::ThreadPoolBuilder::new()
                .num_threads(t)
                .build()
                .unwrap()
                .install(|| r.render_all(&frames).unwrap())
        };
        let a = run(1);
        assert_eq!(a, run(2), "{mode:?}");
        assert_eq!(a, run(3), "{mode:?}");
        assert_ne!(a[0], a[1]);
    }
}

#[test]
fn deformed_frame_differs_only_where_the_body_moved() {
    // Upper half sheared along +y; the lower half stays put.
    let level = block(2, 2, 8, 1.0);
    let disp: Vec<[f64; 3]> = level
        .nodes
        .iter()
        .map(|p| [0.0, 0.4 * (p[2] - 4.0).max(0.0), 0.0])
        .collect();
    for mode in [Mode::Wireframe, Mode::Surface] {
        let mut opts = plain(mode, 120, 160);
        opts.camera.azimuth_deg = 0.0;
        opts.camera.elevation_deg = 0.0;
        let bbox = trajectory_bbox(&level, [None, Some(&disp[..])]);
        let r = Renderer::new(&level, opts, None, bbox).unwrap();
        let a = r.render(&rest()).unwrap();
        let b = r
            .render(&FrameInput {
                displacement: Some(&disp),
                ..rest()
            })
            .unwrap();
        // Screen row of the height z = 3 (below the moving part, with a margin).
        let y3 = r.camera.project([1.0, 1.0, 3.0])[1] as u32;
        let y6 = r.camera.project([1.0, 1.0, 6.0])[1] as u32;
        let diff_rows = |y0: u32, y1: u32| {
            (y0..y1)
                .flat_map(|y| (0..a.width).map(move |x| (x, y)))
                .filter(|&(x, y)| a.get(x, y) != b.get(x, y))
                .count()
        };
        assert_eq!(
            diff_rows(y3, a.height),
            0,
            "{mode:?}: the fixed lower part changed"
        );
        assert!(
            diff_rows(0, y6) > 50,
            "{mode:?}: the moved upper part did not change"
        );
    }
}

#[test]
fn legend_shows_exact_green_and_red() {
    let level = block(2, 2, 2, 1.0);
    let vals = vec![0.0, 1.0, 2.0, 3.0, 4.0, 5.0, 6.0, 7.0];
    let mut opts = plain(Mode::Surface, 200, 160);
    opts.legend = true;
    let r = Renderer::new(
        &level,
        opts,
        Some(FieldInfo {
            name: "stress".into(),
            units: "Pa".into(),
        }),
        bbox_of(&level),
    )
    .unwrap();
    let img = r
        .render(&FrameInput {
            values: Some(&vals),
            max: 7.0,
            ..rest()
        })
        .unwrap();
    assert!(img.pixels.contains(&colormap::GREEN));
    assert!(img.pixels.contains(&colormap::RED));
}

#[test]
fn the_colour_bar_never_overlaps_the_object() {
    // A long, thin body fills the fitted view; the bar has its own margin.
    let level = block(8, 2, 2, 1.0);
    let vals: Vec<f64> = (0..level.elements.len()).map(|e| e as f64).collect();
    for (mode, size) in [
        (Mode::Surface, 256),
        (Mode::Surface, 512),
        (Mode::Volume, 256),
        (Mode::Wireframe, 512),
    ] {
        let mut opts = plain(mode, size, size);
        opts.legend = true;
        opts.camera.azimuth_deg = -90.0;
        opts.camera.elevation_deg = 0.0;
        let field = FieldInfo {
            name: "von Mises stress".into(),
            units: "Pa".into(),
        };
        let mut r = Renderer::new(&level, opts, Some(field), bbox_of(&level)).unwrap();
        let frame = FrameInput {
            values: Some(&vals),
            max: 10.0,
            clipped: true,
            ..rest()
        };
        let with_bar = r.render(&frame).unwrap();
        // Same camera, no bar: what is left is the object.
        r.options.legend = false;
        let object = r.render(&frame).unwrap();
        let mut bar_pixels = 0;
        for (i, (a, b)) in with_bar.pixels.iter().zip(&object.pixels).enumerate() {
            if a != b {
                bar_pixels += 1;
                assert_eq!(
                    *b,
                    [0, 0, 0],
                    "{mode:?} {size}px: the bar covers the object at pixel {i}"
                );
            }
        }
        assert!(bar_pixels > 100, "{mode:?} {size}px: no bar drawn");
        assert!(object.pixels.iter().filter(|p| **p != [0, 0, 0]).count() > 1000);
    }
}

#[test]
fn mismatched_frame_is_an_error() {
    let level = block(2, 2, 2, 1.0);
    let r = Renderer::new(&level, plain(Mode::Surface, 32, 32), None, bbox_of(&level)).unwrap();
    let short = vec![[0.0; 3]; 5];
    let e = r
        .render(&FrameInput {
            displacement: Some(&short),
            ..rest()
        })
        .unwrap_err()
        .to_string();
    assert!(
        e.contains("5 node displacements") && e.contains("27 nodes"),
        "{e}"
    );
    let vals = vec![1.0; 3];
    let e = r
        .render(&FrameInput {
            values: Some(&vals),
            ..rest()
        })
        .unwrap_err()
        .to_string();
    assert!(e.contains("element values"), "{e}");
    let mut bad = plain(Mode::Volume, 32, 32);
    bad.volume.opacity = 2.0;
    assert!(Renderer::new(&level, bad, None, bbox_of(&level)).is_err());
}

#[test]
fn topology_counts_for_a_block() {
    let level = block(2, 3, 4, 1.0);
    let t = Topology::new(&level).unwrap();
    assert_eq!(t.faces.len(), 2 * (2 * 3 + 3 * 4 + 2 * 4));
    // Edges of a 2x3x4 lattice: along x 2*4*5, along y 3*3*5, along z 4*3*4.
    assert_eq!(t.edges.len(), 2 * 4 * 5 + 3 * 3 * 5 + 4 * 3 * 4);
    // Interior faces have neighbours on both sides, symmetric.
    for (e, nb) in t.neighbours.iter().enumerate() {
        for f in 0..6 {
            if nb[f] != NONE {
                assert_eq!(t.neighbours[nb[f] as usize][f ^ 1], e as u32);
            }
        }
    }
    // Outward orientation: every boundary face normal points away from its voxel.
    for (&(e, f), q) in t.faces.iter().zip(&t.face_nodes) {
        let n = surface::quad_normal(q.map(|n| level.nodes[n as usize]));
        let c: [f64; 3] = std::array::from_fn(|a| level.voxels[e as usize][a] as f64 + 0.5);
        let fc = q.iter().fold([0.0; 3], |acc, &k| {
            camera::add(acc, camera::scale(level.nodes[k as usize], 0.25))
        });
        assert!(camera::dot(n, camera::sub(fc, c)) > 0.0, "face {f} of {e}");
    }
}

#[test]
fn format_si_examples() {
    assert_eq!(format_si(12345.0, "Pa"), "12.3 kPa");
    assert_eq!(format_si(0.0, "Pa"), "0 Pa");
    assert_eq!(format_si(0.0021, "s"), "2.1 ms");
    assert_eq!(format_si(1.0, ""), "1");
    assert_eq!(format_si(999.96, "J"), "1 kJ");
}

fn golden_scene(mode: Mode) -> Image {
    let level = block(2, 2, 3, 0.01);
    let disp: Vec<[f64; 3]> = level.nodes.iter().map(|p| [0.3 * p[2], 0.0, 0.0]).collect();
    let vals: Vec<f64> = (0..level.elements.len()).map(|e| e as f64).collect();
    let mut opts = plain(mode, 64, 64);
    opts.background = [30, 30, 40];
    opts.markers = true;
    opts.legend = true;
    let bbox = trajectory_bbox(&level, [Some(&disp[..])]);
    let r = Renderer::new(
        &level,
        opts,
        Some(FieldInfo {
            name: "s".into(),
            units: "Pa".into(),
        }),
        bbox,
    )
    .unwrap();
    r.render(&FrameInput {
        displacement: Some(&disp),
        values: Some(&vals),
        max: 11.0,
        time: None,
        ..Default::default()
    })
    .unwrap()
}

/// Golden images: every channel within 3 levels, except at most 0.5% of
/// pixels (antialiasing and float rounding on other platforms).
#[test]
fn golden_images() {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../fixtures/render");
    let update = std::env::var("VOXSIM_UPDATE_GOLDEN")
        .map(|v| v == "1")
        .unwrap_or(false);
    for (mode, name) in [
        (Mode::Wireframe, "wireframe"),
        (Mode::Surface, "surface"),
        (Mode::Volume, "volume"),
    ] {
        let img = golden_scene(mode);
        let path = dir.join(format!("{name}.png"));
        if update {
            std::fs::create_dir_all(&dir).unwrap();
            crate::io::image_out::write_png(&path, &img).unwrap();
            continue;
        }
        let gold = crate::io::image_out::read_png(&path)
            .unwrap_or_else(|e| panic!("{e}; regenerate with VOXSIM_UPDATE_GOLDEN=1"));
        assert_eq!((gold.width, gold.height), (img.width, img.height));
        let bad = gold
            .pixels
            .iter()
            .zip(&img.pixels)
            .filter(|(a, b)| (0..3).any(|k| (a[k] as i32 - b[k] as i32).abs() > 3))
            .count();
        assert!(
            bad as f64 <= 0.005 * img.pixels.len() as f64,
            "{name}: {bad} pixels differ from {}",
            path.display()
        );
    }
}

#[test]
fn frame_selection_parsing() {
    assert_eq!(parse_frames("all", 3).unwrap(), vec![0, 1, 2]);
    assert_eq!(
        parse_frames("4,0-2,0-9:4", 10).unwrap(),
        vec![0, 1, 2, 4, 8]
    );
    let e = parse_frames("3-12", 10).unwrap_err().to_string();
    assert!(
        e.contains("12 out of range") && e.contains("10 frames"),
        "{e}"
    );
    assert!(parse_frames("a", 10).is_err());
    assert!(parse_frames("5-2", 10).is_err());
    assert!(parse_frames("1:0", 10).is_err());
    assert_eq!(parse_size("640x480").unwrap(), (640, 480));
    assert!(parse_size("640").is_err());
    assert_eq!(parse_color("#ff8000").unwrap(), [255, 128, 0]);
    assert_eq!(parse_color("1,2,3").unwrap(), [1, 2, 3]);
    assert!(parse_color("1,2").is_err());
}
