//! iniVation AEDAT 4.0: magic, a FlatBuffer `IOHeader` with the stream description (XML),
//! then packets `(stream id, size, compressed size-prefixed FlatBuffer)`. Only the event
//! stream (`EVTS`) is decoded; IMU, frame and trigger packets are skipped and counted.

use std::fs::File;
use std::io::{Read, Seek, SeekFrom};
use std::path::{Path, PathBuf};

use super::aedat4_generated::aedat_4 as fb;
use super::{DecodeStats, Decoder, EventBatch, EventError, Format, Geometry, Result, StreamInfo, io_error};

const MAGIC: &[u8] = b"#!AER-DAT4.0\r\n";
/// Packets of real recordings are kilobytes to a few megabytes; anything larger is corrupt.
const MAX_PACKET_BYTES: u64 = 256 << 20;
const MAX_HEADER_BYTES: u32 = 16 << 20;

#[derive(Clone, Copy, Debug, PartialEq)]
enum Compression {
    None,
    Lz4,
    Zstd,
}

pub(crate) fn open(path: &Path) -> Result<(StreamInfo, Box<dyn Decoder>)> {
    let bad = |why: String| EventError::BadHeader { path: path.to_path_buf(), format: Format::Aedat4, why };
    let mut file = File::open(path).map_err(io_error(path))?;
    let file_len = file.metadata().map_err(io_error(path))?.len();
    let mut magic = [0u8; 14];
    file.read_exact(&mut magic).map_err(|_| bad("shorter than the 14-byte magic".into()))?;
    if magic != MAGIC {
        return Err(bad(format!("magic is {:?}, expected \"#!AER-DAT4.0\\r\\n\"", String::from_utf8_lossy(&magic))));
    }
    let mut len4 = [0u8; 4];
    file.read_exact(&mut len4).map_err(|_| bad("no header length after the magic".into()))?;
    let header_len = u32::from_le_bytes(len4);
    if header_len > MAX_HEADER_BYTES || 18 + header_len as u64 > file_len {
        return Err(bad(format!("header length {header_len} at byte 14 is beyond the file ({file_len} bytes)")));
    }
    // The header is a size-prefixed flatbuffer: keep the prefix so alignment is relative to it.
    let mut header = vec![0u8; 4 + header_len as usize];
    header[..4].copy_from_slice(&len4);
    file.read_exact(&mut header[4..]).map_err(io_error(path))?;
    let io_header = flatbuffers::size_prefixed_root::<fb::IOHeader>(&header).map_err(|e| bad(format!("IOHeader flatbuffer at byte 14: {e}")))?;
    let compression = match io_header.compression().0 {
        0 => Compression::None,
        1 | 2 => Compression::Lz4,
        3 | 4 => Compression::Zstd,
        c => return Err(bad(format!("unknown compression type {c}"))),
    };
    let description = io_header.info_node().unwrap_or("");
    let streams = parse_streams(description).map_err(|e| bad(format!("stream description XML: {e}")))?;
    let events = streams.iter().find(|s| s.type_id == "EVTS").ok_or_else(|| bad("no event stream (typeIdentifier EVTS) in the file".into()))?;
    let geometry = match (events.size_x, events.size_y) {
        (Some(w), Some(h)) => Some(Geometry::checked(w, h).ok_or_else(|| bad(format!("event stream claims {w}x{h} pixels")))?),
        _ => None,
    };
    let mut metadata = vec![("compression".to_string(), format!("{compression:?}"))];
    if let Some(s) = &events.source {
        metadata.push(("source".into(), s.clone()));
    }
    if let Some(o) = events.ts_offset {
        metadata.push(("ts_offset".into(), o.to_string()));
    }
    for s in &streams {
        metadata.push((format!("stream {}", s.id), s.type_id.clone()));
    }
    let data_end = match io_header.data_table_position() {
        p if p > 0 && (p as u64) <= file_len => p as u64,
        _ => file_len,
    };
    let offset = 18 + header_len as u64;
    file.seek(SeekFrom::Start(offset)).map_err(io_error(path))?;
    let info = StreamInfo { path: path.to_path_buf(), format: Format::Aedat4, geometry, metadata };
    Ok((
        info,
        Box::new(Aedat4Decoder {
            file: std::io::BufReader::with_capacity(1 << 20, file),
            path: path.to_path_buf(),
            offset,
            data_end,
            compression,
            event_stream: events.id,
            packet: Vec::new(),
            decompressed: Vec::new(),
            pending: EventBatch::default(),
            pending_pos: 0,
            stats: DecodeStats::default(),
        }),
    ))
}

struct StreamDesc {
    id: i32,
    type_id: String,
    size_x: Option<u64>,
    size_y: Option<u64>,
    source: Option<String>,
    ts_offset: Option<i64>,
}

fn parse_streams(xml: &str) -> std::result::Result<Vec<StreamDesc>, String> {
    let doc = roxmltree::Document::parse(xml).map_err(|e| e.to_string())?;
    let out_info = doc.descendants().find(|n| n.has_tag_name("node") && n.attribute("name") == Some("outInfo")).ok_or("no outInfo node")?;
    let attr = |node: roxmltree::Node, key: &str| -> Option<String> {
        node.children().find(|c| c.has_tag_name("attr") && c.attribute("key") == Some(key)).and_then(|c| c.text()).map(|s| s.trim().to_string())
    };
    let mut streams = Vec::new();
    for node in out_info.children().filter(|n| n.has_tag_name("node")) {
        let Some(id) = node.attribute("name").and_then(|s| s.parse::<i32>().ok()) else { continue };
        let info = node.children().find(|c| c.has_tag_name("node") && c.attribute("name") == Some("info"));
        streams.push(StreamDesc {
            id,
            type_id: attr(node, "typeIdentifier").unwrap_or_default(),
            size_x: info.and_then(|i| attr(i, "sizeX")).and_then(|s| s.parse().ok()),
            size_y: info.and_then(|i| attr(i, "sizeY")).and_then(|s| s.parse().ok()),
            source: info.and_then(|i| attr(i, "source")),
            ts_offset: info.and_then(|i| attr(i, "tsOffset")).and_then(|s| s.parse().ok()),
        });
    }
    Ok(streams)
}

struct Aedat4Decoder {
    file: std::io::BufReader<File>,
    path: PathBuf,
    offset: u64,
    data_end: u64,
    compression: Compression,
    event_stream: i32,
    packet: Vec<u8>,
    decompressed: Vec<u8>,
    pending: EventBatch,
    pending_pos: usize,
    stats: DecodeStats,
}

impl Aedat4Decoder {
    fn corrupt(&self, at: u64, why: String) -> EventError {
        EventError::Corrupt { path: self.path.clone(), format: Format::Aedat4, location: format!("byte {at}"), why }
    }

    /// Reads the next event packet into `pending`; `Ok(false)` at the end of the data.
    fn next_event_packet(&mut self) -> Result<bool> {
        loop {
            if self.offset >= self.data_end {
                return Ok(false);
            }
            let at = self.offset;
            if self.data_end - at < 8 {
                return Err(EventError::Truncated {
                    path: self.path.clone(),
                    format: Format::Aedat4,
                    why: format!("{} stray bytes at byte {at}, shorter than a packet header", self.data_end - at),
                });
            }
            let mut head = [0u8; 8];
            self.file.read_exact(&mut head).map_err(io_error(&self.path))?;
            let stream = i32::from_le_bytes(head[0..4].try_into().expect("4 bytes"));
            let size = i32::from_le_bytes(head[4..8].try_into().expect("4 bytes"));
            if size < 0 || size as u64 > MAX_PACKET_BYTES || at + 8 + size as u64 > self.data_end {
                return Err(if size >= 0 && at + 8 + size as u64 > self.data_end && (size as u64) <= MAX_PACKET_BYTES {
                    EventError::Truncated {
                        path: self.path.clone(),
                        format: Format::Aedat4,
                        why: format!("packet at byte {at} claims {size} bytes but the file ends first"),
                    }
                } else {
                    self.corrupt(at, format!("packet size {size} is impossible"))
                });
            }
            self.offset = at + 8 + size as u64;
            if stream != self.event_stream {
                self.file.seek_relative(size as i64).map_err(io_error(&self.path))?;
                self.stats.other_records += 1;
                continue;
            }
            self.packet.resize(size as usize, 0);
            self.file.read_exact(&mut self.packet).map_err(io_error(&self.path))?;
            self.decompressed.clear();
            let limit = MAX_PACKET_BYTES * 4;
            let result = match self.compression {
                Compression::None => {
                    self.decompressed.extend_from_slice(&self.packet);
                    Ok(0)
                }
                Compression::Lz4 => lz4_flex::frame::FrameDecoder::new(&self.packet[..]).take(limit).read_to_end(&mut self.decompressed),
                Compression::Zstd => zstd::stream::read::Decoder::new(&self.packet[..]).and_then(|d| d.take(limit).read_to_end(&mut self.decompressed)),
            };
            result.map_err(|e| self.corrupt(at, format!("{:?} packet does not decompress: {e}", self.compression)))?;
            let buf = &self.decompressed;
            if buf.len() < 12 || &buf[8..12] != b"EVTS" {
                return Err(self.corrupt(at, "event packet lacks the EVTS flatbuffer identifier".into()));
            }
            let packet = fb::size_prefixed_root_as_event_packet(buf).map_err(|e| self.corrupt(at, format!("event packet flatbuffer: {e}")))?;
            self.pending.clear();
            self.pending_pos = 0;
            if let Some(elements) = packet.elements() {
                for e in elements.iter() {
                    let (x, y) = (e.x(), e.y());
                    if x < 0 || y < 0 {
                        self.stats.outside_sensor += 1;
                        continue;
                    }
                    self.pending.push(e.t(), x as u16, y as u16, e.on() as u8);
                }
            }
            return Ok(true);
        }
    }
}

impl Decoder for Aedat4Decoder {
    fn decode(&mut self, out: &mut EventBatch, max: usize) -> Result<bool> {
        let start = out.len();
        while out.len() - start < max {
            if self.pending_pos >= self.pending.len() && !self.next_event_packet()? {
                break;
            }
            let take = (self.pending.len() - self.pending_pos).min(max - (out.len() - start));
            out.extend_from(&self.pending, self.pending_pos..self.pending_pos + take);
            self.pending_pos += take;
        }
        Ok(out.len() > start)
    }

    fn stats(&self) -> DecodeStats {
        self.stats
    }
}

#[cfg(test)]
mod zstd_tests {
    use std::io::Read;

    use super::fb;

    /// The shipped AEDAT4 recordings are LZ4; a zstd file is made from one by recompressing
    /// every packet (and rewriting the header's compression type): it must decode to the
    /// very same events.
    #[test]
    fn a_zstd_copy_decodes_to_the_same_events() {
        let src = evrecon_tests::shared("data/tonic/sample.aedat4");
        let bytes = std::fs::read(&src).unwrap();
        let header_len = u32::from_le_bytes(bytes[14..18].try_into().unwrap()) as usize;
        let header = flatbuffers::size_prefixed_root::<fb::IOHeader>(&bytes[14..18 + header_len]).unwrap();
        assert!(matches!(header.compression().0, 1 | 2), "the source is expected to be LZ4");
        let mut fbb = flatbuffers::FlatBufferBuilder::new();
        let info = fbb.create_string(header.info_node().unwrap_or(""));
        let root = fb::IOHeader::create(&mut fbb, &fb::IOHeaderArgs { compression: fb::CompressionType::ZSTD, data_table_position: -1, info_node: Some(info) });
        fbb.finish_size_prefixed(root, None);
        let mut out = b"#!AER-DAT4.0\r\n".to_vec();
        out.extend_from_slice(fbb.finished_data());
        let end = match header.data_table_position() {
            p if p > 0 => p as usize,
            _ => bytes.len(),
        };
        let mut at = 18 + header_len;
        let mut packets = 0;
        while at + 8 <= end {
            let stream = &bytes[at..at + 4];
            let size = u32::from_le_bytes(bytes[at + 4..at + 8].try_into().unwrap()) as usize;
            let mut raw = Vec::new();
            lz4_flex::frame::FrameDecoder::new(&bytes[at + 8..at + 8 + size]).read_to_end(&mut raw).unwrap();
            let packed = zstd::encode_all(&raw[..], 3).unwrap();
            out.extend_from_slice(stream);
            out.extend_from_slice(&(packed.len() as u32).to_le_bytes());
            out.extend_from_slice(&packed);
            at += 8 + size;
            packets += 1;
        }
        assert!(packets > 1);
        let dir = tempfile::tempdir().unwrap();
        let copy = dir.path().join("sample_zstd.aedat4");
        std::fs::write(&copy, &out).unwrap();
        let read_all = |p: &std::path::Path| {
            let mut s = crate::events::open(p).unwrap();
            let mut all = crate::events::EventBatch::default();
            let mut b = crate::events::EventBatch::default();
            while s.next_batch(&mut b).unwrap() {
                all.x.extend_from_slice(&b.x);
                all.y.extend_from_slice(&b.y);
                all.t.extend_from_slice(&b.t);
                all.p.extend_from_slice(&b.p);
            }
            (s.info().metadata.clone(), all)
        };
        let (meta_lz4, a) = read_all(&src);
        let (meta_zstd, b) = read_all(&copy);
        assert!(meta_lz4.iter().any(|(k, v)| k == "compression" && v == "Lz4"));
        assert!(meta_zstd.iter().any(|(k, v)| k == "compression" && v == "Zstd"));
        assert!(!a.t.is_empty());
        assert_eq!((a.x, a.y, a.t, a.p), (b.x, b.y, b.t, b.p));
    }
}
