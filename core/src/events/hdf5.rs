//! HDF5 event layouts: DSEC (`/events/{x,y,p,t}` + `ms_to_idx` + `t_offset`, Blosc-compressed),
//! MVSEC (`/davis/left/events`, f64 N x 4: x, y, t s, p ±1) and Monash/E2VID
//! (`/events/{xs,ys,ts,ps}`). Read through the pure-Rust `hdf5-reader` crate (no libhdf5), with
//! Blosc registered as filter 32001; datasets are read in slices so memory stays bounded.

use std::path::{Path, PathBuf};

use hdf5_reader::datatype_api::H5Type;
use hdf5_reader::messages::datatype::Datatype;
use hdf5_reader::{ByteOrder, Dataset, Hdf5File, SliceInfo, SliceInfoElem};

use super::{DecodeStats, Decoder, EventBatch, EventError, Format, Geometry, Result, StreamInfo};

/// Blosc's registered HDF5 filter id.
const FILTER_BLOSC: u16 = 32001;

fn open_file(path: &Path) -> Result<Hdf5File> {
    let mut registry = hdf5_reader::FilterRegistry::new();
    registry.register(
        FILTER_BLOSC,
        Box::new(|filter, data, _es| {
            // hdf5-blosc's parameters: [revision, version, typesize, chunk bytes, ...].
            let chunk_bytes = filter.client_data.get(3).map(|&c| c as usize).filter(|&c| c > 0);
            super::blosc::decode(data, chunk_bytes).map_err(hdf5_reader::error::Error::FilterError)
        }),
    );
    let options = hdf5_reader::OpenOptions::default().with_filter_registry(registry);
    Hdf5File::open_with_options(path, options).map_err(|e| EventError::Hdf5 { path: path.to_path_buf(), dataset: "/".into(), why: e.to_string() })
}

fn has(file: &Hdf5File, name: &str) -> bool {
    file.dataset(name).is_ok()
}

/// Tells DSEC, MVSEC and Monash layouts apart by their dataset names.
pub(crate) fn detect_layout(path: &Path) -> Result<Format> {
    let file = open_file(path)?;
    if has(&file, "events/xs") && has(&file, "events/ts") {
        return Ok(Format::Monash);
    }
    if has(&file, "events/x") && has(&file, "events/t") {
        return Ok(Format::Dsec);
    }
    if has(&file, "davis/left/events") || has(&file, "davis/right/events") {
        return Ok(Format::Mvsec);
    }
    let members = file.root_group().and_then(|g| g.member_names()).map(|(g, d)| [g, d].concat()).unwrap_or_default();
    Err(EventError::UnknownFormat {
        path: path.to_path_buf(),
        why: format!("HDF5 file without a known event layout (DSEC /events/x, MVSEC /davis/left/events, Monash /events/xs); top level has {members:?}"),
    })
}

/// Any integer dataset element, widened to i64 (DSEC writers use u16/u32/u64/i64 freely; HDF5
/// booleans are 1-byte enums).
#[derive(Clone, Copy, Debug, Default)]
struct AnyInt(i64);

/// Any numeric dataset element as f64.
#[derive(Clone, Copy, Debug, Default)]
struct AnyFloat(f64);

fn le_bytes(bytes: &[u8], size: usize, order: ByteOrder) -> hdf5_reader::error::Result<[u8; 8]> {
    let src = bytes.get(..size).ok_or_else(|| hdf5_reader::error::Error::InvalidData(format!("expected {size} bytes, got {}", bytes.len())))?;
    let mut b = [0u8; 8];
    b[..size].copy_from_slice(src);
    if order == ByteOrder::BigEndian {
        b[..size].reverse();
    }
    Ok(b)
}

fn int_value(bytes: &[u8], dtype: &Datatype) -> hdf5_reader::error::Result<Option<i64>> {
    Ok(match dtype {
        Datatype::FixedPoint { size, signed, byte_order } if *size as usize <= 8 => {
            let size = *size as usize;
            let b = le_bytes(bytes, size, *byte_order)?;
            let raw = u64::from_le_bytes(b);
            Some(if *signed && size < 8 {
                let shift = 64 - 8 * size as u32;
                ((raw << shift) as i64) >> shift
            } else {
                raw as i64
            })
        }
        Datatype::Enum { base, .. } => int_value(bytes, base)?,
        _ => None,
    })
}

fn float_value(bytes: &[u8], dtype: &Datatype) -> hdf5_reader::error::Result<Option<f64>> {
    Ok(match dtype {
        Datatype::FloatingPoint { size: 4, byte_order } => {
            let b = le_bytes(bytes, 4, *byte_order)?;
            Some(f32::from_le_bytes([b[0], b[1], b[2], b[3]]) as f64)
        }
        Datatype::FloatingPoint { size: 8, byte_order } => Some(f64::from_le_bytes(le_bytes(bytes, 8, *byte_order)?)),
        other => int_value(bytes, other)?.map(|v| v as f64),
    })
}

fn mismatch(expected: &str, dtype: &Datatype) -> hdf5_reader::error::Error {
    hdf5_reader::error::Error::TypeMismatch { expected: expected.into(), actual: format!("{dtype:?}") }
}

fn dtype_size(dtype: &Datatype) -> usize {
    match dtype {
        Datatype::FixedPoint { size, .. } | Datatype::FloatingPoint { size, .. } => *size as usize,
        Datatype::Enum { base, .. } => dtype_size(base),
        _ => 0,
    }
}

/// Integers, floats and enums over them, of at most 8 bytes: what an event column can hold. The
/// mvsec fuzzer found a file whose column was a 1.9 GB fixed-length string, which the reader
/// allocated for every row (155 GB) before any conversion could fail.
fn is_number(dtype: &Datatype) -> bool {
    match dtype {
        Datatype::FixedPoint { size, .. } => (1..=8).contains(size),
        Datatype::FloatingPoint { size, .. } => matches!(size, 4 | 8),
        Datatype::Enum { base, .. } => is_number(base),
        _ => false,
    }
}

impl H5Type for AnyInt {
    fn hdf5_type() -> Datatype {
        i64::hdf5_type()
    }
    fn from_bytes(bytes: &[u8], dtype: &Datatype) -> hdf5_reader::error::Result<Self> {
        int_value(bytes, dtype)?.map(AnyInt).ok_or_else(|| mismatch("an integer", dtype))
    }
    fn element_size(dtype: &Datatype) -> usize {
        dtype_size(dtype)
    }
}

impl H5Type for AnyFloat {
    fn hdf5_type() -> Datatype {
        f64::hdf5_type()
    }
    fn from_bytes(bytes: &[u8], dtype: &Datatype) -> hdf5_reader::error::Result<Self> {
        float_value(bytes, dtype)?.map(AnyFloat).ok_or_else(|| mismatch("a number", dtype))
    }
    fn element_size(dtype: &Datatype) -> usize {
        dtype_size(dtype)
    }
}

/// Rows read per slice.
const SLICE_ROWS: u64 = 1 << 20;

/// An integer column as stored (the widths DSEC uses kept, so that x, y and p need no
/// conversion), or widened to i64.
enum Ints {
    U8(Vec<u8>),
    U16(Vec<u16>),
    U32(Vec<u32>),
    I64(Vec<i64>),
}

impl Ints {
    fn len(&self) -> usize {
        match self {
            Ints::U8(v) => v.len(),
            Ints::U16(v) => v.len(),
            Ints::U32(v) => v.len(),
            Ints::I64(v) => v.len(),
        }
    }

    fn get(&self, i: usize) -> i64 {
        match self {
            Ints::U8(v) => v[i] as i64,
            Ints::U16(v) => v[i] as i64,
            Ints::U32(v) => v[i] as i64,
            Ints::I64(v) => v[i],
        }
    }
}

/// One event column: a 1-D dataset, or column `col` of an N x 4 dataset.
struct Column {
    dataset: Dataset,
    name: String,
    col: Option<u64>,
}

impl Column {
    fn read_int(&self, path: &Path, start: u64, end: u64) -> Result<Vec<i64>> {
        match self.read_ints(path, start, end)? {
            Ints::U8(v) => Ok(v.into_iter().map(i64::from).collect()),
            Ints::U16(v) => Ok(v.into_iter().map(i64::from).collect()),
            Ints::U32(v) => Ok(v.into_iter().map(i64::from).collect()),
            Ints::I64(v) => Ok(v),
        }
    }

    /// Rows `start..end` of an integer column. Native little-endian integers (every DSEC /
    /// Monash file) go through the reader's native copy, one memcpy per chunk with the chunks
    /// decompressed in parallel, and keep their width; other integer types are read element
    /// by element (5x slower).
    fn read_ints(&self, path: &Path, start: u64, end: u64) -> Result<Ints> {
        let sel = self.selection(start, end);
        macro_rules! native {
            ($t:ty) => {{
                let arr = self.dataset.read_slice_parallel::<$t>(&sel).map_err(|e| self.err(path, e))?;
                let (vec, offset) = arr.into_raw_vec_and_offset();
                debug_assert!(offset.unwrap_or(0) == 0);
                vec
            }};
        }
        if let Datatype::FixedPoint { size, signed, byte_order: ByteOrder::LittleEndian } = self.dataset.dtype()
            && self.col.is_none()
        {
            let widen = |v: Vec<i64>| Ints::I64(v);
            match (size, signed) {
                (1, false) => return Ok(Ints::U8(native!(u8))),
                (2, false) => return Ok(Ints::U16(native!(u16))),
                (4, false) => return Ok(Ints::U32(native!(u32))),
                (8, false) => return Ok(widen(native!(u64).into_iter().map(|v| v as i64).collect())),
                (1, true) => return Ok(widen(native!(i8).into_iter().map(i64::from).collect())),
                (2, true) => return Ok(widen(native!(i16).into_iter().map(i64::from).collect())),
                (4, true) => return Ok(widen(native!(i32).into_iter().map(i64::from).collect())),
                (8, true) => return Ok(Ints::I64(native!(i64))),
                _ => {}
            }
        }
        let arr = self.dataset.read_slice::<AnyInt>(&sel).map_err(|e| self.err(path, e))?;
        Ok(Ints::I64(arr.iter().map(|v| v.0).collect()))
    }

    fn read_float(&self, path: &Path, start: u64, end: u64) -> Result<Vec<f64>> {
        let sel = self.selection(start, end);
        let arr = self.dataset.read_slice::<AnyFloat>(&sel).map_err(|e| self.err(path, e))?;
        Ok(arr.iter().map(|v| v.0).collect())
    }

    fn is_float(&self) -> bool {
        matches!(self.dataset.dtype(), Datatype::FloatingPoint { .. })
    }

    fn selection(&self, start: u64, end: u64) -> SliceInfo {
        let mut selections = vec![SliceInfoElem::Slice { start, end, step: 1 }];
        if let Some(c) = self.col {
            selections.push(SliceInfoElem::Index(c));
        }
        SliceInfo { selections }
    }

    fn err(&self, path: &Path, e: hdf5_reader::error::Error) -> EventError {
        let why = e.to_string();
        let hint = if why.contains("32001") || why.to_ascii_lowercase().contains("filter") {
            " (the dataset's compression filter is not available; evrecon decodes Blosc with lz4 or zstd)"
        } else {
            ""
        };
        EventError::Hdf5 { path: path.to_path_buf(), dataset: self.name.clone(), why: format!("{why}{hint}") }
    }
}

struct Hdf5Decoder {
    path: PathBuf,
    format: Format,
    /// t, x, y, p.
    cols: [Column; 4],
    len: u64,
    pos: u64,
    /// Added to every time value (DSEC `t_offset`), in microseconds.
    t_offset: i64,
    /// Time column in seconds (float) rather than microseconds.
    t_seconds: bool,
    /// DSEC `ms_to_idx`, for seeking (small: 8 bytes per millisecond of recording).
    ms_to_idx: Option<Vec<i64>>,
    stats: DecodeStats,
    /// The slice read last, and how much of it has been handed out.
    buffered: EventBatch,
    buffered_pos: usize,
    /// Rows the dataspace claims beyond `len` that have no storage behind them (a file cut
    /// off mid-write, or a corrupt dataspace): reported as a cut once the stored rows are read.
    rows_without_storage: u64,
}

pub(crate) fn open(path: &Path, format: Format) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let file = open_file(path)?;
    let dataset = |name: &str| -> Result<Dataset> {
        let ds = file.dataset(name).map_err(|e| EventError::Hdf5 { path: path.to_path_buf(), dataset: name.into(), why: e.to_string() })?;
        check_dataspace(&ds).map_err(|why| EventError::Hdf5 { path: path.to_path_buf(), dataset: name.into(), why })?;
        Ok(ds)
    };
    let mut metadata = Vec::new();
    let geometry;
    let mut t_offset = 0i64;
    let mut ms_to_idx = None;
    let cols: [Column; 4] = match format {
        Format::Dsec => {
            let c = |n: &str| -> Result<Column> { Ok(Column { dataset: dataset(n)?, name: format!("/{n}"), col: None }) };
            let cols = [c("events/t")?, c("events/x")?, c("events/y")?, c("events/p")?];
            if let Ok(ds) = file.dataset("t_offset") {
                let v =
                    ds.read_array::<AnyInt>().map_err(|e| EventError::Hdf5 { path: path.to_path_buf(), dataset: "/t_offset".into(), why: e.to_string() })?;
                t_offset = v.iter().next().map(|v| v.0).unwrap_or(0);
                metadata.push(("t_offset".to_string(), t_offset.to_string()));
            }
            if let Ok(ds) = file.dataset("ms_to_idx") {
                let n = ds.shape().first().copied().unwrap_or(0);
                // 8 bytes a millisecond: a 1-hour recording is 29 MB, fine to hold.
                if n <= 1 << 24 {
                    let v = ds.read_array::<AnyInt>().map_err(|e| EventError::Hdf5 {
                        path: path.to_path_buf(),
                        dataset: "/ms_to_idx".into(),
                        why: e.to_string(),
                    })?;
                    ms_to_idx = Some(v.iter().map(|v| v.0).collect());
                }
            }
            // Our simulator writes the sensor size as Monash's `sensor_resolution` [H, W];
            // DSEC files have none and are all 640x480.
            match sensor_resolution(&file) {
                Some(g) => {
                    geometry = Some(g);
                    metadata.push(("geometry_source".into(), "sensor_resolution attribute".into()));
                }
                None => {
                    geometry = Some(Geometry { width: 640, height: 480 });
                    metadata.push(("geometry_source".into(), "DSEC Prophesee Gen3.1 sensor (640x480)".into()));
                }
            }
            cols
        }
        Format::Mvsec => {
            let name = if has(&file, "davis/left/events") { "davis/left/events" } else { "davis/right/events" };
            let ds = dataset(name)?;
            if ds.shape().len() != 2 || ds.shape()[1] < 4 {
                return Err(EventError::Hdf5 {
                    path: path.to_path_buf(),
                    dataset: format!("/{name}"),
                    why: format!("shape {:?}, expected [N, 4] (x, y, t, p)", ds.shape()),
                });
            }
            let c = |k: u64| Column { dataset: ds.clone(), name: format!("/{name}[:, {k}]"), col: Some(k) };
            geometry = Some(Geometry { width: 346, height: 260 });
            metadata.push(("camera".into(), name.to_string()));
            [c(2), c(0), c(1), c(3)]
        }
        Format::Monash => {
            let c = |n: &str| -> Result<Column> { Ok(Column { dataset: dataset(n)?, name: format!("/{n}"), col: None }) };
            geometry = sensor_resolution(&file);
            [c("events/ts")?, c("events/xs")?, c("events/ys")?, c("events/ps")?]
        }
        _ => unreachable!("hdf5::open called for {format}"),
    };
    let claimed = check_columns(path, &cols)?;
    let len = rows_with_storage(path, &cols, claimed)?;
    let t_seconds = cols[0].is_float();
    metadata.push(("events".into(), len.to_string()));
    if len < claimed {
        metadata.push(("rows_without_storage".into(), (claimed - len).to_string()));
    }
    let info = StreamInfo { path: path.to_path_buf(), format, geometry, metadata };
    Ok((
        info,
        Box::new(Hdf5Decoder {
            path: path.to_path_buf(),
            format,
            cols,
            len,
            pos: 0,
            t_offset,
            t_seconds,
            ms_to_idx,
            stats: DecodeStats::default(),
            buffered: EventBatch::default(),
            buffered_pos: 0,
            rows_without_storage: claimed - len,
        }),
    ))
}

/// The rows of the four event columns, checked to be numbers and of one length.
fn check_columns(path: &Path, cols: &[Column; 4]) -> Result<u64> {
    for c in cols {
        if !is_number(c.dataset.dtype()) {
            return Err(EventError::Hdf5 {
                path: path.to_path_buf(),
                dataset: c.name.clone(),
                why: format!("elements of type {:?}: event columns hold integers or floating-point numbers of at most 8 bytes", c.dataset.dtype()),
            });
        }
    }
    let claimed = cols[0].dataset.shape().first().copied().unwrap_or(0);
    for c in &cols[1..] {
        let n = c.dataset.shape().first().copied().unwrap_or(0);
        if n != claimed {
            return Err(EventError::Hdf5 { path: path.to_path_buf(), dataset: c.name.clone(), why: format!("{n} rows but {} has {claimed}", cols[0].name) });
        }
    }
    Ok(claimed)
}

/// Stored bytes may stand for this many times their size in rows before the chunks are
/// counted: real event data compresses a few times (the shared DSEC-layout file, Blosc zstd:
/// 4.5x), so only a file that claims far more than it holds pays for the count.
const MAX_PLAIN_COMPRESSION: u64 = 64;

/// The rows of the event columns that have storage behind them, `claimed` for every file
/// that could hold its rows. HDF5 reads chunks that were never written as fill values, so a
/// dataspace claiming 10 million rows in an 8 KB file (the mvsec fuzzer's second time-out)
/// would otherwise be decoded as millions of phantom events before any check saw them; the
/// work has to be bounded by the file, not by its header.
fn rows_with_storage(path: &Path, cols: &[Column; 4], claimed: u64) -> Result<u64> {
    let file_bytes = std::fs::metadata(path).map(|m| m.len()).unwrap_or(u64::MAX);
    let mut datasets: Vec<&Column> = Vec::new();
    for c in cols {
        if !datasets.iter().any(|d| d.dataset.address() == c.dataset.address()) {
            datasets.push(c);
        }
    }
    let row_bytes: u64 = datasets
        .iter()
        .map(|c| c.dataset.shape().iter().skip(1).product::<u64>().saturating_mul(dtype_size(c.dataset.dtype()).max(1) as u64))
        .fold(0u64, u64::saturating_add);
    if claimed.saturating_mul(row_bytes) <= file_bytes.saturating_mul(MAX_PLAIN_COMPRESSION) {
        return Ok(claimed);
    }
    let mut rows = claimed;
    for c in datasets {
        let hdf5_error = |why: String| EventError::Hdf5 { path: path.to_path_buf(), dataset: c.name.clone(), why };
        let Some(chunk) = c.dataset.chunks() else {
            return Err(hdf5_error(format!(
                "{claimed} rows of {row_bytes} bytes stored uncompressed do not fit a file of {file_bytes} bytes: the dataspace is corrupt"
            )));
        };
        let chunk_rows = chunk.first().copied().unwrap_or(1).max(1) as u64;
        let mut starts = Vec::new();
        for stored in c.dataset.iter_chunks().map_err(|e| hdf5_error(e.to_string()))? {
            let stored = stored.map_err(|e| hdf5_error(e.to_string()))?;
            if let [first, rest @ ..] = stored.offsets()
                && rest.iter().all(|&o| o == 0)
            {
                starts.push(*first);
            }
        }
        starts.sort_unstable();
        starts.dedup();
        let mut prefix = 0;
        for s in starts {
            if s != prefix {
                break;
            }
            prefix = (s + chunk_rows).min(claimed);
        }
        rows = rows.min(prefix);
    }
    Ok(rows)
}

impl Decoder for Hdf5Decoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        // Slices of SLICE_ROWS rows (16 DSEC chunks a column, decompressed in parallel),
        // handed out `max` events at a time.
        if self.buffered_pos >= self.buffered.len() {
            self.buffered.clear();
            self.buffered_pos = 0;
            if !self.fill()? {
                return Ok(false);
            }
        }
        if self.buffered_pos == 0 && out.is_empty() && self.buffered.len() <= max {
            // The whole slice fits the batch: hand it over (the batch's emptied buffers come
            // back for the next slice) instead of copying 13 bytes an event.
            std::mem::swap(out, &mut self.buffered);
            return Ok(true);
        }
        let end = (self.buffered_pos + max.max(1)).min(self.buffered.len());
        out.extend_from(&self.buffered, self.buffered_pos..end);
        self.buffered_pos = end;
        Ok(true)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }

    fn natural_batch(&self) -> usize {
        SLICE_ROWS as usize
    }

    /// DSEC: `ms_to_idx[ms]` is the first event with `t >= ms * 1000` (file clock), so seeking
    /// needs one index lookup and a short forward scan of at most a millisecond.
    fn seek_index(&mut self, t_us: i64) -> Result<bool> {
        let Some(idx) = &self.ms_to_idx else { return Ok(false) };
        let rel = t_us - self.t_offset;
        let ms = rel.div_euclid(1000).max(0) as usize;
        self.pos = match idx.get(ms) {
            Some(&i) => (i.max(0) as u64).min(self.len),
            None => self.len,
        };
        self.buffered.clear();
        self.buffered_pos = 0;
        Ok(true)
    }
}

impl Hdf5Decoder {
    /// Reads the next slice of rows into `self.buffered`; `false` at the end.
    fn fill(&mut self) -> Result<bool> {
        let out = &mut self.buffered;
        if self.pos >= self.len {
            if self.rows_without_storage > 0 {
                let missing = std::mem::take(&mut self.rows_without_storage);
                return Err(EventError::Truncated {
                    path: self.path.clone(),
                    format: self.format,
                    why: format!(
                        "the events' dataspace claims {} rows but only the first {} have storage in the file (cut off mid-write?); the {missing} rows after them were not read",
                        self.len + missing,
                        self.len
                    ),
                });
            }
            return Ok(false);
        }
        let end = (self.pos + SLICE_ROWS).min(self.len);
        let (start, path) = (self.pos, self.path.clone());
        let n = (end - start) as usize;
        let corrupt = |why: &str| EventError::Corrupt { path: path.clone(), format: self.format, location: format!("rows {start}..{end}"), why: why.into() };
        if !self.t_seconds && self.cols.iter().all(|c| !c.is_float()) {
            self.fill_integer_columns(start, end)?;
            self.pos = end;
            return Ok(true);
        }
        let t: Vec<i64> = if self.t_seconds {
            self.cols[0].read_float(&path, start, end)?.into_iter().map(|s| (s * 1e6).round() as i64).collect()
        } else {
            self.cols[0].read_int(&path, start, end)?
        };
        let read_coord = |c: &Column| -> Result<Vec<i64>> {
            if c.is_float() { Ok(c.read_float(&path, start, end)?.into_iter().map(|v| v as i64).collect()) } else { c.read_int(&path, start, end) }
        };
        let x = read_coord(&self.cols[1])?;
        let y = read_coord(&self.cols[2])?;
        let p: Vec<u8> = if self.cols[3].is_float() {
            self.cols[3].read_float(&path, start, end)?.into_iter().map(|v| (v > 0.0) as u8).collect()
        } else {
            self.cols[3].read_int(&path, start, end)?.into_iter().map(|v| (v > 0) as u8).collect()
        };
        if t.len() != n || x.len() != n || y.len() != n || p.len() != n {
            return Err(corrupt("columns returned different lengths"));
        }
        for i in 0..n {
            let (xi, yi) = (x[i], y[i]);
            if !(0..u16::MAX as i64).contains(&xi) || !(0..u16::MAX as i64).contains(&yi) {
                self.stats.outside_sensor += 1;
                continue;
            }
            out.push(t[i] + self.t_offset, xi as u16, yi as u16, p[i]);
        }
        self.pos = end;
        Ok(true)
    }

    /// [`Hdf5Decoder::fill`] for integer columns (DSEC, Monash): rows `start..end`, the four
    /// columns read side by side, each column's conversion done on the thread that read it (on
    /// two cores the conversion, done after the reads, ran on one while the other waited).
    fn fill_integer_columns(&mut self, start: u64, end: u64) -> Result<()> {
        let out = &mut self.buffered;
        let path = &self.path;
        let n = (end - start) as usize;
        debug_assert!(out.is_empty(), "a slice is read into an empty batch");
        let [ct, cx, cy, cp] = &self.cols;
        let offset = self.t_offset;
        let (mut t_out, mut p_out) = (std::mem::take(&mut out.t), std::mem::take(&mut out.p));
        t_out.clear();
        p_out.clear();
        // A coordinate column, and whether it is u16 without the out-of-range 65535.
        let coords = |c: &Column| -> Result<(Ints, bool)> {
            let v = c.read_ints(path, start, end)?;
            let plain = matches!(&v, Ints::U16(v) if !v.contains(&u16::MAX));
            Ok((v, plain))
        };
        let ((t, x), (y, p)) = rayon::join(
            || {
                rayon::join(
                    || -> Result<usize> {
                        match ct.read_ints(path, start, end)? {
                            Ints::U32(t) => t_out.extend(t.iter().map(|v| *v as i64 + offset)),
                            Ints::I64(t) => t_out.extend(t.iter().map(|v| v.saturating_add(offset))),
                            other => t_out.extend((0..other.len()).map(|i| other.get(i).saturating_add(offset))),
                        }
                        Ok(t_out.len())
                    },
                    || coords(cx),
                )
            },
            || {
                rayon::join(
                    || coords(cy),
                    || -> Result<usize> {
                        match cp.read_ints(path, start, end)? {
                            Ints::U8(p) => p_out.extend(p.iter().map(|v| (*v > 0) as u8)),
                            other => p_out.extend((0..other.len()).map(|i| (other.get(i) > 0) as u8)),
                        }
                        Ok(p_out.len())
                    },
                )
            },
        );
        let (t_len, (x, x_plain), (y, y_plain), p_len) = (t?, x?, y?, p?);
        if t_len != n || x.len() != n || y.len() != n || p_len != n {
            return Err(EventError::Corrupt {
                path: path.clone(),
                format: self.format,
                location: format!("rows {start}..{end}"),
                why: "columns returned different lengths".into(),
            });
        }
        match (x, y) {
            (Ints::U16(x), Ints::U16(y)) if x_plain && y_plain => {
                // The common case, without a branch per event; x and y handed over as read.
                out.t = t_out;
                out.x = x;
                out.y = y;
                out.p = p_out;
            }
            (x, y) => {
                for i in 0..n {
                    let (xi, yi) = (x.get(i), y.get(i));
                    if !(0..u16::MAX as i64).contains(&xi) || !(0..u16::MAX as i64).contains(&yi) {
                        self.stats.outside_sensor += 1;
                        continue;
                    }
                    out.push(t_out[i], xi as u16, yi as u16, p_out[i]);
                }
            }
        }
        Ok(())
    }
}

/// A dataspace whose size exceeds its own maximum is corrupt (libhdf5 refuses to open it); the
/// fuzzer found one claiming 2^31 rows in an 8 KB file, whose phantom rows were decoded as fill
/// values before the stream's checks could stop it.
fn check_dataspace(ds: &Dataset) -> std::result::Result<(), String> {
    let Some(max) = ds.max_dims() else { return Ok(()) };
    let shape = ds.shape();
    if max.len() != shape.len() {
        return Err(format!("dataspace of rank {} has {} maximum dimensions: the file is corrupt", shape.len(), max.len()));
    }
    match shape.iter().zip(max).position(|(&n, &m)| m != u64::MAX && n > m) {
        Some(k) => Err(format!("dimension {k} has size {} but its maximum is {}: the file is corrupt", shape[k], max[k])),
        None => Ok(()),
    }
}

/// The root attribute `sensor_resolution` = [height, width], when present and sane.
fn sensor_resolution(file: &hdf5_reader::Hdf5File) -> Option<Geometry> {
    let root = file.root_group().ok()?;
    let attr = root.attribute("sensor_resolution").ok()?;
    let v = attr.read_1d::<i64>().or_else(|_| attr.read_1d::<i32>().map(|v| v.into_iter().map(i64::from).collect())).ok()?;
    match v[..] {
        [h, w] => Geometry::checked(w.max(0) as u64, h.max(0) as u64),
        _ => None,
    }
}

#[cfg(all(test, feature = "hdf5-write"))]
mod tests {
    use super::SLICE_ROWS;
    use crate::events::{DsecWriter, EventBatch, open};

    /// Events `0..n` of a made-up recording: a pixel, a time and a polarity from the index.
    fn event(i: u64) -> (i64, u16, u16, u8) {
        (1_000 + (i / 3) as i64, (i * 7 % 640) as u16, (i * 13 % 480) as u16, (i % 2) as u8)
    }

    /// A file of several read slices (2^20 rows, the shared recordings have fewer) comes back
    /// event for event, also after seeking back through `ms_to_idx` into the middle of one.
    #[test]
    fn every_slice_comes_back_in_order_and_after_a_seek() {
        let n = 2 * SLICE_ROWS + 12_345;
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("events.h5");
        let mut w = DsecWriter::create(&path, 640, 480).unwrap();
        let mut batch = EventBatch::default();
        for i in 0..n {
            let (t, x, y, p) = event(i);
            batch.push(t, x, y, p);
            if batch.len() == 100_000 {
                w.write_batch(&batch).unwrap();
                batch.clear();
            }
        }
        w.write_batch(&batch).unwrap();
        w.finish().unwrap();
        let check_from = |stream: &mut crate::events::EventStream, first: u64| {
            let (mut i, mut got) = (first, EventBatch::default());
            while stream.next_batch(&mut got).unwrap() {
                for k in 0..got.len() {
                    assert_eq!((got.t[k], got.x[k], got.y[k], got.p[k]), event(i), "event {i}");
                    i += 1;
                }
            }
            assert_eq!(i, n, "events read");
        };
        let mut stream = open(&path).unwrap();
        check_from(&mut stream, 0);
        // Back to the first event at 1,000 + 400,000 us, through the index, mid-slice.
        assert!(stream.seek(401_000).unwrap());
        check_from(&mut stream, 1_200_000);
    }
}
