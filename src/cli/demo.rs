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
    /// Steps of the unsupervised run.
    #[arg(long, default_value_t = 300)]
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run.
    #[arg(long, default_value_t = 300)]
    pub wsup_steps: u64,
    /// Frames per training sequence.
    #[arg(long, default_value_t = 240)]
    pub frames: usize,
    /// No progress bars.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `indoor-geonet demo`.
pub fn run(args: &DemoArgs) -> Result<()> {
    let options = DemoOptions {
        out: args.out.clone(),
        train_frames: args.frames,
        unsup_steps: args.unsup_steps,
        wsup_steps: args.wsup_steps,
        progress: !args.quiet,
        ..Default::default()
    };
    let outcome = run_demo(&options)?;
    println!("{:<22} {:>12} {:>24} {:>12}", "model", "depth RMSE", "RMSE (median-scaled)", "pose ATE");
    for (name, s) in [("IndoorGeoNet-UnSup", &outcome.unsup), ("IndoorGeoNet-WSup", &outcome.wsup)] {
        println!("{name:<22} {:>12.3} {:>24.3} {:>12.4}", s.depth_rmse, s.depth_rmse_median_scaled, s.pose_ate);
    }
    println!("report: {}", outcome.report.display());
    Ok(())
}
