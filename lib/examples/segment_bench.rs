//! Segmentation benchmark: Dice of the FCM and multi-Otsu masks against
//! the ground truth of the full-size muscle phantom over a range of noise
//! levels, with the automatic class count (the bench report's Dice-vs-noise
//! table), and the in-library segmentation time. One JSON object per noise
//! level. Run: `cargo run --release -p voxsim --example segment_bench
//! [-- NOISE,NOISE,... [SCALE [CLASSES]]]` (CLASSES: force the count). Uses the global rayon pool
//! (RAYON_NUM_THREADS to choose the thread count).

fn main() {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let noises: Vec<f64> = match args.first() {
        Some(a) => a
            .split(',')
            .map(|v| {
                v.trim()
                    .parse()
                    .expect("noise levels: comma-separated numbers")
            })
            .collect(),
        None => vec![0.0, 0.02, 0.03, 0.05, 0.08, 0.1],
    };
    let scale: f64 = args
        .get(1)
        .map(|v| v.parse().expect("scale: a number"))
        .unwrap_or(1.0);
    let classes: Option<usize> = args
        .get(2)
        .map(|v| v.parse().expect("classes: a whole number"));
    for noise in noises {
        match voxsim::segment::bench::phantom_row(noise, scale, classes) {
            Ok(r) => println!(
                "{{\"case\": \"noise_{noise}\", \"noise\": {noise}, \"classes_fcm\": {}, \"classes_otsu\": {}, \"dice_fcm\": {:.5}, \"dice_otsu\": {:.5}, \"fcm_s\": {:.4}, \"otsu_s\": {:.4}}}",
                r.classes_fcm, r.classes_otsu, r.dice_fcm, r.dice_otsu, r.seconds_fcm, r.seconds_otsu
            ),
            Err(e) => println!("{{\"case\": \"noise_{noise}\", \"noise\": {noise}, \"error\": {:?}}}", e.to_string()),
        }
    }
}
