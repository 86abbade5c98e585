//! Full-trajectory visual-odometry metrics: Umeyama alignment, ATE and RPE
//! (Sturm et al.'s TUM RGB-D benchmark definitions).

use nalgebra::{Matrix3, Matrix4, Vector3};

/// A similarity (or rigid, `scale = 1`) transform `p -> scale * R p + t`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Similarity {
    /// Scale factor.
    pub scale: f64,
    /// Rotation.
    pub rotation: Matrix3<f64>,
    /// Translation.
    pub translation: Vector3<f64>,
}

impl Similarity {
    /// Applies the transform to a point.
    pub fn apply(&self, p: &Vector3<f64>) -> Vector3<f64> {
        self.rotation * p * self.scale + self.translation
    }

    /// Moves a camera pose (camera to world) with the transform: the camera's centre goes
    /// to [`Self::apply`] of it, its orientation is turned by the rotation (a pose has no
    /// scale, so the camera frame keeps its units).
    pub fn apply_to_pose(&self, world_from_cam: &Matrix4<f64>) -> Matrix4<f64> {
        let r = self.rotation * world_from_cam.fixed_view::<3, 3>(0, 0);
        let c = self.apply(&world_from_cam.fixed_view::<3, 1>(0, 3).into_owned());
        let mut m = Matrix4::identity();
        m.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
        m.fixed_view_mut::<3, 1>(0, 3).copy_from(&c);
        m
    }
}

/// Umeyama's least-squares alignment of `src` onto `dst` (Umeyama 1991): the
/// similarity (`with_scale`, sim(3)) or rigid motion (SE(3)) minimising
/// `sum |dst_i - (s R src_i + t)|^2`. Needs at least 3 non-collinear points for a unique
/// rotation; degenerate inputs still give a finite answer.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], with_scale: bool) -> Similarity {
    assert_eq!(src.len(), dst.len(), "umeyama: point counts differ");
    assert!(!src.is_empty(), "umeyama: no points");
    let n = src.len() as f64;
    let mu_s = src.iter().sum::<Vector3<f64>>() / n;
    let mu_d = dst.iter().sum::<Vector3<f64>>() / n;
    let mut cov = Matrix3::zeros();
    let mut var_s = 0.0;
    for (s, d) in src.iter().zip(dst) {
        let (a, b) = (s - mu_s, d - mu_d);
        cov += b * a.transpose();
        var_s += a.norm_squared();
    }
    cov /= n;
    var_s /= n;
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.expect("U"), svd.v_t.expect("V^T"));
    let mut sign = Matrix3::identity();
    if (u.determinant() * v_t.determinant()) < 0.0 {
        sign[(2, 2)] = -1.0;
    }
    let rotation = u * sign * v_t;
    let scale = if with_scale && var_s > 0.0 { (svd.singular_values.component_mul(&sign.diagonal())).sum() / var_s } else { 1.0 };
    let translation = mu_d - rotation * mu_s * scale;
    Similarity { scale, rotation, translation }
}

/// Positions of camera-to-world poses.
pub fn positions(world_from_cam: &[Matrix4<f64>]) -> Vec<Vector3<f64>> {
    world_from_cam.iter().map(|m| Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])).collect()
}

/// Absolute trajectory error: RMSE of the camera positions after aligning the
/// prediction to the ground truth with [`umeyama`] (sim(3) with `with_scale`, for
/// monocular predictions of unknown scale; SE(3) otherwise). Returns the RMSE and the
/// alignment.
pub fn absolute_trajectory_error(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], with_scale: bool) -> (f64, Similarity) {
    let (p, g) = (positions(pred), positions(gt));
    let align = umeyama(&p, &g, with_scale);
    let se: f64 = p.iter().zip(&g).map(|(a, b)| (align.apply(a) - b).norm_squared()).sum();
    ((se / p.len() as f64).sqrt(), align)
}

/// The scores of a whole trajectory against the ground truth ([`score_trajectory`]).
/// Serialised as `eval trajectory --json` prints it: the alignment as its `scale`.
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize)]
pub struct TrajectoryScores {
    /// ATE after alignment, ground-truth units (metres).
    pub ate_rmse: f64,
    /// The alignment of the prediction onto the ground truth (its scale 1 for SE(3)).
    #[serde(rename = "scale", serialize_with = "serialize_scale")]
    pub alignment: Similarity,
    /// RPE translation RMSE at the frame distance, ground-truth units.
    pub rpe_trans_rmse: f64,
    /// RPE mean rotation angle at the frame distance, degrees.
    pub rpe_rot_deg: f64,
    /// Poses scored.
    pub count: usize,
}

/// An alignment written as its scale alone.
fn serialize_scale<S: serde::Serializer>(alignment: &Similarity, s: S) -> std::result::Result<S::Ok, S::Error> {
    s.serialize_f64(alignment.scale)
}

/// ATE ([`absolute_trajectory_error`], sim(3) with `with_scale`) and RPE over `delta`
/// frames ([`relative_pose_error`], the prediction scaled by the alignment's scale) of
/// `pred` against `gt`, paired by index (`world_from_cam`, the same length).
pub fn score_trajectory(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], with_scale: bool, delta: usize) -> TrajectoryScores {
    let (ate_rmse, alignment) = absolute_trajectory_error(pred, gt, with_scale);
    let (rpe_trans_rmse, rpe_rot_deg) = relative_pose_error(pred, gt, delta, alignment.scale);
    TrajectoryScores { ate_rmse, alignment, rpe_trans_rmse, rpe_rot_deg, count: pred.len() }
}

/// `world_from_cam` poses re-expressed with the first camera as the world:
/// `first^-1 * m` for each (the first becomes the identity).
pub fn relative_to_first(world_from_cam: &[Matrix4<f64>]) -> Vec<Matrix4<f64>> {
    let Some(first) = world_from_cam.first() else {
        return Vec::new();
    };
    let first_inv = first.try_inverse().expect("rigid transforms are invertible");
    world_from_cam.iter().map(|m| first_inv * m).collect()
}

/// Pairs each predicted pose with the ground-truth pose nearest in time, where that is
/// within `max_gap_s` seconds (a ground-truth pose may serve several predictions, unlike
/// TUM's one-to-one `associate.py`); unpaired predictions are left out. Returns the paired `(pred, gt)` poses, in the prediction's order.
pub fn pair_by_timestamp(
    pred: &[(f64, Matrix4<f64>)],
    gt: &[(f64, Matrix4<f64>)],
    max_gap_s: f64,
) -> (Vec<Matrix4<f64>>, Vec<Matrix4<f64>>) {
    let (mut pm, mut gm) = (Vec::new(), Vec::new());
    for (t, m) in pred {
        let nearest = gt.iter().min_by(|a, b| (a.0 - t).abs().total_cmp(&(b.0 - t).abs()));
        if let Some(nearest) = nearest.filter(|n| (n.0 - t).abs() <= max_gap_s) {
            pm.push(*m);
            gm.push(nearest.1);
        }
    }
    (pm, gm)
}

/// Relative pose error over a frame distance `delta`: RMSE of the translation (in
/// ground-truth units, the prediction's translations multiplied by `scale`) and mean
/// of the rotation angle (degrees) of `(gt_i^-1 gt_{i+d})^-1 (pred_i^-1 pred_{i+d})`.
pub fn relative_pose_error(pred: &[Matrix4<f64>], gt: &[Matrix4<f64>], delta: usize, scale: f64) -> (f64, f64) {
    assert_eq!(pred.len(), gt.len(), "trajectories differ in length");
    let inv = |m: &Matrix4<f64>| m.try_inverse().expect("rigid transforms are invertible");
    let (mut se, mut rot, mut n) = (0.0, 0.0, 0usize);
    for i in 0..pred.len().saturating_sub(delta) {
        let mut dp = inv(&pred[i]) * pred[i + delta];
        for r in 0..3 {
            dp[(r, 3)] *= scale;
        }
        let dg = inv(&gt[i]) * gt[i + delta];
        let e = inv(&dg) * dp;
        se += Vector3::new(e[(0, 3)], e[(1, 3)], e[(2, 3)]).norm_squared();
        let cos = ((e.fixed_view::<3, 3>(0, 0).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        rot += cos.acos().to_degrees();
        n += 1;
    }
    if n == 0 {
        return (f64::NAN, f64::NAN);
    }
    ((se / n as f64).sqrt(), rot / n as f64)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_vec_to_matrix;

    #[test]
    fn a_similarity_moves_a_pose_as_it_moves_points() {
        let a = Similarity {
            scale: 2.0,
            rotation: pose_vec_to_matrix(&[0.0, 0.0, 0.0, 0.1, -0.2, 0.3]).fixed_view::<3, 3>(0, 0).into_owned(),
            translation: Vector3::new(1.0, -2.0, 0.5),
        };
        let pose = pose_vec_to_matrix(&[0.3, 0.2, -0.1, 0.05, 0.4, -0.2]);
        let moved = a.apply_to_pose(&pose);
        // A point at z = 1 in front of the camera lands where the similarity puts the
        // original point, up to the scale along the viewing ray (the camera keeps units).
        let centre = a.apply(&pose.fixed_view::<3, 1>(0, 3).into_owned());
        assert!((moved.fixed_view::<3, 1>(0, 3) - centre).norm() < 1e-12);
        let ahead = |m: &Matrix4<f64>, z: f64| (m * nalgebra::Vector4::new(0.0, 0.0, z, 1.0)).xyz();
        let expect = a.apply(&ahead(&pose, 1.0));
        assert!((ahead(&moved, 2.0) - expect).norm() < 1e-12, "{} vs {expect}", ahead(&moved, 2.0));
        let r = moved.fixed_view::<3, 3>(0, 0);
        assert!((r.transpose() * r - Matrix3::identity()).norm() < 1e-12, "still a rotation");
    }

    #[test]
    fn poses_pair_with_the_nearest_timestamp_within_the_gap() {
        let at = |x: f64| {
            let mut m = Matrix4::identity();
            m[(0, 3)] = x;
            m
        };
        let gt: Vec<(f64, Matrix4<f64>)> = [0.0, 0.1, 0.2, 0.3].iter().map(|&t| (t, at(10.0 * t))).collect();
        // 0.09 pairs with 0.1 (not 0.0), 0.16 with 0.2, 0.5 with nothing.
        let pred: Vec<(f64, Matrix4<f64>)> = [0.09, 0.16, 0.5].iter().map(|&t| (t, at(-t))).collect();
        let (p, g) = pair_by_timestamp(&pred, &gt, 0.05);
        assert_eq!(p.iter().map(|m| m[(0, 3)]).collect::<Vec<_>>(), vec![-0.09, -0.16]);
        assert_eq!(g.iter().map(|m| m[(0, 3)]).collect::<Vec<_>>(), vec![1.0, 2.0]);
        assert!(pair_by_timestamp(&pred, &[], 0.05).0.is_empty());
    }

    #[test]
    fn a_scaled_and_shifted_trajectory_scores_zero_after_sim3() {
        let gt: Vec<Matrix4<f64>> =
            (0..6).map(|i| pose_vec_to_matrix(&[0.1 * i as f64, 0.02 * i as f64, 0.3, 0.01, 0.02 * i as f64, 0.0])).collect();
        let pred: Vec<Matrix4<f64>> = gt
            .iter()
            .map(|m| {
                let mut p = *m;
                for r in 0..3 {
                    p[(r, 3)] = 0.5 * m[(r, 3)];
                }
                p
            })
            .collect();
        let s = score_trajectory(&pred, &gt, true, 1);
        assert!(s.ate_rmse < 1e-9 && (s.alignment.scale - 2.0).abs() < 1e-9 && s.rpe_trans_rmse < 1e-9 && s.count == 6, "{s:?}");
        assert!(score_trajectory(&pred, &gt, false, 1).ate_rmse > 1e-3, "SE(3) cannot undo the scale");
    }

    fn trajectory() -> Vec<Matrix4<f64>> {
        (0..12)
            .map(|i| {
                let t = i as f64 * 0.3;
                pose_vec_to_matrix(&[t.sin(), 0.1 * t, t, 0.05 * t, 0.3 * t.sin(), 0.02 * t])
            })
            .collect()
    }

    #[test]
    fn umeyama_recovers_a_known_similarity() {
        let src: Vec<Vector3<f64>> = positions(&trajectory());
        let r = crate::geometry::euler_to_rotation(0.3, -0.7, 1.1);
        let truth = Similarity { scale: 2.5, rotation: r, translation: Vector3::new(1.0, -2.0, 0.5) };
        let dst: Vec<_> = src.iter().map(|p| truth.apply(p)).collect();
        let est = umeyama(&src, &dst, true);
        assert!((est.scale - 2.5).abs() < 1e-9);
        assert!((est.rotation - r).norm() < 1e-9);
        assert!((est.translation - truth.translation).norm() < 1e-9);
        // Rigid alignment keeps scale 1.
        assert_eq!(umeyama(&src, &dst, false).scale, 1.0);
    }

    #[test]
    fn a_scaled_rotated_copy_has_zero_ate_and_rpe() {
        let gt = trajectory();
        let world_from_other = pose_vec_to_matrix(&[3.0, 1.0, -2.0, 0.2, 0.4, -0.6]);
        let s = 0.4;
        let pred: Vec<Matrix4<f64>> = gt
            .iter()
            .map(|m| {
                let mut p = world_from_other * m;
                for r in 0..3 {
                    p[(r, 3)] *= s;
                }
                p
            })
            .collect();
        let (ate, align) = absolute_trajectory_error(&pred, &gt, true);
        assert!(ate < 1e-9, "{ate}");
        assert!((align.scale - 1.0 / s).abs() < 1e-9);
        // With SE(3) only, the wrong scale shows.
        assert!(absolute_trajectory_error(&pred, &gt, false).0 > 0.1);
        // Scaling positions about the world origin scales relative translations too.
        let (t, r) = relative_pose_error(&pred, &gt, 1, 1.0 / s);
        assert!(t < 1e-9 && r < 1e-6, "{t} {r}");
    }

    #[test]
    fn rpe_of_a_known_drift() {
        // Prediction moves 1.1 m where the ground truth moves 1 m along z each frame.
        let gt: Vec<Matrix4<f64>> = (0..5).map(|i| pose_vec_to_matrix(&[0.0, 0.0, i as f64, 0.0, 0.0, 0.0])).collect();
        let pred: Vec<Matrix4<f64>> = (0..5).map(|i| pose_vec_to_matrix(&[0.0, 0.0, 1.1 * i as f64, 0.0, 0.0, 0.0])).collect();
        let (t, r) = relative_pose_error(&pred, &gt, 1, 1.0);
        assert!((t - 0.1).abs() < 1e-12 && r.abs() < 1e-9);
        let (t2, _) = relative_pose_error(&pred, &gt, 2, 1.0);
        assert!((t2 - 0.2).abs() < 1e-12);
    }
}
