//! Text / CSV event files: ECD `t x y p` (seconds), E2VID's `width height` first line,
//! Prophesee's `%geometry:W,H` CSV, headed CSVs (`t,x,y,on`) and `x y t p` dumps.
//! Hand-written: a line format too loose for a CSV crate's schema (comments, optional
//! geometry line, column order sniffed from a header) and parsed exactly to microseconds.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};

use super::{DecodeStats, Decoder, EventBatch, EventError, Format, Geometry, Result, StreamInfo, io_error};

/// Which column holds what.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum ColumnOrder {
    /// From a header row if there is one, else `t x y p`.
    #[default]
    Auto,
    /// `t x y p` (Event Camera Dataset).
    Txyp,
    /// `x y t p`.
    Xytp,
    /// `x y p t` (Prophesee CSV).
    Xypt,
}

impl ColumnOrder {
    /// Parses `auto`, `txyp`, `xytp` or `xypt`.
    pub fn from_name(s: &str) -> Option<Self> {
        Some(match s.to_ascii_lowercase().as_str() {
            "auto" => Self::Auto,
            "txyp" => Self::Txyp,
            "xytp" => Self::Xytp,
            "xypt" => Self::Xypt,
            _ => return None,
        })
    }

    /// Column index of (t, x, y, p).
    fn indices(self) -> [usize; 4] {
        match self {
            Self::Auto | Self::Txyp => [0, 1, 2, 3],
            Self::Xytp => [2, 0, 1, 3],
            Self::Xypt => [3, 0, 1, 2],
        }
    }
}

/// Unit of the time column.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum TimeUnit {
    /// Seconds if the first time value has a decimal point, else microseconds.
    #[default]
    Auto,
    /// Seconds (decimal).
    Seconds,
    /// Integer microseconds.
    Microseconds,
    /// Integer nanoseconds.
    Nanoseconds,
}

impl TimeUnit {
    /// Parses `auto`, `s`, `us` or `ns`.
    pub fn from_name(s: &str) -> Option<Self> {
        Some(match s.to_ascii_lowercase().as_str() {
            "auto" => Self::Auto,
            "s" | "seconds" => Self::Seconds,
            "us" | "microseconds" => Self::Microseconds,
            "ns" | "nanoseconds" => Self::Nanoseconds,
            _ => return None,
        })
    }
}

/// How to read a text file.
#[derive(Clone, Copy, Debug, Default)]
pub struct TextOptions {
    /// Column order.
    pub columns: ColumnOrder,
    /// Time unit.
    pub time_unit: TimeUnit,
}

/// Whether a file's first bytes look like a numeric event table.
pub(crate) fn looks_like_text(head: &[u8]) -> bool {
    let Ok(s) = std::str::from_utf8(&head[..head.len().min(1024)]) else { return false };
    s.lines().take(3).filter(|l| !l.is_empty()).all(|l| {
        let tokens = split(l).count();
        (2..=6).contains(&tokens) && l.chars().all(|c| c.is_ascii_digit() || " \t,.-+eE\r".contains(c))
    })
}

fn split(line: &str) -> impl Iterator<Item = &str> {
    line.split(|c: char| c == ',' || c == ';' || c.is_whitespace()).filter(|s| !s.is_empty())
}

/// Parses a decimal time exactly into microseconds (`2.097134001` s -> 2097134): f64 would lose
/// sub-microsecond exactness for epoch-scale seconds.
fn parse_time_us(tok: &str, unit: TimeUnit) -> Option<i64> {
    match unit {
        TimeUnit::Microseconds | TimeUnit::Nanoseconds | TimeUnit::Auto if !tok.contains(['.', 'e', 'E']) => {
            let v: i64 = tok.parse().ok()?;
            Some(if unit == TimeUnit::Nanoseconds { (v + 500).div_euclid(1000) } else { v })
        }
        TimeUnit::Microseconds | TimeUnit::Nanoseconds => {
            let v: f64 = tok.parse().ok()?;
            let v = if unit == TimeUnit::Nanoseconds { v / 1000.0 } else { v };
            v.is_finite().then(|| v.round() as i64)
        }
        TimeUnit::Seconds | TimeUnit::Auto => {
            if tok.contains(['e', 'E']) {
                let v: f64 = tok.parse().ok()?;
                return (v.is_finite() && v.abs() < 9e12).then(|| (v * 1e6).round() as i64);
            }
            let (neg, body) = match tok.strip_prefix('-') {
                Some(b) => (true, b),
                None => (false, tok.strip_prefix('+').unwrap_or(tok)),
            };
            let (int, frac) = body.split_once('.').unwrap_or((body, ""));
            if !int.bytes().all(|b| b.is_ascii_digit()) || !frac.bytes().all(|b| b.is_ascii_digit()) || (int.is_empty() && frac.is_empty()) {
                return None;
            }
            let whole: i64 = if int.is_empty() { 0 } else { int.parse().ok()? };
            let fb = frac.as_bytes();
            let mut micro: i64 = 0;
            for i in 0..6 {
                micro = micro * 10 + fb.get(i).map(|b| (b - b'0') as i64).unwrap_or(0);
            }
            // Round half up on the remaining digits.
            if fb.len() > 6 && fb[6] >= b'5' {
                micro += 1;
            }
            let v = whole.checked_mul(1_000_000)?.checked_add(micro)?;
            Some(if neg { -v } else { v })
        }
    }
}

fn parse_polarity(tok: &str) -> Option<u8> {
    match tok {
        "1" | "+1" | "1.0" | "true" | "True" | "ON" | "on" => Some(1),
        "0" | "-1" | "0.0" | "-1.0" | "false" | "False" | "OFF" | "off" => Some(0),
        _ => None,
    }
}

fn parse_coord(tok: &str) -> Option<i64> {
    tok.parse::<i64>().ok().or_else(|| tok.parse::<f64>().ok().filter(|v| v.fract() == 0.0 && v.is_finite()).map(|v| v as i64))
}

pub(crate) fn open(path: &Path, options: &TextOptions) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut reader = BufReader::with_capacity(1 << 20, file);
    let mut geometry = None;
    let mut metadata = Vec::new();
    let mut columns = options.columns.indices();
    let mut line_no = 0u64;
    let mut first_data = None;
    let mut line = String::new();
    let bad = |why: String| EventError::BadHeader { path: path.to_path_buf(), format: Format::Text, why };
    // Header: comments, an optional geometry line and an optional named header row.
    loop {
        line.clear();
        let n = reader.read_line(&mut line).map_err(|e| bad(format!("line {}: {e}", line_no + 1)))?;
        if n == 0 {
            break;
        }
        line_no += 1;
        let l = line.trim();
        if l.is_empty() {
            continue;
        }
        if let Some(rest) = l.strip_prefix('%').or_else(|| l.strip_prefix('#')) {
            let rest = rest.trim();
            if let Some(g) = rest.strip_prefix("geometry:").or_else(|| rest.strip_prefix("geometry")) {
                geometry = Some(Geometry::parse(g.trim()).ok_or_else(|| bad(format!("line {line_no}: geometry {g:?} is not WxH")))?);
            } else {
                metadata.push(("comment".to_string(), rest.to_string()));
            }
            continue;
        }
        let tokens: Vec<&str> = split(l).collect();
        if tokens.len() == 2 && tokens.iter().all(|t| t.parse::<u32>().is_ok()) {
            let (w, h) = (tokens[0].parse::<u64>().expect("checked to parse as u32"), tokens[1].parse::<u64>().expect("checked to parse as u32"));
            geometry = Some(Geometry::checked(w, h).ok_or_else(|| bad(format!("line {line_no}: header claims {w}x{h} pixels")))?);
            continue;
        }
        if tokens.iter().any(|t| t.chars().any(|c| c.is_ascii_alphabetic()) && parse_polarity(t).is_none()) {
            if options.columns == ColumnOrder::Auto {
                columns = header_columns(&tokens).ok_or_else(|| bad(format!("line {line_no}: header row {l:?} does not name t, x, y and p columns")))?;
            }
            continue;
        }
        first_data = Some(line.clone());
        break;
    }
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Text, geometry, metadata };
    let decoder = TextDecoder {
        reader,
        path: path.to_path_buf(),
        columns,
        unit: options.time_unit,
        pending: first_data,
        line_no,
        line: String::new(),
        stats: DecodeStats::default(),
    };
    Ok((info, Box::new(decoder)))
}

fn header_columns(tokens: &[&str]) -> Option<[usize; 4]> {
    let find = |names: &[&str]| tokens.iter().position(|t| names.contains(&t.to_ascii_lowercase().as_str()));
    Some([
        find(&["t", "ts", "time", "timestamp", "t_us", "t_s"])?,
        find(&["x", "xs", "col"])?,
        find(&["y", "ys", "row"])?,
        find(&["p", "ps", "on", "pol", "polarity"])?,
    ])
}

struct TextDecoder {
    reader: BufReader<File>,
    path: PathBuf,
    columns: [usize; 4],
    unit: TimeUnit,
    pending: Option<String>,
    line_no: u64,
    line: String,
    stats: DecodeStats,
}

impl TextDecoder {
    fn parse_line(&mut self, text: &str, out: &mut EventBatch) -> Result<()> {
        let l = text.trim();
        if l.is_empty() || l.starts_with('#') || l.starts_with('%') {
            return Ok(());
        }
        let mut tok = [""; 8];
        let mut n = 0;
        for s in split(l) {
            if n == tok.len() {
                break;
            }
            tok[n] = s;
            n += 1;
        }
        let corrupt = |why: String| EventError::Corrupt { path: self.path.clone(), format: Format::Text, location: format!("line {}", self.line_no), why };
        let [ti, xi, yi, pi] = self.columns;
        if n <= ti.max(xi).max(yi).max(pi) {
            return Err(corrupt(format!("{n} columns, expected at least 4: {l:?}")));
        }
        if self.unit == TimeUnit::Auto {
            self.unit = if tok[ti].contains('.') { TimeUnit::Seconds } else { TimeUnit::Microseconds };
        }
        let t = parse_time_us(tok[ti], self.unit).ok_or_else(|| corrupt(format!("time {:?} is not a number", tok[ti])))?;
        let x = parse_coord(tok[xi]).ok_or_else(|| corrupt(format!("x {:?} is not an integer", tok[xi])))?;
        let y = parse_coord(tok[yi]).ok_or_else(|| corrupt(format!("y {:?} is not an integer", tok[yi])))?;
        let p = parse_polarity(tok[pi]).ok_or_else(|| corrupt(format!("polarity {:?} is not 0/1/-1", tok[pi])))?;
        if !(0..u16::MAX as i64).contains(&x) || !(0..u16::MAX as i64).contains(&y) {
            self.stats.outside_sensor += 1;
            return Ok(());
        }
        out.push(t, x as u16, y as u16, p);
        Ok(())
    }
}

impl Decoder for TextDecoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        if let Some(first) = self.pending.take() {
            self.parse_line(&first, out)?;
        }
        while out.len() - start < max {
            let mut line = std::mem::take(&mut self.line);
            line.clear();
            let n = self.reader.read_line(&mut line).map_err(|e| EventError::Corrupt {
                path: self.path.clone(),
                format: Format::Text,
                location: format!("line {}", self.line_no + 1),
                why: e.to_string(),
            })?;
            if n == 0 {
                self.line = line;
                break;
            }
            self.line_no += 1;
            self.parse_line(&line, out)?;
            self.line = line;
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seconds_parse_exactly_to_microseconds() {
        assert_eq!(parse_time_us("2.097134001", TimeUnit::Seconds), Some(2_097_134));
        assert_eq!(parse_time_us("2.09714", TimeUnit::Seconds), Some(2_097_140));
        assert_eq!(parse_time_us("13.5958749995", TimeUnit::Seconds), Some(13_595_875));
        assert_eq!(parse_time_us("1505307392.123456789", TimeUnit::Seconds), Some(1_505_307_392_123_457));
        assert_eq!(parse_time_us("1e-3", TimeUnit::Seconds), Some(1000));
        assert_eq!(parse_time_us("12345", TimeUnit::Auto), Some(12345));
        assert_eq!(parse_time_us("abc", TimeUnit::Seconds), None);
    }
}
