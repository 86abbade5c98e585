//! 3D recordings for the Rerun viewer (`.rrd` files, written with the Rerun SDK, read
//! back with its decoder; cargo feature `rerun`).
//!
//! The entity layout every command writes (camera frames x right, y down, z forward, as
//! everywhere in this project, declared once on `world`):
//! - `world/camera`: the camera's pose (`world_from_cam`) per time step;
//! - `world/camera/image`: its pinhole model, with the input image (`Image`), the depth
//!   (`world/camera/image/depth`, a `DepthImage` in metres, which the viewer also shows
//!   as points) and, where known, the ground-truth depth (`.../ground_truth_depth`);
//! - `world/camera/points`: the back-projected coloured point cloud (camera frame, so
//!   the camera's pose places it in the world);
//! - `world/trajectory/<name>`: whole camera paths as line strips, `world/<name>_camera`
//!   the same poses per time step.
//!
//! Time steps are on a sequence timeline named by the caller (`image`, `frame`,
//! `snippet`).

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;
use re_sdk as rr;
use re_sdk_types::archetypes::{DepthImage, Image, LineStrips3D, Pinhole, Points3D, Transform3D, ViewCoordinates};
use re_sdk_types::components::Color;
use re_sdk_types::datatypes::ChannelDatatype;

use super::{DepthMap, RgbImage};
use crate::error::{Error, Result};

/// Entity of the camera whose pose, image and depth are logged.
pub const CAMERA: &str = "world/camera";

/// An open recording. It is written to a temporary file beside its path as it goes and
/// renamed to the path by [`Recording::finish`], so that the path only ever holds a
/// complete recording (an interrupted run leaves the temporary file, not a torn one).
pub struct Recording {
    stream: rr::RecordingStream,
    path: PathBuf,
    partial: PathBuf,
    timeline: &'static str,
}

fn rerun_error(path: &Path, e: impl std::fmt::Display) -> Error {
    Error::io(path, std::io::Error::other(format!("Rerun recording: {e}")))
}

impl Recording {
    /// Creates `path` (its folder must exist) for application `application`, with time
    /// steps on the sequence timeline `timeline`.
    pub fn create(path: &Path, application: &'static str, timeline: &'static str) -> Result<Self> {
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty())
            && !dir.is_dir()
        {
            return Err(Error::io(path, std::io::Error::new(std::io::ErrorKind::NotFound, "its folder does not exist")));
        }
        let name = path.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_default();
        let partial = path.with_file_name(format!(".{name}.partial"));
        let stream = rr::RecordingStreamBuilder::new(application).save(&partial).map_err(|e| rerun_error(path, e))?;
        let rec = Self { stream, path: path.to_path_buf(), partial, timeline };
        rec.stream.log_static("world", &ViewCoordinates::RDF()).map_err(|e| rerun_error(path, e))?;
        Ok(rec)
    }

    /// The file being written.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn log(&self, entity: &str, what: &impl rr::AsComponents) -> Result<()> {
        self.stream.log(entity, what).map_err(|e| rerun_error(&self.path, e))
    }

    /// Moves to time step `step` of the timeline: what is logged next belongs to it.
    pub fn set_step(&self, step: usize) {
        self.stream.set_time_sequence(self.timeline, step as i64);
    }

    /// The pose of the camera entity `entity` (e.g. [`CAMERA`]), camera to world.
    pub fn log_pose(&self, entity: &str, world_from_cam: &Matrix4<f64>) -> Result<()> {
        let m = world_from_cam;
        // Rerun's 3x3 matrices are given by columns.
        let columns = [0, 1, 2].map(|c| [m[(0, c)] as f32, m[(1, c)] as f32, m[(2, c)] as f32]);
        let t = [m[(0, 3)] as f32, m[(1, 3)] as f32, m[(2, 3)] as f32];
        self.log(entity, &Transform3D::from_translation_mat3x3(t, columns))
    }

    /// The camera's image with its pinhole model `[fx, fy, cx, cy]` (pixels, this
    /// project's convention: pixel centres at integer coordinates), under
    /// `<camera>/image`.
    pub fn log_image(&self, camera: &str, image: &RgbImage, [fx, fy, cx, cy]: [f64; 4]) -> Result<()> {
        let (w, h) = (image.width, image.height);
        // Rerun puts pixel (0, 0)'s corner at the origin, its centre at (0.5, 0.5).
        let pinhole = Pinhole::from_focal_length_and_resolution([fx as f32, fy as f32], [w as f32, h as f32])
            .with_principal_point([cx as f32 + 0.5, cy as f32 + 0.5]);
        let entity = format!("{camera}/image");
        self.log(&entity, &pinhole)?;
        self.log(&entity, &Image::from_rgb24(image.to_rgb8(), [w as u32, h as u32]))
    }

    /// A depth map in metres (0 or non-finite: none) as `<camera>/image/<name>`.
    pub fn log_depth(&self, camera: &str, name: &str, depth: &DepthMap) -> Result<()> {
        let bytes: Vec<u8> = depth.data_m.iter().flat_map(|&d| if d.is_finite() && d > 0.0 { d } else { 0.0 }.to_le_bytes()).collect();
        let image =
            DepthImage::from_data_type_and_bytes(bytes, [depth.width as u32, depth.height as u32], ChannelDatatype::F32).with_meter(1.0);
        self.log(&format!("{camera}/image/{name}"), &image)
    }

    /// A coloured point cloud (in the frame of `entity`'s parent) as `entity`.
    pub fn log_points(&self, entity: &str, points: &[[f32; 3]], colours: &[[u8; 3]]) -> Result<()> {
        let colours: Vec<Color> = colours.iter().map(|c| Color::from_rgb(c[0], c[1], c[2])).collect();
        self.log(entity, &Points3D::new(points.iter().copied()).with_colors(colours))
    }

    /// A whole camera path (camera centres) as a static line strip
    /// `world/trajectory/<name>` in colour `rgb`.
    pub fn log_path(&self, name: &str, centres: &[[f64; 3]], rgb: [u8; 3]) -> Result<()> {
        let strip: Vec<[f32; 3]> = centres.iter().map(|p| [p[0] as f32, p[1] as f32, p[2] as f32]).collect();
        let strips = LineStrips3D::new([strip]).with_colors([Color::from_rgb(rgb[0], rgb[1], rgb[2])]);
        self.stream.log_static(format!("world/trajectory/{name}"), &strips).map_err(|e| rerun_error(&self.path, e))
    }

    /// Flushes everything to the file, closes it and moves it to its path.
    pub fn finish(self) -> Result<()> {
        self.stream.flush_blocking().map_err(|e| rerun_error(&self.path, e))?;
        drop(self.stream);
        std::fs::rename(&self.partial, &self.path).map_err(|e| Error::io(&self.path, e))
    }
}

/// What a recording holds, read back from its file: per entity path, the archetypes
/// logged to it and its number of rows (time steps and static rows together).
#[derive(Debug, Default, Clone, PartialEq)]
pub struct RecordingContents {
    /// `(entity path, archetype names, rows)`, sorted by path.
    pub entities: Vec<(String, Vec<String>, usize)>,
    /// The timelines used.
    pub timelines: Vec<String>,
}

impl RecordingContents {
    /// The rows of `entity` (0 if absent).
    pub fn rows(&self, entity: &str) -> usize {
        self.entities.iter().filter(|(e, _, _)| e == entity).map(|(_, _, r)| r).sum()
    }

    /// Whether `entity` holds archetype `name` (e.g. `Points3D`).
    pub fn has(&self, entity: &str, name: &str) -> bool {
        self.entities.iter().any(|(e, a, _)| e == entity && a.iter().any(|x| x.ends_with(name)))
    }
}

/// Decodes an `.rrd` file with the Rerun SDK's own decoder.
pub fn read_recording(path: &Path) -> Result<RecordingContents> {
    use std::collections::{BTreeMap, BTreeSet};
    let file = std::fs::File::open(path).map_err(|e| Error::io(path, e))?;
    let decoder = re_log_encoding::DecoderApp::decode_eager(std::io::BufReader::new(file))
        .map_err(|e| Error::format(path, format!("not a Rerun recording: {e}")))?;
    let mut entities: BTreeMap<String, (BTreeSet<String>, usize)> = BTreeMap::new();
    let mut timelines = BTreeSet::new();
    for msg in decoder {
        let msg = msg.map_err(|e| Error::format(path, format!("a corrupt Rerun message: {e}")))?;
        if let rr::log::LogMsg::ArrowMsg(_, arrow) = msg {
            let chunk = rr::log::Chunk::from_arrow_msg(&arrow).map_err(|e| Error::format(path, format!("a corrupt chunk: {e}")))?;
            let entry = entities.entry(chunk.entity_path().to_string()).or_default();
            entry.1 += chunk.num_rows();
            for d in chunk.component_descriptors() {
                if let Some(a) = d.archetype {
                    entry.0.insert(a.short_name().to_string());
                }
            }
            timelines.extend(chunk.timelines().keys().map(|t| t.to_string()));
        }
    }
    Ok(RecordingContents {
        entities: entities.into_iter().map(|(e, (a, r))| (e.trim_start_matches('/').to_string(), a.into_iter().collect(), r)).collect(),
        timelines: timelines.into_iter().collect(),
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_recording_reads_back_with_its_entities_and_timeline() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("scene.rrd");
        let rec = Recording::create(&path, "indoor-geonet-test", "frame").unwrap();
        let image = RgbImage { width: 4, height: 3, data: (0..36).map(|i| i as f32 / 36.0).collect() };
        let depth = DepthMap { width: 4, height: 3, data_m: vec![2.0; 12] };
        for step in 0..3 {
            rec.set_step(step);
            rec.log_pose(CAMERA, &Matrix4::new_translation(&nalgebra::Vector3::new(step as f64, 0.0, 0.0))).unwrap();
            rec.log_image(CAMERA, &image, [3.0, 3.0, 1.5, 1.0]).unwrap();
            rec.log_depth(CAMERA, "depth", &depth).unwrap();
            rec.log_points(&format!("{CAMERA}/points"), &[[0.0, 0.0, 2.0], [1.0, 0.0, 2.0]], &[[255, 0, 0], [0, 255, 0]]).unwrap();
        }
        rec.log_path("predicted", &[[0.0; 3], [1.0, 0.0, 0.0], [2.0, 0.0, 0.0]], [200, 50, 40]).unwrap();
        assert!(!path.exists(), "only a finished recording is at its path");
        rec.finish().unwrap();
        let c = read_recording(&path).unwrap();
        assert!(c.timelines.contains(&"frame".to_string()), "{c:?}");
        assert!(c.has("world/camera", "Transform3D") && c.rows("world/camera") == 3, "{c:?}");
        assert!(c.has("world/camera/image", "Pinhole") && c.has("world/camera/image", "Image"), "{c:?}");
        assert!(c.has("world/camera/image/depth", "DepthImage"), "{c:?}");
        assert!(c.has("world/camera/points", "Points3D") && c.rows("world/camera/points") == 3, "{c:?}");
        assert!(c.has("world/trajectory/predicted", "LineStrips3D"), "{c:?}");
        assert!(c.has("world", "ViewCoordinates"), "{c:?}");
    }

    #[test]
    fn a_missing_folder_and_a_foreign_file_are_errors() {
        let dir = tempfile::tempdir().unwrap();
        let err = Recording::create(&dir.path().join("no/such/x.rrd"), "t", "frame").err().unwrap();
        assert!(err.to_string().contains("x.rrd"), "{err}");
        let junk = dir.path().join("junk.rrd");
        std::fs::write(&junk, b"not a recording").unwrap();
        let err = read_recording(&junk).unwrap_err();
        assert!(err.to_string().contains("junk.rrd"), "{err}");
    }
}
