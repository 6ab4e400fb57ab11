//! NumPy `.npy` and `.npz` event arrays: structured arrays (fields matched by name, padding
//! and alignment honoured), plain `[N, 4]` tables, and `.npz` archives of 1-D `x`, `y`, `t`,
//! `p` members (EventScape) — all streamed record by record.
//!
//! The header is a Python dict literal; it is parsed here by hand because the npy crates
//! (`npyz`, `ndarray-npy`) need the record type at compile time, while event files come with
//! any field order, widths and padding.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufReader, Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::{DecodeStats, Decoder, EventBatch, EventError, Format, Result, StreamInfo, io_error};

const MAX_HEADER: usize = 1 << 20;

/// A scalar numpy type.
#[derive(Clone, Copy, Debug, PartialEq)]
enum Scalar {
    Bool,
    Int { size: usize, signed: bool, big_endian: bool },
    Float { size: usize, big_endian: bool },
}

impl Scalar {
    fn parse(code: &str) -> Option<Scalar> {
        let (order, rest) = match code.as_bytes().first()? {
            b'<' | b'|' | b'=' => (false, &code[1..]),
            b'>' => (true, &code[1..]),
            _ => (false, code),
        };
        let kind = rest.chars().next()?;
        // A mangled header may hold a multi-byte character here: slice after it, not after
        // its first byte.
        let size: usize = rest[kind.len_utf8()..].parse().ok()?;
        Some(match (kind, size) {
            ('b', 1) | ('?', 1) => Scalar::Bool,
            ('i', 1 | 2 | 4 | 8) => Scalar::Int { size, signed: true, big_endian: order },
            ('u', 1 | 2 | 4 | 8) => Scalar::Int { size, signed: false, big_endian: order },
            ('f', 4 | 8) => Scalar::Float { size, big_endian: order },
            _ => return None,
        })
    }

    fn size(self) -> usize {
        match self {
            Scalar::Bool => 1,
            Scalar::Int { size, .. } | Scalar::Float { size, .. } => size,
        }
    }

    fn is_float(self) -> bool {
        matches!(self, Scalar::Float { .. })
    }

    /// Reads the value at `b` (which holds at least `size` bytes) as f64 and as exact i64.
    #[inline]
    fn read(self, b: &[u8]) -> (i64, f64) {
        let mut buf = [0u8; 8];
        let n = self.size();
        buf[..n].copy_from_slice(&b[..n]);
        let big = match self {
            Scalar::Int { big_endian, .. } | Scalar::Float { big_endian, .. } => big_endian,
            Scalar::Bool => false,
        };
        if big {
            buf[..n].reverse();
        }
        match self {
            Scalar::Bool => ((buf[0] != 0) as i64, (buf[0] != 0) as i64 as f64),
            Scalar::Int { size, signed, .. } => {
                let v = if signed {
                    let shift = 64 - 8 * size as u32;
                    ((u64::from_le_bytes(buf) << shift) as i64) >> shift
                } else {
                    u64::from_le_bytes(buf) as i64
                };
                (v, v as f64)
            }
            Scalar::Float { size: 4, .. } => {
                let v = f32::from_le_bytes([buf[0], buf[1], buf[2], buf[3]]) as f64;
                (v as i64, v)
            }
            Scalar::Float { .. } => {
                let v = f64::from_le_bytes(buf);
                (v as i64, v)
            }
        }
    }
}

/// A parsed `.npy` header.
#[derive(Debug)]
struct NpyHeader {
    /// Named fields with their byte offset, for structured arrays.
    fields: Vec<(String, usize, Scalar)>,
    /// Element type of a plain array.
    scalar: Option<Scalar>,
    itemsize: usize,
    shape: Vec<u64>,
    /// Offset of the data from the start of the member.
    data_offset: u64,
}

/// A tiny Python-literal value (what npy headers contain).
#[derive(Clone, Debug)]
enum Py {
    Str(String),
    Int(i64),
    Bool(bool),
    List(Vec<Py>),
    Dict(BTreeMap<String, Py>),
}

struct PyParser<'a> {
    s: &'a [u8],
    i: usize,
}

impl PyParser<'_> {
    fn ws(&mut self) {
        while self.i < self.s.len() && self.s[self.i].is_ascii_whitespace() {
            self.i += 1;
        }
    }

    fn value(&mut self, depth: usize) -> Option<Py> {
        if depth > 16 {
            return None;
        }
        self.ws();
        let c = *self.s.get(self.i)?;
        match c {
            b'\'' | b'"' => {
                let start = self.i + 1;
                let end = start + self.s[start..].iter().position(|&b| b == c)?;
                self.i = end + 1;
                Some(Py::Str(String::from_utf8_lossy(&self.s[start..end]).into_owned()))
            }
            b'(' | b'[' => {
                let close = if c == b'(' { b')' } else { b']' };
                self.i += 1;
                let mut items = Vec::new();
                loop {
                    self.ws();
                    if *self.s.get(self.i)? == close {
                        self.i += 1;
                        return Some(Py::List(items));
                    }
                    items.push(self.value(depth + 1)?);
                    self.ws();
                    match *self.s.get(self.i)? {
                        b',' => self.i += 1,
                        b if b == close => {}
                        _ => return None,
                    }
                }
            }
            b'{' => {
                self.i += 1;
                let mut map = BTreeMap::new();
                loop {
                    self.ws();
                    if *self.s.get(self.i)? == b'}' {
                        self.i += 1;
                        return Some(Py::Dict(map));
                    }
                    let Py::Str(key) = self.value(depth + 1)? else { return None };
                    self.ws();
                    if *self.s.get(self.i)? != b':' {
                        return None;
                    }
                    self.i += 1;
                    let v = self.value(depth + 1)?;
                    map.insert(key, v);
                    self.ws();
                    match *self.s.get(self.i)? {
                        b',' => self.i += 1,
                        b'}' => {}
                        _ => return None,
                    }
                }
            }
            _ => {
                let start = self.i;
                while self.i < self.s.len() && (self.s[self.i].is_ascii_alphanumeric() || self.s[self.i] == b'-') {
                    self.i += 1;
                }
                let word = std::str::from_utf8(&self.s[start..self.i]).ok()?;
                match word {
                    "True" => Some(Py::Bool(true)),
                    "False" => Some(Py::Bool(false)),
                    w => w.trim_end_matches('L').parse().ok().map(Py::Int),
                }
            }
        }
    }
}

fn read_header(r: &mut impl Read, what: &str) -> std::result::Result<NpyHeader, String> {
    let mut pre = [0u8; 10];
    r.read_exact(&mut pre).map_err(|_| format!("{what}: shorter than the npy preamble"))?;
    if &pre[..6] != b"\x93NUMPY" {
        return Err(format!("{what}: not an npy array (wrong magic)"));
    }
    let (len, pre_len) = match pre[6] {
        1 => (u16::from_le_bytes([pre[8], pre[9]]) as usize, 10),
        2 | 3 => {
            let mut two = [0u8; 2];
            r.read_exact(&mut two).map_err(|_| format!("{what}: truncated npy preamble"))?;
            (u32::from_le_bytes([pre[8], pre[9], two[0], two[1]]) as usize, 12)
        }
        v => return Err(format!("{what}: npy version {v} is not supported")),
    };
    if len > MAX_HEADER {
        return Err(format!("{what}: npy header of {len} bytes is absurd"));
    }
    let mut text = vec![0u8; len];
    r.read_exact(&mut text).map_err(|_| format!("{what}: truncated npy header"))?;
    let Some(Py::Dict(dict)) = (PyParser { s: &text, i: 0 }).value(0) else {
        return Err(format!("{what}: npy header is not a dict: {:?}", String::from_utf8_lossy(&text)));
    };
    if matches!(dict.get("fortran_order"), Some(Py::Bool(true))) {
        return Err(format!("{what}: Fortran-ordered arrays are not supported; save with np.ascontiguousarray"));
    }
    let shape = match dict.get("shape") {
        Some(Py::List(dims)) => dims
            .iter()
            .map(|d| match d {
                Py::Int(v) if *v >= 0 => Ok(*v as u64),
                _ => Err(format!("{what}: bad shape entry {d:?}")),
            })
            .collect::<std::result::Result<Vec<_>, _>>()?,
        _ => return Err(format!("{what}: npy header has no shape")),
    };
    let mut fields = Vec::new();
    let mut scalar = None;
    let itemsize;
    match dict.get("descr") {
        Some(Py::Str(code)) => {
            let s = Scalar::parse(code).ok_or_else(|| format!("{what}: unsupported dtype {code:?}"))?;
            itemsize = s.size();
            scalar = Some(s);
        }
        Some(Py::List(items)) => {
            let mut offset = 0;
            for item in items {
                let Py::List(parts) = item else { return Err(format!("{what}: bad descr entry {item:?}")) };
                let (Some(Py::Str(name)), Some(Py::Str(code))) = (parts.first(), parts.get(1)) else {
                    return Err(format!("{what}: bad descr entry {item:?}"));
                };
                let size = if let Some(rest) = code.strip_prefix("|V").or_else(|| code.strip_prefix("V")) {
                    rest.parse::<usize>().map_err(|_| format!("{what}: bad void field {code:?}"))?
                } else {
                    let s = Scalar::parse(code).ok_or_else(|| format!("{what}: unsupported field type {code:?} of {name:?}"))?;
                    if parts.len() > 2 {
                        return Err(format!("{what}: sub-array field {name:?} is not supported"));
                    }
                    fields.push((name.clone(), offset, s));
                    s.size()
                };
                offset += size;
            }
            itemsize = offset;
        }
        Some(Py::Dict(d)) => {
            let (Some(Py::List(names)), Some(Py::List(formats))) = (d.get("names"), d.get("formats")) else {
                return Err(format!("{what}: dict descr without names/formats"));
            };
            let offsets: Vec<usize> = match d.get("offsets") {
                Some(Py::List(o)) => o.iter().filter_map(|v| if let Py::Int(i) = v { Some(*i as usize) } else { None }).collect(),
                _ => Vec::new(),
            };
            let mut offset = 0;
            for (k, (n, f)) in names.iter().zip(formats).enumerate() {
                let (Py::Str(name), Py::Str(code)) = (n, f) else { return Err(format!("{what}: bad dict descr")) };
                let s = Scalar::parse(code).ok_or_else(|| format!("{what}: unsupported field type {code:?}"))?;
                let at = offsets.get(k).copied().unwrap_or(offset);
                fields.push((name.clone(), at, s));
                offset = at + s.size();
            }
            itemsize = match d.get("itemsize") {
                Some(Py::Int(i)) if *i as usize >= offset => *i as usize,
                _ => offset,
            };
        }
        _ => return Err(format!("{what}: npy header has no descr")),
    }
    Ok(NpyHeader { fields, scalar, itemsize, shape, data_offset: (pre_len + len) as u64 })
}

/// Reads one plain (non-structured) float or integer `.npy` array from `r` as f32, with its
/// shape: the predictions files of other tools (the VGGT demo's `predictions.npz` members).
/// `what` names the array in errors; arrays of more than `max_elements` values are refused
/// before anything is allocated for them.
pub fn read_float_array(r: &mut impl Read, what: &str, max_elements: u64) -> std::result::Result<(Vec<usize>, Vec<f32>), String> {
    let h = read_header(r, what)?;
    let Some(scalar) = h.scalar else { return Err(format!("{what}: a structured array, expected plain numbers")) };
    let count = h
        .shape
        .iter()
        .try_fold(1u64, |a, d| a.checked_mul(*d))
        .filter(|n| *n <= max_elements)
        .ok_or_else(|| format!("{what}: shape {:?} holds more than {max_elements} values", h.shape))?;
    let size = scalar.size();
    let mut bytes = vec![0u8; count as usize * size];
    r.read_exact(&mut bytes).map_err(|_| format!("{what}: truncated (shape {:?} needs {} data bytes)", h.shape, bytes.len()))?;
    let values = bytes.chunks_exact(size).map(|b| if scalar.is_float() { scalar.read(b).1 as f32 } else { scalar.read(b).0 as f32 }).collect();
    Ok((h.shape.iter().map(|d| *d as usize).collect(), values))
}

/// Where each of t, x, y, p sits in a record.
#[derive(Clone, Copy, Debug)]
struct Column {
    offset: usize,
    scalar: Scalar,
}

fn field_named(fields: &[(String, usize, Scalar)], names: &[&str]) -> Option<Column> {
    fields.iter().find(|(n, _, _)| names.contains(&n.to_ascii_lowercase().as_str())).map(|&(_, offset, scalar)| Column { offset, scalar })
}

const T_NAMES: &[&str] = &["t", "ts", "timestamp", "time", "t_us"];
const X_NAMES: &[&str] = &["x", "xs"];
const Y_NAMES: &[&str] = &["y", "ys"];
const P_NAMES: &[&str] = &["p", "ps", "on", "polarity", "pol"];

/// One stream of fixed-size records.
struct RecordStream {
    reader: Box<dyn Read + Send>,
    record: usize,
    remaining: u64,
    buf: Vec<u8>,
}

impl RecordStream {
    /// Reads up to `n` records into `self.buf`; returns how many.
    fn read(&mut self, n: usize, path: &Path, what: &str) -> Result<usize> {
        let n = (n as u64).min(self.remaining) as usize;
        self.buf.resize(n * self.record, 0);
        self.reader.read_exact(&mut self.buf).map_err(|_| EventError::Truncated {
            path: path.to_path_buf(),
            format: Format::Npy,
            why: format!("{what}: the array ends before its {} declared records", self.remaining),
        })?;
        self.remaining -= n as u64;
        Ok(n)
    }
}

enum Layout {
    /// One structured array or one `[N, 4]` table.
    Records { stream: RecordStream, cols: [Column; 4] },
    /// Four 1-D arrays (npz members).
    Separate { streams: Vec<RecordStream>, cols: [Column; 4] },
}

struct NpyDecoder {
    layout: Layout,
    path: PathBuf,
    /// The time column is in seconds (float) and is converted to microseconds.
    t_seconds: bool,
    stats: DecodeStats,
}

fn to_us(col: Column, bytes: &[u8], seconds: bool) -> i64 {
    let (i, f) = col.scalar.read(&bytes[col.offset..]);
    if seconds { (f * 1e6).round() as i64 } else { i }
}

fn polarity(col: Column, bytes: &[u8]) -> u8 {
    let (i, f) = col.scalar.read(&bytes[col.offset..]);
    if col.scalar.is_float() { (f > 0.0) as u8 } else { (i > 0) as u8 }
}

fn coord(col: Column, bytes: &[u8]) -> Option<u16> {
    let (i, f) = col.scalar.read(&bytes[col.offset..]);
    let v = if col.scalar.is_float() { if f.fract() != 0.0 { return None } else { f as i64 } } else { i };
    (0..u16::MAX as i64).contains(&v).then_some(v as u16)
}

impl Decoder for NpyDecoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        let path = self.path.clone();
        let chunk = max.min(1 << 16);
        match &mut self.layout {
            Layout::Records { stream, cols } => {
                let n = stream.read(chunk, &path, "events")?;
                for r in stream.buf.chunks_exact(stream.record).take(n) {
                    match (coord(cols[1], r), coord(cols[2], r)) {
                        (Some(x), Some(y)) => out.push(to_us(cols[0], r, self.t_seconds), x, y, polarity(cols[3], r)),
                        _ => self.stats.outside_sensor += 1,
                    }
                }
            }
            Layout::Separate { streams, cols } => {
                let mut n = usize::MAX;
                for (k, s) in streams.iter_mut().enumerate() {
                    n = n.min(s.read(chunk, &path, ["t", "x", "y", "p"][k])?);
                }
                let rec = |k: usize, i: usize| &streams[k].buf[i * streams[k].record..];
                for i in 0..n {
                    match (coord(cols[1], rec(1, i)), coord(cols[2], rec(2, i))) {
                        (Some(x), Some(y)) => out.push(to_us(cols[0], rec(0, i), self.t_seconds), x, y, polarity(cols[3], rec(3, i))),
                        _ => self.stats.outside_sensor += 1,
                    }
                }
            }
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}

fn bad(path: &Path, format: Format, why: String) -> EventError {
    EventError::BadHeader { path: path.to_path_buf(), format, why }
}

/// Turns a header into the four columns of an event record.
fn record_columns(h: &NpyHeader, path: &Path, format: Format, what: &str) -> Result<([Column; 4], u64)> {
    if !h.fields.is_empty() {
        let find = |names: &[&str], label: &str| {
            field_named(&h.fields, names)
                .ok_or_else(|| bad(path, format, format!("{what}: no {label} field among {:?}", h.fields.iter().map(|f| &f.0).collect::<Vec<_>>())))
        };
        let cols = [find(T_NAMES, "time")?, find(X_NAMES, "x")?, find(Y_NAMES, "y")?, find(P_NAMES, "polarity")?];
        let n = h.shape.iter().product();
        return Ok((cols, n));
    }
    // A structured dtype whose fields are all padding has neither fields nor a scalar.
    let Some(s) = h.scalar else { return Err(bad(path, format, format!("{what}: the record type has no named fields"))) };
    match h.shape.as_slice() {
        [n, 4] => {
            // RPG/DENSE `*_events.npy` order: t, x, y, p.
            let col = |k: usize| Column { offset: k * s.size(), scalar: s };
            Ok(([col(0), col(1), col(2), col(3)], *n))
        }
        other => Err(bad(path, format, format!("{what}: a plain array of shape {other:?}; expected [N, 4] (t, x, y, p) or a structured array"))),
    }
}

pub(crate) fn open_npy(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let mut file = BufReader::with_capacity(1 << 20, File::open(path).map_err(io_error(path))?);
    let h = read_header(&mut file, "array").map_err(|why| bad(path, Format::Npy, why))?;
    let (cols, n) = record_columns(&h, path, Format::Npy, "array")?;
    let record = if h.fields.is_empty() { 4 * h.itemsize } else { h.itemsize };
    let data_len = std::fs::metadata(path).map_err(io_error(path))?.len().saturating_sub(h.data_offset);
    if (n as u128) * (record as u128) > data_len as u128 {
        return Err(EventError::Truncated {
            path: path.to_path_buf(),
            format: Format::Npy,
            why: format!("the header declares {n} records of {record} bytes but only {data_len} data bytes follow"),
        });
    }
    let t_seconds = cols[0].scalar.is_float();
    let stream = RecordStream { reader: Box::new(file), record, remaining: n, buf: Vec::new() };
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Npy, geometry: None, metadata: vec![("records".into(), n.to_string())] };
    Ok((info, Box::new(NpyDecoder { layout: Layout::Records { stream, cols }, path: path.to_path_buf(), t_seconds, stats: DecodeStats::default() })))
}

/// Opens a member of a zip archive as its own reader over the file (stored or deflated), so
/// several members can be streamed side by side.
fn open_member(path: &Path, archive: &mut zip::ZipArchive<File>, name: &str) -> Result<Box<dyn Read + Send>> {
    let member = archive.by_name(name).map_err(|e| bad(path, Format::Npz, format!("member {name}: {e}")))?;
    let (start, size, method) = (member.data_start(), member.compressed_size(), member.compression());
    drop(member);
    let mut file = File::open(path).map_err(io_error(path))?;
    file.seek(SeekFrom::Start(start)).map_err(io_error(path))?;
    let raw = BufReader::with_capacity(1 << 20, file.take(size));
    Ok(match method {
        zip::CompressionMethod::Stored => Box::new(raw),
        zip::CompressionMethod::Deflated => Box::new(flate2::read::DeflateDecoder::new(raw)),
        m => return Err(bad(path, Format::Npz, format!("member {name} uses unsupported compression {m:?}"))),
    })
}

pub(crate) fn open_npz(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut archive = zip::ZipArchive::new(file).map_err(|e| bad(path, Format::Npz, format!("not a readable zip archive: {e}")))?;
    let names: Vec<String> = archive.file_names().map(str::to_string).collect();
    let member = |wanted: &[&str]| names.iter().find(|n| wanted.contains(&n.trim_end_matches(".npy").to_ascii_lowercase().as_str())).cloned();
    let metadata = vec![("members".to_string(), names.join(","))];
    if let (Some(t), Some(x), Some(y), Some(p)) = (member(T_NAMES), member(X_NAMES), member(Y_NAMES), member(P_NAMES)) {
        let mut streams = Vec::new();
        let mut cols = Vec::new();
        let mut counts = Vec::new();
        for name in [&t, &x, &y, &p] {
            let mut r = open_member(path, &mut archive, name)?;
            let h = read_header(&mut r, name).map_err(|why| bad(path, Format::Npz, why))?;
            let s = h.scalar.ok_or_else(|| bad(path, Format::Npz, format!("member {name} is structured; expected a 1-D array")))?;
            let n: u64 = h.shape.iter().product();
            counts.push(n);
            cols.push(Column { offset: 0, scalar: s });
            streams.push(RecordStream { reader: r, record: s.size(), remaining: n, buf: Vec::new() });
        }
        if counts.iter().any(|&c| c != counts[0]) {
            return Err(bad(path, Format::Npz, format!("members t, x, y, p have different lengths {counts:?}")));
        }
        let t_seconds = cols[0].scalar.is_float();
        let info = StreamInfo { path: path.to_path_buf(), format: Format::Npz, geometry: None, metadata };
        let layout = Layout::Separate { streams, cols: [cols[0], cols[1], cols[2], cols[3]] };
        return Ok((info, Box::new(NpyDecoder { layout, path: path.to_path_buf(), t_seconds, stats: DecodeStats::default() })));
    }
    let Some(name) = names.iter().find(|n| n.ends_with(".npy")).cloned() else {
        return Err(bad(path, Format::Npz, "no .npy member in the archive".into()));
    };
    let mut r = open_member(path, &mut archive, &name)?;
    let h = read_header(&mut r, &name).map_err(|why| bad(path, Format::Npz, why))?;
    let (cols, n) = record_columns(&h, path, Format::Npz, &name)?;
    let record = if h.fields.is_empty() { 4 * h.itemsize } else { h.itemsize };
    let t_seconds = cols[0].scalar.is_float();
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Npz, geometry: None, metadata };
    let stream = RecordStream { reader: r, record, remaining: n, buf: Vec::new() };
    Ok((info, Box::new(NpyDecoder { layout: Layout::Records { stream, cols }, path: path.to_path_buf(), t_seconds, stats: DecodeStats::default() })))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_aligned_structured_header() {
        let dict = b"{'descr': [('t', '<i8'), ('x', '<i2'), ('y', '<i2'), ('p', '|u1'), ('', '|V3')], 'fortran_order': False, 'shape': (219596,), }";
        let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
        bytes.extend_from_slice(&(dict.len() as u16).to_le_bytes());
        bytes.extend_from_slice(dict);
        let h = read_header(&mut &bytes[..], "test").unwrap();
        assert_eq!(h.itemsize, 16);
        assert_eq!(h.shape, vec![219596]);
        assert_eq!(h.fields.iter().map(|f| (f.0.as_str(), f.1)).collect::<Vec<_>>(), vec![("t", 0), ("x", 8), ("y", 10), ("p", 12)]);
    }

    #[test]
    fn rejects_absurd_headers_without_panicking() {
        for dict in [&b"{'descr': '<i8', 'shape': (-1,)}"[..], b"{'descr': [[[[", b"nonsense", b"{'descr': '<c16', 'shape': (3,)}"] {
            let mut bytes = b"\x93NUMPY\x01\x00".to_vec();
            bytes.extend_from_slice(&(dict.len() as u16).to_le_bytes());
            bytes.extend_from_slice(dict);
            assert!(read_header(&mut &bytes[..], "test").is_err());
        }
    }
}
