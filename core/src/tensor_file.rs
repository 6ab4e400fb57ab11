//! Writing safetensors files whose main tensor grows frame by frame, without holding it in
//! memory.
//!
//! The `safetensors` crate serialises from in-memory views only; a recording's frames do not
//! fit in memory, so this writer streams the frames to a spool file and writes the (tiny JSON)
//! header once the shape is known. The layout is the documented safetensors one (u64 header
//! length, JSON header, little-endian data) and tests read it back with the `safetensors`
//! crate.

use std::collections::BTreeMap;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};

/// Streams `[N, ...frame_shape]` f32 frames plus small per-frame i64 tensors into one
/// safetensors file.
pub struct FrameTensorWriter {
    path: PathBuf,
    tmp_path: PathBuf,
    spool: Option<BufWriter<File>>,
    name: String,
    frame_shape: Vec<usize>,
    frames: usize,
    per_frame_i64: BTreeMap<String, Vec<i64>>,
    metadata: BTreeMap<String, String>,
}

impl FrameTensorWriter {
    /// Starts writing `path` (first to a temporary name beside it). Each frame of tensor
    /// `name` has shape `frame_shape`.
    pub fn create(path: &Path, name: &str, frame_shape: &[usize]) -> std::io::Result<Self> {
        let tmp_path = path.with_extension("safetensors.spool");
        let spool_file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(&tmp_path)?;
        let spool = BufWriter::with_capacity(1 << 20, spool_file);
        Ok(Self {
            path: path.to_path_buf(),
            tmp_path,
            spool: Some(spool),
            name: name.to_string(),
            frame_shape: frame_shape.to_vec(),
            frames: 0,
            per_frame_i64: BTreeMap::new(),
            metadata: BTreeMap::new(),
        })
    }

    /// Adds a string to the file's `__metadata__`.
    pub fn set_metadata(&mut self, key: &str, value: &str) {
        self.metadata.insert(key.to_string(), value.to_string());
    }

    /// Appends one frame (its length must match the frame shape) and its per-frame scalars.
    pub fn push(&mut self, data: &[f32], scalars: &[(&str, i64)]) -> std::io::Result<()> {
        let want: usize = self.frame_shape.iter().product();
        if data.len() != want {
            return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("frame has {} values, expected {want}", data.len())));
        }
        let spool = self.spool.as_mut().expect("spool is open until finish");
        for v in data {
            spool.write_all(&v.to_le_bytes())?;
        }
        for (k, v) in scalars {
            self.per_frame_i64.entry(k.to_string()).or_default().push(*v);
        }
        self.frames += 1;
        Ok(())
    }

    /// Number of frames written.
    pub fn frames(&self) -> usize {
        self.frames
    }

    /// Writes the header and data to a temporary file and renames it into place.
    pub fn finish(mut self) -> std::io::Result<PathBuf> {
        let spool = self.spool.take().expect("spool is open until finish");
        let mut spool = spool.into_inner().map_err(|e| e.into_error())?;
        spool.flush()?;
        let frame_bytes = self.frame_shape.iter().product::<usize>() * 4;
        let main_bytes = frame_bytes * self.frames;
        let mut shape = vec![self.frames];
        shape.extend(&self.frame_shape);
        // The main tensor first so it is page-aligned-ish and mmap-friendly.
        let mut layout: Vec<(&str, &str, Vec<usize>)> = vec![(&self.name, "F32", shape)];
        layout.extend(self.per_frame_i64.iter().map(|(k, v)| (k.as_str(), "I64", vec![v.len()])));
        let prefix = safetensors_prefix(&self.metadata, &layout)?;
        crate::atomic::write_with(&self.path, |out| {
            out.write_all(&prefix)?;
            spool.seek(SeekFrom::Start(0))?;
            let copied = std::io::copy(&mut (&mut spool).take(main_bytes as u64), out)?;
            if copied != main_bytes as u64 {
                return Err(std::io::Error::other("frame spool is shorter than the frames written"));
            }
            for v in self.per_frame_i64.values() {
                for x in v {
                    out.write_all(&x.to_le_bytes())?;
                }
            }
            Ok(())
        })?;
        drop(spool);
        Ok(self.path.clone())
    }
}

impl Drop for FrameTensorWriter {
    fn drop(&mut self) {
        // On an error path (finish not reached) the spool must not be left behind.
        let _ = std::fs::remove_file(&self.tmp_path);
    }
}

/// The start of a safetensors file (u64 header length, then the JSON header padded with
/// spaces so the data starts 8-byte aligned, as the reference writer does) for tensors laid
/// out back to back in `tensors` order: `(name, dtype, shape)`, dtype `U8`, `F32`, `F64` or `I64`.
/// For writers that stream the data after it; the `safetensors` crate serialises only from
/// memory.
pub fn safetensors_prefix(metadata: &BTreeMap<String, String>, tensors: &[(&str, &str, Vec<usize>)]) -> std::io::Result<Vec<u8>> {
    let mut header = serde_json::Map::new();
    if !metadata.is_empty() {
        header.insert("__metadata__".into(), serde_json::to_value(metadata)?);
    }
    let mut offset = 0usize;
    for (name, dtype, shape) in tensors {
        let size = match *dtype {
            "U8" => 1,
            "F32" => 4,
            "F64" | "I64" => 8,
            other => return Err(std::io::Error::new(std::io::ErrorKind::InvalidInput, format!("safetensors_prefix: dtype {other} not supported"))),
        };
        let bytes = size * shape.iter().product::<usize>();
        header.insert(name.to_string(), serde_json::json!({ "dtype": dtype, "shape": shape, "data_offsets": [offset, offset + bytes] }));
        offset += bytes;
    }
    let mut json = serde_json::to_vec(&serde_json::Value::Object(header))?;
    while json.len() % 8 != 0 {
        json.push(b' ');
    }
    let mut out = (json.len() as u64).to_le_bytes().to_vec();
    out.extend(json);
    Ok(out)
}

/// Writes `bytes` to `path` through a temporary name beside it, so a crash never leaves a
/// half-written file under the final name. The error names the file.
pub fn write_atomic(path: &Path, bytes: &[u8]) -> Result<(), crate::file_error::FileError> {
    crate::atomic::write_bytes(path, bytes).map_err(|e| crate::file_error::FileError::output(path, e))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn round_trips_through_the_safetensors_crate() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("f.safetensors");
        let mut w = FrameTensorWriter::create(&path, "frames", &[3, 2, 2]).unwrap();
        w.set_metadata("repr", "tencode");
        for i in 0..5 {
            let data: Vec<f32> = (0..12).map(|k| (i * 12 + k) as f32).collect();
            w.push(&data, &[("t_start_us", i as i64 * 10), ("t_end_us", i as i64 * 10 + 10)]).unwrap();
        }
        w.finish().unwrap();
        let bytes = std::fs::read(&path).unwrap();
        let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
        let f = st.tensor("frames").unwrap();
        assert_eq!(f.shape(), &[5, 3, 2, 2]);
        let vals: Vec<f32> = f.data().chunks_exact(4).map(|c| f32::from_le_bytes(c.try_into().unwrap())).collect();
        assert_eq!(vals, (0..60).map(|v| v as f32).collect::<Vec<_>>());
        let t = st.tensor("t_end_us").unwrap();
        assert_eq!(t.data()[8 * 4..8 * 4 + 8], 50i64.to_le_bytes());
        let entries: Vec<_> = std::fs::read_dir(dir.path()).unwrap().map(|e| e.unwrap().file_name()).collect();
        assert_eq!(entries.len(), 1, "no spool or partial file left: {entries:?}");
    }
}
