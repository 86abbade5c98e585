//! Edge-aware disparity smoothness.

use burn::tensor::Tensor;

/// First-order edge-aware smoothness of disparity (SPEC "Losses", GeoNet's form):
/// `mean(|dx d| exp(-mean_c |dx I|)) + mean(|dy d| exp(-mean_c |dy I|))`.
///
/// # Shapes
/// - `disp`: `[batch, 1, H, W]`; `image`: `[batch, C, H, W]` in [-1, 1]; output `[1]`
pub fn edge_aware_smoothness(disp: Tensor<4>, image: Tensor<4>) -> Tensor<1> {
    let [b, _, h, w] = disp.dims();
    let [_, c, _, _] = image.dims();
    let dx = |t: Tensor<4>, ch: usize| t.clone().slice([0..b, 0..ch, 0..h, 1..w]) - t.slice([0..b, 0..ch, 0..h, 0..w - 1]);
    let dy = |t: Tensor<4>, ch: usize| t.clone().slice([0..b, 0..ch, 1..h, 0..w]) - t.slice([0..b, 0..ch, 0..h - 1, 0..w]);
    let weight_x = dx(image.clone(), c).abs().mean_dim(1).neg().exp();
    let weight_y = dy(image, c).abs().mean_dim(1).neg().exp();
    (dx(disp.clone(), 1).abs() * weight_x).mean() + (dy(disp, 1).abs() * weight_y).mean()
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{check_gradient, cpu, tensor, to_vec};

    #[test]
    fn flat_image_gives_plain_total_variation() {
        let dev = cpu();
        // disp rows [0,1,2]: dx = 1 everywhere, dy = 0; constant image: weights 1.
        let disp = tensor(&[0., 1., 2., 0., 1., 2.], [1, 1, 2, 3], &dev);
        let img = tensor(&[0.5; 6], [1, 1, 2, 3], &dev);
        assert!((to_vec(edge_aware_smoothness(disp.clone(), img))[0] - 1.0).abs() < 1e-12);
        // An image edge between columns 1 and 2 of height 1 damps that step by exp(-1).
        let img = tensor(&[0., 0., 1., 0., 0., 1.], [1, 1, 2, 3], &dev);
        let expect = (1.0 + (-1.0f64).exp()) / 2.0;
        assert!((to_vec(edge_aware_smoothness(disp, img))[0] - expect).abs() < 1e-12);
        // A constant disparity is perfectly smooth.
        let img = tensor(&[0., 0., 1., 0., 0., 1.], [1, 1, 2, 3], &dev);
        assert_eq!(to_vec(edge_aware_smoothness(tensor(&[2.0; 6], [1, 1, 2, 3], &dev), img))[0], 0.0);
    }

    #[test]
    fn gradient_matches_finite_differences() {
        let dev = cpu();
        let img: Vec<f64> = (0..3 * 4 * 5).map(|i| ((i * 53) % 17) as f64 / 8.5 - 1.0).collect();
        let it = tensor(&img, [1, 3, 4, 5], &dev);
        let d: Vec<f64> = (0..20).map(|i| 0.3 + ((i * 7) % 9) as f64 * 0.11).collect();
        check_gradient(&d, [1, 1, 4, 5], |d| edge_aware_smoothness(d, it.clone()), 1e-6, 1e-6);
    }
}
