//! Rendering benchmark: median frame times at 512x512 of a ~116k-voxel
//! ellipsoid (about the paper's finest muscle level) per mode, printed as
//! JSON. Run: `cargo run --release -p voxsim --example render_bench [-- REPS]`.
//! Uses the global rayon pool (RAYON_NUM_THREADS to choose the thread count).

use std::time::Instant;

use voxsim::render::{
    self, testmesh, CameraSpec, FieldInfo, FrameInput, Mode, RenderOptions, Renderer,
};

fn main() {
    let reps: usize = std::env::args()
        .nth(1)
        .and_then(|s| s.parse().ok())
        .unwrap_or(5);
    let h = 0.5e-3;
    let level = testmesh::ellipsoid(48, h);
    // A bend that grows with height, and a stress that grows towards the top.
    let disp: Vec<[f64; 3]> = level
        .nodes
        .iter()
        .map(|p| [0.0, 0.2 * p[2] * p[2] / (96.0 * h), 0.0])
        .collect();
    let stress: Vec<f64> = level.voxels.iter().map(|v| 1e3 * v[2] as f64).collect();
    let max = render::colormap::max_finite(&stress);
    let bbox = render::trajectory_bbox(&level, [None, Some(&disp[..])]);
    let mut results = Vec::new();
    for (mode, name) in [
        (Mode::Surface, "surface"),
        (Mode::Volume, "volume"),
        (Mode::Wireframe, "wireframe"),
    ] {
        let opts = RenderOptions {
            mode,
            camera: CameraSpec {
                width: 512,
                height: 512,
                ..Default::default()
            },
            ..Default::default()
        };
        let field = Some(FieldInfo {
            name: "von Mises stress".into(),
            units: "Pa".into(),
        });
        let t0 = Instant::now();
        let r = Renderer::new(&level, opts, field, bbox).expect("renderer");
        let setup = t0.elapsed().as_secs_f64();
        let frame = FrameInput {
            displacement: Some(&disp),
            values: Some(&stress),
            max,
            time: Some(0.0),
            ..Default::default()
        };
        let mut times: Vec<f64> = (0..reps)
            .map(|_| {
                let t = Instant::now();
                let img = r.render(&frame).expect("render");
                std::hint::black_box(img);
                t.elapsed().as_secs_f64()
            })
            .collect();
        times.sort_by(f64::total_cmp);
        results.push(format!(
            "{{\"name\":\"render_{name}_512\",\"voxels\":{},\"boundary_faces\":{},\"threads\":{},\"setup_s\":{setup:.4},\"median_s\":{:.4},\"min_s\":{:.4},\"reps\":{reps}}}",
            level.elements.len(),
            r.topo.faces.len(),
            rayon::current_num_threads(),
            times[times.len() / 2],
            times[0]
        ));
    }
    println!("[{}]", results.join(",\n "));
}
