//! The poses stage: where each network chunk's cameras come from (`--poses`): the camera
//! head (as predicted, or with the length of its motion fitted to the depth), a fit of every
//! frame onto its point map, ICP tracking on the depth, or whichever of head, point map and
//! ICP the multi-view depth check prefers.

use evrecon_core::geometry::FrameGeometry;
use evrecon_export::predictions::PointMapData;
use evrecon_recon::align::AlignOptions;
use evrecon_recon::poses::{PoseSource, TranslationScaleFit, apply_point_map_fit, fit_point_map, fit_translation_scale, multiview_agreement};
use evrecon_recon::tracking::{TrackOptions, TrackReport, track_frames};
use rayon::prelude::*;
use serde::Serialize;

/// What `--poses` made of one chunk (report.json's `poses`).
#[derive(Clone, Debug, Serialize)]
pub struct ChunkPoses {
    /// First frame of the chunk.
    pub first_frame: usize,
    /// The pose source used for the chunk's frames.
    pub chosen: &'static str,
    /// Multi-view agreement (fraction of sampled pixels that another frame of the chunk
    /// confirms within the fusion's relative depth tolerance) of the head's poses.
    pub agreement_head: Option<f64>,
    /// The translation scale fitted to the depth (head-scaled; absent when not computed or
    /// when no scale helped).
    pub head_translation_scale: Option<TranslationScaleFit>,
    /// The same for the point-map poses (absent when not computed).
    pub agreement_point_map: Option<f64>,
    /// The same for the ICP-tracked poses (absent when not computed).
    pub agreement_icp: Option<f64>,
    /// Median, min and max over the frames of the point-map fit's scale (point map / depth;
    /// 1 where the depth and point heads agree on scale).
    pub point_map_scale: Option<[f64; 3]>,
    /// Median of the fits' median residuals (relative to the point map's radius).
    pub point_map_median_residual: Option<f64>,
    /// Frames whose point-map fit failed (too few valid pixels, degenerate) and kept the
    /// head's pose.
    pub point_map_failed: usize,
    /// What tracking made of the chunk (absent when not computed).
    pub icp: Option<TrackReport>,
}

/// Relative depth tolerance of the pose choice: the fusion check's default (1 %) is too strict
/// for a small network's depth, and the choice needs a signal for both candidates.
const POSE_AGREEMENT_TOLERANCE: f64 = 0.05;

/// Sampling stride of the agreement check: about 600 pixels a frame.
fn agreement_stride(frame: &FrameGeometry) -> usize {
    (frame.depth.len() / 600).max(1)
}

/// Applies `--poses` to one chunk: the head's frames as predicted or with the length of their
/// motion fitted to the depth (head-scaled), every frame's pose fitted onto its point map, the
/// frames tracked on their depth (ICP), or (auto: head, point-map or icp) whichever of these
/// the multi-view check prefers.
pub fn choose_poses(head: Vec<FrameGeometry>, maps: &[PointMapData], source: PoseSource, align: &AlignOptions) -> (Vec<FrameGeometry>, ChunkPoses) {
    let first_frame = head.first().map_or(0, |f| f.index);
    let stride = head.first().map_or(1, agreement_stride);
    let mut report = ChunkPoses {
        first_frame,
        chosen: PoseSource::Head.name(),
        agreement_head: None,
        head_translation_scale: None,
        agreement_point_map: None,
        agreement_icp: None,
        point_map_scale: None,
        point_map_median_residual: None,
        point_map_failed: 0,
        icp: None,
    };
    if source == PoseSource::Head {
        return (head, report);
    }
    if source == PoseSource::HeadScaled {
        let mut head = head;
        // Where no scale helps, the head's own length was the best there was.
        report.head_translation_scale = fit_translation_scale(&mut head, stride);
        report.chosen = PoseSource::HeadScaled.name();
        return (head, report);
    }
    let mut candidates: Vec<(&'static str, Vec<FrameGeometry>, Option<f64>)> = Vec::new();
    if matches!(source, PoseSource::PointMap | PoseSource::Auto) && maps.len() == head.len() {
        let mut fitted = head.clone();
        let (mut scales, mut residuals) = (Vec::new(), Vec::new());
        // Frames fit independently: in parallel, applied in order.
        let fits: Vec<_> = fitted.par_iter().zip(maps).map(|(f, m)| fit_point_map(f, &m.points, &m.confidence, align)).collect();
        for (f, fit) in fitted.iter_mut().zip(fits) {
            match fit {
                Some(fit) => {
                    scales.push(fit.scale);
                    residuals.push(fit.fit.median_residual);
                    apply_point_map_fit(f, &fit.fit.transform);
                }
                None => report.point_map_failed += 1,
            }
        }
        let median = |v: &mut Vec<f64>| -> Option<f64> {
            v.sort_by(f64::total_cmp);
            (!v.is_empty()).then(|| v[v.len() / 2])
        };
        report.point_map_median_residual = median(&mut residuals);
        if let Some(m) = median(&mut scales) {
            report.point_map_scale = Some([m, scales[0], scales[scales.len() - 1]]);
        }
        report.agreement_point_map = multiview_agreement(&fitted, stride, POSE_AGREEMENT_TOLERANCE);
        candidates.push((PoseSource::PointMap.name(), fitted, report.agreement_point_map));
    }
    if matches!(source, PoseSource::Icp | PoseSource::Auto) {
        let mut tracked = head.clone();
        report.icp = Some(track_frames(&mut tracked, &TrackOptions::default()));
        report.agreement_icp = multiview_agreement(&tracked, stride, POSE_AGREEMENT_TOLERANCE);
        candidates.push((PoseSource::Icp.name(), tracked, report.agreement_icp));
    }
    if source != PoseSource::Auto {
        if let Some((name, frames, _)) = candidates.pop() {
            report.chosen = name;
            return (frames, report);
        }
        return (head, report);
    }
    report.agreement_head = multiview_agreement(&head, stride, POSE_AGREEMENT_TOLERANCE);
    // Ties (or no signal) keep the head: it is what the network was trained to predict.
    let mut best = (report.agreement_head.unwrap_or(0.0), None);
    for (k, (_, _, a)) in candidates.iter().enumerate() {
        if a.unwrap_or(0.0) > best.0 {
            best = (a.unwrap_or(0.0), Some(k));
        }
    }
    match best.1 {
        Some(k) => {
            let (name, frames, _) = candidates.swap_remove(k);
            report.chosen = name;
            (frames, report)
        }
        None => (head, report),
    }
}

/// `--poses auto` decides on the first chunk and keeps that source for the rest of the run:
/// chunks posed by different sources disagree on the frames they share, and the link fit
/// between them collapses (on samples/street a head-posed chunk linked to a tracked one got a
/// scale of 0.03).
pub fn settle_pose_source(current: PoseSource, report: &ChunkPoses) -> PoseSource {
    if current != PoseSource::Auto {
        return current;
    }
    PoseSource::parse(report.chosen).unwrap_or(PoseSource::Head)
}
