//! `indoor-geonet odometry`: a camera trajectory from a frame sequence by chaining the
//! poses PoseNet predicts.

use std::path::PathBuf;

use nalgebra::Matrix4;
use serde_json::json;

use super::load_inference_model;
use crate::data::{FolderOptions, InputFormat, format_kitti_pose_line, format_pose_line, open_recording};
use crate::device::DeviceSpec;
use crate::error::{Error, Result};
use crate::eval::{TrajectoryScores, positions, relative_to_first, score_trajectory};
use crate::geometry::Intrinsics;
use crate::infer::recording::{OdometryPaths, record_odometry};
use crate::infer::{Odometry, odometry};
use crate::io::recording::Recording;
use crate::io::{Chart, Series, write_chart};
use crate::model::Precision;

/// Arguments of `indoor-geonet odometry`.
#[derive(Debug, clap::Args)]
pub struct OdometryArgs {
    /// The model.
    #[arg(long)]
    pub checkpoint: PathBuf,
    /// One recording: a TUM RGB-D or 7-Scenes folder, or a folder of images.
    #[arg(long)]
    pub input: PathBuf,
    /// The recording's format: auto (detected as `prepare` detects it), tum, 7scenes,
    /// folder (a plain folder of ordered images), kitti-odometry, kitti-raw or
    /// mobilergbd (Kinect v2 calibration); `prepare --help` describes each layout. Not
    /// video: decode it with `prepare --format video` and pass its frames/ folder.
    #[arg(long, value_enum, default_value = "auto", hide_possible_values = true)]
    pub format: InputFormat,
    /// Source frames between consecutive frames of a snippet (as in training).
    #[arg(long, default_value_t = 1)]
    pub stride: usize,
    /// Intrinsics "fx fy cx cy" of the input images, pixels, instead of the recording's
    /// own for TUM, 7-Scenes and image folders (a folder without calibration.txt needs
    /// them; KITTI and MobileRGBD read their calibration files); they place the Rerun
    /// recording's point clouds, PoseNet itself does not read them.
    #[arg(long)]
    pub intrinsics: Option<String>,
    /// Output folder: trajectory.tum, trajectory.kitti, trajectory.png and .svg (a
    /// top-down plot in metres) and metrics.json when the recording has ground-truth poses.
    #[arg(long)]
    pub out: PathBuf,
    /// Number format of the convolutions: `bf16` runs them on the CPU's AMX bf16 units
    /// (about 1.8x faster on ResNet-50; results within about 0.1% of f32), where the CPU
    /// has them (else in f32 on bf16-rounded weights, slower).
    #[arg(long, value_enum, default_value = "f32")]
    pub precision: Precision,
    /// The device: cpu (default), wgpu, wgpu:N, wgpu:cpu, cuda:N.
    #[arg(long, default_value = "cpu")]
    pub device: DeviceSpec,
    /// Also write a Rerun recording (.rrd): the predicted, aligned and ground-truth camera
    /// paths, and per frame the image, DepthNet's depth and the point cloud at the camera's
    /// pose (needs a build with `--features rerun`).
    #[arg(long, value_name = "FILE.rrd")]
    pub rerun: Option<PathBuf>,
}

/// Runs `indoor-geonet odometry`.
pub fn run(args: &OdometryArgs) -> Result<()> {
    crate::io::refuse_aliased_outputs(&[("--input", &args.input), ("--checkpoint", &args.checkpoint)], &[("--out", &args.out)])?;
    let (device, device_name) = args.device.open()?;
    eprintln!("device: {device_name}");
    let (model, meta) = load_inference_model(&args.checkpoint, &device, args.precision)?;
    // Opened first: a recording that cannot be written fails before the work.
    let rec = args.rerun.as_deref().map(|p| Recording::create(p, "indoor-geonet odometry", "frame")).transpose()?;
    let (n, h, w) = (meta.model.seq_len, meta.model.height, meta.model.width);
    let k = args.intrinsics.as_deref().map(|s| Intrinsics::parse(s, "--intrinsics")).transpose()?;
    let folder = FolderOptions { intrinsics: k, ..FolderOptions::new(&args.input) };
    let reader = open_recording(&args.input, args.format, k, folder)?;
    let Odometry { frame_ids, world_from_cam: trajectory } =
        odometry(&model, reader.as_ref(), &args.input, n, args.stride, [h, w], &device)?;
    let seq = reader.sequence();
    std::fs::create_dir_all(&args.out).map_err(|e| Error::io(&args.out, e))?;
    let tum: String = frame_ids.iter().zip(&trajectory).map(|(&i, m)| format_pose_line(seq.frames[i].timestamp_s, m) + "\n").collect();
    let kitti: String = trajectory.iter().map(|m| format_kitti_pose_line(m) + "\n").collect();
    crate::io::write_atomic(&args.out.join("trajectory.tum"), |f| f.write_all(tum.as_bytes()))?;
    crate::io::write_atomic(&args.out.join("trajectory.kitti"), |f| f.write_all(kitti.as_bytes()))?;

    // Top-down view: x (right) and z (forward) of the first camera's frame, metres.
    let top = |m: &[Matrix4<f64>]| positions(m).iter().map(|p| (p.x, p.z)).collect::<Vec<_>>();
    let mut title = format!("camera trajectory, {} poses", trajectory.len());
    let gt: Option<Vec<Matrix4<f64>>> = frame_ids.iter().map(|&i| seq.frames[i].world_from_cam).collect();
    let mut series = vec![];
    let mut aligned_poses: Option<(Vec<Matrix4<f64>>, f64)> = None;
    let mut gt_relative: Option<Vec<Matrix4<f64>>> = None;
    // A sim(3) alignment fits any two positions exactly: an ATE needs three or more.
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
        let TrajectoryScores { ate_rmse: ate, alignment: align, rpe_trans_rmse: rpe_t, rpe_rot_deg: rpe_r, .. } =
            score_trajectory(&trajectory, &gt_rel, true, 1);
        let aligned: Vec<(f64, f64)> = positions(&trajectory).iter().map(|p| align.apply(p)).map(|p| (p.x, p.z)).collect();
        aligned_poses = Some((trajectory.iter().map(|m| align.apply_to_pose(m)).collect(), align.scale));
        series.push(Series::line("ground truth", [30, 160, 60], top(&gt_rel)));
        series.push(Series::line(format!("predicted, sim(3)-aligned (scale {:.2})", align.scale), [200, 50, 40], aligned));
        title = format!("camera trajectory, {} poses: ATE {ate:.3} m", trajectory.len());
        let metrics =
            json!({"frames": trajectory.len(), "ate_rmse_sim3": ate, "scale": align.scale, "rpe_trans_rmse": rpe_t, "rpe_rot_deg": rpe_r});
        crate::io::write_atomic(&args.out.join("metrics.json"), |f| {
            f.write_all(serde_json::to_string_pretty(&metrics).expect("json").as_bytes())
        })?;
        println!(
            "ATE (sim(3) aligned) {ate:.4} m, RPE {rpe_t:.4} m / {rpe_r:.3} deg per step, scale {:.3}, {} poses",
            align.scale,
            trajectory.len()
        );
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
    write_chart(&args.out.join("trajectory.png"), &chart, 560, 560)?;
    write_chart(&args.out.join("trajectory.svg"), &chart, 560, 560)?;
    eprintln!("wrote {}/trajectory.{{tum,kitti,png,svg}}", args.out.display());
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
    Ok(())
}
