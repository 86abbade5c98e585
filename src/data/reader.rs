//! The reader trait shared by every dataset, and the text parsers they share.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use super::pose_text::PoseDefect;
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::{DepthMap, RgbImage, read_depth_npy, read_depth_png, read_rgb};

/// How a recording stores depth in 16-bit PNGs.
#[derive(Debug, Clone, PartialEq)]
pub struct DepthFormat {
    /// Units per metre of the raw 16-bit values (TUM RGB-D: 5000; 7-Scenes: 1000).
    pub units_per_m: f64,
    /// Raw values that mean "no measurement" besides 0 (7-Scenes: 65535).
    pub invalid_raw: Vec<u16>,
}

impl DepthFormat {
    /// Depth in millimetres with only 0 invalid.
    pub fn millimetres() -> Self {
        Self { units_per_m: 1000.0, invalid_raw: Vec::new() }
    }
}

/// One frame of a recording as listed by its index files, before decoding.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameEntry {
    /// Capture time, seconds (the recording's clock; only differences matter).
    pub timestamp_s: f64,
    /// The colour image (PNG or JPEG).
    pub rgb_path: PathBuf,
    /// The depth map registered to the colour image, if any: a 16-bit PNG (see
    /// [`DepthFormat`]) or a float32 `.npy` in metres.
    pub depth_path: Option<PathBuf>,
    /// Camera-to-world pose (`world_from_cam`, metres), if known.
    pub world_from_cam: Option<Matrix4<f64>>,
    /// Why the recorded pose of this frame is unusable, if it is (then `world_from_cam`
    /// is `None` and [`SequenceReader::load_frame`] fails with it: a bad frame).
    pub pose_defect: Option<PoseDefect>,
}

/// A recording: an ordered list of frames from one camera.
#[derive(Debug, Clone, PartialEq)]
pub struct Sequence {
    /// A short name used for the output folder of its snippets (no path separators).
    pub name: String,
    /// Intrinsics of the stored colour images, pixels.
    pub intrinsics: Intrinsics,
    /// How depth PNGs encode metres.
    pub depth_format: DepthFormat,
    /// Frames in time order.
    pub frames: Vec<FrameEntry>,
}

/// A decoded frame.
#[derive(Debug, Clone, PartialEq)]
pub struct Frame {
    /// Capture time, seconds.
    pub timestamp_s: f64,
    /// The colour image, planar RGB in [0, 1].
    pub rgb: RgbImage,
    /// Depth in metres (camera z), same size as `rgb`; 0 = no measurement.
    pub depth: Option<DepthMap>,
    /// Camera-to-world pose, if known.
    pub world_from_cam: Option<Matrix4<f64>>,
}

/// A dataset reader: lists the frames of one recording and decodes them.
///
/// Implementors only have to build the [`Sequence`]; [`load_frame`](Self::load_frame)
/// has a default that decodes the listed files. New datasets slot in by implementing
/// this trait (see [`super::TumReader`], [`super::SevenScenesReader`],
/// [`super::FolderReader`]).
pub trait SequenceReader: Send + Sync {
    /// The recording's frames, intrinsics and depth encoding.
    fn sequence(&self) -> &Sequence;

    /// The size `(width, height)` of frame `index`'s colour image, pixels, without
    /// decoding it (the default reads the image file's header).
    fn image_size(&self, index: usize) -> Result<(usize, usize)> {
        image_header_size(&self.sequence().frames[index].rgb_path)
    }

    /// Decodes frame `index`: colour in [0, 1], depth in metres with invalid raw values
    /// set to 0. Errors name the file: missing, truncated or undecodable images, a
    /// depth map whose size differs from the colour image, and a damaged recorded pose
    /// ([`FrameEntry::pose_defect`], with its line).
    ///
    /// Panics if `index` is out of range (a programming error).
    fn load_frame(&self, index: usize) -> Result<Frame> {
        decode_listed_frame(self.sequence(), index)
    }
}

/// The default [`SequenceReader::load_frame`]: decodes frame `index`'s listed files.
pub(crate) fn decode_listed_frame(seq: &Sequence, index: usize) -> Result<Frame> {
    let entry = &seq.frames[index];
    if let Some(defect) = &entry.pose_defect {
        return Err(defect.to_error());
    }
    let rgb = read_rgb(&entry.rgb_path)?;
    let depth = match &entry.depth_path {
        None => None,
        Some(path) => {
            let depth = decode_depth(path, &seq.depth_format)?;
            if (depth.width, depth.height) != (rgb.width, rgb.height) {
                return Err(Error::format(
                    path,
                    format!(
                        "depth map is {}x{} but its colour image {} is {}x{}",
                        depth.width,
                        depth.height,
                        entry.rgb_path.display(),
                        rgb.width,
                        rgb.height
                    ),
                ));
            }
            Some(depth)
        }
    };
    Ok(Frame { timestamp_s: entry.timestamp_s, rgb, depth, world_from_cam: entry.world_from_cam })
}

/// The size `(width, height)` of an image file from its header, pixels.
pub(crate) fn image_header_size(path: &Path) -> Result<(usize, usize)> {
    image::image_dimensions(path)
        .map(|(w, h)| (w as usize, h as usize))
        .map_err(|e| Error::format(path, format!("cannot read the image header: {e}")))
}

/// Decodes a depth file by extension: `.npy` (float metres) or a 16-bit PNG in `format`.
pub(crate) fn decode_depth(path: &Path, format: &DepthFormat) -> Result<DepthMap> {
    let is_npy = path.extension().and_then(|e| e.to_str()).is_some_and(|e| e.eq_ignore_ascii_case("npy"));
    if is_npy {
        return read_depth_npy(path);
    }
    let mut depth = read_depth_png(path, format.units_per_m)?;
    if !format.invalid_raw.is_empty() {
        for d in &mut depth.data_m {
            let raw = (*d as f64 * format.units_per_m).round();
            if format.invalid_raw.iter().any(|&v| v as f64 == raw) {
                *d = 0.0;
            }
        }
    }
    Ok(depth)
}

/// The non-blank, non-comment (`#`) lines of a text file with their 1-based numbers.
pub(crate) fn read_text_lines(path: &Path) -> Result<Vec<(usize, String)>> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    Ok(text_lines(&text))
}

/// The non-blank, non-comment (`#`) lines of `text` with their 1-based numbers.
pub(crate) fn text_lines(text: &str) -> Vec<(usize, String)> {
    text.lines().enumerate().map(|(i, l)| (i + 1, l.trim().to_string())).filter(|(_, l)| !l.is_empty() && !l.starts_with('#')).collect()
}

/// Parses whitespace- or comma-separated finite numbers of line `line` of `path`.
pub(crate) fn parse_numbers_at(text: &str, path: &Path, line: usize) -> Result<Vec<f64>> {
    text.split(|c: char| c.is_whitespace() || c == ',')
        .filter(|s| !s.is_empty())
        .map(|s| match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            _ => Err(Error::format_at(path, line, format!("{s:?} is not a finite number"))),
        })
        .collect()
}

/// Index of the item of `sorted` (ordered by `key`, seconds) nearest in time to `t`, if
/// within `tolerance_s`; the earlier item on a tie.
pub(crate) fn nearest_in_time<T>(sorted: &[T], t: f64, tolerance_s: f64, key: impl Fn(&T) -> f64) -> Option<usize> {
    let after = sorted.partition_point(|x| key(x) < t);
    let mut best: Option<(usize, f64)> = None;
    for i in [after.wrapping_sub(1), after] {
        if let Some(x) = sorted.get(i) {
            let d = (key(x) - t).abs();
            if d <= tolerance_s && best.is_none_or(|(_, bd)| d < bd) {
                best = Some((i, d));
            }
        }
    }
    best.map(|(i, _)| i)
}

/// Parses the whitespace-separated finite numbers of line `line` of `path` (KITTI's
/// calibration, pose and time files).
pub(crate) fn whitespace_numbers(text: &str, path: &Path, line: usize) -> Result<Vec<f64>> {
    text.split_whitespace()
        .map(|s| {
            s.parse::<f64>()
                .ok()
                .filter(|v| v.is_finite())
                .ok_or_else(|| Error::format_at(path, line, format!("{s:?} is not a finite number")))
        })
        .collect()
}

/// The first `KEY: n1 n2 ...` line of a KITTI-style calibration file: its `count`
/// numbers and its 1-based line number. Errors name the file and line: a bad number,
/// another count, or no such line.
pub(crate) fn keyed_numbers(path: &Path, key: &str, count: usize) -> Result<(usize, Vec<f64>)> {
    let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
    let prefix = format!("{key}:");
    for (i, line) in text.lines().enumerate() {
        if let Some(rest) = line.trim().strip_prefix(&prefix) {
            let v = whitespace_numbers(rest, path, i + 1)?;
            if v.len() != count {
                return Err(Error::format_at(path, i + 1, format!("{key} needs {count} numbers, found {}", v.len())));
            }
            return Ok((i + 1, v));
        }
    }
    Err(Error::format(path, format!("no \"{key}:\" line")))
}

/// Reads intrinsics from a calibration file: the numbers of its non-comment lines are
/// either `fx fy cx cy` (the project's `calibration.txt`) or the 9 entries of K
/// row-major (e.g. 7-Scenes' `camera-intrinsics.txt`, GeoNet's `_cam.txt`), in pixels.
pub fn read_calibration(path: &Path) -> Result<Intrinsics> {
    calibration_of_lines(path, &read_text_lines(path)?)
}

/// [`read_calibration`] of the lines ([`text_lines`]) of a file already read from
/// `path` (which only labels errors).
pub(crate) fn calibration_of_lines(path: &Path, lines: &[(usize, String)]) -> Result<Intrinsics> {
    let mut values = Vec::new();
    for (n, text) in lines {
        values.extend(parse_numbers_at(text, path, *n)?);
    }
    let first = lines.first().map(|(n, _)| *n).unwrap_or(1);
    let k = match values.len() {
        4 => Intrinsics::new(values[0], values[1], values[2], values[3]),
        9 => {
            if values[1] != 0.0 || values[3] != 0.0 || values[6] != 0.0 || values[7] != 0.0 || values[8] != 1.0 {
                return Err(Error::format_at(path, first, format!("expected a pinhole K [[fx,0,cx],[0,fy,cy],[0,0,1]], found {values:?}")));
            }
            Intrinsics::new(values[0], values[4], values[2], values[5])
        }
        n => {
            return Err(Error::format_at(path, first, format!("expected 4 numbers \"fx fy cx cy\" or the 9 entries of K, found {n}")));
        }
    };
    if !(k.fx > 0.0 && k.fy > 0.0) {
        return Err(Error::format_at(path, first, format!("focal lengths must be positive, found fx={} fy={}", k.fx, k.fy)));
    }
    Ok(k)
}

/// A folder name usable as a sequence name: the last path component, with anything but
/// ASCII letters, digits, `-`, `_` and `.` replaced by `_`.
pub(crate) fn sequence_name(dir: &Path) -> String {
    let canonical = dir.canonicalize().unwrap_or_else(|_| dir.to_path_buf());
    let raw = canonical.file_name().map(|n| n.to_string_lossy().into_owned()).unwrap_or_else(|| "seq".into());
    let name: String = raw.chars().map(|c| if c.is_ascii_alphanumeric() || "-_.".contains(c) { c } else { '_' }).collect();
    if name.is_empty() || name.starts_with('.') { format!("seq{name}") } else { name }
}

/// Fails with a clear error when `dir` is not a readable directory.
pub(crate) fn require_dir(dir: &Path) -> Result<()> {
    match std::fs::metadata(dir) {
        Ok(m) if m.is_dir() => Ok(()),
        Ok(_) => Err(Error::format(dir, "expected a directory")),
        Err(e) => Err(Error::io(dir, e)),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn calibration_accepts_four_numbers_or_k() {
        let dir = tempfile::tempdir().unwrap();
        let a = dir.path().join("calibration.txt");
        std::fs::write(&a, "# fx fy cx cy\n100 110 63.5 47.5\n").unwrap();
        assert_eq!(read_calibration(&a).unwrap(), Intrinsics::new(100.0, 110.0, 63.5, 47.5));
        let b = dir.path().join("k.txt");
        std::fs::write(&b, "585 0 320\n0 585 240\n0 0 1\n").unwrap();
        assert_eq!(read_calibration(&b).unwrap(), Intrinsics::new(585.0, 585.0, 320.0, 240.0));
        std::fs::write(&b, "585 0 320\n0 585\n").unwrap();
        let e = read_calibration(&b).unwrap_err().to_string();
        assert!(e.contains("k.txt:1") && e.contains("found 5"), "{e}");
        std::fs::write(&b, "585 0 320 nan\n").unwrap();
        assert!(read_calibration(&b).unwrap_err().to_string().contains("k.txt:1"));
    }
}
