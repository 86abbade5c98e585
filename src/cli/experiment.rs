//! `indoor-geonet experiment`: the recommended CPU recipe on a user's recordings.

use std::path::PathBuf;

use crate::data::{DEFAULT_TARGET_PARALLAX_PX, FrameRange, StrideSetting};
use crate::error::Result;
use crate::experiment::{
    ExperimentRecipe, FALLBACK_STRIDE, OpenRecordings, choose_recipe_stride, open_recordings, prepare_recordings, run_experiment,
};
use crate::model::EncoderKind;

/// Arguments of `indoor-geonet experiment`.
#[derive(Debug, clap::Args)]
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
    /// Frames per snippet (3 or 5): the reference and its neighbours.
    #[arg(long, default_value_t = ExperimentRecipe::default().seq_len)]
    pub snippet_len: usize,
    /// Source frames between snippet frames, or `auto`: the fewest frames at which the
    /// training recordings' camera travel moves the image by `--target-parallax` pixels
    /// (measured from their poses and depth; 10 where they have none).
    #[arg(long, default_value = "auto", value_name = "FRAMES|auto")]
    pub stride: StrideSetting,
    /// The median translation parallax, pixels at `--width`, that `--stride auto` aims for.
    #[arg(long, default_value_t = DEFAULT_TARGET_PARALLAX_PX, value_name = "PIXELS")]
    pub target_parallax: f64,
    /// Choose snippet frames by camera travel instead, metres per step (see `prepare
    /// --min-baseline`; recordings with poses only).
    #[arg(long, value_name = "METRES")]
    pub min_baseline: Option<f64>,
    /// Snippet height, pixels.
    #[arg(long, default_value_t = ExperimentRecipe::default().height)]
    pub height: usize,
    /// Snippet width, pixels.
    #[arg(long, default_value_t = ExperimentRecipe::default().width)]
    pub width: usize,
    /// DepthNet encoder.
    #[arg(long, default_value = "tiny")]
    pub encoder: EncoderKind,
    /// Steps of the unsupervised run (supervised-only trains for both runs' steps).
    #[arg(long, default_value_t = ExperimentRecipe::default().unsup_steps)]
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run.
    #[arg(long, default_value_t = ExperimentRecipe::default().wsup_steps)]
    pub wsup_steps: u64,
    /// Seed of weights and data order (the first seed's, with `--seeds`).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Train this many seeds (`--seed`, `--seed` + 1, ...), each its own three models, and
    /// report every seed's scores with their mean and range: on a few hundred frames of
    /// one room the seeds differ by as much as the models (docs/diagnostics.md, item 25).
    #[arg(long, default_value_t = ExperimentRecipe::default().seeds)]
    pub seeds: u64,
    /// Override a training-configuration field of every run, as `train --set` (e.g.
    /// `--set init_metric_scale=false`); repeatable, recorded in `recipe.toml`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `--stride auto`: measures the training recordings and prints what each stride gives.
fn auto_stride(args: &ExperimentArgs, train: &OpenRecordings, recipe: &mut ExperimentRecipe) -> Result<usize> {
    eprintln!("==> choosing the stride: median translation parallax at {} px wide, target {} px", recipe.width, args.target_parallax);
    let Some(choice) = choose_recipe_stride(train, recipe, args.target_parallax)? else {
        eprintln!("warning: no training frame has both a pose and a depth map to measure parallax on; using --stride {FALLBACK_STRIDE}");
        return Ok(FALLBACK_STRIDE);
    };
    for line in choice.table() {
        eprintln!("{line}");
    }
    recipe.target_parallax_px = Some(args.target_parallax);
    recipe.stride_parallax = Some(choice.chosen);
    Ok(choice.chosen.stride)
}

/// Runs `indoor-geonet experiment`.
pub fn run(args: &ExperimentArgs) -> Result<()> {
    let mut recipe = ExperimentRecipe {
        seq_len: args.snippet_len,
        min_baseline_m: args.min_baseline,
        height: args.height,
        width: args.width,
        encoder: args.encoder,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        seed: args.seed,
        seeds: args.seeds,
        overrides: args.overrides.clone(),
        ..Default::default()
    };
    let (train_dir, test_dir) = (args.out.join("prepared/train"), args.out.join("prepared/test"));
    let train = open_recordings(&args.train, args.train_frames.clone(), &train_dir)?;
    recipe.stride = match args.stride {
        StrideSetting::Frames(n) => n,
        StrideSetting::Auto => auto_stride(args, &train, &mut recipe)?,
    };
    eprintln!("==> preparing the training recording(s) into {}", train_dir.display());
    let s = prepare_recordings(&train, &train_dir, &recipe, 0.1)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    eprintln!("==> preparing the test recording(s) into {}", test_dir.display());
    // Every test snippet lands in train.txt (no validation cut): that split is scored.
    let s = prepare_recordings(&open_recordings(&args.test, args.test_frames.clone(), &test_dir)?, &test_dir, &recipe, 0.0)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    let outcome = run_experiment(&train_dir, &test_dir, "train", &args.out, &recipe, !args.quiet)?;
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
