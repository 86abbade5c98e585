//! View synthesis from files' contents (the `warp` command).

use burn::tensor::{DType, Device, Tensor, TensorData};

use crate::geometry::{Intrinsics, WarpOptions, inverse_warp, pose_vec_to_matrix};
use crate::io::{DepthMap, RgbImage, is_valid_depth};

/// Synthesises the reference view from `source` (the neighbour image), the reference
/// depth and `src_from_ref`, on the CPU backend.
///
/// Returns the synthesised image (planar RGB in [0, 1], `[3, H, W]` of the depth map,
/// black where invalid) and the validity mask (`[H, W]`, 1 valid). Pixels without depth
/// (0 or non-finite) are invalid.
pub fn synthesize_view(source: &RgbImage, depth: &DepthMap, src_from_ref: &[f64; 6], k: &Intrinsics) -> (Vec<f32>, Vec<f32>) {
    let device = Device::flex();
    let (h, w) = (depth.height, depth.width);
    let has_depth: Vec<f32> = depth.data_m.iter().map(|&d| if is_valid_depth(d) { 1.0 } else { 0.0 }).collect();
    // Pixels without depth get a dummy depth of 1 m; they are masked out below.
    let depth_filled: Vec<f32> = depth.data_m.iter().zip(&has_depth).map(|(&d, &v)| if v > 0.0 { d } else { 1.0 }).collect();
    let src = Tensor::<4>::from_data(TensorData::new(source.data.clone(), [1, 3, source.height, source.width]), &device);
    let depth_t = Tensor::<4>::from_data(TensorData::new(depth_filled, [1, 1, h, w]), &device);
    let m = pose_vec_to_matrix(src_from_ref);
    let pose: Vec<f64> = m.transpose().as_slice().to_vec();
    let pose = Tensor::<3>::from_data(TensorData::new(pose, [1, 4, 4]), (&device, DType::F32));
    let kt = k.to_tensor(1, &device, DType::F32);
    let warped = inverse_warp(src, depth_t, pose, kt, WarpOptions::default());
    let has_depth_t = Tensor::<4>::from_data(TensorData::new(has_depth, [1, 1, h, w]), &device);
    let valid = warped.valid * has_depth_t;
    let image = warped.image * valid.clone();
    let to_vec = |t: Tensor<4>| t.into_data().try_into_vec_as::<f32>().expect("float tensor data");
    (to_vec(image), to_vec(valid))
}
