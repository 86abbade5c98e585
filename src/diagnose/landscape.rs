//! The loss landscape at the ground truth: with the recorded poses in PoseNet's place,
//! the unsupervised objective at the recorded depth against a constant depth, wrongly
//! scaled and blurred depth, and no warp at all. If the recorded depth does not score
//! clearly lowest, neither the data nor the loss can teach depth.

use burn::tensor::{Device, Tensor};

use super::ground_truth::{DepthVariant, disparity_pyramid, first_id};
use crate::data::Loader;
use crate::error::{Error, Result};
use crate::infer::{Prediction, SnippetBatch};
use crate::loss::LossConfig;
use crate::train::losses_of_prediction;

/// One row of the landscape: the loss terms (means over the snippets scored, summed
/// over scales as in training; the smoothness includes its 1/2^k).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LandscapeRow {
    /// What stood in for DepthNet (and, for "no warp", PoseNet).
    pub depth: String,
    /// L_P.
    pub photometric: f64,
    /// L_D.
    pub smoothness: f64,
    /// L_C (0 with the consistency term off).
    pub consistency: f64,
    /// The unsupervised objective `lambda_P L_P + lambda_D L_D + lambda_C L_C`.
    pub objective: f64,
}

/// The whole landscape.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Landscape {
    /// Snippets scored.
    pub snippets: usize,
    /// Ground truth first, then the wrong depths, then "no warp" (identity poses).
    pub rows: Vec<LandscapeRow>,
}

impl Landscape {
    /// The row labelled `depth`.
    pub fn row(&self, depth: &str) -> Option<&LandscapeRow> {
        self.rows.iter().find(|r| r.depth == depth)
    }

    /// The lowest objective among the rows other than the ground truth, divided by the
    /// ground truth's (above 1: the ground truth scores lowest; the margin the optimiser
    /// has to find depth).
    pub fn margin(&self) -> f64 {
        let gt = self.rows[0].objective;
        self.rows[1..].iter().map(|r| r.objective).fold(f64::INFINITY, f64::min) / gt
    }

    /// A plain-text table.
    pub fn table(&self) -> String {
        let mut s = format!(
            "{:<34} {:>12} {:>12} {:>12} {:>12}\n",
            "depth (poses: ground truth)", "photometric", "smoothness", "consistency", "objective"
        );
        for r in &self.rows {
            s.push_str(&format!(
                "{:<34} {:>12.5} {:>12.5} {:>12.5} {:>12.5}\n",
                r.depth, r.photometric, r.smoothness, r.consistency, r.objective
            ));
        }
        s.push_str(&format!(
            "lowest other objective / ground truth's: {:.3} ({} snippets; above 1 = the ground truth scores lowest)\n",
            self.margin(),
            self.snippets
        ));
        s
    }
}

/// The depth variants scored beside the ground truth: for an image `width` pixels wide,
/// blurs of about 1/16 and 1/6 of it.
pub fn default_variants(width: usize) -> Vec<DepthVariant> {
    vec![
        DepthVariant::GroundTruth,
        DepthVariant::Constant,
        DepthVariant::Scaled(0.67),
        DepthVariant::Scaled(1.5),
        DepthVariant::Blurred((width / 32).max(1)),
        DepthVariant::Blurred((width / 12).max(2)),
    ]
}

/// `diagnose landscape`'s job: [`loss_landscape`] with the [`default_variants`] on up to
/// `max_snippets` snippets of split `split` of the prepared dataset `data`, in order,
/// at the stored size. Errors naming the split's list where it is empty.
pub fn dataset_landscape(
    data: &std::path::Path,
    split: &str,
    loss: &LossConfig,
    max_snippets: usize,
    device: &Device,
) -> Result<Landscape> {
    let set = crate::data::SnippetDataset::open(data, split, None)?;
    if set.is_empty() {
        return Err(crate::Error::format(data.join(format!("{split}.txt")), "the split is empty"));
    }
    let width = set.meta().map(|m| m.width).unwrap_or(64);
    let loader = Loader::new(set, crate::data::LoaderConfig::in_order(4, None))?;
    loss_landscape(&loader, loss, &default_variants(width), max_snippets, device)
}

/// Scores `variants` (the first should be [`DepthVariant::GroundTruth`]) and "no warp"
/// on up to `max_snippets` snippets of `loader` (epoch 0, every batch needs recorded
/// depth and poses), under `loss` with its supervision weight ignored.
pub fn loss_landscape(
    loader: &Loader,
    loss: &LossConfig,
    variants: &[DepthVariant],
    max_snippets: usize,
    device: &Device,
) -> Result<Landscape> {
    let mut loss = loss.clone();
    loss.supervision_weight = 0.0;
    let n_rows = variants.len() + 1;
    let mut sums = vec![[0.0f64; 4]; n_rows];
    let mut snippets = 0usize;
    for batch in loader.epoch(0) {
        let batch = batch?;
        let where_ = || first_id(&batch);
        let tb = SnippetBatch::from_batch(&batch, false, device);
        let poses = batch
            .src_from_ref_tensors(false, device)
            .ok_or_else(|| Error::invalid(where_(), "the landscape needs recorded poses for every snippet"))?;
        let identity = batch.src_from_ref_tensors(true, device).expect("poses exist");
        let zeros = Tensor::<3>::zeros([batch.batch_size, batch.snippet_len - 1, 6], device);
        for (row, variant) in variants.iter().map(Some).chain([None]).enumerate() {
            let v = variant.copied().unwrap_or(DepthVariant::GroundTruth);
            let disps = disparity_pyramid(&batch, v, loss.num_scales, device)
                .ok_or_else(|| Error::invalid(where_(), "the landscape needs recorded depth in every frame"))?;
            let src_from_ref = if variant.is_some() { poses.clone() } else { identity.clone() };
            let p = Prediction { disps, src_from_ref, pose_vecs: zeros.clone(), posenet_vecs: None };
            let t = losses_of_prediction(&p, &tb, &loss);
            let vals = [t.photometric, t.smoothness, t.consistency, t.total].map(|x| x.into_scalar::<f64>());
            for (acc, v) in sums[row].iter_mut().zip(vals) {
                *acc += v * batch.batch_size as f64;
            }
        }
        snippets += batch.batch_size;
        if max_snippets > 0 && snippets >= max_snippets {
            break;
        }
    }
    if snippets == 0 {
        return Err(Error::invalid("landscape", "no snippet to score"));
    }
    let rows = variants
        .iter()
        .map(|v| v.label())
        .chain(["no warp (identity poses)".to_string()])
        .zip(sums)
        .map(|(depth, s)| {
            let m = s.map(|x| x / snippets as f64);
            LandscapeRow { depth, photometric: m[0], smoothness: m[1], consistency: m[2], objective: m[3] }
        })
        .collect();
    Ok(Landscape { snippets, rows })
}
