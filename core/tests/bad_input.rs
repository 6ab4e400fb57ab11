//! Bad input gets a typed error naming the file — never a panic, never an unbounded
//! allocation. Hand-made broken files for each failure the brief lists, then property tests
//! that throw truncations, byte flips and random payloads at every decoder.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::{Path, PathBuf};

use evrecon_core::events::{self, EventBatch, EventError, Evt3Writer, Format, OpenOptions};
use proptest::prelude::*;

fn shared() -> PathBuf {
    evrecon_tests::shared_root("data")
}

fn write(dir: &Path, name: &str, bytes: &[u8]) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, bytes).unwrap();
    p
}

fn decode(path: &Path) -> Result<EventBatch, EventError> {
    events::open(path)?.read_all()
}

fn decode_as(path: &Path, format: Format) -> Result<EventBatch, EventError> {
    events::open_with(path, &OpenOptions { format: Some(format), ..Default::default() })?.read_all()
}

fn err_text(r: Result<EventBatch, EventError>) -> String {
    match r {
        Ok(b) => panic!("expected an error, got {} events", b.len()),
        Err(e) => e.to_string(),
    }
}

#[test]
fn empty_file() {
    let dir = tempfile::tempdir().unwrap();
    for name in ["empty.raw", "empty.txt", "empty"] {
        let p = write(dir.path(), name, b"");
        let e = err_text(decode(&p));
        assert!(e.contains(name) && e.contains("empty"), "{e}");
    }
}

#[test]
fn wrong_magic() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "fake.aedat4", b"#!AER-DAT9.9\r\nxxxxxxxxxxxxxxxxxxxxxxxx");
    let e = err_text(decode(&p));
    assert!(e.contains("fake.aedat4") && e.contains("magic"), "{e}");
    let p = write(dir.path(), "fake.npy", b"\x93NUMPX\x01\x00\x10\x00{'descr': '<f8'}");
    let e = err_text(decode(&p));
    assert!(e.contains("fake.npy") && e.contains("magic"), "{e}");
    let p = write(dir.path(), "noheader.raw", &[0x12, 0x80, 0x34, 0x60]);
    let e = err_text(decode(&p));
    assert!(e.contains("noheader.raw") && e.contains("--format"), "{e}");
}

#[test]
fn absurd_geometry() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "huge.raw", b"% evt 3.0\n% geometry 100000x100000\n\x00\x80");
    let e = err_text(decode(&p));
    assert!(e.contains("huge.raw") && e.contains("geometry"), "{e}");
    let p = write(dir.path(), "huge.txt", b"100000 100000\n0.1 1 2 1\n");
    let e = err_text(decode(&p));
    assert!(e.contains("huge.txt") && e.contains("100000x100000"), "{e}");
}

#[test]
fn events_outside_the_sensor_are_dropped_and_counted() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "ev.txt", b"% geometry 10x10\n1 1 1 1\n2 15 1 0\n3 1 10 1\n4 9 9 0\n");
    let mut s = events::open(&p).unwrap();
    let all = s.read_all().unwrap();
    assert_eq!(all.t, vec![1, 4]);
    assert_eq!(s.stats().outside_sensor, 2);
}

#[test]
fn time_going_backwards() {
    let dir = tempfile::tempdir().unwrap();
    let p = write(dir.path(), "back.txt", b"1.0 1 1 1\n2.0 1 1 1\n0.5 1 1 0\n");
    let e = err_text(decode(&p));
    assert!(e.contains("back.txt") && e.contains("event 2") && e.contains("not in time order"), "{e}");
    // Jitter below the tolerance is kept and counted (EVT3 TIME_LOW interleaving).
    let p = write(dir.path(), "jitter.txt", b"1000 1 1 1\n1010 1 1 1\n1005 1 1 0\n");
    let mut s = events::open(&p).unwrap();
    assert_eq!(s.read_all().unwrap().len(), 3);
    assert_eq!(s.stats().out_of_order, 1);
}

#[test]
fn truncated_files_name_the_offset() {
    let dir = tempfile::tempdir().unwrap();
    let data = shared().join("data");
    let cases = [
        ("expelliarmus/evt3_sample.raw", 166 + 1001, "byte"),
        ("faery/evt2.raw", 166 + 4003, "byte"),
        ("tonic/sample_ncars.dat", 95 + 8 * 10 + 3, "byte"),
        ("tonic/sample.aedat4", 500_000, "byte"),
        ("tonic/sample_nmnist.bin", 5 * 100 + 2, "5-byte"),
        ("expelliarmus/evt3_sample.npy", 100_000, "records"),
    ];
    for (rel, cut, needle) in cases {
        let bytes = std::fs::read(data.join(rel)).unwrap();
        let name = rel.rsplit('/').next().unwrap();
        let p = write(dir.path(), name, &bytes[..cut]);
        let strict = events::open_with(&p, &OpenOptions { strict: true, ..Default::default() }).and_then(|mut s| s.read_all());
        let e = err_text(strict);
        assert!(e.contains(name) && e.contains("truncated") && e.contains(needle), "{rel}: {e}");
    }
}

/// A recording cut off mid-write (the camera unplugged): without --strict the complete events
/// before the cut are read, exactly the whole file's first events, and the cut is reported
/// with its byte offset.
#[test]
fn cut_off_recordings_keep_the_events_before_the_cut() {
    let dir = tempfile::tempdir().unwrap();
    let data = shared().join("data");
    let cases = [
        ("expelliarmus/evt3_sample.raw", 166 + 100_001),
        ("faery/evt2.raw", 166 + 400_003),
        ("tonic/sample_ncars.dat", 95 + 8 * 1000 + 3),
        ("tonic/sample.aedat4", 500_000),
    ];
    for (rel, cut) in cases {
        let whole = decode(&data.join(rel)).unwrap();
        let bytes = std::fs::read(data.join(rel)).unwrap();
        let name = rel.rsplit('/').next().unwrap();
        let p = write(dir.path(), name, &bytes[..cut]);
        let mut stream = events::open(&p).unwrap();
        let got = stream.read_all().unwrap_or_else(|e| panic!("{rel} cut at {cut}: {e}"));
        let cut_note = stream.truncation().unwrap_or_else(|| panic!("{rel}: the cut is not reported"));
        assert!(cut_note.contains("byte"), "{rel}: {cut_note}");
        assert!(got.len() > 100 && got.len() < whole.len(), "{rel}: {} of {} events", got.len(), whole.len());
        assert_eq!(got.t[..], whole.t[..got.len()], "{rel}: not the whole file's first events");
        assert_eq!(got.x[..], whole.x[..got.len()], "{rel}");
        assert_eq!(got.y[..], whole.y[..got.len()], "{rel}");
        assert_eq!(got.p[..], whole.p[..got.len()], "{rel}");
    }
}

#[test]
fn broken_hdf5_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let bytes = std::fs::read(shared().join("data/derived/dsec_layout_blosc_zstd_from_faery_evt2.h5")).unwrap();
    let p = write(dir.path(), "cut.h5", &bytes[..bytes.len() / 2]);
    let e = err_text(decode(&p));
    assert!(e.contains("cut.h5"), "{e}");
}

/// The fuzzer's MVSEC finding: 8.6 KB whose events dataset claims 2^31 + 80 rows with a
/// maximum of 80. It used to decode a slice of phantom fill-value rows (2.8 s under
/// AddressSanitizer, past libFuzzer's time-out); now it is refused at open, as libhdf5 does.
#[test]
fn a_dataspace_larger_than_its_maximum_is_refused_at_open() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions/mvsec/timeout-dataspace-larger-than-its-maximum.h5");
    let e = events::open_with(&p, &OpenOptions { format: Some(Format::Mvsec), ..Default::default() }).err().map(|e| e.to_string()).unwrap_or_default();
    assert!(e.contains("timeout-dataspace-larger-than-its-maximum.h5") && e.contains("dimension 0 has size 2147483728 but its maximum is 80"), "{e}");
}

/// The fuzzer's third MVSEC finding: a 3.8 KB file whose events dataset holds 80 fixed-length
/// strings of 1.9 GB each. The HDF5 reader allocated them (155 GB) before any conversion to a
/// number could fail; now a column that is not a number is refused at open.
#[test]
fn an_event_column_that_is_not_a_number_is_refused_at_open() {
    let p = PathBuf::from(env!("CARGO_MANIFEST_DIR")).join("../fuzz/regressions/mvsec/oom-a-column-of-1.9-gb-strings.h5");
    let e = err_text(decode_as(&p, Format::Mvsec));
    assert!(e.contains("oom-a-column-of-1.9-gb-strings.h5") && e.contains("event columns hold integers or floating-point numbers"), "{e}");
}

/// A DSEC-layout file whose datasets were grown to 10 million rows but hold only their first
/// 1,024 (what libhdf5 leaves when a writer extends its datasets before writing and is killed;
/// the mvsec fuzzer's second time-out was such a file, 8.6 KB claiming 10 million rows): the
/// stored events are read and the rows without storage are reported as the cut, not decoded
/// as millions of fill-value events; with `strict` the cut is an error.
#[cfg(feature = "hdf5-write")]
#[test]
fn hdf5_rows_without_storage_are_a_cut_not_phantom_events() {
    use hdf5_metno as hdf5;
    const STORED: usize = 1024;
    const CLAIMED: usize = 10_000_000;
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("grown.h5");
    {
        let file = hdf5::File::create(&p).unwrap();
        let g = file.create_group("events").unwrap();
        macro_rules! column {
            ($name:literal, $t:ty, $f:expr) => {{
                let values: Vec<$t> = (0..STORED).map($f).collect();
                let ds = g.new_dataset::<$t>().chunk(256).shape(0..).create($name).unwrap();
                ds.resize(CLAIMED).unwrap();
                ds.write_slice(&values, 0..STORED).unwrap();
            }};
        }
        column!("x", u16, |i| (i % 640) as u16);
        column!("y", u16, |i| (i % 480) as u16);
        column!("p", u8, |i| (i % 2) as u8);
        column!("t", u32, |i| 10 * i as u32);
    }
    assert!(std::fs::metadata(&p).unwrap().len() < 100_000);
    let mut stream = events::open(&p).unwrap();
    let got = stream.read_all().unwrap();
    assert_eq!(got.len(), STORED);
    assert_eq!(*got.t.last().unwrap(), 10 * (STORED as i64 - 1));
    let cut = stream.truncation().unwrap_or_default().to_string();
    assert!(cut.contains("claims 10000000 rows but only the first 1024 have storage"), "{cut}");
    let strict = events::open_with(&p, &OpenOptions { strict: true, ..Default::default() }).and_then(|mut s| s.read_all());
    let e = err_text(strict);
    assert!(e.contains("grown.h5") && e.contains("only the first 1024 have storage"), "{e}");
}

#[test]
fn evt3_writer_round_trips() {
    let dir = tempfile::tempdir().unwrap();
    let p = dir.path().join("w.raw");
    let mut batch = EventBatch::default();
    // Spans several 24-bit loops (16.7 s each) with gaps, vectorisable runs and single events.
    let mut t = 5i64;
    for i in 0..20_000u32 {
        t += [1, 0, 0, 37, 4095, 4096, 70_000, 2_000_000][(i % 8) as usize];
        let x = ((i * 7) % 600) as u16;
        batch.push(t, x, (i % 480) as u16, (i % 3 == 0) as u8);
        if i % 5 == 0 {
            batch.push(t, x + 1, (i % 480) as u16, (i % 3 == 0) as u8);
        }
    }
    let mut w = Evt3Writer::new(std::fs::File::create(&p).unwrap(), 640, 480).unwrap();
    w.write_batch(&batch).unwrap();
    w.finish().unwrap();
    let mut s = events::open(&p).unwrap();
    assert_eq!(s.info().format, Format::Evt3);
    assert_eq!(s.info().geometry.unwrap().to_string(), "640x480");
    let back = s.read_all().unwrap();
    // Same events; within one timestamp and row the writer may reorder by x (vector runs).
    let key = |b: &EventBatch| {
        let mut v: Vec<_> = (0..b.len()).map(|i| (b.t[i], b.y[i], b.x[i], b.p[i])).collect();
        v.sort();
        v
    };
    assert_eq!(key(&back), key(&batch));
}

fn fixtures() -> Vec<(PathBuf, Format)> {
    let d = shared().join("data");
    vec![
        (d.join("expelliarmus/evt3_sample.raw"), Format::Evt3),
        (d.join("faery/evt2.raw"), Format::Evt2),
        (d.join("tonic/sample_ncars.dat"), Format::Dat),
        (d.join("tonic/sample.aedat4"), Format::Aedat4),
        (d.join("tonic/sample_nmnist.bin"), Format::Nmnist),
        (d.join("tub-rip-ecd-rotation/boxes_rotation/events.txt"), Format::Text),
        (d.join("derived/dsec_layout_blosc_zstd_from_faery_evt2.h5"), Format::Dsec),
        (d.join("derived/mvsec_layout_from_ecd_shapes_rotation.hdf5"), Format::Mvsec),
        (d.join("derived/monash_layout_from_ecd_shapes_rotation.h5"), Format::Monash),
        (d.join("expelliarmus/evt3_sample.npy"), Format::Npy),
    ]
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 48, .. ProptestConfig::default() })]

    /// Any prefix and any handful of flipped bytes of a real file: an error or events, no panic.
    #[test]
    fn mutated_real_files_never_panic(which in 0usize..10, cut in 0.0f64..1.0, flips in proptest::collection::vec((0.0f64..1.0, any::<u8>()), 0..8)) {
        let (path, format) = fixtures()[which].clone();
        let mut bytes = std::fs::read(&path).unwrap();
        // Keep files small enough to decode quickly.
        let keep = ((bytes.len() as f64 * cut) as usize).clamp(1, 300_000);
        bytes.truncate(if format == Format::Dsec || format == Format::Mvsec || format == Format::Monash { bytes.len() } else { keep });
        for (pos, val) in flips {
            let i = (pos * bytes.len() as f64) as usize % bytes.len();
            bytes[i] ^= val;
        }
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), path.file_name().unwrap().to_str().unwrap(), &bytes);
        let sniffed = decode(&p);
        let forced = decode_as(&p, format);
        for r in [sniffed, forced] {
            if let Err(e) = r {
                prop_assert!(e.to_string().contains(p.file_name().unwrap().to_str().unwrap()), "error does not name the file: {e}");
            }
        }
    }

    /// Random payloads behind each format's header.
    #[test]
    fn random_payloads_never_panic(which in 0usize..8, payload in proptest::collection::vec(any::<u8>(), 0..4096)) {
        let (name, header): (&str, &[u8]) = [
            ("a.raw", &b"% evt 3.0\n% geometry 640x480\n"[..]),
            ("b.raw", b"% evt 2.0\n% geometry 640x480\n"),
            ("c.dat", b"% Data file containing Event2D events.\n% Version 2\n\x00\x08"),
            ("d.aedat4", b"#!AER-DAT4.0\r\n"),
            ("e.aedat", b"#!AER-DAT2.0\r\n# AEChip: eu.seebetter.ini.chips.davis.Davis346red\r\n"),
            ("f.bin", b""),
            ("g.npy", b"\x93NUMPY\x01\x00"),
            ("h.txt", b"% geometry 64x48\n"),
        ][which];
        let mut bytes = header.to_vec();
        bytes.extend_from_slice(&payload);
        let dir = tempfile::tempdir().unwrap();
        let p = write(dir.path(), name, &bytes);
        let _ = decode(&p);
    }
}

/// One timestamp corrupted to ~2^62 us (a flipped high bit) is an error naming the file and
/// the event, not a recording of 146,000 years whose empty windows run without end.
#[test]
fn an_absurd_forward_jump_in_time_is_an_error() {
    let dir = tempfile::tempdir().unwrap();
    let text = "0 1 1 1\n1000 2 1 0\n2000 3 1 1\n4611686018427387904 4 1 1\n3000 5 1 0\n";
    let p = write(dir.path(), "jump.txt", text.as_bytes());
    let opts = OpenOptions { geometry: Some(events::Geometry { width: 8, height: 8 }), ..Default::default() };
    let e = match events::open_with(&p, &opts).and_then(|mut s| s.read_all()) {
        Ok(b) => panic!("expected an error, got {} events", b.len()),
        Err(e) => e,
    };
    assert!(matches!(e, EventError::TimeJump { index: 3, .. }), "{e:?}");
    let msg = e.to_string();
    assert!(msg.contains("jump.txt") && msg.contains("event 3") && msg.contains("corrupt"), "{msg}");
    // A long but plausible pause (an hour) is data.
    let p = write(dir.path(), "pause.txt", b"0 1 1 1\n3600000000 2 1 0\n");
    assert_eq!(events::open_with(&p, &opts).unwrap().read_all().unwrap().len(), 2);
}
