//! `indoor-geonet eval`: score depth maps and trajectories.

use std::path::PathBuf;

use super::shared::{DeviceArg, RerunArg};
use crate::error::Result;
use crate::eval::{Crop, DepthEvalOptions, evaluate_checkpoint, evaluate_depth_paths, evaluate_pose_files, evaluate_trajectory_files};
use crate::infer::recording::record_batch;
use crate::io::recording::Recording;

/// Arguments of `indoor-geonet eval`.
#[derive(Debug, clap::Args)]
pub struct EvalArgs {
    /// What to evaluate.
    #[command(subcommand)]
    pub what: EvalWhat,
}

/// How predictions are scaled before scoring.
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum Scaling {
    /// Metric predictions, scored as they are.
    None,
    /// Each prediction multiplied by median(gt) / median(pred) over its valid pixels.
    Median,
}

/// Options of `eval model` and `eval recon`.
#[derive(Debug, clap::Args)]
pub struct ModelEvalArgs {
    /// The model.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// A prepared snippet dataset (`indoor-geonet prepare` output).
    #[arg(long)]
    pub data: PathBuf,
    /// Which split (`train` or `val`).
    #[arg(long, default_value = "val")]
    pub split: String,
    /// Ground truth above this counts, metres.
    #[arg(long, default_value_t = 0.1)]
    pub min_depth: f64,
    /// Ground truth below this counts, metres.
    #[arg(long, default_value_t = 10.0)]
    pub max_depth: f64,
    /// Print one JSON object.
    #[arg(long)]
    pub json: bool,
    #[command(flatten)]
    pub device: DeviceArg,
    #[command(flatten)]
    pub rerun: RerunArg,
    /// Refine PoseNet's poses at test time by the direct photometric search through the
    /// model's depth, this many iterations per pyramid level (0 = PoseNet's poses as they
    /// are); default: as the checkpoint was trained (`model.pose_refine_iterations`).
    #[arg(long, value_name = "ITERATIONS")]
    pub pose_refine: Option<usize>,
}

impl ModelEvalArgs {
    /// Runs the evaluation these arguments name.
    fn evaluate(&self) -> Result<crate::eval::SnippetEvaluation> {
        let options = DepthEvalOptions { min_depth_m: self.min_depth, max_depth_m: self.max_depth, median_scaling: false };
        let (device, name) = self.device.spec.open()?;
        if !self.device.spec.is_cpu() {
            eprintln!("device: {name}");
        }
        let Some(path) = &self.rerun.file else {
            return evaluate_checkpoint(&self.checkpoint, &self.data, &self.split, &options, self.pose_refine, &device, &mut |_, _| Ok(()));
        };
        let rec = Recording::create(path, "indoor-geonet eval", "snippet")?;
        let mut step = 0;
        let max_depth = self.max_depth as f32;
        let e = evaluate_checkpoint(&self.checkpoint, &self.data, &self.split, &options, self.pose_refine, &device, &mut |batch, p| {
            record_batch(&rec, step, batch, p, max_depth)?;
            step += batch.batch_size;
            Ok(())
        })?;
        rec.finish()?;
        eprintln!("wrote {} ({step} snippets)", path.display());
        Ok(e)
    }
}

/// `eval` subcommands.
#[derive(Debug, clap::Subcommand)]
pub enum EvalWhat {
    /// Depth metrics (abs_rel, sq_rel, rmse, rmse_log, a1, a2, a3), per image then
    /// averaged.
    Depth {
        /// Predictions: float32 .npy [N,H,W] or [H,W] in metres, or a folder of 16-bit PNGs.
        #[arg(long)]
        pred: PathBuf,
        /// Ground truth, in the same forms (0 / NaN = no depth).
        #[arg(long)]
        gt: PathBuf,
        /// Scaling of the predictions.
        #[arg(long, value_enum, default_value = "none")]
        scaling: Scaling,
        /// Ground truth above this counts, metres.
        #[arg(long, default_value_t = 0.1)]
        min_depth: f64,
        /// Ground truth below this counts, metres (predictions are clamped to the range).
        #[arg(long, default_value_t = 10.0)]
        max_depth: f64,
        /// Evaluation crop.
        #[arg(long, value_enum, default_value = "none")]
        crop: Crop,
        /// Units per metre of PNG depth maps (both sides).
        #[arg(long, default_value_t = 1000.0)]
        png_scale: f64,
        /// Print one JSON object instead of a table.
        #[arg(long)]
        json: bool,
    },
    /// Run a checkpoint on a prepared snippet dataset and score it: depth (metric and
    /// median-scaled), snippet ATE, and novel-view reconstruction RMSE / SSIM (the
    /// paper's Tables 1 and 2).
    Model(ModelEvalArgs),
    /// The paper's Table 2 alone: reconstruction RMSE (0-255) and SSIM between each
    /// reference frame and its neighbours warped into it by the model.
    Recon(ModelEvalArgs),
    /// Full-trajectory ATE (after Umeyama alignment) and RPE of a TUM trajectory.
    Trajectory {
        /// The predicted trajectory (TUM format, camera-to-world).
        #[arg(long)]
        pred: PathBuf,
        /// The ground truth (TUM format); poses are paired by nearest timestamp within 20 ms.
        #[arg(long)]
        gt: PathBuf,
        /// Rigid SE(3) alignment (metric predictions) instead of sim(3).
        #[arg(long)]
        se3: bool,
        /// Frame distance of the RPE.
        #[arg(long, default_value_t = 1)]
        delta: usize,
        /// Print one JSON object.
        #[arg(long)]
        json: bool,
    },
    /// SfMLearner's snippet ATE over folders of TUM trajectory files paired by name.
    Pose {
        /// Predicted snippet trajectories (`timestamp tx ty tz qx qy qz qw` per line).
        #[arg(long)]
        pred: PathBuf,
        /// Ground-truth trajectories of the same names.
        #[arg(long)]
        gt: PathBuf,
        /// Print `{"ate_mean", "ate_std", "count", "rot_err_deg"}` as JSON.
        #[arg(long)]
        json: bool,
    },
}

/// Runs `indoor-geonet eval`.
pub fn run(args: &EvalArgs) -> Result<()> {
    match &args.what {
        EvalWhat::Depth { pred, gt, scaling, min_depth, max_depth, crop, png_scale, json } => {
            let options =
                DepthEvalOptions { min_depth_m: *min_depth, max_depth_m: *max_depth, median_scaling: *scaling == Scaling::Median };
            let r = evaluate_depth_paths(pred, gt, *png_scale, &options, *crop)?;
            let m = r.metrics;
            if *json {
                println!("{}", serde_json::to_string(&r).expect("serialises"));
            } else {
                println!("{:>10} {:>10} {:>10} {:>10} {:>10} {:>10} {:>10}", "abs_rel", "sq_rel", "rmse", "rmse_log", "a1", "a2", "a3");
                println!(
                    "{:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4} {:>10.4}",
                    m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3
                );
                println!("{} images", r.count);
            }
            Ok(())
        }
        EvalWhat::Model(a) => {
            let e = a.evaluate()?;
            if a.json {
                println!("{}", serde_json::to_string(&e).expect("serialises"));
            } else {
                for (name, m) in [
                    ("metric", e.depth_metric),
                    ("median-scaled", e.depth_median_scaled),
                    ("constant, median-scaled", e.constant_median_scaled),
                    ("mean depth map, median-scaled", e.mean_map_median_scaled),
                ] {
                    if let Some(m) = m {
                        println!(
                            "depth ({name}): abs_rel {:.4} sq_rel {:.4} rmse {:.4} rmse_log {:.4} a1 {:.4} a2 {:.4} a3 {:.4}",
                            m.abs_rel, m.sq_rel, m.rmse, m.rmse_log, m.a1, m.a2, m.a3
                        );
                    }
                }
                if e.mean_map_median_scaled.is_none() && e.depth_count > 0 {
                    println!("no mean-depth-map baseline: the dataset has no training split with recorded depth (or this is it)");
                }
                println!("{} frames with depth, {} snippets with poses", e.depth_count, e.pose_count);
                if let (Some(m), Some(s)) = (e.ate_mean, e.ate_std) {
                    println!("snippet ATE {m:.4} +- {s:.4} m");
                }
                if let (Some(r), Some(z)) = (e.rotation_error_deg, e.zero_motion_rotation_error_deg) {
                    println!("snippet rotation error {r:.3} deg (zero motion {z:.3} deg)");
                }
                println!("reconstruction RMSE {:.2} (0-255), SSIM {:.4}", e.recon_rmse, e.recon_ssim);
                if let (Some(r), Some(q)) = (e.no_warp_recon_rmse, e.no_warp_recon_ssim) {
                    println!("no warp (baseline): reconstruction RMSE {r:.2}, SSIM {q:.4}");
                }
                if let (Some(m), Some(c)) = (e.recon_rmse_recorded_poses, e.constant_recon_rmse_recorded_poses) {
                    println!("with the recorded poses: reconstruction RMSE {m:.2} (median-scaled depth), constant depth {c:.2}");
                }
            }
            Ok(())
        }
        EvalWhat::Recon(a) => {
            let e = a.evaluate()?;
            if a.json {
                println!("{}", serde_json::to_string(&e.recon_scores()).expect("serialises"));
            } else {
                println!("reconstruction RMSE {:.2} (0-255), SSIM {:.4}", e.recon_rmse, e.recon_ssim);
            }
            Ok(())
        }
        EvalWhat::Trajectory { pred, gt, se3, delta, json } => {
            let t = evaluate_trajectory_files(pred, gt, !*se3, *delta)?;
            let (ate, scale, rpe_t, rpe_r) = (t.ate_rmse, t.alignment.scale, t.rpe_trans_rmse, t.rpe_rot_deg);
            if *json {
                println!("{}", serde_json::to_string(&t).expect("serialises"));
            } else {
                println!(
                    "ATE {ate:.4} m ({} alignment, scale {scale:.4}), RPE {rpe_t:.4} m / {rpe_r:.3} deg at delta {delta}, {} poses",
                    if *se3 { "SE(3)" } else { "sim(3)" },
                    t.count
                );
            }
            Ok(())
        }
        EvalWhat::Pose { pred, gt, json } => {
            let r = evaluate_pose_files(pred, gt)?;
            if *json {
                println!("{}", serde_json::to_string(&r).expect("serialises"));
            } else {
                println!(
                    "snippet ATE {:.4} +- {:.4} m over {} snippets; mean rotation error {:.3} deg",
                    r.ate_mean, r.ate_std, r.count, r.rot_err_deg
                );
            }
            Ok(())
        }
    }
}
