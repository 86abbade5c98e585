//! Microsoft 7-Scenes recordings.
//!
//! Layout of a sequence folder (e.g. `redkitchen/seq-01/`), per frame `frame-XXXXXX`:
//! - `frame-XXXXXX.color.png` (or `.jpg`): 640x480 colour;
//! - `frame-XXXXXX.depth.png` (optional): 16-bit, millimetres, 0 and 65535 = no depth;
//! - `frame-XXXXXX.pose.txt` (optional): 4x4 camera-to-world matrix, row-major, metres.
//!   A pose file that cannot be read, holds a non-finite entry (lost tracking, or a
//!   damaged file) or is not a rigid transform makes its frame a bad frame: the reader
//!   opens, and loading that frame fails with the file and line (`prepare` counts and
//!   names it, and drops the snippets that need it).
//!
//! Two cameras. The dataset publishes one set of intrinsics, fx = fy = 585, cx = 320,
//! cy = 240: the *depth* camera's (`camera-intrinsics.txt` when present). The Kinect v1
//! colour camera has a wider field of view; its focal length is about 525 pixels (the
//! value localisation work on 7-Scenes uses, e.g. DSAC++), and warping real frames with
//! the recorded depth and poses confirms it: over 32 frame pairs of redkitchen 10 frames
//! apart the photometric error is lowest at fx = 525 (0.030) and 21% higher at 585
//! (0.037), where a depth scaled by 1.5 fits almost as well as the recorded one (see
//! `docs/diagnostics.md`). So the colour images get [`SEVEN_SCENES_COLOUR_INTRINSICS`]
//! (or `--intrinsics`), and each depth map is registered into the colour camera
//! ([`register_depth`], the two cameras' few-centimetre baseline neglected: it changes
//! that error by under 1%). Passing the depth camera's intrinsics as the colour
//! intrinsics turns the registration off (both images read with one K, as before).
//!
//! Frames are 30 Hz: the timestamp of frame `XXXXXX` is `XXXXXX / 30` seconds.

use std::path::Path;

use nalgebra::Matrix4;

use crate::data::pose_text::{PoseDefect, pose_fields, pose_numbers, rigid_from_rows};
use crate::data::reader::{
    DepthFormat, Frame, FrameEntry, Sequence, SequenceReader, decode_listed_frame, image_header_size, read_calibration, read_text_lines,
    require_dir, sequence_name,
};
use crate::data::register::{DepthRays, register_depth};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// The 7-Scenes depth camera's published intrinsics (fx = fy = 585, cx = 320, cy = 240
/// pixels, 640x480; scaled for frames of another size).
pub const SEVEN_SCENES_INTRINSICS: Intrinsics = Intrinsics { fx: 585.0, fy: 585.0, cx: 320.0, cy: 240.0 };

/// The 7-Scenes colour camera's intrinsics (fx = fy = 525, cx = 320, cy = 240 pixels,
/// 640x480; scaled for frames of another size): see the module docs for where 525 comes from.
pub const SEVEN_SCENES_COLOUR_INTRINSICS: Intrinsics = Intrinsics { fx: 525.0, fy: 525.0, cx: 320.0, cy: 240.0 };

/// Frame rate of the Kinect recordings, Hz.
const SEVEN_SCENES_FPS: f64 = 30.0;

/// Reader of one 7-Scenes sequence folder.
#[derive(Debug, Clone)]
pub struct SevenScenesReader {
    sequence: Sequence,
    /// The depth camera's intrinsics; `sequence.intrinsics` are the colour camera's.
    depth_intrinsics: Intrinsics,
}

impl SevenScenesReader {
    /// Opens the sequence in `dir` (see the module docs for the layout and the two
    /// cameras). `colour_intrinsics` overrides [`SEVEN_SCENES_COLOUR_INTRINSICS`]; the
    /// depth camera's are `camera-intrinsics.txt` when present, else
    /// [`SEVEN_SCENES_INTRINSICS`]. Errors: no `frame-*.color.*` files, a malformed pose file
    /// (named with its line).
    pub fn open(dir: &Path, colour_intrinsics: Option<Intrinsics>) -> Result<Self> {
        require_dir(dir)?;
        let mut frames = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let entry = entry.map_err(|e| Error::io(dir, e))?;
            let file = entry.file_name().to_string_lossy().into_owned();
            let Some(index) = color_frame_index(&file) else { continue };
            let stem = format!("frame-{}", &file["frame-".len()..file.find('.').unwrap_or(file.len())]);
            let depth = dir.join(format!("{stem}.depth.png"));
            let pose = dir.join(format!("{stem}.pose.txt"));
            let (world_from_cam, pose_defect) = pose_fields(pose.exists().then(|| {
                read_pose_matrix(&pose).map_err(|e| match e {
                    Error::Format { path, line, message } => PoseDefect::at(&path, line.unwrap_or(1), message),
                    e => PoseDefect::at(&pose, 1, e.to_string()),
                })
            }));
            let entry = FrameEntry {
                timestamp_s: index as f64 / SEVEN_SCENES_FPS,
                rgb_path: entry.path(),
                depth_path: depth.exists().then_some(depth),
                world_from_cam,
                pose_defect,
            };
            frames.push((index, entry));
        }
        if frames.is_empty() {
            return Err(Error::format(dir, "no 7-Scenes frames (frame-XXXXXX.color.png or .jpg) in this folder"));
        }
        frames.sort_by_key(|(i, _)| *i);
        let calib = dir.join("camera-intrinsics.txt");
        // The built-in intrinsics are for 640x480 frames; a resized copy of the dataset
        // gets them scaled to its size.
        let (w, h) = image_header_size(&frames[0].1.rgb_path)?;
        let fit = |k: Intrinsics| k.resized(w as f64 / 640.0, h as f64 / 480.0);
        let depth_intrinsics = if calib.exists() { read_calibration(&calib)? } else { fit(SEVEN_SCENES_INTRINSICS) };
        let intrinsics = colour_intrinsics.unwrap_or_else(|| fit(SEVEN_SCENES_COLOUR_INTRINSICS));
        let mut name = sequence_name(dir);
        if name.starts_with("seq") {
            // `chess/seq-01` and `office/seq-01` must not collide.
            if let Some(parent) = dir.canonicalize().ok().and_then(|d| d.parent().map(sequence_name)) {
                name = format!("{parent}_{name}");
            }
        }
        Ok(Self {
            sequence: Sequence {
                name,
                intrinsics,
                depth_format: DepthFormat { units_per_m: 1000.0, invalid_raw: vec![65535] },
                frames: frames.into_iter().map(|(_, f)| f).collect(),
            },
            depth_intrinsics,
        })
    }

    /// The depth camera's intrinsics, pixels of the depth image.
    pub fn depth_intrinsics(&self) -> Intrinsics {
        self.depth_intrinsics
    }
}

impl SequenceReader for SevenScenesReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    /// Decodes the frame's files, then registers its depth into the colour camera
    /// (unless both cameras have the same intrinsics).
    fn load_frame(&self, index: usize) -> Result<Frame> {
        let mut frame = decode_listed_frame(&self.sequence, index)?;
        if self.depth_intrinsics != self.sequence.intrinsics
            && let Some(depth) = &mut frame.depth
        {
            let size = (depth.width, depth.height);
            depth.data_m = register_depth(
                &depth.data_m,
                size,
                &DepthRays::Pinhole(self.depth_intrinsics),
                &Matrix4::identity(),
                &self.sequence.intrinsics,
                size,
            );
        }
        Ok(frame)
    }
}

/// The frame number of `frame-XXXXXX.color.{png,jpg,jpeg}`.
fn color_frame_index(file: &str) -> Option<u64> {
    let rest = file.strip_prefix("frame-")?;
    let (digits, ext) = rest.split_once(".color.")?;
    if !["png", "jpg", "jpeg"].contains(&ext.to_ascii_lowercase().as_str()) {
        return None;
    }
    digits.parse().ok()
}

/// Reads a 4x4 row-major rigid transform (16 numbers over any number of lines). A
/// non-finite entry (`inf`, `nan`: lost tracking or a damaged file) is an error naming
/// its line, as are a wrong count and a matrix that is not rigid.
pub(crate) fn read_pose_matrix(path: &Path) -> Result<Matrix4<f64>> {
    let mut values = Vec::with_capacity(16);
    let lines = read_text_lines(path)?;
    for (n, text) in &lines {
        let (_, numbers) = pose_numbers(text);
        values.extend(numbers.map_err(|m| Error::format_at(path, *n, m))?);
        if values.len() > 16 {
            return Err(Error::format_at(path, *n, "more than 16 numbers: expected a 4x4 matrix"));
        }
    }
    let last = lines.last().map(|(n, _)| *n).unwrap_or(1);
    if values.len() != 16 {
        return Err(Error::format_at(path, last, format!("expected a 4x4 matrix (16 numbers), found {}", values.len())));
    }
    rigid_from_rows(&values).map_err(|msg| Error::format_at(path, last, msg))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn frame_names() {
        assert_eq!(color_frame_index("frame-000012.color.png"), Some(12));
        assert_eq!(color_frame_index("frame-000012.color.JPG"), Some(12));
        assert_eq!(color_frame_index("frame-000012.depth.png"), None);
        assert_eq!(color_frame_index("frame-x.color.png"), None);
    }

    #[test]
    fn depth_is_registered_into_the_wider_colour_camera() {
        use crate::io::{DepthMap, write_depth_png, write_rgb};
        let dir = tempfile::tempdir().unwrap();
        let (w, h) = (64, 48);
        write_rgb(&dir.path().join("frame-000000.color.png"), &vec![0.5; 3 * w * h], w, h).unwrap();
        // 1 m everywhere but depth column 60 (2 m). Scaled to 64x48 the depth camera has
        // fx = 58.5 and the colour camera 52.5, cx = 31.55 for both: depth column 60
        // looks along x = (60 - 31.55) / 58.5 and lands on colour column
        // 52.5 x + 31.55 = 57.08, column 63 on 59.77; colour columns 61-63 see no depth.
        let mut d = vec![1.0f32; w * h];
        for i in 0..h {
            d[i * w + 60] = 2.0;
        }
        write_depth_png(&dir.path().join("frame-000000.depth.png"), &DepthMap { width: w, height: h, data_m: d }, 1000.0).unwrap();
        let reader = SevenScenesReader::open(dir.path(), None).unwrap();
        let reg = reader.load_frame(0).unwrap().depth.unwrap().data_m;
        let row = &reg[24 * w..25 * w];
        assert_eq!((row[57], row[56], row[58], row[60]), (2.0, 1.0, 1.0, 1.0), "{row:?}");
        assert!(row[61..].iter().all(|&z| z == 0.0), "{row:?}");
        assert_eq!(row[31], 1.0);
        // The depth camera's intrinsics given as the colour camera's: no registration.
        let same = SevenScenesReader::open(dir.path(), Some(reader.depth_intrinsics())).unwrap();
        let raw = same.load_frame(0).unwrap().depth.unwrap().data_m;
        assert_eq!((raw[24 * w + 60], raw[24 * w + 63]), (2.0, 1.0));
    }

    #[test]
    fn pose_files() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("frame-000000.pose.txt");
        std::fs::write(&p, "1 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
        let m = read_pose_matrix(&p).unwrap();
        assert_eq!((m[(0, 3)], m[(1, 3)], m[(2, 3)]), (1.0, 2.0, 3.0));
        std::fs::write(&p, "1 0 0 1\nnan 1 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
        let e = read_pose_matrix(&p).unwrap_err().to_string();
        assert!(e.contains("frame-000000.pose.txt:2") && e.contains("non-finite"), "{e}");
        std::fs::write(&p, "1 0 0 1\n0 1 0 2\n0 0 1 3\n").unwrap();
        let e = read_pose_matrix(&p).unwrap_err().to_string();
        assert!(e.contains("frame-000000.pose.txt:3") && e.contains("found 12"), "{e}");
        std::fs::write(&p, "1 0 0 1\n0 1 0 2\n0 0 1 abc\n0 0 0 1\n").unwrap();
        let e = read_pose_matrix(&p).unwrap_err().to_string();
        assert!(e.contains("pose.txt:3") && e.contains("abc"), "{e}");
        std::fs::write(&p, "2 0 0 1\n0 1 0 2\n0 0 1 3\n0 0 0 1\n").unwrap();
        assert!(read_pose_matrix(&p).unwrap_err().to_string().contains("orthonormal"));
    }
}
