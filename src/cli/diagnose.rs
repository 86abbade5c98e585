//! `indoor-geonet diagnose`: why self-supervision does or does not teach depth.

use std::path::PathBuf;

use crate::diagnose::{FitData, FitOptions, FitTarget, dataset_landscape, pose_search_check, rotation_check, run_fit};
use crate::error::Result;
use crate::model::EncoderKind;
use crate::train::TrainConfig;

/// Arguments of `indoor-geonet diagnose`.
#[derive(Debug, clap::Args)]
pub struct DiagnoseArgs {
    /// Which diagnostic.
    #[command(subcommand)]
    pub what: DiagnoseWhat,
}

/// Options every diagnostic shares.
#[derive(Debug, clap::Args)]
pub struct CommonArgs {
    /// A prepared snippet dataset with recorded depth and poses (`indoor-geonet prepare`).
    #[arg(long)]
    pub data: PathBuf,
    /// Loss options as in `train`'s configuration, e.g. `--set loss.smoothness_normalised=true`
    /// (repeatable; only `loss.*` keys matter here, and for `fit` also
    /// `model.pose_batch_norm`, `model.pose_encoder`, `model.pose_output_scale`,
    /// `imagenet`, `init_from`, `optim.epsilon`, `optim.warmup_steps`, `augment`, `flip`,
    /// `reverse` and `rotate_deg`).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Also write the result as JSON to this file.
    #[arg(long)]
    pub json: Option<PathBuf>,
}

/// `diagnose` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum DiagnoseWhat {
    /// The unsupervised objective with the recorded poses, at the recorded depth and at
    /// a constant, wrongly scaled and blurred depth, and with no warp: if the recorded
    /// depth does not score clearly lowest, nothing can learn depth from these frames.
    Landscape {
        /// Shared options.
        #[command(flatten)]
        common: CommonArgs,
        /// Split to score.
        #[arg(long, default_value = "train")]
        split: String,
        /// Snippets scored (0 = all).
        #[arg(long, default_value_t = 32)]
        snippets: usize,
    },
    /// A short fit of a fresh model: both networks (`joint`), DepthNet with the recorded
    /// poses (`depth-only`) or PoseNet with the recorded depth (`pose-only`), on one
    /// snippet (`--snippet`, overfitting) or on the training split; prints the loss and
    /// the per-block gradient norms, then depth and pose scores beside the constant-depth
    /// and zero-motion baselines.
    Fit {
        /// Shared options.
        #[command(flatten)]
        common: CommonArgs,
        /// Which networks learn.
        #[arg(long, value_enum, default_value = "joint")]
        target: FitTarget,
        /// Overfit the training split's snippet of this index instead of training on
        /// the whole split.
        #[arg(long)]
        snippet: Option<usize>,
        /// Optimisation steps.
        #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
        steps: u64,
        /// Adam's learning rate.
        #[arg(long, default_value_t = 1e-3)]
        lr: f64,
        /// Batch size on the training split.
        #[arg(long, default_value_t = 4)]
        batch_size: usize,
        /// DepthNet encoder.
        #[arg(long, default_value = "tiny")]
        encoder: EncoderKind,
        /// Seed of the weights and the data order.
        #[arg(long, default_value_t = 0)]
        seed: u64,
        /// Refine PoseNet's poses by the direct photometric search through the depth,
        /// this many iterations per pyramid level (0 = PoseNet alone); the default is
        /// training's (`model.pose_refine_iterations`).
        #[arg(long, default_value_t = crate::train::ModelOptions::default().pose_refine_iterations)]
        pose_refine: usize,
        /// Write the fitted model to this checkpoint (e.g. a PoseNet fitted on other data,
        /// to start another fit from with `--set init_from=FILE`).
        #[arg(long, value_name = "FILE")]
        save: Option<PathBuf>,
    },
    /// Does the photometric objective carry the cameras' motion, with no network in the
    /// way: each neighbour's 6 pose parameters searched directly (from zero motion,
    /// coarse to fine, Levenberg-Marquardt on the image gradients) through the recorded
    /// depth, scored like a model's poses beside zero motion, no warp and the recorded
    /// poses.
    PoseSearch {
        /// A prepared snippet dataset with recorded depth and poses.
        #[arg(long)]
        data: PathBuf,
        /// Split to score.
        #[arg(long, default_value = "val")]
        split: String,
        /// Snippets scored (0 = all).
        #[arg(long, default_value_t = 0)]
        snippets: usize,
        /// Iterations per pyramid level.
        #[arg(long, default_value_t = crate::geometry::PoseSearch::default().iterations as u64, value_parser = clap::value_parser!(u64).range(1..))]
        iterations: u64,
        /// Smallest pyramid level's width, pixels.
        #[arg(long, default_value_t = crate::geometry::PoseSearch::default().min_width)]
        min_width: usize,
        /// Also write the result as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
    /// How well the images alone give the cameras' turns: the rotation-only alignment
    /// that weak rectification (`rectify = "estimated"`) uses, against the recorded
    /// rotations, beside zero motion (how much the cameras turn).
    Rotation {
        /// A prepared snippet dataset with recorded poses.
        #[arg(long)]
        data: PathBuf,
        /// Split to score.
        #[arg(long, default_value = "train")]
        split: String,
        /// Snippets scored (0 = all).
        #[arg(long, default_value_t = 0)]
        snippets: usize,
        /// Also write the result as JSON to this file.
        #[arg(long)]
        json: Option<PathBuf>,
    },
}

fn loss_config(overrides: &[String]) -> Result<crate::loss::LossConfig> {
    Ok(TrainConfig::load(None, overrides)?.loss)
}

fn write_json<T: serde::Serialize>(path: &Option<PathBuf>, value: &T) -> Result<()> {
    if let Some(p) = path {
        crate::io::write_atomic(p, |w| w.write_all(serde_json::to_string_pretty(value).expect("serialises").as_bytes()))?;
    }
    Ok(())
}

/// Runs `indoor-geonet diagnose`.
pub fn run(args: &DiagnoseArgs) -> Result<()> {
    let (data, json) = match &args.what {
        DiagnoseWhat::Landscape { common, .. } | DiagnoseWhat::Fit { common, .. } => (&common.data, &common.json),
        DiagnoseWhat::Rotation { data, json, .. } | DiagnoseWhat::PoseSearch { data, json, .. } => (data, json),
    };
    if let Some(json) = json {
        crate::io::refuse_overwriting_inside(("--json", json), ("--data", data), &crate::data::DATASET_FILES)?;
    }
    match &args.what {
        DiagnoseWhat::Landscape { common, split, snippets } => {
            let loss = loss_config(&common.overrides)?;
            let landscape = dataset_landscape(&common.data, split, &loss, *snippets, &burn::tensor::Device::flex())?;
            print!("{}", landscape.table());
            write_json(&common.json, &landscape)
        }
        DiagnoseWhat::Fit { common, target, snippet, steps, lr, batch_size, encoder, seed, pose_refine, save } => {
            let train_config = TrainConfig::load(None, &common.overrides)?;
            let options = FitOptions {
                steps: *steps,
                lr: *lr,
                target: *target,
                pose_batch_norm: train_config.model.pose_batch_norm,
                pose_encoder: train_config.model.pose_encoder,
                imagenet: train_config.imagenet.clone(),
                pose_output_scale: train_config.model.pose_output_scale,
                augment: train_config.augmentation(),
                adam_epsilon: train_config.optim.epsilon,
                warmup_steps: train_config.optim.warmup_steps,
                loss: train_config.loss,
                record_every: (steps / 10).max(1),
                pose_refine_iterations: *pose_refine,
                init_from: train_config.init_from.clone(),
                save: save.clone(),
            };
            let what = match snippet {
                Some(i) => FitData::OneSnippet(*i),
                None => FitData::TrainSplit(*batch_size),
            };
            let report = run_fit(&common.data, *encoder, &what, &options, *seed)?;
            print!("{}", report.summary());
            write_json(&common.json, &report)
        }
        DiagnoseWhat::PoseSearch { data, split, snippets, iterations, min_width, json } => {
            let search = crate::geometry::PoseSearch { iterations: *iterations as usize, min_width: *min_width, ..Default::default() };
            let check = pose_search_check(data, split, *snippets, &search)?;
            print!("{}", check.summary());
            write_json(json, &check)
        }
        DiagnoseWhat::Rotation { data, split, snippets, json } => {
            let check = rotation_check(data, split, *snippets)?;
            print!("{}", check.summary());
            write_json(json, &check)
        }
    }
}
