//! The built-in end-to-end job (`indoor-geonet demo`): synthesise indoor sequences,
//! train an unsupervised model and a weakly supervised one initialised from it (the
//! paper's IndoorGeoNet-UnSup and -WSup), evaluate both on held-out sequences and write
//! a report.
//!
//! Every stage is resumable: re-running the same command reuses the rendered
//! sequences, prepared snippets and finished (or interrupted) training runs.

use std::path::{Path, PathBuf};

use burn::module::Module;
use burn::tensor::Device;
use serde_json::json;

use crate::data::synth::{SceneKind, SynthConfig, SynthSequence};
use crate::data::{Loader, LoaderConfig, PrepareConfig, SequenceReader, SnippetDataset, TumReader, prepare};
use crate::error::{Error, Result};
use crate::eval::{
    DepthEvalOptions, Finding, SnippetEvaluation, ate_finding, depth_findings, evaluate_snippets, findings_markdown, print_findings,
};
use crate::model::load_checkpoint;
use crate::recipe::{ModelScores, RunSettings, WSUP_POSE_LR_SCALE, spread, train_unsup_then_wsup};
use crate::report;
use crate::train::{LrSchedule, TrainConfig, TrainInvocation, TrainMode};

/// Options of the demo; the defaults take a few minutes on 2 CPU cores.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Output folder: data, runs, `report.md`, `metrics.json`, `figures/`.
    pub out: PathBuf,
    /// Training corridors rendered (layouts differ by seed; at most 26).
    pub train_sequences: usize,
    /// Frames rendered per training sequence.
    pub train_frames: usize,
    /// Frames rendered per held-out sequence (two corridors of other layouts).
    pub heldout_frames: usize,
    /// Steps of the unsupervised run.
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run (initialised from the unsupervised model).
    pub wsup_steps: u64,
    /// Training seeds: each trains its own UnSup and WSup pair (weights and data order).
    pub seeds: u64,
    /// Training-configuration overrides (`key=value`, as `train --set`) applied to both
    /// runs of every seed, e.g. `loss.full_resolution=true`.
    pub overrides: Vec<String>,
    /// Progress bars.
    pub progress: bool,
    /// Test-time refinement of both models' poses by the direct photometric search
    /// through their own depth, iterations per pyramid level (0 = PoseNet's poses as
    /// they are; as `experiment --pose-refine`).
    pub pose_refine: usize,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self {
            out: PathBuf::from("demo-output"),
            train_sequences: 2,
            train_frames: 240,
            heldout_frames: 90,
            unsup_steps: 1200,
            wsup_steps: 300,
            seeds: 1,
            overrides: Vec::new(),
            progress: true,
            pose_refine: crate::geometry::DEFAULT_SEARCH_ITERATIONS,
        }
    }
}

/// Source frames between consecutive frames of a demo snippet: 0.2 s at 30 Hz, 0.15-0.25
/// m of camera travel. At the stride of 2 used before, the depth-dependent part of the
/// image motion was under a pixel at 64x48, and the objective at the recorded depth was
/// within 7% of a constant depth's (`diagnose landscape`); at 6 it is 21% below.
pub const DEMO_STRIDE: usize = 6;

/// The demo's loss: the paper's, with the smoothness weight lambda_D at 0.05 instead of
/// 0.5. An unsupervised model's depth scale is free and starts near 0.4 m (disparity
/// 2.5, the heads' midpoint), where the first-order smoothness of raw disparity weighs
/// about 7x more against the photometric term than at the scenes' metric scale (3 m)
/// that a model trained with recorded poses reaches; at 0.5 the joint model stayed flat
/// (median-scaled abs_rel 1.00x the constant's after 500 steps), at 0.05 it learns
/// (0.63x); see docs/diagnostics.md.
pub fn demo_loss() -> crate::loss::LossConfig {
    crate::loss::LossConfig { smoothness_weight: 0.05, ..Default::default() }
}

/// Snippet size of the demo ([`TrainConfig::small`]): 3 frames at 48x64.
const H: usize = 48;
const W: usize = 64;

/// What the demo produced.
#[derive(Debug, Clone)]
pub struct DemoOutcome {
    /// `<out>/report.md`.
    pub report: PathBuf,
    /// `<out>/metrics.json`.
    pub metrics: PathBuf,
    /// Scores of the unsupervised model.
    pub unsup: ModelScores,
    /// Scores of the weakly supervised model.
    pub wsup: ModelScores,
    /// The constant-depth predictor's scores (its ATE: zero motion's).
    pub constant: ModelScores,
    /// The UnSup and WSup scores of every seed, seed 0 first.
    pub per_seed: Vec<(ModelScores, ModelScores)>,
    /// What the scores say against the baselines, checked in every seed
    /// ([`demo_findings`]).
    pub findings: Vec<Finding>,
}

/// The demo's findings, checked in every seed: each model's depth against the constant
/// ([`depth_findings`]), WSup ahead of UnSup on metric RMSE, median-scaled RMSE and ATE
/// (what the weak supervision should add), and a warning where a model's poses are no
/// better than zero motion. `per_seed`: (UnSup, WSup) of each seed.
pub fn demo_findings(per_seed: &[(ModelScores, ModelScores)], constant: &ModelScores) -> Vec<Finding> {
    let c = constant.abs_rel_median_scaled;
    let mut out = depth_findings("unsup", "UnSup", &per_seed.iter().map(|p| p.0.abs_rel_median_scaled).collect::<Vec<_>>(), c);
    out.extend(depth_findings("wsup", "WSup", &per_seed.iter().map(|p| p.1.abs_rel_median_scaled).collect::<Vec<_>>(), c));
    let ahead: Vec<Option<bool>> = per_seed
        .iter()
        .map(|(u, w)| {
            Some(w.depth_rmse < u.depth_rmse && w.depth_rmse_median_scaled < u.depth_rmse_median_scaled && w.pose_ate < u.pose_ate)
        })
        .collect();
    out.extend(Finding::from_seeds("wsup_beats_unsup", "WSup better than UnSup on metric RMSE, median-scaled RMSE and ATE", false, &ahead));
    out.extend(ate_finding("unsup", "UnSup", &per_seed.iter().map(|p| p.0.pose_ate).collect::<Vec<_>>(), constant.pose_ate));
    out.extend(ate_finding("wsup", "WSup", &per_seed.iter().map(|p| p.1.pose_ate).collect::<Vec<_>>(), constant.pose_ate));
    out
}

/// Rotation error (degrees) and own-pose view synthesis (reconstruction RMSE, 0-255) of
/// one model on the held-out snippets; for zero motion, its rotation error and no warp's
/// reconstruction RMSE.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MotionScores {
    /// Mean snippet rotation error, degrees.
    pub rotation_error_deg: Option<f64>,
    /// Reconstruction RMSE with the model's own depth and poses (0-255).
    pub recon_rmse: Option<f64>,
}

impl MotionScores {
    fn of(e: &crate::eval::SnippetEvaluation) -> Self {
        Self { rotation_error_deg: e.rotation_error_deg, recon_rmse: Some(e.recon_rmse) }
    }
}

/// "PoseNet learned motion" for UnSup and WSup in every seed (`motion`: per seed
/// `[UnSup, WSup, ...]` as reported): rotation error at most
/// [`crate::eval::LEARNED_MOTION_GAIN`] x zero motion's and the own-pose view
/// synthesis below no warp's.
pub fn motion_findings(motion: &[[MotionScores; 4]], zero_motion: &MotionScores) -> Vec<Finding> {
    let mut out = Vec::new();
    for (i, (key, name)) in [("unsup", "UnSup"), ("wsup", "WSup")].into_iter().enumerate() {
        let verdicts: Vec<Option<bool>> = motion
            .iter()
            .map(|m| {
                let (z, n) = (zero_motion.rotation_error_deg?, zero_motion.recon_rmse?);
                crate::eval::reads_motion(m[i].rotation_error_deg?, m[i].recon_rmse?, z, n)
            })
            .collect();
        out.extend(Finding::from_seeds(
            format!("{key}_posenet_learned_motion"),
            crate::eval::reads_motion_statement(name),
            false,
            &verdicts,
        ));
    }
    out
}

fn stage(msg: &str) {
    eprintln!("==> {msg}");
}

fn render(dir: &Path, scene: SceneKind, seed: u64, frames: usize, progress: bool) -> Result<()> {
    if dir.join("groundtruth.txt").exists() && dir.join("calibration.txt").exists() {
        return Ok(());
    }
    let config = SynthConfig { frames, width: 2 * W, height: 2 * H, seed, scene, ..Default::default() };
    SynthSequence::new(config)?.write_tum(dir, progress)
}

fn prepare_split(sequences: &[PathBuf], out: &Path, all_val: bool, progress: bool) -> Result<()> {
    let mut readers: Vec<Box<dyn SequenceReader>> = Vec::new();
    let mut names = Vec::new();
    for s in sequences {
        readers.push(Box::new(TumReader::open(s, None)?));
        names.push(s.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default());
    }
    let mut p = PrepareConfig::new(out);
    p.snippet_len = 3;
    p.stride = DEMO_STRIDE;
    p.height = H;
    p.width = W;
    p.progress = progress;
    if all_val {
        p.val_fraction = 0.0;
        p.val_sequences = names;
    }
    let summary = prepare(&readers, &p)?;
    if !all_val && summary.train == 0 {
        return Err(Error::invalid(
            "--frames",
            format!(
                "the training corridors give no training snippet ({} went to validation): render more frames per corridor",
                summary.val
            ),
        ));
    }
    eprintln!("    {} snippets in {}", summary.written + summary.existing, out.display());
    Ok(())
}

/// The demo's settings for each run: lambda_D 0.05 ([`demo_loss`]); the finest loss
/// scale alone (a constant depth scores 83% above the recorded one there, 32% over four
/// scales) and GeoNet's augmentation against memorising two corridors; the weights'
/// moving average validated and reported (decay 0.99, about the last 100 steps: one
/// validation's scores move by 30-60% from the next on these short runs); WSup starting
/// from UnSup brought to metric depth (`init_metric_scale`) rather than spending its
/// steps moving UnSup's free depth scale, and refining UnSup's PoseNet at a tenth of the
/// rate (at the full rate its validation ATE rises over WSup's steps). Measured in
/// docs/diagnostics.md.
pub const DEMO_RUN: RunSettings = RunSettings {
    lr: 1e-3,
    smoothness_weight: 0.05,
    num_scales: 1,
    augment: true,
    ema_decay: 0.99,
    init_metric_scale: true,
    wsup_pose_lr_scale: WSUP_POSE_LR_SCALE,
    // Constant: a cosine decay made the demo's UnSup slightly worse in every seed
    // (docs/diagnostics.md, item 12), unlike `experiment`'s on real frames (item 32).
    unsup_schedule: LrSchedule::Constant,
    log_every: 10,
    checkpoint_every: 50,
    validations: 6,
};

fn run_config(data: &Path, out: &Path, mode: TrainMode, steps: u64, seed: u64) -> TrainConfig {
    let mut c = TrainConfig::small(data, out, steps);
    c.seed = seed;
    c.loss = demo_loss();
    DEMO_RUN.apply(&mut c, mode, steps, true);
    c
}

fn scores(e: &SnippetEvaluation) -> Result<ModelScores> {
    ModelScores::from_evaluation(e, false, "demo")
}

/// Runs the demo.
pub fn run_demo(options: &DemoOptions) -> Result<DemoOutcome> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    stage("1/5 rendering synthetic indoor sequences (TUM RGB-D layout)");
    // Corridors, as in the paper's data (a robot in MobileRGBD's corridors, a walker in
    // RSM Hallway): the synthetic room's walk circles the room with the camera turned
    // inward, motion that inverted the learned depth (docs/diagnostics.md).
    if !(1..=26).contains(&options.train_sequences) {
        return Err(Error::invalid(
            "demo --train-sequences",
            format!("expected 1 to 26 training corridors, got {}", options.train_sequences),
        ));
    }
    let letter = |k: usize| char::from(b'a' + k as u8);
    let mut seqs: Vec<(String, SceneKind, u64, usize)> = (0..options.train_sequences)
        .map(|k| (format!("train-corridor-{}", letter(k)), SceneKind::Corridor, 2 * k as u64 + 1, options.train_frames))
        .collect();
    seqs.push(("heldout-corridor-a".into(), SceneKind::Corridor, 101, options.heldout_frames));
    seqs.push(("heldout-corridor-b".into(), SceneKind::Corridor, 103, options.heldout_frames));
    let mut dirs = Vec::new();
    for (name, scene, seed, frames) in seqs {
        let dir = out.join("sequences").join(name);
        render(&dir, scene, seed, frames, options.progress)?;
        dirs.push(dir);
    }
    stage("2/5 preparing 3-frame snippets at 48x64");
    let train_data = out.join("prepared/train");
    let heldout_data = out.join("prepared/heldout");
    let n_train = options.train_sequences;
    prepare_split(&dirs[..n_train], &train_data, false, options.progress)?;
    prepare_split(&dirs[n_train..], &heldout_data, true, options.progress)?;

    let device = Device::flex();
    let heldout = SnippetDataset::open(&heldout_data, "val", Some(3))?;
    let loader = Loader::new(heldout, LoaderConfig::in_order(4, None))?;
    let options_eval = DepthEvalOptions::default();
    // The constant's depth and the mean-depth-map predictor (the training corridors'
    // per-pixel mean depth), from one read of the training split.
    let (constant, map) = crate::eval::mean_depth_and_map(&SnippetDataset::open(&train_data, "train", Some(3))?, &options_eval, [H, W])?;
    let mean_map = crate::eval::score_mean_map_if(&loader, map.as_deref(), &options_eval)?;
    let invocation = TrainInvocation { resume: true, progress: options.progress };
    let mut per_seed = Vec::new();
    let mut motion = Vec::new();
    let mut first = None;
    for seed in 0..options.seeds.max(1) {
        let runs = if seed == 0 { out.join("runs") } else { out.join(format!("runs/seed{seed}")) };
        let of = if options.seeds > 1 { format!(", seed {seed}") } else { String::new() };
        let unsup =
            run_config(&train_data, &runs.join("unsup"), TrainMode::Unsup, options.unsup_steps, seed).with_overrides(&options.overrides)?;
        let wsup =
            run_config(&train_data, &runs.join("wsup"), TrainMode::Wsup, options.wsup_steps, seed).with_overrides(&options.overrides)?;
        let announce = |k: usize| match k {
            0 => stage(&format!("3/5 training the unsupervised model ({} steps{of})", options.unsup_steps)),
            _ => stage(&format!("4/5 training the weakly supervised model from it ({} steps{of})", options.wsup_steps)),
        };
        let (unsup_out, wsup_out) = train_unsup_then_wsup(&unsup, &wsup, &invocation, &announce)?;

        stage(&format!("5/5 evaluating both on the held-out sequences{of}"));
        let (unsup_path, wsup_path) = (unsup_out.reported_model(TrainMode::Unsup), wsup_out.reported_model(TrainMode::Wsup));
        let mut unsup_model = load_checkpoint(&unsup_path, &device, None)?.0.valid();
        let mut wsup_model = load_checkpoint(&wsup_path, &device, None)?.0.valid();
        // PoseNet alone first, then the poses refined at test time (what is reported).
        let alone_u = evaluate_snippets(&unsup_model, &loader, &options_eval, constant, &device)?;
        let alone_w = evaluate_snippets(&wsup_model, &loader, &options_eval, constant, &device)?;
        unsup_model.pose.refine_iterations = options.pose_refine;
        wsup_model.pose.refine_iterations = options.pose_refine;
        let mut eval_u = evaluate_snippets(&unsup_model, &loader, &options_eval, constant, &device)?;
        let mut eval_w = evaluate_snippets(&wsup_model, &loader, &options_eval, constant, &device)?;
        motion.push([&eval_u, &eval_w, &alone_u, &alone_w].map(MotionScores::of));
        (eval_u.mean_map_metric, eval_u.mean_map_median_scaled) = mean_map;
        (eval_w.mean_map_metric, eval_w.mean_map_median_scaled) = mean_map;
        per_seed.push((scores(&eval_u)?, scores(&eval_w)?));
        if first.is_none() {
            first = Some((unsup_model, wsup_model, eval_u, eval_w, unsup_path, wsup_path));
        }
    }
    let (unsup_model, wsup_model, eval_u, eval_w, unsup_path, wsup_path) = first.expect("at least one seed");
    let (su, sw) = per_seed[0].clone();
    let sc = ModelScores::from_evaluation(&eval_u, true, "demo")?;

    let models = [("IndoorGeoNet-UnSup", &unsup_model), ("IndoorGeoNet-WSup", &wsup_model)];
    let section =
        report::build_section("held-out synthetic corridors", &loader, &models, &[eval_u.clone(), eval_w.clone()], out, "", &device)?;

    let mut metrics = json!({"models": {"unsup": su, "wsup": sw, "constant": sc}});
    if let (Some(summary), Some(scaled)) = (crate::eval::mean_map_summary(mean_map), mean_map.1) {
        metrics["models"]["mean_map"] = summary;
        eprintln!(
            "mean depth map (the training corridors' per-pixel mean, one map for every frame): abs_rel (median-scaled) {:.3}, constant {:.3}",
            scaled.abs_rel, sc.abs_rel_median_scaled
        );
    }
    metrics["depth_metrics"] = crate::eval::depth_metrics_json(&[("unsup", &eval_u), ("wsup", &eval_w)]);
    if per_seed.len() > 1 {
        type Score = fn(&ModelScores) -> f64;
        let keys: [(&str, Score); 4] = [
            ("depth_rmse", |s| s.depth_rmse),
            ("depth_rmse_median_scaled", |s| s.depth_rmse_median_scaled),
            ("abs_rel_median_scaled", |s| s.abs_rel_median_scaled),
            ("pose_ate", |s| s.pose_ate),
        ];
        let summary = |which: usize| -> serde_json::Map<String, serde_json::Value> {
            keys.iter().map(|(k, f)| (k.to_string(), spread(per_seed.iter().map(|p| f(if which == 0 { &p.0 } else { &p.1 }))))).collect()
        };
        metrics["seeds"] = json!(per_seed.iter().map(|(u, w)| json!({"unsup": u, "wsup": w})).collect::<Vec<_>>());
        metrics["over_seeds"] = json!({"unsup": summary(0), "wsup": summary(1)});
    }
    let mut findings = demo_findings(&per_seed, &sc);
    let zero_motion = MotionScores { rotation_error_deg: eval_u.zero_motion_rotation_error_deg, recon_rmse: eval_u.no_warp_recon_rmse };
    findings.extend(motion_findings(&motion, &zero_motion));
    metrics["pose_refine"] = json!(options.pose_refine);
    metrics["motion"] = json!(
        motion
            .iter()
            .map(|[u, w, au, aw]| json!({"unsup": u, "wsup": w, "unsup_posenet_alone": au, "wsup_posenet_alone": aw}))
            .collect::<Vec<_>>()
    );
    metrics["zero_motion"] = json!(zero_motion);
    metrics["findings"] = json!(findings);
    let metrics_path = out.join("metrics.json");
    crate::io::write_atomic(&metrics_path, |w| w.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes()))?;
    let rel = |p: &Path| p.strip_prefix(out).unwrap_or(p).display().to_string();
    let mut intro = format!(
        "{} synthetic training corridors ({} frames each) and two held-out corridors of other layouts ({} frames each), \
         3-frame snippets at {W}x{H} with {DEMO_STRIDE} frames between snippet frames, tiny encoder, smoothness weight 0.05 \
         (see docs/diagnostics.md). IndoorGeoNet-UnSup: {} unsupervised steps; IndoorGeoNet-WSup: initialised \
         from it, {} weakly supervised steps. Models evaluated: `{}` and `{}` (best by validation on the training sequences' split). \
         Training logs: `runs/*/log.jsonl`, loss curves: `runs/*/loss.png`.",
        options.train_sequences,
        options.train_frames,
        options.heldout_frames,
        options.unsup_steps,
        options.wsup_steps,
        rel(&unsup_path),
        rel(&wsup_path)
    );
    if options.seeds > 1 {
        intro.push_str(&seed_table(&per_seed, &sc));
    }
    intro.push_str(&findings_markdown(&findings));
    let report = report::write_report(out, "indoor-geonet demo report", &intro, &[section])?;
    eprintln!("wrote {} and {}", report.display(), metrics_path.display());
    print_findings(&findings);
    Ok(DemoOutcome { report, metrics: metrics_path, unsup: su, wsup: sw, constant: sc, per_seed, findings })
}

/// The report's table of every seed's held-out scores, with the baseline's last.
fn seed_table(per_seed: &[(ModelScores, ModelScores)], constant: &ModelScores) -> String {
    let mut t = format!("\n\nTables and figures below are seed 0's. Held-out scores of each of {} training seeds:\n\n", per_seed.len());
    t.push_str("| seed | abs_rel, median-scaled (UnSup / WSup) | RMSE m (UnSup / WSup) | RMSE, median-scaled (UnSup / WSup) | ATE m (UnSup / WSup) |\n|---|---|---|---|---|\n");
    let row = |name: String, u: &ModelScores, w: &ModelScores| {
        format!(
            "| {name} | {:.3} / {:.3} | {:.3} / {:.3} | {:.3} / {:.3} | {:.4} / {:.4} |\n",
            u.abs_rel_median_scaled,
            w.abs_rel_median_scaled,
            u.depth_rmse,
            w.depth_rmse,
            u.depth_rmse_median_scaled,
            w.depth_rmse_median_scaled,
            u.pose_ate,
            w.pose_ate
        )
    };
    for (k, (u, w)) in per_seed.iter().enumerate() {
        t.push_str(&row(k.to_string(), u, w));
    }
    t.push_str(&row("constant depth, zero motion".into(), constant, constant));
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    fn s(rmse: f64, rmse_ms: f64, abs_rel: f64, ate: f64) -> ModelScores {
        ModelScores { depth_rmse: rmse, depth_rmse_median_scaled: rmse_ms, pose_ate: ate, abs_rel_median_scaled: abs_rel }
    }

    #[test]
    fn demo_findings_count_each_seed() {
        let constant = s(1.0, 1.0, 0.33, 0.02);
        // Seed 0: UnSup 0.73x, WSup ahead on all three scores. Seed 1: UnSup 0.94x (near
        // the constant) and its ATE worse than zero motion; WSup behind it on ATE.
        let per_seed = [(s(2.0, 0.9, 0.24, 0.018), s(0.8, 0.7, 0.2, 0.017)), (s(2.0, 0.9, 0.31, 0.021), s(0.8, 0.7, 0.2, 0.022))];
        let f = demo_findings(&per_seed, &constant);
        let get = |k: &str| f.iter().find(|x| x.key == k).map(|x| (x.holds, x.seeds)).unwrap_or_else(|| panic!("no {k}"));
        assert_eq!(get("unsup_learned_depth"), (1, 2));
        assert_eq!(get("unsup_near_constant"), (1, 2));
        assert_eq!(get("wsup_learned_depth"), (2, 2));
        assert_eq!(get("wsup_beats_unsup"), (1, 2));
        assert_eq!(get("unsup_ate_not_better_than_zero_motion"), (1, 2));
        assert_eq!(get("wsup_ate_not_better_than_zero_motion"), (1, 2));
    }

    /// The demo's runs all train at a constant rate; a recipe's schedule (`experiment`'s
    /// cosine) reaches its unsupervised run alone, PoseNet's reduced rate its weakly
    /// supervised run alone.
    #[test]
    fn a_recipes_schedule_reaches_the_unsupervised_run_only() {
        let configured = |settings: &RunSettings, mode| {
            let mut c = TrainConfig::default();
            settings.apply(&mut c, mode, 800, false);
            c
        };
        for mode in [TrainMode::Unsup, TrainMode::Wsup] {
            assert_eq!(configured(&DEMO_RUN, mode).optim.schedule, LrSchedule::Constant, "{mode:?}");
        }
        let cosine = RunSettings { unsup_schedule: LrSchedule::Cosine, ..DEMO_RUN };
        let (unsup, wsup) = (configured(&cosine, TrainMode::Unsup), configured(&cosine, TrainMode::Wsup));
        assert_eq!((unsup.optim.schedule, unsup.optim.pose_lr_scale), (LrSchedule::Cosine, 1.0));
        assert_eq!((wsup.optim.schedule, wsup.optim.pose_lr_scale), (LrSchedule::Constant, WSUP_POSE_LR_SCALE));
        // The decay ends at a hundredth of the rate.
        assert!((unsup.optim.lr_at(800, 800) - DEMO_RUN.lr / 100.0).abs() < 1e-12 && unsup.optim.lr_at(1, 800) > 0.99 * DEMO_RUN.lr);
    }

    #[test]
    fn motion_findings_need_the_rotation_below_zero_motions_and_a_better_view_synthesis() {
        let m = |r: f64, v: f64| MotionScores { rotation_error_deg: Some(r), recon_rmse: Some(v) };
        let zero = m(1.0, 35.0);
        // Seed 0: UnSup 0.7x and better than no warp, WSup 0.9x. Seed 1: UnSup 0.5x but
        // its view synthesis worse than no warp, WSup 0.6x and better.
        let motion = [[m(0.7, 20.0), m(0.9, 20.0), m(1.0, 30.0), m(1.0, 30.0)], [m(0.5, 36.0), m(0.6, 19.0), m(1.0, 30.0), m(1.0, 30.0)]];
        let f = motion_findings(&motion, &zero);
        let get = |k: &str| f.iter().find(|x| x.key == k).map(|x| (x.holds, x.seeds)).unwrap_or_else(|| panic!("no {k}"));
        assert_eq!(get("unsup_posenet_learned_motion"), (1, 2));
        assert_eq!(get("wsup_posenet_learned_motion"), (1, 2));
        // Without zero motion's scores nothing is checked.
        assert!(motion_findings(&motion, &MotionScores { rotation_error_deg: None, recon_rmse: None }).is_empty());
    }
}
