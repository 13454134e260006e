//! Voxelization benchmark: a UV sphere of about TRIANGLES triangles at
//! RESOLUTION voxels across, median of REPS runs, as one JSON record.
//!
//! `cargo run -p voxsim --example voxelize_bench -- [TRIANGLES] [RESOLUTION] [REPS]`
//! (defaults 100000, 128, 5).

fn main() -> anyhow::Result<()> {
    let args: Vec<usize> = std::env::args()
        .skip(1)
        .map(|a| a.parse())
        .collect::<Result<_, _>>()?;
    let triangles = args.first().copied().unwrap_or(100_000);
    let resolution = args.get(1).copied().unwrap_or(128);
    let reps = args.get(2).copied().unwrap_or(5).max(1);
    let mut secs = Vec::new();
    let mut n = 0;
    for _ in 0..reps {
        let (s, t) = voxsim::voxelize::bench_sphere(triangles, resolution)?;
        secs.push(s);
        n = t;
    }
    secs.sort_by(f64::total_cmp);
    println!(
        "{{\"name\": \"voxelize.sphere\", \"value\": {:.6e}, \"unit\": \"s\", \"runs\": {reps}, \"sizes\": {{\"triangles\": {n}, \"resolution\": {resolution}}}}}",
        secs[reps / 2]
    );
    Ok(())
}
