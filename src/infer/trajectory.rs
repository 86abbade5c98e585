//! Camera trajectories from PoseNet: relative poses of consecutive snippets, chained.

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Matrix4;

use crate::geometry::pose_vec_to_matrix;
use crate::model::GeoNetModel;

/// Snippets per PoseNet batch in [`consecutive_poses`].
const BATCH: usize = 8;

/// PoseNet's `T_{t -> t+1}` (the next frame's camera from the current one's, `src_from_ref`
/// with the next frame as source) for every pair of consecutive frames that is the
/// centre of a full snippet: `frames` are the model's inputs (planar RGB in [-1, 1],
/// `[3, H, W]` each), `snippet_len` the model's snippet length N. Returns one transform per
/// centre `r..len-r` (r = N/2): snippet `c` gives the motion from frame `c` to `c + 1`.
pub fn consecutive_poses(
    model: &GeoNetModel,
    frames: &[Vec<f32>],
    snippet_len: usize,
    height: usize,
    width: usize,
    device: &Device,
) -> Vec<Matrix4<f64>> {
    let (n, r) = (snippet_len, snippet_len / 2);
    if frames.len() < n {
        return Vec::new();
    }
    let centres: Vec<usize> = (r..frames.len() - r).collect();
    let mut steps = Vec::with_capacity(centres.len());
    for chunk in centres.chunks(BATCH) {
        let b = chunk.len();
        let mut data = Vec::with_capacity(b * 3 * n * height * width);
        for &c in chunk {
            data.extend_from_slice(&frames[c]);
            for k in (c - r..=c + r).filter(|&k| k != c) {
                data.extend_from_slice(&frames[k]);
            }
        }
        let x = Tensor::<4>::from_data(TensorData::new(data, [b, 3 * n, height, width]), device);
        let poses: Vec<f64> = model.pose.forward_stacked(x).into_data().try_into_vec_as::<f64>().expect("float data");
        // The neighbours are in snippet order without the reference: index r is c + 1.
        for i in 0..b {
            let v: [f64; 6] = poses[(i * (n - 1) + r) * 6..(i * (n - 1) + r + 1) * 6].try_into().expect("6 values");
            steps.push(pose_vec_to_matrix(&v));
        }
    }
    steps
}

/// A trajectory estimated from a recording ([`odometry`]).
#[derive(Debug, Clone, PartialEq)]
pub struct Odometry {
    /// The recording's frame index of each pose.
    pub frame_ids: Vec<usize>,
    /// Camera-to-world poses, the first camera being the world (identity).
    pub world_from_cam: Vec<Matrix4<f64>>,
}

/// Visual odometry on `reader`'s recording: every `stride`-th frame, resized to the
/// model's `[height, width]` input (frames decoded in parallel), cut into snippets of
/// the model's `snippet_len`, PoseNet's motion between consecutive centres chained
/// ([`consecutive_poses`], [`chain_poses`]). The poses belong to the frames
/// `r, r + 1, ...` of that thinned list (r = N/2). Errors naming `source` (the
/// recording's folder) where it has fewer frames than one snippet needs.
pub fn odometry(
    model: &GeoNetModel,
    reader: &dyn crate::data::SequenceReader,
    source: &std::path::Path,
    snippet_len: usize,
    stride: usize,
    [height, width]: [usize; 2],
    device: &Device,
) -> crate::Result<Odometry> {
    if stride == 0 {
        return Err(crate::Error::invalid("--stride", "must be at least 1"));
    }
    let seq = reader.sequence();
    let count = seq.frames.len();
    let needed = (snippet_len - 1) * stride + 1;
    if count < needed {
        return Err(crate::Error::format(
            source,
            format!("{count} frames: at least {needed} are needed for {snippet_len}-frame snippets with stride {stride}"),
        ));
    }
    odometry_of_frames(model, count, &|i| Ok(reader.load_frame(i)?.rgb), snippet_len, stride, [height, width], device)
}

/// The pipeline of [`odometry`] on any `count` frames, frame `i` given by `image(i)`
/// (loaded in parallel), once the caller has checked that `stride >= 1` and that
/// `count` holds one snippet: every `stride`-th frame, PoseNet's motion between
/// consecutive snippet centres chained; [`Odometry::frame_ids`] index `0..count`.
pub fn odometry_of_frames(
    model: &GeoNetModel,
    count: usize,
    image: &(dyn Fn(usize) -> crate::Result<crate::io::RgbImage> + Sync),
    snippet_len: usize,
    stride: usize,
    [height, width]: [usize; 2],
    device: &Device,
) -> crate::Result<Odometry> {
    use rayon::prelude::*;
    let indices: Vec<usize> = (0..count).step_by(stride).collect();
    let frames: Vec<Vec<f32>> = indices.par_iter().map(|&i| Ok(network_input(&image(i)?, height, width))).collect::<crate::Result<_>>()?;
    let world_from_cam = chain_poses(&consecutive_poses(model, &frames, snippet_len, height, width, device));
    let frame_ids = (snippet_len / 2..snippet_len / 2 + world_from_cam.len()).map(|k| indices[k]).collect();
    Ok(Odometry { frame_ids, world_from_cam })
}

/// `image` resized (area average) to `height x width` and mapped to [-1, 1]: a network
/// input, planar `[3, height, width]`.
pub fn network_input(image: &crate::io::RgbImage, height: usize, width: usize) -> Vec<f32> {
    crate::data::resize_rgb_area(&image.data, 3, image.width, image.height, width, height).iter().map(|v| v * 2.0 - 1.0).collect()
}

/// Chains relative poses `T_{t -> t+1}` into camera-to-world poses, the first camera
/// being the world: `world_from_0 = I`, `world_from_{t+1} = world_from_t * T_{t -> t+1}^-1`.
pub fn chain_poses(steps: &[Matrix4<f64>]) -> Vec<Matrix4<f64>> {
    let mut trajectory = vec![Matrix4::identity()];
    for step in steps {
        let last = *trajectory.last().expect("non-empty");
        trajectory.push(last * step.try_inverse().expect("rigid transforms are invertible"));
    }
    trajectory
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn chaining_recovers_a_known_trajectory() {
        // A camera moving 0.1 m forward and yawing 0.05 rad per frame.
        let world_from: Vec<Matrix4<f64>> =
            (0..6).map(|t| pose_vec_to_matrix(&[0.0, 0.0, 0.1 * t as f64, 0.0, 0.05 * t as f64, 0.0])).collect();
        // T_{t -> t+1} = cam_{t+1}_from_world * world_from_cam_t.
        let steps: Vec<Matrix4<f64>> = world_from.windows(2).map(|p| p[1].try_inverse().unwrap() * p[0]).collect();
        let chained = chain_poses(&steps);
        let first_inv = world_from[0].try_inverse().unwrap();
        for (a, b) in chained.iter().zip(&world_from) {
            assert!((a - first_inv * b).norm() < 1e-12, "{a} vs {b}");
        }
        assert_eq!(chain_poses(&[]), vec![Matrix4::identity()]);
    }
}
