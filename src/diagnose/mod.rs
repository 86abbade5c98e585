//! Diagnostics of whether, and why, self-supervision teaches depth
//! (`indoor-geonet diagnose`): the loss landscape at the recorded depth and poses, and
//! short fits that overfit one snippet or learn one half of the problem with the other
//! half given, with per-block gradient norms. See `docs/diagnostics.md` for what they
//! found on the demo's data and on real indoor frames.

mod fit;
mod ground_truth;
mod landscape;
mod pose_search;
mod rotation;

pub use fit::{FitOptions, FitRecord, FitTarget, fit};
pub use ground_truth::{DepthVariant, depth_as, disparity_pyramid};
pub use landscape::{Landscape, LandscapeRow, dataset_landscape, default_variants, loss_landscape};
pub use pose_search::{PoseSearchCheck, gap_closed, pose_search_check, view_synthesis_line};
pub use rotation::{RotationCheck, rotation_check};

use burn::module::Module;
use burn::tensor::Device;

use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, SnippetEvaluation};
use crate::infer::predict;
use crate::model::{EncoderKind, GeoNetModel, ModelConfig};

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
    /// Scores on up to 64 snippets of the training split, where `scores` are the
    /// validation split's (memorising against learning).
    #[serde(default)]
    pub train_scores: Option<SnippetEvaluation>,
    /// Where PoseNet's poses were refined by the direct search: PoseNet's own poses,
    /// unrefined, on the same snippets as `scores` (what the student learned).
    #[serde(default)]
    pub posenet_alone: Option<SnippetEvaluation>,
    /// The same on the training snippets of `train_scores`.
    #[serde(default)]
    pub posenet_alone_train: Option<SnippetEvaluation>,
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
        if let (Some(m), Some(c)) = (e.depth_median_scaled, e.constant_median_scaled)
            && self.target != FitTarget::PoseOnly
        {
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
            s.push_str(&format!("rotation error {r:.3} deg, zero motion {z:.3} deg (ratio {:.2})\n", r / z));
        }
        if self.target != FitTarget::DepthOnly {
            s.push_str(&view_synthesis_line(e));
        }
        let others = [
            ("on the training split", &self.train_scores),
            ("PoseNet alone (unrefined)", &self.posenet_alone),
            ("PoseNet alone on the training split", &self.posenet_alone_train),
        ];
        for (what, scores) in others {
            let Some(e) = scores else { continue };
            s.push_str(&format!("{what}:\n"));
            if let (Some(m), Some(c)) = (e.depth_median_scaled, e.constant_median_scaled)
                && self.target != FitTarget::PoseOnly
            {
                s.push_str(&format!("  depth abs_rel (median-scaled) {:.3}, constant depth {:.3}\n", m.abs_rel, c.abs_rel));
            }
            if let (Some(r), Some(z)) = (e.rotation_error_deg, e.zero_motion_rotation_error_deg) {
                s.push_str(&format!("  rotation error {r:.3} deg, zero motion {z:.3} deg (ratio {:.2})\n", r / z));
            }
            if self.target != FitTarget::DepthOnly {
                s.push_str(&view_synthesis_line(e));
            }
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
    (config.snippet_len, config.height, config.width) = (meta.snippet_len, meta.height, meta.width);
    config.pose_refine_iterations = options.pose_refine_iterations;
    config.pose_batch_norm = options.pose_batch_norm;
    config.pose_encoder = options.pose_encoder;
    config.pose_output_scale = options.pose_output_scale;
    config.validate()?;
    let device = Device::flex().autodiff();
    // Held for the whole fit (its first step draws the weights; see `init_seeded`), so
    // concurrent fits in one process run one after another.
    let (mut model, _draws) = config.init_seeded(&device, seed);
    if let Some(path) = &options.init_from {
        model = crate::model::load_checkpoint(path, &device, Some(&config))?.0;
        eprintln!("initial weights: {}", path.display());
    } else if let Some(path) = &options.imagenet {
        for line in crate::model::import_imagenet(&mut model, path)? {
            eprintln!("imported {}: {line}", path.display());
        }
    }
    let save = |model: &GeoNetModel| -> Result<()> {
        if let Some(path) = &options.save {
            let meta = crate::model::CheckpointMeta::new(config.clone(), "diagnose-fit", options.steps);
            crate::model::save_checkpoint(path, &model.valid(), &meta)?;
            eprintln!("wrote the fitted model to {}", path.display());
        }
        Ok(())
    };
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
            save(&model)?;
            let scores = score_fit(&train_set.subset(&[*index]), &model.valid(), options.target, constant, &scoring)?;
            Ok(FitReport {
                target: options.target,
                trained_on: id.clone(),
                steps: options.steps,
                records,
                scores,
                scored_on: id,
                train_scores: None,
                posenet_alone: None,
                posenet_alone_train: None,
            })
        }
        FitData::TrainSplit(batch_size) => {
            let mut lc = LoaderConfig::new(*batch_size);
            lc.seed = seed;
            lc.augment = options.augment.clone();
            let loader = Loader::new(train_set.clone(), lc)?;
            let per_epoch = loader.batches_per_epoch().max(1) as u64;
            let (model, records) =
                fit(model, &mut |step| loader.load_batch(step / per_epoch, (step % per_epoch) as usize), options, &device)?;
            save(&model)?;
            let val = SnippetDataset::open(data, "val", None).ok().filter(|v| !v.is_empty());
            let scored_on = if val.is_some() { "the validation split" } else { "the training split" };
            let has_val = val.is_some();
            let eval_set = val.unwrap_or_else(|| train_set.clone());
            let model = model.valid();
            let target = options.target;
            let score = |set: &SnippetDataset, model: &GeoNetModel| score_fit(set, model, target, constant, &scoring);
            // The training split too (up to 64 snippets spread over it): a PoseNet that
            // scores well there and not on the validation split memorised.
            let picked: Vec<usize> = (0..train_set.len().min(64)).map(|k| k * train_set.len() / train_set.len().min(64)).collect();
            let train_part = train_set.subset(&picked);
            let mut alone = model.clone();
            alone.pose.refine_iterations = 0;
            let refined = model.pose.refine_iterations > 0 && target != FitTarget::DepthOnly;
            Ok(FitReport {
                target: options.target,
                trained_on: "the training split".into(),
                steps: options.steps,
                records,
                scores: score(&eval_set, &model)?,
                scored_on: scored_on.into(),
                train_scores: if has_val { Some(score(&train_part, &model)?) } else { None },
                posenet_alone: if refined { Some(score(&eval_set, &alone)?) } else { None },
                posenet_alone_train: if refined && has_val { Some(score(&train_part, &alone)?) } else { None },
            })
        }
    }
}

/// Scores a fitted `model` on `set` as the evaluation scores a model, except that
/// pose-only fits, trained with the recorded depth in DepthNet's place, are scored with
/// it too (the untrained DepthNet's depth would blur PoseNet's view synthesis).
fn score_fit(
    set: &SnippetDataset,
    model: &GeoNetModel,
    target: FitTarget,
    constant: Option<f64>,
    device: &Device,
) -> Result<SnippetEvaluation> {
    let loader = Loader::new(set.clone(), LoaderConfig::in_order(4, None))?;
    crate::eval::evaluate_predictions(
        &loader,
        &DepthEvalOptions::default(),
        constant,
        device,
        &mut |batch, tb| {
            let mut p = predict(model, &tb.frames);
            if target == FitTarget::PoseOnly {
                p.disps = disparity_pyramid(batch, DepthVariant::GroundTruth, 1, device)
                    .ok_or_else(|| Error::invalid(ground_truth::first_id(batch), "pose-only scoring needs recorded depth"))?;
            }
            Ok(crate::infer::refined_as_asked(model, p, tb))
        },
        &mut |_, _| Ok(()),
    )
}
