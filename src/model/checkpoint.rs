//! Checkpoints: both networks and their configuration in one safetensors file.

use std::path::Path;

use burn::store::{ModuleSnapshot, SafetensorsStore};
use burn::tensor::Device;

use super::{GeoNetModel, ModelConfig};
use crate::error::{Error, Result};
use crate::io::sha256_hex;

/// The `format` field of every indoor-geonet checkpoint.
pub const CHECKPOINT_FORMAT: &str = "indoor-geonet-checkpoint-v1";
/// The safetensors metadata key holding [`CheckpointMeta`] as JSON.
const META_KEY: &str = "indoor_geonet";
/// The safetensors metadata key holding the SHA-256 of the tensor data (every byte after
/// the header), lower-case hex: safetensors has no checksum of its own, so a byte
/// flipped on disk or in transfer would otherwise load and predict.
pub const DIGEST_KEY: &str = "indoor_geonet_sha256";

/// The metadata header of a checkpoint.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CheckpointMeta {
    /// Always [`CHECKPOINT_FORMAT`].
    pub format: String,
    /// The architecture (encoder, input size, snippet length).
    pub model: ModelConfig,
    /// How the weights were obtained: `init`, `unsup`, `wsup`, ...
    pub training_mode: String,
    /// Optimisation steps taken.
    pub step: u64,
}

impl CheckpointMeta {
    /// Metadata for a model of configuration `model`.
    pub fn new(model: ModelConfig, training_mode: impl Into<String>, step: u64) -> Self {
        Self { format: CHECKPOINT_FORMAT.to_string(), model, training_mode: training_mode.into(), step }
    }
}

/// Writes `model` and `meta` to `path` atomically (temporary file + rename).
pub fn save_checkpoint(path: &Path, model: &GeoNetModel, meta: &CheckpointMeta) -> Result<()> {
    let json = serde_json::to_string(meta).expect("checkpoint metadata serialises");
    let mut store = SafetensorsStore::from_bytes(None).skip_enum_variants(true).metadata(META_KEY, json);
    model.save_into(&mut store).map_err(|e| Error::format(path, format!("could not serialise the model: {e}")))?;
    let bytes = store.get_bytes().map_err(|e| Error::format(path, format!("could not serialise the model: {e}")))?;
    let bytes = with_sorted_header(&bytes).map_err(|e| Error::format(path, format!("could not serialise the model: {e}")))?;
    crate::io::write_atomic(path, |w| w.write_all(&bytes))
}

/// The tensor data of a safetensors file: every byte after its 8-byte length and JSON
/// header (`None` where the header's length runs past the file).
fn tensor_data(bytes: &[u8]) -> Option<&[u8]> {
    let n = u64::from_le_bytes(bytes.get(..8)?.try_into().ok()?);
    bytes.get(8usize.checked_add(usize::try_from(n).ok()?)?..)
}

/// What [`verify_checkpoint`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct CheckpointCheck {
    /// The checkpoint's header.
    pub meta: CheckpointMeta,
    /// The digest the file records, where it records one (checkpoints written before
    /// digests have none).
    pub digest: Option<String>,
    /// Tensors in the file.
    pub tensors: usize,
    /// Bytes of tensor data.
    pub data_bytes: usize,
}

/// Checks a checkpoint: its header, its tensor data against the recorded digest, and
/// that the networks its header describes load from it. Errors name the file and what
/// is wrong (a digest mismatch: the data changed after it was written).
pub fn verify_checkpoint(path: &Path) -> Result<CheckpointCheck> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let meta = meta_from_bytes(path, &bytes)?;
    let digest = recorded_digest(path, &bytes)?;
    let tensors = safetensors::SafeTensors::deserialize(&bytes)
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (corrupt or truncated safetensors): {e}")))?
        .len();
    let data_bytes = tensor_data(&bytes).map_or(0, <[u8]>::len);
    weights_from_bytes(path, bytes, &meta, &Device::flex())?;
    Ok(CheckpointCheck { meta, digest, tensors, data_bytes })
}

/// The digest `bytes` record, checked against their tensor data: `Ok(None)` for a file
/// written before digests, an error where the data does not match.
fn recorded_digest(path: &Path, bytes: &[u8]) -> Result<Option<String>> {
    // The layout first (a truncated file is named as one, not as a digest mismatch).
    safetensors::SafeTensors::deserialize(bytes)
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (corrupt or truncated safetensors): {e}")))?;
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (corrupt or truncated safetensors): {e}")))?;
    let Some(recorded) = header.metadata().as_ref().and_then(|m| m.get(DIGEST_KEY)).cloned() else {
        return Ok(None);
    };
    let data = tensor_data(bytes).ok_or_else(|| Error::format(path, "truncated: the header runs past the end of the file"))?;
    let actual = sha256_hex(data);
    if actual != recorded {
        return Err(Error::format(
            path,
            format!(
                "damaged checkpoint: its tensor data's SHA-256 is {actual}, the file records {recorded} (changed on disk or in transfer \
                 since it was written); use another copy"
            ),
        ));
    }
    Ok(Some(recorded))
}

/// The safetensors file `bytes` with its JSON header's keys sorted, so that identical
/// weights give identical files: burn's store writes the `__metadata__` map in hash
/// order, which differs from one process (and one map) to the next. The tensor data's
/// SHA-256 is recorded in the metadata ([`DIGEST_KEY`]). The tensor data
/// and their offsets are untouched; the header is padded with spaces to 8 bytes as the
/// format recommends. Written here because neither burn nor the safetensors crate
/// offers a canonical header order.
fn with_sorted_header(bytes: &[u8]) -> std::result::Result<Vec<u8>, String> {
    let len_bytes: [u8; 8] = bytes.get(..8).and_then(|b| b.try_into().ok()).ok_or("shorter than a safetensors header")?;
    let n = usize::try_from(u64::from_le_bytes(len_bytes)).map_err(|e| e.to_string())?;
    let header = bytes.get(8..8 + n).ok_or("header longer than the file")?;
    // serde_json's map is a BTreeMap (no `preserve_order`): parsing sorts every level.
    let mut value: serde_json::Value = serde_json::from_slice(header).map_err(|e| e.to_string())?;
    let hex = sha256_hex(&bytes[8 + n..]);
    let metadata =
        value.as_object_mut().ok_or("a header that is not a JSON object")?.entry("__metadata__").or_insert(serde_json::json!({}));
    metadata.as_object_mut().ok_or("a __metadata__ that is not a JSON object")?.insert(DIGEST_KEY.to_string(), hex.into());
    let mut sorted = serde_json::to_vec(&value).map_err(|e| e.to_string())?;
    sorted.resize(sorted.len().div_ceil(8) * 8, b' ');
    let mut out = Vec::with_capacity(8 + sorted.len() + bytes.len() - 8 - n);
    out.extend_from_slice(&(sorted.len() as u64).to_le_bytes());
    out.extend_from_slice(&sorted);
    out.extend_from_slice(&bytes[8 + n..]);
    Ok(out)
}

/// Reads only the metadata header of a checkpoint.
pub fn read_checkpoint_meta(path: &Path) -> Result<CheckpointMeta> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    meta_from_bytes(path, &bytes)
}

fn meta_from_bytes(path: &Path, bytes: &[u8]) -> Result<CheckpointMeta> {
    let (_, header) = safetensors::SafeTensors::read_metadata(bytes)
        .map_err(|e| Error::format(path, format!("not a readable checkpoint (corrupt or truncated safetensors): {e}")))?;
    let json = header.metadata().as_ref().and_then(|m| m.get(META_KEY)).ok_or_else(|| {
        Error::format(path, format!("a safetensors file without the {META_KEY:?} header: not an indoor-geonet checkpoint"))
    })?;
    let meta: CheckpointMeta = serde_json::from_str(json).map_err(|e| Error::format(path, format!("unreadable checkpoint header: {e}")))?;
    if meta.format != CHECKPOINT_FORMAT {
        return Err(Error::format(path, format!("checkpoint format {:?}, this build reads {CHECKPOINT_FORMAT:?}", meta.format)));
    }
    Ok(meta)
}

/// Loads a checkpoint onto `device`. With `expected`, a checkpoint of another
/// architecture is refused with a message that names each differing field.
pub fn load_checkpoint(path: &Path, device: &Device, expected: Option<&ModelConfig>) -> Result<(GeoNetModel, CheckpointMeta)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let meta = meta_from_bytes(path, &bytes)?;
    check_digest(path, &bytes)?;
    if let Some(expected) = expected {
        refuse_other_architecture(path, expected, &meta.model)?;
    }
    Ok((weights_from_bytes(path, bytes, &meta, device)?, meta))
}

/// Loads a checkpoint's weights as the initial weights of a model of configuration
/// `expected` that may take another input size: the networks' weights do not depend on
/// it (every layer is convolutional and PoseNet averages its output over the image), so
/// a model trained at 64x48 can continue at 128x96. Every other field (encoder, snippet
/// length, decoder, disparity heads) must match, as in [`load_checkpoint`]. The returned
/// metadata carries `expected`'s height and width.
pub fn load_checkpoint_any_size(path: &Path, device: &Device, expected: &ModelConfig) -> Result<(GeoNetModel, CheckpointMeta)> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    let mut meta = meta_from_bytes(path, &bytes)?;
    check_digest(path, &bytes)?;
    refuse_other_architecture(path, &ModelConfig { height: meta.model.height, width: meta.model.width, ..expected.clone() }, &meta.model)?;
    let model = weights_from_bytes(path, bytes, &meta, device)?;
    (meta.model.height, meta.model.width) = (expected.height, expected.width);
    Ok((model, meta))
}

/// Refuses a checkpoint whose tensor data does not match its recorded digest; one
/// without a digest (written before them) loads, with a note.
fn check_digest(path: &Path, bytes: &[u8]) -> Result<()> {
    if recorded_digest(path, bytes)?.is_none() {
        eprintln!("note: {} records no digest of its tensor data (written before digests): loaded unchecked", path.display());
    }
    Ok(())
}

/// An error naming each field in which `found` (the checkpoint's) differs from `expected`.
fn refuse_other_architecture(path: &Path, expected: &ModelConfig, found: &ModelConfig) -> Result<()> {
    let diffs = config_differences(expected, found);
    if diffs.is_empty() {
        return Ok(());
    }
    Err(Error::format(path, format!("checkpoint of another architecture: {}", diffs.join("; "))))
}

/// The networks of `meta`'s configuration with the weights of the checkpoint file
/// `bytes` (read from `path`, named in errors).
fn weights_from_bytes(path: &Path, bytes: Vec<u8>, meta: &CheckpointMeta, device: &Device) -> Result<GeoNetModel> {
    meta.model.validate().map_err(|e| Error::format(path, e.to_string()))?;
    let mut model = meta.model.init(device);
    let mut store = SafetensorsStore::from_bytes(Some(bytes)).skip_enum_variants(true);
    let result =
        model.load_from(&mut store).map_err(|e| Error::format(path, format!("not a readable checkpoint (corrupt or truncated): {e}")))?;
    if !result.errors.is_empty() || !result.missing.is_empty() {
        let missing: Vec<&str> = result.missing.iter().map(|(p, _)| p.as_str()).take(5).collect();
        return Err(Error::format(
            path,
            format!(
                "checkpoint does not match its own header: {} errors, missing tensors {:?}{}",
                result.errors.len(),
                missing,
                if result.errors.is_empty() { String::new() } else { format!(", first error: {}", result.errors[0]) }
            ),
        ));
    }
    Ok(model)
}

/// Human-readable differences between two model configurations (`field: a vs b`).
pub(crate) fn config_differences(expected: &ModelConfig, found: &ModelConfig) -> Vec<String> {
    let a = serde_json::to_value(expected).expect("config serialises");
    let b = serde_json::to_value(found).expect("config serialises");
    let mut out = Vec::new();
    diff_values("", &a, &b, &mut out);
    out
}

fn diff_values(prefix: &str, a: &serde_json::Value, b: &serde_json::Value, out: &mut Vec<String>) {
    match (a, b) {
        (serde_json::Value::Object(x), serde_json::Value::Object(y)) => {
            for (k, va) in x {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                match y.get(k) {
                    Some(vb) => diff_values(&key, va, vb, out),
                    None => out.push(format!("{key}: expected {va}, missing")),
                }
            }
            // Fields left out when at their defaults (e.g. `pose_encoder`) are missing
            // from the expected side only.
            for (k, vb) in y.iter().filter(|(k, _)| !x.contains_key(*k)) {
                let key = if prefix.is_empty() { k.clone() } else { format!("{prefix}.{k}") };
                out.push(format!("{key}: expected the default, checkpoint has {vb}"));
            }
        }
        _ if a != b => out.push(format!("{prefix}: expected {a}, checkpoint has {b}")),
        _ => {}
    }
}
