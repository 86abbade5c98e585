//! Training checkpoints that a run can resume from.
//!
//! A checkpoint of step S is four files in `<run>/checkpoints/`:
//! `step-S.safetensors` (the model, readable by every command), `step-S.record` (the
//! model with its parameter ids, which the optimizer state refers to), `step-S.optim`
//! (Adam's moments) and `step-S.json` (step, epoch, position in the epoch, best
//! validation score). A run with a weight average (`optim.ema_decay`) adds
//! `step-S.ema.safetensors`, the average. Each file is written atomically and the
//! `.json` last, so a checkpoint without its `.json` (an interrupted write) is never
//! loaded.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::optim::ModuleOptimizer;
use burn::store::ModuleRecord;
use burn::tensor::Bytes;

use crate::error::{Error, Result};
use crate::model::{CheckpointMeta, GeoNetModel, save_checkpoint};

/// Where a run is in its schedule.
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct RunPosition {
    /// Optimisation steps taken.
    pub step: u64,
    /// The epoch in progress (0-based).
    pub epoch: u64,
    /// Batches of that epoch already consumed.
    pub batch_in_epoch: usize,
    /// The best validation score so far (lower is better), if any.
    pub best_score: Option<f64>,
}

/// The files of the checkpoint of `step`.
pub fn checkpoint_paths(dir: &Path, step: u64) -> [PathBuf; 4] {
    let base = dir.join(format!("step-{step:08}"));
    ["safetensors", "record", "optim", "json"].map(|e| base.with_extension(e))
}

/// The weight average's file of the checkpoint of `step` (present when the run has one).
pub fn average_path(dir: &Path, step: u64) -> PathBuf {
    dir.join(format!("step-{step:08}.ema.safetensors"))
}

/// Writes a resumable checkpoint (with the weight average `average` when the run keeps
/// one); returns the path of its model file.
pub fn save_run_checkpoint(
    dir: &Path,
    model: &GeoNetModel,
    optim: &ModuleOptimizer,
    average: Option<&GeoNetModel>,
    meta: &CheckpointMeta,
    position: &RunPosition,
) -> Result<PathBuf> {
    std::fs::create_dir_all(dir).map_err(|e| Error::io(dir, e))?;
    let [model_path, record_path, optim_path, json_path] = checkpoint_paths(dir, position.step);
    save_checkpoint(&model_path, model, meta)?;
    if let Some(a) = average {
        save_checkpoint(&average_path(dir, position.step), a, meta)?;
    }
    let record = model.clone().into_record().into_bytes().map_err(|e| Error::format(&record_path, format!("could not serialise: {e}")))?;
    crate::io::write_atomic(&record_path, |w| w.write_all(&record))?;
    let optim_bytes = optim.into_bytes().map_err(|e| Error::format(&optim_path, format!("could not serialise: {e}")))?;
    crate::io::write_atomic(&optim_path, |w| w.write_all(&optim_bytes))?;
    let json = serde_json::to_vec_pretty(position).expect("position serialises");
    crate::io::write_atomic(&json_path, |w| w.write_all(&json))?;
    Ok(model_path)
}

/// The steps of the complete checkpoints in `dir` (those with their `.json`), ascending.
pub fn complete_checkpoints(dir: &Path) -> Vec<u64> {
    let mut steps: Vec<u64> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().to_string();
            name.strip_prefix("step-")?.strip_suffix(".json")?.parse::<u64>().ok()
        })
        .filter(|&s| checkpoint_paths(dir, s).iter().all(|p| p.exists()))
        .collect();
    steps.sort_unstable();
    steps
}

/// Loads the newest complete checkpoint of `dir` into `model` and `optim`.
/// Returns `None` when there is none.
pub fn load_latest(dir: &Path, model: GeoNetModel, optim: ModuleOptimizer) -> Result<Option<(GeoNetModel, ModuleOptimizer, RunPosition)>> {
    let Some(&step) = complete_checkpoints(dir).last() else {
        return Ok(None);
    };
    let [_, record_path, optim_path, json_path] = checkpoint_paths(dir, step);
    let read = |p: &Path| std::fs::read(p).map_err(|e| Error::io(p, e));
    let position: RunPosition =
        serde_json::from_slice(&read(&json_path)?).map_err(|e| Error::format(&json_path, format!("unreadable checkpoint state: {e}")))?;
    let record = ModuleRecord::from_bytes(Bytes::from_bytes_vec(read(&record_path)?))
        .map_err(|e| Error::format(&record_path, format!("corrupt model record: {e}")))?;
    let model = model
        .try_load_record(record)
        .map_err(|e| Error::format(&record_path, format!("the model record does not fit this configuration: {e}")))?;
    let optim = optim
        .from_bytes(Bytes::from_bytes_vec(read(&optim_path)?))
        .map_err(|e| Error::format(&optim_path, format!("corrupt optimizer state: {e}")))?;
    Ok(Some((model, optim, position)))
}

/// Deletes all but the newest `keep` complete checkpoints (and any incomplete
/// leftovers older than the newest complete one).
pub fn prune(dir: &Path, keep: usize) {
    let steps = complete_checkpoints(dir);
    if steps.len() > keep {
        for &s in &steps[..steps.len() - keep] {
            for p in checkpoint_paths(dir, s) {
                let _ = std::fs::remove_file(p);
            }
            let _ = std::fs::remove_file(average_path(dir, s));
        }
    }
}
