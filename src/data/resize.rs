//! Image and depth resampling with the pixel-footprint mapping of
//! [`Intrinsics::resized`](crate::geometry::Intrinsics::resized):
//! `x_new = (x_old + 0.5) * s - 0.5`.
//!
//! Shrinking averages each output pixel's footprint (area filter, fractional overlaps);
//! enlarging interpolates linearly between the two nearest input centres.

/// Per output index, the input indices and weights (summing to 1) along one axis.
fn axis_weights(n_in: usize, n_out: usize) -> Vec<Vec<(usize, f32)>> {
    assert!(n_in > 0 && n_out > 0, "resize from {n_in} to {n_out} pixels");
    let scale = n_in as f64 / n_out as f64; // input pixels per output pixel
    (0..n_out)
        .map(|o| {
            if scale > 1.0 {
                let (lo, hi) = (o as f64 * scale, (o + 1) as f64 * scale);
                let mut w = Vec::new();
                let mut k = lo.floor() as usize;
                while (k as f64) < hi && k < n_in {
                    let overlap = (hi.min((k + 1) as f64) - lo.max(k as f64)).max(0.0);
                    if overlap > 1e-9 {
                        w.push((k, (overlap / scale) as f32));
                    }
                    k += 1;
                }
                w
            } else {
                let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (n_in - 1) as f64);
                let k0 = x.floor() as usize;
                let f = x - k0 as f64;
                if k0 + 1 < n_in && f > 1e-9 { vec![(k0, (1.0 - f) as f32), (k0 + 1, f as f32)] } else { vec![(k0, 1.0)] }
            }
        })
        .collect()
}

/// Resizes planar images (`channels` planes of `height x width`) to `out_h x out_w`.
///
/// # Shapes
/// - `planar`: `[channels, height, width]`; output `[channels, out_h, out_w]`
pub fn resize_rgb_area(planar: &[f32], channels: usize, width: usize, height: usize, out_w: usize, out_h: usize) -> Vec<f32> {
    assert_eq!(planar.len(), channels * width * height, "resize: {} values for {channels}x{height}x{width}", planar.len());
    if (width, height) == (out_w, out_h) {
        return planar.to_vec();
    }
    let cols = axis_weights(width, out_w);
    let rows = axis_weights(height, out_h);
    let mut out = vec![0f32; channels * out_w * out_h];
    let mut tmp = vec![0f32; height * out_w];
    for c in 0..channels {
        let plane = &planar[c * width * height..(c + 1) * width * height];
        for i in 0..height {
            let row = &plane[i * width..(i + 1) * width];
            for (j, w) in cols.iter().enumerate() {
                tmp[i * out_w + j] = w.iter().map(|&(k, wk)| row[k] * wk).sum();
            }
        }
        let dst = &mut out[c * out_w * out_h..(c + 1) * out_w * out_h];
        for (i, w) in rows.iter().enumerate() {
            for j in 0..out_w {
                dst[i * out_w + j] = w.iter().map(|&(k, wk)| tmp[k * out_w + j] * wk).sum();
            }
        }
    }
    out
}

/// Resizes a depth map without averaging holes in: each output pixel is the weighted
/// mean of the *valid* (finite, > 0) input depths under its footprint, or 0 when there
/// are none.
///
/// # Shapes
/// - `depth_m`: `[height, width]`, metres; output `[out_h, out_w]`
pub fn resize_depth_valid_mean(depth_m: &[f32], width: usize, height: usize, out_w: usize, out_h: usize) -> Vec<f32> {
    assert_eq!(depth_m.len(), width * height, "resize_depth: {} values for {height}x{width}", depth_m.len());
    let cols = axis_weights(width, out_w);
    let rows = axis_weights(height, out_h);
    let mut out = vec![0f32; out_w * out_h];
    for (i, wr) in rows.iter().enumerate() {
        for (j, wc) in cols.iter().enumerate() {
            let (mut sum, mut wsum) = (0f64, 0f64);
            for &(ki, wi) in wr {
                for &(kj, wj) in wc {
                    let d = depth_m[ki * width + kj];
                    if d.is_finite() && d > 0.0 {
                        let w = (wi * wj) as f64;
                        sum += w * d as f64;
                        wsum += w;
                    }
                }
            }
            out[i * out_w + j] = if wsum > 1e-12 { (sum / wsum) as f32 } else { 0.0 };
        }
    }
    out
}

/// Crops planar images to the `out_w x out_h` window starting at column `x0`, row `y0`.
pub(crate) fn crop_planar(
    planar: &[f32],
    channels: usize,
    width: usize,
    height: usize,
    x0: usize,
    y0: usize,
    out_w: usize,
    out_h: usize,
) -> Vec<f32> {
    assert!(x0 + out_w <= width && y0 + out_h <= height, "crop {out_w}x{out_h}+{x0}+{y0} of {width}x{height}");
    let mut out = Vec::with_capacity(channels * out_w * out_h);
    for c in 0..channels {
        for i in 0..out_h {
            let start = c * width * height + (y0 + i) * width + x0;
            out.extend_from_slice(&planar[start..start + out_w]);
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn halving_averages_blocks() {
        let img: Vec<f32> = (0..16).map(|v| v as f32).collect();
        let out = resize_rgb_area(&img, 1, 4, 4, 2, 2);
        assert_eq!(out, vec![2.5, 4.5, 10.5, 12.5]);
    }

    #[test]
    fn fractional_footprints_keep_constants_and_mean() {
        let img = vec![0.25f32; 3 * 7 * 5];
        let out = resize_rgb_area(&img, 3, 7, 5, 3, 2);
        assert!(out.iter().all(|v| (v - 0.25).abs() < 1e-6));
        let ramp: Vec<f32> = (0..9).map(|v| v as f32).collect();
        let up = resize_rgb_area(&ramp, 1, 9, 1, 18, 1);
        // Linear interpolation at x_old = (x_new + 0.5)/2 - 0.5.
        assert!((up[3] - 1.25).abs() < 1e-6, "{up:?}");
    }

    #[test]
    fn depth_holes_are_not_averaged_in() {
        let d = vec![2.0, 0.0, 4.0, f32::NAN, 0.0, 0.0, 0.0, 0.0];
        let out = resize_depth_valid_mean(&d, 4, 2, 2, 1);
        assert_eq!(out, vec![2.0, 4.0]);
        let out = resize_depth_valid_mean(&[0.0; 4], 2, 2, 1, 1);
        assert_eq!(out, vec![0.0]);
    }

    #[test]
    fn crop_takes_the_window() {
        let img: Vec<f32> = (0..2 * 3 * 4).map(|v| v as f32).collect();
        let out = crop_planar(&img, 2, 4, 3, 1, 1, 2, 2);
        assert_eq!(out, vec![5.0, 6.0, 9.0, 10.0, 17.0, 18.0, 21.0, 22.0]);
    }
}
