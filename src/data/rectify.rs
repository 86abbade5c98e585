//! Weak rectification of training snippets (Bian et al. 2020): every neighbour frame
//! turned to its reference frame's orientation before the networks see it
//! ([`crate::geometry::rotate_image`]), so that PoseNet has mostly translation left to
//! explain and the photometric loss sees translation parallax, the depth signal, rather
//! than a hand-held camera's turns.

use nalgebra::{Matrix3, Matrix4};

use crate::error::{Error, Result};
use crate::geometry::{Intrinsics, RotationFit, estimate_rotation, grey, rotate_depth, rotate_image};

/// Where the rotation that rectifies a neighbour comes from.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "lowercase")]
pub enum Rectification {
    /// No rectification (the paper, GeoNet).
    #[default]
    Off,
    /// The recording's poses (a snippet without poses is an error): the neighbours'
    /// turns removed exactly, a form of pose supervision.
    Recorded,
    /// A direct rotation-only alignment of each neighbour with its reference
    /// ([`crate::geometry::estimate_rotation`]): needs nothing but the images, as Bian et
    /// al.'s feature-based estimate.
    Estimated,
}

impl Rectification {
    /// The config spelling (`off`, `recorded`, `estimated`).
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Off => "off",
            Self::Recorded => "recorded",
            Self::Estimated => "estimated",
        }
    }
}

/// The rotation `src_from_ref` of each frame of a snippet (the reference, in the middle,
/// gets the identity), from the recorded `world_from_cam` poses or estimated from the
/// planar RGB `frames` (`n x 3 x h x w`). `what` names the snippet for errors.
pub fn snippet_rotations(
    mode: Rectification,
    frames: &[f32],
    n: usize,
    (h, w): (usize, usize),
    k: &Intrinsics,
    poses: Option<&[Matrix4<f64>]>,
    what: &str,
) -> Result<Vec<Matrix3<f64>>> {
    let reference = n / 2;
    let rotation = |m: &Matrix4<f64>| -> Matrix3<f64> { m.fixed_view::<3, 3>(0, 0).into_owned() };
    match mode {
        Rectification::Off => Ok(vec![Matrix3::identity(); n]),
        Rectification::Recorded => {
            let poses = poses.ok_or_else(|| {
                Error::invalid(
                    "rectify",
                    format!("\"recorded\" needs the recording's poses and snippet {what} has none; use \"estimated\""),
                )
            })?;
            let world_from_ref = rotation(&poses[reference]);
            Ok(poses.iter().map(|p| rotation(p).transpose() * world_from_ref).collect())
        }
        Rectification::Estimated => {
            let plane = 3 * h * w;
            let greys: Vec<Vec<f32>> = frames.chunks(plane).map(|f| grey(f, w, h)).collect();
            let fit = RotationFit::default();
            Ok((0..n)
                .map(|i| if i == reference { Matrix3::identity() } else { estimate_rotation(&greys[reference], &greys[i], w, h, k, &fit) })
                .collect())
        }
    }
}

/// Turns every neighbour of a snippet to the reference's orientation in place: frames
/// (planar RGB), depth maps (metres) and poses (`world_from_cam`: each neighbour keeps
/// its centre and takes the reference's rotation). `src_from_ref[i]` is frame `i`'s
/// rotation from [`snippet_rotations`].
pub fn rectify_snippet(
    frames: &mut [f32],
    depth_m: Option<&mut [f32]>,
    poses: Option<&mut [Matrix4<f64>]>,
    (h, w): (usize, usize),
    k: &Intrinsics,
    src_from_ref: &[Matrix3<f64>],
) {
    let n = src_from_ref.len();
    let reference = n / 2;
    for (i, frame) in frames.chunks_mut(3 * h * w).enumerate() {
        if i != reference {
            frame.copy_from_slice(&rotate_image(frame, 3, w, h, k, &src_from_ref[i]));
        }
    }
    if let Some(depth) = depth_m {
        for (i, map) in depth.chunks_mut(h * w).enumerate() {
            if i != reference {
                map.copy_from_slice(&rotate_depth(map, w, h, k, &src_from_ref[i]));
            }
        }
    }
    if let Some(poses) = poses {
        // world_from_rect = world_from_src * src_from_rect, with src_from_rect the
        // rotation src_from_ref (the rectified camera has the reference's orientation).
        for (pose, turn) in poses.iter_mut().zip(src_from_ref) {
            *pose *= turn.to_homogeneous();
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::euler_to_rotation;

    #[test]
    fn recorded_rotations_rectify_poses_to_the_reference_orientation() {
        let pose = |rx: f64, ry: f64, t: [f64; 3]| {
            let mut m = Matrix4::identity();
            m.fixed_view_mut::<3, 3>(0, 0).copy_from(&euler_to_rotation(rx, ry, 0.0));
            m[(0, 3)] = t[0];
            m[(1, 3)] = t[1];
            m[(2, 3)] = t[2];
            m
        };
        let mut poses = vec![pose(0.05, -0.1, [0.0, 0.0, -0.2]), pose(0.01, 0.02, [0.1, 0.0, 0.0]), pose(-0.03, 0.08, [0.2, 0.05, 0.3])];
        let (h, w) = (6, 8);
        let k = Intrinsics::from_hfov(w, h, 60.0);
        let mut frames = vec![0.5f32; 3 * 3 * h * w];
        let rotations = snippet_rotations(Rectification::Recorded, &frames, 3, (h, w), &k, Some(&poses), "a").unwrap();
        let centres: Vec<_> = poses.iter().map(|p| p.fixed_view::<3, 1>(0, 3).into_owned()).collect();
        rectify_snippet(&mut frames, None, Some(&mut poses), (h, w), &k, &rotations);
        for (p, c) in poses.iter().zip(&centres) {
            let r = p.fixed_view::<3, 3>(0, 0).into_owned();
            assert!((r - euler_to_rotation(0.01, 0.02, 0.0)).norm() < 1e-12, "{r}");
            assert!((p.fixed_view::<3, 1>(0, 3).into_owned() - c).norm() < 1e-12);
        }
        // A flat image stays flat.
        assert!(frames.iter().all(|&v| (v - 0.5).abs() < 1e-6));
        let e = snippet_rotations(Rectification::Recorded, &frames, 3, (h, w), &k, None, "seq 000001").unwrap_err().to_string();
        assert!(e.contains("rectify") && e.contains("seq 000001") && e.contains("estimated"), "{e}");
    }
}
