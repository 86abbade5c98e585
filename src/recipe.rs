//! What the demo and `experiment` share, below both: the scores each reports per model
//! (`metrics.json`), their statistics over seeds, and the settings each recipe gives
//! its training runs.

use serde_json::json;

use crate::error::{Error, Result};
use crate::eval::SnippetEvaluation;
use crate::train::{LrSchedule, TrainConfig, TrainInvocation, TrainMode, TrainOutcome, train};

/// The scores a recipe reports for one model (the `metrics.json` entries).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ModelScores {
    /// Reference-frame depth RMSE in metres, unscaled.
    pub depth_rmse: f64,
    /// Depth RMSE after per-image median scaling.
    pub depth_rmse_median_scaled: f64,
    /// Mean snippet ATE (SfMLearner), metres.
    pub pose_ate: f64,
    /// Reference-frame abs_rel after per-image median scaling.
    #[serde(default)]
    pub abs_rel_median_scaled: f64,
}

impl ModelScores {
    /// A model's scores from its evaluation (`baseline`: the constant-depth, zero-motion
    /// predictor's scores of the same evaluation instead). `context` names the data in
    /// the error when ground truth is missing.
    pub fn from_evaluation(e: &SnippetEvaluation, baseline: bool, context: &str) -> Result<Self> {
        let missing = || Error::invalid(context, "the evaluated snippets lack ground-truth depth or poses");
        let (metric, med, ate) = if baseline {
            (e.constant_metric, e.constant_median_scaled, e.zero_motion_ate)
        } else {
            (e.depth_metric, e.depth_median_scaled, e.ate_mean)
        };
        let (metric, med) = (metric.ok_or_else(missing)?, med.ok_or_else(missing)?);
        Ok(ModelScores {
            depth_rmse: metric.rmse,
            depth_rmse_median_scaled: med.rmse,
            pose_ate: ate.ok_or_else(missing)?,
            abs_rel_median_scaled: med.abs_rel,
        })
    }
}

/// Mean, minimum and maximum of one score over seeds, as `metrics.json`'s
/// `{"mean", "min", "max"}`.
pub fn spread(values: impl Iterator<Item = f64>) -> serde_json::Value {
    let v: Vec<f64> = values.collect();
    let mean = v.iter().sum::<f64>() / v.len().max(1) as f64;
    json!({"mean": mean, "min": v.iter().copied().fold(f64::INFINITY, f64::min), "max": v.iter().copied().fold(f64::NEG_INFINITY, f64::max)})
}

/// PoseNet's learning rate in a weakly supervised run from a self-supervised model, as a
/// multiple of DepthNet's (`optim.pose_lr_scale`), in the demo and `experiment`: UnSup's
/// PoseNet is refined, not retrained: at the full rate WSup's fresh Adam retrains it
/// worse.
pub const WSUP_POSE_LR_SCALE: f64 = 0.1;

/// The training settings a recipe gives each of its runs, beyond the data, the model
/// and the number of steps.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct RunSettings {
    /// Adam's learning rate.
    pub lr: f64,
    /// The smoothness weight lambda_D.
    pub smoothness_weight: f64,
    /// Loss scales (1: the finest alone).
    pub num_scales: usize,
    /// GeoNet's augmentation.
    pub augment: bool,
    /// Decay of the weights' moving average (0: off).
    pub ema_decay: f64,
    /// Whether a weakly supervised run rescales its self-supervised initial model to the
    /// recorded depth first (`init_metric_scale`).
    pub init_metric_scale: bool,
    /// PoseNet's learning rate in a weakly supervised run, a multiple of DepthNet's.
    pub wsup_pose_lr_scale: f64,
    /// The learning-rate schedule of an unsupervised run (the other runs keep the
    /// configuration's, constant by default).
    pub unsup_schedule: LrSchedule,
    /// Steps between log lines.
    pub log_every: u64,
    /// Steps between checkpoints.
    pub checkpoint_every: u64,
    /// Validations per run (at least one).
    pub validations: u64,
}

impl RunSettings {
    /// Writes these settings into `c`, a run of `mode` over `steps` steps.
    /// `init_metric_scale` is set for weakly supervised runs only where `wsup_only_scale`
    /// (the demo), on every run otherwise (`experiment`'s recipe; it acts on a weakly
    /// supervised run's initial model only).
    pub fn apply(&self, c: &mut TrainConfig, mode: TrainMode, steps: u64, wsup_only_scale: bool) {
        c.mode = mode;
        c.optim.lr = self.lr;
        c.loss.smoothness_weight = self.smoothness_weight;
        c.loss.num_scales = self.num_scales;
        c.augment = self.augment;
        c.optim.ema_decay = self.ema_decay;
        c.log_every = self.log_every;
        c.checkpoint_every = self.checkpoint_every;
        c.validate_every = (steps / self.validations.max(1)).max(1);
        c.init_metric_scale = self.init_metric_scale && (mode == TrainMode::Wsup || !wsup_only_scale);
        if mode == TrainMode::Wsup {
            c.optim.pose_lr_scale = self.wsup_pose_lr_scale;
        }
        if mode == TrainMode::Unsup {
            c.optim.schedule = self.unsup_schedule;
        }
    }
}

/// The paper's sequence as both recipes run it: `unsup` trained, then `wsup` from
/// UnSup's final model (its `init_from` set here). Each run resumes where an earlier one
/// stopped. `announce(0)` is called before UnSup, `announce(1)` before WSup (the
/// recipes' progress lines).
pub fn train_unsup_then_wsup(
    unsup: &TrainConfig,
    wsup: &TrainConfig,
    invocation: &TrainInvocation,
    announce: &dyn Fn(usize),
) -> Result<(TrainOutcome, TrainOutcome)> {
    announce(0);
    let unsup_out = train(unsup, invocation)?;
    announce(1);
    let wsup = TrainConfig { init_from: Some(unsup_out.model_path.clone()), ..wsup.clone() };
    let wsup_out = train(&wsup, invocation)?;
    Ok((unsup_out, wsup_out))
}
