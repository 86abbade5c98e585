//! Direct (photometric) 6-DoF alignment of two frames through the reference depth: the
//! relative pose `src_from_ref` that makes the source image, sampled where each
//! reference pixel's 3D point projects, look like the reference image.
//!
//! This is the search that PoseNet's training is meant to learn: the same view
//! synthesis (`I_s(K (R D(p) K^-1 p + t))`, SPEC "Geometry"), optimised directly over
//! the 6 pose parameters of one pair instead of through a network. It serves as a
//! diagnostic (how close the photometric optimum lies to the recorded motion, with no
//! network in the way: `indoor-geonet diagnose pose-search`) and as PoseNet's
//! refinement and teacher (`model.pose_refine_iterations`, docs/training.md). Coarse to
//! fine over a 2x pyramid, Levenberg-Marquardt on a Huber cost of the images normalised
//! to zero mean and unit variance, with an affine brightness change (gain and offset)
//! estimated jointly: each image's own normalisation differs where the two views see
//! different parts of the scene, and an exposure change is affine too. The pose is
//! updated on the left, `T <- exp(xi) T`. Written here because no crate in this
//! project's reach does direct image alignment (the rotation-only fit of weak
//! rectification, [`super::estimate_rotation`], shares its pyramid and sampling).
//!
//! Images are host planes, row-major, `width x height`, pixel centres at integer
//! coordinates (module docs of [`crate::geometry`]).

use nalgebra::{Matrix4, Rotation3, SMatrix, SVector, Vector3, Vector6};

/// The Gauss-Newton system's size: 6 pose parameters and an affine brightness change
/// (gain, offset) between the two normalised images.
const PARAMS: usize = 8;
type Hessian = SMatrix<f64, PARAMS, PARAMS>;
type Params = SVector<f64, PARAMS>;

use super::Intrinsics;
use super::rectify::{gradients, half_size, normalised, sample};

/// Options of [`align_pose`].
#[derive(Debug, Clone, Copy, PartialEq, serde::Serialize, serde::Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PoseSearch {
    /// Levenberg-Marquardt iterations at most, per pyramid level.
    pub iterations: usize,
    /// Smallest pyramid level's width, pixels (levels halve the size down to it).
    pub min_width: usize,
    /// Huber threshold on the residual of the normalised images (unit variance).
    pub huber: f64,
}

/// [`PoseSearch::iterations`]' default, also the default of the test-time refinement
/// of `experiment --pose-refine` and `demo --pose-refine`.
pub const DEFAULT_SEARCH_ITERATIONS: usize = 20;

impl Default for PoseSearch {
    fn default() -> Self {
        Self { iterations: DEFAULT_SEARCH_ITERATIONS, min_width: 16, huber: 0.5 }
    }
}

/// What [`align_pose`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PoseFit {
    /// The pose `src_from_ref` (4x4, rigid; translation in the depth's units).
    pub src_from_ref: Matrix4<f64>,
    /// Root-mean-square residual of the normalised images over the pixels used, at the
    /// finest level (unit-variance units: 0 is a perfect match, about 1.4 two
    /// unrelated images).
    pub rms: f64,
    /// Reference pixels used at the finest level (depth known, projection inside the
    /// source image).
    pub pixels: usize,
}

/// One pyramid level: normalised planes, the source's gradients, depth, intrinsics.
struct Level {
    reference: Vec<f32>,
    source: Vec<f32>,
    gx: Vec<f32>,
    gy: Vec<f32>,
    depth: Vec<f32>,
    w: usize,
    h: usize,
    k: Intrinsics,
}

/// The pose `src_from_ref` that best aligns `source` with `reference` through the
/// reference depth `depth_ref` (metres or any units: the translation comes out in the
/// same units; 0 or non-finite = unknown, those pixels are left out), starting from
/// `init` (e.g. identity, or PoseNet's prediction).
///
/// `reference` and `source` are grey planes (any units), all three `width x height`,
/// with intrinsics `k` of both views. Returns `init` unchanged (with `pixels` 0) where
/// too few pixels have depth to determine six parameters.
pub fn align_pose(
    reference: &[f32],
    source: &[f32],
    depth_ref: &[f32],
    width: usize,
    height: usize,
    k: &Intrinsics,
    init: &Matrix4<f64>,
    search: &PoseSearch,
) -> PoseFit {
    let plane = width * height;
    assert!(reference.len() == plane && source.len() == plane && depth_ref.len() == plane, "plane sizes");
    let depth: Vec<f32> = depth_ref.iter().map(|&d| if d.is_finite() && d > 0.0 { d } else { 0.0 }).collect();
    let mut levels = vec![level(normalised(reference), normalised(source), depth, width, height, *k)];
    while levels.last().is_some_and(|l| l.w / 2 >= search.min_width.max(4) && l.h / 2 >= 4) {
        let l = levels.last().expect("non-empty");
        let (r, w2, h2) = half_size(&l.reference, l.w, l.h);
        let (s, _, _) = half_size(&l.source, l.w, l.h);
        let d = half_size_depth(&l.depth, l.w, l.h);
        let k2 = l.k.resized(0.5, 0.5);
        levels.push(level(r, s, d, w2, h2, k2));
    }
    let mut pose = *init;
    // Gain and offset: the source's normalised intensity ~ gain * the reference's + offset.
    let mut brightness = (1.0, 0.0);
    let mut last = (f64::NAN, 0);
    for l in levels.iter().rev() {
        let mut lambda = 1e-4;
        let Some(mut current) = normal_equations(l, &pose, brightness, search.huber) else { continue };
        for _ in 0..search.iterations {
            let mut accepted = false;
            for _ in 0..6 {
                let mut damped = current.hessian;
                for i in 0..PARAMS {
                    damped[(i, i)] += lambda * current.hessian[(i, i)].max(1e-9);
                }
                let Some(step) = damped.cholesky().map(|c| -c.solve(&current.gradient)) else { break };
                let xi = Vector6::new(step[0], step[1], step[2], step[3], step[4], step[5]);
                let candidate = exp_se3(&xi) * pose;
                let candidate_brightness = (brightness.0 + step[6], brightness.1 + step[7]);
                match normal_equations(l, &candidate, candidate_brightness, search.huber) {
                    Some(next) if next.cost <= current.cost => {
                        pose = candidate;
                        brightness = candidate_brightness;
                        current = next;
                        lambda = (lambda * 0.3).max(1e-7);
                        accepted = step.norm() > 1e-7;
                        break;
                    }
                    _ => lambda *= 10.0,
                }
            }
            if !accepted {
                break;
            }
        }
        last = (current.rms, current.pixels);
    }
    PoseFit { src_from_ref: pose, rms: last.0, pixels: last.1 }
}

fn level(reference: Vec<f32>, source: Vec<f32>, depth: Vec<f32>, w: usize, h: usize, k: Intrinsics) -> Level {
    let (gx, gy) = gradients(&source, w, h);
    Level { reference, source, gx, gy, depth, w, h, k }
}

/// The Gauss-Newton system of one level at `pose`: `J^T W J`, `J^T W r`, the mean
/// Huber cost and the RMS residual over the pixels used.
struct Normal {
    hessian: Hessian,
    gradient: Params,
    cost: f64,
    rms: f64,
    pixels: usize,
}

/// Fewest pixels that determine the six parameters (also: a fit that would keep fewer
/// than this is refused, so that it cannot win by moving the image away).
const MIN_PIXELS: usize = 32;

fn normal_equations(l: &Level, pose: &Matrix4<f64>, (gain, offset): (f64, f64), huber: f64) -> Option<Normal> {
    let r = pose.fixed_view::<3, 3>(0, 0).into_owned();
    let t = Vector3::new(pose[(0, 3)], pose[(1, 3)], pose[(2, 3)]);
    let (mut hessian, mut gradient) = (Hessian::zeros(), Params::zeros());
    let (mut cost, mut sq, mut used) = (0.0, 0.0, 0usize);
    for v in 0..l.h {
        for u in 0..l.w {
            let d = l.depth[v * l.w + u] as f64;
            if d <= 0.0 {
                continue;
            }
            let q = r * Vector3::from(l.k.backproject_pixel(u as f64, v as f64, d)) + t;
            if q.z <= 1e-3 {
                continue;
            }
            let (x, y) = l.k.project_point(q.into());
            if !(x >= 0.0 && y >= 0.0 && x <= (l.w - 1) as f64 && y <= (l.h - 1) as f64) {
                continue;
            }
            let reference = l.reference[v * l.w + u] as f64;
            let residual = sample(&l.source, l.w, l.h, x, y) - (gain * reference + offset);
            // d pixel / d q, then d q / d xi = [I | -[q]x] for xi = (translation,
            // rotation): a^T [I | -[q]x] = (a, q x a); then the gain and the offset.
            let (ix, iy) = (sample(&l.gx, l.w, l.h, x, y), sample(&l.gy, l.w, l.h, x, y));
            let a = Vector3::new(ix * l.k.fx / q.z, iy * l.k.fy / q.z, -(ix * l.k.fx * q.x + iy * l.k.fy * q.y) / (q.z * q.z));
            let b = q.cross(&a);
            let jacobian = Params::from([a.x, a.y, a.z, b.x, b.y, b.z, -reference, -1.0]);
            let abs = residual.abs();
            let (weight, rho) = if abs <= huber { (1.0, 0.5 * abs * abs) } else { (huber / abs, huber * (abs - 0.5 * huber)) };
            hessian += weight * jacobian * jacobian.transpose();
            gradient += weight * residual * jacobian;
            cost += rho;
            sq += residual * residual;
            used += 1;
        }
    }
    if used < MIN_PIXELS {
        return None;
    }
    let n = used as f64;
    // Mean cost, so that a pose that loses pixels off the border is not favoured for it.
    Some(Normal { hessian: hessian / n, gradient: gradient / n, cost: cost / n, rms: (sq / n).sqrt(), pixels: used })
}

/// `exp(xi)` of a left update `xi = (translation, axis-angle)`: the rotation by the
/// angle-axis part, then the translation (first order in the coupling, exact at 0).
fn exp_se3(xi: &Vector6<f64>) -> Matrix4<f64> {
    let rot = Rotation3::new(Vector3::new(xi[3], xi[4], xi[5]));
    let mut m = Matrix4::identity();
    m.fixed_view_mut::<3, 3>(0, 0).copy_from(rot.matrix());
    m.fixed_view_mut::<3, 1>(0, 3).copy_from(&Vector3::new(xi[0], xi[1], xi[2]));
    m
}

/// 2x2 downsampling of a depth map: the mean of each block's known depths (0 where
/// none is known), aligned with [`half_size`].
fn half_size_depth(depth: &[f32], w: usize, h: usize) -> Vec<f32> {
    let (w2, h2) = (w / 2, h / 2);
    let mut out = Vec::with_capacity(w2 * h2);
    for v in 0..h2 {
        for u in 0..w2 {
            let block = [(0, 0), (0, 1), (1, 0), (1, 1)].map(|(dv, du)| depth[(2 * v + dv) * w + 2 * u + du]);
            let known: Vec<f32> = block.into_iter().filter(|&d| d > 0.0).collect();
            out.push(if known.is_empty() { 0.0 } else { known.iter().sum::<f32>() / known.len() as f32 });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{matrix_to_pose_vec, pose_vec_to_matrix};

    /// Twice the recipe's size (7-Scenes' colour camera at 128x96): at 64x48 bilinear
    /// sampling of the rendered views leaves residuals at the true pose that the
    /// rotation-translation ambiguity of a small field of view turns into errors of
    /// about 0.1 degree and 10% of a translation (measured): the rendering's limit, not
    /// the search's.
    const W: usize = 128;
    const H: usize = 96;

    fn k() -> Intrinsics {
        Intrinsics::new(105.0, 105.0, 63.5, 47.5)
    }

    /// A textured box room seen from inside (walls at x = +-1.6, y = +-1.1, back wall at
    /// z = 3.2, the camera near the origin looking along +z): the grey image and the
    /// depth (camera z) of a camera with pose `cam_from_ref`, depth from 1 to 3.2 m.
    fn render(cam_from_ref: &Matrix4<f64>) -> (Vec<f32>, Vec<f32>) {
        let r = cam_from_ref.fixed_view::<3, 3>(0, 0).into_owned();
        let t = Vector3::new(cam_from_ref[(0, 3)], cam_from_ref[(1, 3)], cam_from_ref[(2, 3)]);
        let centre = -(r.transpose() * t);
        let (mut img, mut depth) = (vec![0.0f32; W * H], vec![0.0f32; W * H]);
        let kk = k();
        for v in 0..H {
            for u in 0..W {
                let ray_cam = Vector3::new((u as f64 - kk.cx) / kk.fx, (v as f64 - kk.cy) / kk.fy, 1.0);
                let ray = r.transpose() * ray_cam;
                let mut best = f64::INFINITY;
                for (axis, bound) in [(0, 1.6), (0, -1.6), (1, 1.1), (1, -1.1), (2, 3.2)] {
                    let lambda = (bound - centre[axis]) / ray[axis];
                    if lambda > 0.0 && lambda < best {
                        best = lambda;
                    }
                }
                let p = centre + ray * best;
                // Smooth enough (wavelengths of 3-8 m, 10 pixels and more) that bilinear
                // sampling renders the true pose's warp to within a small residual.
                let texture = (1.1 * p.x + 0.7 * p.z).sin() * (0.9 * p.y - 0.5 * p.z).cos()
                    + 0.5 * (1.7 * p.x - 1.1 * p.y + 0.6 * p.z).sin()
                    + 0.3 * (0.4 * p.x * p.y + 1.4 * p.z).cos();
                img[v * W + u] = texture as f32;
                depth[v * W + u] = best as f32; // ray_cam.z = 1: lambda is camera z
            }
        }
        (img, depth)
    }

    fn rotation_error_deg(a: &Matrix4<f64>, b: &Matrix4<f64>) -> f64 {
        let ra = a.fixed_view::<3, 3>(0, 0).into_owned();
        let rb = b.fixed_view::<3, 3>(0, 0).into_owned();
        let c = (((ra.transpose() * rb).trace() - 1.0) / 2.0).clamp(-1.0, 1.0);
        c.acos().to_degrees()
    }

    fn translation(m: &Matrix4<f64>) -> Vector3<f64> {
        Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)])
    }

    fn search_from_identity(truth: &Matrix4<f64>) -> PoseFit {
        let (reference, depth) = render(&Matrix4::identity());
        let (source, _) = render(truth);
        align_pose(&reference, &source, &depth, W, H, &k(), &Matrix4::identity(), &PoseSearch::default())
    }

    #[test]
    fn pure_rotations_about_each_axis_are_recovered_within_a_tenth_of_a_degree() {
        for axis in 0..3 {
            for deg in [2.0f64, -3.0, 4.0] {
                let mut p = [0.0; 6];
                p[3 + axis] = deg.to_radians();
                let truth = pose_vec_to_matrix(&p);
                let fit = search_from_identity(&truth);
                let err = rotation_error_deg(&fit.src_from_ref, &truth);
                let t = translation(&fit.src_from_ref).norm();
                assert!(err < 0.1, "axis {axis}, {deg} deg: rotation error {err} deg");
                assert!(t < 0.01, "axis {axis}, {deg} deg: spurious translation {t} m");
                assert!(fit.pixels > W * H / 2 && fit.rms < 0.1, "{fit:?}");
            }
        }
    }

    #[test]
    fn pure_translations_along_each_axis_are_recovered_within_five_percent() {
        for axis in 0..3 {
            for metres in [0.08f64, -0.12] {
                let mut p = [0.0; 6];
                p[axis] = metres;
                let truth = pose_vec_to_matrix(&p);
                let fit = search_from_identity(&truth);
                let got = translation(&fit.src_from_ref);
                let err = (got - translation(&truth)).norm() / metres.abs();
                let rot = rotation_error_deg(&fit.src_from_ref, &truth);
                assert!(err < 0.05, "axis {axis}, {metres} m: found {got:?}, relative error {err}");
                assert!(rot < 0.1, "axis {axis}, {metres} m: spurious rotation {rot} deg");
            }
        }
    }

    #[test]
    fn a_general_motion_is_recovered_from_a_nearby_start_and_scales_with_the_depth() {
        let truth = pose_vec_to_matrix(&[0.05, -0.03, 0.06, 0.02, -0.035, 0.015]);
        let (reference, depth) = render(&Matrix4::identity());
        let (source, _) = render(&truth);
        let start = pose_vec_to_matrix(&[0.02, 0.0, 0.0, 0.01, 0.0, 0.0]);
        let fit = align_pose(&reference, &source, &depth, W, H, &k(), &start, &PoseSearch::default());
        assert!(rotation_error_deg(&fit.src_from_ref, &truth) < 0.1);
        assert!((translation(&fit.src_from_ref) - translation(&truth)).norm() < 0.004);
        // Depth in other units (half): the same rotation, half the translation.
        let half: Vec<f32> = depth.iter().map(|d| d * 0.5).collect();
        let fit2 = align_pose(&reference, &source, &half, W, H, &k(), &Matrix4::identity(), &PoseSearch::default());
        assert!(rotation_error_deg(&fit2.src_from_ref, &truth) < 0.1);
        assert!((translation(&fit2.src_from_ref) * 2.0 - translation(&truth)).norm() < 0.008);
        // The pose vector convention round-trips through the fit.
        let v = matrix_to_pose_vec(&fit.src_from_ref);
        assert!((v[4] - (-0.035)).abs() < 0.002, "{v:?}");
    }

    #[test]
    fn unknown_depth_is_left_out_and_too_little_keeps_the_start() {
        let truth = pose_vec_to_matrix(&[0.0, 0.0, 0.0, 0.0, 0.04, 0.0]);
        let (reference, mut depth) = render(&Matrix4::identity());
        let (source, _) = render(&truth);
        // A third of the depth unknown (holes, as a Kinect's): still found.
        for (i, d) in depth.iter_mut().enumerate() {
            if i % 3 == 0 {
                *d = if i % 2 == 0 { 0.0 } else { f32::NAN };
            }
        }
        let fit = align_pose(&reference, &source, &depth, W, H, &k(), &Matrix4::identity(), &PoseSearch::default());
        assert!(rotation_error_deg(&fit.src_from_ref, &truth) < 0.1);
        // No depth at all: the start comes back, with no pixel used.
        let none = vec![0.0f32; W * H];
        let start = pose_vec_to_matrix(&[0.01, 0.0, 0.0, 0.0, 0.0, 0.0]);
        let fit = align_pose(&reference, &source, &none, W, H, &k(), &start, &PoseSearch::default());
        assert_eq!((fit.src_from_ref, fit.pixels), (start, 0));
    }
}
