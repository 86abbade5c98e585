//! Diagnostics of whether, and why, self-supervision teaches depth
//! (`indoor-geonet diagnose`): the loss landscape at the recorded depth and poses, and
//! short fits that overfit one snippet or learn one half of the problem with the other
//! half given, with per-block gradient norms. See `docs/diagnostics.md` for what they
//! found on the demo's data and on real indoor frames.

mod fit;
mod ground_truth;
mod landscape;
mod rotation;

pub use fit::{FitOptions, FitRecord, FitTarget, fit};
pub use ground_truth::{DepthVariant, depth_as, disparity_pyramid};
pub use landscape::{Landscape, LandscapeRow, dataset_landscape, default_variants, loss_landscape};
pub use rotation::{RotationCheck, rotation_check};

use burn::module::Module;
use burn::tensor::Device;

use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::{Error, Result};
use crate::eval::{BatchScores, DepthEvalOptions, SnippetEvaluation, score_batch};
use crate::infer::{SnippetBatch, predict};
use crate::model::{EncoderKind, ModelConfig};

/// What a diagnostic fit left: its record and the scores after it, with the trivial
/// baselines beside them.
#[derive(Debug, Clone, serde::Serialize, serde::Deserialize)]
pub struct FitReport {
    /// Which networks learned.
    pub target: FitTarget,
    /// The snippets it trained on (`seq/id`, or the split's name).
    pub trained_on: String,
    /// Steps taken.
    pub steps: u64,
    /// The recorded steps.
    pub records: Vec<FitRecord>,
    /// Scores on the snippets it was scored on (the fitted snippet, or the validation
    /// split where there is one).
    pub scores: SnippetEvaluation,
    /// What it was scored on.
    pub scored_on: String,
}

impl FitReport {
    /// The last recorded photometric error over the first one (below 1: it fell).
    pub fn photometric_ratio(&self) -> f64 {
        let (first, last) = (self.records.first(), self.records.last());
        match (first, last) {
            (Some(a), Some(b)) if a.photometric > 0.0 => b.photometric / a.photometric,
            _ => f64::NAN,
        }
    }

    /// Median-scaled abs_rel over the constant predictor's (below 1: depth structure).
    pub fn abs_rel_ratio(&self) -> Option<f64> {
        Some(self.scores.depth_median_scaled?.abs_rel / self.scores.constant_median_scaled?.abs_rel)
    }

    /// A plain-text summary.
    pub fn summary(&self) -> String {
        let mut s = format!("fit {:?} on {} for {} steps; scored on {}\n", self.target, self.trained_on, self.steps, self.scored_on);
        s.push_str(&format!(
            "{:>6} {:>12} {:>12} {:>14} {:>14} {:>12}\n",
            "step", "photometric", "objective", "grad encoder", "grad decoder", "grad pose"
        ));
        for r in &self.records {
            s.push_str(&format!(
                "{:>6} {:>12.5} {:>12.5} {:>14.3e} {:>14.3e} {:>12.3e}\n",
                r.step, r.photometric, r.total, r.grad_norms[0], r.grad_norms[1], r.grad_norms[2]
            ));
        }
        s.push_str(&format!("photometric error: last / first = {:.3}\n", self.photometric_ratio()));
        let e = &self.scores;
        if let (Some(m), Some(c)) = (e.depth_median_scaled, e.constant_median_scaled) {
            s.push_str(&format!(
                "depth abs_rel (median-scaled) {:.3}, constant depth {:.3} (ratio {:.3})\n",
                m.abs_rel,
                c.abs_rel,
                m.abs_rel / c.abs_rel
            ));
        }
        if let (Some(a), Some(z)) = (e.ate_mean, e.zero_motion_ate) {
            s.push_str(&format!("snippet ATE {a:.4}, zero motion {z:.4}\n"));
        }
        if let (Some(r), Some(z)) = (e.rotation_error_deg, e.zero_motion_rotation_error_deg) {
            s.push_str(&format!("rotation error {r:.3} deg, zero motion {z:.3} deg\n"));
        }
        s
    }
}

/// Where a diagnostic fit trains.
#[derive(Debug, Clone)]
pub enum FitData {
    /// One snippet, every step (overfitting): its index in the training split.
    OneSnippet(usize),
    /// The training split, shuffled, in batches of this size.
    TrainSplit(usize),
}

/// Runs a diagnostic fit of a fresh model with `encoder` on the prepared dataset
/// `data` (its snippet length and size) and scores it: on the fitted snippet for
/// [`FitData::OneSnippet`], else on the validation split (or the training split when
/// there is none). `seed` seeds the weights and the data order.
pub fn run_fit(data: &std::path::Path, encoder: EncoderKind, what: &FitData, options: &FitOptions, seed: u64) -> Result<FitReport> {
    let train_set = SnippetDataset::open(data, "train", None)?;
    if train_set.is_empty() {
        return Err(Error::format(data.join("train.txt"), "the training split is empty"));
    }
    let meta = train_set.meta().cloned().ok_or_else(|| {
        Error::format(data.join(crate::data::META_FILE), "a diagnostic fit needs a dataset written by `indoor-geonet prepare`")
    })?;
    let constant = crate::eval::mean_gt_depth(&train_set, &DepthEvalOptions::default())?;
    let mut config = ModelConfig::new(encoder);
    (config.seq_len, config.height, config.width) = (meta.snippet_len, meta.height, meta.width);
    config.validate()?;
    let device = Device::flex().autodiff();
    device.seed(seed);
    let model = config.init(&device);
    let scoring = Device::flex();
    match what {
        FitData::OneSnippet(index) => {
            let loader = Loader::new(train_set.clone(), LoaderConfig::in_order(1, None))?;
            if *index >= loader.batches_per_epoch() {
                return Err(Error::invalid(
                    "--snippet",
                    format!("the training split has {} snippets, index {index} is past its end", loader.batches_per_epoch()),
                ));
            }
            let batch = loader.load_batch(0, *index)?;
            let id = batch.ids.first().map(|(s, i)| format!("{s}/{i}")).unwrap_or_default();
            let (model, records) = fit(model, &mut |_| Ok(batch.clone()), options, &device)?;
            let model = model.valid();
            let tb = SnippetBatch::from_batch(&batch, true, &scoring);
            let scores = score_batch(&predict(&model, &tb.frames), &batch, &DepthEvalOptions::default(), constant);
            Ok(FitReport {
                target: options.target,
                trained_on: id.clone(),
                steps: options.steps,
                records,
                scores: summary(&scores, constant),
                scored_on: id,
            })
        }
        FitData::TrainSplit(batch_size) => {
            let mut lc = LoaderConfig::new(*batch_size);
            lc.seed = seed;
            let loader = Loader::new(train_set.clone(), lc)?;
            let per_epoch = loader.batches_per_epoch().max(1) as u64;
            let (model, records) =
                fit(model, &mut |step| loader.load_batch(step / per_epoch, (step % per_epoch) as usize), options, &device)?;
            let val = SnippetDataset::open(data, "val", None).ok().filter(|v| !v.is_empty());
            let scored_on = if val.is_some() { "the validation split" } else { "the training split" };
            let eval_set = val.unwrap_or(train_set);
            let eval_loader = Loader::new(eval_set, LoaderConfig::in_order(4, None))?;
            let scores = crate::eval::evaluate_snippets(&model.valid(), &eval_loader, &DepthEvalOptions::default(), constant, &scoring)?;
            Ok(FitReport {
                target: options.target,
                trained_on: "the training split".into(),
                steps: options.steps,
                records,
                scores,
                scored_on: scored_on.into(),
            })
        }
    }
}

fn summary(scores: &BatchScores, constant: Option<f64>) -> SnippetEvaluation {
    let mut e = SnippetEvaluation::from_scores(scores);
    e.constant_depth_m = constant;
    e
}
