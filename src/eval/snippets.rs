//! Evaluating a model on a prepared snippet dataset: depth metrics on every reference
//! frame with ground truth, and snippet ATE where ground-truth poses exist.

use burn::tensor::{Device, Tensor};

use super::{DepthEvalOptions, DepthMetrics, depth_metrics, mean_metrics, snippet_ate, snippet_positions_from_gt, snippet_positions_from_pred};
use crate::data::{Batch, Loader};
use crate::error::Result;
use crate::geometry::{WarpOptions, inverse_warp};
use crate::loss::ssim;
use crate::model::GeoNetModel;
use crate::train::{Prediction, TrainBatch, predict};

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
    /// Novel view synthesis (the paper's Table 2): RMSE in 0-255 intensity units between
    /// each reference frame and its neighbours warped into it by the model's depth and
    /// pose, over the valid pixels; mean over snippets.
    pub recon_rmse: f64,
    /// SSIM (3x3 windows, on [0, 1] images) between the same pairs, over the valid pixels.
    pub recon_ssim: f64,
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
}

impl BatchScores {
    /// Appends another batch's scores.
    pub fn extend(&mut self, other: BatchScores) {
        self.metric.extend(other.metric);
        self.median_scaled.extend(other.median_scaled);
        self.ate.extend(other.ate);
        self.recon_rmse.extend(other.recon_rmse);
        self.recon_ssim.extend(other.recon_ssim);
    }
}

/// Scores a prediction of `batch` against its ground truth (reference-frame depth,
/// snippet poses).
pub fn score_batch(prediction: &Prediction, batch: &Batch, options: &DepthEvalOptions) -> BatchScores {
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
            scores.ate.push(snippet_ate(&snippet_positions_from_pred(&pred), &snippet_positions_from_gt(world_from_cam)));
        }
    }
    scores
}

/// Reconstruction RMSE (0-255) and SSIM of each sample: every neighbour warped into the
/// reference with the predicted reference depth and pose (SPEC "Evaluation", Table 2),
/// compared over the valid pixels, averaged over the neighbours.
pub fn reconstruction_scores(prediction: &Prediction, batch: &TrainBatch) -> (Vec<f64>, Vec<f64>) {
    let n = batch.frames.len();
    let r = n / 2;
    let [b, _, _, _] = batch.frames[0].dims();
    let depth_ref = prediction.disps[0][r].clone().recip();
    let to_unit = |t: Tensor<4>| t.add_scalar(1.0).mul_scalar(0.5);
    let (mut rmse, mut ssim_acc) = (vec![0.0; b], vec![0.0; b]);
    for (i, src) in (0..n).filter(|&i| i != r).enumerate() {
        let warped = inverse_warp(batch.frames[src].clone(), depth_ref.clone(), prediction.src_from_ref[i].clone(), batch.intrinsics.clone(), WarpOptions::default());
        let (target, synth) = (to_unit(batch.frames[r].clone()), to_unit(warped.image));
        let valid = warped.valid;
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
            recon_rmse: mean_or_nan(&scores.recon_rmse),
            recon_ssim: mean_or_nan(&scores.recon_ssim),
        }
    }
}

fn mean_or_nan(v: &[f64]) -> f64 {
    if v.is_empty() { f64::NAN } else { v.iter().sum::<f64>() / v.len() as f64 }
}

/// Runs `model` (an inference copy) over every batch of `loader`'s epoch 0.
pub fn evaluate_snippets(model: &GeoNetModel, loader: &Loader, options: &DepthEvalOptions, device: &Device) -> Result<SnippetEvaluation> {
    let mut scores = BatchScores::default();
    for batch in loader.epoch(0) {
        let batch = batch?;
        let tb = TrainBatch::from_batch(&batch, true, device);
        let p = predict(model, &tb.frames);
        let mut s = score_batch(&p, &batch, options);
        (s.recon_rmse, s.recon_ssim) = reconstruction_scores(&p, &tb);
        scores.extend(s);
    }
    Ok(SnippetEvaluation::from_scores(&scores))
}
