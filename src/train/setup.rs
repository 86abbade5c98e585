//! A training run's set-up, step by step: the output folder, the model's configuration,
//! the datasets and loaders with the validation baselines, the initial weights (fresh,
//! `init_from` with `init_metric_scale`, ImageNet) and the state a resumed run picks up.

use std::path::Path;

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::tensor::Device;

use super::run_state::{self, RunPosition, average_path, load_latest};
use super::{FusedAdam, MetricRescale, TrainConfig, TrainInvocation, TrainMode, WeightAverage, rescale_to_recorded_depth, validation_caps};
use crate::data::{Loader, LoaderConfig, SnippetDataset};
use crate::error::{Error, Result};
use crate::eval::DepthEvalOptions;
use crate::model::{
    CheckpointMeta, GeoNetModel, ModelConfig, Precision, SeededDraws, import_imagenet, load_checkpoint, load_checkpoint_any_size,
    save_checkpoint,
};

/// Refuses an `out_dir` that holds a run unless resuming (a fresh run would overwrite an
/// earlier run's model, log and configuration), then creates it and writes
/// `config.toml`.
pub(super) fn prepare_out_dir(config: &TrainConfig, invocation: &TrainInvocation, ckpt_dir: &Path) -> Result<()> {
    let out = &config.out_dir;
    if !invocation.resume {
        let last = run_state::complete_checkpoints(ckpt_dir).last().copied();
        let model_path = out.join("model.safetensors");
        if last.is_some() || model_path.exists() {
            let what = last.map_or_else(|| model_path.display().to_string(), |s| format!("checkpoints up to step {s}"));
            return Err(Error::invalid(
                "out_dir",
                format!(
                    "{} already holds a run ({what}): resume it (train --resume), or choose another out_dir or remove that folder",
                    out.display()
                ),
            ));
        }
    }
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let config_path = out.join("config.toml");
    crate::io::write_atomic(&config_path, |w| w.write_all(config.to_toml().as_bytes()))
}

/// The networks' configuration the run starts from: the configured one, with ImageNet's
/// input normalisation where ImageNet weights are imported (or the initial model has
/// it), and the initial model's disparity heads' range.
pub(super) fn start_model_config(config: &TrainConfig) -> Result<ModelConfig> {
    let mut model_config = config.model.model_config();
    // ImageNet weights expect ImageNet-normalised input; a run initialised from such a
    // model keeps its input normalisation.
    model_config.depth.imagenet_input = config.imagenet.is_some() && model_config.depth.imagenet_weights_normalise();
    if let Some(p) = &config.init_from {
        let init = crate::model::read_checkpoint_meta(p)?.model.depth;
        model_config.depth.imagenet_input |= init.imagenet_input;
        // The disparity heads' range is the initial model's (a model rescaled by
        // `init_metric_scale` has its own).
        (model_config.depth.disp_scale, model_config.depth.min_disp) = (init.disp_scale, init.min_disp);
    }
    Ok(model_config)
}

/// The data of a run: its loaders and what validation scores against.
pub(super) struct RunData {
    /// The training split's loader.
    pub loader: Loader,
    /// The validation split's loader (in order), where there is one.
    pub val_loader: Option<Loader>,
    /// The depth range validation scores.
    pub val_caps: DepthEvalOptions,
    /// Weak supervision with a positive weight.
    pub supervised: bool,
    /// The validation lines' constant-depth baseline: the training split's mean depth,
    /// metres, where validation runs and it is known.
    pub constant_depth_m: Option<f64>,
    /// The validation lines' mean-depth-map baseline, median-scaled abs_rel.
    pub mean_map_abs_rel: Option<f64>,
}

/// Opens the training and validation splits at the model's snippet length and size,
/// refuses weak supervision without recorded depth, and scores the validation
/// baselines once.
pub(super) fn open_run_data(config: &TrainConfig, model_config: &ModelConfig) -> Result<RunData> {
    let (h, w) = (model_config.height, model_config.width);
    let n = model_config.snippet_len;
    let train_set = SnippetDataset::open(&config.data, "train", Some(n))?;
    if train_set.is_empty() {
        return Err(Error::format(config.data.join("train.txt"), "the training split is empty"));
    }
    let val_set = SnippetDataset::open(&config.data, "val", Some(n)).ok().filter(|d| !d.is_empty());
    let val_caps = validation_caps(config, &train_set);
    let supervised = config.mode == TrainMode::Wsup && config.loss.supervision_weight > 0.0;
    // Read (up to 200 snippets, once) only where used: the validation lines' constant
    // and mean-depth-map baselines, and the check that weak supervision has depth to
    // learn from.
    let (train_mean_depth_m, mean_map) = match (&val_set, supervised) {
        (Some(_), _) => crate::eval::mean_depth_and_map(&train_set, &val_caps, [h, w])?,
        (None, true) => (crate::eval::mean_gt_depth(&train_set, &val_caps)?, None),
        (None, false) => (None, None),
    };
    if supervised && train_mean_depth_m.is_none() {
        return Err(Error::format(
            config.data.join("train.txt"),
            format!(
                "weak supervision needs recorded depth, and no sampled training snippet has a depth pixel within {}-{} m \
                 (missing _depth.png strips, or maps of zeros or NaN); train with mode = \"unsup\" or prepare a recording with depth",
                val_caps.min_depth_m, val_caps.max_depth_m
            ),
        ));
    }
    // The constant-depth baseline of the validation lines knows the training split's
    // mean depth and nothing else.
    let constant_depth_m = val_set.as_ref().and(train_mean_depth_m);
    let mut loader_config = LoaderConfig::new(config.batch_size);
    loader_config.seed = config.seed;
    loader_config.augment = config.augmentation();
    loader_config.resize_to = Some((h, w));
    loader_config.rectify = config.rectify;
    let loader = Loader::new(train_set, loader_config)?;
    let val_loader = match val_set {
        Some(v) => {
            let c = LoaderConfig::in_order(config.batch_size.min(v.len()), Some((h, w)));
            Some(Loader::new(v, c)?)
        }
        None => {
            eprintln!("note: {} has no val.txt split: validation is skipped", config.data.display());
            None
        }
    };
    // The mean-depth-map baseline of the validation lines: scored once, on the snippets
    // every validation scores.
    let mean_map_abs_rel = match (&mean_map, &val_loader) {
        (Some(map), Some(vl)) => crate::eval::score_mean_map_upto(vl, map, &val_caps, config.max_val_samples)?.1.map(|m| m.abs_rel),
        _ => None,
    };
    Ok(RunData { loader, val_loader, val_caps, supervised, constant_depth_m, mean_map_abs_rel })
}

/// Refuses bf16 products where the dedicated convolution is switched off, and says what
/// bf16 training is today.
pub(super) fn check_precision(config: &TrainConfig) -> Result<()> {
    if config.precision == Precision::Bf16 {
        if !crate::model::bf16_products_supported() {
            return Err(Error::invalid(
                "precision",
                "bf16 needs the dedicated convolution, which INDOOR_GEONET_GENERIC_KERNELS or INDOOR_GEONET_BURN_CONV switches off",
            ));
        }
        eprintln!(
            "note: precision bf16: the convolutions' products use bf16-rounded operands on the f32 kernels (the \
             numerics of bf16 training; no AMX training kernels yet, so not faster than f32)"
        );
    }
    Ok(())
}

/// The run's initial weights on `device` (seeded): fresh, or `init_from`'s (rescaled to
/// the recorded depth first where `init_metric_scale` asks, written to
/// `init_metric_scale.safetensors`; a resumed run keeps the heads of its own
/// checkpoints), or fresh with ImageNet's encoder weights imported. `model_config`
/// becomes the initial model's. Returns the model, the lock on its random draws (to be
/// finished after the first step) and the rescale applied.
pub(super) fn initial_model(
    config: &TrainConfig,
    invocation: &TrainInvocation,
    ckpt_dir: &Path,
    model_config: &mut ModelConfig,
    data: &RunData,
    device: &Device,
    scoring: &Device,
) -> Result<(GeoNetModel, SeededDraws, Option<MetricRescale>)> {
    let (h, w) = (model_config.height, model_config.width);
    let (mut model, mut draws) = model_config.init_seeded(device, config.seed);
    let mut rescaled_init = None;
    if let Some(path) = &config.init_from {
        let mut init = path.clone();
        // A resumed run keeps the heads its own checkpoints were written with (the
        // rescale below is not recomputed, so a changed `init_from` cannot slip in).
        let resumed = match run_state::complete_checkpoints(ckpt_dir).last() {
            Some(&step) if invocation.resume => {
                Some(crate::model::read_checkpoint_meta(&run_state::checkpoint_paths(ckpt_dir, step)[0])?.model)
            }
            _ => None,
        };
        if let Some(c) = resumed {
            // The weights come from the run's checkpoint below.
            if c != *model_config {
                *model_config = c;
                // The discarded model drew nothing; release its lock before the new
                // one takes it (the assignment would take it first and deadlock).
                drop(draws);
                (model, draws) = model_config.init_seeded(device, config.seed);
            }
        } else {
            if config.init_metric_scale && data.supervised {
                let (m, _) = load_checkpoint_any_size(path, scoring, model_config)?;
                match rescale_to_recorded_depth(&m, model_config, data.loader.dataset(), (h, w), &data.val_caps, scoring)? {
                    Some((m, c, r)) => {
                        init = config.out_dir.join("init_metric_scale.safetensors");
                        save_checkpoint(&init, &m, &CheckpointMeta::new(c.clone(), "init-metric-scale", 0))?;
                        eprintln!(
                            "init_metric_scale: depth and translations of {} multiplied by {:.3} (median over {} frames)",
                            path.display(),
                            r.scale,
                            r.frames
                        );
                        *model_config = c;
                        rescaled_init = Some(r);
                    }
                    None => {
                        eprintln!("warning: init_metric_scale: no sampled training frame has recorded depth; the model is not rescaled")
                    }
                }
            }
            // The initial model may have been trained at another input size.
            model = load_checkpoint_any_size(&init, device, model_config)?.0;
            eprintln!("initialised from {}", path.display());
        }
    }
    if config.init_metric_scale && config.init_from.is_some() && !data.supervised {
        eprintln!("note: init_metric_scale rescales the initial model of a weakly supervised run only; it does nothing here");
    }
    if let (Some(path), Some(init)) = (&config.imagenet, &config.init_from) {
        eprintln!(
            "note: imagenet {} not imported: the run starts from {} (init_from), whose weights it keeps",
            path.display(),
            init.display()
        );
    } else if let Some(path) = &config.imagenet {
        for line in import_imagenet(&mut model, path)? {
            eprintln!("imported {}: {line}", path.display());
        }
    }
    Ok((model, draws, rescaled_init))
}

/// The model, optimiser, position and weight average the loop starts from: `model` with
/// a fresh Adam at step 0, or where resuming the latest complete checkpoint's (stale
/// temporaries removed; the saved average, or one restarted from the step's weights).
pub(super) fn resume(
    config: &TrainConfig,
    invocation: &TrainInvocation,
    ckpt_dir: &Path,
    mut model: GeoNetModel,
    model_config: &ModelConfig,
    scoring: &Device,
) -> Result<(GeoNetModel, ModuleOptimizer, RunPosition, Option<WeightAverage>)> {
    let mut optim = FusedAdam::new(config.optim.beta1 as f32, config.optim.beta2 as f32, config.optim.epsilon as f32).init();
    let mut position = RunPosition { step: 0, epoch: 0, batch_in_epoch: 0, best_score: None };
    if invocation.resume {
        for dir in [config.out_dir.as_path(), ckpt_dir] {
            crate::io::remove_stale_temporaries(dir);
        }
        match load_latest(ckpt_dir, model.clone(), optim.clone())? {
            Some((m, o, p)) => {
                eprintln!("resuming from step {} (epoch {}, batch {})", p.step, p.epoch + 1, p.batch_in_epoch);
                (model, optim, position) = (m, o, p);
            }
            None => eprintln!("note: no checkpoint in {} to resume from: starting at step 0", ckpt_dir.display()),
        }
    }
    let average = if config.optim.ema_decay > 0.0 {
        let saved = average_path(ckpt_dir, position.step);
        let start = if position.step > 0 && saved.exists() {
            load_checkpoint(&saved, scoring, Some(model_config))?.0
        } else {
            if position.step > 0 {
                eprintln!("warning: {} is missing: the weight average restarts from the step-{} weights", saved.display(), position.step);
            }
            model.valid()
        };
        Some(WeightAverage::new(config.optim.ema_decay, start, position.step))
    } else {
        None
    };
    Ok((model, optim, position, average))
}
