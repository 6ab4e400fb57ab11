//! The loss plot of a training run (`losses.png`): one line per loss column, log-scale y.
//!
//! Drawn by hand on an `image` buffer: a plotting crate (plotters) would add a font stack and
//! a dozen dependencies for a picture that needs lines and a grid. It carries no text; the
//! colours follow the column order of `losses.csv`, listed in the run's `train.json`.

use std::path::Path;

use image::{Rgb, RgbImage};

/// Line colours, in column order.
pub const COLOURS: [[u8; 3]; 6] = [[31, 119, 180], [255, 127, 14], [44, 160, 44], [214, 39, 40], [148, 103, 189], [140, 86, 75]];

/// Names of [`COLOURS`], for the legend in `train.json`.
pub const COLOUR_NAMES: [&str; 6] = ["blue", "orange", "green", "red", "purple", "brown"];

/// Writes `series` (name, (step, value) points) as a PNG, atomically.
pub fn write_loss_plot(path: &Path, series: &[(String, Vec<(f64, f64)>)]) -> anyhow::Result<()> {
    let (w, h, margin) = (800u32, 480u32, 40u32);
    let mut img = RgbImage::from_pixel(w, h, Rgb([255, 255, 255]));
    let points = || series.iter().flat_map(|(_, p)| p.iter()).filter(|(_, v)| v.is_finite() && *v > 0.0);
    let (x_max, mut lo, mut hi) =
        points().fold((1f64, f64::INFINITY, f64::NEG_INFINITY), |(x, lo, hi), (s, v)| (x.max(*s), lo.min(v.log10()), hi.max(v.log10())));
    if !lo.is_finite() {
        (lo, hi) = (0.0, 1.0);
    }
    let (lo, hi) = (lo.floor(), hi.ceil().max(lo.floor() + 1.0));
    let plot_w = (w - 2 * margin) as f64;
    let plot_h = (h - 2 * margin) as f64;
    let to_px = |s: f64, v: f64| -> (f64, f64) { (margin as f64 + s / x_max * plot_w, margin as f64 + (hi - v.log10()) / (hi - lo) * plot_h) };
    // Grid: one line per decade, the frame.
    let grey = Rgb([220, 220, 220]);
    for d in (lo as i32)..=(hi as i32) {
        let y = to_px(0.0, 10f64.powi(d)).1.round() as u32;
        for x in margin..=w - margin {
            img.put_pixel(x, y.min(h - 1), grey);
        }
    }
    let black = Rgb([0, 0, 0]);
    for x in margin..=w - margin {
        img.put_pixel(x, h - margin, black);
        img.put_pixel(x, margin, black);
    }
    for y in margin..=h - margin {
        img.put_pixel(margin, y, black);
        img.put_pixel(w - margin, y, black);
    }
    for (k, (_, pts)) in series.iter().enumerate() {
        let c = Rgb(COLOURS[k % COLOURS.len()]);
        let pts: Vec<(f64, f64)> = pts.iter().filter(|(_, v)| v.is_finite() && *v > 0.0).map(|(s, v)| to_px(*s, *v)).collect();
        for seg in pts.windows(2) {
            let (a, b) = (seg[0], seg[1]);
            let n = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
            for i in 0..=n {
                let t = i as f64 / n as f64;
                let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                if x >= 0.0 && y >= 0.0 && (x as u32) < w && (y as u32) < h {
                    img.put_pixel(x as u32, y as u32, c);
                }
            }
        }
        // Legend swatch, top right, in column order.
        for dy in 0..8 {
            for dx in 0..16 {
                img.put_pixel(w - margin - 20 * (series.len() - k) as u32 + dx, margin / 2 - 4 + dy, c);
            }
        }
    }
    let mut bytes = Vec::new();
    img.write_to(&mut std::io::Cursor::new(&mut bytes), image::ImageFormat::Png)?;
    Ok(evrecon_core::tensor_file::write_atomic(path, &bytes)?)
}
