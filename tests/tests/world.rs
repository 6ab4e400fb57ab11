//! The simulated world is varied enough that no prior solves it: a per-pixel depth prior made
//! from one seed of a family fails on another seed (AbsRel at least 0.25 for the new families
//! and `random`, 0.15 for the randomised street and orbit), while the v1 street, which the
//! first shipped model learnt as a prior, stays predictable (the check can fail).

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use evrecon_recon::baselines::DepthPrior;
use evrecon_recon::metrics::{DepthProtocol, ScaleAlign, depth_metrics, mean_metrics, scale_factors};
use evrecon_sim::{self as sim, SceneKind, SimConfig, render};

/// Ground-truth depth maps at 20 Hz for 2 s, at half the default sensor size (a prior is a
/// per-pixel layout, so the size does not matter; half keeps the test quick).
fn depth_maps(scene: SceneKind, seed: u64) -> (Vec<Vec<f32>>, usize, usize) {
    let cfg = SimConfig::new(scene, seed, 2.0).with_resolution(173, 130);
    let (scene, path) = sim::build(&cfg).unwrap();
    let rays = render::pixel_rays(&cfg.camera);
    let maps = (0..40).map(|i| render::render(&scene, &cfg.camera, &rays, &path.pose(i as f64 * 0.05, None)).depth).collect();
    (maps, cfg.camera.width as usize, cfg.camera.height as usize)
}

/// AbsRel of the prior from `train_seed` as the prediction for `test_seed` (sequence-median scaled).
fn prior_absrel(scene: &SceneKind, train_seed: u64, test_seed: u64) -> f64 {
    let (train, w, h) = depth_maps(scene.clone(), train_seed);
    let mut prior = DepthPrior::new(w, h);
    for d in &train {
        prior.add(d, w, h);
    }
    let (test, _, _) = depth_maps(scene.clone(), test_seed);
    let pred = prior.predict(w, h);
    let gts: Vec<&[f32]> = test.iter().map(|d| d.as_slice()).collect();
    let preds: Vec<&[f32]> = vec![pred.as_slice(); test.len()];
    let scales = scale_factors(&gts, &preds, 80.0, ScaleAlign::SequenceMedian);
    let per: Vec<_> = gts
        .iter()
        .zip(&scales)
        .filter_map(|(g, s)| {
            let scaled: Vec<f32> = pred.iter().map(|v| (*v as f64 * s) as f32).collect();
            depth_metrics(g, &scaled, 80.0, None, DepthProtocol::Metric)
        })
        .collect();
    mean_metrics(&per).expect("valid depth").abs_rel
}

#[test]
fn a_prior_from_one_seed_fails_on_another() {
    let mut lines = Vec::new();
    let mut failures = Vec::new();
    for (scene, floor) in [(SceneKind::Room, 0.25), (SceneKind::Clutter, 0.25), (SceneKind::Random, 0.25), (SceneKind::Street, 0.15), (SceneKind::Orbit, 0.15)]
    {
        // Two pairs of seeds per family: the floor must hold for both.
        for (a, b) in [(1, 2), (3, 4)] {
            let r = prior_absrel(&scene, a, b);
            lines.push(format!("{scene:?} seeds {a} -> {b}: prior AbsRel {r:.3} (floor {floor})"));
            if r < floor {
                failures.push(lines.last().unwrap().clone());
            }
        }
    }
    println!("{}", lines.join("\n"));
    assert!(failures.is_empty(), "the prior solves the world:\n{}", failures.join("\n"));
    // The yardstick itself can fail: on the v1 street (one layout, one path) the prior is good.
    let v1 = prior_absrel(&SceneKind::StreetV1, 1, 2);
    assert!(v1 < 0.15, "v1 street prior AbsRel {v1:.3}: the check no longer tells a regular world from a varied one");
}

#[test]
fn depth_maps_differ_across_seeds_and_repeat_for_a_seed() {
    for scene in [SceneKind::Street, SceneKind::Orbit, SceneKind::Room, SceneKind::Clutter, SceneKind::Random] {
        let map = |seed| {
            let cfg = SimConfig::new(scene.clone(), seed, 1.0).with_resolution(87, 65);
            let (s, path) = sim::build(&cfg).unwrap();
            let rays = render::pixel_rays(&cfg.camera);
            render::render(&s, &cfg.camera, &rays, &path.pose(0.5, None)).depth
        };
        assert_eq!(map(5), map(5), "{scene:?} is not deterministic");
        // Median-normalised maps of two seeds differ by more than 15 % per pixel on average
        // (where both have depth).
        let norm = |d: Vec<f32>| {
            let mut v: Vec<f32> = d.iter().copied().filter(|x| *x > 0.0).collect();
            v.sort_by(f32::total_cmp);
            let m = v[v.len() / 2];
            d.into_iter().map(|x| x / m).collect::<Vec<f32>>()
        };
        for (a, b) in [(10, 11), (12, 13)] {
            let (x, y) = (norm(map(a)), norm(map(b)));
            let both: Vec<f32> = x.iter().zip(&y).filter(|(p, q)| **p > 0.0 && **q > 0.0).map(|(p, q)| (p - q).abs() / q).collect();
            let diff = both.iter().sum::<f32>() / both.len().max(1) as f32;
            assert!(diff > 0.15, "{scene:?} seeds {a} / {b}: normalised depth maps differ by {diff:.3} per pixel");
        }
    }
}
