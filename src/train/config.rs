//! The training configuration: every option, with the paper's values as defaults.

use std::path::{Path, PathBuf};

use serde::{Deserialize, Serialize};

use crate::data::{Augmentation, Rectification};
use crate::device::DeviceSpec;
use crate::error::{Error, Result};
use crate::loss::LossConfig;
use crate::model::{EncoderKind, ModelConfig, PoseEncoderKind, Precision};

/// Training with or without ground-truth depth.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum TrainMode {
    /// Unsupervised (lambda_W = 0): view synthesis only (IndoorGeoNet-UnSup).
    #[default]
    Unsup,
    /// Weakly supervised: view synthesis plus L_W on valid ground-truth pixels
    /// (IndoorGeoNet-WSup).
    Wsup,
}

impl TrainMode {
    /// `unsup` or `wsup`.
    pub fn name(&self) -> &'static str {
        match self {
            TrainMode::Unsup => "unsup",
            TrainMode::Wsup => "wsup",
        }
    }
}

/// Adam's settings (SPEC "Training defaults"; no weight decay).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct OptimConfig {
    /// Learning rate (paper: 2e-4).
    pub lr: f64,
    /// Adam beta1 (paper: 0.9). Stored as f64 so that configs print what was typed;
    /// the optimiser runs in f32.
    pub beta1: f64,
    /// Adam beta2 (paper: 0.999).
    pub beta2: f64,
    /// Adam epsilon (PyTorch/TensorFlow: 1e-8; burn's default 1e-5 is not used).
    pub epsilon: f64,
    /// How the learning rate changes over the run (paper and GeoNet: constant).
    pub schedule: LrSchedule,
    /// Steps over which the learning rate ramps linearly from `lr / warmup_steps` up to
    /// `lr` before the schedule starts (0 = none, the paper's).
    pub warmup_steps: u64,
    /// Decay of an exponential moving average of the weights (Polyak averaging; 0 =
    /// off, the paper's): when set, validation, `best.safetensors` and
    /// `model.safetensors` use the average, `min(ema_decay, (1 + n) / (10 + n))` after
    /// n steps; training runs on the raw weights (`train::WeightAverage`). 0.99
    /// averages over about the last 100 steps.
    pub ema_decay: f64,
    /// PoseNet's learning rate as a multiple of DepthNet's (1 = one rate, the paper's;
    /// 0 = PoseNet frozen). Below 1, a weakly supervised run from a self-supervised
    /// model refines its poses instead of retraining them.
    pub pose_lr_scale: f64,
}

impl Default for OptimConfig {
    fn default() -> Self {
        Self {
            lr: 2e-4,
            beta1: 0.9,
            beta2: 0.999,
            epsilon: 1e-8,
            schedule: LrSchedule::Constant,
            warmup_steps: 0,
            ema_decay: 0.0,
            pose_lr_scale: 1.0,
        }
    }
}

/// The learning rates of one step: DepthNet's and PoseNet's (the same unless
/// `optim.pose_lr_scale` is set).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct LearningRates {
    /// DepthNet's learning rate.
    pub depth: f64,
    /// PoseNet's learning rate.
    pub pose: f64,
}

impl LearningRates {
    /// One learning rate for both networks.
    pub fn uniform(lr: f64) -> Self {
        Self { depth: lr, pose: lr }
    }
}

/// A learning-rate schedule over a run of known length.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum LrSchedule {
    /// `lr` throughout (the paper, GeoNet).
    Constant,
    /// Monodepth2's step decay: `lr`, then `lr / 10` for the last quarter of the steps
    /// (its 15 of 20 epochs).
    Step,
    /// Half a cosine from `lr` after the warm-up down to `lr / 100` at the last step
    /// (SGDR without restarts, Loshchilov and Hutter 2017).
    Cosine,
}

impl LrSchedule {
    /// Every schedule, in the order `--help` lists them.
    pub const ALL: [LrSchedule; 3] = [LrSchedule::Constant, LrSchedule::Step, LrSchedule::Cosine];

    /// The name configurations and the command line use (`constant`, `step`, `cosine`).
    pub fn name(self) -> &'static str {
        match self {
            LrSchedule::Constant => "constant",
            LrSchedule::Step => "step",
            LrSchedule::Cosine => "cosine",
        }
    }
}

impl std::str::FromStr for LrSchedule {
    type Err = String;
    fn from_str(s: &str) -> Result<Self, String> {
        crate::error::parse_by_name(s, Self::ALL, Self::name, "learning-rate schedule")
    }
}

impl std::fmt::Display for LrSchedule {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.write_str(self.name())
    }
}

impl OptimConfig {
    /// The learning rate of step `step` (1-based) of a run of `total_steps` steps.
    pub fn lr_at(&self, step: u64, total_steps: u64) -> f64 {
        let total = total_steps.max(1);
        let step = step.clamp(1, total);
        if step <= self.warmup_steps {
            return self.lr * step as f64 / self.warmup_steps as f64;
        }
        match self.schedule {
            LrSchedule::Constant => self.lr,
            LrSchedule::Step => {
                if 4 * (step - 1) >= 3 * total {
                    self.lr / 10.0
                } else {
                    self.lr
                }
            }
            LrSchedule::Cosine => {
                let span = total.saturating_sub(self.warmup_steps).max(1) as f64;
                let t = ((step - self.warmup_steps) as f64 / span).min(1.0);
                let floor = self.lr / 100.0;
                floor + (self.lr - floor) * 0.5 * (1.0 + (std::f64::consts::PI * t).cos())
            }
        }
    }

    /// DepthNet's and PoseNet's learning rates at step `step` of `total_steps`:
    /// [`Self::lr_at`], PoseNet's times `pose_lr_scale`.
    pub fn rates_at(&self, step: u64, total_steps: u64) -> LearningRates {
        let lr = self.lr_at(step, total_steps);
        LearningRates { depth: lr, pose: lr * self.pose_lr_scale }
    }
}

/// The architecture options of a run (see [`ModelConfig`]).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct ModelOptions {
    /// DepthNet encoder (paper: resnet50).
    pub encoder: EncoderKind,
    /// Frames per snippet (paper: 5). Read as `seq_len` too (configurations written
    /// before the name was unified).
    #[serde(alias = "seq_len")]
    pub snippet_len: usize,
    /// Input height (paper: 144).
    pub height: usize,
    /// Input width (paper: 256).
    pub width: usize,
    /// Batch norm in PoseNet's convolutions (GeoNet: true; false is SfMLearner's PoseNet).
    pub pose_batch_norm: bool,
    /// Direct photometric refinement of PoseNet's poses (iterations per pyramid level, 0
    /// = off, the paper's): see [`ModelConfig::pose_refine_iterations`].
    pub pose_refine_iterations: usize,
    /// PoseNet's encoder: `geonet` (the paper's) or `efficientnet-lite0` (Monodepth2's
    /// stacked-frame ImageNet encoder; see [`crate::model::PoseEncoderKind`]).
    pub pose_encoder: PoseEncoderKind,
    /// The factor on PoseNet's raw output (GeoNet: 0.01): see
    /// [`ModelConfig::pose_output_scale`].
    pub pose_output_scale: f64,
}

impl Default for ModelOptions {
    /// The paper's model ([`ModelConfig::new`] with ResNet-50), the one place its
    /// defaults are written.
    fn default() -> Self {
        let ModelConfig { depth, snippet_len, height, width, pose_batch_norm, pose_refine_iterations, pose_encoder, pose_output_scale } =
            ModelConfig::new(EncoderKind::Resnet50);
        Self {
            encoder: depth.encoder,
            snippet_len,
            height,
            width,
            pose_batch_norm,
            pose_refine_iterations,
            pose_encoder,
            pose_output_scale,
        }
    }
}

impl ModelOptions {
    /// The full model configuration.
    pub fn model_config(&self) -> ModelConfig {
        let mut c = ModelConfig::new(self.encoder);
        c.snippet_len = self.snippet_len;
        c.height = self.height;
        c.width = self.width;
        c.pose_batch_norm = self.pose_batch_norm;
        c.pose_refine_iterations = self.pose_refine_iterations;
        c.pose_encoder = self.pose_encoder;
        c.pose_output_scale = self.pose_output_scale;
        c
    }
}

/// Everything `indoor-geonet train` does, in one TOML file.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct TrainConfig {
    /// `unsup` or `wsup` (sets lambda_W to 0 or to `loss.supervision_weight`).
    pub mode: TrainMode,
    /// A prepared snippet dataset (`indoor-geonet prepare` output, or GeoNet's format).
    pub data: PathBuf,
    /// The run directory: config, log, loss curve and checkpoints go here.
    pub out_dir: PathBuf,
    /// Seed of weight initialisation and data order.
    pub seed: u64,
    /// The device to train on: `cpu` (burn's flex backend with this crate's kernels),
    /// `wgpu`, `wgpu:N`, `wgpu:cpu` or `cuda:N` (see [`crate::device::DeviceSpec`]).
    pub device: DeviceSpec,
    /// Data-parallel training over several devices (e.g. `["wgpu:0", "wgpu:1"]`): each
    /// batch split over them, the first the main device that holds the weights and the
    /// optimiser (see [`TrainConfig::training_devices`]; docs/training.md). Empty (the
    /// default): `device` alone.
    #[serde(skip_serializing_if = "Vec::is_empty")]
    pub devices: Vec<DeviceSpec>,
    /// Worker threads for the tensor backend and data loading (0 = all cores).
    pub threads: usize,
    /// The convolutions' arithmetic: `f32`, or `bf16` mixed precision (products of
    /// bf16-rounded inputs, weights and output gradients, accumulated in f32; master
    /// weights, Adam's state, batch norms and the losses f32; no loss scaling, bf16
    /// having f32's exponent range). `cpu` device only; see `docs/training.md`.
    pub precision: Precision,
    /// Samples per batch (paper: 4).
    pub batch_size: usize,
    /// Passes over the training split (paper: 20).
    pub epochs: usize,
    /// Stop after this many steps instead (0 = run all epochs).
    pub max_steps: u64,
    /// GeoNet's augmentation (random scale and crop, colour jitter); the authors'
    /// code trains without it.
    pub augment: bool,
    /// Monodepth2's random left-right mirror of whole snippets (probability 0.5; frames,
    /// depth, principal point and poses mirrored together, see
    /// [`crate::data::Augmentation::flip_prob`]), with or without `augment`. Off by
    /// default: GeoNet does not flip.
    pub flip: bool,
    /// Play snippets backwards with probability 0.5 (frames, depth and poses in reverse
    /// order, see [`crate::data::Augmentation::reverse_prob`]), with or without
    /// `augment`. Off by default.
    pub reverse: bool,
    /// Turn each neighbour of a training snippet by a random rotation of up to this
    /// many degrees about each axis, its depth and pose with it (see
    /// [`crate::data::Augmentation::rotate_deg`]), with or without `augment`. 0 (off) by
    /// default.
    pub rotate_deg: f64,
    /// Weak rectification of the training snippets (Bian et al. 2020): each neighbour
    /// turned to its reference's orientation before the networks see it, with the
    /// recording's rotations (`recorded`) or rotations estimated from the images
    /// (`estimated`); see [`crate::data::Rectification`]. `off` by default (the paper).
    pub rectify: Rectification,
    /// Log the loss terms every this many steps.
    pub log_every: u64,
    /// `loss.png` on a logarithmic loss axis (the terms differ by orders of magnitude);
    /// `false` for a linear one.
    pub loss_plot_log_y: bool,
    /// Write a checkpoint every this many steps (and at the end).
    pub checkpoint_every: u64,
    /// Checkpoints kept besides the best one.
    pub keep_last: usize,
    /// Validate every this many steps (0 = once per epoch).
    pub validate_every: u64,
    /// Validation samples used (0 = the whole validation split).
    pub max_val_samples: usize,
    /// Validation scores depth where the ground truth lies in [0.1 m, this], metres;
    /// unset: the dataset's depth range from its `snippets.json` (`prepare --max-depth`:
    /// indoor 10, KITTI 80), else 10. A weakly supervised run keeps its best
    /// checkpoint by this score.
    pub val_max_depth_m: Option<f64>,
    /// Initialise both networks from this checkpoint (e.g. the unsupervised model the
    /// weakly supervised one starts from, as in the paper).
    pub init_from: Option<PathBuf>,
    /// Before a weakly supervised run from `init_from`, multiply the initial model's
    /// depth and PoseNet's translations by the median ratio of recorded to predicted
    /// depth on the training split (`model::rescale_depth`), so that L_W does not have
    /// to move a self-supervised model's free scale while PoseNet lags behind. Off by
    /// default (the paper fine-tunes the model as it is); the demo and `experiment`
    /// turn it on.
    pub init_metric_scale: bool,
    /// ImageNet weights for the encoders of a fresh model: a torchvision ResNet state dict
    /// or the EfficientNet-Lite0 file (scripts/fetch-imagenet-weights.sh), imported into
    /// DepthNet's encoder and, with `model.pose_encoder = "efficientnet-lite0"`, PoseNet's.
    /// Ignored (with a note) when `init_from` is set: that run keeps its initial weights.
    pub imagenet: Option<PathBuf>,
    /// Architecture.
    pub model: ModelOptions,
    /// Loss weights and options.
    pub loss: LossConfig,
    /// Optimiser.
    pub optim: OptimConfig,
}

impl Default for TrainConfig {
    fn default() -> Self {
        Self {
            mode: TrainMode::Unsup,
            data: PathBuf::from("data/prepared"),
            out_dir: PathBuf::from("runs/unsup"),
            seed: 0,
            device: DeviceSpec::Cpu,
            devices: Vec::new(),
            threads: 0,
            precision: Precision::F32,
            batch_size: 4,
            epochs: 20,
            max_steps: 0,
            augment: false,
            flip: false,
            reverse: false,
            rotate_deg: 0.0,
            rectify: Rectification::Off,
            log_every: 10,
            loss_plot_log_y: true,
            checkpoint_every: 500,
            keep_last: 3,
            validate_every: 0,
            max_val_samples: 0,
            val_max_depth_m: None,
            init_from: None,
            init_metric_scale: false,
            imagenet: None,
            model: ModelOptions::default(),
            loss: LossConfig::default(),
            optim: OptimConfig::default(),
        }
    }
}

impl TrainConfig {
    /// The training loader's augmentation that `augment`, `flip`, `reverse` and
    /// `rotate_deg` ask for (GeoNet's with `augment`, each other switch alone without
    /// it; mirror and reversal with probability 0.5), or `None` when all are off.
    pub fn augmentation(&self) -> Option<Augmentation> {
        let half = |on: bool| if on { 0.5 } else { 0.0 };
        (self.augment || self.flip || self.reverse || self.rotate_deg > 0.0).then(|| {
            let base = if self.augment { Augmentation::default() } else { Augmentation::identity() };
            Augmentation { flip_prob: half(self.flip), reverse_prob: half(self.reverse), rotate_deg: self.rotate_deg, ..base }
        })
    }

    /// Reads a TOML file (missing fields take their defaults), then applies `key=value`
    /// overrides (dotted keys, TOML values; bare words are taken as strings).
    /// Errors name the file and line of a bad field (type, unknown key), or the
    /// `--set` assignment that brought it in.
    pub fn load(path: Option<&Path>, overrides: &[String]) -> Result<Self> {
        let value = match path {
            Some(p) => {
                let text = std::fs::read_to_string(p).map_err(|e| Error::io(p, e))?;
                let table = text.parse::<toml::Table>().map_err(|e| Error::format(p, format!("invalid TOML: {e}")))?;
                // Parsed from the text, an error keeps its place in the file.
                if let Err(e) = toml::from_str::<TrainConfig>(&text) {
                    return Err(file_field_error(p, &text, &e));
                }
                table
            }
            None => toml::Table::new(),
        };
        Self::from_table(value, overrides)
    }

    /// A configuration from a TOML table (e.g. built from a Python dict; missing
    /// fields take their defaults), then `key=value` overrides as [`Self::load`] applies
    /// them, validated. Errors name the bad field.
    pub fn from_table(table: toml::Table, overrides: &[String]) -> Result<Self> {
        let config = with_assignments(table, overrides)?;
        config.validate()?;
        Ok(config)
    }

    /// A small CPU setting for demos and tests: the tiny encoder, 3-frame snippets at
    /// 48x64, `steps` steps at lr 1e-3 (short schedules need larger steps than the
    /// paper's 2e-4 over 20 epochs), no checkpoints before the end.
    pub fn small(data: &Path, out_dir: &Path, steps: u64) -> Self {
        Self {
            data: data.to_path_buf(),
            out_dir: out_dir.to_path_buf(),
            model: ModelOptions { encoder: EncoderKind::Tiny, snippet_len: 3, height: 48, width: 64, ..Default::default() },
            max_steps: steps,
            log_every: 5,
            checkpoint_every: steps.max(1),
            optim: OptimConfig { lr: 1e-3, ..Default::default() },
            ..Default::default()
        }
    }

    /// The full configuration as TOML.
    pub fn to_toml(&self) -> String {
        toml::to_string_pretty(self).expect("config serialises")
    }

    /// This configuration with `key=value` overrides applied (as [`Self::load`] applies
    /// them to a file), validated.
    pub fn with_overrides(&self, overrides: &[String]) -> Result<Self> {
        if overrides.is_empty() {
            return Ok(self.clone());
        }
        let table: toml::Table = self.to_toml().parse().expect("a serialised configuration parses");
        Self::from_table(table, overrides)
    }

    /// Checks values that TOML types cannot.
    pub fn validate(&self) -> Result<()> {
        self.model.model_config().validate()?;
        let positive = [("batch_size", self.batch_size as u64), ("log_every", self.log_every), ("checkpoint_every", self.checkpoint_every)];
        for (name, v) in positive {
            if v == 0 {
                return Err(Error::invalid(name, "must be at least 1"));
            }
        }
        if self.epochs == 0 && self.max_steps == 0 {
            return Err(Error::invalid("epochs", "set epochs or max_steps"));
        }
        if !(1..=crate::model::NUM_SCALES).contains(&self.loss.num_scales) {
            return Err(Error::invalid(
                "loss.num_scales",
                format!("must be 1 to {}, found {}", crate::model::NUM_SCALES, self.loss.num_scales),
            ));
        }
        let l = &self.loss;
        let weights = [
            ("loss.photometric_weight", l.photometric_weight),
            ("loss.smoothness_weight", l.smoothness_weight),
            ("loss.consistency_weight", l.consistency_weight),
            ("loss.supervision_weight", l.supervision_weight),
            ("loss.consistency_alpha", l.consistency_alpha),
            ("loss.consistency_beta", l.consistency_beta),
        ];
        for (name, v) in weights {
            if !(v >= 0.0 && v.is_finite()) {
                return Err(Error::invalid(name, format!("must be 0 or more, found {v}")));
            }
        }
        if !(0.0..=1.0).contains(&l.ssim_weight) {
            return Err(Error::invalid(
                "loss.ssim_weight",
                format!("must be 0 to 1 (the SSIM share of the photometric error; 1 - it goes to L1), found {}", l.ssim_weight),
            ));
        }
        if let Some(m) = self.val_max_depth_m
            && !(m > 0.1 && m.is_finite())
        {
            return Err(Error::invalid("val_max_depth_m", format!("must be a depth in metres above 0.1, found {m}")));
        }
        if !(self.optim.lr > 0.0 && self.optim.lr.is_finite()) {
            return Err(Error::invalid("optim.lr", format!("must be positive, found {}", self.optim.lr)));
        }
        if !(self.optim.pose_lr_scale >= 0.0 && self.optim.pose_lr_scale.is_finite()) {
            return Err(Error::invalid(
                "optim.pose_lr_scale",
                format!("must be a multiple of the learning rate, 0 or more, found {}", self.optim.pose_lr_scale),
            ));
        }
        if !(0.0..=30.0).contains(&self.rotate_deg) {
            return Err(Error::invalid(
                "rotate_deg",
                format!("must be 0 (off) to 30 degrees, the largest extra turn of a neighbour about each axis; found {}", self.rotate_deg),
            ));
        }
        let devices = self.training_devices();
        if let Some((i, d)) = devices.iter().enumerate().find(|(i, d)| devices[..*i].contains(d)) {
            return Err(Error::invalid(
                "devices",
                format!(
                    "device {d} is listed twice (entries {} and {}): name each device once",
                    devices.iter().position(|x| x == d).unwrap_or(0) + 1,
                    i + 1
                ),
            ));
        }
        if devices.len() > 1 && self.batch_size < devices.len() {
            return Err(Error::invalid(
                "devices",
                format!(
                    "a batch of {} cannot be split over {} devices: batch_size must be at least the number of devices",
                    self.batch_size,
                    devices.len()
                ),
            ));
        }
        if devices.len() > 1 && self.precision == Precision::Bf16 {
            return Err(Error::invalid("precision", "bf16 training runs on one cpu device: it cannot be combined with several devices"));
        }
        if self.precision == Precision::Bf16 && !devices[0].is_cpu() {
            return Err(Error::invalid(
                "precision",
                format!("bf16 training runs on the cpu device's kernels only; found device {}", devices[0]),
            ));
        }
        if !(0.0..1.0).contains(&self.optim.ema_decay) {
            return Err(Error::invalid("optim.ema_decay", format!("must be in [0, 1) (0 = off), found {}", self.optim.ema_decay)));
        }
        Ok(())
    }

    /// The devices a run trains on, the main device first: `devices` when given, else
    /// `device` alone.
    pub fn training_devices(&self) -> Vec<DeviceSpec> {
        if self.devices.is_empty() { vec![self.device] } else { self.devices.clone() }
    }

    /// The loss configuration with lambda_W set by the mode.
    pub fn effective_loss(&self) -> LossConfig {
        let mut l = self.loss.clone();
        if self.mode == TrainMode::Unsup {
            l.supervision_weight = 0.0;
        }
        l
    }
}

/// A field error of `text` (the file `path`): "path:line: message (in `line`)".
fn file_field_error(path: &Path, text: &str, e: &toml::de::Error) -> Error {
    match e.span() {
        Some(span) => {
            let line = text[..span.start.min(text.len())].matches('\n').count() + 1;
            let shown = text.lines().nth(line - 1).unwrap_or("").trim();
            Error::format_at(path, line, format!("{} (in `{shown}`)", e.message()))
        }
        None => Error::format(path, e.message().to_string()),
    }
}

/// `table` with the `key=value` assignments applied, as a configuration. A field
/// error is blamed on the first assignment after which it appears (`--set key=value`),
/// else on the table (the caller's file was checked already).
fn with_assignments(table: toml::Table, assignments: &[String]) -> Result<TrainConfig> {
    let as_config = |t: &toml::Table| toml::Value::Table(t.clone()).try_into::<TrainConfig>();
    let mut current = table;
    for a in assignments {
        apply_override(&mut current, a)?;
        if let Err(e) = as_config(&current) {
            return Err(Error::invalid(format!("--set {a}"), e.message().to_string()));
        }
    }
    as_config(&current).map_err(|e| Error::invalid("configuration", e.message().to_string()))
}

fn apply_override(table: &mut toml::Table, assignment: &str) -> Result<()> {
    let (key, raw) =
        assignment.split_once('=').ok_or_else(|| Error::invalid("--set", format!("expected key=value, found {assignment:?}")))?;
    let key = key.trim();
    let raw = raw.trim();
    let value = match format!("v = {raw}").parse::<toml::Table>() {
        Ok(mut t) => t.remove("v").expect("parsed key"),
        Err(_) => toml::Value::String(raw.to_string()),
    };
    // The snippet length's earlier name in the model's options.
    let key = if key == "model.seq_len" { "model.snippet_len" } else { key };
    let parts: Vec<&str> = key.split('.').collect();
    let mut node = table;
    for part in &parts[..parts.len() - 1] {
        node = node
            .entry(part.to_string())
            .or_insert_with(|| toml::Value::Table(toml::Table::new()))
            .as_table_mut()
            .ok_or_else(|| Error::invalid("--set", format!("{part:?} in {key:?} is not a table")))?;
    }
    node.insert(parts[parts.len() - 1].to_string(), value);
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn overrides_apply_to_an_existing_configuration() {
        let base = TrainConfig::small(Path::new("data"), Path::new("run"), 40);
        let set = |o: &[&str]| base.with_overrides(&o.iter().map(|s| s.to_string()).collect::<Vec<_>>());
        let c = set(&["loss.full_resolution=true", "loss.num_scales=4", "device=\"wgpu:cpu\""]).unwrap();
        assert!(c.loss.full_resolution && c.loss.num_scales == 4 && c.device == DeviceSpec::WgpuCpu);
        assert_eq!((c.max_steps, c.model.encoder), (40, EncoderKind::Tiny), "the rest kept");
        assert_eq!(set(&[]).unwrap(), base);
        let e = set(&["loss.full_resolution=true", "loss.no_such_field=1"]).unwrap_err().to_string();
        assert!(e.contains("--set loss.no_such_field=1") && e.contains("no_such_field"), "{e}");
        assert!(set(&["batch_size=0"]).is_err(), "validated");
        // The snippet length's earlier name still sets it, in `--set` and in a file.
        assert_eq!(set(&["model.seq_len=5"]).unwrap().model.snippet_len, 5);
        let old_file = base.to_toml().replace("snippet_len", "seq_len");
        let read: TrainConfig = toml::from_str(&old_file).unwrap();
        assert_eq!(read, base, "a configuration written with seq_len reads the same");
        for bad in ["loss.ssim_weight=2", "loss.consistency_alpha=-1", "loss.smoothness_weight=nan"] {
            let e = set(&[bad]).unwrap_err().to_string();
            assert!(e.contains(bad.split('=').next().unwrap()), "{bad}: {e}");
        }
    }

    /// A bad field in a file is named by line; one brought in by `--set` by that
    /// assignment, not by the file.
    #[test]
    fn field_errors_name_their_line_or_assignment() {
        let dir = tempfile::tempdir().unwrap();
        let file = dir.path().join("base.toml");
        std::fs::write(&file, "max_steps = 10\n\n[optim]\nlr = \"fast\"\n").unwrap();
        let e = TrainConfig::load(Some(&file), &[]).unwrap_err().to_string();
        assert!(e.contains("base.toml:4") && e.contains("lr = \"fast\"") && e.contains("expected"), "{e}");
        std::fs::write(&file, "batch_size = \"x\"\n").unwrap();
        let e = TrainConfig::load(Some(&file), &[]).unwrap_err().to_string();
        assert!(e.contains("base.toml:1") && e.contains("batch_size"), "{e}");
        std::fs::write(&file, "max_steps = 10\n").unwrap();
        let e = TrainConfig::load(Some(&file), &["bogus=1".into()]).unwrap_err().to_string();
        assert!(e.contains("--set bogus=1") && e.contains("bogus") && !e.contains("base.toml"), "{e}");
        assert_eq!(TrainConfig::load(Some(&file), &[]).unwrap().max_steps, 10);
    }

    #[test]
    fn learning_rate_schedules() {
        let base = OptimConfig { lr: 1e-3, ..Default::default() };
        assert!((1..=100).all(|k| base.lr_at(k, 100) == 1e-3), "constant");
        let step = OptimConfig { schedule: LrSchedule::Step, ..base.clone() };
        // Steps 1-75 at lr, 76-100 (the last quarter) at lr / 10.
        assert_eq!((step.lr_at(75, 100), step.lr_at(76, 100), step.lr_at(100, 100)), (1e-3, 1e-4, 1e-4));
        let cos = OptimConfig { schedule: LrSchedule::Cosine, warmup_steps: 10, ..base };
        // Warm-up: 1/10, 2/10, ... of lr; then lr at the first cosine step, the
        // midpoint halfway down to lr / 100, lr / 100 at the end.
        assert!((cos.lr_at(1, 110) - 1e-4).abs() < 1e-15 && (cos.lr_at(10, 110) - 1e-3).abs() < 1e-15);
        let mid = 1e-5 + (1e-3 - 1e-5) * 0.5;
        assert!((cos.lr_at(60, 110) - mid).abs() < 1e-12, "{}", cos.lr_at(60, 110));
        assert!((cos.lr_at(110, 110) - 1e-5).abs() < 1e-15);
        assert!((11..110).all(|k| cos.lr_at(k + 1, 110) < cos.lr_at(k, 110)), "decreasing");
        let c = TrainConfig::load(None, &["optim.schedule=cosine".into(), "optim.warmup_steps=5".into()]).unwrap();
        assert_eq!((c.optim.schedule, c.optim.warmup_steps), (LrSchedule::Cosine, 5));
        assert!(TrainConfig::load(None, &["optim.schedule=linear".into()]).is_err());
    }

    #[test]
    fn posenet_takes_its_multiple_of_the_learning_rate() {
        let c =
            TrainConfig::load(None, &["optim.lr=1e-3".into(), "optim.pose_lr_scale=0.1".into(), "optim.warmup_steps=10".into()]).unwrap();
        let r = c.optim.rates_at(5, 100);
        assert!((r.depth - 5e-4).abs() < 1e-15 && (r.pose - 5e-5).abs() < 1e-15, "{r:?}");
        assert_eq!(TrainConfig::default().optim.rates_at(1, 1), LearningRates::uniform(2e-4));
        let e = TrainConfig::load(None, &["optim.pose_lr_scale=-1".into()]).unwrap_err().to_string();
        assert!(e.contains("optim.pose_lr_scale") && e.contains("-1"), "{e}");
    }

    #[test]
    fn precision_parses_and_bf16_needs_the_cpu_device() {
        assert_eq!(TrainConfig::default().precision, Precision::F32);
        let c = TrainConfig::load(None, &["precision=bf16".into()]).unwrap();
        assert_eq!(c.precision, Precision::Bf16);
        assert!(c.to_toml().lines().any(|l| l.trim() == "precision = \"bf16\""), "{}", c.to_toml());
        let e = TrainConfig::load(None, &["precision=fp8".into()]).unwrap_err().to_string();
        assert!(e.contains("fp8") && e.contains("bf16"), "{e}");
        let e = TrainConfig::load(None, &["precision=bf16".into(), "device=wgpu".into()]).unwrap_err().to_string();
        assert!(e.contains("precision") && e.contains("cpu"), "{e}");
    }

    #[test]
    fn rectification_parses_by_name() {
        assert_eq!(TrainConfig::default().rectify, Rectification::Off);
        let c = TrainConfig::load(None, &["rectify=estimated".into()]).unwrap();
        assert_eq!(c.rectify, Rectification::Estimated);
        assert!(c.to_toml().lines().any(|l| l.trim() == "rectify = \"estimated\""), "{}", c.to_toml());
        let e = TrainConfig::load(None, &["rectify=gyro".into()]).unwrap_err().to_string();
        assert!(e.contains("gyro") && e.contains("recorded"), "{e}");
    }

    #[test]
    fn random_turns_and_posenet_batch_norm_are_options() {
        let c = TrainConfig::default();
        assert!(c.rotate_deg == 0.0 && c.model.pose_batch_norm, "off and GeoNet's PoseNet by default");
        let c = TrainConfig::load(None, &["rotate_deg=2".into(), "model.pose_batch_norm=false".into()]).unwrap();
        assert!(c.rotate_deg == 2.0 && !c.model.model_config().pose_batch_norm);
        for bad in ["-1", "45"] {
            let e = TrainConfig::load(None, &[format!("rotate_deg={bad}")]).unwrap_err().to_string();
            assert!(e.contains("rotate_deg") && e.contains(bad) && e.contains("degrees"), "{e}");
        }
    }

    #[test]
    fn defaults_are_the_papers() {
        let c = TrainConfig::default();
        assert_eq!((c.batch_size, c.epochs, c.model.snippet_len, c.model.height, c.model.width), (4, 20, 5, 144, 256));
        assert_eq!(
            c.optim,
            OptimConfig {
                lr: 2e-4,
                beta1: 0.9,
                beta2: 0.999,
                epsilon: 1e-8,
                schedule: LrSchedule::Constant,
                warmup_steps: 0,
                ema_decay: 0.0,
                pose_lr_scale: 1.0,
            }
        );
        assert_eq!(c.loss.smoothness_weight, 0.5);
        assert_eq!(c.loss.consistency_weight, 0.2);
        assert_eq!(c.effective_loss().supervision_weight, 0.0);
    }

    #[test]
    fn printed_config_parses_back() {
        let c = TrainConfig::default();
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("c.toml");
        std::fs::write(&p, c.to_toml()).unwrap();
        assert_eq!(TrainConfig::load(Some(&p), &[]).unwrap(), c);
        // Values print as users type them, not as f32 widened to f64 (0.8999999761581421).
        let text = c.to_toml();
        for line in ["beta1 = 0.9", "beta2 = 0.999", "epsilon = 0.00000001"] {
            assert!(text.lines().any(|l| l.trim() == line), "{line} missing from\n{text}");
        }
        let significant = |tok: &str| tok.trim_start_matches(['0', '.']).replace('.', "").trim_end_matches('0').len();
        let long = text.split(|ch: char| !(ch.is_ascii_digit() || ch == '.')).find(|tok| tok.contains('.') && significant(tok) > 6);
        assert!(long.is_none(), "{long:?}: a value with a long decimal expansion in\n{text}");
    }

    #[test]
    fn overrides_and_errors() {
        let c = TrainConfig::load(
            None,
            &[
                "mode=wsup".into(),
                "model.encoder=tiny".into(),
                "optim.lr=1e-3".into(),
                "loss.consistency=false".into(),
                "data=/tmp/x".into(),
            ],
        )
        .unwrap();
        assert_eq!(c.mode, TrainMode::Wsup);
        assert_eq!(c.model.encoder, EncoderKind::Tiny);
        assert_eq!(c.optim.lr, 1e-3);
        assert!(!c.loss.consistency);
        assert_eq!(c.data, PathBuf::from("/tmp/x"));
        let e = TrainConfig::load(None, &["optim.learning_rate=1".into()]).unwrap_err().to_string();
        assert!(e.contains("learning_rate"), "{e}");
        let e = TrainConfig::load(None, &["model.snippet_len=4".into()]).unwrap_err().to_string();
        assert!(e.contains("snippet_len"), "{e}");
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("bad.toml");
        std::fs::write(&p, "batch_size = [").unwrap();
        let e = TrainConfig::load(Some(&p), &[]).unwrap_err().to_string();
        assert!(e.contains("bad.toml"), "{e}");
    }

    #[test]
    fn schedules_read_and_print_their_names() {
        for s in LrSchedule::ALL {
            assert_eq!(s.name().parse::<LrSchedule>(), Ok(s));
            assert_eq!(toml::Value::try_from(s).unwrap().as_str(), Some(s.name()), "the configuration's spelling");
        }
        let err = "linear".parse::<LrSchedule>().unwrap_err();
        assert!(err.contains("linear") && err.contains("constant, step, cosine"), "{err}");
    }
}
