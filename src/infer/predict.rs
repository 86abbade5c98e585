//! Both networks on a snippet: DepthNet's disparity pyramid for every frame and
//! PoseNet's relative poses.

use burn::tensor::Tensor;

use crate::geometry::pose_vec_to_transform;
use crate::model::GeoNetModel;

/// Predicted poses (T_{r->s}) of each neighbour, `[batch, 4, 4]` each, and the
/// disparities of every frame per scale.
pub struct Prediction {
    /// Per scale (finest first), per frame, `[batch, 1, H_k, W_k]`.
    pub disps: Vec<Vec<Tensor<4>>>,
    /// Per neighbour (snippet order without the reference), `[batch, 4, 4]`.
    pub src_from_ref: Vec<Tensor<3>>,
    /// The pose vectors of `src_from_ref`, `[batch, N-1, 6]`: PoseNet's raw output, or
    /// the refined poses' where they were refined.
    pub pose_vecs: Tensor<3>,
    /// PoseNet's own output where the poses were refined ([`predict_batch`]), `[batch,
    /// N-1, 6]`; training pulls it towards the refined poses. `None` otherwise.
    pub posenet_vecs: Option<Tensor<3>>,
}

/// Runs DepthNet on every frame (stacked on the batch axis) and PoseNet on the snippet.
pub fn predict(model: &GeoNetModel, frames: &[Tensor<4>]) -> Prediction {
    let n = frames.len();
    let disps_stacked = model.depth.forward(Tensor::cat(frames.to_vec(), 0));
    let disps = disps_stacked.into_iter().map(|d| d.chunk(n, 0)).collect();
    let (src_from_ref, pose_vecs) = predict_poses(model, frames);
    Prediction { disps, src_from_ref, pose_vecs, posenet_vecs: None }
}

/// [`predict`] on a batch, with PoseNet's poses refined by the direct photometric
/// search (6 parameters, from PoseNet's poses) through the reference frame's predicted
/// depth where the model asks for it ([`crate::model::PoseNet::refine_iterations`]):
/// the views are synthesised
/// with the searched rotation and translation direction (constants) and PoseNet's
/// translation length (with its gradient; [`super::refine_prediction`]). PoseNet's own
/// output is kept in [`Prediction::posenet_vecs`].
pub fn predict_batch(model: &GeoNetModel, batch: &super::SnippetBatch) -> Prediction {
    refined_as_asked(model, predict(model, &batch.frames), batch)
}

/// `prediction` (of `model` on `batch`, its depths possibly replaced, e.g. by the
/// recorded ones) with its poses refined as [`predict_batch`] refines them.
pub fn refined_as_asked(model: &GeoNetModel, prediction: Prediction, batch: &super::SnippetBatch) -> Prediction {
    let iterations = model.pose.refine_iterations;
    if iterations == 0 {
        return prediction;
    }
    let search = crate::geometry::PoseSearch { iterations, ..Default::default() };
    let mut refined = super::refine_prediction(&prediction, batch, &search);
    refined.posenet_vecs = Some(prediction.pose_vecs);
    refined
}

/// DepthNet's depth of one image, metres, at the image's size: the image resized to the
/// model's `[height, width]` input, the finest-scale depth resized back (area average).
pub fn depth_of_image(
    model: &GeoNetModel,
    image: &crate::io::RgbImage,
    [height, width]: [usize; 2],
    device: &burn::tensor::Device,
) -> crate::io::DepthMap {
    let input = super::network_input(image, height, width);
    let x = Tensor::<4>::from_data(burn::tensor::TensorData::new(input, [1, 3, height, width]), device);
    let small: Vec<f32> = model.predict_depth(x).into_data().try_into_vec_as::<f32>().expect("float data");
    let data_m = crate::data::resize_rgb_area(&small, 1, width, height, image.width, image.height);
    crate::io::DepthMap { width: image.width, height: image.height, data_m }
}

/// PoseNet alone on the snippet: T_{r->s} of each neighbour (`[batch, 4, 4]`, snippet
/// order without the reference) and the raw output `[batch, N-1, 6]`.
pub fn predict_poses(model: &GeoNetModel, frames: &[Tensor<4>]) -> (Vec<Tensor<3>>, Tensor<3>) {
    let n = frames.len();
    let [b, _, _, _] = frames[0].dims();
    let reference = n / 2;
    let neighbours: Vec<Tensor<4>> = frames.iter().enumerate().filter(|(i, _)| *i != reference).map(|(_, f)| f.clone()).collect();
    let pose_vecs = model.pose.forward(frames[reference].clone(), &neighbours);
    let src_from_ref = (0..n - 1).map(|i| pose_vec_to_transform(pose_vecs.clone().slice([0..b, i..i + 1, 0..6]).reshape([b, 6]))).collect();
    (src_from_ref, pose_vecs)
}

/// PoseNet alone on whole snippets of images: `snippets` holds each snippet's N frames
/// in time order (N the model's snippet length, the reference in the middle), each image
/// resized to the model's `[height, width]` input as [`depth_of_image`] resizes it.
/// Returns per snippet the N-1 transforms `src_from_ref` (the neighbour's camera from
/// the reference's, model units), snippet order without the reference.
pub fn poses_of_snippets(
    model: &GeoNetModel,
    snippets: &[Vec<crate::io::RgbImage>],
    [height, width]: [usize; 2],
    device: &burn::tensor::Device,
) -> Vec<Vec<nalgebra::Matrix4<f64>>> {
    let Some(n) = snippets.first().map(Vec::len) else {
        return Vec::new();
    };
    assert!(snippets.iter().all(|s| s.len() == n), "every snippet has the same length");
    let b = snippets.len();
    let frames: Vec<Tensor<4>> = (0..n)
        .map(|i| {
            let data: Vec<f32> = snippets.iter().flat_map(|s| super::network_input(&s[i], height, width)).collect();
            Tensor::<4>::from_data(burn::tensor::TensorData::new(data, [b, 3, height, width]), device)
        })
        .collect();
    let (_, pose_vecs) = predict_poses(model, &frames);
    let flat = super::pose_vec_matrices(&pose_vecs);
    flat.chunks(n - 1).map(<[_]>::to_vec).collect()
}
