//! Prophesee EVT 3.0: 16-bit stateful words, vectorised x runs, OpenEB time semantics.
//!
//! Hand-written because no maintained Rust crate decodes EVT3 in a streaming, bounded-memory
//! way with OpenEB's exact handling of TIME_HIGH loops and out-of-order TIME_LOW words
//! (the `evt3` crate decodes whole buffers; see `shared/data/README.md` for the decoders that
//! disagree on our fixture). Every word is bounds-checked by construction (the loop walks
//! complete 2-byte words of the buffer only).

use std::fs::File;
use std::io::{Seek, SeekFrom, Write};
use std::path::Path;

use super::{ChunkReader, DecodeStats, Decoder, EventBatch, EventError, Format, Result, io_error};

const TIME_LOOP: i64 = 1 << 24;
/// OpenEB counts a loop when the new time base is below the previous one by at least this.
const LOOP_THRESHOLD: i64 = (TIME_LOOP - 4096) - 10 * 4096;

pub(crate) struct Evt3Decoder {
    input: ChunkReader,
    state: Evt3State,
}

struct Evt3State {
    time_base: i64,
    have_time: bool,
    loops: i64,
    t: i64,
    y: u16,
    base_x: u16,
    vect_pol: u8,
    stats: DecodeStats,
}

impl Evt3Decoder {
    pub(crate) fn new(mut file: File, path: &Path, offset: u64) -> Result<Self> {
        file.seek(SeekFrom::Start(offset)).map_err(io_error(path))?;
        Ok(Self {
            input: ChunkReader::new(file, path, offset),
            state: Evt3State { time_base: 0, have_time: false, loops: 0, t: 0, y: 0, base_x: 0, vect_pol: 0, stats: DecodeStats::default() },
        })
    }
}

impl Evt3State {
    /// Decodes complete words of `bytes` into the output slices (which have room for `cap`
    /// events plus one vector word's 12) until `cap` events were written; returns
    /// (bytes consumed, events written).
    #[inline(never)]
    fn decode_words(&mut self, bytes: &[u8], ot: &mut [i64], ox: &mut [u16], oy: &mut [u16], op: &mut [u8], cap: usize) -> (usize, usize) {
        let (mut t, mut y, mut base_x, mut vpol) = (self.t, self.y, self.base_x, self.vect_pol);
        let mut k = 0usize;
        let mut used = 0usize;
        let ot = &mut ot[..cap + 12];
        let ox = &mut ox[..cap + 12];
        let oy = &mut oy[..cap + 12];
        let op = &mut op[..cap + 12];
        for word in bytes.chunks_exact(2) {
            if k >= cap {
                break;
            }
            used += 2;
            let w = u16::from_le_bytes([word[0], word[1]]);
            let payload = w & 0x0FFF;
            match w >> 12 {
                0x4 | 0x5 => {
                    let (mut mask, width) = if w >> 12 == 0x4 { (payload as u32, 12) } else { ((payload & 0xFF) as u32, 8) };
                    if self.have_time {
                        while mask != 0 {
                            let bit = mask.trailing_zeros() as u16;
                            ot[k] = t;
                            ox[k] = base_x + bit;
                            oy[k] = y;
                            op[k] = vpol;
                            k += 1;
                            mask &= mask - 1;
                        }
                    } else {
                        self.stats.before_first_time += mask.count_ones() as u64;
                    }
                    base_x += width;
                }
                0x6 => t = self.time_base + payload as i64,
                0x0 => y = payload & 0x07FF,
                0x2 => {
                    if self.have_time {
                        ot[k] = t;
                        ox[k] = payload & 0x07FF;
                        oy[k] = y;
                        op[k] = (payload >> 11) as u8;
                        k += 1;
                    } else {
                        self.stats.before_first_time += 1;
                    }
                }
                0x3 => {
                    base_x = payload & 0x07FF;
                    vpol = (payload >> 11) as u8;
                }
                0x8 => {
                    let mut base = ((payload as i64) << 12) + self.loops * TIME_LOOP;
                    if self.have_time && self.time_base > base && self.time_base - base >= LOOP_THRESHOLD {
                        base += TIME_LOOP;
                        self.loops += 1;
                    }
                    self.time_base = base;
                    self.have_time = true;
                    t = base;
                }
                0xA | 0xD | 0xE | 0x7 | 0xF => self.stats.other_records += 1,
                _ => self.stats.corrupt_words += 1,
            }
        }
        self.t = t;
        self.y = y;
        self.base_x = base_x;
        self.vect_pol = vpol;
        (used, k)
    }
}

impl Decoder for Evt3Decoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        // Write straight into the batch's columns: sized for the budget (+12 for one vector
        // word), truncated to what was produced.
        let room = start + max + 12;
        out.t.resize(room, 0);
        out.x.resize(room, 0);
        out.y.resize(room, 0);
        out.p.resize(room, 0);
        let mut len = start;
        while len - start < max {
            let avail = self.input.fill(2)?;
            if avail < 2 {
                if avail == 1 {
                    out.truncate(len);
                    return Err(EventError::Truncated {
                        path: self.input.path().to_path_buf(),
                        format: Format::Evt3,
                        why: format!("the file ends inside a 16-bit word at byte {}", self.input.offset()),
                    });
                }
                break;
            }
            let cap = max - (len - start);
            let (used, made) = self.state.decode_words(self.input.available(), &mut out.t[len..], &mut out.x[len..], &mut out.y[len..], &mut out.p[len..], cap);
            len += made;
            self.input.consume(used);
        }
        out.truncate(len);
        Ok(len > start || !self.input.at_eof())
    }

    fn stats(&self) -> DecodeStats {
        self.state.stats
    }
}

/// Writes events as a Prophesee RAW EVT 3.0 file (header with geometry, then words), for
/// the simulator and for tests. Uses VECT_12 words for runs of same-polarity events on a row,
/// like the sensor does.
pub struct Evt3Writer<W: Write> {
    out: W,
    words: Vec<u16>,
    time_high: Option<i64>,
    time_low: i64,
    y: Option<u16>,
    last_t: i64,
}

impl<W: Write> Evt3Writer<W> {
    /// Starts a file: writes the `%` header for a `width` x `height` sensor.
    pub fn new(mut out: W, width: u16, height: u16) -> std::io::Result<Self> {
        write!(out, "% evt 3.0\n% format EVT3;height={height};width={width}\n% geometry {width}x{height}\n% integrator_name evrecon\n% end\n")?;
        Ok(Self { out, words: Vec::with_capacity(1 << 16), time_high: None, time_low: -1, y: None, last_t: i64::MIN })
    }

    /// Appends a batch (times must not decrease; t < 0 is not representable).
    pub fn write_batch(&mut self, batch: &EventBatch) -> std::io::Result<()> {
        let n = batch.len();
        let mut i = 0;
        while i < n {
            let t = batch.t[i];
            if t < 0 || t < self.last_t {
                return Err(std::io::Error::new(
                    std::io::ErrorKind::InvalidInput,
                    format!("EVT3 writer: event {i} has t = {t} us, before {} us or negative", self.last_t),
                ));
            }
            self.last_t = t;
            self.set_time(t);
            let y = batch.y[i];
            if self.y != Some(y) {
                self.words.push(y & 0x07FF);
                self.y = Some(y);
            }
            // Group the following events with the same t, y and polarity into a vector run.
            let (x0, p) = (batch.x[i], batch.p[i]);
            let mut j = i + 1;
            let mut mask: u32 = 1;
            while j < n && batch.t[j] == t && batch.y[j] == y && batch.p[j] == p {
                let dx = batch.x[j] as i32 - x0 as i32;
                if !(1..12).contains(&dx) || mask & (1 << dx) != 0 {
                    break;
                }
                mask |= 1 << dx;
                j += 1;
            }
            if j - i >= 2 {
                self.words.push(0x3000 | ((p as u16 & 1) << 11) | (x0 & 0x07FF));
                self.words.push(0x4000 | mask as u16);
            } else {
                self.words.push(0x2000 | ((p as u16 & 1) << 11) | (x0 & 0x07FF));
            }
            i = j;
            if self.words.len() >= 1 << 15 {
                self.flush_words()?;
            }
        }
        Ok(())
    }

    fn set_time(&mut self, t: i64) {
        let full_high = t >> 12;
        if self.time_high != Some(full_high) {
            // Decoders detect a loop of the 24-bit clock only from consecutive TIME_HIGH values
            // (a drop of nearly a whole loop), so emit every 4096 us step, as the sensor does.
            let mut h = self.time_high.map(|h| h + 1).unwrap_or(full_high);
            while h <= full_high {
                self.words.push(0x8000 | (h & 0xFFF) as u16);
                h += 1;
            }
            self.time_high = Some(full_high);
            self.time_low = -1;
        }
        let low = t & 0xFFF;
        if self.time_low != low {
            self.words.push(0x6000 | low as u16);
            self.time_low = low;
        }
    }

    fn flush_words(&mut self) -> std::io::Result<()> {
        let bytes: Vec<u8> = self.words.iter().flat_map(|w| w.to_le_bytes()).collect();
        self.out.write_all(&bytes)?;
        self.words.clear();
        Ok(())
    }

    /// Writes what is buffered and returns the inner writer.
    pub fn finish(mut self) -> std::io::Result<W> {
        self.flush_words()?;
        self.out.flush()?;
        Ok(self.out)
    }
}
