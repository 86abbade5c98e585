//! Pose vectors `[tx, ty, tz, rx, ry, rz]` and rigid 4x4 transforms.
//!
//! The rotation of a pose vector is `R = Rx(rx) * Ry(ry) * Rz(rz)` (radians) with the
//! right-handed elementary rotations, e.g. `Rz = [[c,-s,0],[s,c,0],[0,0,1]]`
//! (SPEC "Networks", GeoNet). A pose vector predicted by PoseNet is `src_from_ref`.

use std::f64::consts::PI;

use burn::tensor::Tensor;
use nalgebra::{Matrix3, Matrix4, Vector3};

/// The rotation `Rx(rx) Ry(ry) Rz(rz)` (radians).
pub fn euler_to_rotation(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let (sx, cx) = rx.sin_cos();
    let (sy, cy) = ry.sin_cos();
    let (sz, cz) = rz.sin_cos();
    let rot_x = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let rot_y = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let rot_z = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    rot_x * rot_y * rot_z
}

/// Euler angles `(rx, ry, rz)` with `R = Rx Ry Rz`, `ry` in [-pi/2, pi/2].
///
/// At gimbal lock (|ry| = pi/2) only `rx + rz` (or `rx - rz`) is determined; `rz` is
/// then reported as 0.
pub fn rotation_to_euler(r: &Matrix3<f64>) -> (f64, f64, f64) {
    // R[0,2] = sin(ry); R[1,2] = -sin(rx) cos(ry); R[2,2] = cos(rx) cos(ry);
    // R[0,1] = -cos(ry) sin(rz); R[0,0] = cos(ry) cos(rz).
    let sy = r[(0, 2)].clamp(-1.0, 1.0);
    let ry = sy.asin();
    if sy.abs() < 1.0 - 1e-12 {
        let rx = (-r[(1, 2)]).atan2(r[(2, 2)]);
        let rz = (-r[(0, 1)]).atan2(r[(0, 0)]);
        (rx, ry, rz)
    } else {
        // cos(ry) = 0: R[1,0] = sin(rx + sign*rz) ..., take rz = 0, then
        // R = Rx Ry gives R[1,0] = sx*sy, R[1,1] = cx.
        let rx = (r[(2, 1)]).atan2(r[(1, 1)]);
        (rx, ry, 0.0)
    }
}

/// The 4x4 rigid transform of a pose vector `[tx, ty, tz, rx, ry, rz]`
/// (metres, radians): `[[R, t], [0, 1]]`. Angles are clamped to [-pi, pi] first, as in
/// [`pose_vec_to_transform`] (GeoNet).
pub fn pose_vec_to_matrix(pose: &[f64; 6]) -> Matrix4<f64> {
    let a = |v: f64| v.clamp(-PI, PI);
    let r = euler_to_rotation(a(pose[3]), a(pose[4]), a(pose[5]));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(pose[0], pose[1], pose[2]));
    m
}

/// The pose vector of a rigid 4x4 transform (inverse of [`pose_vec_to_matrix`]).
pub fn matrix_to_pose_vec(m: &Matrix4<f64>) -> [f64; 6] {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let (rx, ry, rz) = rotation_to_euler(&r);
    [m[(0, 3)], m[(1, 3)], m[(2, 3)], rx, ry, rz]
}

/// Batched pose vectors to 4x4 transforms, differentiable in every component.
///
/// Euler angles are clamped to [-pi, pi] first (GeoNet).
///
/// # Shapes
/// - `pose`: `[batch, 6]`, `[tx, ty, tz, rx, ry, rz]` in metres and radians
/// - output: `[batch, 4, 4]`
pub fn pose_vec_to_transform(pose: Tensor<2>) -> Tensor<3> {
    let [batch, six] = pose.dims();
    assert_eq!(six, 6, "pose vectors must have 6 components, got {six}");
    let col = |i: usize| pose.clone().slice([0..batch, i..i + 1]);
    let (tx, ty, tz) = (col(0), col(1), col(2));
    let angle = |i: usize| col(i).clamp(-PI, PI);
    let (rx, ry, rz) = (angle(3), angle(4), angle(5));
    let (sx, cx) = (rx.clone().sin(), rx.cos());
    let (sy, cy) = (ry.clone().sin(), ry.cos());
    let (sz, cz) = (rz.clone().sin(), rz.cos());
    let zero = tx.zeros_like();
    let one = tx.ones_like();
    // R = Rx Ry Rz expanded (see euler_to_rotation).
    let r00 = cy.clone() * cz.clone();
    let r01 = -(cy.clone() * sz.clone());
    let r02 = sy.clone();
    let r10 = cx.clone() * sz.clone() + sx.clone() * sy.clone() * cz.clone();
    let r11 = cx.clone() * cz.clone() - sx.clone() * sy.clone() * sz.clone();
    let r12 = -(sx.clone() * cy.clone());
    let r20 = sx.clone() * sz.clone() - cx.clone() * sy.clone() * cz.clone();
    let r21 = sx * cz + cx.clone() * sy * sz;
    let r22 = cx * cy;
    let rows = vec![
        Tensor::cat(vec![r00, r01, r02, tx], 1),
        Tensor::cat(vec![r10, r11, r12, ty], 1),
        Tensor::cat(vec![r20, r21, r22, tz], 1),
        Tensor::cat(vec![zero.clone(), zero.clone(), zero, one], 1),
    ];
    Tensor::stack(rows, 1)
}

/// Inverts batched rigid transforms: `[[R, t],[0,1]]^-1 = [[R^T, -R^T t],[0,1]]`.
///
/// # Shapes
/// - `b_from_a`: `[batch, 4, 4]`, rigid
/// - output: `a_from_b`, `[batch, 4, 4]`
pub fn invert_transform(b_from_a: Tensor<3>) -> Tensor<3> {
    let [batch, _, _] = b_from_a.dims();
    let rot = b_from_a.clone().slice([0..batch, 0..3, 0..3]);
    let trans = b_from_a.clone().slice([0..batch, 0..3, 3..4]);
    let rot_t = rot.swap_dims(1, 2);
    let trans_inv = -rot_t.clone().matmul(trans);
    let bottom = b_from_a.slice([0..batch, 3..4, 0..4]);
    Tensor::cat(vec![Tensor::cat(vec![rot_t, trans_inv], 2), bottom], 1)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::test_util::{assert_close_slices, cpu, tensor_2d, to_vec};

    const POSES: [[f64; 6]; 4] = [
        [0.0, 0.0, 0.0, 0.0, 0.0, 0.0],
        [0.1, -0.2, 0.3, 0.05, -0.1, 0.2],
        [-1.0, 2.0, 0.5, 1.2, 0.7, -2.5],
        [0.0, 0.3, -0.1, -2.9, -1.3, 3.0],
    ];

    #[test]
    fn euler_angles_and_axis_angle_agree_at_small_turns() {
        // Issue 38 asks whether GeoNet's Euler angles against an axis-angle vector could
        // be why PoseNet misreads turns. Both read a vector v as a rotation whose
        // derivative at zero is the identity; they differ at second order, by at most
        // 0.14 degree for components within 3 degrees (about 0.14 = |v|^2 / 2 terms), and
        // by a median 0.025 degree at the 7-Scenes recipe's neighbour turns (median 2.5
        // degrees): far below PoseNet's 1.8-degree errors.
        let mut largest: f64 = 0.0;
        let grid: Vec<f64> = (-6..=6).map(|k| (k as f64 * 0.5).to_radians()).collect();
        for &a in &grid {
            for &b in &grid {
                for &c in &grid {
                    let euler = euler_to_rotation(a, b, c);
                    let axis_angle = nalgebra::Rotation3::new(Vector3::new(a, b, c)).into_inner();
                    let between = nalgebra::Rotation3::from_matrix_unchecked(axis_angle.transpose() * euler).angle();
                    largest = largest.max(between.to_degrees());
                }
            }
        }
        assert!((0.10..0.15).contains(&largest), "largest difference {largest} degrees");
        // One axis at a time the two are the same rotation.
        let one = euler_to_rotation(0.0, 0.05, 0.0);
        assert!((one - nalgebra::Rotation3::new(Vector3::new(0.0, 0.05, 0.0)).into_inner()).norm() < 1e-12);
    }

    #[test]
    fn elementary_rotations_are_right_handed() {
        // Rz(90 deg) maps the x axis to the y axis.
        let r = euler_to_rotation(0.0, 0.0, PI / 2.0);
        let v = r * Vector3::new(1.0, 0.0, 0.0);
        assert!((v - Vector3::new(0.0, 1.0, 0.0)).norm() < 1e-12);
        // Rx(90 deg) maps y to z; Ry(90 deg) maps z to x.
        let v = euler_to_rotation(PI / 2.0, 0.0, 0.0) * Vector3::new(0.0, 1.0, 0.0);
        assert!((v - Vector3::new(0.0, 0.0, 1.0)).norm() < 1e-12);
        let v = euler_to_rotation(0.0, PI / 2.0, 0.0) * Vector3::new(0.0, 0.0, 1.0);
        assert!((v - Vector3::new(1.0, 0.0, 0.0)).norm() < 1e-12);
        // The order is Rx * Ry * Rz.
        let r = euler_to_rotation(0.3, 0.2, 0.1);
        let expect = euler_to_rotation(0.3, 0.0, 0.0) * euler_to_rotation(0.0, 0.2, 0.0) * euler_to_rotation(0.0, 0.0, 0.1);
        assert!((r - expect).norm() < 1e-12);
    }

    #[test]
    fn pose_matrix_pose_round_trip() {
        for p in POSES {
            let q = matrix_to_pose_vec(&pose_vec_to_matrix(&p));
            for (a, b) in p.iter().zip(q.iter()) {
                assert!((a - b).abs() < 1e-10, "{p:?} -> {q:?}");
            }
        }
        // Gimbal lock: the matrix still round-trips even though the angles are not unique.
        let p = [0.1, 0.2, 0.3, 0.4, PI / 2.0, 0.0];
        let m = pose_vec_to_matrix(&p);
        let m2 = pose_vec_to_matrix(&matrix_to_pose_vec(&m));
        assert!((m - m2).norm() < 1e-9);
    }

    #[test]
    fn tensor_transform_matches_host_and_inverts() {
        let dev = cpu();
        let flat: Vec<f64> = POSES.iter().flatten().copied().collect();
        let t = pose_vec_to_transform(tensor_2d(&flat, [4, 6], &dev));
        let got = to_vec(t.clone());
        let expect: Vec<f64> = POSES.iter().flat_map(|p| pose_vec_to_matrix(p).transpose().as_slice().to_vec()).collect();
        assert_close_slices(&got, &expect, 1e-12);
        let ident = to_vec(invert_transform(t.clone()).matmul(t));
        let eye: Vec<f64> = (0..4).flat_map(|_| Matrix4::<f64>::identity().as_slice().to_vec()).collect();
        assert_close_slices(&ident, &eye, 1e-12);
    }
}
