//! Fixtures shared by the end-to-end tests: tiny synthetic datasets and fast training
//! configurations.

#![allow(dead_code)]

use std::ffi::OsStr;
use std::path::{Path, PathBuf};
use std::process::Command;

use indoor_geonet::data::synth::{SceneKind, SynthConfig, SynthSequence};
use indoor_geonet::data::{PrepareConfig, SequenceReader, TumReader, prepare};
use indoor_geonet::train::TrainConfig;

/// Frame size of the test datasets (the smallest the networks take comfortably).
pub const H: usize = 48;
/// Frame width of the test datasets.
pub const W: usize = 64;

/// Renders `frames` synthetic frames per scene and prepares 3-frame snippets at HxW.
pub fn tiny_dataset(dir: &Path, frames: usize) -> PathBuf {
    let mut readers: Vec<Box<dyn SequenceReader>> = Vec::new();
    for (i, scene) in [SceneKind::Corridor, SceneKind::Room].into_iter().enumerate() {
        let seq_dir = dir.join(format!("seq{i}"));
        let config = SynthConfig { frames, width: 2 * W, height: 2 * H, seed: i as u64 + 1, scene, samples: 1, ..Default::default() };
        SynthSequence::new(config).unwrap().write_tum(&seq_dir, false).unwrap();
        readers.push(Box::new(TumReader::open(&seq_dir, None).unwrap()));
    }
    let out = dir.join("prepared");
    let mut p = PrepareConfig::new(&out);
    p.snippet_len = 3;
    p.stride = 2;
    p.height = H;
    p.width = W;
    p.val_fraction = 0.15;
    prepare(&readers, &p).unwrap();
    out
}

/// The `.rs` files under `dir`, recursively, in no particular order; without the test
/// code (`tests/` folders, `tests.rs` files) unless `with_tests`.
pub fn rust_files(dir: &Path, with_tests: bool) -> Vec<PathBuf> {
    let mut out = Vec::new();
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        let test_code = path.file_name().is_some_and(|n| n == "tests" || n == "tests.rs");
        if test_code && !with_tests {
            continue;
        }
        if path.is_dir() {
            out.extend(rust_files(&path, with_tests));
        } else if path.extension().is_some_and(|e| e == "rs") {
            out.push(path);
        }
    }
    out
}

/// The seed of the tests that assert what a model learned: 0, or
/// `INDOOR_GEONET_TEST_SEED` when it is set (`scripts/seed-sweep.sh` runs those tests
/// on several). A CPU that takes other SIMD paths (AVX-512 against AVX2) rounds
/// differently and so trains like another seed: such a test must hold on every seed of
/// the sweep, not only on the one this machine draws.
pub fn test_seed() -> u64 {
    match std::env::var("INDOOR_GEONET_TEST_SEED") {
        Ok(s) => s.trim().parse().unwrap_or_else(|_| panic!("INDOOR_GEONET_TEST_SEED={s:?}: expected a non-negative integer")),
        Err(_) => 0,
    }
}

/// A fast configuration: [`TrainConfig::small`] on 2 threads, seeded by [`test_seed`].
pub fn fast_config(data: &Path, out: &Path, steps: u64) -> TrainConfig {
    let mut c = TrainConfig::small(data, out, steps);
    c.seed = test_seed();
    c.checkpoint_every = 1000;
    c.threads = 2;
    c
}

/// The `indoor-geonet` binary under test.
pub fn bin() -> Command {
    Command::new(env!("CARGO_BIN_EXE_indoor-geonet"))
}

/// Runs `cmd`, asserting success; returns its standard error.
#[track_caller]
pub fn run_ok(cmd: &mut Command) -> String {
    let out = cmd.output().unwrap();
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(out.status.success(), "{cmd:?} failed: {stderr}");
    stderr
}

/// Runs the binary with `args`, asserting success; returns its standard output followed
/// by its standard error (the commands print results on the one, progress and warnings
/// on the other).
#[track_caller]
pub fn run_args_ok<S: AsRef<OsStr>>(args: &[S]) -> String {
    let out = bin().args(args).output().expect("run indoor-geonet");
    let stderr = String::from_utf8_lossy(&out.stderr);
    let shown: Vec<_> = args.iter().map(|a| a.as_ref().to_string_lossy()).collect();
    assert!(out.status.success(), "indoor-geonet {shown:?} failed: {stderr}");
    String::from_utf8_lossy(&out.stdout).into_owned() + &stderr
}

/// Runs the binary with `args`, asserting that it refuses them (exit status 2, the
/// status of every error a user can mend); returns its standard error.
#[track_caller]
pub fn run_args_err<S: AsRef<OsStr>>(args: &[S]) -> String {
    let out = bin().args(args).output().expect("run indoor-geonet");
    let stderr = String::from_utf8_lossy(&out.stderr).into_owned();
    let shown: Vec<_> = args.iter().map(|a| a.as_ref().to_string_lossy()).collect();
    assert_eq!(out.status.code(), Some(2), "indoor-geonet {shown:?} should fail: {stderr}");
    stderr
}

/// Writes a freshly initialised tiny checkpoint (3-frame snippets, `[height, width]`
/// input) to `path` with `model init`, and returns the path.
pub fn init_tiny_checkpoint(path: &Path, [height, width]: [usize; 2]) -> PathBuf {
    let (h, w) = (height.to_string(), width.to_string());
    run_ok(bin().args(["model", "init", "--encoder", "tiny", "--snippet-len", "3", "--height", &h, "--width", &w, "--out"]).arg(path));
    path.to_path_buf()
}

/// Every tensor of the checkpoint at `path` (loaded first, so that it is a valid one),
/// flattened in the order of the sorted tensor names.
pub fn weights(path: &Path) -> Vec<f32> {
    indoor_geonet::model::load_checkpoint(path, &burn::tensor::Device::flex(), None).unwrap();
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut names: Vec<String> = st.names().into_iter().map(String::from).collect();
    names.sort();
    names
        .iter()
        .flat_map(|n| {
            st.tensor(n).unwrap().data().chunks_exact(4).map(|c| f32::from_le_bytes([c[0], c[1], c[2], c[3]])).collect::<Vec<_>>()
        })
        .collect()
}

/// The largest absolute difference between two weight lists of one model.
pub fn max_abs_diff(a: &[f32], b: &[f32]) -> f32 {
    assert_eq!(a.len(), b.len());
    a.iter().zip(b).map(|(x, y)| (x - y).abs()).fold(0f32, f32::max)
}

/// Every tensor of the checkpoint at `path` but the batch-norm running statistics, by
/// name, sorted: what training's optimiser changes (burn syncs the running statistics
/// lazily, when a checkpoint is written).
pub fn learned_tensors(path: &Path) -> Vec<(String, Vec<u8>)> {
    let bytes = std::fs::read(path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let mut out: Vec<(String, Vec<u8>)> = st
        .names()
        .into_iter()
        .filter(|n| !n.contains("running_"))
        .map(|n| (n.to_string(), st.tensor(n).unwrap().data().to_vec()))
        .collect();
    out.sort();
    assert!(out.len() > 10, "{}: {} learned tensors", path.display(), out.len());
    out
}
