//! Evaluation: depth and pose metrics as pure functions (SPEC "Evaluation").

mod baseline;
mod depth_metrics;
mod files;
mod findings;
mod odometry;
mod pose_metrics;
mod snippets;
mod trajectory;

pub use baseline::{
    constant_depth_for, improvement, mean_depth_and_map, mean_depth_map, mean_gt_depth, mean_map_for, mean_map_summary, score_mean_map,
    score_mean_map_if, score_mean_map_of, score_mean_map_upto,
};
pub use depth_metrics::{DepthEvalOptions, DepthMetrics, depth_metrics, mean_metrics};
pub(crate) use depth_metrics::{median, upper_median};
pub use files::{
    Crop, DepthFileReport, DepthStack, PoseFileReport, evaluate_depth_files, evaluate_depth_paths, evaluate_pose_files,
    evaluate_trajectory_files, pair_by_name, read_depth_stack, read_tum_trajectory, score_paired_trajectory,
};
pub use findings::{
    Finding, LEARNED_GAIN, LEARNED_MOTION_GAIN, NEAR_CONSTANT_GAIN, ate_finding, depth_findings, findings_markdown, print_findings,
    reads_motion, reads_motion_statement,
};
pub use odometry::{OdometryMetrics, OdometryOptions, OdometryOutcome, run_odometry};
pub use pose_metrics::{snippet_ate, snippet_positions_from_gt, snippet_positions_from_pred, snippet_rotation_error_deg};
pub use snippets::{
    BatchObserver, BatchPredictor, BatchScores, ReconScores, SnippetEvaluation, depth_metrics_json, evaluate_checkpoint,
    evaluate_predictions, evaluate_snippets, evaluate_snippets_observed, evaluation_loader, reconstruction_scores, score_batch,
};
pub use trajectory::{
    Similarity, TrajectoryScores, absolute_trajectory_error, pair_by_timestamp, positions, relative_pose_error, relative_to_first,
    score_trajectory, umeyama,
};
