//! The recommended CPU recipe on a user's own recordings (`indoor-geonet experiment`):
//! on prepared training and test snippets, score the constant-depth baseline and train
//! three models with the same budget: IndoorGeoNet-UnSup, IndoorGeoNet-WSup initialised
//! from it (the paper's recipe), and a supervised-only model (lambda_P = lambda_D =
//! lambda_C = 0, L_W alone: the ablation the paper does not report). Writes the
//! recipe, the report (Tables 1 and 2, Figures 1 and 2 of test frames) and
//! `metrics.json` in the demo's key layout plus `supervised` and `constant`.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use serde_json::json;

use crate::data::{
    FrameLists, FrameRange, InputOptions, Loader, LoaderConfig, PrepareConfig, PrepareSummary, SnippetDataset, prepare_inputs,
};
use crate::demo::DemoScores;
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, SnippetEvaluation, evaluate_snippets};
use crate::model::{EncoderKind, load_checkpoint};
use crate::report;
use crate::train::{ModelOptions, TrainConfig, TrainInvocation, TrainMode, train};

/// Prepares the recordings `inputs` (any `prepare` reads, formats detected), their
/// frames at `frames` only where given, into snippets at `out` with the recipe's snippet
/// length, stride and size: what `indoor-geonet prepare` with those options writes.
/// `val_fraction` of each recording's snippets go to `val.txt` (0: all in `train.txt`).
pub fn prepare_recordings(
    inputs: &[PathBuf],
    frames: Option<FrameRange>,
    out: &Path,
    recipe: &ExperimentRecipe,
    val_fraction: f64,
) -> Result<PrepareSummary> {
    let inputs = InputOptions::new(inputs.to_vec(), out.join("frames"));
    let config = PrepareConfig {
        snippet_len: recipe.seq_len,
        stride: recipe.stride,
        min_baseline_m: recipe.min_baseline_m,
        height: recipe.height,
        width: recipe.width,
        val_fraction,
        progress: true,
        ..PrepareConfig::for_dataset(out, inputs.all_kitti())
    };
    prepare_inputs(&inputs, &FrameLists { frames, ..Default::default() }, &config)
}

/// The recipe's settings (written to `<out>/recipe.toml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExperimentRecipe {
    /// Frames per snippet.
    pub seq_len: usize,
    /// Source frames between snippet frames (with `min_baseline_m`, the fewest).
    pub stride: usize,
    /// Neighbours chosen by camera travel, metres per snippet step (`prepare
    /// --min-baseline`), where the recordings have poses; none: the fixed stride.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub min_baseline_m: Option<f64>,
    /// Snippet height, pixels.
    pub height: usize,
    /// Snippet width, pixels.
    pub width: usize,
    /// DepthNet encoder.
    pub encoder: EncoderKind,
    /// Steps of the unsupervised run.
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run (from the unsupervised model).
    pub wsup_steps: u64,
    /// Adam's learning rate (all runs).
    pub lr: f64,
    /// lambda_D (see `demo::demo_loss`: the paper's 0.5 keeps an unsupervised model flat
    /// at this budget).
    pub smoothness_weight: f64,
    /// Batch size.
    pub batch_size: usize,
    /// Seed of weights and data order.
    pub seed: u64,
    /// Pyramid scales the loss sums over (`loss.num_scales`; paper: 4). At 64x48 the
    /// three coarse scales (32x24 to 8x6) see almost no depth-dependent motion and only
    /// dilute the signal: on the 7-Scenes excerpt the recorded depth scores 3% below a
    /// constant over four scales and 9% below at the finest alone (`diagnose
    /// landscape`), and UnSup's test abs_rel went from 0.96x to 0.90x the constant's
    /// (models with the lowest validation photometric error, seed 0).
    pub num_scales: usize,
    /// GeoNet's augmentation (random scale and crop, colour jitter): with 140 training
    /// snippets of one room the networks memorise the frames; with it UnSup's final
    /// model went from 1.04x to 0.86x the constant's test abs_rel (seed 0; seed 1: 0.91x).
    pub augment: bool,
    /// WSup starts from UnSup rescaled to the training split's recorded depth
    /// (`init_metric_scale`): without it, the weak supervision spends WSup's steps
    /// moving the depth scale while PoseNet's translations lag (measured in
    /// docs/diagnostics.md, item 15).
    pub init_metric_scale: bool,
    /// PoseNet's learning rate in WSup as a multiple of DepthNet's
    /// (`optim.pose_lr_scale`): UnSup's PoseNet is already trained, and at the full rate
    /// WSup's fresh Adam retrains it worse (7-Scenes test ATE 0.0203 after UnSup, 0.0413
    /// after WSup; at 0.1x, 0.0251; docs/diagnostics.md, item 23).
    #[serde(default = "default_wsup_pose_lr_scale")]
    pub wsup_pose_lr_scale: f64,
    /// Training-configuration overrides applied to every run, as `train --set`
    /// (`experiment --set`); none by default.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub overrides: Vec<String>,
}

impl Default for ExperimentRecipe {
    /// 3-frame snippets 10 frames apart (a hand-held camera at 30 Hz moves 5-10 mm a
    /// frame), 64x48, tiny encoder, 800 + 400 steps (supervised-only: 1200), lr 1e-3,
    /// lambda_D 0.05, batch 4, the loss at the finest scale only, augmentation on.
    fn default() -> Self {
        Self {
            seq_len: 3,
            stride: 10,
            min_baseline_m: None,
            height: 48,
            width: 64,
            encoder: EncoderKind::Tiny,
            unsup_steps: 800,
            wsup_steps: 400,
            lr: 1e-3,
            smoothness_weight: 0.05,
            batch_size: 4,
            seed: 0,
            num_scales: 1,
            augment: true,
            init_metric_scale: true,
            wsup_pose_lr_scale: default_wsup_pose_lr_scale(),
            overrides: Vec::new(),
        }
    }
}

fn default_wsup_pose_lr_scale() -> f64 {
    crate::demo::WSUP_POSE_LR_SCALE
}

impl ExperimentRecipe {
    fn run(&self, data: &Path, out: &Path, mode: TrainMode, steps: u64) -> Result<TrainConfig> {
        let mut c = TrainConfig {
            data: data.to_path_buf(),
            out_dir: out.to_path_buf(),
            mode,
            seed: self.seed,
            batch_size: self.batch_size,
            max_steps: steps,
            log_every: 10,
            checkpoint_every: 100,
            validate_every: (steps / 5).max(1),
            model: ModelOptions { encoder: self.encoder, seq_len: self.seq_len, height: self.height, width: self.width },
            ..Default::default()
        };
        c.optim.lr = self.lr;
        c.loss.smoothness_weight = self.smoothness_weight;
        c.loss.num_scales = self.num_scales;
        c.augment = self.augment;
        c.init_metric_scale = self.init_metric_scale;
        if mode == TrainMode::Wsup {
            c.optim.pose_lr_scale = self.wsup_pose_lr_scale;
        }
        c.with_overrides(&self.overrides)
    }
}

/// What an experiment produced.
#[derive(Debug, Clone)]
pub struct ExperimentOutcome {
    /// `<out>/report.md`.
    pub report: PathBuf,
    /// `<out>/metrics.json`.
    pub metrics: PathBuf,
    /// Scores of the constant-depth, zero-motion baseline, UnSup, WSup and
    /// supervised-only on the test snippets.
    pub scores: Vec<(String, DemoScores)>,
}

fn scores(e: &SnippetEvaluation, constant: bool) -> Result<DemoScores> {
    DemoScores::from_evaluation(e, constant, "experiment")
}

/// Runs the recipe on prepared snippets: `train_data` (its `train` split trains, its
/// `val` split selects checkpoints) and `test_data` (every snippet of its `split` is
/// scored). Resumable like the demo.
pub fn run_experiment(
    train_data: &Path,
    test_data: &Path,
    split: &str,
    out: &Path,
    recipe: &ExperimentRecipe,
    progress: bool,
) -> Result<ExperimentOutcome> {
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let recipe_text = toml::to_string_pretty(recipe).expect("recipe serialises");
    crate::io::write_atomic(&out.join("recipe.toml"), |w| w.write_all(recipe_text.as_bytes()))?;
    let invocation = TrainInvocation { resume: true, progress };

    eprintln!("==> 1/3 IndoorGeoNet-UnSup ({} steps)", recipe.unsup_steps);
    let unsup = train(&recipe.run(train_data, &out.join("runs/unsup"), TrainMode::Unsup, recipe.unsup_steps)?, &invocation)?;
    eprintln!("==> 2/3 IndoorGeoNet-WSup from it ({} steps)", recipe.wsup_steps);
    let mut wsup_config = recipe.run(train_data, &out.join("runs/wsup"), TrainMode::Wsup, recipe.wsup_steps)?;
    wsup_config.init_from = Some(unsup.model_path.clone());
    let wsup = train(&wsup_config, &invocation)?;
    let sup_steps = recipe.unsup_steps + recipe.wsup_steps;
    eprintln!("==> 3/3 supervised-only, L_W alone ({sup_steps} steps)");
    let mut sup_config = recipe.run(train_data, &out.join("runs/supervised"), TrainMode::Wsup, sup_steps)?;
    (sup_config.loss.photometric_weight, sup_config.loss.smoothness_weight, sup_config.loss.consistency_weight) = (0.0, 0.0, 0.0);
    let sup = train(&sup_config, &invocation)?;

    let device = Device::flex();
    let test = SnippetDataset::open(test_data, split, Some(recipe.seq_len))?;
    if test.is_empty() {
        return Err(Error::format(test_data.join(format!("{split}.txt")), "the test split is empty"));
    }
    let loader = Loader::new(test, LoaderConfig::in_order(4, Some((recipe.height, recipe.width))))?;
    let constant =
        crate::eval::mean_gt_depth(&SnippetDataset::open(train_data, "train", Some(recipe.seq_len))?, &DepthEvalOptions::default())?;
    let names = ["IndoorGeoNet-UnSup", "IndoorGeoNet-WSup", "supervised-only"];
    let mut models = Vec::new();
    for (o, mode) in [(&unsup, TrainMode::Unsup), (&wsup, TrainMode::Wsup), (&sup, TrainMode::Wsup)] {
        models.push(load_checkpoint(&o.reported_model(mode), &device, None)?.0.valid());
    }
    let evals = models
        .iter()
        .map(|m| evaluate_snippets(m, &loader, &DepthEvalOptions::default(), constant, &device))
        .collect::<Result<Vec<_>>>()?;
    let named: Vec<(&str, &crate::model::GeoNetModel)> = names.iter().copied().zip(models.iter()).collect();
    let section = report::build_section("test snippets", &loader, &named, &evals, out, "", &device)?;
    let mut all = vec![("constant".to_string(), scores(&evals[0], true)?)];
    for (key, e) in ["unsup", "wsup", "supervised"].iter().zip(&evals) {
        all.push((key.to_string(), scores(e, false)?));
    }
    let mut recon: serde_json::Map<String, serde_json::Value> = ["unsup", "wsup", "supervised"]
        .iter()
        .zip(&evals)
        .map(|(k, e)| {
            (
                k.to_string(),
                json!({"recon_rmse": e.recon_rmse, "recon_ssim": e.recon_ssim, "recon_rmse_recorded_poses": e.recon_rmse_recorded_poses}),
            )
        })
        .collect();
    recon.insert("no_warp".into(), json!({"recon_rmse": evals[0].no_warp_recon_rmse, "recon_ssim": evals[0].no_warp_recon_ssim}));
    recon.insert("constant".into(), json!({"recon_rmse_recorded_poses": evals[0].constant_recon_rmse_recorded_poses}));
    let mut rotation: serde_json::Map<String, serde_json::Value> =
        ["unsup", "wsup", "supervised"].iter().zip(&evals).map(|(k, e)| (k.to_string(), json!(e.rotation_error_deg))).collect();
    rotation.insert("zero_motion".into(), json!(evals[0].zero_motion_rotation_error_deg));
    let models_json: serde_json::Map<String, serde_json::Value> = all.iter().map(|(k, s)| (k.clone(), json!(s))).collect();
    let metrics = json!({
        "models": models_json, "view_synthesis": recon, "rotation_error_deg": rotation,
        "test_snippets": loader.dataset().len(), "recipe": recipe,
    });
    let metrics_path = out.join("metrics.json");
    crate::io::write_atomic(&metrics_path, |w| w.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes()))?;
    let intro = format!(
        "Training snippets: `{}` ({} train); test snippets: `{}` ({}, split `{split}`). Recipe (`recipe.toml`): {}-frame snippets {} frames apart at {}x{}, \
         {:?} encoder, lr {}, lambda_D {}; UnSup {} steps, WSup {} steps from it (PoseNet at {}x the rate), supervised-only (L_W alone) {} steps; checkpoints chosen on the \
         training recording's validation split.",
        train_data.display(),
        SnippetDataset::open(train_data, "train", Some(recipe.seq_len))?.len(),
        test_data.display(),
        loader.dataset().len(),
        recipe.seq_len,
        recipe.stride,
        recipe.width,
        recipe.height,
        recipe.encoder,
        recipe.lr,
        recipe.smoothness_weight,
        recipe.unsup_steps,
        recipe.wsup_steps,
        recipe.wsup_pose_lr_scale,
        sup_steps
    );
    let report = report::write_report(out, "indoor-geonet experiment", &intro, &[section])?;
    eprintln!("wrote {} and {}", report.display(), metrics_path.display());
    Ok(ExperimentOutcome { report, metrics: metrics_path, scores: all })
}
