//! `indoor-geonet predict`: depth maps and point clouds from images.

use std::path::PathBuf;

use super::shared::{DeviceArg, PrecisionArg, RerunArg};
use crate::error::Result;
use crate::geometry::Intrinsics;
use crate::infer::{DepthOutput, PredictOptions, predict_images};
use crate::io::ColourMap;

/// Arguments of `indoor-geonet predict`.
#[derive(Debug, clap::Args)]
pub struct PredictArgs {
    /// The model.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// An image (PNG/JPEG), a folder of images, or a video (.mp4, .avi, .mov, .mkv,
    /// .webm; decoded by an `ffmpeg` executable on the PATH).
    #[arg(long)]
    pub input: PathBuf,
    /// Video input: keep every this many-th frame (the authors keep every 5th of RSM
    /// Hallway).
    #[arg(long, default_value_t = 1)]
    pub frame_step: usize,
    /// Output folder.
    #[arg(long)]
    pub out: PathBuf,
    /// Outputs to write (comma-separated).
    #[arg(long, value_enum, value_delimiter = ',', default_values_t = [DepthOutput::Npy, DepthOutput::Color])]
    pub outputs: Vec<DepthOutput>,
    /// Colour map of `color` outputs.
    #[arg(long, value_enum, default_value = "magma")]
    pub colormap: ColourMap,
    /// Intrinsics "fx fy cx cy" of the input images, for point clouds.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Largest depth shown by the colour map and kept in point clouds, metres.
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f32,
    #[command(flatten)]
    pub precision: PrecisionArg,
    #[command(flatten)]
    pub device: DeviceArg,
    /// No progress bar.
    #[arg(long)]
    pub quiet: bool,
    #[command(flatten)]
    pub rerun: RerunArg,
}

/// Runs `indoor-geonet predict`.
pub fn run(args: &PredictArgs) -> Result<()> {
    let options = PredictOptions {
        checkpoint: args.checkpoint.clone(),
        input: args.input.clone(),
        frame_step: args.frame_step,
        out: args.out.clone(),
        outputs: args.outputs.clone(),
        colormap: args.colormap,
        intrinsics: args.intrinsics.as_deref().map(|s| Intrinsics::parse(s, "--intrinsics")).transpose()?,
        max_depth_m: args.max_depth,
        precision: args.precision.format,
        device: args.device.spec,
        quiet: args.quiet,
        rerun: args.rerun.file.clone(),
    };
    predict_images(&options).map(|_| ())
}
