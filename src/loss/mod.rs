//! The losses of Indoor GeoNet (SPEC "Losses"): photometric (SSIM + L1), edge-aware
//! smoothness, forward-backward rigid-flow consistency and weak depth supervision, and
//! the multi-scale total.
//!
//! Every term is a pure function of tensors; the constants are the SPEC's (GeoNet's
//! and the Indoor GeoNet authors') and live in [`LossConfig`].

mod consistency;
mod photometric;
mod smoothness;
mod ssim;
mod supervision;
mod total;

pub use consistency::{FlowConsistency, flow_consistency};
pub use photometric::{photometric_error, photometric_error_composed};
pub use smoothness::edge_aware_smoothness;
pub use ssim::{SSIM_C1, SSIM_C2, ssim};
pub use supervision::{SupervisionVariant, depth_valid_mask, downsample_depth, supervision_loss};
pub use total::{LossConfig, LossTerms, ScaleBatch, total_loss};

use burn::tensor::Tensor;

/// Mean of `values` over the pixels where `mask` is 1: `sum(v * m) / max(sum(m), 1)`.
/// Returns 0 when the mask is empty.
///
/// # Shapes
/// - `values`: `[batch, C, H, W]`; `mask`: `[batch, 1, H, W]` of 0/1 (broadcast over C;
///   the count is taken per channel, so C = 1 is the usual case); output `[1]`
pub fn masked_mean(values: Tensor<4>, mask: Tensor<4>) -> Tensor<1> {
    let [_, c, _, _] = values.dims();
    let count = mask.clone().sum().mul_scalar(c as f64);
    (values * mask).sum() / count.clamp_min(1.0)
}
