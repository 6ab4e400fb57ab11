//! The `%` header of Prophesee RAW (and DAT) files.

use std::fs::File;
use std::io::{BufRead, BufReader};
use std::path::Path;

use super::{Decoder, EventError, Format, Geometry, Result, StreamInfo, io_error};

/// A parsed `%`-line header.
pub(crate) struct PercentHeader {
    /// `key value` pairs in file order (key lower-cased).
    pub entries: Vec<(String, String)>,
    /// Byte length of the header (offset of the payload).
    pub len: u64,
}

/// Longest header accepted: real headers are a few hundred bytes.
const MAX_HEADER_BYTES: u64 = 1 << 20;

/// Reads `%` lines until the first byte that is not `%` (or after `% end`).
pub(crate) fn read_percent_header(path: &Path, format: Format) -> Result<PercentHeader> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut reader = BufReader::new(file);
    let mut entries = Vec::new();
    let mut len = 0u64;
    let mut line = Vec::new();
    loop {
        let buf = reader.fill_buf().map_err(io_error(path))?;
        if buf.first() != Some(&b'%') {
            break;
        }
        line.clear();
        let n = reader.read_until(b'\n', &mut line).map_err(io_error(path))?;
        len += n as u64;
        if len > MAX_HEADER_BYTES {
            return Err(EventError::BadHeader {
                path: path.to_path_buf(),
                format,
                why: format!("header longer than {MAX_HEADER_BYTES} bytes (no payload found)"),
            });
        }
        if line.last() != Some(&b'\n') {
            return Err(EventError::Truncated { path: path.to_path_buf(), format, why: format!("the header line at byte {} has no end", len - n as u64) });
        }
        let text = String::from_utf8_lossy(&line[1..]).trim().to_string();
        if text.eq_ignore_ascii_case("end") {
            break;
        }
        let (k, v) = match text.split_once(|c: char| c.is_whitespace()) {
            Some((k, v)) => (k.to_ascii_lowercase(), v.trim().to_string()),
            None => (text.to_ascii_lowercase(), String::new()),
        };
        entries.push((k, v));
    }
    Ok(PercentHeader { entries, len })
}

impl PercentHeader {
    pub(crate) fn get(&self, key: &str) -> Option<&str> {
        self.entries.iter().find(|(k, _)| k == key).map(|(_, v)| v.as_str())
    }

    /// Sensor geometry from `% geometry WxH`, `% format EVT3;height=H;width=W`, or the HAL
    /// plugin name (our fixtures have no geometry line; see event-formats.md §3a).
    pub(crate) fn geometry(&self, path: &Path, format: Format) -> Result<Option<Geometry>> {
        let bad = |why: String| EventError::BadHeader { path: path.to_path_buf(), format, why };
        if let Some(g) = self.get("geometry") {
            return Geometry::parse(g).map(Some).ok_or_else(|| bad(format!("geometry {g:?} is not WIDTHxHEIGHT within {0}x{0}", super::MAX_SENSOR_SIDE)));
        }
        if let Some(f) = self.get("format") {
            let mut w = None;
            let mut h = None;
            for part in f.split(';') {
                if let Some((k, v)) = part.split_once('=') {
                    match k.trim() {
                        "width" => w = v.trim().parse::<u64>().ok(),
                        "height" => h = v.trim().parse::<u64>().ok(),
                        _ => {}
                    }
                }
            }
            if let (Some(w), Some(h)) = (w, h) {
                return Geometry::checked(w, h).map(Some).ok_or_else(|| bad(format!("format line claims {w}x{h} pixels")));
            }
        }
        if let (Some(w), Some(h)) = (self.get("width"), self.get("height")) {
            let (w, h) = (w.parse::<u64>().ok(), h.parse::<u64>().ok());
            if let (Some(w), Some(h)) = (w, h) {
                return Geometry::checked(w, h).map(Some).ok_or_else(|| bad(format!("header claims {w}x{h} pixels")));
            }
        }
        let plugin = self.get("plugin_name").unwrap_or("").to_ascii_lowercase();
        let sensor = if plugin.contains("gen41") || plugin.contains("imx636") || plugin.contains("gen4") {
            Some((1280, 720))
        } else if plugin.contains("gen31") || plugin.contains("gen3") {
            Some((640, 480))
        } else if plugin.contains("genx320") {
            Some((320, 320))
        } else if plugin.contains("imx8") {
            Some((1280, 720))
        } else {
            None
        };
        Ok(sensor.and_then(|(w, h)| Geometry::checked(w, h)))
    }
}

pub(crate) fn open_raw(path: &Path, format: Format) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let header = read_percent_header(path, format)?;
    let geometry = header.geometry(path, format)?;
    let file = File::open(path).map_err(io_error(path))?;
    let metadata = header.entries.clone();
    let decoder: Box<dyn Decoder> = match format {
        Format::Evt3 => Box::new(super::evt3::Evt3Decoder::new(file, path, header.len)?),
        _ => Box::new(super::evt2::Evt2Decoder::new(file, path, header.len)?),
    };
    Ok((StreamInfo { path: path.to_path_buf(), format, geometry, metadata }, decoder))
}
