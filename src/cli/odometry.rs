//! `indoor-geonet odometry`: a camera trajectory from a frame sequence by chaining the
//! poses PoseNet predicts.

use std::path::PathBuf;

use super::shared::{DeviceArg, PrecisionArg, RerunArg};
use crate::data::InputFormat;
use crate::error::Result;
use crate::eval::{OdometryOptions, run_odometry};
use crate::geometry::Intrinsics;

/// Arguments of `indoor-geonet odometry`.
#[derive(Debug, clap::Args)]
pub struct OdometryArgs {
    /// The model.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// One recording: a TUM RGB-D or 7-Scenes folder, or a folder of images.
    #[arg(long)]
    pub input: PathBuf,
    /// The recording's format: auto (detected as `prepare` detects it), tum, 7scenes,
    /// folder (a plain folder of ordered images), kitti-odometry, kitti-raw or
    /// mobilergbd (Kinect v2 calibration); `prepare --help` describes each layout. Not
    /// video: decode it with `prepare --format video` and pass its frames/ folder.
    #[arg(long, value_enum, default_value = "auto", hide_possible_values = true)]
    pub format: InputFormat,
    /// Source frames between consecutive frames of a snippet (as in training).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Intrinsics "fx fy cx cy" of the input images, pixels, instead of the recording's
    /// own for TUM, 7-Scenes and image folders (a folder without calibration.txt needs
    /// them; KITTI and MobileRGBD read their calibration files); they place the Rerun
    /// recording's point clouds, PoseNet itself does not read them.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Output folder: trajectory.tum, trajectory.kitti, trajectory.png and .svg (a
    /// top-down plot in metres) and metrics.json when the recording has ground-truth poses.
    #[arg(long)]
    pub out: PathBuf,
    #[command(flatten)]
    pub precision: PrecisionArg,
    #[command(flatten)]
    pub device: DeviceArg,
    #[command(flatten)]
    pub rerun: RerunArg,
}

/// Runs `indoor-geonet odometry`.
pub fn run(args: &OdometryArgs) -> Result<()> {
    let options = OdometryOptions {
        checkpoint: args.checkpoint.clone(),
        input: args.input.clone(),
        format: args.format,
        stride: args.stride,
        intrinsics: args.intrinsics.as_deref().map(|s| Intrinsics::parse(s, "--intrinsics")).transpose()?,
        out: args.out.clone(),
        precision: args.precision.format,
        device: args.device.spec,
        rerun: args.rerun.file.clone(),
    };
    run_odometry(&options).map(|_| ())
}
