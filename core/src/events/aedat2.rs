//! jAER AEDAT 2.0: `#` header lines (chip class in `# AEChip:`), then big-endian
//! `(u32 address, u32 timestamp us)` records. Address layouts after tonic's `read_davis_346`
//! / `read_dvs_128`. Hand-written: no Rust crate reads AEDAT 2.

use std::fs::File;
use std::io::{BufRead, BufReader, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::{ChunkReader, Clock32, DecodeStats, Decoder, EventBatch, EventError, Format, Geometry, Result, StreamInfo, io_error};

#[derive(Clone, Copy, Debug)]
enum Chip {
    /// DAVIS family (240 x 180, 346 x 260, 640 x 480): x in bits 12..21, y in 22..30, p bit 11,
    /// bit 31 = APS/IMU sample; both axes mirrored.
    Davis { width: u16, height: u16 },
    /// DVS128: x bits 8..14, y bits 1..7, p bit 0.
    Dvs128,
}

pub(crate) fn open(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let file = File::open(path).map_err(io_error(path))?;
    let mut reader = BufReader::new(file);
    let mut metadata = Vec::new();
    let mut header_len = 0u64;
    let mut chip_name = None;
    let mut line = Vec::new();
    let mut header_complete = false;
    loop {
        let buf = reader.fill_buf().map_err(io_error(path))?;
        if buf.is_empty() {
            break;
        }
        if buf[0] != b'#' {
            header_complete = true;
            break;
        }
        line.clear();
        let n = reader.read_until(b'\n', &mut line).map_err(io_error(path))?;
        header_len += n as u64;
        if header_len > 16 << 20 {
            return Err(EventError::BadHeader { path: path.to_path_buf(), format: Format::Aedat2, why: "header longer than 16 MiB".into() });
        }
        let text = String::from_utf8_lossy(&line).trim().to_string();
        if let Some(v) = text.strip_prefix("# AEChip:") {
            chip_name = Some(v.trim().to_string());
            metadata.push(("aechip".to_string(), v.trim().to_string()));
        } else if text.starts_with("#!AER-DAT") {
            metadata.push(("version".to_string(), text[2..].to_string()));
        }
    }
    if header_len == 0 {
        return Err(EventError::BadHeader { path: path.to_path_buf(), format: Format::Aedat2, why: "no #!AER-DAT header line".into() });
    }
    if !header_complete {
        metadata.push(("warning".into(), "the file ends inside its header: no events".into()));
    }
    let name = chip_name.clone().unwrap_or_default().to_ascii_lowercase();
    let chip = if name.contains("davis346") {
        Chip::Davis { width: 346, height: 260 }
    } else if name.contains("davis240") || name.contains("sbret10") {
        Chip::Davis { width: 240, height: 180 }
    } else if name.contains("davis640") {
        Chip::Davis { width: 640, height: 480 }
    } else if name.contains("dvs128") || name.contains("tmpdiff128") {
        Chip::Dvs128
    } else if header_complete {
        return Err(EventError::BadHeader {
            path: path.to_path_buf(),
            format: Format::Aedat2,
            why: format!("unsupported AEChip {:?} (supported: DAVIS240/346/640, DVS128)", chip_name.unwrap_or_default()),
        });
    } else {
        Chip::Dvs128
    };
    let geometry = match chip {
        Chip::Davis { width, height } => Geometry { width, height },
        Chip::Dvs128 => Geometry { width: 128, height: 128 },
    };
    let mut file = reader.into_inner();
    file.seek(SeekFrom::Start(header_len)).map_err(io_error(path))?;
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Aedat2, geometry: Some(geometry), metadata };
    Ok((
        info,
        Box::new(Aedat2Decoder {
            input: ChunkReader::new(file, path, header_len),
            chip,
            clock: Clock32::default(),
            stats: DecodeStats::default(),
            path: path.to_path_buf(),
        }),
    ))
}

struct Aedat2Decoder {
    input: ChunkReader,
    chip: Chip,
    clock: Clock32,
    stats: DecodeStats,
    path: PathBuf,
}

impl Decoder for Aedat2Decoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        while out.len() - start < max {
            let avail = self.input.fill(8)?;
            if avail < 8 {
                if avail > 0 {
                    return Err(EventError::Truncated {
                        path: self.path.clone(),
                        format: Format::Aedat2,
                        why: format!("{avail} stray bytes at byte {} (records are 8 bytes)", self.input.offset()),
                    });
                }
                break;
            }
            let bytes = self.input.available();
            let n = (bytes.len() / 8).min(max - (out.len() - start));
            for r in bytes.chunks_exact(8).take(n) {
                let a = u32::from_be_bytes([r[0], r[1], r[2], r[3]]);
                let raw_t = u32::from_be_bytes([r[4], r[5], r[6], r[7]]);
                let t = self.clock.unwrap(raw_t);
                match self.chip {
                    Chip::Davis { width, height } => {
                        if a >> 31 != 0 {
                            self.stats.other_records += 1;
                            continue;
                        }
                        let xf = ((a & 0x003F_F000) >> 12) as i32;
                        let yf = ((a & 0x7FC0_0000) >> 22) as i32;
                        let (x, y) = (width as i32 - 1 - xf, height as i32 - 1 - yf);
                        if x < 0 || y < 0 {
                            self.stats.outside_sensor += 1;
                            continue;
                        }
                        out.push(t, x as u16, y as u16, ((a >> 11) & 1) as u8);
                    }
                    Chip::Dvs128 => out.push(t, ((a >> 8) & 0x7F) as u16, ((a >> 1) & 0x7F) as u16, (a & 1) as u8),
                }
            }
            self.input.consume(n * 8);
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}
