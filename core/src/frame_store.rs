//! Sequences of frames that need not all be in memory: [`FrameSequence`] is what the fusion,
//! meshing and export passes read frames through (a slice of frames, or a [`FrameStore`]), and
//! [`FrameStore`] spills each frame to a file as the network produces it, so that a
//! reconstruction's memory does not grow with the recording (one 504 x 252 frame with colours
//! is 1.4 MB; a 10-minute recording at 20 frames/s is 12,000 of them).

use std::borrow::Cow;
use std::fs::File;
use std::io::{BufWriter, Read, Seek, SeekFrom, Write};
use std::path::{Path, PathBuf};
use std::sync::Mutex;

use nalgebra::Isometry3;

use crate::calib::CameraModel;
use crate::geometry::FrameGeometry;

/// A frame without its pixels: what camera frusta, trajectories and COLMAP's image list need.
#[derive(Clone, Copy, Debug)]
pub struct FrameHeader {
    /// Global frame index in the sequence.
    pub index: usize,
    /// Frame timestamp (microseconds).
    pub t_us: i64,
    /// Intrinsics at the depth map's resolution.
    pub camera: CameraModel,
    /// World-to-camera pose.
    pub cam_from_world: Isometry3<f64>,
}

impl FrameHeader {
    /// The header of a frame.
    pub fn of(f: &FrameGeometry) -> Self {
        FrameHeader { index: f.index, t_us: f.t_us, camera: f.camera, cam_from_world: f.cam_from_world }
    }

    /// Camera-to-world pose.
    pub fn world_from_cam(&self) -> Isometry3<f64> {
        self.cam_from_world.inverse()
    }
}

/// Frames read one at a time, in sequence order.
pub trait FrameSequence: Sync {
    /// Number of frames.
    fn len(&self) -> usize;

    /// Whether there are none.
    fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Frame `i` (0-based position); borrowed from memory or read from disk. The error says
    /// which file and what failed.
    fn frame(&self, i: usize) -> Result<Cow<'_, FrameGeometry>, FrameStoreError>;

    /// Frame `i` without its pixels (never touches the disk).
    fn header(&self, i: usize) -> FrameHeader;
}

impl FrameSequence for [FrameGeometry] {
    fn len(&self) -> usize {
        <[FrameGeometry]>::len(self)
    }

    fn frame(&self, i: usize) -> Result<Cow<'_, FrameGeometry>, FrameStoreError> {
        Ok(Cow::Borrowed(&self[i]))
    }

    fn header(&self, i: usize) -> FrameHeader {
        FrameHeader::of(&self[i])
    }
}

impl FrameSequence for Vec<FrameGeometry> {
    fn len(&self) -> usize {
        self.as_slice().len()
    }

    fn frame(&self, i: usize) -> Result<Cow<'_, FrameGeometry>, FrameStoreError> {
        self.as_slice().frame(i)
    }

    fn header(&self, i: usize) -> FrameHeader {
        self.as_slice().header(i)
    }
}

/// What went wrong with a [`FrameStore`]'s spill file.
#[derive(Debug, thiserror::Error)]
pub enum FrameStoreError {
    /// The file could not be created, written or read (a full disk, a folder removed under
    /// the run).
    #[error("{}: {doing} the frame spill file: {source}", path.display())]
    Io {
        /// The spill file.
        path: PathBuf,
        /// What was being done: "cannot create", "writing" or "reading".
        doing: &'static str,
        /// The I/O error.
        #[source]
        source: std::io::Error,
    },
    /// A frame whose depth, confidence and colour arrays differ in length (the producer's bug).
    #[error("{}: frame {index} has {depths} depths, {confidences} confidences, {colours} colours", path.display())]
    Mismatched {
        /// The spill file.
        path: PathBuf,
        /// The frame's index.
        index: usize,
        /// Its depth values.
        depths: usize,
        /// Its confidence values.
        confidences: usize,
        /// Its colours.
        colours: usize,
    },
    /// A frame read before [`FrameStore::finish_writing`] (the caller's bug).
    #[error("{}: frame read before FrameStore::finish_writing", path.display())]
    NotFlushed {
        /// The spill file.
        path: PathBuf,
    },
}

impl FrameStoreError {
    /// Only a spill file that cannot be created where the user asked for the output (no such
    /// folder, no permission) is the user's to fix; the rest is the machine's or a bug.
    pub fn is_user_error(&self) -> bool {
        matches!(self, FrameStoreError::Io { doing: "cannot create", source, .. }
            if matches!(source.kind(), std::io::ErrorKind::NotFound | std::io::ErrorKind::PermissionDenied | std::io::ErrorKind::ReadOnlyFilesystem))
    }
}

/// Where one frame's record lies in the spill file.
#[derive(Clone, Copy, Debug)]
struct Slot {
    header: FrameHeader,
    offset: u64,
    pixels: usize,
    has_colors: bool,
    image_len: usize,
}

/// Frames (and optionally an image per frame, e.g. the event frame COLMAP gets) spilled to one
/// file, then read back by position. In memory: a header per frame (about 200 bytes). The file
/// is deleted when the store is dropped.
pub struct FrameStore {
    path: PathBuf,
    writer: Option<BufWriter<File>>,
    reader: Mutex<File>,
    written: u64,
    /// Bytes flushed to the file (what readers can see).
    readable: u64,
    slots: Vec<Slot>,
}

impl FrameStore {
    /// A new store spilling to `path` (created, or truncated).
    pub fn create(path: &Path) -> Result<Self, FrameStoreError> {
        let err = |source: std::io::Error| FrameStoreError::Io { path: path.to_path_buf(), doing: "cannot create", source };
        let file = std::fs::OpenOptions::new().read(true).write(true).create(true).truncate(true).open(path).map_err(err)?;
        let reader = file.try_clone().map_err(err)?;
        Ok(FrameStore {
            path: path.to_path_buf(),
            writer: Some(BufWriter::with_capacity(1 << 20, file)),
            reader: Mutex::new(reader),
            written: 0,
            readable: 0,
            slots: Vec::new(),
        })
    }

    /// Appends a frame and, optionally, an image that goes with it.
    pub fn push(&mut self, frame: &FrameGeometry, image: Option<&[u8]>) -> Result<(), FrameStoreError> {
        // Only what reading it back needs; the values are the producer's to check.
        let pixels = frame.depth.len();
        if frame.confidence.len() != pixels || frame.colors.as_ref().is_some_and(|c| c.len() != pixels) {
            return Err(FrameStoreError::Mismatched {
                path: self.path.clone(),
                index: frame.index,
                depths: pixels,
                confidences: frame.confidence.len(),
                colours: frame.colors.as_ref().map_or(0, Vec::len),
            });
        }
        let w = self.writer.as_mut().expect("writer lives as long as the store");
        let io = |source: std::io::Error| FrameStoreError::Io { path: self.path.clone(), doing: "writing", source };
        let offset = self.written;
        w.write_all(bytemuck::cast_slice(&frame.depth)).map_err(io)?;
        w.write_all(bytemuck::cast_slice(&frame.confidence)).map_err(io)?;
        if let Some(c) = &frame.colors {
            w.write_all(c.as_flattened()).map_err(io)?;
        }
        if let Some(img) = image {
            w.write_all(img).map_err(io)?;
        }
        let image_len = image.map_or(0, <[u8]>::len);
        let colors = if frame.colors.is_some() { 3 * pixels } else { 0 };
        self.written += (8 * pixels + colors + image_len) as u64;
        self.slots.push(Slot { header: FrameHeader::of(frame), offset, pixels, has_colors: frame.colors.is_some(), image_len });
        Ok(())
    }

    /// Puts the frames in index order (producers may emit them out of order).
    pub fn sort_by_index(&mut self) {
        self.slots.sort_by_key(|s| s.header.index);
    }

    fn read(&self, offset: u64, len: usize) -> Result<Vec<u8>, FrameStoreError> {
        if offset + len as u64 > self.readable {
            return Err(FrameStoreError::NotFlushed { path: self.path.clone() });
        }
        let mut buf = vec![0u8; len];
        let mut file = self.reader.lock().unwrap_or_else(|p| p.into_inner());
        file.seek(SeekFrom::Start(offset)).and_then(|_| file.read_exact(&mut buf)).map_err(|source| FrameStoreError::Io {
            path: self.path.clone(),
            doing: "reading",
            source,
        })?;
        Ok(buf)
    }

    /// Flushes what was pushed so that it can be read; call after the last `push`.
    pub fn finish_writing(&mut self) -> Result<(), FrameStoreError> {
        if let Some(w) = self.writer.as_mut() {
            w.flush().map_err(|source| FrameStoreError::Io { path: self.path.clone(), doing: "writing", source })?;
        }
        self.readable = self.written;
        Ok(())
    }

    /// The image stored with frame `i` (empty if none was).
    pub fn image(&self, i: usize) -> Result<Vec<u8>, FrameStoreError> {
        let s = &self.slots[i];
        let colors = if s.has_colors { 3 * s.pixels } else { 0 };
        self.read(s.offset + (8 * s.pixels + colors) as u64, s.image_len)
    }
}

impl FrameSequence for FrameStore {
    fn len(&self) -> usize {
        self.slots.len()
    }

    fn frame(&self, i: usize) -> Result<Cow<'_, FrameGeometry>, FrameStoreError> {
        let s = &self.slots[i];
        let n = s.pixels;
        let bytes = self.read(s.offset, 8 * n + if s.has_colors { 3 * n } else { 0 })?;
        let floats =
            |range: std::ops::Range<usize>| -> Vec<f32> { bytes[range].chunks_exact(4).map(|c| f32::from_ne_bytes(c.try_into().expect("4 bytes"))).collect() };
        let colors = s.has_colors.then(|| bytes[8 * n..11 * n].chunks_exact(3).map(|c| [c[0], c[1], c[2]]).collect());
        let h = s.header;
        Ok(Cow::Owned(FrameGeometry {
            index: h.index,
            t_us: h.t_us,
            camera: h.camera,
            cam_from_world: h.cam_from_world,
            depth: floats(0..4 * n),
            confidence: floats(4 * n..8 * n),
            colors,
        }))
    }

    fn header(&self, i: usize) -> FrameHeader {
        self.slots[i].header
    }
}

impl Drop for FrameStore {
    fn drop(&mut self) {
        self.writer = None;
        let _ = std::fs::remove_file(&self.path);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::calib::Distortion;

    fn frame(index: usize, colors: bool) -> FrameGeometry {
        let camera = CameraModel { width: 4, height: 3, fx: 5.0, fy: 5.0, cx: 1.5, cy: 1.0, distortion: Distortion::None };
        FrameGeometry {
            index,
            t_us: index as i64 * 50_000,
            camera,
            cam_from_world: Isometry3::translation(index as f64, 0.0, 0.0),
            depth: (0..12).map(|k| (index * 12 + k) as f32 * 0.5).collect(),
            confidence: (0..12).map(|k| 1.0 + k as f32).collect(),
            colors: colors.then(|| (0..12).map(|k| [k as u8, index as u8, 7]).collect()),
        }
    }

    #[test]
    fn errors_name_the_file_and_say_whose_they_are() {
        let missing = Path::new("/nonexistent-evrecon-folder/run/.frames.spill");
        let e = FrameStore::create(missing).err().expect("no such folder");
        assert!(e.is_user_error(), "an output folder that does not exist is the user's: {e}");
        assert!(e.to_string().contains("/nonexistent-evrecon-folder/run/.frames.spill"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let mut store = FrameStore::create(&dir.path().join("frames.spill")).unwrap();
        store.push(&frame(0, true), None).unwrap();
        let early = store.frame(0).expect_err("not flushed yet");
        assert!(matches!(early, FrameStoreError::NotFlushed { .. }) && !early.is_user_error(), "{early}");
        store.finish_writing().unwrap();
        assert_eq!(store.frame(0).unwrap().depth, frame(0, true).depth);
    }

    #[test]
    fn frames_and_images_come_back_in_index_order_and_the_file_goes() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("frames.spill");
        let mut store = FrameStore::create(&path).unwrap();
        for i in [2, 0, 1] {
            store.push(&frame(i, i != 1), Some(&[i as u8; 5])).unwrap();
        }
        store.finish_writing().unwrap();
        store.sort_by_index();
        assert_eq!(store.len(), 3);
        for i in 0..3 {
            let want = frame(i, i != 1);
            let got = store.frame(i).unwrap();
            assert_eq!((got.index, got.t_us, &got.depth, &got.confidence, &got.colors), (want.index, want.t_us, &want.depth, &want.confidence, &want.colors));
            assert_eq!(store.header(i).cam_from_world, want.cam_from_world);
            assert_eq!(store.image(i).unwrap(), vec![i as u8; 5]);
        }
        let bad = FrameGeometry { confidence: vec![1.0; 3], ..frame(3, false) };
        assert!(store.push(&bad, None).unwrap_err().to_string().contains("frames.spill"), "a malformed frame is refused with the file named");
        drop(store);
        assert!(!path.exists(), "the spill file is removed with the store");
    }
}
