//! `indoor-geonet odometry`'s pipeline: PoseNet's trajectory of a recording (from
//! `infer`), scored against the recorded poses where there are any, written as TUM and
//! KITTI files, a top-down chart, metrics.json and an optional Rerun recording.

use std::path::PathBuf;

use nalgebra::Matrix4;
use serde::Serialize;

use super::{TrajectoryScores, positions, relative_to_first, score_trajectory};
use crate::data::{FolderOptions, InputFormat, format_kitti_pose_line, format_pose_line, open_recording};
use crate::device::DeviceSpec;
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::infer::recording::{OdometryPaths, record_odometry};
use crate::infer::{Odometry, load_inference_model, odometry};
use crate::io::recording::Recording;
use crate::io::{Chart, Series, write_chart};
use crate::model::Precision;

/// What [`run_odometry`] reads and writes.
#[derive(Debug, Clone)]
pub struct OdometryOptions {
    /// The checkpoint.
    pub checkpoint: PathBuf,
    /// One recording (any format `prepare` reads but video).
    pub input: PathBuf,
    /// The recording's format ([`InputFormat::Auto`] detects it).
    pub format: InputFormat,
    /// Source frames between consecutive frames of a snippet (as in training), at least 1.
    pub stride: usize,
    /// Intrinsics of the input images (pixels) in place of the recording's own.
    pub intrinsics: Option<Intrinsics>,
    /// Output folder (created).
    pub out: PathBuf,
    /// Number format of the convolutions.
    pub precision: Precision,
    /// The device.
    pub device: DeviceSpec,
    /// Also write a Rerun recording (.rrd) here.
    pub rerun: Option<PathBuf>,
}

/// The scores of a trajectory against the recorded one (`metrics.json`): the
/// prediction sim(3)-aligned to the ground truth (both relative to their first camera).
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct OdometryMetrics {
    /// Poses scored.
    pub frames: usize,
    /// ATE after sim(3) alignment, metres.
    pub ate_rmse_sim3: f64,
    /// The alignment's scale (metres per model unit).
    pub scale: f64,
    /// RPE between consecutive poses, translation RMSE, metres.
    pub rpe_trans_rmse: f64,
    /// RPE between consecutive poses, mean rotation error, degrees.
    pub rpe_rot_deg: f64,
}

/// What [`run_odometry`] found.
#[derive(Debug, Clone, PartialEq)]
pub struct OdometryOutcome {
    /// Camera-to-world poses, the first camera being the world; model units (metres
    /// for a weakly supervised model).
    pub trajectory: Vec<Matrix4<f64>>,
    /// The scores, where the recording has ground-truth poses for three or more of them.
    pub metrics: Option<OdometryMetrics>,
}

/// Visual odometry on a recording with a checkpoint's PoseNet, written into
/// `options.out`: `trajectory.tum`, `trajectory.kitti`, `trajectory.png` and `.svg`
/// (top-down, x right and z forward of the first camera), and `metrics.json` with
/// [`OdometryMetrics`] where the recording has poses (a sim(3) alignment fits any two
/// positions, so fewer than three poses are not scored, with a warning).
pub fn run_odometry(options: &OdometryOptions) -> Result<OdometryOutcome> {
    crate::io::refuse_aliased_outputs(&[("--input", &options.input), ("--checkpoint", &options.checkpoint)], &[("--out", &options.out)])?;
    let (device, device_name) = options.device.open()?;
    eprintln!("device: {device_name}");
    let (model, meta) = load_inference_model(&options.checkpoint, &device, options.precision)?;
    // Opened first: a recording that cannot be written fails before the work.
    let rec = options.rerun.as_deref().map(|p| Recording::create(p, "indoor-geonet odometry", "frame")).transpose()?;
    let (n, h, w) = (meta.model.snippet_len, meta.model.height, meta.model.width);
    let k = options.intrinsics;
    let folder = FolderOptions { intrinsics: k, ..FolderOptions::new(&options.input) };
    let reader = open_recording(&options.input, options.format, k, folder)?;
    let Odometry { frame_ids, world_from_cam: trajectory } =
        odometry(&model, reader.as_ref(), &options.input, n, options.stride, [h, w], &device)?;
    let seq = reader.sequence();
    let out = &options.out;
    std::fs::create_dir_all(out).map_err(|e| Error::io(out, e))?;
    let tum: String = frame_ids.iter().zip(&trajectory).map(|(&i, m)| format_pose_line(seq.frames[i].timestamp_s, m) + "\n").collect();
    let kitti: String = trajectory.iter().map(|m| format_kitti_pose_line(m) + "\n").collect();
    crate::io::write_atomic(&out.join("trajectory.tum"), |f| f.write_all(tum.as_bytes()))?;
    crate::io::write_atomic(&out.join("trajectory.kitti"), |f| f.write_all(kitti.as_bytes()))?;

    // Top-down view: x (right) and z (forward) of the first camera's frame, metres.
    let top = |m: &[Matrix4<f64>]| positions(m).iter().map(|p| (p.x, p.z)).collect::<Vec<_>>();
    let mut title = format!("camera trajectory, {} poses", trajectory.len());
    let gt: Option<Vec<Matrix4<f64>>> = frame_ids.iter().map(|&i| seq.frames[i].world_from_cam).collect();
    let mut series = vec![];
    let mut aligned_poses: Option<(Vec<Matrix4<f64>>, f64)> = None;
    let mut gt_relative: Option<Vec<Matrix4<f64>>> = None;
    let mut metrics = None;
    let gt = gt.filter(|_| {
        let enough = trajectory.len() >= 3;
        if !enough {
            eprintln!(
                "warning: only {} poses (more frames or a smaller --stride would give more): too few to score against the ground truth",
                trajectory.len()
            );
        }
        enough
    });
    if let Some(gt) = &gt {
        // Ground truth relative to the first frame, and the prediction aligned to it.
        let gt_rel = relative_to_first(gt);
        let TrajectoryScores { ate_rmse, alignment: align, rpe_trans_rmse, rpe_rot_deg, .. } =
            score_trajectory(&trajectory, &gt_rel, true, 1);
        let aligned: Vec<(f64, f64)> = positions(&trajectory).iter().map(|p| align.apply(p)).map(|p| (p.x, p.z)).collect();
        aligned_poses = Some((trajectory.iter().map(|m| align.apply_to_pose(m)).collect(), align.scale));
        series.push(Series::line("ground truth", [30, 160, 60], top(&gt_rel)));
        series.push(Series::line(format!("predicted, sim(3)-aligned (scale {:.2})", align.scale), [200, 50, 40], aligned));
        title = format!("camera trajectory, {} poses: ATE {ate_rmse:.3} m", trajectory.len());
        let m = OdometryMetrics { frames: trajectory.len(), ate_rmse_sim3: ate_rmse, scale: align.scale, rpe_trans_rmse, rpe_rot_deg };
        crate::io::write_atomic(&out.join("metrics.json"), |f| f.write_all(serde_json::to_string_pretty(&m).expect("json").as_bytes()))?;
        println!(
            "ATE (sim(3) aligned) {ate_rmse:.4} m, RPE {rpe_trans_rmse:.4} m / {rpe_rot_deg:.3} deg per step, scale {:.3}, {} poses",
            align.scale,
            trajectory.len()
        );
        metrics = Some(m);
        gt_relative = Some(gt_rel);
    } else {
        series.push(Series::line("predicted (model units)", [200, 50, 40], top(&trajectory)));
        println!("{} poses (no ground truth to compare with)", trajectory.len());
    }
    // Without ground truth the trajectory is in the model's units (metres only for a
    // weakly supervised model).
    let unit = if gt.is_some() { "m" } else { "model units" };
    let chart = Chart {
        title,
        x_label: format!("x ({unit}), right"),
        y_label: format!("z ({unit}), forward"),
        equal_aspect: true,
        series,
        ..Default::default()
    };
    write_chart(&out.join("trajectory.png"), &chart, 560, 560)?;
    write_chart(&out.join("trajectory.svg"), &chart, 560, 560)?;
    eprintln!("wrote {}/trajectory.{{tum,kitti,png,svg}}", out.display());
    if let Some(rec) = rec {
        let paths = OdometryPaths {
            predicted: &trajectory,
            aligned: aligned_poses.as_ref().map(|(p, s)| (p.as_slice(), *s)),
            ground_truth: gt_relative.as_deref(),
        };
        record_odometry(&rec, &model, reader.as_ref(), &frame_ids, &paths, [h, w], &device, 10.0)?;
        let path = rec.path().to_path_buf();
        rec.finish()?;
        eprintln!("wrote {} ({} frames)", path.display(), frame_ids.len());
    }
    Ok(OdometryOutcome { trajectory, metrics })
}
