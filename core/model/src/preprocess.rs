//! The reference's image preprocessing (`load_and_preprocess_images`, crop and pad modes),
//! bit-exact: PIL's alpha compositing over white, PIL's antialiased bicubic resize on uint8
//! (fixed-point coefficients, horizontal pass rounded to uint8 before the vertical pass), and
//! Python's round-half-to-even target sizes.
//!
//! Hand-written because matching PIL to the last bit is the point; the `image` crate's
//! resize uses other kernels and rounding.

use std::path::Path;

use candle_core::{Device, Tensor};
use evrecon_core::file_error::FileError;

use crate::ModelError;

use super::dino::cubic;

/// Target size of the long side (crop: the width).
pub const TARGET_SIZE: usize = 518;

/// Crop or pad, as the reference's `mode`.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Mode {
    /// Width 518, height by aspect (multiple of 14), centre-crop rows above 518.
    Crop,
    /// Long side 518, pad with white to 518 x 518.
    Pad,
}

/// An 8-bit RGB image, row-major, 3 bytes per pixel.
#[derive(Clone, Debug, PartialEq)]
pub struct Rgb8 {
    /// Columns.
    pub width: usize,
    /// Rows.
    pub height: usize,
    /// Pixels.
    pub data: Vec<u8>,
}

const PRECISION_BITS: u32 = 32 - 8 - 2;

/// PIL's `precompute_coeffs` + `normalize_coeffs_8bpc` for the bicubic filter: per output
/// index, the first input index and the fixed-point weights.
fn coeffs(input: usize, output: usize) -> Vec<(usize, Vec<i32>)> {
    let scale = input as f64 / output as f64;
    let filterscale = scale.max(1.0);
    let support = 2.0 * filterscale;
    let ss = 1.0 / filterscale;
    (0..output)
        .map(|xx| {
            let center = (xx as f64 + 0.5) * scale;
            let xmin = ((center - support + 0.5) as i64).max(0) as usize; // C cast truncates
            let xmax = ((center + support + 0.5) as i64).min(input as i64) as usize;
            let mut w: Vec<f64> = (xmin..xmax).map(|x| cubic((x as f64 - center + 0.5) * ss)).collect();
            let total: f64 = w.iter().sum();
            if total != 0.0 {
                for v in &mut w {
                    *v /= total;
                }
            }
            let fixed = w
                .iter()
                .map(|&v| {
                    let s = v * (1u64 << PRECISION_BITS) as f64;
                    if v < 0.0 { (s - 0.5) as i32 } else { (s + 0.5) as i32 }
                })
                .collect();
            (xmin, fixed)
        })
        .collect()
}

#[inline]
fn clip8(v: i64) -> u8 {
    (v >> PRECISION_BITS).clamp(0, 255) as u8
}

/// PIL `Image.resize((w, h), BICUBIC)` of an RGB image.
pub fn resize_bicubic(img: &Rgb8, width: usize, height: usize) -> Rgb8 {
    let mut cur = img.clone();
    if width != cur.width {
        let k = coeffs(cur.width, width);
        let mut out = vec![0u8; width * cur.height * 3];
        for y in 0..cur.height {
            for (x, (xmin, w)) in k.iter().enumerate() {
                for c in 0..3 {
                    let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                    for (j, &wj) in w.iter().enumerate() {
                        ss += cur.data[(y * cur.width + xmin + j) * 3 + c] as i64 * wj as i64;
                    }
                    out[(y * width + x) * 3 + c] = clip8(ss);
                }
            }
        }
        cur = Rgb8 { width, height: cur.height, data: out };
    }
    if height != cur.height {
        let k = coeffs(cur.height, height);
        let mut out = vec![0u8; cur.width * height * 3];
        for (y, (ymin, w)) in k.iter().enumerate() {
            for x in 0..cur.width {
                for c in 0..3 {
                    let mut ss: i64 = 1 << (PRECISION_BITS - 1);
                    for (j, &wj) in w.iter().enumerate() {
                        ss += cur.data[((ymin + j) * cur.width + x) * 3 + c] as i64 * wj as i64;
                    }
                    out[(y * cur.width + x) * 3 + c] = clip8(ss);
                }
            }
        }
        cur = Rgb8 { width: cur.width, height, data: out };
    }
    cur
}

/// PIL `Image.alpha_composite(white, rgba).convert("RGB")`, in PIL's integer arithmetic.
pub fn composite_over_white(rgba: &[u8], width: usize, height: usize) -> Rgb8 {
    let mut data = Vec::with_capacity(width * height * 3);
    let div255 = |a: u32| ((a >> 8) + a) >> 8;
    for px in rgba.chunks_exact(4) {
        let a = px[3] as u32;
        if a == 0 {
            data.extend_from_slice(&[255, 255, 255]);
            continue;
        }
        let blend = 255 * (255 - a);
        let outa255 = a * 255 + blend;
        let coef1 = a * 255 * 255 * (1 << 7) / outa255;
        let coef2 = 255 * (1 << 7) - coef1;
        for c in 0..3 {
            let tmp = px[c] as u32 * coef1 + 255 * coef2;
            data.push((div255(tmp + (0x80 << 7)) >> 7) as u8);
        }
    }
    Rgb8 { width, height, data }
}

/// Opens an image file the way the reference does (RGBA composited over white, everything
/// else converted to RGB).
pub fn open_rgb(path: &Path) -> Result<Rgb8, FileError> {
    let img = image::open(path).map_err(|e| FileError::input(path, e))?;
    let (w, h) = (img.width() as usize, img.height() as usize);
    Ok(match img {
        image::DynamicImage::ImageRgba8(b) => composite_over_white(b.as_raw(), w, h),
        image::DynamicImage::ImageRgba16(_) | image::DynamicImage::ImageRgba32F(_) => composite_over_white(img.to_rgba8().as_raw(), w, h),
        other => Rgb8 { width: w, height: h, data: other.to_rgb8().into_raw() },
    })
}

/// Python's `round` (half to even) of `v` to a multiple of 14.
fn round14(v: f64) -> usize {
    ((v / 14.0).round_ties_even() * 14.0) as usize
}

/// One image as [3, H, W] f32 in [0, 1] after resize and crop/pad (before batch padding).
fn prepare(img: &Rgb8, mode: Mode) -> (usize, usize, Vec<f32>) {
    let (w, h) = (img.width as f64, img.height as f64);
    let t = TARGET_SIZE;
    let (nw, nh) = match mode {
        Mode::Pad if img.width < img.height => (round14(w * (t as f64 / h)), t),
        _ => (t, round14(h * (t as f64 / w))),
    };
    let r = resize_bicubic(img, nw, nh);
    let (mut oh, ow) = (nh, nw);
    let mut y0 = 0;
    if mode == Mode::Crop && nh > t {
        y0 = (nh - t) / 2;
        oh = t;
    }
    let (ph, pw) = if mode == Mode::Pad { (t.max(oh), t.max(ow)) } else { (oh, ow) };
    let (top, left) = ((ph - oh) / 2, (pw - ow) / 2);
    let mut out = vec![1f32; 3 * ph * pw];
    for c in 0..3 {
        for y in 0..oh {
            for x in 0..ow {
                out[(c * ph + top + y) * pw + left + x] = r.data[((y0 + y) * nw + x) * 3 + c] as f32 / 255.0;
            }
        }
    }
    (ph, pw, out)
}

/// `load_and_preprocess_images(paths, mode)`: [N, 3, H, W] f32; images of different sizes
/// are white-padded (centred) to the largest height and width.
pub fn load_and_preprocess(paths: &[impl AsRef<Path>], mode: Mode, device: &Device) -> Result<Tensor, ModelError> {
    if paths.is_empty() {
        return Err(ModelError::Input("no images given".into()));
    }
    let mut prepared = Vec::with_capacity(paths.len());
    for p in paths {
        prepared.push(prepare(&open_rgb(p.as_ref())?, mode));
    }
    let mh = prepared.iter().map(|p| p.0).max().unwrap_or(0);
    let mw = prepared.iter().map(|p| p.1).max().unwrap_or(0);
    let mut all = Vec::with_capacity(prepared.len() * 3 * mh * mw);
    for (h, w, data) in prepared {
        let (top, left) = ((mh - h) / 2, (mw - w) / 2);
        let mut out = vec![1f32; 3 * mh * mw];
        for c in 0..3 {
            for y in 0..h {
                let src = &data[(c * h + y) * w..(c * h + y + 1) * w];
                out[(c * mh + top + y) * mw + left..(c * mh + top + y) * mw + left + w].copy_from_slice(src);
            }
        }
        all.extend(out);
    }
    Ok(Tensor::from_vec(all, (paths.len(), 3, mh, mw), device)?)
}
