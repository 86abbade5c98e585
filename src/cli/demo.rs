//! `indoor-geonet demo`: the main job on built-in data.

use std::path::PathBuf;

use crate::demo::{DemoOptions, run_demo};
use crate::error::Result;

/// Arguments of `indoor-geonet demo`.
#[derive(Debug, clap::Args)]
pub struct DemoArgs {
    /// Output folder (sequences, snippets, runs, report.md, metrics.json, figures/).
    #[arg(long, default_value = "demo-output")]
    pub out: PathBuf,
    /// Steps of the unsupervised run (fewer leave UnSup near the constant in some seeds;
    /// docs/diagnostics.md).
    #[arg(long, default_value_t = 1200, value_parser = clap::value_parser!(u64).range(1..))]
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run.
    #[arg(long, default_value_t = 300, value_parser = clap::value_parser!(u64).range(1..))]
    pub wsup_steps: u64,
    /// Train this many seeds (each its own UnSup and WSup pair) and report every seed's
    /// held-out scores with their mean and range; tables and figures show seed 0.
    #[arg(long, default_value_t = 1, value_parser = clap::value_parser!(u64).range(1..))]
    pub seeds: u64,
    /// Frames per training sequence.
    #[arg(long, default_value_t = 240)]
    pub frames: usize,
    /// Training corridors (each a layout of its own).
    #[arg(long, default_value_t = 2)]
    pub train_sequences: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
    /// Override a training-configuration field of every run, as `train --set` (e.g.
    /// `--set loss.full_resolution=true --set loss.num_scales=4`); repeatable.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Refine both models' poses at test time by the direct photometric search through
    /// their depth, this many iterations per pyramid level (0 = PoseNet's poses as they
    /// are); PoseNet alone is in `metrics.json` (`motion`).
    #[arg(long, default_value_t = crate::geometry::DEFAULT_SEARCH_ITERATIONS)]
    pub pose_refine: usize,
    #[command(flatten)]
    pub devices: super::shared::DevicesArg,
}

/// Runs `indoor-geonet demo`.
pub fn run(args: &DemoArgs) -> Result<()> {
    let options = DemoOptions {
        out: args.out.clone(),
        train_frames: args.frames,
        train_sequences: args.train_sequences,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        seeds: args.seeds,
        // `--devices` first, so that a later `--set devices=...` wins.
        overrides: args.devices.as_override().into_iter().chain(args.overrides.iter().cloned()).collect(),
        pose_refine: args.pose_refine,
        progress: !args.quiet,
        ..Default::default()
    };
    let outcome = run_demo(&options)?;
    println!("{:<40} {:>12} {:>22} {:>24} {:>10}", "model", "depth RMSE", "RMSE (median-scaled)", "abs_rel (median-scaled)", "pose ATE");
    let row = |name: &str, s: &crate::recipe::ModelScores| {
        println!(
            "{name:<40} {:>12.3} {:>22.3} {:>24.3} {:>10.4}",
            s.depth_rmse, s.depth_rmse_median_scaled, s.abs_rel_median_scaled, s.pose_ate
        )
    };
    row("constant depth, zero motion (baseline)", &outcome.constant);
    for (k, (u, w)) in outcome.per_seed.iter().enumerate() {
        let tag = if outcome.per_seed.len() > 1 { format!(" (seed {k})") } else { String::new() };
        row(&format!("IndoorGeoNet-UnSup{tag}"), u);
        row(&format!("IndoorGeoNet-WSup{tag}"), w);
    }
    println!("report: {}", outcome.report.display());
    Ok(())
}
