//! Line plots as PNG (loss curves, trajectories).

use std::path::Path;

use crate::error::Result;

/// Draws curves as an RGB PNG: each series `(colour, points (x, y))` scaled into a
/// common box (with one scale for both axes when `equal_aspect`, e.g. for trajectories
/// seen from above), with light axes. No text: a labelled plot needs a font, which no
/// plotting crate ships without a system font library, and the values themselves are
/// in the log or trajectory files. Written by hand for that reason (a few dozen lines).
pub fn write_curve_png(path: &Path, series: &[([u8; 3], Vec<(f64, f64)>)], width: u32, height: u32, equal_aspect: bool) -> Result<()> {
    let mut img = image::RgbImage::from_pixel(width, height, image::Rgb([255, 255, 255]));
    let pts: Vec<&(f64, f64)> = series.iter().flat_map(|(_, p)| p.iter()).filter(|(x, y)| x.is_finite() && y.is_finite()).collect();
    let margin = 20.0;
    if !pts.is_empty() {
        let (x0, x1) = pts.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.0), b.max(p.0)));
        let (y0, y1) = pts.iter().fold((f64::MAX, f64::MIN), |(a, b), p| (a.min(p.1), b.max(p.1)));
        let mut sx = (width as f64 - 2.0 * margin) / (x1 - x0).max(1e-12);
        let mut sy = (height as f64 - 2.0 * margin) / (y1 - y0).max(1e-12);
        if equal_aspect {
            sx = sx.min(sy);
            sy = sx;
        }
        let to_px = |(x, y): (f64, f64)| (margin + (x - x0) * sx, height as f64 - margin - (y - y0) * sy);
        for i in 0..width {
            img.put_pixel(i, height - margin as u32, image::Rgb([180, 180, 180]));
        }
        for j in 0..height {
            img.put_pixel(margin as u32, j, image::Rgb([180, 180, 180]));
        }
        for (colour, points) in series {
            for w in points.windows(2) {
                let (a, b) = (to_px(w[0]), to_px(w[1]));
                let steps = ((b.0 - a.0).abs().max((b.1 - a.1).abs()).ceil() as usize).max(1);
                for s in 0..=steps {
                    let t = s as f64 / steps as f64;
                    let (x, y) = (a.0 + (b.0 - a.0) * t, a.1 + (b.1 - a.1) * t);
                    if x >= 0.0 && y >= 0.0 && (x as u32) < width && (y as u32) < height {
                        img.put_pixel(x as u32, y as u32, image::Rgb(*colour));
                    }
                }
            }
        }
    }
    super::write_png_bytes(path, img.as_raw(), width as usize, height as usize, 3)
}
