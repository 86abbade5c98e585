//! The inference layer shared by evaluation, reports, diagnostics, validation, training
//! and the commands: snippet batches as tensors, both networks' predictions on them,
//! point clouds, trajectories chained from PoseNet, view synthesis from files'
//! contents, and `predict`'s pipeline over images, folders and videos. It depends on
//! `model`, `geometry`, `data`, `io` and `device` only; `eval` reaches the networks
//! through it, never through `train`.

mod batch;
mod images;
mod point_cloud;
mod pose_refine;
mod predict;
mod trajectory;
mod view;

pub use batch::SnippetBatch;
pub use images::{DepthOutput, PredictOptions, load_inference_model, predict_images};
pub use point_cloud::{ASSUMED_HFOV_DEG, PointCloud, point_cloud};
pub use pose_refine::{pose_tensors, pose_vec_matrices, refine_batch_poses, refine_prediction};
pub use predict::{Prediction, depth_of_image, poses_of_snippets, predict, predict_batch, predict_poses, refined_as_asked};
pub use trajectory::{Odometry, chain_poses, consecutive_poses, network_input, odometry, odometry_of_frames};
pub use view::synthesize_view;

pub mod recording;
