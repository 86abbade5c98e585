//! The multi-scale total loss of one batch of snippets.

use burn::tensor::Tensor;
use burn::tensor::module::interpolate;
use burn::tensor::ops::{InterpolateMode, InterpolateOptions};

use super::{SupervisionVariant, edge_aware_smoothness, flow_consistency, masked_mean, photometric_error, supervision_loss};
use crate::geometry::{WarpOptions, inverse_warp, invert_transform};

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
    /// Pyramid scales the loss sums over, finest first (paper: 4, the most DepthNet
    /// predicts).
    pub num_scales: usize,
    /// Monodepth2's mean-normalised disparity in the smoothness term: each frame's
    /// disparity is divided by its own mean before the edge-aware gradients are taken,
    /// so the term no longer rewards shrinking every disparity (a scene pushed far away
    /// is "smoother" in absolute disparity). Off in the paper and in GeoNet.
    pub smoothness_normalised: bool,
    /// Monodepth2's per-pixel minimum reprojection: for the neighbours warped into the
    /// reference, each pixel's photometric error is the minimum over the neighbours
    /// (valid ones only) instead of their mean, so a pixel occluded or out of view in
    /// one neighbour is explained by another. Off in the paper.
    pub min_reprojection: bool,
    /// Monodepth2's losses at input resolution: every coarser scale's disparity is
    /// upsampled (bilinear) to the finest scale's size and its photometric and
    /// consistency terms are computed there, against the finest frames and intrinsics,
    /// instead of on downsampled images (the smoothness and supervision terms stay at
    /// each scale's own size). Off in the paper and in GeoNet.
    pub full_resolution: bool,
    /// Monodepth2's auto-masking: a pixel whose error without any warp (the neighbour
    /// compared with the reference as it is) is not above its warped error is left out
    /// of the photometric term, which removes static-camera frames and objects moving
    /// with the camera. Off in the paper.
    pub automask: bool,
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
            num_scales: 4,
            smoothness_normalised: false,
            min_reprojection: false,
            full_resolution: false,
            automask: false,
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
        let neighbours =
            |v: &[Tensor<4>]| -> Vec<Tensor<4>> { v.iter().enumerate().filter(|(i, _)| *i != reference).map(|(_, t)| t.clone()).collect() };
        let repeat_ref = |t: &Tensor<4>| Tensor::cat(vec![t.clone(); n_src], 0);
        // Where the view synthesis runs: this scale, or (full_resolution) the finest
        // scale's frames and intrinsics with this scale's disparity upsampled; `level`
        // is its pyramid level (the consistency test's pixel size).
        let (frames, disps, intrinsics, level) = if config.full_resolution && k > 0 {
            let [_, _, h, w] = scales[0].frames[0].dims();
            let up = |d: &Tensor<4>| {
                interpolate(
                    d.clone(),
                    InterpolateOptions::new(InterpolateMode::Bilinear).with_align_corners(false).with_output_size([h, w]),
                )
            };
            (scales[0].frames.clone(), s.disps.iter().map(up).collect::<Vec<_>>(), scales[0].intrinsics.clone(), 0)
        } else {
            (s.frames.clone(), s.disps.clone(), s.intrinsics.clone(), k)
        };
        let img_ref = repeat_ref(&frames[reference]);
        let img_src = Tensor::cat(neighbours(&frames), 0);
        let depth_ref = repeat_ref(&disps[reference]).recip();
        let depth_src = Tensor::cat(neighbours(&disps), 0).recip();
        let k_rep = Tensor::cat(vec![intrinsics; n_src], 0);

        let fwd = inverse_warp(img_src.clone(), depth_ref, fwd_pose.clone(), k_rep.clone(), config.warp);
        let bwd = inverse_warp(img_ref.clone(), depth_src, bwd_pose.clone(), k_rep, config.warp);

        let (mask_fwd, mask_bwd, consistency) = if config.consistency {
            let c_fwd = flow_consistency(fwd.flow.clone(), bwd.flow.clone(), level, config.consistency_alpha, config.consistency_beta);
            let c_bwd = flow_consistency(bwd.flow.clone(), fwd.flow.clone(), level, config.consistency_alpha, config.consistency_beta);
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

        // The error of each neighbour left unwarped (automask's reference); SSIM and L1
        // are symmetric, so one error serves both directions.
        let identity = config.automask.then(|| photometric_error(img_ref.clone(), img_src.clone(), config.ssim_weight));
        let pe_fwd = photometric_error(img_ref, fwd.image, config.ssim_weight);
        let pe_bwd = photometric_error(img_src, bwd.image, config.ssim_weight);
        let fwd_term = reprojection_term(pe_fwd, mask_fwd, identity.clone(), n_src, config.min_reprojection);
        let bwd_term = reprojection_term(pe_bwd, mask_bwd, identity, n_src, false);
        let photometric = (fwd_term + bwd_term).mul_scalar(n_src as f64 / 2.0);

        let all_disp = Tensor::cat(s.disps.clone(), 0);
        let all_img = Tensor::cat(s.frames.clone(), 0);
        let smooth_disp = if config.smoothness_normalised { normalise_by_mean(all_disp.clone()) } else { all_disp.clone() };
        let smoothness = edge_aware_smoothness(smooth_disp, all_img).div_scalar((1u64 << k) as f64);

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

/// The photometric mean of one direction: the masked mean of `error` over every
/// neighbour's valid pixels (the paper's), or with `min_reprojection` the masked mean of
/// the per-pixel minimum over the neighbours (a pixel counts when any neighbour is valid
/// there). With `identity` (auto-masking), pixels whose unwarped error is not above the
/// warped one (after the minimum, if taken: compared with the minimum unwarped error)
/// are left out.
///
/// # Shapes
/// - `error`, `mask`, `identity`: `[n_src * batch, 1, H, W]`, neighbour-major; output `[1]`
fn reprojection_term(error: Tensor<4>, mask: Tensor<4>, identity: Option<Tensor<4>>, n_src: usize, min_reprojection: bool) -> Tensor<1> {
    let [nb, _, h, w] = error.dims();
    let b = nb / n_src;
    let (error, mask, identity) = if min_reprojection && n_src > 1 {
        let stack = |t: Tensor<4>| t.reshape([n_src, b, h, w]);
        let m = stack(mask);
        // Invalid pixels are lifted far above any photometric error (at most 1 + 2) so
        // that they never win the minimum; the mask carries no gradient.
        let lifted = stack(error) + m.clone().neg().add_scalar(1.0).mul_scalar(1e3);
        let back = |t: Tensor<4>| t.reshape([b, 1, h, w]);
        (back(lifted.min_dim(0)), back(m.max_dim(0)), identity.map(|i| back(stack(i).min_dim(0))))
    } else {
        (error, mask, identity)
    };
    let mask = match identity {
        // A warp must beat no warp by a hair (Monodepth2 breaks the ties of a
        // near-identity warp with 1e-5 noise on the unwarped error; a fixed margin keeps
        // this deterministic).
        Some(id) => mask * error.clone().detach().lower(id.sub_scalar(AUTOMASK_MARGIN)).float().cast(error.dtype()),
        None => mask,
    };
    masked_mean(error, mask)
}

/// How far below the unwarped error a warped one must be for auto-masking to keep it.
const AUTOMASK_MARGIN: f64 = 1e-5;

/// Each image's disparity divided by its own mean (Monodepth2), `[batch, 1, H, W]`.
fn normalise_by_mean(disp: Tensor<4>) -> Tensor<4> {
    let mean = disp.clone().mean_dim(3).mean_dim(2);
    disp / mean.add_scalar(1e-7)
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

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{Intrinsics, pose_vec_to_transform};
    use crate::loss::flow_consistency;
    use crate::test_util::{PlaneScene, check_gradient, cpu, max_abs_diff, tensor, to_vec};
    use burn::tensor::{DType, Device};

    const H: usize = 12;
    const W: usize = 16;
    const POSES: [[f64; 6]; 2] = [[-0.08, 0.02, -0.05, 0.01, -0.02, 0.005], [0.1, -0.01, 0.06, -0.01, 0.015, 0.0]];

    fn k() -> Intrinsics {
        Intrinsics::new(14.0, 14.0, 7.5, 5.5)
    }

    /// A 3-frame snippet of the plane scene: frames 0 and 2 are the neighbours.
    fn snippet(dev: &Device) -> (ScaleBatch, Vec<Tensor<3>>) {
        let scene = PlaneScene::new(k(), 2.0);
        let views = [POSES[0], [0.0; 6], POSES[1]];
        let mut frames = Vec::new();
        let mut disps = Vec::new();
        for pose in &views {
            let (img, depth) = scene.render(pose, H, W);
            assert!(depth.iter().all(|&d| d > 0.0));
            frames.push(tensor(&img, [1, 3, H, W], dev));
            disps.push(tensor(&depth.iter().map(|d| 1.0 / d).collect::<Vec<_>>(), [1, 1, H, W], dev));
        }
        let poses = POSES.iter().map(|p| pose_vec_to_transform(tensor(p, [1, 6], dev))).collect();
        let batch = ScaleBatch { frames, disps, intrinsics: k().to_tensor(1, dev, DType::F64), depth_gt: None };
        (batch, poses)
    }

    #[test]
    fn rigid_scene_with_true_depth_and_pose_is_consistent() {
        let dev = cpu();
        let (s, poses) = snippet(&dev);
        for (n, pose) in [(0usize, &poses[0]), (2, &poses[1])] {
            let depth_ref = s.disps[1].clone().recip();
            let depth_src = s.disps[n].clone().recip();
            let fwd = inverse_warp(s.frames[n].clone(), depth_ref, pose.clone(), s.intrinsics.clone(), WarpOptions::default());
            let bwd =
                inverse_warp(s.frames[1].clone(), depth_src, invert_transform(pose.clone()), s.intrinsics.clone(), WarpOptions::default());
            let c = flow_consistency(fwd.flow, bwd.flow, 0, 3.0, 0.05);
            let valid = to_vec(fwd.valid);
            let mask = to_vec(c.non_occluded);
            let err = to_vec(c.error_px);
            let mut n_valid = 0;
            for i in 0..H * W {
                if valid[i] > 0.0 {
                    n_valid += 1;
                    assert_eq!(mask[i], 1.0, "pixel {i} flagged occluded");
                    // Bilinear reading of the (projective, so not quite linear) backward flow: tiny residual.
                    assert!(err[i] < 1e-3, "pixel {i}: |delta| = {}", err[i]);
                }
            }
            assert!(n_valid > H * W / 2);
        }
    }

    #[test]
    fn full_resolution_scales_warp_the_finest_frames_with_upsampled_disparities() {
        let dev = cpu();
        let (mut s0, poses) = snippet(&dev);
        // One disparity everywhere (upsampling leaves it unchanged) at both scales.
        s0.disps = s0.disps.iter().map(|d| d.zeros_like().add_scalar(0.5)).collect();
        let half = |t: &Tensor<4>| burn::tensor::module::adaptive_avg_pool2d(t.clone(), [H / 2, W / 2]);
        let s1 = ScaleBatch {
            frames: s0.frames.iter().map(half).collect(),
            disps: s0.disps.iter().map(half).collect(),
            intrinsics: k().resized(0.5, 0.5).to_tensor(1, &dev, DType::F64),
            depth_gt: None,
        };
        let t = |x: Tensor<1>| to_vec(x)[0];
        let full = LossConfig { full_resolution: true, ..LossConfig::default() };
        let one = total_loss(std::slice::from_ref(&s0), &poses, &full);
        let two = total_loss(&[s0.clone(), s1.clone()], &poses, &full);
        // Scale 1 repeats scale 0's view synthesis exactly; its smoothness (of a constant) is 0.
        assert!((t(two.photometric.clone()) - 2.0 * t(one.photometric.clone())).abs() < 1e-12);
        assert!((t(two.consistency.clone()) - 2.0 * t(one.consistency.clone())).abs() < 1e-12);
        assert!((t(two.smoothness.clone()) - t(one.smoothness.clone())).abs() < 1e-12);
        // Without the option scale 1 compares the downsampled frames: another value.
        let coarse = total_loss(&[s0, s1], &poses, &LossConfig::default());
        assert!((t(coarse.photometric) - 2.0 * t(one.photometric)).abs() > 1e-4);
    }

    #[test]
    fn true_geometry_gives_low_loss_and_wrong_pose_a_higher_one() {
        let dev = cpu();
        let (s, poses) = snippet(&dev);
        let config = LossConfig::default();
        let good = total_loss(std::slice::from_ref(&s), &poses, &config);
        let good_p = to_vec(good.photometric.clone())[0];
        let good_c = to_vec(good.consistency.clone())[0];
        assert!(good_c < 1e-3, "consistency {good_c}");
        assert_eq!(to_vec(good.supervision.clone())[0], 0.0);
        let wrong: Vec<_> = POSES.iter().map(|_| pose_vec_to_transform(tensor(&[0.0; 6], [1, 6], &dev))).collect();
        let bad = total_loss(std::slice::from_ref(&s), &wrong, &config);
        let bad_p = to_vec(bad.photometric)[0];
        assert!(good_p < 0.3 * bad_p, "photometric with true pose {good_p}, identity pose {bad_p}");
        // The total is the weighted sum of the terms.
        let t = |x: Tensor<1>| to_vec(x)[0];
        let expect = t(good.photometric.clone()) + 0.5 * t(good.smoothness.clone()) + 0.2 * t(good.consistency.clone());
        assert!((t(good.total) - expect).abs() < 1e-12);
    }

    #[test]
    fn minimum_reprojection_and_automask_pick_the_right_pixels() {
        let dev = cpu();
        // Two neighbours, one sample, two pixels: neighbour-major [2, 1, 1, 2].
        let error = tensor(&[0.1, 0.5, 0.3, 0.2], [2, 1, 1, 2], &dev);
        let all = tensor(&[1.0; 4], [2, 1, 1, 2], &dev);
        let t = |x: Tensor<1>| to_vec(x)[0];
        assert!((t(reprojection_term(error.clone(), all.clone(), None, 2, false)) - 0.275).abs() < 1e-12);
        assert!((t(reprojection_term(error.clone(), all.clone(), None, 2, true)) - 0.15).abs() < 1e-12);
        // Pixel 0 invalid in neighbour 0: its minimum comes from neighbour 1.
        let m = tensor(&[0.0, 1.0, 1.0, 1.0], [2, 1, 1, 2], &dev);
        assert!((t(reprojection_term(error.clone(), m, None, 2, true)) - 0.25).abs() < 1e-12);
        // Pixel 1 invalid in both: only pixel 0 counts.
        let m = tensor(&[1.0, 0.0, 1.0, 0.0], [2, 1, 1, 2], &dev);
        assert!((t(reprojection_term(error.clone(), m, None, 2, true)) - 0.1).abs() < 1e-12);
        // Auto-masking: pixel 0's unwarped error (0.05) beats its best warp (0.1).
        let identity = tensor(&[0.05, 0.9, 0.05, 0.9], [2, 1, 1, 2], &dev);
        assert!((t(reprojection_term(error.clone(), all.clone(), Some(identity.clone()), 2, true)) - 0.2).abs() < 1e-12);
        // Without the minimum, per neighbour: 0.5 and 0.2 survive (pixel 1 of both).
        assert!((t(reprojection_term(error, all, Some(identity), 2, false)) - 0.35).abs() < 1e-12);
    }

    #[test]
    fn remedies_leave_the_true_geometry_cheapest_and_normalised_smoothness_ignores_scale() {
        let dev = cpu();
        let (s, poses) = snippet(&dev);
        let config = LossConfig { min_reprojection: true, smoothness_normalised: true, ..LossConfig::default() };
        let photometric = |p: &[Tensor<3>], c: &LossConfig| to_vec(total_loss(std::slice::from_ref(&s), p, c).photometric)[0];
        let still: Vec<_> = POSES.iter().map(|_| pose_vec_to_transform(tensor(&[0.0; 6], [1, 6], &dev))).collect();
        let (good, bad) = (photometric(&poses, &config), photometric(&still, &config));
        assert!(good < 0.3 * bad, "true pose {good}, identity {bad}");
        // Auto-masking keeps most of the true warp's pixels (dropping the few, at the
        // borders, where no warp happens to match better) and every pixel of the identity
        // warp (its error equals the unwarped one): that term is then 0 and carries no
        // gradient, Monodepth2's behaviour.
        let masked = LossConfig { automask: true, ..config.clone() };
        let kept = photometric(&poses, &masked);
        assert!(kept > 0.0 && kept <= good, "{kept} vs {good}");
        assert_eq!(photometric(&still, &masked), 0.0);
        // Multiplying every disparity by 3 changes the raw smoothness threefold and the
        // mean-normalised one not at all.
        let mut scaled = s.clone();
        scaled.disps = s.disps.iter().map(|d| d.clone().mul_scalar(3.0)).collect();
        let smooth = |b: &ScaleBatch, c: &LossConfig| to_vec(total_loss(std::slice::from_ref(b), &poses, c).smoothness)[0];
        let plain = LossConfig::default();
        assert!((smooth(&scaled, &plain) - 3.0 * smooth(&s, &plain)).abs() < 1e-9 * smooth(&s, &plain).max(1.0));
        assert!(smooth(&s, &config) > 0.0);
        assert!((smooth(&scaled, &config) - smooth(&s, &config)).abs() < 1e-9, "{} vs {}", smooth(&scaled, &config), smooth(&s, &config));
    }

    #[test]
    fn supervision_enters_the_total_with_its_weight() {
        let dev = cpu();
        let (mut s, poses) = snippet(&dev);
        // Ground truth twice the true depth, with a hole per frame.
        s.depth_gt = Some(
            s.disps
                .iter()
                .map(|d| {
                    let mut v = to_vec(d.clone().recip().mul_scalar(2.0));
                    v[5] = 0.0;
                    tensor(&v, [1, 1, H, W], &dev)
                })
                .collect(),
        );
        let terms = total_loss(std::slice::from_ref(&s), &poses, &LossConfig::default());
        let rmse: f64 = {
            let mut se = 0.0;
            let mut n = 0;
            for d in &s.disps {
                for (i, v) in to_vec(d.clone().recip()).iter().enumerate() {
                    if i != 5 {
                        se += v * v;
                        n += 1;
                    }
                }
            }
            (se / n as f64).sqrt()
        };
        let got = to_vec(terms.supervision)[0];
        assert!((got - 3.0 * rmse).abs() < 1e-9, "{got} vs {}", 3.0 * rmse);
    }

    #[test]
    fn total_gradient_matches_finite_differences() {
        let dev = cpu();
        let (s, poses) = snippet(&dev);
        let reference_disp = to_vec(s.disps[1].clone());
        // Perturb the reference disparity a little so the photometric term is not at a kink.
        let start: Vec<f64> = reference_disp.iter().enumerate().map(|(i, d)| d * (1.0 + 0.03 * ((i % 5) as f64 - 2.0))).collect();
        check_gradient(
            &start,
            [1, 1, H, W],
            |d| {
                let device = d.device();
                let mv = |t: &Tensor<4>| t.clone().to_device(&device);
                let batch = ScaleBatch {
                    frames: s.frames.iter().map(mv).collect(),
                    disps: vec![mv(&s.disps[0]), d, mv(&s.disps[2])],
                    intrinsics: s.intrinsics.clone().to_device(&device),
                    depth_gt: Some(s.disps.iter().map(|x| mv(x).recip().mul_scalar(1.1)).collect()),
                };
                let poses: Vec<_> = poses.iter().map(|p| p.clone().to_device(&device)).collect();
                total_loss(&[batch], &poses, &LossConfig::default()).total
            },
            1e-6,
            1e-4,
        );
    }

    #[test]
    fn dedicated_kernels_give_the_generic_loss_and_gradients() {
        let dev = cpu().autodiff();
        let run = |generic: bool| {
            crate::cpu::force_generic(Some(generic));
            let (mut s, _) = snippet(&dev);
            s.disps[1] = s.disps[1].clone().mul_scalar(1.05).detach().require_grad();
            let pose_vecs: Vec<Tensor<2>> = POSES.iter().map(|p| tensor(p, [1, 6], &dev).require_grad()).collect();
            let poses: Vec<_> = pose_vecs.iter().map(|p| pose_vec_to_transform(p.clone())).collect();
            let terms = total_loss(std::slice::from_ref(&s), &poses, &LossConfig::default());
            let total = to_vec(terms.total.clone())[0];
            let grads = terms.total.backward();
            let gd = to_vec(s.disps[1].grad(&grads).unwrap());
            let gp: Vec<f64> = pose_vecs.iter().flat_map(|p| to_vec(p.grad(&grads).unwrap())).collect();
            crate::cpu::force_generic(None);
            (total, gd, gp)
        };
        let (t_fast, d_fast, p_fast) = run(false);
        let (t_gen, d_gen, p_gen) = run(true);
        assert!((t_fast - t_gen).abs() < 1e-12, "{t_fast} vs {t_gen}");
        assert!(max_abs_diff(&d_fast, &d_gen) < 1e-10, "disparity gradient {}", max_abs_diff(&d_fast, &d_gen));
        assert!(max_abs_diff(&p_fast, &p_gen) < 1e-10, "pose gradient {}", max_abs_diff(&p_fast, &p_gen));
        assert!(p_fast.iter().any(|g| g.abs() > 1e-4));
    }
}
