//! Forward-backward rigid-flow consistency (the paper's L_C).

use burn::tensor::Tensor;

use crate::geometry::bilinear_sample;

/// The forward-backward check of one direction: `delta(p) = f_f(p) + f_b(p + f_f(p))`.
#[derive(Debug, Clone)]
pub struct FlowConsistency {
    /// Mean over the two flow channels of `|delta|`, in pixels of the flows' scale,
    /// `[batch, 1, H, W]`; differentiable in both flows.
    pub error_px: Tensor<4>,
    /// 1 where the pixel passes the test (non-occluded), 0 elsewhere,
    /// `[batch, 1, H, W]`; carries no gradient.
    pub non_occluded: Tensor<4>,
}

/// Forward-backward consistency of a rigid flow pair (SPEC "Losses"): a pixel is
/// non-occluded when `2^k |delta| < max(alpha, beta 2^k |f_f|)`, the test taken in
/// full-resolution pixels (the flows are in pixels of scale `scale`).
///
/// The paper's constants are `alpha = 3.0`, `beta = 0.05`.
///
/// # Shapes
/// - `flow_fwd`: `f_{r->s}`, `[batch, 2, H, W]` on the grid of r; `flow_bwd`: `f_{s->r}`,
///   `[batch, 2, H, W]` on the grid of s; channel 0 = x
pub fn flow_consistency(flow_fwd: Tensor<4>, flow_bwd: Tensor<4>, scale: usize, alpha: f64, beta: f64) -> FlowConsistency {
    let [batch, _, height, width] = flow_fwd.dims();
    let grid = crate::geometry::pixel_grid(height, width, &flow_fwd.device(), flow_fwd.dtype())
        .slice([0..1, 0..2, 0..height * width])
        .reshape([1, 2, height, width]);
    let flow_bwd_at = bilinear_sample(flow_bwd, flow_fwd.clone() + grid.expand([batch, 2, height, width]));
    let delta = flow_fwd.clone() + flow_bwd_at;
    let to_full = (1u64 << scale) as f64;
    let norm = |f: Tensor<4>| (f.clone() * f).sum_dim(1).sqrt();
    let delta_full = norm(delta.clone().detach()).mul_scalar(to_full);
    let bound = norm(flow_fwd.detach()).mul_scalar(beta * to_full).clamp_min(alpha);
    let non_occluded = delta_full.lower(bound).float().cast(delta.dtype());
    FlowConsistency { error_px: delta.abs().mean_dim(1), non_occluded }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{check_gradient, cpu, tensor, to_vec};

    #[test]
    fn opposite_constant_flows_are_consistent() {
        let dev = cpu();
        let (h, w) = (5, 6);
        let fwd: Vec<f64> = [1.0; 30].into_iter().chain([0.5; 30]).collect();
        let bwd: Vec<f64> = fwd.iter().map(|v| -v).collect();
        let c = flow_consistency(tensor(&fwd, [1, 2, h, w], &dev), tensor(&bwd, [1, 2, h, w], &dev), 0, 3.0, 0.05);
        let err = to_vec(c.error_px);
        let mask = to_vec(c.non_occluded);
        // Inside the image (x + 1 <= 5, y + 0.5 <= 4) the flows cancel exactly.
        for i in 0..h - 1 {
            for j in 0..w - 1 {
                assert!(err[i * w + j].abs() < 1e-12);
                assert_eq!(mask[i * w + j], 1.0);
            }
        }
    }

    #[test]
    fn inconsistency_threshold_is_in_full_resolution_pixels() {
        let dev = cpu();
        // Zero forward flow, backward flow of 1 px: |delta| = 1 px at scale 0 (passes,
        // 1 < 3) but 4 full-resolution px at scale 2 (fails, 4 > 3).
        let fwd = tensor(&[0.0; 2 * 9], [1, 2, 3, 3], &dev);
        let bwd: Vec<f64> = [1.0; 9].into_iter().chain([0.0; 9]).collect();
        let bwd = tensor(&bwd, [1, 2, 3, 3], &dev);
        let at0 = to_vec(flow_consistency(fwd.clone(), bwd.clone(), 0, 3.0, 0.05).non_occluded);
        let at2 = flow_consistency(fwd, bwd, 2, 3.0, 0.05);
        assert!(at0.iter().all(|&m| m == 1.0));
        assert!(to_vec(at2.non_occluded).iter().all(|&m| m == 0.0));
        // error = mean over channels of |delta| = (1 + 0) / 2.
        assert!(to_vec(at2.error_px).iter().all(|&e| (e - 0.5).abs() < 1e-12));
    }

    #[test]
    fn error_gradient_matches_finite_differences() {
        let dev = cpu();
        let bwd: Vec<f64> = (0..2 * 4 * 5).map(|i| ((i * 13) % 7) as f64 * 0.1 - 0.3).collect();
        let bt = tensor(&bwd, [1, 2, 4, 5], &dev);
        let fwd: Vec<f64> = (0..2 * 4 * 5).map(|i| ((i * 31) % 11) as f64 * 0.07 + 0.013).collect();
        check_gradient(
            &fwd,
            [1, 2, 4, 5],
            |f| {
                let b = bt.clone().to_device(&f.device());
                flow_consistency(f, b, 0, 3.0, 0.05).error_px.sum().reshape([1])
            },
            1e-6,
            1e-6,
        );
    }
}
