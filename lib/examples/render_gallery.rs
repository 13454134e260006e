//! Writes the example images of docs/rendering.md into a directory:
//! `cargo run -p voxsim --example render_gallery -- docs/img`.
//! A bent ellipsoid (stress growing towards the fixed bottom) in each mode,
//! and an energy plot of a damped oscillation.

use std::path::PathBuf;

use voxsim::io::image_out::write_png;
use voxsim::model::{Energy, Frame, Precision, StressField, Trajectory, TrajectoryHeader};
use voxsim::plot;
use voxsim::render::{
    self, testmesh, CameraSpec, FieldInfo, FrameInput, Mode, RenderOptions, Renderer,
};

fn main() -> anyhow::Result<()> {
    let dir = PathBuf::from(std::env::args().nth(1).unwrap_or_else(|| "docs/img".into()));
    std::fs::create_dir_all(&dir)?;
    let h = 1e-3;
    let level = testmesh::ellipsoid(10, h);
    let top = 20.0 * h;
    let disp: Vec<[f64; 3]> = level
        .nodes
        .iter()
        .map(|p| [0.0, 0.35 * p[2] * p[2] / top, 0.0])
        .collect();
    let stress: Vec<f64> = level
        .voxels
        .iter()
        .map(|v| 1e4 * (1.0 - v[2] as f64 / 20.0).powi(2))
        .collect();
    let max = render::colormap::max_finite(&stress);
    let bbox = render::trajectory_bbox(&level, [None, Some(&disp[..])]);
    let field = Some(FieldInfo {
        name: "von Mises stress".into(),
        units: "Pa".into(),
    });
    let frame = FrameInput {
        displacement: Some(&disp),
        values: Some(&stress),
        max,
        time: Some(0.012),
        ..Default::default()
    };
    for (mode, name, smooth) in [
        (Mode::Wireframe, "wireframe", false),
        (Mode::Surface, "surface", true),
        (Mode::Volume, "volume", false),
    ] {
        let opts = RenderOptions {
            mode,
            smooth_normals: smooth,
            ground: true,
            shadow: mode != Mode::Wireframe,
            camera: CameraSpec {
                width: 256,
                height: 256,
                ..Default::default()
            },
            ..Default::default()
        };
        let r = Renderer::new(&level, opts, field.clone(), bbox)?;
        write_png(&dir.join(format!("render_{name}.png")), &r.render(&frame)?)?;
    }
    // A damped oscillation's energies.
    let header = TrajectoryHeader {
        level: 8,
        method: "direct".into(),
        scheme: "newmark".into(),
        n_nodes: 0,
        n_elements: 0,
        stress_field: StressField::VonMises,
        precision: Precision::F32,
        with_velocity: false,
    };
    let frames = (0..200)
        .map(|i| {
            let t = i as f64 * 1e-3;
            let (w, z) = (2.0 * std::f64::consts::PI * 40.0, 0.05);
            let x = 1.0 - (-z * w * t).exp() * (w * t).cos();
            let v = (-z * w * t).exp() * w * (w * t).sin();
            let kinetic = 0.5 * 1e-4 * v * v;
            let strain = 0.5 * 1e-4 * w * w * x * x;
            let work = 1e-4 * w * w * x;
            Frame {
                time: t,
                energy: Energy {
                    kinetic,
                    strain,
                    external_work: work,
                    damping_loss: work - kinetic - strain,
                    ..Default::default()
                },
                ..Default::default()
            }
        })
        .collect();
    let p = plot::energies(&Trajectory { header, frames }, 640, 400)?;
    write_png(&dir.join("plot_energies.png"), &plot::render(&p)?)?;
    Ok(())
}
