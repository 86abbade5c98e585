//! Poses refined by direct photometric alignment ([`crate::geometry::align_pose`]):
//! each neighbour's `src_from_ref` searched from a start (zero motion, or PoseNet's
//! prediction) through a reference depth (the recorded one, or DepthNet's).

use burn::tensor::{Device, Tensor, TensorData};
use nalgebra::Matrix4;
use rayon::prelude::*;

use super::{Prediction, SnippetBatch};
use crate::geometry::{PoseSearch, align_pose, grey, matrix_to_pose_vec, pose_vec_to_matrix};

/// Each neighbour's pose searched from `init` (`batch * (N-1)` transforms, sample-major,
/// neighbours in snippet order without the reference) through `depth_ref` (the
/// reference frame's depth of each sample, `[batch, H, W]`, any units; 0 or
/// non-finite = unknown) on `batch`'s frames (read back from the tensors: only a
/// refining caller pays for the copy) with its intrinsics. The translations come out in
/// the depth's units. Pairs run in parallel.
pub fn refine_batch_poses(batch: &SnippetBatch, depth_ref: &[f32], init: &[Matrix4<f64>], search: &PoseSearch) -> Vec<Matrix4<f64>> {
    let n = batch.frames.len();
    let [b, _, h, w] = batch.frames[0].dims();
    assert_eq!(depth_ref.len(), b * h * w, "one reference depth map per sample");
    assert_eq!(init.len(), b * (n - 1), "one start per neighbour");
    let r = n / 2;
    let host = |t: &Tensor<4>| t.clone().detach().into_data().try_into_vec_as::<f32>().expect("float data");
    // Grey planes per frame, sample-major within each: `greys[i][s]`.
    let greys: Vec<Vec<Vec<f32>>> = batch.frames.iter().map(|f| host(f).chunks(3 * h * w).map(|rgb| grey(rgb, w, h)).collect()).collect();
    (0..b * (n - 1))
        .into_par_iter()
        .map(|pair| {
            let (s, slot) = (pair / (n - 1), pair % (n - 1));
            let src = if slot < r { slot } else { slot + 1 };
            let depth = &depth_ref[s * h * w..(s + 1) * h * w];
            align_pose(&greys[r][s], &greys[src][s], depth, w, h, &batch.intrinsics_host[s], &init[pair], search).src_from_ref
        })
        .collect()
}

/// The transforms of a `[batch, N-1, 6]` pose-vector tensor (sample-major, as
/// [`refine_batch_poses`] takes them).
pub fn pose_vec_matrices(pose_vecs: &Tensor<3>) -> Vec<Matrix4<f64>> {
    let v: Vec<f64> = pose_vecs.clone().into_data().try_into_vec_as::<f64>().expect("float data");
    v.chunks(6).map(|p| pose_vec_to_matrix(&p.try_into().expect("6 values"))).collect()
}

/// `batch * n_src` transforms (sample-major) as a prediction's pose fields on `device`:
/// one `[batch, 4, 4]` tensor per neighbour and the pose vectors `[batch, n_src, 6]`.
pub fn pose_tensors(poses: &[Matrix4<f64>], batch: usize, n_src: usize, device: &Device) -> (Vec<Tensor<3>>, Tensor<3>) {
    assert_eq!(poses.len(), batch * n_src, "one transform per neighbour");
    let per_neighbour = (0..n_src)
        .map(|i| {
            let data: Vec<f32> =
                (0..batch).flat_map(|s| (0..16).map(move |k| (s, k))).map(|(s, k)| poses[s * n_src + i][(k / 4, k % 4)] as f32).collect();
            Tensor::<3>::from_data(TensorData::new(data, [batch, 4, 4]), device)
        })
        .collect();
    let vecs: Vec<f32> = poses.iter().flat_map(|m| matrix_to_pose_vec(m).map(|v| v as f32)).collect();
    (per_neighbour, Tensor::<3>::from_data(TensorData::new(vecs, [batch, n_src, 6]), device))
}

/// `prediction` with its poses refined by [`refine_batch_poses`]: started from its own
/// poses, through its own reference depth (the finest scale's). The depths are kept.
///
/// The transforms of the result ([`Prediction::src_from_ref`], what the views are
/// synthesised with) take their rotation and their translation's direction from the
/// search (constants) and the length of their translation from the prediction's own
/// (which keeps its gradient): the depth's free scale stays tied to PoseNet's
/// translation as without refinement. Taking the searched translation whole let the
/// depth grow without bound on real frames (the search re-scales its translation to
/// any depth). [`Prediction::pose_vecs`] are the searched
/// poses (what is scored).
pub fn refine_prediction(prediction: &Prediction, batch: &SnippetBatch, search: &PoseSearch) -> Prediction {
    let r = batch.frames.len() / 2;
    let depth: Vec<f32> = prediction.disps[0][r].clone().detach().recip().into_data().try_into_vec_as::<f32>().expect("float data");
    let start = pose_vec_matrices(&prediction.pose_vecs.clone().detach());
    let refined = refine_batch_poses(batch, &depth, &start, search);
    let [b, n_src, _] = prediction.pose_vecs.dims();
    assert_eq!(prediction.src_from_ref.len(), n_src, "one transform per neighbour");
    let (searched, pose_vecs) = pose_tensors(&refined, b, n_src, &prediction.pose_vecs.device());
    let src_from_ref = searched
        .into_iter()
        .zip(&prediction.src_from_ref)
        .map(|(searched, own)| {
            let rotation = searched.clone().slice([0..b, 0..3, 0..3]);
            let own_t = own.clone().slice([0..b, 0..3, 3..4]);
            let searched_t = searched.slice([0..b, 0..3, 3..4]);
            let length = |t: Tensor<3>| (t.clone() * t).sum_dim(1).sqrt();
            // Where the search found (almost) no translation, its direction is noise:
            // keep the prediction's own translation there.
            let found = length(searched_t.clone()).greater_elem(1e-6).float().cast(own_t.dtype()).detach();
            let direction = searched_t.clone() / length(searched_t).clamp_min(1e-6);
            let translation = direction * length(own_t.clone()) * found.clone() + own_t * found.neg().add_scalar(1.0);
            let bottom = own.clone().slice([0..b, 3..4, 0..4]).detach();
            Tensor::cat(vec![Tensor::cat(vec![rotation, translation], 2), bottom], 1)
        })
        .collect();
    Prediction { disps: prediction.disps.clone(), src_from_ref, pose_vecs, posenet_vecs: None }
}
