//! `init_metric_scale`: before a weakly supervised run continues from a self-supervised
//! model, bring that model's depth (and its poses' translations) to the training
//! split's recorded depth in one step ([`crate::model::rescale_depth`]).

use burn::tensor::{Device, Tensor, TensorData};

use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::Result;
use crate::eval::{DepthEvalOptions, median};
use crate::model::{GeoNetModel, ModelConfig, rescale_depth};

/// Reference frames (at most) that the scale is estimated from, spread over the split.
const SCALE_FRAMES: usize = 32;

/// The scale estimate and how the rescaled heads fit.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MetricRescale {
    /// Depth (and translation) multiplier: the median over frames of
    /// `median(recorded depth) / median(predicted depth)`.
    pub scale: f64,
    /// Frames it was measured on.
    pub frames: usize,
}

/// `model` (of configuration `config`, inference mode, on `device`) and its
/// configuration rescaled to the recorded depth of `dataset`'s reference frames at
/// `size` (H, W) where the recorded depth lies within `caps`; `None` when no sampled
/// frame has recorded depth.
pub fn rescale_to_recorded_depth(
    model: &GeoNetModel,
    config: &ModelConfig,
    dataset: &SnippetDataset,
    size: (usize, usize),
    caps: &DepthEvalOptions,
    device: &Device,
) -> Result<Option<(GeoNetModel, ModelConfig, MetricRescale)>> {
    let take = dataset.len().min(SCALE_FRAMES);
    if take == 0 {
        return Ok(None);
    }
    let picked: Vec<usize> = (0..take).map(|k| k * dataset.len() / take).collect();
    let loader = Loader::new(dataset.subset(&picked), LoaderConfig::in_order(take, Some(size)))?;
    let batch = loader.load_batch(0, 0)?;
    let Some(depth) = &batch.depth_m else { return Ok(None) };
    let (b, n, h, w) = (batch.batch_size, batch.snippet_len, batch.height, batch.width);
    let plane = 3 * h * w;
    let r = n / 2;
    let refs: Vec<f32> = (0..b).flat_map(|i| batch.frames[(i * n + r) * plane..(i * n + r + 1) * plane].iter().copied()).collect();
    let images = Tensor::<4>::from_data(TensorData::new(refs, [b, 3, h, w]), device);
    let disp: Vec<f64> = model.depth.forward(images).remove(0).to_data().convert::<f64>().try_to_vec::<f64>().expect("floats");
    let mut ratios = Vec::new();
    for i in 0..b {
        let gt = &depth[(i * n + r) * h * w..(i * n + r + 1) * h * w];
        // Depth as f64 reciprocals of the f32 disparities: a change in the scale's last
        // digits (e.g. from f32 reciprocals) changes the whole WSup run after it.
        let pairs: Vec<(f64, f64)> = gt
            .iter()
            .zip(&disp[i * h * w..(i + 1) * h * w])
            .map(|(g, d)| (f64::from(*g), 1.0 / d))
            .filter(|(g, p)| g.is_finite() && *g > caps.min_depth_m && *g < caps.max_depth_m && p.is_finite() && *p > 0.0)
            .collect();
        if pairs.is_empty() {
            continue;
        }
        let mut g: Vec<f64> = pairs.iter().map(|p| p.0).collect();
        let mut p: Vec<f64> = pairs.iter().map(|p| p.1).collect();
        ratios.push(median(&mut g) / median(&mut p));
    }
    if ratios.is_empty() {
        return Ok(None);
    }
    let scale = median(&mut ratios);
    if !(scale.is_finite() && scale > 0.0) {
        return Err(crate::error::Error::invalid(
            "init_metric_scale",
            format!("the initial model's depth gives no usable scale ({scale})"),
        ));
    }
    let (rescaled, config) = rescale_depth(model, config, scale);
    Ok(Some((rescaled, config, MetricRescale { scale, frames: ratios.len() })))
}
