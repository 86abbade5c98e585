//! Cameras, poses, projection and view synthesis.
//!
//! # Conventions (used everywhere in indoor-geonet)
//! - **Camera frame**: x right, y down, z forward (optical axis); right-handed; metres.
//! - **Pixels**: pixel (row i, column j) has its centre at x = j, y = i, so the image spans
//!   x in [0, W-1] and y in [0, H-1] at pixel centres (PyTorch's
//!   `grid_sample(align_corners=True)` on coordinates normalised by W-1 and H-1).
//! - **Vectors are columns**; a transform `b_from_a` maps points expressed in frame `a`
//!   to frame `b`: `p_b = b_from_a * p_a`, so products read right to left.
//! - **Pose vectors** `[tx, ty, tz, rx, ry, rz]` (metres, radians) describe
//!   `src_from_ref` (the SPEC's T_{r->s}): rotation `R = Rx(rx) Ry(ry) Rz(rz)`, then
//!   translation, `p_src = R p_ref + t`.
//! - **Depth** is the camera z coordinate in metres (not the ray length); `disp = 1/depth`.
//!
//! Tensor functions are batched over a leading batch axis `B` and work on any burn
//! device (CPU `flex`, autodiff, GPU) and float dtype (f32, f64): every constant they
//! create takes the dtype and device of their inputs.

mod direct_align;
mod intrinsics;
mod parallax;
mod pose;
mod projection;
mod rectify;
mod warp;

pub use direct_align::{DEFAULT_SEARCH_ITERATIONS, PoseFit, PoseSearch, align_pose};
pub use intrinsics::Intrinsics;
pub(crate) use intrinsics::parse_numbers as intrinsics_parse_numbers;
pub use parallax::{MotionSplit, split_image_motion};
pub use pose::{euler_to_rotation, invert_transform, matrix_to_pose_vec, pose_vec_to_matrix, pose_vec_to_transform, rotation_to_euler};
pub use projection::{backproject, pixel_grid, project, rigid_flow};
pub use rectify::{RotationFit, estimate_rotation, grey, rotate_depth, rotate_image};
pub use warp::{InverseWarp, WarpOptions, bilinear_sample, bilinear_sample_generic, in_image_mask, inverse_warp};

use burn::tensor::Tensor;

/// Converts disparity to depth: `depth = 1 / disp` (metres when `disp` is in 1/m).
///
/// # Shapes
/// - `disp`: any shape, strictly positive (the networks' heads output `a*sigmoid + 0.01`).
pub fn disp_to_depth<const D: usize>(disp: Tensor<D>) -> Tensor<D> {
    disp.recip()
}
