//! MobileRGBD (Inria; a Kinect v2 on a Robulab robot), read in both layouts it is found
//! in:
//!
//! - **The recording SDK's layout** (one folder per recording):
//!   `video/video.raw` (YUY2 frames of the colour camera, 1920x1080 = 4,147,200 bytes
//!   each, back to back) with `video/video.timestamp`, `depth/depth.raw` (512x424 u16
//!   little-endian millimetres, 0 = no measurement, 434,176 bytes each) with
//!   `depth/depth.timestamp`, optionally `depth/DepthToCameraTable.raw` (the depth
//!   camera's per-pixel rays) and `robulab/Localization.timestamp` (the robot's planar
//!   localisation). A `.timestamp` file has one `<sec>.<ms> <frame index>` line per
//!   frame; the first line's frame is the first frame of the `.raw` file. Each colour
//!   frame is paired with the depth frame nearest in time within 33 ms (unpaired frames
//!   have no depth), and the depth is registered into the colour camera (see
//!   [`register_depth`]). Localisation lines are `<sec>.<ms> {"x": m, "y": m, "o": rad}`;
//!   poses are interpolated at each colour frame's time and turned into camera poses
//!   through the mounting `robot_from_camera` of the calibration.
//! - **The authors' extracted-PNG layout**: `<traj>/video/%010d.png`,
//!   `<traj>/depth/%010d.png` (16-bit millimetres, either already registered to the
//!   colour image or the raw 512x424 depth, registered on reading) and
//!   `<traj>/calib_cam.txt` whose `P_rect:` line gives the colour intrinsics. Frames are
//!   30 Hz (timestamps `frame / 30`), without poses.
//!
//! The calibration (intrinsics of both cameras, the depth-to-colour extrinsics, the
//! mounting, the tolerances) comes from a TOML file, `calibration.toml` in the
//! recording or its parent folder, or the Kinect v2 defaults (see [`calib`]).

pub mod calib;

mod streams;

use std::path::{Path, PathBuf};

use nalgebra::{Matrix4, Rotation3, Vector3};

pub use crate::data::register::{DepthRays, register_depth};
pub use calib::{CameraCalibration, MobileRgbdCalibration, RigidCalibration, TimingCalibration, read_p_rect};
pub use streams::{StampedFrame, depth_mm_to_m, pair_nearest, read_raw_frame, read_timestamps, yuy2_to_rgb};

use crate::data::reader::{
    DepthFormat, Frame, FrameEntry, Sequence, SequenceReader, image_header_size, read_text_lines, require_dir, sequence_name,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::{DepthMap, RgbImage, read_depth_png, read_rgb};

/// Frame rate of the extracted-PNG layout's timestamps, Hz.
pub const MOBILERGBD_FPS: f64 = 30.0;

/// Whether `dir` holds a recording in the SDK layout (`video/video.raw`).
pub fn is_mobilergbd_raw(dir: &Path) -> bool {
    dir.join("video/video.raw").is_file()
}

/// Whether `dir` holds a trajectory in the extracted-PNG layout (`calib_cam.txt` and
/// `video/`).
pub fn is_mobilergbd_png(dir: &Path) -> bool {
    dir.join("calib_cam.txt").is_file() && dir.join("video").is_dir()
}

enum Source {
    Raw { video: PathBuf, depth: PathBuf, colour_pos: Vec<usize>, depth_pos: Vec<Option<usize>> },
    Png,
}

/// Reader of one MobileRGBD recording (see the module docs for both layouts).
pub struct MobileRgbdReader {
    sequence: Sequence,
    calib: MobileRgbdCalibration,
    rays: DepthRays,
    source: Source,
}

/// The calibration file of a recording: `calibration.toml` in it or its parent.
fn find_calibration(dir: &Path) -> Option<PathBuf> {
    [dir.join("calibration.toml"), dir.join("../calibration.toml")].into_iter().find(|p| p.is_file())
}

fn find_ray_table(dir: &Path, calib: &MobileRgbdCalibration) -> Result<DepthRays> {
    match [dir.join("depth/DepthToCameraTable.raw"), dir.join("DepthToCameraTable.raw")].into_iter().find(|p| p.is_file()) {
        Some(p) => DepthRays::read_table(&p, calib.depth.width, calib.depth.height, true),
        None => Ok(DepthRays::Pinhole(calib.depth.intrinsics())),
    }
}

impl MobileRgbdReader {
    /// Opens a recording in either layout; `calibration` overrides the TOML file found
    /// next to it. Errors: missing streams, malformed `.timestamp` or localisation lines
    /// (named with their line), `.raw` files shorter than their timestamp files say, a
    /// bad calibration.
    pub fn open(dir: &Path, calibration: Option<&Path>) -> Result<Self> {
        require_dir(dir)?;
        let calib = match calibration.map(Path::to_path_buf).or_else(|| find_calibration(dir)) {
            Some(p) => MobileRgbdCalibration::read(&p)?,
            None => MobileRgbdCalibration::default(),
        };
        let rays = find_ray_table(dir, &calib)?;
        if is_mobilergbd_raw(dir) {
            Self::open_raw(dir, calib, rays)
        } else if is_mobilergbd_png(dir) {
            Self::open_png(dir, calib, rays)
        } else {
            Err(Error::format(
                dir,
                "not a MobileRGBD recording: expected video/video.raw (SDK layout) or calib_cam.txt with video/*.png (extracted layout)",
            ))
        }
    }

    fn open_raw(dir: &Path, calib: MobileRgbdCalibration, rays: DepthRays) -> Result<Self> {
        let video = dir.join("video/video.raw");
        let depth = dir.join("depth/depth.raw");
        let colour_ts = read_timestamps(&dir.join("video/video.timestamp"))?;
        let (c, d) = (&calib.colour, &calib.depth);
        check_stream_length(&video, &dir.join("video/video.timestamp"), &colour_ts, c.width * c.height * 2)?;
        let depth_ts = if depth.is_file() {
            let ts_path = dir.join("depth/depth.timestamp");
            let ts = read_timestamps(&ts_path)?;
            check_stream_length(&depth, &ts_path, &ts, d.width * d.height * 2)?;
            ts
        } else {
            Vec::new()
        };
        let depth_times: Vec<f64> = depth_ts.iter().map(|s| s.timestamp_s).collect();
        let colour_times: Vec<f64> = colour_ts.iter().map(|s| s.timestamp_s).collect();
        let depth_pos: Vec<Option<usize>> = pair_nearest(&colour_times, &depth_times, calib.timing.pair_tolerance_s)
            .into_iter()
            .map(|k| k.map(|k| depth_ts[k].position))
            .collect();
        let loc_path = dir.join("robulab/Localization.timestamp");
        let poses = if loc_path.is_file() {
            let samples = read_localization(&loc_path)?;
            let robot_from_camera = calib.robot_from_camera.matrix();
            colour_times
                .iter()
                .map(|&t| interpolate_planar(&samples, t, calib.timing.pose_tolerance_s).map(|m| m * robot_from_camera))
                .collect()
        } else {
            vec![None; colour_times.len()]
        };
        let frames = colour_ts
            .iter()
            .zip(&depth_pos)
            .zip(poses)
            .map(|((s, dp), pose)| FrameEntry {
                timestamp_s: s.timestamp_s,
                rgb_path: video.clone(),
                depth_path: dp.map(|_| depth.clone()),
                world_from_cam: pose,
                pose_defect: None,
            })
            .collect();
        let sequence =
            Sequence { name: sequence_name(dir), intrinsics: calib.colour.intrinsics(), depth_format: DepthFormat::millimetres(), frames };
        let colour_pos = colour_ts.iter().map(|s| s.position).collect();
        Ok(Self { sequence, calib, rays, source: Source::Raw { video, depth, colour_pos, depth_pos } })
    }

    fn open_png(dir: &Path, calib: MobileRgbdCalibration, rays: DepthRays) -> Result<Self> {
        let intrinsics = read_p_rect(&dir.join("calib_cam.txt"))?;
        let images = crate::io::list_files(&dir.join("video"), &["png"])?;
        if images.is_empty() {
            return Err(Error::format(dir.join("video"), "no PNG frames"));
        }
        let mut frames = Vec::with_capacity(images.len());
        for p in images {
            let stem = p.file_stem().map(|s| s.to_string_lossy().into_owned()).unwrap_or_default();
            let number: u64 = stem.parse().map_err(|_| Error::format(&p, "expected a frame number as the file name (%010d.png)"))?;
            let depth = dir.join("depth").join(format!("{stem}.png"));
            frames.push(FrameEntry {
                timestamp_s: number as f64 / MOBILERGBD_FPS,
                rgb_path: p,
                depth_path: depth.is_file().then_some(depth),
                world_from_cam: None,
                pose_defect: None,
            });
        }
        let sequence = Sequence { name: sequence_name(dir), intrinsics, depth_format: DepthFormat::millimetres(), frames };
        Ok(Self { sequence, calib, rays, source: Source::Png })
    }

    /// Replaces the colour intrinsics (of the stored images, pixels) given by the
    /// calibration or `calib_cam.txt`, e.g. with `prepare --intrinsics`; registration
    /// then projects with them too.
    pub fn with_colour_intrinsics(mut self, k: Intrinsics) -> Self {
        self.sequence.intrinsics = k;
        (self.calib.colour.fx, self.calib.colour.fy, self.calib.colour.cx, self.calib.colour.cy) = (k.fx, k.fy, k.cx, k.cy);
        self
    }

    /// The calibration in use.
    pub fn calibration(&self) -> &MobileRgbdCalibration {
        &self.calib
    }

    fn register(&self, depth_m: &[f32], k_colour: &Intrinsics, colour_size: (usize, usize)) -> Vec<f32> {
        let d = &self.calib.depth;
        register_depth(depth_m, (d.width, d.height), &self.rays, &self.calib.colour_from_depth.matrix(), k_colour, colour_size)
    }
}

/// Fails when a `.raw` stream holds fewer frames than its timestamp file lists.
fn check_stream_length(raw: &Path, ts_path: &Path, ts: &[StampedFrame], frame_bytes: usize) -> Result<()> {
    let len = std::fs::metadata(raw).map_err(|e| Error::io(raw, e))?.len() as usize;
    let last = ts.last().map(|s| s.position).unwrap_or(0);
    if len < (last + 1) * frame_bytes {
        return Err(Error::format(
            raw,
            format!(
                "holds {} whole frames of {frame_bytes} bytes ({len} bytes), but {} lists frame {} at position {last}: the file is short",
                len / frame_bytes,
                ts_path.display(),
                ts.last().map(|s| s.frame).unwrap_or(0)
            ),
        ));
    }
    if !len.is_multiple_of(frame_bytes) {
        return Err(Error::format(
            raw,
            format!("{len} bytes is not a whole number of {frame_bytes}-byte frames: check the calibration's image size"),
        ));
    }
    Ok(())
}

/// One robot localisation sample: time (s), planar position (m) and heading (rad).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanarPose {
    /// Time, seconds.
    pub timestamp_s: f64,
    /// Position x in the map frame, metres.
    pub x: f64,
    /// Position y in the map frame, metres.
    pub y: f64,
    /// Heading about the map's z (up) axis, radians, counter-clockwise from x.
    pub o: f64,
}

impl PlanarPose {
    /// `world_from_robot` as a 4x4 transform (rotation about z, translation in the plane).
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(Rotation3::from_axis_angle(&Vector3::z_axis(), self.o).matrix());
        m[(0, 3)] = self.x;
        m[(1, 3)] = self.y;
        m
    }
}

/// Reads `robulab/Localization.timestamp`: lines `<sec>.<ms> {"x": .., "y": .., "o": ..}`
/// (other keys ignored), in time order. Errors name the file and line.
pub fn read_localization(path: &Path) -> Result<Vec<PlanarPose>> {
    #[derive(serde::Deserialize)]
    struct Sample {
        x: f64,
        y: f64,
        o: f64,
    }
    let mut out: Vec<PlanarPose> = Vec::new();
    for (n, text) in read_text_lines(path)? {
        let (t, json) = text
            .split_once(char::is_whitespace)
            .ok_or_else(|| Error::format_at(path, n, "expected \"<sec>.<ms> {\\\"x\\\": .., \\\"y\\\": .., \\\"o\\\": ..}\""))?;
        let timestamp_s = t
            .parse::<f64>()
            .ok()
            .filter(|v| v.is_finite())
            .ok_or_else(|| Error::format_at(path, n, format!("{t:?} is not a timestamp in seconds")))?;
        let s: Sample = serde_json::from_str(json.trim())
            .map_err(|e| Error::format_at(path, n, format!("expected a JSON object with numbers x, y, o: {e}")))?;
        if let Some(prev) = out.last()
            && timestamp_s < prev.timestamp_s
        {
            return Err(Error::format_at(
                path,
                n,
                format!("timestamp {t} is earlier than the previous line's {:.3}: lines out of order", prev.timestamp_s),
            ));
        }
        out.push(PlanarPose { timestamp_s, x: s.x, y: s.y, o: s.o });
    }
    Ok(out)
}

/// `world_from_robot` at time `t`, linearly interpolated (heading along the shorter
/// arc) between the two samples around it when they are at most `tolerance_s` apart;
/// an exact sample is returned as is. `None` outside the samples or across a gap.
pub fn interpolate_planar(samples: &[PlanarPose], t: f64, tolerance_s: f64) -> Option<Matrix4<f64>> {
    let k = samples.partition_point(|s| s.timestamp_s < t);
    if k < samples.len() && samples[k].timestamp_s == t {
        return Some(samples[k].matrix());
    }
    let (a, b) = (samples.get(k.checked_sub(1)?)?, samples.get(k)?);
    if b.timestamp_s - a.timestamp_s > tolerance_s {
        return None;
    }
    let w = (t - a.timestamp_s) / (b.timestamp_s - a.timestamp_s);
    let mut dtheta = (b.o - a.o) % std::f64::consts::TAU;
    if dtheta > std::f64::consts::PI {
        dtheta -= std::f64::consts::TAU;
    } else if dtheta < -std::f64::consts::PI {
        dtheta += std::f64::consts::TAU;
    }
    Some(PlanarPose { timestamp_s: t, x: a.x + w * (b.x - a.x), y: a.y + w * (b.y - a.y), o: a.o + w * dtheta }.matrix())
}

impl SequenceReader for MobileRgbdReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    fn image_size(&self, index: usize) -> Result<(usize, usize)> {
        match self.source {
            Source::Raw { .. } => Ok((self.calib.colour.width, self.calib.colour.height)),
            Source::Png => image_header_size(&self.sequence.frames[index].rgb_path),
        }
    }

    fn load_frame(&self, index: usize) -> Result<Frame> {
        let entry = &self.sequence.frames[index];
        let (c, d) = (&self.calib.colour, &self.calib.depth);
        let (rgb, depth) = match &self.source {
            Source::Raw { video, depth, colour_pos, depth_pos } => {
                let bytes = read_raw_frame(video, colour_pos[index], c.width * c.height * 2)?;
                let rgb = RgbImage { width: c.width, height: c.height, data: yuy2_to_rgb(&bytes, c.width, c.height) };
                let depth = match depth_pos[index] {
                    Some(pos) => {
                        let raw = depth_mm_to_m(&read_raw_frame(depth, pos, d.width * d.height * 2)?);
                        Some(DepthMap {
                            width: c.width,
                            height: c.height,
                            data_m: self.register(&raw, &c.intrinsics(), (c.width, c.height)),
                        })
                    }
                    None => None,
                };
                (rgb, depth)
            }
            Source::Png => {
                let rgb = read_rgb(&entry.rgb_path)?;
                let depth = match &entry.depth_path {
                    None => None,
                    Some(path) => {
                        let raw = read_depth_png(path, 1000.0)?;
                        if (raw.width, raw.height) == (rgb.width, rgb.height) {
                            Some(raw)
                        } else if (raw.width, raw.height) == (d.width, d.height) {
                            let data_m = self.register(&raw.data_m, &self.sequence.intrinsics, (rgb.width, rgb.height));
                            Some(DepthMap { width: rgb.width, height: rgb.height, data_m })
                        } else {
                            return Err(Error::format(
                                path,
                                format!(
                                    "depth is {}x{}: expected the colour image's {}x{} (registered) or the depth camera's {}x{} (raw)",
                                    raw.width, raw.height, rgb.width, rgb.height, d.width, d.height
                                ),
                            ));
                        }
                    }
                };
                (rgb, depth)
            }
        };
        Ok(Frame { timestamp_s: entry.timestamp_s, rgb, depth, world_from_cam: entry.world_from_cam })
    }
}

#[cfg(test)]
mod tests;
