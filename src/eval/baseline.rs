//! The trivial predictors every score is read against: one depth everywhere, and no
//! camera motion. A model is only as good as its distance from these.

use super::DepthEvalOptions;
use crate::data::SnippetDataset;
use crate::error::Result;

/// Snippets [`mean_gt_depth`] reads at most, spread evenly over the split.
const MEAN_DEPTH_SNIPPETS: usize = 200;

/// The mean recorded depth (metres) over the valid pixels (finite, inside the caps
/// `min_depth_m`..`max_depth_m` of `caps`) of the reference frames of up to 200
/// snippets of `dataset`, spread evenly over it. The constant predictor's metric depth
/// is the training split's mean, so that it knows no more than a trained model could.
/// `None` when no snippet has recorded depth.
pub fn mean_gt_depth(dataset: &SnippetDataset, caps: &DepthEvalOptions) -> Result<Option<f64>> {
    let (min_m, max_m) = (caps.min_depth_m, caps.max_depth_m);
    let n = dataset.len();
    let take = n.min(MEAN_DEPTH_SNIPPETS);
    let (mut sum, mut count) = (0.0f64, 0usize);
    for k in 0..take {
        let snippet = dataset.load(k * n / take.max(1))?;
        let Some(depth) = &snippet.depth_m else {
            continue;
        };
        let hw = snippet.height * snippet.width;
        let r = snippet.len() / 2;
        for &d in &depth[r * hw..(r + 1) * hw] {
            let d = d as f64;
            if d.is_finite() && d > min_m && d < max_m {
                sum += d;
                count += 1;
            }
        }
    }
    Ok((count > 0).then(|| sum / count as f64))
}

/// `1 - model / baseline`: the fraction of the baseline's error a model removes
/// (positive = better than the baseline; for "higher is better" scores such as
/// delta < 1.25, pass them as `1 - score`).
pub fn improvement(model: f64, baseline: f64) -> f64 {
    if baseline > 0.0 { 1.0 - model / baseline } else { f64::NAN }
}

/// The constant predictor's metric depth for scoring `evaluated` (a split of the
/// prepared dataset `data`): the mean recorded depth of `data`'s training split where
/// it has one with depth, else of `evaluated` itself, within the evaluation's `caps` (which flatters the constant a
/// little: it then knows the test frames' mean).
pub fn constant_depth_for(
    data: &std::path::Path,
    evaluated: &SnippetDataset,
    seq_len: usize,
    caps: &DepthEvalOptions,
) -> Result<Option<f64>> {
    if let Ok(train) = SnippetDataset::open(data, "train", Some(seq_len))
        && !train.is_empty()
        && let Some(d) = mean_gt_depth(&train, caps)?
    {
        return Ok(Some(d));
    }
    mean_gt_depth(evaluated, caps)
}
