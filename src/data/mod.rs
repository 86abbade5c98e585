//! Datasets: recordings behind one reader trait, training snippets, batching with
//! augmentation, and a procedural indoor-scene renderer with exact ground truth.
//!
//! # Pipeline
//! 1. A [`SequenceReader`] turns one recording (TUM RGB-D, 7-Scenes, MobileRGBD, KITTI
//!    raw and odometry, a plain folder or decoded video, or the output of [`synth`]) into a [`Sequence`]: frames with timestamps, file paths,
//!    optional camera-to-world poses, and the intrinsics of the stored images.
//!    [`SequenceReader::load_frame`] decodes one [`Frame`] (RGB in [0, 1], depth in metres).
//! 2. [`prepare`] cuts sequences into snippets of N = 3 or 5 frames, resizes them
//!    (intrinsics scaled with [`Intrinsics::resized`](crate::geometry::Intrinsics::resized)),
//!    and writes the GeoNet / SfMLearner snippet layout (see [`snippet`]).
//! 3. [`SnippetDataset`] reads that layout (also when written by GeoNet's or the Indoor
//!    GeoNet authors' scripts) and [`Loader`] turns it into shuffled, augmented
//!    [`Batch`]es, decoded in parallel on a background thread ahead of training.
//!
//! # Conventions
//! Those of [`crate::geometry`]: camera x right, y down, z forward; pixel centre (row i,
//! column j) at x = j, y = i; transforms named `dst_from_src`; depth is the camera z
//! coordinate in metres, 0 = no measurement. Poses of recordings are `world_from_cam`
//! (camera-to-world, the TUM and 7-Scenes convention).

mod frame_list;
mod inputs;
mod loader;
mod manifest;
mod pose_text;
mod prepare;
mod reader;
mod readers;
mod rectify;
mod register;
mod resize;
mod rng;
pub mod snippet;
mod stride;
pub mod synth;

pub use frame_list::{FrameRef, FrameSubset, frame_number, read_frame_list};
pub use inputs::{FrameLists, FrameRange, InputOptions, apply_frame_lists, open_inputs, prepare_inputs};
pub use loader::{Augmentation, Batch, BatchIter, BatchTensors, Loader, LoaderConfig};
pub use manifest::{MANIFEST_FILE, Manifest, write_manifest};
pub use pose_text::{PoseDefect, RIGID_TOLERANCE, ReadPose, format_pose_line, parse_pose_line, read_matrix_pose_line, read_tum_pose_line};
pub use prepare::{MAX_SIDE, PrepareConfig, PrepareSummary, prepare};
pub use reader::{DepthFormat, Frame, FrameEntry, Sequence, SequenceReader, read_calibration};
pub use readers::folder::{FolderOptions, FolderReader};
pub use readers::formats::{InputFormat, detect_format, is_kitti_input, open_recording, recording_subfolders};
pub use readers::kitti_odometry::{
    KITTI_ODOMETRY_TEST, KITTI_ODOMETRY_TRAIN, KittiOdometryReader, format_kitti_pose_line, parse_kitti_pose, read_kitti_odometry_calib,
};
pub use readers::kitti_raw::{KittiRawCalib, KittiRawReader, read_velodyne};
pub use readers::kitti_test_set::{KITTI_GT_UNITS_PER_M, write_kitti_test_set};
pub use readers::mobilergbd;
pub use readers::mobilergbd::MobileRgbdReader;
pub use readers::seven_scenes::{SEVEN_SCENES_COLOUR_INTRINSICS, SEVEN_SCENES_INTRINSICS, SevenScenesReader};
pub use readers::tum::{TumReader, tum_default_intrinsics};
pub use rectify::{Rectification, rectify_snippet, snippet_rotations};
pub use register::{DepthRays, register_depth};
pub use resize::{resize_depth_valid_mean, resize_rgb_area};
pub use rng::SplitMix64;
pub use snippet::{
    DATASET_FILES, INDOOR_MAX_DEPTH_M, KITTI_MAX_DEPTH_M, META_FILE, Snippet, SnippetDataset, SnippetMeta, depth_units_for_range,
    write_snippet,
};
pub use stride::{
    DEFAULT_TARGET_PARALLAX_PX, MAX_AUTO_STRIDE, StrideChoice, StrideParallax, StrideSetting, UnmeasuredStride, measure_stride_parallax,
    resolve_stride, stride_for_parallax,
};
