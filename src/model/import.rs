//! Import of torchvision ResNet weights (e.g. ImageNet) into the encoder.

use std::path::Path;

use burn::store::{ModuleSnapshot, PyTorchToBurnAdapter, PytorchStore, SafetensorsStore};

use super::ResNetEncoder;
use crate::error::{Error, Result};

/// What an import loaded and what it did not.
#[derive(Debug, Clone, Default)]
pub struct ImportReport {
    /// Encoder tensors set from the file (burn paths).
    pub loaded: Vec<String>,
    /// Encoder tensors the file did not provide (left at their initial values).
    pub missing: Vec<String>,
    /// Tensors in the file that the encoder has no place for (e.g. `fc.weight`,
    /// `num_batches_tracked`).
    pub unused: Vec<String>,
}

impl std::fmt::Display for ImportReport {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "loaded {} tensors, {} missing, {} unused", self.loaded.len(), self.missing.len(), self.unused.len())?;
        if !self.missing.is_empty() {
            write!(f, "; missing: {}", preview(&self.missing))?;
        }
        if !self.unused.is_empty() {
            write!(f, "; unused: {}", preview(&self.unused))?;
        }
        Ok(())
    }
}

fn preview(names: &[String]) -> String {
    let mut s = names.iter().take(6).cloned().collect::<Vec<_>>().join(", ");
    if names.len() > 6 {
        s.push_str(&format!(", ... ({} more)", names.len() - 6));
    }
    s
}

/// A load failure, shortened: burn lists every mismatching tensor.
fn load_error(path: &Path, message: String) -> Error {
    let what = if message.contains("ShapeMismatch") {
        "weights do not fit the encoder (another depth or width?)"
    } else {
        "could not read the weights"
    };
    let mut short: String = message.chars().take(400).collect();
    if short.len() < message.len() {
        short.push_str(" ...");
    }
    Error::format(path, format!("{what}: {short}"))
}

/// torchvision names the shortcut `downsample.0` / `downsample.1`; ours are named.
const REMAP: [(&str, &str); 2] = [(r"\.downsample\.0\.", ".downsample.conv."), (r"\.downsample\.1\.", ".downsample.bn.")];

/// Loads a torchvision ResNet state dict (`.pth`/`.pt` pickle or `.safetensors`) into
/// `encoder`. Batch-norm `weight`/`bias` become `gamma`/`beta`; the classifier and
/// `num_batches_tracked` are reported as unused. A file whose tensor shapes do not fit
/// the encoder (another depth or width) is refused, naming the first mismatch.
pub fn import_torchvision_encoder(encoder: &mut ResNetEncoder, path: &Path) -> Result<ImportReport> {
    if !path.exists() {
        return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "no such file")));
    }
    let ext = path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
    let result = match ext.as_deref() {
        Some("safetensors") => {
            let mut store =
                SafetensorsStore::from_file(path).with_from_adapter(PyTorchToBurnAdapter).allow_partial(true).skip_enum_variants(true);
            for (from, to) in REMAP {
                store = store.with_key_remapping(from, to);
            }
            encoder.load_from(&mut store).map_err(|e| load_error(path, e.to_string()))?
        }
        Some("pth") | Some("pt") | Some("bin") => {
            let mut store = PytorchStore::from_file(path).allow_partial(true).skip_enum_variants(true);
            for (from, to) in REMAP {
                store = store.with_key_remapping(from, to);
            }
            encoder.load_from(&mut store).map_err(|e| load_error(path, e.to_string()))?
        }
        _ => return Err(Error::format(path, "expected a torchvision state dict ending in .pth, .pt or .safetensors")),
    };
    if let Some(err) = result.errors.first() {
        return Err(Error::format(path, format!("weights do not fit the encoder ({} errors), first: {err}", result.errors.len())));
    }
    if result.applied.is_empty() {
        return Err(Error::format(
            path,
            format!(
                "no tensor in it matches the encoder: expected a torchvision ResNet state dict (conv1.weight, bn1.weight, \
                 layer1.0.conv1.weight, ...), found {}",
                if result.unused.is_empty() { "no tensors".to_string() } else { preview(&result.unused) }
            ),
        ));
    }
    Ok(ImportReport {
        loaded: result.applied.clone(),
        missing: result.missing.iter().map(|(p, _)| p.clone()).collect(),
        unused: result.unused.clone(),
    })
}
