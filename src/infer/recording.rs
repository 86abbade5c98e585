//! What `predict`, `odometry` and `eval model` put into a Rerun recording
//! ([`crate::io::recording`], entity layout there): per time step a camera view (pose,
//! pinhole, image, predicted and ground-truth depth, back-projected coloured points),
//! and whole trajectories.

use nalgebra::Matrix4;

use super::{Prediction, point_cloud};
use crate::data::Batch;
use crate::error::Result;
use crate::geometry::Intrinsics;
use crate::io::recording::{CAMERA, Recording};
use crate::io::{DepthMap, RgbImage};

/// At most this many points of a view's cloud are logged (every k-th pixel's beyond):
/// the viewer also draws each depth image as points at full resolution.
pub const MAX_POINTS_PER_VIEW: usize = 20_000;

/// One camera view to record.
pub struct View<'a> {
    /// The input image.
    pub image: &'a RgbImage,
    /// The predicted depth, same size, model units (metres for weakly supervised models).
    pub depth: &'a DepthMap,
    /// The ground-truth depth, same size, metres, where known.
    pub ground_truth: Option<&'a DepthMap>,
    /// The intrinsics of `image`, pixels.
    pub intrinsics: &'a Intrinsics,
    /// The camera's pose in the recording's world frame (camera to world).
    pub world_from_cam: Matrix4<f64>,
}

/// Logs `view` at time step `step` as [`CAMERA`]: its pose, pinhole and image, the
/// depth maps, and the predicted depth's points closer than `max_depth_m`.
pub fn record_view(rec: &Recording, step: usize, view: &View, max_depth_m: f32) -> Result<()> {
    let k = view.intrinsics;
    rec.set_step(step);
    rec.log_pose(CAMERA, &view.world_from_cam)?;
    rec.log_image(CAMERA, view.image, [k.fx, k.fy, k.cx, k.cy])?;
    rec.log_depth(CAMERA, "depth", view.depth)?;
    if let Some(gt) = view.ground_truth {
        rec.log_depth(CAMERA, "ground_truth_depth", gt)?;
    }
    let cloud = point_cloud(view.depth, view.image, k, max_depth_m);
    let every = cloud.points.len().div_ceil(MAX_POINTS_PER_VIEW).max(1);
    let points: Vec<[f32; 3]> = cloud.points.iter().step_by(every).copied().collect();
    let colours: Vec<[u8; 3]> = cloud.colours.iter().step_by(every).copied().collect();
    rec.log_points(&format!("{CAMERA}/points"), &points, &colours)
}

/// Logs a camera path `name` (one pose per time step from 0, camera to world): the whole
/// path as a line strip, and each pose on the timeline as `world/<name>_camera`.
pub fn record_trajectory(rec: &Recording, name: &str, world_from_cam: &[Matrix4<f64>], rgb: [u8; 3]) -> Result<()> {
    let centres: Vec<[f64; 3]> = world_from_cam.iter().map(|m| [m[(0, 3)], m[(1, 3)], m[(2, 3)]]).collect();
    rec.log_path(name, &centres, rgb)?;
    for (step, pose) in world_from_cam.iter().enumerate() {
        rec.set_step(step);
        rec.log_pose(&format!("world/{name}_camera"), pose)?;
    }
    Ok(())
}

/// Logs the reference view of every snippet of `batch` (steps `first_step..`), with the
/// prediction `p` made for it: image and ground truth at the network's resolution, the
/// camera placed by the snippet's ground-truth pose where known (else at the origin).
pub fn record_batch(rec: &Recording, first_step: usize, batch: &Batch, p: &Prediction, max_depth_m: f32) -> Result<()> {
    let (n, h, w) = (batch.snippet_len, batch.height, batch.width);
    let r = n / 2;
    let depth_m: Vec<f32> =
        crate::geometry::disp_to_depth(p.disps[0][r].clone()).into_data().convert::<f32>().try_into_vec::<f32>().expect("float depths");
    for b in 0..batch.batch_size {
        let image = batch.frame_image(b, r);
        let depth = DepthMap { width: w, height: h, data_m: depth_m[b * h * w..(b + 1) * h * w].to_vec() };
        let ground_truth = batch.depth_m.as_ref().map(|d| DepthMap {
            width: w,
            height: h,
            data_m: d[(b * n + r) * h * w..(b * n + r + 1) * h * w].to_vec(),
        });
        let world_from_cam = batch.world_from_cam[b].as_ref().map(|poses| poses[r]).unwrap_or_else(Matrix4::identity);
        let view =
            View { image: &image, depth: &depth, ground_truth: ground_truth.as_ref(), intrinsics: &batch.intrinsics[b], world_from_cam };
        record_view(rec, first_step + b, &view, max_depth_m)?;
    }
    Ok(())
}

/// The camera paths of an odometry run, one pose per recorded frame (camera to world).
pub struct OdometryPaths<'a> {
    /// PoseNet's chained poses, model units.
    pub predicted: &'a [Matrix4<f64>],
    /// The prediction aligned to the ground truth, and the alignment's scale, where the
    /// ground truth is known.
    pub aligned: Option<(&'a [Matrix4<f64>], f64)>,
    /// The ground truth relative to the first frame, where known.
    pub ground_truth: Option<&'a [Matrix4<f64>]>,
}

/// Records an odometry run: the three paths (`predicted`, `aligned`, `ground_truth`) as
/// line strips and per-frame transforms, and for every frame `frame_ids[step]` of
/// `reader` its view with DepthNet's depth, the camera at the aligned pose (its depth
/// multiplied by the alignment's scale, so that the points land in the ground truth's
/// metres) or, without ground truth, at the predicted one.
pub fn record_odometry(
    rec: &Recording,
    model: &crate::model::GeoNetModel,
    reader: &dyn crate::data::SequenceReader,
    frame_ids: &[usize],
    paths: &OdometryPaths,
    size: [usize; 2],
    device: &burn::tensor::Device,
    max_depth_m: f32,
) -> Result<()> {
    record_trajectory(rec, "predicted", paths.predicted, [200, 50, 40])?;
    if let Some((aligned, _)) = paths.aligned {
        record_trajectory(rec, "aligned", aligned, [240, 150, 30])?;
    }
    if let Some(gt) = paths.ground_truth {
        record_trajectory(rec, "ground_truth", gt, [30, 160, 60])?;
    }
    let (cameras, scale) = paths.aligned.unwrap_or((paths.predicted, 1.0));
    let k = reader.sequence().intrinsics;
    for (step, &i) in frame_ids.iter().enumerate() {
        let frame = reader.load_frame(i)?;
        let mut depth = super::depth_of_image(model, &frame.rgb, size, device);
        depth.data_m.iter_mut().for_each(|d| *d *= scale as f32);
        let view =
            View { image: &frame.rgb, depth: &depth, ground_truth: frame.depth.as_ref(), intrinsics: &k, world_from_cam: cameras[step] };
        record_view(rec, step, &view, max_depth_m)?;
    }
    Ok(())
}
