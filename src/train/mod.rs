//! Training DepthNet and PoseNet jointly through rigid view synthesis, with or without
//! weak depth supervision (SPEC "Training defaults").
//!
//! A run directory holds `config.toml` (the full configuration, written before step 1),
//! `log.jsonl` (every logged step and validation), `loss.{png,svg}` and
//! `validation.{png,svg}` (the curves, refreshed at each validation and at the end),
//! `checkpoints/` (resumable checkpoints, see [`run_state`]), `best.safetensors` (best
//! validation score) and `model.safetensors` (the final model).

mod adam;
mod config;
mod ema;
mod log;
mod metric_scale;
mod multi_device;
mod plots;
pub mod run_state;
mod setup;
mod step;
mod validate;

pub use adam::FusedAdam;
pub use config::{LearningRates, LrSchedule, ModelOptions, OptimConfig, TrainConfig, TrainMode};
pub use ema::WeightAverage;
pub use log::RunLog;
pub use metric_scale::{MetricRescale, rescale_to_recorded_depth};
pub use multi_device::{multi_device_step, split_batch};
pub use plots::write_run_plots;
use setup::RunData;
pub use step::{batch_losses, block_gradient_norms, gradient_sq_norm, intrinsics_at_scale, losses_of_prediction};
pub use validate::{Validation, validate};

use std::path::PathBuf;
use std::time::Instant;

use burn::module::Module;
use burn::optim::GradientsParams;
use burn::tensor::Tensor;
use serde_json::json;

use crate::data::SnippetDataset;
use crate::error::{Error, Result};
use crate::infer::SnippetBatch;
use crate::model::{CheckpointMeta, GeoNetModel, Precision, save_checkpoint};
use run_state::{prune, save_run_checkpoint};

/// What a finished run left behind.
#[derive(Debug, Clone)]
pub struct TrainOutcome {
    /// The final model, `<out_dir>/model.safetensors`.
    pub model_path: PathBuf,
    /// The best model by validation score, when validation ran.
    pub best_path: Option<PathBuf>,
    /// Steps taken in total (including those before a resume).
    pub steps: u64,
    /// The last validation.
    pub last_validation: Option<Validation>,
}

impl TrainOutcome {
    /// The model the demo and `experiment` score: for `Wsup` (and the supervised-only
    /// ablation, trained as `Wsup`) the best by validation depth RMSE, which uses the
    /// recorded depth such a run trains on anyway; for `Unsup` the final model. The
    /// validation photometric error, `best.safetensors`' criterion for `Unsup`, is a poor
    /// selector with augmentation: on the demo (3 seeds) the final models scored a
    /// median-scaled abs_rel of 0.246 / 0.292 / 0.262 on the held-out corridors, the
    /// photometric "best" ones 0.263 / 0.389 / 0.262.
    pub fn reported_model(&self, mode: TrainMode) -> PathBuf {
        match (mode, &self.best_path) {
            (TrainMode::Wsup, Some(best)) => best.clone(),
            _ => self.model_path.clone(),
        }
    }
}

/// Redraws the run's plots; a failure is a warning (the run and its checkpoints matter
/// more than its pictures).
fn plot_or_warn(run: &std::path::Path, log_y: bool) {
    if let Err(e) = write_run_plots(run, log_y) {
        eprintln!("warning: the run's plots were not drawn: {e}");
    }
}

/// Options of one invocation that are not part of the run's configuration.
#[derive(Debug, Clone, Default)]
pub struct TrainInvocation {
    /// Continue from the newest complete checkpoint in `<out_dir>/checkpoints`.
    pub resume: bool,
    /// Draw a progress bar on standard error.
    pub progress: bool,
}

/// The logged values of one step.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct StepValues {
    /// total, photometric, smoothness, consistency, supervision.
    pub terms: [f64; 5],
    /// L2 norm of all parameter gradients.
    pub grad_norm: f64,
    /// L2 norms of the DepthNet encoder's, the DepthNet decoder's and PoseNet's
    /// gradients ([`block_gradient_norms`]).
    pub block_grad_norms: [f64; 3],
}

/// Names of [`StepValues::terms`].
pub const TERM_NAMES: [&str; 5] = ["total", "photometric", "smoothness", "consistency", "supervision"];

/// One optimisation step: losses, backward, a finiteness check of every term and
/// gradient, then Adam. On a non-finite value the step stops with
/// [`Error::Diverged`] naming the term (or the gradient) and `batch_ids`, before the
/// weights change (the model is consumed either way; a run then ends).
pub fn optimisation_step(
    model: crate::model::GeoNetModel,
    optim: &mut burn::optim::ModuleOptimizer,
    batch: &SnippetBatch,
    loss: &crate::loss::LossConfig,
    lr: LearningRates,
    step: u64,
    batch_ids: &str,
) -> Result<(crate::model::GeoNetModel, StepValues)> {
    let terms = batch_losses(&model, batch, loss);
    let values = term_values(&terms);
    check_terms(&values, step, batch_ids)?;
    let mut raw = terms.total.backward();
    // Each network's gradients on their own, so that each can take its own rate (Adam's
    // moments are per parameter either way).
    let pose_grads = GradientsParams::from_module(&mut raw, &model.pose);
    let depth_grads = GradientsParams::from_module(&mut raw, &model.depth);
    apply_gradients(model, optim, (depth_grads, pose_grads), lr, values, step, batch_ids)
}

/// A step's five loss terms read back, in [`TERM_NAMES`]' order.
fn term_values(terms: &crate::loss::LossTerms) -> [f64; 5] {
    let all = [&terms.total, &terms.photometric, &terms.smoothness, &terms.consistency, &terms.supervision];
    let values: Vec<f64> = Tensor::cat(all.map(|t| t.clone()).to_vec(), 0).into_data().try_into_vec_as::<f64>().expect("float data");
    values.try_into().expect("5 terms")
}

/// [`Error::Diverged`] naming the first non-finite term (the total only when no single
/// term is) of step `step` on batch `batch_ids`.
fn check_terms(values: &[f64; 5], step: u64, batch_ids: &str) -> Result<()> {
    match (1..5).chain([0]).find(|&i| !values[i].is_finite()) {
        Some(bad) => Err(Error::Diverged {
            step,
            message: format!("the {} loss is {} on batch [{batch_ids}]; weights left as they were", TERM_NAMES[bad], values[bad]),
        }),
        None => Ok(()),
    }
}

/// The end of every step: the gradient norms (DepthNet's encoder and decoder, PoseNet),
/// [`Error::Diverged`] where one is non-finite, then Adam on each network at its rate.
fn apply_gradients(
    model: GeoNetModel,
    optim: &mut burn::optim::ModuleOptimizer,
    (depth_grads, pose_grads): (GradientsParams, GradientsParams),
    lr: LearningRates,
    terms: [f64; 5],
    step: u64,
    batch_ids: &str,
) -> Result<(GeoNetModel, StepValues)> {
    let [encoder, decoder, _] = block_gradient_norms(&model, &depth_grads);
    let blocks = [encoder, decoder, gradient_sq_norm(&model.pose, &pose_grads).sqrt()];
    let grad_sq: f64 = blocks.iter().map(|g| g * g).sum();
    if !grad_sq.is_finite() {
        return Err(Error::Diverged {
            step,
            message: format!("a gradient is non-finite on batch [{batch_ids}]; weights left as they were"),
        });
    }
    let model = optim.step(lr.depth, model, depth_grads);
    let model = if lr.pose > 0.0 { optim.step(lr.pose, model, pose_grads) } else { model };
    Ok((model, StepValues { terms, grad_norm: grad_sq.sqrt(), block_grad_norms: blocks }))
}

/// The depth range validation scores: `val_max_depth_m`, else the dataset's recorded
/// range, else the indoor 10 m; from 0.1 m, without median scaling (the scorer adds it).
pub fn validation_caps(config: &TrainConfig, train_set: &SnippetDataset) -> crate::eval::DepthEvalOptions {
    let recorded = train_set.meta().map(|m| m.max_depth_m);
    let max_depth_m = config.val_max_depth_m.or(recorded).unwrap_or(crate::data::INDOOR_MAX_DEPTH_M);
    crate::eval::DepthEvalOptions { max_depth_m, ..Default::default() }
}

/// Runs (or resumes) a training run.
pub fn train(config: &TrainConfig, invocation: &TrainInvocation) -> Result<TrainOutcome> {
    config.validate()?;
    if config.threads > 0 {
        // Fails only when the global pool already exists (e.g. a second run in-process).
        let _ = rayon::ThreadPoolBuilder::new().num_threads(config.threads).build_global();
    }
    let out = &config.out_dir;
    let ckpt_dir = out.join("checkpoints");
    setup::prepare_out_dir(config, invocation, &ckpt_dir)?;
    let mut model_config = setup::start_model_config(config)?;
    let data = setup::open_run_data(config, &model_config)?;
    let RunData { loader, val_loader, val_caps, constant_depth_m, mean_map_abs_rel, .. } = &data;
    let specs = config.training_devices();
    // A device of `devices` that cannot be opened is named as one of `devices`.
    let open = |spec: crate::device::DeviceSpec| {
        spec.open().map_err(|e| match e {
            Error::Invalid { message, .. } if !config.devices.is_empty() => Error::Invalid { field: "devices".into(), message },
            other => other,
        })
    };
    let (device, device_name) = open(specs[0])?;
    let (scoring, device) = (device.clone(), device.autodiff());
    if invocation.progress || !specs[0].is_cpu() || specs.len() > 1 {
        eprintln!("device: {device_name}");
    }
    // The other devices of data-parallel training, each opened (and named) up front.
    let mut devices = vec![device.clone()];
    for spec in &specs[1..] {
        let (d, name) = open(*spec)?;
        eprintln!("device: {name}");
        devices.push(d.autodiff());
    }
    setup::check_precision(config)?;
    let (model, draws, rescaled_init) = setup::initial_model(config, invocation, &ckpt_dir, &mut model_config, &data, &device, &scoring)?;
    let (mut model, mut optim, mut position, mut average) = setup::resume(config, invocation, &ckpt_dir, model, &model_config, &scoring)?;
    let mut draws = Some(draws);

    let per_epoch = loader.batches_per_epoch() as u64;
    let total_steps = if config.max_steps > 0 { config.max_steps } else { per_epoch * config.epochs as u64 };
    let loss_config = config.effective_loss();
    let mut log = RunLog::open(&out.join("log.jsonl"))?;
    if let Some(r) = &rescaled_init {
        log.write(&json!({"kind": "init_metric_scale", "scale": r.scale, "frames": r.frames}))?;
    }
    let bar = invocation.progress.then(|| {
        let bar = indicatif::ProgressBar::new(total_steps);
        bar.set_style(
            indicatif::ProgressStyle::with_template("{spinner} [{elapsed_precise}] {bar:30} step {pos}/{len} eta {eta} {msg}")
                .expect("progress template"),
        );
        bar.set_position(position.step);
        bar
    });
    let meta = |step: u64| CheckpointMeta::new(model_config.clone(), config.mode.name(), step);
    let mut last_validation = None;
    let mut best_path = out.join("best.safetensors").exists().then(|| out.join("best.safetensors"));
    let started = Instant::now();
    let mut samples_since = 0usize;
    let mut since = Instant::now();

    'epochs: while position.step < total_steps {
        let epoch = position.epoch;
        let skip = position.batch_in_epoch;
        for (k, batch) in loader.epoch(epoch).enumerate().skip(skip) {
            let batch = batch?;
            let tb = SnippetBatch::from_batch(&batch, config.mode == TrainMode::Wsup, &device);
            let ids = batch.ids.iter().map(|(s, i)| format!("{s}/{i}")).collect::<Vec<_>>().join(", ");
            let rates = config.optim.rates_at(position.step + 1, total_steps);
            let mut part_sizes = Vec::new();
            let (next, values) = if devices.len() > 1 {
                let parts = split_batch(batch.batch_size, devices.len())?;
                part_sizes = parts.iter().map(|r| r.len()).collect();
                let shares: Vec<f64> = parts.iter().map(|r| r.len() as f64 / batch.batch_size as f64).collect();
                let split: Vec<SnippetBatch> = parts.iter().zip(&devices).map(|(r, d)| tb.part(r.clone(), d)).collect();
                multi_device_step(model, &mut optim, &split, &devices, &shares, &loss_config, rates, position.step + 1, &ids)?
            } else {
                crate::model::with_bf16_products(config.precision == Precision::Bf16, || {
                    optimisation_step(model, &mut optim, &tb, &loss_config, rates, position.step + 1, &ids)
                })?
            };
            model = next;
            if let Some(draws) = draws.take() {
                // The first step drew the fresh model's weights from its seed.
                draws.finish(&model);
            }
            if let Some(a) = average.as_mut() {
                // The inference copy: it carries the batch-norm running statistics as
                // validation sees them (visiting the training model reads them otherwise
                // and changed the demo's results).
                a.update(&model.valid());
            }
            let grad_norm = values.grad_norm;
            let block_norms = values.block_grad_norms;
            let values = values.terms;
            position.step += 1;
            position.batch_in_epoch = k + 1;
            samples_since += batch.batch_size;

            if position.step.is_multiple_of(config.log_every) || position.step == total_steps {
                let rate = samples_since as f64 / since.elapsed().as_secs_f64().max(1e-9);
                let mut line = json!({
                    "kind": "train", "step": position.step, "epoch": epoch + 1,
                    "lr": config.optim.lr_at(position.step, total_steps),
                    "total": values[0], "photometric": values[1], "smoothness": values[2],
                    "consistency": values[3], "supervision": values[4],
                    "grad_norm": grad_norm, "grad_norm_depth_encoder": block_norms[0],
                    "grad_norm_depth_decoder": block_norms[1], "grad_norm_pose": block_norms[2],
                    "samples_per_s": rate,
                    "elapsed_s": started.elapsed().as_secs_f64(),
                });
                if !part_sizes.is_empty() {
                    // Data-parallel: the samples of this step's batch on each device.
                    line["device_parts"] = json!(part_sizes);
                }
                log.write(&line)?;
                if let Some(bar) = &bar {
                    bar.set_message(format!(
                        "epoch {} loss {:.4} (P {:.4} D {:.4} C {:.4} W {:.4}) {:.2} samples/s",
                        epoch + 1,
                        values[0],
                        values[1],
                        values[2],
                        values[3],
                        values[4],
                        rate
                    ));
                }
                samples_since = 0;
                since = Instant::now();
            }
            if let Some(bar) = &bar {
                bar.set_position(position.step);
            }
            let end_of_epoch = k + 1 == per_epoch as usize;
            let validate_now = match config.validate_every {
                0 => end_of_epoch,
                every => position.step.is_multiple_of(every),
            } || position.step == total_steps;
            if validate_now && let Some(vl) = val_loader {
                let scored = reported_weights(&model, average.as_ref());
                let mut v = validate(&scored, vl, &loss_config, &scoring, config.max_val_samples, *constant_depth_m, val_caps)?;
                v.mean_map_abs_rel_median_scaled = *mean_map_abs_rel;
                match &bar {
                    Some(bar) => bar.println(v.line(position.step)),
                    None => eprintln!("{}", v.line(position.step)),
                }
                log.write(&json!({"kind": "validation", "step": position.step, "epoch": epoch + 1, "validation": v}))?;
                plot_or_warn(out, config.loss_plot_log_y);
                if position.best_score.is_none_or(|b| v.score(config.mode) < b) {
                    position.best_score = Some(v.score(config.mode));
                    let p = out.join("best.safetensors");
                    save_checkpoint(&p, &scored, &meta(position.step))?;
                    best_path = Some(p);
                }
                last_validation = Some(v);
            }
            if end_of_epoch {
                position.epoch += 1;
                position.batch_in_epoch = 0;
            }
            // A stop request (`crate::stop`) is read once per step: the step that sees it
            // writes its checkpoint, then the run ends.
            let stop = crate::stop::stop_requested();
            if position.step.is_multiple_of(config.checkpoint_every) || position.step == total_steps || stop {
                save_run_checkpoint(
                    &ckpt_dir,
                    &model,
                    &optim,
                    average.as_ref().map(WeightAverage::model).as_ref(),
                    &meta(position.step),
                    &position,
                )?;
                prune(&ckpt_dir, config.keep_last.max(1));
            }
            if position.step >= total_steps {
                break 'epochs;
            }
            if stop {
                if let Some(bar) = &bar {
                    bar.abandon();
                }
                return Err(Error::Interrupted {
                    message: format!(
                        "training stopped after step {} of {total_steps}, checkpoint in {}; run it again with `--resume` (Python: `resume=True`) to go on",
                        position.step,
                        ckpt_dir.display()
                    ),
                });
            }
        }
        if position.batch_in_epoch != 0 {
            // The loader's epoch ended early (incomplete last batch dropped).
            position.epoch += 1;
            position.batch_in_epoch = 0;
        }
    }
    if let Some(bar) = bar {
        bar.finish();
    }
    let model_path = out.join("model.safetensors");
    save_checkpoint(&model_path, &reported_weights(&model, average.as_ref()), &meta(position.step))?;
    plot_or_warn(out, config.loss_plot_log_y);
    Ok(TrainOutcome { model_path, best_path, steps: position.step, last_validation })
}

/// The weights a run validates and writes: the average when it keeps one, else its own.
fn reported_weights(model: &GeoNetModel, average: Option<&WeightAverage>) -> GeoNetModel {
    average.map(WeightAverage::model).unwrap_or_else(|| model.valid())
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::Intrinsics;
    use burn::tensor::Device;

    use crate::test_util::{max_abs_diff, parameter_values as parameters};

    #[test]
    fn each_network_moves_by_its_own_learning_rate() {
        // Adam's first step moves every parameter with a gradient by lr * g / (|g| + eps):
        // by its network's rate, up to eps, whatever the gradient's size.
        let device = Device::flex().autodiff();
        let config = crate::model::tiny_test_model(32, 32);
        let frames: Vec<f32> = (0..3 * 3 * 32 * 32).map(|i| ((i * 7919) % 251) as f32 / 250.0).collect();
        let k = [Intrinsics::new(30.0, 30.0, 15.5, 15.5)];
        let batch = SnippetBatch::from_host(&frames, [1, 3, 3, 32, 32], &k, None, &device);
        let loss = crate::loss::LossConfig::default();
        for pose_lr in [1e-4, 0.0] {
            let model = config.init(&device);
            let (depth0, pose0) = (parameters(&model.depth), parameters(&model.pose));
            let mut optim = FusedAdam::new(0.9, 0.999, 1e-8).init();
            let (model, _) =
                optimisation_step(model, &mut optim, &batch, &loss, LearningRates { depth: 1e-3, pose: pose_lr }, 1, "x").unwrap();
            let (depth_moved, pose_moved) =
                (max_abs_diff(&depth0, &parameters(&model.depth)), max_abs_diff(&pose0, &parameters(&model.pose)));
            assert!((depth_moved - 1e-3).abs() < 1e-5, "DepthNet moved by {depth_moved}");
            assert!((pose_moved - pose_lr).abs() < 1e-6, "PoseNet moved by {pose_moved} at rate {pose_lr}");
        }
    }

    #[test]
    fn reported_model_is_the_final_unsup_and_the_best_wsup() {
        let o = TrainOutcome {
            model_path: "run/model.safetensors".into(),
            best_path: Some("run/best.safetensors".into()),
            steps: 10,
            last_validation: None,
        };
        assert_eq!(o.reported_model(TrainMode::Unsup), PathBuf::from("run/model.safetensors"));
        assert_eq!(o.reported_model(TrainMode::Wsup), PathBuf::from("run/best.safetensors"));
        let unvalidated = TrainOutcome { best_path: None, ..o };
        assert_eq!(unvalidated.reported_model(TrainMode::Wsup), PathBuf::from("run/model.safetensors"));
    }

    #[test]
    fn a_non_finite_loss_stops_the_step_and_names_the_term() {
        let device = Device::flex().autodiff();
        let config = crate::model::tiny_test_model(32, 32);
        let model = config.init(&device);
        let mut optim = FusedAdam::new(0.9, 0.999, 1e-8).init();
        let mut frames = vec![0.1f32; 3 * 3 * 32 * 32];
        frames[5] = f32::NAN;
        let k = [Intrinsics::new(30.0, 30.0, 15.5, 15.5)];
        let batch = SnippetBatch::from_host(&frames, [1, 3, 3, 32, 32], &k, None, &device);
        let err = optimisation_step(
            model,
            &mut optim,
            &batch,
            &crate::loss::LossConfig::default(),
            LearningRates::uniform(1e-3),
            7,
            "seq/000001",
        )
        .unwrap_err()
        .to_string();
        assert!(err.contains("step 7") && err.contains("photometric") && err.contains("seq/000001"), "{err}");
        // A clean batch steps normally.
        let model = config.init(&device);
        let batch = SnippetBatch::from_host(&vec![0.1f32; 3 * 3 * 32 * 32], [1, 3, 3, 32, 32], &k, None, &device);
        let (_, values) =
            optimisation_step(model, &mut optim, &batch, &crate::loss::LossConfig::default(), LearningRates::uniform(1e-3), 1, "x")
                .unwrap();
        assert!(values.terms.iter().all(|v| v.is_finite()));
    }
}
