//! Text forms of recorded camera poses, and what makes one unusable.
//!
//! Every pose reader tells two kinds of trouble apart:
//! - a line that cannot be placed (the wrong count of numbers for its format, a TUM
//!   timestamp that is not a finite number, more or fewer lines than frames): the file
//!   is malformed and the recording is refused, with the file and line;
//! - a line that can be placed but whose pose is damaged (a `nan` or `inf` entry, a
//!   token that is not a number, a rotation that is not orthonormal within
//!   [`RIGID_TOLERANCE`], a bottom row other than `0 0 0 1`, a quaternion far from unit
//!   norm): the frames that use it become bad frames ([`PoseDefect`]), which `prepare`
//!   counts, names and drops the snippets of, like a truncated image.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix4, Quaternion, Rotation3, UnitQuaternion, Vector3};

use crate::error::{Error, Result};

/// Largest `|R^T R - I|` entry of a rotation accepted as orthonormal (recorded poses
/// are printed with 6-9 digits; a damaged one is off by far more).
pub const RIGID_TOLERANCE: f64 = 1e-2;

/// Why a frame's recorded pose is unusable: the file, its 1-based line, and what is
/// wrong. Loading the frame fails with it (see the module docs).
#[derive(Debug, Clone, PartialEq)]
pub struct PoseDefect {
    /// The pose file.
    pub path: PathBuf,
    /// The 1-based line of the damaged pose (for a pose over several lines, the line of
    /// the first bad entry, or the last line when the matrix as a whole is wrong).
    pub line: usize,
    /// What is wrong, e.g. `"nan" is a non-finite pose entry`.
    pub message: String,
}

impl PoseDefect {
    /// A defect at `path:line`.
    pub fn at(path: &Path, line: usize, message: impl Into<String>) -> Self {
        Self { path: path.to_path_buf(), line, message: message.into() }
    }

    /// The error loading a frame with this pose fails with (`FILE:LINE: ...: a bad frame`).
    pub fn to_error(&self) -> Error {
        Error::format_at(&self.path, self.line, format!("{}: a bad frame", self.message))
    }

    /// The error of a strict reader, for which a damaged pose is malformed input
    /// (`FILE:LINE: ...`).
    pub(crate) fn into_format_error(self) -> Error {
        Error::format_at(&self.path, self.line, self.message)
    }
}

/// A pose as read from its line: usable, or damaged.
pub type ReadPose = std::result::Result<Matrix4<f64>, PoseDefect>;

/// A frame's two pose fields from what its reader read: the pose where it is usable,
/// the defect where it is damaged, neither where the recording has no pose for it.
pub(crate) fn pose_fields(pose: Option<ReadPose>) -> (Option<Matrix4<f64>>, Option<PoseDefect>) {
    match pose {
        None => (None, None),
        Some(Ok(m)) => (Some(m), None),
        Some(Err(d)) => (None, Some(d)),
    }
}

/// The tokens of a pose line: split on whitespace and commas.
pub(crate) fn pose_tokens(text: &str) -> impl Iterator<Item = &str> {
    text.split(|c: char| c.is_whitespace() || c == ',').filter(|s| !s.is_empty())
}

/// The tokens of a pose line ([`pose_tokens`]): their count, and their values or what
/// is wrong with the first that is not a finite number.
pub(crate) fn pose_numbers(text: &str) -> (usize, std::result::Result<Vec<f64>, String>) {
    let tokens: Vec<&str> = pose_tokens(text).collect();
    let values = tokens
        .iter()
        .map(|s| match s.parse::<f64>() {
            Ok(v) if v.is_finite() => Ok(v),
            Ok(_) => Err(format!("{s:?} is a non-finite pose entry (lost tracking, or a damaged file)")),
            Err(_) => Err(format!("{s:?} is not a number")),
        })
        .collect();
    (tokens.len(), values)
}

/// Reads a TUM trajectory line `timestamp tx ty tz qx qy qz qw` (seconds, metres, the
/// camera-to-world rotation as a quaternion) into its timestamp and `world_from_cam`.
///
/// Errors (the line cannot be placed): not 8 numbers, a timestamp that is not a finite
/// number. A damaged pose (a bad entry, a quaternion norm outside 0.9-1.1) is the
/// [`PoseDefect`] of the second value.
pub fn read_tum_pose_line(text: &str, path: &Path, line: usize) -> Result<(f64, ReadPose)> {
    let (count, values) = pose_numbers(text);
    if count != 8 {
        return Err(Error::format_at(path, line, format!("expected 8 numbers \"timestamp tx ty tz qx qy qz qw\", found {count}")));
    }
    let first = pose_tokens(text).next().unwrap_or_default();
    let t = first
        .parse::<f64>()
        .ok()
        .filter(|t| t.is_finite())
        .ok_or_else(|| Error::format_at(path, line, format!("the timestamp {first:?} is not a finite number of seconds")))?;
    let pose = values.map_err(|m| PoseDefect::at(path, line, m)).and_then(|v| {
        let q = Quaternion::new(v[7], v[4], v[5], v[6]);
        let norm = q.norm();
        if !(0.9..=1.1).contains(&norm) {
            return Err(PoseDefect::at(path, line, format!("the quaternion (qx qy qz qw) has norm {norm:.4}, expected 1")));
        }
        Ok(pose_matrix(&UnitQuaternion::from_quaternion(q), &Vector3::new(v[1], v[2], v[3])))
    });
    Ok((t, pose))
}

/// Parses a TUM trajectory line strictly: [`read_tum_pose_line`] with a damaged pose an
/// error too. `path` and `line` (1-based) only label errors.
pub fn parse_pose_line(text: &str, path: &Path, line: usize) -> Result<(f64, Matrix4<f64>)> {
    let (t, pose) = read_tum_pose_line(text, path, line)?;
    Ok((t, pose.map_err(PoseDefect::into_format_error)?))
}

/// Reads a row-major pose of `count` numbers on one line (12: the 3x4 `[R | t]` of
/// KITTI odometry; 16: a 4x4). Errors: another count of numbers. A damaged pose (a bad
/// entry, not rigid by [`check_rigid`]) is the [`PoseDefect`] of the value.
pub fn read_matrix_pose_line(text: &str, count: usize, path: &Path, line: usize) -> Result<ReadPose> {
    let (found, values) = pose_numbers(text);
    if found != count {
        let what = if count == 12 { "3x4 [R|t] row-major" } else { "4x4 row-major" };
        return Err(Error::format_at(path, line, format!("expected {count} numbers ({what}), found {found}")));
    }
    Ok(values.map_err(|m| PoseDefect::at(path, line, m)).and_then(|v| rigid_from_rows(&v).map_err(|m| PoseDefect::at(path, line, m))))
}

/// A rigid transform from its 12 (3x4) or 16 (4x4) row-major entries, checked by
/// [`check_rigid`].
pub(crate) fn rigid_from_rows(values: &[f64]) -> std::result::Result<Matrix4<f64>, String> {
    let mut m = Matrix4::identity();
    for (k, value) in values.iter().take(16).enumerate() {
        m[(k / 4, k % 4)] = *value;
    }
    check_rigid(&m)?;
    Ok(m)
}

/// Checks that a 4x4 matrix is a rigid transform: bottom row `0 0 0 1` (to 1e-6), rotation
/// orthonormal to [`RIGID_TOLERANCE`]. A reflection (determinant -1) is refused too.
pub(crate) fn check_rigid(m: &Matrix4<f64>) -> std::result::Result<(), String> {
    let bottom = [m[(3, 0)], m[(3, 1)], m[(3, 2)], m[(3, 3)]];
    if (bottom[0].abs() + bottom[1].abs() + bottom[2].abs() + (bottom[3] - 1.0).abs()) > 1e-6 {
        return Err(format!("the last row of a rigid transform must be 0 0 0 1, found {bottom:?}"));
    }
    let r = m.fixed_view::<3, 3>(0, 0);
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > RIGID_TOLERANCE {
        return Err(format!("the rotation part is not orthonormal (|R^T R - I| = {err:.3})"));
    }
    if r.determinant() < 0.0 {
        return Err("the rotation part is a reflection (determinant -1)".into());
    }
    Ok(())
}

/// `[[R, t], [0, 1]]` from a rotation and a translation.
pub(crate) fn pose_matrix(rot: &UnitQuaternion<f64>, t: &Vector3<f64>) -> Matrix4<f64> {
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.to_rotation_matrix().matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    m
}

/// Formats a camera-to-world pose as a TUM line `timestamp tx ty tz qx qy qz qw`.
pub fn format_pose_line(timestamp_s: f64, world_from_cam: &Matrix4<f64>) -> String {
    let r: Matrix3<f64> = world_from_cam.fixed_view::<3, 3>(0, 0).into_owned();
    let q = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix(&r));
    let t = world_from_cam.fixed_view::<3, 1>(0, 3);
    format!("{timestamp_s:.6} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9} {:.9}", t[0], t[1], t[2], q.i, q.j, q.k, q.w)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pose_lines_round_trip() {
        let rot = UnitQuaternion::from_euler_angles(0.1, -0.2, 0.3);
        let m = pose_matrix(&rot, &Vector3::new(1.0, -2.0, 0.5));
        let line = format_pose_line(12.5, &m);
        let (t, back) = parse_pose_line(&line, Path::new("gt.txt"), 1).unwrap();
        assert_eq!(t, 12.5);
        assert!((back - m).norm() < 1e-8);
    }

    #[test]
    fn bad_pose_lines_name_file_and_line() {
        let p = Path::new("groundtruth.txt");
        let e = parse_pose_line("1 2 3 4 0 0 0", p, 7).unwrap_err().to_string();
        assert!(e.starts_with("groundtruth.txt:7:") && e.contains("found 7"), "{e}");
        let e = parse_pose_line("1 2 3 4 0 0 x 1", p, 3).unwrap_err().to_string();
        assert!(e.starts_with("groundtruth.txt:3:") && e.contains("\"x\""), "{e}");
        let e = parse_pose_line("1 2 3 4 0 0 0 0", p, 2).unwrap_err().to_string();
        assert!(e.contains("norm"), "{e}");
    }

    #[test]
    fn damaged_tum_poses_are_defects_of_a_placed_line() {
        let p = Path::new("groundtruth.txt");
        let (t, pose) = read_tum_pose_line("1.5 nan 0 0 0 0 0 1", p, 4).unwrap();
        assert_eq!(t, 1.5);
        let d = pose.unwrap_err();
        assert_eq!((d.line, d.path.as_path()), (4, p));
        assert!(d.message.contains("non-finite"), "{d:?}");
        let (_, pose) = read_tum_pose_line("2 0 0 0 0 0 0 3", p, 5).unwrap();
        assert!(pose.unwrap_err().message.contains("norm 3.0000"));
        // A timestamp that cannot be placed in time refuses the line.
        let e = read_tum_pose_line("inf 0 0 0 0 0 0 1", p, 6).unwrap_err().to_string();
        assert!(e.starts_with("groundtruth.txt:6:") && e.contains("timestamp"), "{e}");
    }

    #[test]
    fn matrix_lines_are_checked_for_rigidity() {
        let p = Path::new("00.txt");
        assert!(read_matrix_pose_line("1 0 0 5 0 1 0 6 0 0 1 7", 12, p, 1).unwrap().is_ok());
        let d = read_matrix_pose_line("1 0 0 5 0 1 0 6 0 0 2 7", 12, p, 2).unwrap().unwrap_err();
        assert!(d.message.contains("orthonormal") && d.line == 2, "{d:?}");
        let d = read_matrix_pose_line("1 0 0 5 0 1 0 6 0 0 -1 7", 12, p, 3).unwrap().unwrap_err();
        assert!(d.message.contains("reflection"), "{d:?}");
        let d = read_matrix_pose_line("1 0 0 5 0 1 0 6 0 0 1 7 0 0 1 1", 16, p, 4).unwrap().unwrap_err();
        assert!(d.message.contains("0 0 0 1"), "{d:?}");
        let d = read_matrix_pose_line("1 0 0 inf 0 1 0 6 0 0 1 7", 12, p, 5).unwrap().unwrap_err();
        assert!(d.message.contains("\"inf\"") && d.to_error().to_string().starts_with("00.txt:5:"), "{d:?}");
        let e = read_matrix_pose_line("1 0 0 5 0 1 0 6 0 0 1", 12, p, 6).unwrap_err().to_string();
        assert!(e.starts_with("00.txt:6:") && e.contains("found 11"), "{e}");
    }
}
