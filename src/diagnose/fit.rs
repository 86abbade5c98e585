//! Short training runs that take one half of the problem away: depth alone with the
//! recorded poses in PoseNet's place, poses alone with the recorded depth in
//! DepthNet's, or both networks on one snippet (overfitting). Each step records the
//! loss and the per-block gradient norms.

use burn::optim::GradientsParams;
use burn::tensor::{Device, Tensor};

use super::ground_truth::{DepthVariant, disparity_pyramid, first_id};
use crate::data::Batch;
use crate::error::{Error, Result};
use crate::infer::{Prediction, SnippetBatch, predict, predict_poses, refined_as_asked};
use crate::loss::LossConfig;
use crate::model::GeoNetModel;
use crate::train::{FusedAdam, block_gradient_norms, losses_of_prediction};

/// Which networks learn.
#[derive(Debug, Clone, Copy, PartialEq, Eq, serde::Serialize, serde::Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum FitTarget {
    /// DepthNet and PoseNet, as in training.
    Joint,
    /// DepthNet only; the recorded poses stand in for PoseNet.
    DepthOnly,
    /// PoseNet only; the recorded depth stands in for DepthNet.
    PoseOnly,
}

/// Options of [`fit`].
#[derive(Debug, Clone)]
pub struct FitOptions {
    /// Optimisation steps.
    pub steps: u64,
    /// Adam's learning rate.
    pub lr: f64,
    /// Which networks learn.
    pub target: FitTarget,
    /// The loss (its supervision weight is ignored: the runs are unsupervised).
    pub loss: LossConfig,
    /// Record every this many steps (and the first and last).
    pub record_every: u64,
    /// PoseNet's poses refined by the direct search, iterations per pyramid level (0 =
    /// PoseNet alone; [`crate::model::ModelConfig::pose_refine_iterations`]): trained
    /// through the refined poses with PoseNet as the student, and scored with them.
    pub pose_refine_iterations: usize,
    /// Batch norm in PoseNet ([`crate::model::ModelConfig::pose_batch_norm`]).
    pub pose_batch_norm: bool,
    /// PoseNet's encoder ([`crate::model::ModelConfig::pose_encoder`]).
    pub pose_encoder: crate::model::PoseEncoderKind,
    /// ImageNet weights imported into the fresh model ([`crate::model::import_imagenet`]).
    pub imagenet: Option<std::path::PathBuf>,
    /// The factor on PoseNet's raw output ([`crate::model::ModelConfig::pose_output_scale`]).
    pub pose_output_scale: f64,
    /// Augmentation of the training split's snippets (`train`'s `augment`, `flip`,
    /// `reverse`, `rotate_deg`: [`crate::train::TrainConfig::augmentation`]); `None`
    /// trains on them as stored. Not applied with `--snippet`.
    pub augment: Option<crate::data::Augmentation>,
    /// Adam's epsilon (`optim.epsilon`; PyTorch's 1e-8).
    pub adam_epsilon: f64,
    /// Steps of a linear learning-rate warm-up from `lr / warmup_steps` (`optim.warmup_steps`; 0 = none).
    pub warmup_steps: u64,
    /// Start from this checkpoint's weights instead of fresh ones (`init_from`; the same
    /// architecture, snippet length and size as the fit's); ImageNet weights are not
    /// imported then.
    pub init_from: Option<std::path::PathBuf>,
    /// Write the fitted model here (a checkpoint `train --set init_from=...`, `eval
    /// model` and the fit's own `init_from` read).
    pub save: Option<std::path::PathBuf>,
}

impl FitOptions {
    /// `steps` steps of `target` at lr 1e-3 with the paper's loss and model (GeoNet's
    /// PoseNet, output scale 0.01, no refinement), no augmentation, Adam's epsilon 1e-8,
    /// no warm-up, a record every tenth of the steps.
    pub fn new(target: FitTarget, steps: u64) -> Self {
        Self {
            steps,
            lr: 1e-3,
            target,
            loss: LossConfig::default(),
            record_every: (steps / 10).max(1),
            pose_refine_iterations: 0,
            pose_batch_norm: true,
            pose_encoder: Default::default(),
            imagenet: None,
            pose_output_scale: crate::model::POSE_OUTPUT_SCALE,
            augment: None,
            adam_epsilon: 1e-8,
            warmup_steps: 0,
            init_from: None,
            save: None,
        }
    }
}

/// One recorded step.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FitRecord {
    /// Step (1-based).
    pub step: u64,
    /// L_P summed over scales.
    pub photometric: f64,
    /// The objective optimised.
    pub total: f64,
    /// Gradient norms `[DepthNet encoder, DepthNet decoder, PoseNet]`.
    pub grad_norms: [f64; 3],
}

/// Trains `model` (on an autodiff `device`) for `options.steps` steps on the batches
/// `next_batch(step)` gives (step counted from 0), with Adam (beta 0.9 / 0.999, epsilon
/// `options.adam_epsilon`) at `options.lr` after the warm-up. Batches need recorded
/// poses (depth-only) or depth (pose-only).
pub fn fit(
    model: GeoNetModel,
    next_batch: &mut dyn FnMut(u64) -> Result<Batch>,
    options: &FitOptions,
    device: &Device,
) -> Result<(GeoNetModel, Vec<FitRecord>)> {
    let mut loss = options.loss.clone();
    loss.supervision_weight = 0.0;
    let mut optim = FusedAdam::new(0.9, 0.999, options.adam_epsilon as f32).init();
    let schedule = crate::train::OptimConfig { lr: options.lr, warmup_steps: options.warmup_steps, ..Default::default() };
    let mut model = model;
    let mut records = Vec::new();
    for step in 0..options.steps {
        let batch = next_batch(step)?;
        let where_ = || first_id(&batch);
        let tb = SnippetBatch::from_batch(&batch, false, device);
        let prediction = match options.target {
            FitTarget::Joint => predict(&model, &tb.frames),
            FitTarget::DepthOnly => {
                let mut p = predict_depth_only(&model, &tb.frames);
                p.src_from_ref = batch
                    .src_from_ref_tensors(false, device)
                    .ok_or_else(|| Error::invalid(where_(), "depth-only fitting needs recorded poses"))?;
                p
            }
            FitTarget::PoseOnly => {
                let (src_from_ref, pose_vecs) = predict_poses(&model, &tb.frames);
                let disps = disparity_pyramid(&batch, DepthVariant::GroundTruth, loss.num_scales, device)
                    .ok_or_else(|| Error::invalid(where_(), "pose-only fitting needs recorded depth in every frame"))?;
                refined_as_asked(&model, Prediction { disps, src_from_ref, pose_vecs, posenet_vecs: None }, &tb)
            }
        };
        let terms = losses_of_prediction(&prediction, &tb, &loss);
        let (photometric, total) = (terms.photometric.clone().into_scalar::<f64>(), terms.total.clone().into_scalar::<f64>());
        if !total.is_finite() {
            return Err(Error::Diverged { step: step + 1, message: format!("the fitting loss is {total} on [{}]", where_()) });
        }
        let grads = GradientsParams::from_grads(terms.total.backward(), &model);
        let grad_norms = block_gradient_norms(&model, &grads);
        if step == 0 || (step + 1) % options.record_every.max(1) == 0 || step + 1 == options.steps {
            records.push(FitRecord { step: step + 1, photometric, total, grad_norms });
        }
        model = optim.step(schedule.lr_at(step + 1, options.steps), model, grads);
    }
    Ok((model, records))
}

/// DepthNet's disparities with PoseNet's output left empty (filled in by the caller).
fn predict_depth_only(model: &GeoNetModel, frames: &[Tensor<4>]) -> Prediction {
    let n = frames.len();
    let disps = model.depth.forward(Tensor::cat(frames.to_vec(), 0)).into_iter().map(|d| d.chunk(n, 0)).collect();
    let [b, _, _, _] = frames[0].dims();
    Prediction { disps, src_from_ref: Vec::new(), pose_vecs: Tensor::zeros([b, n - 1, 6], &frames[0].device()), posenet_vecs: None }
}
