//! Prophesee EVT 2.0: 32-bit words, 6-bit time LSB + TIME_HIGH (bits 33..6).
//!
//! Hand-written for the same reason as EVT3 (streaming, OpenEB wrap semantics); every read is
//! of a complete 4-byte word inside the buffer.

use std::fs::File;
use std::io::{Seek, SeekFrom};
use std::path::Path;

use super::{ChunkReader, DecodeStats, Decoder, EventBatch, EventError, Format, Result, io_error};

const TIME_HIGH_LOOP: i64 = 1 << 34;
const LOOP_THRESHOLD: i64 = (TIME_HIGH_LOOP - 64) - 10 * 64;

pub(crate) struct Evt2Decoder {
    input: ChunkReader,
    state: Evt2State,
}

struct Evt2State {
    time_high: i64,
    have_time: bool,
    loops: i64,
    stats: DecodeStats,
}

impl Evt2Decoder {
    pub(crate) fn new(mut file: File, path: &Path, offset: u64) -> Result<Self> {
        file.seek(SeekFrom::Start(offset)).map_err(io_error(path))?;
        Ok(Self { input: ChunkReader::new(file, path, offset), state: Evt2State { time_high: 0, have_time: false, loops: 0, stats: DecodeStats::default() } })
    }
}

impl Evt2State {
    #[inline(never)]
    fn decode_words(&mut self, bytes: &[u8], out: &mut EventBatch, max: usize) -> usize {
        let target = out.len() + max;
        let n = bytes.len() & !3;
        let mut i = 0;
        while i < n && out.len() < target {
            let w = u32::from_le_bytes([bytes[i], bytes[i + 1], bytes[i + 2], bytes[i + 3]]);
            i += 4;
            match w >> 28 {
                kind @ (0x0 | 0x1) => {
                    if self.have_time {
                        let t = self.time_high + ((w >> 22) & 0x3F) as i64;
                        out.push(t, ((w >> 11) & 0x7FF) as u16, (w & 0x7FF) as u16, kind as u8);
                    } else {
                        self.stats.before_first_time += 1;
                    }
                }
                0x8 => {
                    let mut th = (((w & 0x0FFF_FFFF) as i64) << 6) + self.loops * TIME_HIGH_LOOP;
                    if self.have_time && self.time_high > th && self.time_high - th >= LOOP_THRESHOLD {
                        th += TIME_HIGH_LOOP;
                        self.loops += 1;
                    }
                    self.time_high = th;
                    self.have_time = true;
                }
                0xA | 0xE | 0xF => self.stats.other_records += 1,
                _ => self.stats.corrupt_words += 1,
            }
        }
        i
    }
}

impl Decoder for Evt2Decoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        while out.len() - start < max {
            let avail = self.input.fill(4)?;
            if avail < 4 {
                if avail > 0 {
                    return Err(EventError::Truncated {
                        path: self.input.path().to_path_buf(),
                        format: Format::Evt2,
                        why: format!("the file ends inside a 32-bit word at byte {}", self.input.offset()),
                    });
                }
                break;
            }
            let budget = max - (out.len() - start);
            let used = self.state.decode_words(self.input.available(), out, budget);
            self.input.consume(used);
        }
        Ok(out.len() > start || !self.input.at_eof())
    }

    fn stats(&self) -> DecodeStats {
        self.state.stats
    }
}
