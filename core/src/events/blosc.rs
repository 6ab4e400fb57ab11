//! Blosc1 chunk decoding for HDF5 filter 32001 (DSEC's Blosc + zstd, also lz4).
//!
//! Hand-written because no Rust crate decodes Blosc1 frames in pure Rust (the `blosc` crate
//! binds c-blosc, which would bring a C build and a system library); the codecs underneath are
//! the well-kept `zstd` and `lz4_flex` crates. Layout per c-blosc `blosc/blosc.c` (`blosc_d`):
//! a 16-byte header, `nblocks` i32 block offsets, then per block one stream (or `typesize`
//! split streams) each prefixed by its i32 compressed size. Every offset and length is checked
//! against the input before use.

/// The largest decompressed frame accepted. c-blosc allows 2 GiB, but HDF5 writers cut data
/// into chunks of a few MiB (DSEC's are well under 1 MiB); a frame claiming more is corrupt,
/// and must not cost gigabytes of memory before that shows (found by fuzzing).
const MAX_FRAME_BYTES: usize = 256 << 20;

/// Decodes one Blosc1 frame. `chunk_bytes`: the uncompressed chunk size the dataset's filter
/// parameters give (HDF5 Blosc filter `cd_values[3]`), when they give one.
pub(crate) fn decode(src: &[u8], chunk_bytes: Option<usize>) -> Result<Vec<u8>, String> {
    if src.len() < 16 {
        return Err(format!("blosc frame of {} bytes is shorter than its 16-byte header", src.len()));
    }
    let rd = |o: usize| -> Result<usize, String> {
        src.get(o..o + 4)
            .map(|b| u32::from_le_bytes([b[0], b[1], b[2], b[3]]) as usize)
            .ok_or_else(|| format!("blosc offset {o} beyond the {}-byte frame", src.len()))
    };
    let version = src[0];
    let flags = src[2];
    let typesize = (src[3] as usize).max(1);
    let (nbytes, blocksize, cbytes) = (rd(4)?, rd(8)?, rd(12)?);
    if version == 0 || version > 4 {
        return Err(format!("blosc format version {version} is not Blosc1"));
    }
    if cbytes > src.len() {
        return Err(format!("blosc frame claims {cbytes} bytes, has {}", src.len()));
    }
    if nbytes > MAX_FRAME_BYTES {
        return Err(format!("blosc frame claims {nbytes} decompressed bytes (at most {MAX_FRAME_BYTES} are accepted)"));
    }
    if let Some(chunk) = chunk_bytes.filter(|&c| nbytes > c) {
        return Err(format!("blosc frame claims {nbytes} decompressed bytes, more than the dataset's {chunk}-byte chunks"));
    }
    if flags & 0x02 != 0 {
        return src.get(16..16 + nbytes).map(<[u8]>::to_vec).ok_or_else(|| "truncated memcpy'd blosc frame".to_string());
    }
    if nbytes == 0 {
        return Ok(Vec::new());
    }
    if blocksize == 0 || blocksize > nbytes.max(1).next_power_of_two().max(1 << 16) * 2 && blocksize > nbytes {
        return Err(format!("blosc block size {blocksize} is impossible for {nbytes} bytes"));
    }
    if flags & 0x04 != 0 {
        return Err("blosc bit-shuffle is not supported (only byte shuffle)".into());
    }
    let codec = (flags & 0xe0) >> 5;
    let dont_split = flags & 0x10 != 0;
    let doshuffle = flags & 0x01 != 0 && typesize > 1;
    let nblocks = nbytes.div_ceil(blocksize);
    let mut out = vec![0u8; nbytes];
    let mut tmp = vec![0u8; blocksize];
    for b in 0..nblocks {
        let bsize = if b == nblocks - 1 && nbytes % blocksize != 0 { nbytes % blocksize } else { blocksize };
        let leftover = bsize != blocksize;
        let nsplits = if !dont_split && !leftover && typesize <= 16 && blocksize / typesize >= 128 { typesize } else { 1 };
        let neblock = bsize / nsplits;
        let mut p = rd(16 + 4 * b)?;
        for s in 0..nsplits {
            let cb = rd(p)?;
            p += 4;
            let csrc = src.get(p..p + cb).ok_or_else(|| format!("blosc block {b} stream {s} runs past the frame"))?;
            let dst = &mut tmp[s * neblock..(s + 1) * neblock];
            if cb == neblock {
                dst.copy_from_slice(csrc);
            } else {
                let n = match codec {
                    1 => lz4_flex::block::decompress_into(csrc, dst).map_err(|e| format!("blosc lz4 block {b}: {e}"))?,
                    4 => ZSTD.with(|z| match &mut *z.borrow_mut() {
                        Ok(z) => z.decompress_to_buffer(csrc, dst).map_err(|e| format!("blosc zstd block {b}: {e}")),
                        Err(e) => Err(format!("blosc zstd: no decompression context: {e}")),
                    })?,
                    0 => return Err("blosc codec blosclz is not supported (lz4 and zstd are)".into()),
                    2 => return Err("blosc codec snappy is not supported (lz4 and zstd are)".into()),
                    3 => return Err("blosc codec zlib is not supported (lz4 and zstd are)".into()),
                    c => return Err(format!("unknown blosc codec {c}")),
                };
                if n != neblock {
                    return Err(format!("blosc block {b} decoded to {n} bytes, expected {neblock}"));
                }
            }
            p += cb;
        }
        let o = &mut out[b * blocksize..b * blocksize + bsize];
        if doshuffle {
            let ne = bsize / typesize;
            unshuffle(&tmp[..ne * typesize], typesize, &mut o[..ne * typesize]);
            o[ne * typesize..].copy_from_slice(&tmp[ne * typesize..bsize]);
        } else {
            o.copy_from_slice(&tmp[..bsize]);
        }
    }
    Ok(out)
}

thread_local! {
    /// One zstd decompression context per thread: creating one per block was 3 % of reading a
    /// DSEC file.
    static ZSTD: std::cell::RefCell<std::io::Result<zstd::bulk::Decompressor<'static>>> = std::cell::RefCell::new(zstd::bulk::Decompressor::new());
}

/// Undoes Blosc's byte shuffle: `src` holds byte j of every element in plane j. The common
/// element sizes read the planes side by side (so the loop vectorises); others go byte by byte.
fn unshuffle(src: &[u8], typesize: usize, out: &mut [u8]) {
    let ne = src.len() / typesize;
    match typesize {
        2 => {
            let (a, b) = src.split_at(ne);
            for ((o, a), b) in out.chunks_exact_mut(2).zip(a).zip(b) {
                o.copy_from_slice(&[*a, *b]);
            }
        }
        4 => {
            let (a, rest) = src.split_at(ne);
            let (b, rest) = rest.split_at(ne);
            let (c, d) = rest.split_at(ne);
            for ((((o, a), b), c), d) in out.chunks_exact_mut(4).zip(a).zip(b).zip(c).zip(d) {
                o.copy_from_slice(&[*a, *b, *c, *d]);
            }
        }
        8 => {
            let planes: Vec<&[u8]> = src.chunks_exact(ne).collect();
            for (i, o) in out.chunks_exact_mut(8).enumerate() {
                for (j, plane) in planes.iter().enumerate() {
                    o[j] = plane[i];
                }
            }
        }
        _ => {
            for i in 0..ne {
                for j in 0..typesize {
                    out[i * typesize + j] = src[j * ne + i];
                }
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn garbage_frames_error_without_panicking() {
        let mut frame = vec![2u8, 1, 0x91, 8];
        frame.extend_from_slice(&800u32.to_le_bytes());
        frame.extend_from_slice(&800u32.to_le_bytes());
        frame.extend_from_slice(&40u32.to_le_bytes());
        frame.extend_from_slice(&[0xff; 24]);
        assert!(decode(&frame, None).is_err());
        assert!(decode(&frame[..10], None).is_err());
        for cut in 0..frame.len() {
            let _ = decode(&frame[..cut], None);
        }
    }

    /// A frame that claims more than a chunk can hold is refused before anything that size is
    /// allocated (the fuzzed DSEC file claimed 2 GiB).
    #[test]
    fn oversized_frames_are_refused_before_allocating() {
        let mut frame = vec![2u8, 1, 0x01, 4];
        frame.extend_from_slice(&(1u32 << 31).to_le_bytes());
        frame.extend_from_slice(&(1u32 << 16).to_le_bytes());
        frame.extend_from_slice(&40u32.to_le_bytes());
        frame.extend_from_slice(&[0; 24]);
        assert!(decode(&frame, None).unwrap_err().contains("at most"));
        frame[4..8].copy_from_slice(&(1u32 << 20).to_le_bytes());
        assert!(decode(&frame, Some(1 << 16)).unwrap_err().contains("65536-byte chunks"));
    }

    #[test]
    fn unshuffle_inverts_the_byte_shuffle_for_every_element_size() {
        for typesize in 1..=9 {
            let ne = 37;
            let elements: Vec<u8> = (0..ne * typesize).map(|i| (i * 7 + typesize) as u8).collect();
            let mut shuffled = vec![0u8; elements.len()];
            for i in 0..ne {
                for j in 0..typesize {
                    shuffled[j * ne + i] = elements[i * typesize + j];
                }
            }
            let mut out = vec![0u8; elements.len()];
            unshuffle(&shuffled, typesize, &mut out);
            assert_eq!(out, elements, "typesize {typesize}");
        }
    }
}
