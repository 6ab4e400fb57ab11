//! Writing events in DSEC's HDF5 layout (`/events/{x,y,p,t}` with `t` in microseconds relative
//! to `/t_offset`, plus `/ms_to_idx`), through libhdf5 (`hdf5-metno`; the pure-Rust reader
//! crate cannot write). Datasets are chunked, deflate-compressed and grown as batches arrive,
//! so memory stays constant. Behind the `hdf5-write` feature (needs apt `libhdf5-dev`).

use std::path::{Path, PathBuf};

use hdf5_metno as hdf5;

use super::EventBatch;

const CHUNK: usize = 1 << 16;

/// An open DSEC-layout file being written.
pub struct DsecWriter {
    path: PathBuf,
    file: hdf5::File,
    x: hdf5::Dataset,
    y: hdf5::Dataset,
    p: hdf5::Dataset,
    t: hdf5::Dataset,
    len: usize,
    t_offset: Option<i64>,
    /// `ms_to_idx[k]` = index of the first event with `t >= k ms` (relative to t_offset).
    ms_to_idx: Vec<u64>,
}

fn err(path: &Path, e: impl std::fmt::Display) -> std::io::Error {
    std::io::Error::other(format!("{}: {e}", path.display()))
}

impl DsecWriter {
    /// Creates the file (replacing one that exists) for a `width x height` sensor, recorded
    /// as the root attribute `sensor_resolution` = [height, width] (Monash's convention).
    pub fn create(path: &Path, width: u16, height: u16) -> std::io::Result<Self> {
        let e = |x: hdf5::Error| err(path, x);
        let file = hdf5::File::create(path).map_err(e)?;
        file.new_attr::<i64>().shape(2).create("sensor_resolution").map_err(e)?.write_raw(&[height as i64, width as i64]).map_err(e)?;
        let g = file.create_group("events").map_err(e)?;
        let x = g.new_dataset::<u16>().chunk(CHUNK).shape(0..).deflate(4).create("x").map_err(e)?;
        let y = g.new_dataset::<u16>().chunk(CHUNK).shape(0..).deflate(4).create("y").map_err(e)?;
        let p = g.new_dataset::<u8>().chunk(CHUNK).shape(0..).deflate(4).create("p").map_err(e)?;
        let t = g.new_dataset::<u32>().chunk(CHUNK).shape(0..).deflate(4).create("t").map_err(e)?;
        Ok(DsecWriter { path: path.to_path_buf(), file, x, y, p, t, len: 0, t_offset: None, ms_to_idx: Vec::new() })
    }

    /// Appends a batch (time-ordered, after the previous ones).
    pub fn write_batch(&mut self, b: &EventBatch) -> std::io::Result<()> {
        if b.is_empty() {
            return Ok(());
        }
        let path = self.path.clone();
        let e = |x: hdf5::Error| err(&path, x);
        // DSEC's t_offset: the first event's time, rounded down to a millisecond.
        let t0 = *self.t_offset.get_or_insert(b.t[0].div_euclid(1000) * 1000);
        let mut rel = Vec::with_capacity(b.len());
        for (k, &t) in b.t.iter().enumerate() {
            let r = t - t0;
            if !(0..=u32::MAX as i64).contains(&r) {
                return Err(err(&path, format!("event time {t} us is outside the 32-bit range after t_offset {t0}")));
            }
            let ms = (r / 1000) as usize;
            while self.ms_to_idx.len() <= ms {
                self.ms_to_idx.push((self.len + k) as u64);
            }
            rel.push(r as u32);
        }
        let (start, end) = (self.len, self.len + b.len());
        for ds in [&self.x, &self.y, &self.p, &self.t] {
            ds.resize(end).map_err(e)?;
        }
        self.x.write_slice(&b.x, start..end).map_err(e)?;
        self.y.write_slice(&b.y, start..end).map_err(e)?;
        self.p.write_slice(&b.p, start..end).map_err(e)?;
        self.t.write_slice(&rel, start..end).map_err(e)?;
        self.len = end;
        Ok(())
    }

    /// Writes `/t_offset` and `/ms_to_idx` and closes the file.
    pub fn finish(self) -> std::io::Result<()> {
        let e = |x: hdf5::Error| err(&self.path, x);
        let t_offset = self.t_offset.unwrap_or(0);
        self.file.new_dataset::<i64>().create("t_offset").map_err(e)?.write_scalar(&t_offset).map_err(e)?;
        let idx = if self.ms_to_idx.is_empty() { vec![0u64] } else { self.ms_to_idx.clone() };
        self.file.new_dataset_builder().with_data(&idx).create("ms_to_idx").map_err(e)?;
        self.file.close().map_err(e)
    }
}
