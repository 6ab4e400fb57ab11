//! `evrecon eval`: a `reconstruct` output against a simulator folder's ground truth.

use std::collections::BTreeMap;

use evrecon_core::geometry::FrameGeometry;
use evrecon_core::mesh::TriangleMesh;
use evrecon_core::sim::folder::SimFolder;
use evrecon_export::predictions::read_predictions;
use evrecon_recon::metrics::{
    DepthMetrics, DepthProtocol, ScaleAlign, depth_metrics, geometry_metrics, mean_metrics, scale_factors, temporal_alignment_error, trajectory_metrics,
    visible_samples,
};
use serde_json::{Value, json};

use crate::cli::EvalArgs;
use crate::user_error;

/// The prediction's depth resampled onto the GT pixel grid (nearest pixel through the same
/// cover-and-crop mapping `reconstruct` used); GT pixels outside the crop get 0 (invalid).
fn resample(pred: &FrameGeometry, gt_w: usize, gt_h: usize) -> Vec<f32> {
    let (pw, ph) = (pred.width(), pred.height());
    if (pw, ph) == (gt_w, gt_h) {
        return pred.depth.clone();
    }
    let m = evrecon_core::calib::InputMapping::cover(gt_w as u32, gt_h as u32, pw as u32, ph as u32);
    let mut out = vec![0f32; gt_w * gt_h];
    for y in 0..gt_h {
        for x in 0..gt_w {
            let u = ((x as f64 + 0.5) * m.scale - m.crop_x - 0.5).round();
            let v = ((y as f64 + 0.5) * m.scale - m.crop_y - 0.5).round();
            if u >= 0.0 && v >= 0.0 && (u as usize) < pw && (v as usize) < ph {
                out[y * gt_w + x] = pred.depth[v as usize * pw + u as usize];
            }
        }
    }
    out
}

fn depth_json(m: &BTreeMap<&str, DepthMetrics>) -> Value {
    let all = m.get("all");
    json!({
        "abs_10": m.get("10").map(|d| d.mean_abs),
        "abs_20": m.get("20").map(|d| d.mean_abs),
        "abs_30": m.get("30").map(|d| d.mean_abs),
        "delta1": all.map(|d| d.delta[0]),
        "delta2": all.map(|d| d.delta[1]),
        "delta3": all.map(|d| d.delta[2]),
        "absrel": all.map(|d| d.abs_rel),
        "rmse": all.map(|d| d.rmse),
    })
}

/// Entry point of `evrecon eval`.
pub fn eval(args: EvalArgs) -> anyhow::Result<()> {
    let align = match args.align.as_str() {
        "none" => ScaleAlign::None,
        "frame-median" => ScaleAlign::FrameMedian,
        "sequence-median" => ScaleAlign::SequenceMedian,
        "frame-lsq" => ScaleAlign::FrameLsq,
        "sequence-lsq" => ScaleAlign::SequenceLsq,
        other => return Err(user_error(format!("--align {other:?}: use none, frame-median, sequence-median, frame-lsq or sequence-lsq"))),
    };
    let pred_file = args.pred.join("predictions.safetensors");
    if !pred_file.is_file() {
        return Err(user_error(format!("{}: no predictions.safetensors (is it an `evrecon reconstruct` output folder?)", args.pred.display())));
    }
    let (pred, _) = read_predictions(&pred_file)?;
    if !SimFolder::is_sim_folder(&args.gt) {
        return Err(user_error(format!("{}: not a simulator folder (frames.txt, poses.txt, intrinsics.toml)", args.gt.display())));
    }
    let sim = SimFolder::open(&args.gt)?;
    // Pair frames by timestamp (within 1 ms).
    let mut pairs: Vec<(FrameGeometry, FrameGeometry)> = Vec::new();
    for p in &pred {
        if let Some(k) = sim.frames.iter().position(|g| (g.t_us - p.t_us).abs() <= 1000) {
            pairs.push((p.clone(), sim.load_frame(k)?));
        }
    }
    let mut out = serde_json::Map::new();
    out.insert("frames_matched".into(), json!(pairs.len()));
    out.insert("frames_predicted".into(), json!(pred.len()));
    if !pairs.is_empty() {
        let (gw, gh) = (sim.camera.width as usize, sim.camera.height as usize);
        let preds: Vec<Vec<f32>> = pairs.iter().map(|(p, _)| resample(p, gw, gh)).collect();
        let gts: Vec<&[f32]> = pairs.iter().map(|(_, g)| g.depth.as_slice()).collect();
        let pr: Vec<&[f32]> = preds.iter().map(|v| v.as_slice()).collect();
        let scales = scale_factors(&gts, &pr, args.max_depth, align);
        let mut sections: BTreeMap<&str, DepthMetrics> = BTreeMap::new();
        for (name, cut) in [("all", None), ("10", Some(10.0)), ("20", Some(20.0)), ("30", Some(30.0))] {
            let per: Vec<DepthMetrics> = (0..pairs.len())
                .filter_map(|i| {
                    let scaled: Vec<f32> = preds[i].iter().map(|d| (*d as f64 * scales[i]) as f32).collect();
                    depth_metrics(gts[i], &scaled, args.max_depth, cut, DepthProtocol::Metric)
                })
                .collect();
            if let Some(m) = mean_metrics(&per) {
                sections.insert(name, m);
            }
        }
        if !sections.is_empty() {
            let mut d = depth_json(&sections);
            d["scale_align"] = json!(args.align);
            d["scale"] = json!(scales.first());
            out.insert("depth".into(), d);
        }
        // Trajectory (world-from-camera), Sim(3)-aligned to GT.
        let est: Vec<_> = pairs.iter().map(|(p, _)| p.world_from_cam()).collect();
        let gt: Vec<_> = pairs.iter().map(|(_, g)| g.world_from_cam()).collect();
        let traj = trajectory_metrics(&est, &gt);
        if let Some(t) = &traj {
            out.insert("trajectory".into(), json!({ "ate": t.ate, "rpe_trans": t.rpe_trans, "rpe_rot": t.rpe_rot, "scale": t.scale, "poses": t.poses }));
        }
        // Geometry: the fused cloud mapped into GT coordinates by the trajectory alignment.
        let cloud_path = args.pred.join("scene.ply");
        let mesh_path = args.gt.join("mesh.ply");
        if cloud_path.is_file() && mesh_path.is_file() {
            let cloud = TriangleMesh::read_vertices(&cloud_path).map_err(|e| user_error(e.to_string()))?;
            let gt_mesh = TriangleMesh::read(&mesh_path).map_err(|e| user_error(e.to_string()))?;
            let sim3 = traj.as_ref().map(|t| t.alignment);
            if let Some(sim3) = sim3 {
                let pts: Vec<[f32; 3]> = cloud
                    .vertices
                    .iter()
                    .map(|v| {
                        let p = sim3 * nalgebra::Point3::new(v[0] as f64, v[1] as f64, v[2] as f64);
                        [p.x as f32, p.y as f32, p.z as f32]
                    })
                    .collect();
                let gt_frames: Vec<FrameGeometry> = pairs.iter().map(|(_, g)| g.clone()).collect();
                let samples = visible_samples(&gt_frames, args.tau / 2.0);
                if let Some(g) = geometry_metrics(&pts, &gt_mesh, &samples, args.tau) {
                    out.insert("geometry".into(), json!({ "accuracy": g.accuracy, "completeness": g.completeness, "chamfer": g.chamfer, "precision": g.precision, "recall": g.recall, "fscore": g.fscore, "tau": g.tau }));
                }
            }
        }
        let own: Vec<FrameGeometry> = pairs.iter().map(|(p, _)| p.clone()).collect();
        let gt_frames: Vec<FrameGeometry> = pairs.iter().map(|(_, g)| g.clone()).collect();
        out.insert("temporal".into(), json!({ "tae_self": temporal_alignment_error(&own), "tae_ground_truth": temporal_alignment_error(&gt_frames) }));
    }
    let value = Value::Object(out);
    if args.json {
        println!("{value}");
    } else {
        print_table(&value);
    }
    Ok(())
}

fn print_table(v: &Value) {
    println!("frames matched: {} of {}", v["frames_matched"], v["frames_predicted"]);
    for section in ["depth", "trajectory", "geometry", "temporal"] {
        let Some(obj) = v.get(section).and_then(|s| s.as_object()) else {
            println!("{section:<11} (no ground truth)");
            continue;
        };
        println!("{section}");
        for (k, val) in obj {
            match val.as_f64() {
                Some(x) => println!("  {k:<18} {x:.6}"),
                None => println!("  {k:<18} {val}"),
            }
        }
    }
}
