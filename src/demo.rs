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
use crate::data::{Batch, Loader, LoaderConfig, PrepareConfig, SequenceReader, SnippetDataset, TumReader, prepare};
use crate::error::{Error, Result};
use crate::eval::{DepthEvalOptions, SnippetEvaluation, batch_to_device, evaluate_snippets};
use crate::geometry::Intrinsics;
use crate::infer::synthesize_view;
use crate::io::{ColourMap, DepthMap, RgbImage, colourize_depth, write_png_bytes, write_rgb};
use crate::model::{GeoNetModel, load_checkpoint};
use crate::train::{TrainConfig, TrainInvocation, TrainMode, predict, train};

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
    let mut lc = LoaderConfig::new(4);
    lc.shuffle = false;
    lc.drop_last = false;
    let loader = Loader::new(heldout, lc)?;
    let options_eval = DepthEvalOptions::default();
    let eval_u = evaluate_snippets(&unsup_model, &loader, &options_eval, &device)?;
    let eval_w = evaluate_snippets(&wsup_model, &loader, &options_eval, &device)?;
    let (su, sw) = (scores(&eval_u)?, scores(&eval_w)?);

    let figures = out.join("figures");
    std::fs::create_dir_all(&figures).map_err(|e| Error::io(&figures, e))?;
    let figure_rows = write_figures(&loader, &unsup_model, &wsup_model, &figures, &device)?;
    write_montage(&figures, &figure_rows, &[0, 1, 2, 3], &figures.join("figure1.png"))?;
    write_montage(&figures, &figure_rows, &[0, 4, 5, 6], &figures.join("figure2.png"))?;

    let metrics = json!({"models": {"unsup": su, "wsup": sw}});
    let metrics_path = out.join("metrics.json");
    crate::io::write_atomic(&metrics_path, |w| w.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes()))?;
    let report = out.join("report.md");
    let text = report_markdown(options, &eval_u, &eval_w, &su, &sw, &figure_rows, &unsup_path, &wsup_path, out);
    crate::io::write_atomic(&report, |w| w.write_all(text.as_bytes()))?;
    eprintln!("wrote {} and {}", report.display(), metrics_path.display());
    Ok(DemoOutcome { report, metrics: metrics_path, unsup: su, wsup: sw })
}

/// Planar [-1, 1] frame `f` of sample `s` of a batch as an image in [0, 1].
fn frame_image(batch: &Batch, s: usize, f: usize) -> RgbImage {
    let (n, h, w) = (batch.snippet_len, batch.height, batch.width);
    let start = (s * n + f) * 3 * h * w;
    let data = batch.frames[start..start + 3 * h * w].iter().map(|v| (v + 1.0) * 0.5).collect();
    RgbImage { width: w, height: h, data }
}

/// Writes Figure 1 (input, ground truth, each model's depth) and Figure 2 (each
/// model's synthesised reference view) for the first samples; returns the file names
/// per row.
fn write_figures(loader: &Loader, unsup: &GeoNetModel, wsup: &GeoNetModel, dir: &Path, device: &Device) -> Result<Vec<[String; 7]>> {
    let mut rows = Vec::new();
    let spread = (loader.batches_per_epoch() / 3).max(1);
    for (k, batch) in loader.epoch(0).enumerate().step_by(spread).take(3) {
        let batch = batch?;
        let (n, h, w) = (batch.snippet_len, batch.height, batch.width);
        let r = n / 2;
        let gt = batch.depth_m.as_ref().map(|d| d[r * h * w..(r + 1) * h * w].to_vec()).unwrap_or_else(|| vec![0.0; h * w]);
        let valid: Vec<f32> = gt.iter().copied().filter(|d| *d > 0.0).collect();
        let lo = valid.iter().copied().fold(f32::MAX, f32::min).min(10.0);
        let hi = valid.iter().copied().fold(0f32, f32::max).max(lo + 0.1);
        let name = |what: &str| format!("sample{k}_{what}.png");
        let reference = frame_image(&batch, 0, r);
        write_rgb(&dir.join(name("input")), &reference.data, w, h)?;
        write_png_bytes(&dir.join(name("gt_depth")), &colourize_depth(&gt, lo, hi, ColourMap::Magma), w, h, 3)?;
        let tb = batch_to_device(&batch, device);
        let mut row = vec![name("input"), name("gt_depth")];
        let k_ref: Intrinsics = batch.intrinsics[0];
        let neighbour = frame_image(&batch, 0, 0);
        let mut views = Vec::new();
        for (label, model) in [("unsup", unsup), ("wsup", wsup)] {
            let p = predict(model, &tb.frames);
            let depth: Vec<f32> = p.disps[0][r].clone().recip().into_data().try_into_vec_as::<f32>().expect("float data");
            let depth = depth[..h * w].to_vec();
            // Shown median-scaled to the ground truth, so both use one colour scale.
            let mut pd: Vec<f32> = gt.iter().zip(&depth).filter(|(g, _)| **g > 0.0).map(|(_, d)| *d).collect();
            let mut gd = valid.clone();
            let scale = if pd.is_empty() { 1.0 } else { median(&mut gd) / median(&mut pd) };
            let shown: Vec<f32> = depth.iter().map(|d| d * scale).collect();
            write_png_bytes(&dir.join(name(&format!("{label}_depth"))), &colourize_depth(&shown, lo, hi, ColourMap::Magma), w, h, 3)?;
            row.push(name(&format!("{label}_depth")));
            let pose: Vec<f64> = p.pose_vecs.clone().slice([0..1, 0..1, 0..6]).into_data().try_into_vec_as::<f64>().expect("float data");
            let pose: [f64; 6] = pose.try_into().expect("6 values");
            let (img, _) = synthesize_view(&neighbour, &DepthMap { width: w, height: h, data_m: depth }, &pose, &k_ref);
            write_rgb(&dir.join(name(&format!("{label}_synth"))), &img, w, h)?;
            views.push(name(&format!("{label}_synth")));
        }
        write_rgb(&dir.join(name("neighbour")), &neighbour.data, w, h)?;
        row.push(name("neighbour"));
        row.extend(views);
        rows.push(row.try_into().expect("7 images"));
    }
    Ok(rows)
}

/// Tiles the images `columns` of each row into one picture, each scaled up 3x (nearest).
fn write_montage(dir: &Path, rows: &[[String; 7]], columns: &[usize], out: &Path) -> Result<()> {
    const SCALE: usize = 3;
    const GAP: usize = 4;
    let first = crate::io::read_rgb(&dir.join(&rows[0][0]))?;
    let (tw, th) = (first.width * SCALE, first.height * SCALE);
    let (w, h) = (columns.len() * (tw + GAP) - GAP, rows.len() * (th + GAP) - GAP);
    let mut bytes = vec![255u8; w * h * 3];
    for (r, row) in rows.iter().enumerate() {
        for (c, &col) in columns.iter().enumerate() {
            let img = crate::io::read_rgb(&dir.join(&row[col]))?;
            let n = img.width * img.height;
            for y in 0..th {
                for x in 0..tw {
                    let src = (y / SCALE) * img.width + x / SCALE;
                    let dst = ((r * (th + GAP) + y) * w + c * (tw + GAP) + x) * 3;
                    for ch in 0..3 {
                        bytes[dst + ch] = (img.data[ch * n + src] * 255.0).round() as u8;
                    }
                }
            }
        }
    }
    write_png_bytes(out, &bytes, w, h, 3)
}

fn median(v: &mut [f32]) -> f32 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

#[allow(clippy::too_many_arguments)]
fn report_markdown(
    options: &DemoOptions,
    eval_u: &SnippetEvaluation,
    eval_w: &SnippetEvaluation,
    su: &DemoScores,
    sw: &DemoScores,
    figures: &[[String; 7]],
    unsup_path: &Path,
    wsup_path: &Path,
    out: &Path,
) -> String {
    let rel = |p: &Path| p.strip_prefix(out).unwrap_or(p).display().to_string();
    let mut s = String::new();
    s.push_str("# indoor-geonet demo report\n\n");
    s.push_str(&format!(
        "Two synthetic training sequences (a corridor and a room, {} frames each) and two held-out ones ({} frames each), \
         3-frame snippets at {W}x{H}, tiny encoder. IndoorGeoNet-UnSup: {} unsupervised steps; IndoorGeoNet-WSup: initialised \
         from it, {} weakly supervised steps. Models evaluated: `{}` and `{}` (best by validation on the training sequences' split).\n\n",
        options.train_frames, options.heldout_frames, options.unsup_steps, options.wsup_steps, rel(unsup_path), rel(wsup_path)
    ));
    s.push_str("## Table 1: depth and pose on the held-out sequences\n\n");
    s.push_str("| model | depth RMSE (m) | depth RMSE, median-scaled (m) | abs_rel (median-scaled) | delta<1.25 (median-scaled) | pose ATE (m) | ATE std |\n|---|---|---|---|---|---|---|\n");
    for (name, e, sc) in [("IndoorGeoNet-UnSup", eval_u, su), ("IndoorGeoNet-WSup", eval_w, sw)] {
        let m = e.depth_median_scaled.unwrap_or_default();
        s.push_str(&format!(
            "| {name} | {:.3} | {:.3} | {:.3} | {:.3} | {:.4} | {:.4} |\n",
            sc.depth_rmse, sc.depth_rmse_median_scaled, m.abs_rel, m.a1, sc.pose_ate, e.ate_std.unwrap_or(f64::NAN)
        ));
    }
    s.push_str(&format!("\n{} reference frames with depth, {} snippets with poses; depth capped to 0.1-10 m.\n\n", eval_u.depth_count, eval_u.pose_count));
    s.push_str("## Table 2: novel view synthesis on the held-out sequences\n\n");
    s.push_str("Each neighbour warped into its reference frame with the model's depth and pose; over the valid pixels.\n\n");
    s.push_str("| model | reconstruction RMSE (0-255) | SSIM |\n|---|---|---|\n");
    for (name, e) in [("IndoorGeoNet-UnSup", eval_u), ("IndoorGeoNet-WSup", eval_w)] {
        s.push_str(&format!("| {name} | {:.2} | {:.4} |\n", e.recon_rmse, e.recon_ssim));
    }
    s.push('\n');
    s.push_str("## Figure 1: input, ground-truth depth, each model's depth (median-scaled to the ground truth for display)\n\n");
    s.push_str("![Figure 1](figures/figure1.png)\n\n| input | ground truth | UnSup | WSup |\n|---|---|---|---|\n");
    for r in figures {
        s.push_str(&format!("| ![](figures/{}) | ![](figures/{}) | ![](figures/{}) | ![](figures/{}) |\n", r[0], r[1], r[2], r[3]));
    }
    s.push_str("\n## Figure 2: the neighbour frame and the reference view each model synthesises from it\n\n");
    s.push_str("![Figure 2](figures/figure2.png)\n\n| reference | neighbour | UnSup synthesis | WSup synthesis |\n|---|---|---|---|\n");
    for r in figures {
        s.push_str(&format!("| ![](figures/{}) | ![](figures/{}) | ![](figures/{}) | ![](figures/{}) |\n", r[0], r[4], r[5], r[6]));
    }
    s.push_str("\nTraining logs: `runs/*/log.jsonl`, loss curves: `runs/*/loss.png`.\n");
    s
}
