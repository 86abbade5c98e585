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

use crate::data::{Loader, LoaderConfig, SnippetDataset, StrideParallax};
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, Finding, SnippetEvaluation, evaluate_snippets, findings_markdown, print_findings};
use crate::model::{EncoderKind, load_checkpoint};
use crate::recipe::{ModelScores, RunSettings, WSUP_POSE_LR_SCALE, spread, train_unsup_then_wsup};
use crate::report;
use crate::train::{LrSchedule, ModelOptions, TrainConfig, TrainInvocation, TrainMode, train};

mod findings;
mod recordings;
pub use findings::{Baselines, findings};
pub use recordings::{ExperimentInputs, FALLBACK_STRIDE, OpenRecordings, open_recordings, prepare_recordings, run_on_recordings};

/// The recipe's settings (written to `<out>/recipe.toml`).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct ExperimentRecipe {
    /// Frames per snippet (read as `seq_len` too, in recipes written before).
    #[serde(alias = "seq_len")]
    pub snippet_len: usize,
    /// Source frames between snippet frames (with `min_baseline_m`, the fewest): the
    /// one given, or the one chosen for `target_parallax_px`.
    pub stride: usize,
    /// Where the stride was chosen from the training recordings
    /// ([`ExperimentRecipe::choose_stride`]): the target translation parallax, pixels at the
    /// recipe's width. None: the stride was given.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub target_parallax_px: Option<f64>,
    /// What the chosen stride measured on the training recordings.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub stride_parallax: Option<StrideParallax>,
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
    /// Seed of weights and data order (of the first seed where `seeds > 1`).
    pub seed: u64,
    /// Training seeds: `seed`, `seed + 1`, ... each train their own three models; the
    /// report's tables and figures are the first seed's, with every seed's scores and
    /// their mean and range beside them.
    #[serde(default = "one")]
    pub seeds: u64,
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
    /// Polyak averaging of the weights (`optim.ema_decay`; validation and the written
    /// models use the average), as the demo: without it UnSup's depth did not carry over
    /// from two synthetic corridors to two others (held-out abs_rel 1.27x the
    /// constant's, seed 0); with it 0.69-0.74x over 3 seeds (docs/diagnostics.md).
    #[serde(default)]
    pub ema_decay: f64,
    /// WSup starts from UnSup rescaled to the training split's recorded depth
    /// (`init_metric_scale`): without it, the weak supervision spends WSup's steps
    /// moving the depth scale while PoseNet's translations lag (measured in
    /// docs/diagnostics.md).
    pub init_metric_scale: bool,
    /// PoseNet's learning rate in WSup as a multiple of DepthNet's
    /// (`optim.pose_lr_scale`): UnSup's PoseNet is already trained, and at the full rate
    /// WSup's fresh Adam retrains it worse (its test ATE doubles; docs/diagnostics.md).
    #[serde(default = "default_wsup_pose_lr_scale")]
    pub wsup_pose_lr_scale: f64,
    /// The unsupervised run's learning-rate schedule (`optim.schedule` of UnSup alone):
    /// cosine, decaying to a hundredth of `lr` at its last step. At a constant rate the
    /// final model is one draw from weights that still wander: on the 7-Scenes excerpt
    /// UnSup's test abs_rel moved by up to 0.07 between its last checkpoints, and over
    /// six seeds it ranged 0.12-0.32 (0.15-0.21 with the decay; docs/diagnostics.md, item
    /// 32). Recipes written before the field existed read as constant.
    #[serde(default = "constant_schedule")]
    pub unsup_schedule: LrSchedule,
    /// Test-time refinement of every model's poses by the direct photometric search
    /// through its own depth, iterations per pyramid level (0 = PoseNet's poses as they
    /// are; `model.pose_refine_iterations` at evaluation, `experiment --pose-refine`).
    /// The models train as the paper's; PoseNet's own scores are reported beside.
    /// Recipes written before the field existed read as 0.
    #[serde(default)]
    pub test_pose_refine: usize,
    /// Training-configuration overrides applied to every run, as `train --set`
    /// (`experiment --set`); none by default.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub overrides: Vec<String>,
    /// The training recordings (`--train`), as absolute paths.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub train: Vec<String>,
    /// The test recordings (`--test`), as absolute paths.
    #[serde(default, skip_serializing_if = "Vec::is_empty")]
    pub test: Vec<String>,
    /// The training recordings' frames used (`--train-frames START:END`); none: all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub train_frames: Option<String>,
    /// The test recordings' frames used (`--test-frames`); none: all.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub test_frames: Option<String>,
}

impl Default for ExperimentRecipe {
    /// 3-frame snippets 10 frames apart (a hand-held camera at 30 Hz moves 5-10 mm a
    /// frame; `experiment --stride auto`, its default, measures the recording instead),
    /// 64x48, tiny encoder, 800 + 400 steps (supervised-only: 1200), lr 1e-3, lambda_D
    /// 0.05, batch 4, the loss at the finest scale only, augmentation on, the weights
    /// averaged (decay 0.99), UnSup's learning rate on a cosine decay, one seed.
    fn default() -> Self {
        Self {
            snippet_len: 3,
            stride: FALLBACK_STRIDE,
            target_parallax_px: None,
            stride_parallax: None,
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
            seeds: 1,
            num_scales: 1,
            augment: true,
            ema_decay: 0.99,
            init_metric_scale: true,
            wsup_pose_lr_scale: default_wsup_pose_lr_scale(),
            unsup_schedule: LrSchedule::Cosine,
            test_pose_refine: DEFAULT_TEST_POSE_REFINE,
            overrides: Vec::new(),
            train: Vec::new(),
            test: Vec::new(),
            train_frames: None,
            test_frames: None,
        }
    }
}

/// [`ExperimentRecipe::test_pose_refine`]'s default: the search's iterations per level
/// ([`crate::geometry::PoseSearch`]).
pub const DEFAULT_TEST_POSE_REFINE: usize = crate::geometry::DEFAULT_SEARCH_ITERATIONS;

fn one() -> u64 {
    1
}

fn constant_schedule() -> LrSchedule {
    LrSchedule::Constant
}

fn default_wsup_pose_lr_scale() -> f64 {
    WSUP_POSE_LR_SCALE
}

impl ExperimentRecipe {
    /// The training configuration of one of the recipe's runs: `mode` on `data` into
    /// `out` for `steps` steps with `seed`, the recipe's settings and `--set` overrides.
    fn run_config(&self, data: &Path, out: &Path, mode: TrainMode, steps: u64, seed: u64) -> Result<TrainConfig> {
        let mut c = TrainConfig {
            data: data.to_path_buf(),
            out_dir: out.to_path_buf(),
            mode,
            seed,
            batch_size: self.batch_size,
            max_steps: steps,
            model: ModelOptions {
                encoder: self.encoder,
                snippet_len: self.snippet_len,
                height: self.height,
                width: self.width,
                ..Default::default()
            },
            ..Default::default()
        };
        let settings = RunSettings {
            lr: self.lr,
            smoothness_weight: self.smoothness_weight,
            num_scales: self.num_scales,
            augment: self.augment,
            ema_decay: self.ema_decay,
            init_metric_scale: self.init_metric_scale,
            wsup_pose_lr_scale: self.wsup_pose_lr_scale,
            unsup_schedule: self.unsup_schedule,
            log_every: 10,
            checkpoint_every: 100,
            validations: 5,
        };
        settings.apply(&mut c, mode, steps, false);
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
    /// supervised-only on the test snippets, the first seed's.
    pub scores: Vec<(String, ModelScores)>,
    /// Every seed's scores of UnSup, WSup and supervised-only (keys `unsup`, `wsup`,
    /// `supervised`), in seed order.
    pub per_seed: Vec<Vec<(String, SeedScores)>>,
    /// What the scores say against the baselines, checked in every seed ([`findings`]).
    pub findings: Vec<Finding>,
}

/// One seed's scores of one model on the test snippets.
#[derive(Debug, Clone, PartialEq, serde::Serialize)]
pub struct SeedScores {
    /// Table 1's scores.
    #[serde(flatten)]
    pub depth_pose: ModelScores,
    /// Table 2's reconstruction RMSE (0-255) with the model's own depth and poses.
    pub recon_rmse: f64,
    /// Table 2's SSIM with the model's own depth and poses.
    pub recon_ssim: f64,
    /// The reconstruction RMSE (0-255) of the model's median-scaled depth with the
    /// recorded poses in PoseNet's place (NaN, `null` in `metrics.json`, where the test
    /// snippets have no poses).
    pub recon_rmse_recorded_poses: f64,
    /// Mean rotation error of the neighbours' poses, degrees.
    pub rotation_error_deg: f64,
}

/// The keys of the three trained models, in the order they train.
const MODEL_KEYS: [&str; 3] = ["unsup", "wsup", "supervised"];

fn scores(e: &SnippetEvaluation, constant: bool) -> Result<ModelScores> {
    ModelScores::from_evaluation(e, constant, "experiment")
}

/// `metrics.json` (its `findings` added by the caller): every model's scores beside the
/// constant's and the mean depth map's, the full depth metrics, view synthesis, rotation
/// errors, PoseNet alone (unrefined, first seed), the recipe, and with several seeds each
/// seed's scores and their spread.
fn metrics_json(
    all: &[(String, ModelScores)],
    evals: &[SnippetEvaluation],
    alone: &[SnippetEvaluation],
    mean_map_scores: (Option<crate::eval::DepthMetrics>, Option<crate::eval::DepthMetrics>),
    per_seed: &[(u64, Vec<(String, SeedScores)>)],
    recipe: &ExperimentRecipe,
    test_snippets: usize,
) -> serde_json::Value {
    let mut recon: serde_json::Map<String, serde_json::Value> = MODEL_KEYS
        .iter()
        .zip(evals)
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
        MODEL_KEYS.iter().zip(evals).map(|(k, e)| (k.to_string(), json!(e.rotation_error_deg))).collect();
    rotation.insert("zero_motion".into(), json!(evals[0].zero_motion_rotation_error_deg));
    // PoseNet's own poses, unrefined (what PoseNet learned), beside the refined ones.
    let posenet_alone: serde_json::Map<String, serde_json::Value> = MODEL_KEYS
        .iter()
        .zip(alone)
        .map(|(k, e)| (k.to_string(), json!({"rotation_error_deg": e.rotation_error_deg, "ate": e.ate_mean, "recon_rmse": e.recon_rmse})))
        .collect();
    let mut models_json: serde_json::Map<String, serde_json::Value> = all.iter().map(|(k, s)| (k.clone(), json!(s))).collect();
    if let Some(summary) = crate::eval::mean_map_summary(mean_map_scores) {
        models_json.insert("mean_map".into(), summary);
    }
    let mut metrics = json!({
        "models": models_json, "depth_metrics": crate::eval::depth_metrics_json(&MODEL_KEYS.iter().copied().zip(evals).collect::<Vec<_>>()), "view_synthesis": recon, "rotation_error_deg": rotation,
        "posenet_alone": posenet_alone, "test_pose_refine": recipe.test_pose_refine,
        "test_snippets": test_snippets, "recipe": recipe,
    });
    if per_seed.len() > 1 {
        metrics["seeds"] = json!(
            per_seed
                .iter()
                .map(|(seed, scored)| {
                    let mut m: serde_json::Map<String, serde_json::Value> = scored.iter().map(|(k, s)| (k.clone(), json!(s))).collect();
                    m.insert("seed".into(), json!(seed));
                    m
                })
                .collect::<Vec<_>>()
        );
        metrics["over_seeds"] = over_seeds(per_seed);
    }
    metrics
}

/// Trains one seed's three models into `runs` (UnSup; WSup from it; supervised-only,
/// L_W alone, for both their steps) and loads each one's reported weights for scoring.
fn train_models(
    recipe: &ExperimentRecipe,
    train_data: &Path,
    runs: &Path,
    seed: u64,
    of: &str,
    invocation: &TrainInvocation,
    device: &Device,
) -> Result<Vec<crate::model::GeoNetModel>> {
    let sup_steps = recipe.unsup_steps + recipe.wsup_steps;
    let unsup_config = recipe.run_config(train_data, &runs.join("unsup"), TrainMode::Unsup, recipe.unsup_steps, seed)?;
    let wsup_config = recipe.run_config(train_data, &runs.join("wsup"), TrainMode::Wsup, recipe.wsup_steps, seed)?;
    let announce = |k: usize| match k {
        0 => eprintln!("==> 1/3 IndoorGeoNet-UnSup ({} steps{of})", recipe.unsup_steps),
        _ => eprintln!("==> 2/3 IndoorGeoNet-WSup from it ({} steps{of})", recipe.wsup_steps),
    };
    let (unsup, wsup) = train_unsup_then_wsup(&unsup_config, &wsup_config, invocation, &announce)?;
    eprintln!("==> 3/3 supervised-only, L_W alone ({sup_steps} steps{of})");
    let mut sup_config = recipe.run_config(train_data, &runs.join("supervised"), TrainMode::Wsup, sup_steps, seed)?;
    (sup_config.loss.photometric_weight, sup_config.loss.smoothness_weight, sup_config.loss.consistency_weight) = (0.0, 0.0, 0.0);
    let sup = train(&sup_config, invocation)?;
    let mut models = Vec::new();
    for (o, mode) in [(&unsup, TrainMode::Unsup), (&wsup, TrainMode::Wsup), (&sup, TrainMode::Wsup)] {
        models.push(load_checkpoint(&o.reported_model(mode), device, None)?.0.valid());
    }
    Ok(models)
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
    let device = Device::flex();
    let test = SnippetDataset::open(test_data, split, Some(recipe.snippet_len))?;
    if test.is_empty() {
        return Err(Error::format(test_data.join(format!("{split}.txt")), "the test split is empty"));
    }
    let loader = Loader::new(test, LoaderConfig::in_order(4, Some((recipe.height, recipe.width))))?;
    // The constant's depth and the mean-depth-map predictor (the training frames'
    // per-pixel mean depth for every test frame), from one read of the training split;
    // the map is scored once (it does not depend on the models).
    let train_split = SnippetDataset::open(train_data, "train", Some(recipe.snippet_len))?;
    let (constant, map) = crate::eval::mean_depth_and_map(&train_split, &DepthEvalOptions::default(), [recipe.height, recipe.width])?;
    let mean_map_scores = crate::eval::score_mean_map_if(&loader, map.as_deref(), &DepthEvalOptions::default())?;
    if mean_map_scores.1.is_none() {
        eprintln!("note: the training recording has no recorded depth: no mean-depth-map baseline");
    }
    let sup_steps = recipe.unsup_steps + recipe.wsup_steps;
    let mut first = None;
    let mut per_seed = Vec::new();
    for k in 0..recipe.seeds.max(1) {
        let seed = recipe.seed + k;
        let runs = if k == 0 { out.join("runs") } else { out.join(format!("runs/seed{seed}")) };
        let of = if recipe.seeds > 1 { format!(", seed {seed}") } else { String::new() };
        let mut models = train_models(recipe, train_data, &runs, seed, &of, &invocation, &device)?;
        // PoseNet alone (reported for the first seed), then the poses refined at test
        // time (what every seed reports).
        let alone = if first.is_none() {
            models
                .iter()
                .map(|m| {
                    let mut m = m.clone();
                    m.pose.refine_iterations = 0;
                    evaluate_snippets(&m, &loader, &DepthEvalOptions::default(), constant, &device)
                })
                .collect::<Result<Vec<_>>>()?
        } else {
            Vec::new()
        };
        for m in &mut models {
            m.pose.refine_iterations = recipe.test_pose_refine;
        }
        let evals = models
            .iter()
            .map(|m| {
                let mut e = evaluate_snippets(m, &loader, &DepthEvalOptions::default(), constant, &device)?;
                (e.mean_map_metric, e.mean_map_median_scaled) = mean_map_scores;
                Ok(e)
            })
            .collect::<Result<Vec<_>>>()?;
        let scored = MODEL_KEYS
            .iter()
            .zip(&evals)
            .map(|(key, e)| {
                let rotation_error_deg = e.rotation_error_deg.unwrap_or(f64::NAN);
                Ok((
                    key.to_string(),
                    SeedScores {
                        depth_pose: scores(e, false)?,
                        recon_rmse: e.recon_rmse,
                        recon_ssim: e.recon_ssim,
                        recon_rmse_recorded_poses: e.recon_rmse_recorded_poses.unwrap_or(f64::NAN),
                        rotation_error_deg,
                    },
                ))
            })
            .collect::<Result<Vec<_>>>()?;
        per_seed.push((seed, scored));
        if first.is_none() {
            first = Some((models, evals, alone));
        }
    }
    let (models, evals, alone) = first.expect("at least one seed");

    let names = ["IndoorGeoNet-UnSup", "IndoorGeoNet-WSup", "supervised-only"];
    let named: Vec<(&str, &crate::model::GeoNetModel)> = names.iter().copied().zip(models.iter()).collect();
    let section = report::build_section("test snippets", &loader, &named, &evals, out, "", &device)?;
    let mut all = vec![("constant".to_string(), scores(&evals[0], true)?)];
    for (key, e) in MODEL_KEYS.iter().zip(&evals) {
        all.push((key.to_string(), scores(e, false)?));
    }
    let mut metrics = metrics_json(&all, &evals, &alone, mean_map_scores, &per_seed, recipe, loader.dataset().len());
    let baselines = Baselines {
        constant: all[0].1.clone(),
        no_warp_recon_rmse: evals[0].no_warp_recon_rmse,
        zero_motion_rotation_error_deg: evals[0].zero_motion_rotation_error_deg,
        mean_map_abs_rel: mean_map_scores.1.map(|m| m.abs_rel),
    };
    let seed_scores: Vec<Vec<SeedScores>> = per_seed.iter().map(|(_, s)| s.iter().map(|(_, x)| x.clone()).collect()).collect();
    let found = findings(&seed_scores, &baselines);
    metrics["findings"] = json!(found);
    let metrics_path = out.join("metrics.json");
    crate::io::write_atomic(&metrics_path, |w| w.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes()))?;
    let mut intro = format!(
        "Training snippets: `{}` ({} train); test snippets: `{}` ({}, split `{split}`). Recipe (`recipe.toml`): {}-frame snippets {} frames apart{} at {}x{}, \
         {:?} encoder, lr {}, lambda_D {}{}; UnSup {} steps{}, WSup {} steps from it (PoseNet at {}x the rate), supervised-only (L_W alone) {} steps; checkpoints chosen on the \
         training recording's validation split.",
        train_data.display(),
        SnippetDataset::open(train_data, "train", Some(recipe.snippet_len))?.len(),
        test_data.display(),
        loader.dataset().len(),
        recipe.snippet_len,
        recipe.stride,
        match (recipe.target_parallax_px, recipe.stride_parallax) {
            (Some(t), Some(m)) => format!(" (chosen for a {t} px translation parallax; measured {:.2} px)", m.translation_px),
            _ => String::new(),
        },
        recipe.width,
        recipe.height,
        recipe.encoder,
        recipe.lr,
        recipe.smoothness_weight,
        if recipe.ema_decay > 0.0 { format!(", the weights averaged (decay {})", recipe.ema_decay) } else { String::new() },
        recipe.unsup_steps,
        match recipe.unsup_schedule {
            LrSchedule::Constant => "",
            LrSchedule::Step => " (the rate a tenth for the last quarter)",
            LrSchedule::Cosine => " (the rate on a cosine decay)",
        },
        recipe.wsup_steps,
        recipe.wsup_pose_lr_scale,
        sup_steps
    );
    if let (Some(metric), Some(scaled)) = mean_map_scores {
        intro.push_str(&format!(
            "\n\nMean depth map (one map for every test frame: the training frames' per-pixel mean recorded depth, scored like a model): \
             depth RMSE {:.3} m, median-scaled {:.3} m, abs_rel (median-scaled) {:.3}; the constant's abs_rel {:.3}.",
            metric.rmse, scaled.rmse, scaled.abs_rel, all[0].1.abs_rel_median_scaled
        ));
    }
    if recipe.test_pose_refine > 0 {
        intro.push_str(&format!(
            "\n\nPoses: PoseNet's, refined at test time by the direct photometric search through each model's own depth ({} iterations \
             per pyramid level); PoseNet alone (seed {}, rotation error in degrees): {} (zero motion {:.2}).",
            recipe.test_pose_refine,
            recipe.seed,
            MODEL_KEYS
                .iter()
                .zip(&alone)
                .map(|(k, e)| format!("{k} {:.2}", e.rotation_error_deg.unwrap_or(f64::NAN)))
                .collect::<Vec<_>>()
                .join(", "),
            evals[0].zero_motion_rotation_error_deg.unwrap_or(f64::NAN)
        ));
    }
    if per_seed.len() > 1 {
        intro.push_str(&seed_table(&per_seed, &all[0].1, evals[0].no_warp_recon_rmse));
    }
    intro.push_str(&findings_markdown(&found));
    let report = report::write_report(out, "indoor-geonet experiment", &intro, &[section])?;
    eprintln!("wrote {} and {}", report.display(), metrics_path.display());
    print_findings(&found);
    let per_seed = per_seed.into_iter().map(|(_, scored)| scored).collect();
    Ok(ExperimentOutcome { report, metrics: metrics_path, scores: all, per_seed, findings: found })
}

type SeedScore = fn(&SeedScores) -> f64;

/// The mean of `score` over one model's scores of every seed.
fn seed_mean<'a>(seeds: impl ExactSizeIterator<Item = &'a SeedScores>, score: SeedScore) -> f64 {
    let n = seeds.len().max(1) as f64;
    seeds.map(score).sum::<f64>() / n
}

impl ExperimentOutcome {
    /// The mean over seeds of `score` of the model at `model` (the order of
    /// [`ExperimentOutcome::per_seed`]'s entries: UnSup, WSup, supervised-only).
    pub fn seed_mean(&self, model: usize, score: fn(&SeedScores) -> f64) -> f64 {
        seed_mean(self.per_seed.iter().map(|s| &s[model].1), score)
    }
}

/// The scores summarised over seeds, with their `metrics.json` keys.
const SEED_SCORES: [(&str, SeedScore); 8] = [
    ("depth_rmse", |s| s.depth_pose.depth_rmse),
    ("depth_rmse_median_scaled", |s| s.depth_pose.depth_rmse_median_scaled),
    ("abs_rel_median_scaled", |s| s.depth_pose.abs_rel_median_scaled),
    ("pose_ate", |s| s.depth_pose.pose_ate),
    ("recon_rmse", |s| s.recon_rmse),
    ("rotation_error_deg", |s| s.rotation_error_deg),
    ("recon_ssim", |s| s.recon_ssim),
    ("recon_rmse_recorded_poses", |s| s.recon_rmse_recorded_poses),
];

/// `metrics.json`'s `over_seeds`: per model, each score's mean, minimum and maximum.
fn over_seeds(per_seed: &[(u64, Vec<(String, SeedScores)>)]) -> serde_json::Value {
    let model = |i: usize| -> serde_json::Map<String, serde_json::Value> {
        SEED_SCORES.iter().map(|(k, f)| (k.to_string(), spread(per_seed.iter().map(|(_, s)| f(&s[i].1))))).collect()
    };
    MODEL_KEYS.iter().enumerate().map(|(i, k)| (k.to_string(), json!(model(i)))).collect::<serde_json::Map<_, _>>().into()
}

/// The report's table of every seed's test scores (UnSup / WSup / supervised-only), their
/// means, and the baseline's.
fn seed_table(per_seed: &[(u64, Vec<(String, SeedScores)>)], constant: &ModelScores, no_warp_recon: Option<f64>) -> String {
    let mut t = format!(
        "\n\nTables and figures below are seed {}'s. Test scores of each of {} training seeds (UnSup / WSup / supervised-only):\n\n\
         | seed | abs_rel, median-scaled | RMSE (m) | RMSE, median-scaled (m) | ATE (m) | recon. RMSE (0-255) |\n|---|---|---|---|---|---|\n",
        per_seed[0].0,
        per_seed.len()
    );
    // Columns: abs_rel, RMSE, median-scaled RMSE, ATE, recon. RMSE (SEED_SCORES indices)
    // with their decimals.
    let columns = [(2usize, 3usize), (0, 3), (1, 3), (3, 4), (4, 2)];
    let line = |name: String, value: &dyn Fn(usize, SeedScore) -> f64| -> String {
        let cells: Vec<String> = columns
            .iter()
            .map(|&(j, digits)| (0..3).map(|i| format!("{:.digits$}", value(i, SEED_SCORES[j].1))).collect::<Vec<_>>().join(" / "))
            .collect();
        format!("| {name} | {} |\n", cells.join(" | "))
    };
    for (seed, scored) in per_seed {
        t.push_str(&line(seed.to_string(), &|i, f| f(&scored[i].1)));
    }
    t.push_str(&line("mean".into(), &|i, f| seed_mean(per_seed.iter().map(|(_, s)| &s[i].1), f)));
    t.push_str(&format!(
        "| constant depth, zero motion; no warp | {:.3} | {:.3} | {:.3} | {:.4} | {} |\n",
        constant.abs_rel_median_scaled,
        constant.depth_rmse,
        constant.depth_rmse_median_scaled,
        constant.pose_ate,
        no_warp_recon.map_or("-".to_string(), |r| format!("{r:.2}"))
    ));
    t
}
