//! MobileRGBD calibration: a TOML file (every section optional, the Kinect v2 defaults
//! filled in; a section that is given lists all its keys) and the `calib_cam.txt` of the authors' extracted-PNG layout.
//!
//! ```toml
//! # calibration.toml (every section optional; these are the defaults)
//! [colour]                 # the colour camera of video.raw, pixels
//! fx = 1061.12
//! fy = 1059.26
//! cx = 927.55
//! cy = 538.58
//! width = 1920
//! height = 1080
//! [depth]                  # the depth (IR) camera of depth.raw, pixels
//! fx = 365.456
//! fy = 365.456
//! cx = 254.878
//! cy = 205.395
//! width = 512
//! height = 424
//! [colour_from_depth]      # depth camera frame -> colour camera frame
//! rotation = [1, 0, 0, 0, 1, 0, 0, 0, 1]   # 3x3, row-major
//! translation_m = [0.052, 0.0, 0.0]
//! [robot_from_camera]      # colour camera frame -> robot base (x forward, y left, z up)
//! rotation = [0, 0, 1, -1, 0, 0, 0, -1, 0]  # camera z forward, x right, y down
//! translation_m = [0.0, 0.0, 0.0]
//! [timing]
//! pair_tolerance_s = 0.033  # colour and depth frames further apart stay unpaired
//! pose_tolerance_s = 0.5    # no pose where the localisation has a larger gap
//! ```
//!
//! The depth intrinsics and the 52 mm colour-depth baseline are typical Kinect v2
//! factory values (libfreenect2's `shift_m`); calibrate your own device for accurate
//! registration.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4};
use serde::Deserialize;

use crate::error::{Error, Result};
use crate::geometry::Intrinsics;

/// A pinhole camera with its image size.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct CameraCalibration {
    /// Focal length along x, pixels.
    pub fx: f64,
    /// Focal length along y, pixels.
    pub fy: f64,
    /// Principal point x (column), pixels.
    pub cx: f64,
    /// Principal point y (row), pixels.
    pub cy: f64,
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
}

impl CameraCalibration {
    /// The intrinsics.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics::new(self.fx, self.fy, self.cx, self.cy)
    }
}

/// A rigid transform `dst_from_src`: rotation (3x3 row-major) and translation (metres).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct RigidCalibration {
    /// Rotation, 3x3 row-major; must be orthonormal with determinant 1.
    pub rotation: [f64; 9],
    /// Translation, metres.
    pub translation_m: [f64; 3],
}

impl RigidCalibration {
    /// The 4x4 matrix.
    pub fn matrix(&self) -> Matrix4<f64> {
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&Matrix3::from_row_slice(&self.rotation));
        for i in 0..3 {
            m[(i, 3)] = self.translation_m[i];
        }
        m
    }
}

/// Pairing tolerances.
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct TimingCalibration {
    /// Colour and depth frames are paired by nearest timestamp within this, seconds.
    pub pair_tolerance_s: f64,
    /// Poses are interpolated between localisation samples at most this far apart, s.
    pub pose_tolerance_s: f64,
}

/// The calibration of a MobileRGBD recording (see the module docs for the file).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(default, deny_unknown_fields)]
pub struct MobileRgbdCalibration {
    /// The colour camera.
    pub colour: CameraCalibration,
    /// The depth camera.
    pub depth: CameraCalibration,
    /// Depth camera frame to colour camera frame.
    pub colour_from_depth: RigidCalibration,
    /// Colour camera frame to the robot base frame (x forward, y left, z up), the
    /// mounting that turns the robot's planar localisation into camera poses.
    pub robot_from_camera: RigidCalibration,
    /// Pairing tolerances.
    pub timing: TimingCalibration,
}

impl Default for MobileRgbdCalibration {
    fn default() -> Self {
        Self {
            colour: CameraCalibration { fx: 1061.12, fy: 1059.26, cx: 927.55, cy: 538.58, width: 1920, height: 1080 },
            depth: CameraCalibration { fx: 365.456, fy: 365.456, cx: 254.878, cy: 205.395, width: 512, height: 424 },
            colour_from_depth: RigidCalibration {
                rotation: [1.0, 0.0, 0.0, 0.0, 1.0, 0.0, 0.0, 0.0, 1.0],
                translation_m: [0.052, 0.0, 0.0],
            },
            robot_from_camera: RigidCalibration { rotation: [0.0, 0.0, 1.0, -1.0, 0.0, 0.0, 0.0, -1.0, 0.0], translation_m: [0.0; 3] },
            timing: TimingCalibration { pair_tolerance_s: 0.033, pose_tolerance_s: 0.5 },
        }
    }
}

impl MobileRgbdCalibration {
    /// Reads a calibration TOML (keys absent from it keep their defaults); errors name
    /// the file, the line and the key.
    pub fn read(path: &Path) -> Result<Self> {
        let text = std::fs::read_to_string(path).map_err(|e| Error::io(path, e))?;
        let c: Self = toml::from_str(&text).map_err(|e: toml::de::Error| {
            let line = e.span().map(|s| text[..s.start].matches('\n').count() + 1);
            match line {
                Some(l) => Error::format_at(path, l, e.message().to_string()),
                None => Error::format(path, e.message().to_string()),
            }
        })?;
        c.validate().map_err(|(key, msg)| Error::format(path, format!("{key}: {msg}")))?;
        Ok(c)
    }

    fn validate(&self) -> std::result::Result<(), (&'static str, String)> {
        for (key, cam) in [("colour", &self.colour), ("depth", &self.depth)] {
            if !(cam.fx > 0.0 && cam.fy > 0.0 && cam.cx.is_finite() && cam.cy.is_finite()) {
                return Err((key, format!("focal lengths must be positive and the principal point finite, found {cam:?}")));
            }
            if cam.width == 0 || cam.height == 0 {
                return Err((key, "width and height must be positive".into()));
            }
        }
        if !self.colour.width.is_multiple_of(2) {
            return Err(("colour.width", format!("YUY2 frames need an even width, found {}", self.colour.width)));
        }
        for (key, t) in [("colour_from_depth", &self.colour_from_depth), ("robot_from_camera", &self.robot_from_camera)] {
            let r = Matrix3::from_row_slice(&t.rotation);
            let err = (r.transpose() * r - Matrix3::identity()).abs().max();
            if err > 1e-3 || (r.determinant() - 1.0).abs() > 1e-3 || t.translation_m.iter().any(|v| !v.is_finite()) {
                return Err((key, format!("rotation must be orthonormal with determinant 1 and the translation finite, found {t:?}")));
            }
        }
        if !(self.timing.pair_tolerance_s >= 0.0 && self.timing.pose_tolerance_s >= 0.0) {
            return Err(("timing", "tolerances must be non-negative".into()));
        }
        Ok(())
    }
}

/// Reads the `P_rect:` line of a `calib_cam.txt` (12 numbers, a 3x4 row-major
/// projection; other lines are ignored) as intrinsics. Errors name the file and line.
pub fn read_p_rect(path: &Path) -> Result<Intrinsics> {
    let (line, v) = crate::data::reader::keyed_numbers(path, "P_rect", 12)?;
    if !(v[0] > 0.0 && v[5] > 0.0) {
        return Err(Error::format_at(path, line, format!("P_rect's focal lengths must be positive, found fx={} fy={}", v[0], v[5])));
    }
    Ok(Intrinsics::new(v[0], v[5], v[2], v[6]))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn defaults_are_the_kinect_v2_values_and_keys_override_them() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calibration.toml");
        std::fs::write(&p, "[depth]\nfx = 360\nfy = 361\ncx = 250\ncy = 200\nwidth = 512\nheight = 424\n").unwrap();
        let c = MobileRgbdCalibration::read(&p).unwrap();
        assert_eq!(c.colour.intrinsics(), Intrinsics::new(1061.12, 1059.26, 927.55, 538.58));
        assert_eq!(c.depth.fx, 360.0);
        // robot_from_camera maps the camera's forward axis (z) to the robot's x.
        let m = c.robot_from_camera.matrix();
        assert_eq!(m.fixed_view::<3, 1>(0, 2).into_owned(), nalgebra::Vector3::new(1.0, 0.0, 0.0));
    }

    #[test]
    fn bad_calibration_files_name_line_and_key() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calibration.toml");
        std::fs::write(&p, "[colour]\nfx = 1000\nfy = \"wide\"\n").unwrap();
        let e = MobileRgbdCalibration::read(&p).unwrap_err().to_string();
        assert!(e.starts_with(&format!("{}:", p.display())) && e.contains(":3:"), "{e}");
        std::fs::write(&p, "[colour_from_depth]\nrotation = [1, 0, 0, 0, 1, 0, 0, 0, 2]\ntranslation_m = [0, 0, 0]\n").unwrap();
        let e = MobileRgbdCalibration::read(&p).unwrap_err().to_string();
        assert!(e.contains("colour_from_depth") && e.contains("orthonormal"), "{e}");
        std::fs::write(&p, "[timing]\npair_tolerance = 0.1\npose_tolerance_s = 1\n").unwrap();
        let e = MobileRgbdCalibration::read(&p).unwrap_err().to_string();
        assert!(e.contains("pair_tolerance"), "{e}");
    }

    #[test]
    fn p_rect_lines_parse_and_errors_name_the_line() {
        let dir = tempfile::tempdir().unwrap();
        let p = dir.path().join("calib_cam.txt");
        std::fs::write(&p, "# extracted\nP_rect: 141.5 0 128 0 0 141.2 72 0 0 0 1 0\n").unwrap();
        assert_eq!(read_p_rect(&p).unwrap(), Intrinsics::new(141.5, 141.2, 128.0, 72.0));
        std::fs::write(&p, "# extracted\nP_rect: 141.5 0 128 0 0 141.2 72\n").unwrap();
        let e = read_p_rect(&p).unwrap_err().to_string();
        assert!(e.contains("calib_cam.txt:2") && e.contains("found 7"), "{e}");
        std::fs::write(&p, "P_rect: 141.5 0 x 0 0 141.2 72 0 0 0 1 0\n").unwrap();
        assert!(read_p_rect(&p).unwrap_err().to_string().contains("calib_cam.txt:1"));
        std::fs::write(&p, "K: 1 0 0\n").unwrap();
        assert!(read_p_rect(&p).unwrap_err().to_string().contains("no \"P_rect:\" line"));
    }
}
