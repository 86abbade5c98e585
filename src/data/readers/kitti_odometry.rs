//! KITTI odometry: `sequences/XX/image_2/%06d.png`, `sequences/XX/calib.txt` (P2 gives
//! the left colour camera's intrinsics), `sequences/XX/times.txt` (seconds), and
//! `poses/XX.txt` (12 numbers a line: the 3x4 `[R|t]` camera-to-world of camera 0,
//! row-major) for sequences 00-10.
//!
//! Poses are of camera 0 (the left grey camera); the rectified camera 2 differs from it
//! by a translation only, `t = K^-1 P2[:, 3]` (`P2 = K [I | t]`), so the pose of camera
//! 2 is `world_from_cam0 * cam0_from_cam2` with `cam0_from_cam2 = [I | -t]`.

use std::path::{Path, PathBuf};

use nalgebra::Matrix4;

use crate::data::pose_text::{PoseDefect, ReadPose, pose_fields, read_matrix_pose_line};
use crate::data::reader::{DepthFormat, FrameEntry, Sequence, SequenceReader, keyed_numbers, whitespace_numbers};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// The standard KITTI odometry split of the sequences with ground truth: 00-08 train.
pub const KITTI_ODOMETRY_TRAIN: [&str; 9] = ["00", "01", "02", "03", "04", "05", "06", "07", "08"];
/// ... and 09-10 test (GeoNet's and SfMLearner's pose evaluation).
pub const KITTI_ODOMETRY_TEST: [&str; 2] = ["09", "10"];

/// Reads one KITTI odometry sequence (its colour camera 2).
#[derive(Debug, Clone)]
pub struct KittiOdometryReader {
    sequence: Sequence,
}

/// Parses a KITTI pose line (12 numbers, 3x4 row-major) into a 4x4 rigid transform.
/// Errors name the line: another count of numbers, a non-finite entry, a rotation that
/// is not orthonormal (see [`read_matrix_pose_line`], which tells the last two apart).
pub fn parse_kitti_pose(text: &str, path: &Path, line: usize) -> Result<Matrix4<f64>> {
    read_matrix_pose_line(text, 12, path, line)?.map_err(PoseDefect::into_format_error)
}

/// A KITTI pose line: the top 3x4 `[R|t]` of `m`, row-major, 12 numbers in `%.9e`
/// (what [`parse_kitti_pose`] reads), without a newline.
pub fn format_kitti_pose_line(m: &Matrix4<f64>) -> String {
    let v: Vec<String> = (0..3).flat_map(|r| (0..4).map(move |c| format!("{:.9e}", m[(r, c)]))).collect();
    v.join(" ")
}

/// Reads `P2` of a KITTI odometry `calib.txt`: the intrinsics and `t = K^-1 P2[:, 3]`
/// (metres), the translation of `cam2_from_cam0`.
pub fn read_kitti_odometry_calib(path: &Path) -> Result<(Intrinsics, [f64; 3])> {
    let (line, v) = keyed_numbers(path, "P2", 12)?;
    let (fx, fy) = (v[0], v[5]);
    if !(fx > 0.0 && fy > 0.0) {
        return Err(Error::format_at(path, line, format!("P2 has non-positive focal lengths {fx}, {fy}")));
    }
    let (cx, cy) = (v[2], v[6]);
    let tz = v[11];
    Ok((Intrinsics::new(fx, fy, cx, cy), [(v[3] - cx * tz) / fx, (v[7] - cy * tz) / fy, tz]))
}

impl KittiOdometryReader {
    /// Opens `root/sequences/<seq>` (the KITTI odometry root holds `sequences/` and
    /// `poses/`; poses are optional, as for sequences 11-21).
    pub fn open(root: &Path, seq: &str) -> Result<Self> {
        let dir = root.join("sequences").join(seq);
        let (intrinsics, t) = read_kitti_odometry_calib(&dir.join("calib.txt"))?;
        let times_path = dir.join("times.txt");
        let times_text = std::fs::read_to_string(&times_path).map_err(|e| Error::io(&times_path, e))?;
        let mut times = Vec::new();
        for (i, line) in times_text.lines().enumerate() {
            if line.trim().is_empty() {
                continue;
            }
            let v = whitespace_numbers(line, &times_path, i + 1)?;
            if v.len() != 1 {
                return Err(Error::format_at(&times_path, i + 1, "expected one timestamp in seconds"));
            }
            if times.last().is_some_and(|&t: &f64| v[0] < t) {
                return Err(Error::format_at(&times_path, i + 1, "timestamps go backwards"));
            }
            times.push(v[0]);
        }
        if times.is_empty() {
            return Err(Error::format(&times_path, "no timestamps"));
        }
        let pose_path = root.join("poses").join(format!("{seq}.txt"));
        let poses = if pose_path.exists() {
            let text = std::fs::read_to_string(&pose_path).map_err(|e| Error::io(&pose_path, e))?;
            // A damaged pose (non-finite, not rigid) makes its frame a bad frame; a line
            // with another count of numbers refuses the file.
            let poses: Vec<ReadPose> = text
                .lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty())
                .map(|(i, l)| read_matrix_pose_line(l, 12, &pose_path, i + 1))
                .collect::<Result<_>>()?;
            if poses.len() != times.len() {
                return Err(Error::format(
                    &pose_path,
                    format!("{} poses for {} timestamps in {}", poses.len(), times.len(), times_path.display()),
                ));
            }
            Some(poses)
        } else {
            None
        };
        let mut cam0_from_cam2 = Matrix4::identity();
        for r in 0..3 {
            cam0_from_cam2[(r, 3)] = -t[r];
        }
        let image = |i: usize| -> PathBuf { dir.join("image_2").join(format!("{i:06}.png")) };
        let images = std::fs::read_dir(dir.join("image_2"))
            .map(|d| d.flatten().filter(|e| e.path().extension().is_some_and(|x| x.eq_ignore_ascii_case("png"))).count())
            .unwrap_or(0);
        if images != times.len() {
            eprintln!(
                "warning: {} holds {images} images and {} lists {} frames: the frames are those {} lists",
                dir.join("image_2").display(),
                times_path.display(),
                times.len(),
                times_path.display()
            );
        }
        let frames = times
            .iter()
            .enumerate()
            .map(|(i, &t)| {
                let (world_from_cam, pose_defect) = pose_fields(poses.as_ref().map(|p| p[i].clone().map(|m| m * cam0_from_cam2)));
                FrameEntry { timestamp_s: t, rgb_path: image(i), depth_path: None, world_from_cam, pose_defect }
            })
            .collect();
        Ok(Self {
            sequence: Sequence { name: format!("kitti_odometry_{seq}"), intrinsics, depth_format: DepthFormat::millimetres(), frames },
        })
    }
}

impl SequenceReader for KittiOdometryReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn kitti_pose_lines_round_trip() {
        let m = crate::geometry::pose_vec_to_matrix(&[0.3, -1.25, 7.5, 0.1, -0.2, 0.05]);
        let line = format_kitti_pose_line(&m);
        assert_eq!(line.split_whitespace().count(), 12);
        let back = parse_kitti_pose(&line, Path::new("poses.txt"), 1).unwrap();
        assert!((back - m).abs().max() < 1e-9, "{line}");
    }

    const CALIB: &str = "P0: 718.856 0 607.1928 0 0 718.856 185.2157 0 0 0 1 0\nP1: 718.856 0 607.1928 -386.1448 0 718.856 185.2157 0 0 0 1 0\nP2: 718.856 0 607.1928 45.38225 0 718.856 185.2157 -0.1130887 0 0 1 0.003779761\n";

    fn fixture(dir: &Path, poses: &str, times: &str) {
        let seq = dir.join("sequences/09");
        std::fs::create_dir_all(seq.join("image_2")).unwrap();
        std::fs::create_dir_all(dir.join("poses")).unwrap();
        std::fs::write(seq.join("calib.txt"), CALIB).unwrap();
        std::fs::write(seq.join("times.txt"), times).unwrap();
        std::fs::write(dir.join("poses/09.txt"), poses).unwrap();
        for i in 0..2 {
            crate::io::write_rgb(&seq.join(format!("image_2/{i:06}.png")), &[0.5; 3 * 4 * 2], 4, 2).unwrap();
        }
    }

    #[test]
    fn reads_calibration_times_and_poses() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1 1.5\n", "0.000000e+00\n1.037359e-01\n");
        let r = KittiOdometryReader::open(dir.path(), "09").unwrap();
        let s = r.sequence();
        assert_eq!(s.intrinsics, Intrinsics::new(718.856, 718.856, 607.1928, 185.2157));
        assert_eq!(s.frames.len(), 2);
        assert!((s.frames[1].timestamp_s - 0.1037359).abs() < 1e-12);
        // P2 = K [I | t]: t = K^-1 (45.38225, -0.1130887, 0.003779761); camera 2 is at -t
        // in camera 0's frame (about 6 cm to its left).
        let tz = 0.003779761;
        let tx = (45.38225 - 607.1928 * tz) / 718.856;
        let p1 = s.frames[1].world_from_cam.unwrap();
        assert!((p1[(0, 3)] - (0.5 - tx)).abs() < 1e-12);
        assert!((p1[(2, 3)] - (1.5 - tz)).abs() < 1e-12);
        let f = r.load_frame(1).unwrap();
        assert_eq!((f.rgb.width, f.rgb.height), (4, 2));
        assert_eq!(s.name, "kitti_odometry_09");
    }

    #[test]
    fn malformed_files_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0.5 0 1 0 0 0 0 1\n", "0\n0.1\n");
        let e = KittiOdometryReader::open(dir.path(), "09").unwrap_err().to_string();
        assert!(e.contains("09.txt:2") && e.contains("12 numbers"), "{e}");
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n", "0\n0.1\n");
        let e = KittiOdometryReader::open(dir.path(), "09").unwrap_err().to_string();
        assert!(e.contains("1 poses for 2 timestamps"), "{e}");
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 1 0\n", "0.2\n0.1\n");
        let e = KittiOdometryReader::open(dir.path(), "09").unwrap_err().to_string();
        assert!(e.contains("times.txt:2") && e.contains("backwards"), "{e}");
        // A damaged pose makes only its frame a bad frame, named with its line.
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 nan 0 1 0 0 0 0 1 0\n", "0\n0.1\n");
        let r = KittiOdometryReader::open(dir.path(), "09").unwrap();
        assert!(r.sequence().frames[1].world_from_cam.is_none());
        assert!(r.load_frame(0).is_ok());
        let e = r.load_frame(1).unwrap_err().to_string();
        assert!(e.contains("09.txt:2") && e.contains("non-finite") && e.contains("bad frame"), "{e}");
        fixture(dir.path(), "1 0 0 0 0 1 0 0 0 0 1 0\n1 0 0 0 0 1 0 0 0 0 3 0\n", "0\n0.1\n");
        let e = KittiOdometryReader::open(dir.path(), "09").unwrap().load_frame(1).unwrap_err().to_string();
        assert!(e.contains("09.txt:2") && e.contains("orthonormal"), "{e}");
        std::fs::write(dir.path().join("sequences/09/calib.txt"), "P0: 1 2 3\n").unwrap();
        let e = KittiOdometryReader::open(dir.path(), "09").unwrap_err().to_string();
        assert!(e.contains("calib.txt") && e.contains("P2"), "{e}");
    }
}
