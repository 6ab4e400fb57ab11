//! Every real recording in `../shared/data/` decodes to exactly the counts, extremes, sums and
//! first/last events that independent decoders recorded in `ground_truth.json`.
//!
//! The files are read in place. Without `../shared` these tests fail and say so: a missing
//! fixture must never look like a pass.

#![allow(clippy::unwrap_used)] // test code: a failed unwrap is a failed test, with its line

use std::path::PathBuf;

use evrecon_core::events::{self, EventBatch, Format, Geometry, OpenOptions};
use serde_json::Value;

fn shared() -> PathBuf {
    evrecon_tests::shared_root("data/ground_truth.json")
}

fn truth(file: &str) -> Value {
    let text = std::fs::read_to_string(shared().join("data/ground_truth.json")).unwrap();
    let all: Vec<Value> = serde_json::from_str(&text).unwrap();
    all.into_iter().find(|v| v["file"] == file).unwrap_or_else(|| panic!("{file} not in ground_truth.json"))
}

fn decode(rel: &str, options: &OpenOptions) -> (events::StreamInfo, EventBatch, events::DecodeStats) {
    let path = shared().join("data").join(rel);
    let mut stream = events::open_with(&path, options).unwrap_or_else(|e| panic!("{e}"));
    let all = stream.read_all().unwrap_or_else(|e| panic!("{e}"));
    (stream.info().clone(), all, stream.stats())
}

/// Converts a ground-truth time to microseconds.
fn us(v: &Value, seconds: bool) -> i64 {
    if seconds { (v.as_f64().unwrap() * 1e6).round() as i64 } else { v.as_i64().unwrap() }
}

fn check_against(events: &EventBatch, gt: &Value, check_time: bool) {
    let seconds = gt["t_units"] == "s";
    let file = gt["file"].as_str().unwrap();
    assert_eq!(events.len() as u64, gt["n_events"].as_u64().unwrap(), "{file}: event count");
    let sum = |v: &[u16]| v.iter().map(|&a| a as u64).sum::<u64>();
    assert_eq!(sum(&events.x), gt["sum_x"].as_u64().unwrap(), "{file}: sum_x");
    assert_eq!(sum(&events.y), gt["sum_y"].as_u64().unwrap(), "{file}: sum_y");
    assert_eq!(*events.x.iter().min().unwrap() as u64, gt["x_min"].as_u64().unwrap(), "{file}: x_min");
    assert_eq!(*events.x.iter().max().unwrap() as u64, gt["x_max"].as_u64().unwrap(), "{file}: x_max");
    assert_eq!(*events.y.iter().min().unwrap() as u64, gt["y_min"].as_u64().unwrap(), "{file}: y_min");
    assert_eq!(*events.y.iter().max().unwrap() as u64, gt["y_max"].as_u64().unwrap(), "{file}: y_max");
    let on = events.p.iter().filter(|&&p| p == 1).count() as u64;
    assert_eq!(on, gt["n_polarity_1"].as_u64().unwrap(), "{file}: ON count");
    assert_eq!(events.len() as u64 - on, gt["n_polarity_0"].as_u64().unwrap(), "{file}: OFF count");
    let n = events.len();
    let row = |i: usize| [events.t[i], events.x[i] as i64, events.y[i] as i64, events.p[i] as i64];
    for (k, i) in (0..5).zip(0..5).chain((0..5).zip(n - 5..n)) {
        let want = if i < 5 { &gt["first_5"][k] } else { &gt["last_5"][k] };
        let got = row(i);
        assert_eq!(got[1..], [want[1].as_i64().unwrap(), want[2].as_i64().unwrap(), want[3].as_i64().unwrap()], "{file}: event {i} x/y/p");
        if check_time {
            assert_eq!(got[0], us(&want[0], seconds), "{file}: event {i} t");
        }
    }
    if check_time {
        let t0 = us(&gt["t_first"], seconds);
        assert_eq!(events.t[0], t0, "{file}: t_first");
        assert_eq!(events.t[n - 1], us(&gt["t_last"], seconds), "{file}: t_last");
        assert!(events.t.windows(2).all(|w| w[0] <= w[1]), "{file}: time order");
        let sum_dt: i64 = events.t.iter().map(|t| t - t0).sum();
        if seconds {
            let want = gt["sum_t_minus_t_first"].as_f64().unwrap() * 1e6;
            assert!((sum_dt as f64 - want).abs() <= 0.5 * n as f64, "{file}: sum of t - t_first {sum_dt} vs {want}");
        } else {
            assert_eq!(sum_dt, gt["sum_t_minus_t_first"].as_i64().unwrap(), "{file}: sum of t - t_first");
        }
    }
}

fn check(rel: &str, format: Format, geometry: Option<(u16, u16)>) {
    let gt = truth(rel);
    let (info, events, stats) = decode(rel, &OpenOptions::default());
    assert_eq!(info.format, format, "{rel}: detected format");
    assert_eq!(info.geometry, geometry.map(|(width, height)| Geometry { width, height }), "{rel}: geometry");
    assert_eq!(stats.outside_sensor, 0, "{rel}: no event outside the sensor");
    check_against(&events, &gt, true);
}

#[test]
fn evt3_matches_openeb_semantics() {
    check("expelliarmus/evt3_sample.raw", Format::Evt3, Some((1280, 720)));
}

#[test]
fn evt2_expelliarmus() {
    check("expelliarmus/evt2_sample.raw", Format::Evt2, Some((640, 480)));
}

#[test]
fn evt2_faery() {
    check("faery/evt2.raw", Format::Evt2, Some((640, 480)));
}

#[test]
fn dat_ncars() {
    check("tonic/sample_ncars.dat", Format::Dat, None);
}

#[test]
fn aedat4_lz4() {
    check("tonic/sample.aedat4", Format::Aedat4, Some((320, 240)));
}

#[test]
fn nmnist_bin() {
    check("tonic/sample_nmnist.bin", Format::Nmnist, None);
}

#[test]
fn ecd_text_shapes() {
    check("tub-rip-ecd-rotation/shapes_rotation/events.txt", Format::Text, None);
}

#[test]
fn ecd_text_boxes() {
    check("tub-rip-ecd-rotation/boxes_rotation/events.txt", Format::Text, None);
}

#[test]
fn dsec_blosc_zstd_reproduces_the_evt2_events() {
    let gt = truth("faery/evt2.raw");
    let (info, events, _) = decode("derived/dsec_layout_blosc_zstd_from_faery_evt2.h5", &OpenOptions::default());
    assert_eq!(info.format, Format::Dsec);
    check_against(&events, &gt, true);
}

#[test]
fn dsec_seek_uses_ms_to_idx() {
    let path = shared().join("data/derived/dsec_layout_blosc_zstd_from_faery_evt2.h5");
    let all = events::open(&path).unwrap().read_all().unwrap();
    let t = 913_716_000 + 50_000 + 317;
    let mut stream = events::open(&path).unwrap();
    assert!(stream.seek(t).unwrap(), "DSEC seeks through ms_to_idx");
    let rest = stream.read_all().unwrap();
    let first = all.t.partition_point(|&x| x < t);
    assert_eq!(rest.len(), all.len() - first);
    assert_eq!(rest.t[0], all.t[first]);
    assert!(rest.t[0] >= t);
}

#[test]
fn mvsec_and_monash_reproduce_the_ecd_slice() {
    let gt = truth("tub-rip-ecd-rotation/shapes_rotation/events.txt");
    for (rel, format) in
        [("derived/mvsec_layout_from_ecd_shapes_rotation.hdf5", Format::Mvsec), ("derived/monash_layout_from_ecd_shapes_rotation.h5", Format::Monash)]
    {
        let (info, events, _) = decode(rel, &OpenOptions::default());
        assert_eq!(info.format, format, "{rel}");
        check_against(&events, &gt, true);
    }
    let (info, _, _) = decode("derived/monash_layout_from_ecd_shapes_rotation.h5", &OpenOptions::default());
    assert_eq!(info.geometry, Some(Geometry { width: 240, height: 180 }), "Monash sensor_resolution is (H, W)");
}

#[test]
fn npy_structured_xyp_match_the_evt3_decode() {
    // expelliarmus' own npy has wrong t from index 20121 on (data README); x, y, p are right.
    let gt = truth("expelliarmus/evt3_sample.raw");
    let (info, events, _) = decode("expelliarmus/evt3_sample.npy", &OpenOptions { time_jitter_tolerance_us: i64::MAX, ..Default::default() });
    assert_eq!(info.format, Format::Npy);
    check_against(&events, &gt, false);
    assert_eq!(events.t[0], 11_718_656);
}

#[test]
fn aedat2_header_only_file() {
    let path = shared().join("data/tonic/sample_aedat_header.aedat");
    let mut stream = events::open(&path).unwrap();
    assert_eq!(stream.info().format, Format::Aedat2);
    assert_eq!(stream.info().geometry, Some(Geometry { width: 346, height: 260 }));
    assert_eq!(stream.read_all().unwrap().len(), 0);
}

#[test]
fn dsec_without_blosc_is_a_clear_error_not_a_panic() {
    // Corrupting the filter id in the pipeline message is awkward; instead decode a chunk whose
    // codec is missing: the Blosc decoder reports it by name.
    let path = shared().join("data/derived/dsec_layout_blosc_zstd_from_faery_evt2.h5");
    let mut bytes = std::fs::read(&path).unwrap();
    // Flip every Blosc header's compressor bits (zstd -> snappy) so no chunk can be decoded.
    let mut flipped = 0;
    for i in 0..bytes.len() - 16 {
        if bytes[i] == 2 && bytes[i + 2] == 0x91 && (bytes[i + 3] == 1 || bytes[i + 3] == 2 || bytes[i + 3] == 4 || bytes[i + 3] == 8) {
            bytes[i + 2] = 0x51;
            flipped += 1;
        }
    }
    assert!(flipped > 0);
    let dir = tempfile::tempdir().unwrap();
    let broken = dir.path().join("broken.h5");
    std::fs::write(&broken, &bytes).unwrap();
    let err = events::open(&broken).and_then(|mut s| s.read_all()).unwrap_err().to_string();
    assert!(err.contains("broken.h5") && err.contains("snappy"), "{err}");
}
