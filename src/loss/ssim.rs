//! Structural similarity with a 3x3 mean filter.

use burn::tensor::Tensor;
use burn::tensor::module::avg_pool2d;
use burn::tensor::ops::AvgPoolOptions;

use crate::cpu::mean_filter::try_mean3x3;
/// SSIM's constants, defined beside the fused kernel that computes with them too.
pub use crate::cpu::photometric::{SSIM_C1, SSIM_C2};

/// Per-pixel, per-channel SSIM of two images (SPEC "Losses"), in [-1, 1]; 1 where the
/// 3x3 neighbourhoods are identical.
///
/// # Shapes
/// - `x`, `y`: `[batch, C, H, W]`; output `[batch, C, H, W]`
pub fn ssim(x: Tensor<4>, y: Tensor<4>) -> Tensor<4> {
    let mu_x = mean3x3(x.clone());
    let mu_y = mean3x3(y.clone());
    let sigma_x = mean3x3(x.clone() * x.clone()) - mu_x.clone() * mu_x.clone();
    let sigma_y = mean3x3(y.clone() * y.clone()) - mu_y.clone() * mu_y.clone();
    let sigma_xy = mean3x3(x * y) - mu_x.clone() * mu_y.clone();
    let numerator = (mu_x.clone() * mu_y.clone()).mul_scalar(2.0).add_scalar(SSIM_C1) * sigma_xy.mul_scalar(2.0).add_scalar(SSIM_C2);
    let denominator = (mu_x.clone() * mu_x + mu_y.clone() * mu_y).add_scalar(SSIM_C1) * (sigma_x + sigma_y).add_scalar(SSIM_C2);
    numerator / denominator
}

/// 3x3 mean filter, stride 1, same-size output; border windows average only the pixels
/// inside the image (TensorFlow SAME pooling, PyTorch `count_include_pad=False`): the
/// dedicated CPU kernel where it applies, burn's `avg_pool2d` elsewhere.
///
/// # Shapes
/// - `x`: `[batch, C, H, W]`; output the same
pub fn mean3x3(x: Tensor<4>) -> Tensor<4> {
    try_mean3x3(&x).unwrap_or_else(|| {
        avg_pool2d(x, AvgPoolOptions::new([3, 3]).with_stride([1, 1]).with_padding([1, 1]).with_count_include_pad(false))
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{check_gradient, cpu, tensor, to_vec};

    fn image(seed: u64, n: usize) -> Vec<f64> {
        // A deterministic pseudo-random pattern in [-1, 1].
        (0..n).map(|i| (((i as u64 * 2654435761 + seed * 97) % 1000) as f64 / 500.0) - 1.0).collect()
    }

    #[test]
    fn ssim_of_an_image_with_itself_is_one() {
        let dev = cpu();
        let x = tensor(&image(1, 2 * 3 * 5 * 6), [2, 3, 5, 6], &dev);
        for v in to_vec(ssim(x.clone(), x)) {
            assert!((v - 1.0).abs() < 1e-12, "{v}");
        }
    }

    #[test]
    fn ssim_matches_a_hand_computed_window() {
        // 1x1x3x3 images: the centre pixel's window is the whole image.
        let dev = cpu();
        let xs = [0.1, 0.5, -0.3, 0.9, 0.0, 0.2, -0.7, 0.4, 0.6];
        let ys = [0.0, 0.4, -0.1, 0.8, 0.3, 0.1, -0.5, 0.2, 0.9];
        let mean = |v: &[f64]| v.iter().sum::<f64>() / v.len() as f64;
        let (mx, my) = (mean(&xs), mean(&ys));
        let sx = mean(&xs.iter().map(|a| a * a).collect::<Vec<_>>()) - mx * mx;
        let sy = mean(&ys.iter().map(|a| a * a).collect::<Vec<_>>()) - my * my;
        let sxy = mean(&xs.iter().zip(&ys).map(|(a, b)| a * b).collect::<Vec<_>>()) - mx * my;
        let expect = (2.0 * mx * my + SSIM_C1) * (2.0 * sxy + SSIM_C2) / ((mx * mx + my * my + SSIM_C1) * (sx + sy + SSIM_C2));
        let got = to_vec(ssim(tensor(&xs, [1, 1, 3, 3], &dev), tensor(&ys, [1, 1, 3, 3], &dev)));
        assert!((got[4] - expect).abs() < 1e-12, "{} vs {expect}", got[4]);
        // The corner window holds only the 4 pixels inside the image.
        let idx = [0usize, 1, 3, 4];
        let pick = |v: &[f64]| idx.iter().map(|&i| v[i]).collect::<Vec<_>>();
        let (cx, cy) = (pick(&xs), pick(&ys));
        let (mx, my) = (mean(&cx), mean(&cy));
        let sx = mean(&cx.iter().map(|a| a * a).collect::<Vec<_>>()) - mx * mx;
        let sy = mean(&cy.iter().map(|a| a * a).collect::<Vec<_>>()) - my * my;
        let sxy = mean(&cx.iter().zip(&cy).map(|(a, b)| a * b).collect::<Vec<_>>()) - mx * my;
        let expect = (2.0 * mx * my + SSIM_C1) * (2.0 * sxy + SSIM_C2) / ((mx * mx + my * my + SSIM_C1) * (sx + sy + SSIM_C2));
        assert!((got[0] - expect).abs() < 1e-12, "{} vs {expect}", got[0]);
    }

    #[test]
    fn ssim_gradient_matches_finite_differences() {
        let dev = cpu();
        let y = image(7, 2 * 4 * 5);
        let yt = tensor(&y, [1, 2, 4, 5], &dev);
        check_gradient(
            &image(3, 2 * 4 * 5),
            [1, 2, 4, 5],
            |x| {
                let y = yt.clone().to_device(&x.device());
                ssim(x, y).sum().reshape([1])
            },
            1e-6,
            1e-6,
        );
    }
}
