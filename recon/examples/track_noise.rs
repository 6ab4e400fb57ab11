//! Tracking on noisy depth, frame by frame: a simulator folder's ground-truth depth with
//! multiplicative per-pixel noise and a per-frame scale jitter, cameras corrupted as in
//! `app/tests/predictions.rs` (translations x 0.1 about frame 0, 2 deg of rotation noise),
//! through `track_frames`; prints each frame's camera-centre and rotation error against the
//! ground truth and its fitted scale against the one that undoes the jitter.
//!
//!   cargo run --release -p evrecon-recon --example track_noise -- [FOLDER] [NOISE] [JITTER] [exact] [rigid]
//!       (defaults: samples/orbit 0.03 0.05; `exact` starts from the true cameras,
//!       `rigid` fits no scale)

use evrecon_core::sim_folder::SimFolder;
use evrecon_recon::tracking::{TrackOptions, track_frames};
use nalgebra::{UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};

/// The test's noise: splitmix64 of (frame, pixel), uniform in [-1, 1].
fn hash_noise(k: usize, p: usize) -> f32 {
    let mut z = (k as u64 * 1_000_003 + p as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15);
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^= z >> 31;
    2.0 * ((z >> 40) as f32 / (1u64 << 24) as f32) - 1.0
}

fn main() -> Result<(), Box<dyn std::error::Error>> {
    let args: Vec<String> = std::env::args().skip(1).collect();
    let folder = args.first().map_or("samples/orbit", String::as_str);
    let noise: f32 = args.get(1).map_or(Ok(0.03), |s| s.parse())?;
    let jitter_amp: f32 = args.get(2).map_or(Ok(0.05), |s| s.parse())?;
    let exact = args.iter().skip(3).any(|s| s == "exact");
    let rigid = args.iter().skip(3).any(|s| s == "rigid");
    let sim = SimFolder::open(folder.as_ref())?;
    let n = sim.frames.len();
    let truth: Vec<_> = (0..n).map(|i| sim.frames[i].cam_from_world).collect();
    let first = truth[0];
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(5);
    let rotation_noise: Vec<Vector3<f64>> = (0..n)
        .map(|_| Vector3::new(rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0), rng.random_range(-1.0..1.0)).normalize() * 2f64.to_radians())
        .collect();
    let jitter = |k: usize| if k == 0 { 1.0 } else { 1.0 + jitter_amp * (((k * 7919) % 11) as f32 / 5.0 - 1.0) };
    let mut frames = Vec::with_capacity(n);
    for k in 0..n {
        let mut f = sim.load_frame(k)?;
        for (p, d) in f.depth.iter_mut().enumerate() {
            if d.is_finite() && *d > 0.0 {
                *d *= jitter(k) * (1.0 + noise * hash_noise(k, p));
            } else {
                *d = 0.0;
            }
        }
        f.confidence = f.depth.iter().map(|d| if *d > 0.0 { 1.0 } else { 0.0 }).collect();
        if !exact && k > 0 {
            let mut rel = truth[k] * first.inverse();
            rel.translation.vector *= 0.1;
            rel.rotation = UnitQuaternion::from_scaled_axis(rotation_noise[k]) * rel.rotation;
            f.cam_from_world = rel * first;
        }
        frames.push(f);
    }
    let t = std::time::Instant::now();
    let report = track_frames(&mut frames, &TrackOptions { free_scale: !rigid, ..TrackOptions::default() });
    let seconds = t.elapsed().as_secs_f64();
    let (mut sum_t, mut sum_r) = (0.0, 0.0);
    println!("frame  centre error cm  rotation error deg  scale fitted / wanted");
    for k in 0..n {
        let est = frames[k].cam_from_world;
        let centre_err = (est.inverse().translation.vector - truth[k].inverse().translation.vector).norm();
        let rot_err = (est.rotation * truth[k].rotation.inverse()).angle().to_degrees();
        // The fitted scale multiplied the depth: compare one pixel's depth with the truth's.
        let raw = sim.load_frame(k)?;
        let p = raw.depth.iter().position(|d| d.is_finite() && *d > 0.0).unwrap_or(0);
        let fitted = frames[k].depth[p] / (raw.depth[p] * jitter(k) * (1.0 + noise * hash_noise(k, p)));
        sum_t += centre_err * centre_err;
        sum_r += rot_err * rot_err;
        println!("{k:>5}  {:>15.2}  {:>18.3}  {:.4} / {:.4}", centre_err * 100.0, rot_err, fitted, 1.0 / jitter(k));
    }
    println!(
        "RMS centre error {:.2} cm, rotation {:.3} deg; tracked {} degenerate {} kept head {}; {seconds:.2} s",
        (sum_t / n as f64).sqrt() * 100.0,
        (sum_r / n as f64).sqrt(),
        report.tracked,
        report.degenerate,
        report.kept_head
    );
    Ok(())
}
