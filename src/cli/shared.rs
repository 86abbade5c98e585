//! Options that several commands take, declared once (`#[command(flatten)]`).

use std::path::PathBuf;

use crate::data::{DEFAULT_TARGET_PARALLAX_PX, StrideSetting};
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

/// `--devices`: data-parallel training of every run over several devices (`demo`,
/// `experiment`; `train` has its own, beside `--device`).
#[derive(Debug, Clone, clap::Args)]
pub struct DevicesArg {
    /// Train every run over several devices, e.g. `--devices wgpu:0,wgpu:1`: each batch
    /// split over them, the first the main device (as `train --devices`; docs/training.md).
    /// Default: the cpu device alone.
    #[arg(id = "devices", long = "devices", value_delimiter = ',', value_name = "D1,D2,...")]
    pub specs: Vec<DeviceSpec>,
}

impl DevicesArg {
    /// The training-configuration override that sets them (`devices=["D1", ...]`), none
    /// when not given.
    pub fn as_override(&self) -> Option<String> {
        (!self.specs.is_empty()).then(|| {
            let quoted: Vec<String> = self.specs.iter().map(|d| format!("{:?}", d.to_string())).collect();
            format!("devices=[{}]", quoted.join(", "))
        })
    }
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

/// How recordings are cut into snippets: `prepare`'s options, which `experiment` takes
/// with the recipe's defaults.
#[derive(Debug, Clone, clap::Args)]
pub struct SnippetArgs {
    /// Frames per snippet: 3 or 5, the reference and its neighbours (paper: 5).
    #[arg(id = "snippet_len", long = "snippet-len", alias = "seq-len", default_value_t = 5)]
    pub snippet_len: usize,
    /// Source frames between consecutive frames of a snippet (7-Scenes at 30 Hz: 5-10),
    /// or `auto`: the fewest frames at which the camera's travel moves the image by
    /// `--target-parallax` pixels at `--width`, measured from the recordings' poses and
    /// depth (see docs/data.md).
    #[arg(id = "stride", long = "stride", default_value = "1", value_name = "FRAMES|auto")]
    pub stride: StrideSetting,
    /// The median translation parallax, pixels at the snippet width, that `--stride auto`
    /// aims for.
    #[arg(id = "target_parallax", long = "target-parallax", default_value_t = DEFAULT_TARGET_PARALLAX_PX, value_name = "PIXELS")]
    pub target_parallax: f64,
    /// Choose the neighbours by camera travel instead: neighbour k on each side is the
    /// first frame (at least k strides away) whose camera lies k times this many metres
    /// from the reference's. Needs every frame's pose (else the stride, with a warning).
    #[arg(id = "min_baseline", long = "min-baseline", value_name = "METRES")]
    pub min_baseline: Option<f64>,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn devices_become_a_configuration_override() {
        let none = DevicesArg { specs: Vec::new() };
        assert_eq!(none.as_override(), None);
        let two = DevicesArg { specs: vec![DeviceSpec::Cpu, DeviceSpec::WgpuCpu] };
        let o = two.as_override().unwrap();
        assert_eq!(o, r#"devices=["cpu", "wgpu:cpu"]"#);
        let c = crate::train::TrainConfig::load(None, &[o]).unwrap();
        assert_eq!(c.training_devices(), vec![DeviceSpec::Cpu, DeviceSpec::WgpuCpu]);
    }
}
