//! `indoor-geonet experiment`: the recommended CPU recipe on a user's recordings.

use std::path::PathBuf;

use crate::data::FrameRange;
use crate::error::Result;
use crate::experiment::{ExperimentRecipe, prepare_recordings, run_experiment};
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
    /// Source frames between snippet frames.
    #[arg(long, default_value_t = ExperimentRecipe::default().stride)]
    pub stride: usize,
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
    /// Seed of weights and data order.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Override a training-configuration field of every run, as `train --set` (e.g.
    /// `--set init_metric_scale=false`); repeatable, recorded in `recipe.toml`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `indoor-geonet experiment`.
pub fn run(args: &ExperimentArgs) -> Result<()> {
    let recipe = ExperimentRecipe {
        seq_len: args.snippet_len,
        stride: args.stride,
        min_baseline_m: args.min_baseline,
        height: args.height,
        width: args.width,
        encoder: args.encoder,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        seed: args.seed,
        overrides: args.overrides.clone(),
        ..Default::default()
    };
    let (train_dir, test_dir) = (args.out.join("prepared/train"), args.out.join("prepared/test"));
    eprintln!("==> preparing the training recording(s) into {}", train_dir.display());
    let s = prepare_recordings(&args.train, args.train_frames.clone(), &train_dir, &recipe, 0.1)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    eprintln!("==> preparing the test recording(s) into {}", test_dir.display());
    // Every test snippet lands in train.txt (no validation cut): that split is scored.
    let s = prepare_recordings(&args.test, args.test_frames.clone(), &test_dir, &recipe, 0.0)?;
    eprintln!("prepared {} sequence(s): {s}", s.sequences);
    let outcome = run_experiment(&train_dir, &test_dir, "train", &args.out, &recipe, !args.quiet)?;
    println!("{:<14} {:>12} {:>22} {:>24} {:>10}", "model", "depth RMSE", "RMSE (median-scaled)", "abs_rel (median-scaled)", "pose ATE");
    for (name, s) in &outcome.scores {
        println!(
            "{name:<14} {:>12.3} {:>22.3} {:>24.3} {:>10.4}",
            s.depth_rmse, s.depth_rmse_median_scaled, s.abs_rel_median_scaled, s.pose_ate
        );
    }
    println!("report: {}", outcome.report.display());
    Ok(())
}
