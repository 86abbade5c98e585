//! The readers of recordings, one per dataset format (TUM RGB-D, 7-Scenes, MobileRGBD,
//! KITTI raw and odometry, image folders), the detection of a folder's format, and
//! KITTI's evaluation set. Each gives a [`super::SequenceReader`].

pub(super) mod folder;
pub(super) mod formats;
pub(super) mod kitti_odometry;
pub(super) mod kitti_raw;
pub(super) mod kitti_test_set;
pub mod mobilergbd;
pub(super) mod seven_scenes;
pub(super) mod tum;
