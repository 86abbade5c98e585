//! Interrupted training resumes exactly: same step counter, optimizer state restored,
//! and a half-written checkpoint is never loaded.

mod common;

use indoor_geonet::train::run_state::{checkpoint_paths, complete_checkpoints};
use indoor_geonet::train::{TrainInvocation, train};

/// Training seeds the tensor backend's generator, which is process-wide: two runs in
/// parallel test threads would draw their initial weights from it in turn, and neither
/// would be reproducible. The tests of this file train one at a time.
static ONE_RUN_AT_A_TIME: std::sync::Mutex<()> = std::sync::Mutex::new(());

/// An 8-step run on a tiny dataset in `dir`, checkpointing every 4 steps, never
/// validating before its end: the run the tests interrupt and resume.
fn eight_step_config(dir: &std::path::Path) -> indoor_geonet::train::TrainConfig {
    let data = common::tiny_dataset(dir, 30);
    let mut c = common::fast_config(&data, &dir.join("straight"), 8);
    c.checkpoint_every = 4;
    c.validate_every = 100;
    c
}

#[test]
fn resume_continues_where_the_run_stopped() {
    let _serial = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();

    // One uninterrupted run of 8 steps.
    let straight = eight_step_config(dir.path());
    let a = train(&straight, &TrainInvocation::default()).unwrap();
    // A fresh run into that folder would overwrite it: refused, the run kept.
    let model_bytes = std::fs::read(&a.model_path).unwrap();
    let e = train(&straight, &TrainInvocation::default()).unwrap_err().to_string();
    assert!(e.contains("already holds a run") && e.contains("step 8") && e.contains("--resume"), "{e}");
    assert_eq!(std::fs::read(&a.model_path).unwrap(), model_bytes);

    // The same run stopped after 4 steps, then resumed to 8.
    let mut first = straight.clone();
    first.out_dir = dir.path().join("resumed");
    first.max_steps = 4;
    train(&first, &TrainInvocation::default()).unwrap();
    let ckpt = first.out_dir.join("checkpoints");
    assert_eq!(complete_checkpoints(&ckpt), vec![4]);

    // A newer checkpoint left half-written (no .json marker, a truncated record) must
    // be ignored.
    let [m, r, o, _] = checkpoint_paths(&ckpt, 6);
    std::fs::copy(checkpoint_paths(&ckpt, 4)[0].clone(), &m).unwrap();
    std::fs::write(&r, b"truncated").unwrap();
    std::fs::write(&o, b"truncated").unwrap();
    assert_eq!(complete_checkpoints(&ckpt), vec![4]);

    let mut second = first.clone();
    second.max_steps = 8;
    let b = train(&second, &TrainInvocation { resume: true, progress: false }).unwrap();
    assert_eq!(b.steps, 8);

    // The log continues the step counter.
    let log = std::fs::read_to_string(first.out_dir.join("log.jsonl")).unwrap();
    let steps: Vec<u64> = log
        .lines()
        .filter(|l| l.contains("\"kind\":\"train\""))
        .map(|l| serde_json::from_str::<serde_json::Value>(l).unwrap()["step"].as_u64().unwrap())
        .collect();
    assert_eq!(steps, vec![4, 5, 8]);

    // Same data order and the Adam moments restored: the same weights as the
    // uninterrupted run.
    let max_diff = common::max_abs_diff(&common::weights(&a.model_path), &common::weights(&b.model_path));
    assert!(max_diff < 1e-4, "resumed weights differ from the uninterrupted run by {max_diff}");
}

/// With a weight average (`optim.ema_decay`), `model.safetensors` is the average, not
/// the last weights, and a resumed run restores the average from its checkpoint: the
/// same average as the uninterrupted run.
#[test]
fn resume_restores_the_weight_average() {
    let _serial = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let mut straight = eight_step_config(dir.path());
    straight.optim.ema_decay = 0.9;
    let a = train(&straight, &TrainInvocation::default()).unwrap();
    let raw = common::weights(&checkpoint_paths(&straight.out_dir.join("checkpoints"), 8)[0]);
    let averaged = common::weights(&a.model_path);
    let moved = common::max_abs_diff(&raw, &averaged);
    assert!(moved > 1e-4, "the average equals the last weights (largest difference {moved})");

    let mut first = straight.clone();
    first.out_dir = dir.path().join("resumed");
    first.max_steps = 4;
    train(&first, &TrainInvocation::default()).unwrap();
    let ckpt = first.out_dir.join("checkpoints");
    assert!(indoor_geonet::train::run_state::average_path(&ckpt, 4).exists());
    let mut second = first.clone();
    second.max_steps = 8;
    let b = train(&second, &TrainInvocation { resume: true, progress: false }).unwrap();
    let resumed = common::weights(&b.model_path);
    let max_diff = common::max_abs_diff(&averaged, &resumed);
    assert!(max_diff < 1e-4, "the resumed average differs from the uninterrupted run's by {max_diff}");
}

/// A bf16 run (`precision = "bf16"`) records its precision, resumes to the same weights
/// as its uninterrupted twin, and ends near, but not at, the f32 run's weights.
#[test]
fn bf16_training_resumes_and_stays_near_the_f32_run() {
    let _serial = ONE_RUN_AT_A_TIME.lock().unwrap_or_else(|e| e.into_inner());
    let dir = tempfile::tempdir().unwrap();
    let f32_run = eight_step_config(dir.path());
    let a = train(&f32_run, &TrainInvocation::default()).unwrap();
    let mut straight = f32_run.clone();
    straight.precision = indoor_geonet::model::Precision::Bf16;
    straight.out_dir = dir.path().join("bf16");
    let b = train(&straight, &TrainInvocation::default()).unwrap();
    let recorded = std::fs::read_to_string(straight.out_dir.join("config.toml")).unwrap();
    assert!(recorded.lines().any(|l| l.trim() == "precision = \"bf16\""), "{recorded}");
    let (w32, w16) = (common::weights(&a.model_path), common::weights(&b.model_path));
    let rms = |a: &[f32], b: &[f32]| (a.iter().zip(b).map(|(x, y)| f64::from(x - y).powi(2)).sum::<f64>() / a.len() as f64).sqrt();
    let apart = rms(&w32, &w16);
    let moved = rms(&w32, &common::weights(&checkpoint_paths(&f32_run.out_dir.join("checkpoints"), 4)[0]));
    // bf16's weights differ from f32's, by less than f32's last four steps moved them.
    assert!(apart > 0.0 && apart < moved, "bf16 and f32 weights differ by {apart} (RMS); four steps move them by {moved}");

    let mut first = straight.clone();
    first.out_dir = dir.path().join("bf16-resumed");
    first.max_steps = 4;
    train(&first, &TrainInvocation::default()).unwrap();
    let mut second = first.clone();
    second.max_steps = 8;
    let c = train(&second, &TrainInvocation { resume: true, progress: false }).unwrap();
    let max_diff = common::max_abs_diff(&w16, &common::weights(&c.model_path));
    assert!(max_diff < 1e-4, "the resumed bf16 run differs from the uninterrupted one by {max_diff}");
}
