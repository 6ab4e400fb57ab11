//! Event frames: cutting a stream into time windows and binning each window into a tensor,
//! exactly as `shared/design/event-representation.md` defines them (E2Depth's voxel grid,
//! DepthAnyEvent's Tencode, histograms).
//!
//! The default model input ([`Representation::Tencode`]) is Tencode computed from the
//! 5-bin voxel grid: `3 x H x W` in `[0, 1]`.

use crate::events::{EventBatch, EventError, EventStream, Result};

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

impl std::str::FromStr for Representation {
    type Err = String;

    /// [`Representation::from_name`], with a message naming the choices.
    fn from_str(name: &str) -> Result<Self, String> {
        Representation::from_name(name).ok_or_else(|| format!("{name:?} is not a representation: use {}", Representation::NAMES))
    }
}

/// Serde for a [`Representation`] as its name (`tencode`, `voxel`, ...): how settings files and
/// reports spell it (`#[serde(with = "evrecon_core::repr::by_name")]`).
pub mod by_name {
    use super::Representation;

    /// Writes the name.
    pub fn serialize<S: serde::Serializer>(r: &Representation, s: S) -> Result<S::Ok, S::Error> {
        s.serialize_str(r.name())
    }

    /// Reads a name; anything else is an error naming the choices.
    pub fn deserialize<'de, D: serde::Deserializer<'de>>(d: D) -> Result<Representation, D::Error> {
        let name = <String as serde::Deserialize>::deserialize(d)?;
        name.parse().map_err(serde::de::Error::custom)
    }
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

    /// The names [`Representation::from_name`] takes, for messages.
    pub const NAMES: &'static str = "tencode, tencode-raw, voxel, histogram or stacked";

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
    /// Set by [`PixelMap::identity`]: lets binning skip the table.
    identity: bool,
}

impl PixelMap {
    /// A map from a lookup table (see `calib::InputMapping::pixel_map`).
    pub fn from_lut(src_width: usize, src_height: usize, width: usize, height: usize, lut: Vec<u32>) -> Self {
        assert_eq!(lut.len(), src_width * src_height, "one entry per sensor pixel");
        PixelMap { src_width, src_height, width, height, lut, identity: false }
    }

    /// The identity map of a `width x height` sensor.
    pub fn identity(width: usize, height: usize) -> Self {
        PixelMap { src_width: width, src_height: height, width, height, lut: (0..(width * height) as u32).collect(), identity: true }
    }

    /// Whether this is the identity map (no undistortion, crop or resize).
    pub fn is_identity(&self) -> bool {
        self.identity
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
    /// The reused buffers of Tencode and the voxel grid.
    scratch: LiveCells,
}

/// The reused buffers of Tencode and the voxel grid: fresh allocations of MBs per frame cost
/// page faults that dominate small windows.
#[derive(Clone, Debug, Default)]
struct LiveCells {
    /// The two live bins of each pixel.
    cells: Vec<[f32; 2]>,
    /// Whether every cell is 0 (a finished pass over the bins leaves them so).
    zeroed: bool,
    /// Tencode's record of each pixel's last non-zero bin and sign, `(bin + 1) << 1 |
    /// negative` (0: none).
    codes: Vec<u16>,
}

impl LiveCells {
    /// `n` zeroed cells, and `codes` zeroed codes beside them.
    fn zeroed(&mut self, n: usize, codes: usize) -> (&mut [[f32; 2]], &mut [u16]) {
        if self.cells.len() != n || !self.zeroed {
            self.cells.clear();
            self.cells.resize(n, [0.0; 2]);
        }
        self.zeroed = false;
        self.codes.clear();
        self.codes.resize(codes, 0);
        (&mut self.cells, &mut self.codes)
    }
}

impl FrameBuilder {
    /// A builder for `representation` through `map`.
    pub fn new(representation: Representation, map: PixelMap) -> Self {
        FrameBuilder { representation, map, dropped_outside: 0, scratch: LiveCells::default() }
    }

    /// Bins the events of a window `[t_start_us, t_end_us)` into a frame. Time is normalised
    /// over the window's first and last event (as E2Depth and DepthAnyEvent do).
    pub fn build(&mut self, events: &EventBatch, t_start_us: i64, t_end_us: i64) -> EventFrame {
        let (h, w) = (self.map.height, self.map.width);
        let mut mapped = 0usize;
        let data = match self.representation {
            Representation::Tencode { bins } => {
                let mut live = std::mem::take(&mut self.scratch);
                let out = self.tencode(events, bins, &mut mapped, &mut live);
                self.scratch = live;
                out
            }
            Representation::Voxel { bins } => {
                let mut live = std::mem::take(&mut self.scratch);
                let mut v = self.voxel_by_segments(events, bins, &mut mapped, &mut live);
                self.scratch = live;
                normalize_nonzero(&mut v);
                v
            }
            Representation::TencodeRaw => self.tencode_raw(events, &mut mapped),
            Representation::Histogram => self.histogram(events, &mut mapped),
            Representation::StackedHistogram { bins } => self.stacked_histogram(events, bins, &mut mapped),
        };
        self.dropped_outside += (events.len() - mapped) as u64;
        EventFrame {
            data,
            channels: self.representation.channels(),
            height: h,
            width: w,
            t_start_us,
            t_end_us,
            events: mapped,
            representation: self.representation,
        }
    }

    /// Tencode of a window, equal to [`tencode_from_voxel`] of its voxel grid bit for bit.
    ///
    /// Events come in time order, so the events of bin `b` (those whose scaled time falls in
    /// `[b, b + 1)`) are one contiguous segment, found by binary search, and bin `b` receives
    /// its last addition before bin `b + 1`'s segment starts: only two bins per pixel are live
    /// at a time, held pixel-major (`[pixel][2]`, bin `b` in slot `b % 2`: an event touches one
    /// 8-byte cell, one cache miss at most). At 1280 x 720 that is 7.4 MB against the whole 5-bin grid's 18 MB, which
    /// with the 11 MB output did not fit beside the streamed events in this machine's 32 MB
    /// L3. When a segment ends, its bin is final: where it is non-zero, a 2-byte code per
    /// pixel notes the bin and its sign (later bins overwrite), and the three planes are
    /// written from the codes once at the end. The additions are the voxel grid's, in the
    /// same order, so the sums and their signs are the same; a batch out of time order
    /// (which no [`EventStream`] gives) goes through the grid itself.
    ///
    /// The pixels are split into one range per thread, each thread passing over all events
    /// ([`BinSegments::add`], which also finishes a bin of few events from their pixels alone). (Tried and not kept: partitioning the events into L2-sized
    /// blocks of cells first, +12 % on random pixels and 2x slower on real recordings, whose
    /// events are already local; sorting them into per-range buckets; a software prefetch;
    /// 2 MB pages for the cells, level within this VM's drift.)
    fn tencode(&self, events: &EventBatch, bins: usize, mapped: &mut usize, scratch: &mut LiveCells) -> Vec<f32> {
        use rayon::prelude::*;
        let pixels = self.map.height * self.map.width;
        if events.is_empty() || bins == 0 || pixels == 0 {
            return vec![0f32; 3 * pixels];
        }
        // The codes hold the bin in 15 bits.
        let Some(segments) = BinSegments::new(events, bins, pixels).filter(|_| bins < 1 << 14) else {
            return self.tencode_of_the_grid(events, bins, mapped);
        };
        let (live, codes) = scratch.zeroed(pixels, pixels);
        let pixel = &self.map;
        let chunk = pixels.div_ceil(segments.threads);
        let counts: Vec<Option<usize>> = live
            .par_chunks_mut(chunk)
            .zip(codes.par_chunks_mut(chunk))
            .enumerate()
            .map(|(range, (cells, codes))| {
                segments.add(range, range * chunk, cells, pixel, true, |bin, cells, touched| {
                    let set = (bin as u16 + 1) << 1;
                    let slot = bin % 2;
                    match touched {
                        // Only the cells of these events can hold the bin: each one's code, then
                        // its slot cleared (both idempotent, as a pixel may come more than once).
                        Some(touched) => {
                            for &local in touched.iter().flat_map(|events| events.iter()) {
                                let value = cells[local as usize][slot];
                                if value != 0.0 {
                                    codes[local as usize] = set | (value < 0.0) as u16;
                                }
                            }
                            for &local in touched.iter().flat_map(|events| events.iter()) {
                                cells[local as usize][slot] = 0.0;
                            }
                        }
                        None if slot == 0 => finish_codes::<0>(cells, codes, set),
                        None => finish_codes::<1>(cells, codes, set),
                    }
                })
            })
            .collect();
        let Some(count) = counts.into_iter().sum::<Option<usize>>() else {
            return self.tencode_of_the_grid(events, bins, mapped);
        };
        *mapped = count;
        // Green by code (`code >> 1` is the bin + 1; 0: no event, green 0).
        let greens: Vec<f32> = std::iter::once(0.0)
            .chain((0..bins).map(|i| if bins > 1 { ((255.0 * (1.0 - i as f64 / (bins - 1) as f64)) / 255.0) as f32 } else { 1.0 }))
            .collect();
        let out = unzeroed_frame(3 * pixels, |out| {
            // Plane by plane, each a pass over the codes that vectorises (one pass writing the
            // three planes pixel by pixel was 60 % of a sparse window's time).
            out.plane_parts(pixels, chunk).into_par_iter().zip(codes.par_chunks(chunk)).for_each(|(planes, codes)| {
                let [red, green, blue] = <[Slots; 3]>::try_from(planes).unwrap_or_else(|_| panic!("three planes"));
                red.fill(codes.iter().map(|&code| (code != 0 && code & 1 == 0) as u8 as f32));
                green.fill(codes.iter().map(|&code| greens[usize::from(code >> 1)]));
                blue.fill(codes.iter().map(|&code| (code & 1) as f32));
            })
        });
        // Every range finished all its bins, which leaves its cells at 0.
        scratch.zeroed = true;
        out
    }

    /// Tencode through the whole voxel grid (the definition), for batches out of time order.
    fn tencode_of_the_grid(&self, events: &EventBatch, bins: usize, mapped: &mut usize) -> Vec<f32> {
        let mut voxel = Vec::new();
        self.voxel_into(events, bins, mapped, &mut voxel);
        tencode_from_voxel(&voxel, bins, self.map.height * self.map.width)
    }

    /// Tencode from raw events (the last event at a pixel sets it) over the threads: each
    /// thread notes the last event of each of its pixels, then the planes are written once.
    fn tencode_raw(&self, events: &EventBatch, mapped: &mut usize) -> Vec<f32> {
        use rayon::prelude::*;
        let pixels = self.map.height * self.map.width;
        let (Some(&t0), Some(&t1)) = (events.t.first(), events.t.last()) else { return vec![0f32; 3 * pixels] };
        if events.len() >= u32::MAX as usize || pixels >= u32::MAX as usize || pixels == 0 {
            return self.tencode_raw_one_pass(events, mapped);
        }
        let scale = if t1 > t0 { 1.0 / (t1 - t0) as f64 } else { 0.0 };
        let pixel = &self.map;
        let threads = threads_for(events);
        let chunk = pixels.div_ceil(threads);
        let mut last = vec![u32::MAX; pixels];
        *mapped = last
            .par_chunks_mut(chunk)
            .enumerate()
            .map(|(range, last)| {
                for_each_block_in_range(events, pixel, range * chunk, last.len(), last, |last, block, offsets, locals| {
                    for (&i, &local) in offsets.iter().zip(locals) {
                        last[local as usize] = (block + i as usize) as u32;
                    }
                })
            })
            .sum();
        unzeroed_frame(3 * pixels, |out| {
            // The three planes in one pass, unlike Tencode's: each pixel's event is looked up
            // in the window (a random access) once, not once a plane.
            out.plane_parts(pixels, chunk).into_par_iter().zip(last.par_chunks(chunk)).for_each(|(planes, last)| {
                fill_planes(
                    planes,
                    last.iter().map(|&i| {
                        if i == u32::MAX {
                            return [0.0; 3];
                        }
                        let i = i as usize;
                        let on = events.p[i] == 1;
                        [on as u8 as f32, (1.0 - (events.t[i] - t0) as f64 * scale) as f32, (!on) as u8 as f32]
                    }),
                );
            })
        })
    }

    /// [`FrameBuilder::tencode_raw`] in one pass over the events (the definition; and for
    /// windows of 4 G events or more).
    fn tencode_raw_one_pass(&self, events: &EventBatch, mapped: &mut usize) -> Vec<f32> {
        let pixels = self.map.height * self.map.width;
        let mut out = vec![0f32; 3 * pixels];
        if let (Some(&t0), Some(&t1)) = (events.t.first(), events.t.last()) {
            let scale = if t1 > t0 { 1.0 / (t1 - t0) as f64 } else { 0.0 };
            for i in 0..events.len() {
                let Some(px) = self.map.map(events.x[i], events.y[i]) else { continue };
                *mapped += 1;
                let on = events.p[i] == 1;
                out[px] = on as u8 as f32;
                out[pixels + px] = (1.0 - (events.t[i] - t0) as f64 * scale) as f32;
                out[2 * pixels + px] = (!on) as u8 as f32;
            }
        }
        out
    }

    /// ON / OFF counts per pixel, clipped at 200, over the threads (counts do not depend on
    /// the order).
    fn histogram(&self, events: &EventBatch, mapped: &mut usize) -> Vec<f32> {
        use rayon::prelude::*;
        let pixels = self.map.height * self.map.width;
        let pixel = &self.map;
        let threads = threads_for(events);
        let chunk = pixels.div_ceil(threads).max(1);
        let mut counts = vec![[0u32; 2]; pixels];
        *mapped = counts
            .par_chunks_mut(chunk)
            .enumerate()
            .map(|(range, counts)| {
                for_each_block_in_range(events, pixel, range * chunk, counts.len(), counts, |counts, block, offsets, locals| {
                    for (&i, &local) in offsets.iter().zip(locals) {
                        counts[local as usize][events.p[block + i as usize] as usize & 1] += 1;
                    }
                })
            })
            .sum();
        unzeroed_frame(2 * pixels, |out| {
            out.plane_parts(pixels, chunk).into_par_iter().zip(counts.par_chunks(chunk)).for_each(|(planes, counts)| {
                for (polarity, plane) in planes.into_iter().enumerate() {
                    plane.fill(counts.iter().map(|count| count[polarity].min(200) as f32));
                }
            })
        })
    }

    /// ON / OFF counts per pixel in `bins` equal slices of the window, clipped at 10, over the
    /// threads. Each thread counts its pixels' events into its own block of counts, channel
    /// by channel (`[channel][its pixels]`): while one bin's events pass, which is nearly every
    /// block, only that bin's two channels are touched (1.8 MB at 1280 x 720, against all 20
    /// channels' 18 MB when the counts were pixel-major). The planes are then written from
    /// the counts once, never zeroed first ([`unzeroed_frame`]).
    fn stacked_histogram(&self, events: &EventBatch, bins: usize, mapped: &mut usize) -> Vec<f32> {
        use rayon::prelude::*;
        let pixels = self.map.height * self.map.width;
        let channels = 2 * bins;
        let (Some(&t0), Some(&t1)) = (events.t.first(), events.t.last()) else { return vec![0f32; channels * pixels] };
        if bins == 0 || pixels == 0 {
            return vec![0f32; channels * pixels];
        }
        let dt = (t1 - t0 + 1) as f64;
        let pixel = &self.map;
        let chunk = pixels.div_ceil(threads_for(events));
        let mut counts = vec![0u8; pixels * channels];
        let bin = |t: i64| ((((t - t0) as f64 / dt) * bins as f64) as usize).min(bins - 1);
        *mapped = counts
            .par_chunks_mut(chunk * channels)
            .enumerate()
            .map(|(range, counts)| {
                let len = counts.len() / channels;
                for_each_block_in_range(events, pixel, range * chunk, len, counts, |counts, block, offsets, locals| {
                    let end = (block + BLOCK).min(events.len());
                    let (ts, ps) = (&events.t[block..end], &events.p[block..end]);
                    // The bin grows with the time, so a block whose earliest and latest events
                    // share a bin is all in it (nearly every block): no division an event.
                    let (earliest, latest) = ts.iter().fold((i64::MAX, i64::MIN), |(lo, hi), &t| (lo.min(t), hi.max(t)));
                    if bin(earliest) == bin(latest) {
                        let (off, on) = counts[2 * bin(earliest) * len..].split_at_mut(len);
                        let on = &mut on[..len];
                        for (&i, &local) in offsets.iter().zip(locals) {
                            // (An index on the polarity instead of the choice: 4 % slower.)
                            let c = if ps[i as usize] & 1 == 1 { &mut on[local as usize] } else { &mut off[local as usize] };
                            *c = c.saturating_add(1);
                        }
                    } else {
                        for (&i, &local) in offsets.iter().zip(locals) {
                            let i = i as usize;
                            let c = &mut counts[(2 * bin(ts[i]) + (ps[i] as usize & 1)) * len + local as usize];
                            *c = c.saturating_add(1);
                        }
                    }
                })
            })
            .sum();
        unzeroed_frame(channels * pixels, |out| {
            // Thread `range`'s part of plane `channel` is the run `channel` of its counts.
            out.plane_parts(pixels, chunk).into_par_iter().zip(counts.par_chunks(chunk * channels)).for_each(|(planes, counts)| {
                for (plane, counts) in planes.into_iter().zip(counts.chunks(counts.len() / channels)) {
                    plane.fill(counts.iter().map(|&n| n.min(10) as f32));
                }
            })
        })
    }

    /// The raw voxel grid of a window over the threads, equal to [`FrameBuilder::voxel_grid`]
    /// bit for bit: the same segments and passes as [`FrameBuilder::tencode`], each bin's
    /// plane written as it becomes final.
    fn voxel_by_segments(&self, events: &EventBatch, bins: usize, mapped: &mut usize, scratch: &mut LiveCells) -> Vec<f32> {
        use rayon::prelude::*;
        let pixels = self.map.height * self.map.width;
        let Some(segments) = BinSegments::new(events, bins, pixels).filter(|_| pixels > 0) else {
            return self.voxel(events, bins, mapped);
        };
        let chunk = pixels.div_ceil(segments.threads);
        let (live, _) = scratch.zeroed(pixels, 0);
        let pixel = &self.map;
        let mut counts: Vec<Option<usize>> = Vec::new();
        // Each bin's plane is written once, as it becomes final: the grid is not zeroed first.
        let grid = unzeroed_frame(bins * pixels, |grid| {
            counts = live
                .par_chunks_mut(chunk)
                .zip(grid.plane_parts(pixels, chunk))
                .enumerate()
                .map(|(range, (cells, planes))| {
                    let mut planes: Vec<Option<Slots>> = planes.into_iter().map(Some).collect();
                    segments.add(range, range * chunk, cells, pixel, false, |bin, cells, _| {
                        let plane = planes[bin].take().expect("each bin is finished once");
                        let slot = bin % 2;
                        plane.fill(cells.iter_mut().map(|cell| std::mem::take(&mut cell[slot])));
                    })
                })
                .collect();
        });
        let Some(count) = counts.into_iter().sum::<Option<usize>>() else {
            return self.voxel(events, bins, mapped);
        };
        *mapped = count;
        scratch.zeroed = true;
        grid
    }

    /// The unnormalised E2Depth voxel grid (§1) of a window (`bins x pixels`, bilinear in time
    /// between the first and last event, polarity ±1).
    pub fn voxel_grid(&self, events: &EventBatch, bins: usize) -> Vec<f32> {
        self.voxel(events, bins, &mut 0)
    }

    /// The raw voxel grid of a window, through the pixel map, in one pass over the events.
    fn voxel(&self, events: &EventBatch, bins: usize, mapped: &mut usize) -> Vec<f32> {
        let mut v = Vec::new();
        self.voxel_into(events, bins, mapped, &mut v);
        v
    }

    /// [`FrameBuilder::voxel`] into a reused buffer.
    fn voxel_into(&self, events: &EventBatch, bins: usize, mapped: &mut usize, v: &mut Vec<f32>) {
        let pixels = self.map.height * self.map.width;
        v.clear();
        v.resize(bins * pixels, 0.0);
        let (Some(&t0), Some(&t1)) = (events.t.first(), events.t.last()) else { return };
        if bins == 0 {
            return;
        }
        // f32 is exact here: offsets within a window are far below 2^24 us.
        let scale = ((bins - 1) as f64 / (t1 - t0).max(1) as f64) as f32;
        let mut count = 0usize;
        let mut add = |px: usize, t: i64, p: u8| {
            let tau = (t - t0) as f32 * scale;
            let b = tau as usize; // tau >= 0, so truncation is floor
            let d = tau - b as f32;
            let s = if p == 1 { 1.0f32 } else { -1.0 };
            if b + 1 < bins {
                v[b * pixels + px] += s * (1.0 - d);
                v[(b + 1) * pixels + px] += s * d;
            } else if b < bins {
                v[b * pixels + px] += s * (1.0 - d);
            }
        };
        let (sw, sh) = (self.map.src_width, self.map.src_height);
        if self.map.is_identity() {
            // No table lookup: one random access per event fewer.
            for i in 0..events.len() {
                let (x, y) = (events.x[i] as usize, events.y[i] as usize);
                if x < sw && y < sh {
                    count += 1;
                    add(y * sw + x, events.t[i], events.p[i]);
                }
            }
        } else {
            for i in 0..events.len() {
                if let Some(px) = self.map.map(events.x[i], events.y[i]) {
                    count += 1;
                    add(px, events.t[i], events.p[i]);
                }
            }
        }
        *mapped = count;
    }
}

/// A frame of `len` values that `write` fills in full through [`Slots`], without zeroing it
/// first: at 1280 x 720 a frame is 11-74 MB, and zeroing it cost as much as writing it (the
/// stacked histogram of 10 bins: 74 MB a window, at 3.7 M events a window).
///
/// Panics, before anything is read, where `write` has not filled every value.
fn unzeroed_frame(len: usize, write: impl FnOnce(Slots)) -> Vec<f32> {
    let mut frame: Vec<f32> = Vec::with_capacity(len);
    let filled = std::sync::atomic::AtomicUsize::new(0);
    write(Slots { values: &mut frame.spare_capacity_mut()[..len], filled: &filled });
    assert_eq!(filled.into_inner(), len, "a frame's values were not all written");
    // SAFETY: `Slots` are only split into disjoint parts (each taken by value), and only
    // `Slots::fill` and `fill_planes` write, each every value of the parts it takes (by
    // value), adding their number to `filled` after; so `filled == len` means that each of
    // the `len` values was written.
    unsafe { frame.set_len(len) };
    frame
}

/// Values of a frame not written yet: split it into parts, then fill each part once.
struct Slots<'a> {
    values: &'a mut [std::mem::MaybeUninit<f32>],
    filled: &'a std::sync::atomic::AtomicUsize,
}

impl<'a> Slots<'a> {
    /// The parts of `size` values (the last one shorter).
    fn chunks(self, size: usize) -> impl Iterator<Item = Slots<'a>> {
        let filled = self.filled;
        self.values.chunks_mut(size.max(1)).map(move |values| Slots { values, filled })
    }

    /// Writes `values`, which must be as many as this part holds (panics otherwise).
    fn fill(self, values: impl Iterator<Item = f32>) {
        let written = self.values.iter_mut().zip(values).fold(0usize, |n, (slot, v)| {
            slot.write(v);
            n + 1
        });
        assert_eq!(written, self.values.len(), "a part of a frame was not filled");
        self.filled.fetch_add(written, std::sync::atomic::Ordering::Relaxed);
    }

    /// Each thread's part (`chunk` pixels) of every plane of `pixels` values.
    fn plane_parts(self, pixels: usize, chunk: usize) -> Vec<Vec<Slots<'a>>> {
        let mut parts: Vec<Vec<Slots>> = (0..pixels.div_ceil(chunk.max(1))).map(|_| Vec::new()).collect();
        for plane in self.chunks(pixels) {
            for (range, part) in plane.chunks(chunk).enumerate() {
                parts[range].push(part);
            }
        }
        parts
    }
}

/// Fills `N` parts of the same length (a thread's part of each of a frame's planes) from
/// `values`, the `N` values of each pixel in turn, which must be as many as the parts hold
/// (panics otherwise).
fn fill_planes<const N: usize>(planes: Vec<Slots>, values: impl Iterator<Item = [f32; N]>) {
    let Ok(mut planes) = <[Slots; N]>::try_from(planes) else { panic!("{N} planes expected") };
    let len = planes[0].values.len();
    assert!(planes.iter().all(|plane| plane.values.len() == len), "planes' parts of different lengths");
    let mut written = 0;
    for (pixel, values) in values.take(len).enumerate() {
        for (plane, value) in planes.iter_mut().zip(values) {
            plane.values[pixel].write(value);
        }
        written += 1;
    }
    assert_eq!(written, len, "a part of a frame was not filled");
    for plane in planes {
        plane.filled.fetch_add(len, std::sync::atomic::Ordering::Relaxed);
    }
}

/// Threads for a window's frame: small windows are not worth a pass over the events each.
fn threads_for(events: &EventBatch) -> usize {
    if events.len() < 1 << 16 { 1 } else { rayon::current_num_threads().clamp(1, 8) }
}

/// Events handled per block by the threads' passes: their cells stay in L1 / L2 between them.
const BLOCK: usize = 2048;

/// Keeps, of the events `xs` / `ys`, those whose frame pixel lies in `first..first + len`:
/// their offsets in the block in `staged_event` and their local pixels in `staged_cell`, in
/// order, without a branch per event. Returns how many. One loop for each kind of map (a test
/// of the kind in the loop cost 15 % on random pixels).
fn stage(xs: &[u16], ys: &[u16], pixel: &PixelMap, first: usize, len: usize, staged_event: &mut [u32; BLOCK], staged_cell: &mut [u32; BLOCK]) -> usize {
    #[inline(always)]
    fn keep(
        xs: &[u16],
        ys: &[u16],
        at: impl Fn(u16, u16) -> usize,
        first: usize,
        len: usize,
        staged_event: &mut [u32; BLOCK],
        staged_cell: &mut [u32; BLOCK],
    ) -> usize {
        let mut staged = 0;
        for (i, (&x, &y)) in xs.iter().zip(ys).enumerate() {
            let local = at(x, y).wrapping_sub(first);
            staged_event[staged] = i as u32;
            staged_cell[staged] = local as u32;
            staged += (local < len) as usize;
        }
        staged
    }
    if pixel.is_identity() {
        let (sw, sh) = (pixel.src_width, pixel.src_height);
        keep(
            xs,
            ys,
            |x, y| if (x as usize) < sw && (y as usize) < sh { y as usize * sw + x as usize } else { usize::MAX },
            first,
            len,
            staged_event,
            staged_cell,
        )
    } else {
        keep(xs, ys, |x, y| pixel.map(x, y).unwrap_or(usize::MAX), first, len, staged_event, staged_cell)
    }
}

/// Hands `add(cells, block, events, locals)` each block of 2,048 events from `block` on, with
/// the offsets in the block (`events`) and the local pixels (`locals`) of those, in order,
/// whose frame pixel lies in `first..first + len`; `add` loops over them doing nothing else
/// (why: [`BinSegments::add`]). Returns how many events were handed over.
fn for_each_block_in_range<C: ?Sized>(
    events: &EventBatch,
    pixel: &PixelMap,
    first: usize,
    len: usize,
    cells: &mut C,
    mut add: impl FnMut(&mut C, usize, &[u32], &[u32]),
) -> usize {
    let mut staged_event = [0u32; BLOCK];
    let mut staged_cell = [0u32; BLOCK];
    let mut count = 0;
    for block in (0..events.len()).step_by(BLOCK) {
        let end = (block + BLOCK).min(events.len());
        let staged = stage(&events.x[block..end], &events.y[block..end], pixel, first, len, &mut staged_event, &mut staged_cell);
        count += staged;
        add(cells, block, &staged_event[..staged], &staged_cell[..staged]);
    }
    count
}

/// The events of one window cut into its time bins' segments, for the threads of
/// [`FrameBuilder::tencode`] and the voxel grid.
struct BinSegments<'a> {
    events: &'a EventBatch,
    /// Segment `b` is `starts[b]..starts[b + 1]`.
    starts: Vec<usize>,
    t0: i64,
    /// Window time to bin units.
    scale: f32,
    /// Threads, each with its range of pixels; thread `r` also checks the time order of the
    /// blocks `r`, `r + threads`, ...
    threads: usize,
}

impl<'a> BinSegments<'a> {
    /// The segments of a non-empty window for `bins >= 1` bilinear time bins between its first
    /// and last event (as in [`FrameBuilder::voxel_grid`]), or `None` where they do not
    /// cover the events (a batch out of time order) or `pixels` does not fit in 32 bits.
    fn new(events: &'a EventBatch, bins: usize, pixels: usize) -> Option<Self> {
        let (&t0, &t1) = (events.t.first()?, events.t.last()?);
        if bins == 0 || pixels >= u32::MAX as usize {
            return None;
        }
        // f32 is exact here: offsets within a window are far below 2^24 us.
        let scale = ((bins - 1) as f64 / (t1 - t0).max(1) as f64) as f32;
        // In time order the segments cover every event (the last one's time scales to
        // `bins - 1`); that the order holds is checked as the threads pass.
        let starts: Vec<usize> = (0..=bins).map(|b| events.t.partition_point(|&t| (t - t0) as f32 * scale < b as f32)).collect();
        if starts[0] != 0 || starts[bins] != events.len() {
            return None;
        }
        Some(BinSegments { events, starts, t0, scale, threads: threads_for(events) })
    }

    /// Adds the events whose frame pixel lies in `first..first + cells.len()` into `cells`,
    /// bin by bin, the bins' bilinear weights as in [`FrameBuilder::voxel_grid`] and in its
    /// order. Bin `b` is held in each cell's `[b % 2]`; as it becomes final, `finish(b, cells,
    /// touched)` takes it and must leave that slot 0 in every cell. Where `sparse` and the
    /// segments of bins `b - 1` and `b` are short next to the cells (under an eighth),
    /// `touched` lists the local pixels of their events (with repeats): no other cell can
    /// hold bin `b`, so finishing need not pass over all of them (a window of 220 k events on
    /// 1280 x 720 was bound by those passes). Returns how many events were added, or `None`
    /// where this thread's share of the blocks is out of time order.
    ///
    /// Only two bins per pixel are live at a time: a bin receives its last addition before
    /// the segment after next starts. A block goes through three passes: the events of this
    /// thread's pixels, then their weights, then the additions. The split is for the memory
    /// system: with random pixels nearly every addition misses the cache, and how many misses
    /// overlap is set by how many events fit in the core's reorder window, so the loop that
    /// misses must be a few instructions an event and branch-free (measured on this
    /// project's VM: one loop doing it all ran at 50 M events/s on one core, the additions
    /// alone at 375).
    fn add(
        &self,
        thread: usize,
        first: usize,
        cells: &mut [[f32; 2]],
        pixel: &PixelMap,
        sparse: bool,
        mut finish: impl FnMut(usize, &mut [[f32; 2]], Option<[&[u32]; 2]>),
    ) -> Option<usize> {
        let events = self.events;
        let len = cells.len();
        let bins = self.starts.len() - 1;
        let mut count = 0;
        let mut in_order = true;
        let mut staged_event = [0u32; BLOCK];
        let mut staged_cell = [0u32; BLOCK];
        let mut staged_weights = [[0f32; 2]; BLOCK];
        // The local pixels of the events of the last segment, where recorded (there are none
        // before the first), and a buffer to record the next one in.
        let mut touched_before: Option<Vec<u32>> = Some(Vec::new());
        let mut spare = Vec::new();
        for (bin, segment) in self.starts.windows(2).enumerate() {
            let low = bin as f32;
            let last = bin + 1 == bins;
            let this_slot_first = bin % 2 == 0;
            let recording = sparse && (segment[1] - segment[0]) * 8 < len;
            let mut touched = recording.then(|| {
                let mut t: Vec<u32> = std::mem::take(&mut spare);
                t.clear();
                t
            });
            for (block_index, block) in (segment[0]..segment[1]).step_by(BLOCK).enumerate() {
                let end = (block + BLOCK).min(segment[1]);
                if (block_index + bin) % self.threads == thread % self.threads {
                    let ts = &events.t[block.saturating_sub(1)..end];
                    in_order &= ts.windows(2).fold(true, |ok, w| ok & (w[0] <= w[1]));
                }
                let staged = stage(&events.x[block..end], &events.y[block..end], pixel, first, len, &mut staged_event, &mut staged_cell);
                count += staged;
                if let Some(touched) = &mut touched {
                    touched.extend_from_slice(&staged_cell[..staged]);
                }
                let (ts, ps) = (&events.t[block..end], &events.p[block..end]);
                for (&i, weights) in staged_event[..staged].iter().zip(&mut staged_weights[..staged]) {
                    let i = i as usize;
                    let d = (ts[i] - self.t0) as f32 * self.scale - low;
                    let s = if ps[i] == 1 { 1.0f32 } else { -1.0 };
                    // The last bin's second weight is 0: adding it to that cell's +0 changes
                    // nothing, and keeps the next loop branch-free.
                    let (this_bin, next_bin) = (s * (1.0 - d), if last { 0.0 } else { s * d });
                    *weights = if this_slot_first { [this_bin, next_bin] } else { [next_bin, this_bin] };
                }
                for (&local, &[w0, w1]) in staged_cell[..staged].iter().zip(&staged_weights[..staged]) {
                    let cell = &mut cells[local as usize];
                    cell[0] += w0;
                    cell[1] += w1;
                }
            }
            match (&touched_before, &touched) {
                (Some(before), Some(now)) => finish(bin, cells, Some([before, now])),
                _ => finish(bin, cells, None),
            }
            if let Some(old) = std::mem::replace(&mut touched_before, touched) {
                spare = old;
            }
        }
        in_order.then_some(count)
    }
}

/// Tencode's finish of a bin held in every cell's `[SLOT]` ([`BinSegments::add`]): where it is
/// non-zero, the pixel's code becomes `set` and the sign; the slot is cleared. (The slot is a
/// constant so that the loop vectorises.)
fn finish_codes<const SLOT: usize>(cells: &mut [[f32; 2]], codes: &mut [u16], set: u16) {
    for (cell, code) in cells.iter_mut().zip(codes.iter_mut()) {
        // A select, not a branch: with random pixels about half the cells are set.
        *code = if cell[SLOT] != 0.0 { set | (cell[SLOT] < 0.0) as u16 } else { *code };
        cell[SLOT] = 0.0;
    }
}

/// Normalises the non-zero cells to zero mean and unit (population) standard deviation;
/// zero cells stay 0; nothing changes when the std is 0 (the numpy reference).
///
/// Over the threads, in pieces of a fixed size whose sums are added in order, so the result
/// does not depend on the number of threads.
pub fn normalize_nonzero(v: &mut [f32]) {
    use rayon::prelude::*;
    const PIECE: usize = 1 << 16;
    // Eight sums a piece side by side (they vectorise; one running sum is a chain of
    // dependent additions), added up in a fixed order. No branch on zero: a zero adds 0 to
    // the sums and 0 to the count (with random pixels about half the cells are zero, and
    // the branch mispredicted half the time).
    const LANES: usize = 8;
    let sums: Vec<(usize, f64, f64)> = v
        .par_chunks(PIECE)
        .map(|piece| {
            let (mut n, mut sum, mut sum2) = ([0usize; LANES], [0f64; LANES], [0f64; LANES]);
            let mut lanes = piece.chunks_exact(LANES);
            for xs in &mut lanes {
                for lane in 0..LANES {
                    let x = xs[lane] as f64;
                    n[lane] += (x != 0.0) as usize;
                    sum[lane] += x;
                    sum2[lane] += x * x;
                }
            }
            for (lane, &x) in lanes.remainder().iter().enumerate() {
                let x = x as f64;
                n[lane] += (x != 0.0) as usize;
                sum[lane] += x;
                sum2[lane] += x * x;
            }
            (n.iter().sum(), sum.iter().sum(), sum2.iter().sum())
        })
        .collect();
    let (n, sum, sum2) = sums.into_iter().fold((0usize, 0f64, 0f64), |(n, s, s2), (pn, ps, ps2)| (n + pn, s + ps, s2 + ps2));
    if n == 0 {
        return;
    }
    let mean = sum / n as f64;
    let var = (sum2 / n as f64 - mean * mean).max(0.0);
    let std = var.sqrt();
    if std <= 0.0 {
        return;
    }
    // `move`: with `mean` and `std` captured by reference the loop reloaded them after every
    // store (the stores might have changed them) and did not vectorise, 5x slower (17 against
    // 3.5 ms for the 4.6 M cells of 5 bins at 1280 x 720, two threads).
    v.par_chunks_mut(PIECE).for_each(move |piece| {
        for x in piece.iter_mut() {
            // A select, not a branch (see above).
            *x = if *x != 0.0 { ((*x as f64 - mean) / std) as f32 } else { *x };
        }
    });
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

/// What [`Windows`] does with a stretch of time without events (fixed-rate schedules), so that
/// the windows a recording gives are bounded by its events, not by its timestamps: ten events
/// a day apart must not become 1.7 million empty windows.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum GapPolicy {
    /// A stretch without events longer than `max_empty_us` is an [`EventError::Gap`].
    Fail {
        /// The longest stretch without events accepted.
        max_empty_us: i64,
    },
    /// A stretch without events longer than `max_empty_us` is skipped: the next window is the
    /// one holding the next event (window indices jump), and the gap is reported
    /// ([`Windows::gaps`]).
    Skip {
        /// The longest stretch without events cut into empty windows.
        max_empty_us: i64,
    },
}

/// The default [`GapPolicy`]: no events for over 10 s is an error. Event cameras report noise
/// events many times a second, so such a stretch is a paused recording or a corrupt timestamp.
pub const DEFAULT_GAP_POLICY: GapPolicy = GapPolicy::Fail { max_empty_us: 10_000_000 };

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
    /// Buffered events; those before `head` are consumed.
    buffer: EventBatch,
    head: usize,
    batch: EventBatch,
    exhausted: bool,
    gap_policy: GapPolicy,
    gaps: Vec<(i64, i64)>,
}

impl Windows {
    /// Windows of `stream` per `schedule`, with the [`DEFAULT_GAP_POLICY`].
    pub fn new(stream: EventStream, schedule: WindowSchedule) -> Self {
        Windows {
            stream,
            schedule,
            next_index: 0,
            buffer: EventBatch::default(),
            head: 0,
            batch: EventBatch::default(),
            exhausted: false,
            gap_policy: DEFAULT_GAP_POLICY,
            gaps: Vec::new(),
        }
    }

    /// The same windows with another [`GapPolicy`].
    pub fn with_gap_policy(mut self, policy: GapPolicy) -> Self {
        self.gap_policy = policy;
        self
    }

    /// The stretches without events skipped so far (`[from, to)` in microseconds), under
    /// [`GapPolicy::Skip`]: at most one per event.
    pub fn gaps(&self) -> &[(i64, i64)] {
        &self.gaps
    }

    /// The underlying stream (for its info and stats).
    pub fn stream(&self) -> &EventStream {
        &self.stream
    }

    fn last_buffered(&self) -> Option<i64> {
        (self.buffer.len() > self.head).then(|| self.buffer.t[self.buffer.len() - 1])
    }

    fn bounds(&mut self, index: usize) -> Result<Option<(i64, i64)>> {
        match &self.schedule {
            WindowSchedule::FixedRate { length_us, start_us, end_us } => {
                let (length, end) = (*length_us, *end_us);
                let start = match start_us {
                    Some(s) => *s,
                    None => {
                        // Start at the first event: look at it without consuming it.
                        self.fill_until(i64::MIN + 1)?;
                        if self.buffer.len() <= self.head {
                            return Ok(None);
                        }
                        let t = self.buffer.t[self.head];
                        self.schedule = WindowSchedule::FixedRate { length_us: length, start_us: Some(t), end_us: end };
                        t
                    }
                };
                // Past the end of the clock there is no window (a corrupt timestamp near 2^63).
                let Some(a) = (index as i64).checked_mul(length).and_then(|o| start.checked_add(o)) else { return Ok(None) };
                if end.is_some_and(|e| a >= e) {
                    return Ok(None);
                }
                let b = a.saturating_add(length);
                // After the stream ends, stop once no buffered event is left to place.
                if self.exhausted && self.last_buffered().is_none_or(|t| t < a) {
                    return Ok(None);
                }
                Ok(Some((a, end.map_or(b, |e| b.min(e)))))
            }
            WindowSchedule::EndingAt { length_us, frame_times_us } => Ok(frame_times_us.get(index).map(|&t| (t - length_us, t))),
        }
    }

    /// Reads batches until the buffer holds an event at or after `t` (or the stream ends).
    fn fill_until(&mut self, t: i64) -> Result<()> {
        while !self.exhausted && self.last_buffered().is_none_or(|bt| bt < t) {
            if !self.stream.next_batch(&mut self.batch)? {
                self.exhausted = true;
                break;
            }
            self.compact();
            self.buffer.extend_from(&self.batch, 0..self.batch.len());
        }
        Ok(())
    }

    /// Forgets consumed events once they are the larger part of the buffer.
    fn compact(&mut self) {
        if self.head > 0 && self.head * 2 >= self.buffer.len() {
            let rest = self.head..self.buffer.len();
            let mut kept = EventBatch::with_capacity(rest.len() + self.batch.len());
            kept.extend_from(&self.buffer, rest);
            self.buffer = kept;
            self.head = 0;
        }
    }

    fn skip_before(&mut self, a: i64) {
        let t = &self.buffer.t[self.head..];
        self.head += t.partition_point(|&x| x < a);
    }

    /// The next window, or `None` after the last.
    pub fn next_window(&mut self) -> Result<Option<Window>> {
        let mut index = self.next_index;
        let Some((mut a, mut b)) = self.bounds(index)? else { return Ok(None) };
        self.fill_until(b)?;
        self.skip_before(a);
        if let WindowSchedule::FixedRate { length_us, .. } = self.schedule {
            // The buffer holds an event at or after b (or the stream ended), so the first one
            // at or after a is known.
            let (GapPolicy::Fail { max_empty_us } | GapPolicy::Skip { max_empty_us }) = self.gap_policy;
            if let Some(&next) = self.buffer.t.get(self.head).filter(|&&t| t.saturating_sub(a) > max_empty_us) {
                if let GapPolicy::Fail { .. } = self.gap_policy {
                    return Err(EventError::Gap { path: self.stream.info().path.clone(), from_us: a, to_us: next, max_empty_us });
                }
                self.gaps.push((a, next));
                let empty_windows = next.saturating_sub(a) / length_us.max(1);
                index = index.saturating_add(usize::try_from(empty_windows).unwrap_or(usize::MAX));
                self.next_index = index;
                let Some(bounds) = self.bounds(index)? else { return Ok(None) };
                (a, b) = bounds;
                self.fill_until(b)?;
                self.skip_before(a);
            }
        }
        let end = self.head + self.buffer.t[self.head..].partition_point(|&x| x < b);
        let mut events = EventBatch::with_capacity(end - self.head);
        events.extend_from(&self.buffer, self.head..end);
        self.next_index += 1;
        // Drop what no later window can use.
        let next_start = self.bounds(self.next_index)?.map(|(a2, _)| a2).unwrap_or(b);
        self.skip_before(next_start);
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

    /// The test vector of event-representation.md: H=2, W=3, B=5, events (t, x, y, p):
    /// (0,0,0,1), (10,1,0,0), (25,0,0,1), (40,2,1,1).
    fn vector() -> EventBatch {
        let mut b = EventBatch::default();
        for (t, x, y, p) in [(0, 0, 0, 1), (10, 1, 0, 0), (25, 0, 0, 1), (40, 2, 1, 1)] {
            b.push(t, x, y, p);
        }
        b
    }

    fn frame(repr: Representation) -> Vec<f32> {
        FrameBuilder::new(repr, PixelMap::identity(3, 2)).build(&vector(), 0, 50).data
    }

    fn close(a: &[f32], b: &[f32], tol: f32) {
        assert_eq!(a.len(), b.len());
        for (i, (x, y)) in a.iter().zip(b).enumerate() {
            assert!((x - y).abs() <= tol, "index {i}: {x} vs {y}");
        }
    }

    #[test]
    fn voxel_grid_matches_the_test_vector() {
        let raw = FrameBuilder::new(Representation::Voxel { bins: 5 }, PixelMap::identity(3, 2)).voxel_grid(&vector(), 5);
        let mut want = vec![0f32; 30];
        want[0] = 1.0; // V[0,0,0]
        want[6 + 1] = -1.0; // V[1,0,1]
        want[12] = 0.5; // V[2,0,0]
        want[18] = 0.5; // V[3,0,0]
        want[24 + 5] = 1.0; // V[4,1,2]
        close(&raw, &want, 1e-6);
        let v = frame(Representation::Voxel { bins: 5 });
        for (i, w) in [(0, 0.816497), (7, -1.905159), (12, 0.136083), (18, 0.136083), (29, 0.816497)] {
            assert!((v[i] - w).abs() < 1e-5, "cell {i}: {} vs {w}", v[i]);
        }
        assert_eq!(v.iter().filter(|&&x| x != 0.0).count(), 5);
    }

    #[test]
    fn tencode_from_events_matches_the_test_vector() {
        let out = frame(Representation::TencodeRaw);
        close(&out[0..6], &[1., 0., 0., 0., 0., 1.], 1e-6);
        close(&out[6..12], &[0.375, 0.75, 0., 0., 0., 0.], 1e-6);
        close(&out[12..18], &[0., 1., 0., 0., 0., 0.], 1e-6);
    }

    #[test]
    fn tencode_from_voxel_matches_the_test_vector() {
        let out = frame(Representation::Tencode { bins: 5 });
        close(&out[0..6], &[1., 0., 0., 0., 0., 1.], 1e-6);
        close(&out[6..12], &[0.25, 0.75, 0., 0., 0., 0.], 1e-6);
        close(&out[12..18], &[0., 1., 0., 0., 0., 0.], 1e-6);
    }

    /// 200,000 events in time order on a `w x h` sensor, some outside it, and the two kinds of
    /// pixel map: the identity and a table that halves the size and drops every 11th pixel.
    fn random_events_and_maps(w: usize, h: usize) -> (EventBatch, [PixelMap; 2]) {
        let mut events = EventBatch::default();
        let mut s = 12345u64;
        for i in 0..200_000i64 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let (x, y) = ((s >> 33) as usize % (w + 3), (s >> 13) as usize % (h + 2)); // some outside the sensor
            events.push(1_000 + i * 3 + (s % 3) as i64, x as u16, y as u16, ((s >> 7) & 1) as u8);
        }
        let lut: Vec<u32> =
            (0..w * h).map(|i| if i % 11 == 0 { u32::MAX } else { ((i / w / 2) * (w / 2) + (i % w) / 2).min((w / 2) * (h / 2) - 1) as u32 }).collect();
        (events, [PixelMap::identity(w, h), PixelMap::from_lut(w, h, w / 2, h / 2, lut)])
    }

    /// Tencode-raw and the histograms over the threads equal their one-pass definitions bit
    /// for bit, in time order and out of it; a frame of no pixels is empty, whatever the
    /// representation.
    #[test]
    fn threaded_tencode_raw_and_histograms_equal_one_pass() {
        let (events, maps) = random_events_and_maps(97, 61);
        for repr in [
            Representation::default(),
            Representation::Voxel { bins: 5 },
            Representation::TencodeRaw,
            Representation::Histogram,
            Representation::StackedHistogram { bins: 3 },
        ] {
            let frame = FrameBuilder::new(repr, PixelMap::identity(0, 0)).build(&events, 0, 1 << 30);
            assert!(frame.data.is_empty() && frame.events == 0, "{}", repr.name());
        }
        let mut shuffled = EventBatch::default();
        for i in (0..events.len()).rev().step_by(3).chain((0..events.len()).step_by(3)) {
            shuffled.push(events.t[i], events.x[i], events.y[i], events.p[i]);
        }
        for map in maps {
            for batch in [&events, &shuffled] {
                let mut raw = FrameBuilder::new(Representation::TencodeRaw, map.clone());
                let (mut mapped, fast) = (0, raw.build(batch, 0, 1 << 30));
                assert_eq!(fast.data, raw.tencode_raw_one_pass(batch, &mut mapped), "tencode-raw, identity {}", map.is_identity());
                assert_eq!(fast.events, mapped);
                let pixels = map.width * map.height;
                let mut want = vec![0f32; 2 * pixels];
                for i in 0..batch.len() {
                    if let Some(px) = map.map(batch.x[i], batch.y[i]) {
                        let c = &mut want[(batch.p[i] as usize & 1) * pixels + px];
                        *c = (*c + 1.0).min(200.0);
                    }
                }
                let histogram = FrameBuilder::new(Representation::Histogram, map.clone()).build(batch, 0, 1 << 30);
                assert_eq!(histogram.data, want, "histogram, identity {}", map.is_identity());
                assert_eq!(histogram.events, mapped);
                for bins in [1, 3, 10] {
                    let mut want = vec![0f32; 2 * bins * pixels];
                    let (t0, t1) = (batch.t[0], batch.t[batch.len() - 1]);
                    for i in 0..batch.len() {
                        if let Some(px) = map.map(batch.x[i], batch.y[i]) {
                            let b = ((((batch.t[i] - t0) as f64 / (t1 - t0 + 1) as f64) * bins as f64) as usize).min(bins - 1);
                            let c = &mut want[(2 * b + (batch.p[i] as usize & 1)) * pixels + px];
                            *c = (*c + 1.0).min(10.0);
                        }
                    }
                    let stacked = FrameBuilder::new(Representation::StackedHistogram { bins }, map.clone()).build(batch, 0, 1 << 30);
                    assert_eq!(stacked.data, want, "stacked histogram of {bins}, identity {}", map.is_identity());
                    assert_eq!(stacked.events, mapped);
                }
            }
        }
    }

    /// The thread-split Tencode and voxel grid equal the one-pass voxel grid (and Tencode of
    /// it), bit for bit, on a window large enough for the parallel path, through the identity
    /// map and through a table that drops and merges pixels.
    #[test]
    fn fast_tencode_and_voxel_equal_the_voxel_grid() {
        let (w, h) = (97usize, 61usize);
        let (events, maps) = random_events_and_maps(w, h);
        for map in maps {
            for bins in [1, 2, 5, 9] {
                let mut builder = FrameBuilder::new(Representation::Tencode { bins }, map.clone());
                let fast = builder.build(&events, 0, 1 << 30);
                let voxel = builder.voxel_grid(&events, bins);
                let want = tencode_from_voxel(&voxel, bins, map.width * map.height);
                assert_eq!(fast.data, want, "bins {bins}, identity {}", map.is_identity());
                let mut mapped = 0;
                builder.voxel_into(&events, bins, &mut mapped, &mut Vec::new());
                assert_eq!(fast.events, mapped);
                let mut normalized = voxel.clone();
                normalize_nonzero(&mut normalized);
                let grid = FrameBuilder::new(Representation::Voxel { bins }, map.clone()).build(&events, 0, 1 << 30);
                assert_eq!(grid.data, normalized, "voxel, bins {bins}, identity {}", map.is_identity());
                assert_eq!(grid.events, mapped);
            }
        }
        // Out of time order (no stream gives that, a caller's batch may): still the grid's.
        let mut shuffled = EventBatch::default();
        for i in (0..events.len()).rev().step_by(3).chain((0..events.len()).step_by(3)) {
            shuffled.push(events.t[i], events.x[i], events.y[i], events.p[i]);
        }
        let mut builder = FrameBuilder::new(Representation::Tencode { bins: 5 }, PixelMap::identity(w, h));
        let fast = builder.build(&shuffled, 0, 1 << 30);
        assert_eq!(fast.data, tencode_from_voxel(&builder.voxel_grid(&shuffled, 5), 5, w * h));
        assert_eq!(fast.events, shuffled.len() - shuffled.x.iter().zip(&shuffled.y).filter(|&(&x, &y)| x as usize >= w || y as usize >= h).count());
        // One event of bin 3 moved into bins 0 / 1 at several places (the threads share the
        // order check block by block), alone at its pixel so that misplacing it would show,
        // and the builder reused after each: still the grid's.
        let mut voxel_builder = FrameBuilder::new(Representation::Voxel { bins: 5 }, PixelMap::identity(w, h));
        for at in [1, 2047, 2048, 4097, 60_001] {
            let mut disordered = events.clone();
            for k in 0..disordered.len() {
                if (disordered.x[k], disordered.y[k]) == (5, 7) {
                    disordered.x[k] = w as u16 + 1;
                }
            }
            (disordered.t[at], disordered.x[at], disordered.y[at]) = (events.t[events.len() - 2], 5, 7);
            let fast = builder.build(&disordered, 0, 1 << 30);
            assert_eq!(fast.data, tencode_from_voxel(&builder.voxel_grid(&disordered, 5), 5, w * h), "moved to {at}");
            let again = builder.build(&events, 0, 1 << 30);
            assert_eq!(again.data, tencode_from_voxel(&builder.voxel_grid(&events, 5), 5, w * h), "after the move to {at}");
            let mut normalized = builder.voxel_grid(&disordered, 5);
            normalize_nonzero(&mut normalized);
            assert_eq!(voxel_builder.build(&disordered, 0, 1 << 30).data, normalized, "voxel, moved to {at}");
        }
    }

    /// On a large frame with few events a bin is finished from its events' pixels instead of
    /// a pass over every cell: still the grid's Tencode bit for bit, through both maps, with
    /// every bin sparse and with dense bins before and after sparse ones.
    #[test]
    fn sparse_bins_give_the_grids_tencode() {
        let (w, h) = (1280usize, 720usize);
        let (uniform, maps) = random_events_and_maps(w, h);
        // 150 k events in the first fifth of the window, 60 k over the rest, 90 k at the end.
        let mut skewed = EventBatch::default();
        let mut s = 99u64;
        for i in 0..300_000i64 {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            let t = if i < 150_000 {
                i
            } else if i < 210_000 {
                150_000 + (i - 150_000) * 10
            } else {
                750_000 + (i - 210_000)
            };
            skewed.push(t, ((s >> 33) as usize % w) as u16, ((s >> 13) as usize % h) as u16, ((s >> 7) & 1) as u8);
        }
        for map in maps {
            for (what, batch) in [("uniform", &uniform), ("skewed", &skewed)] {
                for bins in [2, 5] {
                    let mut builder = FrameBuilder::new(Representation::Tencode { bins }, map.clone());
                    let want = tencode_from_voxel(&builder.voxel_grid(batch, bins), bins, map.width * map.height);
                    assert!(builder.build(batch, 0, 1 << 30).data == want, "{what}, {bins} bins, identity {}", map.is_identity());
                    assert!(builder.build(batch, 0, 1 << 30).data == want, "{what} again, {bins} bins, identity {}", map.is_identity());
                }
            }
        }
    }

    /// Bins whose additions cancel to exactly zero do not count as events, as in the grid.
    #[test]
    fn tencode_skips_bins_that_cancel() {
        let mut events = EventBatch::default();
        // Bin 1 of pixel 0 gets +1 and -1 at tau = 1 exactly; bin 0 keeps +1.
        for (t, p) in [(0, 1), (10, 1), (10, 0)] {
            events.push(t, 0, 0, p);
        }
        events.push(40, 1, 0, 1);
        let mut builder = FrameBuilder::new(Representation::Tencode { bins: 5 }, PixelMap::identity(2, 1));
        let out = builder.build(&events, 0, 50).data;
        assert_eq!(out, tencode_from_voxel(&builder.voxel_grid(&events, 5), 5, 2));
        // Pixel 0: bin 0, positive (green 1); pixel 1: bin 4, positive (green 0).
        assert_eq!(out, vec![1., 1., 1., 0., 0., 0.]);
    }

    #[test]
    fn histograms_count_and_clip() {
        let mut b = EventBatch::default();
        for t in 0..300 {
            b.push(t, 0, 0, 1);
        }
        let h = FrameBuilder::new(Representation::Histogram, PixelMap::identity(2, 1)).build(&b, 0, 300).data;
        assert_eq!(h, vec![0., 0., 200., 0.]);
        let s = FrameBuilder::new(Representation::StackedHistogram { bins: 5 }, PixelMap::identity(1, 1)).build(&b, 0, 300).data;
        assert_eq!(s, vec![0., 10., 0., 10., 0., 10., 0., 10., 0., 10.]);
    }

    #[test]
    fn windows_cover_the_stream_once() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w.txt");
        let lines: String = (0..1000).map(|i| format!("{} {} 0 1\n", i * 137, i % 7)).collect();
        std::fs::write(&path, format!("% geometry 8x1\n{lines}")).unwrap();
        let stream = crate::events::open(&path).unwrap();
        let windows: Vec<Window> =
            Windows::new(stream, WindowSchedule::FixedRate { length_us: 5000, start_us: None, end_us: None }).collect::<Result<_>>().unwrap();
        assert_eq!(windows.iter().map(|w| w.events.len()).sum::<usize>(), 1000);
        assert_eq!(windows.len(), (999 * 137) / 5000 + 1);
        for w in &windows {
            assert!(w.events.t.iter().all(|&t| t >= w.t_start_us && t < w.t_end_us));
        }
        // Overlapping windows ending at frame times share events.
        let stream = crate::events::open(&path).unwrap();
        let schedule = WindowSchedule::EndingAt { length_us: 10_000, frame_times_us: vec![10_000, 15_000, 20_000] };
        let w: Vec<Window> = Windows::new(stream, schedule).collect::<Result<_>>().unwrap();
        let count = |a: i64, b: i64| (0..1000).filter(|i| (a..b).contains(&(i * 137))).count();
        assert_eq!(w.iter().map(|w| w.events.len()).collect::<Vec<_>>(), vec![count(0, 10_000), count(5000, 15_000), count(10_000, 20_000)]);
    }

    /// A stretch without events longer than the policy's limit is an error naming the file, or
    /// (skipped) one jump of the window index: the windows are bounded by the events, even
    /// when a corrupt timestamp sits near the end of the clock.
    #[test]
    fn gaps_without_events_fail_or_are_skipped() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("gap.txt");
        let far = i64::MAX - 7;
        std::fs::write(&path, format!("% geometry 8x1\n0 1 0 1\n1000 2 0 1\n30000000 3 0 1\n30000100 4 0 0\n{far} 5 0 1\n")).unwrap();
        let schedule = WindowSchedule::FixedRate { length_us: 50_000, start_us: None, end_us: None };
        let open = || crate::events::open_with(&path, &crate::events::OpenOptions { max_forward_gap_us: i64::MAX, ..Default::default() }).unwrap();
        let err = Windows::new(open(), schedule.clone()).collect::<Result<Vec<Window>>>().unwrap_err();
        assert!(matches!(err, EventError::Gap { from_us: 50_000, to_us: 30_000_000, .. }), "{err}");
        assert!(err.to_string().contains("gap.txt") && err.to_string().contains("--skip-gaps"), "{err}");

        let mut windows = Windows::new(open(), schedule).with_gap_policy(GapPolicy::Skip { max_empty_us: 1_000_000 });
        let mut got = Vec::new();
        while let Some(w) = windows.next_window().unwrap() {
            got.push((w.index, w.t_start_us, w.events.len()));
        }
        // The 30 s stretch and the jump to ~2^63 us are each skipped in one step.
        assert_eq!(got, vec![(0, 0, 2), (600, 30_000_000, 2), (far as usize / 50_000, far / 50_000 * 50_000, 1)]);
        assert_eq!(windows.gaps(), &[(50_000, 30_000_000), (30_050_000, far)]);
    }
}
