//! Which burn device a command runs on: `cpu` (burn's flex backend with this crate's
//! kernels, the default), `wgpu`, `wgpu:N`, `wgpu:cpu` (burn's wgpu backend; the
//! `wgpu` feature), `cuda`, `cuda:N` (the `cuda` feature).
//!
//! Written as `--device` on the commands and `device` in a training configuration.
//! burn's own `Device::default()` picks the first compiled GPU backend; this crate never
//! relies on it, so a build with `--features wgpu` still runs on the CPU unless asked.

use crate::error::{Error, Result};

/// A device named on the command line or in a configuration.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, serde::Serialize, serde::Deserialize)]
#[serde(try_from = "String", into = "String")]
pub enum DeviceSpec {
    /// burn's flex CPU backend (the dedicated kernels of `crate::cpu` run there).
    #[default]
    Cpu,
    /// A wgpu adapter: `None` wgpu's default choice (high-power GPUs first, or
    /// `CUBECL_WGPU_DEFAULT_DEVICE`), `Some(n)` the n-th discrete GPU.
    Wgpu(Option<usize>),
    /// wgpu's software adapter (Mesa's lavapipe, llvmpipe, WARP): for tests without a GPU.
    WgpuCpu,
    /// A CUDA device by index.
    Cuda(usize),
}

impl DeviceSpec {
    /// The burn device (without autodiff). Errors where this build lacks the backend's
    /// feature.
    pub fn device(self) -> Result<burn::tensor::Device> {
        match self {
            Self::Cpu => Ok(burn::tensor::Device::flex()),
            #[cfg(feature = "wgpu")]
            Self::Wgpu(n) => {
                use burn::tensor::DeviceKind;
                Ok(burn::tensor::Device::wgpu(n.map_or(DeviceKind::DefaultDevice, DeviceKind::DiscreteGpu)))
            }
            #[cfg(feature = "wgpu")]
            Self::WgpuCpu => Ok(burn::tensor::Device::wgpu(burn::tensor::DeviceKind::Cpu)),
            #[cfg(feature = "cuda")]
            Self::Cuda(n) => Ok(burn::tensor::Device::cuda(n)),
            #[allow(unreachable_patterns)]
            other => Err(Error::invalid(
                "--device",
                format!(
                    "{other}: this build has no {} backend; rebuild with `cargo build --release --features {}`",
                    other.feature(),
                    other.feature()
                ),
            )),
        }
    }

    /// The device opened, with a line naming it (`cpu (flex)`, the adapter's own name for
    /// a GPU): errors where the backend is missing or no adapter answers.
    pub fn open(self) -> Result<(burn::tensor::Device, String)> {
        let device = self.device()?;
        let name = describe(self, &device)?;
        Ok((device, name))
    }

    /// The Cargo feature that builds this device's backend (`cpu` needs none).
    fn feature(self) -> &'static str {
        match self {
            Self::Cpu => "",
            Self::Wgpu(_) | Self::WgpuCpu => "wgpu",
            Self::Cuda(_) => "cuda",
        }
    }

    /// Whether this is the flex CPU backend.
    pub fn is_cpu(self) -> bool {
        self == Self::Cpu
    }
}

/// `spec`'s device named: `cpu (flex)`, or `<spec>: <adapter name>` once the GPU
/// backend has opened it (which takes a moment the first time); an error naming
/// `--device` where no adapter answers (burn panics there; caught here).
fn describe(spec: DeviceSpec, device: &burn::tensor::Device) -> Result<String> {
    if spec.is_cpu() {
        return Ok("cpu (flex)".into());
    }
    #[cfg(any(feature = "wgpu", feature = "cuda"))]
    {
        let device = device.clone();
        let opened = std::panic::catch_unwind(move || device.identity().map(|i| i.name));
        match opened {
            Ok(name) => Ok(format!("{spec}: {}", name.unwrap_or_else(|| "unnamed adapter".into()))),
            Err(panic) => {
                let why = panic.downcast_ref::<String>().cloned().or_else(|| panic.downcast_ref::<&str>().map(|s| s.to_string()));
                Err(Error::invalid("--device", format!("{spec}: no device answered ({})", why.unwrap_or_else(|| "no reason given".into()))))
            }
        }
    }
    #[cfg(not(any(feature = "wgpu", feature = "cuda")))]
    {
        let _ = device;
        Ok(spec.to_string())
    }
}

impl std::fmt::Display for DeviceSpec {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        match self {
            Self::Cpu => write!(f, "cpu"),
            Self::Wgpu(None) => write!(f, "wgpu"),
            Self::Wgpu(Some(n)) => write!(f, "wgpu:{n}"),
            Self::WgpuCpu => write!(f, "wgpu:cpu"),
            Self::Cuda(n) => write!(f, "cuda:{n}"),
        }
    }
}

impl std::str::FromStr for DeviceSpec {
    type Err = String;

    fn from_str(text: &str) -> std::result::Result<Self, String> {
        let bad = || format!("expected cpu, wgpu, wgpu:N, wgpu:cpu, cuda or cuda:N, found {text:?}");
        let lower = text.trim().to_ascii_lowercase();
        let (kind, index) = match lower.split_once(':') {
            Some((k, i)) => (k, Some(i)),
            None => (lower.as_str(), None),
        };
        let number = |i: &str| i.parse::<usize>().map_err(|_| bad());
        match (kind, index) {
            ("cpu", None) => Ok(Self::Cpu),
            ("wgpu", None) => Ok(Self::Wgpu(None)),
            ("wgpu", Some("cpu")) => Ok(Self::WgpuCpu),
            ("wgpu", Some(i)) => Ok(Self::Wgpu(Some(number(i)?))),
            ("cuda", None) => Ok(Self::Cuda(0)),
            ("cuda", Some(i)) => Ok(Self::Cuda(number(i)?)),
            _ => Err(bad()),
        }
    }
}

impl TryFrom<String> for DeviceSpec {
    type Error = String;

    fn try_from(text: String) -> std::result::Result<Self, String> {
        text.parse()
    }
}

impl From<DeviceSpec> for String {
    fn from(spec: DeviceSpec) -> Self {
        spec.to_string()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn device_names_parse_and_print_back() {
        for (text, spec) in [
            ("cpu", DeviceSpec::Cpu),
            ("wgpu", DeviceSpec::Wgpu(None)),
            ("wgpu:1", DeviceSpec::Wgpu(Some(1))),
            ("wgpu:cpu", DeviceSpec::WgpuCpu),
            ("cuda:0", DeviceSpec::Cuda(0)),
            ("cuda:3", DeviceSpec::Cuda(3)),
        ] {
            assert_eq!(text.parse::<DeviceSpec>().unwrap(), spec);
            assert_eq!(spec.to_string(), text);
        }
        assert_eq!("CUDA".parse::<DeviceSpec>().unwrap(), DeviceSpec::Cuda(0));
        assert_eq!("WGPU:CPU".parse::<DeviceSpec>().unwrap(), DeviceSpec::WgpuCpu);
        for bad in ["gpu", "cpu:1", "wgpu:x", "cuda:-1", ""] {
            let e = bad.parse::<DeviceSpec>().unwrap_err();
            assert!(e.contains("expected cpu, wgpu"), "{bad}: {e}");
        }
    }

    #[test]
    fn cpu_opens_flex_and_missing_backends_are_named() {
        let (device, name) = DeviceSpec::Cpu.open().unwrap();
        assert!(crate::cpu::is_flex(&device) && name == "cpu (flex)", "{name}");
        #[cfg(not(feature = "cuda"))]
        {
            let e = DeviceSpec::Cuda(0).open().unwrap_err().to_string();
            assert!(e.contains("--device") && e.contains("--features cuda"), "{e}");
        }
        #[cfg(not(feature = "wgpu"))]
        {
            let e = DeviceSpec::Wgpu(None).open().unwrap_err().to_string();
            assert!(e.contains("--features wgpu"), "{e}");
        }
    }

    #[test]
    fn configurations_spell_devices_as_strings() {
        #[derive(serde::Serialize, serde::Deserialize)]
        struct C {
            device: DeviceSpec,
        }
        let c: C = toml::from_str("device = \"wgpu:cpu\"").unwrap();
        assert_eq!(c.device, DeviceSpec::WgpuCpu);
        assert_eq!(toml::to_string(&C { device: DeviceSpec::Cuda(1) }).unwrap().trim(), "device = \"cuda:1\"");
        assert!(toml::from_str::<C>("device = \"tpu\"").is_err());
    }
}
