//! Colour-mapped depth pictures.

use serde::{Deserialize, Serialize};

/// A perceptual colour map for depth pictures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "lowercase")]
pub enum ColourMap {
    /// Matplotlib's magma: near is bright (pale yellow), far is dark (black-purple).
    #[default]
    Magma,
    /// Google's turbo: near is red, far blue, the farthest dark.
    Turbo,
}

/// The span `(lo_m, hi_m)` of a depth map's colours: its own 2nd and 98th percentiles
/// of the valid (finite, positive) depths, the far end capped at `max_m`, the near end
/// at least 1 cm below it and at least 1 cm. Without valid depth both percentiles are
/// taken as 1 m.
pub fn colour_range(depth_m: &[f32], max_m: f32) -> (f32, f32) {
    let mut sorted: Vec<f32> = depth_m.iter().copied().filter(|d| d.is_finite() && *d > 0.0).collect();
    sorted.sort_by(|a, b| a.total_cmp(b));
    let pick = |q: f64| sorted.get(((sorted.len().saturating_sub(1)) as f64 * q) as usize).copied().unwrap_or(1.0);
    let hi = pick(0.98).min(max_m);
    (pick(0.02).min(hi - 0.01).max(0.01), hi)
}

/// Maps depths to interleaved RGB bytes: `lo_m` and `hi_m` span the map, on inverse
/// depth so that near structure gets most of the colours: `lo_m` (near) takes the
/// map's high end (magma's pale yellow, turbo's red), `hi_m` (far) its low end
/// (magma's black, turbo's blue turning dark). Pixels without depth (0 or non-finite) are black.
pub fn colourize_depth(depth_m: &[f32], lo_m: f32, hi_m: f32, map: ColourMap) -> Vec<u8> {
    let gradient = match map {
        ColourMap::Magma => colorous::MAGMA,
        ColourMap::Turbo => colorous::TURBO,
    };
    let (inv_lo, inv_hi) = (1.0 / hi_m.max(1e-6), 1.0 / lo_m.max(1e-6));
    depth_m
        .iter()
        .flat_map(|&d| {
            if !(d.is_finite() && d > 0.0) {
                return [0, 0, 0];
            }
            let t = ((1.0 / d - inv_lo) / (inv_hi - inv_lo).max(1e-12)).clamp(0.0, 1.0);
            let c = gradient.eval_continuous(t as f64);
            [c.r, c.g, c.b]
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn colour_range_spans_the_percentiles_capped() {
        // 0.1, 0.2, ..., 10 m with holes: the 2nd percentile is the 2nd value, the 98th the 98th.
        let mut d: Vec<f32> = (1..=100).map(|i| i as f32 / 10.0).collect();
        d.extend([0.0, f32::NAN, -1.0]);
        let close = |(a, b): (f32, f32), (x, y): (f32, f32)| (a - x).abs() < 1e-6 && (b - y).abs() < 1e-6;
        assert!(close(colour_range(&d, 20.0), (0.2, 9.8)), "{:?}", colour_range(&d, 20.0));
        assert!(close(colour_range(&d, 5.0), (0.2, 5.0)));
        assert!(close(colour_range(&[3.0; 10], 20.0), (2.99, 3.0)), "one depth: a 1 cm span");
        assert!(close(colour_range(&[0.0; 4], 20.0), (0.99, 1.0)), "no depth");
    }

    #[test]
    fn holes_are_black_and_near_differs_from_far() {
        let px = colourize_depth(&[0.0, 0.5, 10.0, f32::NAN], 0.5, 10.0, ColourMap::Magma);
        assert_eq!(&px[0..3], &[0, 0, 0]);
        assert_eq!(&px[9..12], &[0, 0, 0]);
        assert_ne!(&px[3..6], &px[6..9]);
    }

    #[test]
    fn near_is_bright_in_magma_and_red_in_turbo() {
        let luma = |p: &[u8]| 0.299 * p[0] as f64 + 0.587 * p[1] as f64 + 0.114 * p[2] as f64;
        let m = colourize_depth(&[0.5, 2.0, 10.0], 0.5, 10.0, ColourMap::Magma);
        assert!(luma(&m[0..3]) > luma(&m[3..6]) && luma(&m[3..6]) > luma(&m[6..9]), "magma: near brighter than far: {m:?}");
        assert!(luma(&m[0..3]) > 200.0 && luma(&m[6..9]) < 20.0, "{m:?}");
        // Inverse depth 1/0.6 and 1/2.08 m sit at 82% and 20% of the map.
        let t = colourize_depth(&[0.6, 2.08], 0.5, 10.0, ColourMap::Turbo);
        assert!(t[0] > t[2] && t[5] > t[3], "turbo: near red, far blue: {t:?}");
    }
}
