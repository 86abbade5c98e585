//! How far a camera's motion moves the image, split into the part its turn explains and
//! the part its travel adds: the translation parallax, the only part of the image motion
//! that depends on depth and so the only depth signal view synthesis has.

use nalgebra::{Matrix4, Vector3};

use super::Intrinsics;

/// The image motion of one depth map's pixels under one relative pose, pixels of that
/// depth map.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct MotionSplit {
    /// Per valid pixel: the distance between where its point lands in camera `b` and
    /// where a point at infinity on the same ray would land (the turn alone), pixels.
    pub translation_px: Vec<f64>,
    /// Per valid pixel: how far the turn alone moves it, pixels.
    pub rotation_px: Vec<f64>,
}

/// Splits the image motion of the pixels of `depth_m` (camera `a`, row-major `width x
/// height`, metres along z, 0 = no measurement) under `b_from_a` (metres) into
/// translation parallax and rotation flow, at every `step`-th row and column. Pixels
/// whose point lies behind either camera (or within 1 cm of its centre plane) are
/// left out.
///
/// Panics if `depth_m.len() != width * height` or `step == 0` (programming errors).
pub fn split_image_motion(
    depth_m: &[f32],
    width: usize,
    height: usize,
    k: &Intrinsics,
    b_from_a: &Matrix4<f64>,
    step: usize,
) -> MotionSplit {
    assert_eq!(depth_m.len(), width * height, "depth map size");
    assert!(step > 0, "step must be positive");
    let r = b_from_a.fixed_view::<3, 3>(0, 0).into_owned();
    let t = Vector3::new(b_from_a[(0, 3)], b_from_a[(1, 3)], b_from_a[(2, 3)]);
    let mut out = MotionSplit::default();
    for v in (0..height).step_by(step) {
        for u in (0..width).step_by(step) {
            let z = f64::from(depth_m[v * width + u]);
            if !(z > 0.0 && z.is_finite()) {
                continue;
            }
            let p = Vector3::from(k.backproject_pixel(u as f64, v as f64, z));
            let turned = r * p;
            let moved = turned + t;
            if turned.z < 0.01 || moved.z < 0.01 {
                continue;
            }
            let (ut, vt) = k.project_point(turned.into());
            let (um, vm) = k.project_point(moved.into());
            out.translation_px.push((um - ut).hypot(vm - vt));
            out.rotation_px.push((ut - u as f64).hypot(vt - v as f64));
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_vec_to_matrix;

    #[test]
    fn a_sidestep_moves_a_plane_by_focal_times_baseline_over_depth() {
        // Fronto-parallel plane at 2 m, camera b 0.1 m to the right of a: every point
        // moves 0.1 m left in b's frame, f * 0.1 / 2 = 2.5 pixels, and no turn.
        let (w, h) = (20, 10);
        let k = Intrinsics::new(50.0, 50.0, 9.5, 4.5);
        let depth = vec![2.0f32; w * h];
        let s = split_image_motion(&depth, w, h, &k, &pose_vec_to_matrix(&[-0.1, 0.0, 0.0, 0.0, 0.0, 0.0]), 1);
        assert_eq!(s.translation_px.len(), w * h);
        assert!(s.translation_px.iter().all(|p| (p - 2.5).abs() < 1e-9));
        assert!(s.rotation_px.iter().all(|p| p.abs() < 1e-12));
    }

    #[test]
    fn a_pure_turn_has_no_parallax_and_moves_the_centre_by_focal_times_tan() {
        let (w, h) = (21, 11);
        let k = Intrinsics::new(40.0, 40.0, 10.0, 5.0);
        let mut depth = vec![3.0f32; w * h];
        depth[0] = 0.0; // a hole is skipped
        let yaw = 0.05f64;
        let s = split_image_motion(&depth, w, h, &k, &pose_vec_to_matrix(&[0.0, 0.0, 0.0, 0.0, yaw, 0.0]), 1);
        assert_eq!(s.translation_px.len(), w * h - 1);
        assert!(s.translation_px.iter().all(|p| p.abs() < 1e-9));
        // The principal point (row 5, column 10; index 5 * 21 + 10 minus the hole).
        let centre = 5 * w + 10 - 1;
        assert!((s.rotation_px[centre] - 40.0 * yaw.tan()).abs() < 1e-9, "{}", s.rotation_px[centre]);
    }

    #[test]
    fn parallax_falls_with_depth_and_points_behind_are_left_out() {
        let (w, h) = (4, 1);
        let k = Intrinsics::new(10.0, 10.0, 1.5, 0.0);
        let depth = [1.0f32, 2.0, 4.0, 0.5];
        // Camera b 0.6 m ahead: the 0.5 m point is behind it.
        let ahead = split_image_motion(&depth, w, h, &k, &pose_vec_to_matrix(&[0.0, 0.0, -0.6, 0.0, 0.0, 0.0]), 1);
        assert_eq!(ahead.translation_px.len(), 3);
        let side = split_image_motion(&depth, w, h, &k, &pose_vec_to_matrix(&[0.2, 0.0, 0.0, 0.0, 0.0, 0.0]), 1);
        assert!((side.translation_px[0] - 2.0).abs() < 1e-9 && (side.translation_px[1] - 1.0).abs() < 1e-9);
        assert!((side.translation_px[2] - 0.5).abs() < 1e-9 && (side.translation_px[3] - 4.0).abs() < 1e-9);
    }
}
