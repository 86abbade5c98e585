//! Procedural textures defined on surfaces in world coordinates (metres), so that a
//! surface point has the same colour from every viewpoint.

/// An RGB albedo in [0, 1].
pub(crate) type Rgb = [f32; 3];

/// Integer lattice hash to [0, 1).
pub(crate) fn hash3(x: i64, y: i64, seed: u64) -> f32 {
    let mut h = (x as u64).wrapping_mul(0x9e37_79b9_7f4a_7c15)
        ^ (y as u64).wrapping_mul(0xc2b2_ae3d_27d4_eb4f)
        ^ seed.wrapping_mul(0x1656_67b1_9e37_79f9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xff51_afd7_ed55_8ccd);
    h ^= h >> 33;
    h = h.wrapping_mul(0xc4ce_b9fe_1a85_ec53);
    h ^= h >> 33;
    (h >> 40) as f32 / (1u64 << 24) as f32
}

/// Smooth 2D value noise in [0, 1], features about one unit across.
pub(crate) fn value_noise(u: f64, v: f64, seed: u64) -> f32 {
    let (x0, y0) = (u.floor(), v.floor());
    let (fx, fy) = ((u - x0) as f32, (v - y0) as f32);
    let (sx, sy) = (fx * fx * (3.0 - 2.0 * fx), fy * fy * (3.0 - 2.0 * fy));
    let (ix, iy) = (x0 as i64, y0 as i64);
    let a = hash3(ix, iy, seed);
    let b = hash3(ix + 1, iy, seed);
    let c = hash3(ix, iy + 1, seed);
    let d = hash3(ix + 1, iy + 1, seed);
    let top = a + (b - a) * sx;
    let bottom = c + (d - c) * sx;
    top + (bottom - top) * sy
}

/// How much of a feature of size `size_m` survives a pixel footprint of `fp_m` metres:
/// 0 up to 1.5 footprints, 1 from 4 footprints on (a mip-map-like prefilter, so that
/// textures stay band-limited at any image size and distance and bilinear resampling
/// of a rendered view stays accurate).
pub(crate) fn detail(size_m: f64, fp_m: f64) -> f32 {
    ((size_m / fp_m.max(1e-9) - 1.5) / 2.5).clamp(0.0, 1.0) as f32
}

/// Value noise of feature size `size_m`, prefiltered for footprint `fp_m` (fades to 0.5).
pub(crate) fn noise(u: f64, v: f64, size_m: f64, seed: u64, fp_m: f64) -> f32 {
    0.5 + (value_noise(u / size_m, v / size_m, seed) - 0.5) * detail(size_m, fp_m)
}

/// Fractal value noise in [0, 1]: `octaves` octaves from feature size `size_m`, each
/// faded out when finer than the footprint `fp_m`.
pub(crate) fn fbm(u: f64, v: f64, size_m: f64, octaves: u32, seed: u64, fp_m: f64) -> f32 {
    let (mut sum, mut amp, mut norm, mut size) = (0.0f32, 1.0f32, 0.0f32, size_m);
    for o in 0..octaves {
        let n = value_noise(u / size + 17.3 * o as f64, v / size - 9.1 * o as f64, seed.wrapping_add(o as u64));
        sum += amp * (0.5 + (n - 0.5) * detail(size, fp_m));
        norm += amp;
        amp *= 0.5;
        size *= 0.5;
    }
    sum / norm
}

/// `colour * k`, per channel.
pub(crate) fn scale(c: Rgb, k: f32) -> Rgb {
    [c[0] * k, c[1] * k, c[2] * k]
}

/// Linear blend `a (1 - t) + b t`.
pub(crate) fn mix(a: Rgb, b: Rgb, t: f32) -> Rgb {
    [a[0] + (b[0] - a[0]) * t, a[1] + (b[1] - a[1]) * t, a[2] + (b[2] - a[2]) * t]
}

/// A colour from hue (0..1), saturation and value (HSV).
pub(crate) fn hsv(h: f64, s: f64, v: f64) -> Rgb {
    let h6 = (h.rem_euclid(1.0)) * 6.0;
    let c = v * s;
    let x = c * (1.0 - ((h6 % 2.0) - 1.0).abs());
    let (r, g, b) = match h6 as u32 {
        0 => (c, x, 0.0),
        1 => (x, c, 0.0),
        2 => (0.0, c, x),
        3 => (0.0, x, c),
        4 => (x, 0.0, c),
        _ => (c, 0.0, x),
    };
    let m = v - c;
    [(r + m) as f32, (g + m) as f32, (b + m) as f32]
}

/// A smooth 0..1 step of half-width `w` around `edge` (anti-aliased edges).
pub(crate) fn smooth_step(edge: f64, w: f64, x: f64) -> f32 {
    (((x - edge) / w + 1.0) * 0.5).clamp(0.0, 1.0) as f32
}

/// Coverage (0..1) of lines of half-width `half_width` at every multiple of `period`,
/// box-filtered over the footprint `fp_m` (grout lines, seams, stripes).
pub(crate) fn grid_line(x: f64, period: f64, half_width: f64, fp_m: f64) -> f32 {
    let d = (x - (x / period).round() * period).abs();
    let f = fp_m.max(half_width * 0.5);
    let overlap = ((d + f / 2.0).min(half_width) - (d - f / 2.0).max(-half_width)).max(0.0);
    (overlap / f).clamp(0.0, 1.0) as f32
}

/// A checkerboard of squares of side `period` (0 or 1), box-filtered over `fp_m`.
pub(crate) fn checker(u: f64, v: f64, period: f64, fp_m: f64) -> f32 {
    let f = fp_m.clamp(1e-6, 2.0 * period);
    // Box-filtered square wave (+1 on even cells, -1 on odd) via its triangle-wave integral.
    let tri = |x: f64| ((x.rem_euclid(2.0 * period)) - period).abs();
    let sq = |x: f64| (tri(x - f / 2.0) - tri(x + f / 2.0)) / f;
    (0.5 - 0.5 * sq(u) * sq(v)) as f32
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_bounded_and_deterministic() {
        for k in 0..200 {
            let (u, v) = (k as f64 * 0.37 - 20.0, k as f64 * 0.11 + 3.0);
            let n = fbm(u, v, 0.5, 4, 9, 0.01);
            assert!((0.0..=1.0).contains(&n));
            assert_eq!(n, fbm(u, v, 0.5, 4, 9, 0.01));
            // A footprint far larger than every octave leaves the mean.
            assert_eq!(fbm(u, v, 0.5, 4, 9, 10.0), 0.5);
        }
        // Filtered patterns: sharp for tiny footprints, their mean for huge ones.
        assert!(checker(0.25, 0.25, 1.0, 1e-4) < 1e-6);
        assert!(checker(1.25, 0.25, 1.0, 1e-4) > 1.0 - 1e-6);
        assert!((checker(0.3, 0.7, 1.0, 2.0) - 0.5).abs() < 1e-6);
        assert_eq!(grid_line(0.0, 1.0, 0.01, 1e-4), 1.0);
        assert_eq!(grid_line(0.3, 1.0, 0.01, 1e-4), 0.0);
        assert!((grid_line(0.0, 1.0, 0.01, 0.1) - 0.2).abs() < 1e-6);
        let c = hsv(0.0, 1.0, 1.0);
        assert_eq!(c, [1.0, 0.0, 0.0]);
    }
}
