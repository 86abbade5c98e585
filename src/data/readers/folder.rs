//! A generic folder of ordered images, with optional depth maps and poses.
//!
//! - Images: every `.png`, `.jpg` or `.jpeg` in the folder, in natural name order
//!   (`frame2` before `frame10`).
//! - Depth (optional, `depth_dir`): for image `NAME.ext`, the file `NAME.png` (16-bit,
//!   `depth_units_per_m` units per metre, 0 = none) or `NAME.npy` (float32 metres);
//!   images without one have no depth.
//! - Poses (optional): a text file with one camera-to-world pose per image, in image
//!   order, each line either a TUM line `timestamp tx ty tz qx qy qz qw`, 12 numbers (a
//!   3x4 `[R | t]` row-major, KITTI odometry style) or 16 numbers (4x4 row-major).
//! - Intrinsics: given explicitly, else `calibration.txt` in the image folder or its
//!   parent (`fx fy cx cy`, or the 9 entries of K).
//! - Timestamps: `index / fps`, or the TUM lines' timestamps when the poses file has them.

use std::path::{Path, PathBuf};

use crate::data::pose_text::{ReadPose, pose_fields, pose_tokens, read_matrix_pose_line, read_tum_pose_line};
use crate::data::reader::{
    DepthFormat, FrameEntry, Sequence, SequenceReader, read_calibration, read_text_lines, require_dir, sequence_name,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// Where a generic folder's files are and how to read them.
#[derive(Debug, Clone, PartialEq)]
pub struct FolderOptions {
    /// The folder of colour images.
    pub images: PathBuf,
    /// The folder of depth maps, matched to the images by file stem.
    pub depth_dir: Option<PathBuf>,
    /// Units per metre of 16-bit depth PNGs (1000 = millimetres).
    pub depth_units_per_m: f64,
    /// The poses file (camera-to-world, one line per image).
    pub poses: Option<PathBuf>,
    /// Intrinsics of the images, pixels; `None` reads `calibration.txt`.
    pub intrinsics: Option<Intrinsics>,
    /// Frame rate used for the timestamps, Hz.
    pub fps: f64,
}

impl FolderOptions {
    /// Options for `images` with no depth or poses, millimetre depth PNGs and 30 Hz.
    pub fn new(images: impl Into<PathBuf>) -> Self {
        Self { images: images.into(), depth_dir: None, depth_units_per_m: 1000.0, poses: None, intrinsics: None, fps: 30.0 }
    }
}

/// Reader of a generic image folder.
#[derive(Debug, Clone)]
pub struct FolderReader {
    sequence: Sequence,
}

impl FolderReader {
    /// Lists the folder (see the module docs). Errors: an empty folder, missing
    /// intrinsics, a poses file whose line count differs from the number of images or
    /// with a malformed line (named with its line number).
    pub fn open(options: &FolderOptions) -> Result<Self> {
        let dir = &options.images;
        require_dir(dir)?;
        if !(options.fps > 0.0 && options.fps.is_finite()) {
            return Err(Error::invalid("--fps", format!("must be positive, found {}", options.fps)));
        }
        let mut images: Vec<PathBuf> = Vec::new();
        for entry in std::fs::read_dir(dir).map_err(|e| Error::io(dir, e))? {
            let path = entry.map_err(|e| Error::io(dir, e))?.path();
            let ext = path.extension().and_then(|e| e.to_str()).map(|e| e.to_ascii_lowercase());
            if path.is_file() && matches!(ext.as_deref(), Some("png" | "jpg" | "jpeg")) {
                images.push(path);
            }
        }
        if images.is_empty() {
            return Err(Error::format(dir, "no images (.png, .jpg, .jpeg) in this folder"));
        }
        images.sort_by(|a, b| natural_cmp(&a.file_name().unwrap().to_string_lossy(), &b.file_name().unwrap().to_string_lossy()));
        let poses = match &options.poses {
            Some(p) => Some(read_poses_file(p, images.len())?),
            None => None,
        };
        let intrinsics = match options.intrinsics {
            Some(k) => k,
            None => {
                let candidates = [dir.join("calibration.txt"), dir.join("..").join("calibration.txt")];
                match candidates.iter().find(|p| p.exists()) {
                    Some(p) => read_calibration(p)?,
                    None => {
                        return Err(Error::format(
                            dir,
                            "no intrinsics: add calibration.txt (\"fx fy cx cy\") or pass --intrinsics \"fx fy cx cy\"",
                        ));
                    }
                }
            }
        };
        if let Some(d) = &options.depth_dir {
            require_dir(d)?;
        }
        let frames = images
            .into_iter()
            .enumerate()
            .map(|(i, rgb_path)| {
                let depth_path = options.depth_dir.as_ref().and_then(|d| {
                    let stem = rgb_path.file_stem().unwrap_or_default();
                    ["png", "npy"].iter().map(|ext| d.join(stem).with_extension(ext)).find(|p| p.exists())
                });
                let (t, pose) = match &poses {
                    Some(p) => (p[i].0.unwrap_or(i as f64 / options.fps), Some(p[i].1.clone())),
                    None => (i as f64 / options.fps, None),
                };
                let (world_from_cam, pose_defect) = pose_fields(pose);
                FrameEntry { timestamp_s: t, rgb_path, depth_path, world_from_cam, pose_defect }
            })
            .collect();
        Ok(Self {
            sequence: Sequence {
                name: sequence_name(dir),
                intrinsics,
                depth_format: DepthFormat { units_per_m: options.depth_units_per_m, invalid_raw: Vec::new() },
                frames,
            },
        })
    }
}

impl SequenceReader for FolderReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }
}

/// Reads a poses file: per line an optional timestamp and `world_from_cam`, or why that
/// line's pose is damaged (its image is then a bad frame). Errors: a line with a count of
/// numbers no format has, or a line count other than `expected`.
fn read_poses_file(path: &Path, expected: usize) -> Result<Vec<(Option<f64>, ReadPose)>> {
    let lines = read_text_lines(path)?;
    let mut out = Vec::with_capacity(lines.len());
    for (n, text) in &lines {
        let count = pose_tokens(text).count();
        let pose = match count {
            8 => {
                let (t, pose) = read_tum_pose_line(text, path, *n)?;
                (Some(t), pose)
            }
            12 | 16 => (None, read_matrix_pose_line(text, count, path, *n)?),
            other => {
                return Err(Error::format_at(
                    path,
                    *n,
                    format!("expected a TUM line (8 numbers), a 3x4 (12) or a 4x4 (16) row-major pose, found {other} numbers"),
                ));
            }
        };
        out.push(pose);
    }
    if out.len() != expected {
        return Err(Error::format(path, format!("has {} poses but the image folder has {expected} images", out.len())));
    }
    Ok(out)
}

/// Compares names with digit runs as numbers (`a2` < `a10`).
pub(crate) fn natural_cmp(a: &str, b: &str) -> std::cmp::Ordering {
    let chunks = |s: &str| -> Vec<(bool, String)> {
        let mut out: Vec<(bool, String)> = Vec::new();
        for c in s.chars() {
            let digit = c.is_ascii_digit();
            match out.last_mut() {
                Some((d, run)) if *d == digit => run.push(c),
                _ => out.push((digit, c.to_string())),
            }
        }
        out
    };
    let (ca, cb) = (chunks(a), chunks(b));
    for (x, y) in ca.iter().zip(&cb) {
        let ord = match (x.0, y.0) {
            (true, true) => {
                let (xs, ys) = (x.1.trim_start_matches('0'), y.1.trim_start_matches('0'));
                xs.len().cmp(&ys.len()).then_with(|| xs.cmp(ys))
            }
            _ => x.1.cmp(&y.1),
        };
        if ord != std::cmp::Ordering::Equal {
            return ord;
        }
    }
    ca.len().cmp(&cb.len()).then_with(|| a.cmp(b))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn natural_order() {
        let mut v = vec!["f10.png", "f2.png", "f1.png", "g0.png", "f02.png"];
        v.sort_by(|a, b| natural_cmp(a, b));
        assert_eq!(v, ["f1.png", "f02.png", "f2.png", "f10.png", "g0.png"]);
    }
}
