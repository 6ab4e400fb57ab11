//! N-MNIST / N-Caltech101 `.bin`: 5-byte big-endian records, `y == 240` = 2^13 us overflow
//! (as `tonic.io.read_mnist_file`). Hand-written: no Rust crate reads it.

use std::fs::File;
use std::path::Path;

use super::{ChunkReader, DecodeStats, Decoder, EventBatch, EventError, Format, Result, StreamInfo, io_error};

pub(crate) fn open(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let file = File::open(path).map_err(io_error(path))?;
    let len = file.metadata().map_err(io_error(path))?.len();
    if len % 5 != 0 {
        return Err(EventError::Truncated {
            path: path.to_path_buf(),
            format: Format::Nmnist,
            why: format!("{len} bytes is not a whole number of 5-byte records"),
        });
    }
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Nmnist, geometry: None, metadata: vec![] };
    Ok((info, Box::new(NmnistDecoder { input: ChunkReader::new(file, path, 0), offset_us: 0, stats: DecodeStats::default() })))
}

struct NmnistDecoder {
    input: ChunkReader,
    offset_us: i64,
    stats: DecodeStats,
}

impl Decoder for NmnistDecoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        while out.len() - start < max {
            if self.input.fill(5)? < 5 {
                break;
            }
            let bytes = self.input.available();
            let mut used = 0;
            for r in bytes.chunks_exact(5) {
                if out.len() - start >= max {
                    break;
                }
                used += 5;
                if r[1] == 240 {
                    self.offset_us += 1 << 13;
                    self.stats.other_records += 1;
                    continue;
                }
                let t = (((r[2] & 0x7F) as i64) << 16) | ((r[3] as i64) << 8) | r[4] as i64;
                out.push(t + self.offset_us, r[0] as u16, r[1] as u16, r[2] >> 7);
            }
            self.input.consume(used);
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}
