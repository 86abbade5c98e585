//! The trivial predictors every score is read against: one depth everywhere, and no
//! camera motion. A model is only as good as its distance from these.

use super::DepthEvalOptions;
use crate::data::SnippetDataset;
use crate::error::Result;

/// Snippets the depth baselines ([`mean_gt_depth`], [`mean_depth_map`]) read at most,
/// spread evenly over the split.
const MEAN_DEPTH_SNIPPETS: usize = 200;

/// The recorded depths of the reference frames of up to 200 snippets of a split,
/// spread evenly over it, restricted to valid pixels (finite, inside the caps
/// `min_depth_m`..`max_depth_m`): the one pass both depth baselines are computed from.
struct ReferenceDepths {
    /// Sum and count over every sampled snippet's valid pixels.
    sum: f64,
    count: usize,
    /// Per-pixel sums and counts over the sampled snippets of the first one's size.
    pixel_sum: Vec<f64>,
    pixel_count: Vec<u32>,
    /// `(height, width)` of those.
    size: (usize, usize),
}

impl ReferenceDepths {
    fn read(dataset: &SnippetDataset, caps: &DepthEvalOptions) -> Result<Self> {
        let (min_m, max_m) = (caps.min_depth_m, caps.max_depth_m);
        let n = dataset.len();
        let take = n.min(MEAN_DEPTH_SNIPPETS);
        let mut out = Self { sum: 0.0, count: 0, pixel_sum: Vec::new(), pixel_count: Vec::new(), size: (0, 0) };
        for k in 0..take {
            let snippet = dataset.load(k * n / take.max(1))?;
            let Some(depth) = &snippet.depth_m else { continue };
            let hw = snippet.height * snippet.width;
            if out.pixel_sum.is_empty() {
                (out.pixel_sum, out.pixel_count, out.size) = (vec![0.0; hw], vec![0; hw], (snippet.height, snippet.width));
            }
            let same_size = (snippet.height, snippet.width) == out.size;
            let r = snippet.len() / 2;
            for (i, &d) in depth[r * hw..(r + 1) * hw].iter().enumerate() {
                let d = d as f64;
                if d.is_finite() && d > min_m && d < max_m {
                    out.sum += d;
                    out.count += 1;
                    if same_size {
                        out.pixel_sum[i] += d;
                        out.pixel_count[i] += 1;
                    }
                }
            }
        }
        Ok(out)
    }

    /// The mean over every valid pixel read; `None` without one.
    fn mean(&self) -> Option<f64> {
        (self.count > 0).then(|| self.sum / self.count as f64)
    }

    /// The per-pixel mean at `[height, width]` (see [`mean_depth_map`]); `None` without
    /// a valid pixel.
    fn map(&self, [height, width]: [usize; 2]) -> Option<Vec<f32>> {
        let total: u64 = self.pixel_count.iter().map(|&c| c as u64).sum();
        if total == 0 {
            return None;
        }
        let overall = self.pixel_sum.iter().sum::<f64>() / total as f64;
        let map: Vec<f32> = self
            .pixel_sum
            .iter()
            .zip(&self.pixel_count)
            .map(|(s, &c)| if c > 0 { (s / c as f64) as f32 } else { overall as f32 })
            .collect();
        Some(crate::data::resize_rgb_area(&map, 1, self.size.1, self.size.0, width, height))
    }
}

/// The mean recorded depth (metres) over the valid pixels (finite, inside the caps
/// `min_depth_m`..`max_depth_m` of `caps`) of the reference frames of up to 200
/// snippets of `dataset`, spread evenly over it. The constant predictor's metric depth
/// is the training split's mean, so that it knows no more than a trained model could.
/// `None` when no snippet has recorded depth.
pub fn mean_gt_depth(dataset: &SnippetDataset, caps: &DepthEvalOptions) -> Result<Option<f64>> {
    Ok(ReferenceDepths::read(dataset, caps)?.mean())
}

/// [`mean_gt_depth`] and [`mean_depth_map`] of one split from one read of its
/// snippets.
pub fn mean_depth_and_map(dataset: &SnippetDataset, caps: &DepthEvalOptions, size: [usize; 2]) -> Result<(Option<f64>, Option<Vec<f32>>)> {
    let depths = ReferenceDepths::read(dataset, caps)?;
    Ok((depths.mean(), depths.map(size)))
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
    snippet_len: usize,
    caps: &DepthEvalOptions,
) -> Result<Option<f64>> {
    if let Ok(train) = SnippetDataset::open(data, "train", Some(snippet_len))
        && !train.is_empty()
        && let Some(d) = mean_gt_depth(&train, caps)?
    {
        return Ok(Some(d));
    }
    mean_gt_depth(evaluated, caps)
}

/// The mean-depth-map predictor: one depth map for every frame, the per-pixel mean of
/// the recorded depth of the reference frames of up to 200 snippets of `dataset`
/// (spread evenly over it; valid pixels within `caps`), at `[height, width]` (area
/// resized where the dataset's frames are another size). A pixel never valid takes the
/// mean over all valid pixels. Scored like a model (median-scaled per frame), it is
/// the room's average layout: a model that does not beat it has not learned depth from
/// the image. `None` when no snippet has recorded depth.
pub fn mean_depth_map(dataset: &SnippetDataset, caps: &DepthEvalOptions, size: [usize; 2]) -> Result<Option<Vec<f32>>> {
    Ok(ReferenceDepths::read(dataset, caps)?.map(size))
}

/// The mean-depth-map predictor's scores on every reference frame with recorded depth
/// that `loader` gives (epoch 0): `(unscaled, median-scaled)` mean metrics, as a model's
/// ([`super::SnippetEvaluation::depth_metric`] and `depth_median_scaled`). `map` is
/// [`mean_depth_map`] at the loader's frame size.
pub fn score_mean_map(
    loader: &crate::data::Loader,
    map: &[f32],
    options: &DepthEvalOptions,
) -> Result<(Option<super::DepthMetrics>, Option<super::DepthMetrics>)> {
    score_mean_map_upto(loader, map, options, 0)
}

/// [`score_mean_map`] on the batches that hold the first `max_samples` snippets (0:
/// all), the samples a capped validation scores.
pub fn score_mean_map_upto(
    loader: &crate::data::Loader,
    map: &[f32],
    options: &DepthEvalOptions,
    max_samples: usize,
) -> Result<(Option<super::DepthMetrics>, Option<super::DepthMetrics>)> {
    let (mut metric, mut scaled) = (Vec::new(), Vec::new());
    let mut count = 0;
    for batch in loader.epoch(0) {
        if max_samples > 0 && count >= max_samples {
            break;
        }
        let batch = batch?;
        count += batch.batch_size;
        let (n, hw) = (batch.snippet_len, batch.height * batch.width);
        let Some(gt) = &batch.depth_m else { continue };
        assert_eq!(map.len(), hw, "the mean depth map is not at the loader's size");
        for s in 0..batch.batch_size {
            let g = &gt[(s * n + n / 2) * hw..(s * n + n / 2 + 1) * hw];
            let unscaled = DepthEvalOptions { median_scaling: false, ..*options };
            let med = DepthEvalOptions { median_scaling: true, ..*options };
            if let (Some(a), Some(m)) = (super::depth_metrics(map, g, &unscaled), super::depth_metrics(map, g, &med)) {
                metric.push(a);
                scaled.push(m);
            }
        }
    }
    Ok((super::mean_metrics(&metric), super::mean_metrics(&scaled)))
}

/// The mean-depth-map predictor of `train_data`'s training split ([`mean_map_for`])
/// scored on every frame `loader` gives ([`score_mean_map`]): `(unscaled,
/// median-scaled)`, both `None` where that split has no recorded depth.
pub fn score_mean_map_of(
    train_data: &std::path::Path,
    snippet_len: usize,
    caps: &DepthEvalOptions,
    size: [usize; 2],
    loader: &crate::data::Loader,
) -> Result<(Option<super::DepthMetrics>, Option<super::DepthMetrics>)> {
    score_mean_map_if(loader, mean_map_for(train_data, snippet_len, caps, size)?.as_deref(), caps)
}

/// [`score_mean_map`] of `map` where there is one (the training split had recorded
/// depth), both `None` otherwise.
pub fn score_mean_map_if(
    loader: &crate::data::Loader,
    map: Option<&[f32]>,
    caps: &DepthEvalOptions,
) -> Result<(Option<super::DepthMetrics>, Option<super::DepthMetrics>)> {
    match map {
        Some(map) => score_mean_map(loader, map, caps),
        None => Ok((None, None)),
    }
}

/// The mean-depth-map predictor's Table 1 scores for `metrics.json` (`models.mean_map`:
/// `depth_rmse`, `depth_rmse_median_scaled`, `abs_rel_median_scaled`), where scored.
pub fn mean_map_summary((metric, scaled): (Option<super::DepthMetrics>, Option<super::DepthMetrics>)) -> Option<serde_json::Value> {
    let (metric, scaled) = (metric?, scaled?);
    Some(serde_json::json!({"depth_rmse": metric.rmse, "depth_rmse_median_scaled": scaled.rmse, "abs_rel_median_scaled": scaled.abs_rel}))
}

/// [`mean_depth_map`] of the training split of the prepared dataset `data` at
/// `[height, width]`, for scoring another split of it: `None` (say so) where it has no
/// training split with recorded depth. Never the evaluated split's own mean: that would
/// be the test frames' layout.
pub fn mean_map_for(data: &std::path::Path, snippet_len: usize, caps: &DepthEvalOptions, size: [usize; 2]) -> Result<Option<Vec<f32>>> {
    match SnippetDataset::open(data, "train", Some(snippet_len)) {
        Ok(train) if !train.is_empty() => mean_depth_map(&train, caps, size),
        _ => Ok(None),
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::data::{Snippet, write_snippet};
    use crate::geometry::Intrinsics;

    /// A GeoNet-format dataset (no metadata) of 3-frame 1x2 snippets whose reference
    /// frames have the depths `refs` (0 = hole), listed in `train.txt`.
    fn dataset(refs: &[[f32; 2]]) -> (tempfile::TempDir, SnippetDataset) {
        let dir = tempfile::tempdir().unwrap();
        let mut list = String::new();
        for (i, r) in refs.iter().enumerate() {
            let s = Snippet {
                seq: "s".into(),
                id: format!("{i:03}"),
                height: 1,
                width: 2,
                frames: vec![0.5; 3 * 3 * 2],
                intrinsics: Intrinsics::new(2.0, 2.0, 0.5, 0.0),
                depth_m: Some([[1.0, 1.0], *r, [1.0, 1.0]].concat()),
                poses: None,
            };
            write_snippet(dir.path(), &s, 1000.0).unwrap();
            list.push_str(&format!("s {i:03}\n"));
        }
        std::fs::write(dir.path().join("train.txt"), list).unwrap();
        let set = SnippetDataset::open(dir.path(), "train", Some(3)).unwrap();
        (dir, set)
    }

    #[test]
    fn the_mean_map_is_the_per_pixel_mean_of_the_reference_depths() {
        // Reference frames [1, 3], [3, hole], [2, 6]: map [2, 4.5].
        let (_dir, set) = dataset(&[[1.0, 3.0], [3.0, 0.0], [2.0, 6.0]]);
        let map = mean_depth_map(&set, &DepthEvalOptions::default(), [1, 2]).unwrap().unwrap();
        assert!((map[0] - 2.0).abs() < 1e-3 && (map[1] - 4.5).abs() < 1e-3, "{map:?}");
        // A pixel never valid takes the mean over all valid pixels: (1 + 3 + 2) / 3.
        let (_dir, set) = dataset(&[[1.0, 0.0], [3.0, 0.0], [2.0, 0.0]]);
        let map = mean_depth_map(&set, &DepthEvalOptions::default(), [1, 2]).unwrap().unwrap();
        assert!((map[1] - 2.0).abs() < 1e-3, "{map:?}");
        // No depth at all: no map.
        let (_dir, set) = dataset(&[[0.0, 0.0]]);
        assert!(mean_depth_map(&set, &DepthEvalOptions::default(), [1, 2]).unwrap().is_none());
    }

    #[test]
    fn the_mean_map_scores_zero_on_frames_shaped_like_it_and_more_elsewhere() {
        // Every reference frame a scaled copy of the mean layout: median scaling makes the
        // map exact. A frame with the layout reversed is scored off.
        let (_dir, set) = dataset(&[[1.0, 2.0], [2.0, 4.0]]);
        let map = mean_depth_map(&set, &DepthEvalOptions::default(), [1, 2]).unwrap().unwrap();
        let loader = crate::data::Loader::new(set, crate::data::LoaderConfig::in_order(2, None)).unwrap();
        let (metric, scaled) = score_mean_map(&loader, &map, &DepthEvalOptions::default()).unwrap();
        assert!(scaled.unwrap().abs_rel < 1e-3, "{scaled:?}");
        assert!(metric.unwrap().abs_rel > 0.1, "unscaled, the map (1.5, 3) misses 1x and 2x copies: {metric:?}");
        let (_dir, other) = dataset(&[[4.0, 2.0]]);
        let loader = crate::data::Loader::new(other, crate::data::LoaderConfig::in_order(1, None)).unwrap();
        let (_, scaled) = score_mean_map(&loader, &map, &DepthEvalOptions::default()).unwrap();
        assert!(scaled.unwrap().abs_rel > 0.3, "{scaled:?}");
    }
}
