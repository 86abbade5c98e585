//! Without the cargo feature `rerun`: the same API as the Rerun recordings
//! (`recording.rs`), whose [`Recording::create`] says how to get a build that has them.

use std::path::Path;

use nalgebra::Matrix4;

use super::{DepthMap, RgbImage};
use crate::error::{Error, Result};

/// Entity of the camera whose pose, image and depth are logged.
pub const CAMERA: &str = "world/camera";

/// A recording; none can be opened in a build without the `rerun` feature.
pub struct Recording {
    never: std::convert::Infallible,
}

fn unsupported() -> Error {
    Error::invalid(
        "--rerun",
        "this binary was built without Rerun support: rebuild with `cargo build --release --features rerun` (docs/export.md)",
    )
}

impl Recording {
    /// Always an error here: this build has no Rerun SDK.
    pub fn create(_path: &Path, _application: &'static str, _timeline: &'static str) -> Result<Self> {
        Err(unsupported())
    }
    /// The file being written.
    pub fn path(&self) -> &Path {
        match self.never {}
    }
    /// Moves to time step `step`.
    pub fn set_step(&self, _step: usize) {
        match self.never {}
    }
    /// The pose of a camera entity, camera to world.
    pub fn log_pose(&self, _entity: &str, _world_from_cam: &Matrix4<f64>) -> Result<()> {
        match self.never {}
    }
    /// The camera's image with its pinhole model `[fx, fy, cx, cy]`.
    pub fn log_image(&self, _camera: &str, _image: &RgbImage, _k: [f64; 4]) -> Result<()> {
        match self.never {}
    }
    /// A depth map in metres as `<camera>/image/<name>`.
    pub fn log_depth(&self, _camera: &str, _name: &str, _depth: &DepthMap) -> Result<()> {
        match self.never {}
    }
    /// A coloured point cloud as `entity`.
    pub fn log_points(&self, _entity: &str, _points: &[[f32; 3]], _colours: &[[u8; 3]]) -> Result<()> {
        match self.never {}
    }
    /// A whole camera path as `world/trajectory/<name>`.
    pub fn log_path(&self, _name: &str, _centres: &[[f64; 3]], _rgb: [u8; 3]) -> Result<()> {
        match self.never {}
    }
    /// Flushes and closes the recording.
    pub fn finish(self) -> Result<()> {
        match self.never {}
    }
}
