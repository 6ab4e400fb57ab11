//! Event recordings in: one streaming API over every supported file format.
//!
//! [`open`] sniffs the format (magic bytes and header first, then the extension), reads the
//! sensor geometry and returns an [`EventStream`]: batches of events in time order, decoded
//! with constant memory whatever the recording's length.
//!
//! Conventions (see `shared/design/event-formats.md`): `t` is absolute microseconds as the
//! file defines them, `x` is the column and `y` the row (origin top-left), and polarity 1 means
//! ON (brightness increase).

mod aedat2;
mod aedat4;
// flatc's output, not ours to edit: its unsafe blocks and unwraps are flatbuffers' own, checked
// by the verifier that runs before any accessor.
#[allow(clippy::all, clippy::undocumented_unsafe_blocks, clippy::unwrap_used, unused_imports, dead_code, non_snake_case, deprecated, mismatched_lifetime_syntaxes)]
#[rustfmt::skip]
mod aedat4_generated;
mod blosc;
mod dat;
mod evt2;
mod evt3;
#[cfg(feature = "hdf5-write")]
mod h5_writer;
mod hdf5;
#[cfg(feature = "hdf5-write")]
pub use h5_writer::DsecWriter;
mod nmnist;
mod npy;
pub use npy::read_float_array;
mod raw_header;
mod text;

use std::fmt;
use std::fs::File;
use std::io::Read;
use std::path::{Path, PathBuf};

pub use evt3::Evt3Writer;
pub use text::{ColumnOrder, TextOptions, TimeUnit};

/// A 32-bit microsecond clock (DAT, AEDAT2) unwrapped so that time keeps increasing: it wraps
/// after ~71.6 min, seen as a step back of more than half its range.
#[derive(Clone, Copy, Debug, Default)]
pub(crate) struct Clock32 {
    last: Option<u32>,
    wraps: i64,
}

impl Clock32 {
    /// The time of a raw reading, with the wraps so far added.
    pub(crate) fn unwrap(&mut self, raw: u32) -> i64 {
        if let Some(last) = self.last
            && raw < last
            && last - raw > 1 << 31
        {
            self.wraps += 1;
        }
        self.last = Some(raw);
        raw as i64 + (self.wraps << 32)
    }
}

/// Default number of events per batch handed out by a reader.
pub const DEFAULT_BATCH_EVENTS: usize = 1 << 16;

/// Largest sensor side any supported camera has, with margin; headers claiming more are
/// treated as corrupt rather than trusted with a huge allocation downstream.
pub const MAX_SENSOR_SIDE: u32 = 16384;

/// A batch of events as a struct of arrays, sorted by time.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct EventBatch {
    /// Column of each event.
    pub x: Vec<u16>,
    /// Row of each event.
    pub y: Vec<u16>,
    /// Absolute time of each event in microseconds.
    pub t: Vec<i64>,
    /// Polarity: 1 = ON (brightness increase), 0 = OFF.
    pub p: Vec<u8>,
}

impl EventBatch {
    /// An empty batch with room for `n` events.
    pub fn with_capacity(n: usize) -> Self {
        Self { x: Vec::with_capacity(n), y: Vec::with_capacity(n), t: Vec::with_capacity(n), p: Vec::with_capacity(n) }
    }

    /// Number of events in the batch.
    pub fn len(&self) -> usize {
        self.t.len()
    }

    /// Whether the batch holds no event.
    pub fn is_empty(&self) -> bool {
        self.t.is_empty()
    }

    /// Removes every event, keeping the allocations.
    pub fn clear(&mut self) {
        self.x.clear();
        self.y.clear();
        self.t.clear();
        self.p.clear();
    }

    /// Keeps the first `n` events.
    pub fn truncate(&mut self, n: usize) {
        self.x.truncate(n);
        self.y.truncate(n);
        self.t.truncate(n);
        self.p.truncate(n);
    }

    /// Appends one event.
    #[inline]
    pub fn push(&mut self, t: i64, x: u16, y: u16, p: u8) {
        self.t.push(t);
        self.x.push(x);
        self.y.push(y);
        self.p.push(p);
    }

    /// Appends events `range` of `other`.
    pub fn extend_from(&mut self, other: &EventBatch, range: std::ops::Range<usize>) {
        self.t.extend_from_slice(&other.t[range.clone()]);
        self.x.extend_from_slice(&other.x[range.clone()]);
        self.y.extend_from_slice(&other.y[range.clone()]);
        self.p.extend_from_slice(&other.p[range]);
    }
}

/// Sensor size in pixels.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Geometry {
    /// Number of columns.
    pub width: u16,
    /// Number of rows.
    pub height: u16,
}

impl Geometry {
    /// Checks a claimed size against [`MAX_SENSOR_SIDE`].
    pub fn checked(width: u64, height: u64) -> Option<Geometry> {
        let max = MAX_SENSOR_SIDE as u64;
        (width > 0 && height > 0 && width <= max && height <= max).then_some(Geometry { width: width as u16, height: height as u16 })
    }

    /// Parses `WxH` (also `W,H` or `W H`).
    pub fn parse(s: &str) -> Option<Geometry> {
        let mut it = s.split(|c: char| c == 'x' || c == 'X' || c == ',' || c.is_whitespace()).filter(|s| !s.is_empty());
        let w = it.next()?.parse().ok()?;
        let h = it.next()?.parse().ok()?;
        if it.next().is_some() {
            return None;
        }
        Geometry::checked(w, h)
    }
}

impl fmt::Display for Geometry {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        write!(f, "{}x{}", self.width, self.height)
    }
}

/// Every file format evrecon reads.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Hash, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Format {
    /// Prophesee RAW, EVT 3.0 encoding.
    Evt3,
    /// Prophesee RAW, EVT 2.0 encoding.
    Evt2,
    /// Prophesee `.dat` (CD events).
    Dat,
    /// iniVation AEDAT 4.0.
    Aedat4,
    /// jAER AEDAT 2.0.
    Aedat2,
    /// DSEC `events.h5` (`/events/{x,y,p,t}`, `ms_to_idx`, `t_offset`).
    Dsec,
    /// MVSEC `*_data.hdf5` (`/davis/left/events`, N x 4).
    Mvsec,
    /// Monash / E2VID HDF5 (`/events/{xs,ys,ts,ps}`).
    Monash,
    /// Whitespace or comma separated text.
    Text,
    /// N-MNIST / N-Caltech101 40-bit `.bin`.
    Nmnist,
    /// NumPy `.npy` (structured or N x 4).
    Npy,
    /// NumPy `.npz` (1-D `x`, `y`, `t`, `p` members or one structured array).
    Npz,
}

impl Format {
    /// Every format, in the order `--format` lists them.
    pub const ALL: [Format; 12] = [
        Format::Evt3,
        Format::Evt2,
        Format::Dat,
        Format::Aedat4,
        Format::Aedat2,
        Format::Dsec,
        Format::Mvsec,
        Format::Monash,
        Format::Text,
        Format::Nmnist,
        Format::Npy,
        Format::Npz,
    ];

    /// The short name used on the command line and in reports.
    pub fn name(self) -> &'static str {
        match self {
            Format::Evt3 => "evt3",
            Format::Evt2 => "evt2",
            Format::Dat => "dat",
            Format::Aedat4 => "aedat4",
            Format::Aedat2 => "aedat2",
            Format::Dsec => "dsec",
            Format::Mvsec => "mvsec",
            Format::Monash => "monash",
            Format::Text => "text",
            Format::Nmnist => "nmnist",
            Format::Npy => "npy",
            Format::Npz => "npz",
        }
    }

    /// Parses a name as [`Format::name`] gives it.
    pub fn from_name(name: &str) -> Option<Format> {
        let lower = name.to_ascii_lowercase();
        let alias = match lower.as_str() {
            "raw" | "evt3.0" => "evt3",
            "evt2.0" => "evt2",
            "txt" | "csv" => "text",
            "bin" => "nmnist",
            "h5" | "hdf5" => "dsec",
            other => other,
        };
        Format::ALL.into_iter().find(|f| f.name() == alias)
    }
}

impl fmt::Display for Format {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(self.name())
    }
}

/// What went wrong while reading a recording. Every variant names the file.
#[derive(Debug, thiserror::Error)]
pub enum EventError {
    /// The file could not be opened or read.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// The operating-system error.
        source: std::io::Error,
    },
    /// The format could not be recognised.
    #[error("{path}: unknown event file format ({why}); pass --format with one of: {}", Format::ALL.map(|f| f.name()).join(", "))]
    UnknownFormat {
        /// The file.
        path: PathBuf,
        /// What was looked at.
        why: String,
    },
    /// The header is malformed or claims something impossible.
    #[error("{path}: bad {format} header: {why}")]
    BadHeader {
        /// The file.
        path: PathBuf,
        /// The format being read.
        format: Format,
        /// What is wrong.
        why: String,
    },
    /// The payload is malformed at a known place.
    #[error("{path}: corrupt {format} data at {location}: {why}")]
    Corrupt {
        /// The file.
        path: PathBuf,
        /// The format being read.
        format: Format,
        /// Byte offset, dataset, line or packet.
        location: String,
        /// What is wrong.
        why: String,
    },
    /// The file ends in the middle of a record.
    #[error("{path}: truncated {format} file: {why}")]
    Truncated {
        /// The file.
        path: PathBuf,
        /// The format being read.
        format: Format,
        /// Where and how.
        why: String,
    },
    /// Time went backwards by more than the tolerated jitter.
    #[error(
        "{path}: timestamps are not in time order: event {index} has t = {t_us} us after {previous_us} us \
         (a step back of {} us, more than the {tolerance_us} us tolerated); sort the file first",
        previous_us.saturating_sub(*t_us)
    )]
    NonMonotonic {
        /// The file.
        path: PathBuf,
        /// Index of the offending event in the stream.
        index: u64,
        /// Its time.
        t_us: i64,
        /// The largest time seen before it.
        previous_us: i64,
        /// The tolerated backward step.
        tolerance_us: i64,
    },
    /// Time jumps forward by more than any recording pauses: a corrupt timestamp (a flipped
    /// high bit reads as ~2^63 us), which would otherwise make every later stage run for as
    /// long as the jump, not as long as the data.
    #[error(
        "{path}: event {index} jumps forward in time by {:.1} s (t = {t_us} us after {previous_us} us; at most {:.0} s are accepted): the timestamp is corrupt; cut the file before it (--t-end), repair it, or pass --skip-gaps to skip the jump",
        (*t_us as f64 - *previous_us as f64) / 1e6,
        *max_gap_us as f64 / 1e6
    )]
    TimeJump {
        /// The file.
        path: PathBuf,
        /// Index of the offending event in the stream.
        index: u64,
        /// Its time.
        t_us: i64,
        /// The largest time seen before it.
        previous_us: i64,
        /// The largest forward step accepted.
        max_gap_us: i64,
    },
    /// A stretch without events longer than the windows accept ([`crate::repr::GapPolicy`]).
    #[error(
        "{path}: no events for {:.1} s (from t = {from_us} us to {to_us} us; at most {:.1} s are cut into empty windows): a paused recording or a corrupt timestamp; pass --skip-gaps to skip such stretches, --max-gap-s to allow longer ones, or --t-end to stop before it",
        (*to_us as f64 - *from_us as f64) / 1e6,
        *max_empty_us as f64 / 1e6
    )]
    Gap {
        /// The file.
        path: PathBuf,
        /// Start of the first window without events.
        from_us: i64,
        /// Time of the next event.
        to_us: i64,
        /// The longest stretch without events accepted.
        max_empty_us: i64,
    },
    /// The HDF5 layer refused the file.
    #[error("{path}: HDF5 {dataset}: {why}")]
    Hdf5 {
        /// The file.
        path: PathBuf,
        /// The dataset or group involved.
        dataset: String,
        /// What is wrong.
        why: String,
    },
}

impl EventError {
    /// Whether the user can fix it (exit code 2): a bad or missing file is theirs; a read
    /// that fails on a file that exists and may be read (a disk error) is not.
    pub fn is_user_error(&self) -> bool {
        match self {
            EventError::Io { source, .. } => matches!(source.kind(), std::io::ErrorKind::NotFound | std::io::ErrorKind::PermissionDenied),
            _ => true,
        }
    }
}

/// Result type of the events module.
pub type Result<T, E = EventError> = std::result::Result<T, E>;

/// Counters of what a decoder skipped.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize)]
pub struct DecodeStats {
    /// Events with coordinates outside the sensor geometry (dropped).
    pub outside_sensor: u64,
    /// Words or records the decoder could not interpret (skipped).
    pub corrupt_words: u64,
    /// Events decoded before the first time reference of the stream (dropped, as OpenEB does).
    pub before_first_time: u64,
    /// Events that went back in time within the tolerance (kept).
    pub out_of_order: u64,
    /// Other records skipped on purpose (triggers, IMU, vendor words, other streams).
    pub other_records: u64,
}

/// What a reader knows about the recording before decoding it.
#[derive(Clone, Debug)]
pub struct StreamInfo {
    /// The file.
    pub path: PathBuf,
    /// Its format.
    pub format: Format,
    /// Sensor size, when the file (or the user) says it.
    pub geometry: Option<Geometry>,
    /// Header key/values worth reporting (camera, serial, date, ...).
    pub metadata: Vec<(String, String)>,
}

/// How to open a recording.
#[derive(Clone, Debug)]
pub struct OpenOptions {
    /// Force a format instead of sniffing it.
    pub format: Option<Format>,
    /// Sensor size to use when the file has none, or to override it.
    pub geometry: Option<Geometry>,
    /// Options for text files.
    pub text: TextOptions,
    /// Events per batch at most; `None` takes the format's own size: 65,536 events, or an
    /// HDF5 reader's slice of 2^20 rows, which it then hands over without a copy.
    pub batch_events: Option<usize>,
    /// Backward time steps up to this many microseconds are kept and counted (EVT3 streams
    /// interleave slightly out-of-order TIME_LOW words); larger steps are an error.
    pub time_jitter_tolerance_us: i64,
    /// Forward steps in time larger than this (microseconds) between consecutive events are an
    /// error ([`EventError::TimeJump`]): no recording pauses for days, a corrupt timestamp does.
    pub max_forward_gap_us: i64,
    /// A file that ends inside a record or packet (a recording cut off mid-write) is an
    /// [`EventError::Truncated`]; otherwise the complete events before the cut are read and
    /// the cut is reported by [`EventStream::truncation`].
    pub strict: bool,
}

/// The default [`OpenOptions::max_forward_gap_us`]: 24 hours.
pub const DEFAULT_MAX_FORWARD_GAP_US: i64 = 24 * 3600 * 1_000_000;

impl Default for OpenOptions {
    fn default() -> Self {
        Self {
            format: None,
            geometry: None,
            text: TextOptions::default(),
            batch_events: None,
            time_jitter_tolerance_us: 1000,
            max_forward_gap_us: DEFAULT_MAX_FORWARD_GAP_US,
            strict: false,
        }
    }
}

/// A format decoder: fills batches until the file ends.
trait Decoder: Send {
    /// Appends up to `max` events to `out`; returns `Ok(false)` once the file is exhausted
    /// and nothing was appended.
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool>;

    /// Counters of skipped data so far.
    fn stats(&self) -> DecodeStats;

    /// The batch size this decoder works in, used when the caller asks for none.
    fn natural_batch(&self) -> usize {
        DEFAULT_BATCH_EVENTS
    }

    /// Moves near (at or before) the first event with `t >= t_us` if the format has an index;
    /// returns `Ok(false)` if it has none (the stream then scans forward).
    fn seek_index(&mut self, _t_us: i64) -> Result<bool> {
        Ok(false)
    }
}

/// Whether a batch needs nothing of the per-event pass: times non-decreasing from
/// `max_t` on, no step longer than `max_gap_us`, every pixel inside `w x h`. Written without
/// a running maximum or an early exit so that it vectorises (the per-event loop it replaces
/// was a tenth of reading a DSEC file); a batch it calls unclean goes through the exact pass.
fn batch_is_clean(batch: &EventBatch, max_t: i64, max_gap_us: i64, w: u16, h: u16) -> bool {
    use rayon::prelude::*;
    let t = &batch.t;
    if max_gap_us < 0 {
        return false;
    }
    // For b >= a the wrapping difference as u64 is the exact difference, however far apart.
    let gap = max_gap_us as u64;
    let step_bad = |a: i64, b: i64| (b < a) | (b.wrapping_sub(a) as u64 > gap);
    let first_ok = max_t == i64::MIN || !step_bad(max_t, t[0]);
    // Events `range` (and the step into its first one) are clean.
    let clean = |range: std::ops::Range<usize>| {
        let steps = range.start.max(1)..range.end;
        let steps_bad = t[steps.clone()].iter().zip(&t[steps.start - 1..steps.end - 1]).fold(false, |bad, (&b, &a)| bad | step_bad(a, b));
        let pixels_bad = batch.x[range.clone()].iter().zip(&batch.y[range]).fold(false, |bad, (&x, &y)| bad | (x >= w) | (y >= h));
        !steps_bad && !pixels_bad
    };
    // A batch of a million events (the HDF5 readers' slices) is checked on every thread:
    // alone, this pass kept one of two cores busy while the other waited for it.
    const PIECE: usize = 1 << 16;
    first_ok && (0..t.len().div_ceil(PIECE)).into_par_iter().all(|k| clean(k * PIECE..((k + 1) * PIECE).min(t.len())))
}

/// A decoded recording: its [`StreamInfo`] and its events, batch by batch, in time order.
pub struct EventStream {
    info: StreamInfo,
    decoder: Box<dyn Decoder>,
    batch_events: usize,
    tolerance_us: i64,
    max_gap_us: i64,
    max_t: i64,
    emitted: u64,
    outside_sensor: u64,
    out_of_order: u64,
    seek_to: Option<i64>,
    strict: bool,
    truncation: Option<String>,
}

impl fmt::Debug for EventStream {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.debug_struct("EventStream").field("info", &self.info).field("emitted", &self.emitted).finish()
    }
}

impl EventStream {
    /// The recording's format, geometry and header metadata.
    pub fn info(&self) -> &StreamInfo {
        &self.info
    }

    /// Everything the decoder skipped so far, plus the stream's own checks.
    pub fn stats(&self) -> DecodeStats {
        let mut s = self.decoder.stats();
        s.outside_sensor += self.outside_sensor;
        s.out_of_order += self.out_of_order;
        s
    }

    /// Number of events handed out so far.
    pub fn events_emitted(&self) -> u64 {
        self.emitted
    }

    /// Skips to the first event with `t >= t_us`: through the file's index where it has one
    /// (DSEC `ms_to_idx`, also backwards), otherwise by decoding forward. Returns whether an
    /// index was used.
    pub fn seek(&mut self, t_us: i64) -> Result<bool> {
        let indexed = self.decoder.seek_index(t_us)?;
        self.seek_to = Some(t_us);
        self.max_t = i64::MIN;
        Ok(indexed)
    }

    /// Where the file was cut off (a recording that ends inside a record or packet, as when
    /// the camera is unplugged mid-write), once the stream has reached the cut; `None` for a
    /// whole file. Only without [`OpenOptions::strict`]: with it, the cut is an error.
    pub fn truncation(&self) -> Option<&str> {
        self.truncation.as_deref()
    }

    /// Fills `out` (cleared first) with the next batch; returns `Ok(false)` at the end.
    pub fn next_batch(&mut self, out: &mut EventBatch) -> Result<bool> {
        out.clear();
        if self.truncation.is_some() {
            return Ok(false);
        }
        loop {
            match self.decoder.decode(out, self.batch_events) {
                Ok(true) => {}
                Ok(false) => return Ok(false),
                // The complete events before the cut (already in `out`) are the recording.
                Err(EventError::Truncated { why, .. }) if !self.strict => {
                    tracing::debug!(file = %self.info.path.display(), "the recording is cut off: {why}");
                    self.truncation = Some(why);
                    self.check_in_place(out)?;
                    return Ok(!out.is_empty());
                }
                Err(e) => return Err(e),
            }
            self.check_in_place(out)?;
            if !out.is_empty() {
                return Ok(true);
            }
        }
    }

    /// Reads the rest of the stream into one batch (for small files and tests).
    pub fn read_all(&mut self) -> Result<EventBatch> {
        let mut all = EventBatch::default();
        let mut batch = EventBatch::default();
        while self.next_batch(&mut batch)? {
            all.extend_from(&batch, 0..batch.len());
        }
        Ok(all)
    }

    /// Validates a decoded batch: time order within the jitter tolerance, coordinates inside
    /// the sensor, the pending seek. The common case (all fine) is one read-only pass; only
    /// batches with something to drop are compacted.
    fn check_in_place(&mut self, out: &mut EventBatch) -> Result<()> {
        let (w, h) = match self.info.geometry {
            Some(g) => (g.width, g.height),
            None => (u16::MAX, u16::MAX),
        };
        let n = out.len();
        if self.seek_to.is_none() && n > 0 && batch_is_clean(out, self.max_t, self.max_gap_us, w, h) {
            self.max_t = out.t[n - 1];
            self.emitted += n as u64;
            return Ok(());
        }
        let mut k = 0;
        for i in 0..n {
            let t = out.t[i];
            if let Some(start) = self.seek_to {
                if t < start {
                    continue;
                }
                self.seek_to = None;
            }
            if self.max_t != i64::MIN && t.saturating_sub(self.max_t) > self.max_gap_us {
                return Err(EventError::TimeJump {
                    path: self.info.path.clone(),
                    index: self.emitted + k as u64,
                    t_us: t,
                    previous_us: self.max_t,
                    max_gap_us: self.max_gap_us,
                });
            }
            if t < self.max_t {
                if self.max_t.saturating_sub(t) > self.tolerance_us {
                    return Err(EventError::NonMonotonic {
                        path: self.info.path.clone(),
                        index: self.emitted + k as u64,
                        t_us: t,
                        previous_us: self.max_t,
                        tolerance_us: self.tolerance_us,
                    });
                }
                self.out_of_order += 1;
            } else {
                self.max_t = t;
            }
            let (x, y, p) = (out.x[i], out.y[i], out.p[i]);
            if x >= w || y >= h {
                self.outside_sensor += 1;
                continue;
            }
            out.t[k] = t;
            out.x[k] = x;
            out.y[k] = y;
            out.p[k] = p;
            k += 1;
        }
        out.truncate(k);
        self.emitted += k as u64;
        Ok(())
    }
}

impl Iterator for EventStream {
    type Item = Result<EventBatch>;

    fn next(&mut self) -> Option<Self::Item> {
        let mut batch = EventBatch::with_capacity(self.batch_events);
        match self.next_batch(&mut batch) {
            Ok(true) => Some(Ok(batch)),
            Ok(false) => None,
            Err(e) => Some(Err(e)),
        }
    }
}

/// Opens a recording with default options.
pub fn open(path: impl AsRef<Path>) -> Result<EventStream> {
    open_with(path, &OpenOptions::default())
}

/// Opens a recording: sniffs (or takes) the format, reads the header, and returns the stream.
pub fn open_with(path: impl AsRef<Path>, options: &OpenOptions) -> Result<EventStream> {
    let path = path.as_ref().to_path_buf();
    let format = match options.format {
        Some(f) => f,
        None => detect_format(&path)?,
    };
    let (mut info, decoder): (StreamInfo, Box<dyn Decoder>) = match format {
        Format::Evt3 | Format::Evt2 => raw_header::open_raw(&path, format)?,
        Format::Dat => dat::open(&path)?,
        Format::Aedat4 => aedat4::open(&path)?,
        Format::Aedat2 => aedat2::open(&path)?,
        Format::Dsec | Format::Mvsec | Format::Monash => hdf5::open(&path, format)?,
        Format::Text => text::open(&path, &options.text)?,
        Format::Nmnist => nmnist::open(&path)?,
        Format::Npy => npy::open_npy(&path)?,
        Format::Npz => npy::open_npz(&path)?,
    };
    if let Some(g) = options.geometry {
        info.geometry = Some(g);
    }
    let batch_events = options.batch_events.unwrap_or_else(|| decoder.natural_batch()).max(1);
    Ok(EventStream {
        info,
        decoder,
        batch_events,
        tolerance_us: options.time_jitter_tolerance_us.max(0),
        max_gap_us: options.max_forward_gap_us.max(1),
        max_t: i64::MIN,
        emitted: 0,
        outside_sensor: 0,
        out_of_order: 0,
        seek_to: None,
        strict: options.strict,
        truncation: None,
    })
}

/// Recognises a file's format from its first bytes, then its extension.
pub fn detect_format(path: &Path) -> Result<Format> {
    let io = |source| EventError::Io { path: path.to_path_buf(), source };
    let mut head = Vec::with_capacity(4096);
    File::open(path).map_err(io)?.take(4096).read_to_end(&mut head).map_err(io)?;
    if head.is_empty() {
        return Err(EventError::UnknownFormat { path: path.to_path_buf(), why: "the file is empty".into() });
    }
    if head.starts_with(b"#!AER-DAT4") {
        return Ok(Format::Aedat4);
    }
    if head.starts_with(b"#!AER-DAT2") || head.starts_with(b"#!AER-DAT1") {
        return Ok(Format::Aedat2);
    }
    if head.starts_with(b"\x89HDF\r\n\x1a\n") {
        return hdf5::detect_layout(path);
    }
    if head.starts_with(b"\x93NUMPY") {
        return Ok(Format::Npy);
    }
    if head.starts_with(b"PK\x03\x04") {
        return Ok(Format::Npz);
    }
    if head.starts_with(b"%") {
        let text = String::from_utf8_lossy(&head).to_ascii_lowercase();
        if text.contains("evt 3.0") || text.contains("format evt3") || text.contains("evt=3.0") {
            return Ok(Format::Evt3);
        }
        if text.contains("evt 2.0") || text.contains("format evt2") || text.contains("evt=2.0") {
            return Ok(Format::Evt2);
        }
        if text.contains("% data file containing") || text.contains("% version") || text.contains("event2d") {
            return Ok(Format::Dat);
        }
        if text.contains("%geometry:") || text.contains("% geometry") {
            return Ok(Format::Text);
        }
    }
    let ext = path.extension().and_then(|e| e.to_str()).unwrap_or("").to_ascii_lowercase();
    match ext.as_str() {
        "dat" => return Ok(Format::Dat),
        "bin" => return Ok(Format::Nmnist),
        "aedat4" => return Ok(Format::Aedat4),
        "aedat" => return Ok(Format::Aedat2),
        "npy" => return Ok(Format::Npy),
        "npz" => return Ok(Format::Npz),
        "txt" | "csv" => return Ok(Format::Text),
        "raw" => {
            return Err(EventError::UnknownFormat { path: path.to_path_buf(), why: "a .raw file without an `% evt` header line".into() });
        }
        _ => {}
    }
    if text::looks_like_text(&head) {
        return Ok(Format::Text);
    }
    Err(EventError::UnknownFormat { path: path.to_path_buf(), why: format!("no known magic bytes and extension {:?}", ext) })
}

/// A buffered, offset-tracking reader of a file's payload shared by the binary decoders.
pub(crate) struct ChunkReader {
    file: File,
    path: PathBuf,
    buf: Vec<u8>,
    start: usize,
    end: usize,
    /// File offset of `buf[0]`.
    base_offset: u64,
    eof: bool,
}

impl ChunkReader {
    const CHUNK: usize = 1 << 20;

    pub(crate) fn new(file: File, path: &Path, offset: u64) -> Self {
        Self { file, path: path.to_path_buf(), buf: vec![0; Self::CHUNK], start: 0, end: 0, base_offset: offset, eof: false }
    }

    /// Unconsumed bytes currently buffered.
    pub(crate) fn available(&self) -> &[u8] {
        &self.buf[self.start..self.end]
    }

    /// File offset of the first unconsumed byte.
    pub(crate) fn offset(&self) -> u64 {
        self.base_offset + self.start as u64
    }

    pub(crate) fn consume(&mut self, n: usize) {
        self.start += n;
    }

    /// Refills so that at least `min` bytes are buffered if the file has them; returns how
    /// many are buffered.
    pub(crate) fn fill(&mut self, min: usize) -> Result<usize> {
        if self.end - self.start >= min || self.eof {
            return Ok(self.end - self.start);
        }
        if self.start > 0 {
            self.buf.copy_within(self.start..self.end, 0);
            self.base_offset += self.start as u64;
            self.end -= self.start;
            self.start = 0;
        }
        if self.buf.len() < min {
            self.buf.resize(min, 0);
        }
        while self.end < self.buf.len() {
            let n = self.file.read(&mut self.buf[self.end..]).map_err(|source| EventError::Io { path: self.path.clone(), source })?;
            if n == 0 {
                self.eof = true;
                break;
            }
            self.end += n;
        }
        Ok(self.end - self.start)
    }

    pub(crate) fn path(&self) -> &Path {
        &self.path
    }

    pub(crate) fn at_eof(&self) -> bool {
        self.eof && self.start == self.end
    }
}

pub(crate) fn io_error(path: &Path) -> impl Fn(std::io::Error) -> EventError + '_ {
    move |source| EventError::Io { path: path.to_path_buf(), source }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The vectorised check agrees with the per-event rule it replaced (running maximum,
    /// early exit) on batches with steps back, long jumps, extreme times and pixels outside.
    #[test]
    fn the_batch_check_agrees_with_the_per_event_rule() {
        let reference = |b: &EventBatch, mut max_t: i64, gap: i64, w: u16, h: u16| {
            (0..b.len()).all(|i| {
                let t = b.t[i];
                let jump = max_t != i64::MIN && t.saturating_sub(max_t) > gap;
                let ok = t >= max_t && !jump && b.x[i] < w && b.y[i] < h;
                max_t = max_t.max(t);
                ok
            })
        };
        let mut s = 99u64;
        let mut next = || {
            s = s.wrapping_mul(6364136223846793005).wrapping_add(1442695040888963407);
            s >> 33
        };
        let (mut clean, mut unclean) = (0, 0);
        for case in 0..4000 {
            let mut b = EventBatch::default();
            let mut t = [i64::MIN + 5, -1000, 0, i64::MAX - 40][case % 4];
            for _ in 0..1 + next() % 40 {
                t = match next() % 50 {
                    0 => t.saturating_sub(1),
                    1 => t.saturating_add(2_000),
                    2 => i64::MAX,
                    3 => i64::MIN,
                    _ => t.saturating_add((next() % 3) as i64),
                };
                b.push(t, (next() % 101) as u16, (next() % 81) as u16, 1);
            }
            let max_t = [i64::MIN, b.t[0].saturating_sub(1), b.t[0], b.t[0].saturating_add(1), i64::MIN + 1][case % 5];
            let gap = [1_000, 0, i64::MAX][case % 3];
            let want = reference(&b, max_t, gap, 100, 80);
            let fast = batch_is_clean(&b, max_t, gap, 100, 80);
            assert!(want || !fast, "case {case}: called clean, but is not: {b:?} from {max_t}");
            // Sent to the exact pass too, where the rule lets them through: a step of more than
            // i64::MAX without a gap limit, and a step from an event at i64::MIN (the rule's
            // "no event yet").
            if gap != i64::MAX && !b.t.contains(&i64::MIN) {
                assert_eq!(fast, want, "case {case}: {b:?} from {max_t}");
            }
            if want { clean += 1 } else { unclean += 1 }
        }
        assert!(clean > 500 && unclean > 500, "{clean} clean, {unclean} unclean cases");
        // Batches checked in pieces over the threads: a fault on either side of a piece's
        // first event, or anywhere in the last piece, is still found.
        let n = 3 * (1 << 16) + 17;
        let mut b = EventBatch::default();
        for i in 0..n {
            b.push(i as i64 / 3, (i % 100) as u16, (i % 80) as u16, 1);
        }
        assert!(batch_is_clean(&b, i64::MIN, 1_000, 100, 80));
        for at in [1 << 16, (1 << 16) - 1, (1 << 16) + 1, 2 << 16, n - 1] {
            let mut back = b.clone();
            back.t[at] -= 2;
            assert_eq!(batch_is_clean(&back, i64::MIN, 1_000, 100, 80), reference(&back, i64::MIN, 1_000, 100, 80), "step back at {at}");
            assert!(!batch_is_clean(&back, i64::MIN, 1_000, 100, 80), "step back at {at}");
            let mut outside = b.clone();
            outside.x[at] = 100;
            assert!(!batch_is_clean(&outside, i64::MIN, 1_000, 100, 80), "pixel outside at {at}");
        }
    }

    #[test]
    fn a_32_bit_clock_keeps_increasing_across_its_wrap() {
        let mut c = Clock32::default();
        let times: Vec<i64> = [10, u32::MAX - 5, 3, 9, 1 << 30].iter().map(|&r| c.unwrap(r)).collect();
        assert_eq!(times, vec![10, (u32::MAX - 5) as i64, (1 << 32) + 3, (1 << 32) + 9, (1 << 32) + (1 << 30)]);
        // A small step back (events out of order within a packet) is not a wrap.
        let mut c = Clock32::default();
        assert_eq!([1000, 990].map(|r| c.unwrap(r)), [1000, 990]);
    }

    /// The exit code follows this: a missing or unreadable file is the user's to fix, a read
    /// that fails on a file that is there is not, and a bad file always is.
    #[test]
    fn io_errors_are_the_users_only_when_the_file_is_missing_or_closed() {
        let io = |kind| EventError::Io { path: PathBuf::from("x.raw"), source: std::io::Error::from(kind) };
        assert!(io(std::io::ErrorKind::NotFound).is_user_error());
        assert!(io(std::io::ErrorKind::PermissionDenied).is_user_error());
        assert!(!io(std::io::ErrorKind::Other).is_user_error());
        assert!(EventError::UnknownFormat { path: PathBuf::from("x"), why: "no magic".into() }.is_user_error());
    }
}
