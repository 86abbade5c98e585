//! Validation on the held-out split, on the non-autodiff copy of the model.

use burn::tensor::Device;

use super::step::losses_of_prediction;
use crate::data::Loader;
use crate::error::Result;
use crate::eval::{BatchScores, DepthEvalOptions, score_batch};
use crate::infer::{SnippetBatch, predict};
use crate::loss::LossConfig;
use crate::model::GeoNetModel;

/// Validation scores (means over the validation samples).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Validation {
    /// Samples evaluated.
    pub count: usize,
    /// The photometric term L_P summed over scales.
    pub photometric: f64,
    /// Reference-frame depth RMSE in metres, unscaled (where ground truth exists).
    pub depth_rmse: Option<f64>,
    /// Reference-frame depth RMSE after per-image median scaling.
    pub depth_rmse_median_scaled: Option<f64>,
    /// Snippet ATE (SfMLearner), where ground-truth poses exist.
    pub pose_ate: Option<f64>,
    /// Reference-frame abs_rel after per-image median scaling.
    #[serde(default)]
    pub depth_abs_rel_median_scaled: Option<f64>,
    /// The constant-depth predictor's metric RMSE (its depth: the training split's mean).
    #[serde(default)]
    pub constant_depth_rmse: Option<f64>,
    /// The constant-depth predictor's median-scaled RMSE.
    #[serde(default)]
    pub constant_depth_rmse_median_scaled: Option<f64>,
    /// The constant-depth predictor's median-scaled abs_rel.
    #[serde(default)]
    pub constant_abs_rel_median_scaled: Option<f64>,
    /// The snippet ATE of predicting no motion.
    #[serde(default)]
    pub zero_motion_ate: Option<f64>,
    /// The mean-depth-map predictor's median-scaled abs_rel (one map for every frame:
    /// the training split's per-pixel mean recorded depth, `eval::mean_depth_map`), on
    /// the same snippets.
    #[serde(default)]
    pub mean_map_abs_rel_median_scaled: Option<f64>,
}

impl Validation {
    /// The score checkpoints are ranked by (lower is better): for weakly supervised
    /// runs the depth RMSE where ground truth exists, else (and always for unsupervised
    /// runs, which must not select on ground truth) the photometric error.
    pub fn score(&self, mode: super::TrainMode) -> f64 {
        match mode {
            super::TrainMode::Wsup => self.depth_rmse.unwrap_or(self.photometric),
            super::TrainMode::Unsup => self.photometric,
        }
    }
}

impl Validation {
    /// One line for the console: the photometric error, then each score beside its
    /// trivial baseline (constant depth, zero motion).
    pub fn line(&self, step: u64) -> String {
        let mut s = format!("validation at step {step} ({} samples): photometric {:.4}", self.count, self.photometric);
        let pair = |name: &str, m: Option<f64>, b: Option<f64>, digits: usize| match (m, b) {
            (Some(m), Some(b)) => format!("; {name} {m:.digits$} (constant {b:.digits$}, {:+.0}%)", 100.0 * crate::eval::improvement(m, b)),
            (Some(m), None) => format!("; {name} {m:.digits$}"),
            _ => String::new(),
        };
        s.push_str(&pair("abs_rel (median-scaled)", self.depth_abs_rel_median_scaled, self.constant_abs_rel_median_scaled, 3));
        if let (Some(m), Some(b)) = (self.depth_abs_rel_median_scaled, self.mean_map_abs_rel_median_scaled) {
            s.push_str(&format!(" (mean depth map {b:.3}, {:+.0}%)", 100.0 * crate::eval::improvement(m, b)));
        }
        s.push_str(&pair("RMSE (median-scaled)", self.depth_rmse_median_scaled, self.constant_depth_rmse_median_scaled, 3));
        s.push_str(&pair("RMSE", self.depth_rmse, self.constant_depth_rmse, 3));
        s.push_str(&pair("ATE", self.pose_ate, self.zero_motion_ate, 4).replace("constant", "zero motion"));
        s
    }
}

fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// Evaluates `model` (an inference copy: `model.valid()`) on every batch of `loader`'s
/// epoch 0 (or the first `max_samples` samples), with the constant predictor at
/// `constant_depth_m` and zero motion beside it; depth is scored within `caps`' range.
pub fn validate(
    model: &GeoNetModel,
    loader: &Loader,
    loss: &LossConfig,
    device: &Device,
    max_samples: usize,
    constant_depth_m: Option<f64>,
    caps: &DepthEvalOptions,
) -> Result<Validation> {
    let mut photometric = Vec::new();
    let mut scores = BatchScores::default();
    let mut count = 0;
    for batch in loader.epoch(0) {
        let batch = batch?;
        let tb = SnippetBatch::from_batch(&batch, true, device);
        let prediction = predict(model, &tb.frames);
        photometric.push(losses_of_prediction(&prediction, &tb, loss).photometric.into_scalar::<f64>());
        scores.extend(score_batch(&prediction, &batch, caps, constant_depth_m));
        count += batch.batch_size;
        if max_samples > 0 && count >= max_samples {
            break;
        }
    }
    Ok(Validation {
        count,
        photometric: mean(&photometric).unwrap_or(f64::NAN),
        depth_rmse: mean(&scores.metric.iter().map(|m| m.rmse).collect::<Vec<_>>()),
        depth_rmse_median_scaled: mean(&scores.median_scaled.iter().map(|m| m.rmse).collect::<Vec<_>>()),
        pose_ate: mean(&scores.ate),
        depth_abs_rel_median_scaled: mean(&scores.median_scaled.iter().map(|m| m.abs_rel).collect::<Vec<_>>()),
        constant_depth_rmse: mean(&scores.constant_metric.iter().map(|m| m.rmse).collect::<Vec<_>>()),
        constant_depth_rmse_median_scaled: mean(&scores.constant_median_scaled.iter().map(|m| m.rmse).collect::<Vec<_>>()),
        constant_abs_rel_median_scaled: mean(&scores.constant_median_scaled.iter().map(|m| m.abs_rel).collect::<Vec<_>>()),
        zero_motion_ate: mean(&scores.zero_motion_ate),
        mean_map_abs_rel_median_scaled: None,
    })
}
