//! `indoor-geonet experiment`: the recommended CPU recipe on a user's recordings.

use std::path::PathBuf;

use super::shared::SnippetArgs;
use crate::data::FrameRange;
use crate::error::Result;
use crate::experiment::{ExperimentInputs, ExperimentRecipe, run_on_recordings};
use crate::model::EncoderKind;

/// `--snippet-len`'s default in `experiment`: [`ExperimentRecipe`]'s (checked by a test).
const RECIPE_SNIPPET_LEN: &str = "3";

/// Arguments of `indoor-geonet experiment`: the snippet options are `prepare`'s, with
/// the recipe's defaults (3-frame snippets, the stride measured on the recordings).
#[derive(Debug, clap::Args)]
#[command(
    mut_arg("snippet_len", |a| a.default_value(RECIPE_SNIPPET_LEN)),
    mut_arg("stride", |a| a.default_value("auto").help(
        "Source frames between snippet frames, or `auto`: the fewest frames at which the training recordings' camera travel \
         moves the image by --target-parallax pixels at --width (measured from their poses and depth; 10 where they have none)"
    ))
)]
pub struct ExperimentArgs {
    /// The training recording(s): any folder `prepare` reads (TUM, 7-Scenes, ...).
    #[arg(long, required = true)]
    pub train: Vec<PathBuf>,
    /// The test recording(s); may be the training folder with other `--test-frames`.
    #[arg(long, required = true)]
    pub test: Vec<PathBuf>,
    /// Output folder: prepared snippets, runs, recipe.toml, report.md, metrics.json.
    #[arg(long)]
    pub out: PathBuf,
    /// Frame positions of the training recordings to use, `START:END` (see `prepare --frames`).
    #[arg(long, value_name = "START:END")]
    pub train_frames: Option<FrameRange>,
    /// Frame positions of the test recordings to use, `START:END`.
    #[arg(long, value_name = "START:END")]
    pub test_frames: Option<FrameRange>,
    /// How the recordings are cut into snippets.
    #[command(flatten)]
    pub snippet: SnippetArgs,
    /// Snippet height, pixels.
    #[arg(long, default_value_t = ExperimentRecipe::default().height)]
    pub height: usize,
    /// Snippet width, pixels.
    #[arg(long, default_value_t = ExperimentRecipe::default().width)]
    pub width: usize,
    /// DepthNet encoder: tiny (the default), resnet18/34/50 or efficientnet-lite0.
    #[arg(long, default_value = "tiny")]
    pub encoder: EncoderKind,
    /// PoseNet's encoder: geonet (the paper's) or efficientnet-lite0 (Monodepth2's
    /// stacked-frame encoder); the same as `--set model.pose_encoder=...`.
    #[arg(long, default_value = "geonet")]
    pub pose_encoder: crate::model::PoseEncoderKind,
    /// ImageNet weights for the encoders (scripts/fetch-imagenet-weights.sh prints the
    /// EfficientNet-Lite0 file's path); the same as `--set imagenet=FILE`.
    #[arg(long, value_name = "FILE")]
    pub imagenet: Option<PathBuf>,
    /// Steps of the unsupervised run (supervised-only trains for both runs' steps).
    #[arg(long, default_value_t = ExperimentRecipe::default().unsup_steps, value_parser = clap::value_parser!(u64).range(1..))]
    pub unsup_steps: u64,
    /// The unsupervised run's learning-rate schedule: constant (the paper's), step or
    /// cosine (the default: decaying to a hundredth of the rate, which steadies UnSup's
    /// depth over seeds; docs/diagnostics.md, item 32). The other runs keep a constant rate.
    #[arg(long, default_value_t = ExperimentRecipe::default().unsup_schedule)]
    pub unsup_schedule: crate::train::LrSchedule,
    /// Steps of the weakly supervised run.
    #[arg(long, default_value_t = ExperimentRecipe::default().wsup_steps, value_parser = clap::value_parser!(u64).range(1..))]
    pub wsup_steps: u64,
    /// Refine every model's poses at test time by the direct photometric search through
    /// its depth, this many iterations per pyramid level (0 = PoseNet's poses as they
    /// are); PoseNet's own scores are in `metrics.json` (`posenet_alone`).
    #[arg(long, default_value_t = crate::experiment::DEFAULT_TEST_POSE_REFINE)]
    pub pose_refine: usize,
    /// Seed of weights and data order (the first seed's, with `--seeds`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train this many seeds (`--seed`, `--seed` + 1, ...), each its own three models, and
    /// report every seed's scores with their mean and range: on a few hundred frames of
    /// one room the seeds differ by as much as the models.
    #[arg(long, default_value_t = ExperimentRecipe::default().seeds, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Override a training-configuration field of every run, as `train --set` (e.g.
    /// `--set init_metric_scale=false`); repeatable, recorded in `recipe.toml`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// The devices every run trains over (`--devices`).
    #[command(flatten)]
    pub devices: super::shared::DevicesArg,
}

/// `--set` overrides with `--devices`, `--pose-encoder` and `--imagenet` first (a later
/// `--set` wins).
pub(super) fn experiment_overrides(args: &ExperimentArgs) -> Vec<String> {
    let mut out: Vec<String> = args.devices.as_override().into_iter().collect();
    if args.pose_encoder != crate::model::PoseEncoderKind::Geonet {
        out.push(format!("model.pose_encoder={}", args.pose_encoder));
    }
    if let Some(file) = &args.imagenet {
        let file = file.canonicalize().unwrap_or_else(|_| file.clone());
        out.push(format!("imagenet={}", file.display()));
    }
    out.extend(args.overrides.iter().cloned());
    out
}

/// Runs `indoor-geonet experiment`.
pub fn run(args: &ExperimentArgs) -> Result<()> {
    let recipe = ExperimentRecipe {
        snippet_len: args.snippet.snippet_len,
        min_baseline_m: args.snippet.min_baseline,
        height: args.height,
        width: args.width,
        encoder: args.encoder,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        unsup_schedule: args.unsup_schedule,
        test_pose_refine: args.pose_refine,
        seed: args.seed,
        seeds: args.seeds,
        overrides: experiment_overrides(args),
        ..Default::default()
    };
    let inputs = ExperimentInputs {
        train: args.train.clone(),
        test: args.test.clone(),
        train_frames: args.train_frames.clone(),
        test_frames: args.test_frames.clone(),
        stride: args.snippet.stride,
        target_parallax_px: args.snippet.target_parallax,
        out: args.out.clone(),
        progress: !args.quiet,
    };
    let outcome = run_on_recordings(&inputs, &recipe)?;
    println!("{:<14} {:>12} {:>22} {:>24} {:>10}", "model", "depth RMSE", "RMSE (median-scaled)", "abs_rel (median-scaled)", "pose ATE");
    for (name, s) in &outcome.scores {
        println!(
            "{name:<14} {:>12.3} {:>22.3} {:>24.3} {:>10.4}",
            s.depth_rmse, s.depth_rmse_median_scaled, s.abs_rel_median_scaled, s.pose_ate
        );
    }
    if outcome.per_seed.len() > 1 {
        println!("mean over {} seeds:", outcome.per_seed.len());
        for (i, (name, _)) in outcome.per_seed[0].iter().enumerate() {
            println!(
                "{name:<14} {:>12.3} {:>22.3} {:>24.3} {:>10.4}",
                outcome.seed_mean(i, |s| s.depth_pose.depth_rmse),
                outcome.seed_mean(i, |s| s.depth_pose.depth_rmse_median_scaled),
                outcome.seed_mean(i, |s| s.depth_pose.abs_rel_median_scaled),
                outcome.seed_mean(i, |s| s.depth_pose.pose_ate)
            );
        }
    }
    println!("report: {}", outcome.report.display());
    Ok(())
}
