//! Weak depth supervision from sensor ground truth (the paper's L_W).

use burn::tensor::module::adaptive_avg_pool2d;
use burn::tensor::{Bool, Tensor};

/// How predicted depth is compared with ground truth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SupervisionVariant {
    /// Metric RMSE in metres (SPEC default): the model learns metric depth.
    #[default]
    Metric,
    /// The authors' code: ground truth first multiplied by `mean(D) / mean(D_gt)` per
    /// frame over its valid pixels, so only relative depth is supervised (not metric).
    ScaleAligned,
}

/// Pixels whose ground-truth depth is usable: finite and `> 0` (0 and NaN mark holes).
///
/// # Shapes
/// - `depth_gt_m`: `[batch, 1, H, W]`; output `[batch, 1, H, W]`
pub fn depth_valid_mask(depth_gt_m: Tensor<4>) -> Tensor<4, Bool> {
    depth_gt_m.clone().is_finite().bool_and(depth_gt_m.greater_elem(0.0))
}

/// Ground truth with holes set to 0 and the 0/1 validity mask in the same dtype.
fn clean(depth_gt_m: Tensor<4>) -> (Tensor<4>, Tensor<4>) {
    let depth_gt_m = depth_gt_m.detach();
    let valid = depth_valid_mask(depth_gt_m.clone());
    let cleaned = depth_gt_m.clone().mask_fill(valid.clone().bool_not(), 0.0);
    let valid = valid.float().cast(depth_gt_m.dtype());
    (cleaned, valid)
}

/// Area-downsamples ground-truth depth from its valid pixels only: each output pixel
/// is the mean of the valid input pixels it covers, or 0 (a hole) when it covers none.
/// Holes are never averaged in (SPEC "Losses").
///
/// # Shapes
/// - `depth_gt_m`: `[batch, 1, H, W]`, holes 0 / NaN / inf; output `[batch, 1, h, w]`
pub fn downsample_depth(depth_gt_m: Tensor<4>, size: [usize; 2]) -> Tensor<4> {
    let (cleaned, valid) = clean(depth_gt_m);
    let sum = adaptive_avg_pool2d(cleaned, size);
    let count = adaptive_avg_pool2d(valid, size);
    let has_any = count.clone().greater_elem(0.0);
    (sum / count.clamp_min(1e-12)).mask_fill(has_any.bool_not(), 0.0)
}

/// The weak-supervision loss of one scale (SPEC "Losses"): over the pixels with valid
/// ground truth of all frames in the batch, `n_frames * sqrt(mean((D - D_gt)^2))`, in
/// metres. Returns exactly 0 (with zero gradient) when no pixel has ground truth.
///
/// A tiny constant (1e-12 m^2) inside the square root keeps the gradient finite when
/// the prediction equals the ground truth.
///
/// # Shapes
/// - `depth_m`: predicted depth `[frames, 1, H, W]` (all snippet frames stacked);
///   `depth_gt_m`: `[frames, 1, H, W]`, holes 0 / NaN / inf; output `[1]`
pub fn supervision_loss(depth_m: Tensor<4>, depth_gt_m: Tensor<4>, n_frames: usize, variant: SupervisionVariant) -> Tensor<1> {
    let (gt, valid) = clean(depth_gt_m);
    let gt = match variant {
        SupervisionVariant::Metric => gt,
        SupervisionVariant::ScaleAligned => {
            let count = valid.clone().sum_dims(&[1, 2, 3]).clamp_min(1.0);
            let mean_pred = (depth_m.clone() * valid.clone()).sum_dims(&[1, 2, 3]) / count.clone();
            let mean_gt = gt.clone().sum_dims(&[1, 2, 3]) / count;
            gt * (mean_pred / mean_gt.clamp_min(1e-12))
        }
    };
    let count = valid.clone().sum();
    let diff = (depth_m - gt) * valid;
    let mse = (diff.clone() * diff).sum() / count.clone().clamp_min(1.0);
    let has_any = count.greater_elem(0.0).float().cast(mse.dtype());
    mse.add_scalar(1e-12).sqrt().mul_scalar(n_frames as f64) * has_any
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{check_gradient, cpu, tensor, to_vec};

    #[test]
    fn metric_rmse_on_valid_pixels() {
        let dev = cpu();
        let pred = tensor(&[1.0, 2.0, 3.0, 4.0], [1, 1, 2, 2], &dev);
        let gt = tensor(&[1.5, 0.0, 2.0, f64::NAN], [1, 1, 2, 2], &dev);
        // Valid: pixels 0 and 2; errors 0.5 and 1.0.
        let expect = 3.0 * ((0.25 + 1.0) / 2.0f64 + 1e-12).sqrt();
        let got = to_vec(supervision_loss(pred, gt, 3, SupervisionVariant::Metric))[0];
        assert!((got - expect).abs() < 1e-12, "{got} vs {expect}");
    }

    #[test]
    fn no_ground_truth_gives_zero() {
        let dev = cpu();
        let pred = tensor(&[1.0, 2.0, 3.0, 4.0], [1, 1, 2, 2], &dev);
        let gt = tensor(&[0.0, f64::NAN, f64::INFINITY, -1.0], [1, 1, 2, 2], &dev);
        assert_eq!(to_vec(supervision_loss(pred, gt, 5, SupervisionVariant::Metric))[0], 0.0);
    }

    #[test]
    fn scale_aligned_ignores_global_scale() {
        let dev = cpu();
        let gt: Vec<f64> = (0..8).map(|i| 1.0 + i as f64 * 0.3).collect();
        let pred: Vec<f64> = gt.iter().map(|v| v * 0.37).collect();
        let loss =
            supervision_loss(tensor(&pred, [2, 1, 2, 2], &dev), tensor(&gt, [2, 1, 2, 2], &dev), 2, SupervisionVariant::ScaleAligned);
        assert!(to_vec(loss)[0] < 1e-5);
    }

    #[test]
    fn holes_change_neither_loss_nor_gradient() {
        let dev = cpu();
        let ad = dev.clone().autodiff();
        let pred = [1.0, 2.0, 3.0, 4.0, 5.0, 6.0];
        let gt_full = [1.2, 2.5, 2.0, 4.1, 4.0, 6.6];
        let with_holes = |holes: [f64; 2]| {
            // Pixels 1 and 4 are holes; their "ground truth" must not matter.
            let mut gt = gt_full;
            gt[1] = holes[0];
            gt[4] = holes[1];
            let p = tensor(&pred, [1, 1, 2, 3], &ad).require_grad();
            let l = supervision_loss(p.clone(), tensor(&gt, [1, 1, 2, 3], &ad), 1, SupervisionVariant::Metric);
            let g = to_vec(p.grad(&l.backward()).unwrap());
            (to_vec(l)[0], g)
        };
        let (l0, g0) = with_holes([0.0, 0.0]);
        for holes in [[f64::NAN, f64::INFINITY], [f64::NEG_INFINITY, -3.0], [0.0, f64::NAN]] {
            let (l, g) = with_holes(holes);
            assert_eq!(l, l0);
            assert_eq!(g, g0);
        }
        assert!(g0.iter().all(|v| v.is_finite()));
        assert_eq!(g0[1], 0.0);
        assert_eq!(g0[4], 0.0);
    }

    #[test]
    fn downsampling_skips_holes() {
        let dev = cpu();
        // 2x4 -> 1x2: left block has values 2, 4 and two holes -> 3; right block all holes.
        let gt = tensor(&[2.0, 0.0, f64::NAN, 0.0, f64::NAN, 4.0, 0.0, 0.0], [1, 1, 2, 4], &dev);
        assert_eq!(to_vec(downsample_depth(gt, [1, 2])), vec![3.0, 0.0]);
    }

    #[test]
    fn gradients_match_finite_differences() {
        let dev = cpu();
        let gt: Vec<f64> = (0..12).map(|i| if i % 5 == 0 { 0.0 } else { 1.0 + (i as f64 * 0.37) % 2.0 }).collect();
        let gtt = tensor(&gt, [2, 1, 2, 3], &dev);
        let pred: Vec<f64> = (0..12).map(|i| 0.8 + (i as f64 * 0.53) % 2.5).collect();
        for variant in [SupervisionVariant::Metric, SupervisionVariant::ScaleAligned] {
            check_gradient(
                &pred,
                [2, 1, 2, 3],
                |p| {
                    let g = gtt.clone().to_device(&p.device());
                    supervision_loss(p, g, 2, variant)
                },
                1e-6,
                1e-6,
            );
        }
    }
}
