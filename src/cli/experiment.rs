//! `indoor-geonet experiment`: the recommended CPU recipe on a user's recordings.

use std::path::PathBuf;

use crate::data::{DEFAULT_TARGET_PARALLAX_PX, FrameRange, StrideSetting};
use crate::error::{Error, Result};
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
    /// one room the seeds differ by as much as the models (docs/diagnostics.md, item 25).
    #[arg(long, default_value_t = ExperimentRecipe::default().seeds, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Override a training-configuration field of every run, as `train --set` (e.g.
    /// `--set init_metric_scale=false`); repeatable, recorded in `recipe.toml`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `--set` overrides with `--pose-encoder` and `--imagenet` first (a later `--set` wins).
fn experiment_overrides(args: &ExperimentArgs) -> Vec<String> {
    let mut out = Vec::new();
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

/// `paths` made absolute with links resolved (as given where that fails), for the recipe.
fn absolute(paths: &[PathBuf]) -> Vec<String> {
    paths.iter().map(|p| p.canonicalize().unwrap_or_else(|_| p.clone()).display().to_string()).collect()
}

/// Warns where a recording is both trained and tested on with overlapping frames: its
/// test scores are then partly scores on training frames.
fn warn_of_overlap(args: &ExperimentArgs) {
    let range = |f: &Option<FrameRange>| f.as_ref().map_or(0..usize::MAX, |f| f.0.clone());
    let (a, b) = (range(&args.train_frames), range(&args.test_frames));
    if a.start.max(b.start) >= a.end.min(b.end) {
        return;
    }
    for test in &args.test {
        if args.train.iter().any(|train| crate::io::same_path(train, test)) {
            let show = |f: &Option<FrameRange>| f.as_ref().map_or("all".to_string(), |f| f.to_string());
            eprintln!(
                "warning: {} is trained on (frames {}) and tested on (frames {}) with frames in common: its test scores are \
                 partly scores on training frames; give --train-frames and --test-frames that do not overlap",
                test.display(),
                show(&args.train_frames),
                show(&args.test_frames)
            );
        }
    }
}

/// Refuses an `out` that holds an experiment of another recipe: its prepared data and
/// models would be resumed as if they were this one's. The number of seeds may grow or
/// shrink (each seed trains into its own folder).
fn refuse_another_recipe(out: &std::path::Path, recipe: &ExperimentRecipe) -> Result<()> {
    let path = out.join("recipe.toml");
    let Ok(text) = std::fs::read_to_string(&path) else { return Ok(()) };
    let mut old: ExperimentRecipe = toml::from_str(&text).map_err(|e| Error::format(&path, e.message().to_string()))?;
    old.seeds = recipe.seeds;
    if &old != recipe {
        let (old_t, new_t) = (toml::to_string(&old).unwrap_or_default(), toml::to_string(recipe).unwrap_or_default());
        let only_in = |a: &str, b: &str| -> String {
            let lines: Vec<&str> = a.lines().filter(|l| !b.lines().any(|o| o == *l)).collect();
            if lines.is_empty() { "-".to_string() } else { lines.join("; ") }
        };
        return Err(Error::format(
            &path,
            format!(
                "this folder holds an experiment with another recipe (was: {}; now: {}); rerun with its settings to resume it, or use a new --out",
                only_in(&old_t, &new_t),
                only_in(&new_t, &old_t)
            ),
        ));
    }
    Ok(())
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
        test_pose_refine: args.pose_refine,
        seed: args.seed,
        seeds: args.seeds,
        overrides: experiment_overrides(args),
        train: absolute(&args.train),
        test: absolute(&args.test),
        train_frames: args.train_frames.as_ref().map(|f| f.to_string()),
        test_frames: args.test_frames.as_ref().map(|f| f.to_string()),
        ..Default::default()
    };
    warn_of_overlap(args);
    let (train_dir, test_dir) = (args.out.join("prepared/train"), args.out.join("prepared/test"));
    let train = open_recordings(&args.train, args.train_frames.clone(), &train_dir)?;
    recipe.stride = match args.stride {
        StrideSetting::Frames(n) => n,
        StrideSetting::Auto => auto_stride(args, &train, &mut recipe)?,
    };
    refuse_another_recipe(&args.out, &recipe)?;
    eprintln!("==> preparing the training recording(s) into {}", train_dir.display());
    let s = prepare_recordings(&train, &train_dir, &recipe, 0.1)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    eprintln!("==> preparing the test recording(s) into {}", test_dir.display());
    // Every test snippet lands in train.txt (no validation cut): that split is scored.
    let s = prepare_recordings(&open_recordings(&args.test, args.test_frames.clone(), &test_dir)?, &test_dir, &recipe, 0.0)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    // Scored against recorded depth and poses: found out now, not after the training.
    if s.with_depth == 0 || s.with_poses == 0 {
        let lacks = if s.with_depth == 0 { "recorded depth" } else { "recorded poses" };
        let names: Vec<String> = args.test.iter().map(|p| p.display().to_string()).collect();
        return Err(Error::invalid(
            "--test",
            format!("no test snippet of {} has {lacks}: experiment scores depth and poses against them", names.join(", ")),
        ));
    }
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
