//! The multi-scale total loss of one batch of snippets.

use burn::tensor::Tensor;

use super::{SupervisionVariant, edge_aware_smoothness, flow_consistency, masked_mean, photometric_error, supervision_loss};
use crate::geometry::{WarpOptions, invert_transform, inverse_warp};

/// Weights and options of the total loss; the defaults are the paper's (SPEC "Losses").
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct LossConfig {
    /// lambda_P, weight of the photometric term (paper: 1).
    pub photometric_weight: f64,
    /// lambda_D, weight of the edge-aware smoothness term (paper: 0.5); the term is
    /// further weighted 1/2^k at scale k.
    pub smoothness_weight: f64,
    /// lambda_C, weight of the forward-backward consistency term (paper: 0.2).
    pub consistency_weight: f64,
    /// lambda_W, weight of the weak depth supervision (paper: 1 for WSup; 0 gives the
    /// unsupervised model).
    pub supervision_weight: f64,
    /// Weight of the SSIM part of the photometric error (GeoNet's alpha: 0.85).
    pub ssim_weight: f64,
    /// Use the forward-backward consistency term and mask occluded pixels out of the
    /// photometric term (SPEC default: on; the authors' code trains without it).
    pub consistency: bool,
    /// alpha of the consistency test, full-resolution pixels (paper: 3.0).
    pub consistency_alpha: f64,
    /// beta of the consistency test, relative to the flow length (paper: 0.05).
    pub consistency_beta: f64,
    /// How ground-truth depth supervises the prediction.
    pub supervision: SupervisionVariant,
    /// View-synthesis validity options.
    pub warp: WarpOptions,
}

impl Default for LossConfig {
    fn default() -> Self {
        Self {
            photometric_weight: 1.0,
            smoothness_weight: 0.5,
            consistency_weight: 0.2,
            supervision_weight: 1.0,
            ssim_weight: 0.85,
            consistency: true,
            consistency_alpha: 3.0,
            consistency_beta: 0.05,
            supervision: SupervisionVariant::Metric,
            warp: WarpOptions::default(),
        }
    }
}

/// The inputs of one pyramid scale for a batch of snippets.
#[derive(Debug, Clone)]
pub struct ScaleBatch {
    /// The snippet's frames at this scale, in snippet order (the reference is the middle
    /// one, index `N / 2`), each `[batch, 3, H_k, W_k]` in [-1, 1].
    pub frames: Vec<Tensor<4>>,
    /// DepthNet's disparity of each frame at this scale, each `[batch, 1, H_k, W_k]`, 1/m.
    pub disps: Vec<Tensor<4>>,
    /// Intrinsics at this scale, `[batch, 3, 3]`.
    pub intrinsics: Tensor<3>,
    /// Ground-truth depth of each frame at this scale (see
    /// [`super::downsample_depth`]), each `[batch, 1, H_k, W_k]` in metres with holes
    /// 0 / NaN; `None` when the batch has no ground truth.
    pub depth_gt: Option<Vec<Tensor<4>>>,
}

/// Each term of the loss summed over scales (unweighted by the lambdas; the
/// smoothness term includes its 1/2^k), and the weighted total. All `[1]`.
#[derive(Debug, Clone)]
pub struct LossTerms {
    /// `sum_k lambda_P L_P + lambda_D L_D / 2^k + lambda_C L_C + lambda_W L_W`.
    pub total: Tensor<1>,
    /// `sum_k L_P`.
    pub photometric: Tensor<1>,
    /// `sum_k L_D / 2^k`.
    pub smoothness: Tensor<1>,
    /// `sum_k L_C` (0 with consistency off).
    pub consistency: Tensor<1>,
    /// `sum_k L_W` (0 without ground truth).
    pub supervision: Tensor<1>,
}

/// The total loss of a batch (SPEC "Losses"): neighbours warped into the reference
/// ("fwd") and the reference into each neighbour ("bwd") at every scale.
///
/// # Shapes
/// - `scales`: one [`ScaleBatch`] per scale, finest first (scale k = index)
/// - `src_from_ref`: one `[batch, 4, 4]` transform T_{r->s} per neighbour, in snippet
///   order without the reference (N - 1 of them)
pub fn total_loss(scales: &[ScaleBatch], src_from_ref: &[Tensor<3>], config: &LossConfig) -> LossTerms {
    assert!(!scales.is_empty(), "total_loss needs at least one scale");
    let n_frames = scales[0].frames.len();
    assert!(n_frames >= 2 && n_frames % 2 == 1, "a snippet has an odd number of frames >= 3, got {n_frames}");
    assert_eq!(src_from_ref.len(), n_frames - 1, "one pose per neighbour");
    let reference = n_frames / 2;
    let n_src = n_frames - 1;
    let fwd_pose = Tensor::cat(src_from_ref.to_vec(), 0);
    let bwd_pose = invert_transform(fwd_pose.clone());

    let mut sums: Option<[Tensor<1>; 4]> = None;
    for (k, s) in scales.iter().enumerate() {
        assert_eq!(s.frames.len(), n_frames, "scale {k}: frames");
        assert_eq!(s.disps.len(), n_frames, "scale {k}: disparities");
        let neighbours = |v: &[Tensor<4>]| -> Vec<Tensor<4>> {
            v.iter().enumerate().filter(|(i, _)| *i != reference).map(|(_, t)| t.clone()).collect()
        };
        let repeat_ref = |t: &Tensor<4>| Tensor::cat(vec![t.clone(); n_src], 0);
        let img_ref = repeat_ref(&s.frames[reference]);
        let img_src = Tensor::cat(neighbours(&s.frames), 0);
        let depth_ref = repeat_ref(&s.disps[reference]).recip();
        let depth_src = Tensor::cat(neighbours(&s.disps), 0).recip();
        let k_rep = Tensor::cat(vec![s.intrinsics.clone(); n_src], 0);

        let fwd = inverse_warp(img_src.clone(), depth_ref, fwd_pose.clone(), k_rep.clone(), config.warp);
        let bwd = inverse_warp(img_ref.clone(), depth_src, bwd_pose.clone(), k_rep, config.warp);

        let (mask_fwd, mask_bwd, consistency) = if config.consistency {
            let c_fwd = flow_consistency(fwd.flow.clone(), bwd.flow.clone(), k, config.consistency_alpha, config.consistency_beta);
            let c_bwd = flow_consistency(bwd.flow.clone(), fwd.flow.clone(), k, config.consistency_alpha, config.consistency_beta);
            let m_fwd = fwd.valid.clone() * c_fwd.non_occluded;
            let m_bwd = bwd.valid.clone() * c_bwd.non_occluded;
            let l_c = (per_neighbour_masked_mean(c_fwd.error_px, m_fwd.clone(), n_src)
                + per_neighbour_masked_mean(c_bwd.error_px, m_bwd.clone(), n_src))
            .mul_scalar(0.5);
            (m_fwd, m_bwd, l_c)
        } else {
            let zero = fwd.valid.clone().sum().zeros_like();
            (fwd.valid.clone(), bwd.valid.clone(), zero)
        };

        let pe_fwd = photometric_error(img_ref, fwd.image, config.ssim_weight);
        let pe_bwd = photometric_error(img_src, bwd.image, config.ssim_weight);
        let photometric = (masked_mean(pe_fwd, mask_fwd) + masked_mean(pe_bwd, mask_bwd)).mul_scalar(n_src as f64 / 2.0);

        let all_disp = Tensor::cat(s.disps.clone(), 0);
        let all_img = Tensor::cat(s.frames.clone(), 0);
        let smoothness = edge_aware_smoothness(all_disp.clone(), all_img).div_scalar((1u64 << k) as f64);

        let supervision = match &s.depth_gt {
            Some(gt) => {
                assert_eq!(gt.len(), n_frames, "scale {k}: ground truth per frame");
                supervision_loss(all_disp.recip(), Tensor::cat(gt.clone(), 0), n_frames, config.supervision)
            }
            None => photometric.clone().zeros_like(),
        };
        let terms = [photometric, smoothness, consistency, supervision];
        sums = Some(match sums {
            None => terms,
            Some(acc) => {
                let [a, b, c, d] = acc;
                let [e, f, g, h] = terms;
                [a + e, b + f, c + g, d + h]
            }
        });
    }
    let [photometric, smoothness, consistency, supervision] = sums.expect("at least one scale");
    let total = photometric.clone().mul_scalar(config.photometric_weight)
        + smoothness.clone().mul_scalar(config.smoothness_weight)
        + consistency.clone().mul_scalar(config.consistency_weight)
        + supervision.clone().mul_scalar(config.supervision_weight);
    LossTerms { total, photometric, smoothness, consistency, supervision }
}

/// Masked mean taken separately for each of `n_groups` equal chunks of the batch axis
/// (one per neighbour), then averaged over the chunks.
fn per_neighbour_masked_mean(values: Tensor<4>, mask: Tensor<4>, n_groups: usize) -> Tensor<1> {
    let [b, _, h, w] = values.dims();
    let per = b / n_groups;
    let sums = (values * mask.clone()).reshape([n_groups, per * h * w]).sum_dim(1);
    let counts = mask.reshape([n_groups, per * h * w]).sum_dim(1).clamp_min(1.0);
    (sums / counts).mean()
}
