//! The length of a chunk's camera motion read from its events by contrast maximisation
//! (Gallego et al., CVPR 2018): events warped to one time along the motion field of the
//! frame's depth and the cameras' velocity pile up on the edges that caused them when the
//! velocity is right, so the image of warped events is sharpest (its variance is highest)
//! there. With the rotations and the directions of motion taken from the camera head, one
//! scalar is left: the translation's length in the depth's units, which a small camera head
//! gets wrong by factors of 0.8 to 23 (eventvggt-timed) and the depth alone cannot tell when
//! the network predicts much the same depth map for every frame.

use evrecon_core::geometry::FrameGeometry;
use nalgebra::{Matrix3, UnitQuaternion, Vector3};
use serde::Serialize;

use crate::poses::scale_translations;

/// A sample of one frame's window of events, in the frame's (network) pixel coordinates.
/// An event's place is anywhere within its sensor pixel: the pipeline dithers it there, or the
/// lattice of sensor pixels, seen through the frame's scale, would make some sub-pixel shifts
/// look sharper than others.
#[derive(Clone, Debug, Default)]
pub struct WindowEvents {
    /// Per event: column and row in frame pixels (continuous, undistorted) and time in seconds
    /// from the window's centre.
    pub events: Vec<[f32; 3]>,
}

/// What [`fit_translation_scale_to_events`] found for one chunk.
#[derive(Clone, Copy, Debug, Serialize)]
pub struct EventScaleFit {
    /// The factor the camera centres' offsets from the first frame were multiplied by: the
    /// sharpest scale of the contrast summed over this chunk and the ones before it.
    pub scale: f64,
    /// The sharpest scale of this chunk's events alone.
    pub chunk_scale: f64,
    /// Summed variance of the images of warped events (all chunks so far) at `scale`.
    pub contrast_fitted: f64,
    /// The same at the camera head's own scale.
    pub contrast_head: f64,
    /// The same with no translation (rotation only): what the fit must clearly beat.
    pub contrast_static: f64,
    /// Frames of this chunk whose events entered the fit (interior frames with events).
    pub frames: usize,
}

/// The contrast of warped events as a function of the translation scale, summed over the
/// chunks of a run: one chunk's few frames give a noisy curve, and one scale for the whole
/// recording keeps the chunks' depth consistent where they are chained (a different scale
/// per chunk becomes a different depth scale per chunk through the links).
#[derive(Clone, Debug)]
pub struct ContrastCurve {
    /// Summed contrast at each grid scale (`SCALE_GRID` log2 steps from `-SCALE_OCTAVES`).
    at_scale: Vec<f64>,
    /// Summed contrast with no translation.
    at_static: f64,
}

/// Octaves either side of the head's scale the search covers.
const SCALE_OCTAVES: f64 = 6.0;

/// Grid steps per octave.
const STEPS_PER_OCTAVE: f64 = 8.0;

impl Default for ContrastCurve {
    fn default() -> Self {
        ContrastCurve { at_scale: vec![0.0; (2.0 * SCALE_OCTAVES * STEPS_PER_OCTAVE) as usize + 1], at_static: 0.0 }
    }
}

impl ContrastCurve {
    fn log2_scale(k: usize) -> f64 {
        -SCALE_OCTAVES + k as f64 / STEPS_PER_OCTAVE
    }

    /// The grid point of highest contrast, refined by the parabola through it and its
    /// neighbours; with its contrast. The head's own scale (log2 0) wins ties.
    fn sharpest(&self) -> (f64, f64) {
        let head = (SCALE_OCTAVES * STEPS_PER_OCTAVE) as usize;
        let mut best = head;
        for (k, &c) in self.at_scale.iter().enumerate() {
            if c > self.at_scale[best] {
                best = k;
            }
        }
        let mut x = Self::log2_scale(best);
        if best > 0 && best + 1 < self.at_scale.len() {
            let (a, b, c) = (self.at_scale[best - 1], self.at_scale[best], self.at_scale[best + 1]);
            let curvature = a - 2.0 * b + c;
            if curvature < 0.0 {
                x += 0.5 * (a - c) / curvature / STEPS_PER_OCTAVE;
            }
        }
        (x, self.at_scale[best])
    }
}

/// How much sharper than rotation alone the best translation must make the warped events: a
/// camera head whose directions of motion are wrong sharpens nothing at any length.
const MIN_GAIN_OVER_STATIC: f64 = 1.1;

/// Images of warped events are drawn this many times finer than the frame (at most), so that
/// a 112 px network frame still resolves edges the sensor's 346 px saw.
const MAX_IMAGE_UPSAMPLING: usize = 4;

/// One frame's events with the parts of their image motion (pixels per second) that a
/// rescaling of the translation leaves alone (rotation) and multiplies (translation over depth).
struct FrameFlow {
    /// `(u, v, t, rotation flow u, rotation flow v, translation flow u, translation flow v)`.
    events: Vec<[f32; 7]>,
    width: usize,
    height: usize,
}

impl FrameFlow {
    /// Frame `k`'s events with the motion field of the velocity from frame `k - 1` to `k + 1`.
    fn new(frames: &[FrameGeometry], k: usize, window: &WindowEvents) -> Option<Self> {
        let (prev, frame, next) = (&frames[k - 1], &frames[k], &frames[k + 1]);
        let dt = (next.t_us - prev.t_us) as f64 * 1e-6;
        if dt <= 0.0 || window.events.is_empty() {
            return None;
        }
        let rotation: Matrix3<f64> = frame.cam_from_world.rotation.to_rotation_matrix().into_inner();
        // Camera-frame velocity of the centre, and the angular velocity of the points' motion
        // dP/dt = -v - w x P (Longuet-Higgins and Prazdny's convention).
        let v = rotation * (next.center() - prev.center()) / dt;
        let turn: UnitQuaternion<f64> = next.cam_from_world.rotation * prev.cam_from_world.rotation.inverse();
        let w = -turn.scaled_axis() / dt;
        let cam = &frame.camera;
        let (width, height) = (frame.width(), frame.height());
        let events = window
            .events
            .iter()
            .filter_map(|&[u, v_px, t]| {
                let (px, py) = ((u as f64).round(), (v_px as f64).round());
                if px < 0.0 || py < 0.0 || px >= width as f64 || py >= height as f64 {
                    return None;
                }
                let z = frame.depth_at(px as usize, py as usize)? as f64;
                let (x, y) = ((u as f64 - cam.cx) / cam.fx, (v_px as f64 - cam.cy) / cam.fy);
                let rot = Vector3::new(x * y * w.x - (1.0 + x * x) * w.y + y * w.z, (1.0 + y * y) * w.x - x * y * w.y - x * w.z, 0.0);
                let tra = Vector3::new((-v.x + x * v.z) / z, (-v.y + y * v.z) / z, 0.0);
                Some([u, v_px, t, (rot.x * cam.fx) as f32, (rot.y * cam.fy) as f32, (tra.x * cam.fx) as f32, (tra.y * cam.fy) as f32])
            })
            .collect::<Vec<_>>();
        (!events.is_empty()).then_some(FrameFlow { events, width, height })
    }

    /// Variance of the image of the events warped to the window's centre with the translation
    /// flow multiplied by `scale`, drawn `up` times finer than the frame with bilinear votes.
    fn contrast(&self, scale: f32, up: usize, image: &mut Vec<f32>) -> f64 {
        let (w, h) = (self.width * up, self.height * up);
        image.clear();
        image.resize(w * h, 0.0);
        let up_f = up as f32;
        for &[u, v, t, ru, rv, tu, tv] in &self.events {
            // Pixel centres at integer frame coordinates: image cell (u + 0.5) * up - 0.5.
            let x = (u - (ru + scale * tu) * t + 0.5) * up_f - 0.5;
            let y = (v - (rv + scale * tv) * t + 0.5) * up_f - 0.5;
            if !(x >= 0.0 && y >= 0.0 && x < (w - 1) as f32 && y < (h - 1) as f32) {
                continue;
            }
            let (x0, y0) = (x as usize, y as usize);
            let (fx, fy) = (x - x0 as f32, y - y0 as f32);
            let i = y0 * w + x0;
            image[i] += (1.0 - fx) * (1.0 - fy);
            image[i + 1] += fx * (1.0 - fy);
            image[i + w] += (1.0 - fx) * fy;
            image[i + w + 1] += fx * fy;
        }
        let n = image.len() as f64;
        let (sum, sum_sq) = image.iter().fold((0.0f64, 0.0f64), |(s, q), &x| (s + x as f64, q + (x as f64) * (x as f64)));
        sum_sq / n - (sum / n) * (sum / n)
    }
}

/// Fits one scale for a chunk's camera translations to its events: every interior frame's
/// events (`windows[k]` belongs to `frames[k]`) are warped to their window's centre along the
/// motion field of the frame's depth and the velocity between its neighbours, the head's
/// rotations and directions of motion kept and the translation multiplied by the scale; the
/// image of warped events is drawn `upsampling` times finer than the frame (the sensor's
/// pixels per frame pixel, at most 4). The contrast (summed image variance) over 2^-6 .. 2^6 in
/// eighth octaves is added to `curve`, and the sharpest scale of the run so far is applied
/// about the first frame's centre and returned, when it is at least 10 % sharper than no
/// translation and no less sharp than the head's own length; otherwise (no events, no
/// motion, directions of motion that sharpen nothing) the frames are left alone and the
/// answer is `None`.
pub fn fit_translation_scale_to_events(
    frames: &mut [FrameGeometry],
    windows: &[WindowEvents],
    upsampling: usize,
    curve: &mut ContrastCurve,
) -> Option<EventScaleFit> {
    if frames.len() < 3 || windows.len() != frames.len() {
        return None;
    }
    let flows: Vec<FrameFlow> = (1..frames.len() - 1).filter_map(|k| FrameFlow::new(frames, k, &windows[k])).collect();
    if flows.is_empty() {
        return None;
    }
    let up = upsampling.clamp(1, MAX_IMAGE_UPSAMPLING);
    let mut image = Vec::new();
    let mut contrast = |scale: f64| flows.iter().map(|f| f.contrast(scale as f32, up, &mut image)).sum::<f64>();
    let mut chunk = ContrastCurve { at_scale: Vec::with_capacity(curve.at_scale.len()), at_static: contrast(0.0) };
    for k in 0..curve.at_scale.len() {
        chunk.at_scale.push(contrast(ContrastCurve::log2_scale(k).exp2()));
    }
    for (sum, c) in curve.at_scale.iter_mut().zip(&chunk.at_scale) {
        *sum += c;
    }
    curve.at_static += chunk.at_static;
    let (best, contrast_fitted) = curve.sharpest();
    let contrast_head = curve.at_scale[(SCALE_OCTAVES * STEPS_PER_OCTAVE) as usize];
    if contrast_fitted < MIN_GAIN_OVER_STATIC * curve.at_static || contrast_fitted < contrast_head {
        return None;
    }
    let scale = best.exp2();
    scale_translations(frames, scale);
    Some(EventScaleFit { scale, chunk_scale: chunk.sharpest().0.exp2(), contrast_fitted, contrast_head, contrast_static: curve.at_static, frames: flows.len() })
}

#[cfg(test)]
mod tests {
    use super::*;
    use evrecon_core::calib::{CameraModel, Distortion};
    use nalgebra::{Isometry3, Translation3};

    /// A camera sliding sideways at 3 m/s past a wall at 2 m with vertical stripes 0.1 to 0.2 m
    /// apart (frames 50 ms apart, 6 px of motion in each): every stripe fires events along its
    /// line at every instant it is in view.
    fn sliding_past_stripes() -> (Vec<FrameGeometry>, Vec<WindowEvents>) {
        let camera = CameraModel { width: 112, height: 84, fx: 80.0, fy: 80.0, cx: 55.5, cy: 41.5, distortion: Distortion::None };
        let (speed, wall) = (3.0, 2.0);
        // Irregular spacing, so that no shift by whole periods lines the stripes up again.
        let stripes: Vec<f64> = (0..60).map(|m| m as f64 * 0.15 + 0.05 * ((m * 7919 % 13) as f64 / 13.0 - 0.5)).collect();
        let mut frames = Vec::new();
        let mut windows = Vec::new();
        let mut jitter = 1u64;
        for k in 0..6usize {
            let t_end = (k as f64 + 1.0) * 0.05;
            let center = Vector3::new(speed * t_end, 0.0, 0.0);
            let cam_from_world = Isometry3::from_parts(Translation3::from(-center), UnitQuaternion::identity());
            frames.push(FrameGeometry {
                index: k,
                t_us: (t_end * 1e6) as i64,
                camera,
                cam_from_world,
                depth: vec![wall as f32; 112 * 84],
                confidence: vec![1.0; 112 * 84],
                colors: None,
            });
            // Stripe at world x = m * spacing is at column cx + fx * (m spacing - c(t)) / wall.
            let mut events = Vec::new();
            for step in 0..200 {
                let t = t_end - 0.05 + (step as f64 + 0.5) * 0.05 / 200.0;
                for x in &stripes {
                    let u = camera.cx + camera.fx * (x - 1.0 - speed * t) / wall;
                    if (0.0..111.0).contains(&u) {
                        for row in (0..84).step_by(6) {
                            // Rows anywhere within their pixel, as the pipeline dithers them.
                            jitter = jitter.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
                            let y = row as f64 + (jitter >> 40) as f64 / (1u64 << 24) as f64 - 0.5;
                            events.push([u as f32, y as f32, (t - (t_end - 0.025)) as f32]);
                        }
                    }
                }
            }
            windows.push(WindowEvents { events });
        }
        (frames, windows)
    }

    fn shrunk(frames: &[FrameGeometry], factor: f64) -> Vec<FrameGeometry> {
        let mut frames = frames.to_vec();
        scale_translations(&mut frames, factor);
        frames
    }

    #[test]
    fn the_events_give_the_length_of_the_motion() {
        let (truth, windows) = sliding_past_stripes();
        for factor in [0.1, 0.5, 4.0] {
            let mut frames = shrunk(&truth, factor);
            let fit = fit_translation_scale_to_events(&mut frames, &windows, 2, &mut ContrastCurve::default()).expect("the events sharpen at one scale");
            assert!((fit.scale * factor - 1.0).abs() < 0.05, "head x{factor}: fitted scale {} (want {})", fit.scale, 1.0 / factor);
            assert!(fit.contrast_fitted > 2.0 * fit.contrast_static, "{fit:?}");
            assert_eq!(fit.frames, 4);
            for (f, t) in frames.iter().zip(&truth) {
                assert!((f.center() - t.center()).norm() < 0.05 * (t.center() - truth[0].center()).norm().max(0.01), "frame {}", f.index);
            }
        }
        // The run's curve: a second chunk with the same head adds its contrast to the first's
        // and lands on the same scale.
        let mut curve = ContrastCurve::default();
        let first = fit_translation_scale_to_events(&mut shrunk(&truth, 0.5), &windows, 2, &mut curve).expect("first chunk");
        let second = fit_translation_scale_to_events(&mut shrunk(&truth, 0.5), &windows, 2, &mut curve).expect("second chunk");
        assert!((second.scale - first.scale).abs() < 1e-9 && (second.contrast_fitted - 2.0 * first.contrast_fitted).abs() < 1e-6 * first.contrast_fitted);
        assert!((second.chunk_scale - first.chunk_scale).abs() < 1e-9);
    }

    #[test]
    fn no_events_or_no_motion_leave_the_head_alone() {
        let (truth, windows) = sliding_past_stripes();
        // Cameras that do not move: no translation to rescale.
        let mut still: Vec<FrameGeometry> = truth.iter().map(|f| FrameGeometry { cam_from_world: truth[0].cam_from_world, ..f.clone() }).collect();
        assert!(fit_translation_scale_to_events(&mut still, &windows, 2, &mut ContrastCurve::default()).is_none());
        assert!(still.iter().all(|f| f.cam_from_world == truth[0].cam_from_world));
        // A head that moves the wrong way (along the stripes): no length of it sharpens them.
        let mut wrong: Vec<FrameGeometry> = truth
            .iter()
            .map(|f| {
                let c = f.center().coords;
                FrameGeometry { cam_from_world: Isometry3::from_parts(Translation3::new(0.0, -c.x, 0.0), UnitQuaternion::identity()), ..f.clone() }
            })
            .collect();
        assert!(fit_translation_scale_to_events(&mut wrong, &windows, 2, &mut ContrastCurve::default()).is_none());
        // No events, or too few frames.
        let mut frames = truth.clone();
        assert!(fit_translation_scale_to_events(&mut frames, &vec![WindowEvents::default(); 6], 2, &mut ContrastCurve::default()).is_none());
        assert!(fit_translation_scale_to_events(&mut frames[..2], &windows[..2], 2, &mut ContrastCurve::default()).is_none());
    }
}
