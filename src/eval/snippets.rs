//! Evaluating a model on a prepared snippet dataset: depth metrics on every reference
//! frame with ground truth, and snippet ATE where ground-truth poses exist.

use burn::tensor::{Device, Tensor};

use super::{
    DepthEvalOptions, DepthMetrics, depth_metrics, mean_metrics, snippet_ate, snippet_positions_from_gt, snippet_positions_from_pred,
    snippet_rotation_error_deg,
};
use crate::data::{Batch, Loader};
use crate::error::Result;
use crate::geometry::{WarpOptions, inverse_warp};
use crate::infer::{Prediction, SnippetBatch, predict_batch};
use crate::loss::ssim;
use crate::model::GeoNetModel;

/// Scores of a model on a snippet dataset.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SnippetEvaluation {
    /// Reference frames with usable ground-truth depth.
    pub depth_count: usize,
    /// Eigen metrics without scaling (metric depth), mean over images.
    pub depth_metric: Option<DepthMetrics>,
    /// Eigen metrics with per-image median scaling.
    pub depth_median_scaled: Option<DepthMetrics>,
    /// Snippets with ground-truth poses.
    pub pose_count: usize,
    /// Mean snippet ATE (SfMLearner), metres of the ground truth.
    pub ate_mean: Option<f64>,
    /// Standard deviation (population) of the snippet ATE.
    pub ate_std: Option<f64>,
    /// Mean relative rotation error of the snippets, degrees
    /// ([`super::snippet_rotation_error_deg`]).
    #[serde(default)]
    pub rotation_error_deg: Option<f64>,
    /// The same for zero motion (identity rotations): how much the cameras turn.
    #[serde(default)]
    pub zero_motion_rotation_error_deg: Option<f64>,
    /// Novel view synthesis (the paper's Table 2): RMSE in 0-255 intensity units between
    /// each reference frame and its neighbours warped into it by the model's depth and
    /// pose, over the valid pixels; mean over snippets.
    pub recon_rmse: f64,
    /// SSIM (3x3 windows, on [0, 1] images) between the same pairs, over the valid pixels.
    pub recon_ssim: f64,
    /// The depth the constant predictor puts everywhere for the metric scores, metres
    /// (the training split's mean recorded depth where known).
    #[serde(default)]
    pub constant_depth_m: Option<f64>,
    /// The constant predictor's unscaled metrics on the same frames.
    #[serde(default)]
    pub constant_metric: Option<DepthMetrics>,
    /// The constant predictor's median-scaled metrics on the same frames (any constant:
    /// median scaling turns it into each frame's median recorded depth).
    #[serde(default)]
    pub constant_median_scaled: Option<DepthMetrics>,
    /// Mean snippet ATE of predicting no motion (identity relative poses).
    #[serde(default)]
    pub zero_motion_ate: Option<f64>,
    /// Reconstruction RMSE (0-255) of no warp at all: each neighbour compared with the
    /// reference as it is, over all pixels.
    #[serde(default)]
    pub no_warp_recon_rmse: Option<f64>,
    /// Reconstruction SSIM of no warp at all.
    #[serde(default)]
    pub no_warp_recon_ssim: Option<f64>,
    /// Reconstruction RMSE (0-255) with the model's depth (median-scaled to the recorded
    /// depth) and the recorded poses instead of PoseNet's: the depth's share of the view
    /// synthesis, where `recon_rmse` mixes depth and pose. Only where depth and poses are
    /// recorded.
    #[serde(default)]
    pub recon_rmse_recorded_poses: Option<f64>,
    /// The same for the constant predictor (each frame's median recorded depth).
    #[serde(default)]
    pub constant_recon_rmse_recorded_poses: Option<f64>,
    /// The mean-depth-map predictor's unscaled metrics on the same frames (one map for
    /// every frame: the training split's per-pixel mean recorded depth,
    /// [`super::mean_depth_map`]); `None` where it was not scored (no training split with
    /// recorded depth, or a caller that does not score it).
    #[serde(default)]
    pub mean_map_metric: Option<DepthMetrics>,
    /// The mean-depth-map predictor's median-scaled metrics on the same frames.
    #[serde(default)]
    pub mean_map_median_scaled: Option<DepthMetrics>,
}

/// The novel-view-synthesis scores of a [`SnippetEvaluation`] (the paper's Table 2
/// alone, `eval recon --json`): RMSE in 0-255 units and SSIM, the model's and no warp's.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct ReconScores {
    /// [`SnippetEvaluation::recon_rmse`].
    pub recon_rmse: f64,
    /// [`SnippetEvaluation::recon_ssim`].
    pub recon_ssim: f64,
    /// [`SnippetEvaluation::no_warp_recon_rmse`].
    pub no_warp_recon_rmse: Option<f64>,
    /// [`SnippetEvaluation::no_warp_recon_ssim`].
    pub no_warp_recon_ssim: Option<f64>,
}

impl SnippetEvaluation {
    /// The view-synthesis scores alone.
    pub fn recon_scores(&self) -> ReconScores {
        ReconScores {
            recon_rmse: self.recon_rmse,
            recon_ssim: self.recon_ssim,
            no_warp_recon_rmse: self.no_warp_recon_rmse,
            no_warp_recon_ssim: self.no_warp_recon_ssim,
        }
    }
}

/// Per-sample scores of one batch.
#[derive(Debug, Clone, Default)]
pub struct BatchScores {
    /// Unscaled metrics of each reference frame with ground truth.
    pub metric: Vec<DepthMetrics>,
    /// Median-scaled metrics of the same frames.
    pub median_scaled: Vec<DepthMetrics>,
    /// Snippet ATE of each sample with ground-truth poses.
    pub ate: Vec<f64>,
    /// Reconstruction RMSE (0-255) of each sample, mean over its neighbours.
    pub recon_rmse: Vec<f64>,
    /// Reconstruction SSIM of each sample, mean over its neighbours.
    pub recon_ssim: Vec<f64>,
    /// Unscaled metrics of the constant predictor on the same frames (when its depth is
    /// known).
    pub constant_metric: Vec<DepthMetrics>,
    /// Median-scaled metrics of the constant predictor on the same frames.
    pub constant_median_scaled: Vec<DepthMetrics>,
    /// Snippet ATE of zero motion, for the same samples as `ate`.
    pub zero_motion_ate: Vec<f64>,
    /// Relative rotation error (degrees) of each sample with ground-truth poses.
    pub rotation_error_deg: Vec<f64>,
    /// The same for zero motion.
    pub zero_motion_rotation_error_deg: Vec<f64>,
    /// No-warp reconstruction RMSE of each sample (when computed).
    pub no_warp_recon_rmse: Vec<f64>,
    /// No-warp reconstruction SSIM of each sample (when computed).
    pub no_warp_recon_ssim: Vec<f64>,
    /// Reconstruction RMSE with the median-scaled depth and the recorded poses (when
    /// computed, see [`recorded_pose_reconstruction_scores`]).
    pub recon_rmse_recorded_poses: Vec<f64>,
    /// The same for the constant predictor.
    pub constant_recon_rmse_recorded_poses: Vec<f64>,
}

impl BatchScores {
    /// Appends another batch's scores.
    pub fn extend(&mut self, other: BatchScores) {
        self.metric.extend(other.metric);
        self.median_scaled.extend(other.median_scaled);
        self.ate.extend(other.ate);
        self.recon_rmse.extend(other.recon_rmse);
        self.recon_ssim.extend(other.recon_ssim);
        self.constant_metric.extend(other.constant_metric);
        self.constant_median_scaled.extend(other.constant_median_scaled);
        self.zero_motion_ate.extend(other.zero_motion_ate);
        self.rotation_error_deg.extend(other.rotation_error_deg);
        self.zero_motion_rotation_error_deg.extend(other.zero_motion_rotation_error_deg);
        self.no_warp_recon_rmse.extend(other.no_warp_recon_rmse);
        self.no_warp_recon_ssim.extend(other.no_warp_recon_ssim);
        self.recon_rmse_recorded_poses.extend(other.recon_rmse_recorded_poses);
        self.constant_recon_rmse_recorded_poses.extend(other.constant_recon_rmse_recorded_poses);
    }
}

/// Scores a prediction of `batch` against its ground truth (reference-frame depth,
/// snippet poses), and the trivial predictors beside it: `constant_depth_m` everywhere
/// (the metric scores; median-scaled, any constant scores the same) and zero motion.
pub fn score_batch(prediction: &Prediction, batch: &Batch, options: &DepthEvalOptions, constant_depth_m: Option<f64>) -> BatchScores {
    let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
    let r = n / 2;
    let mut scores = BatchScores::default();
    if let Some(gt) = &batch.depth_m {
        let depth: Vec<f32> = prediction.disps[0][r].clone().recip().into_data().try_into_vec_as::<f32>().expect("float data");
        for s in 0..b {
            let pred = &depth[s * h * w..(s + 1) * h * w];
            let gt = &gt[(s * n + r) * h * w..(s * n + r + 1) * h * w];
            let unscaled = DepthEvalOptions { median_scaling: false, ..*options };
            let med = DepthEvalOptions { median_scaling: true, ..*options };
            if let (Some(a), Some(m)) = (depth_metrics(pred, gt, &unscaled), depth_metrics(pred, gt, &med)) {
                scores.metric.push(a);
                scores.median_scaled.push(m);
                let constant = |c: f64, o: &DepthEvalOptions| depth_metrics(&vec![c as f32; h * w], gt, o).expect("the same valid pixels");
                scores.constant_median_scaled.push(constant(1.0, &med));
                if let Some(c) = constant_depth_m {
                    scores.constant_metric.push(constant(c, &unscaled));
                }
            }
        }
    }
    let poses: Vec<f64> = prediction.pose_vecs.clone().into_data().try_into_vec_as::<f64>().expect("float data");
    for s in 0..b {
        if let Some(world_from_cam) = &batch.world_from_cam[s] {
            let pred: Vec<_> = (0..n - 1)
                .map(|i| {
                    let v: [f64; 6] = poses[(s * (n - 1) + i) * 6..(s * (n - 1) + i + 1) * 6].try_into().expect("6 values");
                    crate::geometry::pose_vec_to_matrix(&v)
                })
                .collect();
            let gt = snippet_positions_from_gt(world_from_cam);
            scores.ate.push(snippet_ate(&snippet_positions_from_pred(&pred), &gt));
            let still = vec![nalgebra::Matrix4::identity(); n - 1];
            scores.zero_motion_ate.push(snippet_ate(&snippet_positions_from_pred(&still), &gt));
            let gt_rel = crate::data::snippet::src_from_ref(world_from_cam);
            scores.rotation_error_deg.push(snippet_rotation_error_deg(&pred, &gt_rel));
            scores.zero_motion_rotation_error_deg.push(snippet_rotation_error_deg(&still, &gt_rel));
        }
    }
    scores
}

/// Reconstruction RMSE (0-255) and SSIM of each sample: every neighbour warped into the
/// reference with the predicted reference depth and pose (SPEC "Evaluation", Table 2),
/// compared over the valid pixels, averaged over the neighbours.
pub fn reconstruction_scores(prediction: &Prediction, batch: &SnippetBatch) -> (Vec<f64>, Vec<f64>) {
    let r = batch.frames.len() / 2;
    let depth_ref = prediction.disps[0][r].clone().recip();
    pairwise_scores(batch, |i, src| {
        let warped = inverse_warp(
            batch.frames[src].clone(),
            depth_ref.clone(),
            prediction.src_from_ref[i].clone(),
            batch.intrinsics.clone(),
            WarpOptions::default(),
        );
        (warped.image, warped.valid)
    })
}

/// The no-warp baseline of [`reconstruction_scores`]: each neighbour compared with the
/// reference as it is, over all pixels (what a model that predicts no motion scores).
pub fn no_warp_reconstruction_scores(batch: &SnippetBatch) -> (Vec<f64>, Vec<f64>) {
    pairwise_scores(batch, |_, src| {
        let frame = batch.frames[src].clone();
        let [b, _, h, w] = frame.dims();
        let valid = Tensor::ones([b, 1, h, w], &frame.device());
        (frame, valid)
    })
}

/// Reconstruction RMSE (0-255) of each sample with the recorded poses in PoseNet's place:
/// the predicted reference depth multiplied by its median ratio to the recorded depth,
/// then (second vector) a constant depth, the frame's median recorded depth. Empty when
/// any sample of the batch lacks recorded poses or reference depth.
pub fn recorded_pose_reconstruction_scores(prediction: &Prediction, batch: &Batch, tb: &SnippetBatch) -> (Vec<f64>, Vec<f64>) {
    let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
    let r = n / 2;
    let device = tb.frames[0].device();
    let (Some(gt), Some(poses)) = (&batch.depth_m, batch.src_from_ref_tensors(false, &device)) else {
        return (Vec::new(), Vec::new());
    };
    let pred: Vec<f32> = prediction.disps[0][r].clone().recip().into_data().try_into_vec_as::<f32>().expect("float data");
    let median = |mut v: Vec<f32>| (!v.is_empty()).then(|| super::upper_median(&mut v));
    let (mut scaled, mut constant) = (Vec::with_capacity(b * h * w), Vec::with_capacity(b * h * w));
    for s in 0..b {
        let g = &gt[(s * n + r) * h * w..(s * n + r + 1) * h * w];
        let p = &pred[s * h * w..(s + 1) * h * w];
        let valid = |i: usize| g[i].is_finite() && g[i] > 0.0;
        let (Some(ratio), Some(g_med)) = (
            median((0..h * w).filter(|&i| valid(i)).map(|i| g[i] / p[i]).collect()),
            median((0..h * w).filter(|&i| valid(i)).map(|i| g[i]).collect()),
        ) else {
            return (Vec::new(), Vec::new());
        };
        scaled.extend(p.iter().map(|d| d * ratio));
        constant.extend(std::iter::repeat_n(g_med, h * w));
    }
    let rmse_with = |depth: Vec<f32>| {
        let depth = Tensor::<4>::from_data(burn::tensor::TensorData::new(depth, [b, 1, h, w]), &device);
        pairwise_scores(tb, |i, src| {
            let warped =
                inverse_warp(tb.frames[src].clone(), depth.clone(), poses[i].clone(), tb.intrinsics.clone(), WarpOptions::default());
            (warped.image, warped.valid)
        })
        .0
    };
    (rmse_with(scaled), rmse_with(constant))
}

/// RMSE (0-255) and SSIM between the reference and each neighbour as `synthesise(i,
/// source index)` renders it (image in [-1, 1], validity mask), over its valid pixels,
/// averaged over the neighbours.
fn pairwise_scores(batch: &SnippetBatch, synthesise: impl Fn(usize, usize) -> (Tensor<4>, Tensor<4>)) -> (Vec<f64>, Vec<f64>) {
    let n = batch.frames.len();
    let r = n / 2;
    let [b, _, _, _] = batch.frames[0].dims();
    let to_unit = |t: Tensor<4>| t.add_scalar(1.0).mul_scalar(0.5);
    let (mut rmse, mut ssim_acc) = (vec![0.0; b], vec![0.0; b]);
    for (i, src) in (0..n).filter(|&i| i != r).enumerate() {
        let (image, valid) = synthesise(i, src);
        let (target, synth) = (to_unit(batch.frames[r].clone()), to_unit(image));
        let count = valid.clone().sum_dims(&[1, 2, 3]).clamp_min(1.0);
        let diff = (target.clone() - synth.clone()).mul_scalar(255.0);
        let se = (diff.clone() * diff * valid.clone()).sum_dims(&[1, 2, 3]) / count.clone().mul_scalar(3.0);
        let ss = (ssim(target, synth).mean_dim(1) * valid).sum_dims(&[1, 2, 3]) / count;
        let se: Vec<f64> = se.into_data().try_into_vec_as::<f64>().expect("float data");
        let ss: Vec<f64> = ss.into_data().try_into_vec_as::<f64>().expect("float data");
        for s in 0..b {
            rmse[s] += se[s].sqrt() / (n - 1) as f64;
            ssim_acc[s] += ss[s] / (n - 1) as f64;
        }
    }
    (rmse, ssim_acc)
}

impl SnippetEvaluation {
    /// Summarises accumulated scores.
    pub fn from_scores(scores: &BatchScores) -> Self {
        let ates = &scores.ate;
        let (ate_mean, ate_std) = if ates.is_empty() {
            (None, None)
        } else {
            let m = ates.iter().sum::<f64>() / ates.len() as f64;
            let v = ates.iter().map(|a| (a - m).powi(2)).sum::<f64>() / ates.len() as f64;
            (Some(m), Some(v.sqrt()))
        };
        SnippetEvaluation {
            depth_count: scores.metric.len(),
            depth_metric: mean_metrics(&scores.metric),
            depth_median_scaled: mean_metrics(&scores.median_scaled),
            pose_count: ates.len(),
            ate_mean,
            ate_std,
            rotation_error_deg: mean_if_any(&scores.rotation_error_deg),
            zero_motion_rotation_error_deg: mean_if_any(&scores.zero_motion_rotation_error_deg),
            recon_rmse: mean_or_nan(&scores.recon_rmse),
            recon_ssim: mean_or_nan(&scores.recon_ssim),
            constant_depth_m: None,
            constant_metric: mean_metrics(&scores.constant_metric),
            constant_median_scaled: mean_metrics(&scores.constant_median_scaled),
            zero_motion_ate: mean_if_any(&scores.zero_motion_ate),
            no_warp_recon_rmse: mean_if_any(&scores.no_warp_recon_rmse),
            no_warp_recon_ssim: mean_if_any(&scores.no_warp_recon_ssim),
            recon_rmse_recorded_poses: mean_if_any(&scores.recon_rmse_recorded_poses),
            constant_recon_rmse_recorded_poses: mean_if_any(&scores.constant_recon_rmse_recorded_poses),
            mean_map_metric: None,
            mean_map_median_scaled: None,
        }
    }
}

/// The mean, or `None` for no values.
fn mean_if_any(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| mean_or_nan(v))
}

fn mean_or_nan(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

/// The full Eigen metric sets, unscaled (`metric`) and median-scaled, of each named
/// evaluation and of the constant and mean-depth-map predictors (from the first), for
/// `metrics.json` (`depth_metrics`).
pub fn depth_metrics_json(named: &[(&str, &SnippetEvaluation)]) -> serde_json::Value {
    let mut m = serde_json::Map::new();
    for (k, e) in named {
        m.insert(k.to_string(), serde_json::json!({"metric": e.depth_metric, "median_scaled": e.depth_median_scaled}));
    }
    if let Some((_, e)) = named.first() {
        m.insert("constant".into(), serde_json::json!({"metric": e.constant_metric, "median_scaled": e.constant_median_scaled}));
        m.insert("mean_map".into(), serde_json::json!({"metric": e.mean_map_metric, "median_scaled": e.mean_map_median_scaled}));
    }
    serde_json::Value::Object(m)
}

/// Runs `model` (an inference copy) over every batch of `loader`'s epoch 0, with the
/// constant predictor at `constant_depth_m` (see [`score_batch`]) and zero motion
/// scored beside it.
pub fn evaluate_snippets(
    model: &GeoNetModel,
    loader: &Loader,
    options: &DepthEvalOptions,
    constant_depth_m: Option<f64>,
    device: &Device,
) -> Result<SnippetEvaluation> {
    evaluate_snippets_observed(model, loader, options, constant_depth_m, device, &mut |_, _| Ok(()))
}

/// Sees each batch of an evaluation with the model's prediction for it (e.g. to record
/// it, [`crate::infer::recording::record_batch`]); an error stops the evaluation.
pub type BatchObserver<'a> = dyn FnMut(&crate::data::Batch, &Prediction) -> Result<()> + 'a;

/// [`evaluate_snippets`], calling `observe` with every batch and its prediction.
pub fn evaluate_snippets_observed(
    model: &GeoNetModel,
    loader: &Loader,
    options: &DepthEvalOptions,
    constant_depth_m: Option<f64>,
    device: &Device,
    observe: &mut BatchObserver,
) -> Result<SnippetEvaluation> {
    evaluate_predictions(loader, options, constant_depth_m, device, &mut |_, tb| Ok(predict_batch(model, tb)), observe)
}

/// Makes the prediction of a batch (the loader's batch and its tensors) for
/// [`evaluate_predictions`]: a model, or stand-ins for one (e.g. the recorded depth with
/// searched poses, `diagnose pose-search`).
pub type BatchPredictor<'a> = dyn FnMut(&crate::data::Batch, &SnippetBatch) -> Result<Prediction> + 'a;

/// [`evaluate_snippets_observed`] with the prediction of each batch made by `predict`.
pub fn evaluate_predictions(
    loader: &Loader,
    options: &DepthEvalOptions,
    constant_depth_m: Option<f64>,
    device: &Device,
    predict: &mut BatchPredictor,
    observe: &mut BatchObserver,
) -> Result<SnippetEvaluation> {
    let mut scores = BatchScores::default();
    for batch in loader.epoch(0) {
        let batch = batch?;
        let tb = SnippetBatch::from_batch(&batch, true, device);
        let p = predict(&batch, &tb)?;
        observe(&batch, &p)?;
        let mut s = score_batch(&p, &batch, options, constant_depth_m);
        (s.recon_rmse, s.recon_ssim) = reconstruction_scores(&p, &tb);
        (s.no_warp_recon_rmse, s.no_warp_recon_ssim) = no_warp_reconstruction_scores(&tb);
        (s.recon_rmse_recorded_poses, s.constant_recon_rmse_recorded_poses) = recorded_pose_reconstruction_scores(&p, &batch, &tb);
        scores.extend(s);
    }
    let mut e = SnippetEvaluation::from_scores(&scores);
    e.constant_depth_m = constant_depth_m;
    Ok(e)
}

/// Split `split` (`train` or `val`) of the prepared dataset `data` of `snippet_len`-frame
/// snippets, ready to evaluate: its loader (in order, four snippets a batch, resized to
/// `[height, width]`) and the constant predictor's depth ([`super::constant_depth_for`]:
/// the training split's mean). Errors naming the split's list where it is empty.
pub fn evaluation_loader(
    data: &std::path::Path,
    split: &str,
    snippet_len: usize,
    [height, width]: [usize; 2],
    options: &DepthEvalOptions,
) -> Result<(Loader, Option<f64>)> {
    let set = crate::data::SnippetDataset::open(data, split, Some(snippet_len))?;
    if set.is_empty() {
        return Err(crate::Error::format(data.join(format!("{split}.txt")), "the split is empty"));
    }
    let constant = super::constant_depth_for(data, &set, snippet_len, options)?;
    Ok((Loader::new(set, crate::data::LoaderConfig::in_order(4, Some((height, width))))?, constant))
}

/// `eval model`'s job: the checkpoint at `checkpoint` (as an inference network) on
/// split `split` of the prepared dataset `data` ([`evaluation_loader`]), beside the
/// constant and mean-depth-map predictors; `observe` sees every batch with its
/// prediction. `pose_refine` overrides the checkpoint's
/// [`crate::model::ModelConfig::pose_refine_iterations`] (test-time refinement of its
/// poses by the direct search; 0 = PoseNet's poses as they are).
pub fn evaluate_checkpoint(
    checkpoint: &std::path::Path,
    data: &std::path::Path,
    split: &str,
    options: &DepthEvalOptions,
    pose_refine: Option<usize>,
    device: &Device,
    observe: &mut BatchObserver,
) -> Result<SnippetEvaluation> {
    use burn::module::Module;
    options.validate()?;
    let (mut model, meta) = crate::model::load_checkpoint(checkpoint, device, None)?;
    if let Some(iterations) = pose_refine {
        model.pose.refine_iterations = iterations;
    }
    let m = &meta.model;
    let (loader, constant) = evaluation_loader(data, split, m.snippet_len, [m.height, m.width], options)?;
    let mut e = evaluate_snippets_observed(&model.valid(), &loader, options, constant, device, observe)?;
    if split != "train" {
        (e.mean_map_metric, e.mean_map_median_scaled) =
            super::score_mean_map_of(data, m.snippet_len, options, [m.height, m.width], &loader)?;
    }
    Ok(e)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use crate::test_util::{cpu, tensor};
    use nalgebra::{Matrix4, Vector3};

    /// One 3-frame snippet of 2x2 pixels: reference depth 1, 2, 4, and a hole; the camera
    /// moves 0.1 m along x per frame.
    fn batch() -> Batch {
        let gt_ref = [1.0f32, 2.0, 4.0, 0.0];
        let mut depth = vec![3.0f32; 12];
        depth[4..8].copy_from_slice(&gt_ref);
        let pose = |x: f64| Matrix4::new_translation(&Vector3::new(x, 0.0, 0.0));
        Batch {
            batch_size: 1,
            snippet_len: 3,
            height: 2,
            width: 2,
            frames: vec![0.0; 3 * 3 * 4],
            intrinsics: vec![Intrinsics::new(2.0, 2.0, 0.5, 0.5)],
            depth_m: Some(depth),
            world_from_cam: vec![Some(vec![pose(0.0), pose(0.1), pose(0.2)])],
            ids: vec![("s".into(), "0".into())],
        }
    }

    #[test]
    fn constant_and_zero_motion_baselines_on_a_hand_made_snippet() {
        let dev = cpu();
        let b = batch();
        // A model that predicts the truth exactly (the hole gets any value).
        let disps = vec![vec![
            tensor(&[1.0; 4], [1, 1, 2, 2], &dev),
            tensor(&[1.0, 0.5, 0.25, 1.0], [1, 1, 2, 2], &dev),
            tensor(&[1.0; 4], [1, 1, 2, 2], &dev),
        ]];
        let pose_vecs = tensor(&[0.1, 0.0, 0.0, 0.0, 0.0, 0.0, -0.1, 0.0, 0.0, 0.0, 0.0, 0.0], [1, 2, 6], &dev);
        let p = Prediction { disps, src_from_ref: Vec::new(), pose_vecs, posenet_vecs: None };
        let s = score_batch(&p, &b, &DepthEvalOptions::default(), Some(2.0));
        assert!(s.metric[0].abs_rel < 1e-6 && s.median_scaled[0].abs_rel < 1e-6);
        // Constant 2 m against 1, 2, 4: abs_rel = (1 + 0 + 0.5) / 3, RMSE = sqrt((1 + 0 + 4) / 3).
        let c = s.constant_metric[0];
        assert!((c.abs_rel - 0.5).abs() < 1e-9, "{c:?}");
        assert!((c.rmse - (5.0f64 / 3.0).sqrt()).abs() < 1e-6, "{c:?}");
        assert!((c.a1 - 1.0 / 3.0).abs() < 1e-9);
        // Median-scaled, any constant becomes the median (2 m): the same scores.
        assert!((s.constant_median_scaled[0].abs_rel - 0.5).abs() < 1e-9);
        // Zero motion: positions 0, 0.1, 0.2 m relative to the first frame, none predicted:
        // ATE = sqrt(0.1^2 + 0.2^2) / 3.
        assert!((s.zero_motion_ate[0] - (0.05f64).sqrt() / 3.0).abs() < 1e-9, "{}", s.zero_motion_ate[0]);
        assert!(s.ate[0] < s.zero_motion_ate[0]);
        // The cameras do not turn: zero motion's rotation error is 0, and the predicted
        // poses (pure translations) have none either.
        assert!(s.zero_motion_rotation_error_deg[0].abs() < 1e-9 && s.rotation_error_deg[0].abs() < 1e-6, "{s:?}");
        // Summaries carry the baselines.
        let e = SnippetEvaluation::from_scores(&s);
        assert_eq!(e.constant_metric, Some(c));
        assert_eq!(e.zero_motion_ate, Some(s.zero_motion_ate[0]));
        // Without a known constant depth, only the median-scaled baseline is scored.
        assert!(score_batch(&p, &b, &DepthEvalOptions::default(), None).constant_metric.is_empty());
    }

    /// With the recorded poses, the depth's view synthesis is scale-free (a prediction at
    /// half the recorded depth scores as one at the recorded depth) and equals the plain
    /// reconstruction of a model whose PoseNet predicted the recorded poses exactly.
    #[test]
    fn recorded_pose_reconstruction_isolates_the_depth() {
        let dev = cpu();
        let mut b = batch();
        for (i, v) in b.frames.iter_mut().enumerate() {
            *v = ((i * 7919) % 97) as f32 / 48.5 - 1.0;
        }
        let tb = SnippetBatch::from_batch(&b, false, &dev);
        let f32 = burn::tensor::DType::F32;
        let ones = || tensor(&[1.0; 4], [1, 1, 2, 2], &dev).cast(f32);
        let with_depth = |ref_depth: [f64; 4], src_from_ref: Vec<Tensor<3>>| Prediction {
            disps: vec![vec![ones(), tensor(&ref_depth.map(|d| 1.0 / d), [1, 1, 2, 2], &dev).cast(f32), ones()]],
            src_from_ref,
            pose_vecs: tensor(&[0.0; 12], [1, 2, 6], &dev),
            posenet_vecs: None,
        };
        // Recorded 1, 2, 4 and a hole; predicted at half that (the hole: 3).
        let half = with_depth([0.5, 1.0, 2.0, 3.0], Vec::new());
        let (rmse, constant) = recorded_pose_reconstruction_scores(&half, &b, &tb);
        let scaled = with_depth([1.0, 2.0, 4.0, 6.0], Vec::new());
        assert!((recorded_pose_reconstruction_scores(&scaled, &b, &tb).0[0] - rmse[0]).abs() < 1e-9);
        let gt_poses: Vec<Tensor<3>> =
            b.src_from_ref(0).unwrap().iter().map(|m| tensor(m.transpose().as_slice(), [1, 4, 4], &dev).cast(f32)).collect();
        let exact = with_depth([1.0, 2.0, 4.0, 6.0], gt_poses.clone());
        let (plain, _) = reconstruction_scores(&exact, &tb);
        assert!((plain[0] - rmse[0]).abs() < 1e-4, "{plain:?} vs {rmse:?}");
        // The constant baseline is the median recorded depth (2 m) everywhere.
        let (flat, _) = reconstruction_scores(&with_depth([2.0; 4], gt_poses), &tb);
        assert!((flat[0] - constant[0]).abs() < 1e-4, "{flat:?} vs {constant:?}");
        // Without recorded poses there is nothing to score.
        b.world_from_cam[0] = None;
        assert!(recorded_pose_reconstruction_scores(&half, &b, &tb).0.is_empty());
    }

    #[test]
    fn no_warp_baseline_compares_the_frames_as_they_are() {
        let dev = cpu();
        let mut b = batch();
        // Frames in [-1, 1]: the reference 0 everywhere, the first neighbour 0.2 (0.1 in
        // [0, 1], 25.5 of 255), the second equal to the reference.
        for v in &mut b.frames[..12] {
            *v = 0.2;
        }
        let tb = SnippetBatch::from_batch(&b, false, &dev);
        let (rmse, ssim) = no_warp_reconstruction_scores(&tb);
        assert!((rmse[0] - 25.5 / 2.0).abs() < 1e-3, "{rmse:?}");
        assert!(ssim[0] > 0.0 && ssim[0] < 1.0 + 1e-6, "{ssim:?}");
        let mut s = BatchScores { no_warp_recon_rmse: rmse.clone(), no_warp_recon_ssim: ssim, ..Default::default() };
        s.extend(BatchScores { no_warp_recon_rmse: vec![0.5], no_warp_recon_ssim: vec![1.0], ..Default::default() });
        let e = SnippetEvaluation::from_scores(&s);
        assert!((e.no_warp_recon_rmse.unwrap() - (rmse[0] + 0.5) / 2.0).abs() < 1e-12);
        assert_eq!(SnippetEvaluation::from_scores(&BatchScores::default()).no_warp_recon_rmse, None);
    }
}
