//! Benchmarks (`indoor-geonet bench`): the cases issue 8 measures against PyTorch, timed
//! on this build. Each case runs in a child process of its own so that its peak memory
//! (`VmHWM` of /proc/self/status, Linux) is its own.

use std::time::Instant;

use burn::module::Module;
use burn::optim::AdamConfig;
use burn::tensor::{Device, Distribution, Tensor};
use serde::Serialize;

use std::path::Path;

use crate::data::synth::{SynthConfig, SynthSequence};
use crate::data::{Augmentation, Loader, LoaderConfig, PrepareConfig, SequenceReader, SnippetDataset, TumReader, prepare};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::infer::SnippetBatch;
use crate::loss::{LossConfig, ScaleBatch, total_loss};
use crate::model::{EncoderKind, ModelConfig, Precision};
use crate::train::{FusedAdam, LearningRates, intrinsics_at_scale, optimisation_step};

mod compare;
pub use compare::{DeviceComparison, compare_devices};

/// The benchmark cases. A `_HxW` suffix sets the image size (default 144x256); the
/// training steps at the recipe's sizes (`_48x64`, `_96x128`) use the recipe's loss (see
/// [`case_loss`]). `train_step_tiny_n3_b4_multi` is `train_step_tiny_n3_b4` with each
/// batch split over the devices of `bench --devices` (at least two; [`run_case_on`]).
/// `sgemm_2048` times one 2048x2048 product: the machine's practical
/// ceiling for the products convolutions are lowered to.
pub const CASES: [&str; 22] = [
    "depth_infer_resnet50_b1",
    "depth_infer_resnet50_b4",
    "depth_infer_tiny_b1",
    "depth_infer_tiny_b4",
    "depth_infer_resnet50_b1_bf16",
    "depth_infer_resnet50_b4_bf16",
    "depth_infer_tiny_b1_bf16",
    "depth_infer_tiny_b4_bf16",
    "depth_infer_lite0_b1",
    "loss_layer_fwd_bwd",
    "train_step_resnet50_n5_b4",
    "train_step_tiny_n3_b4",
    "train_step_resnet50_n5_b4_bf16",
    "train_step_tiny_n3_b4_bf16",
    "train_step_lite0_n3_b4",
    "train_step_tiny_n3_b4_48x64",
    "train_step_tiny_n3_b4_96x128",
    "train_step_lite0_n3_b4_96x128",
    "train_step_tiny_n3_b4_multi",
    "adam_step_resnet50_n5",
    "data_loading",
    "sgemm_2048",
];

/// The side of the `sgemm_2048` case's square matrices.
const SGEMM_N: usize = 2048;

/// One case's result.
#[derive(Debug, Clone, Serialize)]
pub struct BenchResult {
    /// Case name.
    pub case: String,
    /// Median wall time of one iteration, seconds.
    pub seconds: f64,
    /// Iterations timed (after one warm-up).
    pub iterations: usize,
    /// Samples (images or snippets) per iteration.
    pub samples: usize,
    /// Peak resident memory of the process that ran the case, MiB (Linux), if known.
    pub peak_mib: Option<f64>,
    /// Worker threads of the CPU backend.
    pub threads: usize,
    /// Floating-point operations per iteration, GFLOP, where this side counts them
    /// (`sgemm_2048`: 2 n^3); the PyTorch reference counts every case's.
    pub gflop: Option<f64>,
}

/// The image size `(height, width)` of a case: its `_HxW` suffix, else 144x256.
pub fn case_size(case: &str) -> (usize, usize) {
    let last = case.rsplit('_').next().unwrap_or_default();
    match last.split_once('x').map(|(h, w)| (h.parse(), w.parse())) {
        Some((Ok(h), Ok(w))) => (h, w),
        _ => (144, 256),
    }
}

/// The loss of a training-step case: the paper's at 144x256; at the recipe's sizes the
/// recipe's (docs/7scenes/recipe.toml: the finest scale only, smoothness weight 0.05).
pub fn case_loss(case: &str) -> LossConfig {
    let mut loss = LossConfig::default();
    if case_size(case) != (144, 256) {
        loss.num_scales = 1;
        loss.smoothness_weight = 0.05;
    }
    loss
}

fn peak_mib() -> Option<f64> {
    let status = std::fs::read_to_string("/proc/self/status").ok()?;
    let line = status.lines().find(|l| l.starts_with("VmHWM:"))?;
    let kb: f64 = line.split_whitespace().nth(1)?.parse().ok()?;
    Some(kb / 1024.0)
}

fn time(iterations: usize, mut f: impl FnMut()) -> f64 {
    f();
    let mut t: Vec<f64> = (0..iterations)
        .map(|_| {
            let s = Instant::now();
            f();
            s.elapsed().as_secs_f64()
        })
        .collect();
    t.sort_by(|a, b| a.total_cmp(b));
    t[t.len() / 2]
}

/// Times `iterations` training steps (after one warm-up) from `model`, each `step`
/// taking the model and returning the next; a failure is returned after the timing (the
/// step after it restarts from the model it failed on; the last failure is the one kept).
fn time_steps(
    iterations: usize,
    model: crate::model::GeoNetModel,
    mut step: impl FnMut(crate::model::GeoNetModel) -> Result<crate::model::GeoNetModel>,
) -> Result<f64> {
    let mut model = Some(model);
    let mut failure = None;
    let s = time(iterations, || {
        let m = model.take().expect("model");
        match step(m.clone()) {
            Ok(next) => model = Some(next),
            Err(e) => {
                failure = Some(e);
                model = Some(m);
            }
        }
    });
    failure.map_or(Ok(s), Err)
}

fn snippet_batch(n: usize, b: usize, h: usize, w: usize, device: &Device) -> SnippetBatch {
    let frames: Vec<f32> = (0..b * n * 3 * h * w).map(|i| ((i * 2654435761usize) % 1000) as f32 / 500.0 - 1.0).collect();
    let k = vec![Intrinsics::new(0.58 * w as f64, 1.92 * h as f64, w as f64 / 2.0, h as f64 / 2.0); b];
    SnippetBatch::from_host(&frames, [b, n, 3, h, w], &k, None, device)
}

/// Snippets of the `data_loading` case: a prepared dataset (`--data`), else 5-frame
/// snippets at 144x256 of a synthetic corridor written to a temporary folder.
fn loading_dataset(data: Option<&Path>) -> Result<(SnippetDataset, Option<tempfile::TempDir>)> {
    if let Some(dir) = data {
        return Ok((SnippetDataset::open(dir, "train", None)?, None));
    }
    let tmp = tempfile::tempdir().map_err(|e| Error::io(std::env::temp_dir(), e))?;
    let seq = tmp.path().join("corridor");
    SynthSequence::new(SynthConfig { frames: 60, width: 256, height: 144, ..Default::default() })?.write_tum(&seq, false)?;
    let mut p = PrepareConfig::new(tmp.path().join("prepared"));
    p.val_fraction = 0.0;
    let readers: Vec<Box<dyn SequenceReader>> = vec![Box::new(TumReader::open(&seq, None)?)];
    prepare(&readers, &p)?;
    Ok((SnippetDataset::open(&tmp.path().join("prepared"), "train", None)?, Some(tmp)))
}

/// The training optimizer (fused Adam); `INDOOR_GEONET_BURN_ADAM=1` selects burn's Adam
/// for comparison.
fn adam_for_bench() -> burn::optim::ModuleOptimizer {
    if crate::switches::Switch::BurnAdam.is_set() {
        AdamConfig::new().with_epsilon(1e-8).init()
    } else {
        FusedAdam::new(0.9, 0.999, 1e-8).init()
    }
}

/// A random gradient (on the non-autodiff `device`) for every trainable parameter.
fn random_gradients(module: &impl Module, device: &Device) -> burn::optim::GradientsParams {
    struct Collect<'a> {
        grads: burn::optim::GradientsParams,
        device: &'a Device,
    }
    impl burn::module::ModuleVisitor for Collect<'_> {
        fn visit_float<const D: usize>(&mut self, param: &burn::module::Param<Tensor<D>>) {
            let value = param.val();
            if value.is_require_grad() {
                self.grads.register::<D>(param.id, Tensor::<D>::random(value.shape(), Distribution::Uniform(-1e-3, 1e-3), self.device));
            }
        }
    }
    let mut c = Collect { grads: burn::optim::GradientsParams::new(), device };
    module.visit(&mut c);
    c.grads
}

/// The model of a `depth_infer_*` or `train_step_*` case: ResNet-50 with N = 5, the
/// tiny encoder with N = 3, or EfficientNet-Lite0 for DepthNet and PoseNet with N = 3.
fn case_model(case: &str) -> ModelConfig {
    if case.contains("resnet50") {
        return ModelConfig::new(EncoderKind::Resnet50);
    }
    let lite = case.contains("lite0");
    let mut config = ModelConfig::new(if lite { EncoderKind::EfficientnetLite0 } else { EncoderKind::Tiny });
    config.snippet_len = 3;
    if lite {
        config.pose_encoder = crate::model::PoseEncoderKind::EfficientnetLite0;
    }
    config
}

/// Runs one case in this process on `device` (the loader case on the CPU whatever it
/// is); `data` is the prepared dataset of `data_loading`.
pub fn run_case(case: &str, iterations: usize, data: Option<&Path>, device: &Device) -> Result<BenchResult> {
    run_case_on(case, iterations, data, std::slice::from_ref(device))
}

/// [`run_case`] with several devices: `train_step_tiny_n3_b4_multi` splits each batch
/// over all of them (the first the main device); every other case runs on the first.
pub fn run_case_on(case: &str, iterations: usize, data: Option<&Path>, devices: &[Device]) -> Result<BenchResult> {
    let (h, w) = case_size(case);
    let Some(device) = devices.first().cloned() else {
        return Err(Error::invalid("--devices", "no device"));
    };
    let mut gflop = None;
    let (seconds, samples) = match case {
        _ if case.starts_with("depth_infer_") && CASES.contains(&case) => {
            let b = if case.contains("_b4") { 4 } else { 1 };
            let model = case_model(case).init(&device).valid();
            // Batch norm folded into the convolutions, as `predict` runs it (and the
            // convolution weights in bf16 for the `_bf16` cases, as `predict --precision
            // bf16`); INDOOR_GEONET_BENCH_NO_FOLD=1 times the unfolded f32 network.
            let model = if crate::switches::Switch::BenchNoFold.is_set() {
                model
            } else {
                model.for_inference(if case.ends_with("_bf16") { Precision::Bf16 } else { Precision::F32 })
            };
            let x = Tensor::<4>::random([b, 3, h, w], Distribution::Uniform(-1.0, 1.0), &device);
            (time(iterations, || drop(model.predict_depth(x.clone()).into_data())), b)
        }
        "loss_layer_fwd_bwd" => {
            let ad = device.clone().autodiff();
            let (n, b) = (5, 4);
            let batch = snippet_batch(n, b, h, w, &ad);
            let config = LossConfig::default();
            let s = time(iterations, || {
                let scales: Vec<ScaleBatch> = (0..4)
                    .map(|k| {
                        let size = [h >> k, w >> k];
                        let frames: Vec<Tensor<4>> = batch
                            .frames
                            .iter()
                            .map(|f| if k == 0 { f.clone() } else { burn::tensor::module::adaptive_avg_pool2d(f.clone(), size) })
                            .collect();
                        let disps = (0..n)
                            .map(|_| Tensor::<4>::random([b, 1, size[0], size[1]], Distribution::Uniform(0.2, 1.0), &ad).require_grad())
                            .collect();
                        ScaleBatch { frames, disps, intrinsics: intrinsics_at_scale(batch.intrinsics.clone(), k), depth_gt: None }
                    })
                    .collect();
                let poses: Vec<Tensor<3>> = (0..n - 1)
                    .map(|_| {
                        crate::geometry::pose_vec_to_transform(
                            Tensor::<2>::random([b, 6], Distribution::Uniform(-0.02, 0.02), &ad).require_grad(),
                        )
                    })
                    .collect();
                let terms = total_loss(&scales, &poses, &config);
                drop(terms.total.backward());
            });
            (s, b)
        }
        "train_step_tiny_n3_b4_multi" => {
            if devices.len() < 2 {
                return Err(Error::invalid(
                    "--devices",
                    format!("{case} splits each batch over several devices: give at least two, e.g. --devices cpu,wgpu"),
                ));
            }
            let ad: Vec<Device> = devices.iter().map(|d| d.clone().autodiff()).collect();
            let config = case_model(case);
            let batch = snippet_batch(config.snippet_len, 4, h, w, &ad[0]);
            let ranges = crate::train::split_batch(4, ad.len())?;
            let shares: Vec<f64> = ranges.iter().map(|r| r.len() as f64 / 4.0).collect();
            let (loss, rates, mut optim) = (case_loss(case), LearningRates::uniform(2e-4), adam_for_bench());
            let s = time_steps(iterations, config.init(&ad[0]), |m| {
                // The split is part of the step (as in `train`).
                let parts: Vec<SnippetBatch> = ranges.iter().zip(&ad).map(|(r, d)| batch.part(r.clone(), d)).collect();
                crate::train::multi_device_step(m, &mut optim, &parts, &ad, &shares, &loss, rates, 1, "bench").map(|(next, _)| next)
            })?;
            (s, 4)
        }
        _ if case.starts_with("train_step_") && CASES.contains(&case) => {
            // `_bf16`: the products in bf16, as `train --precision bf16`.
            let bf16 = case.ends_with("_bf16");
            if bf16 && !(crate::model::bf16_products_supported() && crate::cpu::is_flex(&device)) {
                return Err(Error::invalid(
                    "--cases",
                    format!("{case} needs the cpu device's dedicated convolution (not INDOOR_GEONET_GENERIC_KERNELS or _BURN_CONV)"),
                ));
            }
            let ad = device.clone().autodiff();
            let config = case_model(case);
            let batch = snippet_batch(config.snippet_len, 4, h, w, &ad);
            let (loss, rates, mut optim) = (case_loss(case), LearningRates::uniform(2e-4), adam_for_bench());
            let s = time_steps(iterations, config.init(&ad), |m| {
                crate::model::with_bf16_products(bf16, || optimisation_step(m, &mut optim, &batch, &loss, rates, 1, "bench"))
                    .map(|(next, _)| next)
            })?;
            (s, 4)
        }
        "adam_step_resnet50_n5" => {
            // The optimizer update alone for every trainable parameter of the paper's
            // model (DepthNet ResNet-50 + PoseNet N = 5, 34.1M), random gradients.
            let ad = device.clone().autodiff();
            let mut config = ModelConfig::new(EncoderKind::Resnet50);
            config.snippet_len = 5;
            let mut model = Some(config.init(&ad));
            let mut optim = adam_for_bench();
            // Gradients drawn before timing (one set per iteration and the warm-up).
            let mut pool: Vec<_> = (0..=iterations).map(|_| random_gradients(model.as_ref().expect("model"), &device)).collect();
            let s = time(iterations, || {
                let m = model.take().expect("model");
                model = Some(optim.step(2e-4, m, pool.pop().expect("one gradient set per iteration")));
            });
            (s, 1)
        }
        "data_loading" => {
            // Batches of 4 decoded, augmented (GeoNet's scale/crop and colour changes) and
            // collated by the background loader, consumed as fast as they come: the time
            // per batch of a pass of 8 batches.
            let (dataset, _tmp) = loading_dataset(data)?;
            let mut config = LoaderConfig::new(4);
            config.augment = Some(Augmentation::default());
            let loader = Loader::new(dataset, config)?;
            let batches = loader.batches_per_epoch().min(8);
            if batches == 0 {
                return Err(Error::invalid("--data", "the dataset has fewer than 4 training snippets"));
            }
            let mut epoch = 0;
            let mut failure = None;
            let s = time(iterations, || {
                epoch += 1;
                for b in loader.epoch(epoch).take(batches) {
                    if let Err(e) = b {
                        failure = Some(e);
                    }
                }
            });
            if let Some(e) = failure {
                return Err(e);
            }
            (s / batches as f64, 4)
        }
        "sgemm_2048" => {
            let a = Tensor::<2>::random([SGEMM_N, SGEMM_N], Distribution::Uniform(-1.0, 1.0), &device);
            let b = Tensor::<2>::random([SGEMM_N, SGEMM_N], Distribution::Uniform(-1.0, 1.0), &device);
            gflop = Some(2.0 * (SGEMM_N as f64).powi(3) / 1e9);
            (time(iterations, || drop(a.clone().matmul(b.clone()).sum().into_data())), 1)
        }
        other => return Err(Error::invalid("--case", format!("unknown case {other:?}; expected one of {}", CASES.join(", ")))),
    };
    Ok(BenchResult {
        case: case.to_string(),
        seconds,
        iterations,
        samples,
        peak_mib: peak_mib(),
        threads: rayon::current_num_threads(),
        gflop,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn case_sizes_and_losses() {
        assert_eq!(case_size("train_step_tiny_n3_b4_48x64"), (48, 64));
        assert_eq!(case_size("train_step_lite0_n3_b4_96x128"), (96, 128));
        assert_eq!(case_size("train_step_tiny_n3_b4"), (144, 256));
        assert_eq!(case_size("depth_infer_tiny_b4_bf16"), (144, 256));
        let recipe = case_loss("train_step_tiny_n3_b4_48x64");
        assert_eq!((recipe.num_scales, recipe.smoothness_weight), (1, 0.05));
        assert_eq!(case_loss("train_step_tiny_n3_b4").num_scales, LossConfig::default().num_scales);
        // Every training case has a size its networks accept (a multiple of 16).
        for case in CASES.iter().filter(|c| c.starts_with("train_step_")) {
            let (h, w) = case_size(case);
            assert!(h % 16 == 0 && w % 16 == 0, "{case}");
        }
    }
}
