//! Snippet pose error (SfMLearner's ATE on N-frame snippets).

use nalgebra::{Matrix4, Vector3};

/// Camera positions of a snippet's frames in the first frame's coordinates from the
/// predicted `src_from_ref` of each neighbour (SPEC "Evaluation"): the position of
/// frame p is the translation of `T_{r->0} T_{r->p}^-1`.
///
/// `src_from_ref` holds the N-1 neighbours in snippet order without the reference.
pub fn snippet_positions_from_pred(src_from_ref: &[Matrix4<f64>]) -> Vec<Vector3<f64>> {
    let n = src_from_ref.len() + 1;
    let r = n / 2;
    let mut all: Vec<Matrix4<f64>> = src_from_ref.to_vec();
    all.insert(r, Matrix4::identity());
    let first_from_ref = all[0];
    all.iter()
        .map(|p_from_ref| {
            let ref_from_p = p_from_ref.try_inverse().expect("rigid transforms are invertible");
            let m = first_from_ref * ref_from_p;
            Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
        })
        .collect()
}

/// Camera positions of a snippet's frames in the first frame's coordinates from
/// ground-truth camera-to-world poses.
pub fn snippet_positions_from_gt(world_from_cam: &[Matrix4<f64>]) -> Vec<Vector3<f64>> {
    let first_from_world = world_from_cam[0].try_inverse().expect("rigid transforms are invertible");
    world_from_cam
        .iter()
        .map(|w| {
            let m = first_from_world * w;
            Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
        })
        .collect()
}

/// SfMLearner's snippet ATE: positions relative to the first frame, the prediction
/// scaled by `sum(gt . pred) / sum(pred . pred)`, `sqrt(sum |s pred - gt|^2) / n`.
pub fn snippet_ate(pred: &[Vector3<f64>], gt: &[Vector3<f64>]) -> f64 {
    assert_eq!(pred.len(), gt.len(), "prediction and ground truth have different lengths");
    let origin_p = pred[0];
    let origin_g = gt[0];
    let p: Vec<Vector3<f64>> = pred.iter().map(|v| v - origin_p).collect();
    let g: Vec<Vector3<f64>> = gt.iter().map(|v| v - origin_g).collect();
    let pp: f64 = p.iter().map(|v| v.dot(v)).sum();
    let gp: f64 = p.iter().zip(&g).map(|(a, b)| a.dot(b)).sum();
    let s = if pp > 0.0 { gp / pp } else { 0.0 };
    let se: f64 = p.iter().zip(&g).map(|(a, b)| (a * s - b).norm_squared()).sum();
    se.sqrt() / p.len() as f64
}

/// Mean relative rotation error of a snippet, degrees: the angle of `R_pred^T R_gt` for
/// each neighbour's `src_from_ref`, averaged over the neighbours (the "RE" that Bian et
/// al. 2020 report beside the ATE for hand-held indoor video). The ATE scores only
/// translations; a PoseNet can place the cameras well and still turn them wrongly.
pub fn snippet_rotation_error_deg(pred_src_from_ref: &[Matrix4<f64>], gt_src_from_ref: &[Matrix4<f64>]) -> f64 {
    assert_eq!(pred_src_from_ref.len(), gt_src_from_ref.len(), "prediction and ground truth have different lengths");
    let angle = |p: &Matrix4<f64>, g: &Matrix4<f64>| {
        let rel = p.fixed_view::<3, 3>(0, 0).transpose() * g.fixed_view::<3, 3>(0, 0);
        ((rel.trace() - 1.0) / 2.0).clamp(-1.0, 1.0).acos().to_degrees()
    };
    let n = pred_src_from_ref.len().max(1) as f64;
    pred_src_from_ref.iter().zip(gt_src_from_ref).map(|(p, g)| angle(p, g)).sum::<f64>() / n
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::pose_vec_to_matrix;

    /// A neighbour turned 2 degrees about y where the truth turned 5 about y, another
    /// exact: RE = (3 + 0) / 2 degrees; zero motion against the same truth: (5 + 1) / 2.
    #[test]
    fn rotation_error_is_the_mean_angle_between_rotations() {
        let turn =
            |deg: f64| Matrix4::from_scaled_axis(Vector3::new(0.0, deg.to_radians(), 0.0)).append_translation(&Vector3::new(0.1, 0.0, 0.0));
        let gt = [turn(5.0), turn(-1.0)];
        let pred = [turn(2.0), turn(-1.0)];
        assert!((snippet_rotation_error_deg(&pred, &gt) - 1.5).abs() < 1e-9);
        let still = [Matrix4::identity(); 2];
        assert!((snippet_rotation_error_deg(&still, &gt) - 3.0).abs() < 1e-9);
    }

    #[test]
    fn a_scaled_copy_has_zero_ate() {
        let gt = [Vector3::new(0.0, 0.0, 0.0), Vector3::new(0.1, 0.0, 0.2), Vector3::new(0.3, -0.1, 0.5)];
        let pred: Vec<_> = gt.iter().map(|v| v * 0.25 + Vector3::new(1.0, 2.0, 3.0)).collect();
        assert!(snippet_ate(&pred, &gt) < 1e-12);
        // A known answer: pred all zero -> s = 0, ATE = sqrt(sum |gt - gt0|^2) / n.
        let zero = vec![Vector3::zeros(); 3];
        let expect = ((0.01 + 0.04) + (0.09 + 0.01 + 0.25f64)).sqrt() / 3.0;
        assert!((snippet_ate(&zero, &gt) - expect).abs() < 1e-12);
    }

    #[test]
    fn predicted_and_true_positions_agree_for_exact_poses() {
        // Cameras moving along a curve: world_from_cam of 5 frames.
        let world_from_cam: Vec<Matrix4<f64>> = (0..5)
            .map(|i| pose_vec_to_matrix(&[0.1 * i as f64, 0.02 * i as f64, 0.3 * i as f64, 0.01 * i as f64, 0.05 * i as f64, 0.0]))
            .collect();
        let r = 2;
        let src_from_ref: Vec<Matrix4<f64>> =
            (0..5).filter(|&i| i != r).map(|i| world_from_cam[i].try_inverse().unwrap() * world_from_cam[r]).collect();
        let p = snippet_positions_from_pred(&src_from_ref);
        let g = snippet_positions_from_gt(&world_from_cam);
        for (a, b) in p.iter().zip(&g) {
            assert!((a - b).norm() < 1e-12);
        }
        assert!(snippet_ate(&p, &g) < 1e-12);
    }
}
