//! The photometric error of view synthesis.

use burn::tensor::Tensor;

use super::ssim::ssim;

/// Per-pixel photometric error (SPEC "Losses"):
/// `F = ssim_weight * clamp((1 - SSIM(a, b)) / 2, 0, 1) + (1 - ssim_weight) * |a - b|`,
/// averaged over colour channels. The paper's `ssim_weight` is 0.85 (GeoNet's alpha).
/// On the CPU backend this runs the fused op of [`crate::cpu::photometric`];
/// `INDOOR_GEONET_UNFUSED_PHOTOMETRIC=1` (or the generic kernels forced) selects the
/// composed [`photometric_error_composed`], for before/after timing.
///
/// # Shapes
/// - `target`, `synthesised`: `[batch, C, H, W]` in [-1, 1]; output `[batch, 1, H, W]`
pub fn photometric_error(target: Tensor<4>, synthesised: Tensor<4>, ssim_weight: f64) -> Tensor<4> {
    assert_eq!(target.dims(), synthesised.dims(), "photometric_error: target and synthesised image shapes differ");
    if let Some(out) = crate::cpu::photometric::try_photometric_error(&target, &synthesised, ssim_weight) {
        return out;
    }
    photometric_error_composed(target, synthesised, ssim_weight)
}

/// [`photometric_error`] composed from tensor ops (SSIM through [`ssim`]), on any backend.
pub fn photometric_error_composed(target: Tensor<4>, synthesised: Tensor<4>, ssim_weight: f64) -> Tensor<4> {
    let dssim = ssim(target.clone(), synthesised.clone()).neg().add_scalar(1.0).mul_scalar(0.5).clamp(0.0, 1.0);
    let l1 = (target - synthesised).abs();
    (dssim.mul_scalar(ssim_weight) + l1.mul_scalar(1.0 - ssim_weight)).mean_dim(1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{check_gradient, cpu, tensor, to_vec};

    #[test]
    fn identical_images_have_zero_error() {
        let dev = cpu();
        let v: Vec<f64> = (0..3 * 4 * 4).map(|i| ((i * 37) % 11) as f64 / 5.5 - 1.0).collect();
        let x = tensor(&v, [1, 3, 4, 4], &dev);
        assert!(to_vec(photometric_error(x.clone(), x, 0.85)).iter().all(|&e| e.abs() < 1e-12));
    }

    #[test]
    fn constant_offset_gives_the_l1_and_ssim_terms() {
        // Two constant images a and b: sigma = 0, so SSIM = (2ab + C1) / (a^2 + b^2 + C1).
        let dev = cpu();
        let (a, b) = (0.2, -0.4);
        let x = tensor(&[a; 12], [1, 3, 2, 2], &dev);
        let y = tensor(&[b; 12], [1, 3, 2, 2], &dev);
        let c1 = super::super::SSIM_C1;
        let s = (2.0 * a * b + c1) / (a * a + b * b + c1);
        let expect = 0.85 * ((1.0 - s) / 2.0f64).clamp(0.0, 1.0) + 0.15 * (a - b).abs();
        for e in to_vec(photometric_error(x, y, 0.85)) {
            assert!((e - expect).abs() < 1e-12, "{e} vs {expect}");
        }
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let dev = cpu();
        let t: Vec<f64> = (0..3 * 4 * 5).map(|i| ((i * 53) % 17) as f64 / 8.5 - 1.0).collect();
        let tt = tensor(&t, [1, 3, 4, 5], &dev);
        let x: Vec<f64> = (0..3 * 4 * 5).map(|i| ((i * 29 + 5) % 13) as f64 / 6.5 - 1.0).collect();
        check_gradient(&x, [1, 3, 4, 5], |x| photometric_error(tt.clone(), x, 0.85).sum().reshape([1]), 1e-6, 1e-5);
    }
}
