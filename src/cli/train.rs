//! `indoor-geonet train`: train DepthNet and PoseNet.

use std::path::PathBuf;

use crate::error::Result;
use crate::train::{TrainConfig, TrainInvocation, train};

/// Arguments of `indoor-geonet train`.
#[derive(Debug, clap::Args)]
pub struct TrainArgs {
    /// The run's TOML configuration (every field optional; see --print-config).
    #[arg(long)]
    pub config: Option<PathBuf>,
    /// Override a configuration field, e.g. `--set mode=wsup --set optim.lr=1e-4`
    /// (repeatable; dotted keys, TOML values).
    #[arg(long = "set", value_name = "KEY=VALUE")]
    pub overrides: Vec<String>,
    /// Print the full configuration (defaults, file and overrides merged) and exit.
    #[arg(long)]
    pub print_config: bool,
    /// Redraw the run's plots (`loss` and `validation`, PNG and SVG) from
    /// `<out_dir>/log.jsonl` and exit, e.g. `--config RUN/config.toml --plot-only --set
    /// loss_plot_log_y=false` for a linear loss axis.
    #[arg(long)]
    pub plot_only: bool,
    /// Continue from the newest complete checkpoint in `<out_dir>/checkpoints`.
    #[arg(long)]
    pub resume: bool,
    /// The device (overrides the configuration's `device`): cpu, wgpu, wgpu:N,
    /// wgpu:cpu, cuda:N.
    #[arg(long, conflicts_with = "devices")]
    pub device: Option<crate::device::DeviceSpec>,
    /// Data-parallel training over several devices, e.g. `--devices wgpu:0,wgpu:1`
    /// (overrides the configuration's `devices`): each batch split over them, the first
    /// the main device (docs/training.md).
    #[arg(long, value_delimiter = ',', value_name = "D1,D2,...")]
    pub devices: Option<Vec<crate::device::DeviceSpec>>,
    /// The convolutions' arithmetic (overrides the configuration's `precision`): f32,
    /// or bf16 mixed precision (cpu device only).
    #[arg(long, value_enum)]
    pub precision: Option<crate::model::Precision>,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
}

/// Runs `indoor-geonet train`.
pub fn run(args: &TrainArgs) -> Result<()> {
    let mut config = TrainConfig::load(args.config.as_deref(), &args.overrides)?;
    if let Some(device) = args.device {
        config.device = device;
        config.devices.clear();
    }
    if let Some(devices) = &args.devices {
        config.devices = devices.clone();
    }
    if let Some(precision) = args.precision {
        config.precision = precision;
    }
    config.validate()?;
    if args.print_config {
        print!("{}", config.to_toml());
        return Ok(());
    }
    if args.plot_only {
        crate::train::write_run_plots(&config.out_dir, config.loss_plot_log_y)?;
        eprintln!("wrote {}/{{loss,validation}}.{{png,svg}}", config.out_dir.display());
        return Ok(());
    }
    let outcome = train(&config, &TrainInvocation { resume: args.resume, progress: !args.quiet })?;
    eprintln!("trained {} steps; model: {}", outcome.steps, outcome.model_path.display());
    if let Some(best) = &outcome.best_path {
        eprintln!("best by validation: {}", best.display());
    }
    if let Some(v) = &outcome.last_validation {
        eprintln!("last validation: {}", serde_json::to_string(v).expect("serialises"));
    }
    Ok(())
}
