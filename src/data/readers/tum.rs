//! TUM RGB-D recordings (also the layout `indoor-geonet synth` writes).
//!
//! Layout of a sequence folder:
//! - `rgb.txt`: lines `timestamp path` (seconds, path relative to the folder), `#` comments;
//! - `depth.txt` (optional): the same for 16-bit depth PNGs, 5000 units per metre, 0 = none;
//! - `groundtruth.txt` (optional): lines `timestamp tx ty tz qx qy qz qw`, camera-to-world;
//! - `calibration.txt` (optional): one line `fx fy cx cy`, pixels of the colour images.
//!
//! Each colour frame is paired with the depth map and pose nearest in time, within
//! 20 ms (TUM's `associate.py` default); poses bracketing the frame within 20 ms on both
//! sides are interpolated (linear in translation, slerp in rotation).

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Rotation3, UnitQuaternion, Vector3};

use crate::data::pose_text::{ReadPose, pose_fields, pose_matrix, read_tum_pose_line};
use crate::data::reader::{
    DepthFormat, FrameEntry, Sequence, SequenceReader, nearest_in_time, parse_numbers_at, read_calibration, read_text_lines, require_dir,
    sequence_name,
};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// Largest time difference for pairing a colour frame with a depth map or pose, seconds.
pub const TUM_MAX_TIME_DIFFERENCE_S: f64 = 0.02;

/// TUM RGB-D depth PNG units per metre.
pub const TUM_DEPTH_UNITS_PER_M: f64 = 5000.0;

/// The published (ROS default) intrinsics of the TUM RGB-D cameras, guessed from a
/// folder name containing `freiburg1`, `freiburg2` or `freiburg3` (640x480 images).
pub fn tum_default_intrinsics(folder_name: &str) -> Option<Intrinsics> {
    let name = folder_name.to_ascii_lowercase();
    if name.contains("freiburg1") {
        Some(Intrinsics::new(517.3, 516.5, 318.6, 255.3))
    } else if name.contains("freiburg2") {
        Some(Intrinsics::new(520.9, 521.0, 325.1, 249.7))
    } else if name.contains("freiburg3") {
        Some(Intrinsics::new(535.4, 539.2, 320.1, 247.6))
    } else {
        None
    }
}

/// Reader of one TUM RGB-D sequence folder.
#[derive(Debug, Clone)]
pub struct TumReader {
    sequence: Sequence,
}

impl TumReader {
    /// Opens the sequence in `dir`. Intrinsics come from `intrinsics` when given, else
    /// from `calibration.txt`, else from the folder name (see [`tum_default_intrinsics`]).
    ///
    /// Errors name the file and line of a malformed index or pose line; an empty
    /// `rgb.txt` or missing intrinsics are errors too. Image files are only opened by
    /// [`SequenceReader::load_frame`].
    pub fn open(dir: &Path, intrinsics: Option<Intrinsics>) -> Result<Self> {
        require_dir(dir)?;
        let name = sequence_name(dir);
        let rgb_list = dir.join("rgb.txt");
        let rgb = read_file_list(&rgb_list, dir)?;
        if rgb.is_empty() {
            return Err(Error::format(&rgb_list, "lists no frames"));
        }
        let depth_list = dir.join("depth.txt");
        let mut depth = if depth_list.exists() { read_file_list(&depth_list, dir)? } else { Vec::new() };
        depth.sort_by(|a, b| a.0.total_cmp(&b.0));
        let gt_path = dir.join("groundtruth.txt");
        let mut poses = Vec::new();
        if gt_path.exists() {
            for (n, text) in read_text_lines(&gt_path)? {
                poses.push(read_tum_pose_line(&text, &gt_path, n)?);
            }
        }
        poses.sort_by(|a, b| a.0.total_cmp(&b.0));
        let calib = dir.join("calibration.txt");
        let intrinsics = match intrinsics {
            Some(k) => k,
            None if calib.exists() => read_calibration(&calib)?,
            None => tum_default_intrinsics(&name).ok_or_else(|| {
                Error::format(dir, "no intrinsics: add calibration.txt (\"fx fy cx cy\") or pass --intrinsics \"fx fy cx cy\"")
            })?,
        };
        let mut frames: Vec<FrameEntry> = rgb
            .into_iter()
            .map(|(t, path)| {
                let (world_from_cam, pose_defect) = pose_fields(interpolate_pose(&poses, t));
                let depth_path = nearest(&depth, t, |d| d.0).map(|i| depth[i].1.clone());
                FrameEntry { timestamp_s: t, rgb_path: path, depth_path, world_from_cam, pose_defect }
            })
            .collect();
        frames.sort_by(|a, b| a.timestamp_s.total_cmp(&b.timestamp_s));
        // A list none of whose entries pairs with a colour frame is almost always a
        // clock offset or another recording's file: say so rather than go on without.
        let span = |ts: &mut dyn Iterator<Item = f64>| {
            let (lo, hi) = ts.fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), t| (lo.min(t), hi.max(t)));
            format!("{lo:.3}-{hi:.3} s")
        };
        let rgb_span = span(&mut frames.iter().map(|f| f.timestamp_s));
        let unpaired = |list: &Path, count: usize, what: &str, list_span: String| {
            eprintln!(
                "warning: {}: none of its {count} {what} lies within {} ms of a colour frame ({what} {list_span}, colour {rgb_span}); \
                 the frames are used without {what}",
                list.display(),
                TUM_MAX_TIME_DIFFERENCE_S * 1e3,
            )
        };
        if !depth.is_empty() && frames.iter().all(|f| f.depth_path.is_none()) {
            unpaired(&depth_list, depth.len(), "depth maps", span(&mut depth.iter().map(|d| d.0)));
        }
        if !poses.is_empty() && frames.iter().all(|f| f.world_from_cam.is_none() && f.pose_defect.is_none()) {
            unpaired(&gt_path, poses.len(), "poses", span(&mut poses.iter().map(|p| p.0)));
        }
        Ok(Self {
            sequence: Sequence {
                name,
                intrinsics,
                depth_format: DepthFormat { units_per_m: TUM_DEPTH_UNITS_PER_M, invalid_raw: Vec::new() },
                frames,
            },
        })
    }
}

impl SequenceReader for TumReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }
}

/// Reads a TUM file list (`timestamp path` per line) with paths resolved against `dir`.
fn read_file_list(list: &Path, dir: &Path) -> Result<Vec<(f64, PathBuf)>> {
    let mut out = Vec::new();
    for (n, text) in read_text_lines(list)? {
        let mut parts = text.split_whitespace();
        let (Some(t), Some(file), None) = (parts.next(), parts.next(), parts.next()) else {
            return Err(Error::format_at(list, n, format!("expected \"timestamp path\", found {text:?}")));
        };
        let t = parse_numbers_at(t, list, n)?[0];
        out.push((t, dir.join(file)));
    }
    Ok(out)
}

/// Index of the item of `sorted` nearest to `t`, if within the TUM tolerance.
fn nearest<T>(sorted: &[T], t: f64, key: impl Fn(&T) -> f64) -> Option<usize> {
    nearest_in_time(sorted, t, TUM_MAX_TIME_DIFFERENCE_S + 1e-9, key)
}

/// The pose at time `t`: interpolated between the two samples around it when both are
/// within the tolerance, else the nearest one within it, else `None`. A damaged sample
/// it would use makes the pose that sample's [`PoseDefect`](crate::data::PoseDefect).
fn interpolate_pose(sorted: &[(f64, ReadPose)], t: f64) -> Option<ReadPose> {
    let after = sorted.partition_point(|x| x.0 < t);
    if after > 0 && after < sorted.len() {
        let (ta, a) = &sorted[after - 1];
        let (tb, b) = &sorted[after];
        if t - ta <= TUM_MAX_TIME_DIFFERENCE_S && tb - t <= TUM_MAX_TIME_DIFFERENCE_S && tb > ta {
            let (a, b) = match (a, b) {
                (Ok(a), Ok(b)) => (a, b),
                (Err(d), _) | (_, Err(d)) => return Some(Err(d.clone())),
            };
            let w = (t - ta) / (tb - ta);
            let rot = |m: &Matrix4<f64>| {
                let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
                UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r))
            };
            let trans = |m: &Matrix4<f64>| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
            let q = rot(a).slerp(&rot(b), w);
            return Some(Ok(pose_matrix(&q, &(trans(a) * (1.0 - w) + trans(b) * w))));
        }
    }
    nearest(sorted, t, |p| p.0).map(|i| sorted[i].1.clone())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn nearest_respects_the_tolerance() {
        let v = [0.0, 0.1, 0.2];
        assert_eq!(nearest(&v, 0.11, |x| *x), Some(1));
        assert_eq!(nearest(&v, 0.149, |x| *x), None);
        assert_eq!(nearest(&v, -0.01, |x| *x), Some(0));
        assert_eq!(nearest(&v, 0.219, |x| *x), Some(2));
    }

    #[test]
    fn poses_between_samples_are_interpolated() {
        let a = Matrix4::identity();
        let mut b = pose_matrix(&UnitQuaternion::from_euler_angles(0.0, 0.0, 0.2), &Vector3::new(0.2, 0.0, 0.0));
        b[(3, 3)] = 1.0;
        let poses = [(1.0, Ok(a)), (1.01, Ok(b))];
        let m = interpolate_pose(&poses, 1.005).unwrap().unwrap();
        assert!((m[(0, 3)] - 0.1).abs() < 1e-9);
        let expect = UnitQuaternion::from_euler_angles(0.0, 0.0, 0.1);
        let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
        assert!((r - expect.to_rotation_matrix().matrix()).norm() < 1e-9);
        assert!(interpolate_pose(&poses, 1.2).is_none());
        // A damaged sample poisons the frames that would use it, and only those.
        let bad = crate::data::PoseDefect::at(Path::new("groundtruth.txt"), 2, "nan");
        let poses = [(1.0, Ok(a)), (1.01, Err(bad.clone())), (1.05, Ok(b))];
        assert_eq!(interpolate_pose(&poses, 1.005), Some(Err(bad.clone())));
        assert_eq!(interpolate_pose(&poses, 1.015), Some(Err(bad)));
        assert!(interpolate_pose(&poses, 1.05).unwrap().is_ok());
    }
}
