//! Options that several commands take, declared once (`#[command(flatten)]`).

use std::path::PathBuf;

use crate::device::DeviceSpec;
use crate::model::Precision;

/// `--device`: where the networks run.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct DeviceArg {
    /// The device: cpu (default; burn's CPU backend with this project's kernels), wgpu,
    /// wgpu:N, wgpu:cpu (builds with `--features wgpu`), cuda:N (`--features cuda`).
    #[arg(id = "device", long = "device", default_value = "cpu")]
    pub spec: DeviceSpec,
}

/// `--precision`: the convolutions' number format at inference.
#[derive(Debug, Clone, Copy, clap::Args)]
pub struct PrecisionArg {
    /// Number format of the convolutions: `bf16` runs them on the CPU's AMX bf16 units
    /// (about 1.8x faster on ResNet-50; results within about 0.1% of f32), where the CPU
    /// has them (else in f32 on bf16-rounded weights, slower).
    #[arg(id = "precision", long = "precision", value_enum, default_value = "f32")]
    pub format: Precision,
}

/// `--rerun FILE.rrd`: a 3D recording of what the command computed.
#[derive(Debug, Clone, clap::Args)]
pub struct RerunArg {
    /// Also write a Rerun recording (.rrd) for the Rerun viewer: the images, depth with
    /// the camera's pinhole model and coloured point clouds, placed by the cameras' poses
    /// (odometry: also the predicted, aligned and ground-truth paths; docs/export.md).
    /// Needs a build with `--features rerun`.
    #[arg(id = "rerun", long = "rerun", value_name = "FILE.rrd")]
    pub file: Option<PathBuf>,
}
