//! Prophesee `.dat`: `% ` header lines, `ev_type`/`ev_size` bytes, then 8-byte CD records.
//!
//! Hand-written: a fixed-size little-endian record format with no maintained Rust reader.

use std::fs::File;
use std::io::{Seek, SeekFrom};
use std::path::Path;

use super::raw_header::read_percent_header;
use super::{ChunkReader, Clock32, DecodeStats, Decoder, EventBatch, EventError, Format, Result, StreamInfo, io_error};

pub(crate) fn open(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let header = read_percent_header(path, Format::Dat)?;
    let geometry = header.geometry(path, Format::Dat)?;
    let mut file = File::open(path).map_err(io_error(path))?;
    let mut offset = header.len;
    let mut ev_size = 8usize;
    if !header.entries.is_empty() {
        file.seek(SeekFrom::Start(offset)).map_err(io_error(path))?;
        let mut two = [0u8; 2];
        std::io::Read::read_exact(&mut file, &mut two).map_err(|_| EventError::Truncated {
            path: path.to_path_buf(),
            format: Format::Dat,
            why: format!("no ev_type/ev_size bytes after the header at byte {offset}"),
        })?;
        let (ev_type, size) = (two[0], two[1]);
        if !matches!(ev_type, 0 | 12) || size != 8 {
            return Err(EventError::BadHeader {
                path: path.to_path_buf(),
                format: Format::Dat,
                why: format!("event type {ev_type} with record size {size} at byte {offset}; only CD events (type 0 or 12, 8 bytes) are supported"),
            });
        }
        ev_size = size as usize;
        offset += 2;
    }
    file.seek(SeekFrom::Start(offset)).map_err(io_error(path))?;
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Dat, geometry, metadata: header.entries };
    let decoder =
        DatDecoder { input: ChunkReader::new(file, path, offset), ev_size, clock: Clock32::default(), stats: DecodeStats::default(), path: path.to_path_buf() };
    Ok((info, Box::new(decoder)))
}

struct DatDecoder {
    input: ChunkReader,
    ev_size: usize,
    clock: Clock32,
    stats: DecodeStats,
    path: std::path::PathBuf,
}

impl Decoder for DatDecoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        while out.len() - start < max {
            let avail = self.input.fill(self.ev_size)?;
            if avail < self.ev_size {
                if avail > 0 {
                    return Err(EventError::Truncated {
                        path: self.path.clone(),
                        format: Format::Dat,
                        why: format!("{avail} stray bytes at byte {} (records are {} bytes)", self.input.offset(), self.ev_size),
                    });
                }
                break;
            }
            let bytes = self.input.available();
            let n = (bytes.len() / self.ev_size).min(max - (out.len() - start));
            for r in bytes.chunks_exact(self.ev_size).take(n) {
                let t = u32::from_le_bytes([r[0], r[1], r[2], r[3]]);
                let w = u32::from_le_bytes([r[4], r[5], r[6], r[7]]);
                let t = self.clock.unwrap(t);
                out.push(t, (w & 0x3FFF) as u16, ((w >> 14) & 0x3FFF) as u16, ((w >> 28) & 1) as u8);
            }
            self.input.consume(n * self.ev_size);
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}
