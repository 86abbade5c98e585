//! `indoor-geonet experiment`: the recommended CPU recipe on a user's recordings.

use std::path::PathBuf;

use clap::Parser;

use crate::error::{Error, Result};
use crate::experiment::{ExperimentRecipe, run_experiment};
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
    pub train_frames: Option<String>,
    /// Frame positions of the test recordings to use, `START:END`.
    #[arg(long, value_name = "START:END")]
    pub test_frames: Option<String>,
    /// Source frames between snippet frames.
    #[arg(long, default_value_t = ExperimentRecipe::default().stride)]
    pub stride: usize,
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
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// `prepare`'s own arguments, parsed from words (so both recordings go through exactly
/// what `indoor-geonet prepare` does, format detection included).
#[derive(Debug, Parser)]
struct PrepareWords {
    #[command(flatten)]
    args: super::PrepareArgs,
}

fn prepare_into(
    inputs: &[PathBuf],
    frames: Option<&str>,
    out: &std::path::Path,
    recipe: &ExperimentRecipe,
    val_fraction: f64,
) -> Result<()> {
    let mut words: Vec<String> = vec!["prepare".into()];
    for i in inputs {
        words.extend(["--input".into(), i.display().to_string()]);
    }
    words.extend(["--out".into(), out.display().to_string(), "--snippet-len".into(), recipe.seq_len.to_string()]);
    words.extend(["--stride".into(), recipe.stride.to_string(), "--height".into(), recipe.height.to_string()]);
    words.extend(["--width".into(), recipe.width.to_string(), "--val-fraction".into(), val_fraction.to_string()]);
    if let Some(f) = frames {
        words.extend(["--frames".into(), f.to_string()]);
    }
    let parsed =
        PrepareWords::try_parse_from(&words).map_err(|e| Error::invalid("experiment", format!("preparing {}: {e}", out.display())))?;
    super::prepare::run(&parsed.args)
}

/// Runs `indoor-geonet experiment`.
pub fn run(args: &ExperimentArgs) -> Result<()> {
    let recipe = ExperimentRecipe {
        stride: args.stride,
        height: args.height,
        width: args.width,
        encoder: args.encoder,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        seed: args.seed,
        ..Default::default()
    };
    let (train_dir, test_dir) = (args.out.join("prepared/train"), args.out.join("prepared/test"));
    eprintln!("==> preparing the training recording(s) into {}", train_dir.display());
    prepare_into(&args.train, args.train_frames.as_deref(), &train_dir, &recipe, 0.1)?;
    eprintln!("==> preparing the test recording(s) into {}", test_dir.display());
    // Every test snippet lands in train.txt (no validation cut): that split is scored.
    prepare_into(&args.test, args.test_frames.as_deref(), &test_dir, &recipe, 0.0)?;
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
