//! The community's depth metrics (Eigen et al.), per image then averaged.

use serde::{Deserialize, Serialize};

/// Which pixels count and how the prediction is scaled.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct DepthEvalOptions {
    /// Pixels with ground truth above this count, metres (indoor: 0.1).
    pub min_depth_m: f64,
    /// Pixels with ground truth below this count, metres (indoor: 10).
    pub max_depth_m: f64,
    /// Multiply each prediction by median(gt) / median(pred) over its valid pixels.
    pub median_scaling: bool,
}

impl DepthEvalOptions {
    /// Errors unless `0 <= min_depth_m < max_depth_m` (NaN fails too).
    pub fn validate(&self) -> crate::Result<()> {
        let (lo, hi) = (self.min_depth_m, self.max_depth_m);
        if lo >= 0.0 && lo < hi {
            return Ok(());
        }
        Err(crate::Error::invalid("--min-depth/--max-depth", format!("need 0 <= min < max, found {lo} and {hi}")))
    }
}

impl Default for DepthEvalOptions {
    fn default() -> Self {
        Self { min_depth_m: 0.1, max_depth_m: 10.0, median_scaling: false }
    }
}

/// Depth error metrics of one image (or their mean over images).
#[derive(Debug, Clone, Copy, PartialEq, Default, Serialize, Deserialize)]
pub struct DepthMetrics {
    /// mean(|pred - gt| / gt).
    pub abs_rel: f64,
    /// mean((pred - gt)^2 / gt).
    pub sq_rel: f64,
    /// sqrt(mean((pred - gt)^2)), metres.
    pub rmse: f64,
    /// sqrt(mean((ln pred - ln gt)^2)).
    pub rmse_log: f64,
    /// Fraction with max(pred/gt, gt/pred) < 1.25.
    pub a1: f64,
    /// ... < 1.25^2.
    pub a2: f64,
    /// ... < 1.25^3.
    pub a3: f64,
}

/// The median of `values` (sorted in place; the mean of the middle two for an even
/// count).
pub(crate) fn median(values: &mut [f64]) -> f64 {
    values.sort_by(|a, b| a.total_cmp(b));
    let n = values.len();
    if n % 2 == 1 { values[n / 2] } else { 0.5 * (values[n / 2 - 1] + values[n / 2]) }
}

/// The upper of the middle two values of `values` (sorted in place) for an even count,
/// the middle one for an odd count: the median the figures, the reconstruction with the
/// recorded poses and the diagnostics' stand-ins use. Panics on an empty slice.
pub(crate) fn upper_median(values: &mut [f32]) -> f32 {
    values.sort_by(|a, b| a.total_cmp(b));
    values[values.len() / 2]
}

/// The metrics of one image. Valid pixels: ground truth finite with
/// `min < gt < max` and a finite prediction. With median scaling, the prediction is
/// multiplied by `median(gt) / median(pred)` over the valid pixels; predictions are then
/// clamped to `[min, max]`. Returns `None` when no pixel is valid.
///
/// # Shapes
/// - `pred_m`, `gt_m`: the same number of pixels, metres
pub fn depth_metrics(pred_m: &[f32], gt_m: &[f32], options: &DepthEvalOptions) -> Option<DepthMetrics> {
    assert_eq!(pred_m.len(), gt_m.len(), "prediction and ground truth differ in size");
    let (lo, hi) = (options.min_depth_m, options.max_depth_m);
    let mut pairs: Vec<(f64, f64)> = pred_m
        .iter()
        .zip(gt_m)
        .map(|(&p, &g)| (p as f64, g as f64))
        .filter(|&(p, g)| g.is_finite() && g > lo && g < hi && p.is_finite())
        .collect();
    if pairs.is_empty() {
        return None;
    }
    if options.median_scaling {
        let mut p: Vec<f64> = pairs.iter().map(|x| x.0).collect();
        let mut g: Vec<f64> = pairs.iter().map(|x| x.1).collect();
        let mp = median(&mut p);
        let scale = if mp > 0.0 { median(&mut g) / mp } else { 1.0 };
        for x in &mut pairs {
            x.0 *= scale;
        }
    }
    let n = pairs.len() as f64;
    let mut m = DepthMetrics::default();
    for &(p, g) in &pairs {
        let p = p.clamp(lo, hi);
        let d = p - g;
        m.abs_rel += d.abs() / g;
        m.sq_rel += d * d / g;
        m.rmse += d * d;
        m.rmse_log += (p.ln() - g.ln()).powi(2);
        let ratio = (p / g).max(g / p);
        m.a1 += (ratio < 1.25) as u8 as f64;
        m.a2 += (ratio < 1.25f64.powi(2)) as u8 as f64;
        m.a3 += (ratio < 1.25f64.powi(3)) as u8 as f64;
    }
    Some(DepthMetrics {
        abs_rel: m.abs_rel / n,
        sq_rel: m.sq_rel / n,
        rmse: (m.rmse / n).sqrt(),
        rmse_log: (m.rmse_log / n).sqrt(),
        a1: m.a1 / n,
        a2: m.a2 / n,
        a3: m.a3 / n,
    })
}

/// The mean of per-image metrics (None for an empty list).
pub fn mean_metrics(per_image: &[DepthMetrics]) -> Option<DepthMetrics> {
    if per_image.is_empty() {
        return None;
    }
    let n = per_image.len() as f64;
    let mut m = DepthMetrics::default();
    for x in per_image {
        m.abs_rel += x.abs_rel / n;
        m.sq_rel += x.sq_rel / n;
        m.rmse += x.rmse / n;
        m.rmse_log += x.rmse_log / n;
        m.a1 += x.a1 / n;
        m.a2 += x.a2 / n;
        m.a3 += x.a3 / n;
    }
    Some(m)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn depth_ranges_must_be_ordered_and_non_negative() {
        let range = |lo: f64, hi: f64| DepthEvalOptions { min_depth_m: lo, max_depth_m: hi, median_scaling: false }.validate();
        assert!(range(0.1, 10.0).is_ok() && range(0.0, 80.0).is_ok());
        for (lo, hi) in [(5.0, 5.0), (10.0, 0.1), (-1.0, 10.0), (f64::NAN, 10.0), (0.1, f64::NAN)] {
            let e = range(lo, hi).unwrap_err().to_string();
            assert!(e.contains("--min-depth/--max-depth") && e.contains("min < max"), "{lo} {hi}: {e}");
        }
    }

    #[test]
    fn hand_computed_metrics_with_holes() {
        // Valid: (2, 1) and (2, 4); (1, 0) is a hole, (3, NaN) and (1, 20) are out.
        let pred = [2.0, 2.0, 1.0, 3.0, 1.0];
        let gt = [1.0, 4.0, 0.0, f32::NAN, 20.0];
        let m = depth_metrics(&pred, &gt, &DepthEvalOptions::default()).unwrap();
        assert!((m.abs_rel - (1.0 + 0.5) / 2.0).abs() < 1e-12);
        assert!((m.sq_rel - (1.0 + 1.0) / 2.0).abs() < 1e-12);
        assert!((m.rmse - ((1.0 + 4.0) / 2.0f64).sqrt()).abs() < 1e-12);
        assert!((m.rmse_log - (2.0f64.ln().powi(2)).sqrt()).abs() < 1e-12);
        // Both ratios are 2 > 1.25^3 = 1.95.
        assert_eq!((m.a1, m.a2, m.a3), (0.0, 0.0, 0.0));
        let m = depth_metrics(&[1.5, 1.2], &[1.0, 1.0], &DepthEvalOptions::default()).unwrap();
        assert_eq!((m.a1, m.a2, m.a3), (0.5, 1.0, 1.0));
        // Median scaling: medians gt 2.5, pred 2 -> scale 1.25: (2.5, 1) and (2.5, 4).
        let opts = DepthEvalOptions { median_scaling: true, ..Default::default() };
        let m = depth_metrics(&pred, &gt, &opts).unwrap();
        assert!((m.abs_rel - (1.5 + 1.5 / 4.0) / 2.0).abs() < 1e-12);
        assert!(depth_metrics(&[1.0], &[0.0], &opts).is_none());
    }

    #[test]
    fn a_scaled_prediction_is_perfect_after_median_scaling() {
        let gt: Vec<f32> = (1..50).map(|i| 0.2 + i as f32 * 0.1).collect();
        let pred: Vec<f32> = gt.iter().map(|g| g * 0.3).collect();
        let m = depth_metrics(&pred, &gt, &DepthEvalOptions { median_scaling: true, ..Default::default() }).unwrap();
        assert!(m.rmse < 1e-5 && m.abs_rel < 1e-5 && m.a1 == 1.0);
    }
}
