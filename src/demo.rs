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
use crate::eval::{DepthEvalOptions, SnippetEvaluation, evaluate_snippets};
use crate::report;
use crate::model::load_checkpoint;
use crate::train::{TrainConfig, TrainInvocation, TrainMode, train};

/// Options of the demo; the defaults take a few minutes on 2 CPU cores.
#[derive(Debug, Clone)]
pub struct DemoOptions {
    /// Output folder: data, runs, `report.md`, `metrics.json`, `figures/`.
    pub out: PathBuf,
    /// Frames rendered per training sequence (two sequences: a corridor and a room).
    pub train_frames: usize,
    /// Frames rendered per held-out sequence (another corridor and room).
    pub heldout_frames: usize,
    /// Steps of the unsupervised run.
    pub unsup_steps: u64,
    /// Steps of the weakly supervised run (initialised from the unsupervised model).
    pub wsup_steps: u64,
    /// Progress bars.
    pub progress: bool,
}

impl Default for DemoOptions {
    fn default() -> Self {
        Self { out: PathBuf::from("demo-output"), train_frames: 240, heldout_frames: 90, unsup_steps: 300, wsup_steps: 300, progress: true }
    }
}

/// Snippet size of the demo ([`TrainConfig::small`]): 3 frames at 48x64.
const H: usize = 48;
const W: usize = 64;

/// The scores the demo reports for one model (the `metrics.json` entries).
#[derive(Debug, Clone, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DemoScores {
    /// Reference-frame depth RMSE in metres, unscaled.
    pub depth_rmse: f64,
    /// Depth RMSE after per-image median scaling.
    pub depth_rmse_median_scaled: f64,
    /// Mean snippet ATE (SfMLearner), metres.
    pub pose_ate: f64,
}

/// What the demo produced.
#[derive(Debug, Clone)]
pub struct DemoOutcome {
    /// `<out>/report.md`.
    pub report: PathBuf,
    /// `<out>/metrics.json`.
    pub metrics: PathBuf,
    /// Scores of the unsupervised model.
    pub unsup: DemoScores,
    /// Scores of the weakly supervised model.
    pub wsup: DemoScores,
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
    p.stride = 2;
    p.height = H;
    p.width = W;
    p.progress = progress;
    if all_val {
        p.val_fraction = 0.0;
        p.val_sequences = names;
    }
    let summary = prepare(&readers, &p)?;
    eprintln!("    {} snippets in {}", summary.written + summary.existing, out.display());
    Ok(())
}

fn run_config(data: &Path, out: &Path, mode: TrainMode, steps: u64) -> TrainConfig {
    let mut c = TrainConfig::small(data, out, steps);
    c.mode = mode;
    c.log_every = 10;
    c.checkpoint_every = 50;
    c.validate_every = (steps / 6).max(1);
    // Moving the disparity heads to metric scale within a short schedule needs a
    // larger step still.
    if mode == TrainMode::Wsup {
        c.optim.lr = 3e-3;
    }
    c
}

fn scores(e: &SnippetEvaluation) -> Result<DemoScores> {
    let missing = || Error::invalid("demo", "the held-out data lack ground truth");
    Ok(DemoScores {
        depth_rmse: e.depth_metric.ok_or_else(missing)?.rmse,
        depth_rmse_median_scaled: e.depth_median_scaled.ok_or_else(missing)?.rmse,
        pose_ate: e.ate_mean.ok_or_else(missing)?,
    })
}

/// Runs the demo.
pub fn run_demo(options: &DemoOptions) -> Result<DemoOutcome> {
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    stage("1/5 rendering synthetic indoor sequences (TUM RGB-D layout)");
    let seqs = [
        ("train-corridor", SceneKind::Corridor, 1, options.train_frames),
        ("train-room", SceneKind::Room, 2, options.train_frames),
        ("heldout-corridor", SceneKind::Corridor, 101, options.heldout_frames),
        ("heldout-room", SceneKind::Room, 102, options.heldout_frames),
    ];
    let mut dirs = Vec::new();
    for (name, scene, seed, frames) in seqs {
        let dir = out.join("sequences").join(name);
        render(&dir, scene, seed, frames, options.progress)?;
        dirs.push(dir);
    }
    stage("2/5 preparing 3-frame snippets at 48x64");
    let train_data = out.join("prepared/train");
    let heldout_data = out.join("prepared/heldout");
    prepare_split(&dirs[..2], &train_data, false, options.progress)?;
    prepare_split(&dirs[2..], &heldout_data, true, options.progress)?;

    stage(&format!("3/5 training the unsupervised model ({} steps)", options.unsup_steps));
    let unsup = run_config(&train_data, &out.join("runs/unsup"), TrainMode::Unsup, options.unsup_steps);
    let invocation = TrainInvocation { resume: true, progress: options.progress };
    let unsup_out = train(&unsup, &invocation)?;
    stage(&format!("4/5 training the weakly supervised model from it ({} steps)", options.wsup_steps));
    let mut wsup = run_config(&train_data, &out.join("runs/wsup"), TrainMode::Wsup, options.wsup_steps);
    wsup.init_from = Some(unsup_out.model_path.clone());
    let wsup_out = train(&wsup, &invocation)?;

    stage("5/5 evaluating both on the held-out sequences");
    let device = Device::default();
    let pick = |o: &crate::train::TrainOutcome| o.best_path.clone().unwrap_or_else(|| o.model_path.clone());
    let (unsup_path, wsup_path) = (pick(&unsup_out), pick(&wsup_out));
    let unsup_model = load_checkpoint(&unsup_path, &device, None)?.0.valid();
    let wsup_model = load_checkpoint(&wsup_path, &device, None)?.0.valid();
    let heldout = SnippetDataset::open(&heldout_data, "val", Some(3))?;
    let loader = Loader::new(heldout, LoaderConfig::in_order(4, None))?;
    let options_eval = DepthEvalOptions::default();
    let eval_u = evaluate_snippets(&unsup_model, &loader, &options_eval, &device)?;
    let eval_w = evaluate_snippets(&wsup_model, &loader, &options_eval, &device)?;
    let (su, sw) = (scores(&eval_u)?, scores(&eval_w)?);

    let models = [("IndoorGeoNet-UnSup", &unsup_model), ("IndoorGeoNet-WSup", &wsup_model)];
    let section = report::build_section("held-out synthetic sequences", &loader, &models, &[eval_u.clone(), eval_w.clone()], out, "", &device)?;

    let metrics = json!({"models": {"unsup": su, "wsup": sw}});
    let metrics_path = out.join("metrics.json");
    crate::io::write_atomic(&metrics_path, |w| w.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes()))?;
    let rel = |p: &Path| p.strip_prefix(out).unwrap_or(p).display().to_string();
    let intro = format!(
        "Two synthetic training sequences (a corridor and a room, {} frames each) and two held-out ones ({} frames each), \
         3-frame snippets at {W}x{H}, tiny encoder. IndoorGeoNet-UnSup: {} unsupervised steps; IndoorGeoNet-WSup: initialised \
         from it, {} weakly supervised steps. Models evaluated: `{}` and `{}` (best by validation on the training sequences' split). \
         Training logs: `runs/*/log.jsonl`, loss curves: `runs/*/loss.png`.",
        options.train_frames, options.heldout_frames, options.unsup_steps, options.wsup_steps, rel(&unsup_path), rel(&wsup_path)
    );
    let report = report::write_report(out, "indoor-geonet demo report", &intro, &[section])?;
    eprintln!("wrote {} and {}", report.display(), metrics_path.display());
    Ok(DemoOutcome { report, metrics: metrics_path, unsup: su, wsup: sw })
}

