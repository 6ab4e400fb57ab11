//! Event frames: cutting a stream into time windows and binning each window into a tensor,
//! exactly as `shared/design/event-representation.md` defines them (E2Depth's voxel grid,
//! DepthAnyEvent's Tencode, histograms).
//!
//! The default model input ([`Representation::Tencode`]) is Tencode computed from the
//! 5-bin voxel grid: `3 x H x W` in `[0, 1]`.

use std::collections::VecDeque;

use crate::events::{EventBatch, EventStream, Result};

/// Number of temporal bins of the voxel grid EventVGGT's lineage uses.
pub const DEFAULT_BINS: usize = 5;

/// Default window length (the paper's 50 ms).
pub const DEFAULT_WINDOW_US: i64 = 50_000;

/// How a window of events becomes a tensor.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "snake_case", tag = "kind")]
pub enum Representation {
    /// Tencode from the `bins`-bin voxel grid (§2b): 3 channels in [0, 1]. The default.
    Tencode {
        /// Voxel bins the colour code is computed from.
        bins: usize,
    },
    /// Tencode from raw events (§2a): last event wins, green = 1 - normalised time.
    TencodeRaw,
    /// Voxel grid (§1), bilinear in time, non-zero mean/std normalised.
    Voxel {
        /// Number of temporal bins.
        bins: usize,
    },
    /// Two-channel per-polarity counts (channel 0 = OFF, 1 = ON), clipped at 200.
    Histogram,
    /// Per bin and polarity counts (`2 * bins` channels, OFF then ON per bin), clipped at 10.
    StackedHistogram {
        /// Number of temporal bins.
        bins: usize,
    },
}

impl Default for Representation {
    fn default() -> Self {
        Representation::Tencode { bins: DEFAULT_BINS }
    }
}

impl Representation {
    /// Parses `tencode`, `tencode-raw`, `voxel`, `histogram` or `stacked`, with the default
    /// 5 bins.
    pub fn from_name(name: &str) -> Option<Self> {
        Some(match name.to_ascii_lowercase().as_str() {
            "tencode" => Representation::Tencode { bins: DEFAULT_BINS },
            "tencode-raw" | "tencode_raw" => Representation::TencodeRaw,
            "voxel" => Representation::Voxel { bins: DEFAULT_BINS },
            "histogram" => Representation::Histogram,
            "stacked" | "stacked-histogram" => Representation::StackedHistogram { bins: DEFAULT_BINS },
            _ => return None,
        })
    }

    /// Short name for reports and file metadata.
    pub fn name(&self) -> &'static str {
        match self {
            Representation::Tencode { .. } => "tencode",
            Representation::TencodeRaw => "tencode-raw",
            Representation::Voxel { .. } => "voxel",
            Representation::Histogram => "histogram",
            Representation::StackedHistogram { .. } => "stacked",
        }
    }

    /// Number of output channels.
    pub fn channels(&self) -> usize {
        match *self {
            Representation::Tencode { .. } | Representation::TencodeRaw => 3,
            Representation::Voxel { bins } => bins,
            Representation::Histogram => 2,
            Representation::StackedHistogram { bins } => 2 * bins,
        }
    }
}

/// One binned window: a `channels x height x width` f32 tensor (row-major).
#[derive(Clone, Debug, PartialEq)]
pub struct EventFrame {
    /// Channel-major data, `channels * height * width` values.
    pub data: Vec<f32>,
    /// Number of channels.
    pub channels: usize,
    /// Rows.
    pub height: usize,
    /// Columns.
    pub width: usize,
    /// Window start (inclusive), microseconds.
    pub t_start_us: i64,
    /// Window end (exclusive), microseconds.
    pub t_end_us: i64,
    /// Events that fell into the frame.
    pub events: usize,
    /// How the frame was binned.
    pub representation: Representation,
}

impl EventFrame {
    /// An 8-bit RGB picture of the frame for people to look at: Tencode as is; voxel grids
    /// and histograms as red (positive / ON) and blue (negative / OFF) intensity.
    pub fn to_rgb8(&self) -> Vec<u8> {
        let n = self.height * self.width;
        let mut rgb = vec![0u8; 3 * n];
        let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
        if self.channels == 3 {
            for px in 0..n {
                for c in 0..3 {
                    rgb[3 * px + c] = q(self.data[c * n + px]);
                }
            }
            return rgb;
        }
        // Red = positive / ON, blue = negative / OFF, scaled to the frame's peak.
        let (mut pos, mut neg) = (vec![0f32; n], vec![0f32; n]);
        for c in 0..self.channels {
            for px in 0..n {
                let v = self.data[c * n + px];
                let on_channel = match self.representation {
                    Representation::Voxel { .. } => v > 0.0,
                    _ => c % 2 == 1,
                };
                if on_channel { pos[px] += v.abs() } else { neg[px] += v.abs() }
            }
        }
        let peak = pos.iter().chain(&neg).fold(0f32, |m, &v| m.max(v)).max(1e-6);
        for px in 0..n {
            rgb[3 * px] = q(pos[px] / peak);
            rgb[3 * px + 2] = q(neg[px] / peak);
        }
        rgb
    }
}

/// Maps sensor pixels to frame pixels: a lookup table built once (undistortion, crop and
/// resize are folded into it by `calib`), so binning stays one load per event.
#[derive(Clone, Debug)]
pub struct PixelMap {
    /// Sensor width.
    pub src_width: usize,
    /// Sensor height.
    pub src_height: usize,
    /// Frame width.
    pub width: usize,
    /// Frame height.
    pub height: usize,
    /// For each sensor pixel `y * src_width + x`, the frame pixel index, or `u32::MAX` if it
    /// falls outside the frame.
    pub lut: Vec<u32>,
}

impl PixelMap {
    /// The identity map of a `width x height` sensor.
    pub fn identity(width: usize, height: usize) -> Self {
        PixelMap { src_width: width, src_height: height, width, height, lut: (0..(width * height) as u32).collect() }
    }

    /// The frame pixel of a sensor pixel, if it lands inside the frame.
    #[inline]
    pub fn map(&self, x: u16, y: u16) -> Option<usize> {
        let (x, y) = (x as usize, y as usize);
        if x >= self.src_width || y >= self.src_height {
            return None;
        }
        let v = self.lut[y * self.src_width + x];
        (v != u32::MAX).then_some(v as usize)
    }
}

/// Builds event frames of one representation through one pixel map.
#[derive(Clone, Debug)]
pub struct FrameBuilder {
    /// The representation.
    pub representation: Representation,
    /// Sensor-to-frame pixel map.
    pub map: PixelMap,
    /// Events dropped because their pixel maps outside the frame (cropped or undistorted away).
    pub dropped_outside: u64,
}

impl FrameBuilder {
    /// A builder for `representation` through `map`.
    pub fn new(representation: Representation, map: PixelMap) -> Self {
        FrameBuilder { representation, map, dropped_outside: 0 }
    }

    /// Bins `events[range]` of a window `[t_start_us, t_end_us)` into a frame.
    pub fn build(&mut self, events: &EventBatch, t_start_us: i64, t_end_us: i64) -> EventFrame {
        let (h, w) = (self.map.height, self.map.width);
        let mut idx = Vec::with_capacity(events.len());
        let mut t = Vec::with_capacity(events.len());
        let mut p = Vec::with_capacity(events.len());
        for i in 0..events.len() {
            match self.map.map(events.x[i], events.y[i]) {
                Some(k) => {
                    idx.push(k as u32);
                    t.push(events.t[i]);
                    p.push(events.p[i]);
                }
                None => self.dropped_outside += 1,
            }
        }
        let data = match self.representation {
            Representation::Tencode { bins } => {
                let voxel = voxel_grid(&idx, &t, &p, bins, h * w);
                tencode_from_voxel(&voxel, bins, h * w)
            }
            Representation::TencodeRaw => tencode_from_events(&idx, &t, &p, h * w),
            Representation::Voxel { bins } => {
                let mut v = voxel_grid(&idx, &t, &p, bins, h * w);
                normalize_nonzero(&mut v);
                v
            }
            Representation::Histogram => histogram(&idx, &p, h * w),
            Representation::StackedHistogram { bins } => stacked_histogram(&idx, &t, &p, bins, h * w),
        };
        EventFrame {
            data,
            channels: self.representation.channels(),
            height: h,
            width: w,
            t_start_us,
            t_end_us,
            events: idx.len(),
            representation: self.representation,
        }
    }
}

/// The E2Depth voxel grid (§1), unnormalised: `bins x pixels`, bilinear in time between the
/// window's first and last event, polarity ±1. `idx` are frame pixel indices.
pub fn voxel_grid(idx: &[u32], t: &[i64], p: &[u8], bins: usize, pixels: usize) -> Vec<f32> {
    let mut v = vec![0f32; bins * pixels];
    if idx.is_empty() || bins == 0 {
        return v;
    }
    let t0 = t[0];
    let dt = (t[t.len() - 1] - t0).max(1) as f64;
    let scale = (bins - 1) as f64 / dt;
    for k in 0..idx.len() {
        let tau = (t[k] - t0) as f64 * scale;
        let i = tau.floor();
        let d = (tau - i) as f32;
        let i = i as usize;
        let s = if p[k] == 1 { 1.0f32 } else { -1.0 };
        let px = idx[k] as usize;
        if i < bins {
            v[i * pixels + px] += s * (1.0 - d);
        }
        if i + 1 < bins {
            v[(i + 1) * pixels + px] += s * d;
        }
    }
    v
}

/// Normalises the non-zero cells to zero mean and unit (population) standard deviation;
/// zero cells stay 0; nothing changes when the std is 0 (the numpy reference).
pub fn normalize_nonzero(v: &mut [f32]) {
    let (mut n, mut sum, mut sum2) = (0usize, 0f64, 0f64);
    for &x in v.iter() {
        if x != 0.0 {
            n += 1;
            sum += x as f64;
            sum2 += (x as f64) * (x as f64);
        }
    }
    if n == 0 {
        return;
    }
    let mean = sum / n as f64;
    let var = (sum2 / n as f64 - mean * mean).max(0.0);
    let std = var.sqrt();
    if std <= 0.0 {
        return;
    }
    for x in v.iter_mut() {
        if *x != 0.0 {
            *x = ((*x as f64 - mean) / std) as f32;
        }
    }
}

/// Tencode from raw events (§2a), divided by 255: in time order the last event at a pixel
/// wins; R = p, G = 1 - normalised time, B = 1 - p.
pub fn tencode_from_events(idx: &[u32], t: &[i64], p: &[u8], pixels: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * pixels];
    if idx.is_empty() {
        return out;
    }
    let t0 = t[0];
    let dt = (t[t.len() - 1] - t0) as f64;
    for k in 0..idx.len() {
        let tn = if dt > 0.0 { (t[k] - t0) as f64 / dt } else { 0.0 };
        let px = idx[k] as usize;
        let on = p[k] == 1;
        out[px] = if on { 1.0 } else { 0.0 };
        out[pixels + px] = (255.0 * (1.0 - tn) / 255.0) as f32;
        out[2 * pixels + px] = if on { 0.0 } else { 1.0 };
    }
    out
}

/// Tencode from a `bins`-bin voxel grid (§2b), divided by 255: later bins overwrite; a
/// positive cell gives (1, g_i, 0), a negative one (0, g_i, 1), g_i = 1 - i/(bins-1).
pub fn tencode_from_voxel(voxel: &[f32], bins: usize, pixels: usize) -> Vec<f32> {
    let mut out = vec![0f32; 3 * pixels];
    for i in 0..bins {
        let g = if bins > 1 { ((255.0 * (1.0 - i as f64 / (bins - 1) as f64)) / 255.0) as f32 } else { 1.0 };
        let bin = &voxel[i * pixels..(i + 1) * pixels];
        for (px, &v) in bin.iter().enumerate() {
            if v > 0.0 {
                out[px] = 1.0;
                out[pixels + px] = g;
                out[2 * pixels + px] = 0.0;
            } else if v < 0.0 {
                out[px] = 0.0;
                out[pixels + px] = g;
                out[2 * pixels + px] = 1.0;
            }
        }
    }
    out
}

/// Per-polarity counts, channel 0 = OFF, channel 1 = ON, clipped at 200 (DepthAnyEvent).
pub fn histogram(idx: &[u32], p: &[u8], pixels: usize) -> Vec<f32> {
    let mut out = vec![0f32; 2 * pixels];
    for k in 0..idx.len() {
        let c = &mut out[(p[k] as usize & 1) * pixels + idx[k] as usize];
        *c = (*c + 1.0).min(200.0);
    }
    out
}

/// RVT-style stacked histogram: per bin (nearest, on the window's event time span) OFF and ON
/// counts, `2 * bins` channels, clipped at 10.
pub fn stacked_histogram(idx: &[u32], t: &[i64], p: &[u8], bins: usize, pixels: usize) -> Vec<f32> {
    let mut out = vec![0f32; 2 * bins * pixels];
    if idx.is_empty() || bins == 0 {
        return out;
    }
    let t0 = t[0];
    let dt = (t[t.len() - 1] - t0 + 1) as f64;
    for k in 0..idx.len() {
        let b = (((t[k] - t0) as f64 / dt) * bins as f64) as usize;
        let c = &mut out[(2 * b.min(bins - 1) + (p[k] as usize & 1)) * pixels + idx[k] as usize];
        *c = (*c + 1.0).min(10.0);
    }
    out
}

/// Where windows are placed in time.
#[derive(Clone, Debug, PartialEq)]
pub enum WindowSchedule {
    /// Back-to-back windows of `length_us`, starting at `start_us` (or the first event).
    FixedRate {
        /// Window length.
        length_us: i64,
        /// First window start; `None` = the first event's time.
        start_us: Option<i64>,
        /// Stop after this time (exclusive); `None` = the end of the stream.
        end_us: Option<i64>,
    },
    /// One window `[t - length_us, t)` ending at each given frame timestamp (sorted).
    EndingAt {
        /// Window length.
        length_us: i64,
        /// Frame timestamps, ascending.
        frame_times_us: Vec<i64>,
    },
}

/// The events of one window.
#[derive(Clone, Debug, Default)]
pub struct Window {
    /// Index of the window in the schedule.
    pub index: usize,
    /// Start (inclusive).
    pub t_start_us: i64,
    /// End (exclusive).
    pub t_end_us: i64,
    /// The events with `t_start_us <= t < t_end_us`.
    pub events: EventBatch,
}

/// Cuts an [`EventStream`] into [`Window`]s, holding only the events of the current window
/// (and, for overlapping windows, the next ones) in memory.
pub struct Windows {
    stream: EventStream,
    schedule: WindowSchedule,
    next_index: usize,
    buffer: VecDeque<(i64, u16, u16, u8)>,
    batch: EventBatch,
    exhausted: bool,
    started: bool,
}

impl Windows {
    /// Windows of `stream` per `schedule`.
    pub fn new(stream: EventStream, schedule: WindowSchedule) -> Self {
        Windows { stream, schedule, next_index: 0, buffer: VecDeque::new(), batch: EventBatch::default(), exhausted: false, started: false }
    }

    /// The underlying stream (for its info and stats).
    pub fn stream(&self) -> &EventStream {
        &self.stream
    }

    fn bounds(&mut self, index: usize) -> Result<Option<(i64, i64)>> {
        match &self.schedule {
            WindowSchedule::FixedRate { length_us, start_us, end_us } => {
                let (length, end) = (*length_us, *end_us);
                let start = match start_us {
                    Some(s) => *s,
                    None => {
                        // Start at the first event: look at it without consuming it.
                        if !self.fill_until(i64::MIN + 1)? && self.buffer.is_empty() {
                            return Ok(None);
                        }
                        let Some(&(t, ..)) = self.buffer.front() else { return Ok(None) };
                        self.schedule = WindowSchedule::FixedRate { length_us: length, start_us: Some(t), end_us: end };
                        t
                    }
                };
                let a = start + index as i64 * length;
                if end.is_some_and(|e| a >= e) {
                    return Ok(None);
                }
                let b = a + length;
                // After the stream ends, stop once no buffered event is left to place.
                if self.exhausted && self.buffer.back().is_none_or(|&(t, ..)| t < a) {
                    return Ok(None);
                }
                Ok(Some((a, end.map_or(b, |e| b.min(e)))))
            }
            WindowSchedule::EndingAt { length_us, frame_times_us } => {
                Ok(frame_times_us.get(index).map(|&t| (t - length_us, t)))
            }
        }
    }

    /// Reads batches until the buffer holds an event at or after `t`; false at the end.
    fn fill_until(&mut self, t: i64) -> Result<bool> {
        while !self.exhausted && self.buffer.back().is_none_or(|&(bt, ..)| bt < t) {
            if !self.stream.next_batch(&mut self.batch)? {
                self.exhausted = true;
                break;
            }
            let b = &self.batch;
            self.buffer.extend((0..b.len()).map(|i| (b.t[i], b.x[i], b.y[i], b.p[i])));
        }
        Ok(!self.exhausted)
    }

    /// The next window, or `None` after the last.
    pub fn next_window(&mut self) -> Result<Option<Window>> {
        let index = self.next_index;
        let Some((a, b)) = self.bounds(index)? else { return Ok(None) };
        if !self.started {
            self.started = true;
        }
        self.fill_until(b)?;
        while self.buffer.front().is_some_and(|&(t, ..)| t < a) {
            self.buffer.pop_front();
        }
        let mut events = EventBatch::default();
        for &(t, x, y, p) in self.buffer.iter() {
            if t >= b {
                break;
            }
            events.push(t, x, y, p);
        }
        self.next_index += 1;
        // Drop what no later window can use.
        let next_start = self.bounds(self.next_index)?.map(|(a2, _)| a2).unwrap_or(b);
        while self.buffer.front().is_some_and(|&(t, ..)| t < next_start) {
            self.buffer.pop_front();
        }
        Ok(Some(Window { index, t_start_us: a, t_end_us: b, events }))
    }
}

impl Iterator for Windows {
    type Item = Result<Window>;

    fn next(&mut self) -> Option<Self::Item> {
        self.next_window().transpose()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The test vector of event-representation.md: H=2, W=3, B=5.
    fn vector() -> (Vec<u32>, Vec<i64>, Vec<u8>) {
        // (t, x, y, p): (0,0,0,1), (10,1,0,0), (25,0,0,1), (40,2,1,1); pixel = y*3 + x.
        (vec![0, 1, 0, 5], vec![0, 10, 25, 40], vec![1, 0, 1, 1])
    }

    fn close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol, "index {i}: {x} vs {y}");
        }
    }

    #[test]
    fn voxel_grid_matches_the_test_vector() {
        let (idx, t, p) = vector();
        let mut v = voxel_grid(&idx, &t, &p, 5, 6);
        let mut want = vec![0f32; 30];
        want[0] = 1.0; // V[0,0,0]
        want[6 + 1] = -1.0; // V[1,0,1]
        want[12] = 0.5; // V[2,0,0]
        want[18] = 0.5; // V[3,0,0]
        want[24 + 5] = 1.0; // V[4,1,2]
        close(&v, &want, 1e-6);
        normalize_nonzero(&mut v);
        for (i, w) in [(0, 0.816497), (7, -1.905159), (12, 0.136083), (18, 0.136083), (29, 0.816497)] {
            assert!((v[i] - w).abs() < 1e-5, "cell {i}: {} vs {w}", v[i]);
        }
        assert_eq!(v.iter().filter(|&&x| x != 0.0).count(), 5);
    }

    #[test]
    fn tencode_from_events_matches_the_test_vector() {
        let (idx, t, p) = vector();
        let out = tencode_from_events(&idx, &t, &p, 6);
        close(&out[0..6], &[1., 0., 0., 0., 0., 1.], 1e-6);
        close(&out[6..12], &[0.375, 0.75, 0., 0., 0., 0.], 1e-6);
        close(&out[12..18], &[0., 1., 0., 0., 0., 0.], 1e-6);
    }

    #[test]
    fn tencode_from_voxel_matches_the_test_vector() {
        let (idx, t, p) = vector();
        let v = voxel_grid(&idx, &t, &p, 5, 6);
        let out = tencode_from_voxel(&v, 5, 6);
        close(&out[0..6], &[1., 0., 0., 0., 0., 1.], 1e-6);
        close(&out[6..12], &[0.25, 0.75, 0., 0., 0., 0.], 1e-6);
        close(&out[12..18], &[0., 1., 0., 0., 0., 0.], 1e-6);
    }

    #[test]
    fn histograms_count_and_clip() {
        let idx = vec![0u32; 300];
        let p = vec![1u8; 300];
        let t: Vec<i64> = (0..300).collect();
        let h = histogram(&idx, &p, 2);
        assert_eq!(h, vec![0., 0., 200., 0.]);
        let s = stacked_histogram(&idx, &t, &p, 5, 1);
        assert_eq!(s, vec![0., 10., 0., 10., 0., 10., 0., 10., 0., 10.]);
    }
}
