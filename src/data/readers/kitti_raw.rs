//! KITTI raw: `<date>/<date>_drive_NNNN_sync/image_02/data/%010d.png` with
//! `image_02/timestamps.txt`, calibration in `<date>/calib_cam_to_cam.txt` (`P_rect_02`,
//! `R_rect_00`) and `<date>/calib_velo_to_cam.txt` (`R`, `T`), and sparse ground-truth
//! depth from `velodyne_points/data/%010d.bin` (float32 x, y, z, reflectance).
//!
//! Velodyne points are projected through `P_rect_02 R_rect_00 [R|T]_velo`; only points
//! in front of the camera count, the nearest wins where several land on one pixel, and
//! a point at image coordinates (u, v) lands on the 0-based pixel (row round(v) - 1,
//! column round(u) - 1), rounding half to even: the standard protocol of the Eigen split
//! (SfMLearner's, GeoNet's and Monodepth2's `generate_depth_map`, which subtract 1 "to
//! get the exact same value as KITTI's MATLAB code", with numpy's rounding). Every
//! published KITTI depth number was scored against maps made this way, so this reader
//! follows it rather than indoor-geonet's pixel-centre convention elsewhere.

use std::path::{Path, PathBuf};

use nalgebra::{Matrix3, Matrix3x4, Matrix4, Vector4};

use crate::data::reader::{DepthFormat, Frame, FrameEntry, Sequence, SequenceReader, keyed_numbers};
use crate::error::{Error, Result};
use crate::geometry::Intrinsics;
use crate::io::{DepthMap, read_rgb};

/// The calibration of camera 2 and the velodyne of one KITTI raw date.
#[derive(Debug, Clone, PartialEq)]
pub struct KittiRawCalib {
    /// `P_rect_02`, the rectified projection of camera 2.
    pub p_rect_02: Matrix3x4<f64>,
    /// `R_rect_00`, the rectifying rotation (as 4x4).
    pub r_rect_00: Matrix4<f64>,
    /// `[R|T]` from the velodyne to camera 0 (as 4x4).
    pub cam_from_velo: Matrix4<f64>,
}

impl KittiRawCalib {
    /// Reads `calib_cam_to_cam.txt` and `calib_velo_to_cam.txt` of a date folder.
    pub fn read(date_dir: &Path) -> Result<Self> {
        let cam = date_dir.join("calib_cam_to_cam.txt");
        let velo = date_dir.join("calib_velo_to_cam.txt");
        let (_, p) = keyed_numbers(&cam, "P_rect_02", 12)?;
        let (_, r) = keyed_numbers(&cam, "R_rect_00", 9)?;
        let (_, rv) = keyed_numbers(&velo, "R", 9)?;
        let (_, tv) = keyed_numbers(&velo, "T", 3)?;
        let mut r_rect_00 = Matrix4::identity();
        r_rect_00.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::from_row_slice(&r));
        let mut cam_from_velo = Matrix4::identity();
        cam_from_velo.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::from_row_slice(&rv));
        for i in 0..3 {
            cam_from_velo[(i, 3)] = tv[i];
        }
        Ok(Self { p_rect_02: Matrix3x4::from_row_slice(&p), r_rect_00, cam_from_velo })
    }

    /// The intrinsics of the rectified camera 2.
    pub fn intrinsics(&self) -> Intrinsics {
        let p = &self.p_rect_02;
        Intrinsics::new(p[(0, 0)], p[(1, 1)], p[(0, 2)], p[(1, 2)])
    }

    /// Projects velodyne points (x, y, z in the velodyne frame) into a `width x height`
    /// depth map of camera 2 (metres, 0 = no point).
    pub fn project_velodyne(&self, points: &[[f32; 3]], width: usize, height: usize) -> Vec<f32> {
        let proj = self.p_rect_02 * self.r_rect_00 * self.cam_from_velo;
        let mut depth = vec![0f32; width * height];
        for p in points {
            let q = proj * Vector4::new(p[0] as f64, p[1] as f64, p[2] as f64, 1.0);
            let z = q.z;
            if z <= 0.0 || p[0] < 0.0 {
                continue;
            }
            let (u, v) = ((q.x / z).round_ties_even() - 1.0, (q.y / z).round_ties_even() - 1.0);
            if u < 0.0 || v < 0.0 || u >= width as f64 || v >= height as f64 {
                continue;
            }
            let idx = v as usize * width + u as usize;
            if depth[idx] == 0.0 || (z as f32) < depth[idx] {
                depth[idx] = z as f32;
            }
        }
        depth
    }
}

/// Reads a velodyne scan: float32 (x, y, z, reflectance) records, little-endian.
pub fn read_velodyne(path: &Path) -> Result<Vec<[f32; 3]>> {
    let bytes = std::fs::read(path).map_err(|e| Error::io(path, e))?;
    if bytes.len() % 16 != 0 {
        return Err(Error::format(path, format!("{} bytes is not a whole number of 16-byte (x, y, z, reflectance) records", bytes.len())));
    }
    Ok(bytes
        .chunks_exact(16)
        .map(|c| {
            let f = |i: usize| f32::from_le_bytes([c[i], c[i + 1], c[i + 2], c[i + 3]]);
            [f(0), f(4), f(8)]
        })
        .collect())
}

/// Parses a KITTI timestamp `YYYY-MM-DD HH:MM:SS.fffffffff` to seconds since midnight.
fn parse_time(text: &str, path: &Path, line: usize) -> Result<f64> {
    let bad = || Error::format_at(path, line, format!("expected \"YYYY-MM-DD HH:MM:SS.fffffffff\", found {text:?}"));
    let clock = text.split_whitespace().nth(1).ok_or_else(bad)?;
    let parts: Vec<&str> = clock.split(':').collect();
    if parts.len() != 3 {
        return Err(bad());
    }
    let h: f64 = parts[0].parse().map_err(|_| bad())?;
    let m: f64 = parts[1].parse().map_err(|_| bad())?;
    let s: f64 = parts[2].parse().map_err(|_| bad())?;
    Ok(h * 3600.0 + m * 60.0 + s)
}

/// Reads one KITTI raw drive (`<date>/<date>_drive_NNNN_sync`), camera 2, with
/// velodyne ground-truth depth when the scans are there.
#[derive(Debug, Clone)]
pub struct KittiRawReader {
    sequence: Sequence,
    calib: KittiRawCalib,
    velodyne: Vec<Option<PathBuf>>,
}

impl KittiRawReader {
    /// Opens a drive folder; the calibration comes from its parent (the date folder).
    pub fn open(drive: &Path) -> Result<Self> {
        let date_dir = drive.parent().ok_or_else(|| Error::format(drive, "expected <date>/<date>_drive_NNNN_sync"))?;
        let calib = KittiRawCalib::read(date_dir)?;
        let image_dir = drive.join("image_02/data");
        let images = crate::io::list_files(&image_dir, &["png"])?;
        let ts_path = drive.join("image_02/timestamps.txt");
        let times: Vec<f64> = if ts_path.exists() {
            let text = std::fs::read_to_string(&ts_path).map_err(|e| Error::io(&ts_path, e))?;
            let t: Vec<f64> = text
                .lines()
                .enumerate()
                .filter(|(_, l)| !l.trim().is_empty())
                .map(|(i, l)| parse_time(l, &ts_path, i + 1))
                .collect::<Result<_>>()?;
            if t.len() != images.len() {
                return Err(Error::format(&ts_path, format!("{} timestamps for {} images", t.len(), images.len())));
            }
            t
        } else {
            (0..images.len()).map(|i| i as f64 / 10.0).collect()
        };
        let velodyne = images
            .iter()
            .map(|p| {
                let stem = p.file_stem().map(|s| s.to_string_lossy().to_string()).unwrap_or_default();
                let bin = drive.join("velodyne_points/data").join(format!("{stem}.bin"));
                bin.exists().then_some(bin)
            })
            .collect();
        let frames = images
            .iter()
            .zip(&times)
            .map(|(p, &t)| FrameEntry { timestamp_s: t, rgb_path: p.clone(), depth_path: None, world_from_cam: None, pose_defect: None })
            .collect();
        let name = drive.file_name().map(|n| n.to_string_lossy().to_string()).unwrap_or_else(|| "kitti_raw".into());
        Ok(Self {
            sequence: Sequence { name, intrinsics: calib.intrinsics(), depth_format: DepthFormat::millimetres(), frames },
            calib,
            velodyne,
        })
    }

    /// The drive's calibration.
    pub fn calib(&self) -> &KittiRawCalib {
        &self.calib
    }
}

impl SequenceReader for KittiRawReader {
    fn sequence(&self) -> &Sequence {
        &self.sequence
    }

    fn load_frame(&self, index: usize) -> Result<Frame> {
        let entry = &self.sequence.frames[index];
        let rgb = read_rgb(&entry.rgb_path)?;
        let depth = match &self.velodyne[index] {
            Some(bin) => {
                let points = read_velodyne(bin)?;
                Some(DepthMap { width: rgb.width, height: rgb.height, data_m: self.calib.project_velodyne(&points, rgb.width, rgb.height) })
            }
            None => None,
        };
        Ok(Frame { timestamp_s: entry.timestamp_s, rgb, depth, world_from_cam: None })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Identity rectification; the velodyne frame (x forward, y left, z up) mapped to
    /// the camera frame (x right, y down, z forward) by a pure rotation.
    fn fixture(dir: &Path) -> PathBuf {
        let date = dir.join("2011_09_26");
        let drive = date.join("2011_09_26_drive_0001_sync");
        std::fs::create_dir_all(drive.join("image_02/data")).unwrap();
        std::fs::create_dir_all(drive.join("velodyne_points/data")).unwrap();
        std::fs::write(
            date.join("calib_cam_to_cam.txt"),
            "calib_time: x\nR_rect_00: 1 0 0 0 1 0 0 0 1\nP_rect_02: 10 0 4 0 0 10 3 0 0 0 1 0\n",
        )
        .unwrap();
        std::fs::write(date.join("calib_velo_to_cam.txt"), "R: 0 -1 0 0 0 -1 1 0 0\nT: 0 0 0\n").unwrap();
        for i in 0..2 {
            crate::io::write_rgb(&drive.join(format!("image_02/data/{i:010}.png")), &[0.5; 3 * 8 * 6], 8, 6).unwrap();
        }
        std::fs::write(drive.join("image_02/timestamps.txt"), "2011-09-26 13:02:25.964389445\n2011-09-26 13:02:26.068000000\n").unwrap();
        // Points (velodyne frame): 2 m ahead on the axis -> (u, v) = (4, 3), pixel (row 2,
        // column 3) at 2 m; a nearer one on the same pixel (1.5 m) wins; one 5 m ahead,
        // 1 m left, 0.5 m up -> u = 4 - 10 * 1 / 5 = 2, v = 3 - 10 * 0.5 / 5 = 2, pixel
        // (1, 1); one behind; one outside.
        let pts: [[f32; 4]; 5] =
            [[2.0, 0.0, 0.0, 0.1], [1.5, 0.0, 0.0, 0.1], [5.0, 1.0, 0.5, 0.1], [-3.0, 0.0, 0.0, 0.1], [1.0, -5.0, 0.0, 0.1]];
        let bytes: Vec<u8> = pts.iter().flatten().flat_map(|v| v.to_le_bytes()).collect();
        std::fs::write(drive.join("velodyne_points/data/0000000000.bin"), bytes).unwrap();
        drive
    }

    #[test]
    fn velodyne_points_project_to_known_pixels() {
        let dir = tempfile::tempdir().unwrap();
        let drive = fixture(dir.path());
        let r = KittiRawReader::open(&drive).unwrap();
        assert_eq!(r.sequence().intrinsics, Intrinsics::new(10.0, 10.0, 4.0, 3.0));
        assert!((r.sequence().frames[1].timestamp_s - r.sequence().frames[0].timestamp_s - 0.103610555).abs() < 1e-6);
        let f = r.load_frame(0).unwrap();
        let d = f.depth.unwrap();
        let at = |row: usize, col: usize| d.data_m[row * 8 + col];
        assert_eq!(at(2, 3), 1.5, "nearest point kept");
        assert_eq!(at(1, 1), 5.0);
        assert_eq!(d.data_m.iter().filter(|v| **v > 0.0).count(), 2, "behind and outside points dropped");
        // The second frame has no scan: no depth.
        assert!(r.load_frame(1).unwrap().depth.is_none());
    }

    /// Pixels as Monodepth2's `generate_depth_map` computes them,
    /// `np.round(P @ X / z) - 1` with numpy's half-to-even rounding, worked by hand.
    #[test]
    fn projection_follows_the_eigen_split_protocol() {
        let dir = tempfile::tempdir().unwrap();
        let calib = KittiRawCalib::read(fixture(dir.path()).parent().unwrap()).unwrap();
        // (x forward, y left, z up) -> (u, v) = (4 - 10 y / x, 3 - 10 z / x), exact in
        // binary so that the ties are ties.
        let hits = |p: [f32; 3]| {
            let d = calib.project_velodyne(&[p], 8, 6);
            (0..48).filter(|&i| d[i] > 0.0).map(|i| (i / 8, i % 8)).collect::<Vec<_>>()
        };
        assert_eq!(hits([5.0, 0.75, 0.0]), vec![(2, 1)], "u = 2.5 rounds to 2 (half to even): column 1; v = 3: row 2");
        assert_eq!(hits([20.0, -7.0, 0.0]), vec![(2, 7)], "u = 7.5 rounds to 8: column 7");
        assert_eq!(hits([20.0, 0.0, -3.0]), vec![(3, 3)], "v = 4.5 rounds to 4: row 3");
        assert_eq!(hits([2.0, 0.0, 0.5]), vec![], "v = 0.5 rounds to 0: row -1, outside");
        assert_eq!(hits([2.0, 0.625, 0.0]), vec![(2, 0)], "u = 0.875 rounds to 1: column 0");
        assert_eq!(hits([2.0, 0.75, 0.0]), vec![], "u = 0.25 rounds to 0: column -1, outside");
    }

    #[test]
    fn malformed_inputs_are_reported() {
        let dir = tempfile::tempdir().unwrap();
        let drive = fixture(dir.path());
        std::fs::write(drive.join("velodyne_points/data/0000000000.bin"), [0u8; 20]).unwrap();
        let r = KittiRawReader::open(&drive).unwrap();
        let e = r.load_frame(0).unwrap_err().to_string();
        assert!(e.contains("0000000000.bin") && e.contains("16-byte"), "{e}");
        std::fs::write(drive.join("image_02/timestamps.txt"), "2011-09-26 13:02:25.9\nnot a time\n").unwrap();
        let e = KittiRawReader::open(&drive).unwrap_err().to_string();
        assert!(e.contains("timestamps.txt:2"), "{e}");
        std::fs::write(drive.parent().unwrap().join("calib_velo_to_cam.txt"), "R: 1 0 0\nT: 0 0 0\n").unwrap();
        let e = KittiRawReader::open(&drive).unwrap_err().to_string();
        assert!(e.contains("calib_velo_to_cam.txt:1") && e.contains("9 numbers"), "{e}");
    }
}
